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

use std::collections::HashMap;
use std::future::Future;
use std::sync::{Arc, Mutex};
use std::time::{Duration, Instant};

use tokio::sync::{OwnedSemaphorePermit, Semaphore};

/// The rules of one pool.
#[derive(Debug, Clone, Copy)]
pub struct SlotRules {
    /// Transfers moving bytes at once (at least one).
    pub slots: usize,
    /// A holder that makes no progress this long gives its slot back.
    pub idle: Duration,
    /// Slots one robot may hold at once (at least one); the cloud's own
    /// transfers are not limited.
    pub per_robot: usize,
    /// Bytes per second a holder must move, averaged over `rate_window` of
    /// holding its slot; 0: no minimum.
    pub min_bytes_per_s: u64,
    /// How long a holder is watched before its rate is judged.
    pub rate_window: Duration,
}

/// A transfer that held a slot for a whole window and moved less than the
/// pool's minimum rate.
#[derive(Debug, Clone, thiserror::Error)]
#[error(
    "moved {moved} bytes in {:.1} s holding a transfer slot, below the minimum of \
     {min_bytes_per_s} bytes/s (limits.min_transfer_bytes_per_s)",
    held.as_secs_f64()
)]
pub struct TooSlow {
    /// Bytes moved in the window.
    pub moved: u64,
    /// How long the slot was held.
    pub held: Duration,
    /// The pool's minimum.
    pub min_bytes_per_s: u64,
}

/// A server-wide pool of slots for one direction (uploads or downloads).
#[derive(Debug, Clone)]
pub struct TransferSlots {
    free: Arc<Semaphore>,
    rules: SlotRules,
    /// Each robot's own share, present while it has a claim.
    robots: Arc<Mutex<HashMap<i64, Arc<Semaphore>>>>,
}

impl TransferSlots {
    /// A pool under `rules`.
    pub fn new(rules: SlotRules) -> Self {
        Self {
            free: Arc::new(Semaphore::new(rules.slots.max(1))),
            rules,
            robots: Arc::default(),
        }
    }

    /// A transfer's claim on the pool, holding no slot yet: `robot` is the
    /// robot's id, `None` for the cloud's own transfers.
    pub fn claim(&self, robot: Option<i64>) -> SlotClaim {
        let share = robot.map(|id| {
            let mut robots = self.robots.lock().unwrap_or_else(|e| e.into_inner());
            let share = robots
                .entry(id)
                .or_insert_with(|| Arc::new(Semaphore::new(self.rules.per_robot.max(1))));
            (id, Arc::clone(share))
        });
        SlotClaim {
            slots: self.clone(),
            share,
            held: None,
        }
    }
}

/// One transfer's slot, taken when it next moves bytes and given back when
/// it idles or ends.
#[derive(Debug)]
pub struct SlotClaim {
    slots: TransferSlots,
    share: Option<(i64, Arc<Semaphore>)>,
    held: Option<Held>,
}

/// A slot held, and what moved since it was taken (or since the last
/// window was judged).
#[derive(Debug)]
struct Held {
    _slot: OwnedSemaphorePermit,
    _share: Option<OwnedSemaphorePermit>,
    since: Instant,
    moved: u64,
}

impl SlotClaim {
    /// Takes a slot if none is held: the robot's share first (so its extra
    /// streams wait behind each other, not in the pool's queue), then one of
    /// the pool's, in arrival order.
    pub async fn take(&mut self) {
        if self.held.is_some() {
            return;
        }
        // The semaphores are never closed, so acquiring only waits.
        let share = match &self.share {
            Some((_, share)) => Arc::clone(share).acquire_owned().await.ok(),
            None => None,
        };
        let slot = Arc::clone(&self.slots.free).acquire_owned().await;
        self.held = slot.ok().map(|slot| Held {
            _slot: slot,
            _share: share,
            since: Instant::now(),
            moved: 0,
        });
    }

    /// Takes a slot (see [`Self::take`]) and then waits for `progress`: the
    /// next upload message, room for the next download chunk. If that takes
    /// longer than the pool's idle time, the slot goes back and `progress`
    /// is awaited without one; the next call takes a slot again.
    pub async fn hold_while<F: Future>(&mut self, progress: F) -> F::Output {
        self.take().await;
        let mut progress = std::pin::pin!(progress);
        match tokio::time::timeout(self.slots.rules.idle, progress.as_mut()).await {
            Ok(output) => output,
            Err(_) => {
                self.held = None;
                progress.await
            }
        }
    }

    /// Counts `bytes` moved while holding the slot; once a whole rate window
    /// has passed, judges the window: too few bytes is [`TooSlow`] (the
    /// caller ends the transfer), enough starts the next window.
    pub fn moved(&mut self, bytes: usize) -> Result<(), TooSlow> {
        let rules = self.slots.rules;
        let Some(held) = &mut self.held else {
            return Ok(());
        };
        held.moved = held.moved.saturating_add(bytes as u64);
        let elapsed = held.since.elapsed();
        if rules.min_bytes_per_s == 0 || elapsed < rules.rate_window {
            return Ok(());
        }
        if (held.moved as f64) < rules.min_bytes_per_s as f64 * elapsed.as_secs_f64() {
            return Err(TooSlow {
                moved: held.moved,
                held: elapsed,
                min_bytes_per_s: rules.min_bytes_per_s,
            });
        }
        held.since = Instant::now();
        held.moved = 0;
        Ok(())
    }
}

impl Drop for SlotClaim {
    fn drop(&mut self) {
        self.held = None;
        if let Some((id, share)) = self.share.take() {
            let mut robots = self.slots.robots.lock().unwrap_or_else(|e| e.into_inner());
            // The map's and this claim's: no other claim of the robot is left.
            if Arc::strong_count(&share) == 2 {
                robots.remove(&id);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn rules(slots: usize, idle_ms: u64) -> SlotRules {
        SlotRules {
            slots,
            idle: Duration::from_millis(idle_ms),
            per_robot: slots,
            min_bytes_per_s: 0,
            rate_window: Duration::from_secs(1),
        }
    }

    #[tokio::test]
    async fn a_transfer_waits_for_a_slot_and_an_idle_one_gives_it_back() {
        let slots = TransferSlots::new(rules(1, 50));
        let mut first = slots.claim(Some(1));
        let mut second = slots.claim(Some(2));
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

    #[tokio::test]
    async fn a_robot_holds_at_most_its_share_and_the_cloud_is_not_limited() {
        let slots = TransferSlots::new(SlotRules {
            per_robot: 2,
            ..rules(4, 10_000)
        });
        let mut mine: Vec<_> = (0..3).map(|_| slots.claim(Some(7))).collect();
        for claim in &mut mine[..2] {
            claim.take().await;
        }
        let third = tokio::time::timeout(Duration::from_millis(30), mine[2].take());
        assert!(third.await.is_err(), "a third slot for one robot");
        // Another robot and the cloud still get the pool's other two.
        let mut other = slots.claim(Some(8));
        let mut cloud = slots.claim(None);
        for claim in [&mut other, &mut cloud] {
            tokio::time::timeout(Duration::from_secs(5), claim.take())
                .await
                .expect("a slot");
        }
        // The robot's share is forgotten once it has no claim left.
        drop(mine);
        assert!(!slots.robots.lock().expect("lock").contains_key(&7));
        assert!(slots.robots.lock().expect("lock").contains_key(&8));
    }

    #[tokio::test]
    async fn a_holder_below_the_minimum_rate_is_too_slow_after_a_window() {
        let slots = TransferSlots::new(SlotRules {
            min_bytes_per_s: 1000,
            rate_window: Duration::from_millis(100),
            ..rules(1, 10_000)
        });
        let mut fast = slots.claim(Some(1));
        fast.take().await;
        fast.moved(10).expect("inside the first window");
        tokio::time::sleep(Duration::from_millis(120)).await;
        // 1,010 bytes in about 0.12 s: over 1,000 bytes/s; the next window starts.
        fast.moved(1000).expect("fast enough");
        tokio::time::sleep(Duration::from_millis(120)).await;
        let slow = fast.moved(1).expect_err("1 byte in a window");
        assert_eq!(slow.moved, 1);
        assert!(
            slow.to_string().contains("min_transfer_bytes_per_s"),
            "{slow}"
        );
    }
}
