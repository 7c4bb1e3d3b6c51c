//! One PARL round on loopback, shared by `parl demo` (one round) and
//! `parl experiment` (many): a fresh in-process server, every robot's full
//! work loop (`parl_client::pipeline::run_robot`) over gRPC, and the
//! operator opening generator training once all joined. The server's
//! coordinator runs the round to CLOSED; the server is left running so the
//! caller can read the round's artifacts before stopping it.

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use parl_client::Connection;
use parl_client::pipeline::data::RobotData;
use parl_client::pipeline::training::{TrainingConfig, ValidationDrives};
use parl_client::pipeline::{PipelineConfig, RobotOutcome, round_model, run_robot};
use parl_proto::v1::RoundStage;

use super::server::{self, DemoServer};
use super::settings::DemoSettings;
use super::worlds::RobotWorld;

/// A round that reached CLOSED, with its server still up.
#[derive(Debug)]
pub struct FinishedRound {
    /// The in-process server (its SQLite file is `server.db`).
    pub server: DemoServer,
    /// An operator connection to it.
    pub operator: Connection,
    /// The round.
    pub round_id: u64,
    /// Every network of the round (the robots' and the cloud's).
    pub model: parl_dat::Config,
    /// Per robot, in the order given.
    pub robots: Vec<(RobotWorld, RobotOutcome)>,
    /// Seconds from the round's start to CLOSED.
    pub seconds: f64,
}

impl FinishedRound {
    /// Stops the server (the round's database stays on disk).
    pub async fn stop(self) -> Result<()> {
        self.server.stop().await
    }
}

/// The environments of `robots`, in order: where centralised IL's
/// validation drives go.
pub fn environments<T>(robots: &[(RobotWorld, T)]) -> Vec<&str> {
    robots.iter().map(|(w, _)| w.environment.as_str()).collect()
}

/// Mixed into the master seed for the validation drives, so that they never
/// drive the scenarios the closed-loop results are reported on.
const VALIDATION_DRIVE_SALT: u64 = 0xd21e_5a17;

/// The robots' pipeline settings for one run size; `seed` seeds the robot's
/// initialisation and shuffling; a policy's validation drives go through
/// `drive_environments` (the robot's own, or every robot's for centralised
/// IL).
pub fn pipeline_config(
    s: &DemoSettings,
    round_id: u64,
    work_dir: PathBuf,
    seed: u64,
    drive_environments: &[&str],
) -> PipelineConfig {
    let validation_drives = (s.validation_drives > 0).then(|| ValidationDrives {
        environments: drive_environments.iter().map(|e| e.to_string()).collect(),
        seed: s.seed ^ VALIDATION_DRIVE_SALT,
        episodes_per_task: s.validation_drives,
    });
    PipelineConfig {
        training: TrainingConfig {
            epochs: s.epochs,
            batch_size: s.batch_size,
            learning_rate: s.learning_rate,
            seed,
            progress: false,
            balance_tasks: s.balance_tasks,
            validation_drives,
            colour_jitter: s.colour_jitter,
        },
        closed_loop_episodes: s.closed_loop_episodes,
        closed_loop_seed: s.seed,
        labeller_epochs: s.labeller_epochs,
        ..PipelineConfig::new(round_id, work_dir)
    }
}

/// The operator's part: wait for every robot to join, then open generator
/// training. From there the server's coordinator runs the round; the robots
/// return when it is CLOSED (or FAILED).
async fn drive_round(
    operator: &Connection,
    round_id: u64,
    robots: usize,
    alive: impl Fn() -> bool,
) -> Result<()> {
    server::wait_joined(operator, round_id, robots, &alive).await?;
    tracing::info!(round = round_id, "all robots joined");
    server::advance(
        operator,
        round_id,
        RoundStage::GeneratorTraining,
        "all robots joined",
    )
    .await?;
    Ok(())
}

/// Runs one round with `robots` (each robot's world and the data it brings)
/// on a fresh server whose database lives in `dir`; robot work directories
/// go under `dir/work`. Robot `i` trains with seed `settings.robot_seed(i)`.
pub async fn run(
    settings: &DemoSettings,
    robots: Vec<(RobotWorld, RobotData)>,
    dir: &Path,
) -> Result<FinishedRound> {
    let started = Instant::now();
    std::fs::create_dir_all(dir).with_context(|| format!("creating {}", dir.display()))?;
    // LOCAL_POLICY uploads are checked against the round's own policy shapes.
    let policy = settings.policy()?;
    let server = DemoServer::start(dir, &policy).await?;
    let operator = server.operator().await?;
    let round = server::start_round(&operator, robots.len() as u32, settings).await?;
    let model = round_model(round.id, &round.config.clone().unwrap_or_default())?;
    tracing::info!(url = %server.url, db = %server.db.display(), round = round.id, robots = robots.len(), "round OPEN");

    let mut tasks = Vec::new();
    for (i, (world, data)) in robots.into_iter().enumerate() {
        let conn = server.register(&world.name).await?;
        let cfg = pipeline_config(
            settings,
            round.id,
            dir.join("work").join(&world.name),
            settings.robot_seed(i),
            &[world.environment.as_str()],
        );
        tasks.push(tokio::spawn(async move {
            let outcome = run_robot(&conn, &world.name, data, &cfg).await?;
            anyhow::Ok((world, outcome))
        }));
    }
    let alive = || tasks.iter().all(|t| !t.is_finished());
    let driven = drive_round(&operator, round.id, tasks.len(), alive).await;
    if let Err(e) = &driven {
        // Robots wait for work until the round ends: end it, so they stop.
        let reason = format!("operator: {e:#}");
        if let Err(failed) = server::advance(&operator, round.id, RoundStage::Failed, &reason).await
        {
            tracing::warn!(%failed, "could not fail the round");
        }
    }
    let mut finished = Vec::new();
    for t in tasks {
        finished.push(t.await.context("robot task")??);
    }
    driven?;
    Ok(FinishedRound {
        server,
        operator,
        round_id: round.id,
        model,
        robots: finished,
        seconds: started.elapsed().as_secs_f64(),
    })
}
