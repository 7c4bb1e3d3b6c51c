//! A policy's torques on frames, in batches: what training validates with,
//! evaluation scores and closed-loop driving steers by.

use std::borrow::Borrow;

use candle_core::{Device, Module, Tensor};
use image::RgbImage;
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_sim::dataset::Sample;

use super::data::{DataError, frame_tensor};

/// Frames per forward pass of [`predict_samples`].
const PREDICT_BATCH: usize = 32;

/// Predicts torques for samples, in batches (offline evaluation).
pub fn predict_samples<S: Borrow<Sample>>(
    net: &PilotNet,
    config: &PolicyConfig,
    samples: &[S],
) -> Result<Vec<f32>, DataError> {
    let mut out = Vec::with_capacity(samples.len());
    for chunk in samples.chunks(PREDICT_BATCH) {
        let frames: Vec<&RgbImage> = chunk.iter().map(|s| &s.borrow().rgb).collect();
        out.extend(predict_frames(net, config, &frames)?);
    }
    Ok(out)
}

/// The torques for `frames`, in one forward pass.
pub fn predict_frames(
    net: &PilotNet,
    config: &PolicyConfig,
    frames: &[&RgbImage],
) -> Result<Vec<f32>, DataError> {
    let device = Device::Cpu;
    let frames = frames
        .iter()
        .map(|rgb| frame_tensor(rgb, config.height, config.width, &device))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(net.forward(&Tensor::stack(&frames, 0)?)?.to_vec1::<f32>()?)
}
