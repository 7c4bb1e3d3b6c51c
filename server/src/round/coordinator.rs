//! The round coordinator: it owns the loop. A task wakes when work changes (`ServerState::work_changed`)
//! and on a periodic tick (leases expire without anyone calling), looks at
//! every live round and does what its stage needs next (docs/round.md,
//! "Stages"). Rounds are handled one after another, so at most one cloud
//! step runs at a time; the heavy ones run on blocking threads.
//!
//! A stage's step acts only once its inputs are complete (every robot item
//! of the stage done, the artifacts it reads stored). A round an operator
//! pushed past a stage whose work never finished simply waits: the
//! coordinator fails a round only when a robot item failed or a robot's
//! inputs cannot be used.

use std::time::Duration;

use parl_proto::v1::ArtifactKind;
use tokio::task::JoinHandle;

use super::lifecycle::{
    RoundView, advance_round_with_work, check_advance, move_round, published_input, round_view,
};
use super::quality::QualityScores;
use super::stage::Stage;
use super::steps::inputs::{robot_uploads, shas_of, stored_json};
use super::steps::paint::ensure_painted;
use super::steps::policy::{ensure_assisted_policy, ensure_label_set};
use super::steps::semantic::ensure_augmented_maps;
use super::steps::{Cancel, CloudError, CloudResult, encoder};
use super::strategy::{fine_tune_work, label_tasks, stage_work};
use crate::domain::{WorkKind, WorkState};
use crate::error::{Error, Result};
use crate::state::ServerState;
use crate::store::{NewWorkItem, WorkRow};

/// Moves a round to `to` for an operator if legal, queueing the new stage's
/// robot work (from the [strategy](super::strategy)). Sub-round 0 reads the
/// round's initial encoder, so with cloud steps on, entering
/// GENERATOR_TRAINING first makes sure it exists (built and published here
/// when no encoder was published for the round).
pub async fn advance_round(
    state: &ServerState,
    round_id: i64,
    to: Stage,
    reason: &str,
) -> Result<RoundView> {
    let view = check_advance(state, round_id, to, reason).await?;
    let shared_input = if to == Stage::GeneratorTraining && state.config.cloud_steps {
        Some(
            encoder::ensure_initial_encoder(state, round_id, &view.config)
                .await
                .map_err(|e| match e {
                    CloudError::Store(e) => e,
                    other => Error::FailedPrecondition(format!(
                        "round {round_id}: no initial encoder: {other}"
                    )),
                })?,
        )
    } else {
        published_input(state, round_id, to).await?
    };
    let work = stage_work(
        to,
        &view.config,
        &view.participants,
        shared_input.as_deref(),
    );
    move_round(state, &view, to, reason, &work).await
}

/// How often every live round is looked at without a wake-up: bounds how
/// late an expired lease is noticed.
const TICK: Duration = Duration::from_millis(500);

/// Starts the coordinator; it returns once the server's shutdown signal is
/// seen, after the step in progress stopped at its next cancellation point.
pub fn spawn_coordinator(state: ServerState) -> JoinHandle<()> {
    tokio::spawn(run(state))
}

async fn run(state: ServerState) {
    let cancel = Cancel::new();
    let mut shutdown = state.shutdown.clone();
    tracing::info!("round coordinator started");
    while !*shutdown.borrow() {
        // Registered before scanning, so a change during the scan wakes
        // the wait that follows it.
        let changed = state.work_changed.notified();
        tokio::pin!(changed);
        changed.as_mut().enable();
        let pass = scan(&state, &cancel);
        tokio::pin!(pass);
        let acted = tokio::select! {
            acted = &mut pass => acted,
            _ = shutdown.changed() => {
                cancel.cancel();
                pass.await;
                break;
            }
        };
        if acted {
            continue;
        }
        tokio::select! {
            () = &mut changed => {}
            () = tokio::time::sleep(TICK) => {}
            _ = shutdown.changed() => break,
        }
    }
    tracing::info!("round coordinator stopped");
}

/// One pass over every live round; true when any round changed.
async fn scan(state: &ServerState, cancel: &Cancel) -> bool {
    let rounds = match state.store.live_rounds().await {
        Ok(rounds) => rounds,
        Err(error) => {
            tracing::warn!(%error, "coordinator: listing rounds");
            return false;
        }
    };
    if rounds.is_empty() {
        return false;
    }
    if let Err(error) = state.store.fail_exhausted_leases().await {
        tracing::warn!(%error, "coordinator: failing exhausted leases");
        return false;
    }
    let mut acted = false;
    for round_id in rounds {
        match step(state, round_id, cancel).await {
            Ok(changed) => acted |= changed,
            Err(CloudError::Cancelled) => return false,
            Err(error) if error.is_permanent() => {
                acted |= fail_round(state, round_id, &error.to_string()).await;
            }
            Err(error) => {
                tracing::warn!(round = round_id, %error, "cloud step failed; retrying on the next tick");
            }
        }
    }
    acted
}

async fn fail_round(state: &ServerState, round_id: i64, why: &str) -> bool {
    let stage = match round_view(state, round_id).await {
        Ok(view) => view.stage,
        Err(error) => {
            tracing::warn!(round = round_id, %error, "coordinator: reading round to fail it");
            return false;
        }
    };
    let reason = format!("{}: {why}", stage.name());
    tracing::warn!(round = round_id, reason, "round failed");
    match advance_round_with_work(state, round_id, stage, Stage::Failed, &reason, &[]).await {
        Ok(moved) => moved,
        Err(error) => {
            tracing::warn!(round = round_id, %error, "coordinator: failing round");
            false
        }
    }
}

/// The first failed robot item that fails the round (any kind but LABEL: a
/// map simply has fewer labellers).
fn failed_item(work: &[WorkRow]) -> Option<String> {
    work.iter()
        .find(|w| w.state == WorkState::Failed && w.kind != WorkKind::Label)
        .map(|w| {
            format!(
                "work item {} ({}, robot {}) failed: {}",
                w.id,
                w.kind.name(),
                w.lease_owner.or(w.robot_id).unwrap_or(0),
                w.failure_reason
            )
        })
}

/// Items of `kind`, and whether there is at least one and all are done.
fn all_done(work: &[WorkRow], kind: WorkKind) -> bool {
    let mut items = work.iter().filter(|w| w.kind == kind).peekable();
    items.peek().is_some() && items.all(|w| w.state == WorkState::Done)
}

/// Does the next thing a round's stage needs; true when the round changed.
async fn step(state: &ServerState, round_id: i64, cancel: &Cancel) -> CloudResult<bool> {
    let view = round_view(state, round_id).await?;
    let overdue = state
        .store
        .fail_overdue_work(round_id, view.config.robot_timeout_ms())
        .await?;
    if overdue > 0 {
        tracing::warn!(
            round = round_id,
            items = overdue,
            robot_timeout_s = view.config.robot_timeout_s,
            "work items unanswered past robot_timeout_s failed"
        );
    }
    let work = state.store.round_work(round_id).await?;
    if let Some(reason) = failed_item(&work) {
        return Ok(fail_round(state, round_id, &reason).await);
    }
    match view.stage {
        Stage::GeneratorTraining => encoder::after_sub_round(state, &view, &work).await,
        Stage::Uploads => {
            if !all_done(&work, WorkKind::UploadArtifacts) {
                return Ok(false);
            }
            advance(state, &view, Stage::Augmenting, "every robot uploaded", &[]).await
        }
        Stage::Augmenting => augmenting(state, &view, &work, cancel).await,
        Stage::Labelling => labelling(state, &view, &work).await,
        Stage::PolicyTraining => policy_training(state, &view, &work, cancel).await,
        Stage::FineTuning => {
            if !all_done(&work, WorkKind::FineTune) {
                return Ok(false);
            }
            advance(
                state,
                &view,
                Stage::Closed,
                "every robot fine-tuned and reported",
                &[],
            )
            .await
        }
        Stage::Open | Stage::Closed | Stage::Failed => Ok(false),
    }
}

async fn advance(
    state: &ServerState,
    view: &RoundView,
    to: Stage,
    reason: &str,
    work: &[NewWorkItem],
) -> CloudResult<bool> {
    Ok(advance_round_with_work(state, view.row.id, view.stage, to, reason, work).await?)
}

/// Semantic augmentation, painting and filter, then LABELLING with the
/// label tasks; each part skipped when its outputs are already stored.
async fn augmenting(
    state: &ServerState,
    view: &RoundView,
    work: &[WorkRow],
    cancel: &Cancel,
) -> CloudResult<bool> {
    if !all_done(work, WorkKind::UploadArtifacts) {
        return Ok(false);
    }
    let round_id = view.row.id;
    let uploads = robot_uploads(&state.store, round_id, work).await?;
    let upload_item = work
        .iter()
        .find(|w| w.kind == WorkKind::UploadArtifacts)
        .ok_or_else(|| CloudError::Task("no UPLOAD_ARTIFACTS item".into()))?;
    let encoder = shas_of(&upload_item.inputs_json, "inputs")?
        .into_iter()
        .next()
        .ok_or_else(|| {
            CloudError::Input("the UPLOAD_ARTIFACTS items name no shared encoder".into())
        })?;
    let maps = ensure_augmented_maps(state, round_id, &view.config, &uploads, cancel).await?;
    let scores = ensure_painted(
        state,
        round_id,
        &view.config,
        &uploads,
        &maps.map_set,
        &encoder,
        cancel,
    )
    .await?;
    let without_style: Vec<i64> = uploads
        .iter()
        .filter(|u| u.style.is_none())
        .map(|u| u.robot)
        .collect();
    let tasks = label_tasks(&view.config, &scores, &without_style);
    advance(
        state,
        view,
        Stage::Labelling,
        &format!(
            "{} augmented maps painted in {} styles",
            scores.styles.first().map_or(0, |s| s.scores.len()),
            scores.styles.len()
        ),
        &tasks,
    )
    .await
}

/// The round's stored QUALITY_SCORES, if the cloud made them.
async fn stored_scores(state: &ServerState, round_id: i64) -> CloudResult<Option<QualityScores>> {
    stored_json(
        &state.store,
        round_id,
        ArtifactKind::QualityScores,
        "QUALITY_SCORES",
    )
    .await
}

/// Reassigns unanswered LABEL items; once every one is done or failed,
/// moves to POLICY_TRAINING.
async fn labelling(state: &ServerState, view: &RoundView, work: &[WorkRow]) -> CloudResult<bool> {
    let round_id = view.row.id;
    let released = state
        .store
        .release_unanswered(round_id, WorkKind::Label)
        .await?;
    if released > 0 {
        tracing::info!(
            round = round_id,
            released,
            "unanswered LABEL items offered to every participant"
        );
        state.work_changed.notify_waiters();
    }
    let finished = {
        let mut labels = work.iter().filter(|w| w.kind == WorkKind::Label).peekable();
        labels.peek().is_some()
            && labels.all(|w| matches!(w.state, WorkState::Done | WorkState::Failed))
    };
    if !finished {
        return Ok(false);
    }
    if stored_scores(state, round_id).await?.is_none() {
        // Labelling tasks an operator queued by hand, without the cloud's
        // augmentation: nothing to aggregate them against.
        return Ok(false);
    }
    let answered = work
        .iter()
        .filter(|w| w.kind == WorkKind::Label && w.state == WorkState::Done)
        .count();
    advance(
        state,
        view,
        Stage::PolicyTraining,
        &format!("{answered} labelling tasks answered"),
        &[],
    )
    .await
}

/// Aggregation and assisted policy, then FINE_TUNING with it as input.
async fn policy_training(
    state: &ServerState,
    view: &RoundView,
    work: &[WorkRow],
    cancel: &Cancel,
) -> CloudResult<bool> {
    let round_id = view.row.id;
    let Some(scores) = stored_scores(state, round_id).await? else {
        return Ok(false);
    };
    let labels = ensure_label_set(state, round_id, &view.config, work, &scores).await?;
    let policy =
        ensure_assisted_policy(state, round_id, &view.config, &scores, &labels, cancel).await?;
    let work = fine_tune_work(&view.config, &view.participants, &policy, &scores, &labels);
    advance(
        state,
        view,
        Stage::FineTuning,
        &format!("assisted policy trained on {} labelled maps", labels.kept),
        &work,
    )
    .await
}
