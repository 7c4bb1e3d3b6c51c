//! Proto ↔ domain conversions, in one place.

use parl_proto::v1 as pb;

use crate::error::{Error, Result};
use crate::round::{LeasedWork, RoundView, Stage};
use crate::store::{ArtifactRow, EnrollmentKeyRow, RobotRow};

/// A stored robot as `Robot`.
pub fn robot(row: &RobotRow) -> pb::Robot {
    pb::Robot {
        client_id: row.id as u64,
        name: row.name.clone(),
        created_at: row.created_at,
        revoked_at: row.revoked_at.unwrap_or(0),
        enrollment_key_id: row.enrollment_key_id.unwrap_or(0) as u64,
    }
}

/// A stored enrollment key as `EnrollmentKey` (never the key).
pub fn enrollment_key(row: &EnrollmentKeyRow) -> pb::EnrollmentKey {
    pb::EnrollmentKey {
        id: row.id as u64,
        label: row.label.clone(),
        max_uses: row.max_uses as u32,
        uses: row.uses as u32,
        expires_at: row.expires_at.unwrap_or(0),
        revoked_at: row.revoked_at.unwrap_or(0),
        created_at: row.created_at,
    }
}

/// A stored reference as `ArtifactInfo`.
pub fn artifact_info(row: &ArtifactRow) -> pb::ArtifactInfo {
    pb::ArtifactInfo {
        sha256: row.sha256.clone(),
        kind: row.kind,
        size: row.size,
        round_id: row.round_id as u64,
        owner_client_id: row.robot_id.unwrap_or(0) as u64,
        created_at: row.created_at,
    }
}

/// A round as `Round`; `with_history` includes its transitions.
pub fn round(view: &RoundView, with_history: bool) -> pb::Round {
    pb::Round {
        id: view.row.id as u64,
        config: Some(view.config.to_proto()),
        stage: view.stage.to_proto() as i32,
        participants: view.participants.iter().map(|&p| p as u64).collect(),
        failure_reason: view.row.failure_reason.clone(),
        created_at: view.row.created_at,
        updated_at: view.row.updated_at,
        history: if with_history {
            view.history
                .iter()
                .map(|t| pb::RoundTransition {
                    from: t.from_stage,
                    to: t.to_stage,
                    reason: t.reason.clone(),
                    at: t.at,
                })
                .collect()
        } else {
            Vec::new()
        },
    }
}

/// A work item as `WorkItem`.
pub fn work_item(work: &LeasedWork) -> pb::WorkItem {
    let row = &work.row;
    let state = match row.state.as_str() {
        "pending" => pb::WorkState::Pending,
        "leased" => pb::WorkState::Leased,
        "done" => pb::WorkState::Done,
        "failed" => pb::WorkState::Failed,
        _ => pb::WorkState::Unspecified,
    };
    pb::WorkItem {
        id: row.id as u64,
        round_id: row.round_id as u64,
        kind: row.kind,
        sub_round: row.sub_round as u32,
        inputs: work.inputs.clone(),
        params_json: row.params_json.clone(),
        lease_expires_at_ms: if state == pb::WorkState::Leased {
            row.lease_expires_at.unwrap_or(0)
        } else {
            0
        },
        attempt: row.attempts as u32,
        state: state as i32,
        client_id: row.robot_id.unwrap_or(0) as u64,
    }
}

/// A request's round stage.
pub fn stage(value: i32) -> Result<Stage> {
    pb::RoundStage::try_from(value)
        .ok()
        .and_then(Stage::from_proto)
        .ok_or_else(|| Error::InvalidArgument(format!("unknown round stage {value}")))
}

/// A request's artifact kind; `allow_unspecified` for filters.
pub fn artifact_kind(value: i32, allow_unspecified: bool) -> Result<pb::ArtifactKind> {
    match pb::ArtifactKind::try_from(value) {
        Ok(pb::ArtifactKind::Unspecified) if !allow_unspecified => Err(Error::InvalidArgument(
            "artifact kind is unspecified".into(),
        )),
        Ok(kind) => Ok(kind),
        Err(_) => Err(Error::InvalidArgument(format!(
            "unknown artifact kind {value}"
        ))),
    }
}

/// A request's id field (u64 on the wire, i64 in SQLite).
pub fn id(value: u64, what: &str) -> Result<i64> {
    i64::try_from(value)
        .map_err(|_| Error::InvalidArgument(format!("{what} {value} is out of range")))
}
