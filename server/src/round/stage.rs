//! Round stages and which transitions are legal.

use parl_proto::v1::RoundStage;

use crate::error::{Error, Result};

/// A round's stage (mirrors `parl.v1.RoundStage`).
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord)]
pub enum Stage {
    /// Robots join.
    Open,
    /// Federated generator training.
    GeneratorTraining,
    /// Robots upload heads, discriminators, maps, stats.
    Uploads,
    /// Cloud: Where/What insertion, style painting, quality filter.
    Augmenting,
    /// Robots label generated images.
    Labelling,
    /// Cloud trains the assisted policy.
    PolicyTraining,
    /// Robots fine-tune, evaluate, report.
    FineTuning,
    /// Done.
    Closed,
    /// Abandoned.
    Failed,
}

impl Stage {
    /// The stage that follows in a successful round.
    pub fn next(self) -> Option<Self> {
        Some(match self {
            Self::Open => Self::GeneratorTraining,
            Self::GeneratorTraining => Self::Uploads,
            Self::Uploads => Self::Augmenting,
            Self::Augmenting => Self::Labelling,
            Self::Labelling => Self::PolicyTraining,
            Self::PolicyTraining => Self::FineTuning,
            Self::FineTuning => Self::Closed,
            Self::Closed | Self::Failed => return None,
        })
    }

    /// Whether the round can no longer change.
    pub fn is_terminal(self) -> bool {
        matches!(self, Self::Closed | Self::Failed)
    }

    /// The proto value.
    pub fn to_proto(self) -> RoundStage {
        match self {
            Self::Open => RoundStage::Open,
            Self::GeneratorTraining => RoundStage::GeneratorTraining,
            Self::Uploads => RoundStage::Uploads,
            Self::Augmenting => RoundStage::Augmenting,
            Self::Labelling => RoundStage::Labelling,
            Self::PolicyTraining => RoundStage::PolicyTraining,
            Self::FineTuning => RoundStage::FineTuning,
            Self::Closed => RoundStage::Closed,
            Self::Failed => RoundStage::Failed,
        }
    }

    /// From the proto value; UNSPECIFIED has no stage.
    pub fn from_proto(stage: RoundStage) -> Option<Self> {
        Some(match stage {
            RoundStage::Unspecified => return None,
            RoundStage::Open => Self::Open,
            RoundStage::GeneratorTraining => Self::GeneratorTraining,
            RoundStage::Uploads => Self::Uploads,
            RoundStage::Augmenting => Self::Augmenting,
            RoundStage::Labelling => Self::Labelling,
            RoundStage::PolicyTraining => Self::PolicyTraining,
            RoundStage::FineTuning => Self::FineTuning,
            RoundStage::Closed => Self::Closed,
            RoundStage::Failed => Self::Failed,
        })
    }

    /// From the stored integer (the proto value).
    pub fn from_db(value: i32) -> Option<Self> {
        RoundStage::try_from(value).ok().and_then(Self::from_proto)
    }

    /// The stored integer.
    pub fn to_db(self) -> i32 {
        self.to_proto() as i32
    }
}

/// Ok when `from → to` is legal: the next stage, or FAILED from a
/// non-terminal stage.
pub fn check_transition(from: Stage, to: Stage) -> Result<()> {
    let legal = from.next() == Some(to) || (to == Stage::Failed && !from.is_terminal());
    if legal {
        Ok(())
    } else {
        Err(Error::FailedPrecondition(format!(
            "round cannot go from {} to {}",
            from.to_proto().as_str_name(),
            to.to_proto().as_str_name()
        )))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    const ALL: [Stage; 9] = [
        Stage::Open,
        Stage::GeneratorTraining,
        Stage::Uploads,
        Stage::Augmenting,
        Stage::Labelling,
        Stage::PolicyTraining,
        Stage::FineTuning,
        Stage::Closed,
        Stage::Failed,
    ];

    #[test]
    fn only_forward_by_one_or_to_failed() {
        for (i, &from) in ALL.iter().enumerate() {
            for (j, &to) in ALL.iter().enumerate() {
                let legal = i < 7 && (j == i + 1 || to == Stage::Failed);
                assert_eq!(
                    check_transition(from, to).is_ok(),
                    legal,
                    "{from:?} -> {to:?}"
                );
            }
        }
    }

    #[test]
    fn stored_values_round_trip() {
        for stage in ALL {
            assert_eq!(Stage::from_db(stage.to_db()), Some(stage));
        }
        assert_eq!(Stage::from_db(0), None);
    }
}
