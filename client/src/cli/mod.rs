//! The CLI's commands: parsing ([`Cli`]), running them against a [`Client`], and the JSON
//! lines they print ([`json`]). `script` ([`script`]) runs the same commands on a timeline.

pub mod args;
pub mod json;
pub mod script;

use std::io::{BufWriter, Write};
use std::time::{Duration, Instant};

use keel_client::{Client, Drag, Error};
use keel_proto::DRAG_REFRESH_MS;

pub use args::{Cli, Command, DragArgs};

pub fn run(cli: Cli) -> Result<(), Error> {
    let timeout = args::parse_duration(&cli.timeout).map_err(Error::Invalid)?;
    check(&cli.command).map_err(Error::Invalid)?;
    // A script is read and parsed whole before connecting: a missing file or a syntax
    // error needs no server, and sends nothing.
    let script = match &cli.command {
        Command::Script { file } => Some(script::read(file)?),
        _ => None,
    };
    // Ctrl-C must end a drag with a release, not kill the process mid-drag.
    let mut c = Client::connect_with(&cli.namespace, timeout, true)?;
    match (&cli.command, script) {
        (Command::Script { file }, Some(lines)) => script::run_file(&mut c, file, &lines),
        (cmd, _) => execute(&mut c, cmd),
    }
}

/// What can be checked of a command before connecting (on the command line, and for each
/// line of a script when it is parsed).
pub fn check(cmd: &Command) -> Result<(), String> {
    if let Command::Drag(d) = cmd {
        d.effect()?;
        if let Some(f) = &d.r#for {
            args::parse_duration(f).map_err(|e| format!("--for: {e}"))?;
        }
    }
    if let Command::Watch { count: Some(0), .. } = cmd {
        return Err("--count 0: must be at least 1 (no --count: until Ctrl-C)".into());
    }
    if let Command::Rate { hz } = cmd {
        use keel_proto::{MAX_RATE_HZ, MIN_RATE_HZ};
        if !(MIN_RATE_HZ..=MAX_RATE_HZ).contains(hz) {
            return Err(format!(
                "rate {hz}: must be between {MIN_RATE_HZ} and {MAX_RATE_HZ} Hz"
            ));
        }
    }
    if let Command::Record {
        duration: Some(d), ..
    } = cmd
    {
        args::parse_duration(d).map_err(|e| format!("--duration: {e}"))?;
    }
    if let Command::Record {
        server: Some(args::ServerRecord::Start { file }),
        ..
    } = cmd
    {
        if file.trim().is_empty() {
            // Made absolute, an empty path was the directory: `/cwd/: not a regular file`.
            return Err("record start: FILE is empty (the recording's path)".into());
        }
    }
    Ok(())
}

/// Runs one command to its end.
pub fn execute(c: &mut Client, cmd: &Command) -> Result<(), Error> {
    match cmd {
        Command::Status => print_status(c.ping()?),
        Command::Pause => print_status(c.pause()?),
        Command::Resume => print_status(c.resume()?),
        Command::Step { n } => print_status(c.step(*n)?),
        Command::Reset => print_status(c.reset()?),
        Command::Load { file } => print_status(load(c, file)?),
        Command::Set { path_value } => print_status(c.set(path_value)?),
        Command::Rate { hz } => print_status(c.set_rate(*hz)?),
        Command::Shutdown => print_status(c.shutdown()?),
        Command::Watch { stats, count } => watch(c, *stats, *count),
        Command::Record {
            server: Some(args::ServerRecord::Start { file }),
            ..
        } => print_status(c.record_start(&absolute(file))?),
        Command::Record {
            server: Some(args::ServerRecord::Stop),
            ..
        } => print_status(c.record_stop()?),
        Command::Record {
            out: Some(out),
            duration,
            ..
        } => record(c, out, duration.as_deref()),
        Command::Record { .. } => Err(Error::Invalid(
            "record needs --out FILE, or `start FILE` / `stop`".into(),
        )),
        Command::Drag(d) => drag(c, d),
        Command::Script { file } => script::run_file(c, file, &script::read(file)?),
    }
}

/// A relative path made absolute against this client's directory (the server's may differ).
fn absolute(file: &str) -> String {
    let p = std::path::Path::new(file);
    if p.is_absolute() {
        return file.to_string();
    }
    match std::env::current_dir() {
        Ok(d) => d.join(p).to_string_lossy().into_owned(),
        Err(_) => file.to_string(),
    }
}

fn print_status(s: keel_client::Status) -> Result<(), Error> {
    emit(&mut std::io::stdout().lock(), &json::status(&s))?;
    Ok(())
}

/// Writes one line to stdout and flushes it: false when the reader has gone (a closed pipe,
/// `| head`), an error naming stdout for any other failure (a full disk).
fn emit(out: &mut impl Write, line: &impl std::fmt::Display) -> Result<bool, Error> {
    match writeln!(out, "{line}").and_then(|_| out.flush()) {
        Ok(()) => Ok(true),
        Err(e) if e.kind() == std::io::ErrorKind::BrokenPipe => Ok(false),
        Err(e) => Err(Error::Invalid(format!("writing to stdout: {e}"))),
    }
}

/// Sends the file's text (the server may not see the client's files); a file too big for
/// a request goes by absolute path instead.
pub fn load(c: &mut Client, file: &str) -> Result<keel_client::Status, Error> {
    // At most one byte past what a request carries: a longer file (or an endless one,
    // /dev/zero) goes by path, and the server's bounded read judges it.
    let cannot = |e: std::io::Error| Error::Invalid(format!("{file}: cannot read: {e}"));
    let mut bytes = Vec::new();
    std::io::Read::read_to_end(
        &mut std::io::Read::take(
            std::fs::File::open(file).map_err(cannot)?,
            keel_proto::CONTROL_TEXT_MAX as u64 + 1,
        ),
        &mut bytes,
    )
    .map_err(cannot)?;
    if bytes.len() <= keel_proto::CONTROL_TEXT_MAX {
        let text = String::from_utf8(bytes)
            .map_err(|e| Error::Invalid(format!("{file}: not UTF-8 ({})", e.utf8_error())))?;
        // The server names sent text `<scene text>` in its errors: it is this file.
        c.load_text(&text).map_err(|e| match e {
            Error::Refused(m) => Error::Refused(m.replacen("<scene text>", file, 1)),
            e => e,
        })
    } else {
        let abs =
            std::fs::canonicalize(file).map_err(|e| Error::Invalid(format!("{file}: {e}")))?;
        c.load_path(&abs.to_string_lossy())
    }
}

fn watch(c: &mut Client, stats: bool, count: Option<u64>) -> Result<(), Error> {
    let mut out = std::io::stdout().lock();
    let mut printed = 0;
    let forever = Duration::from_secs(365 * 24 * 3600);
    let t0 = Instant::now();
    while count.is_none_or(|n| printed < n) {
        let got = if stats {
            c.wait_stats(forever).map(|s| json::stats(&s))
        } else {
            c.wait_next_state(forever).map(|s| json::state(&s))
        };
        let line = match got {
            Ok(line) => line,
            Err(Error::Interrupted) => break,
            // Drag clients confirming their starts hold `stats` slots for a few ticks each:
            // a server full at the first subscription is often full for a moment only.
            Err(Error::Full { .. }) if printed == 0 && t0.elapsed() < SLOT_WAIT => {
                if !c.idle(Duration::from_millis(20))? {
                    break;
                }
                continue;
            }
            Err(e) => return Err(e),
        };
        // A closed pipe (`| head`) ends the watch quietly.
        if !emit(&mut out, &line)? {
            break;
        }
        printed += 1;
    }
    Ok(())
}

fn record(c: &mut Client, out: &str, duration: Option<&str>) -> Result<(), Error> {
    let limit = duration
        .map(args::parse_duration)
        .transpose()
        .map_err(Error::Invalid)?;
    let file = std::fs::File::create(out).map_err(|e| Error::Invalid(format!("{out}: {e}")))?;
    let mut w = BufWriter::new(file);
    let start = Instant::now();
    let mut lines = 0u64;
    loop {
        let left = match limit {
            Some(l) => l.saturating_sub(start.elapsed()),
            None => Duration::from_secs(365 * 24 * 3600),
        };
        if left.is_zero() {
            break;
        }
        match c.wait_next_state(left) {
            Ok(s) => {
                writeln!(w, "{}", json::state(&s))
                    .map_err(|e| Error::Invalid(format!("{out}: {e}")))?;
                lines += 1;
            }
            Err(Error::Timeout(_)) | Err(Error::Interrupted) => break,
            Err(e) => return Err(e),
        }
    }
    w.flush()
        .map_err(|e| Error::Invalid(format!("{out}: {e}")))?;
    eprintln!("keel: recorded {lines} states to {out}");
    Ok(())
}

/// Starts a drag and confirms the server took it: a drag it holds is listed, by this client's
/// publisher and the drag's handle, in `Stats::held_drags`; one not listed within 300 ms
/// while refusals were counted is released and reported refused, its reason read from the
/// slots of `rejected_drags_by` that rose (every client's refusals count there, so another's
/// may show too); one not listed with no refusal counted is refreshed and looked for up to
/// HOLD_WAIT more (its start lost, or a lease that ran out while this client was stopped: a
/// refresh starts it again), and fails if never listed then (its commands do not reach the
/// server, as a watch-only host's through keel-bridge). The
/// stats subscriber is taken for those few ticks only (a drag client holds none for its
/// life: the server's `stats` slots are for watchers and viewers), and while every slot kept
/// for such checks is busy (many drags starting at once) the check waits for one.
pub fn start_drag(c: &mut Client, d: &DragArgs) -> Result<Drag, Error> {
    let (force, target) = d.effect().map_err(Error::Invalid)?;
    let asked = Instant::now();
    let n = c.ping()?.particle_count;
    // The ping's round trip: through bridges over a slow link the drag's look waits longer.
    let rtt = asked.elapsed();
    if d.particle >= n {
        return Err(Error::Invalid(format!(
            "--particle {}: out of range, the scene has {n} particles",
            d.particle
        )));
    }
    let confirmed = confirm_drag(c, rtt, |c| match (force, target) {
        (Some(f), _) => c.drag_force(d.particle, f),
        (_, Some(t)) => c.drag_to(d.particle, t, d.stiffness),
        _ => unreachable!("effect() gives one of them"),
    });
    c.unsubscribe_stats();
    confirmed
}

/// How often `keel drag` and `keel script` ask whether their dragged particles are still in
/// the scene.
pub const DRAG_LOOK: Duration = Duration::from_secs(1);

/// Whether the scene still has every dragged particle: pings the server, and fails naming
/// the first particle a load or `set` left out of range (the server refuses every refresh
/// of its drag then, and the drag does nothing). A ping the server was too busy to answer
/// in time skips this look.
pub fn look_for_particles(
    c: &mut Client,
    particles: impl IntoIterator<Item = u64>,
) -> Result<(), Error> {
    let s = match c.ping() {
        Ok(s) => s,
        Err(Error::Timeout(_)) => return Ok(()),
        Err(e) => return Err(e),
    };
    match particles.into_iter().find(|&p| p >= s.particle_count) {
        Some(p) => Err(Error::Refused(format!(
            "the scene changed (generation {}): particle {p} is out of range of its {} \
             particles, so the drag ended",
            s.generation, s.particle_count
        ))),
        None => Ok(()),
    }
}

/// How long a drag client waits for a free `stats` slot to confirm its start, and `keel watch`
/// for a free slot of the service it follows.
const SLOT_WAIT: Duration = Duration::from_secs(10);

/// How long a drag's start is looked for in the held drags before it counts as not taken:
/// within the default lease (500 ms), so that the unrefreshed drag is still held when seen.
const CONFIRM_WAIT: Duration = Duration::from_millis(300);

/// How long a drag not listed after CONFIRM_WAIT, with nothing refused, is refreshed and
/// looked for again (a start lost, or a lease that ran out while this client was stopped: a
/// refresh of an unknown drag starts it) before it counts as not reaching the server; at
/// least 4 round trips of the ping before the start (a slow link through keel-bridge).
const HOLD_WAIT: Duration = Duration::from_secs(1);

fn confirm_drag(
    c: &mut Client,
    rtt: Duration,
    start: impl FnOnce(&mut Client) -> Result<Drag, Error>,
) -> Result<Drag, Error> {
    let t0 = Instant::now();
    let before = loop {
        match c.wait_stats(Duration::from_secs(5)) {
            Err(Error::Full { .. }) if t0.elapsed() < SLOT_WAIT => {
                if !c.idle(Duration::from_millis(20))? {
                    return Err(Error::Interrupted);
                }
            }
            r => break r?,
        }
    };
    let drag = start(c)?;
    // Taken once the server lists it among the drags it holds (the refusal counts are every
    // client's, so they give the reason only): looked for from two ticks on, for up to
    // CONFIRM_WAIT (a busy server, or the bridges' transit, can show it later). Not refreshed
    // meanwhile: a refused drag's refresh would be refused and counted again.
    let started = Instant::now();
    let mut after = c.wait_stats_where(Duration::from_secs(5), |s| s.tick >= before.tick + 2)?;
    while !c.holds(&after, &drag) && started.elapsed() < CONFIRM_WAIT {
        let tick = after.tick;
        after = c.wait_stats_where(Duration::from_secs(5), |s| s.tick > tick)?;
    }
    let mut drag = drag;
    // Not listed and nothing refused: taken and ended since (its lease ran out while this
    // client was stopped, a load or reset ended it) or its start lost; a refresh starts it
    // again (an update of an unknown drag starts it). Refreshed and looked for up to
    // HOLD_WAIT; never listed then, its commands do not reach the server (a watch-only host's
    // through a bridge never do: such a drag counted as taken, exit 0, and did nothing).
    let again = Instant::now();
    let mut refreshed: Option<Instant> = None;
    while !c.holds(&after, &drag)
        && after.rejected_drags == before.rejected_drags
        && again.elapsed() < HOLD_WAIT.max(rtt * 4)
    {
        if refreshed.is_none_or(|t| t.elapsed() >= Duration::from_millis(100)) {
            c.refresh(&mut drag)?;
            refreshed = Some(Instant::now());
        }
        let tick = after.tick;
        after = c.wait_stats_where(Duration::from_secs(5), |s| s.tick > tick)?;
    }
    if c.holds(&after, &drag) {
        return Ok(drag);
    }
    let why = if after.rejected_drags == before.rejected_drags {
        format!(
            "the server does not hold the drag, and refused nothing, {:.1} s after it was \
             sent: its commands do not reach the server (through keel-bridge, a watch-only \
             host's drags never do: docs/remote.md)",
            started.elapsed().as_secs_f64()
        )
    } else {
        format!(
            "the drag was rejected: {}",
            refusal_reasons(&before, &after)
        )
    };
    let _ = c.release(drag);
    Err(Error::Refused(why))
}

/// The reasons whose refusal counts rose between two stats samples, in words.
pub fn refusal_reasons(before: &keel_proto::Stats, after: &keel_proto::Stats) -> String {
    let reasons: Vec<String> = (0..keel_proto::DRAG_REFUSAL_SLOTS)
        .filter(|&k| after.rejected_drags_by[k] > before.rejected_drags_by[k])
        .map(|k| {
            keel_proto::refusal::describe(k as u32)
                .map_or_else(|| format!("reason code {k}"), str::to_string)
        })
        .collect();
    if reasons.is_empty() {
        "no reason given (a server without reasons per refusal?)".into()
    } else {
        reasons.join("; ")
    }
}

fn drag(c: &mut Client, d: &DragArgs) -> Result<(), Error> {
    let limit = d
        .r#for
        .as_deref()
        .map(args::parse_duration)
        .transpose()
        .map_err(Error::Invalid)?;
    let mut drag = start_drag(c, d)?;
    let start = Instant::now();
    let refresh = Duration::from_millis(DRAG_REFRESH_MS);
    let mut looked = Instant::now();
    let result = loop {
        // Once a second, whether the particle is still there: a load or `set` that leaves
        // the scene fewer particles makes the server refuse every refresh, and the drag
        // did nothing while this client went on, exiting 0 (found from outside).
        if looked.elapsed() >= DRAG_LOOK {
            looked = Instant::now();
            match look_for_particles(c, [d.particle]) {
                Ok(()) => {}
                // Ctrl-C during the ping ends the drag as anywhere else.
                Err(Error::Interrupted) => break Ok(()),
                Err(e) => break Err(e),
            }
        }
        let left = limit.map(|l| l.saturating_sub(start.elapsed()));
        if left.is_some_and(|l| l.is_zero()) {
            break Ok(());
        }
        match c.idle(left.map_or(refresh, |l| l.min(refresh))) {
            Ok(true) => {}
            Ok(false) => break Ok(()), // Ctrl-C ends the drag
            Err(e) => break Err(e),
        }
        if let Err(e) = c.refresh(&mut drag) {
            break Err(e);
        }
    };
    let released = c.release(drag);
    result.and(released)
}
