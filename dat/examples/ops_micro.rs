//! Times the elementwise Candle ops around the convolutions on one generator activation
//! (8×32×64×128): where a training step spends the time that is not convolution.
//!
//! cargo run --release -p parl-dat --example ops_micro

#![allow(clippy::unit_arg)]

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor, Var};

fn ms(reps: usize, mut f: impl FnMut() -> Result<()>) -> Result<f64> {
    f()?;
    let mut v = Vec::new();
    for _ in 0..reps {
        let t = Instant::now();
        f()?;
        v.push(t.elapsed().as_secs_f64() * 1e3);
    }
    v.sort_by(|a, b| a.total_cmp(b));
    Ok(v[v.len() / 2])
}

fn main() -> Result<()> {
    let dev = Device::Cpu;
    let x = Tensor::rand(-1f32, 1., (8, 32, 64, 128), &dev)?;
    let xv = Var::from_tensor(&x)?;
    let bias = Var::from_tensor(&Tensor::rand(-1f32, 1., 32, &dev)?)?;
    let g = Tensor::rand(-1f32, 1., (8, 32, 64, 128), &dev)?;
    let reps = 7;
    let rows: Vec<(&str, f64)> = vec![
        ("relu fwd", ms(reps, || Ok(drop(x.relu()?)))?),
        ("tanh fwd", ms(reps, || Ok(drop(x.tanh()?)))?),
        ("add fwd", ms(reps, || Ok(drop((&x + &g)?)))?),
        (
            "bias broadcast_add fwd",
            ms(reps, || {
                Ok(drop(x.broadcast_add(
                    &bias.as_tensor().reshape((1, 32, 1, 1))?,
                )?))
            })?,
        ),
        (
            "relu fwd+bwd",
            ms(reps, || {
                Ok(drop((xv.as_tensor().relu()? * &g)?.sum_all()?.backward()?))
            })?,
        ),
        (
            "bias add fwd+bwd",
            ms(reps, || {
                let y = xv
                    .as_tensor()
                    .broadcast_add(&bias.as_tensor().reshape((1, 32, 1, 1))?)?;
                Ok(drop((y * &g)?.sum_all()?.backward()?))
            })?,
        ),
        (
            "mul+sum_all fwd+bwd (baseline of the two above)",
            ms(reps, || {
                Ok(drop((xv.as_tensor() * &g)?.sum_all()?.backward()?))
            })?,
        ),
        (
            "fast instance norm fwd",
            ms(reps, || {
                Ok(drop(parl_dat::ops::fast::instance_norm(&x, 1e-5)?))
            })?,
        ),
        (
            "fast instance norm fwd+bwd",
            ms(reps, || {
                Ok(drop(
                    (parl_dat::ops::fast::instance_norm(xv.as_tensor(), 1e-5)? * &g)?
                        .sum_all()?
                        .backward()?,
                ))
            })?,
        ),
        (
            "candle instance norm fwd+bwd",
            ms(reps, || {
                Ok(drop(
                    (parl_dat::ops::reference::instance_norm(xv.as_tensor(), 1e-5)? * &g)?
                        .sum_all()?
                        .backward()?,
                ))
            })?,
        ),
        (
            "l1 loss fwd+bwd",
            ms(reps, || {
                Ok(drop((xv.as_tensor() - &g)?.abs()?.mean_all()?.backward()?))
            })?,
        ),
    ];
    println!("| op on 8×32×64×128 f32 | ms (median of {reps}) |");
    println!("|---|---|");
    for (n, t) in rows {
        println!("| {n} | {t:.2} |");
    }
    Ok(())
}
