//! Round config (defaults filled in) and the robot work a stage queues when a
//! round enters it.

use parl_proto::v1::{self as pb, WorkKind};
use serde::{Deserialize, Serialize};

use super::Stage;
use crate::store::NewWorkItem;

/// How a round runs; stored as JSON with the round. See `parl.v1.RoundConfig`
/// for each field's meaning and default.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct RoundConfig {
    /// Federated generator sub-rounds.
    pub generator_sub_rounds: u32,
    /// Local generator epochs per sub-round.
    pub generator_local_epochs: u32,
    /// Instances inserted per map, k.
    pub instances_per_map: u32,
    /// Discriminator filter threshold, [0, 1].
    pub filter_threshold: f32,
    /// Labeller disagreement bound, torque units.
    pub aggregation_bound: f32,
    /// Lease length, seconds.
    pub lease_seconds: u32,
    /// Model preset name.
    pub model_preset: String,
    /// Policy preset name (empty: the model preset's own policy).
    #[serde(default)]
    pub policy_preset: String,
    /// Image height, pixels.
    pub image_height: u32,
    /// Image width, pixels.
    pub image_width: u32,
    /// Participants needed to leave OPEN.
    pub min_robots: u32,
    /// Fine-tuning epochs.
    pub fine_tune_epochs: u32,
    /// Leases per work item before it fails.
    pub max_attempts: u32,
    /// Maps taken from each robot's MAP_BUNDLE for augmentation (evenly
    /// spaced): bounds the cloud's work, which grows with robots × maps ×
    /// styles. Defaulted when absent so rounds stored before it still load.
    #[serde(default = "defaults::augment_maps_per_robot")]
    pub augment_maps_per_robot: u32,
    /// Frames per LABEL item: small tasks spread labelling over robots and
    /// lose little work when a lease times out.
    #[serde(default = "defaults::label_task_frames")]
    pub label_task_frames: u32,
    /// Epochs of the cloud's assisted-policy training.
    #[serde(default = "defaults::assisted_policy_epochs")]
    pub assisted_policy_epochs: u32,
    /// Inlier votes a map needs to keep its label: one honest robot alone
    /// cannot be told from a wrong one.
    #[serde(default = "defaults::min_labellers")]
    pub min_labellers: u32,
    /// How long, seconds, a robot item may stay unanswered past its lease's
    /// end (or, never leased, past one lease length after it was queued)
    /// before the round stops waiting for its robot: a LABEL item is failed
    /// (its maps have one labeller fewer; it was already offered to every
    /// participant), any other item is failed and with it the round, the
    /// reason naming the robot. Without it a robot that never comes back
    /// would hold its round forever.
    #[serde(default = "defaults::robot_timeout_s")]
    pub robot_timeout_s: u32,
}

/// Defaults of the fields added after the first stored rounds (serde needs
/// functions).
mod defaults {
    pub fn augment_maps_per_robot() -> u32 {
        64
    }
    pub fn label_task_frames() -> u32 {
        32
    }
    pub fn assisted_policy_epochs() -> u32 {
        5
    }
    pub fn min_labellers() -> u32 {
        2
    }
    pub fn robot_timeout_s() -> u32 {
        3600
    }
}

impl Default for RoundConfig {
    fn default() -> Self {
        Self {
            generator_sub_rounds: 3,
            generator_local_epochs: 1,
            instances_per_map: 2,
            filter_threshold: 0.5,
            aggregation_bound: 0.1,
            lease_seconds: 300,
            model_preset: "tiny".into(),
            policy_preset: String::new(),
            image_height: 64,
            image_width: 128,
            min_robots: 1,
            fine_tune_epochs: 2,
            max_attempts: 5,
            augment_maps_per_robot: defaults::augment_maps_per_robot(),
            label_task_frames: defaults::label_task_frames(),
            assisted_policy_epochs: defaults::assisted_policy_epochs(),
            min_labellers: defaults::min_labellers(),
            robot_timeout_s: defaults::robot_timeout_s(),
        }
    }
}

/// Largest frame a round may use, pixels (512 × 1024, twice the paper's
/// 256 × 512 per side).
pub const MAX_ROUND_PIXELS: u64 = 512 * 1024;

fn or<T: PartialEq + Default>(value: T, default: T) -> T {
    if value == T::default() {
        default
    } else {
        value
    }
}

impl RoundConfig {
    /// The proto config with zero fields replaced by defaults; out-of-range
    /// values are refused.
    pub fn from_proto(config: &pb::RoundConfig) -> Result<Self, String> {
        let d = Self::default();
        let config = Self {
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
            robot_timeout_s: or(config.robot_timeout_s, d.robot_timeout_s),
        };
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

    /// The proto config.
    pub fn to_proto(&self) -> pb::RoundConfig {
        pb::RoundConfig {
            generator_sub_rounds: self.generator_sub_rounds,
            generator_local_epochs: self.generator_local_epochs,
            instances_per_map: self.instances_per_map,
            filter_threshold: self.filter_threshold,
            aggregation_bound: self.aggregation_bound,
            lease_seconds: self.lease_seconds,
            model_preset: self.model_preset.clone(),
            policy_preset: self.policy_preset.clone(),
            image_height: self.image_height,
            image_width: self.image_width,
            min_robots: self.min_robots,
            fine_tune_epochs: self.fine_tune_epochs,
            max_attempts: self.max_attempts,
            augment_maps_per_robot: self.augment_maps_per_robot,
            label_task_frames: self.label_task_frames,
            assisted_policy_epochs: self.assisted_policy_epochs,
            min_labellers: self.min_labellers,
            robot_timeout_s: self.robot_timeout_s,
        }
    }

    /// Lease length, milliseconds.
    pub fn lease_ms(&self) -> i64 {
        i64::from(self.lease_seconds) * 1000
    }

    /// [`Self::robot_timeout_s`], milliseconds.
    pub fn robot_timeout_ms(&self) -> i64 {
        i64::from(self.robot_timeout_s) * 1000
    }
}

/// `params_json` of a TRAIN_GENERATOR item (docs/round.md).
pub fn generator_params(config: &RoundConfig) -> serde_json::Value {
    serde_json::json!({"local_epochs": config.generator_local_epochs})
}

/// The work items robots get when a round enters `stage`: one per
/// participant for the robot-side stages (sub-round 0 of generator training,
/// uploads, fine-tuning); none for cloud-side stages. Labelling tasks are
/// queued by the labelling farm with their image sets, not here.
///
/// `shared_input`: the artifact the stage's work reads (the shared encoder
/// for generator training, the assisted policy for fine-tuning), if published.
pub fn stage_work(
    stage: Stage,
    config: &RoundConfig,
    participants: &[i64],
    shared_input: Option<&str>,
) -> Vec<NewWorkItem> {
    let (kind, params) = match stage {
        Stage::GeneratorTraining => (WorkKind::TrainGenerator, generator_params(config)),
        Stage::Uploads => (WorkKind::UploadArtifacts, serde_json::json!({})),
        Stage::FineTuning => (
            WorkKind::FineTune,
            serde_json::json!({"epochs": config.fine_tune_epochs}),
        ),
        Stage::Open
        | Stage::Augmenting
        | Stage::Labelling
        | Stage::PolicyTraining
        | Stage::Closed
        | Stage::Failed => return Vec::new(),
    };
    participants
        .iter()
        .map(|&robot| NewWorkItem {
            stage,
            kind,
            robot_id: Some(robot),
            sub_round: 0,
            inputs: shared_input.map(str::to_owned).into_iter().collect(),
            params_json: params.to_string(),
            max_attempts: config.max_attempts,
            lease_ms: config.lease_ms(),
        })
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn zero_fields_take_defaults_and_bad_values_are_refused() {
        let config = RoundConfig::from_proto(&pb::RoundConfig {
            lease_seconds: 7,
            ..Default::default()
        })
        .expect("ok");
        assert_eq!(config.lease_seconds, 7);
        assert_eq!(config.generator_sub_rounds, 3);
        assert_eq!(config.robot_timeout_s, 3600);
        assert_eq!(config.to_proto().robot_timeout_s, 3600);
        assert!(
            RoundConfig::from_proto(&pb::RoundConfig {
                filter_threshold: 2.0,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            RoundConfig::from_proto(&pb::RoundConfig {
                image_height: 50,
                ..Default::default()
            })
            .is_err()
        );
        assert!(
            RoundConfig::from_proto(&pb::RoundConfig {
                image_height: 1 << 30,
                image_width: 1 << 30,
                ..Default::default()
            })
            .is_err()
        );
    }

    #[test]
    fn robot_stages_queue_one_item_per_participant() {
        let config = RoundConfig::default();
        let items = stage_work(Stage::GeneratorTraining, &config, &[1, 2], Some("abc"));
        assert_eq!(items.len(), 2);
        assert_eq!(items[1].robot_id, Some(2));
        assert_eq!(items[0].inputs, vec!["abc".to_owned()]);
        assert_eq!(items[0].params_json, r#"{"local_epochs":1}"#);
        let fine = stage_work(Stage::FineTuning, &config, &[1], Some("p"));
        assert_eq!(fine[0].params_json, r#"{"epochs":2}"#);
        assert!(stage_work(Stage::Augmenting, &config, &[1, 2], None).is_empty());
    }
}
