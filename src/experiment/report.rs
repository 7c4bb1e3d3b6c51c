//! The experiment's report directory: `report.md` (settings, seeds, the
//! command, the commit, every comparison's tables, where PARL loses, wall
//! times), its PNG charts, and `results.json` with every measurement.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use parl_sim::world::Task;

use serde::Serialize;

use super::Experiment;
use super::augmentation;
use super::results::{Method, RoundResult};
use super::settings::ExperimentSettings;
use super::stats::Verdict;
use super::tables::{self, MethodTable, Unit};
use crate::demo::charts;

/// The charts `write` draws.
pub const CHARTS: [&str; 5] = [
    "error_rate.png",
    "closed_loop.png",
    "mae_per_environment.png",
    "scarcity.png",
    "fleet.png",
];

/// All result tables, built once per write.
struct Tables {
    offline: MethodTable,
    closed_loop: MethodTable,
    mae: MethodTable,
    scarcity: MethodTable,
    scarcity_error: MethodTable,
    fleet: MethodTable,
}

impl Tables {
    fn of(exp: &Experiment) -> Self {
        Self {
            offline: tables::offline_error(exp),
            closed_loop: tables::closed_loop(exp),
            mae: tables::mae_per_environment(exp),
            scarcity: tables::scarcity(exp),
            scarcity_error: tables::scarcity_error(exp),
            fleet: tables::fleet(exp),
        }
    }
}

fn seconds_where(exp: &Experiment, pick: impl Fn(usize, usize) -> bool) -> f64 {
    exp.rounds
        .iter()
        .filter(|r| pick(r.plan.fleet, r.plan.frames))
        .map(|r| r.seconds.data + r.seconds.round + r.seconds.references + r.seconds.baselines)
        .sum()
}

/// The error threshold the robots and baselines scored with (from the
/// measurements themselves).
fn threshold(exp: &Experiment) -> Option<f32> {
    exp.rounds
        .iter()
        .flat_map(|r| &r.robots)
        .flat_map(|r| r.offline.values())
        .map(|o| o.threshold)
        .next()
}

fn settings_section(exp: &Experiment) -> String {
    let s = &exp.settings;
    let b = &s.base;
    let k = &b.round;
    let list = |v: &[usize]| {
        v.iter()
            .map(|x| x.to_string())
            .collect::<Vec<_>>()
            .join(", ")
    };
    let rows = [
        ("preset", s.preset.to_string()),
        (
            "seeds",
            s.seeds
                .iter()
                .map(|x| x.to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ),
        ("data", exp.source.clone()),
        ("frame size", format!("{}×{}", b.height, b.width)),
        (
            "main rounds (comparisons 2, 3)",
            format!(
                "{} robots × {} training frames each",
                s.main_fleet, s.main_frames
            ),
        ),
        (
            "data scarcity (comparison 4)",
            format!(
                "{} training frames per robot, {} robots",
                list(&s.scarcity_frames),
                s.main_fleet
            ),
        ),
        (
            "fleet sizes (comparison 5)",
            format!(
                "{} robots, {} training frames each",
                list(&s.fleets),
                s.main_frames
            ),
        ),
        (
            "held-out frames per robot",
            format!(
                "{} (balanced: {} per task type; the same for every size and method)",
                3 * b.heldout_per_task,
                b.heldout_per_task
            ),
        ),
        (
            "policy training (local IL, centralised IL, fine-tuning)",
            format!(
                "{} epochs, batch {}, Adam lr {}",
                b.epochs, b.batch_size, b.learning_rate
            ),
        ),
        (
            "FedAvg",
            format!(
                "{} rounds × 1 local epoch per robot from one common initialisation, sample-weighted average",
                b.epochs
            ),
        ),
        (
            "closed loop",
            format!(
                "episodes per task type: {}, in the main rounds (local IL and PARL)",
                s.closed_loop_episodes
            ),
        ),
        (
            "offline error",
            threshold(exp).map_or("–".into(), |t| format!("\\|torque error\\| > {t}")),
        ),
        (
            "round",
            format!(
                "model preset `{}`, {} generator sub-rounds × {} local epochs, {} maps per robot augmented with {} instances each, filter threshold {}, aggregation bound {}, assisted policy {} epochs, fine-tuning {} epochs",
                k.model_preset,
                k.generator_sub_rounds,
                k.generator_local_epochs,
                k.augment_maps_per_robot,
                k.instances_per_map,
                k.filter_threshold,
                k.aggregation_bound,
                k.assisted_policy_epochs,
                k.fine_tune_epochs
            ),
        ),
    ];
    let mut md = String::from("| setting | value |\n|---|---|\n");
    for (k, v) in rows {
        let _ = writeln!(md, "| {k} | {v} |");
    }
    for note in &exp.notes {
        let _ = writeln!(md, "\n{note}");
    }
    md
}

fn paired_section(t: &Tables) -> String {
    let checks: [(&str, &MethodTable, Method); 9] = [
        (
            "offline error rate (comparison 2)",
            &t.offline,
            Method::LocalIl,
        ),
        (
            "closed-loop failure rate (comparison 2)",
            &t.closed_loop,
            Method::LocalIl,
        ),
        (
            "MAE per environment (comparison 3)",
            &t.mae,
            Method::LocalIl,
        ),
        ("MAE per environment (comparison 3)", &t.mae, Method::FedAvg),
        (
            "MAE per environment (comparison 3)",
            &t.mae,
            Method::Centralised,
        ),
        (
            "MAE per data set size (comparison 4)",
            &t.scarcity,
            Method::LocalIl,
        ),
        (
            "MAE per data set size (comparison 4)",
            &t.scarcity,
            Method::FedAvg,
        ),
        (
            "MAE per fleet size (comparison 5)",
            &t.fleet,
            Method::LocalIl,
        ),
        (
            "MAE per fleet size (comparison 5)",
            &t.fleet,
            Method::FedAvg,
        ),
    ];
    let mut md = String::from(
        "PARL against each rival, column by column, from the tables above: the paired difference PARL − rival over the seeds where both ran, its mean and 95 % confidence interval (Student's t over the seeds' differences). Lower is better, so PARL **beats** the rival only where the whole interval is below 0 and **loses** only where it is above 0; otherwise the seeds show no difference.\n",
    );
    for (what, table, rival) in checks {
        let rows = table.compare(Method::Parl, rival);
        let count = |v: Verdict| rows.iter().filter(|r| r.paired.verdict == v).count();
        let _ = writeln!(
            md,
            "\n### {what}: PARL vs {}\n\nPARL beats it in {} of {} columns and loses in {}.\n\n| column | PARL | {} | PARL − {} [95 % CI] | verdict |\n|---|---:|---:|---:|---|",
            rival.label(),
            count(Verdict::Beats),
            rows.len(),
            count(Verdict::Loses),
            rival.label(),
            rival.label(),
        );
        let Unit { scale, digits } = table.unit;
        for r in &rows {
            let verdict = match r.paired.verdict {
                Verdict::Unresolved => Verdict::Unresolved.label().to_owned(),
                v => format!("**{}**", v.label()),
            };
            let _ = writeln!(
                md,
                "| {} | {} | {} | {} | {verdict} |",
                r.column,
                r.ours,
                r.theirs,
                r.paired.format(scale, digits)
            );
        }
    }
    md
}

/// Bytes per robot in the main rounds, mean over seeds: the PARL round
/// against FedAvg of the same policy.
fn communication_section(exp: &Experiment) -> String {
    let mut md = String::from(
        "Bytes each robot sent and received in the main round (mean over seeds), as `parl-client` recorded every upload and download (generator sub-rounds, maps, painted images to label, the assisted policy), against FedAvg of the same policy, which sends and receives the policy's parameters in each of its rounds (its rounds × the robot's LOCAL_POLICY upload, each way).\n\n| robot | environment | PARL sent (B) | PARL received (B) | FedAvg sent = received (B) | PARL total / FedAvg total |\n|---|---|---:|---:|---:|---:|\n",
    );
    for (robot, env) in tables::main_robots(exp) {
        let rows: Vec<_> = tables::seeds(exp)
            .into_iter()
            .filter_map(|seed| tables::main_round(exp, seed))
            .filter_map(|r| r.robots.iter().find(|x| x.robot == robot))
            .map(|x| x.communication)
            .collect();
        if rows.is_empty() {
            continue;
        }
        let mean = |v: Vec<u64>| v.iter().sum::<u64>() as f64 / v.len() as f64;
        let sent = mean(rows.iter().map(|c| c.parl_sent).collect());
        let received = mean(rows.iter().map(|c| c.parl_received).collect());
        // Only where every seed's robot uploaded a local policy.
        let fedavg = rows
            .iter()
            .map(|c| c.fedavg_each_way)
            .collect::<Option<Vec<u64>>>()
            .map(mean);
        let _ = writeln!(
            md,
            "| {robot} | {env} | {sent:.0} | {received:.0} | {} | {} |",
            fedavg.map_or("–".into(), |f| format!("{f:.0}")),
            fedavg.filter(|&f| f > 0.).map_or("–".into(), |f| format!(
                "{:.2}",
                (sent + received) / (2. * f)
            ))
        );
    }
    md
}

fn wall_time_section(exp: &Experiment) -> String {
    let s = &exp.settings;
    let (main_fleet, main_frames) = (s.main_fleet, s.main_frames);
    let parts = [
        (
            "comparisons 2 and 3 (main rounds; also the main points of 4 and 5)",
            seconds_where(exp, |f, n| f == main_fleet && n == main_frames),
        ),
        (
            "comparison 4 (other data set sizes)",
            seconds_where(exp, |f, n| f == main_fleet && n != main_frames),
        ),
        (
            "comparison 5 (other fleet sizes)",
            seconds_where(exp, |f, n| f != main_fleet && n == main_frames),
        ),
        ("whole run", exp.seconds),
    ];
    let mut md = String::from("| part | seconds |\n|---|---:|\n");
    for (k, v) in parts {
        let _ = writeln!(md, "| {k} | {v:.1} |");
    }
    md.push_str(
        "\n| seed | robots | frames per robot | data s | PARL round s (incl. local IL) | expert + assisted closed loop s | centralised IL + FedAvg s | augmentation study s | total s |\n|---:|---:|---:|---:|---:|---:|---:|---:|---:|\n",
    );
    for r in &exp.rounds {
        let _ = writeln!(
            md,
            "| {} | {} | {} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} | {:.1} |",
            r.seed,
            r.plan.fleet,
            r.plan.frames,
            r.seconds.data,
            r.seconds.round,
            r.seconds.references,
            r.seconds.baselines,
            r.seconds.augmentation,
            r.seconds.total
        );
    }
    md
}

fn markdown(exp: &Experiment, t: &Tables) -> String {
    let mut md = String::from("# PARL experiment report\n\n");
    let done = tables::seeds(exp);
    if exp.complete {
        let planned = exp.settings.rounds().len() * exp.settings.seeds.len();
        let _ = writeln!(
            md,
            "All {planned} planned rounds ran: {} finished, {} failed.\n",
            exp.rounds.len(),
            planned - exp.rounds.len().min(planned)
        );
    } else {
        let _ = writeln!(
            md,
            "**Partial run**: {} rounds so far, seeds {:?} finished of {:?}.\n",
            exp.rounds.len(),
            done,
            exp.settings.seeds
        );
    }
    let _ = writeln!(
        md,
        "Command: `{}`\n\nCommit: `{}`\n\nMachine-readable: `results.json` holds every measurement (`rounds`, one entry per finished round), and each entry's `results` holds that round's numbers in the shape `parl demo` writes (seed, commit, wall_s, per robot its rare task types and every policy's scores per task type: `docs/results-json.md`); the same object is the round directory's own `rounds/seed-S/robots-F-frames-N/results.json`. In this shape centralised IL has no closed loop (the experiment drives only the robots' own policies, the expert and the assisted policy), and rounds outside comparisons 2 and 3 have none at all; FedAvg is in `rounds[].robots`.\n",
        exp.command, exp.commit
    );
    let _ = writeln!(md, "## Settings\n\n{}", settings_section(exp));
    md.push_str(
        "## Methods\n\nEvery round is a real PARL round on loopback: a fresh `parl-server` (SQLite), each robot running `parl_client::pipeline::run_robot` over gRPC, the server's cloud coordinator running every cloud step to CLOSED. On the same frames and held-out splits:\n\n\
- **local IL**: each robot's own PilotNet on its own frames (measured by the robot in the round);\n\
- **assisted (before fine-tuning)**: the cloud's assisted policy, trained on the labelled augmented set;\n\
- **PARL**: the assisted policy fine-tuned by each robot on its own frames (measured by the robot);\n\
- **FedAvg**: the standard federated baseline — robots share weights, not frames (see Settings);\n\
- **centralised IL**: one PilotNet on all robots' raw frames pooled — what PARL must not do; the upper reference.\n\n\
Rows per seed are single runs; the **mean ± 95 % CI** row is over seeds (the half-width of the mean's 95 % confidence interval, Student's t with seeds − 1 degrees of freedom). Lower is better everywhere.\n\n",
    );
    md.push_str(&augmentation_section(exp));
    md.push_str("## Comparison 2: local IL vs PARL (paper Tables II and IV)\n\n### Offline error % (share of held-out frames over the threshold)\n\n");
    md.push_str(&t.offline.markdown());
    md.push_str("\n![offline error rate](error_rate.png)\n\n### Closed-loop failure % (lane departure, collision or timeout in forced scenarios)\n\n");
    md.push_str(&t.closed_loop.markdown());
    md.push_str("\n![closed-loop failure rate](closed_loop.png)\n\n## Comparison 3: centralised IL, FedAvg and PARL (paper Table V)\n\nOverall torque MAE on each robot's held-out split; `mean` is over the robots.\n\n");
    md.push_str(&t.mae.markdown());
    md.push_str("\n![MAE per environment](mae_per_environment.png)\n\n## Comparison 4: data scarcity\n\nMean over the robots of the overall held-out MAE, per training-set size of each robot (every method at the same sizes).\n\n");
    md.push_str(&t.scarcity.markdown());
    md.push_str("\nMean overall error %:\n\n");
    md.push_str(&t.scarcity_error.markdown());
    md.push_str("\n![data scarcity](scarcity.png)\n\n## Comparison 5: fleet size\n\nMean over the robots of the overall held-out MAE, per number of robots in the round.\n\n");
    md.push_str(&t.fleet.markdown());
    md.push_str("\n![fleet size](fleet.png)\n\n## PARL against each rival, paired by seed\n\n");
    md.push_str(&paired_section(t));
    let _ = writeln!(md, "\n## Communication\n\n{}", communication_section(exp));
    let _ = writeln!(md, "\n## Wall time\n\n{}", wall_time_section(exp));
    md.push_str("\nEvery measurement is also in `results.json`.\n");
    md
}

/// Mean over seeds and robots of `method`'s rate per task type (and "all")
/// in the main rounds, for the bar charts.
fn task_means(table: &MethodTable, method: Method) -> Vec<f32> {
    let tasks: Vec<&str> = Task::ALL
        .iter()
        .map(|t| t.as_str())
        .chain(["all"])
        .collect();
    tasks
        .iter()
        .map(|task| {
            let cells: Vec<f64> = table
                .columns
                .iter()
                .enumerate()
                .filter(|(_, c)| c.ends_with(&format!(" {task}")))
                .filter_map(|(c, _)| table.summary(method, c).map(|m| m.mean))
                .collect();
            if cells.is_empty() {
                0.0
            } else {
                (100.0 * cells.iter().sum::<f64>() / cells.len() as f64) as f32
            }
        })
        .collect()
}

fn draw(out: &Path, exp: &Experiment, t: &Tables) -> Result<()> {
    let task_groups: Vec<String> = Task::ALL
        .iter()
        .map(|t| t.as_str().to_owned())
        .chain(["all".to_owned()])
        .collect();
    for (file, title, table) in [
        (
            CHARTS[0],
            "Offline error % per task type (mean over robots and seeds)",
            &t.offline,
        ),
        (
            CHARTS[1],
            "Closed-loop failure % per task type (mean over robots and seeds)",
            &t.closed_loop,
        ),
    ] {
        let series: Vec<(String, Vec<f32>)> = [Method::LocalIl, Method::Parl]
            .iter()
            .map(|&m| (m.label().to_owned(), task_means(table, m)))
            .collect();
        charts::grouped_bars(&out.join(file), title, "%", &task_groups, &series)?;
    }
    let series: Vec<(String, Vec<f32>)> = t
        .mae
        .methods
        .iter()
        .map(|&m| {
            let values = (0..t.mae.columns.len())
                .map(|c| t.mae.summary(m, c).map_or(0.0, |s| s.mean as f32))
                .collect();
            (m.label().to_owned(), values)
        })
        .collect();
    charts::grouped_bars(
        &out.join(CHARTS[2]),
        "Held-out torque MAE per environment (mean over seeds)",
        "MAE",
        &t.mae.columns,
        &series,
    )?;
    let s = &exp.settings;
    for (file, title, x_desc, table, xs) in [
        (
            CHARTS[3],
            "Data scarcity: held-out MAE (± std over seeds)",
            "training frames per robot",
            &t.scarcity,
            s.scarcity_frames
                .iter()
                .map(|&f| f as f64)
                .collect::<Vec<_>>(),
        ),
        (
            CHARTS[4],
            "Fleet size: held-out MAE (± std over seeds)",
            "robots in the round",
            &t.fleet,
            s.fleets.iter().map(|&f| f as f64).collect(),
        ),
    ] {
        let series: Vec<(String, charts::MeanStdPoints)> = table
            .methods
            .iter()
            .map(|&m| {
                let points = (0..table.columns.len())
                    .map(|c| table.summary(m, c).map(|s| (s.mean, s.std)))
                    .collect();
                (m.label().to_owned(), points)
            })
            .collect();
        charts::lines_with_error_bars(&out.join(file), title, x_desc, "MAE", &xs, &series)?;
    }
    Ok(())
}

/// The directory of one seed's augmentation charts, relative to the report.
fn augmentation_dir(seed: u64) -> String {
    format!("augmentation-seed-{seed}")
}

/// Comparison 1: the augmentation study of every seed's main round, each
/// with its charts (drawn by [`write`]).
fn augmentation_section(exp: &Experiment) -> String {
    let mut md = String::from(
        "## Comparison 1: augmentation (paper Tables I and III, made quantitative)\n\n\
         Measured on each seed's main round, from the networks and labels that round stored.\n\n",
    );
    let studies: Vec<_> = exp
        .rounds
        .iter()
        .filter_map(|r| r.augmentation.as_ref().map(|a| (r.seed, a)))
        .collect();
    if studies.is_empty() {
        md.push_str("No main round finished, so no study ran.\n\n");
    }
    for (seed, study) in studies {
        let dir = augmentation_dir(seed);
        let body = augmentation::markdown(study).replacen("## ", &format!("### Seed {seed}: "), 1);
        let _ = writeln!(
            md,
            "{}\n![augmentation MAE]({dir}/augmentation_mae.png) ![augmentation error rate]({dir}/augmentation_error_rate.png)\n\n![augmentation quality]({dir}/augmentation_quality.png)\n\n![augmentation samples]({dir}/augmentation_samples.png)\n",
            body.replace("\n### ", "\n#### ")
        );
    }
    md
}

/// The experiment's `results.json`.
#[derive(Debug, Serialize)]
struct ResultsFile<'a> {
    settings: &'a ExperimentSettings,
    command: &'a str,
    commit: &'a str,
    /// Whether every planned round ran.
    complete: bool,
    /// Wall time so far.
    seconds: f64,
    /// Every finished round, each with its `results` in the demo's shape.
    rounds: &'a [RoundResult],
}

/// Writes `report.md`, the charts and `results.json` into `out`.
pub fn write(out: &Path, exp: &Experiment) -> Result<()> {
    let t = Tables::of(exp);
    draw(out, exp, &t)?;
    for r in &exp.rounds {
        if let Some(study) = &r.augmentation {
            let dir = out.join(augmentation_dir(r.seed));
            std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
            augmentation::charts(study, &dir)?;
        }
    }
    let json = out.join("results.json");
    let body = serde_json::to_vec_pretty(&ResultsFile {
        settings: &exp.settings,
        command: &exp.command,
        commit: &exp.commit,
        complete: exp.complete,
        seconds: exp.seconds,
        rounds: &exp.rounds,
    })?;
    std::fs::write(&json, body).with_context(|| format!("writing {}", json.display()))?;
    let path = out.join("report.md");
    std::fs::write(&path, markdown(exp, &t))
        .with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}

/// What is printed at the end of a run.
pub fn summary(exp: &Experiment) -> String {
    let t = Tables::of(exp);
    format!(
        "\nPARL experiment ({} preset, seeds {:?}), {} rounds in {:.1} s\n\nOverall held-out MAE per environment:\n\n{}\nPARL against each rival, paired by seed:\n\n{}",
        exp.settings.preset,
        tables::seeds(exp),
        exp.rounds.len(),
        exp.seconds,
        t.mae.markdown(),
        paired_section(&t)
    )
}
