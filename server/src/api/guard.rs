//! Per-robot isolation checks shared by the robot handlers, and the stream
//! wrapper that ends a revoked robot's streams.

use std::future::Future;
use std::pin::Pin;
use std::task::{Context, Poll};

use futures::Stream;
use tonic::Status;

use crate::auth::RobotId;
use crate::error::{Error, Result};
use crate::round::{self, RoundView, Stage};
use crate::sessions::StreamClaim;
use crate::state::ServerState;

/// Refuses a robot acting in a round it did not join: NOT_FOUND for an
/// unknown round, PERMISSION_DENIED for one it is not a participant of.
/// `round_id` 0 (no round) passes.
pub async fn require_participant(state: &ServerState, robot: RobotId, round_id: i64) -> Result<()> {
    if round_id == 0 {
        return Ok(());
    }
    if state.store.is_participant(round_id, robot).await? {
        return Ok(());
    }
    if state.store.get_round(round_id).await?.is_none() {
        return Err(Error::NotFound(format!("round {round_id}")));
    }
    Err(Error::PermissionDenied(format!(
        "robot {} has not joined round {round_id}",
        robot.0
    )))
}

/// A round as a robot may read it (itself its only participant, see
/// [`round::round_view_for`]): one it joined, or an OPEN one (so it can
/// decide to join); other rounds are PERMISSION_DENIED.
pub async fn readable_round(
    state: &ServerState,
    robot: RobotId,
    round_id: i64,
) -> Result<RoundView> {
    let view = round::round_view_for(state, round_id, robot).await?;
    if view.stage == Stage::Open || view.participants.contains(&robot.0) {
        Ok(view)
    } else {
        Err(Error::PermissionDenied(format!(
            "robot {} has not joined round {round_id}",
            robot.0
        )))
    }
}

/// Refuses free text longer than `max` bytes before it reaches the database.
pub fn bounded_text(text: &str, what: &str, max: usize) -> Result<()> {
    if text.len() > max {
        return Err(Error::InvalidArgument(format!(
            "{what} of {} bytes exceeds {max} bytes",
            text.len()
        )));
    }
    Ok(())
}

/// A stream that holds one of its robot's stream slots and ends with
/// UNAUTHENTICATED as soon as the robot is revoked.
pub struct UntilRevoked<S> {
    inner: S,
    revoked: Pin<Box<dyn Future<Output = ()> + Send>>,
    done: bool,
}

impl<S> std::fmt::Debug for UntilRevoked<S> {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("UntilRevoked")
            .field("done", &self.done)
            .finish_non_exhaustive()
    }
}

impl<S> UntilRevoked<S> {
    /// Wraps `inner`; `claim` is released when the stream is dropped or the
    /// robot revoked.
    pub fn new(inner: S, mut claim: StreamClaim) -> Self {
        Self {
            inner,
            revoked: Box::pin(async move { claim.revoked().await }),
            done: false,
        }
    }
}

impl<S, T> Stream for UntilRevoked<S>
where
    S: Stream<Item = Result<T, Status>> + Unpin,
{
    type Item = Result<T, Status>;

    fn poll_next(mut self: Pin<&mut Self>, cx: &mut Context<'_>) -> Poll<Option<Self::Item>> {
        if self.done {
            return Poll::Ready(None);
        }
        if self.revoked.as_mut().poll(cx).is_ready() {
            self.done = true;
            return Poll::Ready(Some(Err(Status::unauthenticated("token revoked"))));
        }
        Pin::new(&mut self.inner).poll_next(cx)
    }
}
