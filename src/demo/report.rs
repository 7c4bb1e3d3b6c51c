//! The report directory: `report.md` (settings, what ran, the tables),
//! `loss_curves.png`, `mae.png`, `environments.png`, and the stdout summary.

use std::fmt::Write as _;
use std::path::Path;

use anyhow::{Context, Result};
use parl_client::pipeline::evaluation::{ClosedLoopScores, OfflineReport};
use parl_sim::world::Task;

use super::DemoRun;
use super::charts;
use super::settings::ROBOT_ENVIRONMENTS;

/// PARL's steps (design, "A round") and whether this slice runs them.
const STAGES: [(&str, bool); 10] = [
    (
        "Robot: load data, hold out a balanced evaluation set, train local IL, evaluate (offline per task type, closed loop)",
        true,
    ),
    (
        "Robot: semantic + instance maps for every training frame (segmenter for frames recorded without)",
        true,
    ),
    (
        "Round: OPEN → GENERATOR_TRAINING once min_robots joined (TRAIN_GENERATOR items queued)",
        true,
    ),
    (
        "Generator training on robots (E ∘ H_i from the shared E_0, ENCODER_UPDATE uploaded; one sub-round)",
        true,
    ),
    ("FedAvg of E in the cloud over several sub-rounds", false),
    (
        "Robot uploads: style head, discriminator, map bundle, dataset stats, local policy, metrics (never frames)",
        true,
    ),
    (
        "Cloud augmentation: Where/What insertion, painting in every style, discriminator filter",
        false,
    ),
    (
        "Labelling farm: robots label generated images, robust aggregation",
        false,
    ),
    ("Cloud trains the assisted policy", false),
    (
        "Robots fine-tune the assisted policy and evaluate it",
        false,
    ),
];

fn pct(v: f32) -> String {
    format!("{:.1}", 100.0 * v)
}

fn task_cell(offline: &OfflineReport, task: &str) -> (String, String) {
    offline
        .per_task
        .get(task)
        .map_or(("–".into(), "–".into()), |s| {
            (pct(s.error_rate), format!("{:.4}", s.mae))
        })
}

fn closed_cell(cl: Option<&ClosedLoopScores>, task: &str) -> String {
    cl.and_then(|c| c.failure_rate.get(task))
        .map_or("–".into(), |v| pct(*v))
}

/// The per robot × task type table: local IL vs centralised IL.
fn results_table(run: &DemoRun) -> String {
    let mut t = String::new();
    t.push_str("| robot | task | local IL error % | local IL MAE | local IL closed-loop failure % | centralised IL error % | centralised IL MAE | centralised IL closed-loop failure % |\n");
    t.push_str("|---|---|---:|---:|---:|---:|---:|---:|\n");
    for (world, outcome) in &run.robots {
        let central = run
            .centralised
            .scores
            .iter()
            .find(|c| c.robot == world.name);
        for task in Task::ALL.iter().map(|t| t.as_str()).chain(["all"]) {
            let (le, lm, lc) = if task == "all" {
                let o = &outcome.offline.overall;
                (
                    pct(o.error_rate),
                    format!("{:.4}", o.mae),
                    outcome
                        .closed_loop
                        .as_ref()
                        .map_or("–".into(), |c| pct(c.overall_failure_rate)),
                )
            } else {
                let (e, m) = task_cell(&outcome.offline, task);
                (e, m, closed_cell(outcome.closed_loop.as_ref(), task))
            };
            let (ce, cm, cc) = match central {
                Some(c) if task == "all" => (
                    pct(c.offline.overall.error_rate),
                    format!("{:.4}", c.offline.overall.mae),
                    c.closed_loop
                        .as_ref()
                        .map_or("–".into(), |c| pct(c.overall_failure_rate)),
                ),
                Some(c) => {
                    let (e, m) = task_cell(&c.offline, task);
                    (e, m, closed_cell(c.closed_loop.as_ref(), task))
                }
                None => ("–".into(), "–".into(), "–".into()),
            };
            let _ = writeln!(
                t,
                "| {} | {task} | {le} | {lm} | {lc} | {ce} | {cm} | {cc} |",
                world.name
            );
        }
    }
    t
}

fn cross_table(run: &DemoRun) -> String {
    let c = &run.cross;
    let mut t = String::from("| local policy ↓ / held-out set → |");
    for e in &c.environments {
        let _ = write!(t, " {e} |");
    }
    t.push_str("\n|---|");
    t.push_str(&"---:|".repeat(c.environments.len()));
    t.push('\n');
    for (name, row) in c.policies.iter().zip(&c.matrix) {
        let _ = write!(t, "| {name} |");
        for s in row {
            let _ = write!(t, " {:.4} ({}%) |", s.mae, pct(s.error_rate));
        }
        t.push('\n');
    }
    t
}

/// The tables printed to stdout at the end of a run.
pub fn summary(run: &DemoRun) -> String {
    format!(
        "\nPARL demo ({} preset, seed {}), round {}: {}\n\nHeld-out results (error % = share of frames with |torque error| > 0.1):\n\n{}\nCross-environment MAE (error %):\n\n{}\nPrivacy audit: {} stored artifacts, {} map bundles, {} PNG members, all grey maps, no frames.\nWall time: {:.1} s\n",
        run.settings.preset,
        run.settings.seed,
        run.round_id,
        run.stages.join(" → "),
        results_table(run),
        cross_table(run),
        run.privacy.artifacts,
        run.privacy.bundles,
        run.privacy.members,
        run.seconds
            .iter()
            .find(|(n, _)| n == "total")
            .map_or(0.0, |(_, s)| *s),
    )
}

fn markdown(run: &DemoRun) -> String {
    let s = &run.settings;
    let mut md = String::new();
    let _ = writeln!(md, "# PARL demo report\n");
    let _ = writeln!(md, "Command: `{}`\n", run.command);
    let _ = writeln!(md, "## Settings\n\n| setting | value |\n|---|---|");
    let rows = [
        ("preset", s.preset.to_string()),
        ("master seed", s.seed.to_string()),
        ("robots / environments", ROBOT_ENVIRONMENTS.join(", ")),
        (
            "robot world seeds",
            run.robots
                .iter()
                .map(|(w, _)| w.seed.to_string())
                .collect::<Vec<_>>()
                .join(", "),
        ),
        ("frame size", format!("{}×{}", s.height, s.width)),
        (
            "training frames per robot (own driving)",
            s.train_frames.to_string(),
        ),
        (
            "held-out frames per robot (balanced)",
            format!(
                "{} ({} per task type)",
                3 * s.heldout_per_task,
                s.heldout_per_task
            ),
        ),
        (
            "epochs / batch / learning rate",
            format!("{} / {} / {}", s.epochs, s.batch_size, s.learning_rate),
        ),
        (
            "closed-loop episodes per task type",
            s.closed_loop_episodes.to_string(),
        ),
        ("error threshold", "\\|torque error\\| > 0.1".into()),
    ];
    for (k, v) in rows {
        let _ = writeln!(md, "| {k} | {v} |");
    }
    let _ = writeln!(md, "\n## What ran\n");
    let _ = writeln!(
        md,
        "Round {} went through {} (real `parl-server` on loopback, SQLite `parl.db`, robots through `parl-client` over gRPC).\n",
        run.round_id,
        run.stages.join(" → ")
    );
    for (stage, done) in STAGES {
        let _ = writeln!(
            md,
            "- [{}] {stage}{}",
            if done { "x" } else { " " },
            if done {
                ""
            } else {
                " — **not implemented yet**"
            }
        );
    }
    let _ = writeln!(
        md,
        "\nWork items queued at the end (waiting for the next slice):\n"
    );
    for (kind, state) in &run.pending_work {
        let _ = writeln!(md, "- {kind}: {state}");
    }
    let _ = writeln!(
        md,
        "\nNo assisted-policy numbers exist yet, so none are reported.\n"
    );
    let _ = writeln!(
        md,
        "## Robots' data\n\n| robot | training frames | turn | obstacle | straight | held-out frames | bundle frames | uploads |\n|---|---:|---:|---:|---:|---:|---:|---|"
    );
    for (w, o) in &run.robots {
        let count = |t: &str| o.train_tasks.get(t).copied().unwrap_or(0);
        let uploads = o
            .uploads
            .iter()
            .map(|u| {
                format!(
                    "{} ({} B)",
                    u.kind.trim_start_matches("ARTIFACT_KIND_").to_lowercase(),
                    u.size
                )
            })
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(
            md,
            "| {} | {} | {} | {} | {} | {} | {} | {uploads} |",
            w.name,
            o.train_frames,
            count("turn"),
            count("obstacle"),
            count("straight"),
            o.heldout_frames,
            o.bundle_frames
        );
    }
    let _ = writeln!(
        md,
        "\n## Results on each robot's held-out set\n\nLocal IL: the robot's own PilotNet. Centralised IL: one PilotNet trained on all {} raw frames pooled (privacy-violating upper reference, computed in the demo process, not by PARL). Error % = share of held-out frames with |torque error| > 0.1; closed-loop failure % = lane departures, collisions and timeouts in forced scenarios of the robot's environment.\n",
        run.centralised.train_frames
    );
    md.push_str(&results_table(run));
    let _ = writeln!(
        md,
        "\n![MAE](mae.png)\n\n## Cross-environment matrix\n\nEach robot's local policy on every environment's held-out set: MAE (error %). The diagonal is the robot's own environment.\n"
    );
    md.push_str(&cross_table(run));
    let _ = writeln!(
        md,
        "\n## Training\n\n![loss curves](loss_curves.png)\n\n## Environments\n\nFrame | semantic | instance for each task type, per environment ({}):\n\n![environments](environments.png)\n",
        ROBOT_ENVIRONMENTS.join(", ")
    );
    let _ = writeln!(
        md,
        "## Privacy audit\n\nAfter the round, every artifact stored for round {} was listed and read back through the Admin service: {} artifacts, all of frame-free kinds (network weights, map bundles, statistics, metrics); {} map bundles with {} PNG members, all grey `semantic` / `instance` layers (no `image` layer, no RGB PNG).\n",
        run.round_id, run.privacy.artifacts, run.privacy.bundles, run.privacy.members
    );
    let _ = writeln!(md, "## Wall time\n\n| phase | seconds |\n|---|---:|");
    for (k, v) in &run.seconds {
        let _ = writeln!(md, "| {k} | {v:.1} |");
    }
    for (w, o) in &run.robots {
        let parts = o
            .seconds
            .iter()
            .map(|(k, v)| format!("{k} {v:.1}"))
            .collect::<Vec<_>>()
            .join(", ");
        let _ = writeln!(md, "\n{}: {parts} s", w.name);
    }
    md
}

/// Writes `report.md` and the PNGs into `out`.
pub fn write(out: &Path, run: &DemoRun) -> Result<()> {
    let mut runs: Vec<(String, Vec<f32>)> = run
        .robots
        .iter()
        .map(|(w, o)| {
            (
                format!("local IL {}", w.environment),
                o.epoch_losses.clone(),
            )
        })
        .collect();
    runs.push((
        "centralised IL".into(),
        run.centralised.epoch_losses.clone(),
    ));
    charts::loss_curves(&out.join("loss_curves.png"), &runs)?;
    let groups: Vec<String> = run.robots.iter().map(|(w, _)| w.name.clone()).collect();
    let mut series = Vec::new();
    for task in Task::ALL {
        series.push((
            format!("local IL, {}", task.as_str()),
            run.robots
                .iter()
                .map(|(_, o)| o.offline.per_task.get(task.as_str()).map_or(0.0, |s| s.mae))
                .collect(),
        ));
    }
    series.push((
        "local IL, all".into(),
        run.robots
            .iter()
            .map(|(_, o)| o.offline.overall.mae)
            .collect(),
    ));
    series.push((
        "centralised IL, all".into(),
        run.robots
            .iter()
            .map(|(w, _)| {
                run.centralised
                    .scores
                    .iter()
                    .find(|c| c.robot == w.name)
                    .map_or(0.0, |c| c.offline.overall.mae)
            })
            .collect(),
    ));
    charts::grouped_bars(
        &out.join("mae.png"),
        "Held-out torque MAE per robot",
        "MAE",
        &groups,
        &series,
    )?;
    let envs: Vec<_> = ROBOT_ENVIRONMENTS
        .iter()
        .filter_map(|n| parl_sim::environments::by_name(n))
        .collect();
    let grid = parl_sim::preview::preview_grid(&envs, run.settings.seed, 64, 128);
    grid.save(out.join("environments.png"))
        .context("writing environments.png")?;
    let path = out.join("report.md");
    std::fs::write(&path, markdown(run)).with_context(|| format!("writing {}", path.display()))?;
    Ok(())
}
