//! Training throughput of the two-core preset at 64×128 through whatever `parl_dat::ops`
//! currently implements: the generator + discriminators step (Pix2PixHD, batch 1 as
//! Pix2PixHD trains) and the PilotNet step (batch 32). Prints steps/s per network; the
//! PyTorch side of the comparison lives under `bench/`.
//!
//! `cargo run --release -p parl-dat --example train_step_timing -- [steps]`

use std::time::Instant;

use anyhow::Result;
use candle_core::{Device, Tensor};
use parl_dat::Config;
use parl_dat::optim::AdamConfig;
use parl_dat::train::Trainer;
use parl_dat::train::gan::GanTrainer;
use parl_dat::train::policy::PolicyTrainer;

fn time_steps(name: &str, steps: usize, mut step: impl FnMut() -> Result<()>) -> Result<()> {
    step()?; // warm-up
    let t0 = Instant::now();
    for _ in 0..steps {
        step()?;
    }
    let s = t0.elapsed().as_secs_f64();
    println!(
        "{name:<40} {:>8.3} steps/s  ({:.1} ms/step, {steps} steps)",
        steps as f64 / s,
        1e3 * s / steps as f64
    );
    Ok(())
}

fn main() -> Result<()> {
    let steps: usize = std::env::args()
        .nth(1)
        .map(|a| a.parse())
        .transpose()?
        .unwrap_or(5);
    let cfg = Config::two_core();
    let dev = Device::Cpu;
    let (h, w) = (cfg.height, cfg.width);
    println!(
        "two-core preset at {h}x{w}, {} threads",
        candle_core::utils::get_num_threads()
    );

    let mut gan = GanTrainer::new(&cfg.generator, &cfg.discriminator, &cfg.gan, 0, &dev)?;
    let labels: Vec<u8> = (0..h * w)
        .map(|i| if i / w < h / 2 { 10 } else { 0 })
        .collect();
    let cond = parl_dat::encoding::generator_input(&labels, &labels, h, w, cfg.num_classes, &dev)?
        .unsqueeze(0)?;
    let real = Tensor::rand(-1f32, 1., (1, 3, h, w), &dev)?;
    time_steps("generator + 3 discriminators, batch 1", steps, || {
        gan.step(&cond, &real)?;
        Ok(())
    })?;

    let mut policy = PolicyTrainer::new(&cfg.policy, AdamConfig::default(), 0, &dev)?;
    let frames = Tensor::rand(-1f32, 1., (32, 3, h, w), &dev)?;
    let torques = Tensor::rand(0f32, 1., 32, &dev)?;
    time_steps("PilotNet, batch 32", steps * 4, || {
        policy.train_batch(&[frames.clone(), torques.clone()])?;
        Ok(())
    })?;
    Ok(())
}
