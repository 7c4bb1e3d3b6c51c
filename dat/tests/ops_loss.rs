//! The fused L1 distance (`ops::mean_abs_diff`) against Candle's `sub → abs → mean_all`:
//! value and both gradients over seeded random shapes (odd sizes, sizes that split over the
//! pool with a tail), finite differences, and its errors.

mod ops_common;

use candle_core::{Device, Tensor, Var};
use ops_common::{randn, rel_err, rng};
use parl_dat::ops::{self, Backend, fast};
use rand::Rng;

const TOL: f32 = 1e-4;

/// Value and gradients (with respect to `a` and `b`) of `w · loss(a, b)`.
fn value_and_grads(
    a: &Tensor,
    b: &Tensor,
    w: f64,
    loss: impl Fn(&Tensor, &Tensor) -> candle_core::Result<Tensor>,
) -> (f32, Tensor, Tensor) {
    let (va, vb) = (
        Var::from_tensor(a).expect("a"),
        Var::from_tensor(b).expect("b"),
    );
    let l = (loss(va.as_tensor(), vb.as_tensor()).expect("loss") * w).expect("scaled");
    let grads = l.backward().expect("backward");
    let ga = grads.get(va.as_tensor()).expect("grad a").clone();
    let gb = grads.get(vb.as_tensor()).expect("grad b").clone();
    (l.to_scalar::<f32>().expect("scalar"), ga, gb)
}

fn candle_l1(a: &Tensor, b: &Tensor) -> candle_core::Result<Tensor> {
    (a - b)?.abs()?.mean_all()
}

#[test]
fn mean_abs_diff_matches_candle_over_random_shapes() {
    let mut r = rng(31);
    let mut shapes: Vec<Vec<usize>> = (0..30)
        .map(|_| {
            vec![
                r.random_range(1..=4),
                r.random_range(1..=7),
                r.random_range(1..=13),
                r.random_range(1..=13),
            ]
        })
        .collect();
    // Several pool chunks plus a tail, a single element, and a 2-D shape.
    shapes.extend([vec![3, 5, 67, 131], vec![1], vec![7, 9]]);
    for (i, dims) in shapes.iter().enumerate() {
        let a = randn(&mut r, dims);
        let b = randn(&mut r, dims);
        let w = 0.5 + i as f64 * 0.25;
        let (lf, gaf, gbf) = value_and_grads(&a, &b, w, fast::mean_abs_diff);
        let (lr, gar, gbr) = value_and_grads(&a, &b, w, candle_l1);
        assert!(
            (lf - lr).abs() <= TOL * lr.abs().max(1e-3),
            "{dims:?}: loss {lf} vs {lr}"
        );
        let e = rel_err(&gaf, &gar);
        assert!(e < TOL, "{dims:?}: gradient of a, rel err {e}");
        let e = rel_err(&gbf, &gbr);
        assert!(e < TOL, "{dims:?}: gradient of b, rel err {e}");
    }
}

/// `b` detached (the real features in Pix2PixHD): only `a` gets a gradient, and it is the same.
#[test]
fn mean_abs_diff_with_a_detached_target_differentiates_only_the_tracked_side() {
    let mut r = rng(32);
    let a = randn(&mut r, &[2, 3, 5, 7]);
    let b = randn(&mut r, &[2, 3, 5, 7]);
    let va = Var::from_tensor(&a).expect("a");
    let grads = fast::mean_abs_diff(va.as_tensor(), &b)
        .and_then(|l| l.backward())
        .expect("backward");
    let g = grads.get(va.as_tensor()).expect("grad").clone();
    let (_, want, _) = value_and_grads(&a, &b, 1., candle_l1);
    assert!(rel_err(&g, &want) < TOL);
    assert!(grads.get(&b).is_none());
}

#[test]
fn mean_abs_diff_gradient_matches_finite_differences() {
    let mut r = rng(33);
    let dims = [2, 3, 5, 9];
    let a = randn(&mut r, &dims);
    let b = randn(&mut r, &dims);
    let (_, ga, gb) = value_and_grads(&a, &b, 1., fast::mean_abs_diff);
    let (ga, gb) = (
        ga.flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("ga"),
        gb.flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("gb"),
    );
    let av = a.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("a");
    let bv = b.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("b");
    let loss = |x: &[f32], y: &[f32]| -> f64 {
        let t = |v: &[f32]| Tensor::from_vec(v.to_vec(), &dims, &Device::Cpu).expect("t");
        fast::mean_abs_diff(&t(x), &t(y))
            .and_then(|l| l.to_scalar::<f32>())
            .expect("loss") as f64
    };
    // A step well below the smallest |a − b| at the probed coordinates keeps |·| smooth.
    let h = 1e-3f32;
    let scale = 1. / av.len() as f32;
    for i in (0..av.len()).step_by(17) {
        if (av[i] - bv[i]).abs() < 4. * h {
            continue;
        }
        for (grad, on_a) in [(ga[i], true), (gb[i], false)] {
            let (mut p, mut m) = if on_a {
                (av.clone(), av.clone())
            } else {
                (bv.clone(), bv.clone())
            };
            p[i] += h;
            m[i] -= h;
            let fd = if on_a {
                (loss(&p, &bv) - loss(&m, &bv)) / (2. * h as f64)
            } else {
                (loss(&av, &p) - loss(&av, &m)) / (2. * h as f64)
            } as f32;
            assert!(
                (fd - grad).abs() < 2e-2 * scale,
                "idx {i} ({}): finite difference {fd} vs gradient {grad}",
                if on_a { "a" } else { "b" }
            );
        }
    }
}

#[test]
fn mean_abs_diff_is_zero_with_zero_gradient_where_inputs_agree() {
    let a = randn(&mut rng(34), &[1, 2, 3, 4]);
    let (l, ga, gb) = value_and_grads(&a, &a, 1., fast::mean_abs_diff);
    assert_eq!(l, 0.);
    for g in [ga, gb] {
        let g = g.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("g");
        assert!(g.iter().all(|v| *v == 0.), "{g:?}");
    }
}

#[test]
fn mean_abs_diff_rejects_mismatched_or_empty_inputs() {
    let mut r = rng(35);
    let a = randn(&mut r, &[2, 3]);
    let b = randn(&mut r, &[3, 2]);
    assert!(ops::mean_abs_diff(&a, &b).is_err());
    assert!(fast::mean_abs_diff(&a, &b).is_err());
    let empty = Tensor::zeros((0, 3), candle_core::DType::F32, &Device::Cpu).expect("empty");
    assert!(fast::mean_abs_diff(&empty, &empty).is_err());
}

/// The dispatching `ops::mean_abs_diff` gives the same loss with either backend.
#[test]
fn mean_abs_diff_agrees_across_backends() {
    let mut r = rng(36);
    let a = randn(&mut r, &[2, 4, 6, 5]);
    let b = randn(&mut r, &[2, 4, 6, 5]);
    let fast_l = ops::mean_abs_diff(&a, &b)
        .and_then(|t| t.to_scalar::<f32>())
        .expect("fast");
    let prev = ops::backend();
    ops::set_backend(Backend::Candle);
    let candle_l = ops::mean_abs_diff(&a, &b).and_then(|t| t.to_scalar::<f32>());
    ops::set_backend(prev);
    let candle_l = candle_l.expect("candle");
    assert!(
        (fast_l - candle_l).abs() <= TOL * candle_l.abs(),
        "{fast_l} vs {candle_l}"
    );
}
