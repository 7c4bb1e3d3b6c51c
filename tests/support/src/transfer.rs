//! The two ends of an artifact transfer as a test drives them by hand: the
//! messages of `UploadArtifact`, and a `DownloadArtifact` stream collected.

use futures::StreamExt;
use parl_proto::v1::{self as pb, UploadHeader, UploadRequest, upload_request};
use tonic::Status;

use crate::content::sha256_hex;

/// The upload messages for `bytes` with a correct header, in chunks of
/// `chunk` bytes.
pub fn upload_messages(
    kind: pb::ArtifactKind,
    round_id: u64,
    bytes: &[u8],
    chunk: usize,
) -> Vec<UploadRequest> {
    upload_messages_with(
        UploadHeader {
            kind: kind as i32,
            round_id,
            total_size: bytes.len() as u64,
            sha256: sha256_hex(bytes),
            offset: 0,
        },
        bytes,
        chunk,
    )
}

/// `header` then `bytes` in chunks of `chunk` (a test's own header, true
/// or not).
pub fn upload_messages_with(
    header: UploadHeader,
    bytes: &[u8],
    chunk: usize,
) -> Vec<UploadRequest> {
    let mut messages = vec![UploadRequest {
        msg: Some(upload_request::Msg::Header(header)),
    }];
    messages.extend(bytes.chunks(chunk).map(|c| UploadRequest {
        msg: Some(upload_request::Msg::Chunk(
            parl_proto::Bytes::copy_from_slice(c),
        )),
    }));
    messages
}

/// Reads a download stream to its end: the info message, if one came, and
/// the chunks' bytes; the first error status ends it.
pub async fn collect_download(
    mut stream: tonic::Streaming<pb::DownloadResponse>,
) -> Result<(Option<pb::ArtifactInfo>, Vec<u8>), Status> {
    let mut info = None;
    let mut bytes = Vec::new();
    while let Some(message) = stream.next().await {
        match message?.msg {
            Some(pb::download_response::Msg::Info(i)) => info = Some(i),
            Some(pb::download_response::Msg::Chunk(c)) => bytes.extend_from_slice(&c),
            None => {}
        }
    }
    Ok((info, bytes))
}
