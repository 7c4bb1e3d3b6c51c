//! `parl`: runs PARL's server and robots together over loopback gRPC.

use clap::{Parser, Subcommand};

mod demo;
// Wired into `parl experiment` by the experiment branch; until then only
// its tests use it.
#[allow(dead_code)]
pub mod experiment;

/// Peer-Assisted Robotic Learning.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Run the PARL server (same flags as `parl-server serve`).
    Serve(parl_server::ServeArgs),
    /// One PARL round on loopback with 3 simulated robots, and a report.
    Demo(demo::DemoArgs),
}

fn main() -> anyhow::Result<()> {
    parl_server::tune_allocator();
    tokio::runtime::Runtime::new()?.block_on(run())
}

async fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    parl_server::init_tracing(false);
    match cli.command {
        Command::Serve(args) => {
            let config = parl_server::Config::load(&args)?;
            let listener = tokio::net::TcpListener::bind(config.listen).await?;
            // On stdout so scripts and tests started with port 0 learn the port.
            println!("parl-server listening on {}", listener.local_addr()?);
            parl_server::serve_on(listener, config, parl_server::shutdown_signal()).await?;
        }
        Command::Demo(args) => demo::run(args).await?,
    }
    Ok(())
}
