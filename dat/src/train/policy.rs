//! Imitation-learning training of the steering policy: MSE between predicted and recorded
//! torque, Adam. Used for a robot's local policy, the cloud's assisted policy (PARL step 8)
//! and the robot's fine-tuning (step 9).

use std::path::Path;

use candle_core::{Device, Module, Tensor};
use candle_nn::VarMap;

use crate::checkpoint::{load_tensors, load_varmap, save_tensors, save_varmap};
use crate::error::{Error, Result};
use crate::init::seeded_var_builder;
use crate::optim::{Adam, AdamConfig};
use crate::policy::{PilotNet, PolicyConfig};
use crate::train::{BatchSource, Trainer};

pub const POLICY_FILE: &str = "policy.safetensors";
const OPT_FILE: &str = "optim_policy.safetensors";

/// A policy, its parameters and its optimiser.
pub struct PolicyTrainer {
    vars: VarMap,
    net: PilotNet,
    opt: Adam,
}

impl std::fmt::Debug for PolicyTrainer {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        f.debug_struct("PolicyTrainer")
            .field("net", &self.net)
            .finish_non_exhaustive()
    }
}

impl PolicyTrainer {
    pub fn new(cfg: &PolicyConfig, adam: AdamConfig, seed: u64, device: &Device) -> Result<Self> {
        let vars = VarMap::new();
        let net = PilotNet::new(cfg, seeded_var_builder(&vars, seed, device))?;
        let opt = Adam::new(&[("policy", &vars)], adam)?;
        Ok(Self { vars, net, opt })
    }

    pub fn net(&self) -> &PilotNet {
        &self.net
    }

    pub fn vars(&self) -> &VarMap {
        &self.vars
    }

    /// Sets the optimiser's learning rate for the steps that follow (a
    /// schedule; the rate is not part of a checkpoint, so a resumed run sets
    /// it again before each epoch).
    pub fn set_learning_rate(&mut self, lr: f64) {
        self.opt.set_lr(lr);
    }

    /// Mean absolute torque error over `data` ([frames, torques] batches of `batch_size`).
    pub fn mean_abs_error(&self, data: &dyn BatchSource, batch_size: usize) -> Result<f32> {
        let mut sum = 0f64;
        let n = data.len();
        let idx: Vec<usize> = (0..n).collect();
        for chunk in idx.chunks(batch_size.max(1)) {
            let batch = data.batch(chunk)?;
            let [frames, torques] = batch.as_slice() else {
                return Err(Error::Input("policy batches are [frames, torques]".into()));
            };
            let err = (self.net.forward(frames)? - torques)?.abs()?.sum_all()?;
            sum += err.to_scalar::<f32>()? as f64;
        }
        Ok((sum / n.max(1) as f64) as f32)
    }
}

impl Trainer for PolicyTrainer {
    fn loss_names(&self) -> Vec<String> {
        vec!["mse".into()]
    }

    /// `batch` = [frames (b, 3, h, w), torques (b,)].
    fn train_batch(&mut self, batch: &[Tensor]) -> Result<Vec<f32>> {
        let [frames, torques] = batch else {
            return Err(Error::Input(format!(
                "policy batches are [frames, torques], got {} tensors",
                batch.len()
            )));
        };
        let loss = (self.net.forward(frames)? - torques)?.sqr()?.mean_all()?;
        self.opt.backward_step(&loss)?;
        Ok(vec![loss.to_scalar()?])
    }

    fn save_state(&self, dir: &Path) -> Result<()> {
        save_varmap(&self.vars, &dir.join(POLICY_FILE))?;
        save_tensors(&self.opt.state()?, &dir.join(OPT_FILE))
    }

    fn load_state(&mut self, dir: &Path) -> Result<()> {
        load_varmap(&self.vars, &dir.join(POLICY_FILE))?;
        self.opt.load_state(&load_tensors(&dir.join(OPT_FILE))?)?;
        Ok(())
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::testing::{assert_every_parameter_gets_a_gradient, rand_tensor};
    use crate::train::{LoopConfig, TensorSource, run_epochs};

    fn data(n: usize) -> (Tensor, Tensor) {
        let frames = rand_tensor(&[n, 3, 16, 32], 11, -1., 1.);
        // A learnable label: torque follows the mean brightness of the left vs right half.
        let left = frames
            .narrow(3, 0, 16)
            .and_then(|t| t.mean((1, 2, 3)))
            .expect("l");
        let right = frames
            .narrow(3, 16, 16)
            .and_then(|t| t.mean((1, 2, 3)))
            .expect("r");
        let torques = ((left - right).expect("d") * 2.)
            .and_then(|t| t + 0.5)
            .expect("t");
        (frames, torques)
    }

    #[test]
    fn shapes_gradients_and_config_errors() -> anyhow::Result<()> {
        let t = PolicyTrainer::new(
            &PolicyConfig::tiny(),
            AdamConfig::default(),
            0,
            &Device::Cpu,
        )?;
        let (frames, torques) = data(4);
        let out = t.net().forward(&frames)?;
        assert_eq!(out.dims(), &[4]);
        let loss = (out - torques)?.sqr()?.mean_all()?;
        assert_every_parameter_gets_a_gradient(t.vars(), &loss, "policy");
        let mut small = PolicyConfig::two_core();
        small.height = 16;
        assert!(matches!(small.conv_output(), Err(crate::Error::Config(_))));
        // PilotNet at 66x200 has about 250k parameters.
        let n: usize = PilotNet::tensor_specs(&PolicyConfig::paper())?
            .values()
            .map(|s| s.iter().product::<usize>())
            .sum();
        assert!((240_000..260_000).contains(&n), "{n}");
        Ok(())
    }

    /// PilotNet at its published 66×200 reaches a stride-2 convolution (31×98 → 14×47) whose
    /// backward needs output padding 0 in height but 1 in width; Candle 0.11's conv2d backward
    /// derives both from the height and fails, so this trains only through the fast ops.
    #[test]
    fn paper_resolution_trains() -> anyhow::Result<()> {
        let mut t = PolicyTrainer::new(
            &PolicyConfig::paper(),
            AdamConfig::default(),
            0,
            &Device::Cpu,
        )?;
        let frames = rand_tensor(&[2, 3, 66, 200], 3, -1., 1.);
        let torques = Tensor::new(&[0.3f32, 0.7], &Device::Cpu)?;
        t.train_batch(&[frames, torques])?;
        Ok(())
    }

    #[test]
    fn overfits_a_tiny_set_and_reloads_identically() -> anyhow::Result<()> {
        let mut t = PolicyTrainer::new(
            &PolicyConfig::tiny(),
            AdamConfig::default(),
            1,
            &Device::Cpu,
        )?;
        let (frames, torques) = data(16);
        let src = TensorSource::new(vec![frames.clone(), torques])?;
        let dir = tempfile::tempdir()?;
        let cfg = LoopConfig {
            epochs: 60,
            batch_size: 8,
            seed: 0,
            progress: false,
        };
        let hist = run_epochs(&mut t, &src, &cfg, Some(dir.path()))?;
        let (first, last) = (hist[0].get("mse"), hist[59].get("mse"));
        assert!(last < first.map(|f| f * 0.2), "{first:?} -> {last:?}");
        let mae = t.mean_abs_error(&src, 5)?;
        assert!(mae < 0.1, "{mae}");
        let fresh = PolicyTrainer::new(
            &PolicyConfig::tiny(),
            AdamConfig::default(),
            7,
            &Device::Cpu,
        )?;
        load_varmap(fresh.vars(), &dir.path().join(POLICY_FILE))?;
        assert_eq!(fresh.net().predict(&frames)?, t.net().predict(&frames)?);
        Ok(())
    }
}
