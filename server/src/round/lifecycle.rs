//! Starting, joining and moving rounds.

use parl_proto::v1::ArtifactKind;

use super::stage::{Stage, check_transition};
use crate::domain::RobotId;
use crate::domain::RoundConfig;
use crate::error::{Error, Result};
use crate::state::ServerState;
use crate::store::{NewWorkItem, RoundRow, TransitionRow};

/// A round with its config parsed, participants and history.
#[derive(Debug, Clone)]
pub struct RoundView {
    /// The row.
    pub row: RoundRow,
    /// Its stage.
    pub stage: Stage,
    /// Its config.
    pub config: RoundConfig,
    /// Robots that joined.
    pub participants: Vec<i64>,
    /// Transitions, oldest first.
    pub history: Vec<TransitionRow>,
}

/// Loads a round; NOT_FOUND when it does not exist.
pub async fn round_view(state: &ServerState, round_id: i64) -> Result<RoundView> {
    let participants = state.store.round_participants(round_id).await?;
    load_view(state, round_id, participants).await
}

/// A round as `robot` sees it: `participants` holds only the robot, when it
/// joined, so a robot never learns its peers' ids and neither the lookup
/// nor the answer grows with the fleet.
pub async fn round_view_for(
    state: &ServerState,
    round_id: i64,
    robot: RobotId,
) -> Result<RoundView> {
    let participants = if state.store.is_participant(round_id, robot).await? {
        vec![robot.0]
    } else {
        Vec::new()
    };
    load_view(state, round_id, participants).await
}

async fn load_view(
    state: &ServerState,
    round_id: i64,
    participants: Vec<i64>,
) -> Result<RoundView> {
    let row = state
        .store
        .get_round(round_id)
        .await?
        .ok_or_else(|| Error::NotFound(format!("round {round_id}")))?;
    let stage = Stage::from_db(row.stage)
        .ok_or_else(|| Error::Internal(format!("round {round_id} has stage {}", row.stage)))?;
    let config: RoundConfig = serde_json::from_str(&row.config_json)
        .map_err(|e| Error::Internal(format!("round {round_id} config: {e}")))?;
    let history = state.store.round_history(round_id).await?;
    Ok(RoundView {
        row,
        stage,
        config,
        participants,
        history,
    })
}

/// Creates a round in OPEN.
pub async fn start_round(state: &ServerState, config: RoundConfig) -> Result<RoundView> {
    let json = serde_json::to_string(&config).map_err(|e| Error::Internal(e.to_string()))?;
    let row = state.store.insert_round(Stage::Open, &json).await?;
    tracing::info!(round = row.id, "round started");
    round_view(state, row.id).await
}

/// Adds a robot to an OPEN round (joining twice is a no-op).
pub async fn join_round(state: &ServerState, robot: RobotId, round_id: i64) -> Result<RoundView> {
    let view = round_view_for(state, round_id, robot).await?;
    if !state.store.join_round(round_id, robot, Stage::Open).await? {
        return Err(Error::FailedPrecondition(format!(
            "round {round_id} is {}, not OPEN: it can no longer be joined",
            view.stage.name()
        )));
    }
    tracing::info!(round = round_id, robot = robot.0, "robot joined round");
    round_view_for(state, round_id, robot).await
}

/// Checks that a round may be moved to `to` by an operator now: a legal
/// transition, enough robots to leave OPEN, a reason to fail it. Returns the
/// round as it is.
pub async fn check_advance(
    state: &ServerState,
    round_id: i64,
    to: Stage,
    reason: &str,
) -> Result<RoundView> {
    let view = round_view(state, round_id).await?;
    check_transition(view.stage, to)?;
    if view.stage == Stage::Open
        && to != Stage::Failed
        && (view.participants.len() as u32) < view.config.min_robots
    {
        return Err(Error::FailedPrecondition(format!(
            "round {round_id} has {} of the {} robots it needs to leave OPEN",
            view.participants.len(),
            view.config.min_robots
        )));
    }
    if to == Stage::Failed && reason.trim().is_empty() {
        return Err(Error::InvalidArgument(
            "failing a round needs a reason".into(),
        ));
    }
    Ok(view)
}

/// The published artifact the robot work of `to` reads, as stored: the
/// latest SHARED_ENCODER for generator training and uploads, the latest
/// ASSISTED_POLICY for fine-tuning, nothing for the other stages.
pub async fn published_input(
    state: &ServerState,
    round_id: i64,
    to: Stage,
) -> Result<Option<String>> {
    let shared_kind = match to {
        Stage::GeneratorTraining | Stage::Uploads => Some(ArtifactKind::SharedEncoder),
        Stage::FineTuning => Some(ArtifactKind::AssistedPolicy),
        _ => None,
    };
    Ok(match shared_kind {
        Some(kind) => state
            .store
            .latest_cloud_artifact(kind, round_id)
            .await?
            .map(|a| a.sha256),
        None => None,
    })
}

/// Moves a round an operator asked to move (checked by [`check_advance`])
/// to `to`, queueing `work`; FAILED_PRECONDITION when it moved meanwhile.
pub async fn move_round(
    state: &ServerState,
    view: &RoundView,
    to: Stage,
    reason: &str,
    work: &[NewWorkItem],
) -> Result<RoundView> {
    let round_id = view.row.id;
    let failure_reason = if to == Stage::Failed { reason } else { "" };
    let moved = state
        .store
        .transition_round(round_id, view.stage, to, reason, failure_reason, work)
        .await?;
    if !moved {
        return Err(Error::FailedPrecondition(format!(
            "round {round_id} moved concurrently; read it again"
        )));
    }
    tracing::info!(round = round_id, from = ?view.stage, to = ?to, work_items = work.len(), "round transition");
    state.work_changed.notify_waiters();
    round_view(state, round_id).await
}

/// Moves a round from `from` to `to` queueing exactly `work` (the
/// coordinator's move, after it stored the stage's outputs); false when the
/// round is no longer in `from` (moved by someone else, nothing written).
pub async fn advance_round_with_work(
    state: &ServerState,
    round_id: i64,
    from: Stage,
    to: Stage,
    reason: &str,
    work: &[NewWorkItem],
) -> Result<bool> {
    check_transition(from, to)?;
    let failure_reason = if to == Stage::Failed { reason } else { "" };
    let moved = state
        .store
        .transition_round(round_id, from, to, reason, failure_reason, work)
        .await?;
    if moved {
        tracing::info!(round = round_id, from = ?from, to = ?to, work_items = work.len(), reason, "round transition");
        state.work_changed.notify_waiters();
    }
    Ok(moved)
}
