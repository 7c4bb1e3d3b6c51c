//! How a robot measures a policy (paper Tables IV and V): offline on its
//! held-out frames, per task type — mean absolute torque error and the share
//! of frames whose error exceeds a threshold — and, when the data comes from
//! the built-in world, in closed loop: the policy drives forced scenarios of
//! each task type and lane departures and collisions are counted.

use std::collections::BTreeMap;

use candle_core::{Device, Module};
use image::RgbImage;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_sim::closed_loop::{ClosedLoopConfig, ClosedLoopReport, evaluate};
use parl_sim::dataset::Sample;
use parl_sim::environments::Environment;
use parl_sim::world::Task;
use serde::{Deserialize, Serialize};

use super::data::{DataError, frame_tensor};
use super::training::predict_samples;

/// Offline error of one group of frames.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct OfflineScore {
    /// Frames scored.
    pub frames: usize,
    /// Mean |predicted − expert torque|.
    pub mae: f32,
    /// Share of frames with |error| above the threshold, in [0, 1].
    pub error_rate: f32,
}

/// Offline scores per task type and over all frames.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct OfflineReport {
    /// |error| above this counts as an error (0.1 torque units).
    pub threshold: f32,
    /// Per task type present in the held-out set.
    pub per_task: BTreeMap<String, OfflineScore>,
    /// All held-out frames.
    pub overall: OfflineScore,
}

fn score(errors: &[f32], threshold: f32) -> OfflineScore {
    let n = errors.len();
    if n == 0 {
        return OfflineScore {
            frames: 0,
            mae: 0.0,
            error_rate: 0.0,
        };
    }
    let mae = errors.iter().sum::<f32>() / n as f32;
    let wrong = errors.iter().filter(|e| **e > threshold).count();
    OfflineScore {
        frames: n,
        mae,
        error_rate: wrong as f32 / n as f32,
    }
}

/// The report of no frames (a robot that left before evaluating).
pub fn empty_report() -> OfflineReport {
    OfflineReport {
        threshold: 0.0,
        per_task: BTreeMap::new(),
        overall: score(&[], 0.0),
    }
}

/// Scores `net` on the labelled `samples`.
pub fn offline(
    net: &PilotNet,
    config: &PolicyConfig,
    samples: &[Sample],
    threshold: f32,
) -> Result<OfflineReport, DataError> {
    let labelled: Vec<&Sample> = samples.iter().filter(|s| s.torque.is_some()).collect();
    let predicted = predict_samples(net, config, &labelled)?;
    let mut by_task: BTreeMap<String, Vec<f32>> = BTreeMap::new();
    let mut all = Vec::with_capacity(labelled.len());
    for (s, p) in labelled.iter().zip(predicted) {
        let err = (p - s.torque.unwrap_or(0.5)).abs();
        all.push(err);
        if let Some(task) = s.task {
            by_task
                .entry(task.as_str().to_owned())
                .or_default()
                .push(err);
        }
    }
    Ok(OfflineReport {
        threshold,
        per_task: by_task
            .into_iter()
            .map(|(k, v)| (k, score(&v, threshold)))
            .collect(),
        overall: score(&all, threshold),
    })
}

/// The mean of the per-task-type MAEs of `report` (its overall MAE when it
/// has no task types): how a policy would score on a set balanced by task
/// type, like the held-out evaluation set, given frames in another mix.
pub fn balanced_mae(report: &OfflineReport) -> f32 {
    if report.per_task.is_empty() {
        return report.overall.mae;
    }
    report.per_task.values().map(|s| s.mae).sum::<f32>() / report.per_task.len() as f32
}

/// Closed-loop failure rate per task type of one environment.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ClosedLoopScores {
    /// The environment driven in.
    pub environment: String,
    /// Episodes per task type.
    pub episodes_per_task: usize,
    /// Failure rate (lane departure, collision, timeout) per task type.
    pub failure_rate: BTreeMap<String, f32>,
    /// Over all episodes.
    pub overall_failure_rate: f32,
}

impl From<&ClosedLoopReport> for ClosedLoopScores {
    fn from(r: &ClosedLoopReport) -> Self {
        Self {
            environment: r.environment.clone(),
            episodes_per_task: r.per_task.first().map_or(0, |t| t.episodes),
            failure_rate: Task::ALL
                .iter()
                .map(|t| (t.as_str().to_owned(), r.failure_rate(*t)))
                .collect(),
            overall_failure_rate: r.overall_failure_rate(),
        }
    }
}

/// Drives `net` (camera frame only, as on a robot) through
/// `episodes_per_task` forced scenarios per task type in `env`.
pub fn closed_loop(
    net: &PilotNet,
    config: &PolicyConfig,
    env: &Environment,
    seed: u64,
    episodes_per_task: usize,
) -> ClosedLoopScores {
    let device = Device::Cpu;
    let cfg = ClosedLoopConfig {
        episodes_per_task,
        height: config.height as u32,
        width: config.width as u32,
        ..ClosedLoopConfig::default()
    };
    // A failed forward pass steers straight (the documented meaning of a
    // non-finite torque); it then shows up as a failure, never as a success.
    let mut policy = |rgb: &RgbImage| -> f32 {
        frame_tensor(rgb, config.height, config.width, &device)
            .ok()
            .and_then(|t| t.unsqueeze(0).ok())
            .and_then(|t| net.forward(&t).ok())
            .and_then(|t| t.to_vec1::<f32>().ok())
            .and_then(|v| v.first().copied())
            .unwrap_or(f32::NAN)
    };
    let report = evaluate(&mut policy, env, seed, &cfg);
    ClosedLoopScores::from(&report)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn scores_count_errors_above_the_threshold() {
        let s = score(&[0.0, 0.05, 0.2, 0.3], 0.1);
        assert_eq!(s.frames, 4);
        assert!((s.mae - 0.1375).abs() < 1e-6);
        assert!((s.error_rate - 0.5).abs() < 1e-6);
        assert_eq!(score(&[], 0.1).frames, 0);
    }
}
