//! SQLite storage behind one small interface (so PostgreSQL + an object
//! store can be a backend later, not a rewrite).
//!
//! WAL journal, `synchronous = NORMAL` (a commit survives a process crash; a
//! power loss may lose the last commits but never corrupts), 64 KiB pages so
//! 1 MiB chunk blobs take few overflow pages. Writes go through one connection
//! (SQLite has one writer anyway; this avoids busy-waiting), reads through a
//! pool. Page caches are kept at 2 MiB per connection: chunk blobs are
//! written once and streamed once, so a big cache would only grow the
//! server's memory with the number of connections.

mod artifacts;
mod enrollment;
mod robots;
mod rounds;
mod work;

use std::path::Path;
use std::str::FromStr;
use std::time::Duration;

pub use artifacts::{ArtifactRow, ChunkRow, StagingUpload, Uploader};
pub use enrollment::EnrollmentKeyRow;
pub use robots::{Revocation, RobotRow};
pub use rounds::{RoundRow, TransitionRow};
pub use work::{NewWorkItem, WorkRow};

use sqlx::sqlite::{
    SqliteConnectOptions, SqliteJournalMode, SqlitePool, SqlitePoolOptions, SqliteSynchronous,
};

use crate::error::Result;

/// The schema, applied at start.
pub static MIGRATOR: sqlx::migrate::Migrator = sqlx::migrate!("../migrations");

/// Handle to the database; cheap to clone.
#[derive(Debug, Clone)]
pub struct Store {
    writer: SqlitePool,
    reader: SqlitePool,
}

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
            .statement_cache_capacity(64);
        let writer = SqlitePoolOptions::new()
            .max_connections(1)
            .min_connections(1)
            .connect_with(options.clone())
            .await?;
        MIGRATOR.run(&writer).await.map_err(sqlx::Error::from)?;
        let reader = SqlitePoolOptions::new()
            .max_connections(read_connections.max(1))
            .connect_with(options)
            .await?;
        Ok(Self { writer, reader })
    }

    /// Closes both pools, checkpointing the WAL.
    pub async fn close(&self) {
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
