//! `parl-client sim …`: the built-in driving world from the command line.
//!
//! * `sim list` — the environments and how they differ;
//! * `sim generate --env NAME --frames N --seed S --out DIR` — a robot's own data
//!   (or, with `--balanced`, a balanced evaluation set) in our dataset format;
//! * `sim preview --out grid.png` — frame | semantic | instance per environment
//!   and task type, for a person to look at.

use std::path::PathBuf;

use anyhow::{Context, bail};
use clap::{Args, Subcommand};
use indicatif::{ProgressBar, ProgressStyle};
use parl_sim::dataset::ours::DatasetWriter;
use parl_sim::environments::{self, Environment};
use parl_sim::frames::{Frame, Recorder, RecordingConfig, balanced_eval_set};

use crate::pipeline::dagger::{DaggerConfig, Learner, record_with_recovery};
use crate::pipeline::training::TrainingConfig;
use parl_sim::preview::preview_grid;

/// `parl-client sim`.
#[derive(Debug, Args)]
pub struct SimArgs {
    #[command(subcommand)]
    pub command: SimCommand,
}

#[derive(Debug, Subcommand)]
pub enum SimCommand {
    /// List the built-in environments.
    List,
    /// Generate frames with maps and expert labels in our dataset format.
    Generate(GenerateArgs),
    /// Write a preview grid (frame | semantic | instance per environment).
    Preview(PreviewArgs),
}

#[derive(Debug, Args)]
pub struct GenerateArgs {
    /// Environment name (see `sim list`).
    #[arg(long)]
    pub env: String,
    /// Number of frames.
    #[arg(long, default_value_t = 1000)]
    pub frames: usize,
    /// World seed (same seed, same frames).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Output directory (created).
    #[arg(long)]
    pub out: PathBuf,
    /// Frame height in pixels.
    #[arg(long, default_value_t = parl_sim::render::DEFAULT_HEIGHT)]
    pub height: u32,
    /// Frame width in pixels.
    #[arg(long, default_value_t = parl_sim::render::DEFAULT_WIDTH)]
    pub width: u32,
    /// A balanced evaluation set (equal turn / obstacle / straight frames;
    /// `--frames` is rounded down to a multiple of 3) instead of free driving.
    #[arg(long)]
    pub balanced: bool,
    /// Write frames and labels only (no semantic / instance maps).
    #[arg(long)]
    pub no_maps: bool,
    /// DART noise injection: standard deviation (rad) of the perturbation
    /// added to the steering the expert executes while recording (labels stay
    /// the expert's clean action), so the data shows recoveries; 0 records
    /// the expert's own path only.
    #[arg(long, default_value_t = parl_sim::frames::DEFAULT_STEER_NOISE)]
    pub steer_noise: f32,
    /// Share of the frames rendered from a side view: the camera shifted
    /// across the lane and turned, labelled with the expert's action there
    /// (0: the driven pose only).
    #[arg(long, default_value_t = parl_sim::frames::DEFAULT_SIDE_VIEWS)]
    pub side_views: f32,
    /// Share of the frames on the approach to a stopped car rendered from
    /// where a lane change begun late would be (the blocked lane, heading
    /// along the road), labelled with the expert's action there.
    #[arg(long, default_value_t = parl_sim::frames::DEFAULT_LATE_VIEWS)]
    pub late_views: f32,
    /// DAgger: after the expert's recording, this many iterations in which a
    /// policy trained on every frame so far drives new roads of the
    /// environment and the expert labels the states it visits (0: off).
    #[arg(long, default_value_t = 0)]
    pub dagger_iterations: usize,
    /// Share of `--frames` recorded while the DAgger learner drives.
    #[arg(long, default_value_t = DaggerConfig::default().learner_share)]
    pub dagger_share: f32,
    /// Probability that the expert steers a step instead of the learner (β).
    #[arg(long, default_value_t = DaggerConfig::default().expert_share)]
    pub dagger_expert_share: f32,
    /// Training epochs of each DAgger learner.
    #[arg(long, default_value_t = DaggerConfig::default().training.epochs)]
    pub dagger_epochs: usize,
    /// The DAgger learner: `pilotnet` or `tiny`, at the frame size.
    #[arg(long, default_value = "pilotnet")]
    pub policy_preset: String,
}

#[derive(Debug, Args)]
pub struct PreviewArgs {
    /// Output PNG.
    #[arg(long, default_value = "grid.png")]
    pub out: PathBuf,
    #[arg(long, default_value_t = 1)]
    pub seed: u64,
    #[arg(long, default_value_t = parl_sim::render::DEFAULT_HEIGHT)]
    pub height: u32,
    #[arg(long, default_value_t = parl_sim::render::DEFAULT_WIDTH)]
    pub width: u32,
}

pub fn run(args: SimArgs) -> anyhow::Result<()> {
    match args.command {
        SimCommand::List => {
            list();
            Ok(())
        }
        SimCommand::Generate(g) => generate(&g),
        SimCommand::Preview(p) => preview(&p),
    }
}

fn environment(name: &str) -> anyhow::Result<Environment> {
    match environments::by_name(name) {
        Some(env) => Ok(env),
        None => bail!(
            "unknown environment {name:?}; built-in: {}",
            environments::ENVIRONMENT_NAMES.join(", ")
        ),
    }
}

fn list() {
    println!(
        "{:<10} {:>6} {:>8} {:>8} {:>9} {:>7}  {:<24} description",
        "name", "lane m", "traffic", "obst/km", "peds/100m", "sharp%", "rare here"
    );
    for env in environments::all() {
        let s = &env.stats;
        println!(
            "{:<10} {:>6.1} {:>8} {:>8.0} {:>9.1} {:>7.0}  {:<24} {}",
            env.name,
            s.lane_width,
            s.traffic_cars,
            s.obstacles_per_100m * 10.0,
            s.pedestrians_per_100m,
            100.0 * s.curve_prob * s.sharp_prob,
            env.rare,
            env.description
        );
    }
}

fn progress(n: usize) -> ProgressBar {
    let bar = ProgressBar::new(n as u64);
    if let Ok(style) = ProgressStyle::with_template(
        "{spinner} {wide_bar} {pos}/{len} frames ({per_sec}, eta {eta})",
    ) {
        bar.set_style(style);
    }
    bar
}

fn generate(g: &GenerateArgs) -> anyhow::Result<()> {
    let env = environment(&g.env)?;
    if !(0.0..=0.4).contains(&g.steer_noise) {
        bail!(
            "--steer-noise {} is outside [0, 0.4] rad (0.4 rad is full lock)",
            g.steer_noise
        );
    }
    if !(0.0..=1.0).contains(&g.side_views) {
        bail!("--side-views {} is outside [0, 1]", g.side_views);
    }
    if !(0.0..=1.0).contains(&g.late_views) {
        bail!("--late-views {} is outside [0, 1]", g.late_views);
    }
    if g.height < 8 || g.width < 8 {
        bail!(
            "frame size {}x{} too small (at least 8x8)",
            g.height,
            g.width
        );
    }
    let mut writer = DatasetWriter::create(&g.out, g.height, g.width)
        .with_context(|| format!("creating dataset in {}", g.out.display()))?;
    let frames: Box<dyn Iterator<Item = Frame>> = if g.balanced {
        Box::new(balanced_eval_set(&env, g.seed, g.frames / 3, g.height, g.width).into_iter())
    } else {
        let cfg = RecordingConfig {
            height: g.height,
            width: g.width,
            steer_noise: g.steer_noise,
            side_views: g.side_views,
            late_views: g.late_views,
            ..RecordingConfig::default()
        };
        if g.dagger_iterations == 0 {
            Box::new(Recorder::new(&env, g.seed, cfg).take(g.frames))
        } else {
            Box::new(dagger_frames(g, &env, cfg)?.into_iter())
        }
    };
    let total = if g.balanced {
        g.frames / 3 * 3
    } else {
        g.frames
    };
    let bar = progress(total);
    for frame in frames {
        if g.no_maps {
            let sample = parl_sim::dataset::Sample {
                semantic: None,
                instance: None,
                ..parl_sim::dataset::Sample::from(frame)
            };
            writer.push(&sample)?;
        } else {
            writer.push_frame(&frame)?;
        }
        bar.inc(1);
    }
    bar.finish_and_clear();
    let manifest = writer.finish()?;
    println!(
        "wrote {} frames of {} ({}x{}) to {}",
        manifest.frames,
        env.name,
        manifest.height,
        manifest.width,
        g.out.display()
    );
    Ok(())
}

/// The expert's recording plus `--dagger-iterations` learner-driven ones.
fn dagger_frames(
    g: &GenerateArgs,
    env: &Environment,
    cfg: RecordingConfig,
) -> anyhow::Result<Vec<Frame>> {
    let policy = parl_dat::policy::PolicyConfig::preset(&g.policy_preset)?;
    let policy = parl_dat::policy::PolicyConfig {
        height: g.height as usize,
        width: g.width as usize,
        ..policy
    };
    policy.conv_output().with_context(|| {
        format!(
            "--policy-preset {} at {}x{}",
            g.policy_preset, g.height, g.width
        )
    })?;
    let dagger = DaggerConfig {
        iterations: g.dagger_iterations,
        learner_share: g.dagger_share,
        expert_share: g.dagger_expert_share,
        training: TrainingConfig {
            epochs: g.dagger_epochs,
            seed: g.seed,
            ..TrainingConfig::default()
        },
    };
    dagger.validate()?;
    let scratch = tempfile::tempdir().context("creating a scratch directory")?;
    Ok(record_with_recovery(
        env,
        g.seed,
        g.frames,
        cfg,
        &dagger,
        Learner {
            policy: &policy,
            scratch: scratch.path(),
        },
        &mut |iteration, frames| eprintln!("DAgger iteration {iteration}: {frames} frames"),
    )?)
}

fn preview(p: &PreviewArgs) -> anyhow::Result<()> {
    let grid = preview_grid(&environments::all(), p.seed, p.height, p.width);
    grid.save(&p.out)
        .with_context(|| format!("writing {}", p.out.display()))?;
    println!(
        "wrote {} ({}x{}): rows = environment x task (turn, obstacle, straight), columns = frame | semantic | instance",
        p.out.display(),
        grid.width(),
        grid.height()
    );
    Ok(())
}
