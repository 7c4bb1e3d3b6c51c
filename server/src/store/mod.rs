//! SQLite storage behind one small interface (so PostgreSQL + an object
//! store can be a backend later, not a rewrite).
//!
//! WAL journal, `synchronous = NORMAL` by default (a commit survives a
//! process crash; a power loss may lose the last commits but never
//! corrupts) or `FULL` ([`Durability`]: every acknowledged commit survives a
//! power loss too, at an fsync per commit), 64 KiB pages so
//! 1 MiB chunk blobs take few overflow pages. Writes go through one connection
//! (SQLite has one writer anyway; this avoids busy-waiting), reads through a
//! pool, WAL checkpoints through a third connection once the writer rests
//! (see [`checkpoint`]).
//! Chunk blobs go in and out through incremental blob I/O (see [`blob_io`]),
//! one copy between the chunk's buffer and its pages.
//! Page caches are small (2 MiB for the writer, 512 KiB per reader): chunk
//! blobs are written once and streamed once, so a big cache would only grow
//! the server's memory with the number of connections.

mod artifacts;
mod blob_io;
mod checkpoint;
mod cloud_artifacts;
mod enrollment;
mod labels;
mod robots;
mod rounds;
mod work;

use std::path::Path;
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

pub use artifacts::{ArtifactRow, ChunkRow, StagingUpload, StaleUpload, Uploader};
pub use checkpoint::CheckpointPolicy;
pub use cloud_artifacts::{BlobChunks, sha256_hex};
pub use enrollment::EnrollmentKeyRow;
pub use labels::LabelRow;
pub use robots::{Revocation, RobotRow};
pub use rounds::{RoundRow, TransitionRow};
pub use work::{NewWorkItem, WorkRow};

use sqlx::ConnectOptions;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::domain::Durability;
use crate::error::{Error, Result};

/// One page of a list: at most `limit` rows, those after the row whose id is
/// `after` in the list's order (`None`: from the start). Lists are keyed by
/// their rows' ids, so a page does not shift when rows are added meanwhile.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct Page {
    /// Id of the last row of the previous page.
    pub after: Option<i64>,
    /// Most rows.
    pub limit: i64,
}

/// The schema, applied at start.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Handle to the database; cheap to clone.
#[derive(Debug, Clone)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
    /// Told of every commit and the pages it appended, so checkpoints wait
    /// for the writer to rest and still bound the WAL.
    wal: Arc<checkpoint::WalPressure>,
    /// The checkpoint task, taken by [`Store::close`].
    checkpointer: Arc<Mutex<Option<checkpoint::Checkpointer>>>,
    /// Upload chunks held between the network and SQLite, server-wide.
    chunk_buffers: Arc<Semaphore>,
    /// Chunk reads running at once, server-wide.
    chunk_reads: Arc<Semaphore>,
}

/// Upload chunks (1 MiB each) that may wait for or be in the writer at
/// once, across all streams: one stream needs about seven to keep SQLite
/// busy; past that more streams only add memory, so they wait in their own
/// flow-control windows instead.
const CHUNK_BUFFERS: usize = 8;

/// Chunk reads at once, across all downloads. A read copies a 1 MiB chunk
/// from its pages straight into the buffer that is sent (see `blob_io`);
/// reads are memory copies, so a few keep the cores busy and more only add
/// memory.
const CHUNK_READS: usize = 2;

/// SQLite's `synchronous` for a [`Durability`] (WAL mode).
fn synchronous(durability: Durability) -> SqliteSynchronous {
    match durability {
        Durability::Normal => SqliteSynchronous::Normal,
        Durability::Full => SqliteSynchronous::Full,
    }
}

/// How the database is opened, besides its path.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct StoreOptions {
    /// Read connections (at least 1).
    pub read_connections: u32,
    /// Largest size the database file may grow to, bytes (0 = as large as
    /// the disk allows): a write past it fails as if the disk were full
    /// (SQLite `max_page_count`), rolled back, so an operator can keep the
    /// store from filling a shared volume.
    pub max_db_bytes: u64,
    /// Open the database read-only (a copy under inspection, a volume
    /// mounted read-only): nothing is created or migrated, every write fails
    /// with `SQLITE_READONLY`.
    pub read_only: bool,
    /// When the WAL is copied into the database (see [`CheckpointPolicy`]).
    pub checkpoints: CheckpointPolicy,
    /// What an acknowledged write survives.
    pub durability: Durability,
}

/// SQLite page size of the store (see the module docs).
pub const PAGE_BYTES: u64 = 65536;

impl Store {
    /// Opens (creating if needed) the database at `path` and migrates it.
    pub async fn open(path: &Path, read_connections: u32) -> Result<Self> {
        Self::open_with(
            path,
            StoreOptions {
                read_connections,
                ..StoreOptions::default()
            },
        )
        .await
    }

    /// Opens the database at `path` as `opts` say: read-write (created if
    /// needed, migrated), or read-only (it must exist and be migrated).
    pub async fn open_with(path: &Path, opts: StoreOptions) -> Result<Self> {
        let read_connections = opts.read_connections;
        let mut options = SqliteConnectOptions::from_str("sqlite:")?
            .filename(path)
            .create_if_missing(!opts.read_only)
            .read_only(opts.read_only)
            .page_size(PAGE_BYTES as u32)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(synchronous(opts.durability))
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(30))
            .pragma("cache_size", "-2048")
            .pragma("temp_store", "memory")
            // Checkpoints run on their own connection (see `checkpoint`).
            .pragma("wal_autocheckpoint", "0")
            // After a burst the WAL file is cut back to 64 MiB once copied.
            .pragma("journal_size_limit", "67108864")
            .statement_cache_capacity(64);
        if opts.max_db_bytes > 0 {
            let pages = opts.max_db_bytes.div_ceil(PAGE_BYTES);
            options = options.pragma("max_page_count", pages.to_string());
        }
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(options.clone())
            .await?;
        if opts.read_only {
            check_migrated(&writer).await?;
        } else {
            MIGRATOR.run(&writer).await.map_err(sqlx::Error::from)?;
        }
        // Readers look up a chunk through a few b-tree pages and stream its
        // overflow pages once: 512 KiB of cache each keeps the lookups cached
        // and eight of them small.
        let reader = SqlitePoolOptions::new()
            .max_connections(read_connections.max(1))
            .connect_with(options.clone().pragma("cache_size", "-512"))
            .await?;
        // A checkpoint copies pages through its own buffer, not the cache; it
        // takes seconds on a slow disk, which is not worth a warning.
        let checkpoints = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(
                options
                    .pragma("cache_size", "-256")
                    .disable_statement_logging(),
            )
            .await?;
        let wal = Arc::new(checkpoint::WalPressure::default());
        // A read-only database has no WAL of ours to copy back.
        let checkpointer = if opts.read_only {
            checkpoints.close().await;
            None
        } else {
            Some(checkpoint::Checkpointer::start(
                checkpoints,
                Arc::clone(&wal),
                opts.checkpoints,
            ))
        };
        Ok(Self {
            writer,
            reader,
            wal,
            checkpointer: Arc::new(Mutex::new(checkpointer)),
            chunk_buffers: Arc::new(Semaphore::new(CHUNK_BUFFERS)),
            chunk_reads: Arc::new(Semaphore::new(CHUNK_READS)),
        })
    }

    /// A share of the server-wide budget of upload chunk buffers; waits
    /// while the budget is spent.
    pub async fn chunk_buffer_permit(&self) -> Result<OwnedSemaphorePermit> {
        Arc::clone(&self.chunk_buffers)
            .acquire_owned()
            .await
            .map_err(|_| Error::Internal("chunk buffer budget closed".into()))
    }

    /// Whether the database answers: a read of its schema through the writer
    /// and a reader connection (what health reports).
    pub async fn probe(&self) -> Result<()> {
        for pool in [&self.writer, &self.reader] {
            sqlx::query_scalar::<_, i64>("SELECT count(*) FROM sqlite_master")
                .fetch_one(pool)
                .await?;
        }
        Ok(())
    }

    /// Stops the checkpointer and closes the pools; the last connection to
    /// close copies the WAL into the database.
    pub async fn close(&self) {
        let checkpointer = self.checkpointer.lock().ok().and_then(|mut c| c.take());
        if let Some(checkpointer) = checkpointer {
            checkpointer.stop().await;
        }
        self.reader.close().await;
        self.writer.close().await;
    }
}

/// Refuses a database this server's migrations were not (all) applied to:
/// read-only, it cannot be migrated, and the queries would fail later with
/// less clear errors.
async fn check_migrated(pool: &SqlitePool) -> Result<()> {
    let applied: Vec<i64> =
        sqlx::query_scalar("SELECT version FROM _sqlx_migrations WHERE success = 1")
            .fetch_all(pool)
            .await
            .map_err(|e| {
                Error::FailedPrecondition(format!(
                    "read-only database has no migration table ({e}): open it read-write once"
                ))
            })?;
    let missing: Vec<i64> = MIGRATOR
        .iter()
        .map(|m| m.version)
        .filter(|v| !applied.contains(v))
        .collect();
    if missing.is_empty() {
        Ok(())
    } else {
        Err(Error::FailedPrecondition(format!(
            "read-only database lacks migrations {missing:?}: open it read-write once"
        )))
    }
}

/// Current time, Unix seconds.
pub fn now_s() -> i64 {
    now_ms() / 1000
}

/// Current time, Unix milliseconds.
pub fn now_ms() -> i64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0, |d| d.as_millis() as i64)
}

#[cfg(test)]
mod tests {
    use super::*;

    /// `synchronous` as every connection of the store reports it (1 NORMAL,
    /// 2 FULL).
    async fn synchronous(store: &Store) -> Vec<i64> {
        let mut out = Vec::new();
        for pool in [&store.writer, &store.reader] {
            let value: i64 = sqlx::query_scalar("PRAGMA synchronous")
                .fetch_one(pool)
                .await
                .expect("pragma");
            out.push(value);
        }
        out
    }

    #[tokio::test]
    async fn durability_sets_synchronous_on_every_connection() {
        let dir = tempfile::tempdir().expect("dir");
        for (durability, expected) in [(Durability::Normal, 1), (Durability::Full, 2)] {
            let store = Store::open_with(
                &dir.path().join(format!("{durability:?}.db")),
                StoreOptions {
                    read_connections: 1,
                    durability,
                    ..StoreOptions::default()
                },
            )
            .await
            .expect("open");
            assert_eq!(
                synchronous(&store).await,
                vec![expected; 2],
                "{durability:?}"
            );
            store.close().await;
        }
    }
}
