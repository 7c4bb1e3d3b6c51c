//! End to end: `parl demo --tiny` runs a round through real gRPC against an
//! in-process server, writes its report, and afterwards the SQLite file it
//! leaves holds no robot frame in any stored artifact.

use std::path::Path;
use std::process::Command;

use parl_proto::bundle::{BundleSplitter, Layer};
use parl_proto::v1::ArtifactKind;
use sqlx::{Row, SqlitePool};

/// What robots upload up to UPLOADS (the stages this build runs).
const FRAME_FREE: [ArtifactKind; 7] = [
    ArtifactKind::EncoderUpdate,
    ArtifactKind::StyleHead,
    ArtifactKind::Discriminator,
    ArtifactKind::MapBundle,
    ArtifactKind::DatasetStats,
    ArtifactKind::LocalPolicy,
    ArtifactKind::Metrics,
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
    let status = Command::new(env!("CARGO_BIN_EXE_parl"))
        .args(["demo", "--tiny", "--seed", "3", "--out"])
        .arg(&out)
        .status()?;
    assert!(status.success(), "parl demo --tiny failed: {status}");

    let report = std::fs::read_to_string(out.join("report.md"))?;
    for needle in [
        "ROUND_STAGE_GENERATOR_TRAINING",
        "not implemented yet",
        "Cross-environment matrix",
        "| robot-suburb | turn |",
        "centralised IL",
    ] {
        assert!(report.contains(needle), "report.md lacks {needle:?}");
    }
    for png in ["loss_curves.png", "mae.png", "environments.png"] {
        let img = image::open(out.join(png))?;
        assert!(
            img.width() > 100 && img.height() > 100,
            "{png} is too small"
        );
    }

    let artifacts = stored_artifacts(&out.join("parl.db")).await?;
    // The operator's initial shared encoder, then three robots × encoder
    // update, style head, discriminator, map bundle, dataset stats, local
    // policy, metrics.
    assert_eq!(artifacts.len(), 1 + 3 * 7, "stored artifacts");
    let (cloud, artifacts): (Vec<_>, Vec<_>) = artifacts
        .into_iter()
        .partition(|(_, robot, _)| robot.is_none());
    assert_eq!(cloud.len(), 1);
    assert_eq!(cloud[0].0, ArtifactKind::SharedEncoder as i64);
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
    Ok(())
}
