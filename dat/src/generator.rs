//! The Pix2PixHD global generator, split as the paper's DAT Network needs it (§III-B, Fig. 4):
//! "the same down-sampling layer, but the conversion layer and the up-sampling layer are
//! different". The [`Encoder`] E (7×7 stem + stride-2 down-sampling) is shared by all robots
//! and averaged by FedAvg; the [`StyleHead`] H_i (residual conversion blocks, up-sampling,
//! 7×7 conv to RGB, tanh) stays with robot i. G_i = H_i ∘ E.

use candle_core::{Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::Deserialize;

use crate::checkpoint::{TensorSpecs, specs_of};
use crate::init::{PIX2PIX_INIT, seeded_var_builder};
use crate::nn::{Activation, ConvNormAct, ConvSpec};
use crate::ops::{self, Conv2d, ConvParams, ConvTranspose2d};

/// Generator hyper-parameters (Pix2PixHD's `ngf`, `n_downsample_global`, `n_blocks_global`).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GeneratorConfig {
    /// Semantic classes of the one-hot input (the edge channel comes on top).
    pub num_classes: usize,
    pub ngf: usize,
    pub n_downsampling: usize,
    pub n_blocks: usize,
}

impl GeneratorConfig {
    /// Unit tests: 16×32 images train in milliseconds.
    pub const fn tiny() -> Self {
        Self {
            num_classes: 20,
            ngf: 4,
            n_downsampling: 2,
            n_blocks: 1,
        }
    }

    /// The smallest generator that paints usefully at 64×128: ngf 16, three residual blocks.
    pub const fn small() -> Self {
        Self {
            num_classes: 20,
            ngf: 16,
            n_downsampling: 2,
            n_blocks: 3,
        }
    }

    /// The default at 64×128 on two CPU cores.
    pub const fn two_core() -> Self {
        Self {
            num_classes: 20,
            ngf: 32,
            n_downsampling: 3,
            n_blocks: 4,
        }
    }

    /// Pix2PixHD's global generator.
    pub const fn paper() -> Self {
        Self {
            num_classes: 20,
            ngf: 64,
            n_downsampling: 4,
            n_blocks: 9,
        }
    }

    /// One-hot classes + 1 instance-edge channel.
    pub const fn input_channels(&self) -> usize {
        self.num_classes + 1
    }

    /// Channels of E's output, H's input.
    pub const fn bottleneck_channels(&self) -> usize {
        self.ngf << self.n_downsampling
    }

    /// The generator restores the input size only if both sides divide by 2^n_downsampling.
    pub fn check_resolution(&self, height: usize, width: usize) -> crate::Result<()> {
        let f = 1usize << self.n_downsampling;
        if !height.is_multiple_of(f) || !width.is_multiple_of(f) || height / f < 1 {
            return Err(crate::Error::Config(format!(
                "generator with {} down-samplings needs a resolution divisible by {f}, got {height}x{width}",
                self.n_downsampling
            )));
        }
        Ok(())
    }
}

impl Default for GeneratorConfig {
    fn default() -> Self {
        Self::two_core()
    }
}

/// E: reflection-pad 3, 7×7 conv (ngf), IN, ReLU; then n × [3×3 conv stride 2, ×2 channels,
/// IN, ReLU]. Keys `stem.*`, `down.{i}.*`.
#[derive(Debug, Clone)]
pub struct Encoder {
    stem: ConvNormAct,
    downs: Vec<ConvNormAct>,
}

impl Encoder {
    pub fn new(cfg: &GeneratorConfig, vb: VarBuilder) -> Result<Self> {
        let stem = ConvNormAct::new(
            ConvSpec {
                c_in: cfg.input_channels(),
                c_out: cfg.ngf,
                kernel: 7,
                stride: 1,
                padding: 0,
                reflect: 3,
            },
            true,
            Activation::Relu,
            PIX2PIX_INIT,
            vb.pp("stem"),
        )?;
        let downs = (0..cfg.n_downsampling)
            .map(|i| {
                let c = cfg.ngf << i;
                ConvNormAct::new(
                    ConvSpec {
                        c_in: c,
                        c_out: 2 * c,
                        kernel: 3,
                        stride: 2,
                        padding: 1,
                        reflect: 0,
                    },
                    true,
                    Activation::Relu,
                    PIX2PIX_INIT,
                    vb.pp(format!("down.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        Ok(Self { stem, downs })
    }

    /// Expected names and shapes of E's safetensors file.
    pub fn tensor_specs(cfg: &GeneratorConfig) -> Result<TensorSpecs> {
        let map = VarMap::new();
        Self::new(cfg, seeded_var_builder(&map, 0, &candle_core::Device::Cpu))?;
        Ok(specs_of(&map))
    }
}

impl Module for Encoder {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut xs = self.stem.forward(xs)?;
        for d in &self.downs {
            xs = d.forward(&xs)?;
        }
        Ok(xs)
    }
}

/// Pix2PixHD's residual block: [refl-pad 1, 3×3 conv, IN, ReLU, refl-pad 1, 3×3 conv, IN] + x.
#[derive(Debug, Clone)]
struct ResnetBlock {
    a: ConvNormAct,
    b: ConvNormAct,
}

impl ResnetBlock {
    fn new(c: usize, vb: VarBuilder) -> Result<Self> {
        let spec = ConvSpec {
            c_in: c,
            c_out: c,
            kernel: 3,
            stride: 1,
            padding: 0,
            reflect: 1,
        };
        Ok(Self {
            a: ConvNormAct::new(spec, true, Activation::Relu, PIX2PIX_INIT, vb.pp("a"))?,
            b: ConvNormAct::new(spec, true, Activation::None, PIX2PIX_INIT, vb.pp("b"))?,
        })
    }
}

impl Module for ResnetBlock {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        xs + self.b.forward(&self.a.forward(xs)?)?
    }
}

/// H_i: b residual blocks; n × [3×3 transposed conv stride 2 (output padding 1), ÷2 channels,
/// IN, ReLU]; reflection-pad 3, 7×7 conv → RGB, tanh. Keys `block.{i}.*`, `up.{i}.*`, `out.*`.
#[derive(Debug, Clone)]
pub struct StyleHead {
    blocks: Vec<ResnetBlock>,
    ups: Vec<ConvTranspose2d>,
    out: Conv2d,
}

impl StyleHead {
    pub fn new(cfg: &GeneratorConfig, vb: VarBuilder) -> Result<Self> {
        let c = cfg.bottleneck_channels();
        let blocks = (0..cfg.n_blocks)
            .map(|i| ResnetBlock::new(c, vb.pp(format!("block.{i}"))))
            .collect::<Result<_>>()?;
        let ups = (0..cfg.n_downsampling)
            .map(|i| {
                let c_in = c >> i;
                ConvTranspose2d::new(
                    c_in,
                    c_in / 2,
                    3,
                    ConvParams::new(2, 1).with_output_padding(1),
                    true,
                    PIX2PIX_INIT,
                    vb.pp(format!("up.{i}")),
                )
            })
            .collect::<Result<_>>()?;
        let out = Conv2d::new(
            cfg.ngf,
            3,
            7,
            ConvParams::new(1, 0),
            true,
            PIX2PIX_INIT,
            vb.pp("out"),
        )?;
        Ok(Self { blocks, ups, out })
    }

    /// Expected names and shapes of H's safetensors file.
    pub fn tensor_specs(cfg: &GeneratorConfig) -> Result<TensorSpecs> {
        let map = VarMap::new();
        Self::new(cfg, seeded_var_builder(&map, 0, &candle_core::Device::Cpu))?;
        Ok(specs_of(&map))
    }
}

impl Module for StyleHead {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut xs = xs.clone();
        for b in &self.blocks {
            xs = b.forward(&xs)?;
        }
        for up in &self.ups {
            xs = ops::instance_norm_act(&up.forward(&xs)?, crate::nn::IN_EPS, None)?;
        }
        let xs = ops::reflection_pad2d(&xs, 3)?;
        ops::tanh(&self.out.forward(&xs)?)
    }
}

/// G_i = H_i ∘ E: (b, num_classes + 1, h, w) → (b, 3, h, w) in [−1, 1].
#[derive(Debug, Clone)]
pub struct Generator {
    pub encoder: Encoder,
    pub head: StyleHead,
}

impl Generator {
    /// E and H come from separate builders (separate `VarMap`s / files).
    pub fn new(cfg: &GeneratorConfig, encoder_vb: VarBuilder, head_vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            encoder: Encoder::new(cfg, encoder_vb)?,
            head: StyleHead::new(cfg, head_vb)?,
        })
    }
}

impl Module for Generator {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.head.forward(&self.encoder.forward(xs)?)
    }
}
