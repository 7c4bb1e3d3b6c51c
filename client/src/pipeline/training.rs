//! Local imitation learning: the robot's own PilotNet, trained with MSE on
//! its own frames only (design, "A round", step 1; the paper's "local IL"
//! baseline of Tables IV and V). Also used by the demo for centralised IL on
//! pooled frames, so both are trained identically.

use std::path::{Path, PathBuf};

use candle_core::Device;
use parl_dat::checkpoint::{
    ParameterSet, assign, load_varmap, parameters_of, save_parameters, save_varmap,
    to_safetensors_bytes,
};
use parl_dat::optim::AdamConfig;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_dat::train::policy::{ColourJitter, PolicyTrainer};
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_sim::dataset::Sample;
use serde::{Deserialize, Serialize};

use super::data::{DataError, policy_tensors};
use super::evaluation;

/// The selection record kept in a run's checkpoint directory.
const SELECTION_FILE: &str = "selection.json";
/// The parameters of the best epoch so far, beside it.
const BEST_FILE: &str = "best.safetensors";

/// One epoch's score on the validation split.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct ValidationScore {
    /// Epochs trained (0: the initial parameters of a fine-tuning run).
    pub epoch: usize,
    /// Mean over task types of the per-type mean absolute torque error, so
    /// that situations rare in the robot's driving weigh as much as common
    /// ones, as in the balanced held-out evaluation. For a fine-tuning
    /// epoch: the best over the [`FINE_TUNE_MIXES`] of that epoch.
    pub balanced_mae: f32,
    /// The weight of this epoch's parameters in the scored candidate, the
    /// rest being the initial parameters' ([`interpolate`]); 1 outside
    /// fine-tuning and in records written before mixing existed.
    #[serde(default = "unmixed")]
    pub mix: f32,
    /// Failed validation drives ([`ValidationDrives`]) of the scored
    /// candidate; `None` where the run drives none, and then left out of the
    /// record (the server's metrics check refuses nulls).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub drive_failures: Option<usize>,
}

impl ValidationScore {
    /// Fewer failed validation drives first, then the lower balanced MAE.
    fn better_than(&self, other: &ValidationScore) -> bool {
        match (self.drive_failures, other.drive_failures) {
            (Some(a), Some(b)) if a != b => a < b,
            _ => self.balanced_mae < other.balanced_mae,
        }
    }
}

fn unmixed() -> f32 {
    1.0
}

/// The weights of the fine-tuned parameters scored at every fine-tuning
/// epoch, from the epoch's parameters alone (1) to half way back to the
/// assisted policy (0.5): weight-space ensembling of the start and the
/// fine-tuned end (WiSE-FT, Wortsman et al., CVPR 2022), the weight chosen
/// on the validation split like the epoch.
///
/// Why: fine-tuning on the robot's own frames sharpens its common
/// situations but forgets what the assisted policy learnt from the peers'
/// labelled maps about its rare ones. Measured on the default demo (seed 0,
/// mountain, 85 obstacle frames of 1000): the assisted policy's held-out
/// obstacle MAE 0.061 became 0.073 at the kept epoch while turns went from
/// 0.078 to 0.012; the kept mix (0.8 of epoch 5) scored 0.0295 on
/// validation against 0.0315 for the best plain epoch, and 0.0296 against
/// 0.0318 on held-out (obstacle 0.063, turn 0.017), now below local IL's
/// 0.0298. The grid was fixed on validation scores alone (seed 0's replayed
/// fine-tunings, `client/examples/fine_tune_study.rs`), before the
/// held-out check; docs/round.md has the numbers.
pub const FINE_TUNE_MIXES: [f32; 6] = [1.0, 0.9, 0.8, 0.7, 0.6, 0.5];

/// `(1 − mix) · initial + mix · tuned`, parameter by parameter: a point on
/// the straight line between two parameter sets of the same network (the
/// fine-tuned one grew from the initial one, so the line stays in one basin).
/// Sets with different names or shapes are an error, never a partial mix.
pub fn interpolate(
    initial: &ParameterSet,
    tuned: &ParameterSet,
    mix: f32,
) -> Result<ParameterSet, DataError> {
    if initial.len() != tuned.len() || initial.keys().any(|k| !tuned.contains_key(k)) {
        return Err(DataError::Tensor(parl_dat::Error::Input(
            "interpolating parameter sets with different tensor names".into(),
        )));
    }
    let mut out = ParameterSet::new();
    for (name, start) in initial {
        let end = &tuned[name];
        if start.shape() != end.shape() {
            return Err(DataError::Tensor(parl_dat::Error::Input(format!(
                "interpolating `{name}`: shapes {:?} and {:?}",
                start.shape(),
                end.shape()
            ))));
        }
        let mixed = ((start * f64::from(1.0 - mix))? + (end * f64::from(mix))?)?;
        out.insert(name.clone(), mixed);
    }
    Ok(out)
}

/// How a run chose the parameters it kept: the epoch with the lowest
/// task-balanced MAE on frames it never trained on (early stopping without
/// stopping: every epoch runs, the best one is kept).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct EpochSelection {
    /// Validation frames scored.
    pub validation_frames: usize,
    /// The score of every epoch, in order.
    pub scores: Vec<ValidationScore>,
    /// The epoch whose parameters were kept.
    pub chosen_epoch: usize,
    /// The kept candidate's weight of that epoch's parameters (see
    /// [`ValidationScore::mix`]).
    #[serde(default = "unmixed")]
    pub chosen_mix: f32,
}

impl EpochSelection {
    fn best(&self) -> Option<ValidationScore> {
        self.scores
            .iter()
            .copied()
            .reduce(|best, s| if s.better_than(&best) { s } else { best })
    }

    fn has(&self, epoch: usize) -> bool {
        self.scores.iter().any(|s| s.epoch == epoch)
    }

    fn load(dir: &Path, validation_frames: usize) -> Result<Self, DataError> {
        let path = dir.join(SELECTION_FILE);
        if !path.exists() {
            return Ok(Self {
                validation_frames,
                scores: Vec::new(),
                chosen_epoch: 0,
                chosen_mix: 1.0,
            });
        }
        let bytes = std::fs::read(&path).map_err(|e| selection_error(&path, e))?;
        serde_json::from_slice(&bytes).map_err(|e| selection_error(&path, e))
    }

    fn save(&self, dir: &Path) -> Result<(), DataError> {
        let path = dir.join(SELECTION_FILE);
        let bytes = serde_json::to_vec_pretty(self).map_err(|e| selection_error(&path, e))?;
        std::fs::write(&path, bytes).map_err(|e| selection_error(&path, e))
    }
}

fn selection_error(path: &Path, reason: impl std::fmt::Display) -> DataError {
    DataError::Selection {
        path: PathBuf::from(path),
        reason: reason.to_string(),
    }
}

/// Scores the trainer's current parameters after `epoch` epochs and, when
/// they are the best so far, keeps them in `dir`. With `initial` (a
/// fine-tuning run), every [`FINE_TUNE_MIXES`] candidate between `initial`
/// and the current parameters is scored and the epoch's candidate is the one
/// with the lowest MAE. With `drives`, that candidate then drives the
/// validation scenarios, and epochs compare by failed drives first.
#[allow(clippy::too_many_arguments)]
fn score_epoch(
    trainer: &PolicyTrainer,
    config: &PolicyConfig,
    validation: &[Sample],
    drives: Option<&ValidationDrives>,
    initial: Option<&ParameterSet>,
    epoch: usize,
    selection: &mut EpochSelection,
    dir: &Path,
) -> Result<f32, DataError> {
    // Only the MAE is used, so the error-rate threshold does not matter.
    let score = |net: &PilotNet| -> Result<f32, DataError> {
        let report = evaluation::offline(net, config, validation, f32::INFINITY)?;
        Ok(evaluation::balanced_mae(&report))
    };
    // The best candidate: its score, its mix and, for a mix below 1, its
    // parameters (the epoch's own are the trainer's).
    let mut best: (f32, f32, Option<ParameterSet>) = (score(trainer.net())?, 1.0, None);
    // One network holds a mixed candidate, its parameters replaced each time.
    let mut candidate = None;
    // Epoch 0 is the initial parameters themselves: every mix is the same.
    if let Some(initial) = initial.filter(|_| epoch > 0) {
        let tuned = parameters_of(trainer.vars())?;
        let mixer = TrainedPolicy::from_parameters(config, initial, Vec::new())?;
        for mix in FINE_TUNE_MIXES.into_iter().filter(|&m| m < 1.0) {
            let mixed = interpolate(initial, &tuned, mix)?;
            assign(mixer.trainer.vars(), &mixed, "mixed policy")?;
            let mae = score(mixer.net())?;
            if mae < best.0 {
                best = (mae, mix, Some(mixed));
            }
        }
        candidate = Some(mixer);
    }
    let (balanced_mae, mix, mixed) = best;
    let drive_failures = match drives {
        Some(drives) => {
            let net = match (&mixed, &candidate) {
                (Some(params), Some(mixer)) => {
                    assign(mixer.trainer.vars(), params, "mixed policy")?;
                    mixer.net()
                }
                _ => trainer.net(),
            };
            Some(drives.failures(net, config)?)
        }
        None => None,
    };
    let scored = ValidationScore {
        epoch,
        balanced_mae,
        mix,
        drive_failures,
    };
    let improved = selection
        .best()
        .is_none_or(|best| scored.better_than(&best));
    std::fs::create_dir_all(dir).map_err(|e| selection_error(dir, e))?;
    if improved {
        let path = dir.join(BEST_FILE);
        match &mixed {
            Some(params) => save_parameters(params, &path)?,
            None => save_varmap(trainer.vars(), &path)?,
        }
        selection.chosen_epoch = epoch;
        selection.chosen_mix = mix;
    }
    selection.scores.push(scored);
    selection.save(dir)?;
    Ok(balanced_mae)
}

/// Validation drives per task type and environment that `parl demo` and the
/// island gate rank epochs with (docs/driving.md).
pub const DEFAULT_VALIDATION_DRIVES: usize = 4;

/// Closed-loop validation: forced scenarios of each named environment,
/// driven by every epoch's candidate, so that the kept epoch is the one that
/// drives best and the offline MAE only breaks ties. The scenarios are drawn
/// from `seed`, which must differ from the seeds results are reported on.
///
/// Why: the offline MAE does not rank epochs by how they drive. In the
/// island gate (docs/driving.md) kept epochs with held-out error 0 % on
/// straight roads left 100 % of straight roads in closed loop: a torque bias
/// far below the error threshold is a steady drift off the road.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct ValidationDrives {
    /// Built-in environment names (`parl_sim::environments`).
    pub environments: Vec<String>,
    /// Seeds the scenarios.
    pub seed: u64,
    /// Episodes per task type and environment.
    pub episodes_per_task: usize,
}

impl ValidationDrives {
    /// Failed episodes of `net` over every environment and task type.
    fn failures(&self, net: &PilotNet, config: &PolicyConfig) -> Result<usize, DataError> {
        let mut failed = 0;
        for name in &self.environments {
            let env = parl_sim::environments::by_name(name).ok_or_else(|| {
                DataError::Recording(format!("validation drives: unknown environment {name:?}"))
            })?;
            let report = evaluation::closed_loop_report(
                net,
                config,
                &env,
                self.seed,
                self.episodes_per_task,
            );
            failed += report.per_task.iter().map(|t| t.failures()).sum::<usize>();
        }
        Ok(failed)
    }
}

/// How a policy is trained.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct TrainingConfig {
    /// Epochs over the training split.
    pub epochs: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Adam learning rate.
    pub learning_rate: f64,
    /// Seeds initialisation and shuffling.
    pub seed: u64,
    /// Draw a progress bar.
    pub progress: bool,
    /// Repeat the frames of task types rarer than an even share
    /// ([`balance_tasks`]) so that a rare situation weighs in the loss.
    #[serde(default)]
    pub balance_tasks: bool,
    /// Closed-loop validation that ranks epochs before the offline MAE does
    /// (used only where a validation split is given too).
    #[serde(default)]
    pub validation_drives: Option<ValidationDrives>,
    /// Photometric augmentation of the training frames.
    #[serde(default)]
    pub colour_jitter: ColourJitter,
}

/// The colour augmentation of `parl demo`, the experiment, the gate and
/// `parl-client run`: chosen on development seeds 0 and 1, where centralised
/// IL's closed-loop obstacle failures in suburb and mountain (styles that
/// see almost no stopped car) fell from 100 % to 40–65 %
/// (docs/driving.md, "Both lanes and colour jitter").
pub const DEFAULT_COLOUR_JITTER: ColourJitter = ColourJitter {
    gain: 0.4,
    offset: 0.15,
};

pub use parl_dat::train::MAX_TASK_REPEAT;

/// Task-balanced training frames: every frame once, and the frames of each
/// task type with fewer than an even share (`frames / task types present`)
/// repeated whole up to that share, at most [`MAX_TASK_REPEAT`] times in all.
/// Frames without a task type count as one type of their own.
///
/// Why: in every robot's recording the frames of a lane change around a
/// stopped car are a few percent of the whole (downtown 19 %, the others
/// ~0 %), and the policy met the MSE on the rest by never steering for one.
pub fn balance_tasks<'a>(samples: impl IntoIterator<Item = &'a Sample>) -> Vec<&'a Sample> {
    let samples: Vec<&Sample> = samples.into_iter().collect();
    // Keyed by name, the order the groups have always come in.
    let tasks: Vec<Option<&str>> = samples.iter().map(|s| s.task.map(|t| t.as_str())).collect();
    parl_dat::train::balanced_indices(&tasks, MAX_TASK_REPEAT)
        .into_iter()
        .map(|i| samples[i])
        .collect()
}

impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            epochs: 8,
            batch_size: 16,
            learning_rate: 1e-3,
            seed: 0,
            progress: false,
            balance_tasks: false,
            validation_drives: None,
            colour_jitter: ColourJitter::OFF,
        }
    }
}

/// A trained steering policy and how its training went.
#[derive(Debug)]
pub struct TrainedPolicy {
    /// The network and its parameters.
    pub trainer: PolicyTrainer,
    /// Its geometry.
    pub config: PolicyConfig,
    /// Mean MSE per epoch.
    pub epoch_losses: Vec<f32>,
    /// How the kept epoch was chosen (`None`: trained without a validation
    /// split, the last epoch is kept).
    pub selection: Option<EpochSelection>,
}

impl TrainedPolicy {
    /// Trains a fresh PilotNet of `config` on the labelled `samples`, one
    /// epoch per [`run_epochs`] call through `checkpoint` (so a restarted run
    /// resumes after its last finished epoch), calling `on_epoch(epoch, mse)`
    /// after each epoch (1-based).
    pub fn train<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
        config: &PolicyConfig,
        training: &TrainingConfig,
        checkpoint: &Path,
        on_epoch: &mut dyn FnMut(usize, f32),
    ) -> Result<Self, DataError> {
        Self::train_from(samples, &[], config, training, None, checkpoint, on_epoch)
    }

    /// [`TrainedPolicy::train`] that scores every epoch on `validation`
    /// (frames kept out of `samples`) and keeps the parameters of the epoch
    /// with the lowest task-balanced MAE there. An empty `validation` keeps
    /// the last epoch, like [`TrainedPolicy::train`].
    pub fn train_selecting<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
        validation: &[Sample],
        config: &PolicyConfig,
        training: &TrainingConfig,
        checkpoint: &Path,
        on_epoch: &mut dyn FnMut(usize, f32),
    ) -> Result<Self, DataError> {
        Self::train_from(
            samples, validation, config, training, None, checkpoint, on_epoch,
        )
    }

    /// [`TrainedPolicy::train`] starting from `initial` parameters instead of
    /// a fresh initialisation (fine-tuning the cloud's assisted policy on the
    /// robot's own frames, design step 9). The optimiser starts fresh.
    pub fn fine_tune<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
        config: &PolicyConfig,
        training: &TrainingConfig,
        initial: &ParameterSet,
        checkpoint: &Path,
        on_epoch: &mut dyn FnMut(usize, f32),
    ) -> Result<Self, DataError> {
        Self::train_from(
            samples,
            &[],
            config,
            training,
            Some(initial),
            checkpoint,
            on_epoch,
        )
    }

    /// [`TrainedPolicy::fine_tune`] choosing its epoch on `validation` as
    /// [`TrainedPolicy::train_selecting`] does; the `initial` parameters
    /// themselves (epoch 0) are a candidate too.
    pub fn fine_tune_selecting<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
        validation: &[Sample],
        config: &PolicyConfig,
        training: &TrainingConfig,
        initial: &ParameterSet,
        checkpoint: &Path,
        on_epoch: &mut dyn FnMut(usize, f32),
    ) -> Result<Self, DataError> {
        Self::train_from(
            samples,
            validation,
            config,
            training,
            Some(initial),
            checkpoint,
            on_epoch,
        )
    }

    /// With a non-empty `validation`, each epoch is scored once, right after
    /// it is trained (a resumed run reads the earlier scores and the best
    /// parameters from `checkpoint`), and the best epoch's parameters are
    /// loaded back at the end.
    fn train_from<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
        validation: &[Sample],
        config: &PolicyConfig,
        training: &TrainingConfig,
        initial: Option<&ParameterSet>,
        checkpoint: &Path,
        on_epoch: &mut dyn FnMut(usize, f32),
    ) -> Result<Self, DataError> {
        let device = Device::Cpu;
        let samples: Vec<&Sample> = if training.balance_tasks {
            balance_tasks(samples)
        } else {
            samples.into_iter().collect()
        };
        let (frames, torques) = policy_tensors(samples, config.height, config.width, &device)?;
        let source = TensorSource::new(vec![frames, torques])?;
        let adam = AdamConfig {
            lr: training.learning_rate,
            ..AdamConfig::default()
        };
        let mut trainer = PolicyTrainer::new(config, adam, training.seed, &device)?;
        trainer.set_colour_jitter(training.colour_jitter);
        if let Some(initial) = initial {
            assign(trainer.vars(), initial, "initial policy")?;
        }
        let mut selection = if validation.is_empty() {
            None
        } else {
            let mut selection = EpochSelection::load(checkpoint, validation.len())?;
            if initial.is_some() && !selection.has(0) {
                score_epoch(
                    &trainer,
                    config,
                    validation,
                    training.validation_drives.as_ref(),
                    initial,
                    0,
                    &mut selection,
                    checkpoint,
                )?;
            }
            Some(selection)
        };
        let mut history = Vec::new();
        for epoch in 1..=training.epochs {
            let loop_cfg = LoopConfig {
                epochs: epoch,
                batch_size: training.batch_size,
                seed: training.seed,
                progress: training.progress,
            };
            history = run_epochs(&mut trainer, &source, &loop_cfg, Some(checkpoint))?;
            let mse = history
                .last()
                .and_then(|h| h.get("mse"))
                .unwrap_or(f32::NAN);
            on_epoch(epoch, mse);
            // A resumed run's earlier epochs were scored when they ran; the
            // trainer holds this epoch's parameters only when it is the last
            // one run so far.
            if let Some(selection) = selection.as_mut()
                && !selection.has(epoch)
                && history.len() == epoch
            {
                score_epoch(
                    &trainer,
                    config,
                    validation,
                    training.validation_drives.as_ref(),
                    initial,
                    epoch,
                    selection,
                    checkpoint,
                )?;
            }
        }
        if let Some(selection) = &selection
            && (selection.chosen_epoch != history.len() || selection.chosen_mix != 1.0)
        {
            load_varmap(trainer.vars(), &checkpoint.join(BEST_FILE))?;
        }
        let epoch_losses = history
            .iter()
            .map(|h| h.get("mse").unwrap_or(f32::NAN))
            .collect();
        Ok(Self {
            trainer,
            config: config.clone(),
            epoch_losses,
            selection,
        })
    }

    /// A policy from stored parameters (no training), e.g. the local policy
    /// reloaded from its checkpoint by a restarted robot.
    pub fn from_parameters(
        config: &PolicyConfig,
        params: &ParameterSet,
        epoch_losses: Vec<f32>,
    ) -> Result<Self, DataError> {
        let trainer = PolicyTrainer::new(config, AdamConfig::default(), 0, &Device::Cpu)?;
        assign(trainer.vars(), params, "stored policy")?;
        Ok(Self {
            trainer,
            config: config.clone(),
            epoch_losses,
            selection: None,
        })
    }

    /// The network.
    pub fn net(&self) -> &PilotNet {
        self.trainer.net()
    }

    /// Its parameters as safetensors bytes (the LOCAL_POLICY artifact).
    pub fn safetensors(&self) -> Result<Vec<u8>, DataError> {
        Ok(to_safetensors_bytes(&parameters_of(self.trainer.vars())?)?)
    }
}

#[cfg(test)]
mod tests;
