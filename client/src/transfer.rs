//! Resumable artifact transfers.
//!
//! Upload: hash the file, ask the server how far an earlier attempt got
//! (`GetUploadStatus`), stream the rest in 1 MiB chunks; a broken stream is
//! retried from the server's committed offset. Download: stream into
//! `<path>.part`, resume from its length after a break, check size and
//! SHA-256, then rename into place.

use std::path::{Path, PathBuf};
use std::time::Duration;

use futures::StreamExt;
use parl_proto::v1::{
    ArtifactInfo, ArtifactKind, DownloadRequest, GetArtifactRequest, GetUploadStatusRequest,
    UploadHeader, UploadRequest, UploadResponse, download_response, upload_request,
};
use sha2::{Digest, Sha256};
use tokio::io::{AsyncReadExt, AsyncSeekExt, AsyncWriteExt};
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
    let (sha256, size) = sha256_file(path).await?;
    upload_file_hashed(conn, path, kind, round_id, &sha256, size).await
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
    let sha256 = sha256.to_owned();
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
        let stream = file_stream(path, header).await?;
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

/// The header, then the file from `header.offset` in 1 MiB chunks.
async fn file_stream(
    path: &Path,
    header: UploadHeader,
) -> Result<impl futures::Stream<Item = UploadRequest> + Send + 'static, TransferError> {
    let mut file = tokio::fs::File::open(path).await.map_err(io(path))?;
    file.seek(std::io::SeekFrom::Start(header.offset))
        .await
        .map_err(io(path))?;
    let first = UploadRequest {
        msg: Some(upload_request::Msg::Header(header)),
    };
    let chunks = futures::stream::unfold(Some(file), |file| async move {
        let mut file = file?;
        let mut buf = vec![0u8; parl_proto::MAX_CHUNK_BYTES];
        let mut filled = 0;
        while filled < buf.len() {
            match file.read(&mut buf[filled..]).await {
                Ok(0) => break,
                Ok(n) => filled += n,
                // A read error ends the stream early; the server then refuses
                // the short upload and the caller sees INVALID_ARGUMENT.
                Err(error) => {
                    tracing::error!(%error, "reading upload");
                    return None;
                }
            }
        }
        if filled == 0 {
            return None;
        }
        buf.truncate(filled);
        Some((
            UploadRequest {
                msg: Some(upload_request::Msg::Chunk(buf)),
            },
            Some(file),
        ))
    });
    Ok(futures::stream::iter([first]).chain(chunks))
}

/// Downloads `sha256` to `path`, resuming a partial `<path>.part`, and
/// checks size and hash (computed as bytes arrive) before renaming into place.
pub async fn download_to_file(
    conn: &Connection,
    sha256: &str,
    path: &Path,
) -> Result<ArtifactInfo, TransferError> {
    let part = path.with_extension("part");
    let mut robot = conn.robot();
    let mut attempt = 0;
    let (info, hasher, size) = loop {
        attempt += 1;
        let (hasher, offset) = hash_prefix(&part).await?;
        match download_once(&mut robot, sha256, &part, offset, hasher).await {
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
    mut hasher: Sha256,
) -> Result<(ArtifactInfo, Sha256, u64), TransferError> {
    let mut stream = robot
        .download_artifact(DownloadRequest {
            sha256: sha256.to_owned(),
            offset,
        })
        .await?
        .into_inner();
    let mut file = tokio::fs::OpenOptions::new()
        .create(true)
        .append(true)
        .open(part)
        .await
        .map_err(io(part))?;
    let mut info = None;
    let mut size = offset;
    while let Some(message) = stream.next().await {
        match message?.msg {
            Some(download_response::Msg::Info(i)) => info = Some(i),
            Some(download_response::Msg::Chunk(chunk)) => {
                hasher.update(&chunk);
                size += chunk.len() as u64;
                file.write_all(&chunk).await.map_err(io(part))?;
            }
            None => {}
        }
    }
    file.flush().await.map_err(io(part))?;
    let info = info.ok_or_else(|| TransferError::Corrupt {
        sha256: sha256.to_owned(),
        problem: "no info message".into(),
    })?;
    Ok((info, hasher, size))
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
    let stream = file_stream(path, header).await?;
    let response = conn.operator().upload_artifact(stream).await?.into_inner();
    response.artifact.ok_or_else(|| TransferError::Corrupt {
        sha256,
        problem: "no artifact info in the response".into(),
    })
}
