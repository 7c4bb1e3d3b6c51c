//! Frames of the world (`parl-sim`) as the tensors the networks take.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use parl_dat::encoding::{generator_input, image_from_rgb8};
use parl_sim::environments::{self, Environment};
use parl_sim::frames::{Frame, RecordingConfig, balanced_eval_set, record};

/// Frame size of every measurement (the demo's and the `two_core` preset's).
pub const H: usize = 64;
pub const W: usize = 128;

/// Seed offset of held-out recordings: other worlds than the training drives.
const HELDOUT_SEED: u64 = 0x00c0_ffee;

pub fn env(name: &str) -> Result<Environment> {
    environments::by_name(name).with_context(|| {
        format!(
            "unknown environment {name:?} (known: {:?})",
            environments::ENVIRONMENT_NAMES
        )
    })
}

fn recording(steps_per_frame: usize) -> RecordingConfig {
    RecordingConfig {
        height: H as u32,
        width: W as u32,
        steps_per_frame,
        ..RecordingConfig::default()
    }
}

/// `n` frames of `env`'s own driving, recorded as the demo's robots record their training data.
pub fn train_frames(env: &Environment, seed: u64, n: usize) -> Vec<Frame> {
    record(
        env,
        seed,
        n,
        recording(RecordingConfig::default().steps_per_frame),
    )
}

/// `n` frames of the same driving process in other worlds (another seed), three times sparser
/// in time so that a held-out set of a few hundred frames spans many drives.
pub fn heldout_frames(env: &Environment, seed: u64, n: usize) -> Vec<Frame> {
    let spf = 3 * RecordingConfig::default().steps_per_frame;
    record(env, seed ^ HELDOUT_SEED, n, recording(spf))
}

/// The demo's held-out set: `per_task` frames each of turn, obstacle and straight.
pub fn balanced_frames(env: &Environment, seed: u64, per_task: usize) -> Vec<Frame> {
    balanced_eval_set(
        env,
        seed ^ HELDOUT_SEED ^ 0xba1a,
        per_task,
        H as u32,
        W as u32,
    )
}

/// (n, 3, h, w) in [−1, 1].
pub fn images(frames: &[Frame], dev: &Device) -> Result<Tensor> {
    let items = frames
        .iter()
        .map(|f| image_from_rgb8(f.rgb.as_raw(), H, W, dev))
        .collect::<parl_dat::Result<Vec<_>>>()?;
    Ok(Tensor::stack(&items, 0)?)
}

/// (n, h, w) u32 class ids (255 = ignore), the segmenter's targets.
pub fn labels(frames: &[Frame], dev: &Device) -> Result<Tensor> {
    let flat: Vec<u32> = frames
        .iter()
        .flat_map(|f| f.semantic.as_raw().iter().map(|&c| c as u32))
        .collect();
    Ok(Tensor::from_vec(flat, (frames.len(), H, W), dev)?)
}

/// (n, C + 1, h, w): one-hot semantic map ⧺ instance edges, the generator's condition.
pub fn conditions(frames: &[Frame], num_classes: usize, dev: &Device) -> Result<Tensor> {
    let items = frames
        .iter()
        .map(|f| {
            generator_input(
                f.semantic.as_raw(),
                f.instance.as_raw(),
                H,
                W,
                num_classes,
                dev,
            )
        })
        .collect::<parl_dat::Result<Vec<_>>>()?;
    Ok(Tensor::stack(&items, 0)?)
}

/// (n,) expert torques.
pub fn torques(frames: &[Frame], dev: &Device) -> Result<Tensor> {
    let t: Vec<f32> = frames.iter().map(|f| f.torque).collect();
    Ok(Tensor::from_vec(t, frames.len(), dev)?)
}

/// Semantic map as row-major class ids.
pub fn semantic(f: &Frame) -> Vec<u8> {
    f.semantic.as_raw().clone()
}

/// Instance map as row-major ids widened to u32 (the Where/What input type).
pub fn instances(f: &Frame) -> Vec<u32> {
    f.instance.as_raw().iter().map(|&i| i as u32).collect()
}
