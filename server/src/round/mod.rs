//! Rounds: the persisted state machine of the design's "A round" (steps 1–9)
//! and the robot work each stage queues.
//!
//! The machine is linear — OPEN → GENERATOR_TRAINING → UPLOADS → AUGMENTING →
//! LABELLING → POLICY_TRAINING → FINE_TUNING → CLOSED — and any non-terminal
//! stage may go to FAILED. A transition is one conditional UPDATE plus a
//! history row in one transaction, so two coordinators (or replicas) never
//! both move a round, and a restarted server resumes where the row says.

mod stage;
mod work;

pub use stage::{Stage, check_transition};
pub use work::{RoundConfig, generator_params, stage_work};
mod leases;
mod lifecycle;

pub use leases::{
    LeasedWork, complete_work, create_work_item, fail_work, lease_work, submit_labels,
};
pub use lifecycle::{
    RoundView, advance_round, advance_round_with_work, join_round, round_view, start_round,
};
