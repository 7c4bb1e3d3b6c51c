//! Single-precision matrix products for the fast CPU ops.
//!
//! Two engines, chosen by measurement (`docs/perf-ops.md`): the pure-Rust `gemm` crate that
//! Candle itself uses (always available), and OpenBLAS, loaded at run time with `dlopen` when
//! `libopenblas.so.0` is installed (Debian: `libopenblas-dev`), so a fresh machine without it
//! still builds and runs. `PARL_GEMM=gemm|openblas` forces one; the default is OpenBLAS when
//! it loads, else `gemm`.

use std::ffi::{CStr, c_char, c_int, c_void};
use std::sync::OnceLock;
use std::sync::atomic::{AtomicUsize, Ordering};

/// Which library computes the products.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GemmEngine {
    /// The `gemm` crate (pure Rust, what Candle's matmul uses).
    GemmCrate,
    /// OpenBLAS through its CBLAS interface, loaded at run time.
    OpenBlas,
}

/// A row-major matrix operand: `rows × cols` after the optional transposition of a
/// contiguous buffer (when `trans`, the buffer holds the `cols × rows` matrix).
#[derive(Debug, Clone, Copy)]
pub struct Operand<'a> {
    pub data: &'a [f32],
    pub trans: bool,
}

impl<'a> Operand<'a> {
    pub fn plain(data: &'a [f32]) -> Self {
        Self { data, trans: false }
    }
    pub fn transposed(data: &'a [f32]) -> Self {
        Self { data, trans: true }
    }
}

static THREADS: AtomicUsize = AtomicUsize::new(1);

/// Threads one product may use. The conv ops parallelise over the batch and call the GEMM
/// single-threaded; a product outside a parallel region may use more.
pub fn set_threads(n: usize) {
    THREADS.store(n.max(1), Ordering::Relaxed);
}

pub fn threads() -> usize {
    THREADS.load(Ordering::Relaxed)
}

type CblasSgemm = unsafe extern "C" fn(
    c_int,
    c_int,
    c_int,
    c_int,
    c_int,
    c_int,
    f32,
    *const f32,
    c_int,
    *const f32,
    c_int,
    f32,
    *mut f32,
    c_int,
);
type SetThreads = unsafe extern "C" fn(c_int);

#[derive(Debug)]
struct OpenBlas {
    sgemm: CblasSgemm,
}

unsafe extern "C" {
    fn dlopen(filename: *const c_char, flag: c_int) -> *mut c_void;
    fn dlsym(handle: *mut c_void, symbol: *const c_char) -> *mut c_void;
}

const RTLD_NOW: c_int = 2;

fn load_openblas() -> Option<OpenBlas> {
    let names: [&CStr; 2] = [c"libopenblas.so.0", c"libopenblas.so"];
    let handle = names
        .iter()
        // SAFETY: dlopen with a valid NUL-terminated name; a null result is handled.
        .map(|n| unsafe { dlopen(n.as_ptr(), RTLD_NOW) })
        .find(|h| !h.is_null())?;
    // SAFETY: the handle is valid; symbols are checked for null before use and have the
    // CBLAS / OpenBLAS C signatures declared above.
    unsafe {
        let sgemm = dlsym(handle, c"cblas_sgemm".as_ptr());
        if sgemm.is_null() {
            return None;
        }
        // Single-threaded for good (see `BlasProduct::run`); the parallelism is ours.
        let st = dlsym(handle, c"openblas_set_num_threads".as_ptr());
        if !st.is_null() {
            std::mem::transmute::<*mut c_void, SetThreads>(st)(1);
        }
        Some(OpenBlas {
            sgemm: std::mem::transmute::<*mut c_void, CblasSgemm>(sgemm),
        })
    }
}

fn openblas() -> Option<&'static OpenBlas> {
    static LIB: OnceLock<Option<OpenBlas>> = OnceLock::new();
    LIB.get_or_init(load_openblas).as_ref()
}

/// One OpenBLAS product, `c = a·b` (`beta` 1: `c += a·b`), all row-major with leading
/// dimensions; a transposed operand's buffer holds the transposed matrix.
struct BlasProduct {
    m: usize,
    n: usize,
    k: usize,
    a: *const f32,
    lda: usize,
    a_trans: bool,
    b: *const f32,
    ldb: usize,
    b_trans: bool,
    beta: f32,
    c: *mut f32,
    ldc: usize,
}

// SAFETY: the pointers are only read (a, b) or written in disjoint blocks (c, one block
// per thread, see `BlasProduct::run`) while the caller's borrows are alive.
unsafe impl Sync for BlasProduct {}

/// Rows or columns of `c` one thread's block starts at (kept a multiple of this, the width
/// of OpenBLAS's micro-kernels, so no block computes a ragged edge it would not have had).
const BLOCK_ALIGN: usize = 16;
/// Products smaller than this (m·n·k) run on one thread: splitting costs more than it gains.
const SPLIT_MIN_WORK: usize = 1 << 16;

impl BlasProduct {
    /// Runs the product on `threads` threads.
    ///
    /// OpenBLAS itself always runs single-threaded (set once at load): its thread count is
    /// process-wide state, so with several trainings in one process (the demo trains three
    /// robots at once) a count set for one product applied to another's, and its threaded
    /// products round differently from its single-threaded ones, which made runs differ.
    /// Here the product is split into blocks of `c`'s rows or columns, one per thread, each
    /// a single-threaded OpenBLAS call, so a product's result depends only on its operands
    /// and `threads`, never on what other threads of the process are doing. (A different
    /// `threads` may still round differently: OpenBLAS picks its kernels by block shape.)
    ///
    /// # Safety
    /// The pointers and leading dimensions describe in-bounds row-major operands, and `c`
    /// is not read or written by anyone else during the call.
    unsafe fn run(&self, lib: &OpenBlas, threads: usize) {
        let split_rows = self.m >= self.n;
        let len = if split_rows { self.m } else { self.n };
        let parts = if self.m * self.n * self.k < SPLIT_MIN_WORK {
            1
        } else {
            threads.min(len / BLOCK_ALIGN).max(1)
        };
        if parts < 2 {
            // SAFETY: the caller's contract.
            return unsafe { self.block(lib, 0, self.m, 0, self.n) };
        }
        let per = len.div_ceil(parts).div_ceil(BLOCK_ALIGN) * BLOCK_ALIGN;
        let work = |tid: usize| {
            let (lo, hi) = ((tid * per).min(len), ((tid + 1) * per).min(len));
            if lo == hi {
                return;
            }
            // SAFETY: blocks of distinct tids cover disjoint rows (or columns) of `c`.
            unsafe {
                if split_rows {
                    self.block(lib, lo, hi, 0, self.n)
                } else {
                    self.block(lib, 0, self.m, lo, hi)
                }
            }
        };
        super::workers::run(parts, super::storage::pool_threads(), &work);
    }

    /// Rows `r0..r1`, columns `c0..c1` of `c`, on the calling thread.
    ///
    /// # Safety
    /// As [`BlasProduct::run`], and no other thread touches this block of `c`.
    unsafe fn block(&self, lib: &OpenBlas, r0: usize, r1: usize, c0: usize, c1: usize) {
        const ROW_MAJOR: c_int = 101;
        const NO_TRANS: c_int = 111;
        const TRANS: c_int = 112;
        let a_off = if self.a_trans { r0 } else { r0 * self.lda };
        let b_off = if self.b_trans { c0 * self.ldb } else { c0 };
        // SAFETY: offsets stay inside the operands the caller described.
        unsafe {
            (lib.sgemm)(
                ROW_MAJOR,
                if self.a_trans { TRANS } else { NO_TRANS },
                if self.b_trans { TRANS } else { NO_TRANS },
                (r1 - r0) as c_int,
                (c1 - c0) as c_int,
                self.k as c_int,
                1.0,
                self.a.add(a_off),
                self.lda as c_int,
                self.b.add(b_off),
                self.ldb as c_int,
                self.beta,
                self.c.add(r0 * self.ldc + c0),
                self.ldc as c_int,
            )
        }
    }
}

/// Whether OpenBLAS could be loaded on this machine.
pub fn openblas_available() -> bool {
    openblas().is_some()
}

static ENGINE: OnceLock<std::sync::RwLock<GemmEngine>> = OnceLock::new();

fn engine_cell() -> &'static std::sync::RwLock<GemmEngine> {
    ENGINE.get_or_init(|| {
        let wanted = std::env::var("PARL_GEMM").unwrap_or_default();
        let e = match wanted.as_str() {
            "gemm" => GemmEngine::GemmCrate,
            _ if openblas_available() => GemmEngine::OpenBlas,
            _ => GemmEngine::GemmCrate,
        };
        std::sync::RwLock::new(e)
    })
}

/// The engine in use.
pub fn engine() -> GemmEngine {
    *engine_cell().read().unwrap_or_else(|e| e.into_inner())
}

/// Selects the engine; returns false (and keeps the current one) if OpenBLAS is asked for
/// but not installed.
pub fn set_engine(e: GemmEngine) -> bool {
    if e == GemmEngine::OpenBlas && !openblas_available() {
        return false;
    }
    *engine_cell().write().unwrap_or_else(|e| e.into_inner()) = e;
    true
}

/// `c (m×n) = a (m×k) · b (k×n)`, or `c += a · b` when `accumulate`; all row-major and
/// contiguous (see [`Operand`] for transposed operands).
pub fn sgemm(
    m: usize,
    n: usize,
    k: usize,
    a: Operand<'_>,
    b: Operand<'_>,
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(a.data.len() >= m * k && b.data.len() >= k * n && c.len() >= m * n);
    if m == 0 || n == 0 {
        return;
    }
    if k == 0 {
        if !accumulate {
            c[..m * n].fill(0.);
        }
        return;
    }
    sgemm_with(engine(), threads(), m, n, k, a, b, c, accumulate)
}

/// [`sgemm`] with an explicit engine and thread count (for the GEMM benchmark).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_with(
    engine: GemmEngine,
    threads: usize,
    m: usize,
    n: usize,
    k: usize,
    a: Operand<'_>,
    b: Operand<'_>,
    c: &mut [f32],
    accumulate: bool,
) {
    assert!(a.data.len() >= m * k && b.data.len() >= k * n && c.len() >= m * n);
    match (engine, openblas()) {
        (GemmEngine::OpenBlas, Some(lib)) => {
            let product = BlasProduct {
                m,
                n,
                k,
                a: a.data.as_ptr(),
                lda: if a.trans { m } else { k },
                a_trans: a.trans,
                b: b.data.as_ptr(),
                ldb: if b.trans { k } else { n },
                b_trans: b.trans,
                beta: if accumulate { 1.0 } else { 0.0 },
                c: c.as_mut_ptr(),
                ldc: n,
            };
            // SAFETY: buffer sizes checked above; leading dimensions match the contiguous
            // row-major layouts; `c` is borrowed mutably for the call.
            unsafe { product.run(lib, threads) }
        }
        _ => {
            // Strides (column stride, row stride) of each row-major operand.
            let (a_cs, a_rs) = if a.trans { (m, 1) } else { (1, k) };
            let (b_cs, b_rs) = if b.trans { (k, 1) } else { (1, n) };
            let par = if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            };
            // SAFETY: buffer sizes checked above; strides describe in-bounds layouts.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    1,
                    n as isize,
                    accumulate,
                    a.data.as_ptr(),
                    a_cs as isize,
                    a_rs as isize,
                    b.data.as_ptr(),
                    b_cs as isize,
                    b_rs as isize,
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                );
            }
        }
    }
}

/// `c (m×n) (+)= a (m×k, contiguous) · b (k×n)` where row `r` of `b` starts at `b[r·ldb]`
/// (a strided view into a larger buffer; `b` must hold `(k−1)·ldb + n` elements).
#[allow(clippy::too_many_arguments)]
pub fn sgemm_ld(
    engine: GemmEngine,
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
    sgemm_ld_t(engine, threads, m, n, k, a, b, false, ldb, c, accumulate)
}

/// [`sgemm_ld`], or with `b_trans` the product with `bᵀ`, where `b` is `n × k` and its row
/// `j` starts at `b[j·ldb]`.
#[allow(clippy::too_many_arguments)]
pub fn sgemm_ld_t(
    engine: GemmEngine,
    threads: usize,
    m: usize,
    n: usize,
    k: usize,
    a: &[f32],
    b: &[f32],
    b_trans: bool,
    ldb: usize,
    c: &mut [f32],
    accumulate: bool,
) {
    let (rows, cols) = if b_trans { (n, k) } else { (k, n) };
    assert!(a.len() >= m * k && c.len() >= m * n && ldb >= cols);
    assert!(rows == 0 || b.len() >= (rows - 1) * ldb + cols);
    if m == 0 || n == 0 || k == 0 {
        if !accumulate {
            c[..m * n].fill(0.);
        }
        return;
    }
    match (engine, openblas()) {
        (GemmEngine::OpenBlas, Some(lib)) => {
            let product = BlasProduct {
                m,
                n,
                k,
                a: a.as_ptr(),
                lda: k,
                a_trans: false,
                b: b.as_ptr(),
                ldb,
                b_trans,
                beta: if accumulate { 1.0 } else { 0.0 },
                c: c.as_mut_ptr(),
                ldc: n,
            };
            // SAFETY: sizes checked above; row-major with leading dimensions k, ldb, n; `c`
            // is borrowed mutably for the call.
            unsafe { product.run(lib, threads) }
        }
        _ => {
            let par = if threads > 1 {
                gemm::Parallelism::Rayon(threads)
            } else {
                gemm::Parallelism::None
            };
            // SAFETY: sizes checked above; strides describe in-bounds layouts.
            unsafe {
                gemm::gemm(
                    m,
                    n,
                    k,
                    c.as_mut_ptr(),
                    1,
                    n as isize,
                    accumulate,
                    a.as_ptr(),
                    1,
                    k as isize,
                    b.as_ptr(),
                    if b_trans { ldb as isize } else { 1 },
                    if b_trans { 1 } else { ldb as isize },
                    1.0,
                    1.0,
                    false,
                    false,
                    false,
                    par,
                );
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn naive(m: usize, n: usize, k: usize, a: Operand, b: Operand) -> Vec<f32> {
        let at = |i: usize, p: usize| {
            if a.trans {
                a.data[p * m + i]
            } else {
                a.data[i * k + p]
            }
        };
        let bt = |p: usize, j: usize| {
            if b.trans {
                b.data[j * k + p]
            } else {
                b.data[p * n + j]
            }
        };
        let mut c = vec![0f32; m * n];
        for i in 0..m {
            for j in 0..n {
                c[i * n + j] = (0..k).map(|p| at(i, p) * bt(p, j)).sum();
            }
        }
        c
    }

    #[test]
    fn both_engines_match_naive_product_for_all_transpositions() {
        let (m, n, k) = (7, 13, 5);
        let a: Vec<f32> = (0..m * k).map(|i| (i as f32 * 0.37).sin()).collect();
        let b: Vec<f32> = (0..k * n).map(|i| (i as f32 * 0.11).cos()).collect();
        let mut engines = vec![GemmEngine::GemmCrate];
        if openblas_available() {
            engines.push(GemmEngine::OpenBlas);
        }
        for e in engines {
            for (ta, tb) in [(false, false), (true, false), (false, true), (true, true)] {
                let ao = Operand {
                    data: &a,
                    trans: ta,
                };
                let bo = Operand {
                    data: &b,
                    trans: tb,
                };
                let want = naive(m, n, k, ao, bo);
                let mut c = vec![1f32; m * n];
                sgemm_with(e, 1, m, n, k, ao, bo, &mut c, true);
                for (x, y) in c.iter().zip(&want) {
                    assert!((x - 1.0 - y).abs() < 1e-5, "{e:?} {ta} {tb}");
                }
                sgemm_with(e, 2, m, n, k, ao, bo, &mut c, false);
                for (x, y) in c.iter().zip(&want) {
                    assert!((x - y).abs() < 1e-5, "{e:?} {ta} {tb}");
                }
            }
        }
    }
}
