//! `parl.v1.Admin`: what operators call.

use parl_proto::v1::{self as pb, admin_server::Admin};
use tonic::{Request, Response, Status, Streaming};

use super::paging::PageRequest;
use super::{artifact_list, convert};
use crate::artifacts::{self, DownloadStream};
use crate::auth;
use crate::error::{Error, Result};
use crate::round::{self, Stage};
use crate::state::{ServerState, round_model_specs};
use crate::store::{NewWorkItem, Uploader};

/// Most registrations one created enrollment key may admit.
const MAX_KEY_USES: u32 = 1_000_000;

/// The operator service.
#[derive(Debug, Clone)]
pub struct AdminService {
    state: ServerState,
}

impl AdminService {
    /// A service over shared state.
    pub fn new(state: ServerState) -> Self {
        Self { state }
    }

    fn admin<T>(&self, request: &Request<T>) -> Result<()> {
        auth::authenticate_admin(&self.state.admin_token_hash, request.metadata())
    }
}

#[tonic::async_trait]
impl Admin for AdminService {
    async fn start_round(
        &self,
        request: Request<pb::StartRoundRequest>,
    ) -> Result<Response<pb::Round>, Status> {
        self.admin(&request)?;
        let config = request.into_inner().config.unwrap_or_default();
        let config = convert::round_config(&config).map_err(Error::InvalidArgument)?;
        // Refused before any robot trains for it: a preset or resolution the networks
        // cannot take.
        let specs = round_model_specs(&config)
            .await?
            .map_err(Error::InvalidArgument)?;
        let view = round::start_round(&self.state, config).await?;
        self.state.remember_round_specs(view.row.id, specs)?;
        Ok(Response::new(convert::round(&view, true)))
    }

    async fn get_round(
        &self,
        request: Request<pb::GetRoundRequest>,
    ) -> Result<Response<pb::Round>, Status> {
        self.admin(&request)?;
        let view = round::round_view(
            &self.state,
            convert::id(request.get_ref().round_id, "round_id")?,
        )
        .await?;
        Ok(Response::new(convert::round(&view, true)))
    }

    async fn list_rounds(
        &self,
        request: Request<pb::ListRoundsRequest>,
    ) -> Result<Response<pb::ListRoundsResponse>, Status> {
        self.admin(&request)?;
        let req = request.get_ref();
        let page = PageRequest::parse("rounds", String::new(), req.page_size, &req.page_token)?;
        let mut rows = self.state.store.list_rounds(page.store_page()).await?;
        let next_page_token = page.finish(&mut rows, |row| row.id);
        let mut rounds = Vec::with_capacity(rows.len());
        for row in rows {
            rounds.push(convert::round(
                &round::round_view(&self.state, row.id).await?,
                false,
            ));
        }
        Ok(Response::new(pb::ListRoundsResponse {
            rounds,
            next_page_token,
        }))
    }

    async fn advance_round(
        &self,
        request: Request<pb::AdvanceRoundRequest>,
    ) -> Result<Response<pb::Round>, Status> {
        self.admin(&request)?;
        let req = request.into_inner();
        let to: Stage = convert::stage(req.to)?;
        let reason = if req.reason.is_empty() && to != Stage::Failed {
            "operator"
        } else {
            &req.reason
        };
        let view = round::advance_round(
            &self.state,
            convert::id(req.round_id, "round_id")?,
            to,
            reason,
        )
        .await?;
        Ok(Response::new(convert::round(&view, true)))
    }

    async fn create_work_item(
        &self,
        request: Request<pb::CreateWorkItemRequest>,
    ) -> Result<Response<pb::WorkItem>, Status> {
        self.admin(&request)?;
        let req = request.into_inner();
        let kind = convert::work_kind(req.kind)?;
        let item = NewWorkItem {
            stage: Stage::Open,
            kind,
            robot_id: if req.client_id == 0 {
                None
            } else {
                Some(convert::id(req.client_id, "client_id")?)
            },
            sub_round: req.sub_round,
            inputs: req.inputs,
            params_json: req.params_json,
            max_attempts: 0,
            lease_ms: 0,
        };
        let work =
            round::create_work_item(&self.state, convert::id(req.round_id, "round_id")?, item)
                .await?;
        Ok(Response::new(convert::work_item(&work)))
    }

    async fn list_work_items(
        &self,
        request: Request<pb::ListWorkItemsRequest>,
    ) -> Result<Response<pb::ListWorkItemsResponse>, Status> {
        self.admin(&request)?;
        let req = request.get_ref();
        let round_id = convert::id(req.round_id, "round_id")?;
        let page = PageRequest::parse(
            "work items",
            format!("round {round_id}"),
            req.page_size,
            &req.page_token,
        )?;
        let mut rows = self
            .state
            .store
            .list_work(round_id, page.store_page())
            .await?;
        let next_page_token = page.finish(&mut rows, |row| row.id);
        let mut items = Vec::with_capacity(rows.len());
        for row in rows {
            let inputs = serde_json::from_str(&row.inputs_json)
                .map_err(|e| Error::Internal(e.to_string()))?;
            items.push(convert::work_item(&round::LeasedWork { row, inputs }));
        }
        Ok(Response::new(pb::ListWorkItemsResponse {
            items,
            next_page_token,
        }))
    }

    async fn list_robots(
        &self,
        request: Request<pb::ListRobotsRequest>,
    ) -> Result<Response<pb::ListRobotsResponse>, Status> {
        self.admin(&request)?;
        let req = request.get_ref();
        let page = PageRequest::parse("robots", String::new(), req.page_size, &req.page_token)?;
        let mut robots = self.state.store.list_robots(page.store_page()).await?;
        let next_page_token = page.finish(&mut robots, |robot| robot.id);
        Ok(Response::new(pb::ListRobotsResponse {
            robots: robots.iter().map(convert::robot).collect(),
            next_page_token,
        }))
    }

    async fn upload_artifact(
        &self,
        request: Request<Streaming<pb::UploadRequest>>,
    ) -> Result<Response<pb::UploadResponse>, Status> {
        let metrics = &self.state.metrics;
        self.admin(&request)
            .map_err(|error| metrics.upload_refused(error.into()))?;
        let outcome = artifacts::receive_upload(&self.state, Uploader::Cloud, request.into_inner())
            .await
            .map_err(|error| metrics.upload_refused(error.into()))?;
        Ok(Response::new(pb::UploadResponse {
            artifact: Some(convert::artifact_info(&outcome.artifact)),
            deduplicated: outcome.deduplicated,
        }))
    }

    type DownloadArtifactStream = DownloadStream;

    async fn download_artifact(
        &self,
        request: Request<pb::DownloadRequest>,
    ) -> Result<Response<Self::DownloadArtifactStream>, Status> {
        self.admin(&request)?;
        let req = request.into_inner();
        Ok(Response::new(
            artifacts::download(
                &self.state,
                Uploader::Cloud,
                &req.sha256,
                req.offset,
                convert::artifact_info,
            )
            .await?,
        ))
    }

    async fn list_artifacts(
        &self,
        request: Request<pb::ListArtifactsRequest>,
    ) -> Result<Response<pb::ListArtifactsResponse>, Status> {
        self.admin(&request)?;
        Ok(Response::new(
            artifact_list::list_artifacts(&self.state, None, request.get_ref()).await?,
        ))
    }

    async fn revoke_robot(
        &self,
        request: Request<pb::RevokeRobotRequest>,
    ) -> Result<Response<pb::RevokeRobotResponse>, Status> {
        self.admin(&request)?;
        let req = request.into_inner();
        let id = convert::id(req.client_id, "client_id")?;
        super::guard::bounded_text(
            &req.reason,
            "reason",
            self.state.config.limits.max_text_bytes,
        )?;
        let revocation = self
            .state
            .store
            .revoke_robot(id, req.reason.trim())
            .await?
            .ok_or_else(|| Error::NotFound(format!("robot {id}")))?;
        // After the commit: from here no call authenticates as the robot, and
        // its open streams end now.
        let ended = self.state.sessions.revoke(auth::RobotId(id))?;
        if revocation.released_leases > 0 {
            self.state.work_changed.notify_waiters();
        }
        tracing::warn!(
            robot = id,
            released_leases = revocation.released_leases,
            ended_streams = ended,
            reason = req.reason.trim(),
            "robot revoked"
        );
        Ok(Response::new(pb::RevokeRobotResponse {
            robot: Some(convert::robot(&revocation.robot)),
            released_leases: revocation.released_leases as u32,
            ended_streams: ended as u32,
        }))
    }

    async fn create_enrollment_key(
        &self,
        request: Request<pb::CreateEnrollmentKeyRequest>,
    ) -> Result<Response<pb::CreateEnrollmentKeyResponse>, Status> {
        self.admin(&request)?;
        let req = request.into_inner();
        let max_uses = if req.max_uses == 0 { 1 } else { req.max_uses };
        if max_uses > MAX_KEY_USES {
            return Err(Error::InvalidArgument(format!(
                "max_uses {max_uses} exceeds {MAX_KEY_USES}"
            ))
            .into());
        }
        let label = req.label.trim();
        if label.chars().count() > auth::MAX_ROBOT_NAME_CHARS {
            return Err(Error::InvalidArgument(format!(
                "label must be at most {} characters",
                auth::MAX_ROBOT_NAME_CHARS
            ))
            .into());
        }
        let expires_at = match req.ttl_seconds {
            0 => None,
            ttl => Some(
                i64::try_from(ttl)
                    .ok()
                    .and_then(|ttl| crate::store::now_s().checked_add(ttl))
                    .ok_or_else(|| {
                        Error::InvalidArgument(format!("ttl_seconds {ttl} is out of range"))
                    })?,
            ),
        };
        let (key, hash) = auth::new_token();
        let row = self
            .state
            .store
            .insert_enrollment_key(&hash, label, max_uses, expires_at)
            .await?;
        tracing::info!(
            key = row.id,
            max_uses,
            ?expires_at,
            label,
            "enrollment key created"
        );
        Ok(Response::new(pb::CreateEnrollmentKeyResponse {
            info: Some(convert::enrollment_key(&row)),
            key,
        }))
    }

    async fn list_enrollment_keys(
        &self,
        request: Request<pb::ListEnrollmentKeysRequest>,
    ) -> Result<Response<pb::ListEnrollmentKeysResponse>, Status> {
        self.admin(&request)?;
        let req = request.get_ref();
        let page = PageRequest::parse(
            "enrollment keys",
            String::new(),
            req.page_size,
            &req.page_token,
        )?;
        let mut rows = self
            .state
            .store
            .list_enrollment_keys(page.store_page())
            .await?;
        let next_page_token = page.finish(&mut rows, |key| key.id);
        Ok(Response::new(pb::ListEnrollmentKeysResponse {
            keys: rows.iter().map(convert::enrollment_key).collect(),
            next_page_token,
        }))
    }

    async fn revoke_enrollment_key(
        &self,
        request: Request<pb::RevokeEnrollmentKeyRequest>,
    ) -> Result<Response<pb::EnrollmentKey>, Status> {
        self.admin(&request)?;
        let id = convert::id(request.get_ref().id, "id")?;
        let row = self
            .state
            .store
            .revoke_enrollment_key(id)
            .await?
            .ok_or_else(|| Error::NotFound(format!("enrollment key {id}")))?;
        tracing::warn!(key = id, "enrollment key revoked");
        Ok(Response::new(convert::enrollment_key(&row)))
    }
}
