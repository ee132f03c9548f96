//! `keel script FILE`: the scripted client. Each line is `TIME COMMAND [ARGS]`, TIME being
//! absolute from the start (`1.5s`) or after the previous line (`+500ms`); COMMAND is any
//! `keel` command but watch, record --out and script. Drags run alongside later lines. The format
//! is documented in docs/script.md.

use std::time::{Duration, Instant};

use clap::Parser;
use keel_client::{Client, Drag, Error};
use keel_proto::DRAG_REFRESH_MS;

use super::args::{parse_duration, Cli, Command};

#[derive(Debug)]
pub struct Line {
    pub number: usize,
    pub at: Duration,
    pub command: Command,
}

/// Parses a script; every error names its line.
pub fn parse(text: &str) -> Result<Vec<Line>, String> {
    let mut out = Vec::new();
    let mut last = Duration::ZERO;
    for (i, raw) in text.lines().enumerate() {
        let number = i + 1;
        let line = raw.split('#').next().unwrap_or("").trim();
        if line.is_empty() {
            continue;
        }
        let mut words = line.split_whitespace();
        let time = words.next().unwrap_or("");
        let at = match time.strip_prefix('+') {
            Some(rel) => last + parse_duration(rel).map_err(|e| format!("line {number}: {e}"))?,
            None => parse_duration(time).map_err(|e| format!("line {number}: {e}"))?,
        };
        if at < last {
            return Err(format!(
                "line {number}: {time} is before the previous line ({last:?})"
            ));
        }
        last = at;
        let words: Vec<&str> = words.collect();
        // The script's connection is the one of `keel script` itself: a line's own would
        // be parsed and then ignored.
        if let Some(w) = words.iter().find(|w| {
            ["--namespace", "--timeout"]
                .iter()
                .any(|o| **w == *o || w.starts_with(&format!("{o}=")))
        }) {
            return Err(format!(
                "line {number}: {w} belongs to `keel script` itself (`keel --namespace NS \
                 script FILE`), not to a line"
            ));
        }
        if words.is_empty() {
            return Err(format!(
                "line {number}: a time ({time}) with no command after it, e.g. `{time} pause`"
            ));
        }
        let argv = std::iter::once("keel").chain(words);
        let cli = Cli::try_parse_from(argv).map_err(|e| {
            use clap::error::ErrorKind;
            if matches!(
                e.kind(),
                ErrorKind::DisplayHelp
                    | ErrorKind::DisplayVersion
                    | ErrorKind::DisplayHelpOnMissingArgumentOrSubcommand
                    | ErrorKind::MissingSubcommand
            ) {
                // clap's text here is the help or the version, not an error message.
                return format!("line {number}: no command (help and version are not commands)");
            }
            let msg = e.to_string();
            let first = msg
                .lines()
                .next()
                .unwrap_or("")
                .trim_start_matches("error: ");
            format!("line {number}: {first}")
        })?;
        if matches!(
            cli.command,
            Command::Watch { .. } | Command::Record { server: None, .. } | Command::Script { .. }
        ) {
            return Err(format!(
                "line {number}: watch, record --out and script cannot run inside a script"
            ));
        }
        if let Command::Drag(d) = &cli.command {
            d.effect().map_err(|e| format!("line {number}: {e}"))?;
        }
        out.push(Line {
            number,
            at,
            command: cli.command,
        });
    }
    Ok(out)
}

pub fn run_file(c: &mut Client, file: &str) -> Result<(), Error> {
    let text = std::fs::read_to_string(file)
        .map_err(|e| Error::Invalid(format!("{file}: cannot read: {e}")))?;
    let lines = parse(&text).map_err(|e| Error::Invalid(format!("{file}: {e}")))?;
    // Every failure names its line (Ctrl-C excepted: it is nobody's line).
    run(c, &lines).map_err(|(n, e)| match e {
        Error::Refused(m) => Error::Refused(format!("{file}: line {n}: {m}")),
        Error::Interrupted => Error::Interrupted,
        // The CLI prints it and exits 1, as for the error itself.
        other => Error::Invalid(format!("{file}: line {n}: {other}")),
    })
}

/// Drags the script holds, with when they end (None: at the end of the script).
struct Held {
    drag: Drag,
    until: Option<Instant>,
}

/// Runs the lines on their timeline; stops at the first failing line (its number returned).
pub fn run(c: &mut Client, lines: &[Line]) -> Result<(), (usize, Error)> {
    let start = Instant::now();
    let mut held: Vec<Held> = Vec::new();
    let mut result = Ok(());
    for line in lines {
        if let Err(e) = wait_until(c, &mut held, Some(start + line.at)) {
            result = Err((line.number, e));
            break;
        }
        let r = match &line.command {
            Command::Drag(d) => {
                let until = d
                    .r#for
                    .as_deref()
                    .map(parse_duration)
                    .transpose()
                    .map_err(Error::Invalid);
                until.and_then(|u| {
                    let drag = super::start_drag(c, d)?;
                    let until = u.map(|u| Instant::now() + u);
                    // Held through the later lines' own waits too (a long `step`), and ended
                    // at its time there if that comes first.
                    c.keep_refreshed(&drag, until);
                    held.push(Held { drag, until });
                    Ok(())
                })
            }
            other => super::execute(c, other),
        };
        if let Err(e) = r {
            result = Err((line.number, e));
            break;
        }
    }
    // Timed drags run out; the others end with the script.
    if result.is_ok() {
        if let Err(e) = wait_until(c, &mut held, None) {
            result = Err((lines.last().map_or(0, |l| l.number), e));
        }
    }
    for h in held.drain(..) {
        let _ = c.release(h.drag);
    }
    result
}

/// Waits until `when` (or until every timed drag ended, for None), keeping the held drags
/// refreshed and releasing those whose time is up.
fn wait_until(c: &mut Client, held: &mut Vec<Held>, when: Option<Instant>) -> Result<(), Error> {
    let refresh = Duration::from_millis(DRAG_REFRESH_MS);
    loop {
        let now = Instant::now();
        let mut i = 0;
        while i < held.len() {
            if held[i].until.is_some_and(|u| u <= now) {
                let h = held.swap_remove(i);
                c.release(h.drag)?;
            } else {
                i += 1;
            }
        }
        let target = match when {
            Some(w) => w,
            None => match held.iter().filter_map(|h| h.until).max() {
                Some(u) => u,
                None => return Ok(()),
            },
        };
        if now >= target {
            return Ok(());
        }
        let next_end = held.iter().filter_map(|h| h.until).min();
        let mut wake = target.min(now + refresh);
        if let Some(e) = next_end {
            wake = wake.min(e);
        }
        if !c.idle(wake - now)? {
            return Err(Error::Interrupted);
        }
        for h in held.iter_mut() {
            c.refresh(&mut h.drag)?;
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn parses_times_and_commands() {
        let s = parse(
            "# a script\n0s pause\n+500ms step 10\n2s drag --particle 0 --force 1,0,0 --for 1s\n\n3 resume # go\n",
        )
        .unwrap();
        assert_eq!(s.len(), 4);
        assert_eq!(s[1].at, Duration::from_millis(500));
        assert!(matches!(s[1].command, Command::Step { n: 10 }));
        assert_eq!(s[3].at, Duration::from_secs(3));
        assert_eq!(s[3].number, 6);
    }

    #[test]
    fn refuses_bad_lines() {
        assert!(parse("1s frobnicate").unwrap_err().starts_with("line 1"));
        assert!(parse("2s pause\n1s resume").unwrap_err().contains("line 2"));
        assert!(parse("soon pause").is_err());
        // A time alone, or with only options, names what is missing (not clap's help text).
        let alone = parse("0s").unwrap_err();
        assert!(
            alone.contains("line 1") && alone.contains("no command"),
            "{alone}"
        );
        let help = parse("+1s --help").unwrap_err();
        assert!(
            help.contains("line 1") && help.contains("no command"),
            "{help}"
        );
        let ns = parse("1s --namespace x").unwrap_err();
        assert!(
            ns.contains("line 1") && !ns.contains("drag particles"),
            "{ns}"
        );
        // A line's own connection options would be ignored: refused, named.
        for line in [
            "0s status --namespace other",
            "0s --namespace other status",
            "0s status --timeout=200ms",
        ] {
            let e = parse(line).unwrap_err();
            assert!(
                e.starts_with("line 1: --") && e.contains("belongs to `keel script` itself"),
                "{line}: {e}"
            );
        }
        assert!(parse("0s watch").is_err());
        assert!(parse("0s drag --particle 0")
            .unwrap_err()
            .contains("--force"));
        assert!(parse("0s record --out x.jsonl")
            .unwrap_err()
            .contains("record --out"));
    }

    #[test]
    fn the_servers_recording_can_be_started_and_stopped_in_a_script() {
        let s = parse(
            "0s record start /tmp/s.mcap
+1s record stop
",
        )
        .unwrap();
        assert!(matches!(
            &s[0].command,
            Command::Record { server: Some(crate::cli::args::ServerRecord::Start { file }), .. }
                if file == "/tmp/s.mcap"
        ));
        assert!(matches!(
            &s[1].command,
            Command::Record {
                server: Some(crate::cli::args::ServerRecord::Stop),
                ..
            }
        ));
        // On the command line, `record` alone is refused by clap (it needs --out or a
        // subcommand).
        assert!(Cli::try_parse_from(["keel", "record"]).is_err());
        assert!(Cli::try_parse_from(["keel", "record", "--out", "f", "stop"]).is_err());
    }
}
