//! Every op of [`super`] composed from Candle primitives that Candle can differentiate.
//!
//! Candle 0.11 has no reflection padding, instance norm layer, average-pool backward for
//! kernel ≠ stride, or transposed-convolution backward with `output_padding`; each is
//! rebuilt here from ops whose gradients are correct (`index_select`, `narrow`, plain
//! convolutions, reductions).

use candle_core::{D, DType, Result, Tensor};

use super::ConvParams;

pub fn conv2d(
    xs: &Tensor,
    weight: &Tensor,
    bias: Option<&Tensor>,
    params: ConvParams,
) -> Result<Tensor> {
    let ys = xs.conv2d(weight, params.padding, params.stride, 1, 1)?;
    add_channel_bias(ys, bias)
}

/// Computes the full transposed convolution (padding 0), then crops `padding` from the
/// top-left and keeps the output size; rows past the full output (when
/// `output_padding > padding`) receive no input and are zero.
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
    let full = xs.conv_transpose2d(weight, 0, 0, stride, 1)?;
    let out_h = ((h - 1) * stride + k + output_padding).saturating_sub(2 * padding);
    let out_w = ((w - 1) * stride + k + output_padding).saturating_sub(2 * padding);
    let ys = crop_or_zero_extend(&full, 2, padding, out_h)?;
    let ys = crop_or_zero_extend(&ys, 3, padding, out_w)?;
    add_channel_bias(ys, bias)
}

fn crop_or_zero_extend(xs: &Tensor, dim: usize, start: usize, len: usize) -> Result<Tensor> {
    let size = xs.dim(dim)?;
    let kept = len.min(size.saturating_sub(start));
    let ys = xs.narrow(dim, start, kept)?;
    if kept == len {
        Ok(ys)
    } else {
        ys.pad_with_zeros(dim, 0, len - kept)
    }
}

fn add_channel_bias(ys: Tensor, bias: Option<&Tensor>) -> Result<Tensor> {
    match bias {
        None => Ok(ys),
        Some(b) => ys.broadcast_add(&b.reshape((1, b.elem_count(), 1, 1))?),
    }
}

pub fn reflection_pad2d(xs: &Tensor, pad: usize) -> Result<Tensor> {
    if pad == 0 {
        return Ok(xs.clone());
    }
    let (_, _, h, w) = xs.dims4()?;
    if pad >= h || pad >= w {
        candle_core::bail!("reflection padding {pad} needs a plane larger than {h}x{w}")
    }
    let xs = xs.index_select(&reflected_indices(h, pad, xs)?, 2)?;
    xs.index_select(&reflected_indices(w, pad, &xs)?, 3)
}

/// Source index of each padded position: `-1 → 1`, `n → n - 2` (the edge is not repeated).
fn reflected_indices(n: usize, pad: usize, like: &Tensor) -> Result<Tensor> {
    let last = (n - 1) as i64;
    let idx: Vec<u32> = (-(pad as i64)..(n + pad) as i64)
        .map(|i| {
            let r = if i < 0 {
                -i
            } else if i > last {
                2 * last - i
            } else {
                i
            };
            r as u32
        })
        .collect();
    Tensor::from_vec(idx, n + 2 * pad, like.device())
}

pub fn instance_norm(xs: &Tensor, eps: f64) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let planes = xs.reshape((b, c, h * w))?;
    let mean = planes.mean_keepdim(D::Minus1)?;
    let centred = planes.broadcast_sub(&mean)?;
    let var = centred.sqr()?.mean_keepdim(D::Minus1)?;
    let ys = centred.broadcast_div(&(var + eps)?.sqrt()?)?;
    ys.reshape((b, c, h, w))
}

/// Sums each window with a ones kernel on (b·c, 1, h, w) planes and divides by the number
/// of real (unpadded) cells in it.
pub fn avg_pool2d(xs: &Tensor, kernel: usize, stride: usize, padding: usize) -> Result<Tensor> {
    let (b, c, h, w) = xs.dims4()?;
    let ones_kernel = Tensor::ones((1, 1, kernel, kernel), xs.dtype(), xs.device())?;
    let planes = xs.reshape((b * c, 1, h, w))?;
    let sums = planes.conv2d(&ones_kernel, padding, stride, 1, 1)?;
    let counts = Tensor::ones((1, 1, h, w), DType::F32, xs.device())?
        .conv2d(&ones_kernel.to_dtype(DType::F32)?, padding, stride, 1, 1)?
        .to_dtype(xs.dtype())?;
    let (_, _, oh, ow) = sums.dims4()?;
    sums.broadcast_div(&counts)?.reshape((b, c, oh, ow))
}
