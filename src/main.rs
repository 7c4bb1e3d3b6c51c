//! `parl`: runs PARL's server and robots together over loopback gRPC.

use clap::Parser;

/// Peer-Assisted Robotic Learning.
#[derive(Debug, Parser)]
#[command(version, about)]
struct Cli {}

fn main() {
    let _cli = Cli::parse();
}
