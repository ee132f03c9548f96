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
    // A byte-order mark, which some editors write first, is no part of the first line.
    let text = text.strip_prefix('\u{feff}').unwrap_or(text);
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
            // clap's message up to its usage and tips, on one line: the first line alone
            // ("the following required arguments were not provided:") names nothing.
            let msg = e.to_string();
            let said: Vec<&str> = msg
                .lines()
                .map(str::trim)
                .take_while(|l| {
                    !l.starts_with("Usage:")
                        && !l.starts_with("tip:")
                        && !l.starts_with("For more information")
                })
                .filter(|l| !l.is_empty())
                .collect();
            let said = said.join(" ");
            format!("line {number}: {}", said.trim_start_matches("error: "))
        })?;
        if matches!(
            cli.command,
            Command::Watch { .. } | Command::Record { server: None, .. } | Command::Script { .. }
        ) {
            return Err(format!(
                "line {number}: watch, record --out and script cannot run inside a script"
            ));
        }
        // What the command line checks before connecting, checked here for every line:
        // a script fails before it sends anything.
        super::check(&cli.command).map_err(|e| format!("line {number}: {e}"))?;
        out.push(Line {
            number,
            at,
            command: cli.command,
        });
    }
    Ok(out)
}

/// Reads and parses a script file; every error names the file (and the line).
pub fn read(file: &str) -> Result<Vec<Line>, Error> {
    let bytes =
        std::fs::read(file).map_err(|e| Error::Invalid(format!("{file}: cannot read: {e}")))?;
    let text = String::from_utf8(bytes).map_err(|e| {
        let at = e.utf8_error().valid_up_to();
        let line = 1 + e.as_bytes()[..at].iter().filter(|&&b| b == b'\n').count();
        Error::Invalid(format!(
            "{file}: line {line}: not UTF-8 text (byte {at} of the file)"
        ))
    })?;
    parse(&text).map_err(|e| Error::Invalid(format!("{file}: {e}")))
}

/// Runs a script's parsed lines ([`read`]); a failure names the file and its line.
pub fn run_file(c: &mut Client, file: &str, lines: &[Line]) -> Result<(), Error> {
    // Every failure names its line (Ctrl-C excepted: it is nobody's line).
    run(c, lines).map_err(|(n, e)| match e {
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
    let mut looked = Instant::now();
    let mut result = Ok(());
    for line in lines {
        if let Err(e) = wait_until(c, &mut held, &mut looked, Some(start + line.at)) {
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
        if let Err(e) = wait_until(c, &mut held, &mut looked, None) {
            result = Err((lines.last().map_or(0, |l| l.number), e));
        }
    }
    for h in held.drain(..) {
        let _ = c.release(h.drag);
    }
    result
}

/// Waits until `when` (or until every timed drag ended, for None), keeping the held drags
/// refreshed and releasing those whose time is up. Once a second (`looked`) it asks whether
/// their particles are still in the scene, as `keel drag` does: a load that leaves one out
/// of range fails the script (a script's drag went on doing nothing, exit 0; found from
/// outside).
fn wait_until(
    c: &mut Client,
    held: &mut Vec<Held>,
    looked: &mut Instant,
    when: Option<Instant>,
) -> Result<(), Error> {
    let refresh = Duration::from_millis(DRAG_REFRESH_MS);
    loop {
        if !held.is_empty() && looked.elapsed() >= super::DRAG_LOOK {
            *looked = Instant::now();
            super::look_for_particles(c, held.iter().map(|h| h.drag.particle()))?;
        }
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
        // clap's whole complaint, naming what is missing (its first line names nothing).
        let set = parse("0s set").unwrap_err();
        assert!(
            set.contains("line 1") && set.contains("PATH=VALUE") && !set.contains("Usage"),
            "{set}"
        );
        // What the command line checks before connecting, checked at parse.
        for (line, says) in [
            ("0s pause\n+1s rate 0", "line 2: rate 0"),
            (
                "0s drag --particle 0 --force 1,0,0 --for soon",
                "line 1: --for",
            ),
            (
                "0s drag --particle 0 --to 0,0,0 --stiffness -1",
                "line 1: --stiffness",
            ),
            ("1e9 status", "from 0 to below 1e9 s"),
            ("+ status", "a duration is missing"),
            ("0s step abc", "line 1: invalid value 'abc'"),
            // A negative index is a bad index, not an unknown option.
            (
                "0s drag --particle -1 --force 1,0,0",
                "line 1: invalid value '-1' for '--particle",
            ),
        ] {
            let e = parse(line).unwrap_err();
            assert!(e.contains(says), "{line}: {e}");
        }
        // A byte-order mark is not part of the first line's time.
        assert_eq!(parse("\u{feff}0s pause\n").unwrap().len(), 1);
        let bad_value = parse("0s step abc").unwrap_err();
        assert!(!bad_value.contains("For more information"), "{bad_value}");
    }

    /// A file that is not UTF-8 names the line of its first bad byte.
    #[test]
    fn a_file_that_is_not_utf8_names_its_line() {
        let dir = std::env::temp_dir().join(format!("keel-script-utf8-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        let f = dir.join("bad.keel");
        std::fs::write(&f, b"0s pause\n# caf\xe9\n+1s resume\n").unwrap();
        let e = read(f.to_str().unwrap()).unwrap_err().to_string();
        assert!(e.contains("line 2: not UTF-8"), "{e}");
        std::fs::remove_dir_all(&dir).unwrap();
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
