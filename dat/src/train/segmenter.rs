//! The segmenter trainer: the network with its parameters and optimiser, cross-entropy that
//! ignores unlabelled pixels.

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use candle_nn::VarMap;

use crate::checkpoint::{load_tensors, load_varmap, save_tensors, save_varmap};
use crate::init::seeded_var_builder;
use crate::optim::{Adam, AdamConfig};
use crate::segmenter::{Segmenter, SegmenterConfig, cross_entropy_ignoring};
use crate::train::Trainer;

pub const SEGMENTER_FILE: &str = "segmenter.safetensors";
const OPT_FILE: &str = "optim_segmenter.safetensors";

/// The segmenter with its parameters and optimiser; batches are [frames, labels (b, h, w) u32].
pub struct SegmenterTrainer {
    vars: VarMap,
    net: Segmenter,
    opt: Adam,
}

impl std::fmt::Debug for SegmenterTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("SegmenterTrainer")
            .field("net", &self.net)
            .finish_non_exhaustive()
    }
}

impl SegmenterTrainer {
    pub fn new(
        cfg: &SegmenterConfig,
        adam: AdamConfig,
        seed: u64,
        device: &Device,
    ) -> crate::Result<Self> {
        let vars = VarMap::new();
        let net = Segmenter::new(cfg, seeded_var_builder(&vars, seed, device))?;
        let opt = Adam::new(&[("segmenter", &vars)], adam)?;
        Ok(Self { vars, net, opt })
    }

    pub fn net(&self) -> &Segmenter {
        &self.net
    }

    pub fn vars(&self) -> &VarMap {
        &self.vars
    }
}

impl Trainer for SegmenterTrainer {
    fn loss_names(&self) -> Vec<String> {
        vec!["cross_entropy".into()]
    }

    fn train_batch(&mut self, batch: &[Tensor]) -> crate::Result<Vec<f32>> {
        let [frames, labels] = batch else {
            return Err(crate::Error::Input(
                "segmenter batches are [frames, labels]".into(),
            ));
        };
        let loss = cross_entropy_ignoring(&self.net.forward(frames)?, labels)?;
        self.opt.backward_step(&loss)?;
        Ok(vec![loss.to_scalar()?])
    }

    fn save_state(&self, dir: &Path) -> crate::Result<()> {
        save_varmap(&self.vars, &dir.join(SEGMENTER_FILE))?;
        save_tensors(&self.opt.state()?, &dir.join(OPT_FILE))
    }

    fn load_state(&mut self, dir: &Path) -> crate::Result<()> {
        load_varmap(&self.vars, &dir.join(SEGMENTER_FILE))?;
        self.opt.load_state(&load_tensors(&dir.join(OPT_FILE))?)?;
        Ok(())
    }
}
