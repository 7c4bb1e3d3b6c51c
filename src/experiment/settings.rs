//! How big an experiment is. Every round of one preset shares the demo's
//! round geometry ([`DemoSettings`]); the experiment varies only the robots'
//! data set size, the fleet size and the seed, so each comparison runs every
//! method on the same data splits and seeds.

use serde::Serialize;

use crate::demo::settings::{DemoSettings, RoundKnobs};
use parl_server::domain::LabelWeighting;

/// |torque error| above this is an offline error, for every method (the
/// robots' pipeline default, the paper's choice).
pub const ERROR_THRESHOLD: f32 = 0.1;

/// Every size knob of an experiment.
#[derive(Debug, Clone, Serialize)]
pub struct ExperimentSettings {
    /// Preset name (`tiny`, `quick`, `full`).
    pub preset: &'static str,
    /// Master seeds; every comparison runs once per seed.
    pub seeds: Vec<u64>,
    /// Training frames per robot of the main rounds (comparisons 2 and 3).
    pub main_frames: usize,
    /// Robots of the main rounds.
    pub main_fleet: usize,
    /// Training frames per robot of the data-scarcity curve (comparison 4),
    /// small to large; the main size is one of them.
    pub scarcity_frames: Vec<usize>,
    /// Fleet sizes of comparison 5; the main fleet is one of them.
    pub fleets: Vec<usize>,
    /// Closed-loop episodes per task type in the main rounds (the other
    /// rounds measure offline only, to save time).
    pub closed_loop_episodes: usize,
    /// The round's geometry and recipe (frames and seed set per round).
    pub base: DemoSettings,
}

impl ExperimentSettings {
    /// For the end-to-end test: 16×32 frames, a few dozen per robot.
    pub fn tiny() -> Self {
        Self {
            preset: "tiny",
            seeds: vec![0, 1],
            main_frames: 40,
            main_fleet: 3,
            scarcity_frames: vec![20, 40],
            fleets: vec![2, 3, 5],
            closed_loop_episodes: 1,
            base: DemoSettings::tiny(0),
        }
    }

    /// CI size: ≤ 5 minutes on 2 cores (release). 64×128 frames (PilotNet's
    /// five convolutions need at least 64 rows).
    pub fn quick() -> Self {
        Self {
            preset: "quick",
            seeds: vec![0, 1],
            main_frames: 60,
            main_fleet: 3,
            scarcity_frames: vec![30, 60],
            fleets: vec![2, 3, 5],
            closed_loop_episodes: 1,
            base: DemoSettings {
                preset: "experiment-quick",
                height: 64,
                width: 128,
                train_frames: 60,
                steer_noise: parl_sim::frames::DEFAULT_STEER_NOISE,
                side_views: parl_sim::frames::DEFAULT_SIDE_VIEWS,
                late_views: parl_sim::frames::DEFAULT_LATE_VIEWS,
                dagger: parl_client::pipeline::dagger::DaggerConfig::off(),
                heldout_per_task: 10,
                // The experiment's committed results use the block split.
                validation_per_task: 0,
                epochs: 3,
                balance_tasks: true,
                colour_jitter: parl_client::pipeline::training::DEFAULT_COLOUR_JITTER,
                // Epochs ranked offline on the block split, as in the
                // committed results; drives are untried at these sizes.
                validation_drives: 0,
                batch_size: 16,
                learning_rate: 1e-3,
                closed_loop_episodes: 1,
                labeller_epochs: 2,
                // The augmentation study trains its own classifier.
                style_classifier_steps: 0,
                seed: 0,
                round: RoundKnobs {
                    model_preset: "tiny",
                    policy_preset: "pilotnet",
                    generator_sub_rounds: 2,
                    generator_local_epochs: 1,
                    augment_maps_per_robot: 16,
                    instances_per_map: 2,
                    filter_threshold: 0.05,
                    aggregation_bound: 0.15,
                    assisted_policy_epochs: 3,
                    fine_tune_epochs: 3,
                    label_weighting: LabelWeighting::Experience,
                },
            },
        }
    }

    /// The committed run, at the demo's 64×128 so that the policy is PilotNet
    /// (its five convolutions need at least 64 rows) and the DAT models are
    /// `small`'s (ngf 16, three residual blocks, ndf 16): an 8× range of data
    /// set sizes and five fresh seeds. Every choice of the recipe was made on
    /// seeds 0 and 1 (docs/driving.md, the demo's seed 0); seeds 100–104
    /// chose nothing.
    pub fn full() -> Self {
        Self {
            preset: "full",
            seeds: (100..105).collect(),
            main_frames: 150,
            main_fleet: 3,
            scarcity_frames: vec![50, 150, 400],
            fleets: vec![2, 3, 5],
            closed_loop_episodes: 2,
            base: DemoSettings {
                preset: "experiment-full",
                height: 64,
                width: 128,
                train_frames: 150,
                steer_noise: parl_sim::frames::DEFAULT_STEER_NOISE,
                side_views: parl_sim::frames::DEFAULT_SIDE_VIEWS,
                late_views: parl_sim::frames::DEFAULT_LATE_VIEWS,
                dagger: parl_client::pipeline::dagger::DaggerConfig::off(),
                heldout_per_task: 20,
                validation_per_task: 0,
                epochs: 5,
                balance_tasks: true,
                colour_jitter: parl_client::pipeline::training::DEFAULT_COLOUR_JITTER,
                // Epochs ranked offline on the block split, as in the
                // committed results; drives are untried at these sizes.
                validation_drives: 0,
                batch_size: 16,
                learning_rate: 1e-3,
                closed_loop_episodes: 2,
                labeller_epochs: 2,
                // The augmentation study trains its own classifier.
                style_classifier_steps: 0,
                seed: 0,
                round: RoundKnobs {
                    model_preset: "small",
                    policy_preset: "pilotnet",
                    generator_sub_rounds: 2,
                    generator_local_epochs: 1,
                    augment_maps_per_robot: 48,
                    instances_per_map: 2,
                    filter_threshold: 0.05,
                    aggregation_bound: 0.15,
                    assisted_policy_epochs: 5,
                    fine_tune_epochs: 5,
                    label_weighting: LabelWeighting::Experience,
                },
            },
        }
    }

    /// The settings of one round: `frames` per robot, `seed`, closed loop
    /// only in the main rounds.
    pub fn round(&self, seed: u64, frames: usize, main: bool) -> DemoSettings {
        DemoSettings {
            train_frames: frames,
            seed,
            closed_loop_episodes: if main { self.closed_loop_episodes } else { 0 },
            ..self.base.clone()
        }
    }

    /// Every (fleet, frames) round of one seed, the main round first (the
    /// augmentation study reads it right after it closes).
    pub fn rounds(&self) -> Vec<RoundPlan> {
        let mut plans = vec![RoundPlan {
            fleet: self.main_fleet,
            frames: self.main_frames,
        }];
        for &frames in &self.scarcity_frames {
            let plan = RoundPlan {
                fleet: self.main_fleet,
                frames,
            };
            if !plans.contains(&plan) {
                plans.push(plan);
            }
        }
        for &fleet in &self.fleets {
            let plan = RoundPlan {
                fleet,
                frames: self.main_frames,
            };
            if !plans.contains(&plan) {
                plans.push(plan);
            }
        }
        plans
    }
}

/// One round of an experiment (per seed).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Serialize)]
pub struct RoundPlan {
    /// Robots in the round.
    pub fleet: usize,
    /// Training frames per robot.
    pub frames: usize,
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;
    use image::{Rgb, RgbImage};
    use parl_client::pipeline::PipelineConfig;
    use parl_client::pipeline::evaluation;
    use parl_client::pipeline::predict::predict_samples;
    use parl_dat::optim::AdamConfig;
    use parl_dat::train::policy::PolicyTrainer;
    use parl_sim::dataset::Sample;
    use parl_sim::world::Task;

    #[test]
    fn offline_errors_are_frames_beyond_the_threshold() -> anyhow::Result<()> {
        let cfg = parl_dat::Config::tiny().at_resolution(16, 32).policy;
        let trainer = PolicyTrainer::new(&cfg, AdamConfig::default(), 7, &Device::Cpu)?;
        let rgb = RgbImage::from_pixel(32, 16, Rgb([90, 120, 150]));
        let sample = |torque: f32, task: Task| Sample {
            name: String::new(),
            rgb: rgb.clone(),
            semantic: None,
            instance: None,
            torque: Some(torque),
            task: Some(task),
            environment: "suburb".into(),
        };
        // Every frame is the same image: the policy predicts one torque p,
        // and each label sets the frame's |error| exactly.
        let p = predict_samples(trainer.net(), &cfg, &[sample(0.5, Task::Turn)])?[0];
        let t = ERROR_THRESHOLD;
        let samples = [
            sample(p + 0.5 * t, Task::Turn),
            sample(p - 1.2 * t, Task::Turn),
            sample(p + 3.0 * t, Task::Obstacle),
            sample(p + 0.9 * t, Task::Straight),
        ];
        let report = evaluation::offline(trainer.net(), &cfg, &samples, t)?;
        assert_eq!(report.threshold, t);
        assert!((report.overall.error_rate - 0.5).abs() < 1e-6);
        assert!((report.per_task["turn"].error_rate - 0.5).abs() < 1e-6);
        assert!((report.per_task["obstacle"].error_rate - 1.0).abs() < 1e-6);
        assert_eq!(report.per_task["straight"].error_rate, 0.0);
        // A looser threshold counts fewer frames.
        let loose = evaluation::offline(trainer.net(), &cfg, &samples, 2.0 * t)?;
        assert!((loose.overall.error_rate - 0.25).abs() < 1e-6);
        // The robots score local IL and PARL with the same threshold as the
        // experiment scores its baselines.
        assert_eq!(
            PipelineConfig::new(0, std::path::PathBuf::new()).error_threshold,
            ERROR_THRESHOLD
        );
        Ok(())
    }

    #[test]
    fn every_preset_plans_the_main_round_first_and_each_round_once() {
        for s in [
            ExperimentSettings::tiny(),
            ExperimentSettings::quick(),
            ExperimentSettings::full(),
        ] {
            let plans = s.rounds();
            assert_eq!(
                plans[0],
                RoundPlan {
                    fleet: s.main_fleet,
                    frames: s.main_frames
                }
            );
            let mut sorted = plans.clone();
            sorted.sort();
            sorted.dedup();
            assert_eq!(sorted.len(), plans.len(), "{}", s.preset);
            assert_eq!(
                plans.len(),
                s.scarcity_frames.len() + s.fleets.len() - 1,
                "{}",
                s.preset
            );
        }
    }
}
