//! The robot's side of a PARL round, stage by stage, through the gRPC
//! contract (design, "A round"):
//!
//! 1. join the round;
//! 2. train the local IL policy on the robot's own frames ([`training`]);
//! 3. evaluate it offline on the held-out split per task type and, for world
//!    data, in closed loop ([`evaluation`]);
//! 4. upload the semantic + instance map bundle ([`map_bundle`], never
//!    frames), dataset statistics, the local policy and the metrics.
//!
//! Not in this slice (they need the cloud pipeline): federated generator
//! training (TRAIN_GENERATOR items), head and discriminator uploads,
//! labelling tasks, and fine-tuning the assisted policy. Each will be one
//! more stage function here, driven by the work items the server leases.

pub mod data;
pub mod evaluation;
pub mod map_bundle;
pub mod training;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::time::Instant;

use parl_dat::policy::PolicyConfig;
use parl_proto::v1::{self as pb, ArtifactKind};
use serde::Serialize;

use crate::connection::Connection;
use crate::transfer::{TransferError, upload_file};
use data::{DataError, RobotData};
use evaluation::{ClosedLoopScores, OfflineReport};
use map_bundle::MapBundleError;
use training::{TrainedPolicy, TrainingConfig};

/// Why the pipeline stopped.
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The robot's data.
    #[error("data: {0}")]
    Data(#[from] DataError),
    /// Building the map bundle.
    #[error("map bundle: {0}")]
    MapBundle(#[from] MapBundleError),
    /// A transfer.
    #[error("upload: {0}")]
    Transfer(#[from] TransferError),
    /// A call the server refused.
    #[error("server: {0}")]
    Server(#[from] tonic::Status),
    /// Local files.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Metrics could not be serialised.
    #[error("metrics: {0}")]
    Json(#[from] serde_json::Error),
    /// A training or evaluation thread panicked.
    #[error("worker thread: {0}")]
    Worker(String),
}

/// How a robot runs its part of the round.
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    /// The round to take part in.
    pub round_id: u64,
    /// PilotNet geometry (its resolution is the one frames are fed at).
    pub policy: PolicyConfig,
    /// Local IL training.
    pub training: TrainingConfig,
    /// |torque error| above this is an offline error (0.1).
    pub error_threshold: f32,
    /// Closed-loop episodes per task type (0 skips closed loop).
    pub closed_loop_episodes: usize,
    /// Seeds the closed-loop scenarios.
    pub closed_loop_seed: u64,
    /// Where the robot keeps its checkpoint and the files it uploads.
    pub work_dir: PathBuf,
}

/// The policy preset for a frame resolution: the tiny PilotNet at 16×32,
/// PilotNet's five convolutions otherwise.
pub fn policy_for_resolution(height: usize, width: usize) -> PolicyConfig {
    let tiny = PolicyConfig::tiny();
    if (height, width) == (tiny.height, tiny.width) {
        tiny
    } else {
        PolicyConfig {
            height,
            width,
            ..PolicyConfig::two_core()
        }
    }
}

/// One artifact the robot uploaded.
#[derive(Debug, Clone, Serialize)]
pub struct Uploaded {
    /// Its kind (proto name).
    pub kind: String,
    /// Its id.
    pub sha256: String,
    /// Bytes.
    pub size: u64,
}

/// What the robot did and measured in the round.
#[derive(Debug, Clone, Serialize)]
pub struct RobotOutcome {
    /// Robot name.
    pub name: String,
    /// Its id on the server.
    pub client_id: u64,
    /// Training frames.
    pub train_frames: usize,
    /// Held-out frames.
    pub heldout_frames: usize,
    /// Training frames per task type (the robot's situation mix).
    pub train_tasks: BTreeMap<String, usize>,
    /// Mean MSE per epoch of local IL.
    pub epoch_losses: Vec<f32>,
    /// Local IL on the held-out split.
    pub offline: OfflineReport,
    /// Local IL in closed loop (world data only).
    pub closed_loop: Option<ClosedLoopScores>,
    /// Frames in the uploaded map bundle.
    pub bundle_frames: usize,
    /// Uploads, in order.
    pub uploads: Vec<Uploaded>,
    /// The local policy file (safetensors) on the robot.
    pub policy_path: PathBuf,
    /// Seconds per stage.
    pub seconds: BTreeMap<String, f64>,
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Io {
        path: path.to_owned(),
        source,
    }
}

async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, PipelineError> + Send + 'static,
) -> Result<T, PipelineError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| PipelineError::Worker(e.to_string()))?
}

/// Runs the robot's stages of round `cfg.round_id` on `conn` (a robot
/// connection) with `data`; `name` labels log lines.
pub async fn run_robot(
    conn: &Connection,
    name: &str,
    data: RobotData,
    cfg: &PipelineConfig,
) -> Result<RobotOutcome, PipelineError> {
    let mut seconds = BTreeMap::new();
    let mut robot = conn.robot();
    let me = robot.who_am_i(pb::WhoAmIRequest {}).await?.into_inner();
    robot
        .join_round(pb::JoinRoundRequest {
            round_id: cfg.round_id,
        })
        .await?;
    tracing::info!(robot = name, round = cfg.round_id, "joined round");
    std::fs::create_dir_all(&cfg.work_dir).map_err(io(&cfg.work_dir))?;

    let data = Arc::new(data);
    let started = Instant::now();
    let trained = {
        let (data, cfg, name) = (Arc::clone(&data), cfg.clone(), name.to_owned());
        blocking(move || train_logged(&name, &data, &cfg)).await?
    };
    seconds.insert("train".into(), started.elapsed().as_secs_f64());

    let started = Instant::now();
    let trained = Arc::new(trained);
    let (offline, closed_loop) = {
        let (data, cfg, trained) = (Arc::clone(&data), cfg.clone(), Arc::clone(&trained));
        blocking(move || evaluate(&data, &cfg, &trained)).await?
    };
    seconds.insert("evaluate".into(), started.elapsed().as_secs_f64());
    tracing::info!(
        robot = name,
        mae = offline.overall.mae,
        error_rate = offline.overall.error_rate,
        closed_loop_failure = closed_loop.as_ref().map(|c| c.overall_failure_rate),
        "evaluated local IL on held-out data"
    );

    let started = Instant::now();
    let files = write_artifacts(&data, cfg, &trained, &offline, closed_loop.as_ref())?;
    let mut uploads = Vec::new();
    for (path, kind) in &files.uploads {
        let response = upload_file(conn, path, *kind, cfg.round_id).await?;
        let info = response.artifact.unwrap_or_default();
        tracing::info!(
            robot = name,
            kind = kind.as_str_name(),
            size = info.size,
            "uploaded"
        );
        uploads.push(Uploaded {
            kind: kind.as_str_name().to_owned(),
            sha256: info.sha256,
            size: info.size,
        });
    }
    seconds.insert("upload".into(), started.elapsed().as_secs_f64());

    Ok(RobotOutcome {
        name: name.to_owned(),
        client_id: me.client_id,
        train_frames: data.train.len(),
        heldout_frames: data.heldout.len(),
        train_tasks: task_counts(&data.train),
        epoch_losses: trained.epoch_losses.clone(),
        offline,
        closed_loop,
        bundle_frames: files.bundle_frames,
        uploads,
        policy_path: files.policy_path,
        seconds,
    })
}

/// Trains epoch by epoch through the checkpoint directory, so every epoch
/// is logged and a restarted robot resumes after its last finished epoch.
fn train_logged(
    name: &str,
    data: &RobotData,
    cfg: &PipelineConfig,
) -> Result<TrainedPolicy, PipelineError> {
    let checkpoint = cfg.work_dir.join("local_il_checkpoint");
    let mut on_epoch = |epoch: usize, mse: f32| {
        tracing::info!(
            robot = name,
            epoch,
            of = cfg.training.epochs,
            mse,
            "local IL epoch"
        );
    };
    Ok(TrainedPolicy::train(
        &data.train,
        &cfg.policy,
        &cfg.training,
        &checkpoint,
        &mut on_epoch,
    )?)
}

fn evaluate(
    data: &RobotData,
    cfg: &PipelineConfig,
    trained: &TrainedPolicy,
) -> Result<(OfflineReport, Option<ClosedLoopScores>), PipelineError> {
    let offline = evaluation::offline(
        trained.net(),
        &cfg.policy,
        &data.heldout,
        cfg.error_threshold,
    )?;
    let env = data
        .world_environment
        .as_deref()
        .and_then(parl_sim::environments::by_name);
    let closed_loop = match env {
        Some(env) if cfg.closed_loop_episodes > 0 => Some(evaluation::closed_loop(
            trained.net(),
            &cfg.policy,
            &env,
            cfg.closed_loop_seed,
            cfg.closed_loop_episodes,
        )),
        _ => None,
    };
    Ok((offline, closed_loop))
}

fn task_counts(samples: &[parl_sim::dataset::Sample]) -> BTreeMap<String, usize> {
    let mut counts = BTreeMap::new();
    for s in samples {
        if let Some(t) = s.task {
            *counts.entry(t.as_str().to_owned()).or_default() += 1;
        }
    }
    counts
}

struct ArtifactFiles {
    uploads: Vec<(PathBuf, ArtifactKind)>,
    bundle_frames: usize,
    policy_path: PathBuf,
}

/// Writes what the robot uploads into its work dir: map bundle, dataset
/// stats, local policy, metrics. None of them holds a frame.
fn write_artifacts(
    data: &RobotData,
    cfg: &PipelineConfig,
    trained: &TrainedPolicy,
    offline: &OfflineReport,
    closed_loop: Option<&ClosedLoopScores>,
) -> Result<ArtifactFiles, PipelineError> {
    let dir = &cfg.work_dir;
    let write = |file: &str, bytes: &[u8]| -> Result<PathBuf, PipelineError> {
        let path = dir.join(file);
        std::fs::write(&path, bytes).map_err(io(&path))?;
        Ok(path)
    };
    let (bundle, bundle_frames) = map_bundle::build(data.train_with_maps())?;
    let bundle_path = write("map_bundle.parlbndl", &bundle)?;
    let stats = serde_json::json!({
        "train_frames": data.train.len(),
        "heldout_frames": data.heldout.len(),
        "frames_with_maps": bundle_frames,
        "train_tasks": task_counts(&data.train),
        "environment": data.world_environment.clone().unwrap_or_default(),
    });
    let stats_path = write("dataset_stats.json", &serde_json::to_vec_pretty(&stats)?)?;
    let policy_path = write("local_policy.safetensors", &trained.safetensors()?)?;
    let mut metrics = serde_json::json!({
        "policy": "local_il",
        "epochs": cfg.training.epochs,
        "final_train_mse": trained.epoch_losses.last().copied().unwrap_or(0.0),
        "offline": offline,
    });
    if let Some(cl) = closed_loop {
        metrics["closed_loop"] = serde_json::to_value(cl)?;
    }
    let metrics_path = write("metrics.json", &serde_json::to_vec_pretty(&metrics)?)?;
    Ok(ArtifactFiles {
        uploads: vec![
            (bundle_path, ArtifactKind::MapBundle),
            (stats_path, ArtifactKind::DatasetStats),
            (policy_path.clone(), ArtifactKind::LocalPolicy),
            (metrics_path, ArtifactKind::Metrics),
        ],
        bundle_frames,
        policy_path,
    })
}
