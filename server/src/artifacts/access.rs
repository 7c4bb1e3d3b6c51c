//! Who may read an artifact.

use parl_proto::v1::ArtifactKind;

use super::is_shared_kind;
use crate::auth::RobotId;
use crate::error::{Error, Result};
use crate::store::{ArtifactRow, Store, Uploader, now_ms};

/// The reference through which `reader` may see `sha256`: its own upload;
/// a cloud-made artifact of a shared kind; or any reference when a work item
/// reading it is leased to the robot. The cloud reads everything.
/// Unknown or uncommitted content: NOT_FOUND; not readable: PERMISSION_DENIED.
pub async fn readable_ref(store: &Store, reader: Uploader, sha256: &str) -> Result<ArtifactRow> {
    let refs = store.artifact_refs(sha256).await?;
    let Some(first) = refs.first().cloned() else {
        return Err(Error::NotFound(format!("artifact {sha256}")));
    };
    let robot: RobotId = match reader {
        Uploader::Cloud => return Ok(first),
        Uploader::Robot(robot) => robot,
    };
    if let Some(own) = refs.iter().find(|r| r.robot_id == Some(robot.0)) {
        return Ok(own.clone());
    }
    let shared = refs
        .iter()
        .find(|r| r.robot_id.is_none() && ArtifactKind::try_from(r.kind).is_ok_and(is_shared_kind));
    if let Some(shared) = shared {
        return Ok(shared.clone());
    }
    if store.is_input_of_lease(robot, sha256, now_ms()).await? {
        return Ok(first);
    }
    Err(Error::PermissionDenied(format!(
        "artifact {sha256} belongs to another robot"
    )))
}
