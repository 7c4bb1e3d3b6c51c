//! Fixtures for tests and examples, outside the model API: compiled for this crate's unit
//! tests and, with the `testing` feature, for other crates' tests and examples.

pub mod street_layout;

#[cfg(test)]
use candle_core::Tensor;
#[cfg(test)]
use candle_nn::VarMap;

/// Asserts that every variable of `map` receives a non-zero gradient from `loss`.
#[cfg(test)]
pub fn assert_every_parameter_gets_a_gradient(map: &VarMap, loss: &Tensor, what: &str) {
    let grads = loss.backward().expect("backward");
    let data = map.data().lock().expect("lock");
    assert!(!data.is_empty(), "{what}: no parameters");
    let mut missing = Vec::new();
    for (name, var) in data.iter() {
        let ok = grads
            .get(var.as_tensor())
            .map(|g| {
                g.abs()
                    .and_then(|a| a.sum_all())
                    .and_then(|s| s.to_scalar::<f32>())
                    .map(|s| s > 0. && s.is_finite())
                    .unwrap_or(false)
            })
            .unwrap_or(false);
        if !ok {
            missing.push(name.clone());
        }
    }
    missing.sort();
    assert!(
        missing.is_empty(),
        "{what}: parameters without gradient: {missing:?}"
    );
}

/// A deterministic pseudo-random tensor in [lo, hi).
#[cfg(test)]
pub fn rand_tensor(shape: &[usize], seed: u64, lo: f32, hi: f32) -> Tensor {
    use rand::{Rng, SeedableRng};
    let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(seed);
    let n: usize = shape.iter().product();
    let v: Vec<f32> = (0..n).map(|_| rng.random_range(lo..hi)).collect();
    Tensor::from_vec(v, shape, &candle_core::Device::Cpu).expect("tensor")
}
