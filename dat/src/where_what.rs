//! Where/What instance insertion (Lee et al. 2018, "Context-aware synthesis and placement of
//! object instances"), the DAT Network's semantic augmentation (paper §III-B, equations 1–3).
//!
//! * **Where** (G_il): an encoder of the semantic map + instance edges, with noise z and the
//!   class, predicts an affine transform of the unit box — scale and translation only (shear
//!   and rotation are masked to 0) — that a spatial transformer ([`crate::spatial`]) places
//!   into the scene.
//! * **What** (G_is): an encoder of the map with that box pasted in, with noise and the
//!   class, feeds a transposed-convolution generator of the instance's shape mask (sigmoid),
//!   placed by the same transform.
//! * **Losses** (equations 2, 3): L_il = L_adv(G_il, D_layout^box) + L_recon(G_il) +
//!   L_sup(G_il, D_affine) and L_is = L_adv(G_is, D_layout^instance) + L_recon(G_is) +
//!   L_sup(G_is, D_shape), all GAN terms LSGAN. The reconstruction paths are VAEs: an encoder
//!   of a *real* instance's box (resp. mask) gives z, from which the generator must rebuild
//!   that box (resp. mask), weight 10, with a KL term, weight 1. Penalties keep the box inside
//!   the image and its scale within bounds.
//!
//! Insertion ([`WhereWhat::insert`]) is learned placement + a validity check: the networks
//! propose a batch of candidates, and the first that (1) is non-empty, (2) lies inside the
//! image, (3) covers no pixel of an existing thing instance and, when
//! `require_support` is set, (4) stands with most of its bottom edge on a supporting class
//! (road for cars, road/sidewalk for people) is written into the maps. The map changes only
//! inside the new instance.
//!
//! One deviation from the identity initialisation of a spatial transformer: the box starts at
//! `init_box` (a small box below the horizon) rather than the whole frame, so that training
//! does not spend its first hundreds of steps shrinking a full-frame box; it is still a pure
//! scale + translation, as the identity-initialised, shear-masked θ of Lee et al. The noise
//! also reaches the box through a direct linear path (`z_out`, translations spread wide,
//! scales narrow), so that an untrained or young module already proposes diverse boxes for
//! the validity check to choose from.

use std::collections::HashMap;
use std::path::Path;

use candle_core::{DType, Device, Module, Result, Tensor};
use candle_nn::{Init, VarBuilder, VarMap};
use rand::{RngCore, SeedableRng};
use rand_chacha::ChaCha8Rng;
use rand_distr::{Distribution, StandardNormal};
use serde::Deserialize;

use crate::checkpoint::{
    TensorSpecs, load_tensors, load_varmap, save_tensors, save_varmap, specs_of,
};
use crate::encoding::generator_input;
use crate::init::seeded_var_builder;
use crate::nn::{Activation, ConvNormAct, ConvSpec, Linear, leaky_relu};
use crate::ops::{ConvParams, ConvTranspose2d};
use crate::optim::{Adam, AdamConfig};
use crate::spatial::place;
use crate::train::Trainer;

/// A class the module can insert.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct InsertClass {
    /// Semantic class id (train id: person 11, car 13).
    pub class: u8,
    /// Class id in new instance ids `instance_class_id * 1000 + k`. PARL's maps use the
    /// semantic (train) id here, as `parl-sim` writes them and the server validates them
    /// (`instance / 1000 == semantic`); Cityscapes files use label ids (person 24, car 26).
    pub instance_class_id: u32,
    /// Classes an instance may stand on (validity rule 4).
    pub support: Vec<u8>,
}

/// Where/What hyper-parameters.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct WhereWhatConfig {
    pub num_classes: usize,
    /// Resolution the networks see the map at (maps are down-sampled, nearest); divisible by 8.
    pub layout_height: usize,
    pub layout_width: usize,
    /// Side of the shape mask on the unit box; divisible by 4.
    pub mask_size: usize,
    pub nf: usize,
    pub z_dim: usize,
    pub hidden: usize,
    pub classes: Vec<InsertClass>,
    /// Classes whose pixels are existing instances a new one must not cover.
    pub occupied_classes: Vec<u8>,
    /// Bounds of the box half-sizes (s_x, s_y), in normalised units (1 = half the frame).
    pub min_scale: f64,
    pub max_scale: f64,
    /// Initial box (s_x, s_y, t_x, t_y).
    pub init_box: [f64; 4],
    pub recon_weight: f64,
    pub kl_weight: f64,
    pub penalty_weight: f64,
    pub adam: AdamConfig,
    /// Candidates proposed per inserted instance.
    pub max_tries: usize,
    pub require_support: bool,
    /// Fraction of the bottom edge that must stand on a supporting class.
    pub support_fraction: f32,
}

impl WhereWhatConfig {
    pub fn tiny() -> Self {
        Self {
            num_classes: 20,
            layout_height: 16,
            layout_width: 32,
            mask_size: 8,
            nf: 8,
            z_dim: 4,
            hidden: 32,
            classes: vec![
                // Lane markings (19, PARL's class appended to Cityscapes' train ids) are
                // painted road surface: a car across a lane line still stands on the road.
                InsertClass {
                    class: 11,
                    instance_class_id: 11,
                    support: vec![0, 1, 19],
                },
                InsertClass {
                    class: 13,
                    instance_class_id: 13,
                    support: vec![0, 19],
                },
            ],
            occupied_classes: (11..=18).collect(),
            min_scale: 0.03,
            max_scale: 0.5,
            init_box: [0.12, 0.12, 0., 0.4],
            recon_weight: 10.,
            kl_weight: 1.,
            penalty_weight: 10.,
            adam: AdamConfig::pix2pix().with_lr(2e-3),
            max_tries: 32,
            require_support: true,
            support_fraction: 0.5,
        }
    }

    pub fn two_core() -> Self {
        Self {
            layout_height: 32,
            layout_width: 64,
            mask_size: 16,
            nf: 16,
            z_dim: 8,
            hidden: 64,
            ..Self::tiny()
        }
    }

    pub fn paper() -> Self {
        Self {
            layout_height: 128,
            layout_width: 256,
            mask_size: 32,
            nf: 32,
            z_dim: 16,
            hidden: 128,
            adam: AdamConfig::pix2pix(),
            ..Self::tiny()
        }
    }

    fn scene_channels(&self) -> usize {
        self.num_classes + 1
    }

    fn n_insert(&self) -> usize {
        self.classes.len()
    }

    /// Index of `class` in [`Self::classes`].
    pub fn class_index(&self, class: u8) -> crate::Result<usize> {
        self.classes
            .iter()
            .position(|c| c.class == class)
            .ok_or_else(|| crate::Error::Input(format!("class {class} is not an insertable class")))
    }
}

impl Default for WhereWhatConfig {
    fn default() -> Self {
        Self::two_core()
    }
}

/// Three 4×4 stride-2 convolutions and a global mean: (b, c, h, w) → (b, 4·nf).
#[derive(Debug, Clone)]
struct SceneEncoder {
    convs: Vec<ConvNormAct>,
}

impl SceneEncoder {
    fn new(c_in: usize, nf: usize, layers: usize, act: Activation, vb: VarBuilder) -> Result<Self> {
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

    fn out_dim(nf: usize, layers: usize) -> usize {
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
struct WhereGenerator {
    enc: SceneEncoder,
    fc: Linear,
    out: Linear,
    /// A direct path from z to the box, so that proposals are diverse from the start.
    z_out: Linear,
    init_box: Tensor,
    spread: Tensor,
}

/// Initial spread of the noise path per box parameter: translations vary across the frame,
/// scales only a little.
const NOISE_SPREAD: [f32; 4] = [0.1, 0.1, 1.0, 1.0];

impl WhereGenerator {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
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

    fn forward(&self, scene: &Tensor, z: &Tensor, class: &Tensor) -> Result<Tensor> {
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
struct Posterior {
    fc: Linear,
    mu: Linear,
    logvar: Linear,
}

impl Posterior {
    fn new(d_in: usize, hidden: usize, z: usize, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc: Linear::new(d_in, hidden, vb.pp("fc"))?,
            mu: Linear::with_init(hidden, z, SMALL, Init::Const(0.), vb.pp("mu"))?,
            logvar: Linear::with_init(hidden, z, SMALL, Init::Const(0.), vb.pp("logvar"))?,
        })
    }

    fn forward(&self, xs: &Tensor) -> Result<(Tensor, Tensor)> {
        let h = self.fc.forward(xs)?.relu()?;
        Ok((
            self.mu.forward(&h)?,
            self.logvar.forward(&h)?.clamp(-8., 8.)?,
        ))
    }
}

/// E_il of the where-VAE: (scene, real box, class) → q(z).
#[derive(Debug, Clone)]
struct WhereEncoder {
    enc: SceneEncoder,
    post: Posterior,
}

impl WhereEncoder {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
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

    fn forward(&self, scene: &Tensor, boxes: &Tensor, class: &Tensor) -> Result<(Tensor, Tensor)> {
        let f = self.enc.forward(scene)?;
        self.post.forward(&Tensor::cat(&[&f, boxes, class], 1)?)
    }
}

/// G_is: (scene with the box pasted in, z, class) → mask (b, 1, m, m) in (0, 1).
#[derive(Debug, Clone)]
struct WhatGenerator {
    enc: SceneEncoder,
    fc: Linear,
    up0: ConvTranspose2d,
    up1: ConvTranspose2d,
    mask_bias: Tensor,
    c0: usize,
    m: usize,
}

impl WhatGenerator {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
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

    fn forward(&self, scene_box: &Tensor, z: &Tensor, class: &Tensor) -> Result<Tensor> {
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
struct MaskEncoder {
    enc: SceneEncoder,
}

impl MaskEncoder {
    fn new(cfg: &WhereWhatConfig, act: Activation, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            enc: SceneEncoder::new(1 + cfg.n_insert(), cfg.nf, 2, act, vb)?,
        })
    }

    fn forward(&self, mask: &Tensor, class: &Tensor) -> Result<Tensor> {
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
struct WhatEncoder {
    enc: MaskEncoder,
    post: Posterior,
}

impl WhatEncoder {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        let enc = MaskEncoder::new(cfg, Activation::Relu, vb.pp("enc"))?;
        let d = SceneEncoder::out_dim(cfg.nf, 2) + cfg.n_insert();
        Ok(Self {
            enc,
            post: Posterior::new(d, cfg.hidden, cfg.z_dim, vb.pp("post"))?,
        })
    }

    fn forward(&self, mask: &Tensor, class: &Tensor) -> Result<(Tensor, Tensor)> {
        let f = self.enc.forward(mask, class)?;
        self.post.forward(&Tensor::cat(&[&f, class], 1)?)
    }
}

const LRELU: Activation = Activation::LeakyRelu(0.2);

/// D_layout^box and D_layout^instance: (scene ⧺ class-placed box or instance) → realism.
#[derive(Debug, Clone)]
struct LayoutDiscriminator {
    enc: SceneEncoder,
    out: Linear,
}

impl LayoutDiscriminator {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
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

    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.enc.forward(xs)?)
    }
}

/// D_affine: (box, class) → realism.
#[derive(Debug, Clone)]
struct AffineDiscriminator {
    fc0: Linear,
    fc1: Linear,
    out: Linear,
}

impl AffineDiscriminator {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            fc0: Linear::new(4 + cfg.n_insert(), cfg.hidden, vb.pp("fc0"))?,
            fc1: Linear::new(cfg.hidden, cfg.hidden, vb.pp("fc1"))?,
            out: Linear::new(cfg.hidden, 1, vb.pp("out"))?,
        })
    }

    fn forward(&self, boxes: &Tensor, class: &Tensor) -> Result<Tensor> {
        let h = leaky_relu(&self.fc0.forward(&Tensor::cat(&[boxes, class], 1)?)?, 0.2)?;
        let h = leaky_relu(&self.fc1.forward(&h)?, 0.2)?;
        self.out.forward(&h)
    }
}

/// D_shape: (mask, class) → realism.
#[derive(Debug, Clone)]
struct ShapeDiscriminator {
    enc: MaskEncoder,
    out: Linear,
}

impl ShapeDiscriminator {
    fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            enc: MaskEncoder::new(cfg, LRELU, vb.pp("enc"))?,
            out: Linear::new(SceneEncoder::out_dim(cfg.nf, 2), 1, vb.pp("out"))?,
        })
    }

    fn forward(&self, mask: &Tensor, class: &Tensor) -> Result<Tensor> {
        self.out.forward(&self.enc.forward(mask, class)?)
    }
}

/// The four generators/encoders; keys `where.*`, `where_vae.*`, `what.*`, `what_vae.*`.
#[derive(Debug, Clone)]
pub struct WhereWhat {
    where_gen: WhereGenerator,
    where_vae: WhereEncoder,
    what_gen: WhatGenerator,
    what_vae: WhatEncoder,
    cfg: WhereWhatConfig,
}

/// The four discriminators; keys `layout_box.*`, `affine.*`, `shape.*`, `layout_instance.*`.
#[derive(Debug, Clone)]
pub struct WhereWhatDiscriminators {
    layout_box: LayoutDiscriminator,
    affine: AffineDiscriminator,
    shape: ShapeDiscriminator,
    layout_instance: LayoutDiscriminator,
}

impl WhereWhatDiscriminators {
    pub fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        Ok(Self {
            layout_box: LayoutDiscriminator::new(cfg, vb.pp("layout_box"))?,
            affine: AffineDiscriminator::new(cfg, vb.pp("affine"))?,
            shape: ShapeDiscriminator::new(cfg, vb.pp("shape"))?,
            layout_instance: LayoutDiscriminator::new(cfg, vb.pp("layout_instance"))?,
        })
    }
}

/// Σ_batch mean of the KL divergence of N(μ, σ²) from N(0, 1).
fn kl_divergence(mu: &Tensor, logvar: &Tensor) -> Result<Tensor> {
    let t = ((mu.sqr()? + logvar.exp()?)? - logvar)?;
    ((t - 1.)? * 0.5)?.sum(1)?.mean_all()
}

fn lsgan(pred: &Tensor, target: f64) -> Result<Tensor> {
    (pred - target)?.sqr()?.mean_all()
}

/// A mask (b, 1, h, w) spread into the class channels (b, n_classes, h, w).
fn class_planes(mask: &Tensor, class: &Tensor) -> Result<Tensor> {
    let (b, n) = class.dims2()?;
    mask.broadcast_mul(&class.reshape((b, n, 1, 1))?)
}

/// One batch of real instances, as the training loop feeds it.
#[derive(Debug, Clone)]
pub struct InstanceBatch {
    /// The map with the instance erased, one-hot ⧺ edges at layout resolution.
    pub scene: Tensor,
    /// The instance's box (s_x, s_y, t_x, t_y).
    pub boxes: Tensor,
    /// The instance's shape on its box, (b, 1, m, m).
    pub masks: Tensor,
    /// One-hot of the class among the insertable classes, (b, n).
    pub class: Tensor,
}

/// Every term of the objective for one batch.
#[derive(Debug, Clone)]
pub struct WhereWhatLosses {
    pub generator: Tensor,
    pub discriminator: Tensor,
    pub parts: Vec<(&'static str, Tensor)>,
}

impl WhereWhat {
    pub fn new(cfg: &WhereWhatConfig, vb: VarBuilder) -> Result<Self> {
        if !cfg.layout_height.is_multiple_of(8)
            || !cfg.layout_width.is_multiple_of(8)
            || !cfg.mask_size.is_multiple_of(4)
        {
            candle_core::bail!(
                "Where/What needs a layout resolution divisible by 8 and a mask size divisible by 4, got {}x{} and {}",
                cfg.layout_height,
                cfg.layout_width,
                cfg.mask_size
            )
        }
        Ok(Self {
            where_gen: WhereGenerator::new(cfg, vb.pp("where"))?,
            where_vae: WhereEncoder::new(cfg, vb.pp("where_vae"))?,
            what_gen: WhatGenerator::new(cfg, vb.pp("what"))?,
            what_vae: WhatEncoder::new(cfg, vb.pp("what_vae"))?,
            cfg: cfg.clone(),
        })
    }

    /// Expected names and shapes of the generator file and the discriminator file.
    pub fn tensor_specs(cfg: &WhereWhatConfig) -> Result<(TensorSpecs, TensorSpecs)> {
        let (g, d) = (VarMap::new(), VarMap::new());
        Self::new(cfg, seeded_var_builder(&g, 0, &Device::Cpu))?;
        WhereWhatDiscriminators::new(cfg, seeded_var_builder(&d, 0, &Device::Cpu))?;
        Ok((specs_of(&g), specs_of(&d)))
    }

    pub fn config(&self) -> &WhereWhatConfig {
        &self.cfg
    }

    /// The same networks with other insertion settings (`max_tries`, `require_support`,
    /// `support_fraction`, `occupied_classes`); the architecture fields must not change.
    pub fn with_config(&self, cfg: &WhereWhatConfig) -> Self {
        Self {
            cfg: cfg.clone(),
            ..self.clone()
        }
    }

    /// The scene with a box or an instance pasted into its class channel.
    fn with_layer(&self, scene: &Tensor, layer: &Tensor, class: &Tensor) -> Result<Tensor> {
        Tensor::cat(&[scene, &class_planes(layer, class)?], 1)
    }

    fn box_layer(&self, boxes: &Tensor) -> Result<Tensor> {
        let b = boxes.dim(0)?;
        let m = self.cfg.mask_size;
        let ones = Tensor::ones((b, 1, m, m), DType::F32, boxes.device())?;
        place(
            &ones,
            &self.safe_boxes(boxes)?,
            self.cfg.layout_height,
            self.cfg.layout_width,
        )
    }

    /// Keeps the scales away from 0 before the transform is inverted.
    fn safe_boxes(&self, boxes: &Tensor) -> Result<Tensor> {
        let s = boxes.narrow(1, 0, 2)?.clamp(0.01, 4.)?;
        Tensor::cat(&[&s, &boxes.narrow(1, 2, 2)?], 1)
    }

    /// Proposes boxes and masks for `scene` (b, C + 1, lh, lw): the where-module's boxes
    /// and the what-module's shapes in them.
    pub fn propose(
        &self,
        scene: &Tensor,
        class: &Tensor,
        z_where: &Tensor,
        z_what: &Tensor,
    ) -> Result<(Tensor, Tensor)> {
        let boxes = self.where_gen.forward(scene, z_where, class)?;
        let scene_box = self.with_layer(scene, &self.box_layer(&boxes)?, class)?;
        let masks = self.what_gen.forward(&scene_box, z_what, class)?;
        Ok((boxes, masks))
    }

    /// Equations 2 and 3 on a batch of real instances. `noise` draws the N(0, 1) samples.
    pub fn losses(
        &self,
        d: &WhereWhatDiscriminators,
        batch: &InstanceBatch,
        noise: &mut dyn FnMut(usize) -> Result<Tensor>,
    ) -> Result<WhereWhatLosses> {
        let cfg = &self.cfg;
        let InstanceBatch {
            scene,
            boxes,
            masks,
            class,
        } = batch;
        let (lh, lw) = (cfg.layout_height, cfg.layout_width);
        let b = scene.dim(0)?;

        // Where, unsupervised path: z ~ N(0, 1) → box, judged by D_layout^box and D_affine.
        let fake_boxes = self.where_gen.forward(scene, &noise(b)?, class)?;
        let fake_box_layer = self.box_layer(&fake_boxes)?;
        let real_box_layer = self.box_layer(boxes)?;
        let fake_layout = self.with_layer(scene, &fake_box_layer, class)?;
        let real_layout = self.with_layer(scene, &real_box_layer, class)?;
        let g_adv_box = lsgan(&d.layout_box.forward(&fake_layout)?, 1.)?;
        let g_sup_affine = lsgan(&d.affine.forward(&fake_boxes, class)?, 1.)?;
        // Where, reconstruction path (VAE): a real box → z → the same box.
        let (mu_w, lv_w) = self.where_vae.forward(scene, boxes, class)?;
        let z_w = (&mu_w + ((&lv_w * 0.5)?.exp()? * noise(b)?)?)?;
        let rec_boxes = self.where_gen.forward(scene, &z_w, class)?;
        let recon_box = (rec_boxes - boxes)?.abs()?.mean_all()?;
        let kl_w = kl_divergence(&mu_w, &lv_w)?;
        // Penalties: the box stays inside the image, its scale inside [min, max].
        let s = fake_boxes.narrow(1, 0, 2)?;
        let t = fake_boxes.narrow(1, 2, 2)?;
        let outside = ((t.abs()? + &s)? - 1.)?.relu()?;
        let too_small = (s.neg()? + cfg.min_scale)?.relu()?;
        let too_large = (&s - cfg.max_scale)?.relu()?;
        let penalty = ((outside + too_small)? + too_large)?.sum(1)?.mean_all()?;

        // What, conditioned on the real box: shape judged by D_shape and, placed, by
        // D_layout^instance; reconstruction of the real shape through the VAE.
        let fake_masks = self.what_gen.forward(&real_layout, &noise(b)?, class)?;
        let g_sup_shape = lsgan(&d.shape.forward(&fake_masks, class)?, 1.)?;
        let safe_real = self.safe_boxes(boxes)?;
        let fake_inst = self.with_layer(scene, &place(&fake_masks, &safe_real, lh, lw)?, class)?;
        let real_inst = self.with_layer(scene, &place(masks, &safe_real, lh, lw)?, class)?;
        let g_adv_inst = lsgan(&d.layout_instance.forward(&fake_inst)?, 1.)?;
        let (mu_s, lv_s) = self.what_vae.forward(masks, class)?;
        let z_s = (&mu_s + ((&lv_s * 0.5)?.exp()? * noise(b)?)?)?;
        let rec_masks = self.what_gen.forward(&real_layout, &z_s, class)?;
        let recon_mask = (rec_masks - masks)?.abs()?.mean_all()?;
        let kl_s = kl_divergence(&mu_s, &lv_s)?;

        let l_il = (((&g_adv_box + &g_sup_affine)?
            + ((&recon_box * cfg.recon_weight)? + (&kl_w * cfg.kl_weight)?)?)?
            + (&penalty * cfg.penalty_weight)?)?;
        let l_is = ((&g_adv_inst + &g_sup_shape)?
            + ((&recon_mask * cfg.recon_weight)? + (&kl_s * cfg.kl_weight)?)?)?;
        let generator = (l_il + l_is)?;

        let d_pair = |real: Tensor, fake: Tensor| -> Result<Tensor> {
            (lsgan(&real, 1.)? + lsgan(&fake, 0.)?)? * 0.5
        };
        let d_box = d_pair(
            d.layout_box.forward(&real_layout)?,
            d.layout_box.forward(&fake_layout.detach())?,
        )?;
        let d_affine = d_pair(
            d.affine.forward(boxes, class)?,
            d.affine.forward(&fake_boxes.detach(), class)?,
        )?;
        let d_shape = d_pair(
            d.shape.forward(masks, class)?,
            d.shape.forward(&fake_masks.detach(), class)?,
        )?;
        let d_inst = d_pair(
            d.layout_instance.forward(&real_inst)?,
            d.layout_instance.forward(&fake_inst.detach())?,
        )?;
        let discriminator = (((&d_box + &d_affine)? + &d_shape)? + &d_inst)?;

        Ok(WhereWhatLosses {
            generator,
            discriminator,
            parts: vec![
                ("g_adv_box", g_adv_box),
                ("g_sup_affine", g_sup_affine),
                ("recon_box", recon_box),
                ("kl_where", kl_w),
                ("penalty", penalty),
                ("g_adv_instance", g_adv_inst),
                ("g_sup_shape", g_sup_shape),
                ("recon_mask", recon_mask),
                ("kl_what", kl_s),
                ("d_layout_box", d_box),
                ("d_affine", d_affine),
                ("d_shape", d_shape),
                ("d_layout_instance", d_inst),
            ],
        })
    }
}

/// N(0, 1) noise of shape (n, z_dim) from a seeded stream.
fn gaussian(rng: &mut dyn RngCore, n: usize, z: usize, device: &Device) -> Result<Tensor> {
    let v: Vec<f32> = (0..n * z).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_vec(v, (n, z), device)
}

fn check_map_len(what: &'static str, got: usize, height: usize, width: usize) -> crate::Result<()> {
    if got != height * width {
        return Err(crate::Error::MapSize {
            what,
            height,
            width,
            expected: height * width,
            got,
        });
    }
    Ok(())
}

/// Nearest-neighbour resampling (pixel centres) of a row-major map.
pub fn resample_nearest<T: Copy>(
    src: &[T],
    height: usize,
    width: usize,
    out_h: usize,
    out_w: usize,
) -> Vec<T> {
    let mut out = Vec::with_capacity(out_h * out_w);
    for y in 0..out_h {
        let sy = ((y * 2 + 1) * height / (2 * out_h)).min(height - 1);
        for x in 0..out_w {
            let sx = ((x * 2 + 1) * width / (2 * out_w)).min(width - 1);
            out.push(src[sy * width + sx]);
        }
    }
    out
}

/// The Where/What input of a map: one-hot ⧺ instance edges at layout resolution,
/// (C + 1, lh, lw).
pub fn scene_tensor(
    cfg: &WhereWhatConfig,
    semantic: &[u8],
    instances: &[u32],
    height: usize,
    width: usize,
    device: &Device,
) -> crate::Result<Tensor> {
    check_map_len("semantic map", semantic.len(), height, width)?;
    check_map_len("instance map", instances.len(), height, width)?;
    let (lh, lw) = (cfg.layout_height, cfg.layout_width);
    let sem = resample_nearest(semantic, height, width, lh, lw);
    let inst = resample_nearest(instances, height, width, lh, lw);
    generator_input(&sem, &inst, lh, lw, cfg.num_classes, device)
}

/// A real instance of an insertable class, as the reconstruction path and the "real" side of
/// the discriminators see it.
#[derive(Debug, Clone)]
pub struct RealInstance {
    /// The map with this instance erased (see [`erase_instance`]), (C + 1, lh, lw).
    pub scene: Tensor,
    /// (s_x, s_y, t_x, t_y) of its bounding box.
    pub boxes: [f32; 4],
    /// Its shape on the box, m·m row-major in {0, 1}.
    pub mask: Vec<f32>,
    pub class_index: usize,
}

/// Pixel lists of the thing instances (ids ≥ 1000) of a map, by id.
fn instance_pixels(instances: &[u32]) -> Vec<(u32, Vec<usize>)> {
    let mut by_id: HashMap<u32, Vec<usize>> = HashMap::new();
    for (p, &id) in instances.iter().enumerate() {
        if id >= 1000 {
            by_id.entry(id).or_default().push(p);
        }
    }
    let mut v: Vec<_> = by_id.into_iter().collect();
    v.sort_by_key(|(id, _)| *id);
    v
}

/// Removes one instance from the maps: each of its pixels takes the labels of the nearest
/// pixel below it in its column that is not part of the instance (above it if none), as
/// the ground an object stands on continues under it.
pub fn erase_instance(semantic: &mut [u8], instances: &mut [u32], width: usize, id: u32) {
    let height = semantic.len() / width.max(1);
    for x in 0..width {
        for y in 0..height {
            let p = y * width + x;
            if instances[p] != id {
                continue;
            }
            let below = (y + 1..height)
                .map(|yy| yy * width + x)
                .find(|&q| instances[q] != id);
            let above = (0..y)
                .rev()
                .map(|yy| yy * width + x)
                .find(|&q| instances[q] != id);
            if let Some(q) = below.or(above) {
                semantic[p] = semantic[q];
                instances[p] = instances[q];
            } else {
                semantic[p] = crate::encoding::IGNORE;
                instances[p] = 0;
            }
        }
    }
}

/// Every instance of an insertable class in a map (with at least 4 pixels).
pub fn real_instances(
    cfg: &WhereWhatConfig,
    semantic: &[u8],
    instances: &[u32],
    height: usize,
    width: usize,
    device: &Device,
) -> crate::Result<Vec<RealInstance>> {
    check_map_len("semantic map", semantic.len(), height, width)?;
    check_map_len("instance map", instances.len(), height, width)?;
    let m = cfg.mask_size;
    let mut out = Vec::new();
    for (id, pixels) in instance_pixels(instances) {
        if pixels.len() < 4 {
            continue;
        }
        let mut counts = [0usize; 256];
        pixels
            .iter()
            .for_each(|&p| counts[semantic[p] as usize] += 1);
        let class = (0..256).max_by_key(|&c| counts[c]).unwrap_or(0) as u8;
        let Ok(class_index) = cfg.class_index(class) else {
            continue;
        };
        let (mut y0, mut y1, mut x0, mut x1) = (usize::MAX, 0, usize::MAX, 0);
        for &p in &pixels {
            let (y, x) = (p / width, p % width);
            (y0, y1, x0, x1) = (y0.min(y), y1.max(y), x0.min(x), x1.max(x));
        }
        let (bh, bw) = (y1 + 1 - y0, x1 + 1 - x0);
        let boxes = [
            bw as f32 / width as f32,
            bh as f32 / height as f32,
            (2 * x0 + bw) as f32 / width as f32 - 1.,
            (2 * y0 + bh) as f32 / height as f32 - 1.,
        ];
        let mut mask = vec![0f32; m * m];
        for i in 0..m {
            let y = y0 + ((2 * i + 1) * bh / (2 * m)).min(bh - 1);
            for j in 0..m {
                let x = x0 + ((2 * j + 1) * bw / (2 * m)).min(bw - 1);
                if instances[y * width + x] == id {
                    mask[i * m + j] = 1.;
                }
            }
        }
        let (mut sem, mut inst) = (semantic.to_vec(), instances.to_vec());
        erase_instance(&mut sem, &mut inst, width, id);
        let scene = scene_tensor(cfg, &sem, &inst, height, width, device)?;
        out.push(RealInstance {
            scene,
            boxes,
            mask,
            class_index,
        });
    }
    Ok(out)
}

/// Stacks real instances into the training loop's tensors [scene, boxes, masks, class].
pub fn instance_tensors(
    cfg: &WhereWhatConfig,
    items: &[RealInstance],
    device: &Device,
) -> crate::Result<Vec<Tensor>> {
    if items.is_empty() {
        return Err(crate::Error::Input(
            "no instances of an insertable class".into(),
        ));
    }
    let m = cfg.mask_size;
    let n = cfg.n_insert();
    let scenes = Tensor::stack(
        &items.iter().map(|i| i.scene.clone()).collect::<Vec<_>>(),
        0,
    )?;
    let boxes: Vec<f32> = items.iter().flat_map(|i| i.boxes).collect();
    let masks: Vec<f32> = items.iter().flat_map(|i| i.mask.iter().copied()).collect();
    let mut class = vec![0f32; items.len() * n];
    items
        .iter()
        .enumerate()
        .for_each(|(k, i)| class[k * n + i.class_index] = 1.);
    Ok(vec![
        scenes,
        Tensor::from_vec(boxes, (items.len(), 4), device)?,
        Tensor::from_vec(masks, (items.len(), 1, m, m), device)?,
        Tensor::from_vec(class, (items.len(), n), device)?,
    ])
}

/// One inserted instance.
#[derive(Debug, Clone, PartialEq)]
pub struct InsertedInstance {
    pub id: u32,
    pub class: u8,
    pub pixels: usize,
    /// (s_x, s_y, t_x, t_y) the where-module chose.
    pub boxes: [f32; 4],
}

/// The maps after insertion.
#[derive(Debug, Clone)]
pub struct Insertion {
    pub semantic: Vec<u8>,
    pub instances: Vec<u32>,
    pub inserted: Vec<InsertedInstance>,
    /// Candidates the validity check rejected, by rule.
    pub rejected: Rejections,
}

/// Counts of rejected candidates per validity rule (see the module docs).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Rejections {
    pub empty: usize,
    pub outside_image: usize,
    pub overlap: usize,
    pub no_support: usize,
}

impl Rejections {
    pub fn total(&self) -> usize {
        self.empty + self.outside_image + self.overlap + self.no_support
    }

    fn count(&mut self, r: Rejection) {
        match r {
            Rejection::Empty => self.empty += 1,
            Rejection::OutsideImage => self.outside_image += 1,
            Rejection::Overlap => self.overlap += 1,
            Rejection::NoSupport => self.no_support += 1,
        }
    }
}

/// Why a candidate was rejected (validity rules 1–4 of the module docs).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Rejection {
    Empty,
    OutsideImage,
    Overlap,
    NoSupport,
}

impl WhereWhat {
    /// Inserts up to `k` new instances of `class` into the maps, one at a time (each sees the
    /// ones before it); an instance for which no candidate passes the validity check is
    /// skipped.
    #[allow(clippy::too_many_arguments)]
    pub fn insert(
        &self,
        semantic: &[u8],
        instances: &[u32],
        height: usize,
        width: usize,
        class: u8,
        k: usize,
        rng: &mut dyn RngCore,
    ) -> crate::Result<Insertion> {
        check_map_len("semantic map", semantic.len(), height, width)?;
        check_map_len("instance map", instances.len(), height, width)?;
        let ci = self.cfg.class_index(class)?;
        let spec = &self.cfg.classes[ci];
        let device = self.where_gen.init_box.device().clone();
        let tries = self.cfg.max_tries.max(1);
        let n = self.cfg.n_insert();
        let mut one_hot = vec![0f32; tries * n];
        (0..tries).for_each(|t| one_hot[t * n + ci] = 1.);
        let class_t = Tensor::from_vec(one_hot, (tries, n), &device)?;
        let mut out = Insertion {
            semantic: semantic.to_vec(),
            instances: instances.to_vec(),
            inserted: Vec::new(),
            rejected: Rejections::default(),
        };
        for _ in 0..k {
            let scene = scene_tensor(
                &self.cfg,
                &out.semantic,
                &out.instances,
                height,
                width,
                &device,
            )?;
            let scene = scene
                .unsqueeze(0)?
                .broadcast_as((
                    tries,
                    self.cfg.scene_channels(),
                    self.cfg.layout_height,
                    self.cfg.layout_width,
                ))?
                .contiguous()?;
            let z_w = gaussian(rng, tries, self.cfg.z_dim, &device)?;
            let z_s = gaussian(rng, tries, self.cfg.z_dim, &device)?;
            let (boxes, masks) = self.propose(&scene, &class_t, &z_w, &z_s)?;
            let placed = place(&masks, &self.safe_boxes(&boxes)?, height, width)?;
            let placed = placed.reshape((tries, height * width))?.to_vec2::<f32>()?;
            let boxes = boxes.to_vec2::<f32>()?;
            let mut accepted = None;
            for t in 0..tries {
                let pixels: Vec<usize> = (0..height * width)
                    .filter(|&p| placed[t][p] > 0.5)
                    .collect();
                match self.validate(&out, &pixels, &boxes[t], spec, width) {
                    Ok(()) => {
                        accepted = Some((t, pixels));
                        break;
                    }
                    Err(r) => out.rejected.count(r),
                }
            }
            let Some((t, pixels)) = accepted else {
                continue;
            };
            let id = next_instance_id(&out.instances, spec.instance_class_id);
            for &p in &pixels {
                out.semantic[p] = class;
                out.instances[p] = id;
            }
            out.inserted.push(InsertedInstance {
                id,
                class,
                pixels: pixels.len(),
                boxes: [boxes[t][0], boxes[t][1], boxes[t][2], boxes[t][3]],
            });
        }
        Ok(out)
    }

    fn validate(
        &self,
        maps: &Insertion,
        pixels: &[usize],
        b: &[f32],
        spec: &InsertClass,
        width: usize,
    ) -> std::result::Result<(), Rejection> {
        if pixels.len() < 2 {
            return Err(Rejection::Empty);
        }
        let tol = 0.02;
        if b[0] <= 0. || b[1] <= 0. || b[2].abs() + b[0] > 1. + tol || b[3].abs() + b[1] > 1. + tol
        {
            return Err(Rejection::OutsideImage);
        }
        let occupied = |p: usize| {
            maps.instances[p] >= 1000 || self.cfg.occupied_classes.contains(&maps.semantic[p])
        };
        if pixels.iter().any(|&p| occupied(p)) {
            return Err(Rejection::Overlap);
        }
        if self.cfg.require_support {
            let mut bottom: HashMap<usize, usize> = HashMap::new();
            for &p in pixels {
                let e = bottom.entry(p % width).or_insert(p);
                *e = (*e).max(p);
            }
            let supported = bottom
                .values()
                .filter(|&&p| spec.support.contains(&maps.semantic[p]))
                .count();
            if (supported as f32) < self.cfg.support_fraction * bottom.len() as f32 {
                return Err(Rejection::NoSupport);
            }
        }
        Ok(())
    }
}

/// `class_id * 1000 + k` with k one past the largest k of that class already in the map.
fn next_instance_id(instances: &[u32], class_id: u32) -> u32 {
    let base = class_id * 1000;
    let k = instances
        .iter()
        .filter(|&&id| id >= base && id < base + 1000)
        .map(|&id| id - base + 1)
        .max()
        .unwrap_or(0);
    base + k.min(999)
}

pub const WHERE_WHAT_FILE: &str = "where_what.safetensors";
pub const WHERE_WHAT_DISCRIMINATORS_FILE: &str = "where_what_discriminators.safetensors";
const OPT_G_FILE: &str = "optim_where_what.safetensors";
const OPT_D_FILE: &str = "optim_where_what_discriminators.safetensors";

/// Where/What with its discriminators, parameter sets and optimisers. Batches are
/// [scene, boxes, masks, class] from [`instance_tensors`].
pub struct WhereWhatTrainer {
    gen_vars: VarMap,
    disc_vars: VarMap,
    model: WhereWhat,
    discriminators: WhereWhatDiscriminators,
    opt_g: Adam,
    opt_d: Adam,
    seed: u64,
}

impl std::fmt::Debug for WhereWhatTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("WhereWhatTrainer")
            .field("model", &self.model)
            .finish_non_exhaustive()
    }
}

const LOSS_NAMES: [&str; 15] = [
    "generator",
    "discriminator",
    "g_adv_box",
    "g_sup_affine",
    "recon_box",
    "kl_where",
    "penalty",
    "g_adv_instance",
    "g_sup_shape",
    "recon_mask",
    "kl_what",
    "d_layout_box",
    "d_affine",
    "d_shape",
    "d_layout_instance",
];

impl WhereWhatTrainer {
    pub fn new(cfg: &WhereWhatConfig, seed: u64, device: &Device) -> crate::Result<Self> {
        let (gen_vars, disc_vars) = (VarMap::new(), VarMap::new());
        let model = WhereWhat::new(cfg, seeded_var_builder(&gen_vars, seed, device))?;
        let discriminators = WhereWhatDiscriminators::new(
            cfg,
            seeded_var_builder(&disc_vars, seed.wrapping_add(1), device),
        )?;
        let opt_g = Adam::new(&[("where_what", &gen_vars)], cfg.adam)?;
        let opt_d = Adam::new(&[("discriminators", &disc_vars)], cfg.adam)?;
        Ok(Self {
            gen_vars,
            disc_vars,
            model,
            discriminators,
            opt_g,
            opt_d,
            seed,
        })
    }

    pub fn model(&self) -> &WhereWhat {
        &self.model
    }

    pub fn generator_vars(&self) -> &VarMap {
        &self.gen_vars
    }

    pub fn discriminator_vars(&self) -> &VarMap {
        &self.disc_vars
    }

    /// The objective on a batch with this step's noise (seed and step count determine it, so
    /// a resumed run draws the same noise).
    pub fn losses(&self, batch: &[Tensor]) -> crate::Result<WhereWhatLosses> {
        let [scene, boxes, masks, class] = batch else {
            return Err(crate::Error::Input(format!(
                "Where/What batches are [scene, boxes, masks, class], got {} tensors",
                batch.len()
            )));
        };
        let batch = InstanceBatch {
            scene: scene.clone(),
            boxes: boxes.clone(),
            masks: masks.clone(),
            class: class.clone(),
        };
        let mut rng = ChaCha8Rng::seed_from_u64(
            self.seed ^ self.opt_g.step_count().wrapping_mul(0x9E37_79B9_7F4A_7C15),
        );
        let z = self.model.cfg.z_dim;
        let device = scene.device().clone();
        let mut noise = |n: usize| gaussian(&mut rng, n, z, &device);
        Ok(self
            .model
            .losses(&self.discriminators, &batch, &mut noise)?)
    }
}

impl Trainer for WhereWhatTrainer {
    fn loss_names(&self) -> Vec<String> {
        LOSS_NAMES.map(String::from).to_vec()
    }

    fn train_batch(&mut self, batch: &[Tensor]) -> crate::Result<Vec<f32>> {
        let l = self.losses(batch)?;
        self.opt_g.backward_step(&l.generator)?;
        self.opt_d.backward_step(&l.discriminator)?;
        let mut v = vec![
            l.generator.to_scalar::<f32>()?,
            l.discriminator.to_scalar::<f32>()?,
        ];
        for (_, t) in &l.parts {
            v.push(t.to_scalar::<f32>()?);
        }
        Ok(v)
    }

    fn save_state(&self, dir: &Path) -> crate::Result<()> {
        save_varmap(&self.gen_vars, &dir.join(WHERE_WHAT_FILE))?;
        save_varmap(&self.disc_vars, &dir.join(WHERE_WHAT_DISCRIMINATORS_FILE))?;
        save_tensors(&self.opt_g.state()?, &dir.join(OPT_G_FILE))?;
        save_tensors(&self.opt_d.state()?, &dir.join(OPT_D_FILE))
    }

    fn load_state(&mut self, dir: &Path) -> crate::Result<()> {
        load_varmap(&self.gen_vars, &dir.join(WHERE_WHAT_FILE))?;
        load_varmap(&self.disc_vars, &dir.join(WHERE_WHAT_DISCRIMINATORS_FILE))?;
        self.opt_g
            .load_state(&load_tensors(&dir.join(OPT_G_FILE))?)?;
        self.opt_d
            .load_state(&load_tensors(&dir.join(OPT_D_FILE))?)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::street_layout::{CAR, H, PERSON, ROAD, SIDEWALK, W, synthetic_street_map};
    use crate::testing::assert_every_parameter_gets_a_gradient;
    use crate::train::{LoopConfig, TensorSource, run_epochs};

    fn cfg() -> WhereWhatConfig {
        WhereWhatConfig::tiny()
    }

    fn training_set(n: u64) -> anyhow::Result<Vec<Tensor>> {
        let mut items = Vec::new();
        for s in 0..n {
            let (sem, inst) = synthetic_street_map(s);
            items.extend(real_instances(&cfg(), &sem, &inst, H, W, &Device::Cpu)?);
        }
        Ok(instance_tensors(&cfg(), &items, &Device::Cpu)?)
    }

    #[test]
    fn resampling_and_new_ids() {
        let src: Vec<u8> = (0..16).collect(); // 4x4
        assert_eq!(resample_nearest(&src, 4, 4, 2, 2), vec![5, 7, 13, 15]);
        assert_eq!(resample_nearest(&src, 4, 4, 4, 4), src);
        assert_eq!(next_instance_id(&[0, 26000, 26004, 24001], 26), 26005);
        assert_eq!(next_instance_id(&[0, 7], 24), 24000);
    }

    #[test]
    fn real_instances_have_exact_boxes_masks_and_are_erased() -> anyhow::Result<()> {
        let mut sem = vec![ROAD; H * W];
        let mut inst = vec![0u32; H * W];
        for y in 20..24 {
            for x in 10..18 {
                sem[y * W + x] = CAR;
                inst[y * W + x] = 13000;
            }
        }
        let items = real_instances(&cfg(), &sem, &inst, H, W, &Device::Cpu)?;
        assert_eq!(items.len(), 1);
        assert_eq!(items[0].boxes, [0.125, 0.125, -0.5625, 0.375]);
        assert!(items[0].mask.iter().all(|&v| v == 1.));
        assert_eq!(items[0].class_index, 1);
        // The erased scene has no car pixel and no instance edge.
        let car_channel = items[0]
            .scene
            .get(CAR as usize)?
            .sum_all()?
            .to_scalar::<f32>()?;
        let edges = items[0].scene.get(20)?.sum_all()?.to_scalar::<f32>()?;
        assert_eq!((car_channel, edges), (0., 0.));
        Ok(())
    }

    #[test]
    fn shapes_and_gradients_reach_every_parameter() -> anyhow::Result<()> {
        let t = WhereWhatTrainer::new(&cfg(), 0, &Device::Cpu)?;
        let batch = training_set(2)?;
        let b = batch[0].dim(0)?;
        assert_eq!(batch[0].dims(), &[b, 21, 16, 32]);
        let z = gaussian(&mut ChaCha8Rng::seed_from_u64(0), b, 4, &Device::Cpu)?;
        let (boxes, masks) = t.model().propose(&batch[0], &batch[3], &z, &z)?;
        assert_eq!(boxes.dims(), &[b, 4]);
        assert_eq!(masks.dims(), &[b, 1, 8, 8]);
        let l = t.losses(&batch)?;
        assert_eq!(l.parts.len(), 13);
        assert_every_parameter_gets_a_gradient(
            t.generator_vars(),
            &l.generator,
            "where/what generators",
        );
        assert_every_parameter_gets_a_gradient(
            t.discriminator_vars(),
            &l.discriminator,
            "where/what discriminators",
        );
        let (g, d) = WhereWhat::tensor_specs(&cfg())?;
        assert_eq!(
            g.len(),
            crate::checkpoint::specs_of(t.generator_vars()).len()
        );
        assert!(d.contains_key("affine.fc0.weight") && g.contains_key("what.mask_bias"));
        Ok(())
    }

    #[test]
    fn reconstruction_falls_on_a_tiny_set_and_reloads_identically() -> anyhow::Result<()> {
        let mut t = WhereWhatTrainer::new(&cfg(), 1, &Device::Cpu)?;
        let batch = training_set(4)?;
        let data = TensorSource::new(batch.clone())?;
        let dir = tempfile::tempdir()?;
        let lc = LoopConfig {
            epochs: 30,
            batch_size: 64,
            seed: 0,
            progress: false,
        };
        let hist = run_epochs(&mut t, &data, &lc, Some(dir.path()))?;
        let first = &hist[0];
        let last = &hist[29];
        for name in ["recon_box", "recon_mask", "penalty"] {
            let (a, b) = (first.values[name], last.values[name]);
            eprintln!("{name}: {a} -> {b}");
            assert!(b < 0.8 * a || b < 1e-3, "{name}: {a} -> {b}");
        }
        let fresh = WhereWhatTrainer::new(&cfg(), 42, &Device::Cpu)?;
        load_varmap(fresh.generator_vars(), &dir.path().join(WHERE_WHAT_FILE))?;
        let z = gaussian(
            &mut ChaCha8Rng::seed_from_u64(3),
            batch[0].dim(0)?,
            4,
            &Device::Cpu,
        )?;
        let (b1, m1) = t.model().propose(&batch[0], &batch[3], &z, &z)?;
        let (b2, m2) = fresh.model().propose(&batch[0], &batch[3], &z, &z)?;
        assert_eq!(b1.to_vec2::<f32>()?, b2.to_vec2::<f32>()?);
        assert_eq!(
            m1.flatten_all()?.to_vec1::<f32>()?,
            m2.flatten_all()?.to_vec1::<f32>()?
        );
        Ok(())
    }

    #[test]
    fn insertion_changes_the_map_only_inside_new_valid_instances() -> anyhow::Result<()> {
        let t = WhereWhatTrainer::new(&cfg(), 2, &Device::Cpu)?;
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let mut inserted = 0;
        for seed in 0..4 {
            let (sem, inst) = synthetic_street_map(100 + seed);
            for (class, support) in [(CAR, vec![ROAD]), (PERSON, vec![ROAD, SIDEWALK])] {
                let out = t.model().insert(&sem, &inst, H, W, class, 2, &mut rng)?;
                assert!(out.inserted.len() <= 2);
                let new_ids: Vec<u32> = out.inserted.iter().map(|i| i.id).collect();
                for p in 0..H * W {
                    let changed = out.semantic[p] != sem[p] || out.instances[p] != inst[p];
                    if changed {
                        assert!(
                            new_ids.contains(&out.instances[p]),
                            "pixel {p} changed outside a new instance"
                        );
                        assert_eq!(out.semantic[p], class);
                        // Never on top of an existing instance.
                        assert!(inst[p] < 1000, "pixel {p} overwrote instance {}", inst[p]);
                    }
                }
                for i in &out.inserted {
                    assert!(!inst.contains(&i.id), "id {} reused", i.id);
                    let count = out.instances.iter().filter(|&&id| id == i.id).count();
                    assert_eq!(count, i.pixels);
                    // Rule 4: the bottom edge stands on a supporting class of the original map.
                    let mut bottom: HashMap<usize, usize> = HashMap::new();
                    for p in (0..H * W).filter(|&p| out.instances[p] == i.id) {
                        let e = bottom.entry(p % W).or_insert(p);
                        *e = (*e).max(p);
                    }
                    let on = bottom
                        .values()
                        .filter(|&&p| support.contains(&sem[p]))
                        .count();
                    assert!(on * 2 >= bottom.len());
                }
                inserted += out.inserted.len();
            }
        }
        assert!(inserted > 0, "nothing was inserted");
        let (sem, inst) = synthetic_street_map(0);
        assert!(t.model().insert(&sem, &inst, H, W, 5, 1, &mut rng).is_err());
        assert!(matches!(
            t.model().insert(&sem[1..], &inst, H, W, CAR, 1, &mut rng),
            Err(crate::Error::MapSize { .. })
        ));
        Ok(())
    }
}
