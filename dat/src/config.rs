//! The whole DAT network's configuration with named presets, and the expected tensor layout
//! of every parameter set a robot uploads (the server validates uploads against it).

use serde::Deserialize;

use crate::checkpoint::TensorSpecs;
use crate::discriminator::{DiscriminatorConfig, MultiscaleDiscriminator};
use crate::error::{Error, Result};
use crate::generator::{Encoder, GeneratorConfig, StyleHead};
use crate::optim::AdamConfig;
use crate::policy::{PilotNet, PolicyConfig};
use crate::segmenter::{Segmenter, SegmenterConfig};
use crate::train::gan::GanTrainConfig;
use crate::where_what::{WhereWhat, WhereWhatConfig};

/// Every network's hyper-parameters at one resolution and class count.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct Config {
    /// Semantic classes (Cityscapes' 19 train ids + lane marking = 20 by default).
    pub num_classes: usize,
    pub height: usize,
    pub width: usize,
    pub generator: GeneratorConfig,
    pub discriminator: DiscriminatorConfig,
    pub policy: PolicyConfig,
    pub segmenter: SegmenterConfig,
    pub where_what: WhereWhatConfig,
    pub gan: GanTrainConfig,
    pub policy_adam: AdamConfig,
}

impl Config {
    /// 16×32, a handful of channels: unit tests.
    pub fn tiny() -> Self {
        Self {
            num_classes: 20,
            height: 16,
            width: 32,
            generator: GeneratorConfig::tiny(),
            discriminator: DiscriminatorConfig::tiny(),
            policy: PolicyConfig::tiny(),
            segmenter: SegmenterConfig::tiny(),
            where_what: WhereWhatConfig::tiny(),
            gan: GanTrainConfig::default(),
            policy_adam: AdamConfig::default(),
        }
    }

    /// 64×128 with the `small` generator and discriminators (ngf 16, three residual blocks,
    /// ndf 16) and the other networks of `tiny`: the DAT models of `parl demo`, which trains
    /// three robots at once on two cores.
    pub fn small() -> Self {
        Self {
            height: 64,
            width: 128,
            generator: GeneratorConfig::small(),
            discriminator: DiscriminatorConfig::small(),
            ..Self::tiny()
        }
    }

    /// The default: 64×128, sized to train on two CPU cores.
    pub fn two_core() -> Self {
        Self {
            num_classes: 20,
            height: 64,
            width: 128,
            generator: GeneratorConfig::two_core(),
            discriminator: DiscriminatorConfig::two_core(),
            policy: PolicyConfig::two_core(),
            segmenter: SegmenterConfig::two_core(),
            where_what: WhereWhatConfig::two_core(),
            gan: GanTrainConfig::default(),
            policy_adam: AdamConfig::default(),
        }
    }

    /// Pix2PixHD and PilotNet as published (Pix2PixHD at 256×512, PilotNet at its 66×200).
    pub fn paper() -> Self {
        Self {
            num_classes: 20,
            height: 256,
            width: 512,
            generator: GeneratorConfig::paper(),
            discriminator: DiscriminatorConfig::paper(),
            policy: PolicyConfig::paper(),
            segmenter: SegmenterConfig::paper(),
            where_what: WhereWhatConfig::paper(),
            gan: GanTrainConfig::default(),
            policy_adam: AdamConfig::default(),
        }
    }

    /// A named preset (`tiny`, `small`, `two_core`, `paper`), as a round config names it.
    pub fn preset(name: &str) -> Result<Self> {
        match name {
            "tiny" => Ok(Self::tiny()),
            "small" => Ok(Self::small()),
            "two_core" => Ok(Self::two_core()),
            "paper" => Ok(Self::paper()),
            other => Err(Error::Config(format!(
                "unknown model preset {other:?} (known: tiny, small, two_core, paper)"
            ))),
        }
    }

    /// The networks of a round: `model_preset` with the policy of
    /// `policy_preset` (empty: the model preset's own, see
    /// [`PolicyConfig::preset`]) at `height`×`width`, validated. Robots, the
    /// cloud and the server's upload checks all build a round's networks here.
    pub fn for_round(
        model_preset: &str,
        policy_preset: &str,
        height: usize,
        width: usize,
    ) -> Result<Self> {
        let mut model = Self::preset(model_preset)?;
        if !policy_preset.is_empty() {
            model.policy = PolicyConfig::preset(policy_preset)?;
        }
        let model = model.at_resolution(height, width);
        model.validate()?;
        Ok(model)
    }

    /// The same networks at another frame resolution; the policy's fully connected input
    /// follows the new size. [`Config::validate`] says whether the networks fit it.
    pub fn at_resolution(mut self, height: usize, width: usize) -> Self {
        self.height = height;
        self.width = width;
        self.policy.height = height;
        self.policy.width = width;
        self
    }

    /// Checks that the parts agree with each other and with the resolution.
    pub fn validate(&self) -> Result<()> {
        if self.generator.num_classes != self.num_classes
            || self.discriminator.num_classes != self.num_classes
            || self.segmenter.num_classes != self.num_classes
            || self.where_what.num_classes != self.num_classes
        {
            return Err(Error::Config(format!(
                "num_classes {} but generator has {} and discriminator {}",
                self.num_classes, self.generator.num_classes, self.discriminator.num_classes
            )));
        }
        self.generator.check_resolution(self.height, self.width)?;
        self.policy.conv_output()?;
        let f = 1usize << self.segmenter.depth;
        if !self.height.is_multiple_of(f) || !self.width.is_multiple_of(f) {
            return Err(Error::Config(format!(
                "segmenter depth {} needs a resolution divisible by {f}, got {}x{}",
                self.segmenter.depth, self.height, self.width
            )));
        }
        Ok(())
    }

    /// Expected names and shapes of one parameter set's safetensors file.
    pub fn tensor_specs(&self, set: ParameterSetKind) -> Result<TensorSpecs> {
        Ok(match set {
            ParameterSetKind::Encoder => Encoder::tensor_specs(&self.generator)?,
            ParameterSetKind::StyleHead => StyleHead::tensor_specs(&self.generator)?,
            ParameterSetKind::Discriminator => {
                MultiscaleDiscriminator::tensor_specs(&self.discriminator)?
            }
            ParameterSetKind::Policy => PilotNet::tensor_specs(&self.policy)?,
            ParameterSetKind::Segmenter => Segmenter::tensor_specs(&self.segmenter)?,
            ParameterSetKind::WhereWhat => WhereWhat::tensor_specs(&self.where_what)?.0,
            ParameterSetKind::WhereWhatDiscriminators => {
                WhereWhat::tensor_specs(&self.where_what)?.1
            }
        })
    }
}

impl Default for Config {
    fn default() -> Self {
        Self::two_core()
    }
}

/// The parameter sets that travel between robots and the cloud, each its own file.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub enum ParameterSetKind {
    /// E, shared and averaged.
    Encoder,
    /// H_i, one per robot.
    StyleHead,
    /// D_i, one per robot (the cloud's quality filter).
    Discriminator,
    Policy,
    Segmenter,
    /// The Where/What generators and VAE encoders (trained in the cloud).
    WhereWhat,
    WhereWhatDiscriminators,
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn presets_are_consistent_and_deserialise_with_defaults() -> anyhow::Result<()> {
        for cfg in [Config::tiny(), Config::two_core(), Config::paper()] {
            cfg.validate()?;
        }
        let cfg: Config = serde_json::from_str(r#"{"height": 64, "width": 128}"#)?;
        assert_eq!(cfg, Config::two_core());
        assert!(serde_json::from_str::<Config>(r#"{"hieght": 64}"#).is_err());
        let mut bad = Config::two_core();
        bad.height = 60;
        assert!(matches!(bad.validate(), Err(Error::Config(_))));
        Ok(())
    }

    #[test]
    fn presets_by_name_and_resolution_change_the_policy_input() -> anyhow::Result<()> {
        assert_eq!(Config::preset("two_core")?, Config::two_core());
        assert!(matches!(Config::preset("huge"), Err(Error::Config(_))));
        let cfg = Config::two_core().at_resolution(128, 256);
        cfg.validate()?;
        let default_fc =
            Config::two_core().tensor_specs(ParameterSetKind::Policy)?["fc.0.weight"].clone();
        let larger_fc = cfg.tensor_specs(ParameterSetKind::Policy)?["fc.0.weight"].clone();
        assert_eq!(default_fc[0], larger_fc[0]);
        assert!(larger_fc[1] > default_fc[1]);
        Ok(())
    }

    #[test]
    fn specs_list_every_parameter_with_its_shape() -> anyhow::Result<()> {
        let cfg = Config::two_core();
        let enc = cfg.tensor_specs(ParameterSetKind::Encoder)?;
        assert_eq!(enc["stem.weight"], vec![32, 21, 7, 7]);
        assert_eq!(enc["down.2.weight"], vec![256, 128, 3, 3]);
        let head = cfg.tensor_specs(ParameterSetKind::StyleHead)?;
        assert_eq!(head["up.0.weight"], vec![256, 128, 3, 3]);
        assert_eq!(head["out.weight"], vec![3, 32, 7, 7]);
        let d = cfg.tensor_specs(ParameterSetKind::Discriminator)?;
        assert_eq!(d["scale.2.layer.0.weight"], vec![32, 24, 4, 4]);
        assert_eq!(d.len(), 3 * 5 * 2);
        let p = cfg.tensor_specs(ParameterSetKind::Policy)?;
        assert_eq!(p["fc.0.weight"], vec![100, 64 * 9]);
        Ok(())
    }

    /// The default preset's networks run at 64×128 (forward only: cheap enough for a unit test).
    #[test]
    fn two_core_networks_run_at_64x128() -> anyhow::Result<()> {
        use crate::discriminator::MultiscaleDiscriminator;
        use crate::generator::Generator;
        use crate::init::seeded_var_builder;
        use crate::where_what::WhereWhat;
        use candle_core::{Device, Module};
        use candle_nn::VarMap;
        use rand::SeedableRng;
        let mut cfg = Config::two_core();
        cfg.where_what.max_tries = 4;
        let dev = Device::Cpu;
        let vb = |seed| seeded_var_builder(&VarMap::new(), seed, &dev);
        let (h, w) = (cfg.height, cfg.width);
        let semantic: Vec<u8> = (0..h * w)
            .map(|i| if i / w < h / 2 { 10 } else { 0 })
            .collect();
        let instances: Vec<u32> = semantic.iter().map(|&c| c as u32).collect();
        let cond = crate::encoding::generator_input(&semantic, &instances, h, w, 20, &dev)?
            .unsqueeze(0)?;
        let g = Generator::new(&cfg.generator, vb(0), vb(1))?;
        let frame = g.forward(&cond)?;
        assert_eq!(frame.dims(), &[1, 3, h, w]);
        let d = MultiscaleDiscriminator::new(&cfg.discriminator, vb(2))?;
        assert_eq!(d.score(&cond, &frame)?.dims(), &[1]);
        let p = PilotNet::new(&cfg.policy, vb(3))?;
        assert_eq!(p.forward(&frame)?.dims(), &[1]);
        let s = Segmenter::new(&cfg.segmenter, vb(4))?;
        assert_eq!(s.forward(&frame)?.dims(), &[1, 20, h, w]);
        let ww = WhereWhat::new(&cfg.where_what, vb(5))?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
        let out = ww.insert(&semantic, &instances, h, w, 13, 1, &mut rng)?;
        assert_eq!(out.semantic.len(), h * w);
        Ok(())
    }
}
