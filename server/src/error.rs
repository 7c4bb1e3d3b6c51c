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
    /// A transfer moved too few bytes while holding a slot; an upload's
    /// staged bytes stay for a resume.
    #[error("too slow: {0}")]
    TooSlow(String),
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
            Error::TooSlow(why) => Status::aborted(why),
            Error::ShuttingDown => Status::unavailable("server shutting down"),
            Error::Database(error) => match StorageFault::of(&error) {
                // The operator must act (free space, remount): said plainly
                // on both sides, and the call may be retried once they did.
                Some(fault) => {
                    tracing::error!(%error, fault = fault.as_str(), "database cannot be written");
                    fault.status()
                }
                None => {
                    tracing::error!(%error, "database error");
                    Status::internal("internal error")
                }
            },
            Error::Internal(error) => {
                tracing::error!(%error, "internal error");
                Status::internal("internal error")
            }
        }
    }
}

/// Why the database refused a write for reasons outside the request: the
/// disk (or the configured `max_db_bytes`) is full, or the database or its
/// volume is read-only. SQLite rolls the transaction back, so nothing
/// partial is left; the call can be retried once the operator fixed it.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum StorageFault {
    /// `SQLITE_FULL`: no room for the pages the write needs.
    Full,
    /// `SQLITE_READONLY`: the database, its journal or its volume cannot be
    /// written.
    ReadOnly,
}

/// SQLite primary result codes (the low byte of an extended code).
const SQLITE_READONLY: i32 = 8;
const SQLITE_FULL: i32 = 13;

impl StorageFault {
    /// The fault behind a database error, if it is one.
    pub fn of(error: &sqlx::Error) -> Option<Self> {
        let sqlx::Error::Database(db) = error else {
            return None;
        };
        let code: i32 = db.code()?.parse().ok()?;
        match code & 0xff {
            SQLITE_FULL => Some(Self::Full),
            SQLITE_READONLY => Some(Self::ReadOnly),
            _ => None,
        }
    }

    /// Short name for logs.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Full => "storage full",
            Self::ReadOnly => "read-only",
        }
    }

    /// What a peer is told: RESOURCE_EXHAUSTED for a full store (like any
    /// other exhausted quota), UNAVAILABLE for a read-only one (the server
    /// cannot take writes until it is fixed).
    pub fn status(self) -> Status {
        match self {
            Self::Full => Status::resource_exhausted(
                "server storage is full: nothing was stored; try again once the operator freed space",
            ),
            Self::ReadOnly => Status::unavailable(
                "server database is read-only: nothing was stored; try again once the operator made it writable",
            ),
        }
    }
}
