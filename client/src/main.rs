//! `keel`: the command-line client of a Keel server. Every command exits non-zero with a
//! message on stderr when the server refuses it, is not there, or goes away.

mod cli;

use clap::Parser;

fn main() {
    let args = cli::Cli::parse();
    if let Err(e) = cli::run(args) {
        eprintln!("keel: {e}");
        std::process::exit(1);
    }
}
