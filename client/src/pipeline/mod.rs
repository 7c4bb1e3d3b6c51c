//! The robot's side of a PARL round (design, "A round"; contract:
//! docs/round.md), through the gRPC contract:
//!
//! 1. join the round and read its config: every network is built from the
//!    round's model preset at its resolution ([`round_model`]);
//! 2. local steps, once per round ([`local`]): train the local IL policy on
//!    the robot's own frames ([`training`]), evaluate it offline per task
//!    type and, for world data, in closed loop ([`evaluation`]), and give
//!    every training frame semantic + instance maps ([`segmentation`]);
//! 3. the work loop ([`work`]): lease the items the server offers and do
//!    them — TRAIN_GENERATOR ([`generator`]), UPLOAD_ARTIFACTS (`work::uploads`,
//!    [`map_bundle`]), LABEL ([`labelling`]), FINE_TUNE (`work::fine_tune`) —
//!    until the round is CLOSED (or FAILED: an error naming the reason).
//!
//! Everything the robot did is kept in a per-round progress file
//! ([`progress`]), so a restarted robot resumes without redoing its local
//! steps and redoes the item it held.

pub mod dagger;
pub mod data;
pub mod evaluation;
pub mod generator;
pub mod labeller;
pub mod labelling;
pub mod local;
pub mod map_bundle;
pub mod predict;
pub mod progress;
pub mod rehearsal;
pub mod segmentation;
pub mod style_filter;
pub mod supervise;
pub mod training;
pub mod work;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::sync::Arc;

use parl_proto::v1::{self as pb, RoundStage};
use serde::{Deserialize, Serialize};
use tonic::Code;

use crate::connection::Connection;
use crate::transfer::TransferError;
use data::{DataError, RobotData};
use evaluation::{ClosedLoopScores, OfflineReport};
use map_bundle::MapBundleError;
use progress::{LabelsDone, Progress, ProgressError, SegmentationDone, SubRoundDone};
use training::{EpochSelection, TrainedPolicy, TrainingConfig};

/// Why the pipeline stopped (or, inside the work loop, why an item failed).
#[derive(Debug, thiserror::Error)]
pub enum PipelineError {
    /// The robot's data.
    #[error("data: {0}")]
    Data(#[from] DataError),
    /// Predicting maps for frames without them.
    #[error("segmentation: {0}")]
    Segmentation(#[from] segmentation::SegmentationError),
    /// Building the map bundle.
    #[error("map bundle: {0}")]
    MapBundle(#[from] MapBundleError),
    /// A model could not be built, trained or loaded.
    #[error("model: {0}")]
    Model(#[from] parl_dat::Error),
    /// A labelling task's images.
    #[error("labelling: {0}")]
    Label(#[from] labelling::LabelError),
    /// A FINE_TUNE item's rehearsal set.
    #[error("rehearsal: {0}")]
    Rehearsal(#[from] rehearsal::RehearsalError),
    /// A transfer.
    #[error("transfer: {0}")]
    Transfer(#[from] TransferError),
    /// A call the server refused.
    #[error("server: {0}")]
    Server(#[from] tonic::Status),
    /// The round cannot be taken part in as configured.
    #[error("round {round_id}: {problem}")]
    Round {
        /// The round.
        round_id: u64,
        /// What is wrong.
        problem: String,
    },
    /// The round failed on the server.
    #[error("round {round_id} FAILED: {reason}")]
    RoundFailed {
        /// The round.
        round_id: u64,
        /// The server's failure reason.
        reason: String,
    },
    /// A work item the robot cannot do as given (bad or missing input).
    #[error("work item {work_id}: {problem}")]
    BadItem {
        /// The item.
        work_id: u64,
        /// What is wrong.
        problem: String,
    },
    /// The progress file.
    #[error(transparent)]
    Progress(#[from] ProgressError),
    /// Local files.
    #[error("{path}: {source}")]
    Io {
        /// The file.
        path: PathBuf,
        /// Why.
        source: std::io::Error,
    },
    /// Metrics could not be serialised.
    #[error("metrics: {0}")]
    Json(#[from] serde_json::Error),
    /// A training or evaluation thread panicked.
    #[error("worker thread: {0}")]
    Worker(String),
}

impl From<candle_core::Error> for PipelineError {
    fn from(e: candle_core::Error) -> Self {
        Self::Model(parl_dat::Error::Candle(e))
    }
}

impl PipelineError {
    /// Whether retrying the same work item cannot help (bad input, data the
    /// robot cannot learn from), so FailWork should say `permanent`.
    pub fn is_permanent(&self) -> bool {
        let refused = |s: &tonic::Status| {
            matches!(
                s.code(),
                Code::InvalidArgument
                    | Code::NotFound
                    | Code::PermissionDenied
                    | Code::ResourceExhausted
            )
        };
        match self {
            Self::Data(_)
            | Self::Segmentation(_)
            | Self::MapBundle(_)
            | Self::Model(_)
            | Self::Label(_)
            | Self::Rehearsal(_)
            | Self::Round { .. }
            | Self::RoundFailed { .. }
            | Self::BadItem { .. }
            | Self::Json(_) => true,
            Self::Server(s) | Self::Transfer(TransferError::Server(s)) => refused(s),
            Self::Transfer(_) | Self::Progress(_) | Self::Io { .. } | Self::Worker(_) => false,
        }
    }
}

/// How a robot runs its part of the round. Network shapes are not here: the
/// round's model preset decides them ([`round_model`]).
#[derive(Debug, Clone)]
pub struct PipelineConfig {
    /// The round to take part in.
    pub round_id: u64,
    /// Local IL training (epochs, batch, learning rate, seed, progress bar);
    /// fine-tuning uses the same batch size and learning rate.
    pub training: TrainingConfig,
    /// Generator mini-batch size.
    pub generator_batch_size: usize,
    /// Segmenter epochs, when some frames lack maps.
    pub segmenter_epochs: usize,
    /// |torque error| above this is an offline error (0.1).
    pub error_threshold: f32,
    /// Closed-loop episodes per task type (0 skips closed loop).
    pub closed_loop_episodes: usize,
    /// Seeds the closed-loop scenarios.
    pub closed_loop_seed: u64,
    /// Where the robot keeps checkpoints, progress and the files it uploads
    /// (one `round-N` directory per round).
    pub work_dir: PathBuf,
    /// Leave the work loop once the round has reached this stage and no work
    /// is offered (e.g. a robot that contributes only up to its uploads);
    /// `None`: stay until the round is CLOSED.
    pub leave_at: Option<RoundStage>,
    /// What the robot answers to labelling tasks: its local policy, or (to
    /// test the farm's robustness) uniform random torques.
    pub labeller: Labeller,
    /// Epochs adapting a copy of the local policy to the robot's painted
    /// style before it labels ([`labeller`]); 0 labels with the local
    /// policy as it is.
    pub labeller_epochs: usize,
}

/// Where a robot's labels come from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum Labeller {
    /// The local IL policy, as PARL prescribes (adapted to the robot's
    /// painted style when `labeller_epochs` > 0, see [`labeller`]).
    #[default]
    LocalPolicy,
    /// Uniform random torques in [0, 1] from this seed: a faulty or hostile
    /// labeller, for robustness tests and experiments.
    Random {
        /// Seed of the torques.
        seed: u64,
    },
}

impl PipelineConfig {
    /// A config with the defaults of `parl-client run`.
    pub fn new(round_id: u64, work_dir: PathBuf) -> Self {
        Self {
            round_id,
            training: TrainingConfig::default(),
            generator_batch_size: 8,
            segmenter_epochs: 8,
            error_threshold: 0.1,
            closed_loop_episodes: 4,
            closed_loop_seed: 0,
            work_dir,
            leave_at: None,
            labeller: Labeller::LocalPolicy,
            labeller_epochs: 2,
        }
    }

    /// The round's directory inside the work dir.
    pub fn round_dir(&self) -> PathBuf {
        self.work_dir.join(format!("round-{}", self.round_id))
    }
}

/// Every network of a round: `parl_dat::Config::for_round` of its model and
/// policy presets at its resolution, validated (docs/round.md, "Models").
pub fn round_model(
    round_id: u64,
    config: &pb::RoundConfig,
) -> Result<parl_dat::Config, PipelineError> {
    let problem = |e: parl_dat::Error| PipelineError::Round {
        round_id,
        problem: format!(
            "model preset {:?} with policy preset {:?} at {}x{}: {e}",
            config.model_preset, config.policy_preset, config.image_height, config.image_width
        ),
    };
    parl_dat::Config::for_round(
        &config.model_preset,
        &config.policy_preset,
        config.image_height as usize,
        config.image_width as usize,
    )
    .map_err(problem)
}

/// One artifact the robot uploaded or downloaded.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct Transfer {
    /// Its kind (proto name).
    pub kind: String,
    /// Its id.
    pub sha256: String,
    /// Bytes.
    pub size: u64,
}

/// The PARL policy (the cloud's assisted policy fine-tuned on the robot's
/// frames) as measured by the robot.
#[derive(Debug, Clone, Serialize)]
pub struct ParlScores {
    /// Mean MSE per fine-tuning epoch.
    pub fine_tune_losses: Vec<f32>,
    /// The fine-tuning epoch kept, chosen on the validation split.
    pub selection: Option<EpochSelection>,
    /// Painted frames rehearsed beside the robot's own while fine-tuning.
    pub rehearsal_frames: usize,
    /// The assisted policy before fine-tuning, on the held-out split.
    pub assisted_before_fine_tune: OfflineReport,
    /// The fine-tuned policy on the held-out split.
    pub offline: OfflineReport,
    /// The fine-tuned policy in closed loop (world data only).
    pub closed_loop: Option<ClosedLoopScores>,
    /// Its file (safetensors) on the robot.
    pub policy_path: PathBuf,
}

/// What the robot did and measured in the round.
#[derive(Debug, Clone, Serialize)]
pub struct RobotOutcome {
    /// Robot name.
    pub name: String,
    /// Its id on the server.
    pub client_id: u64,
    /// The round.
    pub round_id: u64,
    /// The round's stage when the robot left (proto name).
    pub final_stage: String,
    /// The round's model preset and resolution.
    pub model_preset: String,
    /// Frame height of the round.
    pub height: u32,
    /// Frame width of the round.
    pub width: u32,
    /// Training frames (the validation split set aside).
    pub train_frames: usize,
    /// Frames of its own recording set aside to choose epochs.
    pub validation_frames: usize,
    /// Held-out frames.
    pub heldout_frames: usize,
    /// Training frames per task type (the robot's situation mix).
    pub train_tasks: BTreeMap<String, usize>,
    /// Maps predicted for frames recorded without them, if any were.
    pub segmentation: Option<SegmentationDone>,
    /// Mean MSE per epoch of local IL.
    pub epoch_losses: Vec<f32>,
    /// The local IL epoch kept, chosen on the validation split.
    pub selection: Option<EpochSelection>,
    /// Local IL on the held-out split.
    pub offline: OfflineReport,
    /// Local IL in closed loop (world data only).
    pub closed_loop: Option<ClosedLoopScores>,
    /// The local policy file (safetensors) on the robot.
    pub policy_path: PathBuf,
    /// Generator sub-rounds trained, with their losses.
    pub generator: Vec<SubRoundDone>,
    /// Frames in the uploaded map bundle (0 before UPLOAD_ARTIFACTS).
    pub bundle_frames: usize,
    /// LABEL items answered.
    pub labels: Vec<LabelsDone>,
    /// Labels answered in all.
    pub labels_answered: usize,
    /// The PARL policy, once FINE_TUNE is done.
    pub parl: Option<ParlScores>,
    /// Uploads, in order.
    pub uploads: Vec<Transfer>,
    /// Downloads, in order (the round's inputs: shared encoders, image sets
    /// to label and rehearse, the assisted policy).
    pub downloads: Vec<Transfer>,
    /// Local steps taken from the progress file instead of being redone.
    pub resumed: Vec<String>,
    /// Seconds per stage.
    pub seconds: BTreeMap<String, f64>,
}

pub(crate) fn io(path: &Path) -> impl FnOnce(std::io::Error) -> PipelineError + '_ {
    move |source| PipelineError::Io {
        path: path.to_owned(),
        source,
    }
}

pub(crate) async fn blocking<T: Send + 'static>(
    f: impl FnOnce() -> Result<T, PipelineError> + Send + 'static,
) -> Result<T, PipelineError> {
    tokio::task::spawn_blocking(f)
        .await
        .map_err(|e| PipelineError::Worker(e.to_string()))?
}

/// Runs the robot's part of round `cfg.round_id` on `conn` (a robot
/// connection) with `data`; `name` labels log lines. Returns when the round
/// is CLOSED (or `cfg.leave_at` is reached); a FAILED round is an error with
/// the server's reason.
pub async fn run_robot(
    conn: &Connection,
    name: &str,
    data: RobotData,
    cfg: &PipelineConfig,
) -> Result<RobotOutcome, PipelineError> {
    let mut robot = conn.robot();
    let me = robot.who_am_i(pb::WhoAmIRequest {}).await?.into_inner();
    let round = join(conn, me.client_id, cfg.round_id).await?;
    tracing::info!(robot = name, round = cfg.round_id, "joined round");
    let round_config = round.config.unwrap_or_default();
    let model = Arc::new(round_model(cfg.round_id, &round_config)?);
    let dir = cfg.round_dir();
    std::fs::create_dir_all(&dir).map_err(io(&dir))?;
    let mut progress = Progress::load_or_new(&dir, cfg.round_id)?;
    let prepared = local::prepare(name, data, cfg, &model, &dir, &mut progress).await?;
    let mut worker = work::Worker {
        conn,
        name: name.to_owned(),
        cfg: cfg.clone(),
        round: round_config.clone(),
        model,
        dir,
        progress,
        local: prepared,
        pairs: None,
    };
    let final_stage = worker.run().await?;
    Ok(worker.outcome(me.client_id, final_stage))
}

/// Joins the round, or, for a robot that already joined (a restart after the
/// round left OPEN), just reads it.
async fn join(
    conn: &Connection,
    client_id: u64,
    round_id: u64,
) -> Result<pb::Round, PipelineError> {
    let mut robot = conn.robot();
    let round = robot
        .get_round(pb::GetRoundRequest { round_id })
        .await?
        .into_inner();
    if round.participants.contains(&client_id) {
        return Ok(round);
    }
    let joined = robot
        .join_round(pb::JoinRoundRequest { round_id })
        .await?
        .into_inner();
    joined.round.ok_or_else(|| PipelineError::Round {
        round_id,
        problem: "the server's join answer has no round".into(),
    })
}

/// The local IL policy and the data as the work items use them.
#[derive(Debug)]
pub struct Prepared {
    /// Training and held-out frames; every training frame has maps at the
    /// round's resolution.
    pub data: Arc<RobotData>,
    /// The local IL policy.
    pub policy: Arc<TrainedPolicy>,
    /// Its file.
    pub policy_path: PathBuf,
    /// Local steps restored from the progress file.
    pub resumed: Vec<String>,
}
