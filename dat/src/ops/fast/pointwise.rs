//! The bias gradient of the fused convolutions ([`super::conv::WithBias`]) and activations
//! with a one-pass backward.
//!
//! Candle's backward of `broadcast_add` reduces the gradient over three strided dims, and
//! its ReLU backward builds a mask tensor, converts it and multiplies: each several passes
//! over an activation. Here each is one pass, split over the pool.

use candle_core::{CpuStorage, CustomOp1, CustomOp3, Layout, Result, Shape, Tensor};

use super::simd::vector_kernel;
use super::storage::{contiguous_f32, par_collect};

/// Elements per parallel work item of the elementwise kernels.
const CHUNK: usize = 1 << 14;

/// `(b, c, h, w) ↦ (c)`: the sum over batch and plane.
#[derive(Debug, Clone, Copy)]
pub struct ChannelSum;

impl CustomOp1 for ChannelSum {
    fn name(&self) -> &'static str {
        "parl-channel-sum"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let &[b, c, h, w] = l.dims() else {
            candle_core::bail!("channel sum: expected a 4-D tensor, got {:?}", l.dims())
        };
        let g = contiguous_f32(s, l)?;
        let plane = h * w;
        let sums = par_collect(c, 1, |ci, out| {
            let mut acc = 0f64;
            for bi in 0..b {
                acc += lane_sum(&g[(bi * c + ci) * plane..][..plane]) as f64;
            }
            out[0] = acc as f32;
        });
        Ok((CpuStorage::F32(sums), Shape::from(c)))
    }
}

/// Sum in eight independent lanes (vectorisable; error like a pairwise sum of depth 8).
#[inline(always)]
pub fn lane_sum(v: &[f32]) -> f32 {
    let mut lanes = [0f32; 8];
    let mut chunks = v.chunks_exact(8);
    for ch in &mut chunks {
        for (l, x) in lanes.iter_mut().zip(ch) {
            *l += x;
        }
    }
    lanes.iter().sum::<f32>() + chunks.remainder().iter().sum::<f32>()
}

/// Pointwise activations.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Activation {
    Relu,
    LeakyRelu(f32),
    Tanh,
}

impl Activation {
    #[inline(always)]
    pub(crate) fn apply(self, v: f32) -> f32 {
        match self {
            Activation::Relu => v.max(0.),
            Activation::LeakyRelu(s) => {
                if v > 0. {
                    v
                } else {
                    v * s
                }
            }
            Activation::Tanh => v.tanh(),
        }
    }

    /// `dst[i] = self(pre(src[i]))`, with the match hoisted out of the loop so that each
    /// activation's loop is a branch-free select the vectoriser can take.
    #[inline(always)]
    pub(crate) fn map(self, src: &[f32], dst: &mut [f32], pre: impl Fn(f32) -> f32) {
        match self {
            Activation::Relu => {
                for (d, &v) in dst.iter_mut().zip(src) {
                    *d = Activation::Relu.apply(pre(v));
                }
            }
            Activation::LeakyRelu(s) => {
                for (d, &v) in dst.iter_mut().zip(src) {
                    *d = Activation::LeakyRelu(s).apply(pre(v));
                }
            }
            Activation::Tanh => {
                for (d, &v) in dst.iter_mut().zip(src) {
                    *d = Activation::Tanh.apply(pre(v));
                }
            }
        }
    }

    /// Derivative from the input `x` (ReLU family) or the output `y` (tanh).
    #[inline(always)]
    pub(crate) fn derivative(self, x: f32, y: f32) -> f32 {
        match self {
            Activation::Relu => {
                if x > 0. {
                    1.
                } else {
                    0.
                }
            }
            Activation::LeakyRelu(s) => {
                if x > 0. {
                    1.
                } else {
                    s
                }
            }
            Activation::Tanh => 1. - y * y,
        }
    }
}

vector_kernel! {
    /// `p[i] += b`.
    pub(crate) fn add_scalar(p: &mut [f32], b: f32) {
        p.iter_mut().for_each(|v| *v += b);
    }
}

vector_kernel! {
    /// `dst = act(src)`.
    fn activate(act: Activation, src: &[f32], dst: &mut [f32]) {
        act.map(src, dst, |v| v);
    }
}

vector_kernel! {
    /// `dx = g · act'(x, y)`, one loop per activation.
    fn activation_grad(act: Activation, x: &[f32], y: &[f32], g: &[f32], dx: &mut [f32]) {
        let items = dx.iter_mut().zip(x).zip(y).zip(g);
        match act {
            Activation::Relu => {
                for (((o, &xv), _), &gv) in items {
                    *o = gv * Activation::Relu.derivative(xv, 0.);
                }
            }
            Activation::LeakyRelu(s) => {
                for (((o, &xv), _), &gv) in items {
                    *o = gv * Activation::LeakyRelu(s).derivative(xv, 0.);
                }
            }
            Activation::Tanh => {
                for (((o, _), &yv), &gv) in items {
                    *o = gv * Activation::Tanh.derivative(0., yv);
                }
            }
        }
    }
}

fn map_chunks(src: &[f32], f: impl Fn(&[f32], &mut [f32]) + Sync) -> Vec<f32> {
    par_collect(src.len(), CHUNK, |i, o| f(&src[i * CHUNK..][..o.len()], o))
}

impl CustomOp1 for Activation {
    fn name(&self) -> &'static str {
        "parl-activation"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let x = contiguous_f32(s, l)?;
        let act = *self;
        let y = map_chunks(x, |src, dst| activate(act, src, dst));
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let op = ActivationGrad(*self);
        let g = g.contiguous()?;
        Ok(Some(x.contiguous()?.apply_op3_no_bwd(
            &res.contiguous()?,
            &g,
            &op,
        )?))
    }
}

/// `dx = g · act'(x, y)` from the input, the output and the output gradient.
#[derive(Debug, Clone, Copy)]
pub struct ActivationGrad(pub Activation);

impl CustomOp3 for ActivationGrad {
    fn name(&self) -> &'static str {
        "parl-activation-grad"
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
        if l1.dims() != l2.dims() || l1.dims() != l3.dims() {
            candle_core::bail!(
                "activation grad: shapes {:?} {:?} {:?}",
                l1.dims(),
                l2.dims(),
                l3.dims()
            )
        }
        let (x, y, g) = (
            contiguous_f32(s1, l1)?,
            contiguous_f32(s2, l2)?,
            contiguous_f32(s3, l3)?,
        );
        let act = self.0;
        let dx = par_collect(x.len(), CHUNK, |i, d| {
            let (off, n) = (i * CHUNK, d.len());
            activation_grad(act, &x[off..off + n], &y[off..off + n], &g[off..off + n], d)
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}
