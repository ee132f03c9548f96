use clap::{Parser, Subcommand};

use keel_server::headless::{simulate, SimulateArgs};
use keel_server::runtime::{run, RunArgs};
#[cfg(feature = "study")]
use keel_server::study::{study, StudyArgs};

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
    /// Studies of the integrators: `study accuracy` (built with --features study).
    #[cfg(feature = "study")]
    Study(StudyArgs),
}

fn main() {
    let cli = Cli::parse();
    let result = match &cli.command {
        Command::Simulate(args) => simulate(args),
        Command::Run(args) => run(args),
        #[cfg(feature = "study")]
        Command::Study(args) => study(args),
    };
    if let Err(e) = result {
        eprintln!("keel-server: {e}");
        std::process::exit(1);
    }
}
