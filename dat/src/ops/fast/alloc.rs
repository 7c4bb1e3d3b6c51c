//! glibc allocator settings for training: keep freed tensor memory instead of returning it to
//! the kernel.
//!
//! Candle allocates every op's output and every gradient afresh; a training step frees and
//! re-allocates the same few-megabyte buffers dozens of times. With glibc's defaults those
//! buffers are `mmap`ed and unmapped each time (the dynamic mmap threshold stays low) or the
//! heap top is trimmed, so every step page-faults its activations back in, and with two
//! threads every unmap also interrupts the other core (TLB shoot-downs). Measured on a
//! 2-thread PilotNet step: 14–17 → 20.7 steps/s with the settings below (docs/perf-ops.md).
//!
//! Applied once, on the first fast op; skipped when the user set glibc's own
//! `MALLOC_MMAP_THRESHOLD_` / `MALLOC_TRIM_THRESHOLD_`, or with `PARL_MALLOC_TUNE=0`.

use std::sync::Once;

/// Blocks up to this size come from the heap (glibc's largest allowed value on 64-bit).
const MMAP_THRESHOLD: i32 = 32 << 20;
/// Free memory kept at the top of the heap before it is trimmed.
const TRIM_THRESHOLD: i32 = 1 << 30;

/// Applies the settings once per process.
pub fn tune_once() {
    static ONCE: Once = Once::new();
    ONCE.call_once(apply);
}

fn wanted() -> bool {
    let user_set = ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"]
        .iter()
        .any(|v| std::env::var_os(v).is_some());
    !user_set && std::env::var("PARL_MALLOC_TUNE").as_deref() != Ok("0")
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn apply() {
    const M_TRIM_THRESHOLD: i32 = -1;
    const M_MMAP_THRESHOLD: i32 = -3;
    unsafe extern "C" {
        fn mallopt(param: i32, value: i32) -> i32;
    }
    if wanted() {
        // SAFETY: mallopt only changes allocator parameters; a rejected value returns 0 and
        // leaves the default in place, which is harmless.
        unsafe {
            mallopt(M_MMAP_THRESHOLD, MMAP_THRESHOLD);
            mallopt(M_TRIM_THRESHOLD, TRIM_THRESHOLD);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn apply() {
    let _ = (wanted, MMAP_THRESHOLD, TRIM_THRESHOLD);
}
