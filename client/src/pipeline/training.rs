//! Local imitation learning: the robot's own PilotNet, trained with MSE on
//! its own frames only (design, "A round", step 1; the paper's "local IL"
//! baseline of Tables IV and V). Also used by the demo for centralised IL on
//! pooled frames, so both are trained identically.

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use parl_dat::checkpoint::{ParameterSet, assign, parameters_of, to_safetensors_bytes};
use parl_dat::optim::AdamConfig;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_dat::train::policy::PolicyTrainer;
use parl_dat::train::{LoopConfig, TensorSource, run_epochs};
use parl_sim::dataset::Sample;
use serde::{Deserialize, Serialize};

use super::data::{DataError, frame_tensor, policy_tensors};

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
        Self::train_from(samples, config, training, None, checkpoint, on_epoch)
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
            config,
            training,
            Some(initial),
            checkpoint,
            on_epoch,
        )
    }

    fn train_from<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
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
        }
        let epoch_losses = history
            .iter()
            .map(|h| h.get("mse").unwrap_or(f32::NAN))
            .collect();
        Ok(Self {
            trainer,
            config: config.clone(),
            epoch_losses,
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
pub fn predict_samples(
    net: &PilotNet,
    config: &PolicyConfig,
    samples: &[Sample],
) -> Result<Vec<f32>, DataError> {
    let device = Device::Cpu;
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(32) {
        let frames = chunk
            .iter()
            .map(|s| frame_tensor(&s.rgb, config.height, config.width, &device))
            .collect::<Result<Vec<_>, _>>()?;
        let batch = Tensor::stack(&frames, 0)?;
        out.extend(net.forward(&batch)?.to_vec1::<f32>()?);
    }
    Ok(out)
}
