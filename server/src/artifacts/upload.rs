//! Uploads: header, then chunks written to SQLite as they arrive while the
//! SHA-256 and the kind's validator run over them; at the end size, hash and
//! content are checked and the artifact committed in one transaction.
//!
//! Receiving and storing overlap: the handler hashes and validates chunk
//! n + 1 while a writer task stores chunk n, and the writer stages whatever
//! has queued meanwhile in one transaction. Chunks waiting for SQLite draw
//! on a server-wide budget, so many robots at once queue in their own flow
//! control windows rather than in the server's memory.
//!
//! A stream that ends early or carries bad content is refused and its staged
//! bytes deleted; a stream that *breaks* (transport error) keeps them, so the
//! robot can ask `GetUploadStatus` for the committed offset and resume.

use std::sync::Arc;

use futures::{Stream, StreamExt};
use parl_proto::Bytes;
use parl_proto::v1::{ArtifactKind, UploadHeader, UploadRequest, upload_request};
use sha2::{Digest, Sha256};
use tokio::sync::{OwnedSemaphorePermit, mpsc};
use tonic::Status;

use super::{SlotClaim, check_sha256, size_cap};
use crate::error::{Error, Result};
use crate::state::{ServerState, UploadClaim, UploadKey};
use crate::store::{ArtifactRow, StagingUpload, Store, Uploader};
use crate::validate::{ContentValidator, Rules};

/// A committed upload.
#[derive(Debug)]
pub struct UploadOutcome {
    /// The reference stored.
    pub artifact: ArtifactRow,
    /// True when the content was already stored.
    pub deduplicated: bool,
}

/// Where an unfinished upload stands: (committed offset, total size,
/// already committed).
pub async fn upload_status(
    state: &ServerState,
    uploader: Uploader,
    sha256: &str,
    kind: ArtifactKind,
    round_id: i64,
) -> Result<(u64, u64, bool)> {
    check_sha256(sha256)?;
    let committed = state
        .store
        .has_artifact_ref(uploader, sha256, kind, round_id)
        .await?;
    let staging = state
        .store
        .find_staging_upload(uploader, sha256, kind, round_id)
        .await?;
    Ok(staging.map_or((0, 0, committed), |s| (s.received, s.total_size, committed)))
}

/// Receives one upload stream. Cancel safety: if the future is dropped
/// mid-way, the chunks received so far are still stored by the writer task,
/// which keeps the upload claimed until it is done, and stay staged and
/// resumable.
pub async fn receive_upload<S>(
    state: &ServerState,
    uploader: Uploader,
    mut stream: S,
) -> Result<UploadOutcome>
where
    S: Stream<Item = Result<UploadRequest, Status>> + Unpin,
{
    let header = match stream.next().await {
        Some(Ok(UploadRequest {
            msg: Some(upload_request::Msg::Header(header)),
        })) => header,
        Some(Ok(_)) => {
            return Err(Error::InvalidArgument(
                "the first upload message must be the header".into(),
            ));
        }
        Some(Err(status)) => return Err(Error::StreamBroken(status.message().to_owned())),
        None => return Err(Error::InvalidArgument("empty upload stream".into())),
    };
    let kind = check_header(state, &header).await?;
    let round_id = header.round_id as i64;
    let key = UploadKey {
        uploader,
        sha256: header.sha256.clone(),
        kind,
        round_id,
    };
    let claim = Arc::new(state.claim_upload(key)?);

    let staging = stage(state, uploader, &header, kind).await?;
    let specs = state.model_specs(round_id).await?;
    let rules = Rules {
        specs: &specs,
        class_ids: &state.config.class_ids,
        max_bundle_frames: state.config.limits.max_bundle_frames,
    };
    let mut validator = ContentValidator::new(kind, header.total_size, rules)
        .ok_or_else(|| Error::InvalidArgument("artifact kind is unspecified".into()))?;
    let mut hasher = Sha256::new();
    // The stream is read only while holding a slot (see `TransferSlots`); so is
    // the staged prefix re-read, or a robot resuming over and over would make the
    // server re-read its bytes outside every limit.
    let mut slot = state.upload_slots.claim(uploader.robot_id());
    slot.take().await;
    replay_staged(state, &staging, &mut hasher, &mut validator).await?;

    let result = receive_chunks(
        state,
        &claim,
        &mut slot,
        &staging,
        &header,
        &mut stream,
        &mut hasher,
        &mut validator,
    )
    .await;
    let finished = match result {
        // A robot whose call is cut off can look to the server like a clean but early end of
        // stream (measured: aborting a client mid-upload sometimes arrives as END_STREAM), so
        // an early end is treated like a broken stream: refused, invisible, resumable.
        Ok(received) if received < header.total_size => {
            let error = Error::InvalidArgument(format!(
                "stream ended after {received} of {} bytes; resume from offset {received}",
                header.total_size
            ));
            tracing::info!(upload = staging.id, %error, "upload ended early; staged bytes kept for resume");
            return Err(error);
        }
        Ok(received) => finish(hasher, validator, &header, received),
        Err(error @ (Error::StreamBroken(_) | Error::TooSlow(_))) => {
            tracing::info!(upload = staging.id, %error, "upload stream ended; staged bytes kept for resume");
            return Err(error);
        }
        Err(error) => Err(error),
    };
    if let Err(error) = finished {
        state.store.discard_upload(staging.id).await?;
        tracing::info!(upload = staging.id, %error, "upload refused; staged bytes deleted");
        return Err(error);
    }
    let (artifact, deduplicated) = state
        .store
        .commit_upload(
            staging.id,
            uploader,
            &header.sha256,
            kind,
            round_id,
            header.total_size,
        )
        .await?;
    tracing::info!(sha256 = %artifact.sha256, kind = kind.as_str_name(), size = artifact.size, deduplicated, "artifact committed");
    Ok(UploadOutcome {
        artifact,
        deduplicated,
    })
}

async fn check_header(state: &ServerState, header: &UploadHeader) -> Result<ArtifactKind> {
    let kind = ArtifactKind::try_from(header.kind)
        .ok()
        .filter(|k| *k != ArtifactKind::Unspecified)
        .ok_or_else(|| Error::InvalidArgument(format!("unknown artifact kind {}", header.kind)))?;
    check_sha256(&header.sha256)?;
    if header.total_size == 0 {
        return Err(Error::InvalidArgument(
            "total_size is 0: empty artifacts are not valid".into(),
        ));
    }
    let cap = size_cap(&state.config.size_caps, kind);
    if header.total_size > cap {
        return Err(Error::TooLarge {
            kind: kind.as_str_name(),
            size: header.total_size,
            cap,
        });
    }
    if header.offset > header.total_size {
        return Err(Error::InvalidArgument(format!(
            "offset {} is past total_size {}",
            header.offset, header.total_size
        )));
    }
    if header.round_id != 0
        && state
            .store
            .get_round(header.round_id as i64)
            .await?
            .is_none()
    {
        return Err(Error::NotFound(format!("round {}", header.round_id)));
    }
    Ok(kind)
}

/// A new staging upload for offset 0, or the existing one to resume.
async fn stage(
    state: &ServerState,
    uploader: Uploader,
    header: &UploadHeader,
    kind: ArtifactKind,
) -> Result<StagingUpload> {
    let round_id = header.round_id as i64;
    if header.offset == 0 {
        return state
            .store
            .begin_upload(
                uploader,
                &header.sha256,
                kind,
                round_id,
                header.total_size,
                state.config.limits.robot_round_quota_bytes,
            )
            .await;
    }
    let staging = state
        .store
        .find_staging_upload(uploader, &header.sha256, kind, round_id)
        .await?;
    match staging {
        Some(s) if s.received == header.offset && s.total_size == header.total_size => Ok(s),
        Some(s) => Err(Error::FailedPrecondition(format!(
            "resume offset {} of {} bytes, but the server holds {} of {}: resume from {}",
            header.offset, header.total_size, s.received, s.total_size, s.received
        ))),
        None => Err(Error::FailedPrecondition(format!(
            "no unfinished upload to resume at offset {}: start at offset 0",
            header.offset
        ))),
    }
}

/// Runs hash and validator over the bytes a previous stream stored.
async fn replay_staged(
    state: &ServerState,
    staging: &StagingUpload,
    hasher: &mut Sha256,
    validator: &mut ContentValidator,
) -> Result<()> {
    let mut offset = 0;
    while offset < staging.received {
        let chunk = state
            .store
            .read_chunk(staging.id, offset, true)
            .await?
            .filter(|c| c.offset == offset)
            .ok_or_else(|| {
                Error::Internal(format!(
                    "upload {}: staged chunk missing at {offset}",
                    staging.id
                ))
            })?;
        hasher.update(&chunk.data);
        offset += chunk.data.len() as u64;
        validator.feed_chunk(&Bytes::from(chunk.data)).await?;
    }
    Ok(())
}

/// Chunks a stream may queue for its writer beyond the run being written:
/// enough that the next chunk is received and hashed while SQLite stores the
/// last, few enough to keep a stream's footprint small.
const QUEUED_CHUNKS: usize = 2;

/// Most bytes staged in one transaction. A run is only what is already
/// queued, so a slow stream still commits every chunk as it comes, and the
/// committed offset a resume starts from trails the received bytes by at
/// most this much.
const RUN_BYTES: usize = 4 << 20;

/// A chunk on its way to SQLite (a slice of the receive buffer, not a
/// copy), with its share of the server-wide budget.
type Queued = (Bytes, OwnedSemaphorePermit);

/// Receives chunks, hashing and validating each, while a writer task stores
/// the previous ones (see [`write_chunks`]). Returns the bytes stored, which
/// after a clean end are the bytes received. Whatever ends the stream, every
/// chunk received before it is stored before this returns (a broken stream
/// thus stays resumable from its last byte), and the writer has ended.
#[allow(clippy::too_many_arguments)]
async fn receive_chunks<S>(
    state: &ServerState,
    claim: &Arc<UploadClaim>,
    slot: &mut SlotClaim,
    staging: &StagingUpload,
    header: &UploadHeader,
    stream: &mut S,
    hasher: &mut Sha256,
    validator: &mut ContentValidator,
) -> Result<u64>
where
    S: Stream<Item = Result<UploadRequest, Status>> + Unpin,
{
    let (queue, queued) = mpsc::channel(QUEUED_CHUNKS);
    let writer = tokio::spawn(write_chunks(
        state.store.clone(),
        Arc::clone(claim),
        staging.id,
        staging.received,
        queued,
    ));
    let received = feed_chunks(
        state, slot, staging, header, stream, hasher, validator, queue,
    )
    .await;
    let stored = writer
        .await
        .map_err(|e| Error::Internal(format!("upload {}: writer task: {e}", staging.id)))?;
    // The stream's own failure says more than the writer's refusal to go on.
    let received = received?;
    let stored = stored?;
    if stored != received {
        return Err(Error::Internal(format!(
            "upload {}: received {received} bytes but stored {stored}",
            staging.id
        )));
    }
    Ok(stored)
}

/// Reads the stream, checks, hashes and validates each chunk and queues it
/// for the writer; returns the bytes received. Dropping `queue` at the end
/// tells the writer no more chunks come.
#[allow(clippy::too_many_arguments)]
async fn feed_chunks<S>(
    state: &ServerState,
    slot: &mut SlotClaim,
    staging: &StagingUpload,
    header: &UploadHeader,
    stream: &mut S,
    hasher: &mut Sha256,
    validator: &mut ContentValidator,
    queue: mpsc::Sender<Queued>,
) -> Result<u64>
where
    S: Stream<Item = Result<UploadRequest, Status>> + Unpin,
{
    let mut offset = staging.received;
    let max_messages = state.config.limits.max_chunks_per_upload;
    let mut messages = 0u64;
    while let Some(message) = slot.hold_while(stream.next()).await {
        // Counted before anything else, empty chunks included: a peer
        // cannot keep the server busy with an endless stream of tiny ones.
        messages += 1;
        if messages > max_messages {
            return Err(Error::LimitExceeded(format!(
                "upload stream carries more than {max_messages} chunks"
            )));
        }
        let chunk = match message {
            Ok(UploadRequest {
                msg: Some(upload_request::Msg::Chunk(chunk)),
            }) => chunk,
            Ok(_) => {
                return Err(Error::InvalidArgument(
                    "only chunks may follow the header".into(),
                ));
            }
            // A message over the size limit is the peer breaking the rules,
            // not a broken transport: refused, staged bytes deleted.
            Err(status) if status.code() == tonic::Code::OutOfRange => {
                return Err(Error::LimitExceeded(status.message().to_owned()));
            }
            Err(status) => return Err(Error::StreamBroken(status.message().to_owned())),
        };
        slot.moved(chunk.len()).map_err(|slow| {
            Error::TooSlow(format!("upload {slow}; resume from offset {offset}"))
        })?;
        if chunk.len() > parl_proto::MAX_CHUNK_BYTES {
            return Err(Error::InvalidArgument(format!(
                "chunk of {} bytes exceeds {} bytes",
                chunk.len(),
                parl_proto::MAX_CHUNK_BYTES
            )));
        }
        if chunk.is_empty() {
            continue;
        }
        let end = offset + chunk.len() as u64;
        if end > header.total_size {
            return Err(Error::InvalidArgument(format!(
                "stream carries more than the declared {} bytes",
                header.total_size
            )));
        }
        hasher.update(&chunk);
        validator.feed_chunk(&chunk).await?;
        state.metrics.received(chunk.len());
        // Taken only once the chunk is here, so a robot that stalls holds
        // none of the budget; given back when its run is committed.
        let permit = state.store.chunk_buffer_permit().await?;
        if queue.send((chunk, permit)).await.is_err() {
            // The writer failed; receive_chunks reports its error.
            return Ok(offset);
        }
        offset = end;
    }
    Ok(offset)
}

/// Stores queued chunks in runs: each transaction takes whatever is queued
/// (up to [`RUN_BYTES`]), so while SQLite writes one run the next chunks
/// arrive. Returns the upload's received count once the queue is closed and
/// drained, or the first error (after which it stops taking chunks).
async fn write_chunks(
    store: Store,
    _claim: Arc<UploadClaim>,
    upload_id: i64,
    mut offset: u64,
    mut queued: mpsc::Receiver<Queued>,
) -> Result<u64> {
    while let Some(first) = queued.recv().await {
        let mut bytes = first.0.len();
        let mut run = vec![first];
        while bytes < RUN_BYTES {
            match queued.try_recv() {
                Ok(next) => {
                    bytes += next.0.len();
                    run.push(next);
                }
                Err(_) => break,
            }
        }
        let (chunks, permits): (Vec<_>, Vec<_>) = run.into_iter().unzip();
        offset = store.append_chunks(upload_id, offset, chunks).await?;
        drop(permits);
    }
    Ok(offset)
}

fn finish(
    hasher: Sha256,
    validator: ContentValidator,
    header: &UploadHeader,
    received: u64,
) -> Result<()> {
    if received != header.total_size {
        return Err(Error::InvalidArgument(format!(
            "stream ended after {received} of {} bytes",
            header.total_size
        )));
    }
    let actual = hex::encode(hasher.finalize());
    if actual != header.sha256 {
        return Err(Error::InvalidArgument(format!(
            "SHA-256 mismatch: content hashes to {actual}, header says {}",
            header.sha256
        )));
    }
    validator.finish().map_err(Error::InvalidContent)
}
