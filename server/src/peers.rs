//! Per-peer rate limits on what a caller without credentials can make the
//! server do: `Register` checks a key on every attempt, and a right key
//! writes a robot.

use std::net::{IpAddr, Ipv4Addr, SocketAddr};
use std::num::NonZeroU32;
use std::sync::Arc;

use governor::{DefaultKeyedRateLimiter, Quota, RateLimiter};

use crate::error::{Error, Result};

/// Peers remembered before those whose budget has refilled are forgotten:
/// bounds the limiter's memory under calls from many addresses.
const REMEMBERED_PEERS: usize = 10_000;

/// `Register` calls admitted per peer address: `per_minute` at once, then
/// one every 60 / `per_minute` seconds (a token bucket, `governor`).
#[derive(Clone)]
pub struct RegisterLimit {
    per_minute: u32,
    limiter: Option<Arc<DefaultKeyedRateLimiter<IpAddr>>>,
}

impl std::fmt::Debug for RegisterLimit {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("RegisterLimit")
            .field("per_minute", &self.per_minute)
            .finish_non_exhaustive()
    }
}

impl RegisterLimit {
    /// `per_minute` 0: unlimited.
    pub fn new(per_minute: u32) -> Self {
        let limiter =
            NonZeroU32::new(per_minute).map(|n| Arc::new(RateLimiter::keyed(Quota::per_minute(n))));
        Self {
            per_minute,
            limiter,
        }
    }

    /// Admits one `Register` from `peer`, or refuses it (RESOURCE_EXHAUSTED).
    /// Callers over a transport without addresses share one budget.
    pub fn admit(&self, peer: Option<SocketAddr>) -> Result<()> {
        let Some(limiter) = &self.limiter else {
            return Ok(());
        };
        let ip = peer.map_or(IpAddr::V4(Ipv4Addr::UNSPECIFIED), |a| a.ip());
        if limiter.len() > REMEMBERED_PEERS {
            limiter.retain_recent();
        }
        limiter.check_key(&ip).map_err(|_| {
            Error::LimitExceeded(format!(
                "more than {} Register calls a minute from {ip}",
                self.per_minute
            ))
        })
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn each_peer_has_its_own_budget() {
        let limit = RegisterLimit::new(2);
        let a: SocketAddr = "10.0.0.1:5000".parse().expect("addr");
        let b: SocketAddr = "10.0.0.2:5000".parse().expect("addr");
        assert!(limit.admit(Some(a)).is_ok());
        // Another port of the same host shares the budget.
        assert!(
            limit
                .admit(Some("10.0.0.1:6000".parse().expect("addr")))
                .is_ok()
        );
        let err = limit.admit(Some(a)).expect_err("third call");
        assert!(
            err.to_string()
                .contains("more than 2 Register calls a minute from 10.0.0.1")
        );
        assert!(limit.admit(Some(b)).is_ok(), "another peer is not affected");
        assert!(limit.admit(None).is_ok());
        let unlimited = RegisterLimit::new(0);
        assert!((0..100).all(|_| unlimited.admit(Some(a)).is_ok()));
    }
}
