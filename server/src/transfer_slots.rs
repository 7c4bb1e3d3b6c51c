//! Transfers moving bytes at once, server-wide.
//!
//! Every stream that moves bytes holds some in the server: the message being
//! decoded or encoded, a queued download chunk, the upload waiting for the
//! writer, so without a limit the RSS grows with the number of robots. With
//! slots, a transfer past the limit waits before it reads or sends anything,
//! holding only its flow-control window, while the transfers that hold slots
//! keep the cores busy (measurements: docs/perf-transfers.md).
//!
//! A robot that stops moving bytes (stalled, suspended, on a dead link the
//! keepalive has not noticed yet) must not keep the slot from others: after
//! `idle` without progress its slot goes back, and it queues again once it
//! moves.

use std::future::Future;
use std::sync::Arc;
use std::time::Duration;

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// A server-wide pool of slots for one direction (uploads or downloads).
#[derive(Debug, Clone)]
pub struct TransferSlots {
    free: Arc<Semaphore>,
    idle: Duration,
}

impl TransferSlots {
    /// `slots` transfers at once (at least one); a holder that makes no
    /// progress for `idle` gives its slot back.
    pub fn new(slots: usize, idle: Duration) -> Self {
        Self {
            free: Arc::new(Semaphore::new(slots.max(1))),
            idle,
        }
    }

    /// A transfer's claim on the pool, holding no slot yet.
    pub fn claim(&self) -> SlotClaim {
        SlotClaim {
            slots: self.clone(),
            held: None,
        }
    }
}

/// One transfer's slot, taken when it next moves bytes and given back when
/// it idles or ends.
#[derive(Debug)]
pub struct SlotClaim {
    slots: TransferSlots,
    held: Option<OwnedSemaphorePermit>,
}

impl SlotClaim {
    /// Takes a slot (waiting for one, in arrival order) and then waits for
    /// `progress`: the next upload message, room for the next download
    /// chunk. If that takes longer than the pool's idle time, the slot goes
    /// back and `progress` is awaited without one; the next call takes a
    /// slot again.
    pub async fn hold_while<F: Future>(&mut self, progress: F) -> F::Output {
        if self.held.is_none() {
            // The semaphore is never closed.
            self.held = Arc::clone(&self.slots.free).acquire_owned().await.ok();
        }
        let mut progress = std::pin::pin!(progress);
        match tokio::time::timeout(self.slots.idle, progress.as_mut()).await {
            Ok(output) => output,
            Err(_) => {
                self.held = None;
                progress.await
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[tokio::test]
    async fn a_transfer_waits_for_a_slot_and_an_idle_one_gives_it_back() {
        let slots = TransferSlots::new(1, Duration::from_millis(50));
        let mut first = slots.claim();
        let mut second = slots.claim();
        // The first takes the slot and moves.
        assert_eq!(first.hold_while(async { 1 }).await, 1);
        // The second waits: the first still holds the slot between moves.
        let waiting =
            tokio::time::timeout(Duration::from_millis(30), second.hold_while(async { 2 }));
        assert!(waiting.await.is_err());
        // The first stalls past the idle time: its slot goes to the second.
        let (stalled, moved) = tokio::join!(
            first.hold_while(tokio::time::sleep(Duration::from_millis(200))),
            second.hold_while(async { 2 })
        );
        assert_eq!((stalled, moved), ((), 2));
        // Ending a transfer frees its slot.
        drop(second);
        assert_eq!(
            tokio::time::timeout(Duration::from_secs(5), first.hold_while(async { 3 }))
                .await
                .expect("a free slot"),
            3
        );
    }
}
