//! Quality of the DAT models on the world (`parl-sim`) at 64×128 (issue 3, "Quality"): each
//! part trains one network on world data and measures it on held-out frames, printing Markdown
//! tables (also written to `<out>/<part>.md`) and PNGs for a person to look at.
//!
//! ```text
//! cargo run --release -p parl-dat --example quality -- segmenter  [--frames 200 --epochs 8 ...]
//! cargo run --release -p parl-dat --example quality -- generator  [--preset tiny|two_core ...]
//! cargo run --release -p parl-dat --example quality -- policy     [--frames 2000 --epochs 10 ...]
//! cargo run --release -p parl-dat --example quality -- where-what [--frames 150 --epochs 20 ...]
//! ```
//!
//! `--help` on each part lists its sizes; `docs/quality.md` has the measured numbers.

mod epoch;
mod filter;
mod generator;
mod policy;
mod report;
mod segmenter;
mod where_what;
mod world;

use std::path::PathBuf;

use anyhow::Result;
use clap::{Parser, Subcommand};

#[derive(Debug, Parser)]
#[command(about = "Measures the DAT models' quality on the world at 64x128")]
struct Cli {
    /// Directory for the tables (`<part>.md`) and images.
    #[arg(long, global = true, default_value = "target/quality")]
    out: PathBuf,
    /// Seeds the worlds, the initialisation and the shuffling.
    #[arg(long, global = true, default_value_t = 1)]
    seed: u64,
    #[command(subcommand)]
    part: Part,
}

#[derive(Debug, Subcommand)]
enum Part {
    /// Segmenter mIoU and per-class IoU on held-out frames.
    Segmenter(segmenter::SegmenterArgs),
    /// Generator L1 on held-out maps per epoch and a visual grid.
    Generator(generator::GeneratorArgs),
    /// The quality filter: D_j's scores on good and degraded paintings, threshold rules.
    Filter(filter::FilterArgs),
    /// PilotNet torque MAE on its own and on every other environment.
    Policy(policy::PolicyArgs),
    /// Where/What insertion plausibility on world maps.
    WhereWhat(where_what::WhereWhatArgs),
}

fn main() -> Result<()> {
    let cli = Cli::parse();
    let command = std::env::args().skip(1).collect::<Vec<_>>().join(" ");
    let command = format!("cargo run --release -p parl-dat --example quality -- {command}");
    let name = match &cli.part {
        Part::Segmenter(_) => "segmenter".to_string(),
        Part::Generator(a) => format!("generator_{}", a.preset),
        Part::Filter(a) => format!("filter_{}_{}", a.preset, a.env),
        Part::Policy(a) => format!("policy_{}", a.env),
        Part::WhereWhat(_) => "where_what".to_string(),
    };
    let mut report = report::Report::new(&cli.out, &name, &command)?;
    report.note(&format!(
        "threads: {} (candle), load average at start: {}",
        candle_core::utils::get_num_threads(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    ));
    let t0 = std::time::Instant::now();
    match &cli.part {
        Part::Segmenter(a) => segmenter::run(a, cli.seed, &mut report)?,
        Part::Generator(a) => generator::run(a, cli.seed, &mut report)?,
        Part::Filter(a) => filter::run(a, cli.seed, &mut report)?,
        Part::Policy(a) => policy::run(a, cli.seed, &mut report)?,
        Part::WhereWhat(a) => where_what::run(a, cli.seed, &mut report)?,
    }
    report.note(&format!(
        "\ntotal {:.0} s; load average at the end: {}",
        t0.elapsed().as_secs_f32(),
        std::fs::read_to_string("/proc/loadavg")
            .unwrap_or_default()
            .trim()
    ));
    report.finish()
}
