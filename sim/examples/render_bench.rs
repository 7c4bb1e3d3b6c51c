//! Rendering benchmark (one thread): frames per second with RGB + semantic +
//! instance maps, at 64×128, 128×256 and 256×512, over the four environments
//! and states along a drive.
//!
//! Two rates per row: per wall-clock second, and per second of this thread's
//! CPU time (Linux `/proc/thread-self/schedstat`), which is what one core
//! delivers even when other processes share the machine.
//!
//! `cargo run --release -p parl-sim --example render_bench -- [FRAMES_PER_ENV]`
use std::hint::black_box;
use std::time::Instant;

use parl_sim::expert::Expert;
use parl_sim::render::{FrameBuffers, Renderer};
use parl_sim::world::{EgoState, World};

/// CPU time of the calling thread (s), if the kernel reports it.
fn thread_cpu_seconds() -> Option<f64> {
    let text = std::fs::read_to_string("/proc/thread-self/schedstat").ok()?;
    let ns: f64 = text.split_whitespace().next()?.parse().ok()?;
    Some(ns * 1e-9)
}

/// (wall seconds, CPU seconds) of `f`.
fn timed(f: impl FnOnce()) -> (f64, Option<f64>) {
    let cpu0 = thread_cpu_seconds();
    let t = Instant::now();
    f();
    let wall = t.elapsed().as_secs_f64();
    (
        wall,
        cpu0.and_then(|c0| thread_cpu_seconds().map(|c1| c1 - c0)),
    )
}

fn rate(n: f64, s: Option<f64>) -> String {
    s.map_or("n/a".into(), |s| format!("{:.0}", n / s))
}

fn states(world: &World, n: usize) -> Vec<EgoState> {
    (0..n)
        .map(|i| world.start_state(30.0 + 1.5 * (i % 1000) as f32))
        .collect()
}

fn main() -> anyhow::Result<()> {
    let frames_per_env: usize = std::env::args().nth(1).map_or(Ok(2000), |s| s.parse())?;
    let envs = parl_sim::environments::all();
    let worlds: Vec<World> = envs.iter().map(|e| World::generate(e, 1, 2000.0)).collect();
    println!(
        "| resolution (H×W) | frames/s (wall) | frames/s (thread CPU) | µs/frame (CPU) | + expert label, task, image copies: frames/s (CPU) |"
    );
    println!("|---|---|---|---|---|");
    for (h, w) in [(64u32, 128u32), (128, 256), (256, 512)] {
        let n = (frames_per_env * 64 * 128 / (h * w) as usize).max(50);
        let mut renderer = Renderer::new(h, w);
        let mut buffers = FrameBuffers::new(h, w);
        let all: Vec<Vec<EgoState>> = worlds.iter().map(|wd| states(wd, n)).collect();
        renderer.render(&worlds[0], &all[0][0], 0, &mut buffers);
        let (wall, cpu) = timed(|| {
            for (wd, st) in worlds.iter().zip(&all) {
                for (i, ego) in st.iter().enumerate() {
                    renderer.render(wd, ego, i as u64, &mut buffers);
                    black_box(&buffers);
                }
            }
        });
        let (_, cpu_full) = timed(|| {
            for (wd, st) in worlds.iter().zip(&all) {
                for (i, ego) in st.iter().enumerate() {
                    renderer.render(wd, ego, i as u64, &mut buffers);
                    let label = (Expert::default().torque(wd, ego), wd.task_at(ego));
                    black_box((
                        buffers.rgb.clone(),
                        buffers.semantic.clone(),
                        buffers.instance.clone(),
                        label,
                    ));
                }
            }
        });
        let total = (n * worlds.len()) as f64;
        println!(
            "| {h}×{w} | {:.0} | {} | {} | {} |",
            total / wall,
            rate(total, cpu),
            cpu.map_or("n/a".into(), |c| format!("{:.1}", 1e6 * c / total)),
            rate(total, cpu_full)
        );
    }
    println!();
    println!("| environment (64×128) | frames/s (wall) | frames/s (thread CPU) |");
    println!("|---|---|---|");
    let mut renderer = Renderer::new(64, 128);
    let mut buffers = FrameBuffers::new(64, 128);
    for wd in &worlds {
        let st = states(wd, frames_per_env);
        let (wall, cpu) = timed(|| {
            for (i, ego) in st.iter().enumerate() {
                renderer.render(wd, ego, i as u64, &mut buffers);
                black_box(&buffers);
            }
        });
        let n = frames_per_env as f64;
        println!(
            "| {} | {:.0} | {} |",
            wd.environment.name,
            n / wall,
            rate(n, cpu)
        );
    }
    Ok(())
}
