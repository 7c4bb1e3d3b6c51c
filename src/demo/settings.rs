//! How big a demo run is. Three sizes: `tiny` (the end-to-end test, seconds
//! in the dev profile), `quick` (CI, ≤ 3 minutes on 2 cores in release) and
//! the default (≤ 15 minutes on 2 cores in release).

use parl_client::pipeline::dagger::DaggerConfig;
use parl_client::pipeline::training::{DEFAULT_COLOUR_JITTER, TrainingConfig};
use parl_dat::train::policy::ColourJitter;
use parl_server::domain::LabelWeighting;
use serde::Serialize;

/// The environments of the three robots: one island each.
pub const ROBOT_ENVIRONMENTS: [&str; 3] = ["suburb", "downtown", "mountain"];

/// Every size knob of a demo run.
#[derive(Debug, Clone, Serialize)]
pub struct DemoSettings {
    /// Preset name (`tiny`, `quick`, `default`).
    pub preset: &'static str,
    /// Frame height and width (the policy's input).
    pub height: u32,
    /// Frame width.
    pub width: u32,
    /// Frames each robot records in its own environment (its training data).
    pub train_frames: usize,
    /// DART noise while the expert records (rad, `RecordingConfig::steer_noise`).
    pub steer_noise: f32,
    /// Share of recorded frames rendered from a side view
    /// (`RecordingConfig::side_views`).
    pub side_views: f32,
    /// Share of the frames before a stopped car rendered from a late lane
    /// change (`RecordingConfig::late_views`).
    pub late_views: f32,
    /// DAgger iterations of each robot's recording (its learner drives, the
    /// expert labels; `parl_client::pipeline::dagger`).
    pub dagger: DaggerConfig,
    /// Held-out frames per task type (balanced evaluation set).
    pub heldout_per_task: usize,
    /// Validation frames per task type: a balanced development set of the
    /// robot's environment drawn like the held-out set from other scenarios,
    /// which chooses every policy's kept epoch (0: none is written, and the
    /// robots carve their validation split from their own recording).
    pub validation_per_task: usize,
    /// Local and centralised IL epochs.
    pub epochs: usize,
    /// Task-balanced training of every policy on robot frames
    /// (`TrainingConfig::balance_tasks`).
    pub balance_tasks: bool,
    /// Validation drives per task type and environment ranking the epochs
    /// of every policy chosen on validation frames
    /// (`TrainingConfig::validation_drives`; 0: the offline MAE alone).
    pub validation_drives: usize,
    /// Colour augmentation of every policy trained on robot frames
    /// (`TrainingConfig::colour_jitter`).
    pub colour_jitter: ColourJitter,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Closed-loop episodes per task type.
    pub closed_loop_episodes: usize,
    /// Epochs adapting each robot's labelling policy to its painted style
    /// (0: robots label with their local policy as it is).
    pub labeller_epochs: usize,
    /// Mini-batches (of 32) of the style classifier that measures the
    /// paintings' style fidelity (0: not measured).
    pub style_classifier_steps: usize,
    /// Master seed.
    pub seed: u64,
    /// How the round runs (the fields the demo sets; zero = server default).
    pub round: RoundKnobs,
}

/// The round config the demo starts its round with.
#[derive(Debug, Clone, Serialize)]
pub struct RoundKnobs {
    /// Model preset of every network (robots and cloud).
    pub model_preset: &'static str,
    /// Policy preset (`pilotnet`, `tiny`; empty: the model preset's own):
    /// the steering policy of local IL, the assisted policy and PARL.
    pub policy_preset: &'static str,
    /// Federated generator sub-rounds.
    pub generator_sub_rounds: u32,
    /// Generator epochs per sub-round on a robot.
    pub generator_local_epochs: u32,
    /// Maps of each robot the cloud augments.
    pub augment_maps_per_robot: u32,
    /// Instances Where/What inserts per map.
    pub instances_per_map: u32,
    /// D_j score a painted image needs to be kept.
    pub filter_threshold: f32,
    /// Labeller disagreement bound (torque units).
    pub aggregation_bound: f32,
    /// Cloud epochs of the assisted policy.
    pub assisted_policy_epochs: u32,
    /// Robot epochs of fine-tuning the assisted policy.
    pub fine_tune_epochs: u32,
    /// How the cloud weighs the robots' label votes.
    pub label_weighting: LabelWeighting,
}

impl DemoSettings {
    /// For the end-to-end test: 16×32, 40 frames, 1 epoch.
    pub fn tiny(seed: u64) -> Self {
        Self {
            preset: "tiny",
            height: 16,
            width: 32,
            train_frames: 40,
            steer_noise: parl_sim::frames::DEFAULT_STEER_NOISE,
            side_views: parl_sim::frames::DEFAULT_SIDE_VIEWS,
            late_views: parl_sim::frames::DEFAULT_LATE_VIEWS,
            dagger: DaggerConfig {
                iterations: 1,
                learner_share: 0.25,
                expert_share: 0.0,
                training: TrainingConfig {
                    epochs: 1,
                    ..TrainingConfig::default()
                },
            },
            heldout_per_task: 4,
            validation_per_task: 2,
            epochs: 1,
            balance_tasks: true,
            colour_jitter: DEFAULT_COLOUR_JITTER,
            validation_drives: 0,
            batch_size: 8,
            learning_rate: 1e-3,
            closed_loop_episodes: 1,
            labeller_epochs: 1,
            style_classifier_steps: 4,
            seed,
            // Untrained policies disagree widely: a loose bound keeps labels,
            // and the barely trained discriminators score everything low.
            round: RoundKnobs {
                model_preset: "tiny",
                policy_preset: "tiny",
                generator_sub_rounds: 2,
                generator_local_epochs: 1,
                augment_maps_per_robot: 8,
                instances_per_map: 2,
                filter_threshold: 0.01,
                aggregation_bound: 0.5,
                assisted_policy_epochs: 1,
                fine_tune_epochs: 1,
                label_weighting: LabelWeighting::Experience,
            },
        }
    }

    /// For CI: ≤ 3 minutes on 2 cores (release), with the `tiny` DAT models
    /// (the default's `small` generator costs about three times as long a
    /// step: docs/results/README.md).
    pub fn quick(seed: u64) -> Self {
        Self {
            preset: "quick",
            height: 64,
            width: 128,
            train_frames: 300,
            steer_noise: parl_sim::frames::DEFAULT_STEER_NOISE,
            side_views: parl_sim::frames::DEFAULT_SIDE_VIEWS,
            late_views: parl_sim::frames::DEFAULT_LATE_VIEWS,
            dagger: DaggerConfig::off(),
            heldout_per_task: 20,
            validation_per_task: 10,
            epochs: 8,
            balance_tasks: true,
            colour_jitter: DEFAULT_COLOUR_JITTER,
            validation_drives: 1,
            batch_size: 16,
            learning_rate: 1e-3,
            closed_loop_episodes: 4,
            labeller_epochs: 2,
            style_classifier_steps: 300,
            seed,
            round: RoundKnobs {
                model_preset: "tiny",
                policy_preset: "pilotnet",
                generator_sub_rounds: 2,
                generator_local_epochs: 1,
                augment_maps_per_robot: 48,
                instances_per_map: 2,
                filter_threshold: 0.05,
                aggregation_bound: 0.15,
                assisted_policy_epochs: 3,
                fine_tune_epochs: 3,
                label_weighting: LabelWeighting::Experience,
            },
        }
    }

    /// The README's main job: ≤ 15 minutes on 2 cores (release). Recording
    /// (DART, side and late views, no DAgger) and local IL (task-balanced,
    /// epochs ranked by validation drives) as in
    /// `client/examples/island_gate.rs`, whose development runs at seed 0
    /// chose them (docs/driving.md); the DAT models are `small`'s (ngf 16,
    /// three residual blocks, ndf 16).
    pub fn full(seed: u64) -> Self {
        Self {
            preset: "default",
            height: 64,
            width: 128,
            train_frames: 1000,
            steer_noise: parl_sim::frames::DEFAULT_STEER_NOISE,
            side_views: parl_sim::frames::DEFAULT_SIDE_VIEWS,
            late_views: parl_sim::frames::DEFAULT_LATE_VIEWS,
            dagger: DaggerConfig::off(),
            heldout_per_task: 60,
            validation_per_task: 40,
            epochs: 12,
            balance_tasks: true,
            colour_jitter: DEFAULT_COLOUR_JITTER,
            validation_drives: parl_client::pipeline::training::DEFAULT_VALIDATION_DRIVES,
            batch_size: 16,
            learning_rate: 1e-3,
            closed_loop_episodes: 20,
            labeller_epochs: 2,
            style_classifier_steps: 600,
            seed,
            round: RoundKnobs {
                model_preset: "small",
                policy_preset: "pilotnet",
                generator_sub_rounds: 3,
                generator_local_epochs: 1,
                augment_maps_per_robot: 200,
                instances_per_map: 2,
                filter_threshold: 0.05,
                aggregation_bound: 0.1,
                // 20, not 5: at 5 the cloud's training loss was still
                // falling; chosen on development seed 0 (docs/driving.md,
                // "The assisted policy's epochs").
                assisted_policy_epochs: 20,
                // 16 epochs (every one scored on the robot's validation set,
                // the best kept): replaying seed 0's fine-tuning
                // (`replay_fine_tune`), the best validation score was equal
                // at 16 and 8 epochs for suburb (0.0272, epoch 8) and
                // downtown (0.0305, epoch 1) and lower for mountain (0.0295
                // at epoch 16, 0.0335 at 8). Lower rates (3e-4, 1e-4) and
                // no rehearsal scored worse there. Chosen on validation
                // scores only, never on held-out frames.
                fine_tune_epochs: 16,
                label_weighting: LabelWeighting::Experience,
            },
        }
    }

    /// The round's steering policy network at the demo's resolution: what
    /// the robots train, the server checks uploads against, and DAgger's
    /// learners are.
    pub fn policy(&self) -> parl_dat::Result<parl_dat::policy::PolicyConfig> {
        Ok(parl_dat::Config::for_round(
            self.round.model_preset,
            self.round.policy_preset,
            self.height as usize,
            self.width as usize,
        )?
        .policy)
    }

    /// World seed of robot `i` (distinct per robot, fixed by the master seed).
    pub fn robot_seed(&self, i: usize) -> u64 {
        self.seed.wrapping_mul(1000).wrapping_add(i as u64 + 1)
    }
}
