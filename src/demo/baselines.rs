//! References computed in the demo process, outside the privacy boundary on
//! purpose: centralised IL (one PilotNet on every robot's raw frames pooled,
//! what PARL must not do, the upper reference of paper Tables IV/V) and the
//! cross-environment matrix (each robot's local policy on every
//! environment's held-out set), which shows that the data islands are real.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::Device;
use parl_client::pipeline::PipelineConfig;
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::evaluation::{self, ClosedLoopScores, OfflineReport};
use parl_client::pipeline::training::{EpochSelection, TrainedPolicy};
use parl_dat::checkpoint::{ParameterSet, var_builder_from};
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_sim::dataset::Sample;
use serde::Serialize;

/// A reference policy (centralised IL, FedAvg), scored on one robot's
/// held-out split.
#[derive(Debug, Clone, Serialize)]
pub struct RobotScore {
    /// The robot whose held-out split it is.
    pub robot: String,
    /// Offline scores.
    pub offline: OfflineReport,
    /// Closed loop in the robot's environment.
    pub closed_loop: Option<ClosedLoopScores>,
}

/// Centralised IL: its training curve and its scores per robot.
#[derive(Debug, Clone, Serialize)]
pub struct Centralised {
    /// Pooled training frames.
    pub train_frames: usize,
    /// Mean MSE per epoch.
    pub epoch_losses: Vec<f32>,
    /// The epoch kept, chosen on the robots' validation splits pooled.
    pub selection: Option<EpochSelection>,
    /// Per robot.
    pub scores: Vec<RobotScore>,
}

/// Trains centralised IL on all robots' training frames (same recipe as
/// local IL) and scores it on each robot's held-out split.
pub fn centralised(
    robots: &[(String, RobotData)],
    cfg: &PipelineConfig,
    policy: &PolicyConfig,
    checkpoint: &Path,
) -> Result<Centralised> {
    let pooled = robots.iter().flat_map(|(_, d)| d.train.iter());
    let train_frames = robots.iter().map(|(_, d)| d.train.len()).sum();
    let mut on_epoch = |epoch: usize, mse: f32| {
        tracing::info!(epoch, of = cfg.training.epochs, mse, "centralised IL epoch");
    };
    let validation: Vec<Sample> = robots
        .iter()
        .flat_map(|(_, d)| d.validation.iter().cloned())
        .collect();
    let trained = TrainedPolicy::train_selecting(
        pooled,
        &validation,
        policy,
        &cfg.training,
        checkpoint,
        &mut on_epoch,
    )?;
    let scores = score_on_robots(trained.net(), robots, cfg, policy)?;
    Ok(Centralised {
        train_frames,
        epoch_losses: trained.epoch_losses,
        selection: trained.selection,
        scores,
    })
}

/// Scores `net` on every robot's held-out split (offline with
/// `cfg.error_threshold`) and, for world data when closed-loop episodes are
/// configured, in closed loop in the robot's environment: the same
/// measurements the robots take of local IL and PARL.
pub fn score_on_robots(
    net: &PilotNet,
    robots: &[(String, RobotData)],
    cfg: &PipelineConfig,
    policy: &PolicyConfig,
) -> Result<Vec<RobotScore>> {
    let mut scores = Vec::new();
    for (name, data) in robots {
        let offline = evaluation::offline(net, policy, &data.heldout, cfg.error_threshold)?;
        let closed_loop = data
            .world_environment
            .as_deref()
            .and_then(parl_sim::environments::by_name)
            .filter(|_| cfg.closed_loop_episodes > 0)
            .map(|env| {
                evaluation::closed_loop(
                    net,
                    policy,
                    &env,
                    cfg.closed_loop_seed,
                    cfg.closed_loop_episodes,
                )
            });
        scores.push(RobotScore {
            robot: name.clone(),
            offline,
            closed_loop,
        });
    }
    Ok(scores)
}

/// Loads a local policy file the way the cloud would read the uploaded
/// LOCAL_POLICY: names and shapes checked against the preset.
pub fn load_policy(path: &Path, config: &PolicyConfig) -> Result<PilotNet> {
    let device = Device::Cpu;
    let tensors = candle_core::safetensors::load(path, &device)
        .with_context(|| format!("reading {}", path.display()))?;
    let params: ParameterSet = tensors.into_iter().collect();
    let specs = PilotNet::tensor_specs(config)?;
    let vb = var_builder_from(&params, &specs, &device)?;
    Ok(PilotNet::new(config, vb)?)
}

/// `matrix[i][j]`: robot i's local policy on environment j's held-out set.
#[derive(Debug, Clone, Serialize)]
pub struct CrossEnvironment {
    /// Robot names (rows).
    pub policies: Vec<String>,
    /// Environment names (columns).
    pub environments: Vec<String>,
    /// Overall offline scores.
    pub matrix: Vec<Vec<evaluation::OfflineScore>>,
}

/// Scores every local policy on every robot's held-out set.
pub fn cross_environment(
    policies: &[(String, PilotNet)],
    robots: &[(String, RobotData)],
    cfg: &PipelineConfig,
    policy: &PolicyConfig,
) -> Result<CrossEnvironment> {
    let mut matrix = Vec::new();
    for (_, net) in policies {
        let mut row = Vec::new();
        for (_, data) in robots {
            row.push(evaluation::offline(net, policy, &data.heldout, cfg.error_threshold)?.overall);
        }
        matrix.push(row);
    }
    Ok(CrossEnvironment {
        policies: policies.iter().map(|(n, _)| n.clone()).collect(),
        environments: robots
            .iter()
            .map(|(n, d)| d.world_environment.clone().unwrap_or_else(|| n.clone()))
            .collect(),
        matrix,
    })
}
