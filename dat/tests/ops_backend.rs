//! The backend switch: `Fast` dispatches f32 CPU tensors to the fast kernels and everything
//! else to Candle's ops; `Candle` forces Candle's ops.

mod ops_common;

use candle_core::DType;
use ops_common::{randn, rel_err, rng};
use parl_dat::ops::{self, Backend, ConvParams};

#[test]
fn backend_switch_routes_ops() {
    let mut r = rng(3);
    let x = randn(&mut r, &[1, 2, 4, 4]);
    let w = randn(&mut r, &[2, 3, 3, 3]);
    // Output padding 2 with stride 2 is rejected by the fast kernel and accepted (zero
    // rows) by the reference composition: the outcome shows which one ran.
    let odd = ConvParams::new(2, 1).with_output_padding(2);

    ops::set_backend(Backend::Fast);
    assert_eq!(ops::backend(), Backend::Fast);
    assert!(ops::conv_transpose2d(&x, &w, None, odd).is_err());
    // f64 is not handled by the fast kernels and falls back to Candle's ops.
    let x64 = x.to_dtype(DType::F64).expect("f64");
    let w64 = w.to_dtype(DType::F64).expect("f64");
    assert!(ops::conv_transpose2d(&x64, &w64, None, odd).is_ok());
    let fast = ops::conv_transpose2d(&x, &w, None, ConvParams::new(2, 1)).expect("fast");

    ops::set_backend(Backend::Candle);
    assert_eq!(ops::backend(), Backend::Candle);
    assert!(ops::conv_transpose2d(&x, &w, None, odd).is_ok());
    let candle = ops::conv_transpose2d(&x, &w, None, ConvParams::new(2, 1)).expect("candle");
    assert!(rel_err(&fast, &candle) < 1e-5);
    ops::set_backend(Backend::Fast);
}
