//! Uploads, chunks, blobs and artifact references.
//!
//! An upload is staged in runs of consecutive chunks, each run one
//! transaction that also advances the upload's received count, so the
//! committed offset is always durable and moves only at commits; a commit turns it into a blob
//! plus a reference in one transaction, or, when the content is already
//! stored, drops the staged bytes and adds only the reference.

use sqlx::Row;

use super::{Page, Store, blob_io, now_s};
use parl_proto::v1::ArtifactKind;

use crate::crash_points::{self, CrashPoint};
use crate::domain::RobotId;
use crate::error::{Error, Result};

/// Who uploads: a robot, or the cloud/an operator.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub enum Uploader {
    /// A registered robot.
    Robot(RobotId),
    /// The cloud or an operator (stored as NULL robot).
    Cloud,
}

impl Uploader {
    /// The robot's id; `None` for the cloud.
    pub fn robot_id(self) -> Option<i64> {
        match self {
            Self::Robot(id) => Some(id.0),
            Self::Cloud => None,
        }
    }
}

/// An unfinished upload.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StagingUpload {
    /// Row id.
    pub id: i64,
    /// Declared total size, bytes.
    pub total_size: u64,
    /// Bytes durably stored.
    pub received: u64,
}

/// A staged upload no chunk has touched since a cutoff: a candidate for
/// garbage collection.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct StaleUpload {
    /// Row id.
    pub id: i64,
    /// Who started it.
    pub uploader: Uploader,
    /// Declared content hash.
    pub sha256: String,
    /// `ArtifactKind` value.
    pub kind: i32,
    /// Round, 0 for none.
    pub round_id: i64,
    /// Bytes staged.
    pub received: u64,
}

/// A visible artifact reference.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct ArtifactRow {
    /// The reference's row id (lists are paged by it).
    pub id: i64,
    /// Content hash, lowercase hex.
    pub sha256: String,
    /// `ArtifactKind` value.
    pub kind: i32,
    /// Size, bytes.
    pub size: u64,
    /// Round, 0 for none.
    pub round_id: i64,
    /// Uploading robot, `None` for the cloud.
    pub robot_id: Option<i64>,
    /// Commit time, Unix seconds.
    pub created_at: i64,
}

/// A stored chunk.
#[derive(Debug)]
pub struct ChunkRow {
    /// Byte offset of its first byte.
    pub offset: u64,
    /// Its bytes.
    pub data: Vec<u8>,
}

pub(super) fn artifact_row(row: &sqlx::sqlite::SqliteRow) -> ArtifactRow {
    ArtifactRow {
        id: row.get("id"),
        sha256: row.get("sha256"),
        kind: row.get("kind"),
        size: row.get::<i64, _>("size") as u64,
        round_id: row.get("round_id"),
        robot_id: row.get("robot_id"),
        created_at: row.get("created_at"),
    }
}

/// Content bytes one 64 KiB overflow page holds (the rest is its link).
const OVERFLOW_PAGE_BYTES: u64 = 65536 - 4;

/// What [`artifact_row`] reads, from `artifacts a JOIN blobs b`.
pub(super) const ARTIFACT_COLUMNS: &str =
    "a.id, a.sha256, a.kind, b.size, a.round_id, a.robot_id, a.created_at";

impl Store {
    /// The uploader's unfinished upload of this content, kind and round.
    pub async fn find_staging_upload(
        &self,
        uploader: Uploader,
        sha256: &str,
        kind: ArtifactKind,
        round_id: i64,
    ) -> Result<Option<StagingUpload>> {
        let row = sqlx::query(
            r#"SELECT id, total_size, received FROM uploads
               WHERE ifnull(robot_id, 0) = ifnull(?, 0) AND sha256 = ? AND kind = ? AND round_id = ?
                 AND state = 'staging'"#,
        )
        .bind(uploader.robot_id())
        .bind(sha256)
        .bind(i32::from(kind))
        .bind(round_id)
        .fetch_optional(&self.writer)
        .await?;
        Ok(row.map(|row| StagingUpload {
            id: row.get("id"),
            total_size: row.get::<i64, _>("total_size") as u64,
            received: row.get::<i64, _>("received") as u64,
        }))
    }

    /// Starts a new staging upload, dropping any unfinished one of the same
    /// key. A robot's upload is refused (LimitExceeded, nothing changed) when
    /// what the robot holds in the round, its artifacts' content and its
    /// staged uploads' declared sizes, plus `total_size` would pass
    /// `round_quota` bytes (0: no quota); checked in the same transaction,
    /// so concurrent uploads cannot pass it together.
    pub async fn begin_upload(
        &self,
        uploader: Uploader,
        sha256: &str,
        kind: ArtifactKind,
        round_id: i64,
        total_size: u64,
        round_quota: u64,
    ) -> Result<StagingUpload> {
        let mut tx = self.writer.begin().await?;
        sqlx::query(
            r#"DELETE FROM uploads
               WHERE ifnull(robot_id, 0) = ifnull(?, 0) AND sha256 = ? AND kind = ? AND round_id = ?
                 AND state = 'staging'"#,
        )
        .bind(uploader.robot_id())
        .bind(sha256)
        .bind(i32::from(kind))
        .bind(round_id)
        .execute(&mut *tx)
        .await?;
        if let (Some(robot), true) = (uploader.robot_id(), round_quota > 0) {
            let held: i64 = sqlx::query_scalar(
                r#"SELECT
                     (SELECT ifnull(sum(b.size), 0) FROM blobs b WHERE b.sha256 IN
                        (SELECT sha256 FROM artifacts WHERE robot_id = ?1 AND round_id = ?2))
                   + (SELECT ifnull(sum(total_size), 0) FROM uploads
                        WHERE robot_id = ?1 AND round_id = ?2 AND state = 'staging')"#,
            )
            .bind(robot)
            .bind(round_id)
            .fetch_one(&mut *tx)
            .await?;
            let held = u64::try_from(held).unwrap_or(0);
            if held.saturating_add(total_size) > round_quota {
                return Err(Error::LimitExceeded(format!(
                    "robot {robot} holds {held} bytes in round {round_id} (artifacts and staged \
                     uploads); {total_size} more would pass its quota of {round_quota} bytes \
                     (limits.robot_round_quota_bytes)"
                )));
            }
        }
        let now = now_s();
        let id: i64 = sqlx::query_scalar(
            r#"INSERT INTO uploads (robot_id, kind, round_id, sha256, total_size, received, state, created_at, updated_at)
               VALUES (?, ?, ?, ?, ?, 0, 'staging', ?, ?) RETURNING id"#,
        )
        .bind(uploader.robot_id())
        .bind(i32::from(kind))
        .bind(round_id)
        .bind(sha256)
        .bind(total_size as i64)
        .bind(now)
        .bind(now)
        .fetch_one(&mut *tx)
        .await?;
        tx.commit().await?;
        Ok(StagingUpload {
            id,
            total_size,
            received: 0,
        })
    }

    /// Durably appends consecutive chunks starting at `offset` (which must be
    /// the upload's received count) in one transaction and advances the
    /// count past them; returns the new count. The whole run goes through
    /// SQLite's C API on one blocking thread, with the connection locked out
    /// of its worker (see `blob_io`); each chunk is copied once, from its
    /// buffer straight into its pages.
    pub async fn append_chunks<C>(&self, upload_id: i64, offset: u64, chunks: Vec<C>) -> Result<u64>
    where
        C: AsRef<[u8]> + Send + 'static,
    {
        let conn = self.writer.acquire().await?;
        let pages = chunks
            .iter()
            .map(|c| (c.as_ref().len() as u64).div_ceil(OVERFLOW_PAGE_BYTES))
            .sum::<u64>()
            + 3; // the chunk table, its index and the upload's row
        // The connection comes back from the thread, to return to the pool
        // here (sqlx returns it with a task of its own).
        let (conn, staged) = tokio::task::spawn_blocking(move || {
            let mut conn = conn;
            let (staged, stuck) = match futures::executor::block_on(conn.lock_handle()) {
                Ok(mut handle) => {
                    let staged =
                        blob_io::stage_run(&mut handle, upload_id, offset, &chunks, now_s());
                    (staged, blob_io::in_transaction(&mut handle))
                }
                Err(error) => (Err(blob_io::RunError::Sql(error)), false),
            };
            close_if_stuck(&mut conn, stuck);
            (conn, staged)
        })
        .await
        .map_err(|e| Error::Internal(format!("upload {upload_id}: chunk writer: {e}")))?;
        drop(conn);
        let end = match staged {
            Ok(end) => end,
            Err(blob_io::RunError::Sql(error)) => return Err(error.into()),
            Err(blob_io::RunError::Moved) => {
                return Err(Error::Internal(format!(
                    "upload {upload_id} moved under us at offset {offset}"
                )));
            }
        };
        self.wal.wrote(pages);
        Ok(end)
    }

    /// Deletes a staging upload and its chunks.
    pub async fn discard_upload(&self, upload_id: i64) -> Result<()> {
        sqlx::query(r#"DELETE FROM uploads WHERE id = ? AND state = 'staging'"#)
            .bind(upload_id)
            .execute(&self.writer)
            .await?;
        Ok(())
    }

    /// Staged uploads last touched at or before `cutoff_s` (Unix seconds),
    /// oldest first.
    pub async fn stale_staging_uploads(&self, cutoff_s: i64) -> Result<Vec<StaleUpload>> {
        let rows = sqlx::query(
            r#"SELECT id, robot_id, sha256, kind, round_id, received FROM uploads
               WHERE state = 'staging' AND updated_at <= ? ORDER BY updated_at, id"#,
        )
        .bind(cutoff_s)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows
            .iter()
            .map(|row| StaleUpload {
                id: row.get("id"),
                uploader: row
                    .get::<Option<i64>, _>("robot_id")
                    .map_or(Uploader::Cloud, |id| Uploader::Robot(RobotId(id))),
                sha256: row.get("sha256"),
                kind: row.get("kind"),
                round_id: row.get("round_id"),
                received: row.get::<i64, _>("received") as u64,
            })
            .collect())
    }

    /// Deletes a staged upload and its chunks if it is still staged and
    /// untouched since `cutoff_s`; whether it was deleted.
    pub async fn discard_stale_upload(&self, upload_id: i64, cutoff_s: i64) -> Result<bool> {
        let done = sqlx::query(
            r#"DELETE FROM uploads WHERE id = ? AND state = 'staging' AND updated_at <= ?"#,
        )
        .bind(upload_id)
        .bind(cutoff_s)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected() == 1)
    }

    /// Commits a fully received, validated upload in one transaction.
    /// Returns the reference and whether the content was already stored.
    pub async fn commit_upload(
        &self,
        upload_id: i64,
        uploader: Uploader,
        sha256: &str,
        kind: ArtifactKind,
        round_id: i64,
        size: u64,
    ) -> Result<(ArtifactRow, bool)> {
        let mut tx = self.writer.begin().await?;
        let now = now_s();
        let existing: Option<i64> =
            sqlx::query_scalar(r#"SELECT size FROM blobs WHERE sha256 = ?"#)
                .bind(sha256)
                .fetch_optional(&mut *tx)
                .await?;
        let deduplicated = existing.is_some();
        if deduplicated {
            sqlx::query(r#"DELETE FROM uploads WHERE id = ?"#)
                .bind(upload_id)
                .execute(&mut *tx)
                .await?;
        } else {
            sqlx::query(r#"UPDATE uploads SET state = 'committed', updated_at = ? WHERE id = ? AND state = 'staging'"#)
                .bind(now)
                .bind(upload_id)
                .execute(&mut *tx)
                .await?;
            sqlx::query(
                r#"INSERT INTO blobs (sha256, size, upload_id, created_at) VALUES (?, ?, ?, ?)"#,
            )
            .bind(sha256)
            .bind(size as i64)
            .bind(upload_id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
        }
        sqlx::query(
            r#"INSERT INTO artifacts (sha256, kind, round_id, robot_id, created_at) VALUES (?, ?, ?, ?, ?)
               ON CONFLICT DO NOTHING"#,
        )
        .bind(sha256)
        .bind(i32::from(kind))
        .bind(round_id)
        .bind(uploader.robot_id())
        .bind(now)
        .execute(&mut *tx)
        .await?;
        let row = sqlx::query(&format!(
            r#"SELECT {ARTIFACT_COLUMNS} FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
               WHERE a.sha256 = ? AND a.kind = ? AND a.round_id = ? AND ifnull(a.robot_id, 0) = ifnull(?, 0)"#
        ))
        .bind(sha256)
        .bind(i32::from(kind))
        .bind(round_id)
        .bind(uploader.robot_id())
        .fetch_one(&mut *tx)
        .await?;
        crash_points::reached(CrashPoint::UploadCommit);
        tx.commit().await?;
        Ok((artifact_row(&row), deduplicated))
    }

    /// Whether the uploader already holds this exact reference.
    pub async fn has_artifact_ref(
        &self,
        uploader: Uploader,
        sha256: &str,
        kind: ArtifactKind,
        round_id: i64,
    ) -> Result<bool> {
        let found: Option<i64> = sqlx::query_scalar(
            r#"SELECT 1 FROM artifacts WHERE sha256 = ? AND kind = ? AND round_id = ? AND ifnull(robot_id, 0) = ifnull(?, 0)"#,
        )
        .bind(sha256)
        .bind(i32::from(kind))
        .bind(round_id)
        .bind(uploader.robot_id())
        .fetch_optional(&self.reader)
        .await?;
        Ok(found.is_some())
    }

    /// The chunk holding byte `offset` of an upload, or the first chunk at or
    /// after it (`at_or_after`). At most a few reads run at once server-wide
    /// (see `CHUNK_READS`).
    pub async fn read_chunk(
        &self,
        upload_id: i64,
        offset: u64,
        at_or_after: bool,
    ) -> Result<Option<ChunkRow>> {
        let sql = if at_or_after {
            r#"SELECT rowid, byte_offset FROM upload_chunks WHERE upload_id = ? AND byte_offset >= ?
               ORDER BY byte_offset LIMIT 1"#
        } else {
            r#"SELECT rowid, byte_offset FROM upload_chunks WHERE upload_id = ? AND byte_offset <= ?
               ORDER BY byte_offset DESC LIMIT 1"#
        };
        let _turn = self
            .chunk_reads
            .acquire()
            .await
            .map_err(|_| Error::Internal("chunk read gate closed".into()))?;
        // The lookup and the blob read share one read transaction, so they
        // see one snapshot: a chunk row deleted meanwhile (its staged upload
        // collected) is still there for this read.
        let mut tx = self.reader.begin().await?;
        let found: Option<(i64, i64)> = sqlx::query_as(sql)
            .bind(upload_id)
            .bind(offset as i64)
            .fetch_optional(&mut *tx)
            .await?;
        let Some((rowid, byte_offset)) = found else {
            tx.commit().await?;
            return Ok(None);
        };
        let data = {
            let mut handle = tx.lock_handle().await?;
            blob_io::read_blob(&mut handle, rowid)?
        };
        tx.commit().await?;
        Ok(Some(ChunkRow {
            offset: byte_offset as u64,
            data,
        }))
    }

    /// The committed upload holding a blob, and its size.
    pub async fn find_blob(&self, sha256: &str) -> Result<Option<(i64, u64)>> {
        let row = sqlx::query(r#"SELECT upload_id, size FROM blobs WHERE sha256 = ?"#)
            .bind(sha256)
            .fetch_optional(&self.reader)
            .await?;
        Ok(row.map(|row| (row.get("upload_id"), row.get::<i64, _>("size") as u64)))
    }

    /// References to some content, the robot's own first, then the cloud's.
    pub async fn artifact_refs(&self, sha256: &str) -> Result<Vec<ArtifactRow>> {
        let rows = sqlx::query(&format!(
            r#"SELECT {ARTIFACT_COLUMNS} FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
               WHERE a.sha256 = ? ORDER BY a.id"#
        ))
        .bind(sha256)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows.iter().map(artifact_row).collect())
    }

    /// Whether a work item that reads `sha256` is leased to `robot` now.
    pub async fn is_input_of_lease(
        &self,
        robot: RobotId,
        sha256: &str,
        now_ms: i64,
    ) -> Result<bool> {
        let found: Option<i64> = sqlx::query_scalar(
            r#"SELECT 1 FROM work_inputs i JOIN work_items w ON w.id = i.work_id
               WHERE i.sha256 = ? AND w.state = 'leased' AND w.lease_owner = ? AND w.lease_expires_at >= ?
               LIMIT 1"#,
        )
        .bind(sha256)
        .bind(robot.0)
        .bind(now_ms)
        .fetch_optional(&self.reader)
        .await?;
        Ok(found.is_some())
    }

    /// A page of artifact references, filtered, oldest first; `robot` =
    /// `Some` limits to its own.
    pub async fn list_artifacts(
        &self,
        robot: Option<RobotId>,
        round_id: i64,
        kind: ArtifactKind,
        page: Page,
    ) -> Result<Vec<ArtifactRow>> {
        let rows = sqlx::query(&format!(
            r#"SELECT {ARTIFACT_COLUMNS} FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
               WHERE (? IS NULL OR a.robot_id = ?) AND (? = 0 OR a.round_id = ?) AND (? = 0 OR a.kind = ?)
                 AND (? IS NULL OR a.id > ?)
               ORDER BY a.id LIMIT ?"#
        ))
        .bind(robot.map(|r| r.0))
        .bind(robot.map(|r| r.0))
        .bind(round_id)
        .bind(round_id)
        .bind(i32::from(kind))
        .bind(i32::from(kind))
        .bind(page.after)
        .bind(page.after)
        .bind(page.limit)
        .fetch_all(&self.reader)
        .await?;
        Ok(rows.iter().map(artifact_row).collect())
    }

    /// The newest cloud-made artifact of a kind, preferring the round's own.
    pub async fn latest_cloud_artifact(
        &self,
        kind: ArtifactKind,
        round_id: i64,
    ) -> Result<Option<ArtifactRow>> {
        let row = sqlx::query(&format!(
            r#"SELECT {ARTIFACT_COLUMNS} FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
               WHERE a.robot_id IS NULL AND a.kind = ? AND (a.round_id = ? OR a.round_id = 0)
               ORDER BY (a.round_id = ?) DESC, a.id DESC LIMIT 1"#
        ))
        .bind(i32::from(kind))
        .bind(round_id)
        .bind(round_id)
        .fetch_optional(&self.reader)
        .await?;
        Ok(row.as_ref().map(artifact_row))
    }
}

/// Marks the writer connection to be closed instead of pooled when a failed
/// run left it inside its transaction (its ROLLBACK failed too): the next
/// writer would otherwise run inside that transaction, and the pool opens a
/// fresh connection in its place.
fn close_if_stuck(conn: &mut sqlx::pool::PoolConnection<sqlx::Sqlite>, stuck: bool) {
    if stuck {
        tracing::error!(
            "closing the writer connection: a failed chunk run left it in its transaction"
        );
        conn.close_on_drop();
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_writer_left_in_a_transaction_is_closed_not_pooled() {
        let dir = tempfile::tempdir().expect("dir");
        let store = Store::open(&dir.path().join("db"), 1).await.expect("open");
        for close in [false, true] {
            let mut conn = store.writer.acquire().await.expect("writer");
            sqlx::query("BEGIN IMMEDIATE")
                .execute(&mut *conn)
                .await
                .expect("begin");
            let stuck = blob_io::in_transaction(&mut conn.lock_handle().await.expect("lock"));
            assert!(stuck, "BEGIN opened a transaction");
            if close {
                close_if_stuck(&mut conn, stuck);
            } else {
                // Without the close the pooled connection keeps the
                // transaction: show it, then end it by hand.
                drop(conn);
                let mut again = store.writer.acquire().await.expect("writer");
                assert!(blob_io::in_transaction(
                    &mut again.lock_handle().await.expect("lock")
                ));
                sqlx::query("ROLLBACK")
                    .execute(&mut *again)
                    .await
                    .expect("rollback");
                continue;
            }
            drop(conn);
        }
        // The pool replaced the closed connection with a clean one.
        let mut fresh = store.writer.acquire().await.expect("writer");
        assert!(!blob_io::in_transaction(
            &mut fresh.lock_handle().await.expect("lock")
        ));
        drop(fresh);
        store.close().await;
    }

    /// A fresh store in `dir` with one staged upload of `size` bytes.
    async fn store_with_upload(dir: &tempfile::TempDir, size: u64) -> (Store, StagingUpload) {
        let store = Store::open(&dir.path().join("db"), 1).await.expect("open");
        let upload = store
            .begin_upload(
                Uploader::Cloud,
                &"a".repeat(64),
                ArtifactKind::AugmentedMapSet,
                0,
                size,
                0,
            )
            .await
            .expect("begin");
        (store, upload)
    }

    async fn received(store: &Store) -> u64 {
        store
            .find_staging_upload(
                Uploader::Cloud,
                &"a".repeat(64),
                ArtifactKind::AugmentedMapSet,
                0,
            )
            .await
            .expect("find")
            .expect("staged")
            .received
    }

    async fn chunk_rows(store: &Store) -> i64 {
        sqlx::query_scalar("SELECT count(*) FROM upload_chunks")
            .fetch_one(&store.reader)
            .await
            .expect("count")
    }

    #[tokio::test]
    async fn a_run_of_chunks_is_stored_in_order_and_reads_back() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (store, upload) = store_with_upload(&dir, 3000).await;
        let chunks: Vec<Vec<u8>> = [1000, 1, 999]
            .iter()
            .enumerate()
            .map(|(i, &n)| vec![i as u8 + 1; n])
            .collect();
        let end = store
            .append_chunks(upload.id, 0, chunks[..2].to_vec())
            .await
            .expect("first run");
        assert_eq!(end, 1001);
        let end = store
            .append_chunks(upload.id, end, chunks[2..].to_vec())
            .await
            .expect("second run");
        assert_eq!(end, 2000);
        assert_eq!(received(&store).await, 2000);
        let mut offset = 0;
        for chunk in &chunks {
            let row = store
                .read_chunk(upload.id, offset, false)
                .await
                .expect("read")
                .expect("chunk");
            assert_eq!((row.offset, &row.data), (offset, chunk));
            offset += chunk.len() as u64;
        }
        store.close().await;
    }

    #[tokio::test]
    async fn a_run_at_the_wrong_offset_stores_nothing() {
        let dir = tempfile::tempdir().expect("tempdir");
        let (store, upload) = store_with_upload(&dir, 100).await;
        store
            .append_chunks(upload.id, 0, vec![vec![7u8; 10]])
            .await
            .expect("first run");
        // A run that does not start at the received count (a second writer,
        // a stale offset) is refused whole: its chunks were inserted before
        // the count was checked, and the rollback takes them back.
        let error = store
            .append_chunks(upload.id, 5, vec![vec![8u8; 10], vec![9u8; 10]])
            .await
            .expect_err("wrong offset");
        assert!(
            matches!(&error, Error::Internal(m) if m.contains("moved")),
            "{error}"
        );
        assert_eq!(chunk_rows(&store).await, 1);
        assert_eq!(received(&store).await, 10);
        // The connection is usable again, outside any transaction.
        let end = store
            .append_chunks(upload.id, 10, vec![vec![8u8; 10]])
            .await
            .expect("next run");
        assert_eq!((end, chunk_rows(&store).await), (20, 2));
        // A run for an upload that is gone is refused (its chunk rows would
        // reference no upload) and leaves no row behind.
        store.discard_upload(upload.id).await.expect("discard");
        assert!(
            store
                .append_chunks(upload.id, 20, vec![vec![1u8; 4]])
                .await
                .is_err()
        );
        assert_eq!(chunk_rows(&store).await, 0);
        store.close().await;
    }
}
