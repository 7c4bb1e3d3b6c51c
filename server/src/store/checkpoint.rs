//! WAL checkpoints on their own connection, while the writer rests.
//!
//! Every stored byte is written twice: into the WAL at commit, then into the
//! database file by a checkpoint, which with `synchronous = NORMAL` also
//! fsyncs both files. SQLite's automatic checkpoint runs inside the commit
//! that crosses its threshold, so the single writer stopped for the whole
//! copy and both fsyncs every 64 MiB; automatic checkpoints are off here.
//! A checkpoint running *beside* the writer does not stop it, but on a small
//! machine it takes the cores the uploads need; the copy is the same work
//! either way, done while the robots wait or after they are answered
//! (measurements: docs/perf-transfers.md).
//!
//! So this task copies the WAL once the writer has rested for
//! [`CheckpointPolicy::rest`]: a burst of uploads is absorbed by the WAL
//! (committed, and as crash-safe as any WAL commit) and copied after it.
//! The WAL is bounded: once [`CheckpointPolicy::backlog_pages`] pages are
//! waiting, the task copies at once without waiting for rest (`PASSIVE`,
//! beside the writer), and when the WAL file holds that many pages, a
//! `RESTART` checkpoint then makes the writer wait until the WAL is copied
//! and can start over from its beginning. The price of a long WAL: reads of
//! recent pages look them up in the WAL index, and recovery after a crash
//! rereads the whole WAL.

use std::sync::Arc;
use std::sync::atomic::{AtomicU64, Ordering};
use std::time::Duration;

use sqlx::sqlite::SqlitePool;
use tokio::sync::{Notify, watch};
use tokio::task::JoinHandle;

/// When the checkpointer copies the WAL.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct CheckpointPolicy {
    /// How long the writer must have committed nothing before the WAL is
    /// copied.
    pub rest: Duration,
    /// Pages (64 KiB) waiting in the WAL past which it is copied without
    /// waiting for rest.
    pub backlog_pages: u64,
    /// How often to look for writes that report no pages (rounds, leases).
    pub tick: Duration,
}

impl Default for CheckpointPolicy {
    /// Copies 100 ms after the last commit, or at 1 GiB of waiting pages:
    /// eight robots' 64 MiB uploads fit in the WAL twice over.
    fn default() -> Self {
        Self {
            rest: Duration::from_millis(100),
            backlog_pages: 16_384,
            tick: Duration::from_secs(1),
        }
    }
}

/// The writer's side: counts pages and wakes the checkpointer at every
/// commit.
#[derive(Debug, Default)]
pub struct WalPressure {
    /// Pages written to the WAL since the last checkpoint began.
    pages: AtomicU64,
    wake: Notify,
}

impl WalPressure {
    /// Records a commit that wrote `pages` pages to the WAL.
    pub fn wrote(&self, pages: u64) {
        self.pages.fetch_add(pages, Ordering::Relaxed);
        self.wake.notify_one();
    }

    fn pending_pages(&self) -> u64 {
        self.pages.load(Ordering::Relaxed)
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
    pub fn start(pool: SqlitePool, pressure: Arc<WalPressure>, policy: CheckpointPolicy) -> Self {
        let (stop, stopped) = watch::channel(false);
        let task = tokio::spawn(run(pool, pressure, policy, stopped));
        Self { stop, task }
    }

    /// Stops the task after its current checkpoint.
    pub async fn stop(self) {
        let _ = self.stop.send(true);
        let _ = self.task.await;
    }
}

async fn run(
    pool: SqlitePool,
    pressure: Arc<WalPressure>,
    policy: CheckpointPolicy,
    mut stopped: watch::Receiver<bool>,
) {
    loop {
        tokio::select! {
            () = pressure.wake.notified() => {}
            () = tokio::time::sleep(policy.tick) => {}
            _ = stopped.wait_for(|stop| *stop) => break,
        }
        tokio::select! {
            () = writer_rested(&pressure, &policy) => {}
            _ = stopped.wait_for(|stop| *stop) => break,
        }
        let pages = pressure.pages.swap(0, Ordering::Relaxed);
        let started = std::time::Instant::now();
        let copied = checkpoint(&pool, "PASSIVE").await;
        if pages > 0 {
            tracing::debug!(
                pages,
                ms = started.elapsed().as_millis() as u64,
                "WAL checkpointed"
            );
        }
        match copied {
            // The WAL starts over from its beginning only when a writer finds
            // it all copied, which under steady writes may never happen while
            // it keeps growing: past the cap, the writer waits for that.
            Ok(frames) if frames as u64 >= policy.backlog_pages => {
                tracing::debug!(frames, "WAL at its cap: restarting checkpoint");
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

/// Resolves once the writer has committed nothing for `policy.rest`, or
/// at once when the pages waiting reach the cap. Every commit wakes it (a
/// commit while it is not waiting leaves a permit), so the rest is counted
/// from the last one.
async fn writer_rested(pressure: &WalPressure, policy: &CheckpointPolicy) {
    loop {
        if pressure.pending_pages() >= policy.backlog_pages {
            return;
        }
        tokio::select! {
            () = tokio::time::sleep(policy.rest) => return,
            () = pressure.wake.notified() => {}
        }
    }
}

/// Runs one checkpoint; returns the frames the WAL holds (copied or not).
async fn checkpoint(pool: &SqlitePool, mode: &str) -> Result<i64, sqlx::Error> {
    let (_busy, frames, _copied): (i64, i64, i64) =
        sqlx::query_as(&format!("PRAGMA wal_checkpoint({mode})"))
            .fetch_one(pool)
            .await?;
    Ok(frames)
}

#[cfg(test)]
mod tests {
    use std::path::{Path, PathBuf};
    use std::time::Instant;

    use super::*;
    use crate::store::{Store, StoreOptions, Uploader};
    use parl_proto::v1::ArtifactKind;

    const MIB: usize = 1 << 20;

    /// A store in `dir` checkpointing by `policy`, after a 4 MiB burst of
    /// chunks: the store, the database file and its length before the burst.
    async fn after_burst(
        dir: &tempfile::TempDir,
        policy: CheckpointPolicy,
    ) -> (Store, PathBuf, u64) {
        let path = dir.path().join("db");
        let options = StoreOptions {
            read_connections: 1,
            checkpoints: policy,
            ..StoreOptions::default()
        };
        let store = Store::open_with(&path, options).await.expect("open");
        let before = std::fs::metadata(&path).expect("db").len();
        let upload = store
            .begin_upload(
                Uploader::Cloud,
                &"c".repeat(64),
                ArtifactKind::AugmentedMapSet,
                0,
                4 * MIB as u64,
                0,
            )
            .await
            .expect("begin");
        let mut offset = 0;
        for _ in 0..4 {
            offset = store
                .append_chunks(upload.id, offset, vec![vec![3u8; MIB]])
                .await
                .expect("append");
        }
        (store, path, before)
    }

    /// Whether the burst is in the database file (checkpointed).
    fn copied(path: &Path, before: u64) -> bool {
        std::fs::metadata(path).expect("db").len() >= before + 4 * MIB as u64
    }

    /// Whether the burst reaches the database file within `wait`.
    async fn copied_within(path: &Path, before: u64, wait: Duration) -> bool {
        let start = Instant::now();
        while !copied(path, before) {
            if start.elapsed() > wait {
                return false;
            }
            tokio::time::sleep(Duration::from_millis(20)).await;
        }
        true
    }

    #[tokio::test]
    async fn a_burst_is_copied_once_the_writer_rests() {
        let dir = tempfile::tempdir().expect("tempdir");
        let policy = CheckpointPolicy {
            rest: Duration::from_millis(50),
            backlog_pages: u64::MAX,
            tick: Duration::from_secs(3600),
        };
        let (store, path, before) = after_burst(&dir, policy).await;
        assert!(copied_within(&path, before, Duration::from_secs(20)).await);
        store.close().await;
    }

    #[tokio::test]
    async fn the_wal_is_left_alone_until_the_writer_rests() {
        let dir = tempfile::tempdir().expect("tempdir");
        // The writer never rests long enough; ticks come often and must wait
        // for rest too.
        let policy = CheckpointPolicy {
            rest: Duration::from_secs(3600),
            backlog_pages: u64::MAX,
            tick: Duration::from_millis(20),
        };
        let (store, path, before) = after_burst(&dir, policy).await;
        assert!(!copied_within(&path, before, Duration::from_millis(300)).await);
        store.close().await;
        // Closing the last connection copies it.
        assert!(copied(&path, before));
    }

    #[tokio::test]
    async fn a_full_backlog_is_copied_without_waiting_for_rest() {
        let dir = tempfile::tempdir().expect("tempdir");
        // 2 MiB of pages: the 4 MiB burst crosses it while the writer works,
        // at every second 1 MiB commit (20 pages each).
        let policy = CheckpointPolicy {
            rest: Duration::from_secs(3600),
            backlog_pages: 32,
            tick: Duration::from_secs(3600),
        };
        let (store, path, before) = after_burst(&dir, policy).await;
        assert!(copied_within(&path, before, Duration::from_secs(20)).await);
        store.close().await;
    }
}
