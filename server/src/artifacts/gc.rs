//! Garbage collection of abandoned staged uploads.
//!
//! A broken upload stays staged so its robot can resume it; a robot that
//! never comes back would leave its chunks in the database for ever. Each
//! pass deletes, with their chunks, the staged uploads no chunk has reached
//! for `staged_upload_max_age_s`. An upload whose stream is open right now is
//! never touched: the pass claims each upload's key first, exactly as a
//! stream does, and skips the ones it cannot claim.

use std::time::Duration;

use parl_proto::v1::ArtifactKind;

use crate::error::{Error, Result};
use crate::state::{ServerState, UploadKey};
use crate::store::now_s;

/// What one pass deleted.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct GcReport {
    /// Staged uploads deleted.
    pub uploads: u64,
    /// Their staged bytes.
    pub bytes: u64,
}

/// One pass: deletes the staged uploads untouched for longer than
/// `max_age_s` seconds (as of `now_s`) that no stream holds.
pub async fn collect_stale_uploads(
    state: &ServerState,
    max_age_s: u64,
    now_s: i64,
) -> Result<GcReport> {
    let cutoff = now_s.saturating_sub(i64::try_from(max_age_s).unwrap_or(i64::MAX));
    let mut report = GcReport::default();
    for stale in state.store.stale_staging_uploads(cutoff).await? {
        let key = UploadKey {
            uploader: stale.uploader,
            sha256: stale.sha256,
            kind: ArtifactKind::try_from(stale.kind).unwrap_or(ArtifactKind::Unspecified),
            round_id: stale.round_id,
        };
        let _claim = match state.claim_upload(key) {
            Ok(claim) => claim,
            // A stream is writing it: not abandoned.
            Err(Error::Aborted(_)) => continue,
            Err(error) => return Err(error),
        };
        if state.store.discard_stale_upload(stale.id, cutoff).await? {
            report.uploads += 1;
            report.bytes += stale.received;
        }
    }
    if report.uploads > 0 {
        tracing::info!(
            uploads = report.uploads,
            bytes = report.bytes,
            max_age_s,
            "deleted abandoned staged uploads"
        );
    }
    Ok(report)
}

/// Runs a pass every `staged_upload_gc_interval_s` until the server shuts
/// down (`state.shutdown` turns true or its sender is gone). A failed pass is
/// logged and retried at the next interval.
pub async fn run_staged_upload_gc(state: ServerState) {
    let interval = Duration::from_secs(state.config.staged_upload_gc_interval_s.max(1));
    let mut shutdown = state.shutdown.clone();
    loop {
        tokio::select! {
            () = tokio::time::sleep(interval) => {}
            _ = shutdown.wait_for(|down| *down) => return,
        }
        if let Err(error) =
            collect_stale_uploads(&state, state.config.staged_upload_max_age_s, now_s()).await
        {
            tracing::warn!(%error, "garbage collection of staged uploads failed");
        }
    }
}

#[cfg(test)]
mod tests {
    use parl_proto::v1::{ArtifactKind, UploadHeader, UploadRequest, upload_request};
    use sha2::{Digest, Sha256};
    use tonic::Status;

    use super::*;
    use crate::artifacts::{receive_upload, upload_status};
    use crate::config::Config;
    use crate::store::{Store, Uploader};

    /// A structurally valid safetensors file of one U8 tensor, `len` bytes of data.
    fn safetensors(len: usize) -> Vec<u8> {
        let json = format!(r#"{{"w":{{"dtype":"U8","shape":[{len}],"data_offsets":[0,{len}]}}}}"#);
        let mut bytes = (json.len() as u64).to_le_bytes().to_vec();
        bytes.extend_from_slice(json.as_bytes());
        bytes.extend((0..len).map(|i| (i * 7 % 251) as u8));
        bytes
    }

    /// Header and the first `chunks` 1 MiB chunks of `bytes`, then a broken stream.
    fn broken_upload(bytes: &[u8], chunks: usize) -> Vec<Result<UploadRequest, Status>> {
        let header = UploadHeader {
            kind: ArtifactKind::EncoderUpdate as i32,
            round_id: 0,
            total_size: bytes.len() as u64,
            sha256: hex::encode(Sha256::digest(bytes)),
            offset: 0,
        };
        let mut messages = vec![Ok(UploadRequest {
            msg: Some(upload_request::Msg::Header(header)),
        })];
        messages.extend(bytes.chunks(1 << 20).take(chunks).map(|c| {
            Ok(UploadRequest {
                msg: Some(upload_request::Msg::Chunk(
                    parl_proto::Bytes::copy_from_slice(c),
                )),
            })
        }));
        messages.push(Err(Status::cancelled("robot went away")));
        messages
    }

    async fn count(db: &sqlx::SqlitePool, table: &str) -> i64 {
        sqlx::query_scalar(&format!("SELECT count(*) FROM {table}"))
            .fetch_one(db)
            .await
            .expect("count")
    }

    async fn free_pages(db: &sqlx::SqlitePool) -> i64 {
        sqlx::query_scalar("PRAGMA freelist_count")
            .fetch_one(db)
            .await
            .expect("freelist_count")
    }

    #[tokio::test]
    async fn abandoned_staged_uploads_are_deleted_with_their_chunks_but_open_ones_are_kept() {
        let dir = tempfile::tempdir().expect("tempdir");
        let path = dir.path().join("gc.db");
        let store = Store::open(&path, 2).await.expect("open");
        let db = sqlx::SqlitePool::connect(&format!("sqlite:{}", path.display()))
            .await
            .expect("db");
        let (_stop, stop_rx) = tokio::sync::watch::channel(false);
        let state = ServerState::new(store.clone(), Config::default(), stop_rx);
        let bytes = safetensors(3 << 20);
        let sha = hex::encode(Sha256::digest(&bytes));
        let kind = ArtifactKind::EncoderUpdate;

        let broken = receive_upload(
            &state,
            Uploader::Cloud,
            futures::stream::iter(broken_upload(&bytes, 2)),
        )
        .await;
        assert!(matches!(broken, Err(Error::StreamBroken(_))), "{broken:?}");
        let staged = upload_status(&state, Uploader::Cloud, &sha, kind, 0)
            .await
            .expect("status");
        assert_eq!(staged, (2 << 20, bytes.len() as u64, false));
        let freelist_before = free_pages(&db).await;

        // Younger than the age limit: kept.
        let now = now_s();
        let report = collect_stale_uploads(&state, 3600, now).await.expect("gc");
        assert_eq!(report, GcReport::default());
        assert_eq!(count(&db, "upload_chunks").await, 2);

        // A stream holds the upload: kept even past the limit.
        let key = UploadKey {
            uploader: Uploader::Cloud,
            sha256: sha.clone(),
            kind,
            round_id: 0,
        };
        let claim = state.claim_upload(key).expect("claim");
        let report = collect_stale_uploads(&state, 0, now).await.expect("gc");
        assert_eq!(report, GcReport::default());
        drop(claim);

        // Abandoned and past the limit: gone, chunks and all, pages freed.
        let report = collect_stale_uploads(&state, 0, now).await.expect("gc");
        assert_eq!(
            report,
            GcReport {
                uploads: 1,
                bytes: 2 << 20
            }
        );
        let after = upload_status(&state, Uploader::Cloud, &sha, kind, 0)
            .await
            .expect("status");
        assert_eq!(after, (0, 0, false));
        assert_eq!(count(&db, "uploads").await, 0);
        assert_eq!(count(&db, "upload_chunks").await, 0);
        let freelist_after = free_pages(&db).await;
        assert!(
            freelist_after >= freelist_before + 32,
            "2 MiB of 64 KiB pages go back to the free list: {freelist_before} -> {freelist_after}"
        );
        db.close().await;
        store.close().await;
    }
}
