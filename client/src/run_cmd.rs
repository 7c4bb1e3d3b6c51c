//! `parl-client run`: one robot's part of a round, from the command line.
//! Registers first when the state file does not exist yet (needs
//! `--enrollment-key`), then runs [`crate::pipeline::run_robot`] until the
//! round is CLOSED. Run it again after a crash: it resumes from the work
//! dir's progress file.

use std::path::{Path, PathBuf};

use anyhow::{Context, Result};
use clap::Args;

use crate::connection::Connection;
use crate::pipeline::data::{DataFormat, DataSource, RobotData};
use crate::pipeline::training::{DEFAULT_COLOUR_JITTER, TrainingConfig};
use crate::pipeline::{PipelineConfig, run_robot};
use crate::robot_state::RobotState;
use parl_dat::train::policy::ColourJitter;
use parl_proto::v1 as pb;

/// `parl-client run`.
#[derive(Debug, Args)]
pub struct RunArgs {
    /// Server URL.
    #[arg(long, env = "PARL_SERVER", default_value = "http://127.0.0.1:50051")]
    pub server: String,
    /// The robot's dataset; give it again for more directories, which are
    /// read as one robot's data (e.g. AirSim drives and Cityscapes-layout
    /// annotated frames). In our format (see `parl-client sim`):
    /// `DIR/train` + `DIR/heldout`, or one dataset whose last fifth is held
    /// out.
    #[arg(long, required = true)]
    pub data: Vec<PathBuf>,
    /// Layout of the `--data` directories: once for all, or once per
    /// `--data` in order. Cityscapes frames carry maps but no steering,
    /// AirSim frames steering but no maps; their frames are resized to the
    /// round's resolution as they are read.
    #[arg(long, value_enum)]
    pub format: Vec<DataFormat>,
    /// Round to join (must be OPEN).
    #[arg(long)]
    pub round: u64,
    /// Enrollment key, used only when the state file does not exist yet.
    #[arg(long, env = "PARL_ENROLLMENT_KEY", hide_env_values = true)]
    pub enrollment_key: Option<String>,
    /// Robot name when registering.
    #[arg(long, default_value = "robot")]
    pub name: String,
    /// Checkpoint and upload files (default: `<first --data>/parl-work`).
    #[arg(long)]
    pub work_dir: Option<PathBuf>,
    /// Local IL epochs.
    #[arg(long, default_value_t = 8)]
    pub epochs: usize,
    /// Mini-batch size.
    #[arg(long, default_value_t = 16)]
    pub batch_size: usize,
    /// Repeat the frames of rare task types in training, as `parl demo`
    /// does (frames without a task type count as one type of their own).
    #[arg(long, default_value_t = true, action = clap::ArgAction::Set)]
    pub balance_tasks: bool,
    /// Colour augmentation of training frames, as `parl demo` does: each
    /// channel's gain in 1 ± GAIN and offset in ± OFFSET (normalised [−1, 1]
    /// units); `0,0` turns it off.
    #[arg(long, value_name = "GAIN,OFFSET", default_value_t = DEFAULT_COLOUR_JITTER)]
    pub colour_jitter: ColourJitter,
    /// Closed-loop episodes per task type (world data only; 0 = none).
    #[arg(long, default_value_t = 4)]
    pub closed_loop_episodes: usize,
    /// Seed of training and closed-loop scenarios.
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Generator mini-batch size.
    #[arg(long, default_value_t = 8)]
    pub generator_batch_size: usize,
    /// Segmenter epochs (only when some frames lack semantic maps).
    #[arg(long, default_value_t = 8)]
    pub segmenter_epochs: usize,
    /// Epochs adapting a copy of the local policy to this robot's painted
    /// style before it labels (0: label with the local policy as it is).
    #[arg(long, default_value_t = 2)]
    pub labeller_epochs: usize,
    /// Draw progress bars on stderr.
    #[arg(long)]
    pub progress: bool,
    /// How to verify an `https://` server (from the global `--ca`).
    #[arg(skip)]
    pub tls: Option<crate::connection::Tls>,
}

async fn robot_connection(state: &Path, args: &RunArgs) -> Result<(RobotState, Connection)> {
    if let Ok(robot) = RobotState::load(state) {
        let conn =
            Connection::connect_with(&robot.server, Some(&robot.token), args.tls.as_ref()).await?;
        return Ok((robot, conn));
    }
    let key = args
        .enrollment_key
        .as_deref()
        .context("no robot state file: pass --enrollment-key to register")?;
    let anonymous = Connection::connect_with(&args.server, None, args.tls.as_ref()).await?;
    let registered = anonymous
        .register(key, &args.name)
        .await
        .context("register")?;
    let robot = RobotState {
        server: args.server.clone(),
        client_id: registered.client_id,
        token: registered.token,
        name: args.name.clone(),
    };
    robot.save(state)?;
    let conn = anonymous.with_token(&robot.token)?;
    Ok((robot, conn))
}

/// Runs the robot pipeline and prints its measurements.
pub async fn run(state: &Path, args: RunArgs) -> Result<()> {
    let sources = DataSource::pair(&args.data, &args.format)?;
    let (robot, conn) = robot_connection(state, &args).await?;
    let round = conn
        .robot()
        .get_round(pb::GetRoundRequest {
            round_id: args.round,
        })
        .await
        .with_context(|| format!("round {}", args.round))?
        .into_inner();
    let resolution = (round.config.as_ref()).map(|c| (c.image_height, c.image_width));
    let data = RobotData::load_sources(&sources, resolution).with_context(|| {
        let dirs: Vec<String> = args.data.iter().map(|d| d.display().to_string()).collect();
        format!("loading --data {}", dirs.join(", "))
    })?;
    let work_dir = args
        .work_dir
        .clone()
        .unwrap_or_else(|| sources[0].dir.join("parl-work"));
    let cfg = PipelineConfig {
        training: TrainingConfig {
            epochs: args.epochs,
            batch_size: args.batch_size,
            seed: args.seed,
            progress: args.progress,
            balance_tasks: args.balance_tasks,
            colour_jitter: args.colour_jitter,
            ..TrainingConfig::default()
        },
        generator_batch_size: args.generator_batch_size,
        segmenter_epochs: args.segmenter_epochs,
        labeller_epochs: args.labeller_epochs,
        closed_loop_episodes: args.closed_loop_episodes,
        closed_loop_seed: args.seed,
        ..PipelineConfig::new(args.round, work_dir)
    };
    let outcome = run_robot(&conn, &robot.name, data, &cfg).await?;
    println!("{}", serde_json::to_string_pretty(&outcome)?);
    Ok(())
}
