//! Resumable artifact transfers.
//!
//! Upload: hash the file, ask the server how far an earlier attempt got
//! (`GetUploadStatus`), stream the rest in 1 MiB chunks; a broken stream is
//! retried from the server's committed offset. Download: stream into
//! `<path>.part`, resume from its length after a break, check size and
//! SHA-256, then rename into place.
//!
//! The `_with_progress` forms move an indicatif bar along in bytes (its
//! length the artifact's size, starting at a resume's offset); the others
//! keep a hidden one.

use std::io::{Read, Seek, Write};
use std::path::{Path, PathBuf};
use std::time::Duration;

use futures::StreamExt;
use indicatif::ProgressBar;
use parl_proto::v1::{
    ArtifactInfo, ArtifactKind, DownloadRequest, GetArtifactRequest, GetUploadStatusRequest,
    UploadHeader, UploadRequest, UploadResponse, download_response, upload_request,
};
use sha2::{Digest, Sha256};
use tokio::io::AsyncReadExt;
use tonic::{Code, Status};

use crate::connection::Connection;

/// How many times a broken transfer is resumed before giving up.
const MAX_ATTEMPTS: u32 = 5;

/// Why a transfer failed.
#[derive(Debug, thiserror::Error)]
pub enum TransferError {
    /// Local file trouble.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// The server refused.
    #[error("server: {0}")]
    Server(#[from] Status),
    /// The server sent something inconsistent.
    #[error("download of {sha256}: {problem}")]
    Corrupt {
        /// Artifact.
        sha256: String,
        /// What was wrong.
        problem: String,
    },
}

fn io(path: &Path) -> impl FnOnce(std::io::Error) -> TransferError + '_ {
    move |source| TransferError::Io {
        path: path.to_owned(),
        source,
    }
}

/// Whether a failed call is worth resuming (the stream broke, not refused).
fn is_transient(status: &Status) -> bool {
    matches!(
        status.code(),
        Code::Unavailable
            | Code::Cancelled
            | Code::Unknown
            | Code::Aborted
            | Code::DeadlineExceeded
    )
}

/// SHA-256 (lowercase hex) and size of a file, read in 1 MiB pieces.
pub async fn sha256_file(path: &Path) -> Result<(String, u64), TransferError> {
    let mut file = tokio::fs::File::open(path).await.map_err(io(path))?;
    let mut hasher = Sha256::new();
    let mut buf = vec![0u8; parl_proto::MAX_CHUNK_BYTES];
    let mut size = 0u64;
    loop {
        let n = file.read(&mut buf).await.map_err(io(path))?;
        if n == 0 {
            break;
        }
        hasher.update(&buf[..n]);
        size += n as u64;
    }
    Ok((hex::encode(hasher.finalize()), size))
}

/// Uploads a file as `kind` for `round_id` (0 for none), resuming where the
/// server's staged copy ends.
pub async fn upload_file(
    conn: &Connection,
    path: &Path,
    kind: ArtifactKind,
    round_id: u64,
) -> Result<UploadResponse, TransferError> {
    upload_file_with_progress(conn, path, kind, round_id, &ProgressBar::hidden()).await
}

/// [`upload_file`], moving `progress` along as bytes are sent.
pub async fn upload_file_with_progress(
    conn: &Connection,
    path: &Path,
    kind: ArtifactKind,
    round_id: u64,
    progress: &ProgressBar,
) -> Result<UploadResponse, TransferError> {
    let (sha256, size) = sha256_file(path).await?;
    upload_hashed(conn, path, kind, round_id, &sha256, size, progress).await
}

/// [`upload_file`] for a file whose SHA-256 and size are already known.
pub async fn upload_file_hashed(
    conn: &Connection,
    path: &Path,
    kind: ArtifactKind,
    round_id: u64,
    sha256: &str,
    size: u64,
) -> Result<UploadResponse, TransferError> {
    let progress = ProgressBar::hidden();
    upload_hashed(conn, path, kind, round_id, sha256, size, &progress).await
}

async fn upload_hashed(
    conn: &Connection,
    path: &Path,
    kind: ArtifactKind,
    round_id: u64,
    sha256: &str,
    size: u64,
    progress: &ProgressBar,
) -> Result<UploadResponse, TransferError> {
    let sha256 = sha256.to_owned();
    progress.set_length(size);
    let mut robot = conn.robot();
    let mut attempt = 0;
    loop {
        attempt += 1;
        let status = robot
            .get_upload_status(GetUploadStatusRequest {
                sha256: sha256.clone(),
                kind: kind as i32,
                round_id,
            })
            .await?
            .into_inner();
        if status.committed {
            progress.set_position(size);
            let info = robot
                .get_artifact(GetArtifactRequest {
                    sha256: sha256.clone(),
                })
                .await?
                .into_inner();
            return Ok(UploadResponse {
                artifact: Some(info),
                deduplicated: true,
            });
        }
        let offset = if status.total_size == size {
            status.committed_offset
        } else {
            0
        };
        let header = UploadHeader {
            kind: kind as i32,
            round_id,
            total_size: size,
            sha256: sha256.clone(),
            offset,
        };
        progress.set_position(offset);
        let stream = file_stream(path, header, progress.clone()).await?;
        match robot.upload_artifact(stream).await {
            Ok(response) => return Ok(response.into_inner()),
            Err(status) if is_transient(&status) && attempt < MAX_ATTEMPTS => {
                tracing::warn!(%status, attempt, "upload broke; resuming");
                tokio::time::sleep(Duration::from_millis(200 * u64::from(attempt))).await;
            }
            // The staged bytes went away between the status and the resume (the
            // server collected them as abandoned): ask again, which says start at 0.
            Err(status)
                if offset > 0
                    && status.code() == Code::FailedPrecondition
                    && attempt < MAX_ATTEMPTS =>
            {
                tracing::warn!(%status, attempt, "staged upload gone; starting over");
            }
            Err(status) => return Err(status.into()),
        }
    }
}

/// The header, then the file from `header.offset` in 1 MiB chunks. Chunks
/// are read on a blocking thread one ahead of the network, straight into
/// the buffer that is sent (no zeroing, no intermediate copy); `progress`
/// moves by each chunk handed to the transport.
async fn file_stream(
    path: &Path,
    header: UploadHeader,
    progress: ProgressBar,
) -> Result<impl futures::Stream<Item = UploadRequest> + Send + 'static, TransferError> {
    let mut file = std::fs::File::open(path).map_err(io(path))?;
    file.seek(std::io::SeekFrom::Start(header.offset))
        .map_err(io(path))?;
    let first = UploadRequest {
        msg: Some(upload_request::Msg::Header(header)),
    };
    let ahead = tokio::task::spawn_blocking(move || read_chunk(file));
    let chunks = futures::stream::unfold(Some(ahead), move |ahead| {
        let progress = progress.clone();
        async move {
            let read = ahead?.await;
            let (file, buf) = match read {
                Ok(Ok(read)) => read,
                // A read error ends the stream early; the server then refuses
                // the short upload and the caller sees INVALID_ARGUMENT.
                Ok(Err(error)) => {
                    tracing::error!(%error, "reading upload");
                    return None;
                }
                Err(error) => {
                    tracing::error!(%error, "reading upload: task failed");
                    return None;
                }
            };
            if buf.is_empty() {
                return None;
            }
            progress.inc(buf.len() as u64);
            let next = tokio::task::spawn_blocking(move || read_chunk(file));
            Some((
                UploadRequest {
                    msg: Some(upload_request::Msg::Chunk(buf.into())),
                },
                Some(next),
            ))
        }
    });
    Ok(futures::stream::iter([first]).chain(chunks))
}

/// The next chunk of at most 1 MiB (empty at the end), read into a fresh
/// buffer's spare capacity.
fn read_chunk(file: std::fs::File) -> std::io::Result<(std::fs::File, Vec<u8>)> {
    let mut buf = Vec::with_capacity(parl_proto::MAX_CHUNK_BYTES);
    (&file)
        .take(parl_proto::MAX_CHUNK_BYTES as u64)
        .read_to_end(&mut buf)?;
    Ok((file, buf))
}

/// Downloads `sha256` to `path`, resuming a partial `<path>.part`, and
/// checks size and hash (computed as bytes arrive) before renaming into place.
pub async fn download_to_file(
    conn: &Connection,
    sha256: &str,
    path: &Path,
) -> Result<ArtifactInfo, TransferError> {
    download_to_file_with_progress(conn, sha256, path, &ProgressBar::hidden()).await
}

/// [`download_to_file`], moving `progress` along as bytes arrive.
pub async fn download_to_file_with_progress(
    conn: &Connection,
    sha256: &str,
    path: &Path,
    progress: &ProgressBar,
) -> Result<ArtifactInfo, TransferError> {
    let part = path.with_extension("part");
    let mut robot = conn.robot();
    let mut attempt = 0;
    let (info, hasher, size) = loop {
        attempt += 1;
        let (hasher, offset) = hash_prefix(&part).await?;
        progress.set_position(offset);
        match download_once(&mut robot, sha256, &part, offset, hasher, progress).await {
            Ok(done) => break done,
            Err(TransferError::Server(status))
                if is_transient(&status) && attempt < MAX_ATTEMPTS =>
            {
                tracing::warn!(%status, attempt, "download broke; resuming");
                tokio::time::sleep(Duration::from_millis(200 * u64::from(attempt))).await;
            }
            Err(error) => return Err(error),
        }
    };
    let actual = hex::encode(hasher.finalize());
    if size != info.size || actual != sha256 {
        tokio::fs::remove_file(&part).await.map_err(io(&part))?;
        return Err(TransferError::Corrupt {
            sha256: sha256.to_owned(),
            problem: format!(
                "got {size} bytes hashing to {actual}, expected {} bytes",
                info.size
            ),
        });
    }
    tokio::fs::rename(&part, path).await.map_err(io(path))?;
    Ok(info)
}

/// The hash state and length of what an earlier attempt wrote.
async fn hash_prefix(part: &Path) -> Result<(Sha256, u64), TransferError> {
    let mut hasher = Sha256::new();
    let Ok(mut file) = tokio::fs::File::open(part).await else {
        return Ok((hasher, 0));
    };
    let mut buf = vec![0u8; parl_proto::MAX_CHUNK_BYTES];
    let mut size = 0u64;
    loop {
        let n = file.read(&mut buf).await.map_err(io(part))?;
        if n == 0 {
            return Ok((hasher, size));
        }
        hasher.update(&buf[..n]);
        size += n as u64;
    }
}

async fn download_once(
    robot: &mut crate::connection::RobotClient,
    sha256: &str,
    part: &Path,
    offset: u64,
    hasher: Sha256,
    progress: &ProgressBar,
) -> Result<(ArtifactInfo, Sha256, u64), TransferError> {
    let mut stream = robot
        .download_artifact(DownloadRequest {
            sha256: sha256.to_owned(),
            offset,
        })
        .await?
        .into_inner();
    let file = std::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(part)
        .map_err(io(part))?;
    let mut sink = PartWriter::new(part, file, hasher);
    let mut info = None;
    let mut size = offset;
    while let Some(message) = stream.next().await {
        let message = match message {
            Ok(message) => message,
            Err(status) => {
                // What arrived is on disk before a resume hashes it again.
                sink.finish().await?;
                return Err(status.into());
            }
        };
        match message.msg {
            Some(download_response::Msg::Info(i)) => {
                progress.set_length(i.size);
                info = Some(i);
            }
            Some(download_response::Msg::Chunk(chunk)) => {
                size += chunk.len() as u64;
                progress.inc(chunk.len() as u64);
                sink.push(chunk).await?;
            }
            None => {}
        }
    }
    let hasher = sink.finish().await?;
    let info = info.ok_or_else(|| TransferError::Corrupt {
        sha256: sha256.to_owned(),
        problem: "no info message".into(),
    })?;
    Ok((info, hasher, size))
}

/// Hashes and appends downloaded chunks on a blocking thread, one chunk
/// behind the network: while chunk n is hashed and written, chunk n + 1
/// arrives. The chunk is moved to the thread, not copied.
struct PartWriter {
    path: PathBuf,
    state: PartState,
}

type Written = std::io::Result<(std::fs::File, Sha256)>;

enum PartState {
    Idle(std::fs::File, Sha256),
    Busy(tokio::task::JoinHandle<Written>),
    Failed,
}

impl PartWriter {
    fn new(path: &Path, file: std::fs::File, hasher: Sha256) -> Self {
        Self {
            path: path.to_owned(),
            state: PartState::Idle(file, hasher),
        }
    }

    /// Waits for the chunk in progress; the file and hash state.
    async fn idle(&mut self) -> Result<(std::fs::File, Sha256), TransferError> {
        let written = match std::mem::replace(&mut self.state, PartState::Failed) {
            PartState::Idle(file, hasher) => Ok((file, hasher)),
            PartState::Busy(task) => task.await.unwrap_or_else(|e| Err(std::io::Error::other(e))),
            PartState::Failed => Err(std::io::Error::other("an earlier write failed")),
        };
        written.map_err(io(&self.path))
    }

    /// Starts hashing and writing `chunk` once the previous one is done.
    async fn push(&mut self, chunk: Vec<u8>) -> Result<(), TransferError> {
        let (mut file, mut hasher) = self.idle().await?;
        self.state = PartState::Busy(tokio::task::spawn_blocking(move || {
            hasher.update(&chunk);
            file.write_all(&chunk)?;
            Ok((file, hasher))
        }));
        Ok(())
    }

    /// Waits for the last chunk; the hash of everything written.
    async fn finish(mut self) -> Result<Sha256, TransferError> {
        let (_, hasher) = self.idle().await?;
        Ok(hasher)
    }
}

/// Uploads a file as a cloud-owned artifact through `Admin.UploadArtifact`
/// (the connection's token must be the admin token). Not resumed: operators
/// upload small seed artifacts.
pub async fn admin_upload_file(
    conn: &Connection,
    path: &Path,
    kind: ArtifactKind,
    round_id: u64,
) -> Result<ArtifactInfo, TransferError> {
    let (sha256, size) = sha256_file(path).await?;
    let header = UploadHeader {
        kind: kind as i32,
        round_id,
        total_size: size,
        sha256: sha256.clone(),
        offset: 0,
    };
    let stream = file_stream(path, header, ProgressBar::hidden()).await?;
    let response = conn.operator().upload_artifact(stream).await?.into_inner();
    response.artifact.ok_or_else(|| TransferError::Corrupt {
        sha256,
        problem: "no artifact info in the response".into(),
    })
}
