//! The standard federated baseline (McMahan et al. 2017, FedAvg): the robots
//! keep their frames and share only policy weights. Every communication
//! round each robot trains the current global PilotNet on its own frames for
//! one local epoch, and the global policy becomes the average of the robots'
//! policies weighted by their sample counts (`parl_dat::fedavg::fedavg`).
//! All robots start from one common initialisation — averaging
//! independently initialised networks is meaningless — and the number of
//! rounds equals local IL's epochs, so every robot spends the same training
//! compute as on local IL. The averaged policy is scored on each robot's
//! held-out split like every other method.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::Device;
use parl_client::pipeline::PipelineConfig;
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::training::{TrainedPolicy, TrainingConfig};
use parl_dat::checkpoint::{ParameterSet, parameters_of};
use parl_dat::fedavg::fedavg;
use parl_dat::optim::AdamConfig;
use parl_dat::policy::PolicyConfig;
use parl_dat::train::policy::PolicyTrainer;
use serde::Serialize;

use crate::demo::baselines::{RobotScore, score_on_robots};

/// The FedAvg policy and its scores.
#[derive(Debug, Clone, Serialize)]
pub struct FedAvgOutcome {
    /// Communication rounds (one local epoch each).
    pub rounds: usize,
    /// Sample-weighted mean of the robots' training MSE per round.
    pub round_losses: Vec<f32>,
    /// Per robot's held-out split.
    pub scores: Vec<RobotScore>,
}

/// Trains FedAvg over `robots` for `cfg.training.epochs` rounds; robot-side
/// checkpoints go under `dir` (removed when done).
pub fn train(
    robots: &[(String, RobotData)],
    cfg: &PipelineConfig,
    policy: &PolicyConfig,
    dir: &Path,
) -> Result<FedAvgOutcome> {
    let rounds = cfg.training.epochs;
    let init = PolicyTrainer::new(
        policy,
        AdamConfig::default(),
        cfg.training.seed,
        &Device::Cpu,
    )?;
    let mut global: ParameterSet = parameters_of(init.vars())?;
    let mut round_losses = Vec::with_capacity(rounds);
    for round in 0..rounds {
        let mut updates = Vec::with_capacity(robots.len());
        let (mut loss, mut samples) = (0f64, 0u64);
        for (i, (name, data)) in robots.iter().enumerate() {
            let training = TrainingConfig {
                epochs: 1,
                // A new shuffle every round (the loop seeds epoch 0's order).
                seed: cfg
                    .training
                    .seed
                    .wrapping_add((round * robots.len() + i) as u64 + 1),
                ..cfg.training.clone()
            };
            let checkpoint = dir.join(format!("round-{round}-robot-{i}"));
            remove_dir(&checkpoint)?;
            let trained = TrainedPolicy::fine_tune(
                &data.train,
                policy,
                &training,
                &global,
                &checkpoint,
                &mut |_: usize, _: f32| {},
            )
            .with_context(|| format!("FedAvg round {round}, {name}"))?;
            remove_dir(&checkpoint)?;
            let n = data.train.len() as u64;
            loss += f64::from(trained.epoch_losses.last().copied().unwrap_or(f32::NAN)) * n as f64;
            samples += n;
            updates.push((parameters_of(trained.trainer.vars())?, n));
        }
        global = fedavg(&updates)?;
        let mean = (loss / samples.max(1) as f64) as f32;
        tracing::info!(round = round + 1, of = rounds, mse = mean, "FedAvg round");
        round_losses.push(mean);
    }
    let averaged = TrainedPolicy::from_parameters(policy, &global, round_losses.clone())?;
    let scores = score_on_robots(averaged.net(), robots, cfg, policy)?;
    Ok(FedAvgOutcome {
        rounds,
        round_losses,
        scores,
    })
}

fn remove_dir(dir: &Path) -> Result<()> {
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    Ok(())
}
