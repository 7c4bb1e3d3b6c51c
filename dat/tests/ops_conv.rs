//! The fast convolution ops against Candle's (forward and both gradients) over a seeded
//! random sweep of shapes, and against central finite differences.

mod ops_common;

use candle_core::Tensor;
use ops_common::{randn, rel_err, rng, run_with_grads};
use parl_dat::ops::{ConvParams, fast, reference};
use rand::Rng;

const TOL: f32 = 1e-4;

#[derive(Debug, Clone, Copy)]
struct Case {
    b: usize,
    c_in: usize,
    c_out: usize,
    h: usize,
    w: usize,
    k: usize,
    stride: usize,
    pad: usize,
    out_pad: usize,
    bias: bool,
}

fn random_case(r: &mut rand_chacha::ChaCha8Rng, transposed: bool) -> Case {
    loop {
        let k = r.random_range(1..=7);
        let stride = r.random_range(1..=3);
        let c = Case {
            b: r.random_range(1..=5),
            c_in: r.random_range(1..=9),
            c_out: r.random_range(1..=9),
            h: r.random_range(1..=13),
            w: r.random_range(1..=13),
            k,
            stride,
            pad: r.random_range(0..=k.min(4)),
            out_pad: if transposed {
                r.random_range(0..stride)
            } else {
                0
            },
            bias: r.random_bool(0.5),
        };
        let ok = if transposed {
            (c.h - 1) * stride + k + c.out_pad > 2 * c.pad
                && (c.w - 1) * stride + k + c.out_pad > 2 * c.pad
                // Candle's conv_transpose2d needs padding < kernel to crop sensibly.
                && c.pad < k
        } else {
            c.h + 2 * c.pad >= k && c.w + 2 * c.pad >= k
        };
        // Our ops handle every such shape (the finite-difference checks cover them); the
        // comparison sweep additionally needs shapes Candle's conv2d backward can do.
        let ok = ok && (transposed || candle_backward_supports(&c));
        if ok {
            return c;
        }
    }
}

/// Candle 0.11's conv2d backward runs `conv_transpose2d` with an output size
/// `(oh − 1)·s + k − 2p` that underflows for large paddings, and derives one output padding
/// from the height that it also applies to the width (wrong when the two remainders differ).
fn candle_backward_supports(c: &Case) -> bool {
    let oh = (c.h + 2 * c.pad - c.k) / c.stride + 1;
    let ow = (c.w + 2 * c.pad - c.k) / c.stride + 1;
    (oh - 1) * c.stride + c.k >= 2 * c.pad
        && (ow - 1) * c.stride + c.k >= 2 * c.pad
        && (c.h + 2 * c.pad - c.k) % c.stride == (c.w + 2 * c.pad - c.k) % c.stride
}

fn any_case(r: &mut rand_chacha::ChaCha8Rng, transposed: bool) -> Case {
    loop {
        let k = r.random_range(1..=7);
        let stride = r.random_range(1..=3);
        let c = Case {
            b: r.random_range(1..=3),
            c_in: r.random_range(1..=5),
            c_out: r.random_range(1..=5),
            h: r.random_range(1..=9),
            w: r.random_range(1..=9),
            k,
            stride,
            pad: r.random_range(0..=k.min(4)),
            out_pad: if transposed {
                r.random_range(0..stride)
            } else {
                0
            },
            bias: false,
        };
        let side = |n: usize| {
            if transposed {
                (n - 1) * stride + k + c.out_pad > 2 * c.pad
            } else {
                n + 2 * c.pad >= k
            }
        };
        if side(c.h) && side(c.w) {
            return c;
        }
    }
}

type ConvFn = fn(&Tensor, &Tensor, Option<&Tensor>, ConvParams) -> candle_core::Result<Tensor>;

fn compare(c: Case, seed: u64, transposed: bool, x_is_data: bool) {
    let mut r = rng(seed);
    let x = randn(&mut r, &[c.b, c.c_in, c.h, c.w]);
    let wdims = if transposed {
        [c.c_in, c.c_out, c.k, c.k]
    } else {
        [c.c_out, c.c_in, c.k, c.k]
    };
    let w = randn(&mut r, &wdims);
    let bias = randn(&mut r, &[c.c_out]);
    let params = ConvParams::new(c.stride, c.pad).with_output_padding(c.out_pad);
    let run = |f: ConvFn| {
        run_with_grads(
            &[(&x, !x_is_data), (&w, true), (&bias, c.bias)],
            seed + 1,
            |a| f(&a[0], &a[1], c.bias.then_some(&a[2]), params),
        )
    };
    let (fast_f, ref_f): (ConvFn, ConvFn) = if transposed {
        (fast::conv_transpose2d, reference::conv_transpose2d)
    } else {
        (fast::conv2d, reference::conv2d)
    };
    let (y_fast, g_fast) = run(fast_f);
    let (y_ref, g_ref) = run(ref_f);
    let e = rel_err(&y_fast, &y_ref);
    assert!(e < TOL, "{c:?}: forward rel err {e}");
    for (i, name) in ["input", "weight", "bias"].iter().enumerate() {
        match (&g_fast[i], &g_ref[i]) {
            (Some(a), Some(b)) => {
                let e = rel_err(a, b);
                assert!(e < TOL, "{c:?}: {name} gradient rel err {e}");
            }
            (None, None) => {}
            _ => panic!("{c:?}: {name} gradient presence differs"),
        }
    }
}

#[test]
fn conv2d_matches_candle_over_random_shapes() {
    let mut r = rng(6);
    for i in 0..120 {
        let c = random_case(&mut r, false);
        compare(c, 1000 + i, false, i % 4 == 0);
    }
}

#[test]
fn conv_transpose2d_matches_candle_over_random_shapes_and_output_paddings() {
    let mut r = rng(7);
    for i in 0..120 {
        let c = random_case(&mut r, true);
        compare(c, 2000 + i, true, i % 4 == 0);
    }
}

#[test]
fn conv2d_matches_candle_on_the_benchmark_networks_worst_layers() {
    // Final 7×7 32→3 of the generator (flipped gradient path), PatchGAN head 4×4 s1 p2 → 1,
    // stride-2 down conv, 1×1 conv (no im2col).
    let cases = [
        (2, 32, 3, 24, 40, 7, 1, 3),
        (2, 64, 1, 9, 17, 4, 1, 2),
        (3, 8, 16, 17, 33, 3, 2, 1),
        (2, 16, 8, 10, 12, 1, 1, 0),
        (2, 3, 24, 30, 40, 5, 2, 0),
        // Stride 1 on a plane of 512+ cells with many output channels (shifted forward).
        (2, 12, 16, 24, 24, 3, 1, 1),
        (3, 5, 12, 20, 30, 7, 1, 3),
    ];
    for (i, (b, c_in, c_out, h, w, k, stride, pad)) in cases.into_iter().enumerate() {
        let c = Case {
            b,
            c_in,
            c_out,
            h,
            w,
            k,
            stride,
            pad,
            out_pad: 0,
            bias: true,
        };
        compare(c, 3000 + i as u64, false, false);
    }
}

#[test]
fn grouped_sample_products_match_candle_for_even_and_odd_batches() {
    // Planes under 1024 cells: samples share one column matrix (the last group smaller for
    // odd batches): PatchGAN-like stride 2 and stride 1, PilotNet-like 5×5 stride 2.
    let cases = [
        (8, 16, 24, 9, 17, 4, 2, 2),
        (7, 12, 20, 10, 18, 4, 1, 2),
        (5, 6, 10, 13, 29, 5, 2, 0),
        (9, 4, 12, 3, 11, 3, 1, 0),
    ];
    for (i, (b, c_in, c_out, h, w, k, stride, pad)) in cases.into_iter().enumerate() {
        for transposed in [false, true] {
            let c = Case {
                b,
                c_in,
                c_out,
                h,
                w,
                k,
                stride,
                pad,
                out_pad: 0,
                bias: true,
            };
            compare(c, 4000 + i as u64, transposed, false);
        }
    }
}

#[test]
fn pix2pix_upsampling_conv_transpose_matches_candle() {
    let c = Case {
        b: 3,
        c_in: 16,
        c_out: 8,
        h: 8,
        w: 16,
        k: 3,
        stride: 2,
        pad: 1,
        out_pad: 1,
        bias: true,
    };
    compare(c, 4000, true, false);
}

/// Both ops are linear in each argument, so a central difference is exact up to rounding:
/// this checks the gradients against the forward pass without trusting Candle.
fn finite_difference_check(transposed: bool) {
    let mut r = rng(if transposed { 11 } else { 10 });
    for case in 0..12 {
        let c = any_case(&mut r, transposed);
        let x = randn(&mut r, &[c.b, c.c_in, c.h, c.w]);
        let wdims = if transposed {
            vec![c.c_in, c.c_out, c.k, c.k]
        } else {
            vec![c.c_out, c.c_in, c.k, c.k]
        };
        let w = randn(&mut r, &wdims);
        let params = ConvParams::new(c.stride, c.pad).with_output_padding(c.out_pad);
        let f = |x: &Tensor, w: &Tensor| {
            if transposed {
                fast::conv_transpose2d(x, w, None, params)
            } else {
                fast::conv2d(x, w, None, params)
            }
        };
        let (y, g) = run_with_grads(&[(&x, true), (&w, true)], 77, |a| f(&a[0], &a[1]));
        let probe = randn(&mut rng(77), y.dims());
        let loss = |x: &Tensor, w: &Tensor| -> f32 {
            (f(x, w).expect("op") * &probe)
                .and_then(|t: Tensor| t.sum_all())
                .and_then(|t| t.to_scalar::<f32>())
                .expect("loss")
        };
        for (which, t) in [(0usize, &x), (1, &w)] {
            let grad = g[which]
                .as_ref()
                .expect("grad")
                .flatten_all()
                .expect("flat");
            let grad = grad.to_vec1::<f32>().expect("vec");
            let n = t.elem_count();
            for _ in 0..5 {
                let i = r.random_range(0..n);
                let bump = |d: f32| {
                    let mut v = t.flatten_all().and_then(|t| t.to_vec1::<f32>()).expect("v");
                    v[i] += d;
                    Tensor::from_vec(v, t.dims(), t.device()).expect("t")
                };
                let (p, m) = (bump(0.5), bump(-0.5));
                let fd = if which == 0 {
                    loss(&p, &w) - loss(&m, &w)
                } else {
                    loss(&x, &p) - loss(&x, &m)
                };
                let scale = grad.iter().map(|v| v.abs()).fold(1e-3f32, f32::max);
                let err = (fd - grad[i]).abs() / scale;
                assert!(
                    err < 1e-3,
                    "case {case} {c:?} arg {which} idx {i}: fd {fd} vs {}",
                    grad[i]
                );
            }
        }
    }
}

#[test]
fn conv2d_gradients_match_finite_differences() {
    finite_difference_check(false);
}

#[test]
fn conv_transpose2d_gradients_match_finite_differences() {
    finite_difference_check(true);
}

#[test]
fn conv_transpose2d_rejects_output_padding_not_below_stride() {
    let mut r = rng(1);
    let x = randn(&mut r, &[1, 2, 4, 4]);
    let w = randn(&mut r, &[2, 3, 3, 3]);
    let err = fast::conv_transpose2d(&x, &w, None, ConvParams::new(2, 1).with_output_padding(2));
    assert!(err.is_err());
}

#[test]
fn conv2d_rejects_mismatched_channels() {
    let mut r = rng(2);
    let x = randn(&mut r, &[1, 2, 5, 5]);
    let w = randn(&mut r, &[4, 3, 3, 3]);
    assert!(fast::conv2d(&x, &w, None, ConvParams::new(1, 1)).is_err());
}

/// Candle 0.11's conv2d backward derives the output padding of its input-gradient
/// transposed convolution from the height and applies it to the width too: with stride 2,
/// a 6×7 input (remainders 1 and 0) gets a gradient of the wrong shape, or an error.
/// Our op gives the right shape and matches finite differences (checked above). When this
/// test fails, Candle has fixed it.
#[test]
fn candle_conv2d_backward_breaks_when_height_and_width_remainders_differ() {
    let mut r = rng(8);
    let x = randn(&mut r, &[1, 2, 6, 7]);
    let w = randn(&mut r, &[3, 2, 3, 3]);
    let params = ConvParams::new(2, 1);
    let candle = std::panic::catch_unwind(std::panic::AssertUnwindSafe(|| {
        let xv = candle_core::Var::from_tensor(&x).expect("var");
        let y = reference::conv2d(xv.as_tensor(), &w, None, params).expect("forward");
        let grads = y.sum_all().and_then(|s| s.backward());
        grads.map(|g| g.get(xv.as_tensor()).map(|t| t.dims().to_vec()))
    }));
    let candle_ok = matches!(candle, Ok(Ok(Some(ref d))) if d == &[1, 2, 6, 7]);
    assert!(
        !candle_ok,
        "Candle's conv2d backward now handles this shape"
    );
    let (_, g) = run_with_grads(&[(&x, true), (&w, false)], 9, |a| {
        fast::conv2d(&a[0], &a[1], None, params)
    });
    assert_eq!(g[0].as_ref().expect("grad").dims(), &[1, 2, 6, 7]);
}
