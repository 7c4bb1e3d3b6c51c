//! A policy's torques on samples, in batches: what training validates with and evaluation
//! scores.

use std::borrow::Borrow;

use candle_core::{Device, Module, Tensor};
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_sim::dataset::Sample;

use super::data::{DataError, frame_tensor};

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
