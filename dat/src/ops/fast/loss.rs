//! The L1 distance of two activations as one op: Pix2PixHD's feature-matching term
//! (paper equation 4) is `mean |D_k^(i)(fake) − D_k^(i)(real)|` over every intermediate layer
//! of every scale, twelve times per generator step.
//!
//! Composed from Candle ops it is `sub → abs → mean_all`, and its backward runs Candle's `abs`
//! gradient (`ones_like`, `zeros_like`, `ge`, `neg`, `where_cond`, a product) plus a
//! broadcast of the mean's gradient and a zeroed accumulator per node: about a dozen passes
//! over each activation. Here the forward is one reduction pass and the backward one pass.

use candle_core::{CpuStorage, CustomOp2, CustomOp3, Layout, Result, Shape, Tensor};

use super::simd::vector_kernel;
use super::storage::{contiguous_f32, par_collect};

/// Elements per parallel work item.
const CHUNK: usize = 1 << 14;

/// `mean |a − b|` over all elements of two same-shape tensors, as a scalar; differentiable in
/// both. The subgradient at `a = b` is 0 (PyTorch's `l1_loss`).
#[derive(Debug, Clone, Copy)]
pub struct MeanAbsDiff;

/// Both inputs as contiguous f32 slices of the same shape.
fn same_shape<'a>(
    s1: &'a CpuStorage,
    l1: &Layout,
    s2: &'a CpuStorage,
    l2: &Layout,
    what: &str,
) -> Result<(&'a [f32], &'a [f32])> {
    if l1.dims() != l2.dims() {
        candle_core::bail!("{what}: shapes {:?} and {:?} differ", l1.dims(), l2.dims())
    }
    Ok((contiguous_f32(s1, l1)?, contiguous_f32(s2, l2)?))
}

impl CustomOp2 for MeanAbsDiff {
    fn name(&self) -> &'static str {
        "parl-mean-abs-diff"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (a, b) = same_shape(s1, l1, s2, l2, "mean_abs_diff")?;
        if a.is_empty() {
            candle_core::bail!("mean_abs_diff: empty tensors have no mean")
        }
        let partial = par_collect(a.len().div_ceil(CHUNK), 1, |i, out| {
            let (off, end) = (i * CHUNK, ((i + 1) * CHUNK).min(a.len()));
            out[0] = abs_diff_sum(&a[off..end], &b[off..end]);
        });
        let total: f64 = partial.iter().map(|&v| v as f64).sum();
        let mean = (total / a.len() as f64) as f32;
        Ok((CpuStorage::F32(vec![mean]), Shape::from(())))
    }

    fn bwd(
        &self,
        a: &Tensor,
        b: &Tensor,
        _res: &Tensor,
        g: &Tensor,
    ) -> Result<(Option<Tensor>, Option<Tensor>)> {
        if !a.track_op() && !b.track_op() {
            return Ok((None, None));
        }
        let (a, b) = (a.contiguous()?, b.contiguous()?);
        let da = a.apply_op3_no_bwd(&b, &g.contiguous()?, &MeanAbsDiffGrad)?;
        let db = b.track_op().then(|| da.neg()).transpose()?;
        Ok((a.track_op().then_some(da), db))
    }
}

vector_kernel! {
    /// `Σ |a − b|` in eight independent lanes (vectorisable, like [`super::pointwise::lane_sum`]).
    fn abs_diff_sum(a: &[f32], b: &[f32]) -> f32 {
        let mut lanes = [0f32; 8];
        let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
        let tail: f32 = ca
            .remainder()
            .iter()
            .zip(cb.remainder())
            .map(|(x, y)| (x - y).abs())
            .sum();
        for (xa, xb) in ca.zip(cb) {
            for ((l, x), y) in lanes.iter_mut().zip(xa).zip(xb) {
                *l += (x - y).abs();
            }
        }
        lanes.iter().sum::<f32>() + tail
    }
}

/// `da = g · sign(a − b) / n` from `a`, `b` and the scalar output gradient `g`.
#[derive(Debug, Clone, Copy)]
pub struct MeanAbsDiffGrad;

impl CustomOp3 for MeanAbsDiffGrad {
    fn name(&self) -> &'static str {
        "parl-mean-abs-diff-grad"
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
        let (a, b) = same_shape(s1, l1, s2, l2, "mean_abs_diff grad")?;
        let g = contiguous_f32(s3, l3)?;
        let &[g] = g else {
            candle_core::bail!(
                "mean_abs_diff grad: expected a scalar gradient, got {:?}",
                l3.dims()
            )
        };
        let scale = g / a.len().max(1) as f32;
        let da = par_collect(a.len(), CHUNK, |i, out| {
            let off = i * CHUNK;
            let n = out.len();
            scaled_sign_diff(&a[off..off + n], &b[off..off + n], scale, out)
        });
        Ok((CpuStorage::F32(da), l1.shape().clone()))
    }
}

vector_kernel! {
    /// `out = scale · sign(a − b)` (0 where `a = b`).
    fn scaled_sign_diff(a: &[f32], b: &[f32], scale: f32, out: &mut [f32]) {
        for ((o, &x), &y) in out.iter_mut().zip(a).zip(b) {
            *o = if x > y {
                scale
            } else if x < y {
                -scale
            } else {
                0.
            };
        }
    }
}
