//! How long closed-loop evaluation takes a PilotNet, with the episodes'
//! frames batched through the network (what evaluation and validation drives
//! do) and one frame per forward pass, side by side in one run. The network
//! scores every frame but the expert steers, so every episode runs its full
//! length and both variants render and score the same frames; only the
//! network's batch differs. Prints one table.
//!
//! ```sh
//! cargo run --release -p parl-client --example closed_loop_bench -- [episodes_per_task] [repeats]
//! ```

use std::time::Instant;

use anyhow::{Context, Result};
use parl_client::pipeline::evaluation::{CameraPolicy, camera_policy};
use parl_dat::optim::AdamConfig;
use parl_dat::policy::PolicyConfig;
use parl_dat::train::policy::PolicyTrainer;
use parl_sim::closed_loop::{ClosedLoopConfig, ExpertPolicy, Observation, Policy, episodes};
use parl_sim::environments;

/// The network scores every frame (in one batch, or one by one); the expert
/// steers. Counts the frames scored.
struct Shadow<'a> {
    net: CameraPolicy<'a>,
    batched: bool,
    frames: usize,
}

impl Policy for Shadow<'_> {
    fn torque(&mut self, obs: &Observation<'_>) -> f32 {
        self.frames += 1;
        std::hint::black_box(self.net.torque(obs));
        ExpertPolicy::default().torque(obs)
    }

    fn torques(&mut self, obs: &[Observation<'_>]) -> Vec<f32> {
        if !self.batched {
            return obs.iter().map(|o| self.torque(o)).collect();
        }
        self.frames += obs.len();
        std::hint::black_box(self.net.torques(obs));
        obs.iter()
            .map(|o| ExpertPolicy::default().torque(o))
            .collect()
    }
}

fn main() -> Result<()> {
    let mut args = std::env::args().skip(1);
    let episodes_per_task: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(4);
    let repeats: usize = args.next().map(|a| a.parse()).transpose()?.unwrap_or(3);
    let config = PolicyConfig::preset("pilotnet")?;
    let trainer = PolicyTrainer::new(&config, AdamConfig::default(), 7, &candle_core::Device::Cpu)?;
    let cfg = ClosedLoopConfig {
        episodes_per_task,
        height: config.height as u32,
        width: config.width as u32,
        ..ClosedLoopConfig::default()
    };
    println!("| environment | episodes | frames | batched (s) | one by one (s) | speed-up |");
    println!("|---|---:|---:|---:|---:|---:|");
    for name in ["suburb", "downtown", "mountain"] {
        let env = environments::by_name(name).context("environment")?;
        let (mut batched, mut single) = (f64::MAX, f64::MAX);
        let mut frames = 0;
        for _ in 0..repeats {
            for is_batched in [true, false] {
                let mut shadow = Shadow {
                    net: camera_policy(trainer.net(), &config),
                    batched: is_batched,
                    frames: 0,
                };
                let t = Instant::now();
                episodes(&mut shadow, &env, 11, &cfg);
                let s = t.elapsed().as_secs_f64();
                if is_batched {
                    batched = batched.min(s);
                } else {
                    single = single.min(s);
                }
                frames = shadow.frames;
            }
        }
        println!(
            "| {name} | {} | {frames} | {batched:.2} | {single:.2} | {:.1}× |",
            3 * episodes_per_task,
            single / batched
        );
    }
    Ok(())
}
