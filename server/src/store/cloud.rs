//! What the round coordinator reads and writes: cloud-made artifacts stored
//! in-process (no gRPC), whole blobs read back, a round's work items with
//! their results, label answers, and the lease bookkeeping the coordinator
//! does on its ticks.

use sha2::{Digest, Sha256};
use sqlx::Row;

use super::work::insert_work_items;
use super::{ArtifactRow, NewWorkItem, Store, now_ms, now_s};
use crate::error::{Error, Result};

/// A work item with everything the coordinator decides on (read by
/// column name, `DETAIL_COLUMNS`).
#[derive(Debug, Clone, PartialEq, Eq, sqlx::FromRow)]
pub struct WorkDetail {
    /// Id.
    pub id: i64,
    /// `RoundStage` value of the stage it belongs to.
    pub stage: i32,
    /// `WorkKind` value.
    pub kind: i32,
    /// Addressee; `None` = any participant.
    pub robot_id: Option<i64>,
    /// Generator sub-round.
    pub sub_round: i64,
    /// Inputs, JSON array of SHA-256.
    pub inputs_json: String,
    /// Parameters JSON.
    pub params_json: String,
    /// 'pending' | 'leased' | 'done' | 'failed'.
    pub state: String,
    /// Lease holder (the robot that completed it, once done).
    pub lease_owner: Option<i64>,
    /// Outputs, JSON array of SHA-256.
    pub outputs_json: String,
    /// Result JSON object.
    pub result_json: String,
    /// Why it failed.
    pub failure_reason: String,
}

/// One stored label answer.
#[derive(Debug, Clone, PartialEq)]
pub struct LabelRow {
    /// The LABEL item answered.
    pub work_id: i64,
    /// The robot that answered.
    pub robot_id: i64,
    /// Frame within the item's image set.
    pub frame_index: u32,
    /// Torque in [0, 1].
    pub torque: f32,
}

const DETAIL_COLUMNS: &str = "id, stage, kind, robot_id, sub_round, inputs_json, params_json, state, lease_owner, outputs_json, result_json, failure_reason";

/// Lowercase hex SHA-256 of `bytes`: a cloud artifact's id, as an upload's.
pub fn sha256_hex(bytes: &[u8]) -> String {
    hex::encode(Sha256::digest(bytes))
}

impl Store {
    /// Stores cloud-made artifacts of a round (robot NULL) in one
    /// transaction: each content once as a committed upload in 1 MiB chunks
    /// plus its blob (skipped when the content is already stored), and a
    /// reference of its kind. Storing the same artifacts again changes
    /// nothing, so a step redone after a crash is harmless.
    pub async fn store_cloud_artifacts(
        &self,
        round_id: i64,
        artifacts: &[(i32, &[u8])],
    ) -> Result<Vec<ArtifactRow>> {
        let mut tx = self.writer.begin().await?;
        let now = now_s();
        let mut shas = Vec::with_capacity(artifacts.len());
        for &(kind, bytes) in artifacts {
            if bytes.is_empty() {
                return Err(Error::Internal("an empty cloud artifact".into()));
            }
            let sha = sha256_hex(bytes);
            let stored: Option<i64> = sqlx::query_scalar(r#"SELECT 1 FROM blobs WHERE sha256 = ?"#)
                .bind(&sha)
                .fetch_optional(&mut *tx)
                .await?;
            if stored.is_none() {
                let upload_id: i64 = sqlx::query_scalar(
                    r#"INSERT INTO uploads (robot_id, kind, round_id, sha256, total_size, received, state, created_at, updated_at)
                       VALUES (NULL, ?, ?, ?, ?, ?, 'committed', ?, ?) RETURNING id"#,
                )
                .bind(kind)
                .bind(round_id)
                .bind(&sha)
                .bind(bytes.len() as i64)
                .bind(bytes.len() as i64)
                .bind(now)
                .bind(now)
                .fetch_one(&mut *tx)
                .await?;
                for (i, chunk) in bytes.chunks(parl_proto::MAX_CHUNK_BYTES).enumerate() {
                    sqlx::query(
                        r#"INSERT INTO upload_chunks (upload_id, byte_offset, data) VALUES (?, ?, ?)"#,
                    )
                    .bind(upload_id)
                    .bind((i * parl_proto::MAX_CHUNK_BYTES) as i64)
                    .bind(chunk)
                    .execute(&mut *tx)
                    .await?;
                }
                sqlx::query(
                    r#"INSERT INTO blobs (sha256, size, upload_id, created_at) VALUES (?, ?, ?, ?)"#,
                )
                .bind(&sha)
                .bind(bytes.len() as i64)
                .bind(upload_id)
                .bind(now)
                .execute(&mut *tx)
                .await?;
            }
            sqlx::query(
                r#"INSERT INTO artifacts (sha256, kind, round_id, robot_id, created_at) VALUES (?, ?, ?, NULL, ?)
                   ON CONFLICT DO NOTHING"#,
            )
            .bind(&sha)
            .bind(kind)
            .bind(round_id)
            .bind(now)
            .execute(&mut *tx)
            .await?;
            shas.push((sha, kind));
        }
        let mut rows = Vec::with_capacity(shas.len());
        for (sha, kind) in shas {
            let row = sqlx::query(
                r#"SELECT a.sha256, a.kind, b.size, a.round_id, a.robot_id, a.created_at
                   FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
                   WHERE a.sha256 = ? AND a.kind = ? AND a.round_id = ? AND a.robot_id IS NULL"#,
            )
            .bind(&sha)
            .bind(kind)
            .bind(round_id)
            .fetch_one(&mut *tx)
            .await?;
            rows.push(super::artifacts::artifact_row(&row));
        }
        tx.commit().await?;
        Ok(rows)
    }

    /// The cloud-made artifacts of a kind in a round, oldest first.
    pub async fn cloud_artifacts(&self, round_id: i64, kind: i32) -> Result<Vec<ArtifactRow>> {
        let rows = sqlx::query(
            r#"SELECT a.sha256, a.kind, b.size, a.round_id, a.robot_id, a.created_at
               FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
               WHERE a.robot_id IS NULL AND a.round_id = ? AND a.kind = ? ORDER BY a.id"#,
        )
        .bind(round_id)
        .bind(kind)
        .fetch_all(&self.writer)
        .await?;
        Ok(rows.iter().map(super::artifacts::artifact_row).collect())
    }

    /// The kind under which `robot` uploaded `sha256` to `round_id`, if it did.
    pub async fn robot_artifact_kind(
        &self,
        robot: i64,
        round_id: i64,
        sha256: &str,
    ) -> Result<Option<i32>> {
        Ok(sqlx::query_scalar(
            r#"SELECT kind FROM artifacts WHERE sha256 = ? AND robot_id = ? AND round_id IN (?, 0)
               ORDER BY round_id DESC, id LIMIT 1"#,
        )
        .bind(sha256)
        .bind(robot)
        .bind(round_id)
        .fetch_optional(&self.reader)
        .await?)
    }

    /// The whole content of a stored blob, or `None` when it is not stored.
    pub async fn read_blob(&self, sha256: &str) -> Result<Option<Vec<u8>>> {
        let Some((upload_id, size)) = self.find_blob(sha256).await? else {
            return Ok(None);
        };
        let chunks = sqlx::query(
            r#"SELECT byte_offset, data FROM upload_chunks WHERE upload_id = ? ORDER BY byte_offset"#,
        )
        .bind(upload_id)
        .fetch_all(&self.reader)
        .await?;
        let mut bytes = Vec::with_capacity(size as usize);
        for chunk in &chunks {
            let offset: i64 = chunk.get("byte_offset");
            if offset as usize != bytes.len() {
                return Err(Error::Internal(format!(
                    "blob {sha256}: chunk at {offset}, expected {}",
                    bytes.len()
                )));
            }
            bytes.extend_from_slice(&chunk.get::<Vec<u8>, _>("data"));
        }
        if bytes.len() as u64 != size {
            return Err(Error::Internal(format!(
                "blob {sha256}: {} of {size} bytes stored",
                bytes.len()
            )));
        }
        Ok(Some(bytes))
    }

    /// A round's work items with results, oldest first (read on the writer,
    /// so a completion the coordinator was just woken for is seen).
    pub async fn round_work(&self, round_id: i64) -> Result<Vec<WorkDetail>> {
        let rows = sqlx::query_as::<_, WorkDetail>(&format!(
            "SELECT {DETAIL_COLUMNS} FROM work_items WHERE round_id = ? ORDER BY id"
        ))
        .bind(round_id)
        .fetch_all(&self.writer)
        .await?;
        Ok(rows)
    }

    /// Rounds not yet CLOSED or FAILED, by id.
    pub async fn live_rounds(&self, closed: i32, failed: i32) -> Result<Vec<i64>> {
        Ok(
            sqlx::query_scalar(r#"SELECT id FROM rounds WHERE stage NOT IN (?, ?) ORDER BY id"#)
                .bind(closed)
                .bind(failed)
                .fetch_all(&self.writer)
                .await?,
        )
    }

    /// Fails every item whose lease expired on its last attempt (what
    /// leasing does lazily), so the coordinator sees such items as failed
    /// even when no robot asks for work any more.
    pub async fn fail_exhausted_leases(&self) -> Result<u64> {
        let now = now_ms();
        let done = sqlx::query(
            r#"UPDATE work_items SET state = 'failed', failure_reason = 'lease expired on the last attempt', updated_at = ?1
               WHERE state = 'leased' AND lease_expires_at < ?2 AND attempts >= max_attempts"#,
        )
        .bind(now / 1000)
        .bind(now)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected())
    }

    /// Fails the items of a round's current stage that nobody answered in
    /// time (docs/round.md, "Deadlines"): leased, and `timeout_ms` past the
    /// lease's end; or pending, and `timeout_ms` past one lease length after
    /// it was queued or last given back. The reason names the robot that
    /// held or was to take the item. Returns how many were failed.
    pub async fn fail_overdue_work(&self, round_id: i64, timeout_ms: i64) -> Result<u64> {
        let now = now_ms();
        let timeout_s = timeout_ms / 1000;
        let done = sqlx::query(
            r#"UPDATE work_items
               SET failure_reason = CASE
                       WHEN state = 'leased' THEN 'robot ' || lease_owner || ' went silent: no answer '
                            || ?4 || ' s (robot_timeout_s) after its lease ended'
                       WHEN robot_id IS NOT NULL THEN 'robot ' || robot_id || ' never came for it: not leased '
                            || ?4 || ' s (robot_timeout_s) after one lease length'
                       ELSE 'no participant took it within ' || ?4 || ' s (robot_timeout_s) after one lease length'
                   END,
                   state = 'failed', updated_at = ?5
               WHERE round_id = ?1
                 AND stage = (SELECT stage FROM rounds WHERE id = ?1)
                 AND ((state = 'leased' AND lease_expires_at + ?2 < ?3)
                      OR (state = 'pending' AND updated_at * 1000 + lease_ms + ?2 < ?3))"#,
        )
        .bind(round_id)
        .bind(timeout_ms)
        .bind(now)
        .bind(timeout_s)
        .bind(now / 1000)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected())
    }

    /// Offers a round's unanswered items of `kind` to any participant: those
    /// leased past their lease end, and those never leased within one lease
    /// length of being queued (their addressee is gone). Returns how many.
    pub async fn release_unanswered(&self, round_id: i64, kind: i32) -> Result<u64> {
        let now = now_ms();
        let done = sqlx::query(
            r#"UPDATE work_items SET robot_id = NULL, updated_at = ?1
               WHERE round_id = ?2 AND kind = ?3 AND robot_id IS NOT NULL
                 AND ((state = 'leased' AND lease_expires_at < ?4)
                      OR (state = 'pending' AND created_at * 1000 + lease_ms < ?4))"#,
        )
        .bind(now / 1000)
        .bind(round_id)
        .bind(kind)
        .bind(now)
        .execute(&self.writer)
        .await?;
        Ok(done.rows_affected())
    }

    /// Queues items of one generator sub-round while the round is in
    /// `stage`, in one transaction; false (nothing written) when the round
    /// left `stage` or items of that kind and sub-round already exist, so a
    /// redone step never queues a sub-round twice.
    pub async fn queue_sub_round(
        &self,
        round_id: i64,
        stage: i32,
        kind: i32,
        sub_round: u32,
        items: &[NewWorkItem],
    ) -> Result<bool> {
        let mut tx = self.writer.begin().await?;
        let in_stage: Option<i64> =
            sqlx::query_scalar(r#"SELECT 1 FROM rounds WHERE id = ? AND stage = ?"#)
                .bind(round_id)
                .bind(stage)
                .fetch_optional(&mut *tx)
                .await?;
        let existing: i64 = sqlx::query_scalar(
            r#"SELECT count(*) FROM work_items WHERE round_id = ? AND kind = ? AND sub_round = ?"#,
        )
        .bind(round_id)
        .bind(kind)
        .bind(sub_round)
        .fetch_one(&mut *tx)
        .await?;
        if in_stage.is_none() || existing > 0 {
            return Ok(false);
        }
        insert_work_items(&mut tx, round_id, items).await?;
        tx.commit().await?;
        Ok(true)
    }

    /// Every label answer of a round, by item then frame.
    pub async fn round_labels(&self, round_id: i64) -> Result<Vec<LabelRow>> {
        let rows = sqlx::query(
            r#"SELECT work_id, robot_id, frame_index, torque FROM labels WHERE round_id = ?
               ORDER BY work_id, frame_index"#,
        )
        .bind(round_id)
        .fetch_all(&self.writer)
        .await?;
        Ok(rows
            .iter()
            .map(|row| LabelRow {
                work_id: row.get("work_id"),
                robot_id: row.get("robot_id"),
                frame_index: row.get::<i64, _>("frame_index") as u32,
                torque: row.get::<f64, _>("torque") as f32,
            })
            .collect())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn cloud_artifacts_are_chunked_content_addressed_and_stored_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(&dir.path().join("db"), 2).await.expect("open");
        let round = store.insert_round(4, "{}").await.expect("round");
        let big: Vec<u8> = (0..(5 << 19) + 7).map(|i| (i % 251) as u8).collect();
        let small = br#"{"a": 1}"#.to_vec();
        let artifacts = [(8, big.as_slice()), (14, small.as_slice())];
        let rows = store
            .store_cloud_artifacts(round.id, &artifacts)
            .await
            .expect("store");
        assert_eq!(rows.len(), 2);
        assert_eq!(rows[0].sha256, sha256_hex(&big));
        assert_eq!((rows[0].size, rows[0].robot_id), (big.len() as u64, None));
        assert_eq!(
            store.read_blob(&rows[0].sha256).await.expect("read"),
            Some(big.clone())
        );
        // Again, and the same content under a second kind: one blob each.
        store
            .store_cloud_artifacts(round.id, &artifacts)
            .await
            .expect("store again");
        store
            .store_cloud_artifacts(round.id, &[(9, big.as_slice())])
            .await
            .expect("other kind");
        let blobs: i64 = sqlx::query_scalar("SELECT count(*) FROM blobs")
            .fetch_one(&store.reader)
            .await
            .expect("count");
        let chunks: i64 = sqlx::query_scalar("SELECT count(*) FROM upload_chunks")
            .fetch_one(&store.reader)
            .await
            .expect("count");
        assert_eq!((blobs, chunks), (2, 3 + 1));
        assert_eq!(
            store
                .cloud_artifacts(round.id, 8)
                .await
                .expect("list")
                .len(),
            1
        );
        assert_eq!(
            store
                .cloud_artifacts(round.id, 9)
                .await
                .expect("list")
                .len(),
            1
        );
        assert_eq!(store.read_blob(&"0".repeat(64)).await.expect("read"), None);
        store.close().await;
    }
}
