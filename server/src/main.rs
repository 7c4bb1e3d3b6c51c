//! `parl-server serve`: the PARL cloud.

use clap::{Parser, Subcommand};
use parl_server::{LogFormat, ServeArgs};

/// PARL cloud server.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {
    /// How logs are written on stderr.
    #[arg(long, global = true, value_enum, default_value_t = LogFormat::Text)]
    log_format: LogFormat,
    /// The same as `--log-format json` (kept for scripts that use it).
    #[arg(long, global = true, hide = true)]
    log_json: bool,
    #[command(subcommand)]
    command: Command,
}

#[derive(Debug, Subcommand)]
enum Command {
    /// Serve the parl.v1 gRPC services until SIGINT/SIGTERM.
    Serve(ServeArgs),
}

fn main() -> anyhow::Result<()> {
    parl_server::tune_allocator();
    tokio::runtime::Runtime::new()?.block_on(run())
}

async fn run() -> anyhow::Result<()> {
    let cli = Cli::parse();
    parl_server::init_tracing(if cli.log_json {
        LogFormat::Json
    } else {
        cli.log_format
    });
    match cli.command {
        Command::Serve(args) => parl_server::serve_command(&args).await?,
    }
    Ok(())
}
