//! How a robot measures a policy (paper Tables IV and V): offline on its
//! held-out frames, per task type — mean absolute torque error and the share
//! of frames whose error exceeds a threshold — and, when the data comes from
//! the built-in world, in closed loop: the policy drives forced scenarios of
//! each task type and lane departures and collisions are counted.

use std::collections::BTreeMap;

use image::RgbImage;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_sim::closed_loop::{
    ClosedLoopConfig, ClosedLoopReport, ExpertPolicy, Observation, Policy, evaluate,
};
use parl_sim::dataset::Sample;
use parl_sim::environments::Environment;
use parl_sim::world::Task;
use serde::{Deserialize, Serialize};

use super::data::DataError;
use super::predict::{predict_frames, predict_samples};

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
    Ok(report_of(&labelled, predicted, threshold))
}

/// The demonstrator (the expert, for world data) on the labelled `samples`:
/// its answer for a frame is the torque it recorded there, since it labelled
/// every frame, so its MAE and error rate are 0 by construction. Scored
/// like a policy all the same, so its row is measured, not assumed.
pub fn expert_offline(samples: &[Sample], threshold: f32) -> OfflineReport {
    let labelled: Vec<&Sample> = samples.iter().filter(|s| s.torque.is_some()).collect();
    let answers = labelled.iter().map(|s| s.torque.unwrap_or(0.5)).collect();
    report_of(&labelled, answers, threshold)
}

/// Scores `predicted[i]` as the answer for `labelled[i]`.
fn report_of(labelled: &[&Sample], predicted: Vec<f32>, threshold: f32) -> OfflineReport {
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
    OfflineReport {
        threshold,
        per_task: by_task
            .into_iter()
            .map(|(k, v)| (k, score(&v, threshold)))
            .collect(),
        overall: score(&all, threshold),
    }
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
    ClosedLoopScores::from(&closed_loop_report(
        net,
        config,
        env,
        seed,
        episodes_per_task,
    ))
}

/// [`closed_loop`]'s episodes with their outcomes, before they become rates.
pub fn closed_loop_report(
    net: &PilotNet,
    config: &PolicyConfig,
    env: &Environment,
    seed: u64,
    episodes_per_task: usize,
) -> ClosedLoopReport {
    let cfg = closed_loop_config(config, episodes_per_task);
    let mut policy = camera_policy(net, config);
    evaluate(&mut policy, env, seed, &cfg)
}

/// `net` as a driver that sees only the camera frame, as on a robot.
pub fn camera_policy<'a>(net: &'a PilotNet, config: &'a PolicyConfig) -> CameraPolicy<'a> {
    CameraPolicy { net, config }
}

/// A PilotNet driving from the camera frame alone. The episodes of a
/// closed-loop evaluation step in lockstep, so their frames go through the
/// network as one batch. A failed forward pass steers straight (the
/// documented meaning of a non-finite torque); in closed loop it then shows
/// up as a failure, never a success.
#[derive(Debug, Clone, Copy)]
pub struct CameraPolicy<'a> {
    net: &'a PilotNet,
    config: &'a PolicyConfig,
}

impl Policy for CameraPolicy<'_> {
    fn torque(&mut self, obs: &Observation<'_>) -> f32 {
        self.torques(std::slice::from_ref(obs))
            .first()
            .copied()
            .unwrap_or(f32::NAN)
    }

    fn torques(&mut self, obs: &[Observation<'_>]) -> Vec<f32> {
        let frames: Vec<&RgbImage> = obs.iter().map(|o| o.rgb).collect();
        predict_frames(self.net, self.config, &frames).unwrap_or_else(|_| vec![f32::NAN; obs.len()])
    }
}

/// The expert (privileged: it reads the world, not the camera) through the
/// scenarios [`closed_loop`] drives a policy of `config`'s resolution
/// through for the same `seed` and episodes: the reference a learnt policy's
/// failures are read against (the scenarios' own difficulty).
pub fn expert_closed_loop(
    config: &PolicyConfig,
    env: &Environment,
    seed: u64,
    episodes_per_task: usize,
) -> ClosedLoopScores {
    let cfg = closed_loop_config(config, episodes_per_task);
    let report = evaluate(&mut ExpertPolicy::default(), env, seed, &cfg);
    ClosedLoopScores::from(&report)
}

/// Closed-loop settings for a policy of `config`'s input resolution.
fn closed_loop_config(config: &PolicyConfig, episodes_per_task: usize) -> ClosedLoopConfig {
    ClosedLoopConfig {
        episodes_per_task,
        height: config.height as u32,
        width: config.width as u32,
        ..ClosedLoopConfig::default()
    }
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

    #[test]
    fn the_expert_scores_zero_against_its_own_labels() {
        let sample = |torque: Option<f32>, task: Task| Sample {
            name: String::new(),
            rgb: RgbImage::new(1, 1),
            semantic: None,
            instance: None,
            torque,
            task: Some(task),
            environment: "suburb".into(),
        };
        let mut samples: Vec<Sample> = Task::ALL
            .iter()
            .flat_map(|&t| [sample(Some(0.2), t), sample(Some(0.9), t)])
            .collect();
        samples.push(sample(None, Task::Turn));
        let report = expert_offline(&samples, 0.1);
        assert_eq!(report.overall.frames, 6, "unlabelled frames are not scored");
        assert_eq!((report.overall.mae, report.overall.error_rate), (0.0, 0.0));
        assert_eq!(report.per_task.len(), Task::ALL.len());
        assert!(
            report
                .per_task
                .values()
                .all(|s| s.frames == 2 && s.mae == 0.0)
        );
    }
}
