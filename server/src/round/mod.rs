//! The round wing: the persisted state machine of the design's "A round"
//! (steps 1–9), the policy that hands out its work, and the cloud's steps.
//!
//! The machine is linear — OPEN → GENERATOR_TRAINING → UPLOADS → AUGMENTING →
//! LABELLING → POLICY_TRAINING → FINE_TUNING → CLOSED — and any non-terminal
//! stage may go to FAILED. A transition is one conditional UPDATE plus a
//! history row in one transaction, so two coordinators (or replicas) never
//! both move a round, and a restarted server resumes where the row says.
//!
//! The parts, after Flower's split (docs/architecture.md):
//!
//! * [`coordinator`] owns the loop: it watches every live round, runs the
//!   step its stage needs, and moves it on; an operator's move goes through
//!   it too ([`advance_round`]);
//! * [`strategy`] is pure policy: which robot gets which work;
//! * [`aggregate`] is pure maths: robust label aggregation, weighted by
//!   [`experience`], each robot's frames of a map's task type;
//! * [`steps`] are the cloud's steps (encoder FedAvg, Where/What, painting
//!   and filter, label set, assisted policy), each idempotent;
//! * [`lifecycle`] and [`leases`] persist the machine: rounds started,
//!   joined and moved, work leased and answered;
//! * [`stage`] and [`quality`] are its vocabulary: the one transition rule
//!   and the quality filter's verdicts; a round's config and the stage, work
//!   kind and state enums are the whole server's ([`crate::domain`]).

pub mod aggregate;
pub mod coordinator;
pub mod experience;
mod leases;
mod lifecycle;
pub mod quality;
pub mod stage;
pub mod steps;
pub mod strategy;

pub use crate::domain::{MAX_ROUND_PIXELS, RoundConfig};
pub use coordinator::{advance_round, spawn_coordinator};
pub use leases::{
    LeasedWork, complete_work, create_work_item, fail_work, lease_work, submit_labels,
};
pub use lifecycle::{
    RoundView, advance_round_with_work, join_round, round_view, round_view_for, start_round,
};
pub use stage::{Stage, check_transition};
pub use strategy::{generator_params, stage_work};
