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

use candle_core::{CpuStorage, CustomOp2, Layout, Result, Shape, Tensor};

use super::gemm::{Operand, engine, sgemm_with};
use super::simd::vector_kernel;
use super::storage::{contiguous_f32, par_collect, par_strided, pool_threads, with_scratch};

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

vector_kernel! {
    /// `col[(c, ky, kx), (oy, ox)] = src[c, oy·s + ky − p, ox·s + kx − p]` (0 outside); row
    /// `r` of `col` starts at `col[r·ld]` (`ld ≥ oh·ow`, so several samples can share one matrix).
    ///
    /// For stride `s > 1` the input is first split into its `s` column phases
    /// ([`Phases`]), so that every column-matrix row is a run of plain copies; gathering every
    /// `s`-th element per row and tap cost ≈ 1 ns per element, a quarter of a PilotNet step.
    pub fn im2col(
        src: &[f32],
        c: usize,
        hs: usize,
        ws: usize,
        k: usize,
        s: usize,
        p: usize,
        oh: usize,
        ow: usize,
        ld: usize,
        col: &mut [f32],
    ) {
        let phases = Phases::split(&src[..c * hs * ws], c, hs, ws, s);
        let plane = oh * ow;
        for ci in 0..c {
            for ky in 0..k {
                for kx in 0..k {
                    let row = &mut col[((ci * k + ky) * k + kx) * ld..][..plane];
                    let (lo, hi) = valid_range(kx, p, s, ws, ow);
                    for oy in 0..oh {
                        let out = &mut row[oy * ow..(oy + 1) * ow];
                        let iy = (oy * s + ky) as isize - p as isize;
                        if iy < 0 || iy >= hs as isize || hi == lo {
                            out.fill(0.);
                            continue;
                        }
                        out[..lo].fill(0.);
                        out[hi..].fill(0.);
                        let run = phases.run(ci, iy as usize, lo * s + kx - p, hi - lo);
                        out[lo..hi].copy_from_slice(run);
                    }
                }
            }
        }
    }
}

/// The column phases of an image: `phase q`, row `(c, y)`, element `j` = `src[c, y, j·s + q]`,
/// stored phase after phase so that a strided run of a source row is a contiguous slice.
/// Stride 1 borrows the source.
struct Phases<'a> {
    data: std::borrow::Cow<'a, [f32]>,
    c: usize,
    hs: usize,
    ws: usize,
    s: usize,
}

impl<'a> Phases<'a> {
    /// Width of phase `q`.
    #[inline(always)]
    fn width(ws: usize, s: usize, q: usize) -> usize {
        (ws.saturating_sub(q)).div_ceil(s)
    }

    /// Start of phase `q` in `data` (phases `0..q` before it).
    #[inline(always)]
    fn offset(&self, q: usize) -> usize {
        (0..q)
            .map(|r| Self::width(self.ws, self.s, r))
            .sum::<usize>()
            * self.c
            * self.hs
    }

    #[inline(always)]
    fn split(src: &'a [f32], c: usize, hs: usize, ws: usize, s: usize) -> Self {
        let data = if s == 1 {
            std::borrow::Cow::Borrowed(src)
        } else {
            let mut d = vec![0f32; src.len()];
            let mut at = 0;
            for q in 0..s {
                let wq = Self::width(ws, s, q);
                for r in src.chunks_exact(ws) {
                    deinterleave(&r[q.min(ws)..], s, &mut d[at..at + wq]);
                    at += wq;
                }
            }
            std::borrow::Cow::Owned(d)
        };
        Self { data, c, hs, ws, s }
    }

    /// `n` elements `src[c, y, x0 + j·s]`, `j < n`, as one slice.
    #[inline(always)]
    fn run(&self, c: usize, y: usize, x0: usize, n: usize) -> &[f32] {
        let q = x0 % self.s;
        let wq = Self::width(self.ws, self.s, q);
        let start = self.offset(q) + (c * self.hs + y) * wq + x0 / self.s;
        &self.data[start..start + n]
    }
}

/// `out[j] = src[j·s]` for every `j < out.len()`; stride 2 (every strided PARL layer) as
/// pairs, which the compiler turns into vector shuffles.
#[inline(always)]
fn deinterleave(src: &[f32], s: usize, out: &mut [f32]) {
    if s == 2 {
        let pairs = src.len() / 2;
        let full = out.len().min(pairs);
        for (o, p) in out[..full].iter_mut().zip(src.chunks_exact(2)) {
            *o = p[0];
        }
        for (j, o) in out.iter_mut().enumerate().skip(full) {
            *o = src[j * 2];
        }
    } else {
        for (j, o) in out.iter_mut().enumerate() {
            *o = src[j * s];
        }
    }
}

/// The inverse of [`deinterleave`]: `dst[j·s] = src[j]`.
#[inline(always)]
fn interleave(src: &[f32], s: usize, dst: &mut [f32]) {
    if s == 2 {
        let pairs = dst.len() / 2;
        let full = src.len().min(pairs);
        for (p, v) in dst.chunks_exact_mut(2).zip(&src[..full]) {
            p[0] = *v;
        }
        for (j, v) in src.iter().enumerate().skip(full) {
            dst[j * 2] = *v;
        }
    } else {
        for (j, v) in src.iter().enumerate() {
            dst[j * s] = *v;
        }
    }
}

vector_kernel! {
    /// The adjoint of [`im2col`]: `dst[c, iy, ix] += col[(c, ky, kx), (oy, ox)]` over every
    /// window position reading `(iy, ix)`; row `r` of `col` starts at `col[r·ld]`. `dst` is
    /// overwritten. Strides `> 1` accumulate into
    /// column phases (contiguous runs) and interleave them at the end.
    pub fn col2im(
        col: &[f32],
        c: usize,
        hs: usize,
        ws: usize,
        k: usize,
        s: usize,
        p: usize,
        oh: usize,
        ow: usize,
        ld: usize,
        dst: &mut [f32],
    ) {
        let dst = &mut dst[..c * hs * ws];
        let mut owned = Vec::new();
        let acc: &mut [f32] = if s == 1 {
            dst.fill(0.);
            &mut *dst
        } else {
            owned.resize(c * hs * ws, 0f32);
            &mut owned
        };
        let layout = Phases {
            data: std::borrow::Cow::Borrowed(&[]),
            c,
            hs,
            ws,
            s,
        };
        let plane = oh * ow;
        for ci in 0..c {
            for ky in 0..k {
                for kx in 0..k {
                    let row = &col[((ci * k + ky) * k + kx) * ld..][..plane];
                    let (lo, hi) = valid_range(kx, p, s, ws, ow);
                    if hi == lo {
                        continue;
                    }
                    let x0 = lo * s + kx - p;
                    let q = x0 % s;
                    let wq = Phases::width(ws, s, q);
                    let base = layout.offset(q) + x0 / s;
                    for oy in 0..oh {
                        let iy = (oy * s + ky) as isize - p as isize;
                        if iy < 0 || iy >= hs as isize {
                            continue;
                        }
                        let start = base + (ci * hs + iy as usize) * wq;
                        let d = &mut acc[start..start + hi - lo];
                        for (d, v) in d.iter_mut().zip(&row[oy * ow + lo..oy * ow + hi]) {
                            *d += v;
                        }
                    }
                }
            }
        }
        if s > 1 {
            for q in 0..s {
                let wq = Phases::width(ws, s, q);
                let ph = &owned[layout.offset(q)..][..c * hs * wq];
                if wq == 0 {
                    continue;
                }
                for (r, src) in dst.chunks_exact_mut(ws).zip(ph.chunks_exact(wq)) {
                    interleave(src, s, &mut r[q..]);
                }
            }
        }
    }
}

/// Output columns `[lo, hi)` whose input column `ox·s + kx − p` lies in `[0, ws)`.
#[inline(always)]
fn valid_range(kx: usize, p: usize, s: usize, ws: usize, ow: usize) -> (usize, usize) {
    let lo = if p > kx { (p - kx).div_ceil(s) } else { 0 }.min(ow);
    let hi = (ws + p).saturating_sub(kx).div_ceil(s).min(ow).max(lo);
    (lo, hi)
}

/// Samples that share one column matrix (and so one matrix product) in the im2col paths.
///
/// Per-sample products on small planes are narrow (a PatchGAN's 4×4 128→256 layer at 10×18
/// multiplies 256×2048 by 2048×180: 55 GFLOP/s against 125 for the same work in one
/// product; PilotNet's last convolutions have planes of 9–65 cells). Samples are grouped
/// until the product is [`GROUP_COLUMNS`] wide, at most one group per thread's share of the
/// batch and at most [`GROUP_FLOATS`] of column matrix.
fn group_size(b: usize, g: &ConvGeometry) -> usize {
    let plane = g.out_plane().max(1);
    if plane >= GROUP_COLUMNS || b < 2 {
        return 1;
    }
    let share = b.div_ceil(pool_threads().min(b).max(1));
    let wanted = GROUP_COLUMNS.div_ceil(plane);
    let cap = (GROUP_FLOATS / (g.kdim() * plane).max(1)).max(1);
    share.min(wanted).min(cap).max(1)
}

/// Output-plane width from which samples get a product of their own.
const GROUP_COLUMNS: usize = 1024;
/// Largest grouped column matrix, in floats (16 MiB).
const GROUP_FLOATS: usize = 4 << 20;

/// A new `len`-element output of `b` samples, built by `f(first, count, out_chunk, scratch,
/// gemm_threads)` for consecutive groups of `gsz` samples (the last may be smaller), split
/// over the pool (each chunk zeroed by its own thread, [`par_collect`]); a single group gets
/// every thread inside its matrix products instead.
fn collect_groups<F>(b: usize, gsz: usize, len: usize, scratch_len: usize, f: F) -> Vec<f32>
where
    F: Fn(usize, usize, &mut [f32], &mut [f32], usize) + Sync,
{
    let per = len / b.max(1);
    let gsz = gsz.max(1);
    let threads = pool_threads();
    if b.div_ceil(gsz) < 2 || threads < 2 || per == 0 {
        let mut out = vec![0f32; len];
        if per > 0 {
            with_scratch(scratch_len, |scratch| {
                for (gi, chunk) in out.chunks_mut(per * gsz).enumerate() {
                    f(gi * gsz, chunk.len() / per, chunk, scratch, threads);
                }
            });
        }
        return out;
    }
    par_collect(len, per * gsz, |gi, chunk| {
        with_scratch(scratch_len, |scratch| {
            f(gi * gsz, chunk.len() / per, chunk, scratch, 1)
        })
    })
}

/// Samples `first..first + count` of `src` (each `rows × plane`) side by side as one
/// `rows × (count·plane)` matrix; borrows when `count` is 1.
fn gather_group<'a>(
    src: &'a [f32],
    first: usize,
    count: usize,
    rows: usize,
    plane: usize,
    buf: &'a mut [f32],
) -> &'a [f32] {
    let per = rows * plane;
    if count == 1 {
        return &src[first * per..][..per];
    }
    let n = count * plane;
    for si in 0..count {
        let sample = &src[(first + si) * per..][..per];
        for r in 0..rows {
            buf[r * n + si * plane..][..plane].copy_from_slice(&sample[r * plane..][..plane]);
        }
    }
    &buf[..rows * n]
}

/// The inverse of [`gather_group`]: column block `si` of `m (rows × count·plane)` to sample
/// `si` of `dst`.
fn scatter_group(m: &[f32], count: usize, rows: usize, plane: usize, dst: &mut [f32]) {
    let n = count * plane;
    for si in 0..count {
        for r in 0..rows {
            dst[(si * rows + r) * plane..][..plane]
                .copy_from_slice(&m[r * n + si * plane..][..plane]);
        }
    }
}

/// Whether the forward pass uses shifted products instead of im2col (stride 1 only): with
/// few output channels the im2col matrix (`c_in·k²` rows) would dwarf the output, and on
/// planes of 512+ cells the products are long enough to beat writing the column matrix
/// (measured: 7×7 12→32 at 64×128 50 vs 69 ms, 3×3 128→128 at 16×32 14.6 vs 19.4 ms, but
/// 4×4 128→256 at 10×18 24.7 vs 20.9 ms; docs/perf-ops.md). `PARL_CONV_SHIFTED=0|1` forces it.
fn use_shifted(g: &ConvGeometry) -> bool {
    let forced = std::env::var("PARL_CONV_SHIFTED").ok();
    let auto = g.c_out <= 8 || g.out_plane() >= 512;
    g.stride == 1 && g.k > 1 && forced.map_or(auto, |v| v == "1")
}

/// `y = A x` for stride 1 without im2col: with the input zero-padded to `hp × wp` and
/// flattened, tap `(ky, kx)` reads the same flat array at offset `ky·wp + kx`, so
/// `y' += W[:, :, ky, kx] · Xp[:, off..off + n']` is a plain product on a strided view;
/// `y'` lives on the padded-width grid and is cropped to `ow` columns at the end.
fn conv_forward_shifted(
    x: &[f32],
    wt: &[f32],
    bias: Option<&[f32]>,
    b: usize,
    g: &ConvGeometry,
) -> Vec<f32> {
    let (hp, wp, k) = (g.h + 2 * g.pad, g.w + 2 * g.pad, g.k);
    let np = (g.oh - 1) * wp + g.ow;
    // Wr[(ky, kx)] = W[:, :, ky, kx] as a contiguous (c_out × c_in) matrix.
    let mut wr = vec![0f32; wt.len()];
    for co in 0..g.c_out {
        for ci in 0..g.c_in {
            for t in 0..k * k {
                wr[(t * g.c_out + co) * g.c_in + ci] = wt[(co * g.c_in + ci) * k * k + t];
            }
        }
    }
    let xp_len = g.c_in * hp * wp;
    let scratch = xp_len + g.c_out * np;
    let len = b * g.c_out * g.out_plane();
    collect_groups(b, 1, len, scratch, |i, _, yb, buf, t| {
        let (xp, yp) = buf.split_at_mut(xp_len);
        pad_into(
            &x[i * g.c_in * g.in_plane()..][..g.c_in * g.in_plane()],
            g,
            xp,
        );
        for ky in 0..k {
            for kx in 0..k {
                let tap = ky * k + kx;
                let off = ky * wp + kx;
                sgemm_strided_b(
                    t,
                    g.c_out,
                    np,
                    g.c_in,
                    &wr[tap * g.c_out * g.c_in..][..g.c_out * g.c_in],
                    &xp[off..],
                    hp * wp,
                    yp,
                    tap > 0,
                );
            }
        }
        // The crop adds the bias: no separate pass over the output.
        for co in 0..g.c_out {
            let bc = bias.map_or(0., |bs| bs[co]);
            for oy in 0..g.oh {
                let dst = &mut yb[(co * g.oh + oy) * g.ow..][..g.ow];
                let src = &yp[co * np + oy * wp..][..g.ow];
                if bias.is_some() {
                    copy_plus(src, bc, dst);
                } else {
                    dst.copy_from_slice(src);
                }
            }
        }
    })
}

/// Row `r` of `m` (rows of `n`) set to `bias[r]`.
fn fill_rows(m: &mut [f32], n: usize, bias: &[f32]) {
    for (row, &b) in m.chunks_exact_mut(n.max(1)).zip(bias) {
        row.fill(b);
    }
}

/// `bias[r]` added to row `r` of `m` (rows of `n`).
fn add_to_rows(m: &mut [f32], n: usize, bias: &[f32]) {
    for (row, &b) in m.chunks_exact_mut(n.max(1)).zip(bias) {
        super::pointwise::add_scalar(row, b);
    }
}

vector_kernel! {
    /// `dst = src + b`.
    fn copy_plus(src: &[f32], b: f32, dst: &mut [f32]) {
        for (d, &v) in dst.iter_mut().zip(src) {
            *d = v + b;
        }
    }
}

/// `c (m×n) (+)= a (m×k) · b` where row `r` of `b` starts at `b[r·ldb]`.
#[allow(clippy::too_many_arguments)]
fn sgemm_strided_b(
    threads: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    ldb: usize,
    c: &mut [f32],
    accumulate: bool,
) {
    super::gemm::sgemm_ld(engine(), threads, m, n, k, a, b, ldb, c, accumulate);
}

/// `y = A x` (`+ bias[co]` on output channel `co`; the bias is written into the output
/// before the product, which then accumulates, instead of a separate pass afterwards).
pub fn conv_forward(
    x: &[f32],
    wt: &[f32],
    bias: Option<&[f32]>,
    b: usize,
    g: &ConvGeometry,
) -> Vec<f32> {
    if use_shifted(g) {
        return conv_forward_shifted(x, wt, bias, b, g);
    }
    let direct = g.k == 1 && g.stride == 1 && g.pad == 0;
    let gsz = if direct { 1 } else { group_size(b, g) };
    let plane = g.out_plane();
    let col_len = if direct { 0 } else { g.kdim() * gsz * plane };
    let tmp_len = if gsz > 1 { g.c_out * gsz * plane } else { 0 };
    let x_len = g.c_in * g.in_plane();
    let len = b * g.c_out * plane;
    collect_groups(
        b,
        gsz,
        len,
        col_len + tmp_len,
        |first, count, yg, buf, t| {
            let n = count * plane;
            let (col, tmp) = buf.split_at_mut(col_len);
            let cols: &[f32] = if direct {
                &x[first * x_len..][..x_len]
            } else {
                for si in 0..count {
                    let xb = &x[(first + si) * x_len..][..x_len];
                    let (h, w, k, st, p) = (g.h, g.w, g.k, g.stride, g.pad);
                    im2col(
                        xb,
                        g.c_in,
                        h,
                        w,
                        k,
                        st,
                        p,
                        g.oh,
                        g.ow,
                        n,
                        &mut col[si * plane..],
                    );
                }
                &col[..g.kdim() * n]
            };
            let out: &mut [f32] = if count == 1 {
                yg
            } else {
                &mut tmp[..g.c_out * n]
            };
            let (w_op, c_op) = (Operand::plain(wt), Operand::plain(cols));
            if let Some(bs) = bias {
                fill_rows(&mut out[..g.c_out * n], n, bs);
            }
            let acc = bias.is_some();
            sgemm_with(engine(), t, g.c_out, n, g.kdim(), w_op, c_op, out, acc);
            if count > 1 {
                scatter_group(&tmp[..g.c_out * n], count, g.c_out, plane, yg);
            }
        },
    )
}

/// `Wf[ci, (co, a, b)] = W[co, ci, k−1−a, k−1−b]`: the flipped, transposed kernel.
fn flipped_weight(wt: &[f32], g: &ConvGeometry) -> Vec<f32> {
    let k = g.k;
    let mut wf = vec![0f32; wt.len()];
    for co in 0..g.c_out {
        for ci in 0..g.c_in {
            for a in 0..k {
                for bb in 0..k {
                    wf[((ci * g.c_out + co) * k + a) * k + bb] =
                        wt[((co * g.c_in + ci) * k + (k - 1 - a)) * k + (k - 1 - bb)];
                }
            }
        }
    }
    wf
}

/// im2col of one gradient sample on the input grid (flipped mode).
fn grad_columns(gb: &[f32], g: &ConvGeometry, col: &mut [f32]) {
    im2col(
        gb,
        g.c_out,
        g.oh,
        g.ow,
        g.k,
        1,
        g.k - 1 - g.pad,
        g.h,
        g.w,
        g.in_plane(),
        col,
    );
}

/// `dx = Aᵀ dy` (`+ bias[ci]` on channel `ci`: the transposed convolution's bias, added
/// while the output is hot instead of in a separate pass).
pub fn conv_input_grad(
    dy: &[f32],
    wt: &[f32],
    bias: Option<&[f32]>,
    b: usize,
    g: &ConvGeometry,
) -> Vec<f32> {
    let len = b * g.c_in * g.in_plane();
    let dy_len = g.c_out * g.out_plane();
    if g.use_flipped() {
        let wf = flipped_weight(wt, g);
        let kd = g.c_out * g.k * g.k;
        collect_groups(b, 1, len, kd * g.in_plane(), |i, _, dxb, col, t| {
            grad_columns(&dy[i * dy_len..][..dy_len], g, col);
            if let Some(bs) = bias {
                fill_rows(dxb, g.in_plane(), bs);
            }
            sgemm_with(
                engine(),
                t,
                g.c_in,
                g.in_plane(),
                kd,
                Operand::plain(&wf),
                Operand::plain(col),
                dxb,
                bias.is_some(),
            );
        })
    } else {
        let gsz = group_size(b, g);
        let plane = g.out_plane();
        let col_len = g.kdim() * gsz * plane;
        let dyg_len = if gsz > 1 { g.c_out * gsz * plane } else { 0 };
        let x_len = g.c_in * g.in_plane();
        collect_groups(
            b,
            gsz,
            len,
            col_len + dyg_len,
            |first, count, dxg, buf, t| {
                let n = count * plane;
                let (col, dyg) = buf.split_at_mut(col_len);
                let dys = gather_group(dy, first, count, g.c_out, plane, dyg);
                let (w_op, g_op) = (Operand::transposed(wt), Operand::plain(dys));
                sgemm_with(engine(), t, g.kdim(), n, g.c_out, w_op, g_op, col, false);
                for si in 0..count {
                    let dxb = &mut dxg[si * x_len..][..x_len];
                    let (h, w, k, st, p) = (g.h, g.w, g.k, g.stride, g.pad);
                    col2im(
                        &col[si * plane..],
                        g.c_in,
                        h,
                        w,
                        k,
                        st,
                        p,
                        g.oh,
                        g.ow,
                        n,
                        dxb,
                    );
                    if let Some(bs) = bias {
                        add_to_rows(dxb, g.in_plane(), bs);
                    }
                }
            },
        )
    }
}

/// Copies sample `xb` (c × h × w) into `xp` zero-padded to `c × hp × wp`.
fn pad_into(xb: &[f32], g: &ConvGeometry, xp: &mut [f32]) {
    let (hp, wp) = (g.h + 2 * g.pad, g.w + 2 * g.pad);
    xp.fill(0.);
    for ci in 0..g.c_in {
        for iy in 0..g.h {
            xp[(ci * hp + iy + g.pad) * wp + g.pad..][..g.w]
                .copy_from_slice(&xb[(ci * g.h + iy) * g.w..][..g.w]);
        }
    }
}

/// `dW = Σ_b dy_b · im2col(x_b)ᵀ`, accumulated per worker and summed.
pub fn conv_weight_grad(x: &[f32], dy: &[f32], b: usize, g: &ConvGeometry) -> Vec<f32> {
    // A shifted-product weight gradient (the adjoint of `conv_forward_shifted`) was
    // measured slower here: 99–111 vs 66–72 ms on the 7×7 12→32 layer, whose 49 taps
    // become 32×12 products.
    let wlen = g.c_out * g.kdim();
    let x_len = g.c_in * g.in_plane();
    let dy_len = g.c_out * g.out_plane();
    let flipped = g.use_flipped();
    let kd_f = g.c_out * g.k * g.k;
    let gsz = if flipped { 1 } else { group_size(b, g) };
    let plane = g.out_plane();
    let groups = b.div_ceil(gsz);
    let col_len = g.kdim() * gsz * plane;
    let scratch = if flipped {
        kd_f * g.in_plane()
    } else {
        col_len + g.c_out * gsz * plane
    };
    let accumulate = |gi: usize, acc: &mut [f32], buf: &mut [f32], t: usize| {
        let first = gi * gsz;
        let count = gsz.min(b - first);
        if flipped {
            let xb = &x[first * x_len..][..x_len];
            let gb = &dy[first * dy_len..][..dy_len];
            grad_columns(gb, g, buf);
            // acc = G[ci, (co, a, b)] += x_b · colᵀ.
            let (x_op, c_op) = (Operand::plain(xb), Operand::transposed(buf));
            sgemm_with(
                engine(),
                t,
                g.c_in,
                kd_f,
                g.in_plane(),
                x_op,
                c_op,
                acc,
                true,
            );
        } else {
            let n = count * plane;
            let (col, dyg) = buf.split_at_mut(col_len);
            for si in 0..count {
                let xb = &x[(first + si) * x_len..][..x_len];
                let (h, w, k, st, p) = (g.h, g.w, g.k, g.stride, g.pad);
                im2col(
                    xb,
                    g.c_in,
                    h,
                    w,
                    k,
                    st,
                    p,
                    g.oh,
                    g.ow,
                    n,
                    &mut col[si * plane..],
                );
            }
            let dys = gather_group(dy, first, count, g.c_out, plane, dyg);
            let (g_op, c_op) = (
                Operand::plain(dys),
                Operand::transposed(&col[..g.kdim() * n]),
            );
            sgemm_with(engine(), t, g.c_out, g.kdim(), n, g_op, c_op, acc, true);
        }
    };
    let threads = pool_threads();
    let gemm_threads = if groups < 2 { threads } else { 1 };
    let partial: Vec<std::sync::Mutex<Vec<f32>>> = (0..threads)
        .map(|_| std::sync::Mutex::new(Vec::new()))
        .collect();
    par_strided(groups, |tid, items| {
        let mut acc = vec![0f32; wlen];
        with_scratch(scratch, |buf| {
            for gi in items {
                accumulate(gi, &mut acc, buf, gemm_threads);
            }
        });
        *partial[tid].lock().unwrap_or_else(|e| e.into_inner()) = acc;
    });
    let mut acc = vec![0f32; wlen];
    for p in partial {
        let p = p.into_inner().unwrap_or_else(|e| e.into_inner());
        for (a, v) in acc.iter_mut().zip(&p) {
            *a += v;
        }
    }
    if !flipped {
        return acc;
    }
    let k = g.k;
    let mut dw = vec![0f32; wlen];
    for co in 0..g.c_out {
        for ci in 0..g.c_in {
            for ky in 0..k {
                for kx in 0..k {
                    dw[((co * g.c_in + ci) * k + ky) * k + kx] =
                        acc[ci * kd_f + (co * k + (k - 1 - ky)) * k + (k - 1 - kx)];
                }
            }
        }
    }
    dw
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
/// ([`super::pointwise::WithBias`]): no zeroing or bias pass over the output of its own.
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

#[cfg(test)]
mod tests {
    use super::*;

    fn values(n: usize, seed: f32) -> Vec<f32> {
        (0..n).map(|i| ((i as f32 + seed) * 0.731).sin()).collect()
    }

    /// im2col against its definition and col2im as its adjoint (`⟨im2col x, c⟩ = ⟨x,
    /// col2im c⟩`), for strides 1–3 (the phase split), widths below the stride and a row
    /// stride wider than the plane (grouped samples).
    #[test]
    fn im2col_matches_its_definition_and_col2im_is_its_adjoint() {
        let shapes = [
            (2, 7, 9, 3, 1, 1),
            (3, 8, 11, 5, 2, 0),
            (1, 9, 10, 4, 2, 2),
            (2, 7, 13, 3, 3, 1),
            (1, 5, 1, 1, 2, 0),
            (2, 6, 2, 2, 3, 1),
            // Rows of 8–64 floats with zero margins, stride 2 and 1, and a row of 70.
            (2, 5, 40, 4, 2, 2),
            (1, 4, 17, 7, 1, 3),
            (1, 3, 70, 3, 1, 1),
        ];
        for (case, (c, h, w, k, s, p)) in shapes.into_iter().enumerate() {
            let oh = (h + 2 * p - k) / s + 1;
            let ow = (w + 2 * p - k) / s + 1;
            let plane = oh * ow;
            let ld = plane + 3;
            let rows = c * k * k;
            let x = values(c * h * w, case as f32);
            let mut col = vec![f32::NAN; rows * ld];
            im2col(&x, c, h, w, k, s, p, oh, ow, ld, &mut col);
            for ci in 0..c {
                for ky in 0..k {
                    for kx in 0..k {
                        for oy in 0..oh {
                            for ox in 0..ow {
                                let iy = (oy * s + ky) as isize - p as isize;
                                let ix = (ox * s + kx) as isize - p as isize;
                                let inside =
                                    (0..h as isize).contains(&iy) && (0..w as isize).contains(&ix);
                                let want = if inside {
                                    x[(ci * h + iy as usize) * w + ix as usize]
                                } else {
                                    0.
                                };
                                let r = (ci * k + ky) * k + kx;
                                assert_eq!(col[r * ld + oy * ow + ox], want, "case {case}");
                            }
                        }
                    }
                }
            }
            let probe = values(rows * ld, 100. + case as f32);
            let mut back = vec![f32::NAN; c * h * w];
            col2im(&probe, c, h, w, k, s, p, oh, ow, ld, &mut back);
            let lhs: f64 = (0..rows)
                .flat_map(|r| (0..plane).map(move |j| r * ld + j))
                .map(|i| col[i] as f64 * probe[i] as f64)
                .sum();
            let rhs: f64 = x
                .iter()
                .zip(&back)
                .map(|(a, b)| *a as f64 * *b as f64)
                .sum();
            assert!(
                (lhs - rhs).abs() < 1e-4 * (1. + lhs.abs()),
                "case {case}: {lhs} vs {rhs}"
            );
        }
    }

    #[test]
    fn samples_are_grouped_only_on_small_planes_and_within_limits() {
        let geom = |c_in, oh, ow, k| ConvGeometry {
            c_in,
            h: oh,
            w: ow,
            c_out: 8,
            oh,
            ow,
            k,
            stride: 1,
            pad: k / 2,
        };
        assert_eq!(group_size(8, &geom(4, 64, 128, 3)), 1);
        assert_eq!(group_size(1, &geom(4, 3, 3, 3)), 1);
        let small = geom(128, 10, 18, 4);
        let gs = group_size(8, &small);
        assert!((2..=8).contains(&gs), "{gs}");
        assert!(gs * small.kdim() * small.out_plane() <= GROUP_FLOATS);
        // A huge column matrix per sample stays ungrouped.
        assert_eq!(group_size(8, &geom(4096, 30, 30, 3)), 1);
    }
}
