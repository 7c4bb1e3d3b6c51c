//! End to end: `parl demo --tiny` runs a full round (OPEN → CLOSED) through
//! real gRPC against an in-process server, writes its report, and afterwards
//! the SQLite file it leaves holds no robot frame in any stored artifact: the
//! robots' uploads are weights, grey maps, statistics and metrics, and the
//! colour images the cloud painted are none of the robots' frames. Its
//! `results.json` has the documented shape and the numbers the report and
//! stdout print.

mod results_json;

use std::path::Path;
use std::process::Command;

use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::ArtifactKind;
use results_json::{
    MAE, PERCENT, TASKS, Unit, assert_printed, assert_printed_number, quoted_after, table_under,
    value,
};
use serde_json::Value;
use sqlx::{Row, SqlitePool};

/// What robots upload in a round.
const FRAME_FREE: [ArtifactKind; 7] = [
    ArtifactKind::EncoderUpdate,
    ArtifactKind::StyleHead,
    ArtifactKind::Discriminator,
    ArtifactKind::MapBundle,
    ArtifactKind::DatasetStats,
    ArtifactKind::LocalPolicy,
    ArtifactKind::Metrics,
];

/// What the cloud stores in a round.
const CLOUD_KINDS: [ArtifactKind; 7] = [
    ArtifactKind::SharedEncoder,
    ArtifactKind::AugmentedMapSet,
    ArtifactKind::WhereWhat,
    ArtifactKind::GeneratedImageSet,
    ArtifactKind::QualityScores,
    ArtifactKind::LabelSet,
    ArtifactKind::AssistedPolicy,
];

/// Every stored artifact: (kind, uploader robot id, content).
async fn stored_artifacts(db: &Path) -> anyhow::Result<Vec<(i64, Option<i64>, Vec<u8>)>> {
    let pool = SqlitePool::connect(&format!("sqlite://{}?mode=ro", db.display())).await?;
    let rows = sqlx::query(
        "SELECT a.kind, a.robot_id, b.upload_id FROM artifacts a JOIN blobs b ON a.sha256 = b.sha256",
    )
    .fetch_all(&pool)
    .await?;
    let mut out = Vec::new();
    for row in rows {
        let upload_id: i64 = row.get(2);
        let chunks =
            sqlx::query("SELECT data FROM upload_chunks WHERE upload_id = ? ORDER BY byte_offset")
                .bind(upload_id)
                .fetch_all(&pool)
                .await?;
        let bytes = chunks.iter().flat_map(|c| c.get::<Vec<u8>, _>(0)).collect();
        out.push((row.get(0), row.get(1), bytes));
    }
    pool.close().await;
    Ok(out)
}

fn contains(haystack: &[u8], needle: &[u8]) -> bool {
    !needle.is_empty() && haystack.windows(needle.len()).any(|w| w == needle)
}

/// One robot frame as written on disk.
struct RobotFrame {
    name: String,
    /// The PNG file's bytes.
    png: Vec<u8>,
    /// One raw RGB row from the middle of the frame.
    row: Vec<u8>,
}

/// The robots' frames as written on disk.
fn robot_frames(out: &Path) -> anyhow::Result<Vec<RobotFrame>> {
    let mut frames = Vec::new();
    for robot in std::fs::read_dir(out.join("robots"))? {
        let dir = robot?.path().join("train").join("frames");
        for f in std::fs::read_dir(&dir)? {
            let path = f?.path();
            let png = std::fs::read(&path)?;
            let rgb = image::load_from_memory(&png)?.to_rgb8();
            let row_len = rgb.width() as usize * 3;
            let mid = rgb.height() as usize / 2;
            let row = rgb.as_raw()[mid * row_len..(mid + 1) * row_len].to_vec();
            frames.push(RobotFrame {
                name: path.display().to_string(),
                png,
                row,
            });
        }
    }
    Ok(frames)
}

#[tokio::test(flavor = "multi_thread", worker_threads = 2)]
async fn tiny_demo_runs_a_round_and_stores_no_frames() -> anyhow::Result<()> {
    let dir = tempfile::tempdir()?;
    let out = dir.path().join("demo-out");
    let done = Command::new(env!("CARGO_BIN_EXE_parl"))
        .args([
            "--log-format",
            "json",
            "demo",
            "--tiny",
            "--seed",
            "3",
            "--out",
        ])
        .arg(&out)
        .output()?;
    assert!(
        done.status.success(),
        "parl demo --tiny failed: {}\n{}",
        done.status,
        String::from_utf8_lossy(&done.stderr)
    );
    // `--log-format json`: the server's and the robots' logs, one JSON object a line.
    let logs = String::from_utf8(done.stderr.clone())?;
    let lines: Vec<&str> = logs.lines().filter(|l| l.starts_with('{')).collect();
    assert!(
        lines.iter().any(|l| l.contains("round transition")),
        "no JSON log line of a round transition in:\n{logs}"
    );
    for line in &lines {
        let value: serde_json::Value = serde_json::from_str(line)?;
        assert!(
            value["level"].is_string() && value["fields"].is_object(),
            "{line}"
        );
    }
    let stdout = String::from_utf8(done.stdout)?;

    let report = std::fs::read_to_string(out.join("report.md"))?;
    for needle in [
        "ROUND_STAGE_CLOSED",
        "the paper's Table IV",
        "the paper's Table V",
        "Labelling farm",
        "augmentation.png",
        "Cross-environment matrix",
        "| robot-suburb | turn |",
        "centralised IL",
        "Label quality against the source frames' recorded torques",
        "Fine-tuning rehearsed the labelled maps painted in the robot's own style",
        "labeller adaptation epochs",
        "Commit: `",
        "Closed-loop failure %, every policy",
    ] {
        assert!(report.contains(needle), "report.md lacks {needle:?}");
    }
    check_results_json(&out, &report, &stdout)?;
    for png in ["loss_curves.png", "mae.png", "environments.png"] {
        let img = image::open(out.join(png))?;
        assert!(
            img.width() > 100 && img.height() > 100,
            "{png} is too small"
        );
    }

    let grid = image::open(out.join("augmentation.png"))?;
    assert!(
        grid.width() > 6 * 32,
        "the grid has a frame, two maps and three styles per row"
    );

    let artifacts = stored_artifacts(&out.join("parl.db")).await?;
    let (cloud, artifacts): (Vec<_>, Vec<_>) = artifacts
        .into_iter()
        .partition(|(_, robot, _)| robot.is_none());
    // Three robots × encoder update (one sub-round per generator sub-round),
    // style head, discriminator, map bundle, dataset stats, local policy and
    // metrics twice (local IL, then PARL).
    assert!(
        artifacts.len() >= 3 * 9,
        "{} robot artifacts",
        artifacts.len()
    );
    let cloud_kinds: std::collections::BTreeSet<i64> = cloud.iter().map(|(k, _, _)| *k).collect();
    for kind in &CLOUD_KINDS {
        assert!(
            cloud_kinds.contains(&(*kind as i64)),
            "the cloud stored no {kind:?}"
        );
    }
    let frames = robot_frames(&out)?;
    assert!(frames.len() >= 3 * 40, "{} frames on disk", frames.len());
    let mut bundles = 0;
    for (kind, robot, bytes) in &artifacts {
        let kind = ArtifactKind::try_from(*kind as i32)?;
        assert!(FRAME_FREE.contains(&kind), "stored a {kind:?}");
        assert!(robot.is_some(), "every artifact was uploaded by a robot");
        for RobotFrame { name, png, row } in &frames {
            assert!(!contains(bytes, png), "{kind:?} contains frame file {name}");
            assert!(!contains(bytes, row), "{kind:?} contains pixels of {name}");
        }
        if kind == ArtifactKind::MapBundle {
            bundles += 1;
            let mut splitter = BundleSplitter::new();
            let members = splitter.feed(bytes)?;
            let index = splitter.finish()?;
            assert_eq!(index.layers, vec![Layer::Semantic, Layer::Instance]);
            assert_eq!(members.len(), 2 * index.frames.len());
            for m in members {
                let decoded = image::load_from_memory(&m.png)?;
                assert!(
                    !decoded.color().has_color(),
                    "a bundle member is a colour image"
                );
            }
        }
    }
    assert_eq!(bundles, 3);

    // The communication table: what each robot sent is what the store holds
    // from it (the server keeps every upload), and what it received is what
    // its downloads directory holds: every input once, none fetched again.
    let communication = results_json::table_under(&report, "Communication");
    let (sent, received) = (
        communication.column("sent (B)"),
        communication.column("received (B)"),
    );
    let bytes = |row: &Vec<String>, col: usize| -> u64 { row[col].parse().expect("a byte count") };
    let sent_total: u64 = communication.rows.iter().map(|r| bytes(r, sent)).sum();
    let stored_total: u64 = artifacts.iter().map(|(_, _, b)| b.len() as u64).sum();
    assert_eq!(sent_total, stored_total, "{communication:?}");
    for row in &communication.rows {
        let downloads = out
            .join("work")
            .join(&row[0])
            .join("round-1")
            .join("downloads");
        let on_disk: u64 = std::fs::read_dir(&downloads)?
            .map(|e| Ok::<_, std::io::Error>(e?.metadata()?.len()))
            .sum::<Result<u64, _>>()?;
        assert!(on_disk > 0, "{} downloaded nothing", row[0]);
        assert_eq!(bytes(row, received), on_disk, "{row:?}");
    }

    // Style fidelity: one row per robot, its numbers those of results.json,
    // as many paintings classified as the cloud painted in its style.
    let results: serde_json::Value =
        serde_json::from_slice(&std::fs::read(out.join("results.json"))?)?;
    let fidelity = results_json::table_under(&report, "Style fidelity");
    assert_eq!(fidelity.rows.len(), 3, "{fidelity:?}");
    for row in &fidelity.rows {
        let r = &results["style_fidelity"][&row[0]];
        let painted = fidelity.column("paintings");
        assert_eq!(row[painted].parse::<u64>().ok(), r["paintings"].as_u64());
        let recognised = fidelity.column("recognised as this robot");
        let cell = row[recognised].trim_end_matches(" %");
        results_json::assert_printed(
            cell,
            &r["painted_recognised"],
            results_json::PERCENT,
            &format!("{} painted_recognised", row[0]),
        );
    }

    let raw_frames: std::collections::HashSet<Vec<u8>> = robot_frame_pixels(&out)?;
    let mut painted = 0;
    for (kind, _, bytes) in &cloud {
        let kind = ArtifactKind::try_from(*kind as i32)?;
        assert!(CLOUD_KINDS.contains(&kind), "the cloud stored a {kind:?}");
        for RobotFrame { name, png, row } in &frames {
            assert!(!contains(bytes, png), "{kind:?} contains frame file {name}");
            assert!(!contains(bytes, row), "{kind:?} contains pixels of {name}");
        }
        if kind == ArtifactKind::GeneratedImageSet {
            let mut splitter = BundleSplitter::new();
            for m in splitter.feed(bytes)? {
                let rgb = image::load_from_memory(&m.png)?.to_rgb8().into_raw();
                assert!(
                    !raw_frames.contains(&rgb),
                    "a painted image is a robot frame"
                );
                painted += 1;
            }
            splitter.finish()?;
        }
    }
    assert!(painted > 0, "the cloud painted images");
    Ok(())
}

/// `results.json`: the documented shape, and every number of it that
/// report.md prints (Tables IV and V, the closed-loop table, the commit, the
/// wall time) equal to the printed one; stdout prints the same tables.
fn check_results_json(out: &Path, report: &str, stdout: &str) -> anyhow::Result<()> {
    let results: Value = serde_json::from_slice(&std::fs::read(out.join("results.json"))?)?;
    let robots: Vec<(String, String)> = ["suburb", "downtown", "mountain"]
        .iter()
        .map(|e| (format!("robot-{e}"), (*e).to_owned()))
        .collect();
    results_json::assert_shape(&results, &robots, 3);
    let commit = quoted_after(report, "Commit: `");
    assert_eq!(results["commit"].as_str(), Some(commit));
    assert!(
        stdout.contains(&format!("commit {commit})")),
        "stdout names the commit"
    );
    let wall = table_under(report, "Wall time");
    let total = &wall.row(&["total"])[1];
    let seconds = Unit {
        scale: 1.0,
        digits: 1,
    };
    assert_printed(total, &results["wall_s"], seconds, "wall_s");
    assert!(stdout.contains(&format!("Wall time: {total} s")));

    let per_task = table_under(report, "Per task type (the paper's Table IV)");
    let closed = table_under(report, "Closed-loop failure %, every policy");
    assert_eq!(closed.rows.len(), robots.len() * TASKS.len());
    for (robot, _) in &robots {
        for task in TASKS {
            let what = |col: &str| format!("{robot} {task} {col}");
            let row = per_task.row(&[robot, task]);
            for (col, policy, field, unit) in [
                ("local IL error %", "local_il", "error_rate", PERCENT),
                ("PARL error %", "parl", "error_rate", PERCENT),
                ("local IL MAE", "local_il", "mae", MAE),
                ("PARL MAE", "parl", "mae", MAE),
                (
                    "local IL closed-loop failure %",
                    "local_il",
                    "closed_loop_failure_rate",
                    PERCENT,
                ),
                (
                    "PARL closed-loop failure %",
                    "parl",
                    "closed_loop_failure_rate",
                    PERCENT,
                ),
            ] {
                let json = value(&results, robot, policy, task, field);
                assert_printed(&row[per_task.column(col)], json, unit, &what(col));
            }
            let row = closed.row(&[robot, task]);
            let episodes = value(&results, robot, "local_il", task, "closed_loop_episodes");
            assert_eq!(
                row[closed.column("episodes")].parse::<u64>().ok(),
                episodes.as_u64(),
                "{}",
                what("episodes")
            );
            for (col, policy) in [
                ("expert", "expert"),
                ("local IL", "local_il"),
                ("assisted (before fine-tuning)", "assisted"),
                ("PARL", "parl"),
                ("centralised IL", "centralised_il"),
            ] {
                let json = value(&results, robot, policy, task, "closed_loop_failure_rate");
                // The tiny demo drives every policy (1 episode per task type).
                assert!(json.is_number(), "{}: not measured", what(col));
                assert_eq!(
                    value(&results, robot, policy, task, "closed_loop_episodes"),
                    episodes,
                    "{}: every policy drives the same episodes",
                    what(col)
                );
                assert_printed(&row[closed.column(col)], json, PERCENT, &what(col));
            }
            for table in [&per_task, &closed] {
                let line = format!("| {} |", table.row(&[robot, task]).join(" | "));
                assert!(stdout.contains(&line), "stdout lacks {line:?}");
            }
        }
    }

    let overall = table_under(report, "Overall torque MAE (the paper's Table V)");
    for (robot, _) in &robots {
        let row = overall.row(&[robot]);
        for (col, policy) in [
            ("local IL", "local_il"),
            ("assisted (before fine-tuning)", "assisted"),
            ("PARL (fine-tuned)", "parl"),
            ("centralised IL", "centralised_il"),
        ] {
            let json = value(&results, robot, policy, "all", "mae");
            assert_printed(
                &row[overall.column(col)],
                json,
                MAE,
                &format!("{robot} {col}"),
            );
        }
    }
    let mean = overall.row(&["mean"]);
    let robot_mae = |r: &str| value(&results, r, "parl", "all", "mae").as_f64();
    let parl: Option<Vec<f64>> = robots.iter().map(|(r, _)| robot_mae(r)).collect();
    let parl = parl.unwrap_or_default();
    assert_printed_number(
        &mean[overall.column("PARL (fine-tuned)")],
        parl.iter().sum::<f64>() / parl.len() as f64,
        MAE,
        "mean PARL MAE",
    );
    Ok(())
}

/// Every robot frame's raw RGB pixels (training, held-out and validation).
fn robot_frame_pixels(out: &Path) -> anyhow::Result<std::collections::HashSet<Vec<u8>>> {
    let mut pixels = std::collections::HashSet::new();
    for robot in std::fs::read_dir(out.join("robots"))? {
        let robot = robot?.path();
        for split in ["train", "heldout", "validation"] {
            let frames = robot.join(split).join("frames");
            if !frames.is_dir() {
                continue;
            }
            for f in std::fs::read_dir(frames)? {
                pixels.insert(image::open(f?.path())?.to_rgb8().into_raw());
            }
        }
    }
    Ok(pixels)
}
