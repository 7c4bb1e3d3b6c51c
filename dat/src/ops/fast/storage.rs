//! Access to Candle's CPU storage, and the thread pool the kernels share with Candle.
//!
//! The kernels use as many threads as Candle's CPU backend, on persistent workers that
//! block rather than spin (see [`super::workers`]).

use std::sync::Mutex;
use std::sync::atomic::{AtomicUsize, Ordering};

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

/// Threads available (Candle's CPU thread count: `CANDLE_NUM_THREADS`, else
/// `RAYON_NUM_THREADS`, else the cores Candle sees).
pub fn pool_threads() -> usize {
    barrier_pool().n_workers() + 1
}

/// A pointer that may cross threads; every use hands out disjoint ranges.
#[derive(Clone, Copy)]
struct SharedMut(*mut f32);
// SAFETY: only used to build non-overlapping slices, one per item index.
unsafe impl Sync for SharedMut {}
unsafe impl Send for SharedMut {}

/// Runs `work(tid)` on `threads` threads: the caller plus the pool's blocking workers
/// ([`super::workers`]).
fn run_on_threads(threads: usize, work: impl Fn(usize) + Sync) {
    super::workers::run(threads, pool_threads(), &work);
}

/// A new vector of `len` elements built chunk by chunk on the pool: chunk `i` (`chunk`
/// elements, the last possibly fewer) is zeroed and then passed to `f(i, chunk)`.
///
/// `vec![0; len]` followed by a parallel fill zeroes the whole output on the calling thread
/// first (the heap reuses freed tensors, so `calloc` cannot skip the memset): with two
/// threads that serial memset was ≈ 6 % of a PilotNet step. Here each thread zeroes the
/// chunk it is about to write, while it is cache-hot.
pub fn par_collect(len: usize, chunk: usize, f: impl Fn(usize, &mut [f32]) + Sync) -> Vec<f32> {
    let mut v: Vec<f32> = Vec::with_capacity(len);
    if len == 0 {
        return v;
    }
    let chunk = chunk.clamp(1, len);
    let n = len.div_ceil(chunk);
    let base = SharedMut(v.as_mut_ptr());
    let fill = |i: usize| {
        #[allow(clippy::redundant_locals)]
        let base = base;
        let start = i * chunk;
        let l = chunk.min(len - start);
        // SAFETY: `start + l ≤ len ≤ capacity`; each index `i` is handed out once, so the
        // chunks are disjoint; the chunk is zeroed (initialised) before the slice is made.
        let part = unsafe {
            let p = base.0.add(start);
            std::ptr::write_bytes(p, 0, l);
            std::slice::from_raw_parts_mut(p, l)
        };
        f(i, part);
    };
    let threads = pool_threads().min(n);
    if threads < 2 {
        (0..n).for_each(fill);
    } else {
        let cursor = AtomicUsize::new(0);
        run_on_threads(threads, |_| {
            loop {
                let i = cursor.fetch_add(1, Ordering::Relaxed);
                if i >= n {
                    break;
                }
                fill(i);
            }
        });
    }
    // SAFETY: every chunk of `0..len` was zeroed above (the loops cover `0..n`).
    unsafe { v.set_len(len) };
    v
}

/// Runs `f(tid, items)` once per thread with the items `tid, tid + T, …` of `0..n`
/// (T = thread count); used where each thread keeps its own accumulator.
pub fn par_strided(n: usize, f: impl Fn(usize, &mut dyn Iterator<Item = usize>) + Sync) {
    let t = pool_threads().min(n);
    if t < 2 {
        f(0, &mut (0..n));
        return;
    }
    run_on_threads(t, |tid| f(tid, &mut (tid..n).step_by(t)));
}

/// Scratch buffers kept between calls so large im2col buffers are not re-allocated and
/// page-faulted on every call (helper threads are short-lived, so not thread-local).
static SCRATCH: Mutex<Vec<Vec<f32>>> = Mutex::new(Vec::new());

/// Calls `f` with a scratch buffer of `len` elements (contents unspecified).
pub fn with_scratch<R>(len: usize, f: impl FnOnce(&mut [f32]) -> R) -> R {
    let mut buf = {
        let mut pool = SCRATCH.lock().unwrap_or_else(|e| e.into_inner());
        let best = (0..pool.len()).max_by_key(|&i| pool[i].len());
        best.map(|i| pool.swap_remove(i)).unwrap_or_default()
    };
    if buf.len() < len {
        buf.resize(len, 0.);
    }
    let r = f(&mut buf[..len]);
    SCRATCH.lock().unwrap_or_else(|e| e.into_inner()).push(buf);
    r
}
