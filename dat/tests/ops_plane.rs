//! Fast instance norm, reflection padding and average pooling against Candle's compositions
//! (forward and gradient) over seeded random shapes, finite-difference checks, and the
//! Candle pitfalls these ops exist to avoid.

mod ops_common;

use candle_core::{Device, Tensor, Var};
use ops_common::{randn, rel_err, rng, run_with_grads};
use parl_dat::ops::{fast, reference};
use rand::Rng;

const TOL: f32 = 1e-4;

type UnaryFn = Box<dyn Fn(&Tensor) -> candle_core::Result<Tensor>>;

fn compare(x: &Tensor, seed: u64, fast_f: UnaryFn, ref_f: UnaryFn, what: &str) {
    let (yf, gf) = run_with_grads(&[(x, true)], seed, |a| fast_f(&a[0]));
    let (yr, gr) = run_with_grads(&[(x, true)], seed, |a| ref_f(&a[0]));
    let e = rel_err(&yf, &yr);
    assert!(e < TOL, "{what} {:?}: forward rel err {e}", x.dims());
    let e = rel_err(gf[0].as_ref().expect("g"), gr[0].as_ref().expect("g"));
    assert!(e < TOL, "{what} {:?}: gradient rel err {e}", x.dims());
}

fn random_dims(r: &mut rand_chacha::ChaCha8Rng, min_side: usize) -> [usize; 4] {
    [
        r.random_range(1..=4),
        r.random_range(1..=5),
        r.random_range(min_side..=min_side + 11),
        r.random_range(min_side..=min_side + 11),
    ]
}

#[test]
fn instance_norm_matches_candle_over_random_shapes() {
    let mut r = rng(20);
    for i in 0..40 {
        // Planes of 1 or 2 cells normalise to constants (gradient ≈ 0, pure rounding).
        let dims = random_dims(&mut r, 2);
        // An offset and scale per call so normalisation does real work.
        let x = (randn(&mut r, &dims) * 3.0)
            .and_then(|t| t + 0.7)
            .expect("x");
        compare(
            &x,
            i,
            Box::new(|t| fast::instance_norm(t, 1e-5)),
            Box::new(|t| reference::instance_norm(t, 1e-5)),
            "instance norm",
        );
    }
}

#[test]
fn fused_instance_norm_activation_matches_candle_over_random_shapes() {
    let mut r = rng(24);
    for i in 0..40 {
        let dims = random_dims(&mut r, 2);
        let x = (randn(&mut r, &dims) * 2.0)
            .and_then(|t| t - 0.3)
            .expect("x");
        let slope = [None, Some(0.2), Some(0.0)][i as usize % 3];
        compare(
            &x,
            i,
            Box::new(move |t| fast::instance_norm_act(t, 1e-5, slope)),
            Box::new(move |t| {
                let y = reference::instance_norm(t, 1e-5)?;
                match slope {
                    None => y.relu(),
                    Some(s) => candle_nn::ops::leaky_relu(&y, s),
                }
            }),
            &format!("instance norm + activation {slope:?}"),
        );
    }
}

#[test]
fn fused_instance_norm_activation_rejects_negative_slopes() {
    let x = randn(&mut rng(25), &[1, 2, 3, 3]);
    let err = parl_dat::ops::instance_norm_act(&x, 1e-5, Some(-0.1)).expect_err("slope");
    assert!(err.to_string().contains("slope"), "{err}");
}

#[test]
fn reflection_pad_matches_candle_over_random_shapes() {
    let mut r = rng(21);
    for i in 0..40 {
        let pad = r.random_range(1..=3);
        let dims = random_dims(&mut r, pad + 1);
        let x = randn(&mut r, &dims);
        compare(
            &x,
            100 + i,
            Box::new(move |t| fast::reflection_pad2d(t, pad)),
            Box::new(move |t| reference::reflection_pad2d(t, pad)),
            "reflection pad",
        );
    }
}

#[test]
fn avg_pool_matches_candle_over_random_shapes() {
    let mut r = rng(22);
    for i in 0..80 {
        let k = r.random_range(1..=4);
        let stride = r.random_range(1..=3);
        let pad = r.random_range(0..=k / 2);
        let dims = random_dims(&mut r, k);
        // The reference pools with a conv2d, whose Candle backward derives the width's
        // output padding from the height: keep to shapes where the two agree.
        if (dims[2] + 2 * pad - k) % stride != (dims[3] + 2 * pad - k) % stride {
            continue;
        }
        let x = randn(&mut r, &dims);
        compare(
            &x,
            200 + i,
            Box::new(move |t| fast::avg_pool2d(t, k, stride, pad)),
            Box::new(move |t| reference::avg_pool2d(t, k, stride, pad)),
            &format!("avg pool k{k} s{stride} p{pad}"),
        );
    }
}

/// Central differences of `Σ f(x)·r` at a few random coordinates against the gradient.
fn finite_difference(
    f: impl Fn(&Tensor) -> candle_core::Result<Tensor>,
    x: &Tensor,
    h: f32,
    tol: f32,
) {
    let (y, g) = run_with_grads(&[(x, true)], 5, |a| f(&a[0]));
    let probe = randn(&mut rng(5), y.dims());
    let grad = g[0]
        .as_ref()
        .expect("g")
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("v");
    let base = x.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
    let loss = |v: Vec<f32>| -> f64 {
        let t = Tensor::from_vec(v, x.dims(), &Device::Cpu).expect("t");
        let y = f(&t).expect("op");
        let y = y.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("y");
        let p = probe
            .flatten_all()
            .and_then(|t| t.to_vec1::<f32>())
            .expect("p");
        y.iter()
            .zip(&p)
            .map(|(a, b)| (*a as f64) * (*b as f64))
            .sum()
    };
    let scale = grad.iter().map(|v| v.abs()).fold(1e-3f32, f32::max);
    let mut r = rng(6);
    for _ in 0..12 {
        let i = r.random_range(0..base.len());
        let (mut p, mut m) = (base.clone(), base.clone());
        p[i] += h;
        m[i] -= h;
        let fd = ((loss(p) - loss(m)) / (2.0 * h as f64)) as f32;
        let err = (fd - grad[i]).abs() / scale;
        assert!(
            err < tol,
            "idx {i}: finite difference {fd} vs gradient {}",
            grad[i]
        );
    }
}

#[test]
fn plane_op_gradients_match_finite_differences() {
    let mut r = rng(23);
    let x = (randn(&mut r, &[2, 3, 7, 9]) * 2.0).expect("x");
    finite_difference(|t| fast::instance_norm(t, 1e-5), &x, 1e-2, 2e-2);
    finite_difference(|t| fast::instance_norm_act(t, 1e-5, None), &x, 1e-2, 2e-2);
    finite_difference(
        |t| fast::instance_norm_act(t, 1e-5, Some(0.2)),
        &x,
        1e-2,
        2e-2,
    );
    finite_difference(|t| fast::reflection_pad2d(t, 3), &x, 0.5, 1e-4);
    finite_difference(|t| fast::avg_pool2d(t, 3, 2, 1), &x, 0.5, 1e-4);
    // A width whose output padding differs from the height's (Candle's reference fails).
    let x = randn(&mut r, &[2, 2, 8, 9]);
    finite_difference(|t| fast::avg_pool2d(t, 3, 2, 1), &x, 0.5, 1e-4);
}

#[test]
fn plane_ops_reject_bad_shapes() {
    let x = randn(&mut rng(1), &[1, 1, 3, 3]);
    assert!(fast::reflection_pad2d(&x, 3).is_err());
    assert!(fast::avg_pool2d(&x, 5, 1, 0).is_err());
    assert!(fast::instance_norm(&x.flatten_all().expect("flat"), 1e-5).is_err());
}

/// Candle 0.11's `max_pool2d` backward spreads the gradient as if it were an average pool
/// scaled by 1/(k·k) instead of routing it to the arg-max: none of PARL's networks may use
/// Candle's max pooling for training. When this test fails, Candle has fixed it.
#[test]
fn candle_max_pool_backward_is_wrong() {
    let x = Var::from_vec(vec![1f32, 5., 2., 3.], (1, 1, 2, 2), &Device::Cpu).expect("x");
    let y = x.as_tensor().max_pool2d(2).expect("pool");
    assert_eq!(
        y.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("y"),
        vec![5.]
    );
    let grads = y.sum_all().and_then(|t| t.backward()).expect("backward");
    let g = grads.get(x.as_tensor()).expect("grad");
    let g = g.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("g");
    let correct = vec![0f32, 1., 0., 0.];
    assert_ne!(
        g, correct,
        "Candle's max_pool2d backward is now correct: {g:?}"
    );
}

#[test]
fn activations_match_candle_over_random_shapes() {
    let mut r = rng(24);
    for i in 0..10 {
        let dims = random_dims(&mut r, 1);
        let x = (randn(&mut r, &dims) * 2.0).expect("x");
        compare(
            &x,
            300 + i,
            Box::new(fast::relu),
            Box::new(|t| t.relu()),
            "relu",
        );
        compare(
            &x,
            400 + i,
            Box::new(fast::tanh),
            Box::new(|t| t.tanh()),
            "tanh",
        );
        compare(
            &x,
            500 + i,
            Box::new(|t| fast::leaky_relu(t, 0.2)),
            Box::new(|t| candle_nn::ops::leaky_relu(t, 0.2)),
            "leaky relu",
        );
    }
    // Large enough to be split over the pool in several chunks plus a tail.
    let x = randn(&mut r, &[3, 5, 67, 131]);
    compare(
        &x,
        600,
        Box::new(fast::tanh),
        Box::new(|t| t.tanh()),
        "tanh large",
    );
}
