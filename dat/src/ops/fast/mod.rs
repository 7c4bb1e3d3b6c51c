//! Fast CPU kernels for f32, exposed as Candle custom ops with their own backward.
//!
//! Every convolution is an im2col/col2im plus one matrix product per batch element
//! ([`gemm`]); work is split over the batch with rayon. The backward of each op is itself a
//! custom op, so Candle's `backward()` drives them like any built-in op, and a gradient
//! nobody needs (the input gradient of a layer fed with data) is never computed.

pub mod conv;
pub mod gemm;
pub mod plane;
mod storage;

use candle_core::{Result, Tensor};

use super::ConvParams;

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
    let ys = xs.contiguous()?.apply_op2(&weight.contiguous()?, op)?;
    add_channel_bias(ys, bias)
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
    let ys = xs.contiguous()?.apply_op2(&weight.contiguous()?, op)?;
    add_channel_bias(ys, bias)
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

/// Average pooling without padded cells; same contract as [`super::avg_pool2d`].
pub fn avg_pool2d(xs: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let op = plane::AvgPool {
        k: kernel,
        stride,
        pad: padding,
    };
    xs.contiguous()?.apply_op1(op)
}

fn add_channel_bias(ys: Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        None => Ok(ys),
        Some(b) => ys.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?),
    }
}
