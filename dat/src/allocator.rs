//! One glibc allocator policy per process.
//!
//! glibc's `mallopt` parameters are process-wide, so a process sets them once:
//! the first [`apply`] decides, and every later call (another crate's default
//! included) changes nothing. A binary that knows its workload applies its
//! policy at start, before threads exist (`parl_server::tune_allocator` for
//! the server and the demo); a process that applied none gets
//! [`MallocPolicy::TRAINING`] on its first fast op, unless the user set glibc's
//! own `MALLOC_MMAP_THRESHOLD_` / `MALLOC_TRIM_THRESHOLD_` or
//! `PARL_MALLOC_TUNE=0`.
//!
//! Why training wants one: Candle allocates every op's output and every
//! gradient afresh, and a training step frees and re-allocates the same
//! few-megabyte buffers dozens of times. With glibc's defaults those buffers
//! are `mmap`ed and unmapped each time (the dynamic mmap threshold stays low)
//! or the heap top is trimmed, so every step page-faults its activations back
//! in, and with two threads every unmap also interrupts the other core (TLB
//! shoot-downs). The measurement is in docs/perf-ops.md.

use std::sync::OnceLock;

/// glibc `mallopt` parameters, bytes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct MallocPolicy {
    /// Blocks up to this size come from the heap rather than `mmap`.
    pub mmap_threshold: i32,
    /// Free memory kept at the top of the heap before it is trimmed.
    pub trim_threshold: i32,
    /// Most malloc arenas (`None`: glibc's default, eight per core).
    pub arena_max: Option<i32>,
}

impl MallocPolicy {
    /// Training: every activation from the heap (32 MiB is glibc's largest
    /// allowed threshold on 64-bit), freed memory kept up to 1 GiB.
    pub const TRAINING: Self = Self {
        mmap_threshold: 32 << 20,
        trim_threshold: 1 << 30,
        arena_max: None,
    };
}

static APPLIED: OnceLock<Option<MallocPolicy>> = OnceLock::new();

/// Sets this process's allocator policy if none was set yet; true when this
/// call set it. Call before threads exist.
pub fn apply(policy: MallocPolicy) -> bool {
    let mut set_here = false;
    APPLIED.get_or_init(|| {
        set_here = true;
        set(policy);
        Some(policy)
    });
    set_here
}

/// The policy this process runs with, if one was applied.
pub fn applied() -> Option<MallocPolicy> {
    APPLIED.get().copied().flatten()
}

/// The training default, on the first fast op of a process that applied no
/// policy (and whose user did not opt out).
pub(crate) fn default_for_training() {
    APPLIED.get_or_init(|| {
        let user_set = ["MALLOC_MMAP_THRESHOLD_", "MALLOC_TRIM_THRESHOLD_"]
            .iter()
            .any(|v| std::env::var_os(v).is_some());
        let wanted = !user_set && std::env::var("PARL_MALLOC_TUNE").as_deref() != Ok("0");
        wanted.then(|| {
            set(MallocPolicy::TRAINING);
            MallocPolicy::TRAINING
        })
    });
}

#[cfg(all(target_os = "linux", target_env = "gnu"))]
fn set(policy: MallocPolicy) {
    const M_TRIM_THRESHOLD: i32 = -1;
    const M_MMAP_THRESHOLD: i32 = -3;
    const M_ARENA_MAX: i32 = -8;
    unsafe extern "C" {
        fn mallopt(param: i32, value: i32) -> i32;
    }
    // SAFETY: mallopt only changes allocator parameters; a rejected value
    // returns 0 and leaves the default in place, which is harmless.
    unsafe {
        mallopt(M_MMAP_THRESHOLD, policy.mmap_threshold);
        mallopt(M_TRIM_THRESHOLD, policy.trim_threshold);
        if let Some(arenas) = policy.arena_max {
            mallopt(M_ARENA_MAX, arenas);
        }
    }
}

#[cfg(not(all(target_os = "linux", target_env = "gnu")))]
fn set(policy: MallocPolicy) {
    let _ = policy;
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_first_policy_wins() {
        let first = MallocPolicy {
            arena_max: Some(2),
            ..MallocPolicy::TRAINING
        };
        let set_here = apply(first);
        let now = applied();
        // Whatever set it first (this test or another in the process), a
        // second policy changes nothing.
        assert!(!apply(MallocPolicy::TRAINING));
        assert_eq!(applied(), now);
        if set_here {
            assert_eq!(now, Some(first));
        }
        default_for_training();
        assert_eq!(applied(), now);
    }
}
