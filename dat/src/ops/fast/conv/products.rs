//! The matrix products of the three kernels: grouped samples, the shifted stride-1 forward
//! path, and the flipped path for gradients with few channels.

use super::ConvGeometry;
use super::columns::{col2im, im2col};
use crate::ops::fast::gemm::{Operand, engine, sgemm_with};
use crate::ops::fast::simd::vector_kernel;
use crate::ops::fast::storage::{par_collect, par_strided, pool_threads, with_scratch};

/// Samples that share one column matrix (and so one matrix product) in the im2col paths.
///
/// Per-sample products on small planes are narrow and run at half the speed of the same work
/// in one product (docs/perf-ops.md; PilotNet's last convolutions have planes of 9–65
/// cells). Samples are grouped
/// until the product is [`GROUP_COLUMNS`] wide, at most one group per thread's share of the
/// batch and at most [`GROUP_FLOATS`] of column matrix.
pub(super) fn group_size(b: usize, g: &ConvGeometry) -> usize {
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
pub(super) const GROUP_COLUMNS: usize = 1024;
/// Largest grouped column matrix, in floats (16 MiB).
pub(super) const GROUP_FLOATS: usize = 4 << 20;

/// A new `len`-element output of `b` samples, built by `f(first, count, out_chunk, scratch,
/// gemm_threads)` for consecutive groups of `gsz` samples (the last may be smaller), split
/// over the pool (each chunk zeroed by its own thread, [`par_collect`]); a single group gets
/// every thread inside its matrix products instead.
pub(super) fn collect_groups<F>(
    b: usize,
    gsz: usize,
    len: usize,
    scratch_len: usize,
    f: F,
) -> Vec<f32>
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
pub(super) fn gather_group<'a>(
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
pub(super) fn scatter_group(m: &[f32], count: usize, rows: usize, plane: usize, dst: &mut [f32]) {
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
/// (docs/perf-ops.md, "Forward path choice"). `PARL_CONV_SHIFTED=0|1` forces it.
pub(super) fn use_shifted(g: &ConvGeometry) -> bool {
    let forced = std::env::var("PARL_CONV_SHIFTED").ok();
    let auto = g.c_out <= 8 || g.out_plane() >= 512;
    g.stride == 1 && g.k > 1 && forced.map_or(auto, |v| v == "1")
}

/// `y = A x` for stride 1 without im2col: with the input zero-padded to `hp × wp` and
/// flattened, tap `(ky, kx)` reads the same flat array at offset `ky·wp + kx`, so
/// `y' += W[:, :, ky, kx] · Xp[:, off..off + n']` is a plain product on a strided view;
/// `y'` lives on the padded-width grid and is cropped to `ow` columns at the end.
pub(super) fn conv_forward_shifted(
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
pub(super) fn fill_rows(m: &mut [f32], n: usize, bias: &[f32]) {
    for (row, &b) in m.chunks_exact_mut(n.max(1)).zip(bias) {
        row.fill(b);
    }
}

/// `bias[r]` added to row `r` of `m` (rows of `n`).
pub(super) fn add_to_rows(m: &mut [f32], n: usize, bias: &[f32]) {
    for (row, &b) in m.chunks_exact_mut(n.max(1)).zip(bias) {
        crate::ops::fast::pointwise::add_scalar(row, b);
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
pub(super) fn sgemm_strided_b(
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
    crate::ops::fast::gemm::sgemm_ld(engine(), threads, m, n, k, a, b, ldb, c, accumulate);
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
pub(super) fn flipped_weight(wt: &[f32], g: &ConvGeometry) -> Vec<f32> {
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
pub(super) fn grad_columns(gb: &[f32], g: &ConvGeometry, col: &mut [f32]) {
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
pub(super) fn pad_into(xb: &[f32], g: &ConvGeometry, xp: &mut [f32]) {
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
    // slower here (docs/perf-ops.md): its taps become many small products.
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
