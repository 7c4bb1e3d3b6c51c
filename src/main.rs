//! `parl`: runs PARL's server and robots together over loopback gRPC
//! (`parl demo`: one round; `parl experiment`: the paper's comparisons).

use clap::{Parser, Subcommand};

mod demo;
mod experiment;
mod fidelity;
mod progress;

/// Peer-Assisted Robotic Learning.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// How logs are written on stderr.
    #[arg(long, global = true, value_enum, default_value_t = parl_server::LogFormat::Text)]
    log_format: parl_server::LogFormat,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the PARL server (same flags as `parl-server serve`).
    Serve(parl_server::ServeArgs),
    /// One PARL round on loopback with 3 simulated robots, and a report.
    Demo(demo::DemoArgs),
    /// The paper's comparisons over many rounds and seeds, with a report.
    Experiment(experiment::ExperimentArgs),
}

fn main() -> anyhow::Result<()> {
    parl_server::tune_allocator();
    tokio::runtime::Runtime::new()?.block_on(run())
}

async fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    match cli.command {
        // A line per robot on a terminal (see `progress`); the server logs plainly.
        Command::Demo(_) | Command::Experiment(_) => progress::init_tracing(cli.log_format),
        Command::Serve(_) => parl_server::init_tracing(cli.log_format),
    }
    match cli.command {
        Command::Serve(args) => parl_server::serve_command(&args).await?,
        Command::Demo(args) => demo::run(args).await?,
        Command::Experiment(args) => experiment::run(args).await?,
    }
    Ok(())
}
