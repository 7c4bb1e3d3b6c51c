//! Helpers shared by the op tests: seeded random tensors, relative error, and a runner that
//! returns an op's output together with the gradients of `Σ out · r` for a fixed random `r`.

#![allow(dead_code)]

use candle_core::{Device, Tensor, Var};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;

pub fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

pub fn randn(rng: &mut ChaCha8Rng, dims: &[usize]) -> Tensor {
    let n: usize = dims.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(-1f32..1f32)).collect();
    Tensor::from_vec(v, dims, &Device::Cpu).expect("tensor")
}

/// ‖a − b‖∞ / max(‖b‖∞, 1e-3).
pub fn rel_err(a: &Tensor, b: &Tensor) -> f32 {
    assert_eq!(a.dims(), b.dims(), "shapes differ");
    let a = a
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("vec");
    let b = b
        .flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("vec");
    let diff = a
        .iter()
        .zip(&b)
        .map(|(x, y)| (x - y).abs())
        .fold(0f32, f32::max);
    let scale = b.iter().map(|y| y.abs()).fold(0f32, f32::max).max(1e-3);
    diff / scale
}

/// The output of `f(inputs)` and the gradient of `Σ f(inputs) · r` with respect to every
/// input marked `true` (inputs marked `false` are passed as data).
pub fn run_with_grads(
    inputs: &[(&Tensor, bool)],
    r_seed: u64,
    f: impl Fn(&[Tensor]) -> candle_core::Result<Tensor>,
) -> (Tensor, Vec<Option<Tensor>>) {
    let vars: Vec<Option<Var>> = inputs
        .iter()
        .map(|(t, g)| g.then(|| Var::from_tensor(t).expect("var")))
        .collect();
    let args: Vec<Tensor> = inputs
        .iter()
        .zip(&vars)
        .map(|((t, _), v)| {
            v.as_ref()
                .map_or_else(|| (*t).clone(), |v| v.as_tensor().clone())
        })
        .collect();
    let out = f(&args).expect("op");
    let r = randn(&mut rng(r_seed), out.dims());
    let loss = (&out * &r).and_then(|t| t.sum_all()).expect("loss");
    let grads = loss.backward().expect("backward");
    let g = vars
        .iter()
        .map(|v| {
            v.as_ref()
                .map(|v| grads.get(v.as_tensor()).expect("gradient").clone())
        })
        .collect();
    (out.detach(), g)
}
