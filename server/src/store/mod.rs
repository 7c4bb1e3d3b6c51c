//! SQLite storage behind one small interface (so PostgreSQL + an object
//! store can be a backend later, not a rewrite).
//!
//! WAL journal, `synchronous = NORMAL` (a commit survives a process crash; a
//! power loss may lose the last commits but never corrupts), 64 KiB pages so
//! 1 MiB chunk blobs take few overflow pages. Writes go through one connection
//! (SQLite has one writer anyway; this avoids busy-waiting), reads through a
//! pool, WAL checkpoints through a third connection (see [`checkpoint`]).
//! Page caches are small (2 MiB for the writer, 512 KiB per reader): chunk
//! blobs are written once and streamed once, so a big cache would only grow
//! the server's memory with the number of connections.

mod artifacts;
mod checkpoint;
mod cloud;
mod enrollment;
mod robots;
mod rounds;
mod work;

use std::path::Path;
use std::str::FromStr;
use std::sync::{Arc, Mutex};
use std::time::Duration;

pub use artifacts::{ArtifactRow, ChunkRow, StagingUpload, StaleUpload, Uploader};
pub use cloud::{LabelRow, WorkDetail, sha256_hex};
pub use enrollment::EnrollmentKeyRow;
pub use robots::{Revocation, RobotRow};
pub use rounds::{RoundRow, TransitionRow};
pub use work::{NewWorkItem, WorkRow};

use sqlx::ConnectOptions;
use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

use crate::error::{Error, Result};

/// The schema, applied at start.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Handle to the database; cheap to clone.
#[derive(Debug, Clone)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
    /// Told how many pages the writer appends, so checkpoints keep pace.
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

/// Chunk reads at once, across all downloads. A read of a 1 MiB chunk holds
/// it three times (SQLite assembling it from its pages, the row's copy, the
/// returned buffer); reads are memory copies, so a few keep the cores busy
/// and more only add memory.
const CHUNK_READS: usize = 2;

impl Store {
    /// Opens (creating if needed) the database at `path` and migrates it.
    pub async fn open(path: &Path, read_connections: u32) -> Result<Self> {
        let options = SqliteConnectOptions::from_str("sqlite:")?
            .filename(path)
            .create_if_missing(true)
            .page_size(65536)
            .journal_mode(SqliteJournalMode::Wal)
            .synchronous(SqliteSynchronous::Normal)
            .foreign_keys(true)
            .busy_timeout(Duration::from_secs(30))
            .pragma("cache_size", "-2048")
            .pragma("temp_store", "memory")
            // Checkpoints run on their own connection (see `checkpoint`).
            .pragma("wal_autocheckpoint", "0")
            // After a burst the WAL file is cut back to 64 MiB once copied.
            .pragma("journal_size_limit", "67108864")
            .statement_cache_capacity(64);
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(options.clone())
            .await?;
        MIGRATOR.run(&writer).await.map_err(sqlx::Error::from)?;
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
        let checkpointer = checkpoint::Checkpointer::start(checkpoints, Arc::clone(&wal));
        Ok(Self {
            writer,
            reader,
            wal,
            checkpointer: Arc::new(Mutex::new(Some(checkpointer))),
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
