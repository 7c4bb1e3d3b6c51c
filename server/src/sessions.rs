//! Open streams per robot: the per-robot stream limit, and ending a revoked
//! robot's streams at once.
//!
//! Every call authenticates against the database, so a revoked token fails
//! on its next call by itself. Streams outlive the call that opened them,
//! though: each one holds a [`StreamClaim`] that wakes when its robot is
//! revoked, and the stream then ends with UNAUTHENTICATED.

use std::collections::{HashMap, HashSet};
use std::sync::{Arc, Mutex};

use tokio::sync::watch;

use crate::domain::RobotId;
use crate::error::{Error, Result};

#[derive(Debug)]
struct RobotStreams {
    open: usize,
    revoked: watch::Sender<bool>,
}

#[derive(Debug, Default)]
struct Registry {
    robots: HashMap<i64, RobotStreams>,
    /// Robots revoked while this process runs: a call authenticated just
    /// before the revocation cannot open a stream after it.
    revoked: HashSet<i64>,
}

/// The registry of open robot streams; cheap to clone.
#[derive(Debug, Clone)]
pub struct Sessions {
    limit: usize,
    registry: Arc<Mutex<Registry>>,
}

impl Sessions {
    /// A registry allowing `limit` open streams per robot.
    pub fn new(limit: usize) -> Self {
        Self {
            limit,
            registry: Arc::new(Mutex::new(Registry::default())),
        }
    }

    fn lock(&self) -> Result<std::sync::MutexGuard<'_, Registry>> {
        self.registry
            .lock()
            .map_err(|_| Error::Internal("stream registry poisoned".into()))
    }

    /// Claims one of the robot's stream slots for the life of the claim.
    /// RESOURCE_EXHAUSTED past the limit; UNAUTHENTICATED once revoked.
    pub fn claim(&self, robot: RobotId) -> Result<StreamClaim> {
        let mut registry = self.lock()?;
        if registry.revoked.contains(&robot.0) {
            return Err(Error::Unauthenticated("token revoked"));
        }
        let entry = registry
            .robots
            .entry(robot.0)
            .or_insert_with(|| RobotStreams {
                open: 0,
                revoked: watch::channel(false).0,
            });
        if entry.open >= self.limit {
            return Err(Error::LimitExceeded(format!(
                "robot {} already holds {} open streams (limit {})",
                robot.0, entry.open, self.limit
            )));
        }
        entry.open += 1;
        Ok(StreamClaim {
            robot,
            revoked: entry.revoked.subscribe(),
            registry: Arc::clone(&self.registry),
        })
    }

    /// Marks the robot revoked and wakes its open streams; returns how many
    /// were open. Call after the revocation is committed to the database.
    pub fn revoke(&self, robot: RobotId) -> Result<usize> {
        let mut registry = self.lock()?;
        registry.revoked.insert(robot.0);
        Ok(registry.robots.get(&robot.0).map_or(0, |entry| {
            entry.revoked.send_replace(true);
            entry.open
        }))
    }

    /// Whether the robot was revoked while this process runs.
    pub fn is_revoked(&self, robot: RobotId) -> bool {
        self.lock().is_ok_and(|r| r.revoked.contains(&robot.0))
    }

    /// Robots holding at least one open stream now.
    pub fn robots_streaming(&self) -> usize {
        self.lock()
            .map_or(0, |r| r.robots.values().filter(|e| e.open > 0).count())
    }

    /// Streams the robot holds open now.
    pub fn open_streams(&self, robot: RobotId) -> usize {
        self.lock()
            .ok()
            .and_then(|r| r.robots.get(&robot.0).map(|e| e.open))
            .unwrap_or(0)
    }
}

/// One open stream of a robot; frees its slot when dropped.
#[derive(Debug)]
pub struct StreamClaim {
    robot: RobotId,
    revoked: watch::Receiver<bool>,
    registry: Arc<Mutex<Registry>>,
}

impl StreamClaim {
    /// Resolves when the robot is revoked (never, otherwise).
    pub async fn revoked(&mut self) {
        if self.revoked.wait_for(|revoked| *revoked).await.is_err() {
            // The sender lives as long as any claim of the robot: unreachable,
            // but waiting forever is the safe reading.
            std::future::pending::<()>().await;
        }
    }

    /// Whether the robot has been revoked.
    pub fn is_revoked(&self) -> bool {
        *self.revoked.borrow()
    }
}

impl Drop for StreamClaim {
    fn drop(&mut self) {
        if let Ok(mut registry) = self.registry.lock()
            && let Some(entry) = registry.robots.get_mut(&self.robot.0)
        {
            entry.open = entry.open.saturating_sub(1);
            if entry.open == 0 {
                registry.robots.remove(&self.robot.0);
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn slots_are_limited_per_robot_and_freed_on_drop() {
        let sessions = Sessions::new(2);
        let a = sessions.claim(RobotId(1)).expect("first");
        let _b = sessions.claim(RobotId(1)).expect("second");
        assert!(matches!(
            sessions.claim(RobotId(1)),
            Err(Error::LimitExceeded(_))
        ));
        let _other = sessions.claim(RobotId(2)).expect("another robot");
        drop(a);
        let _c = sessions.claim(RobotId(1)).expect("slot freed");
        assert_eq!(sessions.open_streams(RobotId(1)), 2);
    }

    #[tokio::test]
    async fn revocation_wakes_open_claims_and_refuses_new_ones() {
        let sessions = Sessions::new(4);
        let mut claim = sessions.claim(RobotId(7)).expect("claim");
        assert!(!claim.is_revoked());
        assert_eq!(sessions.revoke(RobotId(7)).expect("revoke"), 1);
        claim.revoked().await;
        assert!(claim.is_revoked());
        assert!(matches!(
            sessions.claim(RobotId(7)),
            Err(Error::Unauthenticated(_))
        ));
        assert_eq!(sessions.revoke(RobotId(8)).expect("revoke idle"), 0);
    }
}
