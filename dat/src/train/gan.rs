//! One robot's generator training (PARL step 2): G_i = H_i ∘ E against the multi-scale
//! discriminators D_i, with Pix2PixHD's objective (equation 5): LSGAN + λ·feature matching,
//! λ = 10; D's loss is 0.5·(fake + real). E, H and D are three `VarMap`s so that E can be
//! replaced by the FedAvg average between sub-rounds while H and D stay local.

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use candle_nn::VarMap;
use serde::Deserialize;

use crate::checkpoint::{
    ParameterSet, assign, load_tensors, load_varmap, save_tensors, save_varmap,
};
use crate::discriminator::{DiscriminatorConfig, MultiscaleDiscriminator};
use crate::error::Result;
use crate::generator::{Generator, GeneratorConfig};
use crate::init::seeded_var_builder;
use crate::losses::{feature_matching_loss, lsgan_loss};
use crate::optim::{Adam, AdamConfig};
use crate::train::Trainer;

/// Optimisation settings of the GAN (Pix2PixHD defaults).
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct GanTrainConfig {
    pub adam: AdamConfig,
    /// λ of equation 5.
    pub lambda_fm: f64,
    /// Whether this robot updates the shared encoder E (it does during federated training;
    /// a robot that only adapts its head to a frozen E does not).
    pub train_encoder: bool,
}

impl Default for GanTrainConfig {
    fn default() -> Self {
        Self {
            adam: AdamConfig::pix2pix(),
            lambda_fm: 10.,
            train_encoder: true,
        }
    }
}

/// Losses of one step (all means over the batch).
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct GanStepLosses {
    pub d_real: f32,
    pub d_fake: f32,
    pub g_gan: f32,
    pub g_fm: f32,
    /// Mean |G(s) − x| in [−1, 1] units: a fidelity measure, not optimised.
    pub l1: f32,
}

/// The generator, the discriminators, their parameter sets and optimisers.
pub struct GanTrainer {
    encoder_vars: VarMap,
    head_vars: VarMap,
    disc_vars: VarMap,
    generator: Generator,
    discriminator: MultiscaleDiscriminator,
    opt_g: Adam,
    opt_d: Adam,
    cfg: GanTrainConfig,
}

impl std::fmt::Debug for GanTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("GanTrainer")
            .field("generator", &self.generator)
            .field("discriminator", &self.discriminator)
            .field("cfg", &self.cfg)
            .finish_non_exhaustive()
    }
}

impl GanTrainer {
    /// Fresh parameters from `seed` (E, H and D draw from distinct streams by name).
    pub fn new(
        gen_cfg: &GeneratorConfig,
        disc_cfg: &DiscriminatorConfig,
        cfg: &GanTrainConfig,
        seed: u64,
        device: &Device,
    ) -> Result<Self> {
        let encoder_vars = VarMap::new();
        let head_vars = VarMap::new();
        let disc_vars = VarMap::new();
        let generator = Generator::new(
            gen_cfg,
            seeded_var_builder(&encoder_vars, seed, device),
            seeded_var_builder(&head_vars, seed.wrapping_add(1), device),
        )?;
        let discriminator = MultiscaleDiscriminator::new(
            disc_cfg,
            seeded_var_builder(&disc_vars, seed.wrapping_add(2), device),
        )?;
        let opt_g = if cfg.train_encoder {
            Adam::new(
                &[("encoder", &encoder_vars), ("head", &head_vars)],
                cfg.adam,
            )?
        } else {
            Adam::new(&[("head", &head_vars)], cfg.adam)?
        };
        let opt_d = Adam::new(&[("discriminator", &disc_vars)], cfg.adam)?;
        Ok(Self {
            encoder_vars,
            head_vars,
            disc_vars,
            generator,
            discriminator,
            opt_g,
            opt_d,
            cfg: cfg.clone(),
        })
    }

    pub fn generator(&self) -> &Generator {
        &self.generator
    }

    pub fn discriminator(&self) -> &MultiscaleDiscriminator {
        &self.discriminator
    }

    pub fn encoder_vars(&self) -> &VarMap {
        &self.encoder_vars
    }

    pub fn head_vars(&self) -> &VarMap {
        &self.head_vars
    }

    pub fn discriminator_vars(&self) -> &VarMap {
        &self.disc_vars
    }

    /// Replaces E by a parameter set (the FedAvg average of a sub-round); names and shapes
    /// must match.
    pub fn set_encoder(&self, params: &ParameterSet) -> Result<()> {
        assign(&self.encoder_vars, params, "encoder parameters")
    }

    /// One Pix2PixHD iteration on `condition` (b, num_classes + 1, h, w) and the real frames
    /// `real` (b, 3, h, w). D's three forward passes use the same weights; G and D are then
    /// updated from their own losses (G's through D, D's on the detached fake).
    pub fn step(&mut self, condition: &Tensor, real: &Tensor) -> Result<GanStepLosses> {
        let fake = self.generator.forward(condition)?;
        let d_fake_detached = self.discriminator.forward(condition, &fake.detach())?;
        let d_real = self.discriminator.forward(condition, real)?;
        let d_fake = self.discriminator.forward(condition, &fake)?;

        let loss_d_fake = lsgan_loss(&d_fake_detached, false)?;
        let loss_d_real = lsgan_loss(&d_real, true)?;
        let loss_d = ((&loss_d_fake + &loss_d_real)? * 0.5)?;

        let real_feats: Vec<Vec<Tensor>> = d_real
            .iter()
            .map(|f| f.iter().map(|t| t.detach()).collect())
            .collect();
        let loss_g_gan = lsgan_loss(&d_fake, true)?;
        let loss_g_fm = feature_matching_loss(&d_fake, &real_feats, self.cfg.lambda_fm)?;
        let loss_g = (&loss_g_gan + &loss_g_fm)?;

        self.opt_g.backward_step(&loss_g)?;
        self.opt_d.backward_step(&loss_d)?;
        let l1 = (fake.detach() - real)?.abs()?.mean_all()?;
        Ok(GanStepLosses {
            d_real: loss_d_real.to_scalar()?,
            d_fake: loss_d_fake.to_scalar()?,
            g_gan: loss_g_gan.to_scalar()?,
            g_fm: loss_g_fm.to_scalar()?,
            l1: l1.to_scalar()?,
        })
    }
}

pub const ENCODER_FILE: &str = "encoder.safetensors";
pub const HEAD_FILE: &str = "head.safetensors";
pub const DISCRIMINATOR_FILE: &str = "discriminator.safetensors";
const OPT_G_FILE: &str = "optim_generator.safetensors";
const OPT_D_FILE: &str = "optim_discriminator.safetensors";

impl Trainer for GanTrainer {
    fn loss_names(&self) -> Vec<String> {
        ["d_real", "d_fake", "g_gan", "g_fm", "l1"]
            .map(String::from)
            .to_vec()
    }

    /// `batch` = [condition, real].
    fn train_batch(&mut self, batch: &[Tensor]) -> Result<Vec<f32>> {
        let [condition, real] = batch else {
            return Err(crate::Error::Input(format!(
                "GAN batches are [condition, real frames], got {} tensors",
                batch.len()
            )));
        };
        let l = self.step(condition, real)?;
        Ok(vec![l.d_real, l.d_fake, l.g_gan, l.g_fm, l.l1])
    }

    fn save_state(&self, dir: &Path) -> Result<()> {
        save_varmap(&self.encoder_vars, &dir.join(ENCODER_FILE))?;
        save_varmap(&self.head_vars, &dir.join(HEAD_FILE))?;
        save_varmap(&self.disc_vars, &dir.join(DISCRIMINATOR_FILE))?;
        save_tensors(&self.opt_g.state()?, &dir.join(OPT_G_FILE))?;
        save_tensors(&self.opt_d.state()?, &dir.join(OPT_D_FILE))
    }

    fn load_state(&mut self, dir: &Path) -> Result<()> {
        load_varmap(&self.encoder_vars, &dir.join(ENCODER_FILE))?;
        load_varmap(&self.head_vars, &dir.join(HEAD_FILE))?;
        load_varmap(&self.disc_vars, &dir.join(DISCRIMINATOR_FILE))?;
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
    use crate::config::Config;
    use crate::testing::{assert_every_parameter_gets_a_gradient, rand_tensor};
    use crate::train::{LoopConfig, TensorSource, run_epochs};

    fn trainer(seed: u64) -> GanTrainer {
        let cfg = Config::tiny();
        GanTrainer::new(
            &cfg.generator,
            &cfg.discriminator,
            &cfg.gan,
            seed,
            &Device::Cpu,
        )
        .expect("trainer")
    }

    /// Two 16×32 scenes: top half class 10 (sky), bottom class 0 (road), one a car box.
    fn tiny_batch() -> (Tensor, Tensor) {
        let (h, w) = (16, 32);
        let mut maps = Vec::new();
        for car in [false, true] {
            let labels: Vec<u8> = (0..h * w)
                .map(|i| {
                    let (y, x) = (i / w, i % w);
                    if car && (9..13).contains(&y) && (10..18).contains(&x) {
                        13
                    } else if y < h / 2 {
                        10
                    } else {
                        0
                    }
                })
                .collect();
            let inst: Vec<u16> = labels
                .iter()
                .map(|&l| if l == 13 { 13001 } else { l as u16 })
                .collect();
            maps.push((labels, inst));
        }
        let refs: Vec<(&[u8], &[u16])> = maps
            .iter()
            .map(|(l, i)| (l.as_slice(), i.as_slice()))
            .collect();
        let cond =
            crate::encoding::generator_input_batch(&refs, h, w, 20, &Device::Cpu).expect("enc");
        // "Real" frames: a colour per class plus a little texture.
        let sky = Tensor::new(&[-0.2f32, 0.3, 0.9], &Device::Cpu).expect("t");
        let road = Tensor::new(&[-0.5f32, -0.5, -0.5], &Device::Cpu).expect("t");
        let car = Tensor::new(&[0.9f32, -0.8, -0.8], &Device::Cpu).expect("t");
        let colour =
            |c: &Tensor, ch: usize| c.get(ch).and_then(|v| v.to_scalar::<f32>()).expect("c");
        let mut real = Vec::new();
        for (labels, _) in &maps {
            let mut v = vec![0f32; 3 * h * w];
            for ch in 0..3 {
                for (i, &l) in labels.iter().enumerate() {
                    let c = match l {
                        10 => &sky,
                        13 => &car,
                        _ => &road,
                    };
                    v[ch * h * w + i] = colour(c, ch);
                }
            }
            real.push(Tensor::from_vec(v, (3, h, w), &Device::Cpu).expect("t"));
        }
        let real = (Tensor::stack(&real, 0).expect("s")
            + rand_tensor(&[2, 3, h, w], 5, -0.05, 0.05))
        .expect("n");
        (cond, real)
    }

    #[test]
    fn shapes_of_generator_encoder_and_discriminators() -> anyhow::Result<()> {
        let t = trainer(0);
        let (cond, real) = tiny_batch();
        let z = t.generator().encoder.forward(&cond)?;
        assert_eq!(z.dims(), &[2, 16, 4, 8]);
        let fake = t.generator().forward(&cond)?;
        assert_eq!(fake.dims(), &[2, 3, 16, 32]);
        let max = fake.abs()?.max_all()?.to_scalar::<f32>()?;
        assert!(max <= 1.0);
        let feats = t.discriminator().forward(&cond, &real)?;
        assert_eq!(feats.len(), 3);
        assert!(feats.iter().all(|f| f.len() == 4));
        assert_eq!(feats[0][0].dims(), &[2, 4, 9, 17]);
        assert_eq!(feats[2][0].dims(), &[2, 4, 3, 5]);
        assert_eq!(feats[0][3].dims()[..2], [2, 1]);
        assert_eq!(t.discriminator().score(&cond, &real)?.dims(), &[2]);
        Ok(())
    }

    #[test]
    fn every_parameter_of_e_h_and_d_receives_a_gradient() -> anyhow::Result<()> {
        let t = trainer(1);
        let (cond, real) = tiny_batch();
        let fake = t.generator().forward(&cond)?;
        let d_fake = t.discriminator().forward(&cond, &fake)?;
        let d_real = t.discriminator().forward(&cond, &real)?;
        let g = (lsgan_loss(&d_fake, true)? + feature_matching_loss(&d_fake, &d_real, 10.)?)?;
        assert_every_parameter_gets_a_gradient(t.encoder_vars(), &g, "encoder");
        assert_every_parameter_gets_a_gradient(t.head_vars(), &g, "head");
        let d = (lsgan_loss(&d_real, true)? + lsgan_loss(&d_fake, false)?)?;
        assert_every_parameter_gets_a_gradient(t.discriminator_vars(), &d, "discriminator");
        Ok(())
    }

    #[test]
    fn gan_training_fits_a_tiny_batch() -> anyhow::Result<()> {
        let mut cfg = Config::tiny();
        cfg.gan.adam = cfg.gan.adam.with_lr(2e-3);
        let mut t = GanTrainer::new(
            &cfg.generator,
            &cfg.discriminator,
            &cfg.gan,
            2,
            &Device::Cpu,
        )?;
        let (cond, real) = tiny_batch();
        let (cond, real) = (cond.narrow(0, 1, 1)?, real.narrow(0, 1, 1)?);
        let first = t.step(&cond, &real)?;
        let mut last = first;
        for _ in 0..15 {
            last = t.step(&cond, &real)?;
        }
        eprintln!("{first:?} -> {last:?}");
        assert!(last.l1 < 0.6 * first.l1, "L1 {} -> {}", first.l1, last.l1);
        assert!(last.g_fm < first.g_fm, "FM {} -> {}", first.g_fm, last.g_fm);
        // The trained discriminator scores real frames above generated ones.
        let fake = t.generator().forward(&cond)?;
        let s_real = t
            .discriminator()
            .score(&cond, &real)?
            .mean_all()?
            .to_scalar::<f32>()?;
        let s_fake = t
            .discriminator()
            .score(&cond, &fake)?
            .mean_all()?
            .to_scalar::<f32>()?;
        assert!(s_real > s_fake, "score real {s_real} fake {s_fake}");
        Ok(())
    }

    #[test]
    fn checkpoint_resume_equals_an_uninterrupted_run() -> anyhow::Result<()> {
        let (cond, real) = tiny_batch();
        let data = TensorSource::new(vec![cond.clone(), real])?;
        let lc = |epochs| LoopConfig {
            epochs,
            batch_size: 1,
            seed: 3,
            progress: false,
        };
        let mut straight = trainer(4);
        let full = run_epochs(&mut straight, &data, &lc(2), None)?;
        assert_eq!(full.len(), 2);

        let dir = tempfile::tempdir()?;
        let mut first = trainer(4);
        run_epochs(&mut first, &data, &lc(1), Some(dir.path()))?;
        // A fresh process: different initial weights, everything comes from the checkpoint.
        let mut resumed = trainer(99);
        let hist = run_epochs(&mut resumed, &data, &lc(2), Some(dir.path()))?;
        assert_eq!(hist.len(), 2);
        assert_eq!(hist[0], full[0]);
        let a = straight
            .generator()
            .forward(&cond)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let b = resumed
            .generator()
            .forward(&cond)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let diff = a
            .iter()
            .zip(&b)
            .map(|(x, y)| (x - y).abs())
            .fold(0f32, f32::max);
        assert!(diff < 1e-5, "max diff {diff}");

        // Save → load into a fresh model → identical outputs, E and H from separate files.
        let loaded = trainer(123);
        load_varmap(loaded.encoder_vars(), &dir.path().join(ENCODER_FILE))?;
        load_varmap(loaded.head_vars(), &dir.path().join(HEAD_FILE))?;
        load_varmap(
            loaded.discriminator_vars(),
            &dir.path().join(DISCRIMINATOR_FILE),
        )?;
        let c = loaded
            .generator()
            .forward(&cond)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        let d = resumed
            .generator()
            .forward(&cond)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(c, d);
        Ok(())
    }

    #[test]
    fn a_head_rebuilt_from_uploaded_bytes_paints_identically() -> anyhow::Result<()> {
        use crate::checkpoint::{
            parameters_of, to_safetensors_bytes, validate_safetensors, var_builder_from,
        };
        use crate::generator::{Encoder, StyleHead};
        let t = trainer(6);
        let cfg = Config::tiny();
        let (cond, _) = tiny_batch();
        let bytes_e = to_safetensors_bytes(&parameters_of(t.encoder_vars())?)?;
        let bytes_h = to_safetensors_bytes(&parameters_of(t.head_vars())?)?;
        let spec_e = Encoder::tensor_specs(&cfg.generator)?;
        let spec_h = StyleHead::tensor_specs(&cfg.generator)?;
        let e = validate_safetensors(&spec_e, &bytes_e)?;
        let h = validate_safetensors(&spec_h, &bytes_h)?;
        let g = Generator::new(
            &cfg.generator,
            var_builder_from(&e, &spec_e, &Device::Cpu)?,
            var_builder_from(&h, &spec_h, &Device::Cpu)?,
        )?;
        let a = g.forward(&cond)?.flatten_all()?.to_vec1::<f32>()?;
        let b = t
            .generator()
            .forward(&cond)?
            .flatten_all()?
            .to_vec1::<f32>()?;
        assert_eq!(a, b);
        // An encoder file offered as a head is rejected by name.
        assert!(validate_safetensors(&spec_h, &bytes_e).is_err());
        Ok(())
    }

    #[test]
    fn set_encoder_rejects_mismatched_parameters() -> anyhow::Result<()> {
        let t = trainer(5);
        let mut params = crate::checkpoint::parameters_of(t.encoder_vars())?;
        t.set_encoder(&params)?;
        params.remove("stem.bias");
        assert!(matches!(
            t.set_encoder(&params),
            Err(crate::Error::MissingTensor { ref name, .. }) if name == "stem.bias"
        ));
        Ok(())
    }
}
