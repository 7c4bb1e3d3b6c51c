//! Convolution layers whose parameters come from a `VarBuilder` and whose forward pass goes
//! through [`super::conv2d`] / [`super::conv_transpose2d`].

use candle_core::{Module, Result, Tensor};
use candle_nn::{Init, VarBuilder};

use super::ConvParams;

/// A 2-D convolution layer; safetensors keys `weight` (c_out, c_in, k, k) and `bias`.
#[derive(Debug, Clone)]
pub struct Conv2d {
    weight: Tensor,
    bias: Option<Tensor>,
    params: ConvParams,
}

impl Conv2d {
    /// `init` is the weight initialiser (Pix2PixHD uses N(0, 0.02)); the bias starts at 0.
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        params: ConvParams,
        bias: bool,
        init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (weight, bias) = weight_and_bias((c_out, c_in, kernel, kernel), c_out, bias, init, vb)?;
        Ok(Self {
            weight,
            bias,
            params,
        })
    }

    pub fn weight(&self) -> &Tensor {
        &self.weight
    }
}

impl Module for Conv2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        super::conv2d(xs, &self.weight, self.bias.as_ref(), self.params)
    }
}

/// A 2-D transposed convolution layer; safetensors keys `weight` (c_in, c_out, k, k) and
/// `bias`.
#[derive(Debug, Clone)]
pub struct ConvTranspose2d {
    weight: Tensor,
    bias: Option<Tensor>,
    params: ConvParams,
}

impl ConvTranspose2d {
    pub fn new(
        c_in: usize,
        c_out: usize,
        kernel: usize,
        params: ConvParams,
        bias: bool,
        init: Init,
        vb: VarBuilder,
    ) -> Result<Self> {
        let (weight, bias) = weight_and_bias((c_in, c_out, kernel, kernel), c_out, bias, init, vb)?;
        Ok(Self {
            weight,
            bias,
            params,
        })
    }
}

impl Module for ConvTranspose2d {
    fn forward(&self, xs: &Tensor) -> Result<Tensor> {
        super::conv_transpose2d(xs, &self.weight, self.bias.as_ref(), self.params)
    }
}

/// The `weight` of `shape` and, when asked for, a zero-initialised `bias` of `c_out`.
fn weight_and_bias(
    shape: (usize, usize, usize, usize),
    c_out: usize,
    bias: bool,
    init: Init,
    vb: VarBuilder,
) -> Result<(Tensor, Option<Tensor>)> {
    let weight = vb.get_with_hints(shape, "weight", init)?;
    let bias = bias
        .then(|| vb.get_with_hints(c_out, "bias", Init::Const(0.)))
        .transpose()?;
    Ok((weight, bias))
}
