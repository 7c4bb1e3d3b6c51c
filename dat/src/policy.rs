//! The steering policy: PilotNet (Bojarski et al., "End to End Learning for Self-Driving
//! Cars", 2016), a regressor from a camera frame to the steering torque in [0, 1]
//! (0.5 = straight), trained with MSE and Adam. Its input normalisation is fixed, as in
//! the paper: every frame enters as `pixel / 127.5 − 1` (`parl_dat::encoding`), never
//! learnt. The convolution stack is a config value so that the fully connected input
//! size follows the resolution; [`PolicyConfig::preset`] names the geometries.

use candle_core::{Module, Result, Tensor};
use candle_nn::{VarBuilder, VarMap};
use serde::Deserialize;

use crate::checkpoint::{TensorSpecs, specs_of};
use crate::init::seeded_var_builder;
use crate::nn::{Linear, conv_out};
use crate::ops::{self, Conv2d, ConvParams};

/// One convolution of the stack (no padding, as PilotNet).
#[derive(Debug, Clone, Copy, PartialEq, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct PolicyConv {
    pub channels: usize,
    pub kernel: usize,
    pub stride: usize,
}

/// PilotNet geometry and resolution.
#[derive(Debug, Clone, PartialEq, Deserialize)]
#[serde(deny_unknown_fields, default)]
pub struct PolicyConfig {
    pub height: usize,
    pub width: usize,
    pub convs: Vec<PolicyConv>,
    /// Hidden fully connected widths; a final layer to 1 output follows.
    pub hidden: Vec<usize>,
}

const fn pc(channels: usize, kernel: usize, stride: usize) -> PolicyConv {
    PolicyConv {
        channels,
        kernel,
        stride,
    }
}

impl PolicyConfig {
    /// PilotNet's five convolutions and FC 100-50-10-1.
    fn pilotnet(height: usize, width: usize) -> Self {
        Self {
            height,
            width,
            convs: vec![
                pc(24, 5, 2),
                pc(36, 5, 2),
                pc(48, 5, 2),
                pc(64, 3, 1),
                pc(64, 3, 1),
            ],
            hidden: vec![100, 50, 10],
        }
    }

    /// 16×32 frames, three small convolutions.
    pub fn tiny() -> Self {
        Self {
            height: 16,
            width: 32,
            convs: vec![pc(4, 3, 2), pc(8, 3, 2), pc(8, 3, 1)],
            hidden: vec![16, 8],
        }
    }

    /// PilotNet at our default 64×128.
    pub fn two_core() -> Self {
        Self::pilotnet(64, 128)
    }

    /// PilotNet at its original 66×200.
    pub fn paper() -> Self {
        Self::pilotnet(66, 200)
    }

    /// A named policy (`pilotnet`: five convolutions 24-36-48-64-64 and FC
    /// 100-50-10-1 at 64×128; `tiny`: the unit tests' small net at 16×32), as a
    /// round config names it. [`crate::Config::at_resolution`] adapts either to
    /// the round's frames.
    pub fn preset(name: &str) -> crate::Result<Self> {
        match name {
            "pilotnet" => Ok(Self::two_core()),
            "tiny" => Ok(Self::tiny()),
            other => Err(crate::Error::Config(format!(
                "unknown policy preset {other:?} (known: pilotnet, tiny)"
            ))),
        }
    }

    /// (channels, h, w) after the convolution stack, or a config error if it vanishes.
    pub fn conv_output(&self) -> crate::Result<(usize, usize, usize)> {
        let (mut c, mut h, mut w) = (3, self.height, self.width);
        for (i, k) in self.convs.iter().enumerate() {
            if h < k.kernel || w < k.kernel || k.stride == 0 {
                return Err(crate::Error::Config(format!(
                    "policy convolution {i} ({}x{} kernel) does not fit a {h}x{w} feature map \
                     (input {}x{})",
                    k.kernel, k.kernel, self.height, self.width
                )));
            }
            h = conv_out(h, k.kernel, k.stride, 0);
            w = conv_out(w, k.kernel, k.stride, 0);
            c = k.channels;
        }
        Ok((c, h, w))
    }
}

impl Default for PolicyConfig {
    fn default() -> Self {
        Self::two_core()
    }
}

/// Keys `conv.{i}.*`, `fc.{i}.*` (the last fc is the output).
#[derive(Debug, Clone)]
pub struct PilotNet {
    convs: Vec<Conv2d>,
    fcs: Vec<Linear>,
}

impl PilotNet {
    /// The steering policy: one output, the torque.
    pub fn new(cfg: &PolicyConfig, vb: VarBuilder) -> Result<Self> {
        Self::with_outputs(cfg, 1, vb)
    }

    /// The same convolutions and hidden layers with `outputs` outputs: the
    /// experiment's style classifier is a PilotNet with one logit per robot,
    /// so that it sees frames exactly as the policy does.
    pub fn with_outputs(cfg: &PolicyConfig, outputs: usize, vb: VarBuilder) -> Result<Self> {
        let (c, h, w) = cfg
            .conv_output()
            .map_err(|e| candle_core::Error::Msg(e.to_string()))?;
        let mut c_in = 3;
        let mut convs = Vec::new();
        for (i, k) in cfg.convs.iter().enumerate() {
            let fan_in = (c_in * k.kernel * k.kernel) as f64;
            let bound = 1. / fan_in.sqrt();
            convs.push(Conv2d::new(
                c_in,
                k.channels,
                k.kernel,
                ConvParams::new(k.stride, 0),
                true,
                candle_nn::Init::Uniform {
                    lo: -bound,
                    up: bound,
                },
                vb.pp(format!("conv.{i}")),
            )?);
            c_in = k.channels;
        }
        let mut fcs = Vec::new();
        let mut d_in = c * h * w;
        for (i, &d) in cfg
            .hidden
            .iter()
            .chain(std::iter::once(&outputs))
            .enumerate()
        {
            fcs.push(Linear::new(d_in, d, vb.pp(format!("fc.{i}")))?);
            d_in = d;
        }
        Ok(Self { convs, fcs })
    }

    /// (b, 3, h, w) → (b, outputs): the last layer's raw outputs (logits for
    /// a classifier; [`Module::forward`] turns the policy's one into a torque).
    pub fn outputs(&self, xs: &Tensor) -> Result<Tensor> {
        let mut xs = xs.clone();
        for c in &self.convs {
            xs = ops::relu(&c.forward(&xs)?)?;
        }
        let mut xs = xs.flatten_from(1)?;
        let last = self.fcs.len().saturating_sub(1);
        for (i, fc) in self.fcs.iter().enumerate() {
            xs = fc.forward(&xs)?;
            if i < last {
                xs = ops::relu(&xs)?;
            }
        }
        Ok(xs)
    }

    pub fn tensor_specs(cfg: &PolicyConfig) -> Result<TensorSpecs> {
        let map = VarMap::new();
        Self::new(cfg, seeded_var_builder(&map, 0, &candle_core::Device::Cpu))?;
        Ok(specs_of(&map))
    }

    /// Torque for every frame of a (b, 3, h, w) batch in [−1, 1]: (b,).
    pub fn predict(&self, frames: &Tensor) -> Result<Vec<f32>> {
        self.forward(frames)?.to_vec1()
    }
}

impl Module for PilotNet {
    /// (b, 3, h, w) → (b,): torques; 0.5 is added so that an untrained net steers straight.
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.outputs(xs)?.squeeze(1)? + 0.5
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Stored policies load by these names: the wider head must not rename
    /// or reshape anything but the last layer's output rows.
    #[test]
    fn a_wider_head_keeps_the_policy_parameter_names_and_shapes() -> Result<()> {
        let cfg = PolicyConfig::tiny();
        let policy = PilotNet::tensor_specs(&cfg)?;
        let vars = VarMap::new();
        let device = candle_core::Device::Cpu;
        let classifier = PilotNet::with_outputs(&cfg, 5, seeded_var_builder(&vars, 0, &device))?;
        let wide = specs_of(&vars);
        assert_eq!(
            policy.keys().collect::<Vec<_>>(),
            wide.keys().collect::<Vec<_>>()
        );
        let last = format!("fc.{}", cfg.hidden.len());
        for (name, shape) in &policy {
            let expected = match name.strip_prefix(&last) {
                Some(".weight") => vec![5, shape[1]],
                Some(".bias") => vec![5],
                _ => shape.clone(),
            };
            assert_eq!(wide[name], expected, "{name}");
        }
        let frames = Tensor::zeros(
            (2, 3, cfg.height, cfg.width),
            candle_core::DType::F32,
            &device,
        )?;
        assert_eq!(classifier.outputs(&frames)?.dims(), [2, 5]);
        Ok(())
    }
}
