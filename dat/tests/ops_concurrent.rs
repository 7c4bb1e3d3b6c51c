//! The fast ops give the same numbers whether one training runs or several run side by side
//! in one process (the demo trains three robots at once): no state shared between callers
//! (the matrix-product engine's thread count, the worker pool) may change a result.

mod ops_common;

use candle_core::Tensor;
use ops_common::{randn, rng, run_with_grads};
use parl_dat::ops::{self, ConvParams};

/// A few convolution forward and backward passes of the shapes a policy and a generator
/// train with: batch 1 (one product over every thread) and batch 8 (products split over
/// the batch, one thread each); returns every output and gradient.
fn workload(seed: u64) -> Vec<Vec<f32>> {
    let mut r = rng(seed);
    let mut results = Vec::new();
    for &(b, c_in, c_out, h, w, stride) in &[
        (1, 16, 32, 32, 64, 1),
        (8, 16, 32, 16, 32, 1),
        (1, 24, 36, 31, 64, 2),
        (8, 3, 24, 32, 64, 2),
    ] {
        let x = randn(&mut r, &[b, c_in, h, w]);
        let wt = randn(&mut r, &[c_out, c_in, 3, 3]);
        let bias = randn(&mut r, &[c_out]);
        let (y, grads) = run_with_grads(&[(&x, true), (&wt, true), (&bias, true)], seed, |a| {
            ops::conv2d(&a[0], &a[1], Some(&a[2]), ConvParams::new(stride, 1))
        });
        results.push(flat(&y));
        results.extend(grads.iter().flatten().map(flat));
    }
    results
}

fn flat(t: &Tensor) -> Vec<f32> {
    t.flatten_all().and_then(|t| t.to_vec1()).expect("vec")
}

#[test]
fn side_by_side_trainings_compute_what_each_computes_alone() {
    let seeds = [11u64, 12, 13];
    let alone: Vec<_> = seeds.iter().map(|&s| workload(s)).collect();
    for round in 0..3 {
        let together: Vec<_> = std::thread::scope(|s| {
            let handles: Vec<_> = seeds
                .iter()
                .map(|&seed| s.spawn(move || workload(seed)))
                .collect();
            handles
                .into_iter()
                .map(|h| h.join().expect("thread"))
                .collect()
        });
        for (i, (a, t)) in alone.iter().zip(&together).enumerate() {
            for (j, (x, y)) in a.iter().zip(t).enumerate() {
                let differ = x
                    .iter()
                    .zip(y)
                    .filter(|(p, q)| p.to_bits() != q.to_bits())
                    .count();
                assert_eq!(
                    differ,
                    0,
                    "round {round}, training {i}, tensor {j}: {differ} of {} values differ",
                    x.len()
                );
            }
        }
    }
}
