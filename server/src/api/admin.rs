//! `parl.v1.Admin`: what operators call.

use parl_proto::v1::{self as pb, admin_server::Admin};
use tonic::{Request, Response, Status, Streaming};

use super::convert;
use crate::artifacts::{self, DownloadStream};
use crate::auth;
use crate::error::{Error, Result};
use crate::round::{self, RoundConfig, Stage};
use crate::state::{ServerState, round_model_specs};
use crate::store::{NewWorkItem, Uploader};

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
        let config = RoundConfig::from_proto(&config).map_err(Error::InvalidArgument)?;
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
        let mut rounds = Vec::new();
        for row in self.state.store.list_rounds().await? {
            rounds.push(convert::round(
                &round::round_view(&self.state, row.id).await?,
                false,
            ));
        }
        Ok(Response::new(pb::ListRoundsResponse { rounds }))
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
        let kind = pb::WorkKind::try_from(req.kind)
            .map_err(|_| Error::InvalidArgument(format!("unknown work kind {}", req.kind)))?;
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
        let round_id = convert::id(request.get_ref().round_id, "round_id")?;
        let rows = self.state.store.list_work(round_id).await?;
        let mut items = Vec::with_capacity(rows.len());
        for row in rows {
            let inputs = serde_json::from_str(&row.inputs_json)
                .map_err(|e| Error::Internal(e.to_string()))?;
            items.push(convert::work_item(&round::LeasedWork { row, inputs }));
        }
        Ok(Response::new(pb::ListWorkItemsResponse { items }))
    }

    async fn list_robots(
        &self,
        request: Request<pb::ListRobotsRequest>,
    ) -> Result<Response<pb::ListRobotsResponse>, Status> {
        self.admin(&request)?;
        let robots = self.state.store.list_robots().await?;
        Ok(Response::new(pb::ListRobotsResponse {
            robots: robots
                .into_iter()
                .map(|(id, name, created_at)| pb::Robot {
                    client_id: id as u64,
                    name,
                    created_at,
                })
                .collect(),
        }))
    }

    async fn upload_artifact(
        &self,
        request: Request<Streaming<pb::UploadRequest>>,
    ) -> Result<Response<pb::UploadResponse>, Status> {
        self.admin(&request)?;
        let outcome =
            artifacts::receive_upload(&self.state, Uploader::Cloud, request.into_inner()).await?;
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
            artifacts::download(&self.state.store, Uploader::Cloud, &req.sha256, req.offset)
                .await?,
        ))
    }

    async fn list_artifacts(
        &self,
        request: Request<pb::ListArtifactsRequest>,
    ) -> Result<Response<pb::ListArtifactsResponse>, Status> {
        self.admin(&request)?;
        let req = request.into_inner();
        let kind = convert::artifact_kind(req.kind, true)?;
        let rows = self
            .state
            .store
            .list_artifacts(None, convert::id(req.round_id, "round_id")?, kind as i32)
            .await?;
        Ok(Response::new(pb::ListArtifactsResponse {
            artifacts: rows.iter().map(convert::artifact_info).collect(),
        }))
    }
}
