//! A robot's quality filter as the round uses it, exactly as
//! `parl_server::round::steps::paint` scores the images it paints — so a
//! baseline's pass rate is measured by the same judge and threshold as
//! DAT's: the robot's class colours against its calibrated threshold when it
//! uploaded a `style_filter`, else its discriminator D_j (the map as
//! condition, the mean patch output clamped to [0, 1], non-finite = 0)
//! against the round's `filter_threshold`.

use anyhow::{Context, Result};
use candle_core::{Device, Tensor};
use parl_dat::checkpoint::{validate_safetensors, var_builder_from};
use parl_dat::class_colours::StyleFilter;
use parl_dat::discriminator::MultiscaleDiscriminator;
use parl_dat::encoding::{generator_input_batch, image_from_rgb8, planar_from_rgb8};

/// Images judged per forward pass.
const BATCH: usize = 16;

/// One robot's quality filter.
#[derive(Debug)]
pub enum Judge {
    /// Its class colours and calibrated threshold.
    ClassColours(StyleFilter),
    /// Its discriminator, held to the round's threshold.
    Discriminator {
        discriminator: MultiscaleDiscriminator,
        threshold: f32,
        num_classes: usize,
        height: usize,
        width: usize,
    },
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
    /// The filter of a robot: `filter` if it uploaded one, else D_j from its
    /// DISCRIMINATOR safetensors for the round's `model`, held to `threshold`.
    pub fn load(
        model: &parl_dat::Config,
        filter: Option<&StyleFilter>,
        discriminator: &[u8],
        threshold: f32,
        robot: &str,
    ) -> Result<Self> {
        if let Some(f) = filter {
            return Ok(Self::ClassColours(f.clone()));
        }
        let specs = MultiscaleDiscriminator::tensor_specs(&model.discriminator)?;
        let params = validate_safetensors(&specs, discriminator)
            .with_context(|| format!("{robot}'s DISCRIMINATOR"))?;
        let vb = var_builder_from(&params, &specs, &Device::Cpu)?;
        Ok(Self::Discriminator {
            discriminator: MultiscaleDiscriminator::new(&model.discriminator, vb)?,
            threshold,
            num_classes: model.num_classes,
            height: model.height,
            width: model.width,
        })
    }

    /// The score an image must reach.
    pub fn threshold(&self) -> f32 {
        match self {
            Self::ClassColours(f) => f.threshold,
            Self::Discriminator { threshold, .. } => *threshold,
        }
    }

    /// What judges, for a report: `class colours` or `D_j`.
    pub fn name(&self) -> &'static str {
        match self {
            Self::ClassColours(_) => "class colours",
            Self::Discriminator { .. } => "D_j",
        }
    }

    /// The clamped score of each image.
    pub fn scores(&self, items: &[Judged<'_>]) -> Result<Vec<f32>> {
        let (discriminator, num_classes, h, w) = match self {
            Self::ClassColours(f) => {
                return items
                    .iter()
                    .map(|j| {
                        let score = f.colours.score(&planar_from_rgb8(j.rgb), j.semantic)?;
                        Ok(clamp_score(score))
                    })
                    .collect();
            }
            Self::Discriminator {
                discriminator,
                num_classes,
                height,
                width,
                ..
            } => (discriminator, *num_classes, *height, *width),
        };
        let dev = Device::Cpu;
        let mut out = Vec::with_capacity(items.len());
        for batch in items.chunks(BATCH) {
            let pairs: Vec<(&[u8], &[u32])> =
                batch.iter().map(|j| (j.semantic, j.instances)).collect();
            let cond = generator_input_batch(&pairs, h, w, num_classes, &dev)?;
            let frames = batch
                .iter()
                .map(|j| image_from_rgb8(j.rgb, h, w, &dev))
                .collect::<parl_dat::Result<Vec<_>>>()?;
            let scores = discriminator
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
