//! What tests assert about a round.

use parl_proto::v1::{self as pb, RoundStage};

/// Asserts the round ended CLOSED; a failed round's reason is the message.
#[track_caller]
pub fn assert_closed(round: &pb::Round) {
    assert_eq!(
        round.stage,
        RoundStage::Closed as i32,
        "{}",
        round.failure_reason
    );
}
