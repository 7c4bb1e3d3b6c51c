//! Convolution and transposed convolution as im2col / col2im plus one matrix product per
//! batch element.
//!
//! Three kernels, each the others' adjoint, cover both ops and all their gradients. With
//! `A` the convolution `x (c_in, h, w) ↦ y (c_out, oh, ow)` of weight `W (c_out, c_in, k, k)`:
//! * [`ConvForward`]: `y = A x = W · im2col(x)`;
//! * [`ConvInputGrad`]: `Aᵀ g = col2im(Wᵀ · g)`: the conv input gradient and, with the same
//!   weight layout `(c_in_T, c_out_T, k, k)`, the transposed convolution's forward pass;
//! * [`ConvWeightGrad`]: `dW = Σ_b g_b · im2col(x_b)ᵀ`.
//!
//! For stride 1, when the gradient has fewer channels than the input (the generator's final
//! 7×7 conv 32→3, a PatchGAN's 1-channel head), `Aᵀ g` and `dW` are computed instead from
//! the small im2col of `g` padded by `k-1-p` with the kernel flipped ("flipped" mode), which
//! avoids materialising the `c_in·k² × oh·ow` column matrix that makes Candle slow there.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::pointwise::ChannelSum;
use super::storage::contiguous_f32;

mod columns;
mod products;
#[cfg(test)]
mod tests;

pub use columns::{col2im, im2col};
pub use products::{conv_forward, conv_input_grad, conv_weight_grad};

/// Spatial geometry of the convolution `A` (input side `h × w`, output side `oh × ow`).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct ConvGeometry {
    pub c_in: usize,
    pub h: usize,
    pub w: usize,
    pub c_out: usize,
    pub oh: usize,
    pub ow: usize,
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl ConvGeometry {
    fn in_plane(&self) -> usize {
        self.h * self.w
    }
    fn out_plane(&self) -> usize {
        self.oh * self.ow
    }
    /// Rows of the forward column matrix.
    fn kdim(&self) -> usize {
        self.c_in * self.k * self.k
    }
    /// Whether the flipped (im2col of the gradient) path is valid and moves less data.
    fn use_flipped(&self) -> bool {
        self.stride == 1
            && self.pad < self.k
            && self.c_out * self.in_plane() < self.c_in * self.out_plane()
    }
}

/// Shape checks shared by the ops: `x (b, c, h, w)` against the geometry's input side.
fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    match l.shape().dims() {
        &[b, c, h, w] => Ok((b, c, h, w)),
        d => candle_core::bail!("{what}: expected a 4-D tensor, got shape {d:?}"),
    }
}

/// `A x` for `x (b, c_in, h, w)` and `W (c_out, c_in, k, k)`; differentiable in both.
#[derive(Debug, Clone, Copy)]
pub struct ConvForward {
    pub stride: usize,
    pub pad: usize,
}

/// A convolution op that adds a per-output-channel bias while it writes its output
/// ([`WithBias`]): no zeroing or bias pass over the output of its own.
pub trait BiasedConv: CustomOp2 {
    /// The op's forward pass plus `bias` (one value per output channel; checked).
    fn cpu_fwd_biased(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)>;
}

/// A bias must have one value per output channel.
fn check_bias(bias: Option<&[f32]>, channels: usize) -> Result<()> {
    match bias {
        Some(bs) if bs.len() != channels => {
            candle_core::bail!(
                "conv with bias: {} biases for {channels} channels",
                bs.len()
            )
        }
        _ => Ok(()),
    }
}

impl CustomOp2 for ConvForward {
    fn name(&self) -> &'static str {
        "parl-conv2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_fwd_biased(s1, l1, s2, l2, None)
    }

    fn bwd(
        &self,
        x: &Tensor,
        wt: &Tensor,
        _res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (_, _, h, w) = x.dims4()?;
        let dx = if x.track_op() {
            let op = ConvInputGrad {
                stride: self.stride,
                pad: self.pad,
                h,
                w,
            };
            Some(dy.apply_op2_no_bwd(wt, &op)?)
        } else {
            None
        };
        let wg = ConvWeightGrad {
            stride: self.stride,
            pad: self.pad,
            k: wt.dim(2)?,
        };
        let dw = wt
            .track_op()
            .then(|| x.apply_op2_no_bwd(&dy, &wg))
            .transpose()?;
        Ok((dx, dw))
    }
}

impl BiasedConv for ConvForward {
    fn cpu_fwd_biased(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, c_in, h, w) = dims4(l1, "conv2d input")?;
        let (c_out, c_in_w, k, k2) = dims4(l2, "conv2d weight")?;
        if c_in_w != c_in || k != k2 {
            candle_core::bail!(
                "conv2d: weight {:?} does not fit input {:?}",
                l2.dims(),
                l1.dims()
            )
        }
        if h + 2 * self.pad < k || w + 2 * self.pad < k {
            candle_core::bail!("conv2d: kernel {k} larger than padded input {h}x{w}")
        }
        let g = ConvGeometry {
            c_in,
            h,
            w,
            c_out,
            oh: (h + 2 * self.pad - k) / self.stride + 1,
            ow: (w + 2 * self.pad - k) / self.stride + 1,
            k,
            stride: self.stride,
            pad: self.pad,
        };
        let x = contiguous_f32(s1, l1)?;
        let wt = contiguous_f32(s2, l2)?;
        check_bias(bias, c_out)?;
        let y = conv_forward(x, wt, bias, b, &g);
        Ok((CpuStorage::F32(y), Shape::from((b, c_out, g.oh, g.ow))))
    }
}

/// `Aᵀ g` for `g (b, c_out, oh, ow)` and `W (c_out, c_in, k, k)`, producing `(b, c_in, h, w)`:
/// as a forward op this is the transposed convolution of weight `(c_in_T, c_out_T, k, k)`.
/// Differentiable in both (its adjoint is [`ConvForward`]).
#[derive(Debug, Clone, Copy)]
pub struct ConvInputGrad {
    pub stride: usize,
    pub pad: usize,
    /// Side of the produced (convolution-input) grid; fixes the output padding.
    pub h: usize,
    pub w: usize,
}

impl ConvInputGrad {
    fn geometry(&self, lg: &Layout, lw: &Layout) -> Result<(usize, ConvGeometry)> {
        let (b, c_out, oh, ow) = dims4(lg, "transposed conv input")?;
        let (c_out_w, c_in, k, k2) = dims4(lw, "transposed conv weight")?;
        if c_out_w != c_out || k != k2 {
            candle_core::bail!(
                "transposed conv: weight {:?} does not fit input {:?}",
                lw.dims(),
                lg.dims()
            )
        }
        let g = ConvGeometry {
            c_in,
            h: self.h,
            w: self.w,
            c_out,
            oh,
            ow,
            k,
            stride: self.stride,
            pad: self.pad,
        };
        let fits = |n: usize, o: usize| {
            n + 2 * self.pad >= k && (n + 2 * self.pad - k) / self.stride + 1 == o
        };
        if !fits(self.h, oh) || !fits(self.w, ow) {
            candle_core::bail!(
                "transposed conv: output {}x{} inconsistent with input {oh}x{ow}, kernel {k}, stride {}, padding {}",
                self.h,
                self.w,
                self.stride,
                self.pad
            )
        }
        Ok((b, g))
    }
}

impl CustomOp2 for ConvInputGrad {
    fn name(&self) -> &'static str {
        "parl-conv-transpose2d"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        self.cpu_fwd_biased(s1, l1, s2, l2, None)
    }

    fn bwd(
        &self,
        xs: &Tensor,
        wt: &Tensor,
        _res: &Tensor,
        dout: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        let dout = dout.contiguous()?;
        let fwd = ConvForward {
            stride: self.stride,
            pad: self.pad,
        };
        let dx = xs
            .track_op()
            .then(|| dout.apply_op2_no_bwd(wt, &fwd))
            .transpose()?;
        let wg = ConvWeightGrad {
            stride: self.stride,
            pad: self.pad,
            k: wt.dim(2)?,
        };
        let dw = wt
            .track_op()
            .then(|| dout.apply_op2_no_bwd(xs, &wg))
            .transpose()?;
        Ok((dx, dw))
    }
}

impl BiasedConv for ConvInputGrad {
    fn cpu_fwd_biased(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        bias: Option<&[f32]>,
    ) -> Result<(CpuStorage, Shape)> {
        let (b, g) = self.geometry(l1, l2)?;
        let dy = contiguous_f32(s1, l1)?;
        let wt = contiguous_f32(s2, l2)?;
        check_bias(bias, g.c_in)?;
        let dx = conv_input_grad(dy, wt, bias, b, &g);
        Ok((CpuStorage::F32(dx), Shape::from((b, g.c_in, g.h, g.w))))
    }
}

/// `dW (c_out, c_in, k, k)` from `x (b, c_in, h, w)` and `dy (b, c_out, oh, ow)`.
#[derive(Debug, Clone, Copy)]
pub struct ConvWeightGrad {
    pub stride: usize,
    pub pad: usize,
    pub k: usize,
}

impl CustomOp2 for ConvWeightGrad {
    fn name(&self) -> &'static str {
        "parl-conv2d-weight-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let ConvWeightGrad { stride, pad, k } = *self;
        let (b, c_in, h, w) = dims4(l1, "conv weight grad input")?;
        let (b2, c_out, oh, ow) = dims4(l2, "conv weight grad gradient")?;
        let side = |n: usize| (n + 2 * pad >= k).then(|| (n + 2 * pad - k) / stride + 1);
        if b != b2 || side(h) != Some(oh) || side(w) != Some(ow) {
            candle_core::bail!(
                "conv weight grad: shapes {:?} and {:?} disagree for kernel {k}",
                l1.dims(),
                l2.dims()
            )
        }
        let g = ConvGeometry {
            c_in,
            h,
            w,
            c_out,
            oh,
            ow,
            k,
            stride,
            pad,
        };
        let x = contiguous_f32(s1, l1)?;
        let dy = contiguous_f32(s2, l2)?;
        let dw = conv_weight_grad(x, dy, b, &g);
        Ok((CpuStorage::F32(dw), Shape::from((c_out, c_in, k, k))))
    }
}

/// A convolution op plus a per-channel bias `(c_out)` added to its `(b, c_out, h, w)`
/// output; the bias gradient is the gradient summed over batch and plane.
#[derive(Debug, Clone, Copy)]
pub struct WithBias<Op>(pub Op);

impl<Op: BiasedConv + Copy + Send + Sync + 'static> CustomOp3 for WithBias<Op> {
    fn name(&self) -> &'static str {
        "parl-conv-with-bias"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let bias = contiguous_f32(s3, l3)?;
        if l3.dims().len() != 1 {
            candle_core::bail!("conv with bias: expected a 1-D bias, got {:?}", l3.dims())
        }
        self.0.cpu_fwd_biased(s1, l1, s2, l2, Some(bias))
    }

    fn bwd(
        &self,
        x: &Tensor,
        wt: &Tensor,
        bias: &Tensor,
        res: &Tensor,
        dy: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>, Option<Tensor>)> {
        let dy = dy.contiguous()?;
        let (dx, dw) = self.0.bwd(x, wt, res, &dy)?;
        let db = bias
            .track_op()
            .then(|| dy.apply_op1_no_bwd(&ChannelSum))
            .transpose()?;
        Ok((dx, dw, db))
    }
}
