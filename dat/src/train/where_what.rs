//! The Where/What trainer: the module with its discriminators, parameter sets and optimisers
//! (paper §III-B, equations 1–3).

use std::path::Path;

use candle_core::{Device, Tensor};
use candle_nn::VarMap;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use crate::checkpoint::{load_tensors, load_varmap, save_tensors, save_varmap};
use crate::init::seeded_var_builder;
use crate::optim::Adam;
use crate::train::Trainer;
use crate::where_what::{
    InstanceBatch, WhereWhat, WhereWhatConfig, WhereWhatDiscriminators, WhereWhatLosses, gaussian,
};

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
