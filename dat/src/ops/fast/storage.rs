//! Access to Candle's CPU storage, and the thread pool the kernels share with Candle.
//!
//! Candle 0.11 runs its CPU ops on its own barrier pool whose workers spin between ops;
//! a second pool (rayon's) on the same two cores would fight them, so the kernels split
//! their work over Candle's pool instead.

use std::cell::RefCell;

use candle_core::backend::BackendStorage;
use candle_core::utils::barrier_pool;
use candle_core::{CpuStorage, Layout, Result};

/// The f32 elements of a contiguous tensor (the public entry points make every input
/// contiguous before applying an op).
pub fn contiguous_f32<'a>(s: &'a CpuStorage, l: &Layout) -> Result<&'a [f32]> {
    let CpuStorage::F32(data) = s else {
        candle_core::bail!("fast ops: expected f32 storage, got {:?}", s.dtype())
    };
    match l.contiguous_offsets() {
        Some((start, end)) => Ok(&data[start..end]),
        None => candle_core::bail!("fast ops: expected a contiguous tensor, got {l:?}"),
    }
}

/// Threads available (Candle's pool workers plus the calling thread; honours
/// `CANDLE_NUM_THREADS` / `RAYON_NUM_THREADS` as Candle does).
pub fn pool_threads() -> usize {
    barrier_pool().n_workers() + 1
}

/// A pointer that may cross threads; every use hands out disjoint ranges.
#[derive(Clone, Copy)]
struct SharedMut(*mut f32);
// SAFETY: only used to build non-overlapping slices, one per item index.
unsafe impl Sync for SharedMut {}
unsafe impl Send for SharedMut {}

/// Runs `f(i, &mut out[i·per..(i+1)·per])` for every chunk, split over the pool.
pub fn par_chunks_mut(out: &mut [f32], per: usize, f: impl Fn(usize, &mut [f32]) + Sync) {
    if per == 0 {
        return;
    }
    let n = out.len() / per;
    if n < 2 || pool_threads() < 2 {
        out.chunks_mut(per).enumerate().for_each(|(i, c)| f(i, c));
        return;
    }
    let base = SharedMut(out.as_mut_ptr());
    barrier_pool().execute_chunked(n, |range| {
        let base = base;
        for i in range {
            // SAFETY: `execute_chunked` hands each index to exactly one call, so the
            // slices are disjoint and inside `out` (i < n = len / per).
            let chunk = unsafe { std::slice::from_raw_parts_mut(base.0.add(i * per), per) };
            f(i, chunk);
        }
    });
}

/// Runs `f(tid, items)` once per pool thread with the items `tid, tid + T, …` of `0..n`
/// (T = thread count); used where each thread keeps its own accumulator.
pub fn par_strided(n: usize, f: impl Fn(usize, &mut dyn Iterator<Item = usize>) + Sync) {
    let t = pool_threads();
    if n < 2 || t < 2 {
        f(0, &mut (0..n));
        return;
    }
    barrier_pool().execute(|tid| f(tid, &mut (tid..n).step_by(t)));
}

thread_local! {
    static SCRATCH: RefCell<Vec<f32>> = const { RefCell::new(Vec::new()) };
}

/// Calls `f` with this thread's reusable scratch buffer of at least `len` elements
/// (contents unspecified): large im2col buffers are not re-allocated and page-faulted on
/// every call.
pub fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    SCRATCH.with(|s| {
        let mut s = s.borrow_mut();
        if s.len() < len {
            s.resize(len, 0.);
        }
        f(&mut s[..len])
    })
}
