//! Transfer benchmark (not a test): uploads and downloads 1, 64 and 256 MiB
//! artifacts over loopback through the real client library into a real
//! `parl-server` child process, with one robot and with 8 robots at once, and
//! prints throughput and the server's resident memory.
//!
//! Run: `cargo bench -p parl-server --bench transfer` (add `-- --full` for
//! 8 × 256 MiB too, or `-- --only 64x1,64x8` for chosen SIZExROBOTS cases).
//! `PARL_BENCH_SERVER=<path>` runs another build's server. Targets (issue 2): one stream ≥ 300 MB/s each way;
//! 8 × 64 MiB ≥ 450 MiB/s aggregate; server RSS growth < 64 MiB.
//!
//! The last two columns are CPU time per GiB moved, the server's (uploads
//! counted until it settled) and this process's (the robots'): unlike MB/s
//! they hardly depend on what else the machine runs.
//!
//! Measured 2026-12-16 17:25 UTC, 2 cores under load average 7.5–8.7 (other
//! builds), `--only 256x1,64x8`, main's server and this one interleaved, two
//! runs each (`PARL_BENCH_SERVER` = a copy of main's binary):
//!
//! | server | case | upload MB/s | download MB/s | server CPU s/GiB up, down |
//! |---|---|---:|---:|---:|
//! | main (sqlx bind / SELECT) | 256 MiB × 1 | 154, 221 | 423, 428 | 4.24/4.04, 2.52/2.36 |
//! | blob I/O | 256 MiB × 1 | 190, 271 | 509, 423 | 3.60/3.48, 1.64/1.40 |
//! | main | 64 MiB × 8 | 168, 209 | 218, 249 | 4.66/4.50, 2.12/2.22 |
//! | blob I/O | 64 MiB × 8 | 223, 214 | 300, 310 | 3.86/3.96, 1.36/1.42 |
//!
//! RSS growth: 9–11 MiB (256 × 1), 35–42 MiB (64 × 8), ≤ 46 MiB for main.
//! Tried and dropped (no gain measured here): a group commit of several
//! uploads' chunks in one transaction, checkpoints deferred until the writer
//! idles (they only moved the copy into the download phase), 256 KiB HTTP/2
//! frames, a 2 MiB mmap threshold. At this load MB/s swing by ±30 % run to
//! run.
//!
//! Quiet machine (18:25 UTC, load average 0.8–0.9), this server, two runs
//! of `--only 256x1,64x8` (main's binary was not at hand for a side by side):
//! 256 MiB × 1 upload 271 / 271 MB/s, download 582 / 531 MB/s; 64 MiB × 8
//! aggregate upload 285 / 294 MiB/s, download 555 / 589 MiB/s; RSS growth
//! ≤ 43 MiB; server CPU 4.0–4.7 s/GiB up, 1.4–1.9 down. Downloads meet the
//! targets (≥ 300 MB/s one stream, ≥ 450 MiB/s for 8 × 64 MiB); uploads do
//! not (the WAL write plus its checkpoint copy every byte twice, on a server
//! that shares the 2 cores with the robots).
//!
//! Upload chunks as `bytes::Bytes` (2026-12-16 20:08–20:10 UTC, load average
//! 11.7–14.0: two other helpers' builds; `--only 256x1,64x8`, main's server
//! binary and this one interleaved, three runs each; server / robots' CPU
//! s/GiB of the upload phase):
//!
//! | server | case | upload MB/s | server CPU s/GiB up | robots' CPU s/GiB up | upload RSS growth MiB |
//! |---|---|---:|---:|---:|---:|
//! | main | 256 MiB × 1 | 126, 152, 119 | 3.60, 3.88, 4.56 | 0.60, 0.72, 0.92 | 9.3–9.5 |
//! | `Bytes` chunks | 256 MiB × 1 | 166, 80, 189 | 3.40, 4.24, 3.24 | 0.72, 0.76, 0.56 | 8.4–8.5 |
//! | main | 64 MiB × 8 | 86, 106, 127 | 6.50, 5.02, 4.20 | 1.12, 1.06, 1.02 | 40.9–41.8 |
//! | `Bytes` chunks | 64 MiB × 8 | 126, 119, 142 | 5.16, 4.82, 4.32 | 1.08, 1.04, 0.96 | 34.1–35.1 |
//!
//! Three more pairs at 20:23–20:29 UTC (load average 17–27, MB/s meaningless):
//! server CPU s/GiB up, main / `Bytes`: 256 × 1 3.68, 3.40, 3.96 / 5.08,
//! 3.60, 3.80; 64 × 8 4.74, 4.16, 4.40 / 4.60, 3.96, 4.36; upload RSS growth
//! 64 × 8 45.7, 41.8, 45.4 / 34.0, 35.4, 37.5 MiB. Over all six pairs the
//! server's upload CPU averages 3.85 / 3.89 s/GiB (256 × 1) and 4.84 / 4.54
//! (64 × 8), the robots' 0.73 / 0.69 and 1.05 / 1.03: the decode copy is gone
//! (7–10 MiB less RSS with 8 robots, every run), the CPU saving is at most a
//! few per cent, inside this load's noise. Three more pairs at 20:45–20:47
//! UTC (load average 6.1–6.7), main / `Bytes`: 256 × 1 upload 197, 258, 213 /
//! 228, 217, 172 MB/s, server 3.76, 3.56, 3.72 / 3.60, 3.72, 4.32 s/GiB;
//! 64 × 8 upload 218, 208, 183 / 208, 228, 184 MB/s, server 4.32, 4.20, 4.94 /
//! 4.48, 4.52, 4.96 s/GiB, RSS growth 40.9–43.7 / 33.6–36.1 MiB: no
//! throughput or CPU change measurable, the memory one holds. The upload
//! targets stay unmet.
//! Where the server's upload CPU goes (`perf record -e cpu-clock -g` on the
//! server during the 64 × 8 uploads: main's server / this one; the
//! shares swing with the load): the kernel copying into the page cache for
//! `write`/`pwrite` 44 % / 14 % (about half WAL frames, half the checkpoint
//! copying them into the database), kernel-to-user copies (socket receive,
//! checkpoint `pread`) 5 % / 8 %, SHA-256 (SHA-NI, `sha2::sha256::x86`)
//! 7.5 % / 13.5 %, scheduling and wake-ups 9 % / 12 %, page faults 6 % / 7 %,
//! ext4 bookkeeping 3.5 % / 9 %, user-space memcpy 5 %, WAL checksums 3–4 %,
//! h2/hyper/tonic/tokio 2–2.5 %, malloc 1.5 %. The one large share left is
//! SQLite writing each byte twice (WAL, then checkpoint); keeping chunk rows
//! in an attached rollback-journal database (pages appended to a database
//! are not journaled) would remove the second write and the WAL checksums.
//!
//! Chunk rows in a second SQLite file in rollback-journal mode (built and
//! measured 2026-12-18, not merged): the file attached to every
//! connection as `chunks`, chunks committed there before the database
//! counts them, rows deleted after their upload's. Pages appended to a
//! rollback-journal file are written once and never journaled, so the
//! second copy goes away, but a rollback journal is only power-safe when
//! every commit fsyncs. One run, 18:33–18:34 UTC, helpers paused (load
//! average 2.4–3.4), `--only 256x1,64x8`, main's binary interleaved, two
//! runs each; server CPU s/GiB up:
//!
//! | server | 256 MiB × 1 upload MB/s | 64 MiB × 8 upload MB/s | server CPU s/GiB up (256 × 1, 64 × 8) |
//! |---|---:|---:|---:|
//! | main (WAL) | 138, 164 | 158, 170 | 5.64/4.72, 4.74/4.62 |
//! | chunk file, `synchronous = NORMAL` | 176, 143 | 123, 175 | 3.60/4.08, 4.40/4.98 |
//! | chunk file, `synchronous = OFF` | 222, 255 | 237, 361 | 3.60/3.96, 3.32/3.68 |
//!
//! `NORMAL` (an fsync per 4 MiB run) makes every acknowledged chunk durable
//! but serialises eight streams behind one fsync at a time; `OFF` is
//! 1.4–2.1× main's uploads, but a power loss in the middle of a commit can
//! tear the chunk table's b-tree pages (committed artifacts included), which
//! the WAL store never does. Neither was merged: no power-safe SQLite mode
//! writes a byte once without an fsync before the answer, and the disk takes
//! 290–550 MB/s with `fdatasync` (`dd bs=1M count=256 conv=fdatasync`), so
//! a durable answer cannot pass the targets here either. Lesson for the
//! attempt: set a `cache_size` of an attached file in pages, not KiB (SQLite
//! converts KiB with the page size it knows at that moment, 4 KiB for a file
//! not yet read: `-10240` allowed 160 MiB of 64 KiB pages, 165 MiB of RSS).
//!
//! Upload time excludes the client hashing its file beforehand; download time
//! includes the client hashing as bytes arrive and writing to disk. Between
//! the phases the bench waits for the server to go idle and prints how long
//! that took ("busy after upload"): work the server defers past its answer
//! (WAL checkpoints) shows there instead of slowing the downloads.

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
    let dir = tempfile::tempdir()?;
    let server = Server::start(&dir.path().join("bench.db"))?;
    // Let the server settle, then take its baseline memory.
    tokio::time::sleep(std::time::Duration::from_millis(300)).await;
    let (rss_start_kib, _) = server.memory()?;
    server.settle().await?;
    let per_phase = server.reset_peak();

    println!("server start RSS {:.1} MiB", rss_start_kib as f64 / 1024.0);
    if !per_phase {
        println!("(peak RSS cannot be reset here: each peak is the highest so far)");
    }
    println!(
        "| size | robots | upload MB/s | upload MiB/s | download MB/s | download MiB/s | busy after upload s | upload peak RSS growth MiB | download peak RSS growth MiB | server CPU s/GiB up, down | robots' CPU s/GiB up, down |"
    );
    println!("|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|---:|");
    for (seed, (size_mib, robots)) in plan.into_iter().enumerate() {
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
