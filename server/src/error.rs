//! The server's one domain error and its one mapping onto gRPC status codes.

use tonic::{Code, Status};

use crate::validate::ValidationError;

/// Result of server operations.
pub type Result<T, E = Error> = std::result::Result<T, E>;

/// Everything a server operation can fail with.
#[derive(Debug, thiserror::Error)]
pub enum Error {
    /// No credentials, malformed credentials or unknown token.
    #[error("unauthenticated: {0}")]
    Unauthenticated(&'static str),
    /// Authenticated, but the caller may not touch this resource.
    #[error("permission denied: {0}")]
    PermissionDenied(String),
    /// The named thing does not exist.
    #[error("not found: {0}")]
    NotFound(String),
    /// The request itself is malformed.
    #[error("invalid argument: {0}")]
    InvalidArgument(String),
    /// Uploaded content failed its kind's validation.
    #[error("invalid content: {0}")]
    InvalidContent(#[from] ValidationError),
    /// An artifact is larger than its kind's cap.
    #[error("artifact of {size} bytes exceeds the {cap}-byte cap for {kind}")]
    TooLarge {
        /// Kind name.
        kind: &'static str,
        /// Declared or reached size, bytes.
        size: u64,
        /// The cap, bytes.
        cap: u64,
    },
    /// A per-peer limit (open streams, chunks per upload, labels per
    /// request) would be exceeded.
    #[error("limit exceeded: {0}")]
    LimitExceeded(String),
    /// The system is not in a state that allows this (illegal round
    /// transition, lease not held, wrong resume offset).
    #[error("failed precondition: {0}")]
    FailedPrecondition(String),
    /// A concurrent operation on the same thing is running.
    #[error("aborted: {0}")]
    Aborted(String),
    /// The client's stream broke mid-way; what was stored stays for a resume.
    #[error("stream broken: {0}")]
    StreamBroken(String),
    /// The server is shutting down.
    #[error("server shutting down")]
    ShuttingDown,
    /// SQLite failed.
    #[error("database: {0}")]
    Database(#[from] sqlx::Error),
    /// A bug or an impossible state.
    #[error("internal: {0}")]
    Internal(String),
}

impl From<Error> for Status {
    fn from(error: Error) -> Self {
        match error {
            Error::Unauthenticated(why) => Status::unauthenticated(why),
            Error::PermissionDenied(what) => Status::permission_denied(what),
            Error::NotFound(what) => Status::not_found(what),
            Error::InvalidArgument(why) => Status::invalid_argument(why),
            Error::InvalidContent(why) => Status::invalid_argument(why.to_string()),
            error @ Error::TooLarge { .. } => Status::resource_exhausted(error.to_string()),
            Error::LimitExceeded(why) => Status::resource_exhausted(why),
            Error::FailedPrecondition(why) => Status::failed_precondition(why),
            Error::Aborted(why) => Status::aborted(why),
            Error::StreamBroken(why) => Status::new(Code::Cancelled, why),
            Error::ShuttingDown => Status::unavailable("server shutting down"),
            Error::Database(error) => {
                tracing::error!(%error, "database error");
                Status::internal("internal error")
            }
            Error::Internal(error) => {
                tracing::error!(%error, "internal error");
                Status::internal("internal error")
            }
        }
    }
}
