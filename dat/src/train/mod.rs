//! Training loops shared by every network: seeded shuffling, mini-batches, an indicatif
//! progress bar, per-epoch mean losses returned for plotting, and a checkpoint directory that
//! is written after every epoch and resumed from when it already holds a run.

pub mod gan;
pub mod policy;
pub mod segmenter;
pub mod where_what;

use std::collections::BTreeMap;
use std::path::Path;

use candle_core::{Device, Tensor};
use indicatif::{ProgressBar, ProgressStyle};
use rand::SeedableRng;
use rand::seq::SliceRandom;
use rand_chacha::ChaCha8Rng;
use serde::Deserialize;

use crate::checkpoint::{load_tensors, save_tensors};
use crate::error::{Error, Result};

/// How a loop runs (not what it trains).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct LoopConfig {
    pub epochs: usize,
    pub batch_size: usize,
    /// Seeds the per-epoch shuffling (epoch e uses seed + e, so a resumed run shuffles as an
    /// uninterrupted one would).
    pub seed: u64,
    /// Draw a progress bar on stderr.
    pub progress: bool,
}

impl Default for LoopConfig {
    fn default() -> Self {
        Self {
            epochs: 10,
            batch_size: 8,
            seed: 0,
            progress: false,
        }
    }
}

/// The most copies [`balanced_indices`] makes of one sample in PARL's
/// policies: a task type with a handful of frames is not blown up into an
/// epoch of duplicates.
pub const MAX_TASK_REPEAT: usize = 4;

/// Class-balanced repetition: the indices of every sample once, and those of
/// each key (a task type) with fewer than an even share (`samples / keys
/// present`) repeated whole up to that share, at most `max_repeat` times in
/// all; grouped by key in key order, in sample order within a group. Shared by
/// the robots' policies and the cloud's assisted policy so that a rare
/// situation weighs in the loss the same way in both.
pub fn balanced_indices<K: Ord>(keys: &[K], max_repeat: usize) -> Vec<usize> {
    let mut by_key: BTreeMap<&K, Vec<usize>> = BTreeMap::new();
    for (i, k) in keys.iter().enumerate() {
        by_key.entry(k).or_default().push(i);
    }
    let even = keys.len() / by_key.len().max(1);
    let mut out = Vec::with_capacity(keys.len());
    for indices in by_key.values() {
        let copies = (even / indices.len()).clamp(1, max_repeat.max(1));
        for _ in 0..copies {
            out.extend_from_slice(indices);
        }
    }
    out
}

/// Mean of each loss over one epoch's batches.
#[derive(Debug, Clone, PartialEq)]
pub struct EpochLosses {
    /// 0-based epoch index within the whole (possibly resumed) run.
    pub epoch: usize,
    pub values: BTreeMap<String, f32>,
}

impl EpochLosses {
    pub fn get(&self, name: &str) -> Option<f32> {
        self.values.get(name).copied()
    }
}

/// Where mini-batches come from: in-memory tensors, or maps encoded on the fly by a caller.
pub trait BatchSource {
    fn len(&self) -> usize;
    fn is_empty(&self) -> bool {
        self.len() == 0
    }
    /// The tensors of samples `indices`, each with a leading batch dimension.
    fn batch(&self, indices: &[usize]) -> Result<Vec<Tensor>>;
}

/// Samples held as tensors with a common leading dimension N.
#[derive(Debug, Clone)]
pub struct TensorSource {
    tensors: Vec<Tensor>,
}

impl TensorSource {
    pub fn new(tensors: Vec<Tensor>) -> Result<Self> {
        let n = tensors
            .first()
            .map(|t| t.dims().first().copied().unwrap_or(0));
        if tensors
            .iter()
            .any(|t| t.dims().first().copied() != n.or(Some(0)))
        {
            return Err(Error::Input(
                "all tensors of a TensorSource need the same leading dimension".into(),
            ));
        }
        Ok(Self { tensors })
    }
}

impl BatchSource for TensorSource {
    fn len(&self) -> usize {
        self.tensors
            .first()
            .and_then(|t| t.dims().first().copied())
            .unwrap_or(0)
    }

    fn batch(&self, indices: &[usize]) -> Result<Vec<Tensor>> {
        let idx: Vec<u32> = indices.iter().map(|&i| i as u32).collect();
        let dev = self
            .tensors
            .first()
            .map(|t| t.device().clone())
            .unwrap_or(Device::Cpu);
        let idx = Tensor::new(idx.as_slice(), &dev)?;
        self.tensors
            .iter()
            .map(|t| Ok(t.index_select(&idx, 0)?))
            .collect()
    }
}

/// A model with its optimiser state, trained one mini-batch at a time.
pub trait Trainer {
    /// Names of the losses [`Trainer::train_batch`] returns, in order.
    fn loss_names(&self) -> Vec<String>;
    fn train_batch(&mut self, batch: &[Tensor]) -> Result<Vec<f32>>;
    /// Writes every parameter set and optimiser state into `dir`.
    fn save_state(&self, dir: &Path) -> Result<()>;
    /// Restores what [`Trainer::save_state`] wrote.
    fn load_state(&mut self, dir: &Path) -> Result<()>;
}

const PROGRESS_FILE: &str = "progress.safetensors";

/// Trains `trainer` on `data` for `cfg.epochs` epochs in total. With `checkpoint`, the state
/// is saved there after every epoch and, if the directory already holds a run, training
/// resumes after its last finished epoch. Returns the losses of all epochs of the run,
/// resumed ones included.
pub fn run_epochs(
    trainer: &mut dyn Trainer,
    data: &dyn BatchSource,
    cfg: &LoopConfig,
    checkpoint: Option<&Path>,
) -> Result<Vec<EpochLosses>> {
    if data.is_empty() {
        return Err(Error::Input("training set is empty".into()));
    }
    if cfg.batch_size == 0 {
        return Err(Error::Config("batch_size must be > 0".into()));
    }
    let names = trainer.loss_names();
    let mut history = match checkpoint {
        Some(dir) if dir.join(PROGRESS_FILE).exists() => {
            trainer.load_state(dir)?;
            load_history(&dir.join(PROGRESS_FILE), &names)?
        }
        _ => Vec::new(),
    };
    let batches_per_epoch = data.len().div_ceil(cfg.batch_size);
    let remaining = cfg.epochs.saturating_sub(history.len());
    let bar = if cfg.progress {
        let b = ProgressBar::new((remaining * batches_per_epoch) as u64);
        if let Ok(style) = ProgressStyle::with_template(
            "{elapsed_precise} [{bar:40}] {pos}/{len} batches, epoch {msg}",
        ) {
            b.set_style(style);
        }
        b
    } else {
        ProgressBar::hidden()
    };
    for epoch in history.len()..cfg.epochs {
        let mut order: Vec<usize> = (0..data.len()).collect();
        order.shuffle(&mut ChaCha8Rng::seed_from_u64(
            cfg.seed.wrapping_add(epoch as u64),
        ));
        let mut sums = vec![0f64; names.len()];
        for chunk in order.chunks(cfg.batch_size) {
            let batch = data.batch(chunk)?;
            let losses = trainer.train_batch(&batch)?;
            for (s, l) in sums.iter_mut().zip(&losses) {
                *s += *l as f64;
            }
            bar.inc(1);
        }
        let values = names
            .iter()
            .zip(&sums)
            .map(|(n, s)| (n.clone(), (s / batches_per_epoch as f64) as f32))
            .collect();
        history.push(EpochLosses { epoch, values });
        bar.set_message(format!("{}/{}", epoch + 1, cfg.epochs));
        if let Some(dir) = checkpoint {
            std::fs::create_dir_all(dir).map_err(|e| Error::ModelFile {
                path: dir.to_path_buf(),
                reason: e.to_string(),
            })?;
            trainer.save_state(dir)?;
            save_history(&dir.join(PROGRESS_FILE), &names, &history)?;
        }
    }
    bar.finish_and_clear();
    Ok(history)
}

fn save_history(path: &Path, names: &[String], history: &[EpochLosses]) -> Result<()> {
    let rows: Vec<f32> = history
        .iter()
        .flat_map(|h| names.iter().map(|n| h.get(n).unwrap_or(f32::NAN)))
        .collect();
    let mut t = std::collections::HashMap::new();
    t.insert(
        "history".to_string(),
        Tensor::from_vec(rows, (history.len(), names.len()), &Device::Cpu)?,
    );
    save_tensors(&t, path)
}

fn load_history(path: &Path, names: &[String]) -> Result<Vec<EpochLosses>> {
    let t = load_tensors(path)?;
    let h = t.get("history").ok_or_else(|| Error::ModelFile {
        path: path.to_path_buf(),
        reason: "no `history` tensor".into(),
    })?;
    let (_, k) = h.dims2()?;
    if k != names.len() {
        return Err(Error::ModelFile {
            path: path.to_path_buf(),
            reason: format!(
                "history has {k} losses per epoch, this trainer has {}",
                names.len()
            ),
        });
    }
    Ok(h.to_vec2::<f32>()?
        .into_iter()
        .enumerate()
        .map(|(epoch, row)| EpochLosses {
            epoch,
            values: names.iter().cloned().zip(row).collect(),
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn balanced_indices_repeat_rare_keys_up_to_an_even_share() {
        // 8 "a", 2 "b", 1 "c": even share 11 / 3 = 3; "b" once (3 / 2 rounds
        // down), "c" capped at 2 copies.
        let keys = ["a", "a", "b", "a", "a", "a", "c", "a", "b", "a", "a"];
        let out = balanced_indices(&keys, 2);
        let count = |k: &str| out.iter().filter(|&&i| keys[i] == k).count();
        assert_eq!((count("a"), count("b"), count("c")), (8, 2, 2));
        assert_eq!(&out[..8], &[0, 1, 3, 4, 5, 7, 9, 10]);
        assert_eq!(&out[8..], &[2, 8, 6, 6]);
        assert!(balanced_indices::<u8>(&[], 4).is_empty());
    }

    #[test]
    fn sources_and_loops_reject_bad_input() -> anyhow::Result<()> {
        let a = Tensor::zeros((3, 2), candle_core::DType::F32, &Device::Cpu)?;
        let b = Tensor::zeros(4, candle_core::DType::F32, &Device::Cpu)?;
        assert!(matches!(
            TensorSource::new(vec![a.clone(), b]),
            Err(Error::Input(_))
        ));
        let src = TensorSource::new(vec![a])?;
        assert_eq!(src.len(), 3);
        assert_eq!(src.batch(&[2, 0])?[0].dims(), &[2, 2]);
        let mut t = crate::train::policy::PolicyTrainer::new(
            &crate::policy::PolicyConfig::tiny(),
            crate::optim::AdamConfig::default(),
            0,
            &Device::Cpu,
        )?;
        let empty = TensorSource::new(vec![])?;
        assert!(matches!(
            run_epochs(&mut t, &empty, &LoopConfig::default(), None),
            Err(Error::Input(_))
        ));
        let zero_batch = LoopConfig {
            batch_size: 0,
            ..LoopConfig::default()
        };
        assert!(matches!(
            run_epochs(&mut t, &src, &zero_batch, None),
            Err(Error::Config(_))
        ));
        // A batch of the wrong arity is a typed error, not a panic.
        assert!(matches!(t.train_batch(&[]), Err(Error::Input(_))));
        Ok(())
    }
}
