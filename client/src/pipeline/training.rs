//! Local imitation learning: the robot's own PilotNet, trained with MSE on
//! its own frames only (design, "A round", step 1; the paper's "local IL"
//! baseline of Tables IV and V). Also used by the demo for centralised IL on
//! pooled frames, so both are trained identically.

use std::borrow::Borrow;
use std::path::{Path, PathBuf};

use candle_core::{Device, Module, Tensor};
use parl_dat::checkpoint::{
    ParameterSet, assign, load_varmap, parameters_of, save_varmap, to_safetensors_bytes,
};
use parl_dat::optim::AdamConfig;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_sim::dataset::Sample;
use serde::{Deserialize, Serialize};

use super::data::{DataError, frame_tensor, policy_tensors};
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
    /// ones, as in the balanced held-out evaluation.
    pub balanced_mae: f32,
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
}

impl EpochSelection {
    fn best(&self) -> Option<ValidationScore> {
        self.scores
            .iter()
            .copied()
            .min_by(|a, b| a.balanced_mae.total_cmp(&b.balanced_mae))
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
/// they are the best so far, keeps them in `dir`.
fn score_epoch(
    trainer: &PolicyTrainer,
    config: &PolicyConfig,
    validation: &[Sample],
    epoch: usize,
    selection: &mut EpochSelection,
    dir: &Path,
) -> Result<f32, DataError> {
    // Only the MAE is used, so the error-rate threshold does not matter.
    let report = evaluation::offline(trainer.net(), config, validation, f32::INFINITY)?;
    let balanced_mae = evaluation::balanced_mae(&report);
    let improved = selection
        .best()
        .is_none_or(|best| balanced_mae < best.balanced_mae);
    std::fs::create_dir_all(dir).map_err(|e| selection_error(dir, e))?;
    if improved {
        save_varmap(trainer.vars(), &dir.join(BEST_FILE))?;
        selection.chosen_epoch = epoch;
    }
    selection.scores.push(ValidationScore {
        epoch,
        balanced_mae,
    });
    selection.save(dir)?;
    Ok(balanced_mae)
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
}

impl Default for TrainingConfig {
    fn default() -> Self {
        Self {
            epochs: 8,
            batch_size: 16,
            learning_rate: 1e-3,
            seed: 0,
            progress: false,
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
        let (frames, torques) = policy_tensors(samples, config.height, config.width, &device)?;
        let source = TensorSource::new(vec![frames, torques])?;
        let adam = AdamConfig {
            lr: training.learning_rate,
            ..AdamConfig::default()
        };
        let mut trainer = PolicyTrainer::new(config, adam, training.seed, &device)?;
        if let Some(initial) = initial {
            assign(trainer.vars(), initial, "initial policy")?;
        }
        let mut selection = if validation.is_empty() {
            None
        } else {
            let mut selection = EpochSelection::load(checkpoint, validation.len())?;
            if initial.is_some() && !selection.has(0) {
                score_epoch(&trainer, config, validation, 0, &mut selection, checkpoint)?;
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
                score_epoch(&trainer, config, validation, epoch, selection, checkpoint)?;
            }
        }
        if let Some(selection) = &selection
            && selection.chosen_epoch != history.len()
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

/// Predicts torques for samples, in batches (offline evaluation).
pub fn predict_samples<S: Borrow<Sample>>(
    net: &PilotNet,
    config: &PolicyConfig,
    samples: &[S],
) -> Result<Vec<f32>, DataError> {
    let device = Device::Cpu;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(32) {
        let frames = chunk
            .iter()
            .map(|s| frame_tensor(&s.borrow().rgb, config.height, config.width, &device))
            .collect::<Result<Vec<_>, _>>()?;
        let batch = Tensor::stack(&frames, 0)?;
        out.extend(net.forward(&batch)?.to_vec1::<f32>()?);
    }
    Ok(out)
}

#[cfg(test)]
mod tests {
    use super::*;
    use parl_sim::frames::{RecordingConfig, record};

    fn samples(seed: u64, n: usize) -> Vec<Sample> {
        let env = parl_sim::environments::by_name("downtown").expect("built-in environment");
        let cfg = RecordingConfig {
            height: 16,
            width: 32,
            ..RecordingConfig::default()
        };
        record(&env, seed, n, cfg)
            .into_iter()
            .map(Sample::from)
            .collect()
    }

    fn validation_mae(policy: &TrainedPolicy, validation: &[Sample]) -> anyhow::Result<f32> {
        let report = evaluation::offline(policy.net(), &policy.config, validation, 0.1)?;
        Ok(evaluation::balanced_mae(&report))
    }

    fn training(epochs: usize) -> TrainingConfig {
        TrainingConfig {
            epochs,
            batch_size: 4,
            // Large steps, so that epochs differ and the last is not
            // always the best.
            learning_rate: 3e-2,
            ..TrainingConfig::default()
        }
    }

    #[test]
    fn keeps_the_epoch_best_on_validation() -> anyhow::Result<()> {
        let config = PolicyConfig::tiny();
        let (train, validation) = (samples(1, 24), samples(2, 12));
        let dir = tempfile::tempdir()?;
        let policy = TrainedPolicy::train_selecting(
            &train,
            &validation,
            &config,
            &training(4),
            &dir.path().join("run"),
            &mut |_, _| {},
        )?;
        let selection = policy
            .selection
            .clone()
            .expect("a validation split was given");
        assert_eq!(selection.validation_frames, 12);
        let epochs: Vec<usize> = selection.scores.iter().map(|s| s.epoch).collect();
        assert_eq!(
            epochs,
            [1, 2, 3, 4],
            "no epoch 0 when training from scratch"
        );
        let best = selection.best().expect("four scores");
        assert_eq!(selection.chosen_epoch, best.epoch);
        assert!(
            (validation_mae(&policy, &validation)? - best.balanced_mae).abs() < 1e-6,
            "the returned parameters are the chosen epoch's"
        );

        // Run again on the same checkpoint: everything is resumed, same result.
        let resumed = TrainedPolicy::train_selecting(
            &train,
            &validation,
            &config,
            &training(4),
            &dir.path().join("run"),
            &mut |_, _| {},
        )?;
        assert_eq!(resumed.selection, Some(selection));
        assert_eq!(resumed.safetensors()?, policy.safetensors()?);
        Ok(())
    }

    #[test]
    fn fine_tuning_may_keep_the_initial_parameters() -> anyhow::Result<()> {
        let config = PolicyConfig::tiny();
        let (train, validation) = (samples(1, 24), samples(2, 12));
        let dir = tempfile::tempdir()?;
        let start = TrainedPolicy::train(
            &validation,
            &config,
            &training(3),
            &dir.path().join("start"),
            &mut |_, _| {},
        )?;
        let initial = parameters_of(start.trainer.vars())?;
        let tuned = TrainedPolicy::fine_tune_selecting(
            &train,
            &validation,
            &config,
            &training(2),
            &initial,
            &dir.path().join("tune"),
            &mut |_, _| {},
        )?;
        let selection = tuned
            .selection
            .clone()
            .expect("a validation split was given");
        assert_eq!(selection.scores[0].epoch, 0);
        assert!(
            (selection.scores[0].balanced_mae - validation_mae(&start, &validation)?).abs() < 1e-6,
            "epoch 0 scores the initial parameters"
        );
        assert_eq!(
            selection.chosen_epoch,
            selection.best().expect("scores").epoch
        );
        assert!(
            (validation_mae(&tuned, &validation)? - selection.best().expect("scores").balanced_mae)
                .abs()
                < 1e-6
        );

        let plain = TrainedPolicy::fine_tune(
            &train,
            &config,
            &training(2),
            &initial,
            &dir.path().join("plain"),
            &mut |_, _| {},
        )?;
        assert_eq!(
            plain.selection, None,
            "no validation split, last epoch kept"
        );
        Ok(())
    }
}
