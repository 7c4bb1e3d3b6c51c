//! Downloads: chunks read from SQLite one at a time into a bounded channel,
//! so a slow reader holds at most a couple of chunks in the server: the one
//! queued and the one being encoded. A chunk is read only once it has a
//! place in the channel, and that read overlaps the sending of the last.

use std::pin::Pin;
use std::sync::Arc;

use futures::Stream;
use parl_proto::v1::{ArtifactInfo, DownloadResponse, download_response};
use tokio::sync::mpsc;
use tokio_stream::wrappers::ReceiverStream;
use tonic::Status;

use super::{SlotClaim, check_sha256, readable_ref};
use crate::error::{Error, Result};
use crate::metrics::Metrics;
use crate::state::ServerState;
use crate::store::{ArtifactRow, Store, Uploader};

/// The stream a download handler returns.
pub type DownloadStream = Pin<Box<dyn Stream<Item = Result<DownloadResponse, Status>> + Send>>;

/// Chunks queued between SQLite and the socket.
const IN_FLIGHT_CHUNKS: usize = 1;

/// Starts streaming `sha256` from `offset` to `reader`, after the access
/// check: an info message (the stored reference as the API edge's
/// `info_of` spells it), then the bytes.
pub async fn download(
    state: &ServerState,
    reader: Uploader,
    sha256: &str,
    offset: u64,
    info_of: fn(&ArtifactRow) -> ArtifactInfo,
) -> Result<DownloadStream> {
    check_sha256(sha256)?;
    let store = &state.store;
    let artifact = readable_ref(store, reader, sha256).await?;
    let (upload_id, size) = store
        .find_blob(sha256)
        .await?
        .ok_or_else(|| Error::Internal(format!("artifact {sha256} has no blob")))?;
    if offset > size {
        return Err(Error::InvalidArgument(format!(
            "offset {offset} is past the artifact's {size} bytes"
        )));
    }
    let info = info_of(&artifact);
    let (tx, rx) = mpsc::channel(IN_FLIGHT_CHUNKS);
    let store = store.clone();
    let metrics = Arc::clone(&state.metrics);
    let slot = state.download_slots.claim(reader.robot_id());
    tokio::spawn(async move {
        let sent = send_chunks(&store, &metrics, slot, upload_id, size, offset, info, &tx).await;
        if let Err(error) = sent {
            let _ = tx.send(Err(error.into())).await;
        }
    });
    Ok(Box::pin(ReceiverStream::new(rx)))
}

#[allow(clippy::too_many_arguments)]
async fn send_chunks(
    store: &Store,
    metrics: &Metrics,
    mut slot: SlotClaim,
    upload_id: i64,
    size: u64,
    mut offset: u64,
    info: ArtifactInfo,
    tx: &mpsc::Sender<Result<DownloadResponse, Status>>,
) -> Result<()> {
    let msg = |m| Ok(DownloadResponse { msg: Some(m) });
    if tx
        .send(msg(download_response::Msg::Info(info)))
        .await
        .is_err()
    {
        return Ok(());
    }
    let mut first = true;
    while offset < size {
        // Room in the channel first, then the read: a stalled reader holds
        // no chunk here. Waiting for room is this transfer's progress: a
        // robot that stops reading gives its transfer slot back.
        let Ok(room) = slot.hold_while(tx.reserve()).await else {
            return Ok(());
        };
        let chunk = store
            .read_chunk(upload_id, offset, !first)
            .await?
            .ok_or_else(|| Error::Internal(format!("upload {upload_id}: no chunk at {offset}")))?;
        let skip = offset
            .checked_sub(chunk.offset)
            .ok_or_else(|| Error::Internal(format!("upload {upload_id}: gap at {offset}")))?;
        let mut data = chunk.data;
        if skip > 0 {
            data.drain(..skip as usize);
        }
        if data.is_empty() {
            return Err(Error::Internal(format!(
                "upload {upload_id}: empty chunk at {offset}"
            )));
        }
        slot.moved(data.len()).map_err(|slow| {
            Error::TooSlow(format!("download {slow}; resume from offset {offset}"))
        })?;
        offset += data.len() as u64;
        first = false;
        metrics.sent(data.len());
        room.send(msg(download_response::Msg::Chunk(data)));
    }
    Ok(())
}
