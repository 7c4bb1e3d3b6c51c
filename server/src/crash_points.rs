//! Named points inside the store's transactions where a test makes the
//! server die at once: `PARL_TEST_CRASH_AT=<point>` in its environment. The
//! process aborts with the transaction written but not committed, as an OOM
//! kill or a power cut would leave it: no unwinding, no cleanup, no last
//! writes. The fault tests restart the server on the same database and check
//! that nothing was lost or stored twice (`server/tests/faults.rs`).
//!
//! Unset, as everywhere but in those tests, a point costs one look at a
//! value read once per process.

use std::sync::OnceLock;

/// The environment variable that arms a point.
pub const ENV: &str = "PARL_TEST_CRASH_AT";

/// Where the server can be made to die.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum CrashPoint {
    /// A run of upload chunks is written, its transaction not committed.
    ChunkStaging,
    /// An upload's blob and reference are written, not committed.
    UploadCommit,
    /// A round's new stage, history row and work items are written, not
    /// committed.
    RoundTransition,
}

impl CrashPoint {
    /// The name `PARL_TEST_CRASH_AT` takes.
    pub fn name(self) -> &'static str {
        match self {
            Self::ChunkStaging => "chunk_staging",
            Self::UploadCommit => "upload_commit",
            Self::RoundTransition => "round_transition",
        }
    }
}

/// Aborts the process if `point` is the armed one.
pub fn reached(point: CrashPoint) {
    static ARMED: OnceLock<Option<String>> = OnceLock::new();
    let armed = ARMED.get_or_init(|| std::env::var(ENV).ok());
    if armed.as_deref() == Some(point.name()) {
        eprintln!("{ENV}={}: aborting inside the transaction", point.name());
        std::process::abort();
    }
}
