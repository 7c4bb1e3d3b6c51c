//! Proto ↔ domain conversions, in one place.

use parl_dat::fedavg::Aggregator;
use parl_proto::v1 as pb;

use crate::domain::{LabelWeighting, MAX_ROUND_PIXELS, RoundConfig};
use crate::domain::{Stage, WorkKind, WorkState};
use crate::error::{Error, Result};
use crate::round::{LeasedWork, RoundView};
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
        config: Some(round_config_proto(&view.config)),
        stage: stage_proto(view.stage).into(),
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
    let state = match row.state {
        WorkState::Pending => pb::WorkState::Pending,
        WorkState::Leased => pb::WorkState::Leased,
        WorkState::Done => pb::WorkState::Done,
        WorkState::Failed => pb::WorkState::Failed,
    };
    pb::WorkItem {
        id: row.id as u64,
        round_id: row.round_id as u64,
        kind: work_kind_proto(row.kind).into(),
        sub_round: row.sub_round as u32,
        inputs: work.inputs.clone(),
        params_json: row.params_json.clone(),
        lease_expires_at_ms: if state == pb::WorkState::Leased {
            row.lease_expires_at.unwrap_or(0)
        } else {
            0
        },
        attempt: row.attempts as u32,
        state: state.into(),
        client_id: row.robot_id.unwrap_or(0) as u64,
    }
}

/// A stage as `RoundStage`.
pub fn stage_proto(stage: Stage) -> pb::RoundStage {
    match stage {
        Stage::Open => pb::RoundStage::Open,
        Stage::GeneratorTraining => pb::RoundStage::GeneratorTraining,
        Stage::Uploads => pb::RoundStage::Uploads,
        Stage::Augmenting => pb::RoundStage::Augmenting,
        Stage::Labelling => pb::RoundStage::Labelling,
        Stage::PolicyTraining => pb::RoundStage::PolicyTraining,
        Stage::FineTuning => pb::RoundStage::FineTuning,
        Stage::Closed => pb::RoundStage::Closed,
        Stage::Failed => pb::RoundStage::Failed,
    }
}

/// A request's round stage; UNSPECIFIED has none.
pub fn stage(value: i32) -> Result<Stage> {
    let stage = match pb::RoundStage::try_from(value) {
        Ok(pb::RoundStage::Open) => Stage::Open,
        Ok(pb::RoundStage::GeneratorTraining) => Stage::GeneratorTraining,
        Ok(pb::RoundStage::Uploads) => Stage::Uploads,
        Ok(pb::RoundStage::Augmenting) => Stage::Augmenting,
        Ok(pb::RoundStage::Labelling) => Stage::Labelling,
        Ok(pb::RoundStage::PolicyTraining) => Stage::PolicyTraining,
        Ok(pb::RoundStage::FineTuning) => Stage::FineTuning,
        Ok(pb::RoundStage::Closed) => Stage::Closed,
        Ok(pb::RoundStage::Failed) => Stage::Failed,
        Ok(pb::RoundStage::Unspecified) | Err(_) => {
            return Err(Error::InvalidArgument(format!(
                "unknown round stage {value}"
            )));
        }
    };
    Ok(stage)
}

/// A work kind as `WorkKind`.
pub fn work_kind_proto(kind: WorkKind) -> pb::WorkKind {
    match kind {
        WorkKind::TrainGenerator => pb::WorkKind::TrainGenerator,
        WorkKind::UploadArtifacts => pb::WorkKind::UploadArtifacts,
        WorkKind::Label => pb::WorkKind::Label,
        WorkKind::FineTune => pb::WorkKind::FineTune,
    }
}

/// A request's work kind.
pub fn work_kind(value: i32) -> Result<WorkKind> {
    match pb::WorkKind::try_from(value) {
        Ok(pb::WorkKind::TrainGenerator) => Ok(WorkKind::TrainGenerator),
        Ok(pb::WorkKind::UploadArtifacts) => Ok(WorkKind::UploadArtifacts),
        Ok(pb::WorkKind::Label) => Ok(WorkKind::Label),
        Ok(pb::WorkKind::FineTune) => Ok(WorkKind::FineTune),
        Ok(pb::WorkKind::Unspecified) => {
            Err(Error::InvalidArgument("work kind is unspecified".into()))
        }
        Err(_) => Err(Error::InvalidArgument(format!("unknown work kind {value}"))),
    }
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

fn or<T: PartialEq + Default>(value: T, default: T) -> T {
    if value == T::default() {
        default
    } else {
        value
    }
}

/// A request's round config with zero fields replaced by defaults;
/// out-of-range values are refused.
pub fn round_config(config: &pb::RoundConfig) -> std::result::Result<RoundConfig, String> {
    let d = RoundConfig::default();
    let config = RoundConfig {
        generator_sub_rounds: or(config.generator_sub_rounds, d.generator_sub_rounds),
        generator_local_epochs: or(config.generator_local_epochs, d.generator_local_epochs),
        instances_per_map: or(config.instances_per_map, d.instances_per_map),
        filter_threshold: or(config.filter_threshold, d.filter_threshold),
        aggregation_bound: or(config.aggregation_bound, d.aggregation_bound),
        lease_seconds: or(config.lease_seconds, d.lease_seconds),
        model_preset: or(config.model_preset.clone(), d.model_preset),
        policy_preset: config.policy_preset.clone(),
        image_height: or(config.image_height, d.image_height),
        image_width: or(config.image_width, d.image_width),
        min_robots: or(config.min_robots, d.min_robots),
        fine_tune_epochs: or(config.fine_tune_epochs, d.fine_tune_epochs),
        max_attempts: or(config.max_attempts, d.max_attempts),
        augment_maps_per_robot: or(config.augment_maps_per_robot, d.augment_maps_per_robot),
        label_task_frames: or(config.label_task_frames, d.label_task_frames),
        assisted_policy_epochs: or(config.assisted_policy_epochs, d.assisted_policy_epochs),
        min_labellers: or(config.min_labellers, d.min_labellers),
        label_weighting: label_weighting(config.label_weighting)?,
        encoder_aggregator: encoder_aggregator(config.encoder_aggregator)?,
        robot_timeout_s: or(config.robot_timeout_s, d.robot_timeout_s),
    };
    if config.encoder_aggregator == Aggregator::TrimmedMean && config.min_robots < 3 {
        return Err(format!(
            "encoder_aggregator TRIMMED_MEAN drops the highest and lowest update: it needs min_robots >= 3, not {}",
            config.min_robots
        ));
    }
    if !(0.0..=1.0).contains(&config.filter_threshold) {
        return Err(format!(
            "filter_threshold {} is outside [0, 1]",
            config.filter_threshold
        ));
    }
    if !(config.aggregation_bound > 0.0 && config.aggregation_bound <= 1.0) {
        return Err(format!(
            "aggregation_bound {} is outside (0, 1]",
            config.aggregation_bound
        ));
    }
    // Instantiating the round's networks to learn their tensors allocates
    // their weights, whose size grows with the resolution: bounded here so
    // a config cannot exhaust the server's memory.
    if u64::from(config.image_height) * u64::from(config.image_width) > MAX_ROUND_PIXELS {
        return Err(format!(
            "resolution {}x{} exceeds {MAX_ROUND_PIXELS} pixels",
            config.image_height, config.image_width
        ));
    }
    if !config.image_height.is_multiple_of(16) || !config.image_width.is_multiple_of(16) {
        return Err(format!(
            "resolution {}x{} must be a multiple of 16 in both dimensions (generator down-sampling)",
            config.image_height, config.image_width
        ));
    }
    Ok(config)
}

/// A round config as `RoundConfig`.
pub fn round_config_proto(config: &RoundConfig) -> pb::RoundConfig {
    pb::RoundConfig {
        generator_sub_rounds: config.generator_sub_rounds,
        generator_local_epochs: config.generator_local_epochs,
        instances_per_map: config.instances_per_map,
        filter_threshold: config.filter_threshold,
        aggregation_bound: config.aggregation_bound,
        lease_seconds: config.lease_seconds,
        model_preset: config.model_preset.clone(),
        policy_preset: config.policy_preset.clone(),
        image_height: config.image_height,
        image_width: config.image_width,
        min_robots: config.min_robots,
        fine_tune_epochs: config.fine_tune_epochs,
        max_attempts: config.max_attempts,
        augment_maps_per_robot: config.augment_maps_per_robot,
        label_task_frames: config.label_task_frames,
        assisted_policy_epochs: config.assisted_policy_epochs,
        min_labellers: config.min_labellers,
        label_weighting: label_weighting_proto(config.label_weighting) as i32,
        encoder_aggregator: match config.encoder_aggregator {
            Aggregator::Mean => pb::EncoderAggregator::Mean,
            Aggregator::Median => pb::EncoderAggregator::Median,
            Aggregator::TrimmedMean => pb::EncoderAggregator::TrimmedMean,
        } as i32,
        robot_timeout_s: config.robot_timeout_s,
    }
}

/// A request's encoder aggregator; unspecified is the default.
fn encoder_aggregator(value: i32) -> std::result::Result<Aggregator, String> {
    match pb::EncoderAggregator::try_from(value) {
        Ok(pb::EncoderAggregator::Unspecified) => Ok(Aggregator::default()),
        Ok(pb::EncoderAggregator::Mean) => Ok(Aggregator::Mean),
        Ok(pb::EncoderAggregator::Median) => Ok(Aggregator::Median),
        Ok(pb::EncoderAggregator::TrimmedMean) => Ok(Aggregator::TrimmedMean),
        Err(_) => Err(format!(
            "encoder_aggregator {value} is not an EncoderAggregator"
        )),
    }
}

/// A label weighting as `parl.v1.LabelWeighting`.
pub fn label_weighting_proto(weighting: LabelWeighting) -> pb::LabelWeighting {
    match weighting {
        LabelWeighting::Experience => pb::LabelWeighting::Experience,
        LabelWeighting::Equal => pb::LabelWeighting::Equal,
    }
}

/// A request's label weighting; unspecified is the default.
fn label_weighting(value: i32) -> std::result::Result<LabelWeighting, String> {
    match pb::LabelWeighting::try_from(value) {
        Ok(pb::LabelWeighting::Unspecified) => Ok(LabelWeighting::default()),
        Ok(pb::LabelWeighting::Experience) => Ok(LabelWeighting::Experience),
        Ok(pb::LabelWeighting::Equal) => Ok(LabelWeighting::Equal),
        Err(_) => Err(format!("label_weighting {value} is not a LabelWeighting")),
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_fields_take_defaults_and_bad_values_are_refused() {
        let config = round_config(&pb::RoundConfig {
            lease_seconds: 7,
            ..Default::default()
        })
        .expect("ok");
        assert_eq!(config.lease_seconds, 7);
        assert_eq!(config.generator_sub_rounds, 3);
        assert_eq!(config.robot_timeout_s, 3600);
        assert_eq!(round_config_proto(&config).robot_timeout_s, 3600);
        assert_eq!(config.label_weighting, LabelWeighting::Experience);
        assert_eq!(config.encoder_aggregator, Aggregator::Mean);
        let robust = round_config(&pb::RoundConfig {
            min_robots: 3,
            label_weighting: pb::LabelWeighting::Equal as i32,
            encoder_aggregator: pb::EncoderAggregator::TrimmedMean as i32,
            ..Default::default()
        })
        .expect("ok");
        assert_eq!(robust.label_weighting, LabelWeighting::Equal);
        assert_eq!(robust.encoder_aggregator, Aggregator::TrimmedMean);
        let back = round_config_proto(&robust);
        assert_eq!(round_config(&back).expect("round trip"), robust);
        for bad in [
            pb::RoundConfig {
                label_weighting: 7,
                ..Default::default()
            },
            pb::RoundConfig {
                encoder_aggregator: 9,
                ..Default::default()
            },
            pb::RoundConfig {
                min_robots: 2,
                encoder_aggregator: pb::EncoderAggregator::TrimmedMean as i32,
                ..Default::default()
            },
        ] {
            assert!(round_config(&bad).is_err(), "{bad:?}");
        }
        assert!(
            round_config(&pb::RoundConfig {
                filter_threshold: 2.0,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            round_config(&pb::RoundConfig {
                image_height: 50,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            round_config(&pb::RoundConfig {
                image_height: 1 << 30,
                image_width: 1 << 30,
                ..Default::default()
            })
            .is_err()
        );
    }
}
