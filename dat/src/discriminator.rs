//! Pix2PixHD's multi-scale PatchGAN discriminators D_1, D_2, D_3 (paper equations 1, 4, 5).
//! Each D_k sees the condition s (one-hot map + edges) concatenated with an image at scale
//! 1/2^(k−1); between scales the input is down-sampled by AvgPool(3, 2, 1,
//! count_include_pad = false). Every intermediate output is returned for feature matching.
//!
//! A robot's discriminator is also the cloud's quality filter for images painted in its style
//! ([`MultiscaleDiscriminator::score`]).

use candle_core::{Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::Deserialize;

use crate::checkpoint::{TensorSpecs, specs_of};
use crate::init::{PIX2PIX_INIT, seeded_var_builder};
use crate::nn::{Activation, ConvNormAct, ConvSpec};
use crate::ops;

const LRELU: Activation = Activation::LeakyRelu(0.2);

/// Discriminator hyper-parameters (Pix2PixHD's `ndf`, `n_layers_D`, `num_D`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct DiscriminatorConfig {
    /// Classes of the conditioning one-hot map (the edge channel and RGB come on top).
    pub num_classes: usize,
    pub ndf: usize,
    pub n_layers: usize,
    pub num_d: usize,
}

impl DiscriminatorConfig {
    /// Three scales as equation 5, two layers per PatchGAN: at 16×32 the third scale sees a
    /// 4×8 image, and Candle 0.11's conv2d backward (behind the reference ops) fails on the
    /// 3-layer stack there (it derives the width's output padding from the height).
    pub const fn tiny() -> Self {
        Self {
            num_classes: 20,
            ndf: 4,
            n_layers: 2,
            num_d: 3,
        }
    }

    /// Partner of the `small` generator: ndf 16, three layers per PatchGAN.
    pub const fn small() -> Self {
        Self {
            num_classes: 20,
            ndf: 16,
            n_layers: 3,
            num_d: 3,
        }
    }

    pub const fn two_core() -> Self {
        Self {
            num_classes: 20,
            ndf: 32,
            n_layers: 3,
            num_d: 3,
        }
    }

    pub const fn paper() -> Self {
        Self {
            num_classes: 20,
            ndf: 64,
            n_layers: 3,
            num_d: 3,
        }
    }

    /// Condition (one-hot + edge) plus RGB.
    pub const fn input_channels(&self) -> usize {
        self.num_classes + 1 + 3
    }
}

impl Default for DiscriminatorConfig {
    fn default() -> Self {
        Self::two_core()
    }
}

/// One PatchGAN: 4×4 convs with padding 2; conv s2 (ndf) + LReLU; (n_layers − 1) × [conv s2,
/// ×2 channels, IN, LReLU]; conv s1 ×2, IN, LReLU; conv s1 → 1. Keys `layer.{i}.*`.
#[derive(Debug, Clone)]
pub struct PatchDiscriminator {
    layers: Vec<ConvNormAct>,
}

impl PatchDiscriminator {
    pub fn new(cfg: &DiscriminatorConfig, vb: VarBuilder) -> Result<Self> {
        let spec = |c_in, c_out, stride| ConvSpec {
            c_in,
            c_out,
            kernel: 4,
            stride,
            padding: 2,
            reflect: 0,
        };
        let mut layers = vec![ConvNormAct::new(
            spec(cfg.input_channels(), cfg.ndf, 2),
            false,
            LRELU,
            PIX2PIX_INIT,
            vb.pp("layer.0"),
        )?];
        let mut nf = cfg.ndf;
        for n in 1..=cfg.n_layers {
            let prev = nf;
            nf = (nf * 2).min(512);
            let stride = if n < cfg.n_layers { 2 } else { 1 };
            layers.push(ConvNormAct::new(
                spec(prev, nf, stride),
                true,
                LRELU,
                PIX2PIX_INIT,
                vb.pp(format!("layer.{n}")),
            )?);
        }
        layers.push(ConvNormAct::new(
            spec(nf, 1, 1),
            false,
            Activation::None,
            PIX2PIX_INIT,
            vb.pp(format!("layer.{}", cfg.n_layers + 1)),
        )?);
        Ok(Self { layers })
    }

    /// The output of every layer; the last is the (b, 1, h', w') patch map.
    pub fn features(&self, xs: &Tensor) -> Result<Vec<Tensor>> {
        let mut outs = Vec::with_capacity(self.layers.len());
        let mut xs = xs.clone();
        for l in &self.layers {
            xs = candle_core::Module::forward(l, &xs)?;
            outs.push(xs.clone());
        }
        Ok(outs)
    }
}

/// D_1..D_num_d; key prefix `scale.{k}` with k = 0 at full resolution.
#[derive(Debug, Clone)]
pub struct MultiscaleDiscriminator {
    scales: Vec<PatchDiscriminator>,
}

/// Per scale, the features of every layer (see [`PatchDiscriminator::features`]).
pub type ScaleFeatures = Vec<Vec<Tensor>>;

impl MultiscaleDiscriminator {
    pub fn new(cfg: &DiscriminatorConfig, vb: VarBuilder) -> Result<Self> {
        let scales = (0..cfg.num_d)
            .map(|k| PatchDiscriminator::new(cfg, vb.pp(format!("scale.{k}"))))
            .collect::<Result<_>>()?;
        Ok(Self { scales })
    }

    pub fn tensor_specs(cfg: &DiscriminatorConfig) -> Result<TensorSpecs> {
        let map = VarMap::new();
        Self::new(cfg, seeded_var_builder(&map, 0, &candle_core::Device::Cpu))?;
        Ok(specs_of(&map))
    }

    pub fn num_scales(&self) -> usize {
        self.scales.len()
    }

    /// `condition`: (b, num_classes + 1, h, w); `image`: (b, 3, h, w) in [−1, 1].
    pub fn forward(&self, condition: &Tensor, image: &Tensor) -> Result<ScaleFeatures> {
        let mut xs = Tensor::cat(&[condition, image], 1)?;
        let mut out = Vec::with_capacity(self.scales.len());
        for (k, d) in self.scales.iter().enumerate() {
            if k > 0 {
                xs = ops::avg_pool2d(&xs, 3, 2, 1)?;
            }
            out.push(d.features(&xs)?);
        }
        Ok(out)
    }

    /// Realism score per image, (b,): the mean patch output averaged over scales. LSGAN trains
    /// real images towards 1 and generated ones towards 0, so a threshold near 0.5 separates
    /// them once D is trained.
    pub fn score(&self, condition: &Tensor, image: &Tensor) -> Result<Tensor> {
        let feats = self.forward(condition, image)?;
        let per_scale = feats
            .iter()
            .map(|f| match f.last() {
                Some(last) => last.flatten_from(1)?.mean(1),
                None => candle_core::bail!("discriminator without layers"),
            })
            .collect::<Result<Vec<_>>>()?;
        Tensor::stack(&per_scale, 0)?.mean(0)
    }
}
