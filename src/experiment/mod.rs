//! `parl experiment`: the paper's comparisons, many real PARL rounds on
//! loopback (each one like `parl demo`'s: a fresh in-process server, every
//! robot's full work loop over gRPC), several seeds, and a report with
//! tables of means with 95 % confidence intervals, paired comparisons and PNG charts.
//!
//! Per seed it runs the main round (comparisons 2 and 3: local IL vs PARL
//! per environment and task type, offline and in closed loop; centralised
//! IL, FedAvg and PARL by overall MAE), then the rounds of the data-scarcity
//! curve (comparison 4, other sizes at the main fleet) and of the fleet
//! study (comparison 5, other fleets at the main size). Every method of a
//! round sees the same frames and held-out split.
//!
//! * [`settings`] — presets (`--tiny`, `--quick`, full) and the round plan;
//! * [`fedavg`] — the FedAvg baseline;
//! * [`results`] — every method's scores per robot and round (and each
//!   round's numbers in the demo's `results.json` shape,
//!   [`crate::demo::results`]);
//! * [`stats`] — means, 95 % confidence intervals and paired differences over seeds;
//! * [`tables`], [`report`] — `report.md` and its charts.

pub mod augmentation;
pub mod fedavg;
pub mod report;
pub mod results;
pub mod settings;
pub mod stats;
pub mod tables;

use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result, bail};
use parl_client::pipeline::data::{DataFormat, DataSource, RobotData, one_for_all_or_each};

use crate::demo::baselines::{self, RobotReference};
use crate::demo::results as demo_results;
use crate::demo::round::{self, FinishedRound};
use crate::demo::settings::DemoSettings;
use crate::demo::worlds::{self, RobotWorld};
use results::{RoundResult, RoundSeconds};
use settings::{ExperimentSettings, RoundPlan};

/// `parl experiment` flags.
#[derive(Debug, Clone, clap::Args)]
pub struct ExperimentArgs {
    /// CI size: ≤ 5 minutes on 2 cores (release), 2 seeds, tiny sizes.
    #[arg(long, conflicts_with = "tiny")]
    pub quick: bool,
    /// Test size: 16×32 frames, a few dozen per robot (seconds per round).
    #[arg(long)]
    pub tiny: bool,
    /// Report directory (replaced files inside; other files kept).
    #[arg(long, default_value = "experiment-out")]
    pub out: PathBuf,
    /// The robots' own datasets instead of the built-in world: one value
    /// per robot, at least 2, each a directory in a layout `parl-client run
    /// --data` reads, or several joined by `+` that are one robot's data
    /// (e.g. `drives+annotated`).
    #[arg(long, num_args = 1.., value_name = "DIR[+DIR]")]
    pub data: Vec<String>,
    /// Layout of the `--data` directories (ours, cityscapes, airsim): once
    /// for all, or once per `--data` value, `+`-joined as it is.
    #[arg(long, num_args = 1.., value_name = "FORMAT[+FORMAT]")]
    pub format: Vec<String>,
    /// Master seeds (comma-separated) instead of the preset's.
    #[arg(long, value_delimiter = ',')]
    pub seeds: Option<Vec<u64>>,
}

/// Where the robots' data comes from.
#[derive(Debug)]
pub enum Source {
    /// The built-in world: robot `i` drives in `ROBOT_ENVIRONMENTS[i % 3]`
    /// with world seed `seed · 1000 + i + 1`.
    World,
    /// The user's datasets, one per robot, loaded once.
    Datasets(Vec<(RobotWorld, RobotData)>),
}

/// Everything an experiment produced so far.
#[derive(Debug)]
pub struct Experiment {
    /// Its sizes.
    pub settings: ExperimentSettings,
    /// Where the data came from, in words.
    pub source: String,
    /// The command line.
    pub command: String,
    /// The git commit the binary was built from.
    pub commit: String,
    /// Every finished round, in run order.
    pub rounds: Vec<RoundResult>,
    /// Whether every planned round finished.
    pub complete: bool,
    /// Wall time so far, seconds.
    pub seconds: f64,
    /// Things the reader must know about the settings (capped sizes,
    /// skipped fleets).
    pub notes: Vec<String>,
}

fn settings_for(args: &ExperimentArgs) -> ExperimentSettings {
    let mut s = if args.tiny {
        ExperimentSettings::tiny()
    } else if args.quick {
        ExperimentSettings::quick()
    } else {
        ExperimentSettings::full()
    };
    if let Some(seeds) = &args.seeds {
        s.seeds = seeds.clone();
    }
    s
}

/// Each robot's data sources from `--data` and `--format` values.
fn robot_sources(data: &[String], formats: &[String]) -> Result<Vec<Vec<DataSource>>> {
    let per_robot = one_for_all_or_each(formats, data.len()).with_context(|| {
        format!(
            "{} --format values for {} --data values: give one for all, or one per --data",
            formats.len(),
            data.len()
        )
    })?;
    data.iter()
        .zip(per_robot)
        .map(|(value, formats)| {
            let dirs: Vec<PathBuf> = value.split('+').map(PathBuf::from).collect();
            let formats = formats
                .into_iter()
                .flat_map(|f| f.split('+'))
                .map(|f| {
                    <DataFormat as clap::ValueEnum>::from_str(f, true).map_err(|_| {
                        anyhow::anyhow!("--format {f:?}: not one of ours, cityscapes, airsim")
                    })
                })
                .collect::<Result<Vec<_>>>()?;
            DataSource::pair(&dirs, &formats).with_context(|| format!("--data {value}"))
        })
        .collect()
}

/// Loads the user's datasets (each must load as `parl-client run --data`
/// would load it) and fits the plan to them: the main fleet is all of them,
/// fleets larger than that are dropped.
fn load_datasets(
    values: &[String],
    formats: &[String],
    s: &mut ExperimentSettings,
    notes: &mut Vec<String>,
) -> Result<Source> {
    if values.len() < 2 {
        bail!(
            "--data needs at least 2 dataset directories (one per robot), got {}",
            values.len()
        );
    }
    let resolution = (s.base.height, s.base.width);
    let mut robots = Vec::new();
    for (i, sources) in robot_sources(values, formats)?.into_iter().enumerate() {
        let data = RobotData::load_sources(&sources, Some(resolution))
            .with_context(|| format!("loading --data {}", values[i]))?;
        let stem = sources[0].dir.file_name().map_or_else(
            || format!("dataset-{i}"),
            |n| n.to_string_lossy().into_owned(),
        );
        let world = RobotWorld {
            name: format!("robot-{}-{stem}", i + 1),
            environment: data.world_environment.clone().unwrap_or(stem),
            seed: 0,
            sources,
        };
        robots.push((world, data));
    }
    let n = robots.len();
    let dropped: Vec<usize> = s.fleets.iter().copied().filter(|&f| f > n).collect();
    s.fleets.retain(|&f| f <= n);
    if !s.fleets.contains(&n) {
        s.fleets.push(n);
    }
    s.fleets.sort_unstable();
    s.main_fleet = n;
    if !dropped.is_empty() {
        notes.push(format!(
            "Fleet sizes {dropped:?} need more than the {n} datasets given; not run."
        ));
    }
    let smallest = robots.iter().map(|(_, d)| d.train.len()).min().unwrap_or(0);
    if s.scarcity_frames.iter().any(|&f| f > smallest) {
        notes.push(format!(
            "The smallest dataset has {smallest} training frames: a size above a dataset's own count uses all of its frames."
        ));
    }
    notes.push(
        "User datasets: the scarcity sizes are evenly spaced subsets of each robot's training split; the held-out split is always the whole one. Seeds vary initialisation and shuffling, not the data.".into(),
    );
    Ok(Source::Datasets(robots))
}

/// `n` evenly spaced samples of `train` (all of them when it has ≤ n).
fn evenly_spaced<T: Clone>(train: &[T], n: usize) -> Vec<T> {
    if n >= train.len() {
        return train.to_vec();
    }
    (0..n).map(|k| train[k * train.len() / n].clone()).collect()
}

/// The robots of one round and their data.
fn round_inputs(
    source: &Source,
    settings: &DemoSettings,
    plan: RoundPlan,
    dir: &Path,
) -> Result<Vec<(RobotWorld, RobotData)>> {
    match source {
        Source::World => worlds::fleet(settings, plan.fleet, &dir.join("robots"))?
            .into_iter()
            .map(|w| {
                let data = w.load_data(None)?;
                Ok((w, data))
            })
            .collect(),
        Source::Datasets(robots) => Ok(robots
            .iter()
            .take(plan.fleet)
            .map(|(w, d)| {
                let mut data = d.clone();
                data.train = evenly_spaced(&d.train, plan.frames);
                (w.clone(), data)
            })
            .collect()),
    }
}

/// Centralised IL and FedAvg on the round's frames (offline scores; closed
/// loop is measured for the robots' own policies, the expert and the
/// assisted policy, not for these two, to save time).
async fn run_baselines(
    round_settings: &DemoSettings,
    finished: &FinishedRound,
    data: Vec<(String, RobotData)>,
    dir: &Path,
) -> Result<(baselines::Centralised, fedavg::FedAvgOutcome)> {
    let mut cfg = round::pipeline_config(
        round_settings,
        finished.round_id,
        dir.join("work"),
        round_settings.seed,
        &round::environments(&finished.robots),
    );
    cfg.closed_loop_episodes = 0;
    cfg.error_threshold = settings::ERROR_THRESHOLD;
    let policy = finished.model.policy.clone();
    let (central_dir, fedavg_dir) = (dir.join("centralised_checkpoint"), dir.join("fedavg"));
    tokio::task::spawn_blocking(move || -> Result<_> {
        let centralised = baselines::centralised(&data, &cfg, &policy, &central_dir)?;
        let fedavg = fedavg::train(&data, &cfg, &policy, &fedavg_dir)?;
        Ok((centralised, fedavg))
    })
    .await
    .context("baseline thread")?
}

/// The expert on every robot and, in rounds that measure closed loop, the
/// round's assisted policy in closed loop: with the round's own closed-loop
/// settings, so they drive the scenarios local IL and PARL drove.
async fn run_references(
    round_settings: &DemoSettings,
    finished: &FinishedRound,
    data: Vec<(String, RobotData)>,
    dir: &Path,
) -> Result<Vec<RobotReference>> {
    let cfg = round::pipeline_config(
        round_settings,
        finished.round_id,
        dir.join("work"),
        round_settings.seed,
        &round::environments(&finished.robots),
    );
    let policy = finished.model.policy.clone();
    let assisted = if cfg.closed_loop_episodes > 0 {
        Some(baselines::assisted_policy(&finished.operator, finished.round_id, &policy).await?)
    } else {
        None
    };
    tokio::task::spawn_blocking(move || {
        baselines::references(assisted.as_ref(), &data, &cfg, &policy)
    })
    .await
    .context("references thread")
}

/// Comparison 1 on a finished main round: the augmentation study, reading
/// the round's networks and labels through its operator connection.
async fn augmentation_study(
    exp: &ExperimentSettings,
    finished: &FinishedRound,
    seed: u64,
    dir: &Path,
) -> Result<augmentation::AugmentationStudy> {
    let worlds: Vec<RobotWorld> = finished.robots.iter().map(|(w, _)| w.clone()).collect();
    let work_dir = dir.join("augmentation");
    augmentation::run(&augmentation::AugmentationInputs {
        operator: &finished.operator,
        round_id: finished.round_id,
        robots: &worlds,
        seed,
        quick: exp.preset != "full",
        work_dir: &work_dir,
    })
    .await
    .context("comparison 1 (augmentation study)")
}

/// Runs one round of the plan and its baselines; returns its results.
async fn run_round(
    exp: &ExperimentSettings,
    source: &Source,
    seed: u64,
    plan: RoundPlan,
    dir: &Path,
) -> Result<RoundResult> {
    let main = plan.fleet == exp.main_fleet && plan.frames == exp.main_frames;
    let settings = exp.round(seed, plan.frames, main);
    if dir.exists() {
        std::fs::remove_dir_all(dir).with_context(|| format!("removing {}", dir.display()))?;
    }
    tracing::info!(
        seed,
        fleet = plan.fleet,
        frames = plan.frames,
        main,
        "experiment round"
    );
    let round_started = Instant::now();
    let started = Instant::now();
    let inputs = round_inputs(source, &settings, plan, dir)?;
    let data_seconds = started.elapsed().as_secs_f64();
    let data: Vec<(String, RobotData)> = inputs
        .iter()
        .map(|(w, d)| (w.name.clone(), d.clone()))
        .collect();
    let finished = round::run(&settings, inputs, dir).await?;
    let round_seconds = finished.seconds;

    // Comparison 1 runs on the main round while its server, operator
    // connection and the robots' data are still up.
    let started = Instant::now();
    let augmentation = if main {
        Some(augmentation_study(exp, &finished, seed, dir).await?)
    } else {
        None
    };
    let augmentation_seconds = started.elapsed().as_secs_f64();

    let started = Instant::now();
    let references = run_references(&settings, &finished, data.clone(), dir).await?;
    let reference_seconds = started.elapsed().as_secs_f64();

    let started = Instant::now();
    let (centralised, fedavg) = run_baselines(&settings, &finished, data, dir).await?;
    let baseline_seconds = started.elapsed().as_secs_f64();
    let robots = results::collect(&finished.robots, &centralised, &fedavg, &references);
    let by_robot = demo_results::collect(&finished.robots, &centralised, &references);
    finished.stop().await?;
    // The report needs none of the round's files; keep the database only.
    for bulky in [
        "work",
        "robots",
        "centralised_checkpoint",
        "fedavg",
        "augmentation",
    ] {
        let p = dir.join(bulky);
        if p.exists() {
            std::fs::remove_dir_all(&p).with_context(|| format!("removing {}", p.display()))?;
        }
    }
    let total = round_started.elapsed().as_secs_f64();
    let run_results = demo_results::RunResults {
        seed,
        commit: demo_results::BUILD_COMMIT.to_owned(),
        wall_s: total,
        robots: by_robot,
        // The augmentation study measures style fidelity per seed.
        style_fidelity: None,
    };
    demo_results::write(dir, &run_results)?;
    Ok(RoundResult {
        seed,
        plan,
        robots,
        seconds: RoundSeconds {
            data: data_seconds,
            round: round_seconds,
            baselines: baseline_seconds,
            augmentation: augmentation_seconds,
            references: reference_seconds,
            total,
        },
        augmentation,
        results: run_results,
    })
}

/// Runs the experiment and writes the report (after every seed, so an
/// interrupted run leaves the report of the seeds it finished).
pub async fn run(args: ExperimentArgs) -> Result<()> {
    let wall = Instant::now();
    let mut settings = settings_for(&args);
    let mut notes = Vec::new();
    let (source, source_words) = if args.data.is_empty() {
        (
            Source::World,
            format!(
                "built-in world; robot i drives in {} (cycled) with world seed seed·1000 + i + 1, so a fleet of 5 repeats suburb and downtown in differently seeded worlds",
                crate::demo::settings::ROBOT_ENVIRONMENTS.join(", ")
            ),
        )
    } else {
        let source = load_datasets(&args.data, &args.format, &mut settings, &mut notes)?;
        let dirs = args.data.join(", ");
        (source, format!("user datasets: {dirs}"))
    };
    let out = args.out.clone();
    std::fs::create_dir_all(&out).with_context(|| format!("creating {}", out.display()))?;
    let mut experiment = Experiment {
        settings: settings.clone(),
        source: source_words,
        command: std::env::args().collect::<Vec<_>>().join(" "),
        commit: demo_results::BUILD_COMMIT.to_owned(),
        rounds: Vec::new(),
        complete: false,
        seconds: 0.0,
        notes,
    };
    let plans = settings.rounds();
    for &seed in &settings.seeds {
        for &plan in &plans {
            let dir = out
                .join("rounds")
                .join(format!("seed-{seed}"))
                .join(format!("robots-{}-frames-{}", plan.fleet, plan.frames));
            let result = match run_round(&settings, &source, seed, plan, &dir).await {
                Ok(result) => result,
                // One failed round (e.g. a farm that kept no label) must not
                // discard the others: the report names it and its cells stay
                // unmeasured.
                Err(e) => {
                    tracing::warn!(seed, fleet = plan.fleet, frames = plan.frames, error = %format!("{e:#}"), "round failed");
                    experiment.notes.push(format!(
                        "**Round failed**: seed {seed}, {} robots × {} frames: {e:#}. Its cells are –.",
                        plan.fleet, plan.frames
                    ));
                    continue;
                }
            };
            tracing::info!(
                seed,
                fleet = plan.fleet,
                frames = plan.frames,
                seconds = format!("{:.1}", result.seconds.round + result.seconds.baselines),
                "round done"
            );
            experiment.rounds.push(result);
        }
        experiment.seconds = wall.elapsed().as_secs_f64();
        report::write(&out, &experiment)?;
    }
    experiment.complete = true;
    experiment.seconds = wall.elapsed().as_secs_f64();
    report::write(&out, &experiment)?;
    println!("{}", report::summary(&experiment));
    println!("report: {}", out.join("report.md").display());
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn evenly_spaced_subsets_span_the_set() {
        let v: Vec<usize> = (0..10).collect();
        assert_eq!(evenly_spaced(&v, 5), vec![0, 2, 4, 6, 8]);
        assert_eq!(evenly_spaced(&v, 3), vec![0, 3, 6]);
        assert_eq!(evenly_spaced(&v, 20), v);
    }
}
