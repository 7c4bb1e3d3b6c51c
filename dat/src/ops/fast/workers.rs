//! A small pool of persistent worker threads that block (never spin) between jobs.
//!
//! The kernels first ran on scoped threads spawned per call: each spawn maps and unmaps a
//! thread stack, and on two cores the unmap's TLB shoot-downs and page faults cost more
//! than the thread start itself (perf: `smp_call_function_many_cond`, `exc_page_fault` in a
//! 2-thread PilotNet step). Candle's own barrier pool spins its idle threads, which steals the
//! core from whichever thread still has work. These workers sleep on a condition variable.
//!
//! One job runs at a time. A caller that finds the pool busy (another thread's op, or a
//! kernel nested inside a job) falls back to scoped threads, so nothing ever waits on itself.

use std::panic::{AssertUnwindSafe, catch_unwind};
use std::sync::atomic::{AtomicUsize, Ordering};
use std::sync::{Condvar, Mutex, OnceLock, TryLockError};

/// The job as the workers see it: `work(tid)` for `tid` in `1..threads`.
#[derive(Clone, Copy)]
struct Job {
    /// Lifetime-erased `&(dyn Fn(usize) + Sync)`; valid until `remaining` reaches 0, because
    /// [`run`] does not return before that.
    work: *const (dyn Fn(usize) + Sync + 'static),
    threads: usize,
}
// SAFETY: the pointee is `Sync` and outlives every use (see `Job::work`).
unsafe impl Send for Job {}

struct State {
    job: Option<Job>,
    /// Incremented per job so a worker runs each job once.
    generation: u64,
    /// Workers still running the current job.
    remaining: usize,
    panicked: bool,
}

struct Pool {
    /// Held by the thread dispatching a job for the job's whole duration.
    dispatch: Mutex<()>,
    state: Mutex<State>,
    start: Condvar,
    done: Condvar,
    /// Workers started (contiguous tids `1..=workers`).
    workers: AtomicUsize,
}

fn lock<T>(m: &Mutex<T>) -> std::sync::MutexGuard<'_, T> {
    m.lock().unwrap_or_else(|e| e.into_inner())
}

impl Pool {
    fn worker_loop(&self, tid: usize) {
        let mut seen = 0u64;
        loop {
            let job = {
                let mut st = lock(&self.state);
                while st.generation == seen {
                    st = self.start.wait(st).unwrap_or_else(|e| e.into_inner());
                }
                seen = st.generation;
                st.job
            };
            let Some(job) = job.filter(|j| tid < j.threads) else {
                continue;
            };
            // SAFETY: `run` keeps the closure alive until this worker reports back below.
            let work = unsafe { &*job.work };
            let ok = catch_unwind(AssertUnwindSafe(|| work(tid))).is_ok();
            let mut st = lock(&self.state);
            st.panicked |= !ok;
            st.remaining -= 1;
            if st.remaining == 0 {
                self.done.notify_all();
            }
        }
    }
}

/// The pool with `threads - 1` workers, started on first use.
fn pool(threads: usize) -> &'static Pool {
    static POOL: OnceLock<&'static Pool> = OnceLock::new();
    POOL.get_or_init(|| {
        let pool: &'static Pool = Box::leak(Box::new(Pool {
            dispatch: Mutex::new(()),
            state: Mutex::new(State {
                job: None,
                generation: 0,
                remaining: 0,
                panicked: false,
            }),
            start: Condvar::new(),
            done: Condvar::new(),
            workers: AtomicUsize::new(0),
        }));
        for tid in 1..threads {
            let spawned = std::thread::Builder::new()
                .name(format!("parl-ops-{tid}"))
                .spawn(move || pool.worker_loop(tid));
            if spawned.is_err() {
                // Fewer workers than asked: `run` uses scoped threads for larger jobs.
                break;
            }
            pool.workers.fetch_add(1, Ordering::Release);
        }
        pool
    })
}

/// Runs `work(tid)` for `tid` in `0..threads`, `tid` 0 on the calling thread; returns when
/// all are done. `max_threads` sizes the pool on first use.
pub fn run(threads: usize, max_threads: usize, work: &(dyn Fn(usize) + Sync)) {
    if threads < 2 {
        work(0);
        return;
    }
    let pool = pool(max_threads);
    let guard = match pool.dispatch.try_lock() {
        Ok(g) => Some(g),
        Err(TryLockError::Poisoned(e)) => Some(e.into_inner()),
        Err(TryLockError::WouldBlock) => None,
    };
    let (Some(_guard), true) = (guard, threads <= pool.workers.load(Ordering::Acquire) + 1) else {
        return run_scoped(threads, work);
    };
    // SAFETY: only the lifetime is erased; `work` outlives the job (we wait below).
    let erased: *const (dyn Fn(usize) + Sync + 'static) = unsafe { std::mem::transmute(work) };
    {
        let mut st = lock(&pool.state);
        st.job = Some(Job {
            work: erased,
            threads,
        });
        st.generation += 1;
        st.remaining = threads - 1;
        st.panicked = false;
        pool.start.notify_all();
    }
    let mine = catch_unwind(AssertUnwindSafe(|| work(0)));
    let panicked = {
        let mut st = lock(&pool.state);
        while st.remaining > 0 {
            st = pool.done.wait(st).unwrap_or_else(|e| e.into_inner());
        }
        st.job = None;
        st.panicked
    };
    if let Err(p) = mine {
        std::panic::resume_unwind(p);
    }
    if panicked {
        panic!("a parl-ops worker panicked");
    }
}

/// `work(tid)` on the caller plus scoped helper threads (the busy-pool fallback).
fn run_scoped(threads: usize, work: &(dyn Fn(usize) + Sync)) {
    std::thread::scope(|s| {
        for tid in 1..threads {
            s.spawn(move || work(tid));
        }
        work(0);
    });
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::sync::atomic::AtomicU64;

    /// Sums `1 << tid` over the tids `run` hands out.
    fn tids(threads: usize) -> u64 {
        let seen = AtomicU64::new(0);
        run(threads, 3, &|tid| {
            seen.fetch_add(1 << tid, Ordering::Relaxed);
        });
        seen.into_inner()
    }

    #[test]
    fn every_tid_runs_once_with_nesting_and_concurrent_callers() {
        assert_eq!(tids(1), 1);
        assert_eq!(tids(3), 0b111);
        // Nested: the inner call finds the pool busy and uses scoped threads.
        let inner = AtomicU64::new(0);
        run(2, 3, &|_| {
            inner.fetch_add(tids(2), Ordering::Relaxed);
        });
        assert_eq!(inner.into_inner(), 2 * 0b11);
        // Concurrent callers: one gets the pool, the others fall back; all complete.
        std::thread::scope(|s| {
            let hs: Vec<_> = (0..4)
                .map(|_| s.spawn(|| (0..50).map(|_| tids(3)).sum::<u64>()))
                .collect();
            for h in hs {
                assert_eq!(h.join().expect("caller"), 50 * 0b111);
            }
        });
    }

    #[test]
    fn a_panicking_job_reaches_the_caller_and_the_pool_keeps_working() {
        let r = std::panic::catch_unwind(|| {
            run(2, 3, &|tid| {
                if tid == 1 {
                    panic!("worker job fails");
                }
            })
        });
        assert!(r.is_err());
        assert_eq!(tids(2), 0b11);
    }
}
