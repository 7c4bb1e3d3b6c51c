//! A robot's own recording with recovery data (issue "Policies that drive"):
//! DART noise while the expert drives, then DAgger iterations (Ross, Gordon
//! and Bagnell, AISTATS 2011) in which a PilotNet trained on everything
//! recorded so far drives new roads of the robot's environment, the expert
//! labels every state it visits, and the frames are aggregated.
//!
//! Cloning the expert's own path teaches a policy nothing about the states
//! its own mistakes lead to (a stopped car still dead ahead at 10 m, a car
//! half over the lane line); DAgger records exactly those. The robot labels
//! only its own states in its own environment: nothing leaves it, and a
//! situation rare in its driving stays rare in its data.

use std::path::Path;

use parl_dat::policy::PolicyConfig;
use parl_sim::dataset::Sample;
use parl_sim::environments::Environment;
use parl_sim::frames::{Frame, Recorder, RecordingConfig};
use serde::{Deserialize, Serialize};

use super::data::DataError;
use super::evaluation::camera_policy;
use super::training::{TrainedPolicy, TrainingConfig};

/// Mixed into the robot's seed for the roads its learner drives, so every
/// iteration drives roads the expert's recording never showed.
const DAGGER_SALT: u64 = 0xda66_e500;

/// How much of a recording the learner drives.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct DaggerConfig {
    /// Learner-driven iterations after the expert's recording (0: the
    /// expert's recording alone).
    pub iterations: usize,
    /// Share of all frames recorded while a learner drives, in [0, 1).
    pub learner_share: f32,
    /// Probability that the expert steers a step instead of the learner
    /// (DAgger's β), in [0, 1].
    pub expert_share: f32,
    /// How each iteration's learner is trained.
    pub training: TrainingConfig,
}

impl Default for DaggerConfig {
    fn default() -> Self {
        Self {
            iterations: 3,
            learner_share: 0.5,
            expert_share: 0.0,
            training: TrainingConfig {
                epochs: 8,
                ..TrainingConfig::default()
            },
        }
    }
}

impl DaggerConfig {
    /// No learner-driven iterations: the expert's recording alone.
    pub fn off() -> Self {
        Self {
            iterations: 0,
            ..Self::default()
        }
    }

    /// Checks the shares.
    pub fn validate(&self) -> Result<(), DataError> {
        if !(0.0..1.0).contains(&self.learner_share) {
            return Err(DataError::Recording(format!(
                "DAgger learner share {} is outside [0, 1)",
                self.learner_share
            )));
        }
        if !(0.0..=1.0).contains(&self.expert_share) {
            return Err(DataError::Recording(format!(
                "DAgger expert share {} is outside [0, 1]",
                self.expert_share
            )));
        }
        Ok(())
    }
}

/// The network DAgger's learners are and where their training checkpoints go.
#[derive(Debug, Clone, Copy)]
pub struct Learner<'a> {
    /// The robot's policy network.
    pub policy: &'a PolicyConfig,
    /// A directory for the learners' checkpoints (created).
    pub scratch: &'a Path,
}

/// `frames` frames of `env` for `seed`: the expert's DART recording, then
/// `dagger.iterations` rounds in which a `learner` trained on all frames so
/// far drives and the expert labels. Deterministic for its arguments.
/// `on_iteration(i, frames)` reports each finished iteration.
pub fn record_with_recovery(
    env: &Environment,
    seed: u64,
    frames: usize,
    cfg: RecordingConfig,
    dagger: &DaggerConfig,
    learner: Learner<'_>,
    on_iteration: &mut dyn FnMut(usize, usize),
) -> Result<Vec<Frame>, DataError> {
    let Learner { policy, scratch } = learner;
    dagger.validate()?;
    let per_iteration = if dagger.iterations == 0 {
        0
    } else {
        (frames as f32 * dagger.learner_share / dagger.iterations as f32).round() as usize
    };
    let expert_frames = frames - per_iteration * dagger.iterations;
    let mut out: Vec<Frame> = Recorder::new(env, seed, cfg).take(expert_frames).collect();
    for iteration in 1..=dagger.iterations {
        let samples: Vec<Sample> = out.iter().cloned().map(Sample::from).collect();
        let training = TrainingConfig {
            seed: seed.wrapping_add(iteration as u64),
            ..dagger.training.clone()
        };
        let learner = TrainedPolicy::train(
            &samples,
            policy,
            &training,
            &scratch.join(format!("dagger-{iteration}")),
            &mut |_, _| {},
        )?;
        let mut drive = camera_policy(learner.net(), policy);
        let road_seed = (seed ^ DAGGER_SALT).wrapping_add(iteration as u64);
        out.extend(
            Recorder::driven_by(env, road_seed, cfg, &mut drive, dagger.expert_share)
                .take(per_iteration),
        );
        on_iteration(iteration, out.len());
    }
    Ok(out)
}
