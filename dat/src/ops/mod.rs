//! The convolution, padding, normalisation and pooling ops every network in this crate uses.
//!
//! Models call these functions and layers, never Candle's conv methods directly, so the
//! implementation behind them can change (fast CPU kernels with their own backward, or
//! Candle's own ops for comparison and for CUDA) without touching model code.
//!
//! [`backend`] selects the implementation: [`fast`] (default for f32 on the CPU) or
//! Candle's ops ([`reference`], always used on other devices and dtypes).
//!
//! [`reference`] builds each op from Candle primitives that Candle can differentiate; it is
//! the behaviour every faster implementation must match.

mod backend;
pub mod fast;
pub mod reference;

mod layers;

pub use backend::{Backend, backend, set_backend};
pub use layers::{Conv2d, ConvTranspose2d};

use candle_core::{Result, Tensor};

/// Stride and padding of a 2-D convolution or transposed convolution (square, dilation 1,
/// groups 1: all that PARL's networks use).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvParams {
    pub stride: usize,
    pub padding: usize,
    /// Extra rows/columns added at the bottom/right of a transposed convolution's output
    /// (PyTorch's `output_padding`); ignored by `conv2d`.
    pub output_padding: usize,
}

impl ConvParams {
    pub const fn new(stride: usize, padding: usize) -> Self {
        Self {
            stride,
            padding,
            output_padding: 0,
        }
    }

    pub const fn with_output_padding(self, output_padding: usize) -> Self {
        Self {
            output_padding,
            ..self
        }
    }
}

/// 2-D convolution. `xs`: (b, c_in, h, w); `weight`: (c_out, c_in, k, k); `bias`: (c_out).
pub fn conv2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    params: ConvParams,
) -> Result<Tensor> {
    if backend::use_fast(&[xs, weight]) && bias.is_none_or(|b| backend::use_fast(&[b])) {
        return fast::conv2d(xs, weight, bias, params);
    }
    reference::conv2d(xs, weight, bias, params)
}

/// 2-D transposed convolution. `xs`: (b, c_in, h, w); `weight`: (c_in, c_out, k, k) as in
/// PyTorch; output side `(h - 1)·stride - 2·padding + k + output_padding`.
pub fn conv_transpose2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    params: ConvParams,
) -> Result<Tensor> {
    if backend::use_fast(&[xs, weight]) && bias.is_none_or(|b| backend::use_fast(&[b])) {
        return fast::conv_transpose2d(xs, weight, bias, params);
    }
    reference::conv_transpose2d(xs, weight, bias, params)
}

/// Reflection padding of the last two dims by `pad` on every side (PyTorch's
/// `ReflectionPad2d`); needs `pad < h` and `pad < w`.
pub fn reflection_pad2d(xs: &Tensor, pad: usize) -> Result<Tensor> {
    if backend::use_fast(&[xs]) {
        return fast::reflection_pad2d(xs, pad);
    }
    reference::reflection_pad2d(xs, pad)
}

/// Instance normalisation without affine parameters: each (sample, channel) plane is shifted
/// to mean 0 and scaled to variance 1 (biased variance, as PyTorch's `InstanceNorm2d`).
pub fn instance_norm(xs: &Tensor, eps: f64) -> Result<Tensor> {
    if backend::use_fast(&[xs]) {
        return fast::instance_norm(xs, eps);
    }
    reference::instance_norm(xs, eps)
}

/// Instance norm followed by ReLU (`slope` `None`) or leaky ReLU with `slope ≥ 0`: the
/// `norm → activation` pair of every Pix2PixHD block, fused on the CPU into one op with a
/// one-pass backward (no intermediate activation or gradient).
pub fn instance_norm_act(xs: &Tensor, eps: f64, slope: Option<f64>) -> Result<Tensor> {
    if slope.is_some_and(|s| s.is_nan() || s < 0.) {
        candle_core::bail!("instance_norm_act: leaky slope {slope:?} must be >= 0")
    }
    if backend::use_fast(&[xs]) {
        return fast::instance_norm_act(xs, eps, slope);
    }
    let ys = reference::instance_norm(xs, eps)?;
    match slope {
        None => ys.relu(),
        Some(s) => candle_nn::ops::leaky_relu(&ys, s),
    }
}

/// Average pooling with `count_include_pad = false` (padded cells are not counted), as
/// Pix2PixHD uses between discriminator scales: `AvgPool2d(3, stride 2, padding 1)`.
pub fn avg_pool2d(xs: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    if backend::use_fast(&[xs]) {
        return fast::avg_pool2d(xs, kernel, stride, padding);
    }
    reference::avg_pool2d(xs, kernel, stride, padding)
}

/// ReLU. Same as Candle's `relu`, with a one-pass backward on the CPU.
pub fn relu(xs: &Tensor) -> Result<Tensor> {
    if backend::use_fast(&[xs]) {
        return fast::relu(xs);
    }
    xs.relu()
}

/// Leaky ReLU with `slope` for negative inputs (Pix2PixHD's discriminators use 0.2).
pub fn leaky_relu(xs: &Tensor, slope: f64) -> Result<Tensor> {
    if backend::use_fast(&[xs]) {
        return fast::leaky_relu(xs, slope);
    }
    candle_nn::ops::leaky_relu(xs, slope)
}

/// tanh. Same as Candle's `tanh`, parallel and with a one-pass backward on the CPU.
pub fn tanh(xs: &Tensor) -> Result<Tensor> {
    if backend::use_fast(&[xs]) {
        return fast::tanh(xs);
    }
    xs.tanh()
}

/// `mean |a − b|` over all elements of two same-shape tensors, a scalar: the L1 loss of
/// Pix2PixHD's feature matching. One op with a one-pass backward on the CPU (subgradient 0
/// where `a = b`, as PyTorch's `l1_loss`); Candle's `sub → abs → mean_all` elsewhere.
pub fn mean_abs_diff(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    if a.dims() != b.dims() {
        candle_core::bail!(
            "mean_abs_diff: shapes {:?} and {:?} differ",
            a.dims(),
            b.dims()
        )
    }
    if backend::use_fast(&[a, b]) {
        return fast::mean_abs_diff(a, b);
    }
    (a - b)?.abs()?.mean_all()
}
