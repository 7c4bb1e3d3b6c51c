//! How a round runs: its config with defaults filled in, stored as JSON with
//! the round.

use parl_dat::fedavg::Aggregator;
use serde::{Deserialize, Serialize};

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
    /// Votes a map needs to keep its label.
    #[serde(default = "defaults::min_labellers")]
    pub min_labellers: u32,
    /// How the robots' votes on a map are weighed. Rounds stored before it
    /// ran with equal weights.
    #[serde(default = "defaults::stored_label_weighting")]
    pub label_weighting: LabelWeighting,
    /// How the robots' encoder updates are combined (rounds stored before
    /// it: FedAvg).
    #[serde(default)]
    pub encoder_aggregator: Aggregator,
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

/// How the robots' label votes on one augmented map are weighed
/// (`parl.v1.LabelWeighting`, docs/round.md "POLICY_TRAINING").
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "snake_case")]
pub enum LabelWeighting {
    /// A robot's vote weighs 1 + its frames of the map's task type: the
    /// robots that drove a situation label it.
    #[default]
    Experience,
    /// Every vote weighs 1: the median.
    Equal,
}

/// Defaults of the fields added after the first stored rounds (serde needs
/// functions).
mod defaults {
    use super::LabelWeighting;

    pub fn stored_label_weighting() -> LabelWeighting {
        LabelWeighting::Equal
    }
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
            label_weighting: LabelWeighting::default(),
            encoder_aggregator: Aggregator::default(),
            robot_timeout_s: defaults::robot_timeout_s(),
        }
    }
}

/// Largest frame a round may use, pixels (512 × 1024, twice the paper's
/// 256 × 512 per side).
pub const MAX_ROUND_PIXELS: u64 = 512 * 1024;

impl RoundConfig {
    /// Lease length, milliseconds.
    pub fn lease_ms(&self) -> i64 {
        i64::from(self.lease_seconds) * 1000
    }

    /// [`Self::robot_timeout_s`], milliseconds.
    pub fn robot_timeout_ms(&self) -> i64 {
        i64::from(self.robot_timeout_s) * 1000
    }
}
