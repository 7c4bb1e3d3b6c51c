//! `parl demo`: one whole PARL round on loopback, OPEN to CLOSED, with a
//! report. The robots run their full work loop
//! (`parl_client::pipeline::run_robot`); the server's coordinator runs the
//! cloud steps; the operator only opens generator training.
//!
//! * [`settings`] — run sizes (`--tiny`, `--quick`, default);
//! * [`worlds`] — each robot's own data and held-out set from the world;
//! * [`server`] — the in-process `parl-server` and the operator's round control;
//! * [`round`] — one round on loopback (shared with `parl experiment`);
//! * `parl_client::pipeline` — what each robot does, over gRPC;
//! * [`baselines`] — centralised IL, the cross-environment matrix and the
//!   references (the expert, the assisted policy in closed loop);
//! * [`privacy`] — the audit that no stored artifact holds a frame;
//! * [`fidelity`] — how often the paintings look like their robot's style;
//! * [`report`], [`charts`] — `report.md`, PNGs and the stdout summary;
//! * [`results`] — `results.json`, the same numbers for programs.

pub mod baselines;
pub mod charts;
pub mod cloud;
pub mod fidelity;
pub mod grid;
pub mod privacy;
pub mod report;
pub mod results;
pub mod round;
pub mod server;
pub mod settings;
pub mod worlds;

use std::path::PathBuf;
use std::time::Instant;

use anyhow::{Context, Result};
use parl_client::pipeline::RobotOutcome;
use parl_client::pipeline::data::RobotData;
use parl_proto::v1::RoundStage;
use parl_server::domain::LabelWeighting;

use settings::{DemoSettings, ROBOT_ENVIRONMENTS};

/// `parl demo` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct DemoArgs {
    /// CI size: ≤ 3 minutes on 2 cores (release).
    #[arg(long, conflicts_with = "tiny")]
    pub quick: bool,
    /// Test size: 16×32 frames, 40 per robot, 1 epoch (seconds).
    #[arg(long)]
    pub tiny: bool,
    /// Report directory (replaced files inside; other files kept).
    #[arg(long, default_value = "demo-out")]
    pub out: PathBuf,
    /// Master seed (worlds, initialisation, shuffling, scenarios).
    #[arg(long, default_value_t = 0)]
    pub seed: u64,
    /// Override the preset's labeller epochs (0: robots label with their
    /// local policy unadapted), for ablations.
    #[arg(long)]
    pub labeller_epochs: Option<usize>,
    /// Override the preset's cloud epochs of the assisted policy, for
    /// ablations and development runs.
    #[arg(long)]
    pub assisted_epochs: Option<u32>,
    /// Override the preset's DAT generator and discriminators (`tiny`:
    /// ngf 4, one residual block, ndf 4; `small`: ngf 16, three residual
    /// blocks, ndf 16), for ablations and development runs.
    #[arg(long, value_enum)]
    pub model_preset: Option<ModelPreset>,
    /// How the cloud weighs the robots' label votes on a map (`equal`: the
    /// plain median, for the ablation).
    #[arg(long, value_enum, default_value_t = LabelWeighting::Experience)]
    pub label_weighting: LabelWeighting,
}

/// The DAT model presets `--model-preset` offers (`parl_dat::Config::preset`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, clap::ValueEnum)]
pub enum ModelPreset {
    /// ngf 4, one residual block, ndf 4.
    Tiny,
    /// ngf 16, three residual blocks, ndf 16.
    Small,
    /// ngf 32, four residual blocks, ndf 32.
    #[value(name = "two_core")]
    TwoCore,
}

impl ModelPreset {
    /// The preset's name in a round config.
    pub fn name(self) -> &'static str {
        match self {
            Self::Tiny => "tiny",
            Self::Small => "small",
            Self::TwoCore => "two_core",
        }
    }
}

/// Everything a demo run produced, for the report.
#[derive(Debug)]
pub struct DemoRun {
    /// Its sizes.
    pub settings: DemoSettings,
    /// The command line.
    pub command: String,
    /// The round.
    pub round_id: u64,
    /// Stages the round went through, oldest first (proto names).
    pub stages: Vec<String>,
    /// Work items queued at the end: (kind, state) per item.
    pub pending_work: Vec<(String, String)>,
    /// Per robot, in environment order.
    pub robots: Vec<(worlds::RobotWorld, RobotOutcome)>,
    /// Centralised IL.
    pub centralised: baselines::Centralised,
    /// The expert and the assisted policy in closed loop, per robot.
    pub references: Vec<baselines::RobotReference>,
    /// Local policies across environments.
    pub cross: baselines::CrossEnvironment,
    /// The privacy audit.
    pub privacy: privacy::PrivacyAudit,
    /// What the cloud did, from its stored artifacts.
    pub cloud: cloud::CloudOutcome,
    /// How often the cloud's paintings look like the robot whose style they
    /// were painted in (`None`: not measured).
    pub fidelity: Option<crate::fidelity::StyleFidelity>,
    /// Seconds per phase, and "total".
    pub seconds: Vec<(String, f64)>,
}

impl DemoRun {
    /// Wall-clock seconds of the whole run.
    pub fn wall_seconds(&self) -> f64 {
        self.seconds
            .iter()
            .find(|(n, _)| n == "total")
            .map_or(0.0, |(_, s)| *s)
    }

    /// Its numbers for `results.json`.
    pub fn results(&self) -> results::RunResults {
        results::RunResults {
            seed: self.settings.seed,
            commit: results::BUILD_COMMIT.to_owned(),
            wall_s: self.wall_seconds(),
            robots: results::collect(&self.robots, &self.centralised, &self.references),
            style_fidelity: self.fidelity.as_ref().map(results::StyleResults::of),
        }
    }
}

fn settings_for(args: &DemoArgs) -> DemoSettings {
    let mut settings = if args.tiny {
        DemoSettings::tiny(args.seed)
    } else if args.quick {
        DemoSettings::quick(args.seed)
    } else {
        DemoSettings::full(args.seed)
    };
    if let Some(epochs) = args.labeller_epochs {
        settings.labeller_epochs = epochs;
    }
    if let Some(epochs) = args.assisted_epochs {
        settings.round.assisted_policy_epochs = epochs;
    }
    if let Some(preset) = args.model_preset {
        settings.round.model_preset = preset.name();
    }
    settings.round.label_weighting = args.label_weighting;
    settings
}

fn phase(seconds: &mut Vec<(String, f64)>, name: &str, started: Instant) {
    let s = started.elapsed().as_secs_f64();
    tracing::info!(phase = name, seconds = format!("{s:.1}"), "phase done");
    seconds.push((name.to_owned(), s));
}

/// Pixel identities of every robot's frames (training, held-out and
/// validation), for the privacy audit.
fn robot_frame_digests(
    robots: &[(worlds::RobotWorld, RobotOutcome)],
) -> Result<std::collections::HashSet<[u8; 32]>> {
    let mut digests = std::collections::HashSet::new();
    for (world, _) in robots {
        let data = world.load_data(None)?;
        digests.extend(privacy::frame_digests(
            data.train
                .iter()
                .chain(&data.heldout)
                .chain(&data.validation)
                .map(|s| &s.rgb),
        ));
    }
    Ok(digests)
}

/// Runs the demo and writes the report.
pub async fn run(args: DemoArgs) -> Result<()> {
    let wall = Instant::now();
    let settings = settings_for(&args);
    let out = args.out.clone();
    // Fresh robot state each run: no resume from an older demo's checkpoints.
    for stale in ["robots", "work", "centralised_checkpoint"] {
        let p = out.join(stale);
        if p.exists() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut seconds = Vec::new();

    tracing::info!(
        preset = settings.preset,
        "stage 1/6: generating the robots' worlds"
    );
    let started = Instant::now();
    let worlds_made = worlds::fleet(&settings, ROBOT_ENVIRONMENTS.len(), &out.join("robots"))?;
    phase(&mut seconds, "worlds", started);

    tracing::info!(
        "stage 2/6: parl-server on loopback and a round; stage 3/6: robots join, train local IL, evaluate; then generator training and uploads"
    );
    let started = Instant::now();
    let inputs = worlds_made
        .into_iter()
        .map(|w| {
            let data = w.load_data(None)?;
            Ok((w, data))
        })
        .collect::<Result<Vec<_>>>()?;
    let finished = round::run(&settings, inputs, &out).await?;
    phase(&mut seconds, "robots", started);
    let round::FinishedRound {
        server,
        operator,
        round_id,
        model,
        robots,
        ..
    } = finished;

    let round = server::round(&operator, round_id).await?;
    let mut stages: Vec<String> = round
        .history
        .iter()
        .map(|t| {
            RoundStage::try_from(t.to)
                .map_or("UNKNOWN", |s| s.as_str_name())
                .to_owned()
        })
        .collect();
    stages.dedup();
    let pending_work = server::work_items(&operator, round.id)
        .await?
        .iter()
        .map(|w| {
            (
                parl_proto::v1::WorkKind::try_from(w.kind)
                    .map_or("UNKNOWN", |k| k.as_str_name())
                    .to_owned(),
                parl_proto::v1::WorkState::try_from(w.state)
                    .map_or("UNKNOWN", |k| k.as_str_name())
                    .to_owned(),
            )
        })
        .collect();

    tracing::info!("stage 4/6: privacy audit of the stored artifacts");
    let frames = robot_frame_digests(&robots)?;
    let privacy = privacy::audit(&operator, round.id, &frames).await?;
    let cloud = cloud::read(&operator, round.id, &robots).await?;
    let assisted = baselines::assisted_policy(&operator, round.id, &model.policy).await?;
    let painted = if settings.style_classifier_steps > 0 {
        Some(
            fidelity::paintings_by_robot(
                &operator,
                &cloud.quality,
                &robots,
                (settings.height, settings.width),
            )
            .await?,
        )
    } else {
        None
    };

    tracing::info!(
        "stage 5/6: baselines (centralised IL on pooled frames, cross-environment) and references (the expert, the assisted policy in closed loop)"
    );
    let started = Instant::now();
    let robot_data: Vec<(String, RobotData)> = robots
        .iter()
        .map(|(w, _)| {
            // The robot's validation set (or the same split it set aside), so
            // centralised IL chooses its epoch on the pooled validation
            // frames as local IL does.
            let mut data = w.load_data(None)?;
            data.set_aside_validation();
            Ok((w.name.clone(), data))
        })
        .collect::<Result<_>>()?;
    let cfg = round::pipeline_config(
        &settings,
        round.id,
        out.join("work"),
        settings.seed,
        &round::environments(&robots),
    );
    let policy = model.policy.clone();
    let checkpoint = out.join("centralised_checkpoint");
    let policies = robots
        .iter()
        .map(|(w, o)| {
            Ok((
                w.name.clone(),
                baselines::load_policy(&o.policy_path, &policy)?,
            ))
        })
        .collect::<Result<Vec<_>>>()?;
    let (centralised, cross, references, robot_data) =
        tokio::task::spawn_blocking(move || -> Result<_> {
            let centralised = baselines::centralised(&robot_data, &cfg, &policy, &checkpoint)?;
            let cross = baselines::cross_environment(&policies, &robot_data, &cfg, &policy)?;
            let references = baselines::references(Some(&assisted), &robot_data, &cfg, &policy);
            Ok((centralised, cross, references, robot_data))
        })
        .await??;
    phase(&mut seconds, "baselines", started);
    server.stop().await?;

    let started = Instant::now();
    let fidelity = match painted {
        Some(painted) => {
            let (policy, sizes) = (model.policy.clone(), fidelity::sizes(&settings));
            let environments: Vec<String> =
                robots.iter().map(|(w, _)| w.environment.clone()).collect();
            let measured = tokio::task::spawn_blocking(move || {
                fidelity::measure(&robot_data, &environments, &painted, &policy, sizes)
            })
            .await??;
            phase(&mut seconds, "style fidelity", started);
            Some(measured)
        }
        None => None,
    };

    tracing::info!("stage 6/6: writing the report");
    seconds.push(("total".into(), wall.elapsed().as_secs_f64()));
    let run = DemoRun {
        settings,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        round_id: round.id,
        stages,
        pending_work,
        robots,
        centralised,
        cross,
        references,
        privacy,
        cloud,
        fidelity,
        seconds,
    };
    report::write(&out, &run)?;
    results::write(&out, &run.results())?;
    println!("{}", report::summary(&run));
    println!("report: {}", out.join("report.md").display());
    println!("results: {}", out.join(results::FILE).display());
    Ok(())
}
