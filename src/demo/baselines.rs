//! References computed in the demo process, outside the privacy boundary on
//! purpose: centralised IL (one PilotNet on every robot's raw frames pooled,
//! what PARL must not do, the upper reference of paper Tables IV/V) and the
//! cross-environment matrix (each robot's local policy on every
//! environment's held-out set), which shows that the data islands are real;
//! and the references the robots' policies are read against: the expert (the
//! demonstrator, in the same closed-loop scenarios) and the cloud's assisted
//! policy in closed loop before any robot fine-tunes it.

use std::path::Path;

use anyhow::{Context, Result};
use candle_core::Device;
use parl_client::Connection;
use parl_client::pipeline::PipelineConfig;
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::evaluation::{self, ClosedLoopScores, OfflineReport};
use parl_client::pipeline::training::{EpochSelection, TrainedPolicy};
use parl_dat::checkpoint::{ParameterSet, var_builder_from};
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_proto::v1::ArtifactKind;
use parl_sim::dataset::Sample;
use parl_sim::environments::Environment;
use parl_sim::world::Task;
use serde::Serialize;

use super::cloud::only_artifact;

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
        let closed_loop =
            closed_loop_env(data, cfg).map(|env| closed_loop_of(net, policy, &env, cfg));
        scores.push(RobotScore {
            robot: name.clone(),
            offline,
            closed_loop,
        });
    }
    Ok(scores)
}

/// The environment a robot's policies drive in, in closed loop: its world's,
/// when it has one and closed-loop episodes are configured.
fn closed_loop_env(data: &RobotData, cfg: &PipelineConfig) -> Option<Environment> {
    data.world_environment
        .as_deref()
        .and_then(parl_sim::environments::by_name)
        .filter(|_| cfg.closed_loop_episodes > 0)
}

/// `net` in closed loop in `env`, with the seed and episodes the robots use.
fn closed_loop_of(
    net: &PilotNet,
    policy: &PolicyConfig,
    env: &Environment,
    cfg: &PipelineConfig,
) -> ClosedLoopScores {
    evaluation::closed_loop(
        net,
        policy,
        env,
        cfg.closed_loop_seed,
        cfg.closed_loop_episodes,
    )
}

/// The reference drivers on one robot, and what its world says about it.
#[derive(Debug, Clone, Serialize)]
pub struct RobotReference {
    /// The robot.
    pub robot: String,
    /// Task types rare in its environment's own recording (world data; none
    /// for a user's dataset, whose mix the demo does not know).
    pub rare: Vec<Task>,
    /// The expert on the held-out split (against its own labels: 0).
    pub expert_offline: OfflineReport,
    /// The expert in closed loop (world data, episodes configured).
    pub expert_closed_loop: Option<ClosedLoopScores>,
    /// The cloud's assisted policy, before the robot fine-tunes it, in
    /// closed loop (offline the robot measured it itself:
    /// `ParlScores::assisted_before_fine_tune`).
    pub assisted_closed_loop: Option<ClosedLoopScores>,
}

/// The expert and the cloud's `assisted` policy on every robot, with the
/// error threshold, closed-loop seed, episodes and resolution the robots
/// measure their own policies with, so every policy drives the same
/// scenarios. `assisted` is `None` when the round has none to measure.
pub fn references(
    assisted: Option<&PilotNet>,
    robots: &[(String, RobotData)],
    cfg: &PipelineConfig,
    policy: &PolicyConfig,
) -> Vec<RobotReference> {
    robots
        .iter()
        .map(|(name, data)| {
            let world = data
                .world_environment
                .as_deref()
                .and_then(parl_sim::environments::by_name);
            let env = closed_loop_env(data, cfg);
            RobotReference {
                robot: name.clone(),
                rare: world.map_or_else(Vec::new, |w| w.rare_tasks.to_vec()),
                expert_offline: evaluation::expert_offline(&data.heldout, cfg.error_threshold),
                expert_closed_loop: env.as_ref().map(|env| {
                    evaluation::expert_closed_loop(
                        policy,
                        env,
                        cfg.closed_loop_seed,
                        cfg.closed_loop_episodes,
                    )
                }),
                assisted_closed_loop: assisted
                    .zip(env.as_ref())
                    .map(|(net, env)| closed_loop_of(net, policy, env, cfg)),
            }
        })
        .collect()
}

/// The round's ASSISTED_POLICY, downloaded from the server as an operator
/// may and loaded like a robot loads it.
pub async fn assisted_policy(
    operator: &Connection,
    round_id: u64,
    config: &PolicyConfig,
) -> Result<PilotNet> {
    let bytes = only_artifact(operator, round_id, ArtifactKind::AssistedPolicy).await?;
    policy_from_bytes(&bytes, config).context("the round's ASSISTED_POLICY")
}

/// Loads a local policy file the way the cloud would read the uploaded
/// LOCAL_POLICY: names and shapes checked against the preset.
pub fn load_policy(path: &Path, config: &PolicyConfig) -> Result<PilotNet> {
    let bytes = std::fs::read(path).with_context(|| format!("reading {}", path.display()))?;
    policy_from_bytes(&bytes, config).with_context(|| format!("loading {}", path.display()))
}

/// A policy from safetensors bytes: names and shapes checked against the
/// preset.
fn policy_from_bytes(bytes: &[u8], config: &PolicyConfig) -> Result<PilotNet> {
    let device = Device::Cpu;
    let tensors = candle_core::safetensors::load_buffer(bytes, &device)?;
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
