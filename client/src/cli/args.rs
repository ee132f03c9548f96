//! Command-line arguments, shared by the CLI and the script lines.

use std::time::Duration;

use clap::{Args, Parser, Subcommand};
use keel_proto::DEFAULT_NAMESPACE;

/// The Keel client: drag particles, control and watch a running keel-server.
#[derive(Debug, Parser)]
#[command(name = "keel", version)]
pub struct Cli {
    /// The server's namespace.
    #[arg(long, global = true, default_value = DEFAULT_NAMESPACE)]
    pub namespace: String,
    /// How long to wait for the server when connecting (e.g. 500ms, 2s).
    #[arg(long, global = true, default_value = "2s", allow_hyphen_values = true)]
    pub timeout: String,
    #[command(subcommand)]
    pub command: Command,
}

#[derive(Debug, Subcommand)]
pub enum Command {
    /// Print the states as JSON lines (tick, step, t, positions, velocities).
    Watch {
        /// Print the stats instead, one JSON line per tick.
        #[arg(long)]
        stats: bool,
        /// Stop after N lines.
        #[arg(long)]
        count: Option<u64>,
    },
    /// Drag a particle: a constant force or a spring to a point, for a while or until Ctrl-C.
    Drag(DragArgs),
    /// Stop stepping (the state stays published).
    Pause,
    /// Step again at the tick rate (cuts a running `step` short).
    Resume,
    /// Advance exactly N ticks while paused.
    Step { n: u64 },
    /// Back to the scene's initial state.
    Reset,
    /// Load a scene file.
    Load { file: String },
    /// Set a scene value by dotted path, e.g. integrator.dt=0.01.
    Set {
        #[arg(value_name = "PATH=VALUE")]
        path_value: String,
    },
    /// Change the tick rate (Hz).
    Rate {
        #[arg(allow_negative_numbers = true)]
        hz: f64,
    },
    /// Print the server's status.
    Status,
    /// Ask the server to shut down.
    Shutdown,
    /// Write the states to a file as JSON lines (`--out FILE`), or have the server record
    /// the session for a bit-exact replay (`record start FILE`, `record stop`).
    #[command(args_conflicts_with_subcommands = true, subcommand_negates_reqs = true)]
    Record {
        /// The file the states are written to, one JSON line a state (as `keel watch`
        /// prints them), created or replaced.
        #[arg(long, required = true)]
        out: Option<String>,
        /// Stop after this long (e.g. 2s); default: until Ctrl-C.
        #[arg(long, allow_hyphen_values = true)]
        duration: Option<String>,
        #[command(subcommand)]
        server: Option<ServerRecord>,
    },
    /// Run a timed list of commands (see docs/script.md).
    Script { file: String },
}

/// The server's own recording (docs/record.md).
#[derive(Debug, Subcommand)]
pub enum ServerRecord {
    /// The server records the session to FILE (a path on the server's machine; MCAP).
    Start { file: String },
    /// The server ends its recording.
    Stop,
}

#[derive(Debug, Clone, Args)]
pub struct DragArgs {
    /// The particle's index, from 0 (a negative one is named as not an index, not taken for
    /// an option).
    #[arg(long, allow_negative_numbers = true)]
    pub particle: u64,
    /// A constant force FX,FY,FZ (N).
    #[arg(long, allow_hyphen_values = true, conflicts_with = "to")]
    pub force: Option<String>,
    /// A spring pulling the particle to X,Y,Z.
    #[arg(long, allow_hyphen_values = true)]
    pub to: Option<String>,
    /// Spring stiffness per unit mass (1/s^2), with --to.
    #[arg(long, requires = "to", allow_negative_numbers = true)]
    pub stiffness: Option<f64>,
    /// How long to hold the drag (e.g. 500ms, 2s); default: until Ctrl-C.
    #[arg(long = "for", allow_hyphen_values = true)]
    pub r#for: Option<String>,
}

type Effect = (Option<[f64; 3]>, Option<[f64; 3]>);

impl DragArgs {
    /// (force, target): exactly one is set.
    pub fn effect(&self) -> Result<Effect, String> {
        // What can be judged without the server, judged before connecting to it.
        if let Some(k) = self.stiffness.filter(|k| !(*k > 0.0 && k.is_finite())) {
            return Err(format!("--stiffness {k}: must be a finite number > 0"));
        }
        if let Some(d) = &self.r#for {
            parse_duration(d).map_err(|e| format!("--for: {e}"))?;
        }
        if self.stiffness.is_some() && self.to.is_none() {
            return Err("--stiffness is a spring's (with --to X,Y,Z), not a force's".into());
        }
        match (&self.force, &self.to) {
            (Some(f), None) => Ok((Some(parse_vec("--force", f)?), None)),
            (None, Some(t)) => Ok((None, Some(parse_vec("--to", t)?))),
            _ => Err("drag needs one of --force FX,FY,FZ or --to X,Y,Z".into()),
        }
    }
}

pub fn parse_vec(name: &str, s: &str) -> Result<[f64; 3], String> {
    let parts: Vec<&str> = s.split(',').map(str::trim).collect();
    let bad = || format!("{name} `{s}`: expected three finite numbers X,Y,Z");
    if parts.len() != 3 {
        return Err(bad());
    }
    let mut v = [0.0; 3];
    for (x, p) in v.iter_mut().zip(&parts) {
        *x = p.parse::<f64>().map_err(|_| bad())?;
        if !x.is_finite() {
            return Err(bad());
        }
    }
    Ok(v)
}

/// `500ms`, `2s`, `1.5s`, `1m`, or a bare number of seconds.
pub fn parse_duration(s: &str) -> Result<Duration, String> {
    let t = s.trim();
    if t.starts_with("--") {
        // The options that take a duration accept values starting with '-' (so that -1s
        // reaches this check): a flag here is the next option, taken for a missing value.
        return Err(format!(
            "`{t}` is not a duration (is the option's value missing?)"
        ));
    }
    if t.is_empty() {
        return Err("a duration is missing (like 500ms, 2s, 1m)".into());
    }
    let (num, scale) = if let Some(n) = t.strip_suffix("ms") {
        (n, 1e-3)
    } else if let Some(n) = t.strip_suffix('s') {
        (n, 1.0)
    } else if let Some(n) = t.strip_suffix('m') {
        (n, 60.0)
    } else {
        (t, 1.0)
    };
    let v: f64 = num
        .trim()
        .parse()
        .map_err(|_| format!("`{s}` is not a duration (like 500ms, 2s, 1m)"))?;
    let secs = v * scale;
    if !(0.0..1e9).contains(&secs) {
        return Err(format!(
            "`{s}` is not a duration from 0 to below 1e9 s (about 31 years)"
        ));
    }
    Ok(Duration::from_secs_f64(secs))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn durations_and_vectors() {
        assert_eq!(parse_duration("500ms").unwrap(), Duration::from_millis(500));
        assert_eq!(parse_duration("2s").unwrap(), Duration::from_secs(2));
        assert_eq!(parse_duration("1.5").unwrap(), Duration::from_millis(1500));
        assert_eq!(parse_duration("1m").unwrap(), Duration::from_secs(60));
        assert!(parse_duration("-1s").is_err());
        assert!(parse_duration("soon").is_err());
        assert_eq!(parse_vec("v", "1,-2, 3e1").unwrap(), [1.0, -2.0, 30.0]);
        assert!(parse_vec("v", "1,2").is_err());
        assert!(parse_vec("v", "1,nan,2").is_err());
    }

    /// An empty `record start` path is named before connecting (made absolute it was the
    /// directory, refused by the server as `/cwd/: not a regular file`).
    #[test]
    fn an_empty_recording_path_is_named_before_connecting() {
        use clap::Parser;
        let cli = Cli::try_parse_from(["keel", "record", "start", ""]).expect("parsed");
        let e = crate::cli::check(&cli.command).unwrap_err();
        assert!(e.contains("record start: FILE is empty"), "{e}");
    }

    /// A negative number given to an option reaches its own check, which names it, rather
    /// than clap's "unexpected argument '-1' found".
    #[test]
    fn negative_numbers_reach_the_options_own_checks() {
        use clap::Parser;
        let drag = |args: &[&str]| match Cli::try_parse_from(args).expect("parsed").command {
            Command::Drag(d) => d.effect().unwrap_err(),
            c => panic!("{c:?}"),
        };
        let e = drag(&[
            "keel",
            "drag",
            "--particle",
            "0",
            "--to",
            "1,2,3",
            "--stiffness",
            "-1",
        ]);
        assert!(e.contains("--stiffness -1"), "{e}");
        let e = drag(&[
            "keel",
            "drag",
            "--particle",
            "0",
            "--force",
            "1,0,0",
            "--for",
            "-1s",
        ]);
        assert!(e.starts_with("--for:"), "{e}");
        let cli = Cli::try_parse_from(["keel", "--timeout", "-1s", "status"]).expect("parsed");
        assert!(parse_duration(&cli.timeout).is_err());
        let e = drag(&[
            "keel",
            "drag",
            "--particle",
            "0",
            "--force",
            "1,0,0",
            "--stiffness",
            "5",
        ]);
        assert!(e.starts_with("--stiffness is a spring's"), "{e}");
        let cli = Cli::try_parse_from(["keel", "rate", "-5"]).expect("parsed");
        assert!(matches!(cli.command, Command::Rate { hz } if hz == -5.0));
        // Judged before connecting: no server runs in this namespace.
        let args = [
            "keel",
            "--namespace",
            "keel-no-server-here",
            "--timeout",
            "1s",
        ];
        let cli = Cli::try_parse_from(args.into_iter().chain(["watch", "--count", "0"])).unwrap();
        match super::super::run(cli) {
            Err(keel_client::Error::Invalid(e)) => assert!(e.contains("--count 0"), "{e}"),
            r => panic!("watch --count 0: {r:?}"),
        }
        for rate in ["-5", "0", "20000", "NaN"] {
            let args = [
                "keel",
                "--namespace",
                "keel-no-server-here",
                "--timeout",
                "1s",
            ];
            let cli = Cli::try_parse_from(args.into_iter().chain(["rate", rate])).expect("parsed");
            match super::super::run(cli) {
                Err(keel_client::Error::Invalid(e)) => {
                    assert!(e.contains("must be between 0.1 and 10000 Hz"), "{e}")
                }
                r => panic!("rate {rate}: {r:?}"),
            }
        }
    }
}
