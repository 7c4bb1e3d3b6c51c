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

use candle_core::{DType, Device, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use rand::RngCore;
use rand_distr::{Distribution, StandardNormal};
use serde::Deserialize;

use crate::checkpoint::{TensorSpecs, specs_of};
use crate::init::seeded_var_builder;
use crate::optim::AdamConfig;
use crate::spatial::place;

mod insertion;
mod instances;
mod networks;
#[cfg(test)]
mod tests;

pub use insertion::{InsertedInstance, Insertion, Rejections};
pub use instances::{
    RealInstance, erase_instance, instance_tensors, real_instances, resample_nearest, scene_tensor,
};
use networks::{
    AffineDiscriminator, LayoutDiscriminator, ShapeDiscriminator, WhatEncoder, WhatGenerator,
    WhereEncoder, WhereGenerator,
};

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

/// The four generators/encoders; keys `where.*`, `where_vae.*`, `what.*`, `what_vae.*`.
#[derive(Debug, Clone)]
pub struct WhereWhat {
    where_gen: WhereGenerator,
    where_vae: WhereEncoder,
    what_gen: WhatGenerator,
    what_vae: WhatEncoder,
    pub(crate) cfg: WhereWhatConfig,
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
pub(crate) fn gaussian(
    rng: &mut dyn RngCore,
    n: usize,
    z: usize,
    device: &Device,
) -> Result<Tensor> {
    let v: Vec<f32> = (0..n * z).map(|_| StandardNormal.sample(rng)).collect();
    Tensor::from_vec(v, (n, z), device)
}

pub(super) fn check_map_len(
    what: &'static str,
    got: usize,
    height: usize,
    width: usize,
) -> crate::Result<()> {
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
