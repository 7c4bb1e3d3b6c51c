//! Artifacts the cloud makes (robot NULL), stored in-process without gRPC,
//! and whole blobs read back for the cloud steps.

use parl_proto::v1::ArtifactKind;
use sha2::{Digest, Sha256};

use super::artifacts::{ARTIFACT_COLUMNS, artifact_row};
use super::{ArtifactRow, Store, now_s};
use crate::error::{Error, Result};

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
        artifacts: &[(ArtifactKind, &[u8])],
    ) -> Result<Vec<ArtifactRow>> {
        let mut tx = self.writer.begin().await?;
        let now = now_s();
        let mut shas = Vec::with_capacity(artifacts.len());
        for &(kind, bytes) in artifacts {
            let kind = i32::from(kind);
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
            let row = sqlx::query(&format!(
                r#"SELECT {ARTIFACT_COLUMNS} FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
                   WHERE a.sha256 = ? AND a.kind = ? AND a.round_id = ? AND a.robot_id IS NULL"#
            ))
            .bind(&sha)
            .bind(kind)
            .bind(round_id)
            .fetch_one(&mut *tx)
            .await?;
            rows.push(artifact_row(&row));
        }
        tx.commit().await?;
        Ok(rows)
    }

    /// The cloud-made artifacts of a kind in a round, oldest first.
    pub async fn cloud_artifacts(
        &self,
        round_id: i64,
        kind: ArtifactKind,
    ) -> Result<Vec<ArtifactRow>> {
        let rows = sqlx::query(&format!(
            r#"SELECT {ARTIFACT_COLUMNS} FROM artifacts a JOIN blobs b ON b.sha256 = a.sha256
               WHERE a.robot_id IS NULL AND a.round_id = ? AND a.kind = ? ORDER BY a.id"#
        ))
        .bind(round_id)
        .bind(i32::from(kind))
        .fetch_all(&self.writer)
        .await?;
        Ok(rows.iter().map(artifact_row).collect())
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
    /// For blobs of bounded size (the cloud's own artifacts, checked
    /// networks); a robot's bundle is read with [`Store::blob_chunks`].
    pub async fn read_blob(&self, sha256: &str) -> Result<Option<Vec<u8>>> {
        let Some(mut chunks) = self.blob_chunks(sha256).await? else {
            return Ok(None);
        };
        let mut bytes = Vec::with_capacity(chunks.size() as usize);
        while let Some(chunk) = chunks.next().await? {
            bytes.extend_from_slice(&chunk);
        }
        Ok(Some(bytes))
    }

    /// A stored blob to be read a chunk at a time, or `None` when it is not
    /// stored: the reader holds one chunk, whatever the blob's size.
    pub async fn blob_chunks(&self, sha256: &str) -> Result<Option<BlobChunks<'_>>> {
        Ok(self
            .find_blob(sha256)
            .await?
            .map(|(upload_id, size)| BlobChunks {
                store: self,
                sha256: sha256.to_owned(),
                upload_id,
                size,
                offset: 0,
            }))
    }
}

/// A stored blob's chunks in order (see [`Store::blob_chunks`]).
#[derive(Debug)]
pub struct BlobChunks<'s> {
    store: &'s Store,
    sha256: String,
    upload_id: i64,
    size: u64,
    offset: u64,
}

impl BlobChunks<'_> {
    /// The blob's size, bytes.
    pub fn size(&self) -> u64 {
        self.size
    }

    /// The next chunk, `None` after the last. A gap, an empty chunk or
    /// bytes past the blob's size are an internal error: the store broke
    /// its invariant, and the reader says where.
    pub async fn next(&mut self) -> Result<Option<Vec<u8>>> {
        if self.offset == self.size {
            return Ok(None);
        }
        let chunk = self
            .store
            .read_chunk(self.upload_id, self.offset, true)
            .await?
            .filter(|c| c.offset == self.offset && !c.data.is_empty())
            .ok_or_else(|| {
                Error::Internal(format!(
                    "blob {}: no chunk at byte {} of {}",
                    self.sha256, self.offset, self.size
                ))
            })?;
        self.offset += chunk.data.len() as u64;
        if self.offset > self.size {
            return Err(Error::Internal(format!(
                "blob {}: chunks run to byte {}, past its {} bytes",
                self.sha256, self.offset, self.size
            )));
        }
        Ok(Some(chunk.data))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn cloud_artifacts_are_chunked_content_addressed_and_stored_once() {
        let dir = tempfile::tempdir().expect("tempdir");
        let store = Store::open(&dir.path().join("db"), 2).await.expect("open");
        let round = store
            .insert_round(crate::domain::Stage::Augmenting, "{}")
            .await
            .expect("round");
        let big: Vec<u8> = (0..(5 << 19) + 7).map(|i| (i % 251) as u8).collect();
        let small = br#"{"a": 1}"#.to_vec();
        let artifacts = [
            (ArtifactKind::AugmentedMapSet, big.as_slice()),
            (ArtifactKind::QualityScores, small.as_slice()),
        ];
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
            .store_cloud_artifacts(
                round.id,
                &[(ArtifactKind::GeneratedImageSet, big.as_slice())],
            )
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
        for kind in [
            ArtifactKind::AugmentedMapSet,
            ArtifactKind::GeneratedImageSet,
        ] {
            let rows = store.cloud_artifacts(round.id, kind).await.expect("list");
            assert_eq!(rows.len(), 1, "{kind:?}");
        }
        assert_eq!(store.read_blob(&"0".repeat(64)).await.expect("read"), None);
        store.close().await;
    }
}
