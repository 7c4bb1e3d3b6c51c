//! Rendering benchmark (one core): frames per second with RGB + semantic +
//! instance maps, at 64×128, 128×256 and 256×512, averaged over the four
//! environments and states along a drive.
//!
//! `cargo run --release -p parl-sim --example render_bench -- [FRAMES_PER_ENV]`
use std::hint::black_box;
use std::time::Instant;

use parl_sim::expert::Expert;
use parl_sim::render::{FrameBuffers, Renderer};
use parl_sim::world::World;

fn main() -> anyhow::Result<()> {
    let frames_per_env: usize = std::env::args().nth(1).map_or(Ok(2000), |s| s.parse())?;
    let envs = parl_sim::environments::all();
    let worlds: Vec<World> = envs.iter().map(|e| World::generate(e, 1, 2000.0)).collect();
    println!(
        "| resolution (H×W) | render only: frames/s | µs/frame | + labels and image copies: frames/s |"
    );
    println!("|---|---|---|---|");
    for (h, w) in [(64u32, 128u32), (128, 256), (256, 512)] {
        let n = (frames_per_env * 64 * 128 / (h * w) as usize).max(50);
        let mut renderer = Renderer::new(h, w);
        let mut buffers = FrameBuffers::new(h, w);
        let states: Vec<Vec<_>> = worlds
            .iter()
            .map(|wd| {
                (0..n)
                    .map(|i| wd.start_state(30.0 + 1.5 * (i % 1000) as f32))
                    .collect()
            })
            .collect();
        // Warm-up.
        renderer.render(&worlds[0], &states[0][0], 0, &mut buffers);
        let t = Instant::now();
        for (wd, st) in worlds.iter().zip(&states) {
            for (i, ego) in st.iter().enumerate() {
                renderer.render(wd, ego, i as u64, &mut buffers);
                black_box(&buffers);
            }
        }
        let render_s = t.elapsed().as_secs_f64();
        let t = Instant::now();
        for (wd, st) in worlds.iter().zip(&states) {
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
        let full_s = t.elapsed().as_secs_f64();
        let total = (n * worlds.len()) as f64;
        println!(
            "| {h}×{w} | {:.0} | {:.1} | {:.0} |",
            total / render_s,
            1e6 * render_s / total,
            total / full_s
        );
    }
    Ok(())
}
