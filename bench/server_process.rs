//! The `parl-server` binary as a child process of a bench: started on a
//! fresh port, its memory and CPU time read from `/proc`.

#![allow(dead_code)]

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::Instant;

use anyhow::{Context, Result};

pub const KEY: &str = "bench-enrollment-key";
pub const ADMIN: &str = "bench-admin-token";

pub struct Server {
    pub child: Child,
    pub url: String,
}

impl Server {
    pub fn start(db: &Path) -> Result<Self> {
        Self::start_with(db, &[])
    }

    /// Starts it with `extra` flags after the usual ones.
    pub fn start_with(db: &Path, extra: &[&str]) -> Result<Self> {
        // PARL_BENCH_SERVER runs another build's server (to compare versions
        // side by side on one machine); default: this build's.
        let binary = std::env::var_os("PARL_BENCH_SERVER").map_or_else(
            || PathBuf::from(env!("CARGO_BIN_EXE_parl-server")),
            PathBuf::from,
        );
        let mut child = Command::new(binary)
            .args(["serve", "--listen", "127.0.0.1:0", "--db"])
            .arg(db)
            .args(["--enrollment-key", KEY, "--admin-token", ADMIN])
            .args(extra)
            .env("RUST_LOG", "warn")
            .stdout(Stdio::piped())
            .spawn()
            .context("spawn parl-server")?;
        let mut line = String::new();
        BufReader::new(child.stdout.take().context("stdout")?).read_line(&mut line)?;
        let addr = line
            .trim()
            .rsplit(' ')
            .next()
            .context("no address")?
            .to_owned();
        Ok(Self {
            child,
            url: format!("http://{addr}"),
        })
    }

    /// (VmRSS, VmHWM) in KiB.
    pub fn memory(&self) -> Result<(u64, u64)> {
        let status = std::fs::read_to_string(format!("/proc/{}/status", self.child.id()))?;
        let field = |name: &str| {
            status
                .lines()
                .find(|l| l.starts_with(name))
                .and_then(|l| l.split_whitespace().nth(1))
                .and_then(|v| v.parse().ok())
                .unwrap_or(0)
        };
        Ok((field("VmRSS:"), field("VmHWM:")))
    }

    /// CPU time the server has used, in clock ticks (utime + stime).
    pub fn cpu_ticks(&self) -> Result<u64> {
        let stat = std::fs::read_to_string(format!("/proc/{}/stat", self.child.id()))?;
        // Fields after the parenthesised command name; utime and stime are 14 and 15.
        let rest = stat.rsplit_once(')').context("malformed stat")?.1;
        let fields: Vec<&str> = rest.split_whitespace().collect();
        let ticks = |i: usize| -> Result<u64> { Ok(fields.get(i).context("short stat")?.parse()?) };
        Ok(ticks(11)? + ticks(12)?)
    }

    /// Whether one of the server's threads waits for the disk (state `D`,
    /// e.g. a checkpoint's fsync), which uses no CPU.
    pub fn waits_for_disk(&self) -> Result<bool> {
        let tasks = std::fs::read_dir(format!("/proc/{}/task", self.child.id()))?;
        for task in tasks {
            let stat = std::fs::read_to_string(task?.path().join("stat")).unwrap_or_default();
            let state = stat
                .rsplit_once(')')
                .and_then(|(_, rest)| rest.split_whitespace().next());
            if state == Some("D") {
                return Ok(true);
            }
        }
        Ok(false)
    }

    /// Waits until the server is idle (no CPU used and no thread waiting
    /// for the disk, over two 200 ms windows in a row, at most 30 s), so
    /// work it does after answering (copying the WAL into the database,
    /// which starts 100 ms after the writer's last commit and fsyncs both
    /// files) is not charged to the next phase; returns the seconds waited.
    pub async fn settle(&self) -> Result<f64> {
        let start = Instant::now();
        let mut last = self.cpu_ticks()?;
        let mut quiet = 0;
        while start.elapsed().as_secs() < 30 && quiet < 2 {
            tokio::time::sleep(std::time::Duration::from_millis(200)).await;
            let now = self.cpu_ticks()?;
            let idle = now == last && !self.waits_for_disk()?;
            quiet = if idle { quiet + 1 } else { 0 };
            last = now;
        }
        Ok(start.elapsed().as_secs_f64())
    }

    /// Resets the server's peak RSS (VmHWM) to its current RSS, so each
    /// phase's peak is its own; false where the kernel does not allow it.
    pub fn reset_peak(&self) -> bool {
        std::fs::write(format!("/proc/{}/clear_refs", self.child.id()), "5").is_ok()
    }
}

impl Drop for Server {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

/// The number after `flag` on the command line, `default` without the flag.
pub fn numeric_flag(flag: &str, default: usize) -> Result<usize> {
    let args: Vec<String> = std::env::args().collect();
    match args.iter().position(|a| a == flag) {
        Some(i) => args
            .get(i + 1)
            .with_context(|| format!("{flag} needs a number"))?
            .parse()
            .with_context(|| format!("{flag}: not a number")),
        None => Ok(default),
    }
}
