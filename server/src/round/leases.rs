//! Leasing work items to robots and taking their results.

use super::lifecycle::round_view;
use crate::domain::{RobotId, WorkKind, WorkState};
use crate::error::{Error, Result};
use crate::state::ServerState;
use crate::store::{NewWorkItem, Uploader, WorkRow};

/// A work item with its parsed inputs.
#[derive(Debug, Clone)]
pub struct LeasedWork {
    /// The row.
    pub row: WorkRow,
    /// Input artifacts.
    pub inputs: Vec<String>,
}

impl LeasedWork {
    fn from_row(row: WorkRow) -> Result<Self> {
        let inputs: Vec<String> = serde_json::from_str(&row.inputs_json)
            .map_err(|e| Error::Internal(format!("work item {} inputs: {e}", row.id)))?;
        Ok(Self { row, inputs })
    }
}

/// Leases the robot's next work item, if any. `round_id` 0 = any round.
pub async fn lease_work(
    state: &ServerState,
    robot: RobotId,
    round_id: i64,
) -> Result<Option<LeasedWork>> {
    if !state.store.has_offerable_work(robot, round_id).await? {
        return Ok(None);
    }
    let row = state.store.lease_next_work(robot, round_id).await?;
    if let Some(row) = &row {
        tracing::info!(
            work = row.id,
            robot = robot.0,
            attempt = row.attempts,
            "work leased"
        );
    }
    row.map(LeasedWork::from_row).transpose()
}

async fn held_work(state: &ServerState, robot: RobotId, work_id: i64) -> Result<LeasedWork> {
    let row = state
        .store
        .get_work(work_id)
        .await?
        .ok_or_else(|| Error::NotFound(format!("work item {work_id}")))?;
    if row.state != WorkState::Leased || row.lease_owner != Some(robot.0) {
        return Err(Error::FailedPrecondition(format!(
            "work item {work_id} is {} and not leased to you",
            row.state.as_str()
        )));
    }
    LeasedWork::from_row(row)
}

fn lost_lease(work_id: i64) -> Error {
    Error::FailedPrecondition(format!(
        "work item {work_id}: lease lost (expired and taken, or finished)"
    ))
}

/// Completes an item the robot holds; every output must be a committed
/// artifact the robot uploaded to the item's round (an upload outside a
/// round, id 0, was checked against no round's tensors).
pub async fn complete_work(
    state: &ServerState,
    robot: RobotId,
    work_id: i64,
    outputs: &[String],
    result_json: &str,
) -> Result<LeasedWork> {
    let round_id = held_work(state, robot, work_id).await?.row.round_id;
    let result_json = if result_json.trim().is_empty() {
        "{}"
    } else {
        result_json
    };
    let result: serde_json::Value = serde_json::from_str(result_json)
        .map_err(|e| Error::InvalidArgument(format!("result_json: {e}")))?;
    if !result.is_object() {
        return Err(Error::InvalidArgument(
            "result_json must be a JSON object".into(),
        ));
    }
    for sha in outputs {
        crate::artifacts::check_sha256(sha)?;
        let refs = state.store.artifact_refs(sha).await?;
        if !refs
            .iter()
            .any(|r| r.robot_id == Some(robot.0) && r.round_id == round_id)
        {
            return Err(Error::InvalidArgument(format!(
                "output {sha} is not an artifact you uploaded to round {round_id}"
            )));
        }
    }
    let outputs_json =
        serde_json::to_string(outputs).map_err(|e| Error::Internal(e.to_string()))?;
    if !state
        .store
        .complete_work(robot, work_id, &outputs_json, result_json)
        .await?
    {
        return Err(lost_lease(work_id));
    }
    tracing::info!(work = work_id, robot = robot.0, "work completed");
    // The coordinator may now have a stage's inputs complete.
    state.work_changed.notify_waiters();
    reload(state, work_id).await
}

/// Gives an item back.
pub async fn fail_work(
    state: &ServerState,
    robot: RobotId,
    work_id: i64,
    reason: &str,
    permanent: bool,
) -> Result<LeasedWork> {
    held_work(state, robot, work_id).await?;
    if !state
        .store
        .fail_work(robot, work_id, reason, permanent)
        .await?
    {
        return Err(lost_lease(work_id));
    }
    tracing::info!(
        work = work_id,
        robot = robot.0,
        permanent,
        reason,
        "work given back"
    );
    state.work_changed.notify_waiters();
    reload(state, work_id).await
}

/// Stores the answers of a LABEL item the robot holds and completes it.
/// Needs `params_json` `{"frames": N}` on the item; each frame index < N at
/// most once; torques finite in [0, 1].
pub async fn submit_labels(
    state: &ServerState,
    robot: RobotId,
    work_id: i64,
    labels: &[(u32, f32)],
) -> Result<LeasedWork> {
    let work = held_work(state, robot, work_id).await?;
    if work.row.kind != WorkKind::Label {
        return Err(Error::FailedPrecondition(format!(
            "work item {work_id} is not a labelling task"
        )));
    }
    let image_set = work
        .inputs
        .first()
        .cloned()
        .ok_or_else(|| Error::Internal(format!("labelling task {work_id} has no image set")))?;
    let frames = label_frames(&work.row)?;
    // Sized by what the robot sent (bounded per request), not by the task's
    // frame count.
    let mut seen = std::collections::HashSet::with_capacity(labels.len());
    for &(frame, torque) in labels {
        if frame >= frames {
            return Err(Error::InvalidArgument(format!(
                "frame_index {frame}: the task has {frames} frames"
            )));
        }
        if !seen.insert(frame) {
            return Err(Error::InvalidArgument(format!(
                "frame_index {frame} labelled twice"
            )));
        }
        if !(torque.is_finite() && (0.0..=1.0).contains(&torque)) {
            return Err(Error::InvalidArgument(format!(
                "frame_index {frame}: torque {torque} is outside [0, 1]"
            )));
        }
    }
    if !state
        .store
        .submit_labels(robot, &work.row, &image_set, labels)
        .await?
    {
        return Err(lost_lease(work_id));
    }
    tracing::info!(
        work = work_id,
        robot = robot.0,
        labels = labels.len(),
        "labels stored"
    );
    state.work_changed.notify_waiters();
    reload(state, work_id).await
}

fn label_frames(row: &WorkRow) -> Result<u32> {
    let params: serde_json::Value = serde_json::from_str(&row.params_json)
        .map_err(|e| Error::Internal(format!("work item {} params: {e}", row.id)))?;
    params
        .get("frames")
        .and_then(serde_json::Value::as_u64)
        .and_then(|n| u32::try_from(n).ok())
        .ok_or_else(|| Error::Internal(format!("labelling task {} has no frame count", row.id)))
}

async fn reload(state: &ServerState, work_id: i64) -> Result<LeasedWork> {
    let row = state
        .store
        .get_work(work_id)
        .await?
        .ok_or_else(|| Error::Internal(format!("work item {work_id} vanished")))?;
    LeasedWork::from_row(row)
}

/// Queues an item by hand (operator). The round must be live, inputs
/// committed, a robot addressee a participant, a LABEL item needs one input
/// (its image set) and `{"frames": N}`.
pub async fn create_work_item(
    state: &ServerState,
    round_id: i64,
    mut item: NewWorkItem,
) -> Result<LeasedWork> {
    let view = round_view(state, round_id).await?;
    if view.stage.is_terminal() {
        return Err(Error::FailedPrecondition(format!(
            "round {round_id} is over"
        )));
    }
    if let Some(robot) = item.robot_id
        && !view.participants.contains(&robot)
    {
        return Err(Error::FailedPrecondition(format!(
            "robot {robot} has not joined round {round_id}"
        )));
    }
    for sha in &item.inputs {
        crate::artifacts::check_sha256(sha)?;
        crate::artifacts::readable_ref(&state.store, Uploader::Cloud, sha).await?;
    }
    let params: serde_json::Value = serde_json::from_str(if item.params_json.trim().is_empty() {
        "{}"
    } else {
        &item.params_json
    })
    .map_err(|e| Error::InvalidArgument(format!("params_json: {e}")))?;
    if !params.is_object() {
        return Err(Error::InvalidArgument(
            "params_json must be a JSON object".into(),
        ));
    }
    item.params_json = params.to_string();
    item.stage = item.kind.stage();
    if item.kind == WorkKind::Label
        && (item.inputs.len() != 1
            || params
                .get("frames")
                .and_then(serde_json::Value::as_u64)
                .is_none())
    {
        return Err(Error::InvalidArgument(
            "a LABEL item needs exactly one input (its image set) and {\"frames\": N}".into(),
        ));
    }
    item.max_attempts = view.config.max_attempts;
    item.lease_ms = view.config.lease_ms();
    let row = state.store.insert_work_item(round_id, &item).await?;
    state.work_changed.notify_waiters();
    LeasedWork::from_row(row)
}
