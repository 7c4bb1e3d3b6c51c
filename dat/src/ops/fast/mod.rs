//! Fast CPU kernels for f32, exposed as Candle custom ops with their own backward.
//!
//! Every convolution is an im2col/col2im plus one matrix product per batch element
//! ([`gemm`]); work is split over the batch on a pool of blocking workers ([`workers`]). The backward of each op is itself a
//! custom op, so Candle's `backward()` drives them like any built-in op, and a gradient
//! nobody needs (the input gradient of a layer fed with data) is never computed.

pub mod adam;
pub mod conv;
pub mod gemm;
pub mod loss;
pub mod plane;
pub mod pointwise;
pub(crate) mod simd;
mod storage;
mod workers;

use candle_core::{Result, Tensor};

use super::ConvParams;

/// Threads the kernels split work over (Candle's CPU pool plus the calling thread).
pub fn threads() -> usize {
    storage::pool_threads()
}

/// 2-D convolution; same contract as [`super::conv2d`], inputs must be f32 on the CPU.
pub fn conv2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    params: ConvParams,
) -> Result<Tensor> {
    let op = conv::ConvForward {
        stride: params.stride.max(1),
        pad: params.padding,
    };
    apply_with_bias(xs, weight, bias, op)
}

/// 2-D transposed convolution; same contract as [`super::conv_transpose2d`].
pub fn conv_transpose2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    params: ConvParams,
) -> Result<Tensor> {
    let (_, _, h, w) = xs.dims4()?;
    let (_, _, k, _) = weight.dims4()?;
    let ConvParams {
        stride,
        padding,
        output_padding,
    } = params;
    let stride = stride.max(1);
    if output_padding >= stride {
        candle_core::bail!(
            "conv_transpose2d: output padding {output_padding} must be smaller than stride {stride}"
        )
    }
    let side = |n: usize| ((n - 1) * stride + k + output_padding).checked_sub(2 * padding);
    let (Some(oh), Some(ow)) = (side(h), side(w)) else {
        candle_core::bail!("conv_transpose2d: padding {padding} too large for {h}x{w}, kernel {k}")
    };
    let op = conv::ConvInputGrad {
        stride,
        pad: padding,
        h: oh,
        w: ow,
    };
    apply_with_bias(xs, weight, bias, op)
}

/// Applies a convolution op, with its bias fused in when there is one.
fn apply_with_bias<Op>(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    op: Op,
) -> Result<Tensor>
where
    Op: conv::BiasedConv + Copy + Send + Sync + 'static,
{
    let (xs, weight) = (xs.contiguous()?, weight.contiguous()?);
    match bias {
        None => xs.apply_op2(&weight, op),
        Some(b) => xs.apply_op3(&weight, &b.contiguous()?, conv::WithBias(op)),
    }
}

/// ReLU with a one-pass backward.
pub fn relu(xs: &Tensor) -> Result<Tensor> {
    xs.contiguous()?.apply_op1(pointwise::Activation::Relu)
}

/// Leaky ReLU (`x` for `x > 0`, else `slope·x`) with a one-pass backward.
pub fn leaky_relu(xs: &Tensor, slope: f64) -> Result<Tensor> {
    xs.contiguous()?
        .apply_op1(pointwise::Activation::LeakyRelu(slope as f32))
}

/// tanh, parallel, with a one-pass backward from its output.
pub fn tanh(xs: &Tensor) -> Result<Tensor> {
    xs.contiguous()?.apply_op1(pointwise::Activation::Tanh)
}

/// `mean |a − b|` as one op; same contract as [`super::mean_abs_diff`].
pub fn mean_abs_diff(a: &Tensor, b: &Tensor) -> Result<Tensor> {
    a.contiguous()?
        .apply_op2(&b.contiguous()?, loss::MeanAbsDiff)
}

/// Reflection padding; same contract as [`super::reflection_pad2d`].
pub fn reflection_pad2d(xs: &Tensor, pad: usize) -> Result<Tensor> {
    if pad == 0 {
        return Ok(xs.clone());
    }
    xs.contiguous()?.apply_op1(plane::ReflectionPad { pad })
}

/// Fused instance norm; same contract as [`super::instance_norm`].
pub fn instance_norm(xs: &Tensor, eps: f64) -> Result<Tensor> {
    xs.contiguous()?.apply_op1(plane::InstanceNorm { eps })
}

/// Instance norm then ReLU (`slope` `None`) or leaky ReLU, fused; same contract as
/// [`super::instance_norm_act`].
pub fn instance_norm_act(xs: &Tensor, eps: f64, slope: Option<f64>) -> Result<Tensor> {
    let act = match slope {
        None => pointwise::Activation::Relu,
        Some(s) => pointwise::Activation::LeakyRelu(s as f32),
    };
    xs.contiguous()?
        .apply_op1(plane::InstanceNormAct { eps, act })
}

/// Average pooling without padded cells; same contract as [`super::avg_pool2d`].
pub fn avg_pool2d(xs: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let op = plane::AvgPool {
        k: kernel,
        stride,
        pad: padding,
    };
    xs.contiguous()?.apply_op1(op)
}
