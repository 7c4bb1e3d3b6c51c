//! Hostile-bundle memory bench (not a test; loopback only): the
//! `parl-server` binary as a child process runs a whole round in which
//! every robot uploads the largest MAP_BUNDLE the server accepts (issue 17,
//! item 1): `max_bundle_frames` (10,000) frames at the round's size, each
//! PNG padded with a private ancillary chunk to the longest a frame of that
//! size may be. The scripted robots of the coordinator tests
//! (`server/tests/common`) play the rest of the round.
//!
//! Prints, per round stage, its wall time and the server's peak resident
//! memory (VmHWM, reset at each stage change), and the peak over the round.
//! A round that does not close fails the bench.
//!
//! Run: `cargo bench -p parl-server --bench hostile_bundle`
//! (`-- --robots N --frames N` for other counts). `PARL_BENCH_SERVER=path`
//! runs another build's server, to compare versions on one machine.

#[path = "../server/tests/common/mod.rs"]
mod common;
#[path = "server_process.rs"]
mod server_process;

use std::sync::Arc;
use std::time::{Duration, Instant};

use anyhow::{Context, Result, bail};
use image::{DynamicImage, GrayImage, ImageBuffer, Luma};
use parl_client::Connection;
use parl_proto::bundle::{BundleIndex, BundleWriter, Layer, VERSION};
use parl_proto::v1::{self as pb, RoundStage};
use server_process::{ADMIN, KEY, Server, numeric_flag};

/// The whole round, uploads included, must end within this.
const TIME_LIMIT: Duration = Duration::from_secs(1800);

fn args() -> Result<(usize, usize)> {
    Ok((
        numeric_flag("--robots", 4)?,
        numeric_flag("--frames", 10_000)?,
    ))
}

/// The longest PNG the server accepts for a frame of `width` × `height`
/// pixels of `bytes_per_pixel` (`validate::maps::max_png_bytes`: the
/// filtered rows stored, plus 1/64 and 4 KiB).
fn longest_png(width: u32, height: u32, bytes_per_pixel: u64) -> usize {
    let raw = u64::from(height) * (1 + u64::from(width) * bytes_per_pixel);
    (raw + raw / 64 + 4096) as usize
}

/// `image` encoded as PNG and padded to `length` bytes with a private
/// ancillary chunk ("paRl", which decoders skip) after the IHDR.
fn padded_png(image: DynamicImage, length: usize) -> Result<Vec<u8>> {
    let mut png = std::io::Cursor::new(Vec::new());
    image.write_to(&mut png, image::ImageFormat::Png)?;
    let mut png = png.into_inner();
    // Length, type and CRC: 12 bytes around the filler.
    let filler = length
        .checked_sub(png.len() + 12)
        .context("the frame's PNG is already longer than the padding's target")?;
    let mut chunk = (filler as u32).to_be_bytes().to_vec();
    chunk.extend_from_slice(b"paRl");
    chunk.resize(8 + filler, 0);
    let crc = crc32fast::hash(&chunk[4..]);
    chunk.extend_from_slice(&crc.to_be_bytes());
    // The signature (8 bytes) and the IHDR chunk (25) come first.
    png.splice(33..33, chunk);
    Ok(png)
}

/// A MAP_BUNDLE of `frames` road-only frames, every member as long as the
/// server allows; frame names carry the robot, so robots' bundles differ.
fn hostile_bundle(robot: usize, frames: usize) -> Result<Vec<u8>> {
    let (h, w) = (common::H, common::W);
    let semantic = padded_png(
        DynamicImage::ImageLuma8(GrayImage::new(w, h)),
        longest_png(w, h, 1),
    )?;
    let instance = padded_png(
        DynamicImage::ImageLuma16(ImageBuffer::<Luma<u16>, _>::new(w, h)),
        longest_png(w, h, 2),
    )?;
    let index = BundleIndex {
        version: VERSION,
        layers: vec![Layer::Semantic, Layer::Instance],
        height: h,
        width: w,
        frames: (0..frames)
            .map(|f| format!("robot{robot}/frame{f:05}"))
            .collect(),
        source: Vec::new(),
        tasks: Vec::new(),
    };
    let mut writer = BundleWriter::new(Vec::new(), index)?;
    for _ in 0..frames {
        writer.push_frame(&[&semantic, &instance])?;
    }
    Ok(writer.finish()?)
}

/// Starts a round for `tokens`' robots and advances it to generator
/// training; returns its id.
async fn start_round(admin: &Connection, url: &str, tokens: &[String]) -> Result<u64> {
    let mut ops = admin.operator();
    let round = ops
        .start_round(pb::StartRoundRequest {
            config: Some(common::round_config(tokens.len() as u32, 600)),
        })
        .await?
        .into_inner();
    for token in tokens {
        Connection::connect(url, Some(token))
            .await?
            .robot()
            .join_round(pb::JoinRoundRequest { round_id: round.id })
            .await?;
    }
    ops.advance_round(pb::AdvanceRoundRequest {
        round_id: round.id,
        to: RoundStage::GeneratorTraining as i32,
        reason: "all robots joined".into(),
    })
    .await?;
    Ok(round.id)
}

/// One stage's wall time and the server's peak RSS in it.
struct StagePeak {
    stage: RoundStage,
    seconds: f64,
    peak_mib: f64,
}

/// Follows the round until it ends: each stage's time and peak RSS.
async fn watch(server: &Server, admin: &Connection, round_id: u64) -> Result<Vec<StagePeak>> {
    let resets = server.reset_peak();
    let mut peaks = Vec::new();
    let mut stage = RoundStage::GeneratorTraining;
    let mut since = Instant::now();
    loop {
        tokio::time::sleep(Duration::from_millis(50)).await;
        let round = admin
            .operator()
            .get_round(pb::GetRoundRequest { round_id })
            .await?
            .into_inner();
        let now = RoundStage::try_from(round.stage).context("stage")?;
        if now == stage {
            continue;
        }
        let (_, peak_kib) = server.memory()?;
        peaks.push(StagePeak {
            stage,
            seconds: since.elapsed().as_secs_f64(),
            peak_mib: peak_kib as f64 / 1024.0,
        });
        if resets {
            server.reset_peak();
        }
        (stage, since) = (now, Instant::now());
        match now {
            RoundStage::Closed => return Ok(peaks),
            RoundStage::Failed => bail!("round {round_id} failed: {}", round.failure_reason),
            _ => {}
        }
    }
}

#[tokio::main]
async fn main() -> Result<()> {
    let (robots, frames) = args()?;
    let built = Instant::now();
    let bundles: Vec<Arc<Vec<u8>>> = (0..robots)
        .map(|r| hostile_bundle(r, frames).map(Arc::new))
        .collect::<Result<_>>()?;
    let bundle_mib = bundles[0].len() as f64 / (1 << 20) as f64;
    println!(
        "{robots} robots, each a MAP_BUNDLE of {frames} frames at {}x{} ({bundle_mib:.1} MiB), built in {:.1} s",
        common::H,
        common::W,
        built.elapsed().as_secs_f64()
    );

    let dir = tempfile::tempdir()?;
    let server = Server::start(&dir.path().join("hostile.db"))?;
    let admin = Connection::connect(&server.url, Some(ADMIN)).await?;
    let mut tokens = Vec::new();
    for r in 0..robots {
        let registered = Connection::connect(&server.url, None)
            .await?
            .register(KEY, &format!("robot-{r}"))
            .await?;
        tokens.push(registered.token);
    }
    let round_id = start_round(&admin, &server.url, &tokens).await?;
    let (_, idle_kib) = server.memory()?;
    let scripts = bundles.into_iter().enumerate().map(|(r, bundle)| {
        let mut script = common::Script::honest(r as u64);
        script.map_bundle = Some(bundle);
        script
    });
    let robots_done: Vec<_> = tokens
        .iter()
        .zip(scripts)
        .map(|(token, script)| {
            tokio::spawn(common::run_robot(
                server.url.clone(),
                token.clone(),
                round_id,
                script,
            ))
        })
        .collect();
    let started = Instant::now();
    let peaks = tokio::time::timeout(TIME_LIMIT, watch(&server, &admin, round_id))
        .await
        .context("the round ran past the bench's time limit")??;
    for robot in robots_done {
        robot.await.context("a scripted robot panicked")?;
    }

    println!(
        "round {round_id} closed in {:.1} s; server RSS before the round {:.1} MiB",
        started.elapsed().as_secs_f64(),
        idle_kib as f64 / 1024.0
    );
    println!();
    println!("| stage | wall time | server peak RSS |");
    println!("|---|---:|---:|");
    for peak in &peaks {
        println!(
            "| {} | {:.1} s | {:.1} MiB |",
            peak.stage.as_str_name().trim_start_matches("ROUND_STAGE_"),
            peak.seconds,
            peak.peak_mib
        );
    }
    let most = peaks.iter().map(|p| p.peak_mib).fold(0.0, f64::max);
    println!(
        "| whole round | {:.1} s | {most:.1} MiB |",
        started.elapsed().as_secs_f64()
    );
    Ok(())
}
