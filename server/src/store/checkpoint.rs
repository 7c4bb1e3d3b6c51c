//! WAL checkpoints on their own connection, off the writer's path.
//!
//! Every stored byte is written twice: into the WAL at commit, then into the
//! database file by a checkpoint, which with `synchronous = NORMAL` also
//! fsyncs both files. SQLite's automatic checkpoint runs inside the commit
//! that crosses its threshold, so the single writer stopped for the whole
//! copy and both fsyncs every 64 MiB (measured: about half the writer
//! thread's time in a 256 MiB upload). Here automatic checkpoints are off;
//! this task runs `PASSIVE` checkpoints, which never block the writer, each
//! time the writer reports [`CHECKPOINT_PAGES`] new pages and once a second.
//! Should the WAL still run ahead by [`BACKLOG_CAP_FRAMES`] (a disk slower
//! than the writer), a `RESTART` checkpoint makes the writer wait until the
//! WAL is copied and can start over, which bounds the WAL file on disk.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use sqlx::sqlite::SqlitePool;
use tokio::sync::{Notify, watch};
use tokio::task::JoinHandle;

/// Pages the writer appends between checkpoints (32 MiB of 64 KiB pages).
pub const CHECKPOINT_PAGES: u64 = 16384;

/// WAL frames not yet copied past which writers wait for a checkpoint
/// (256 MiB of 64 KiB pages).
pub const BACKLOG_CAP_FRAMES: i64 = 16384;

/// Checkpoint even without a report this often, for small writes that do
/// not report (rounds, leases).
const TICK: Duration = Duration::from_secs(5);

/// The writer's side: counts pages and wakes the checkpointer.
#[derive(Debug, Default)]
pub struct WalPressure {
    pages: AtomicU64,
    wake: Notify,
}

impl WalPressure {
    /// Records `pages` pages written to the WAL by a commit.
    pub fn wrote(&self, pages: u64) {
        let before = self.pages.fetch_add(pages, Ordering::Relaxed);
        if before + pages >= CHECKPOINT_PAGES {
            self.wake.notify_one();
        }
    }
}

/// The running checkpointer.
#[derive(Debug)]
pub struct Checkpointer {
    stop: watch::Sender<bool>,
    task: JoinHandle<()>,
}

impl Checkpointer {
    /// Starts checkpointing through `pool` (one connection of its own).
    pub fn start(pool: SqlitePool, pressure: Arc<WalPressure>) -> Self {
        let (stop, stopped) = watch::channel(false);
        let task = tokio::spawn(run(pool, pressure, stopped));
        Self { stop, task }
    }

    /// Stops the task after its current checkpoint.
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        let _ = self.task.await;
    }
}

async fn run(pool: SqlitePool, pressure: Arc<WalPressure>, mut stopped: watch::Receiver<bool>) {
    loop {
        tokio::select! {
            () = pressure.wake.notified() => {}
            () = tokio::time::sleep(TICK) => {}
            _ = stopped.wait_for(|stop| *stop) => break,
        }
        pressure.pages.store(0, Ordering::Relaxed);
        match checkpoint(&pool, "PASSIVE").await {
            Ok(backlog) if backlog > BACKLOG_CAP_FRAMES => {
                tracing::debug!(backlog, "WAL backlog over its cap: restarting checkpoint");
                if let Err(error) = checkpoint(&pool, "RESTART").await {
                    tracing::warn!(%error, "WAL checkpoint (RESTART) failed");
                }
            }
            Ok(_) => {}
            Err(error) => tracing::warn!(%error, "WAL checkpoint failed"),
        }
    }
    pool.close().await;
}

/// Runs one checkpoint; returns the frames still not copied.
async fn checkpoint(pool: &SqlitePool, mode: &str) -> Result<i64, sqlx::Error> {
    let (_busy, log, copied): (i64, i64, i64) =
        sqlx::query_as(&format!("PRAGMA wal_checkpoint({mode})"))
            .fetch_one(pool)
            .await?;
    Ok(log.saturating_sub(copied))
}
