//! The elementwise kernels' hot loops compiled a second time for AVX2, picked at run time.
//!
//! The workspace builds for baseline x86-64, so LLVM vectorises our loops with 4-wide SSE
//! and leaves the branchy ones (activations, their derivatives) scalar: on the 1-thread
//! generator + discriminator step the instance norms alone were 8.5 % of the samples
//! (docs/perf-ops.md, section 6). [`vector_kernel!`] defines a function whose body is
//! compiled twice, as is and with `avx2` + `fma` enabled, and calls the AVX2 copy when the
//! CPU has it (`is_x86_feature_detected!`, cached), so the binary still runs on any x86-64.
//!
//! Both copies compute the same values bit for bit: the sums are written with explicit
//! lanes, LLVM may not reassociate float operations, and Rust never contracts `a·b + c`
//! into a fused multiply-add on its own (enabling `fma` only makes it available to code
//! that asks for it). `PARL_SIMD=0` forces the baseline copy (for measurements and tests).

use std::sync::OnceLock;
use std::sync::atomic::{AtomicBool, Ordering};

/// Whether the AVX2 copies run: the CPU has AVX2 and FMA, `PARL_SIMD` is not `0` and
/// [`force_baseline`] is off.
pub fn avx2_enabled() -> bool {
    static ENABLED: OnceLock<bool> = OnceLock::new();
    let detected = *ENABLED.get_or_init(|| {
        let allowed = std::env::var("PARL_SIMD").map_or(true, |v| v != "0");
        allowed && cpu_has_avx2()
    });
    detected && !BASELINE_ONLY.load(Ordering::Relaxed)
}

static BASELINE_ONLY: AtomicBool = AtomicBool::new(false);

/// Runs every kernel's baseline copy while `on` (tests compare the two copies with it).
#[cfg(test)]
pub(crate) fn force_baseline(on: bool) {
    BASELINE_ONLY.store(on, Ordering::Relaxed);
}

/// `f` run once with the AVX2 copies (where the CPU has them) and once with the baseline
/// copies, for tests that the two agree bit for bit. Other threads' kernels may see either
/// setting meanwhile, which is harmless because the copies agree.
#[cfg(test)]
pub(crate) fn both_copies<R>(f: impl Fn() -> R) -> (R, R) {
    let vector = f();
    force_baseline(true);
    let baseline = f();
    force_baseline(false);
    (vector, baseline)
}

#[cfg(target_arch = "x86_64")]
fn cpu_has_avx2() -> bool {
    std::arch::is_x86_feature_detected!("avx2") && std::arch::is_x86_feature_detected!("fma")
}

#[cfg(not(target_arch = "x86_64"))]
fn cpu_has_avx2() -> bool {
    false
}

/// `fn name(args) -> ret { body }`, with `body` compiled for the baseline and for AVX2 + FMA
/// and the copy chosen by [`avx2_enabled`] on every call. No generics; every helper the body
/// calls should be `#[inline(always)]` so that it is compiled into both copies.
macro_rules! vector_kernel {
    ($(#[$attr:meta])* $vis:vis fn $name:ident($($arg:ident : $ty:ty),* $(,)?) $(-> $ret:ty)? $body:block) => {
        $(#[$attr])*
        #[allow(clippy::too_many_arguments)]
        $vis fn $name($($arg: $ty),*) $(-> $ret)? {
            #[inline(always)]
            #[allow(clippy::too_many_arguments)]
            fn kernel($($arg: $ty),*) $(-> $ret)? $body
            #[cfg(target_arch = "x86_64")]
            {
                #[target_feature(enable = "avx2,fma")]
                #[allow(clippy::too_many_arguments)]
                fn avx2($($arg: $ty),*) $(-> $ret)? {
                    kernel($($arg),*)
                }
                if $crate::ops::fast::simd::avx2_enabled() {
                    // SAFETY: the CPU supports AVX2 and FMA (checked at run time).
                    return unsafe { avx2($($arg),*) };
                }
            }
            kernel($($arg),*)
        }
    };
}

pub(crate) use vector_kernel;

#[cfg(test)]
mod tests {
    vector_kernel! {
        fn dot(a: &[f32], b: &[f32]) -> f32 {
            let mut lanes = [0f32; 8];
            let (ca, cb) = (a.chunks_exact(8), b.chunks_exact(8));
            let tail: f32 = ca.remainder().iter().zip(cb.remainder()).map(|(x, y)| x * y).sum();
            for (xa, xb) in ca.zip(cb) {
                for ((l, x), y) in lanes.iter_mut().zip(xa).zip(xb) {
                    *l += x * y;
                }
            }
            lanes.iter().sum::<f32>() + tail
        }
    }

    /// A kernel gives the same bits through the dispatcher as its plain definition.
    #[test]
    fn dispatched_kernel_matches_the_baseline_bit_for_bit() {
        let a: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..1003).map(|i| (i as f32 * 0.11).cos() * 1e3).collect();
        let mut lanes = [0f32; 8];
        for (i, (x, y)) in a.iter().zip(&b).enumerate().take(1000) {
            lanes[i % 8] += x * y;
        }
        let tail: f32 = a[1000..].iter().zip(&b[1000..]).map(|(x, y)| x * y).sum();
        let want = lanes.iter().sum::<f32>() + tail;
        let (vector, baseline) = super::both_copies(|| dot(&a, &b));
        assert_eq!(vector.to_bits(), want.to_bits());
        assert_eq!(baseline.to_bits(), want.to_bits());
    }
}
