//! Transfer benchmark (not a test): uploads and downloads 1, 64 and 256 MiB
//! artifacts over loopback through the real client library into a real
//! `parl-server` child process, with one robot and with 8 robots at once, and
//! prints throughput and the server's resident memory.
//!
//! Run: `cargo bench -p parl-server --bench transfer` (add `-- --full` for
//! 8 × 256 MiB too, or `-- --only 64x1,64x8` for chosen SIZExROBOTS cases;
//! `-- --durability normal,full` runs the plan once per server durability
//! setting, each on a fresh server, for the cost of an fsync per commit).
//! `PARL_BENCH_SERVER=<path>` runs another build's server. Targets (issue 2):
//! one stream ≥ 300 MB/s each way; 8 × 64 MiB ≥ 450 MiB/s aggregate; server
//! RSS growth < 64 MiB.
//!
//! Upload time excludes the client hashing its file beforehand; download time
//! includes the client hashing as bytes arrive and writing to disk. Between
//! the phases the bench waits for the server to go idle (no CPU and no thread
//! waiting for the disk over 400 ms) and prints how long that took ("busy
//! after upload"): the WAL checkpoint the server runs after answering shows
//! there, and in the server's upload CPU, instead of slowing the downloads.
//! The last two columns are CPU time per GiB moved, the server's (uploads
//! counted until it settled) and this process's (the robots').
//!
//!
//! Results, their history and what made the difference: docs/perf-transfers.md.

use std::io::Write;
use std::path::{Path, PathBuf};
use std::time::Instant;

use anyhow::{Context, Result};
use parl_client::Connection;
use parl_proto::v1::{ArtifactKind, RegisterRequest};

#[path = "server_process.rs"]
mod server_process;

use server_process::{KEY, Server};

const MIB: u64 = 1 << 20;

/// A valid safetensors file of exactly `size` bytes (one U8 tensor), whose
/// data is pseudo-random from `seed` so every robot's content differs.
fn write_artifact(path: &Path, size: u64, seed: u64) -> Result<()> {
    let mut header_len = 0;
    let mut json = String::new();
    for _ in 0..3 {
        let data = size - 8 - header_len;
        json = format!(r#"{{"w":{{"dtype":"U8","shape":[{data}],"data_offsets":[0,{data}]}}}}"#);
        header_len = json.len() as u64;
    }
    let data = size - 8 - header_len;
    anyhow::ensure!(
        json.contains(&format!("[0,{data}]")),
        "header length did not converge"
    );
    let mut out = std::io::BufWriter::new(std::fs::File::create(path)?);
    out.write_all(&header_len.to_le_bytes())?;
    out.write_all(json.as_bytes())?;
    let mut x = seed.wrapping_mul(0x9E37_79B9_7F4A_7C15) | 1;
    let mut block = vec![0u8; MIB as usize];
    let mut left = data;
    while left > 0 {
        for b in block.chunks_mut(8) {
            x ^= x << 13;
            x ^= x >> 7;
            x ^= x << 17;
            b.copy_from_slice(&x.to_le_bytes()[..b.len()]);
        }
        let n = left.min(MIB) as usize;
        out.write_all(&block[..n])?;
        left -= n as u64;
    }
    out.flush()?;
    Ok(())
}

struct Row {
    size_mib: u64,
    robots: usize,
    up_s: f64,
    down_s: f64,
    /// Seconds the server stayed busy after the uploads had been answered.
    settle_s: f64,
    /// Peak RSS during the uploads, KiB.
    up_peak_kib: u64,
    /// Peak RSS during the downloads, KiB.
    down_peak_kib: u64,
    /// Server CPU time, clock ticks: uploads until settled, downloads.
    up_server_ticks: u64,
    down_server_ticks: u64,
    /// This process's (the robots') CPU time, clock ticks: uploads, downloads.
    up_client_ticks: u64,
    down_client_ticks: u64,
}

/// CPU time this process has used, in clock ticks (utime + stime).
fn own_cpu_ticks() -> Result<u64> {
    let stat = std::fs::read_to_string("/proc/self/stat")?;
    let rest = stat.rsplit_once(')').context("malformed stat")?.1;
    let fields: Vec<&str> = rest.split_whitespace().collect();
    let ticks = |i: usize| -> Result<u64> { Ok(fields.get(i).context("short stat")?.parse()?) };
    Ok(ticks(11)? + ticks(12)?)
}

async fn scenario(
    server: &Server,
    dir: &Path,
    size_mib: u64,
    robots: usize,
    seed: u64,
) -> Result<Row> {
    let size = size_mib * MIB;
    let mut files = Vec::new();
    let mut conns = Vec::new();
    for r in 0..robots {
        let path = dir.join(format!("a-{size_mib}-{robots}-{r}.safetensors"));
        write_artifact(&path, size, seed * 100 + r as u64)?;
        let (sha, len) = parl_client::sha256_file(&path).await?;
        let anonymous = Connection::connect(&server.url, None).await?;
        let reg = anonymous
            .robot()
            .register(RegisterRequest {
                enrollment_key: KEY.into(),
                name: format!("bench-{r}"),
            })
            .await?
            .into_inner();
        conns.push(anonymous.with_token(&reg.token)?);
        files.push((path, sha, len));
    }
    server.reset_peak();
    let (server_t0, client_t0) = (server.cpu_ticks()?, own_cpu_ticks()?);
    let start = Instant::now();
    // Each robot is its own task, as each would be its own process.
    let uploads = files.iter().zip(&conns).map(|((path, sha, len), conn)| {
        let (conn, path, sha, len) = (conn.clone(), path.clone(), sha.clone(), *len);
        tokio::spawn(async move {
            parl_client::upload_file_hashed(&conn, &path, ArtifactKind::EncoderUpdate, 0, &sha, len)
                .await
        })
    });
    for result in futures::future::join_all(uploads).await {
        result??;
    }
    let up_s = start.elapsed().as_secs_f64();
    let up_client_ticks = own_cpu_ticks()? - client_t0;
    let settle_s = server.settle().await?;
    let (_, up_peak_kib) = server.memory()?;
    let up_server_ticks = server.cpu_ticks()? - server_t0;

    server.reset_peak();
    let (server_t0, client_t0) = (server.cpu_ticks()?, own_cpu_ticks()?);
    let start = Instant::now();
    let outs: Vec<PathBuf> = (0..robots)
        .map(|r| dir.join(format!("d-{size_mib}-{robots}-{r}")))
        .collect();
    let downloads = files
        .iter()
        .zip(&conns)
        .zip(&outs)
        .map(|(((_, sha, _), conn), out)| {
            let (conn, sha, out) = (conn.clone(), sha.clone(), out.clone());
            tokio::spawn(async move { parl_client::download_to_file(&conn, &sha, &out).await })
        });
    for result in futures::future::join_all(downloads).await {
        result??;
    }
    let down_s = start.elapsed().as_secs_f64();
    let (_, down_peak_kib) = server.memory()?;
    let down_server_ticks = server.cpu_ticks()? - server_t0;
    let down_client_ticks = own_cpu_ticks()? - client_t0;
    for ((path, _, _), out) in files.iter().zip(&outs) {
        std::fs::remove_file(path)?;
        std::fs::remove_file(out)?;
    }
    Ok(Row {
        size_mib,
        robots,
        up_s,
        down_s,
        settle_s,
        up_peak_kib,
        down_peak_kib,
        up_server_ticks,
        down_server_ticks,
        up_client_ticks,
        down_client_ticks,
    })
}

/// `SIZExROBOTS` pairs, e.g. `64x8`.
fn parse_plan(list: &str) -> Result<Vec<(u64, usize)>> {
    list.split(',')
        .map(|item| {
            let (size, robots) = item
                .split_once('x')
                .with_context(|| format!("--only {item:?}: expected SIZExROBOTS, e.g. 64x8"))?;
            Ok((size.trim().parse()?, robots.trim().parse()?))
        })
        .collect()
}

#[tokio::main]
async fn main() -> Result<()> {
    let args: Vec<String> = std::env::args().collect();
    let full = args.iter().any(|a| a == "--full");
    let only = args
        .iter()
        .position(|a| a == "--only")
        .and_then(|i| args.get(i + 1));
    let plan = match only {
        Some(list) => parse_plan(list)?,
        None if full => vec![(1, 1), (64, 1), (256, 1), (1, 8), (64, 8), (256, 8)],
        None => vec![(1, 1), (64, 1), (256, 1), (1, 8), (64, 8)],
    };
    let durabilities: Vec<String> = args
        .iter()
        .position(|a| a == "--durability")
        .and_then(|i| args.get(i + 1))
        .map_or(vec!["normal".to_owned()], |list| {
            list.split(',').map(str::to_owned).collect()
        });
    for durability in &durabilities {
        run_plan(&plan, durability).await?;
    }
    Ok(())
}

/// Every case of `plan` against one fresh server started with `--durability`.
async fn run_plan(plan: &[(u64, usize)], durability: &str) -> Result<()> {
    let dir = tempfile::tempdir()?;
    let server = Server::start_with(&dir.path().join("bench.db"), &["--durability", durability])?;
    // Let the server settle, then take its baseline memory.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let (rss_start_kib, _) = server.memory()?;
    server.settle().await?;
    let per_phase = server.reset_peak();

    println!(
        "\ndurability {durability}: server start RSS {:.1} MiB",
        rss_start_kib as f64 / 1024.0
    );
    if !per_phase {
        println!("(peak RSS cannot be reset here: each peak is the highest so far)");
    }
    println!(
        "| size | robots | upload MB/s | upload MiB/s | download MB/s | download MiB/s | busy after upload s | upload peak RSS growth MiB | download peak RSS growth MiB | server CPU s/GiB up, down | robots' CPU s/GiB up, down |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (seed, &(size_mib, robots)) in plan.iter().enumerate() {
        let row = scenario(&server, dir.path(), size_mib, robots, seed as u64 + 1).await?;
        let bytes = (row.size_mib * MIB) as f64 * row.robots as f64;
        let growth = |peak: u64| peak.saturating_sub(rss_start_kib) as f64 / 1024.0;
        // Clock ticks are 1/100 s on Linux.
        let per_gib = |ticks: u64| ticks as f64 / 100.0 / (bytes / (1u64 << 30) as f64);
        println!(
            "| {} MiB | {} | {:.0} | {:.0} | {:.0} | {:.0} | {:.1} | {:.1} | {:.1} | {:.2}, {:.2} | {:.2}, {:.2} |",
            row.size_mib,
            row.robots,
            bytes / row.up_s / 1e6,
            bytes / row.up_s / MIB as f64,
            bytes / row.down_s / 1e6,
            bytes / row.down_s / MIB as f64,
            row.settle_s,
            growth(row.up_peak_kib),
            growth(row.down_peak_kib),
            per_gib(row.up_server_ticks),
            per_gib(row.down_server_ticks),
            per_gib(row.up_client_ticks),
            per_gib(row.down_client_ticks),
        );
    }
    Ok(())
}
