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
    seed: u64,
    jitter: ColourJitter,
}

/// Photometric augmentation of training frames: each frame's channels are
/// scaled by a gain in `1 ± gain` and shifted by `± offset` (in the
/// normalised [−1, 1] units of `parl_dat::encoding`), independently per
/// channel, before the forward pass. Why: a stopped car is mostly recorded
/// by one robot, in that robot's colours; the policy should learn the car,
/// not the palette it was seen in (the colour augmentation of standard
/// driving-policy training). Zero strength is no augmentation.
#[derive(Debug, Clone, Copy, PartialEq, Default, serde::Serialize, serde::Deserialize)]
pub struct ColourJitter {
    pub gain: f32,
    pub offset: f32,
}

/// `GAIN,OFFSET`, as command lines take it.
impl std::fmt::Display for ColourJitter {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(f, "{},{}", self.gain, self.offset)
    }
}

impl std::str::FromStr for ColourJitter {
    type Err = String;

    fn from_str(s: &str) -> std::result::Result<Self, Self::Err> {
        let parse = |v: &str| -> std::result::Result<f32, String> {
            let v: f32 = v
                .trim()
                .parse()
                .map_err(|e| format!("{v:?} is not a number: {e}"))?;
            if (0.0..=1.0).contains(&v) {
                Ok(v)
            } else {
                Err(format!("{v} is outside [0, 1]"))
            }
        };
        let (gain, offset) = s
            .split_once(',')
            .ok_or_else(|| format!("expected GAIN,OFFSET (e.g. 0.4,0.15), got {s:?}"))?;
        Ok(ColourJitter {
            gain: parse(gain)?,
            offset: parse(offset)?,
        })
    }
}

impl ColourJitter {
    pub const OFF: ColourJitter = ColourJitter {
        gain: 0.0,
        offset: 0.0,
    };

    fn is_off(&self) -> bool {
        self.gain == 0.0 && self.offset == 0.0
    }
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
        Ok(Self {
            vars,
            net,
            opt,
            seed,
            jitter: ColourJitter::OFF,
        })
    }

    /// Augments every training batch from now on (evaluation never is).
    pub fn set_colour_jitter(&mut self, jitter: ColourJitter) {
        self.jitter = jitter;
    }

    /// `frames` (b, 3, h, w) with [`ColourJitter`] applied. The draws are a
    /// function of the seed and the optimiser's step count, so a run resumed
    /// from a checkpoint augments exactly as an uninterrupted one.
    fn jittered(&self, frames: &Tensor) -> Result<Tensor> {
        use rand::{Rng, SeedableRng};
        let (b, c, _, _) = frames.dims4()?;
        let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(
            self.seed ^ self.opt.step_count().wrapping_mul(0x9e37_79b9_7f4a_7c15),
        );
        let mut draw = |scale: f32| (2.0 * rng.random::<f32>() - 1.0) * scale;
        let gains: Vec<f32> = (0..b * c).map(|_| 1.0 + draw(self.jitter.gain)).collect();
        let offsets: Vec<f32> = (0..b * c).map(|_| draw(self.jitter.offset)).collect();
        let device = frames.device();
        let gains = Tensor::from_vec(gains, (b, c, 1, 1), device)?;
        let offsets = Tensor::from_vec(offsets, (b, c, 1, 1), device)?;
        // Gain about black (−1), so a dark pixel stays dark.
        let shifted = (frames + 1.0)?.broadcast_mul(&gains)?;
        Ok((shifted.broadcast_add(&offsets)? - 1.0)?.clamp(-1f32, 1f32)?)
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
        let frames = if self.jitter.is_off() {
            frames.clone()
        } else {
            self.jittered(frames)?
        };
        let loss = (self.net.forward(&frames)? - torques)?.sqr()?.mean_all()?;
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

    #[test]
    fn colour_jitter_varies_per_frame_and_step_and_repeats_from_a_checkpoint() -> anyhow::Result<()>
    {
        let jitter = ColourJitter {
            gain: 0.4,
            offset: 0.15,
        };
        let new = |seed| -> anyhow::Result<PolicyTrainer> {
            let mut t = PolicyTrainer::new(
                &PolicyConfig::tiny(),
                AdamConfig::default(),
                seed,
                &Device::Cpu,
            )?;
            t.set_colour_jitter(jitter);
            Ok(t)
        };
        let (frames, torques) = data(4);
        let mut t = new(3)?;
        let a = t.jittered(&frames)?;
        // Inside the normalised range, not the input, and not one gain for all.
        assert!(a.min_all()?.to_scalar::<f32>()? >= -1.0);
        assert!(a.max_all()?.to_scalar::<f32>()? <= 1.0);
        let change = (&a - &frames)?.abs()?.mean((1, 2, 3))?.to_vec1::<f32>()?;
        assert!(change.iter().all(|&c| c > 1e-3), "{change:?}");
        assert!(
            change.windows(2).any(|w| (w[0] - w[1]).abs() > 1e-3),
            "{change:?}"
        );
        // The same draw until the optimiser steps; then another.
        assert_eq!(
            t.jittered(&frames)?.flatten_all()?.to_vec1::<f32>()?,
            a.flatten_all()?.to_vec1::<f32>()?
        );
        let dir = tempfile::tempdir()?;
        t.save_state(dir.path())?;
        t.train_batch(&[frames.clone(), torques])?;
        let b = t.jittered(&frames)?;
        assert!((&b - &a)?.abs()?.max_all()?.to_scalar::<f32>()? > 1e-3);
        // A trainer resumed from the checkpoint draws what the original drew.
        let mut resumed = new(3)?;
        resumed.load_state(dir.path())?;
        assert_eq!(
            resumed.jittered(&frames)?.flatten_all()?.to_vec1::<f32>()?,
            a.flatten_all()?.to_vec1::<f32>()?
        );
        Ok(())
    }

    #[test]
    fn colour_jitter_reads_gain_comma_offset_and_refuses_the_rest() {
        let j: ColourJitter = "0.4,0.15".parse().expect("parses");
        assert_eq!(
            j,
            ColourJitter {
                gain: 0.4,
                offset: 0.15
            }
        );
        assert_eq!(j.to_string().parse::<ColourJitter>(), Ok(j));
        assert_eq!("0,0".parse::<ColourJitter>(), Ok(ColourJitter::OFF));
        for bad in ["0.4", "a,0.1", "0.4,1.5", "-0.1,0"] {
            let err = bad.parse::<ColourJitter>().expect_err(bad);
            assert!(!err.is_empty(), "{bad}");
        }
    }
}
