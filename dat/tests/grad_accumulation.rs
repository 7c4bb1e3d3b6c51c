//! Candle's backprop as PARL builds it (the vendored candle-core stores a node's first
//! gradient as is instead of adding it to a zeroed accumulator): gradients must still be
//! sums over every use, contiguous, and independent of the tensors they came from.

use candle_core::{Device, Tensor, Var};

fn var(values: &[f32], dims: &[usize]) -> Var {
    Var::from_vec(values.to_vec(), dims, &Device::Cpu).expect("var")
}

fn values(t: &Tensor) -> Vec<f32> {
    t.flatten_all()
        .and_then(|t| t.to_vec1::<f32>())
        .expect("values")
}

#[test]
fn a_tensor_used_several_times_gets_the_sum_of_its_gradients() {
    let x = var(&[1., -2., 3., 0.5], &[2, 2]);
    let xs = x.as_tensor();
    // x + x + x·x + 3x: gradient 1 + 1 + 2x + 3.
    let loss = ((xs + xs).expect("add") + (xs * xs).expect("mul"))
        .and_then(|t| t + (xs * 3.).expect("affine"))
        .and_then(|t| t.sum_all())
        .expect("loss");
    let grads = loss.backward().expect("backward");
    let g = values(grads.get(xs).expect("grad"));
    let want: Vec<f32> = [1f32, -2., 3., 0.5].iter().map(|v| 5. + 2. * v).collect();
    assert_eq!(g, want);
}

#[test]
fn a_first_gradient_that_is_a_strided_view_is_stored_contiguous() {
    // Linear layers reach their weight through a transpose, and a broadcast bias through a
    // broadcast: both first gradients are views, which the fused Adam cannot take.
    let w = var(&[1., 2., 3., 4., 5., 6.], &[2, 3]);
    let b = var(&[0.5, -0.5], &[2]);
    let xs = Tensor::from_vec(vec![1f32, 0., -1., 2., 1., 0.], (2, 3), &Device::Cpu).expect("x");
    let ys = xs
        .matmul(&w.as_tensor().t().expect("t"))
        .and_then(|t| t.broadcast_add(b.as_tensor()))
        .expect("y");
    let grads = ys.sum_all().and_then(|t| t.backward()).expect("backward");
    let gw = grads.get(w.as_tensor()).expect("grad w");
    let gb = grads.get(b.as_tensor()).expect("grad b");
    assert!(gw.is_contiguous() && gb.is_contiguous());
    // d Σ (x Wᵀ + b) / dW[o, i] = Σ_n x[n, i]; / db[o] = batch size.
    assert_eq!(values(gw), vec![3., 1., -1., 3., 1., -1.]);
    assert_eq!(values(gb), vec![2., 2.]);
}

#[test]
fn gradients_of_two_inputs_that_share_one_upstream_gradient_stay_correct_after_updates() {
    // The two inputs of an add receive the same upstream gradient tensor; updating one
    // variable from its gradient must not change the other's.
    let a = var(&[1., 2.], &[2]);
    let b = var(&[3., 4.], &[2]);
    let loss = (a.as_tensor() + b.as_tensor())
        .and_then(|t| t.sqr())
        .and_then(|t| t.sum_all())
        .expect("loss");
    let grads = loss.backward().expect("backward");
    let (ga, gb) = (
        grads.get(a.as_tensor()).expect("ga").clone(),
        grads.get(b.as_tensor()).expect("gb").clone(),
    );
    a.set(&(a.as_tensor() - &ga).expect("step")).expect("set");
    assert_eq!(values(&ga), vec![8., 12.]);
    assert_eq!(values(&gb), vec![8., 12.]);
    assert_eq!(values(a.as_tensor()), vec![-7., -10.]);
}

/// A custom op whose backward returns a gradient of the wrong shape.
struct WrongShapeGrad;

impl candle_core::CustomOp1 for WrongShapeGrad {
    fn name(&self) -> &'static str {
        "wrong-shape-grad"
    }

    fn cpu_fwd(
        &self,
        s: &candle_core::CpuStorage,
        l: &candle_core::Layout,
    ) -> candle_core::Result<(candle_core::CpuStorage, candle_core::Shape)> {
        let candle_core::CpuStorage::F32(v) = s else {
            candle_core::bail!("f32 only")
        };
        let start = l.start_offset();
        let out = v[start..start + l.shape().elem_count()].to_vec();
        Ok((candle_core::CpuStorage::F32(out), l.shape().clone()))
    }

    fn bwd(&self, _arg: &Tensor, _res: &Tensor, g: &Tensor) -> candle_core::Result<Option<Tensor>> {
        Ok(Some(g.flatten_all()?.narrow(0, 0, 1)?))
    }
}

#[test]
fn a_first_gradient_of_the_wrong_shape_is_an_error_not_a_stored_gradient() {
    let x = var(&[1., 2., 3.], &[3]);
    let loss = x
        .as_tensor()
        .apply_op1(WrongShapeGrad)
        .and_then(|t| t.sum_all())
        .expect("loss");
    assert!(loss.backward().is_err());
}

#[test]
fn the_patched_backprop_is_the_one_built() {
    // vendor/candle-core/PARL-PATCH.md: the patched `GradStore::accumulate` stores a node's
    // first (contiguous, same-shape) gradient as is, so both inputs of an add get the very
    // tensor the add received, with one id. Upstream 0.11.1 adds each into its own fresh
    // zeros: two new tensors, two ids. Should `[patch.crates-io]` stop applying (a candle
    // release the `=` pin no longer matches, a path that moved), Cargo only warns "patch
    // not used"; this fails instead. A candle release with huggingface/candle#3822, which
    // stores first gradients the same way, would pass it unpatched (PARL-PATCH.md, "Upstream").
    let a = var(&[1., 2.], &[2]);
    let b = var(&[3., 4.], &[2]);
    // The square's backward hands the add one contiguous gradient, 2 (a + b).
    let ys = (a.as_tensor() + b.as_tensor())
        .and_then(|t| t.sqr())
        .expect("ys");
    let grads = ys.backward().expect("backward");
    let ga = grads.get(a.as_tensor()).expect("ga");
    let gb = grads.get(b.as_tensor()).expect("gb");
    assert_eq!(values(ga), vec![8., 12.]);
    assert_eq!(values(gb), vec![8., 12.]);
    assert_eq!(
        ga.id(),
        gb.id(),
        "each input got its own gradient tensor: the unpatched candle-core backprop was built"
    );
}
