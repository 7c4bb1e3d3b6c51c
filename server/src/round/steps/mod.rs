//! The cloud's steps of a round (docs/round.md, "Cloud steps"), which the
//! [coordinator](super::coordinator) runs once the robots' inputs of a stage
//! are complete, one module per step:
//!
//! * [`encoder`] — the seeded initial shared encoder and FedAvg between
//!   generator sub-rounds;
//! * [`semantic`] — Where/What trained on the pooled maps, instances inserted
//!   (AUGMENTED_MAP_SET, WHERE_WHAT);
//! * [`paint`] — every augmented map painted in every robot's style and
//!   scored by that robot's discriminator (GENERATED_IMAGE_SET,
//!   QUALITY_SCORES);
//! * [`policy`] — the label set aggregated ([`super::aggregate`]) and the
//!   assisted policy trained on the labelled painted images;
//! * [`inputs`] — the robots' artifacts read back and bundles decoded;
//! * [`publish`] — cloud-made artifacts validated and stored.
//!
//! Every step first looks for its outputs in the store and recomputes only
//! what is missing; a round moves only after the step's outputs are
//! committed. A server killed at any point therefore restarts in the same
//! stage and finishes it. Seeds derive from the round id, so a recomputation
//! draws the same randomness.

pub mod encoder;
pub mod inputs;
pub mod paint;
pub mod policy;
mod publish;
pub mod semantic;

use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};

pub use publish::publish;

use crate::state::ServerState;

/// Why a cloud step did not finish.
#[derive(Debug, thiserror::Error)]
pub enum CloudError {
    /// The store failed, or the round moved under the step: tried again on
    /// the next tick.
    #[error(transparent)]
    Store(#[from] crate::Error),
    /// A robot's inputs cannot be used (missing output, bad shape, bad
    /// bundle): the round cannot finish and fails with this reason.
    #[error("{0}")]
    Input(String),
    /// A network failed on inputs that passed validation.
    #[error("model: {0}")]
    Model(#[from] parl_dat::Error),
    /// The server is shutting down; the step is redone after the restart.
    #[error("cancelled by shutdown")]
    Cancelled,
    /// The blocking task running the step died (a bug).
    #[error("cloud task: {0}")]
    Task(String),
}

impl From<candle_core::Error> for CloudError {
    fn from(error: candle_core::Error) -> Self {
        Self::Model(parl_dat::Error::Candle(error))
    }
}

impl CloudError {
    /// Whether retrying cannot help, so the round must fail.
    pub fn is_permanent(&self) -> bool {
        match self {
            Self::Input(_) | Self::Model(_) | Self::Task(_) => true,
            Self::Store(error) => matches!(
                error,
                crate::Error::InvalidContent(_) | crate::Error::TooLarge { .. }
            ),
            Self::Cancelled => false,
        }
    }
}

/// Result of cloud steps.
pub type CloudResult<T> = Result<T, CloudError>;

/// Cloud-made artifacts to store together: (kind, content).
pub type Artifacts = Vec<(parl_proto::v1::ArtifactKind, Vec<u8>)>;

/// Set when the server shuts down; long computations poll it between units
/// of work (a batch, an epoch) so shutdown does not wait for a whole step.
#[derive(Debug, Clone, Default)]
pub struct Cancel(Arc<AtomicBool>);

impl Cancel {
    /// A token not yet cancelled.
    pub fn new() -> Self {
        Self::default()
    }

    /// Asks every holder to stop.
    pub fn cancel(&self) {
        self.0.store(true, Ordering::Relaxed);
    }

    /// `Err(Cancelled)` once cancelled.
    pub fn check(&self) -> CloudResult<()> {
        if self.0.load(Ordering::Relaxed) {
            Err(CloudError::Cancelled)
        } else {
            Ok(())
        }
    }
}

/// The seed of one random stream of a round's cloud work (`purpose` names
/// the stream): the same round id always gives the same draws, and streams
/// of different purposes or rounds are unrelated.
pub fn seed(round_id: i64, purpose: &str) -> u64 {
    purpose
        .bytes()
        .chain(round_id.to_le_bytes())
        .fold(0xcbf2_9ce4_8422_2325u64, |h, b| {
            (h ^ u64::from(b)).wrapping_mul(0x0000_0100_0000_01b3)
        })
}

/// Runs CPU-heavy model code off the async threads, its duration recorded
/// as the cloud step `step` (`parl_cloud_step_seconds`).
async fn blocking<T: Send + 'static>(
    state: &ServerState,
    step: &'static str,
    f: impl FnOnce() -> CloudResult<T> + Send + 'static,
) -> CloudResult<T> {
    let started = std::time::Instant::now();
    let result = tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| CloudError::Task(e.to_string()))?;
    state.metrics.cloud_step(step, started.elapsed());
    result
}

/// The networks of a round: its preset at its resolution.
fn model_config(config: &super::RoundConfig) -> CloudResult<parl_dat::Config> {
    Ok(parl_dat::Config::for_round(
        &config.model_preset,
        &config.policy_preset,
        config.image_height as usize,
        config.image_width as usize,
    )?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn seeds_depend_on_round_and_purpose_only() {
        assert_eq!(seed(3, "encoder"), seed(3, "encoder"));
        assert_ne!(seed(3, "encoder"), seed(4, "encoder"));
        assert_ne!(seed(3, "encoder"), seed(3, "policy"));
    }

    #[test]
    fn cancel_is_seen_by_clones() {
        let cancel = Cancel::new();
        let other = cancel.clone();
        assert!(other.check().is_ok());
        cancel.cancel();
        assert!(matches!(other.check(), Err(CloudError::Cancelled)));
    }
}
