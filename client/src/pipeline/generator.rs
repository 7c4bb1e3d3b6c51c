//! The robot's generator G_i = H_i ∘ E (design, "A round", step 2): one
//! federated sub-round trains it on the robot's (semantic + instance map →
//! frame) pairs starting from the shared encoder E_s, keeping the robot's own
//! head H_i, discriminator D_i and optimiser state from the sub-round before.
//!
//! State lives in `<round dir>/generator/sub-S/` (a `run_epochs` checkpoint
//! per sub-round): a sub-round interrupted mid-way resumes from its own
//! directory; a fresh one loads the last finished sub-round's state and then
//! replaces E by E_s.

use std::path::{Path, PathBuf};

use candle_core::{Device, Tensor};
use parl_dat::checkpoint::{ParameterSet, parameters_of, to_safetensors_bytes};
use parl_dat::encoding::generator_input;
use parl_dat::train::gan::GanTrainer;
use parl_dat::train::{BatchSource, LoopConfig, Trainer, run_epochs};
use parl_sim::dataset::Sample;

use super::data::{DataError, frame_tensor};

/// One sub-round's outcome.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SubRoundLosses {
    /// Pairs trained on.
    pub samples: usize,
    /// Epochs run.
    pub epochs: usize,
    /// Means over the last epoch.
    pub l1: f32,
    /// D on real frames.
    pub d_real: f32,
    /// D on generated frames.
    pub d_fake: f32,
    /// G's adversarial loss.
    pub g_gan: f32,
    /// G's feature matching.
    pub g_fm: f32,
}

/// How generator training runs on this robot.
#[derive(Debug, Clone)]
pub struct GeneratorTraining {
    /// Mini-batch size.
    pub batch_size: usize,
    /// Seeds initialisation and shuffling.
    pub seed: u64,
    /// Draw a progress bar.
    pub progress: bool,
}

/// (condition, frame) pairs encoded on the fly: the one-hot conditions of a
/// whole data set (21 channels per pixel) would not fit in memory.
#[derive(Debug)]
pub struct PairSource {
    maps: Vec<(Vec<u8>, Vec<u16>)>,
    frames: Tensor,
    num_classes: usize,
    height: usize,
    width: usize,
}

impl PairSource {
    /// Pairs of every sample with both maps at `height`×`width` (frames are
    /// resized to it; maps must already be at it, see `segmentation`).
    pub fn new<'a>(
        samples: impl IntoIterator<Item = &'a Sample>,
        num_classes: usize,
        height: usize,
        width: usize,
    ) -> Result<Self, DataError> {
        let device = Device::Cpu;
        let mut maps = Vec::new();
        let mut frames = Vec::new();
        for s in samples {
            let (Some(sem), Some(inst)) = (&s.semantic, &s.instance) else {
                continue;
            };
            maps.push((sem.as_raw().clone(), inst.as_raw().clone()));
            frames.push(frame_tensor(&s.rgb, height, width, &device)?);
        }
        if frames.is_empty() {
            return Err(DataError::Tensor(parl_dat::Error::Input(
                "no training frame has semantic and instance maps".into(),
            )));
        }
        Ok(Self {
            maps,
            frames: Tensor::stack(&frames, 0)?,
            num_classes,
            height,
            width,
        })
    }
}

impl BatchSource for PairSource {
    fn len(&self) -> usize {
        self.maps.len()
    }

    fn batch(&self, indices: &[usize]) -> parl_dat::Result<Vec<Tensor>> {
        let device = Device::Cpu;
        let conditions = indices
            .iter()
            .map(|&i| {
                let (sem, inst) = &self.maps[i];
                generator_input(
                    sem,
                    inst,
                    self.height,
                    self.width,
                    self.num_classes,
                    &device,
                )
            })
            .collect::<parl_dat::Result<Vec<_>>>()?;
        let idx: Vec<u32> = indices.iter().map(|&i| i as u32).collect();
        let idx = Tensor::new(idx.as_slice(), &device)?;
        Ok(vec![
            Tensor::stack(&conditions, 0)?,
            self.frames.index_select(&idx, 0)?,
        ])
    }
}

/// The checkpoint directory of sub-round `s`.
pub fn sub_round_dir(generator_dir: &Path, s: u32) -> PathBuf {
    generator_dir.join(format!("sub-{s}"))
}

/// Whether `dir` holds a `run_epochs` checkpoint.
fn has_checkpoint(dir: &Path) -> bool {
    dir.join("progress.safetensors").exists()
}

/// A trainer of the round's networks, seeded (E, H, D draw distinct streams).
pub fn new_trainer(model: &parl_dat::Config, seed: u64) -> parl_dat::Result<GanTrainer> {
    GanTrainer::new(
        &model.generator,
        &model.discriminator,
        &model.gan,
        seed,
        &Device::Cpu,
    )
}

/// Trains sub-round `s` for `epochs` epochs from the shared encoder
/// `encoder` on `pairs`; returns the trainer (its E is the update to upload)
/// and the last epoch's losses. `previous`: the last finished sub-round of
/// this robot before `s`, whose H, D and optimiser state carry over.
#[allow(clippy::too_many_arguments)]
pub fn train_sub_round(
    model: &parl_dat::Config,
    pairs: &PairSource,
    encoder: &ParameterSet,
    generator_dir: &Path,
    s: u32,
    previous: Option<u32>,
    epochs: usize,
    training: &GeneratorTraining,
    on_epoch: &mut dyn FnMut(usize, &SubRoundLosses),
) -> parl_dat::Result<(GanTrainer, SubRoundLosses)> {
    let mut trainer = new_trainer(model, training.seed)?;
    let dir = sub_round_dir(generator_dir, s);
    if !has_checkpoint(&dir) {
        if let Some(p) = previous {
            trainer.load_state(&sub_round_dir(generator_dir, p))?;
        }
        trainer.set_encoder(encoder)?;
    }
    let mut last = None;
    for epoch in 1..=epochs {
        let loop_cfg = LoopConfig {
            epochs: epoch,
            batch_size: training.batch_size,
            // Distinct shuffles per sub-round, reproducible on resume.
            seed: training.seed.wrapping_add(1000 * u64::from(s)),
            progress: training.progress,
        };
        let history = run_epochs(&mut trainer, pairs, &loop_cfg, Some(&dir))?;
        let h = history.last();
        let get = |name: &str| h.and_then(|h| h.get(name)).unwrap_or(f32::NAN);
        let losses = SubRoundLosses {
            samples: pairs.len(),
            epochs,
            l1: get("l1"),
            d_real: get("d_real"),
            d_fake: get("d_fake"),
            g_gan: get("g_gan"),
            g_fm: get("g_fm"),
        };
        on_epoch(epoch, &losses);
        last = Some(losses);
    }
    let losses = last.ok_or_else(|| {
        parl_dat::Error::Config("a generator sub-round needs at least one local epoch".into())
    })?;
    Ok((trainer, losses))
}

/// Loads the state of the robot's last finished sub-round `s` (to export H_i
/// and D_i), with E replaced by `encoder` when given (the final shared E).
pub fn load_sub_round(
    model: &parl_dat::Config,
    generator_dir: &Path,
    s: u32,
    encoder: Option<&ParameterSet>,
    seed: u64,
) -> parl_dat::Result<GanTrainer> {
    let mut trainer = new_trainer(model, seed)?;
    trainer.load_state(&sub_round_dir(generator_dir, s))?;
    if let Some(e) = encoder {
        trainer.set_encoder(e)?;
    }
    Ok(trainer)
}

/// Safetensors bytes of E, H and D.
pub fn parameter_files(trainer: &GanTrainer) -> parl_dat::Result<[Vec<u8>; 3]> {
    Ok([
        to_safetensors_bytes(&parameters_of(trainer.encoder_vars())?)?,
        to_safetensors_bytes(&parameters_of(trainer.head_vars())?)?,
        to_safetensors_bytes(&parameters_of(trainer.discriminator_vars())?)?,
    ])
}
