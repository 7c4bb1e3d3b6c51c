//! Adam's update as in-place CPU kernels: one pass per moment and one for the parameter,
//! no temporaries.
//!
//! Composed from Candle ops, one Adam step is about ten tensor ops per variable, each
//! allocating and writing a full-size temporary (≈ 25 ms per generator + discriminator step
//! against PyTorch's 10 ms, docs/perf-ops.md).

use candle_core::backend::BackendStorage;
use candle_core::{CpuStorage, InplaceOp2, InplaceOp3, Layout, Result};

use super::simd::vector_kernel;
use super::storage::contiguous_f32;

/// The f32 elements of a contiguous tensor, writable.
fn contiguous_f32_mut<'a>(s: &'a mut CpuStorage, l: &Layout) -> Result<&'a mut [f32]> {
    let CpuStorage::F32(data) = s else {
        candle_core::bail!("fast adam: expected f32 storage, got {:?}", s.dtype())
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&mut data[start..end]),
        None => candle_core::bail!("fast adam: expected a contiguous tensor, got {l:?}"),
    }
}

/// `s ← β·s + (1 − β)·g` (`square`: `g²`), in place on `s`.
#[derive(Debug, Clone, Copy)]
pub struct MomentUpdate {
    pub beta: f32,
    pub square: bool,
}

impl InplaceOp2 for MomentUpdate {
    fn name(&self) -> &'static str {
        "parl-adam-moment"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
    ) -> Result<()> {
        let g = contiguous_f32(s2, l2)?;
        let s = contiguous_f32_mut(s1, l1)?;
        if s.len() != g.len() {
            candle_core::bail!("adam moment: {} values, gradient {}", s.len(), g.len())
        }
        update_moment(s, g, self.beta, self.square);
        Ok(())
    }
}

/// `θ ← θ − lr·(m/b₁)/(√(v/b₂) + eps) − lr·wd·θ`, in place on `θ`, from the moments.
#[derive(Debug, Clone, Copy)]
pub struct ParamUpdate {
    pub lr: f32,
    /// Bias corrections `1 − β₁ᵗ`, `1 − β₂ᵗ`.
    pub bias1: f32,
    pub bias2: f32,
    pub eps: f32,
    pub weight_decay: f32,
}

impl InplaceOp3 for ParamUpdate {
    fn name(&self) -> &'static str {
        "parl-adam-param"
    }

    fn cpu_fwd(
        &self,
        s1: &mut CpuStorage,
        l1: &Layout,
        s2: &CpuStorage,
        l2: &Layout,
        s3: &CpuStorage,
        l3: &Layout,
    ) -> Result<()> {
        let (m, v) = (contiguous_f32(s2, l2)?, contiguous_f32(s3, l3)?);
        let theta = contiguous_f32_mut(s1, l1)?;
        if theta.len() != m.len() || theta.len() != v.len() {
            candle_core::bail!(
                "adam update: {} parameters, moments {} and {}",
                theta.len(),
                m.len(),
                v.len()
            )
        }
        let ParamUpdate {
            lr,
            bias1,
            bias2,
            eps,
            weight_decay,
        } = *self;
        update_params(theta, m, v, lr, bias1, bias2, eps, weight_decay);
        Ok(())
    }
}

vector_kernel! {
    /// `s ← β·s + (1 − β)·g` (`square`: `g²`).
    fn update_moment(s: &mut [f32], g: &[f32], beta: f32, square: bool) {
        let (b, c) = (beta, 1. - beta);
        if square {
            s.iter_mut()
                .zip(g)
                .for_each(|(s, g)| *s = b * *s + c * g * g);
        } else {
            s.iter_mut().zip(g).for_each(|(s, g)| *s = b * *s + c * g);
        }
    }
}

vector_kernel! {
    /// `θ ← θ − lr·(m/b₁)/(√(v/b₂) + eps) − lr·wd·θ`.
    fn update_params(
        theta: &mut [f32],
        m: &[f32],
        v: &[f32],
        lr: f32,
        bias1: f32,
        bias2: f32,
        eps: f32,
        weight_decay: f32,
    ) {
        let decay = lr * weight_decay;
        for ((t, &m), &v) in theta.iter_mut().zip(m).zip(v) {
            let update = (m / bias1) / ((v / bias2).sqrt() + eps);
            *t = *t - lr * update - decay * *t;
        }
    }
}
