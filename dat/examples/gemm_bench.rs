//! Measures the GEMM engines on this machine for sgemm peak and for the matrix shapes of
//! the benchmark networks' convolutions (see docs/perf-ops.md).
//!
//! cargo run --release -p parl-dat --example gemm_bench

use std::time::Instant;

use parl_dat::ops::fast::gemm::{GemmEngine, Operand, openblas_available, sgemm_with};

fn median(mut v: Vec<f64>) -> f64 {
    v.sort_by(|a, b| a.total_cmp(b));
    v[v.len() / 2]
}

/// GFLOP/s of `c = a·b` (median of 5 timings, each at least ~0.2 s).
fn measure(e: GemmEngine, threads: usize, m: usize, n: usize, k: usize, ta: bool, tb: bool) -> f64 {
    let a: Vec<f32> = (0..m * k).map(|i| (i % 17) as f32 * 0.01).collect();
    let b: Vec<f32> = (0..k * n).map(|i| (i % 13) as f32 * 0.01).collect();
    let mut c = vec![0f32; m * n];
    let flops = 2.0 * (m * n * k) as f64;
    let run = |c: &mut [f32]| {
        sgemm_with(
            e,
            threads,
            m,
            n,
            k,
            Operand {
                data: &a,
                trans: ta,
            },
            Operand {
                data: &b,
                trans: tb,
            },
            c,
            false,
        )
    };
    run(&mut c);
    let t = Instant::now();
    run(&mut c);
    let once = t.elapsed().as_secs_f64().max(1e-6);
    let reps = ((0.2 / once) as usize).clamp(1, 10_000);
    let rates = (0..5)
        .map(|_| {
            let t = Instant::now();
            for _ in 0..reps {
                run(&mut c);
            }
            flops * reps as f64 / t.elapsed().as_secs_f64() / 1e9
        })
        .collect();
    median(rates)
}

fn main() {
    let mut engines = vec![GemmEngine::GemmCrate];
    if openblas_available() {
        engines.push(GemmEngine::OpenBlas);
    } else {
        eprintln!("OpenBLAS not found (apt-get install libopenblas-dev); measuring gemm only");
    }
    // (label, m, n, k, a transposed, b transposed): conv forward W·col, input grad Wᵀ·dY,
    // weight grad dY·colᵀ, per batch element.
    let shapes: &[(&str, usize, usize, usize, bool, bool)] = &[
        ("sgemm 2048^3", 2048, 2048, 2048, false, false),
        ("sgemm 4096^3", 4096, 4096, 4096, false, false),
        ("gen c7 12->32 fwd", 32, 8192, 588, false, false),
        ("gen down1 fwd", 64, 2048, 288, false, false),
        ("gen res 128 fwd", 128, 512, 1152, false, false),
        ("gen res 128 dX (W^T dY)", 1152, 512, 128, true, false),
        ("gen res 128 dW (dY col^T)", 128, 1152, 512, false, true),
        ("gen c7 32->3 fwd", 3, 8192, 1568, false, false),
        ("gen c7 32->3 dX flip", 32, 8192, 147, false, false),
        ("gen c7 32->3 dW flip", 32, 147, 8192, false, true),
        ("pilot c1 fwd", 24, 1860, 75, false, false),
        ("pilot c2 fwd", 36, 377, 600, false, false),
        ("patchgan last 512->1 fwd", 1, 153, 8192, false, false),
    ];
    println!("| shape (m×n×k) | engine | 1 thread GFLOP/s | 2 threads GFLOP/s |");
    println!("|---|---|---|---|");
    for &(label, m, n, k, ta, tb) in shapes {
        for &e in &engines {
            let r1 = measure(e, 1, m, n, k, ta, tb);
            let r2 = measure(e, 2, m, n, k, ta, tb);
            println!("| {label} ({m}×{n}×{k}) | {e:?} | {r1:.1} | {r2:.1} |");
        }
    }
}
