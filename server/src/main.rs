use clap::{Parser, Subcommand};

use keel_server::headless::{simulate, SimulateArgs};
use keel_server::record::replay::{self, ReplayArgs};
use keel_server::runtime::{run, RunArgs};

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
    /// Run the interactive server: step a scene at a fixed rate and serve it over iceoryx2.
    Run(RunArgs),
    /// Re-run a recording (`run --record FILE`) headless and check every tick's state hash:
    /// prints `identical: N ticks` (exit 0) or the first tick that differs (exit 1).
    Replay(ReplayArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(args) => simulate(args),
        Command::Run(args) => run(args),
        Command::Replay(args) => match replay::run(args) {
            Ok(true) => Ok(()),
            Ok(false) => std::process::exit(1),
            Err(e) => Err(e),
        },
    };
    if let Err(e) = result {
        eprintln!("keel-server: {e}");
        std::process::exit(1);
    }
}
