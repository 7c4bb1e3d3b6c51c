//! Small building blocks shared by the networks: activations Candle lacks in a form whose
//! gradient is exact, linear layers with an explicit initialiser, and the
//! conv → instance-norm → activation blocks of Pix2PixHD. All convolutions, norms and pools go
//! through [`crate::ops`].

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use crate::ops::{self, Conv2d, ConvParams};

/// Instance-norm epsilon (PyTorch's default).
pub const IN_EPS: f64 = 1e-5;

pub use crate::ops::leaky_relu;

/// A fully connected layer with PyTorch's default initialisation
/// (U(−1/√fan_in, 1/√fan_in) for weight and bias); keys `weight` (out, in) and `bias`.
#[derive(Debug, Clone)]
pub struct Linear {
    inner: candle_nn::Linear,
}

impl Linear {
    pub fn new(d_in: usize, d_out: usize, vb: VarBuilder) -> Result<Self> {
        let bound = 1. / (d_in as f64).sqrt();
        let init = Init::Uniform {
            lo: -bound,
            up: bound,
        };
        Self::with_init(d_in, d_out, init, init, vb)
    }

    pub fn with_init(
        d_in: usize,
        d_out: usize,
        weight_init: Init,
        bias_init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let w = vb.get_with_hints((d_out, d_in), "weight", weight_init)?;
        let b = vb.get_with_hints(d_out, "bias", bias_init)?;
        Ok(Self {
            inner: candle_nn::Linear::new(w, Some(b)),
        })
    }
}

impl Module for Linear {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        self.inner.forward(xs)
    }
}

/// Activation after a [`ConvNormAct`] block.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    None,
    Relu,
    LeakyRelu(f64),
}

impl Activation {
    pub fn apply(self, xs: &Tensor) -> Result<Tensor> {
        match self {
            Self::None => Ok(xs.clone()),
            Self::Relu => ops::relu(xs),
            Self::LeakyRelu(s) => leaky_relu(xs, s),
        }
    }
}

/// `[reflection pad] → conv → [instance norm] → activation`, Pix2PixHD's basic unit.
#[derive(Debug, Clone)]
pub struct ConvNormAct {
    reflect: usize,
    conv: Conv2d,
    norm: bool,
    act: Activation,
}

/// Geometry of one [`ConvNormAct`].
#[derive(Debug, Clone, Copy)]
pub struct ConvSpec {
    pub c_in: usize,
    pub c_out: usize,
    pub kernel: usize,
    pub stride: usize,
    /// Zero padding inside the convolution.
    pub padding: usize,
    /// Reflection padding applied before the convolution.
    pub reflect: usize,
}

impl ConvNormAct {
    pub fn new(
        spec: ConvSpec,
        norm: bool,
        act: Activation,
        init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let conv = Conv2d::new(
            spec.c_in,
            spec.c_out,
            spec.kernel,
            ConvParams::new(spec.stride, spec.padding),
            true,
            init,
            vb,
        )?;
        Ok(Self {
            reflect: spec.reflect,
            conv,
            norm,
            act,
        })
    }
}

impl Module for ConvNormAct {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        let xs = if self.reflect > 0 {
            ops::reflection_pad2d(xs, self.reflect)?
        } else {
            xs.clone()
        };
        let xs = self.conv.forward(&xs)?;
        match (self.norm, self.act) {
            // One fused op: no intermediate activation or gradient.
            (true, Activation::Relu) => ops::instance_norm_act(&xs, IN_EPS, None),
            (true, Activation::LeakyRelu(s)) if s >= 0. => {
                ops::instance_norm_act(&xs, IN_EPS, Some(s))
            }
            (true, act) => act.apply(&ops::instance_norm(&xs, IN_EPS)?),
            (false, act) => act.apply(&xs),
        }
    }
}

/// Output side of a convolution.
pub const fn conv_out(size: usize, kernel: usize, stride: usize, padding: usize) -> usize {
    (size + 2 * padding).saturating_sub(kernel) / stride + 1
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::Device;

    #[test]
    fn leaky_relu_values_and_gradient() -> anyhow::Result<()> {
        let x = candle_core::Var::new(&[-2f32, -0.5, 0.5, 3.], &Device::Cpu)?;
        let y = leaky_relu(&x, 0.2)?;
        assert_eq!(y.to_vec1::<f32>()?, vec![-0.4, -0.1, 0.5, 3.]);
        let g = y.sum_all()?.backward()?;
        let gx = g.get(&x).map(|t| t.to_vec1::<f32>()).transpose()?;
        assert_eq!(gx, Some(vec![0.2, 0.2, 1., 1.]));
        Ok(())
    }
}
