//! Stand-alone host of `client/src/sim_cmd.rs` (the `parl-client sim` CLI) so it
//! can be built and tried inside this crate: `cargo run -p parl-sim --example
//! sim_cli -- list`.
#[path = "../../client/src/sim_cmd.rs"]
mod sim_cmd;

use clap::Parser;

#[derive(Debug, Parser)]
#[command(name = "sim")]
struct Cli {
    #[command(flatten)]
    sim: sim_cmd::SimArgs,
}

fn main() -> anyhow::Result<()> {
    sim_cmd::run(Cli::parse().sim)
}
