//! A robot's discriminator D_j as the round's quality filter uses it: the
//! map as condition, the image judged, the mean patch output clamped to
//! [0, 1] (non-finite = 0), exactly as `parl_server::round::steps::paint` scores
//! the images it paints — so a baseline's pass rate is measured by the same
//! judge and threshold as DAT's.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use parl_dat::checkpoint::{validate_safetensors, var_builder_from};
use parl_dat::discriminator::MultiscaleDiscriminator;
use parl_dat::encoding::{generator_input_batch, image_from_rgb8};

/// Images judged per forward pass.
const BATCH: usize = 16;

/// One robot's discriminator.
#[derive(Debug)]
pub struct Judge {
    discriminator: MultiscaleDiscriminator,
    num_classes: usize,
    height: usize,
    width: usize,
}

/// An image with the maps it should show.
#[derive(Debug, Clone, Copy)]
pub struct Judged<'a> {
    /// Interleaved RGB8.
    pub rgb: &'a [u8],
    /// Class ids, row-major.
    pub semantic: &'a [u8],
    /// Instance ids, row-major.
    pub instances: &'a [u32],
}

impl Judge {
    /// D_j from its DISCRIMINATOR safetensors, for the round's `model`.
    pub fn load(model: &parl_dat::Config, bytes: &[u8], robot: &str) -> Result<Self> {
        let specs = MultiscaleDiscriminator::tensor_specs(&model.discriminator)?;
        let params = validate_safetensors(&specs, bytes)
            .with_context(|| format!("{robot}'s DISCRIMINATOR"))?;
        let vb = var_builder_from(&params, &specs, &Device::Cpu)?;
        Ok(Self {
            discriminator: MultiscaleDiscriminator::new(&model.discriminator, vb)?,
            num_classes: model.num_classes,
            height: model.height,
            width: model.width,
        })
    }

    /// D_j's clamped score of each image.
    pub fn scores(&self, items: &[Judged<'_>]) -> Result<Vec<f32>> {
        let dev = Device::Cpu;
        let (h, w) = (self.height, self.width);
        let mut out = Vec::with_capacity(items.len());
        for batch in items.chunks(BATCH) {
            let pairs: Vec<(&[u8], &[u32])> =
                batch.iter().map(|j| (j.semantic, j.instances)).collect();
            let cond = generator_input_batch(&pairs, h, w, self.num_classes, &dev)?;
            let frames = batch
                .iter()
                .map(|j| image_from_rgb8(j.rgb, h, w, &dev))
                .collect::<parl_dat::Result<Vec<_>>>()?;
            let scores = self
                .discriminator
                .score(&cond, &Tensor::stack(&frames, 0)?)?
                .to_vec1::<f32>()?;
            out.extend(scores.into_iter().map(clamp_score));
        }
        Ok(out)
    }
}

/// The cloud's clamp of a raw score.
pub fn clamp_score(score: f32) -> f32 {
    if score.is_finite() {
        score.clamp(0., 1.)
    } else {
        0.
    }
}
