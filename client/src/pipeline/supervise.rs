//! Keeping a robot in its round through server restarts and network drops.
//!
//! The work loop resumes from its progress file and the server's leases, so
//! the simplest correct recovery from a lost server is the one a supervisor
//! (systemd, Kubernetes) would do: run the robot again. [`run_robot_supervised`]
//! does that in-process: when a run ends with an error a retry can cure (the
//! server unreachable or gone mid-call), it waits with a growing back-off and
//! runs again on the same connection (tonic reconnects lazily); any other
//! error ends it.

use std::time::{Duration, Instant};

use tonic::Code;

use super::data::RobotData;
use super::{PipelineConfig, PipelineError, RobotOutcome, run_robot};
use crate::connection::Connection;
use crate::transfer::TransferError;

/// How long and how often to retry.
#[derive(Debug, Clone, Copy)]
pub struct RetryPolicy {
    /// First wait after a failed run.
    pub first_wait: Duration,
    /// Longest wait between runs.
    pub max_wait: Duration,
    /// Give up when the server has been unreachable this long in a row.
    pub give_up_after: Duration,
}

impl Default for RetryPolicy {
    fn default() -> Self {
        Self {
            first_wait: Duration::from_millis(200),
            max_wait: Duration::from_secs(5),
            give_up_after: Duration::from_secs(300),
        }
    }
}

/// Whether a status means "the server is not there right now".
fn transient_status(s: &tonic::Status) -> bool {
    matches!(
        s.code(),
        Code::Unavailable | Code::Cancelled | Code::Aborted | Code::DeadlineExceeded
    ) || (s.code() == Code::Unknown && s.message().contains("transport"))
}

impl PipelineError {
    /// Whether running the robot again may succeed: the server was
    /// unreachable or went away mid-call.
    pub fn is_transient(&self) -> bool {
        match self {
            Self::Server(s) | Self::Transfer(TransferError::Server(s)) => transient_status(s),
            _ => false,
        }
    }
}

/// Runs the robot's part of the round until it ends, running it again after
/// transient failures (see the module doc). `load` reads the robot's data
/// for each run.
pub async fn run_robot_supervised(
    conn: &Connection,
    name: &str,
    load: impl Fn() -> Result<RobotData, PipelineError>,
    cfg: &PipelineConfig,
    retry: RetryPolicy,
) -> Result<RobotOutcome, PipelineError> {
    let mut wait = retry.first_wait;
    let mut failing_since: Option<Instant> = None;
    loop {
        let err = match run_robot(conn, name, load()?, cfg).await {
            Ok(outcome) => return Ok(outcome),
            Err(e) if e.is_transient() => e,
            Err(e) => return Err(e),
        };
        let since = *failing_since.get_or_insert_with(Instant::now);
        if since.elapsed() >= retry.give_up_after {
            tracing::error!(robot = name, error = %err, "server unreachable too long; giving up");
            return Err(err);
        }
        tracing::warn!(robot = name, error = %err, wait_ms = wait.as_millis() as u64, "lost the server; running again from the progress file");
        tokio::time::sleep(wait).await;
        wait = (wait * 2).min(retry.max_wait);
        // A run that got as far as the server again resets the clock: only
        // an unbroken outage counts towards giving up.
        if conn
            .robot()
            .who_am_i(parl_proto::v1::WhoAmIRequest {})
            .await
            .is_ok()
        {
            failing_since = None;
            wait = retry.first_wait;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn only_an_absent_server_is_worth_another_run() {
        assert!(
            PipelineError::Server(tonic::Status::unavailable("connection refused")).is_transient()
        );
        assert!(
            PipelineError::Transfer(TransferError::Server(tonic::Status::unknown(
                "transport error"
            )))
            .is_transient()
        );
        assert!(!PipelineError::Server(tonic::Status::invalid_argument("bad")).is_transient());
        assert!(!PipelineError::Server(tonic::Status::permission_denied("no")).is_transient());
    }
}
