//! The style classifier that measures style fidelity: a PilotNet
//! ([`PilotNet::with_outputs`]: the round's policy convolutions and hidden
//! widths) with one output per robot, trained with cross-entropy on REAL
//! frames of every robot's environment. Its accuracy on held-out real frames says how well styles can
//! be told apart at all; on generated frames, how often an image looks like
//! the robot whose style it was meant to have.

use std::path::Path;

use anyhow::{Result, bail};
use candle_core::{D, Device, Tensor};
use candle_nn::VarMap;
use image::RgbImage;
use parl_client::pipeline::data::frame_tensor;
use parl_dat::checkpoint::{load_varmap, save_varmap};
use parl_dat::init::seeded_var_builder;
use parl_dat::optim::{Adam, AdamConfig};
use parl_dat::policy::{PilotNet, PolicyConfig};
use parl_dat::train::{LoopConfig, TensorSource, Trainer, run_epochs};

/// Frames classified per forward pass.
const PREDICT_BATCH: usize = 32;

/// The classifier with its optimiser.
struct ClassifierTrainer {
    vars: VarMap,
    net: PilotNet,
    opt: Adam,
}

const NET_FILE: &str = "style_classifier.safetensors";
const OPT_FILE: &str = "optim_style_classifier.safetensors";

impl Trainer for ClassifierTrainer {
    fn loss_names(&self) -> Vec<String> {
        vec!["cross_entropy".into()]
    }

    /// `batch` = [frames (b, 3, h, w), robot indices (b,) u32].
    fn train_batch(&mut self, batch: &[Tensor]) -> parl_dat::Result<Vec<f32>> {
        let [frames, labels] = batch else {
            return Err(parl_dat::Error::Input(
                "style classifier batches are [frames, labels]".into(),
            ));
        };
        let logits = self.net.outputs(frames)?;
        let loss = candle_nn::loss::cross_entropy(&logits, labels)?;
        self.opt.backward_step(&loss)?;
        Ok(vec![loss.to_scalar()?])
    }

    fn save_state(&self, dir: &Path) -> parl_dat::Result<()> {
        save_varmap(&self.vars, &dir.join(NET_FILE))?;
        candle_core::safetensors::save(&self.opt.state()?, dir.join(OPT_FILE))?;
        Ok(())
    }

    fn load_state(&mut self, dir: &Path) -> parl_dat::Result<()> {
        load_varmap(&self.vars, &dir.join(NET_FILE))?;
        let state = candle_core::safetensors::load(dir.join(OPT_FILE), &Device::Cpu)?;
        self.opt.load_state(&state)?;
        Ok(())
    }
}

/// How the classifier is trained.
#[derive(Debug, Clone, Copy)]
pub struct ClassifierTraining {
    /// Epochs over the real frames.
    pub epochs: usize,
    /// Mini-batch size.
    pub batch_size: usize,
    /// Seeds initialisation and shuffling.
    pub seed: u64,
}

/// A trained style classifier.
pub struct StyleClassifier {
    net: PilotNet,
    config: PolicyConfig,
    classes: usize,
    /// Mean cross-entropy per epoch.
    pub epoch_losses: Vec<f32>,
}

impl std::fmt::Debug for StyleClassifier {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("StyleClassifier")
            .field("classes", &self.classes)
            .field("epoch_losses", &self.epoch_losses)
            .finish_non_exhaustive()
    }
}

fn frames_tensor(frames: &[&RgbImage], cfg: &PolicyConfig) -> Result<Tensor> {
    let dev = Device::Cpu;
    let t = frames
        .iter()
        .map(|f| frame_tensor(f, cfg.height, cfg.width, &dev))
        .collect::<Result<Vec<_>, _>>()?;
    Ok(Tensor::stack(&t, 0)?)
}

impl StyleClassifier {
    /// Trains on `frames[k]` = robot k's real frames.
    pub fn train(
        frames: &[Vec<&RgbImage>],
        cfg: &PolicyConfig,
        training: ClassifierTraining,
    ) -> Result<Self> {
        let classes = frames.len();
        if classes < 2 || frames.iter().any(|f| f.is_empty()) {
            bail!("the style classifier needs real frames of at least two robots");
        }
        let dev = Device::Cpu;
        let all: Vec<&RgbImage> = frames.iter().flatten().copied().collect();
        let labels: Vec<u32> = frames
            .iter()
            .enumerate()
            .flat_map(|(k, f)| std::iter::repeat_n(k as u32, f.len()))
            .collect();
        let n = labels.len();
        let source = TensorSource::new(vec![
            frames_tensor(&all, cfg)?,
            Tensor::from_vec(labels, n, &dev)?,
        ])?;
        let vars = VarMap::new();
        let net =
            PilotNet::with_outputs(cfg, classes, seeded_var_builder(&vars, training.seed, &dev))?;
        let opt = Adam::new(&[("style_classifier", &vars)], AdamConfig::default())?;
        let mut trainer = ClassifierTrainer { vars, net, opt };
        let history = run_epochs(
            &mut trainer,
            &source,
            &LoopConfig {
                epochs: training.epochs,
                batch_size: training.batch_size,
                seed: training.seed,
                progress: false,
            },
            None,
        )?;
        Ok(Self {
            net: trainer.net,
            config: cfg.clone(),
            classes,
            epoch_losses: history
                .iter()
                .map(|h| h.get("cross_entropy").unwrap_or(f32::NAN))
                .collect(),
        })
    }

    /// The robot index each frame most looks like.
    pub fn predict(&self, frames: &[&RgbImage]) -> Result<Vec<usize>> {
        let mut out = Vec::with_capacity(frames.len());
        for chunk in frames.chunks(PREDICT_BATCH) {
            let logits = self.net.outputs(&frames_tensor(chunk, &self.config)?)?;
            out.extend(
                logits
                    .argmax(D::Minus1)?
                    .to_vec1::<u32>()?
                    .into_iter()
                    .map(|k| k as usize),
            );
        }
        Ok(out)
    }

    /// Share of `frames` recognised as `intended` (one robot index each);
    /// `None` for no frames.
    pub fn accuracy(&self, frames: &[&RgbImage], intended: &[usize]) -> Result<Option<f32>> {
        if frames.is_empty() {
            return Ok(None);
        }
        let predicted = self.predict(frames)?;
        let right = predicted
            .iter()
            .zip(intended)
            .filter(|(p, i)| p == i)
            .count();
        Ok(Some(right as f32 / frames.len() as f32))
    }
}
