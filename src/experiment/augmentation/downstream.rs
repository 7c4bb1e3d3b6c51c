//! The downstream result of an augmentation: a PilotNet (the round's policy
//! geometry) trained on the target robot's few frames plus the method's
//! samples, evaluated on the robot's held-out set. Every method trains for
//! about the same number of optimiser steps, so a larger training set buys
//! variety, not extra training; each method is trained once per seed and
//! the same seeds are used for every method.

use std::collections::BTreeMap;
use std::path::Path;

use anyhow::{Context, Result};
use parl_client::pipeline::evaluation::{OfflineReport, OfflineScore, offline};
use parl_client::pipeline::training::{TrainedPolicy, TrainingConfig};
use parl_dat::policy::PolicyConfig;
use parl_sim::dataset::Sample;
use serde::Serialize;

/// Mean and standard deviation over seeds.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct Stat {
    /// Mean.
    pub mean: f32,
    /// Sample standard deviation (0 for one value).
    pub std: f32,
}

impl Stat {
    /// Of `values` (NaN for none).
    pub fn of(values: &[f32]) -> Self {
        let n = values.len();
        if n == 0 {
            return Self {
                mean: f32::NAN,
                std: f32::NAN,
            };
        }
        let mean = values.iter().sum::<f32>() / n as f32;
        let var = if n > 1 {
            values.iter().map(|v| (v - mean).powi(2)).sum::<f32>() / (n - 1) as f32
        } else {
            0.
        };
        Self {
            mean,
            std: var.sqrt(),
        }
    }
}

/// How the downstream policies are trained.
#[derive(Debug, Clone, Serialize)]
pub struct PolicyTraining {
    /// Optimiser steps per policy (rounded to whole epochs).
    pub steps: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Seeds; one policy per seed and method.
    pub seeds: Vec<u64>,
    /// |torque error| above this is an error.
    pub error_threshold: f32,
}

impl PolicyTraining {
    /// Epochs giving about `steps` steps over `samples` samples.
    pub fn epochs_for(&self, samples: usize) -> usize {
        let per_epoch = samples.div_ceil(self.batch_size.max(1)).max(1);
        (self.steps as f64 / per_epoch as f64).round().max(1.) as usize
    }
}

/// The held-out result of one method, over seeds.
#[derive(Debug, Clone, Serialize)]
pub struct Downstream {
    /// Training samples (real + augmented).
    pub train_samples: usize,
    /// Epochs each policy trained.
    pub epochs: usize,
    /// Torque MAE over all held-out frames.
    pub mae: Stat,
    /// Share of held-out frames with |error| above the threshold.
    pub error_rate: Stat,
    /// Error rate per task type.
    pub task_error_rate: BTreeMap<String, Stat>,
    /// MAE per task type.
    pub task_mae: BTreeMap<String, Stat>,
}

/// Trains one policy per seed on `train` and scores it on `heldout`;
/// checkpoints go to fresh directories under `work`.
pub fn evaluate(
    train: &[Sample],
    heldout: &[Sample],
    policy: &PolicyConfig,
    training: &PolicyTraining,
    work: &Path,
) -> Result<Downstream> {
    let epochs = training.epochs_for(train.len());
    let mut reports: Vec<OfflineReport> = Vec::new();
    for &seed in &training.seeds {
        let dir = work.join(format!("seed-{seed}"));
        if dir.exists() {
            std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
        }
        std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
        let cfg = TrainingConfig {
            epochs,
            batch_size: training.batch_size,
            learning_rate: training.learning_rate,
            seed,
            progress: false,
            ..TrainingConfig::default()
        };
        let trained = TrainedPolicy::train(train, policy, &cfg, &dir, &mut |_, _| {})?;
        reports.push(offline(
            trained.net(),
            policy,
            heldout,
            training.error_threshold,
        )?);
        std::fs::remove_dir_all(&dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    let per_task = |pick: fn(&OfflineScore) -> f32| -> BTreeMap<String, Stat> {
        let tasks: std::collections::BTreeSet<&String> =
            reports.iter().flat_map(|r| r.per_task.keys()).collect();
        tasks
            .into_iter()
            .map(|t| {
                let v: Vec<f32> = reports
                    .iter()
                    .filter_map(|r| r.per_task.get(t).map(pick))
                    .collect();
                (t.clone(), Stat::of(&v))
            })
            .collect()
    };
    Ok(Downstream {
        train_samples: train.len(),
        epochs,
        mae: Stat::of(&reports.iter().map(|r| r.overall.mae).collect::<Vec<_>>()),
        error_rate: Stat::of(
            &reports
                .iter()
                .map(|r| r.overall.error_rate)
                .collect::<Vec<_>>(),
        ),
        task_error_rate: per_task(|s| s.error_rate),
        task_mae: per_task(|s| s.mae),
    })
}
