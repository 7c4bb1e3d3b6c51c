//! The words every layer of the server shares: who a robot is, how a round
//! runs ([`RoundConfig`]), its stages, the kinds of robot work and the states
//! a work item goes through.
//!
//! They are plain enums stored as their SQL values (the integer of a stage or
//! kind is its `parl.v1` number, so rows written before these types existed
//! read back unchanged). Proto ↔ domain conversion lives at the API edge
//! (`api::convert`), never here.

mod durability;
mod round_config;

pub use durability::Durability;
pub use round_config::{LabelWeighting, MAX_ROUND_PIXELS, RoundConfig};

/// An authenticated robot.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash)]
pub struct RobotId(pub i64);

/// A round's stage (design "A round", steps 1–9); stored as its
/// `parl.v1.RoundStage` number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash, sqlx::Type)]
#[repr(i32)]
pub enum Stage {
    /// Robots join.
    Open = 1,
    /// Federated generator training.
    GeneratorTraining = 2,
    /// Robots upload heads, discriminators, maps, stats.
    Uploads = 3,
    /// Cloud: Where/What insertion, style painting, quality filter.
    Augmenting = 4,
    /// Robots label generated images.
    Labelling = 5,
    /// Cloud trains the assisted policy.
    PolicyTraining = 6,
    /// Robots fine-tune, evaluate, report.
    FineTuning = 7,
    /// Done.
    Closed = 8,
    /// Abandoned.
    Failed = 9,
}

impl Stage {
    /// Every stage, in order.
    pub const ALL: [Self; 9] = [
        Self::Open,
        Self::GeneratorTraining,
        Self::Uploads,
        Self::Augmenting,
        Self::Labelling,
        Self::PolicyTraining,
        Self::FineTuning,
        Self::Closed,
        Self::Failed,
    ];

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

    /// From the stored integer; `None` for a number no stage has.
    pub fn from_db(value: i32) -> Option<Self> {
        Self::ALL.into_iter().find(|s| s.to_db() == value)
    }

    /// The stored integer.
    pub fn to_db(self) -> i32 {
        self as i32
    }

    /// The stage's name as the contract spells it (log lines, reasons).
    pub fn name(self) -> &'static str {
        match self {
            Self::Open => "ROUND_STAGE_OPEN",
            Self::GeneratorTraining => "ROUND_STAGE_GENERATOR_TRAINING",
            Self::Uploads => "ROUND_STAGE_UPLOADS",
            Self::Augmenting => "ROUND_STAGE_AUGMENTING",
            Self::Labelling => "ROUND_STAGE_LABELLING",
            Self::PolicyTraining => "ROUND_STAGE_POLICY_TRAINING",
            Self::FineTuning => "ROUND_STAGE_FINE_TUNING",
            Self::Closed => "ROUND_STAGE_CLOSED",
            Self::Failed => "ROUND_STAGE_FAILED",
        }
    }
}

/// What a robot is asked to do; stored as its `parl.v1.WorkKind` number.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, sqlx::Type)]
#[repr(i32)]
pub enum WorkKind {
    /// One federated generator sub-round.
    TrainGenerator = 1,
    /// Head, discriminator, maps and statistics.
    UploadArtifacts = 2,
    /// Steering labels for one painted image set.
    Label = 3,
    /// Fine-tune the assisted policy, evaluate, report.
    FineTune = 4,
}

impl WorkKind {
    /// The stage whose robots do work of this kind.
    pub fn stage(self) -> Stage {
        match self {
            Self::TrainGenerator => Stage::GeneratorTraining,
            Self::UploadArtifacts => Stage::Uploads,
            Self::Label => Stage::Labelling,
            Self::FineTune => Stage::FineTuning,
        }
    }

    /// The kind's name as the contract spells it (log lines, reasons).
    pub fn name(self) -> &'static str {
        match self {
            Self::TrainGenerator => "WORK_KIND_TRAIN_GENERATOR",
            Self::UploadArtifacts => "WORK_KIND_UPLOAD_ARTIFACTS",
            Self::Label => "WORK_KIND_LABEL",
            Self::FineTune => "WORK_KIND_FINE_TUNE",
        }
    }
}

/// Where a work item is in its life; stored as lowercase text.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, sqlx::Type)]
#[sqlx(rename_all = "lowercase")]
pub enum WorkState {
    /// Queued, offered to its robot (or any participant).
    Pending,
    /// Held by a robot until its lease ends.
    Leased,
    /// Answered.
    Done,
    /// Given up: permanently failed, out of attempts or overdue.
    Failed,
}

impl WorkState {
    /// The stored text.
    pub fn as_str(self) -> &'static str {
        match self {
            Self::Pending => "pending",
            Self::Leased => "leased",
            Self::Done => "done",
            Self::Failed => "failed",
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stored_numbers_are_the_contract_numbers() {
        use parl_proto::v1 as pb;
        for stage in Stage::ALL {
            let proto = pb::RoundStage::try_from(stage.to_db()).expect("a proto stage");
            assert_eq!(proto.as_str_name(), stage.name());
            assert_eq!(Stage::from_db(stage.to_db()), Some(stage));
        }
        assert_eq!(Stage::from_db(0), None);
        for kind in [
            WorkKind::TrainGenerator,
            WorkKind::UploadArtifacts,
            WorkKind::Label,
            WorkKind::FineTune,
        ] {
            let proto = pb::WorkKind::try_from(kind as i32).expect("a proto kind");
            assert_eq!(proto.as_str_name(), kind.name());
        }
    }
}
