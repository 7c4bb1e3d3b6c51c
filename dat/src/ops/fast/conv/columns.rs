//! The column matrices of the convolutions: im2col, its adjoint col2im, and the column phases
//! that turn a strided gather into plain copies.

use crate::ops::fast::simd::vector_kernel;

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
pub(super) struct Phases<'a> {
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
pub(super) fn deinterleave(src: &[f32], s: usize, out: &mut [f32]) {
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
pub(super) fn interleave(src: &[f32], s: usize, dst: &mut [f32]) {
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
pub(super) fn valid_range(kx: usize, p: usize, s: usize, ws: usize, ow: usize) -> (usize, usize) {
    let lo = if p > kx { (p - kx).div_ceil(s) } else { 0 }.min(ow);
    let hi = (ws + p).saturating_sub(kx).div_ceil(s).min(ow).max(lo);
    (lo, hi)
}
