//! One epoch of training at a time: each part measures its network on
//! held-out frames between epochs.

use std::time::Instant;

use anyhow::Result;
use parl_dat::train::{BatchSource, EpochLosses, LoopConfig, Trainer, run_epochs};

/// Trains one epoch (0-based `epoch`) on `data` in batches of `batch`,
/// shuffled with `seed + epoch`, with the progress bar: the epoch's losses
/// (`None` if the loop reported none) and its seconds.
pub fn train_epoch(
    trainer: &mut dyn Trainer,
    data: &dyn BatchSource,
    batch: usize,
    seed: u64,
    epoch: usize,
) -> Result<(Option<EpochLosses>, f32)> {
    let started = Instant::now();
    let config = LoopConfig {
        epochs: 1,
        batch_size: batch,
        seed: seed.wrapping_add(epoch as u64),
        progress: true,
    };
    let losses = run_epochs(trainer, data, &config, None)?.pop();
    Ok((losses, started.elapsed().as_secs_f32()))
}
