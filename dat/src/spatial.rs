//! The spatial transformer (Jaderberg et al. 2015) that the Where/What module uses to place a
//! unit box and an instance shape into a scene (paper §III-B, "trained by combining the STN
//! and GAN"). Candle 0.11 has neither `affine_grid` nor `grid_sample`; both are composed here
//! from differentiable primitives (matmul, gather, arithmetic), with PyTorch's conventions:
//! normalised coordinates in [−1, 1], `align_corners = false`, bilinear, zero padding.

use candle_core::{D, DType, Result, Tensor};

/// Sampling grid (b, h, w, 2) of (x, y) input coordinates: `theta` (b, 2, 3) maps every
/// output pixel's normalised (x, y, 1) to where it samples the input.
pub fn affine_grid(theta: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let (b, _, _) = theta.dims3()?;
    let mut base = Vec::with_capacity(height * width * 3);
    for y in 0..height {
        let ny = (2 * y + 1) as f64 / height as f64 - 1.;
        for x in 0..width {
            let nx = (2 * x + 1) as f64 / width as f64 - 1.;
            base.extend_from_slice(&[nx, ny, 1.]);
        }
    }
    let base =
        Tensor::from_vec(base, (1, height * width, 3), theta.device())?.to_dtype(theta.dtype())?;
    let base = base.broadcast_as((b, height * width, 3))?.contiguous()?;
    base.matmul(&theta.transpose(1, 2)?.contiguous()?)?
        .reshape((b, height, width, 2))
}

/// Bilinear sampling of `input` (b, c, h_in, w_in) at `grid` (b, h, w, 2); samples outside
/// the input read 0. Differentiable in both `input` and `grid`.
pub fn grid_sample(input: &Tensor, grid: &Tensor) -> Result<Tensor> {
    let (b, c, h_in, w_in) = input.dims4()?;
    let (_, h, w, _) = grid.dims4()?;
    let n = h * w;
    let gx = grid.narrow(D::Minus1, 0, 1)?.reshape((b, n))?;
    let gy = grid.narrow(D::Minus1, 1, 1)?.reshape((b, n))?;
    // Unnormalise (align_corners = false): −1 is the left edge of pixel 0.
    let ix = gx.affine(w_in as f64 / 2., (w_in as f64 - 1.) / 2.)?;
    let iy = gy.affine(h_in as f64 / 2., (h_in as f64 - 1.) / 2.)?;
    let x0 = ix.detach().floor()?;
    let y0 = iy.detach().floor()?;
    let fx = (&ix - &x0)?;
    let fy = (&iy - &y0)?;
    let flat = input.reshape((b, c, h_in * w_in))?;
    let mut out: Option<Tensor> = None;
    for (dy, wy) in [(0., (1. - &fy)?), (1., fy.clone())] {
        for (dx, wx) in [(0., (1. - &fx)?), (1., fx.clone())] {
            let xc = (&x0 + dx)?;
            let yc = (&y0 + dy)?;
            let valid = xc
                .ge(0.)?
                .mul(&xc.le((w_in - 1) as f64)?)?
                .mul(&yc.ge(0.)?.mul(&yc.le((h_in - 1) as f64)?)?)?
                .to_dtype(input.dtype())?;
            let xi = xc.clamp(0., (w_in - 1) as f64)?;
            let yi = yc.clamp(0., (h_in - 1) as f64)?;
            let idx = ((yi * w_in as f64)? + xi)?.to_dtype(DType::U32)?;
            let idx = idx.unsqueeze(1)?.broadcast_as((b, c, n))?.contiguous()?;
            let vals = flat.gather(&idx, 2)?;
            let weight = (wy.mul(&wx)? * valid)?.unsqueeze(1)?;
            let term = vals.broadcast_mul(&weight)?;
            out = Some(match out {
                None => term,
                Some(o) => (o + term)?,
            });
        }
    }
    match out {
        Some(o) => o.reshape((b, c, h, w)),
        None => candle_core::bail!("grid_sample: no corners"),
    }
}

/// The inverse of the box transform, as `affine_grid` needs it: a box (b, 4) =
/// (s_x, s_y, t_x, t_y) maps the unit square's u ∈ [−1, 1] to image x = s_x·u + t_x, so an
/// image pixel samples the box at u = (x − t_x) / s_x.
pub fn box_to_sampling_theta(boxes: &Tensor) -> Result<Tensor> {
    let (b, _) = boxes.dims2()?;
    let sx = boxes.narrow(1, 0, 1)?;
    let sy = boxes.narrow(1, 1, 1)?;
    let tx = boxes.narrow(1, 2, 1)?;
    let ty = boxes.narrow(1, 3, 1)?;
    let zero = sx.zeros_like()?;
    let row0 = Tensor::cat(&[&sx.recip()?, &zero, &(tx.neg()? / &sx)?], 1)?;
    let row1 = Tensor::cat(&[&zero, &sy.recip()?, &(ty.neg()? / &sy)?], 1)?;
    Tensor::stack(&[row0, row1], 1)?.reshape((b, 2, 3))
}

/// Places `patch` (b, c, m, m), defined on the unit square, into an (h, w) image at `boxes`
/// (see [`box_to_sampling_theta`]); zero outside the box.
pub fn place(patch: &Tensor, boxes: &Tensor, height: usize, width: usize) -> Result<Tensor> {
    let theta = box_to_sampling_theta(boxes)?;
    grid_sample(patch, &affine_grid(&theta, height, width)?)
}

#[cfg(test)]
mod tests {
    use super::*;
    use candle_core::{Device, Var};

    fn rand(shape: &[usize], seed: u64) -> Tensor {
        crate::testing::rand_tensor(shape, seed, -1., 1.)
            .to_dtype(DType::F64)
            .expect("f64")
    }

    #[test]
    fn identity_grid_reproduces_the_input_and_shift_moves_it() -> anyhow::Result<()> {
        let input = rand(&[1, 2, 3, 4], 0);
        let id = Tensor::new(&[[[1f64, 0., 0.], [0., 1., 0.]]], &Device::Cpu)?;
        let out = grid_sample(&input, &affine_grid(&id, 3, 4)?)?;
        let d = (out - &input)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert!(d < 1e-12);
        // Sampling one pixel to the right (2/w in normalised units) shifts the image left.
        let shift = Tensor::new(&[[[1f64, 0., 0.5], [0., 1., 0.]]], &Device::Cpu)?;
        let out = grid_sample(&input, &affine_grid(&shift, 3, 4)?)?;
        let a = out.narrow(3, 0, 3)?;
        let b = input.narrow(3, 1, 3)?;
        assert!((a - b)?.abs()?.max_all()?.to_scalar::<f64>()? < 1e-12);
        let last = out.narrow(3, 3, 1)?.abs()?.max_all()?.to_scalar::<f64>()?;
        assert_eq!(last, 0.);
        Ok(())
    }

    #[test]
    fn placed_box_covers_its_region() -> anyhow::Result<()> {
        let ones = Tensor::ones((1, 1, 4, 4), DType::F32, &Device::Cpu)?;
        // Half the width and height, centred in the right half: x ∈ [0, 1], y ∈ [−0.5, 0.5].
        let boxes = Tensor::new(&[[0.5f32, 0.5, 0.5, 0.]], &Device::Cpu)?;
        let m = place(&ones, &boxes, 8, 16)?
            .squeeze(0)?
            .squeeze(0)?
            .to_vec2::<f32>()?;
        assert!(m[4][12] > 0.99 && m[3][10] > 0.99);
        assert!(m[4][4] < 1e-6 && m[0][12] < 1e-6);
        Ok(())
    }

    /// Central finite differences against Candle's backward, in f64, for both arguments.
    #[test]
    fn gradients_match_finite_differences() -> anyhow::Result<()> {
        let input = Var::from_tensor(&rand(&[2, 2, 5, 6], 1))?;
        let theta0 = Tensor::new(
            &[
                [[0.8f64, 0.1, 0.13], [-0.05, 0.7, -0.21]],
                [[0.5, 0., -0.3], [0., 1.1, 0.17]],
            ],
            &Device::Cpu,
        )?;
        let theta = Var::from_tensor(&theta0)?;
        let r = rand(&[2, 2, 4, 7], 2);
        let f = |inp: &Tensor, th: &Tensor| -> Result<f64> {
            (grid_sample(inp, &affine_grid(th, 4, 7)?)? * &r)?
                .sum_all()?
                .to_scalar::<f64>()
        };
        let loss = (grid_sample(input.as_tensor(), &affine_grid(theta.as_tensor(), 4, 7)?)? * &r)?
            .sum_all()?;
        let grads = loss.backward()?;
        let g_theta = grads
            .get(theta.as_tensor())
            .expect("theta grad")
            .flatten_all()?
            .to_vec1::<f64>()?;
        let g_input = grads
            .get(input.as_tensor())
            .expect("input grad")
            .flatten_all()?
            .to_vec1::<f64>()?;
        let eps = 1e-6;
        let th = theta0.flatten_all()?.to_vec1::<f64>()?;
        for (i, g) in g_theta.iter().enumerate() {
            let bump = |d: f64| -> Result<f64> {
                let mut v = th.clone();
                v[i] += d;
                f(
                    input.as_tensor(),
                    &Tensor::from_vec(v, (2, 2, 3), &Device::Cpu)?,
                )
            };
            let fd = (bump(eps)? - bump(-eps)?) / (2. * eps);
            assert!(
                (fd - g).abs() < 1e-5 * (1. + fd.abs()),
                "theta[{i}]: fd {fd} vs {g}"
            );
        }
        let inp = input.as_tensor().flatten_all()?.to_vec1::<f64>()?;
        for i in (0..inp.len()).step_by(7) {
            let bump = |d: f64| -> Result<f64> {
                let mut v = inp.clone();
                v[i] += d;
                f(
                    &Tensor::from_vec(v, (2, 2, 5, 6), &Device::Cpu)?,
                    theta.as_tensor(),
                )
            };
            let fd = (bump(eps)? - bump(-eps)?) / (2. * eps);
            assert!(
                (fd - g_input[i]).abs() < 1e-6 * (1. + fd.abs()),
                "input[{i}]: fd {fd} vs {}",
                g_input[i]
            );
        }
        Ok(())
    }
}
