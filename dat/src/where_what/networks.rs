//! The networks of Where/What: the scene encoder, the where- and what-generators with their
//! VAE encoders, and the four discriminators (Lee et al. 2018; paper §III-B, equations 2–3).

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::WhereWhatConfig;
use crate::nn::{Activation, ConvNormAct, ConvSpec, Linear, leaky_relu};
use crate::ops::{ConvParams, ConvTranspose2d};

/// Three 4×4 stride-2 convolutions and a global mean: (b, c, h, w) → (b, 4·nf).
#[derive(Debug, Clone)]
pub(super) struct SceneEncoder {
    pub(super) convs: Vec<ConvNormAct>,
}

impl SceneEncoder {
    pub(super) fn new(
        c_in: usize,
        nf: usize,
        layers: usize,
        act: Activation,
        vb: VarBuilder,
    ) -> Result<Self> {
        let mut convs = Vec::new();
        let mut c = c_in;
        for i in 0..layers {
            let c_out = nf << i.min(2);
            convs.push(ConvNormAct::new(
                ConvSpec {
                    c_in: c,
                    c_out,
                    kernel: 4,
                    stride: 2,
                    padding: 1,
                    reflect: 0,
                },
                i > 0,
                act,
                crate::init::PIX2PIX_INIT,
                vb.pp(format!("conv.{i}")),
            )?);
            c = c_out;
        }
        Ok(Self { convs })
    }

    pub(super) fn out_dim(nf: usize, layers: usize) -> usize {
        nf << (layers - 1).min(2)
    }
}

impl Module for SceneEncoder {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let mut xs = xs.clone();
        for c in &self.convs {
            xs = c.forward(&xs)?;
        }
        xs.mean((2, 3))
    }
}

/// G_il: (scene, z, class) → box (s_x, s_y, t_x, t_y) = `init_box` + a learned offset.
/// Keys `enc.*`, `fc.*`, `out.*`.
#[derive(Debug, Clone)]
pub(super) struct WhereGenerator {
    pub(super) enc: SceneEncoder,
    pub(super) fc: Linear,
    pub(super) out: Linear,
    /// A direct path from z to the box, so that proposals are diverse from the start.
    pub(super) z_out: Linear,
    pub(super) init_box: Tensor,
    pub(super) spread: Tensor,
}

/// Initial spread of the noise path per box parameter: translations vary across the frame,
/// scales only a little.
const NOISE_SPREAD: [f32; 4] = [0.1, 0.1, 1.0, 1.0];

impl WhereGenerator {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        let enc = SceneEncoder::new(
            cfg.scene_channels(),
            cfg.nf,
            3,
            Activation::Relu,
            vb.pp("enc"),
        )?;
        let d = SceneEncoder::out_dim(cfg.nf, 3) + cfg.z_dim + cfg.n_insert();
        let fc = Linear::new(d, cfg.hidden, vb.pp("fc"))?;
        let out = Linear::with_init(cfg.hidden, 4, SMALL, Init::Const(0.), vb.pp("out"))?;
        let z_out = Linear::with_init(
            cfg.z_dim,
            4,
            Init::Randn {
                mean: 0.,
                stdev: 0.5 / (cfg.z_dim as f64).sqrt(),
            },
            Init::Const(0.),
            vb.pp("z_out"),
        )?;
        let init_box = Tensor::new(&cfg.init_box.map(|v| v as f32), vb.device())?.unsqueeze(0)?;
        let spread = Tensor::new(&NOISE_SPREAD, vb.device())?.unsqueeze(0)?;
        Ok(Self {
            enc,
            fc,
            out,
            z_out,
            init_box,
            spread,
        })
    }

    pub(super) fn forward(&self, scene: &Tensor, z: &Tensor, class: &Tensor) -> Result<Tensor> {
        let f = self.enc.forward(scene)?;
        let h = self.fc.forward(&Tensor::cat(&[&f, z, class], 1)?)?.relu()?;
        let noise = self.z_out.forward(z)?.broadcast_mul(&self.spread)?;
        (self.out.forward(&h)? + noise)?.broadcast_add(&self.init_box)
    }
}

const SMALL: Init = Init::Randn {
    mean: 0.,
    stdev: 0.02,
};

/// A Gaussian posterior head: features → (μ, log σ²).
#[derive(Debug, Clone)]
pub(super) struct Posterior {
    pub(super) fc: Linear,
    pub(super) mu: Linear,
    pub(super) logvar: Linear,
}

impl Posterior {
    pub(super) fn new(d_in: usize, hidden: usize, z: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc: Linear::new(d_in, hidden, vb.pp("fc"))?,
            mu: Linear::with_init(hidden, z, SMALL, Init::Const(0.), vb.pp("mu"))?,
            logvar: Linear::with_init(hidden, z, SMALL, Init::Const(0.), vb.pp("logvar"))?,
        })
    }

    pub(super) fn forward(&self, xs: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.fc.forward(xs)?.relu()?;
        Ok((
            self.mu.forward(&h)?,
            self.logvar.forward(&h)?.clamp(-8., 8.)?,
        ))
    }
}

/// E_il of the where-VAE: (scene, real box, class) → q(z).
#[derive(Debug, Clone)]
pub(super) struct WhereEncoder {
    pub(super) enc: SceneEncoder,
    pub(super) post: Posterior,
}

impl WhereEncoder {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        let enc = SceneEncoder::new(
            cfg.scene_channels(),
            cfg.nf,
            3,
            Activation::Relu,
            vb.pp("enc"),
        )?;
        let d = SceneEncoder::out_dim(cfg.nf, 3) + 4 + cfg.n_insert();
        Ok(Self {
            enc,
            post: Posterior::new(d, cfg.hidden, cfg.z_dim, vb.pp("post"))?,
        })
    }

    pub(super) fn forward(
        &self,
        scene: &Tensor,
        boxes: &Tensor,
        class: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let f = self.enc.forward(scene)?;
        self.post.forward(&Tensor::cat(&[&f, boxes, class], 1)?)
    }
}

/// G_is: (scene with the box pasted in, z, class) → mask (b, 1, m, m) in (0, 1).
#[derive(Debug, Clone)]
pub(super) struct WhatGenerator {
    pub(super) enc: SceneEncoder,
    pub(super) fc: Linear,
    pub(super) up0: ConvTranspose2d,
    pub(super) up1: ConvTranspose2d,
    pub(super) mask_bias: Tensor,
    pub(super) c0: usize,
    pub(super) m: usize,
}

impl WhatGenerator {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        let c_in = cfg.scene_channels() + cfg.n_insert();
        let enc = SceneEncoder::new(c_in, cfg.nf, 3, Activation::Relu, vb.pp("enc"))?;
        let c0 = 2 * cfg.nf;
        let q = cfg.mask_size / 4;
        let d = SceneEncoder::out_dim(cfg.nf, 3) + cfg.z_dim + cfg.n_insert();
        let fc = Linear::new(d, c0 * q * q, vb.pp("fc"))?;
        let p = ConvParams::new(2, 1);
        let up0 = ConvTranspose2d::new(
            c0,
            c0 / 2,
            4,
            p,
            true,
            crate::init::PIX2PIX_INIT,
            vb.pp("up0"),
        )?;
        let up1 = ConvTranspose2d::new(
            c0 / 2,
            1,
            4,
            p,
            false,
            crate::init::PIX2PIX_INIT,
            vb.pp("up1"),
        )?;
        // Starts near sigmoid(2) ≈ 0.88: an untrained shape fills its box.
        let mask_bias = vb.get_with_hints(1, "mask_bias", Init::Const(2.))?;
        Ok(Self {
            enc,
            fc,
            up0,
            up1,
            mask_bias,
            c0,
            m: cfg.mask_size,
        })
    }

    pub(super) fn forward(&self, scene_box: &Tensor, z: &Tensor, class: &Tensor) -> Result<Tensor> {
        let b = scene_box.dim(0)?;
        let f = self.enc.forward(scene_box)?;
        let q = self.m / 4;
        let h = self.fc.forward(&Tensor::cat(&[&f, z, class], 1)?)?.relu()?;
        let h = h.reshape((b, self.c0, q, q))?;
        let h = self.up0.forward(&h)?.relu()?;
        let logits = self
            .up1
            .forward(&h)?
            .broadcast_add(&self.mask_bias.reshape((1, 1, 1, 1))?)?;
        candle_nn::ops::sigmoid(&logits)
    }
}

/// Convolutions over a (1 + n_classes, m, m) mask with class planes, then a head.
#[derive(Debug, Clone)]
pub(super) struct MaskEncoder {
    pub(super) enc: SceneEncoder,
}

impl MaskEncoder {
    pub(super) fn new(cfg: &WhereWhatConfig, act: Activation, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            enc: SceneEncoder::new(1 + cfg.n_insert(), cfg.nf, 2, act, vb)?,
        })
    }

    pub(super) fn forward(&self, mask: &Tensor, class: &Tensor) -> Result<Tensor> {
        let (b, _, m, _) = mask.dims4()?;
        let planes =
            class
                .reshape((b, class.dim(1)?, 1, 1))?
                .broadcast_as((b, class.dim(1)?, m, m))?;
        self.enc
            .forward(&Tensor::cat(&[mask, &planes.contiguous()?], 1)?)
    }
}

/// E_is of the what-VAE: (real mask, class) → q(z).
#[derive(Debug, Clone)]
pub(super) struct WhatEncoder {
    pub(super) enc: MaskEncoder,
    pub(super) post: Posterior,
}

impl WhatEncoder {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        let enc = MaskEncoder::new(cfg, Activation::Relu, vb.pp("enc"))?;
        let d = SceneEncoder::out_dim(cfg.nf, 2) + cfg.n_insert();
        Ok(Self {
            enc,
            post: Posterior::new(d, cfg.hidden, cfg.z_dim, vb.pp("post"))?,
        })
    }

    pub(super) fn forward(&self, mask: &Tensor, class: &Tensor) -> Result<(Tensor, Tensor)> {
        let f = self.enc.forward(mask, class)?;
        self.post.forward(&Tensor::cat(&[&f, class], 1)?)
    }
}

const LRELU: Activation = Activation::LeakyRelu(0.2);

/// D_layout^box and D_layout^instance: (scene ⧺ class-placed box or instance) → realism.
#[derive(Debug, Clone)]
pub(super) struct LayoutDiscriminator {
    pub(super) enc: SceneEncoder,
    pub(super) out: Linear,
}

impl LayoutDiscriminator {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        let enc = SceneEncoder::new(
            cfg.scene_channels() + cfg.n_insert(),
            cfg.nf,
            3,
            LRELU,
            vb.pp("enc"),
        )?;
        Ok(Self {
            enc,
            out: Linear::new(SceneEncoder::out_dim(cfg.nf, 3), 1, vb.pp("out"))?,
        })
    }

    pub(super) fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.enc.forward(xs)?)
    }
}

/// D_affine: (box, class) → realism.
#[derive(Debug, Clone)]
pub(super) struct AffineDiscriminator {
    pub(super) fc0: Linear,
    pub(super) fc1: Linear,
    pub(super) out: Linear,
}

impl AffineDiscriminator {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(4 + cfg.n_insert(), cfg.hidden, vb.pp("fc0"))?,
            fc1: Linear::new(cfg.hidden, cfg.hidden, vb.pp("fc1"))?,
            out: Linear::new(cfg.hidden, 1, vb.pp("out"))?,
        })
    }

    pub(super) fn forward(&self, boxes: &Tensor, class: &Tensor) -> Result<Tensor> {
        let h = leaky_relu(&self.fc0.forward(&Tensor::cat(&[boxes, class], 1)?)?, 0.2)?;
        let h = leaky_relu(&self.fc1.forward(&h)?, 0.2)?;
        self.out.forward(&h)
    }
}

/// D_shape: (mask, class) → realism.
#[derive(Debug, Clone)]
pub(super) struct ShapeDiscriminator {
    pub(super) enc: MaskEncoder,
    pub(super) out: Linear,
}

impl ShapeDiscriminator {
    pub(super) fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            enc: MaskEncoder::new(cfg, LRELU, vb.pp("enc"))?,
            out: Linear::new(SceneEncoder::out_dim(cfg.nf, 2), 1, vb.pp("out"))?,
        })
    }

    pub(super) fn forward(&self, mask: &Tensor, class: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.enc.forward(mask, class)?)
    }
}
