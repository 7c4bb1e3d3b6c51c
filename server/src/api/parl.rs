//! `parl.v1.Parl`: what robots call.

use std::pin::Pin;
use std::time::Duration;

use futures::{Stream, StreamExt};
use parl_proto::v1::{self as pb, parl_server::Parl};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::{Request, Response, Status, Streaming};

use super::guard::{self, UntilRevoked};
use super::{artifact_list, convert};
use crate::artifacts::{self, DownloadStream};
use crate::auth::{self, RobotId};
use crate::error::{Error, Result};
use crate::round;
use crate::state::ServerState;
use crate::store::Uploader;

/// How long a robot whose `PollWork` found nothing is asked to wait.
const POLL_RETRY: Duration = Duration::from_millis(500);

/// Resolves once a lease that ran out at `expires_at_ms` (Unix ms) can be
/// taken over (the store takes leases whose expiry is strictly past); never
/// when there is none.
async fn until_expired(expires_at_ms: Option<i64>) {
    match expires_at_ms {
        Some(at) => {
            let wait = (at + 1).saturating_sub(crate::store::now_ms()).max(0);
            tokio::time::sleep(Duration::from_millis(wait as u64)).await;
        }
        None => std::future::pending().await,
    }
}

/// The robot service.
#[derive(Debug, Clone)]
pub struct ParlService {
    state: ServerState,
}

impl ParlService {
    /// A service over shared state.
    pub fn new(state: ServerState) -> Self {
        Self { state }
    }

    /// `UploadArtifact`, its failures counted by the caller.
    async fn upload(
        &self,
        request: Request<Streaming<pb::UploadRequest>>,
    ) -> Result<Response<pb::UploadResponse>, Status> {
        let robot = self.robot(&request).await?;
        let claim = self.state.sessions.claim(robot)?;
        let mut incoming = request.into_inner();
        // The header names the round: refuse a round the robot did not join
        // before anything is staged.
        let first = incoming.next().await;
        match &first {
            Some(Ok(pb::UploadRequest {
                msg: Some(pb::upload_request::Msg::Header(header)),
            })) => {
                let round_id = convert::id(header.round_id, "round_id")?;
                guard::require_participant(&self.state, robot, round_id).await?;
            }
            Some(Err(status)) if status.code() == tonic::Code::OutOfRange => {
                return Err(Error::LimitExceeded(status.message().to_owned()).into());
            }
            _ => {}
        }
        let stream = UntilRevoked::new(futures::stream::iter(first).chain(incoming), claim);
        let outcome =
            match artifacts::receive_upload(&self.state, Uploader::Robot(robot), stream).await {
                Ok(outcome) => outcome,
                // Revoked mid-stream: say so, not "stream broken".
                Err(_) if self.state.sessions.is_revoked(robot) => {
                    return Err(Error::Unauthenticated("token revoked").into());
                }
                Err(error) => return Err(error.into()),
            };
        Ok(Response::new(pb::UploadResponse {
            artifact: Some(convert::artifact_info(&outcome.artifact)),
            deduplicated: outcome.deduplicated,
        }))
    }

    async fn robot<T>(&self, request: &Request<T>) -> Result<RobotId> {
        auth::authenticate_robot(&self.state.store, request.metadata()).await
    }
}

type WorkStream = Pin<Box<dyn Stream<Item = Result<pb::WorkItem, Status>> + Send>>;

#[tonic::async_trait]
impl Parl for ParlService {
    async fn register(
        &self,
        request: Request<pb::RegisterRequest>,
    ) -> Result<Response<pb::RegisterResponse>, Status> {
        self.state.register_limit.admit(request.remote_addr())?;
        let req = request.into_inner();
        let (robot, token) = auth::enroll(
            &self.state.store,
            &self.state.enrollment_key_hash,
            &req.enrollment_key,
            &req.name,
        )
        .await?;
        tracing::info!(robot = robot.0, name = req.name.trim(), "robot registered");
        Ok(Response::new(pb::RegisterResponse {
            client_id: robot.0 as u64,
            token,
        }))
    }

    async fn who_am_i(
        &self,
        request: Request<pb::WhoAmIRequest>,
    ) -> Result<Response<pb::WhoAmIResponse>, Status> {
        let robot = self.robot(&request).await?;
        let name = self
            .state
            .store
            .robot_name(robot)
            .await?
            .unwrap_or_default();
        let rounds = self.state.store.rounds_of_robot(robot).await?;
        Ok(Response::new(pb::WhoAmIResponse {
            client_id: robot.0 as u64,
            name,
            rounds: rounds.into_iter().map(|r| r as u64).collect(),
        }))
    }

    async fn join_round(
        &self,
        request: Request<pb::JoinRoundRequest>,
    ) -> Result<Response<pb::JoinRoundResponse>, Status> {
        let robot = self.robot(&request).await?;
        let round_id = convert::id(request.get_ref().round_id, "round_id")?;
        let view = round::join_round(&self.state, robot, round_id).await?;
        let encoder = self
            .state
            .store
            .latest_cloud_artifact(pb::ArtifactKind::SharedEncoder, round_id)
            .await?;
        Ok(Response::new(pb::JoinRoundResponse {
            round: Some(convert::round(&view, false)),
            shared_encoder: encoder.as_ref().map(convert::artifact_info),
        }))
    }

    async fn get_round(
        &self,
        request: Request<pb::GetRoundRequest>,
    ) -> Result<Response<pb::Round>, Status> {
        let robot = self.robot(&request).await?;
        let round_id = convert::id(request.get_ref().round_id, "round_id")?;
        let view = guard::readable_round(&self.state, robot, round_id).await?;
        Ok(Response::new(convert::round(&view, true)))
    }

    type SubscribeStream = WorkStream;

    async fn subscribe(
        &self,
        request: Request<pb::SubscribeRequest>,
    ) -> Result<Response<Self::SubscribeStream>, Status> {
        let robot = self.robot(&request).await?;
        let round_id = convert::id(request.get_ref().round_id, "round_id")?;
        guard::require_participant(&self.state, robot, round_id).await?;
        let mut claim = self.state.sessions.claim(robot)?;
        let (tx, rx) = mpsc::channel(1);
        let state = self.state.clone();
        tokio::spawn(async move {
            let mut shutdown = state.shutdown.clone();
            loop {
                if claim.is_revoked() {
                    let _ = tx.send(Err(Status::unauthenticated("token revoked"))).await;
                    return;
                }
                // Lease only once the robot can take the item (channel has
                // room), so items are not leased into a full buffer.
                let Ok(permit) = tx.reserve().await else {
                    return;
                };
                let changed = state.work_changed.notified();
                match round::lease_work(&state, robot, round_id).await {
                    Ok(Some(work)) => {
                        permit.send(Ok(convert::work_item(&work)));
                        continue;
                    }
                    Ok(None) => drop(permit),
                    Err(error) => {
                        permit.send(Err(error.into()));
                        return;
                    }
                }
                // Nothing to take: what can change that is a change of the
                // work (notified) or a lease running out (no event, so woken
                // at its expiry). No timer otherwise: an idle robot costs
                // nothing until one of the two happens.
                let expiry = match state.store.next_lease_expiry(robot, round_id).await {
                    Ok(at) => at,
                    Err(error) => {
                        let _ = tx.send(Err(error.into())).await;
                        return;
                    }
                };
                tokio::select! {
                    () = changed => {}
                    () = until_expired(expiry) => {}
                    () = tx.closed() => return,
                    () = claim.revoked() => {
                        let _ = tx.send(Err(Status::unauthenticated("token revoked"))).await;
                        return;
                    }
                    () = async { let _ = shutdown.wait_for(|down| *down).await; } => {
                        let _ = tx.send(Err(Error::ShuttingDown.into())).await;
                        return;
                    }
                }
            }
        });
        Ok(Response::new(Box::pin(ReceiverStream::new(rx))))
    }

    async fn poll_work(
        &self,
        request: Request<pb::PollWorkRequest>,
    ) -> Result<Response<pb::PollWorkResponse>, Status> {
        let robot = self.robot(&request).await?;
        let round_id = convert::id(request.get_ref().round_id, "round_id")?;
        guard::require_participant(&self.state, robot, round_id).await?;
        let work = round::lease_work(&self.state, robot, round_id).await?;
        Ok(Response::new(pb::PollWorkResponse {
            item: work.as_ref().map(convert::work_item),
            retry_after_ms: if work.is_some() {
                0
            } else {
                POLL_RETRY.as_millis() as u32
            },
        }))
    }

    async fn complete_work(
        &self,
        request: Request<pb::CompleteWorkRequest>,
    ) -> Result<Response<pb::WorkItemResponse>, Status> {
        let robot = self.robot(&request).await?;
        let req = request.into_inner();
        let work_id = convert::id(req.work_id, "work_id")?;
        let limits = &self.state.config.limits;
        guard::bounded_text(&req.result_json, "result_json", limits.max_text_bytes)?;
        if req.outputs.len() > limits.max_outputs_per_completion {
            return Err(Error::InvalidArgument(format!(
                "{} outputs exceed {}",
                req.outputs.len(),
                limits.max_outputs_per_completion
            ))
            .into());
        }
        let work =
            round::complete_work(&self.state, robot, work_id, &req.outputs, &req.result_json)
                .await?;
        Ok(Response::new(pb::WorkItemResponse {
            item: Some(convert::work_item(&work)),
        }))
    }

    async fn fail_work(
        &self,
        request: Request<pb::FailWorkRequest>,
    ) -> Result<Response<pb::WorkItemResponse>, Status> {
        let robot = self.robot(&request).await?;
        let req = request.into_inner();
        let work_id = convert::id(req.work_id, "work_id")?;
        guard::bounded_text(
            &req.reason,
            "reason",
            self.state.config.limits.max_text_bytes,
        )?;
        let work =
            round::fail_work(&self.state, robot, work_id, &req.reason, req.permanent).await?;
        Ok(Response::new(pb::WorkItemResponse {
            item: Some(convert::work_item(&work)),
        }))
    }

    async fn submit_labels(
        &self,
        request: Request<pb::SubmitLabelsRequest>,
    ) -> Result<Response<pb::SubmitLabelsResponse>, Status> {
        let robot = self.robot(&request).await?;
        let req = request.into_inner();
        let work_id = convert::id(req.work_id, "work_id")?;
        let max = self.state.config.limits.max_labels_per_request;
        if req.labels.len() > max {
            return Err(Error::LimitExceeded(format!(
                "{} labels in one request exceed the limit of {max}",
                req.labels.len()
            ))
            .into());
        }
        let labels: Vec<(u32, f32)> = req
            .labels
            .iter()
            .map(|l| (l.frame_index, l.torque))
            .collect();
        let work = round::submit_labels(&self.state, robot, work_id, &labels).await?;
        Ok(Response::new(pb::SubmitLabelsResponse {
            accepted: labels.len() as u32,
            item: Some(convert::work_item(&work)),
        }))
    }

    async fn upload_artifact(
        &self,
        request: Request<Streaming<pb::UploadRequest>>,
    ) -> Result<Response<pb::UploadResponse>, Status> {
        self.upload(request)
            .await
            .map_err(|status| self.state.metrics.upload_refused(status))
    }

    async fn get_upload_status(
        &self,
        request: Request<pb::GetUploadStatusRequest>,
    ) -> Result<Response<pb::GetUploadStatusResponse>, Status> {
        let robot = self.robot(&request).await?;
        let req = request.into_inner();
        let kind = convert::artifact_kind(req.kind, false)?;
        let round_id = convert::id(req.round_id, "round_id")?;
        guard::require_participant(&self.state, robot, round_id).await?;
        let (offset, total, committed) = artifacts::upload_status(
            &self.state,
            Uploader::Robot(robot),
            &req.sha256,
            kind,
            round_id,
        )
        .await?;
        Ok(Response::new(pb::GetUploadStatusResponse {
            committed_offset: offset,
            total_size: total,
            committed,
        }))
    }

    type DownloadArtifactStream = DownloadStream;

    async fn download_artifact(
        &self,
        request: Request<pb::DownloadRequest>,
    ) -> Result<Response<Self::DownloadArtifactStream>, Status> {
        let robot = self.robot(&request).await?;
        let claim = self.state.sessions.claim(robot)?;
        let req = request.into_inner();
        let stream = artifacts::download(
            &self.state,
            Uploader::Robot(robot),
            &req.sha256,
            req.offset,
            convert::artifact_info,
        )
        .await?;
        let stream: DownloadStream = Box::pin(UntilRevoked::new(stream, claim));
        Ok(Response::new(stream))
    }

    async fn get_artifact(
        &self,
        request: Request<pb::GetArtifactRequest>,
    ) -> Result<Response<pb::ArtifactInfo>, Status> {
        let robot = self.robot(&request).await?;
        let sha256 = &request.get_ref().sha256;
        artifacts::check_sha256(sha256)?;
        let row =
            artifacts::readable_ref(&self.state.store, Uploader::Robot(robot), sha256).await?;
        Ok(Response::new(convert::artifact_info(&row)))
    }

    async fn list_artifacts(
        &self,
        request: Request<pb::ListArtifactsRequest>,
    ) -> Result<Response<pb::ListArtifactsResponse>, Status> {
        let robot = self.robot(&request).await?;
        Ok(Response::new(
            artifact_list::list_artifacts(&self.state, Some(robot), request.get_ref()).await?,
        ))
    }
}
