//! `ListArtifacts`, answered alike by both services: the robot's own
//! references on `Parl`, everyone's on `Admin`.

use parl_proto::v1 as pb;

use super::convert;
use super::paging::PageRequest;
use crate::domain::RobotId;
use crate::error::Result;
use crate::state::ServerState;

/// One page of the artifact references `robot` may see (`None`: all).
pub async fn list_artifacts(
    state: &ServerState,
    robot: Option<RobotId>,
    request: &pb::ListArtifactsRequest,
) -> Result<pb::ListArtifactsResponse> {
    let kind = convert::artifact_kind(request.kind, true)?;
    let round_id = convert::id(request.round_id, "round_id")?;
    let page = PageRequest::parse(
        "artifacts",
        format!("round {round_id}, kind {}", i32::from(kind)),
        request.page_size,
        &request.page_token,
    )?;
    let mut rows = state
        .store
        .list_artifacts(robot, round_id, kind, page.store_page())
        .await?;
    let next_page_token = page.finish(&mut rows, |row| row.id);
    Ok(pb::ListArtifactsResponse {
        artifacts: rows.iter().map(convert::artifact_info).collect(),
        next_page_token,
    })
}
