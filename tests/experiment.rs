//! End to end: `parl experiment --tiny` runs every planned round (real
//! server, robots over gRPC) for two seeds and writes a report whose every
//! result table has a row per method and seed plus a mean ± 95 % CI row,
//! with every cell measured, and whose paired comparisons say "beats" or
//! "loses" only where the printed interval excludes 0; the charts and
//! `results.json` exist, and every round's numbers are in the shape `parl
//! demo` writes, equal to the report's. With `--data`, the robots' own dataset directories replace the
//! world.

mod results_json;

use std::collections::BTreeSet;
use std::path::Path;
use std::process::Command;

use results_json::{
    MAE, PERCENT, Unit, assert_printed, assert_printed_number, quoted_after, value,
};
use serde_json::Value;

use parl_sim::dataset::{Dataset, ours};
use parl_sim::environments;
use parl_sim::frames::{RecordingConfig, balanced_eval_set, record};

/// Markdown tables of `md` whose header starts `| method | seed |`: per
/// table, its rows' cells (header and separator left out).
fn method_tables(md: &str) -> Vec<Vec<Vec<String>>> {
    let mut tables = Vec::new();
    let mut current: Vec<Vec<String>> = Vec::new();
    for line in md.lines().chain([""]) {
        if line.starts_with('|') {
            let cells = line
                .trim()
                .trim_matches('|')
                .split('|')
                .map(|c| c.trim().trim_matches('*').to_owned())
                .collect();
            current.push(cells);
        } else if !current.is_empty() {
            let table = std::mem::take(&mut current);
            if table[0].len() > 2 && table[0][0] == "method" && table[0][1] == "seed" {
                // The header, then the rows (past the alignment row).
                let header = table[0].clone();
                tables.push(
                    std::iter::once(header)
                        .chain(table.into_iter().skip(2))
                        .collect(),
                );
            }
        }
    }
    tables
}

fn run(args: &[&str], out: &Path) -> anyhow::Result<std::process::Output> {
    Ok(Command::new(env!("CARGO_BIN_EXE_parl"))
        .arg("experiment")
        .args(args)
        .arg("--out")
        .arg(out)
        .output()?)
}

/// Runs `parl experiment ARGS --out OUT`, which must succeed, and returns
/// its report.
fn run_report(args: &[&str], out: &Path) -> anyhow::Result<String> {
    let done = run(args, out)?;
    assert!(
        done.status.success(),
        "parl experiment {args:?} failed: {}",
        String::from_utf8_lossy(&done.stderr)
    );
    Ok(std::fs::read_to_string(out.join("report.md"))?)
}

/// Asserts every method table has, for each of its methods, one row per
/// seed and a mean row, and that no cell is unmeasured.
fn assert_tables(report: &str, seeds: &[&str], tables_expected: usize) {
    assert_tables_unmeasured_in(report, seeds, tables_expected, |_| false);
}

/// [`assert_tables`], except that the columns `unmeasurable` picks (by
/// header) may be "–".
fn assert_tables_unmeasured_in(
    report: &str,
    seeds: &[&str],
    tables_expected: usize,
    unmeasurable: impl Fn(&str) -> bool,
) {
    let tables = method_tables(report);
    assert_eq!(tables.len(), tables_expected, "result tables in report.md");
    for table in &tables {
        let (header, table) = table.split_first().expect("a header");
        let methods: BTreeSet<&str> = table.iter().map(|r| r[0].as_str()).collect();
        assert!(methods.contains("local IL") && methods.contains("PARL"));
        for method in &methods {
            for seed in seeds.iter().copied().chain(["mean ± 95 % CI"]) {
                let rows = table
                    .iter()
                    .filter(|r| r[0] == *method && r[1] == seed)
                    .count();
                assert_eq!(rows, 1, "{method} / seed {seed} in {:?}", table[0]);
            }
        }
        for row in table {
            for (cell, column) in row[2..].iter().zip(&header[2..]) {
                assert!(
                    (unmeasurable(column) && cell == "–")
                        || cell.split(" ± ").all(|v| v.parse::<f64>().is_ok()),
                    "unmeasured cell {cell:?} in row {row:?}"
                );
            }
        }
    }
}

#[test]
fn tiny_experiment_reports_every_method_and_seed() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("experiment-out");
    let report = run_report(&["--tiny"], &out)?;
    for needle in [
        "All 8 planned rounds ran: 8 finished, 0 failed.",
        "Command: `",
        "Commit: `",
        "## Comparison 1",
        "### Seed 0: Augmentation",
        "### Seed 1: Augmentation",
        "| DAT both |",
        "## Comparison 2",
        "## Comparison 3",
        "## Comparison 4",
        "## Comparison 5",
        "## PARL against each rival, paired by seed",
        "| comparison 5 (other fleet sizes) |",
        "\\|torque error\\| > 0.1",
        "suburb turn",
    ] {
        assert!(report.contains(needle), "report.md lacks {needle:?}");
    }
    // 2a, 2b, 3, 4 (MAE and error rate), 5.
    assert_tables(&report, &["0", "1"], 6);
    for png in [
        "error_rate.png",
        "closed_loop.png",
        "mae_per_environment.png",
        "scarcity.png",
        "fleet.png",
        "augmentation-seed-0/augmentation_mae.png",
        "augmentation-seed-1/augmentation_samples.png",
    ] {
        let img = image::open(out.join(png))?;
        assert!(img.width() > 100 && img.height() > 100, "{png} too small");
    }
    let json: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json"))?)?;
    let rounds = json["rounds"].as_array().map_or(0, Vec::len);
    assert_eq!(rounds, 8, "2 seeds × (main, 1 other size, 2 other fleets)");
    // Five robots: environments repeat under distinct names.
    let five = json["rounds"]
        .as_array()
        .into_iter()
        .flatten()
        .find(|r| r["plan"]["fleet"] == 5)
        .map(|r| r["robots"].as_array().map_or(0, Vec::len));
    assert_eq!(five, Some(5));
    assert!(json.to_string().contains("robot-suburb-2"));
    check_round_results(&out, &json, &report)?;
    check_communication(&json, &report);
    check_paired_tables(&report);
    Ok(())
}

/// Every paired comparison row: the difference is PARL's mean minus the
/// rival's (both ran on every seed), its interval holds it, and the verdict
/// follows the interval's sign.
fn check_paired_tables(report: &str) {
    let section = report
        .split("## PARL against each rival, paired by seed")
        .nth(1)
        .and_then(|s| s.split("\n## ").next())
        .expect("the paired section");
    let mean = |cell: &str| -> f64 {
        cell.split(" ± ")
            .next()
            .and_then(|v| v.parse().ok())
            .unwrap_or_else(|| panic!("a mean in {cell:?}"))
    };
    let mut rows = 0;
    for line in section.lines().filter(|l| l.starts_with("| ")) {
        let cells: Vec<&str> = line.trim_matches('|').split('|').map(str::trim).collect();
        if cells[0] == "column" || cells.len() != 5 {
            continue;
        }
        let (d, rest) = cells[3].split_once(" [").expect("difference [low, high]");
        // One unit of the last printed digit: the cells are rounded to it.
        let step = 10f64.powi(-(d.split('.').nth(1).map_or(0, str::len) as i32));
        let (low, high) = rest
            .trim_end_matches(']')
            .split_once(", ")
            .expect("an interval");
        let [d, low, high]: [f64; 3] =
            [d, low, high].map(|v| v.parse().unwrap_or_else(|_| panic!("{line}")));
        assert!(
            (d - (mean(cells[1]) - mean(cells[2]))).abs() <= 1.5 * step,
            "{line}"
        );
        assert!(low <= d && d <= high, "{line}");
        let verdict = cells[4].trim_matches('*');
        let expected = if high < 0.0 {
            "beats"
        } else if low > 0.0 {
            "loses"
        } else {
            "no difference shown"
        };
        // A bound printed as ±0.0 may be a hair either side of 0.
        if low.abs() > step && high.abs() > step {
            assert_eq!(verdict, expected, "{line}");
        }
        rows += 1;
    }
    assert!(rows > 10, "paired comparison rows: {rows}");
}

/// The communication table: one row per robot of the main rounds (3 robots,
/// 40 frames), PARL's bytes the mean over seeds of what its robots recorded,
/// FedAvg's a positive policy-sized figure.
fn check_communication(json: &Value, report: &str) {
    let table = results_json::table_under(report, "Communication");
    assert_eq!(table.rows.len(), 3, "{table:?}");
    let main: Vec<&Value> = json["rounds"]
        .as_array()
        .into_iter()
        .flatten()
        .filter(|r| r["plan"]["fleet"] == 3 && r["plan"]["frames"] == 40)
        .collect();
    assert_eq!(main.len(), 2, "a main round per seed");
    let (sent, fedavg) = (
        table.column("PARL sent (B)"),
        table.column("FedAvg sent = received (B)"),
    );
    for row in &table.rows {
        let recorded: Vec<f64> = main
            .iter()
            .filter_map(|r| {
                r["robots"]
                    .as_array()?
                    .iter()
                    .find(|x| x["robot"] == row[0].as_str())
            })
            .filter_map(|x| x["communication"]["parl_sent"].as_f64())
            .collect();
        assert_eq!(recorded.len(), 2, "{}: sent bytes per seed", row[0]);
        let mean = recorded.iter().sum::<f64>() / 2.0;
        let printed: f64 = row[sent].parse().expect("a byte count");
        assert!((printed - mean).abs() <= 0.5, "{row:?}: mean {mean}");
        assert!(mean > 0.0, "{row:?}");
        let f: f64 = row[fedavg].parse().expect("FedAvg bytes");
        assert!(f > 0.0, "{row:?}");
    }
}

/// The report's names of the methods the demo's shape has, by key.
/// The rows of `table` that hold one seed of a compared method (not its mean
/// ± 95 % CI), with the method's policy name.
fn seed_rows(table: &results_json::Table) -> impl Iterator<Item = (&Vec<String>, &'static str)> {
    table.rows.iter().filter_map(|row| {
        let (_, policy) = METHODS.iter().find(|(m, _)| *m == row[0])?;
        (row[1] != "mean ± 95 % CI").then_some((row, *policy))
    })
}

const METHODS: [(&str, &str); 4] = [
    ("local IL", "local_il"),
    ("assisted (before fine-tuning)", "assisted"),
    ("PARL", "parl"),
    ("centralised IL", "centralised_il"),
];

/// Every round's `results` (and its round directory's `results.json`): the
/// demo's shape, with closed loop where the round drove, and the numbers the
/// report prints of it.
fn check_round_results(out: &Path, json: &Value, report: &str) -> anyhow::Result<()> {
    let commit = quoted_after(report, "Commit: `");
    assert_eq!(json["commit"].as_str(), Some(commit));
    assert!(report.contains("rounds/seed-S/robots-F-frames-N/results.json"));
    let rounds = json["rounds"].as_array().cloned().unwrap_or_default();
    let main = |r: &Value| r["plan"]["fleet"] == 3 && r["plan"]["frames"] == 40;
    let wall = results_json::tables_under(report, "Wall time")
        .pop()
        .expect("per-round wall times");
    for round in &rounds {
        let results = &round["results"];
        let seed = round["seed"].as_u64().unwrap_or(u64::MAX);
        let (fleet, frames) = (&round["plan"]["fleet"], &round["plan"]["frames"]);
        let robots: Vec<(String, String)> = round["robots"]
            .as_array()
            .into_iter()
            .flatten()
            .map(|r| {
                let text = |k: &str| r[k].as_str().unwrap_or_default().to_owned();
                (text("robot"), text("environment"))
            })
            .collect();
        results_json::assert_shape(results, &robots, seed);
        assert_eq!(results["commit"].as_str(), Some(commit));
        let file = out
            .join("rounds")
            .join(format!("seed-{seed}"))
            .join(format!("robots-{fleet}-frames-{frames}"))
            .join("results.json");
        let own: Value = serde_json::from_slice(&std::fs::read(&file)?)?;
        assert_eq!(&own, results, "{} differs", file.display());
        for (robot, _) in &robots {
            for (policy, measured) in [
                ("expert", main(round)),
                ("local_il", main(round)),
                ("assisted", main(round)),
                ("parl", main(round)),
                // The experiment drives only its robots' policies and the references.
                ("centralised_il", false),
            ] {
                let cl = value(results, robot, policy, "all", "closed_loop_failure_rate");
                assert_eq!(
                    cl.is_number(),
                    measured,
                    "seed {seed} {fleet}×{frames} {robot} {policy}"
                );
            }
        }
        let key = [seed.to_string(), fleet.to_string(), frames.to_string()];
        let row = wall.row(&key.each_ref().map(String::as_str));
        let seconds = Unit {
            scale: 1.0,
            digits: 1,
        };
        assert_printed(
            &row[wall.column("total s")],
            &results["wall_s"],
            seconds,
            "wall_s",
        );
    }
    let round_of = |seed: &str, fleet: u64, frames: u64| {
        rounds
            .iter()
            .find(|r| {
                r["seed"].as_u64().map(|s| s.to_string()).as_deref() == Some(seed)
                    && r["plan"]["fleet"] == fleet
                    && r["plan"]["frames"] == frames
            })
            .unwrap_or_else(|| panic!("no round seed {seed} {fleet}×{frames}"))
    };
    // Robot of each environment in the main rounds.
    let robot_of = |round: &Value, env: &str| -> String {
        round["robots"]
            .as_array()
            .into_iter()
            .flatten()
            .find(|r| r["environment"] == env)
            .and_then(|r| r["robot"].as_str())
            .unwrap_or_else(|| panic!("no robot in {env}"))
            .to_owned()
    };
    let fleet_mae = |round: &Value, policy: &str| -> f64 {
        let maes: Vec<f64> = round["results"]["robots"]
            .as_object()
            .into_iter()
            .flat_map(|o| o.keys())
            .filter_map(|r| value(&round["results"], r, policy, "all", "mae").as_f64())
            .collect();
        maes.iter().sum::<f64>() / maes.len() as f64
    };
    // Comparison 2: per environment × task type, local IL and PARL.
    for (heading, field) in [
        ("Offline error %", "error_rate"),
        ("Closed-loop failure % (", "closed_loop_failure_rate"),
    ] {
        let table = results_json::table_under(report, heading);
        for (row, policy) in seed_rows(&table) {
            let round = round_of(&row[1], 3, 40);
            for (c, column) in table.header.iter().enumerate().skip(2) {
                let Some((env, task)) = column.split_once(' ') else {
                    continue;
                };
                if env == "all" {
                    continue;
                }
                let json = value(
                    &round["results"],
                    &robot_of(round, env),
                    policy,
                    task,
                    field,
                );
                assert_printed(
                    &row[c],
                    json,
                    PERCENT,
                    &format!("{heading} {row:?} {column}"),
                );
            }
        }
    }
    // Comparisons 3, 4 and 5: overall MAE per environment, data set size, fleet.
    for heading in ["Comparison 3", "Comparison 4", "Comparison 5"] {
        let table = results_json::table_under(report, heading);
        for (row, policy) in seed_rows(&table) {
            for (c, column) in table.header.iter().enumerate().skip(2) {
                let what = format!("{heading} {row:?} {column}");
                let number = |suffix: &str| column.strip_suffix(suffix)?.parse::<u64>().ok();
                let (round, robot) = if let Some(frames) = number(" frames") {
                    (round_of(&row[1], 3, frames), None)
                } else if let Some(fleet) = number(" robots") {
                    (round_of(&row[1], fleet, 40), None)
                } else if column == "mean" {
                    (round_of(&row[1], 3, 40), None)
                } else {
                    let round = round_of(&row[1], 3, 40);
                    (round, Some(robot_of(round, column)))
                };
                match robot {
                    Some(robot) => {
                        let json = value(&round["results"], &robot, policy, "all", "mae");
                        assert_printed(&row[c], json, MAE, &what);
                    }
                    None => assert_printed_number(&row[c], fleet_mae(round, policy), MAE, &what),
                }
            }
        }
    }
    Ok(())
}

fn write_dataset(dir: &Path, env: &str, seed: u64, frames: usize) -> anyhow::Result<()> {
    let env = environments::by_name(env).ok_or_else(|| anyhow::anyhow!("no {env}"))?;
    let cfg = RecordingConfig {
        height: 16,
        width: 32,
        ..RecordingConfig::default()
    };
    ours::write(
        &dir.join("train"),
        &Dataset::from_frames(record(&env, seed, frames, cfg)),
    )?;
    ours::write(
        &dir.join("heldout"),
        &Dataset::from_frames(balanced_eval_set(&env, seed + 100, 4, 16, 32)),
    )?;
    Ok(())
}

#[test]
fn user_datasets_replace_the_world() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let a = dir.path().join("lab-a");
    write_dataset(&a, "suburb", 11, 50)?;
    // Robot b's data: AirSim drives and Cityscapes-layout annotations.
    let (drives, annotated) = (dir.path().join("drives"), dir.path().join("annotated"));
    // Every sample's environment is the world's, so the robot is driven in
    // it closed loop like world data.
    parl_test_support::foreign_datasets::write_drives_and_annotations(
        &drives.join("mountain"),
        &annotated,
        "mountain",
        12,
        50,
    );
    let b = format!("{}+{}", drives.display(), annotated.display());
    let out = dir.path().join("out");
    let args = [
        "--tiny",
        "--seeds",
        "4",
        "--data",
        &a.display().to_string(),
        &b,
        "--format",
        "ours",
        "airsim+cityscapes",
    ];
    let report = run_report(&args, &out)?;
    assert!(report.contains("user datasets:"), "report names the data");
    assert!(report.contains("Fleet sizes [3, 5] need more than the 2 datasets given"));
    // AirSim drives carry no task types: the mountain robot's offline
    // error has no per-task cells to fill, only its whole; closed loop, it
    // is driven in its world's situations like world data.
    let per_task = |column: &str| {
        ["turn", "obstacle", "straight"]
            .iter()
            .any(|t| column == format!("mountain {t}"))
    };
    assert_tables_unmeasured_in(&report, &["4"], 6, per_task);
    let offline = report
        .split("### Offline error %")
        .nth(1)
        .and_then(|rest| rest.lines().find(|l| l.starts_with("| local IL | 4 |")))
        .expect("the offline error table's local IL row");
    assert!(offline.contains("| – | – | – |"), "{offline}");
    Ok(())
}

/// Datasets from outside the built-in world name no environment the
/// experiment can render reference frames of: comparison 1's style
/// classifier then trains on the robots' own frames, and the report says so.
#[test]
fn datasets_outside_the_world_still_get_a_style_classifier() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let (a, b) = (dir.path().join("lab-a"), dir.path().join("lab-b"));
    write_dataset(&a, "suburb", 21, 40)?;
    write_dataset(&b, "downtown", 22, 40)?;
    // Robot b recorded in a lab: no built-in environment by that name.
    for split in ["train", "heldout"] {
        for file in [ours::LABELS, ours::MANIFEST] {
            let path = b.join(split).join(file);
            let text = std::fs::read_to_string(&path)?;
            std::fs::write(&path, text.replace("downtown", "lab"))?;
        }
    }
    let out = dir.path().join("out");
    let args = [
        "--tiny",
        "--seeds",
        "5",
        "--data",
        &a.display().to_string(),
        &b.display().to_string(),
    ];
    let report = run_report(&args, &out)?;
    assert!(
        report.contains("its own training frames (data from outside the built-in world)"),
        "the report names what the classifier trained on"
    );
    Ok(())
}

#[test]
fn one_dataset_is_refused_with_a_clear_message() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let a = dir.path().join("only");
    write_dataset(&a, "suburb", 1, 10)?;
    let done = run(
        &["--tiny", "--data", &a.display().to_string()],
        &dir.path().join("out"),
    )?;
    assert!(!done.status.success());
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(
        stderr.contains("--data needs at least 2 dataset directories"),
        "{stderr}"
    );
    // Formats that do not pair with the datasets are named.
    let b = dir.path().join("other");
    write_dataset(&b, "mountain", 2, 10)?;
    let done = run(
        &[
            "--tiny",
            "--data",
            &a.display().to_string(),
            &b.display().to_string(),
            "--format",
            "ours",
            "ours",
            "airsim",
        ],
        &dir.path().join("out"),
    )?;
    assert!(!done.status.success());
    let stderr = String::from_utf8_lossy(&done.stderr);
    assert!(
        stderr.contains("3 --format values for 2 --data values"),
        "{stderr}"
    );
    Ok(())
}
