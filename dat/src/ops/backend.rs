//! Which implementation the ops of [`super`] dispatch to.
//!
//! `Fast` (the default) runs [`super::fast`]'s custom ops for f32 tensors on the CPU;
//! anything else (CUDA, Metal, other dtypes) always falls back to [`super::reference`], so
//! GPU builds keep Candle's kernels. `Candle` forces the reference ops everywhere, for
//! comparison. The environment variable `PARL_OPS=candle|fast` sets the initial choice.

use std::sync::atomic::{AtomicU8, Ordering};

use candle_core::{DType, Tensor};

/// Implementation behind the ops.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Backend {
    /// PARL's fast CPU kernels where they apply (f32 on the CPU), Candle's ops elsewhere.
    Fast,
    /// Candle's own ops everywhere (the [`super::reference`] compositions).
    Candle,
}

const UNSET: u8 = 0;
const FAST: u8 = 1;
const CANDLE: u8 = 2;

static BACKEND: AtomicU8 = AtomicU8::new(UNSET);

/// Selects the implementation for every later op call in the process.
pub fn set_backend(backend: Backend) {
    let v = match backend {
        Backend::Fast => FAST,
        Backend::Candle => CANDLE,
    };
    BACKEND.store(v, Ordering::Relaxed);
}

/// The selected implementation (from `PARL_OPS` until [`set_backend`] is called).
pub fn backend() -> Backend {
    match BACKEND.load(Ordering::Relaxed) {
        FAST => Backend::Fast,
        CANDLE => Backend::Candle,
        _ => {
            let b = match std::env::var("PARL_OPS").as_deref() {
                Ok("candle") | Ok("reference") => Backend::Candle,
                _ => Backend::Fast,
            };
            set_backend(b);
            b
        }
    }
}

/// Whether the fast kernels handle an op on these tensors.
/// The first `true` also applies the allocator settings the fast path relies on
/// (the process's [allocator policy](crate::allocator), unless one was applied).
pub(crate) fn use_fast(tensors: &[&Tensor]) -> bool {
    let fast = backend() == Backend::Fast
        && tensors
            .iter()
            .all(|t| t.device().is_cpu() && t.dtype() == DType::F32);
    if fast {
        crate::allocator::default_for_training();
    }
    fast
}
