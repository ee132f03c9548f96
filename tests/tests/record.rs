//! Session recording and bit-exact replay (docs/record.md), with the real server over real
//! iceoryx2: a scripted session (two dragging clients, pause, step 7, a stiffness set, a
//! reset, a load, a lease running out) recorded by `keel-server run --record` replays
//! identical at every tick, with one solver thread and with two; a log whose one drag force
//! was changed by one ulp replays to a divergence at that tick; a truncated or corrupted file
//! is a clear error; `record start` / `record stop` (from `keel` and from the Python client)
//! record a running session that replays identical; the Python `mcap` reader lists the
//! channels; `replay --publish` serves the recorded session to `keel watch` at its rate.

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::{Command, Output};
use std::time::Duration;

use keel_server::record::format::{Command as Logged, CommandMsg, CH_COMMANDS};
use keel_server::record::replay::Recording;
use keel_tests::{namespace, scene, server_bin, stderr, Server, TIMEOUT};

fn file(tag: &str) -> PathBuf {
    std::env::temp_dir().join(format!("keel-test-{}.mcap", namespace(tag)))
}

fn replay(path: &Path, extra: &[&str]) -> Output {
    Command::new(server_bin())
        .arg("replay")
        .arg(path)
        .args(extra)
        .output()
        .expect("running keel-server replay")
}

fn stdout(o: &Output) -> String {
    String::from_utf8_lossy(&o.stdout).into_owned()
}

/// Refreshes (or moves) the drags for `ms` milliseconds, every 40 ms.
fn hold(
    c: &mut keel_client::Client,
    d: &mut keel_client::Drag,
    ms: u64,
    mut next: impl FnMut(u64) -> Option<[f64; 3]>,
) {
    for i in 0..ms / 40 {
        std::thread::sleep(Duration::from_millis(40));
        match next(i) {
            Some(v) => c.update_drag(d, v).expect("moving the drag"),
            None => c.refresh(d).expect("refreshing the drag"),
        }
    }
}

/// The issue's session, recorded by the server from its first tick; returns the file.
fn record_session(tag: &str, extra: &[&str]) -> PathBuf {
    let path = file(tag);
    let p = path.to_str().expect("UTF-8");
    let mut args = vec!["--record", p, "--record-every", "30"];
    args.extend_from_slice(extra);
    let mut server = Server::with_scene(tag, &scene("cloth.toml"), &args);
    let mut a = server.client();
    let mut b = server.client();
    a.wait_state_where(TIMEOUT, |s| s.header.steps >= 3)
        .expect("running");
    // Two clients drag: a constant force, moved on, and a mouse spring, moved on.
    let mut fa = a.drag_force(1000, [3.0, 1.0, 0.0]).expect("drag a");
    let mut sb = b
        .drag_to(990, [0.2, 0.3, 0.1], Some(300.0))
        .expect("drag b");
    for i in 0..8 {
        std::thread::sleep(Duration::from_millis(40));
        a.update_drag(&mut fa, [3.0 + 0.1 * i as f64, 1.0, 0.0])
            .expect("move a");
        b.update_drag(&mut sb, [0.2, 0.3 + 0.01 * i as f64, 0.1])
            .expect("move b");
    }
    a.pause().expect("pause");
    a.step(7).expect("step 7");
    a.set("cloth.stretch=150.0").expect("a stiffness set");
    a.resume().expect("resume");
    // b stops refreshing: its lease (500 ms) runs out while a holds on.
    hold(&mut a, &mut fa, 800, |_| None);
    a.reset().expect("reset");
    hold(&mut a, &mut fa, 200, |i| Some([2.0, 0.5 * i as f64, 0.0]));
    a.release(fa).expect("release");
    let chain = scene("spring-chain.toml");
    a.load_path(chain.to_str().expect("UTF-8")).expect("a load");
    let t = a.wait_stats(TIMEOUT).expect("stats").tick;
    a.wait_stats_where(TIMEOUT, |s| s.tick >= t + 20)
        .expect("the loaded scene runs");
    a.shutdown().expect("shutdown");
    assert!(server.wait_exit().success(), "the server exits cleanly");
    drop(b);
    path
}

fn commands(path: &Path) -> Vec<CommandMsg> {
    Recording::read(path)
        .expect("a readable recording")
        .commands
}

fn identical(path: &Path) -> u64 {
    let out = replay(path, &[]);
    let text = stdout(&out);
    assert!(
        out.status.success(),
        "replay failed: {text}{}",
        stderr(&out)
    );
    let n: u64 = text
        .trim()
        .strip_prefix("identical: ")
        .and_then(|r| r.strip_suffix(" ticks"))
        .unwrap_or_else(|| panic!("`identical: N ticks`, got `{text}`"))
        .parse()
        .expect("a tick count");
    n
}

fn check_session_replays_identical(tag: &str, extra: &[&str]) {
    let path = record_session(tag, extra);
    let cmds = commands(&path);
    let ops: Vec<&str> = cmds
        .iter()
        .map(|c| match &c.command {
            Logged::Pause => "pause",
            Logged::Resume => "resume",
            Logged::Step { .. } => "step",
            Logged::StepCut => "step_cut",
            Logged::Reset => "reset",
            Logged::Rate { .. } => "rate",
            Logged::Load { .. } => "load",
            Logged::Set { .. } => "set",
            Logged::Drags { .. } => "drags",
        })
        .collect();
    for want in ["pause", "step", "set", "resume", "reset", "load", "drags"] {
        assert!(ops.contains(&want), "no `{want}` recorded: {ops:?}");
    }
    assert!(
        cmds.iter().any(|c| matches!(&c.command,
            Logged::Drags { forces, springs, .. } if !forces.is_empty() && !springs.is_empty())),
        "both clients' drags are recorded together"
    );
    assert!(
        cmds.iter()
            .any(|c| matches!(&c.command, Logged::Drags { expired, .. } if *expired == 1)),
        "the lease expiry is recorded"
    );
    let n = identical(&path);
    let rec = Recording::read(&path).expect("readable");
    assert_eq!(n, rec.hashes.len() as u64, "every recorded tick compared");
    assert!(n > 60, "a real session: {n} ticks");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn a_scripted_session_replays_identical_at_every_tick() {
    check_session_replays_identical("rec1", &[]);
}

#[test]
fn a_scripted_session_with_two_solver_threads_replays_identical() {
    check_session_replays_identical("rec2", &["--set", "solver.threads=2"]);
}

/// Copies the recording with `edit` applied to each command (the rest as it was).
fn rewrite(from: &Path, to: &Path, mut edit: impl FnMut(&mut CommandMsg) -> bool) {
    rewrite_messages(from, to, |topic, data| {
        if topic != CH_COMMANDS {
            return None;
        }
        let mut c: CommandMsg = serde_json::from_slice(data).expect("a command");
        edit(&mut c).then(|| serde_json::to_vec(&c).expect("json"))
    })
}

/// Copies the recording, the first message for which `edit` gives new bytes replaced.
fn rewrite_messages(from: &Path, to: &Path, mut edit: impl FnMut(&str, &[u8]) -> Option<Vec<u8>>) {
    let bytes = std::fs::read(from).expect("read");
    let mut w = mcap::Writer::new(std::io::BufWriter::new(
        std::fs::File::create(to).expect("create"),
    ))
    .expect("writer");
    let mut ids = BTreeMap::new();
    let mut edited = false;
    for m in mcap::MessageStream::new(&bytes).expect("stream") {
        let m = m.expect("message");
        let id = *ids.entry(m.channel.id).or_insert_with(|| {
            let schema = m.channel.schema.as_ref().map_or(0, |s| {
                w.add_schema(&s.name, &s.encoding, &s.data).expect("schema")
            });
            w.add_channel(
                schema,
                &m.channel.topic,
                &m.channel.message_encoding,
                &m.channel.metadata,
            )
            .expect("channel")
        });
        let mut data = m.data.to_vec();
        if !edited {
            if let Some(new) = edit(&m.channel.topic, &data) {
                edited = true;
                data = new;
            }
        }
        w.write_to_known_channel(
            &mcap::records::MessageHeader {
                channel_id: id,
                sequence: m.sequence,
                log_time: m.log_time,
                publish_time: m.publish_time,
            },
            &data,
        )
        .expect("write");
    }
    w.finish().expect("finish");
    assert!(edited, "the edit found its command");
}

#[test]
fn one_ulp_diverges_at_its_tick_another_build_is_refused_and_bad_files_are_clear_errors() {
    let path = record_session("rec3", &[]);
    // The first drag record with a force while running: its x component one ulp up.
    let mut at = None;
    let edited = file("rec3-ulp");
    rewrite(&path, &edited, |c| match &mut c.command {
        Logged::Drags { forces, .. } if !forces.is_empty() => {
            let f = &mut forces[0].force[0];
            *f = f64::from_bits(f.to_bits() + 1);
            at = Some(c.tick);
            true
        }
        _ => false,
    });
    let at = at.expect("a drag force in the log");
    assert_eq!(
        identical(&path),
        Recording::read(&path).unwrap().hashes.len() as u64
    );
    let out = replay(&edited, &[]);
    let text = stdout(&out);
    assert_eq!(out.status.code(), Some(1), "exit 1 on a divergence: {text}");
    assert!(
        text.contains(&format!("diverged at tick {at} ")),
        "the divergence at the edited tick {at}: {text}"
    );
    assert!(text.contains("largest difference"), "{text}");

    // Another build: refused, naming it; with --allow-drift replayed and the drift reported.
    let other = file("rec3-build");
    rewrite_messages(&path, &other, |topic, data| {
        if topic != keel_server::record::format::CH_SESSION {
            return None;
        }
        let mut v: serde_json::Value = serde_json::from_slice(data).ok()?;
        v.get_mut("build")?["executable_xxh3"] = "0123456789abcdef".into();
        Some(serde_json::to_vec(&v).unwrap())
    });
    let out = replay(&other, &[]);
    assert_eq!(out.status.code(), Some(1));
    assert!(
        stderr(&out).contains("another build") && stderr(&out).contains("--allow-drift"),
        "{}",
        stderr(&out)
    );
    let out = replay(&other, &["--allow-drift"]);
    let text = stdout(&out);
    assert!(out.status.success(), "{text}{}", stderr(&out));
    assert!(
        text.contains("drift: executable xxh3 0123456789abcdef"),
        "{text}"
    );
    assert!(text.contains("identical: "), "{text}");

    // Truncated: half the file.
    let bytes = std::fs::read(&path).expect("read");
    let cut = file("rec3-cut");
    std::fs::write(&cut, &bytes[..bytes.len() / 2]).expect("write");
    let out = replay(&cut, &[]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("not a complete keel recording") || err.contains("no end record"),
        "a clear error: {err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // Corrupted: bytes in the middle overwritten.
    let mut bad = bytes.clone();
    let mid = bad.len() / 2;
    for b in &mut bad[mid..mid + 64] {
        *b ^= 0x5a;
    }
    let broken = file("rec3-bad");
    std::fs::write(&broken, &bad).expect("write");
    let out = replay(&broken, &[]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("keel-server: "), "a clear error: {err}");
    assert!(!err.contains("panicked"), "{err}");
    // Bytes after the end (a second copy of the file appended): the stream of messages
    // stopped at the data's end and passed it.
    let twice = file("rec3-twice");
    std::fs::write(&twice, [&bytes[..], &bytes[..]].concat()).expect("write");
    let out = replay(&twice, &[]);
    assert_eq!(out.status.code(), Some(1), "{}", stdout(&out));
    assert!(
        stderr(&out).contains("more bytes after end magic"),
        "{}",
        stderr(&out)
    );
    // One flipped byte in the summary, after the data: its CRC.
    let mut flipped = bytes.clone();
    let at = flipped.len() - 40;
    flipped[at] ^= 0x01;
    let summary = file("rec3-summary");
    std::fs::write(&summary, &flipped).expect("write");
    let out = replay(&summary, &[]);
    assert_eq!(out.status.code(), Some(1), "{}", stdout(&out));
    assert!(stderr(&out).contains("CRC"), "{}", stderr(&out));
    // A drag on a particle the scene does not have, written with valid CRCs: an error naming
    // it (the core indexed past its arrays and panicked).
    let oob = file("rec3-oob");
    rewrite(&path, &oob, |c| match &mut c.command {
        Logged::Drags { forces, .. } if !forces.is_empty() => {
            forces[0].particle = 1_000_000;
            true
        }
        _ => false,
    });
    let out = replay(&oob, &[]);
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("a force on particle 1000000, of a scene of"),
        "{err}{}",
        stdout(&out)
    );
    assert!(!err.contains("panicked"), "{err}");
    // Records a server would not take, written with valid CRCs, are refused naming what
    // was wrong: a step of 0 ticks (it diverged), a command after the last tick (dropped,
    // and the file called identical), a field the replay does not know (ignored).
    let zero = file("rec3-zero");
    rewrite(&path, &zero, |c| match &mut c.command {
        Logged::Step { ticks } => {
            *ticks = 0;
            true
        }
        _ => false,
    });
    let late = file("rec3-late");
    rewrite(&path, &late, |c| {
        c.tick = 1_000_000_000;
        true
    });
    let junk = file("rec3-junk");
    rewrite_messages(&path, &junk, |topic, data| {
        (topic == CH_COMMANDS).then(|| {
            let mut v: serde_json::Value = serde_json::from_slice(data).expect("a command");
            v["junk"] = 1.into();
            serde_json::to_vec(&v).expect("json")
        })
    });
    for (f, says) in [
        (&zero, "step count must be between 1 and"),
        (
            &late,
            "a command of tick 1000000000 comes after the recording's last tick",
        ),
        (&junk, "unknown field `junk`"),
    ] {
        let out = replay(f, &[]);
        assert_eq!(out.status.code(), Some(1), "{says}: {}", stdout(&out));
        assert!(stderr(&out).contains(says), "{says}: {}", stderr(&out));
    }
    // Not a recording at all.
    let out = replay(&scene("cloth.toml"), &[]);
    assert!(
        stderr(&out).contains("not an MCAP file"),
        "{}",
        stderr(&out)
    );
    for p in [
        &path, &edited, &other, &cut, &broken, &twice, &summary, &oob, &zero, &late, &junk,
    ] {
        let _ = std::fs::remove_file(p);
    }
}

#[test]
fn record_start_and_stop_record_a_running_session_that_replays_identical() {
    let server = Server::with_scene("rec4", &scene("spring-chain.toml"), &[]);
    let path = file("rec4");
    let p = path.to_str().expect("UTF-8");
    let mut c = server.client();
    c.wait_state_where(TIMEOUT, |s| s.header.steps >= 10)
        .expect("running");
    let mut d = c.drag_force(3, [0.0, 2.0, 0.5]).expect("drag");
    // The drag in the core before the recording starts, so that the session holds it.
    c.wait_stats_where(TIMEOUT, |s| s.active_drags == 1)
        .expect("the drag is held");
    // A new h before the recording starts: the session's scene must say it (it said the h
    // the simulation was built with, and the replay diverged from its first tick).
    let out = server.keel(&["set", "integrator.dt=0.01"]);
    assert!(out.status.success(), "set: {}", stderr(&out));
    let out = server.keel(&["record", "start", p]);
    assert!(out.status.success(), "record start: {}", stderr(&out));
    // Another server recording to the same file is refused, and the first one's file is left
    // whole (the second truncated it, both said they recorded, and neither replayed).
    let other = Server::with_scene("rec4b", &scene("oscillator.toml"), &[]);
    let out = other.keel(&["record", "start", p]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("a recording to this file is in progress"),
        "{}",
        stderr(&out)
    );
    drop(other);
    // A second start is refused while recording, naming the file.
    let again = server.keel(&["record", "start", p]);
    assert!(!again.status.success());
    assert!(
        stderr(&again).contains("already recording"),
        "{}",
        stderr(&again)
    );
    hold(&mut c, &mut d, 400, |i| Some([0.0, 2.0, 0.1 * i as f64]));
    c.pause().expect("pause");
    c.step(7).expect("step");
    c.resume().expect("resume");
    hold(&mut c, &mut d, 200, |_| None);
    let out = server.keel(&["record", "stop"]);
    assert!(out.status.success(), "record stop: {}", stderr(&out));
    assert!(stdout(&out).contains("recorded"), "{}", stdout(&out));
    let out = server.keel(&["record", "stop"]);
    assert!(stderr(&out).contains("not recording"), "{}", stderr(&out));
    // A file the server cannot create is a clear refusal; the session goes on.
    let out = server.keel(&["record", "start", "/nonexistent-dir/x.mcap"]);
    assert!(stderr(&out).contains("cannot create"), "{}", stderr(&out));
    // A FIFO (whose open blocked the tick thread until a reader came) and a device are
    // refused at once, and the server goes on ticking.
    let fifo = path.with_extension("fifo");
    let _ = std::fs::remove_file(&fifo);
    let made = Command::new("mkfifo").arg(&fifo).status().expect("mkfifo");
    assert!(made.success());
    for target in [fifo.to_str().unwrap(), "/dev/full"] {
        let out = server.keel(&["record", "start", target]);
        assert_eq!(out.status.code(), Some(1), "{target}: {}", stderr(&out));
        assert!(
            stderr(&out).contains("not a regular file"),
            "{target}: {}",
            stderr(&out)
        );
    }
    // Nor does a replay read one (it waited for a writer, for good).
    let out = replay(&fifo, &[]);
    assert_eq!(out.status.code(), Some(1), "{}", stderr(&out));
    assert!(
        stderr(&out).contains("not a regular file"),
        "{}",
        stderr(&out)
    );
    let _ = std::fs::remove_file(&fifo);
    let t = c.wait_stats(TIMEOUT).unwrap().tick;
    c.wait_stats_where(TIMEOUT, |s| s.tick >= t + 5)
        .expect("the server ticks on");
    c.release(d).expect("release");
    let n = identical(&path);
    assert!(n > 20, "{n} ticks");
    let rec = Recording::read(&path).expect("readable");
    assert!(rec.session.start_tick > 10, "started mid-run");
    assert!(
        rec.session.scene.contains("dt = 0.01\n"),
        "the session's scene at the new h:\n{}",
        rec.session.scene
    );
    assert!(!rec.session.forces.is_empty(), "the drag held at the start");
    let _ = std::fs::remove_file(&path);
}

#[test]
fn python_mcap_reader_lists_the_channels() {
    let py = match std::env::var_os("KEEL_PYTHON") {
        Some(p) if Path::new(&p).exists() => PathBuf::from(p),
        _ => {
            assert!(
                std::env::var("CI").ok().as_deref() != Some("true"),
                "KEEL_PYTHON unset or missing: in CI the Python tests must run (.ci/run \
                 makes the venv)"
            );
            eprintln!("SKIPPED: KEEL_PYTHON is not set (a venv with client/python[record])");
            return;
        }
    };
    let path = file("rec5");
    let p = path.to_str().expect("UTF-8");
    let server = Server::with_scene("rec5", &scene("spring-chain.toml"), &[]);
    // The Python client starts and stops the recording (op::RECORD_START / RECORD_STOP),
    // then the mcap package reads it.
    let script = r#"
import sys, time
import keel
from mcap.reader import make_reader
with keel.Client(sys.argv[2]) as c:
    st = c.record_start(sys.argv[1])
    assert "recording to" in st.message, st.message
    try:
        c.record_start(sys.argv[1])
        raise SystemExit("a second record_start was not refused")
    except keel.Refused as e:
        assert "already recording" in str(e), e
    time.sleep(1.5)
    print("stop:", c.record_stop().message)
with open(sys.argv[1], "rb") as f:
    r = make_reader(f)
    s = r.get_summary()
    for ch in sorted(s.channels.values(), key=lambda c: c.topic):
        print(ch.topic, ch.message_encoding, s.statistics.channel_message_counts.get(ch.id, 0))
    # Every message's log_time is the wall clock (ns since the epoch), the session's
    # records' too (they said 1970).
    f.seek(0)
    now = time.time_ns()
    for _, ch, m in make_reader(f).iter_messages():
        assert now - 3600 * 10**9 < m.log_time <= now, (ch.topic, m.log_time)
"#;
    let out = Command::new(&py)
        .current_dir(std::env::temp_dir())
        .args(["-c", script, p, &server.ns])
        .output()
        .expect("running python");
    let text = stdout(&out);
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(text.starts_with("stop: recorded "), "{text}");
    let lines: Vec<&str> = text.lines().skip(1).collect();
    assert_eq!(lines.len(), 4, "{text}");
    assert!(lines[0].starts_with("/keel/commands json"), "{text}");
    assert!(
        lines[1].starts_with("/keel/hashes keel.tick_hash.v1 "),
        "{text}"
    );
    assert!(lines[2].starts_with("/keel/session json 2"), "{text}");
    assert!(
        lines[3].starts_with("/keel/states keel.full_state.v1 "),
        "{text}"
    );
    let hashes: u64 = lines[1].rsplit(' ').next().unwrap().parse().unwrap();
    assert!(hashes >= 30, "1.5 s at 60 Hz: {text}");
    assert_eq!(
        identical(&path),
        hashes,
        "the Python-started recording replays"
    );
    let _ = std::fs::remove_file(&path);
}

#[test]
fn replay_publish_serves_the_recorded_session_at_its_rate_to_keel_watch() {
    let path = file("rec6");
    let p = path.to_str().expect("UTF-8");
    let mut server = Server::with_scene("rec6", &scene("spring-chain.toml"), &["--record", p]);
    let mut c = server.client();
    c.wait_state_where(TIMEOUT, |s| s.header.steps >= 150)
        .expect("running");
    c.shutdown().expect("shutdown");
    assert!(server.wait_exit().success());
    let ns = namespace("rec6-replay");
    let _guard = keel_tests::NamespaceGuard::new(&ns);
    let started = std::time::Instant::now();
    let (replayer, ticks) = watch_a_replay(p, &ns, &[], 3);
    assert!(
        ticks.windows(2).all(|w| w[1] > w[0]),
        "replayed ticks in order: {ticks:?}"
    );
    // A replay applies only the recorded drags: a client's is refused, and `keel drag` says
    // why instead of holding a drag that does nothing.
    let drag = Command::new(keel_tests::keel_bin())
        .args([
            "--namespace",
            &ns,
            "--timeout",
            "10s",
            "drag",
            "--particle",
            "1",
        ])
        .args(["--force", "0,5,0", "--for", "200ms"])
        .output()
        .expect("keel drag");
    assert!(!drag.status.success(), "a drag on a replay is refused");
    assert!(
        stderr(&drag).contains("the server is a replay, which applies no drags"),
        "{}",
        stderr(&drag)
    );
    replay_ends_identical(replayer);
    let n: f64 = Recording::read(&path).unwrap().hashes.len() as f64;
    // At the recorded 60 Hz, not as fast as it goes: at least most of n / 60 seconds.
    assert!(
        started.elapsed().as_secs_f64() > 0.8 * n / 60.0,
        "{n} ticks replayed in {:?}",
        started.elapsed()
    );
    let _ = std::fs::remove_file(&path);
}

/// A budgeted tick (`runtime.step_budget`) takes as many substeps as the measured cost per
/// substep lets it: a count from the wall clock. The recording keeps each tick's count, and
/// the replay takes it from there, so a budgeted session started mid-run (the controller's
/// history forgotten at `record start`, as the replay starts without one) replays identical.
#[test]
fn a_budgeted_session_started_mid_run_replays_identical() {
    let server = Server::with_scene(
        "rec7",
        &scene("spring-chain.toml"),
        &[
            "--set",
            "runtime.step_budget=0.5",
            "--set",
            "integrator.atol=1e-9",
            "--set",
            "integrator.rtol=1e-9",
        ],
    );
    let path = file("rec7");
    let p = path.to_str().expect("UTF-8");
    let mut c = server.client();
    c.wait_stats_where(TIMEOUT, |s| s.tick >= 20 && s.substeps > 1)
        .expect("budgeted ticks of several substeps");
    let mut d = c.drag_force(3, [0.0, 2.0, 0.5]).expect("drag");
    let out = server.keel(&["record", "start", p]);
    assert!(out.status.success(), "record start: {}", stderr(&out));
    hold(&mut c, &mut d, 400, |i| Some([0.0, 2.0, 0.1 * i as f64]));
    c.release(d).expect("release");
    hold_ticks(&mut c, 20);
    let out = server.keel(&["record", "stop"]);
    assert!(out.status.success(), "record stop: {}", stderr(&out));
    let rec = Recording::read(&path).expect("readable");
    let limits: Vec<u32> = rec.hashes.iter().map(|h| h.substep_limit).collect();
    assert!(
        limits.iter().all(|&l| l >= 1),
        "every budgeted tick records its limit: {limits:?}"
    );
    assert!(
        limits.iter().any(|&l| l > 1),
        "the budget allowed more than one substep: {limits:?}"
    );
    let n = identical(&path);
    assert_eq!(n, rec.hashes.len() as u64, "every recorded tick compared");
    let _ = std::fs::remove_file(&path);
}

fn hold_ticks(c: &mut keel_client::Client, ticks: u64) {
    let t = c.wait_stats(TIMEOUT).expect("stats").tick;
    c.wait_stats_where(TIMEOUT, |s| s.tick >= t + ticks)
        .expect("the server ticks");
}

/// `--from TICK` publishes from that tick on, the ticks before it replayed (and checked) as
/// fast as they go; a tick outside the recording, or `--from` without `--publish`, is a clear
/// error.
#[test]
fn replay_publish_from_a_tick_starts_the_stream_there() {
    let path = file("rec8");
    let p = path.to_str().expect("UTF-8");
    let mut server = Server::with_scene("rec8", &scene("spring-chain.toml"), &["--record", p]);
    let mut c = server.client();
    c.wait_state_where(TIMEOUT, |s| s.header.steps >= 240)
        .expect("running");
    c.shutdown().expect("shutdown");
    assert!(server.wait_exit().success());
    let rec = Recording::read(&path).expect("readable");
    let last = rec.hashes.last().expect("ticks").tick;
    let from = last - 40;

    let out = replay(&path, &["--from", "5"]);
    assert!(!out.status.success(), "--from needs --publish");
    assert!(stderr(&out).contains("--publish"), "{}", stderr(&out));
    let ns = namespace("rec8-replay");
    let _guard = keel_tests::NamespaceGuard::new(&ns);
    let beyond = (last + 1).to_string();
    let out = replay(&path, &["--publish", &ns, "--from", &beyond]);
    assert!(!out.status.success());
    assert!(
        stderr(&out).contains(&format!("--from {beyond}")),
        "{}",
        stderr(&out)
    );

    let (replayer, ticks) = watch_a_replay(p, &ns, &["--from", &from.to_string()], 2);
    assert!(
        ticks.iter().all(|&t| t >= from),
        "nothing published before tick {from}: {ticks:?}"
    );
    replay_ends_identical(replayer);
    let _ = std::fs::remove_file(&path);
}

/// Starts `replay FILE --publish NS [extra]` and reads `count` states of it with `keel watch`:
/// the running replay and the ticks watched.
fn watch_a_replay(
    file: &str,
    ns: &str,
    extra: &[&str],
    count: usize,
) -> (std::process::Child, Vec<u64>) {
    let replayer = Command::new(server_bin())
        .args(["replay", file, "--publish", ns])
        .args(extra)
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("starting the replay");
    let watch = Command::new(keel_tests::keel_bin())
        .args(["--namespace", ns, "--timeout", "20s", "watch", "--count"])
        .arg(count.to_string())
        .output()
        .expect("keel watch");
    assert!(watch.status.success(), "keel watch: {}", stderr(&watch));
    let ticks: Vec<u64> = stdout(&watch)
        .lines()
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).expect("a JSON state");
            v["tick"].as_u64().expect("a tick")
        })
        .collect();
    assert_eq!(ticks.len(), count, "{count} states watched");
    (replayer, ticks)
}

/// The replay started by [`watch_a_replay`] ends, every tick identical.
fn replay_ends_identical(replayer: std::process::Child) {
    let out = replayer.wait_with_output().expect("the replay ends");
    assert!(out.status.success(), "{}", stdout(&out));
    assert!(stdout(&out).starts_with("identical: "), "{}", stdout(&out));
}

/// A step cut short because its client left (killed here; through keel-bridge a remote
/// client's going does the same) is recorded (`step_cut`), so the replay cuts it at the same
/// tick and stays identical; without the record the replay stepped on for the ticks the
/// client had asked for.
#[test]
fn a_step_cut_short_by_its_client_leaving_replays_identical() {
    let path = file("rec-stepcut");
    let p = path.to_str().expect("UTF-8");
    let mut server = Server::with_scene(
        "rec-stepcut",
        &scene("spring-chain.toml"),
        &["--record", p, "--paused", "--rate", "20"],
    );
    let mut c = server.client();
    let s0 = c.wait_stats(TIMEOUT).unwrap();
    let mut step = server.spawn_keel(&["step", "1000000"], std::process::Stdio::null());
    c.wait_stats_where(TIMEOUT, |s| s.steps >= s0.steps + 3)
        .expect("the step runs");
    step.kill().unwrap();
    step.wait().unwrap();
    keel_tests::steps_stop(&mut c, s0.tick)
        .unwrap_or_else(|steps| panic!("the step was not cut: step {steps}"));
    c.step(3).expect("a step after it");
    c.shutdown().expect("shutdown");
    assert!(server.wait_exit().success());
    assert!(
        commands(&path)
            .iter()
            .any(|m| matches!(m.command, Logged::StepCut)),
        "the cut is recorded"
    );
    identical(&path);
    let _ = std::fs::remove_file(&path);
}

/// `replay --publish` publishes a command's state between the ticks as the server did: the
/// reset's state (step 0) of the tick it came after, then the next tick's. It published the
/// tick's only, so a watcher never saw the reset's state, and saw a pause one tick late
/// (found from outside). `keel watch` prints both: it takes the states in order, not the
/// newest of those waiting.
#[test]
fn replay_publish_publishes_a_commands_state_between_the_ticks() {
    let path = file("rec8");
    let p = path.to_str().expect("UTF-8");
    let mut server = Server::with_scene("rec8", &scene("spring-chain.toml"), &["--record", p]);
    let mut c = server.client();
    c.wait_state_where(TIMEOUT, |s| s.header.steps >= 40)
        .expect("running");
    c.reset().expect("reset");
    c.wait_state_where(TIMEOUT, |s| s.header.steps >= 20)
        .expect("running again");
    c.shutdown().expect("shutdown");
    assert!(server.wait_exit().success());
    let reset_at = commands(&path)
        .iter()
        .find(|m| matches!(m.command, Logged::Reset))
        .expect("the reset was recorded")
        .tick;
    let ns = namespace("rec8-replay");
    let _guard = keel_tests::NamespaceGuard::new(&ns);
    let replayer = Command::new(server_bin())
        .args(["replay", p, "--publish", &ns])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("starting the replay");
    // Watched until the tick after the reset (wherever the watch joined the stream).
    let mut watch = Command::new(keel_tests::keel_bin())
        .args(["--namespace", &ns, "--timeout", "20s", "watch"])
        .stdout(std::process::Stdio::piped())
        .spawn()
        .expect("keel watch");
    let mut states: Vec<(u64, u64)> = Vec::new();
    for line in std::io::BufRead::lines(std::io::BufReader::new(watch.stdout.take().unwrap())) {
        let v: serde_json::Value = serde_json::from_str(&line.unwrap()).expect("a JSON state");
        let state = (v["tick"].as_u64().unwrap(), v["step"].as_u64().unwrap());
        states.push(state);
        if state.0 > reset_at {
            break;
        }
    }
    let _ = watch.kill();
    let _ = watch.wait();
    // The reset is carried out between ticks reset_at - 1 and reset_at: its state carries
    // tick reset_at - 1 and step 0, after that tick's own state.
    let at = states
        .iter()
        .position(|&(t, s)| t == reset_at - 1 && s == 0)
        .unwrap_or_else(|| panic!("no reset state at tick {}: {states:?}", reset_at - 1));
    assert!(
        at > 0 && states[at - 1].0 == reset_at - 1 && states[at - 1].1 > 0,
        "{states:?}"
    );
    assert_eq!(states.get(at + 1), Some(&(reset_at, 1)), "{states:?}");
    replay_ends_identical(replayer);
    let _ = std::fs::remove_file(&path);
}
