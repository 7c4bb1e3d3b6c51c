//! Per-plane ops (each (sample, channel) plane independent): instance norm, reflection
//! padding and average pooling, each with its backward as a second custom op.

use candle_core::{CpuStorage, CustomOp1, CustomOp2, Layout, Result, Shape, Tensor};

use super::pointwise::{Activation, lane_sum};
use super::simd::vector_kernel;
use super::storage::{contiguous_f32, par_collect};

fn dims4(l: &Layout, what: &str) -> Result<(usize, usize, usize, usize)> {
    match l.shape().dims() {
        &[b, c, h, w] => Ok((b, c, h, w)),
        d => candle_core::bail!("{what}: expected a 4-D tensor, got shape {d:?}"),
    }
}

/// Mean and 1/√(var + eps) of one plane (biased variance, two vectorisable passes with
/// eight-lane f32 sums).
#[inline(always)]
fn plane_stats(x: &[f32], eps: f64) -> (f32, f32) {
    let n = x.len().max(1) as f32;
    let mean = lane_sum(x) / n;
    let mut lanes = [0f32; 8];
    let mut chunks = x.chunks_exact(8);
    for ch in &mut chunks {
        for (l, v) in lanes.iter_mut().zip(ch) {
            *l += (v - mean) * (v - mean);
        }
    }
    let rest: f32 = chunks
        .remainder()
        .iter()
        .map(|v| (v - mean) * (v - mean))
        .sum();
    let var = (lanes.iter().sum::<f32>() + rest) / n;
    (mean, (1.0 / (var as f64 + eps).sqrt()) as f32)
}

vector_kernel! {
    /// `y = (x − mean) · rstd` over one plane.
    fn normalize_plane(xp: &[f32], eps: f64, yp: &mut [f32]) {
        let (mean, rstd) = plane_stats(xp, eps);
        for (o, &v) in yp.iter_mut().zip(xp) {
            *o = (v - mean) * rstd;
        }
    }
}

vector_kernel! {
    /// `dx = rstd · (g − mean(g) − x̂ · mean(g · x̂))` over one plane.
    fn normalize_plane_grad(xp: &[f32], gp: &[f32], eps: f64, dp: &mut [f32]) {
        let (mean, rstd) = plane_stats(xp, eps);
        let n = xp.len() as f32;
        let (sg, sgx) = masked_sums(xp, gp, mean, 1.);
        let (mg, mgx) = (sg / n, sgx * rstd / n);
        normalized_grad(xp, gp, mean, rstd, mg, mgx, 1., dp);
    }
}

vector_kernel! {
    /// `y = act((x − mean) · rstd)` over one plane.
    fn normalize_act_plane(xp: &[f32], eps: f64, act: Activation, yp: &mut [f32]) {
        let (mean, rstd) = plane_stats(xp, eps);
        act.map(xp, yp, |v| (v - mean) * rstd);
    }
}

vector_kernel! {
    /// The instance-norm gradient of `g · act'(x̂)` over one plane (ReLU family: the
    /// derivative's sign test on `x − mean` equals the one on `x̂`).
    fn normalize_act_plane_grad(xp: &[f32], gp: &[f32], eps: f64, act: Activation, dp: &mut [f32]) {
        let (mean, rstd) = plane_stats(xp, eps);
        let n = xp.len() as f32;
        // The derivative is 1 above 0 and `neg` below: ReLU 0, leaky ReLU its slope.
        let neg = act.derivative(-1., 0.);
        let (sg, sgx) = masked_sums(xp, gp, mean, neg);
        let (mg, mgx) = (sg / n, sgx * rstd / n);
        normalized_grad(xp, gp, mean, rstd, mg, mgx, neg, dp);
    }
}

/// `g'` of the instance-norm gradients: `g` where `x − mean > 0`, else `g · neg` (`neg = 1`:
/// the plain instance norm).
#[inline(always)]
fn masked(g: f32, d: f32, neg: f32) -> f32 {
    if d > 0. { g } else { g * neg }
}

/// `(Σ g', Σ g'·(x − mean))` in eight lanes, written as whole-array steps so that LLVM
/// vectorises them (a per-lane loop with two accumulators and a select stays scalar).
#[inline(always)]
fn masked_sums(xp: &[f32], gp: &[f32], mean: f32, neg: f32) -> (f32, f32) {
    let (mut sg, mut sgx) = ([0f32; 8], [0f32; 8]);
    let (xc, gc) = (xp.chunks_exact(8), gp.chunks_exact(8));
    let (xr, gr) = (xc.remainder(), gc.remainder());
    for (xc, gc) in xc.zip(gc) {
        let d: [f32; 8] = std::array::from_fn(|l| xc[l] - mean);
        let gd: [f32; 8] = std::array::from_fn(|l| masked(gc[l], d[l], neg));
        sg = std::array::from_fn(|l| sg[l] + gd[l]);
        sgx = std::array::from_fn(|l| sgx[l] + gd[l] * d[l]);
    }
    for (&xv, &gv) in xr.iter().zip(gr) {
        let d = xv - mean;
        let gd = masked(gv, d, neg);
        sg[0] += gd;
        sgx[0] += gd * d;
    }
    (sg.iter().sum(), sgx.iter().sum())
}

/// `dx = rstd · (g' − mg − x̂ · mgx)`, indexed over one common length (vectorised).
#[allow(clippy::too_many_arguments)]
#[inline(always)]
fn normalized_grad(
    xp: &[f32],
    gp: &[f32],
    mean: f32,
    rstd: f32,
    mg: f32,
    mgx: f32,
    neg: f32,
    dp: &mut [f32],
) {
    let n = dp.len().min(xp.len()).min(gp.len());
    let (xp, gp, dp) = (&xp[..n], &gp[..n], &mut dp[..n]);
    for i in 0..n {
        let d = xp[i] - mean;
        let xh = d * rstd;
        dp[i] = rstd * (masked(gp[i], d, neg) - mg - xh * mgx);
    }
}

/// Instance norm without affine parameters (PyTorch's `InstanceNorm2d(affine=False)`).
#[derive(Debug, Clone, Copy)]
pub struct InstanceNorm {
    pub eps: f64,
}

impl CustomOp1 for InstanceNorm {
    fn name(&self) -> &'static str {
        "parl-instance-norm"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = dims4(l, "instance norm")?;
        let x = contiguous_f32(s, l)?;
        let plane = (h * w).max(1);
        let y = par_collect(x.len(), plane, |i, yp| {
            normalize_plane(&x[i * plane..][..plane], self.eps, yp)
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(x.apply_op2_no_bwd(
            &g.contiguous()?,
            &InstanceNormGrad { eps: self.eps },
        )?))
    }
}

/// `dx = rstd · (g − mean(g) − x̂ · mean(g · x̂))` per plane, from `x` and `g`.
#[derive(Debug, Clone, Copy)]
pub struct InstanceNormGrad {
    pub eps: f64,
}

impl CustomOp2 for InstanceNormGrad {
    fn name(&self) -> &'static str {
        "parl-instance-norm-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = dims4(l1, "instance norm grad")?;
        if l1.dims() != l2.dims() {
            candle_core::bail!("instance norm grad: {:?} vs {:?}", l1.dims(), l2.dims())
        }
        let x = contiguous_f32(s1, l1)?;
        let g = contiguous_f32(s2, l2)?;
        let plane = (h * w).max(1);
        let dx = par_collect(x.len(), plane, |i, dp| {
            let (xp, gp) = (&x[i * plane..][..plane], &g[i * plane..][..plane]);
            normalize_plane_grad(xp, gp, self.eps, dp)
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Instance norm followed by ReLU or leaky ReLU in one op (Pix2PixHD's `norm → act` pair).
///
/// Separately the pair writes two activations, and Candle's backprop adds a gradient
/// accumulator (zeros + add) for the intermediate one and applies the activation gradient
/// as a third pass; fused, the backward is one pass per plane from `x` and the incoming
/// gradient. Valid for activations whose sign test on `x̂` equals the one on the output
/// (ReLU, leaky ReLU with slope ≥ 0).
#[derive(Debug, Clone, Copy)]
pub struct InstanceNormAct {
    pub eps: f64,
    pub act: super::pointwise::Activation,
}

impl CustomOp1 for InstanceNormAct {
    fn name(&self) -> &'static str {
        "parl-instance-norm-act"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = dims4(l, "instance norm + activation")?;
        let x = contiguous_f32(s, l)?;
        let plane = (h * w).max(1);
        let act = self.act;
        let y = par_collect(x.len(), plane, |i, yp| {
            normalize_act_plane(&x[i * plane..][..plane], self.eps, act, yp)
        });
        Ok((CpuStorage::F32(y), l.shape().clone()))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let op = InstanceNormActGrad {
            eps: self.eps,
            act: self.act,
        };
        Ok(Some(x.apply_op2_no_bwd(&g.contiguous()?, &op)?))
    }
}

/// Gradient of [`InstanceNormAct`]: the instance-norm gradient of `g · act'(x̂)`, with
/// `act'` recomputed from `x̂` on each pass instead of stored.
#[derive(Debug, Clone, Copy)]
pub struct InstanceNormActGrad {
    pub eps: f64,
    pub act: super::pointwise::Activation,
}

impl CustomOp2 for InstanceNormActGrad {
    fn name(&self) -> &'static str {
        "parl-instance-norm-act-grad"
    }

    fn cpu_fwd(
        &self,
        s1: &CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<(CpuStorage, Shape)> {
        let (_, _, h, w) = dims4(l1, "instance norm + activation grad")?;
        if l1.dims() != l2.dims() {
            candle_core::bail!(
                "instance norm + activation grad: {:?} vs {:?}",
                l1.dims(),
                l2.dims()
            )
        }
        let x = contiguous_f32(s1, l1)?;
        let g = contiguous_f32(s2, l2)?;
        let plane = (h * w).max(1);
        let act = self.act;
        let dx = par_collect(x.len(), plane, |i, dp| {
            let (xp, gp) = (&x[i * plane..][..plane], &g[i * plane..][..plane]);
            normalize_act_plane_grad(xp, gp, self.eps, act, dp)
        });
        Ok((CpuStorage::F32(dx), l1.shape().clone()))
    }
}

/// Source index of padded position `i` in `[-pad, n + pad)`: `-1 → 1`, `n → n − 2`.
fn reflect(i: isize, n: usize) -> usize {
    let last = n as isize - 1;
    let r = if i < 0 {
        -i
    } else if i > last {
        2 * last - i
    } else {
        i
    };
    r as usize
}

/// Reflection padding by `pad` on every side of the last two dims.
#[derive(Debug, Clone, Copy)]
pub struct ReflectionPad {
    pub pad: usize,
}

impl CustomOp1 for ReflectionPad {
    fn name(&self) -> &'static str {
        "parl-reflection-pad2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "reflection pad")?;
        let p = self.pad;
        if p >= h || p >= w {
            candle_core::bail!("reflection padding {p} needs a plane larger than {h}x{w}")
        }
        let x = contiguous_f32(s, l)?;
        let (ph, pw) = (h + 2 * p, w + 2 * p);
        let y = par_collect(b * c * ph * pw, ph * pw, |i, yp| {
            let xp = &x[i * h * w..][..h * w];
            {
                for oy in 0..ph {
                    let src = &xp[reflect(oy as isize - p as isize, h) * w..][..w];
                    let dst = &mut yp[oy * pw..(oy + 1) * pw];
                    dst[p..p + w].copy_from_slice(src);
                    for j in 0..p {
                        dst[j] = src[p - j];
                        dst[p + w + j] = src[w - 2 - j];
                    }
                }
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((b, c, ph, pw))))
    }

    fn bwd(&self, _x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        Ok(Some(
            g.contiguous()?
                .apply_op1_no_bwd(&ReflectionPadGrad { pad: self.pad })?,
        ))
    }
}

/// The adjoint of [`ReflectionPad`]: each padded cell's gradient is added to its source.
#[derive(Debug, Clone, Copy)]
pub struct ReflectionPadGrad {
    pub pad: usize,
}

impl CustomOp1 for ReflectionPadGrad {
    fn name(&self) -> &'static str {
        "parl-reflection-pad2d-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, ph, pw) = dims4(l, "reflection pad grad")?;
        let p = self.pad;
        if ph < 3 * p + 1 || pw < 3 * p + 1 {
            candle_core::bail!("reflection pad grad: {ph}x{pw} too small for padding {p}")
        }
        let (h, w) = (ph - 2 * p, pw - 2 * p);
        let g = contiguous_f32(s, l)?;
        let dx = par_collect(b * c * h * w, h * w, |i, dp| {
            let gp = &g[i * ph * pw..][..ph * pw];
            {
                for oy in 0..ph {
                    let drow = &mut dp[reflect(oy as isize - p as isize, h) * w..][..w];
                    let grow = &gp[oy * pw..(oy + 1) * pw];
                    for (d, v) in drow.iter_mut().zip(&grow[p..p + w]) {
                        *d += v;
                    }
                    for j in 0..p {
                        drow[p - j] += grow[j];
                        drow[w - 2 - j] += grow[p + w + j];
                    }
                }
            }
        });
        Ok((CpuStorage::F32(dx), Shape::from((b, c, h, w))))
    }
}

/// Window `[lo, hi)` of input indices covered by output index `o` (padding excluded).
fn window(o: usize, k: usize, s: usize, p: usize, n: usize) -> (usize, usize) {
    let start = (o * s) as isize - p as isize;
    let lo = start.max(0) as usize;
    let hi = ((start + k as isize).max(0) as usize).min(n);
    (lo.min(hi), hi)
}

/// Average pooling with `count_include_pad = false`.
#[derive(Debug, Clone, Copy)]
pub struct AvgPool {
    pub k: usize,
    pub stride: usize,
    pub pad: usize,
}

impl AvgPool {
    fn out_side(&self, n: usize) -> Result<usize> {
        if n + 2 * self.pad < self.k || self.pad > self.k / 2 || self.stride == 0 {
            candle_core::bail!(
                "avg_pool2d: kernel {}, stride {}, padding {} invalid for side {n}",
                self.k,
                self.stride,
                self.pad
            )
        }
        Ok((n + 2 * self.pad - self.k) / self.stride + 1)
    }
}

impl CustomOp1 for AvgPool {
    fn name(&self) -> &'static str {
        "parl-avg-pool2d"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, h, w) = dims4(l, "avg_pool2d")?;
        let (oh, ow) = (self.out_side(h)?, self.out_side(w)?);
        let x = contiguous_f32(s, l)?;
        let &AvgPool { k, stride, pad } = self;
        let y = par_collect(b * c * oh * ow, oh * ow, |i, yp| {
            let xp = &x[i * h * w..][..h * w];
            {
                for oy in 0..oh {
                    let (y0, y1) = window(oy, k, stride, pad, h);
                    for ox in 0..ow {
                        let (x0, x1) = window(ox, k, stride, pad, w);
                        let mut sum = 0f32;
                        for iy in y0..y1 {
                            sum += xp[iy * w + x0..iy * w + x1].iter().sum::<f32>();
                        }
                        let n = ((y1 - y0) * (x1 - x0)).max(1);
                        yp[oy * ow + ox] = sum / n as f32;
                    }
                }
            }
        });
        Ok((CpuStorage::F32(y), Shape::from((b, c, oh, ow))))
    }

    fn bwd(&self, x: &Tensor, _res: &Tensor, g: &Tensor) -> Result<Option<Tensor>> {
        let (_, _, h, w) = x.dims4()?;
        let op = AvgPoolGrad { pool: *self, h, w };
        Ok(Some(g.contiguous()?.apply_op1_no_bwd(&op)?))
    }
}

/// The adjoint of [`AvgPool`]: each output's gradient spread evenly over its window.
#[derive(Debug, Clone, Copy)]
pub struct AvgPoolGrad {
    pub pool: AvgPool,
    pub h: usize,
    pub w: usize,
}

impl CustomOp1 for AvgPoolGrad {
    fn name(&self) -> &'static str {
        "parl-avg-pool2d-grad"
    }

    fn cpu_fwd(&self, s: &CpuStorage, l: &Layout) -> Result<(CpuStorage, Shape)> {
        let (b, c, oh, ow) = dims4(l, "avg_pool2d grad")?;
        let &AvgPoolGrad { pool, h, w } = self;
        if pool.out_side(h)? != oh || pool.out_side(w)? != ow {
            candle_core::bail!("avg_pool2d grad: {oh}x{ow} does not pool {h}x{w}")
        }
        let g = contiguous_f32(s, l)?;
        let AvgPool { k, stride, pad } = pool;
        let dx = par_collect(b * c * h * w, h * w, |i, dp| {
            let gp = &g[i * oh * ow..][..oh * ow];
            {
                for oy in 0..oh {
                    let (y0, y1) = window(oy, k, stride, pad, h);
                    for ox in 0..ow {
                        let (x0, x1) = window(ox, k, stride, pad, w);
                        let n = ((y1 - y0) * (x1 - x0)).max(1);
                        let v = gp[oy * ow + ox] / n as f32;
                        for iy in y0..y1 {
                            dp[iy * w + x0..iy * w + x1]
                                .iter_mut()
                                .for_each(|d| *d += v);
                        }
                    }
                }
            }
        });
        Ok((CpuStorage::F32(dx), Shape::from((b, c, h, w))))
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::ops::fast::simd::both_copies;

    fn values(n: usize, seed: f32) -> Vec<f32> {
        (0..n)
            .map(|i| ((i as f32 + seed) * 0.731).sin() * 3.)
            .collect()
    }

    /// The AVX2 and baseline copies of the instance-norm kernels agree bit for bit, on a
    /// plane whose length is not a multiple of the vector width, for every activation.
    #[test]
    fn vector_and_baseline_copies_agree_bit_for_bit() {
        let (x, g) = (values(8 * 37 + 5, 0.), values(8 * 37 + 5, 9.));
        let bits = |v: Vec<f32>| v.into_iter().map(f32::to_bits).collect::<Vec<_>>();
        let run = |f: &dyn Fn(&mut [f32])| {
            let mut out = vec![0f32; x.len()];
            f(&mut out);
            bits(out)
        };
        let check = |f: &dyn Fn(&mut [f32])| {
            let (a, b) = both_copies(|| run(f));
            assert_eq!(a, b);
        };
        check(&|o| normalize_plane(&x, 1e-5, o));
        check(&|o| normalize_plane_grad(&x, &g, 1e-5, o));
        for act in [Activation::Relu, Activation::LeakyRelu(0.2)] {
            check(&|o| normalize_act_plane(&x, 1e-5, act, o));
            check(&|o| normalize_act_plane_grad(&x, &g, 1e-5, act, o));
        }
    }
}
