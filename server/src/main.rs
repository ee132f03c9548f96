use clap::{Parser, Subcommand};

use keel_server::headless::{simulate, SimulateArgs};

/// Keel: an interactive physics server stepping particles with implicit integration.
#[derive(Parser)]
#[command(name = "keel-server", version)]
struct Cli {
    #[command(subcommand)]
    command: Command,
}

#[derive(Subcommand)]
enum Command {
    /// Run a scene headless and write its states (JSON lines or CSV).
    Simulate(SimulateArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(args) => simulate(args),
    };
    if let Err(e) = result {
        eprintln!("keel-server: {e}");
        std::process::exit(1);
    }
}
