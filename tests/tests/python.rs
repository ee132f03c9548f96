//! Python against the real server: the subscriber (client/python/keel_subscribe.py) maps the
//! positions `keel watch` prints for the same tick, without a copy; the `keel` package
//! (client/python/keel/) drives every service; its examples plot, drag and step in lockstep;
//! its structs are docs/protocol.md's tables.
//!
//! The Python comes from `KEEL_PYTHON` (a venv with the keel package installed from
//! client/python, with iceoryx2 0.10, numpy and matplotlib, made by .ci/run). Without it the tests skip with a message, except in CI (CI=true), where
//! a missing venv is a failure.

use std::collections::BTreeMap;
use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

use keel_tests::*;
use serde_json::Value;

fn python() -> Option<PathBuf> {
    match std::env::var_os("KEEL_PYTHON") {
        Some(p) if Path::new(&p).exists() => Some(PathBuf::from(p)),
        other => {
            let why = match other {
                Some(p) => format!("KEEL_PYTHON={} does not exist", Path::new(&p).display()),
                None => "KEEL_PYTHON is not set".into(),
            };
            assert!(
                std::env::var("CI").ok().as_deref() != Some("true"),
                "{why}: in CI the Python tests must run (.ci/run makes the venv)"
            );
            eprintln!(
                "SKIPPED: {why}; make a venv with `pip install -e 'client/python[plot]'` \
                 and set KEEL_PYTHON to its python to run the Python tests"
            );
            None
        }
    }
}

fn python_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../client/python")
}

/// tick -> positions of each JSON state line.
fn by_tick(text: &str) -> BTreeMap<u64, Vec<[f64; 3]>> {
    let mut out = BTreeMap::new();
    for line in text.lines().filter(|l| !l.trim().is_empty()) {
        let v: Value = serde_json::from_str(line).unwrap_or_else(|e| panic!("{e}: {line:.200}"));
        let tick = v["tick"].as_u64().expect("a tick");
        let pos: Vec<[f64; 3]> = serde_json::from_value(v["positions"].clone()).expect("positions");
        out.insert(tick, pos);
    }
    out
}

#[test]
fn python_subscriber_sees_the_positions_keel_watch_sees_for_the_same_tick() {
    let Some(py) = python() else { return };
    // The falling cloth: every tick has new positions, so agreeing ticks are a real check.
    let server = Server::with_scene("py", &scene("cloth.toml"), &[]);
    // keel watch first, and the Python side only once watch prints: watch then sees the ticks
    // the Python side sees, and is stopped once it has printed the last of them.
    let mut watch = server.spawn_keel(&["watch"], Stdio::piped());
    let watch_stdout = BufReader::new(watch.stdout.take().expect("piped"));
    let (lines, watch_lines) = mpsc::channel();
    let reader = std::thread::spawn(move || {
        for line in watch_stdout.lines() {
            if line.map(|l| lines.send(l)).is_err() {
                break;
            }
        }
    });
    let first = watch_lines
        .recv_timeout(TIMEOUT)
        .expect("keel watch's first line");
    let py_out = Command::new(&py)
        .current_dir(python_dir())
        .args([
            "keel_subscribe.py",
            "--namespace",
            &server.ns,
            "--count",
            "30",
        ])
        .args(["--timeout", "20"])
        .stdin(Stdio::null())
        .output()
        .expect("running the Python subscriber");
    assert!(
        py_out.status.success(),
        "keel_subscribe.py failed: {}",
        stderr(&py_out)
    );
    let py_states = by_tick(&String::from_utf8_lossy(&py_out.stdout));
    assert_eq!(py_states.len(), 30, "one line per state");
    let py_last = *py_states.keys().last().expect("a state");
    // Watch's lines up to the Python side's last tick.
    let mut watch_text = first + "\n";
    let deadline = Instant::now() + TIMEOUT;
    loop {
        let line = watch_lines
            .recv_timeout(deadline.saturating_duration_since(Instant::now()))
            .unwrap_or_else(|e| panic!("keel watch never reached tick {py_last}: {e}"));
        watch_text += &line;
        watch_text.push('\n');
        let v: Value = serde_json::from_str(&line).unwrap_or_else(|e| panic!("{e}: {line:.200}"));
        if v["tick"].as_u64().expect("a tick") >= py_last {
            break;
        }
    }
    // Ctrl-C, so watch leaves the namespace as it would for a user (its exit status is not
    // what this test checks: `--count` below is).
    keel_tests::signal(watch.id(), "INT");
    let start = Instant::now();
    while watch.try_wait().expect("keel watch").is_none() {
        if start.elapsed() > TIMEOUT {
            let _ = watch.kill();
            panic!("keel watch did not stop on SIGINT");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    reader.join().expect("the reader");
    let rust_states = by_tick(&watch_text);

    let common: Vec<u64> = py_states
        .keys()
        .filter(|t| rust_states.contains_key(t))
        .copied()
        .collect();
    assert!(
        common.len() >= 5,
        "too few ticks seen by both: python {:?}.., watch {:?}..",
        py_states.keys().take(5).collect::<Vec<_>>(),
        rust_states.keys().take(5).collect::<Vec<_>>()
    );
    for t in &common {
        let (a, b) = (&py_states[t], &rust_states[t]);
        assert_eq!(a.len(), 32 * 32, "tick {t}: the cloth's particle count");
        // Both print shortest round-trip decimals, so equal doubles give equal numbers.
        assert_eq!(a, b, "tick {t}: positions differ");
    }
    // The same fields as keel watch's lines (docs/viewer.md says so).
    let keys = |text: &str| -> Vec<String> {
        let v: Value = serde_json::from_str(text.lines().next().expect("a line")).unwrap();
        let mut k: Vec<String> = v.as_object().expect("an object").keys().cloned().collect();
        k.sort();
        k
    };
    assert_eq!(
        keys(&String::from_utf8_lossy(&py_out.stdout)),
        keys(&watch_text)
    );
    let (first, last) = (common[0], common[common.len() - 1]);
    assert_ne!(
        py_states[&first], py_states[&last],
        "the cloth moved between ticks {first} and {last}"
    );

    // `--count N`: N states, then a clean exit.
    let counted = server.keel(&["watch", "--count", "3"]);
    assert!(counted.status.success(), "{}", stderr(&counted));
    let text = String::from_utf8_lossy(&counted.stdout);
    assert_eq!(text.lines().count(), 3, "{text:.300}");
    assert_eq!(by_tick(&text).len(), 3, "three states of three ticks");
}

/// The arrays are views of the sample's shared memory, no copy: of the package's own
/// mapping of the same file (keel/shm.py), so the bytes are the sample's, and a view kept
/// past a load that moved the server's publisher to a bigger segment reads memory that is
/// still mapped (it read memory iceoryx2 had unmapped: a segfault; found from outside).
#[test]
fn python_arrays_are_views_of_the_shared_memory_sample() {
    let Some(py) = python() else { return };
    let server = Server::with_scene("pyview", &scene("spring-chain.toml"), &[]);
    let code = format!(
        r#"
import ctypes, mmap, numpy as np, keel, keel_subscribe as k
states = k.subscribe("{ns}", 20.0, idle_timeout=20.0)
s = next(states)
n = len(s.positions)
assert n > 0 and s.positions.shape == (n, 3) and s.velocities.shape == (n, 3)
# No copy: numpy does not own the data, a read-only view of a shared mapping.
assert not s.positions.flags.owndata and not s.positions.flags.writeable
b = s.positions
while isinstance(b, np.ndarray) and b.base is not None:
    b = b.base
assert isinstance(b, memoryview) and isinstance(b.obj, mmap.mmap), type(b)
assert s.velocities.ctypes.data == s.positions.ctypes.data + 24
# The same bytes as the ctypes view of particle 0 in iceoryx2's own mapping.
p0 = k.Particle.from_address(s._sample.payload_ptr)
assert list(p0.position) == s.positions[0].tolist()
assert list(p0.velocity) == s.velocities[0].tolist()
kept = s.copy()
s2 = next(states)
assert s2.tick > kept.tick
states.close()

# A view kept across a load of more particles than any scene before, then read.
with keel.Client("{ns}") as c:
    c.load_path("{cloth}")
    old = c.wait_state_where(lambda s: s.particle_count == 1024).positions
    c.load_path("{cloth100}")
    c.wait_state_where(lambda s: s.particle_count == 10000)
    for _ in range(10):
        c.wait_new_state()
    assert old.shape == (1024, 3) and np.isfinite(old.sum())
    c.load_path("{chain}")
print("ok", n, kept.tick, s2.tick)
"#,
        ns = server.ns,
        cloth = scene("cloth.toml").display(),
        cloth100 = scene("cloth-100.toml").display(),
        chain = scene("spring-chain.toml").display(),
    );
    let out = Command::new(&py)
        .current_dir(python_dir())
        .args(["-c", &code])
        .stdin(Stdio::null())
        .output()
        .expect("running python");
    let text = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success() && text.starts_with("ok "),
        "stdout {text}\nstderr {}",
        stderr(&out)
    );
}

#[test]
fn plot_trajectory_writes_a_png_of_the_recorded_states() {
    let Some(py) = python() else { return };
    let server = Server::with_scene("pyplot", &scene("cloth.toml"), &[]);
    let dir = std::env::temp_dir().join(format!("keel-plot-{}", server.ns));
    std::fs::create_dir_all(&dir).expect("a temp dir");
    let png = dir.join("trajectory.png");
    let out = Command::new(&py)
        .current_dir(python_dir())
        .args(["plot_trajectory.py", "--namespace", &server.ns])
        .args(["--particle", "1023", "--count", "30", "--timeout", "20"])
        .arg("--out")
        .arg(&png)
        .stdin(Stdio::null())
        .output()
        .expect("running plot_trajectory.py");
    assert!(out.status.success(), "{}", stderr(&out));
    assert!(String::from_utf8_lossy(&out.stdout).contains("30 states"));
    let bytes = std::fs::read(&png).expect("the PNG");
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"), "a PNG file");
    assert!(
        bytes.len() > 5_000,
        "a plot, not an empty image: {} bytes",
        bytes.len()
    );

    // A particle the scene does not have is an error message, not a traceback.
    let bad = Command::new(&py)
        .current_dir(python_dir())
        .args([
            "plot_trajectory.py",
            "--namespace",
            &server.ns,
            "--particle",
            "5000",
            "--timeout",
            "20",
        ])
        .arg("--out")
        .arg(dir.join("bad.png"))
        .stdin(Stdio::null())
        .output()
        .expect("running plot_trajectory.py");
    assert_eq!(bad.status.code(), Some(2));
    assert!(stderr(&bad).contains("out of range"), "{}", stderr(&bad));
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn keel_subscribe_prints_the_state_of_a_server_paused_for_over_a_second() {
    let Some(py) = python() else { return };
    let server = Server::with_scene("pypaused", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let paused = c.pause().expect("pause");
    // Over a second of ticks (60 Hz): the history sample is older than keel_subscribe's
    // stale_after, yet current.
    let t = c.wait_stats(TIMEOUT).expect("stats").tick;
    c.wait_stats_where(TIMEOUT, |s| s.tick >= t + 75)
        .expect("ticks");
    let out = Command::new(&py)
        .current_dir(python_dir())
        .args(["keel_subscribe.py", "--namespace", &server.ns])
        .args(["--count", "1", "--timeout", "20"])
        .stdin(Stdio::null())
        .output()
        .expect("running keel_subscribe.py");
    assert!(out.status.success(), "{}", stderr(&out));
    let text = String::from_utf8_lossy(&out.stdout);
    let line: Value = serde_json::from_str(text.lines().next().expect("a line"))
        .unwrap_or_else(|e| panic!("{e}: {text:.300}"));
    assert_eq!(line["paused"], Value::Bool(true), "{text:.300}");
    assert_eq!(line["step"], paused.steps, "{text:.300}");
}

/// Runs Python code (cwd client/python, so `import keel` finds the package even when it is not
/// installed); its stdout, after checking it exited 0 and printed `ok` last.
fn run_python(py: &Path, code: &str) -> String {
    let out = Command::new(py)
        .current_dir(python_dir())
        .args(["-c", code])
        .stdin(Stdio::null())
        .output()
        .expect("running python");
    let text = String::from_utf8_lossy(&out.stdout).into_owned();
    assert!(
        out.status.success() && text.lines().last() == Some("ok"),
        "stdout {text}\nstderr {}",
        stderr(&out)
    );
    text
}

#[test]
fn the_python_package_drives_every_service_of_a_real_server() {
    let Some(py) = python() else { return };
    let mut server = Server::with_scene(
        "pypkg",
        &scene_file(&namespace("pypkg-scene"), &free_particles(3)),
        &[],
    );
    let other = scene_file(&namespace("pypkg-other"), &free_particles(5));
    let code = format!(
        r#"
import ctypes, keel, numpy as np
c = keel.Client("{ns}", 20.0)
st = c.status()
assert st.particle_count == 3 and st.rate_hz == 60.0 and not st.paused, st

# state: zero-copy views, the count from the header
s = c.wait_state(5.0)
assert s.positions.shape == (3, 3) and not s.positions.flags.owndata
assert not s.positions.flags.writeable
# (of the package's own mapping of the sample's memory, keel/shm.py: the same bytes)
assert s.velocities.ctypes.data == s.positions.ctypes.data + 24
assert bytes(s.positions[0].data) == ctypes.string_at(s._sample.payload_ptr, 24)
n = c.wait_new_state(5.0)
assert n.tick > s.tick or n.steps > s.steps
# in order, each once: the ticks of consecutive next states rise
ticks = [c.wait_next_state(5.0).tick for _ in range(4)]
assert all(b > a for a, b in zip(ticks, ticks[1:])) and ticks[0] > n.tick, (n.tick, ticks)
# the accuracy of the step that made it: one step a tick (no budget), within no budget
assert n.substeps == 1 and not n.budget_limited, n.__dict__
assert n.error_estimate >= 0.0 and np.isfinite(n.error_estimate), n.__dict__

# scene and stats
sc = c.scene(5.0)
assert sc.name == "free" and sc.particle_count == 3 and len(sc.items) == 0, sc
assert sc.drag_stiffness == 400.0 and sc.drag_max_force == 1e4
stats = c.wait_stats(5.0)
assert stats.particle_count == 3 and stats.rate_hz == 60.0
assert stats.step_budget == 0.0 and stats.substep_limit == 0 and stats.budget_limited == 0

# control: pause, a wait while paused returns the current state at once, lockstep
p = c.pause()
assert p.paused
cur = c.wait_state(1.0)
assert cur.paused and cur.steps == p.steps
assert c.wait_state(1.0) is cur
try:
    c.wait_new_state(0.3)
    raise AssertionError("a new state while paused")
except keel.Timeout:
    pass
for k in range(1, 4):
    done = c.step(1)
    assert done.steps == p.steps + k, done
    s = c.wait_state_where(lambda s: s.steps == done.steps, 5.0)
    assert s.paused
r = c.reset()
assert r.steps == 0
z = c.wait_state(1.0)
# no step made the reset state
assert z.steps == 0 and z.substeps == 0 and z.error_estimate == 0.0, z.__dict__
assert c.set_rate(120).rate_hz == 120.0
g = c.set("integrator.dt=0.01")
assert c.wait_scene_after(g.generation - 1, 5.0).tick_seconds == 0.01
loaded = c.load_path("{other}")
assert loaded.particle_count == 5
assert c.wait_state(5.0).particle_count == 5
text = open("{other}").read().replace('name = "free"', 'name = "free-text"')
t = c.load_text(text)
assert c.wait_scene_after(loaded.generation, 5.0).name == "free-text"
try:
    c.step(0)
    raise AssertionError("step 0 accepted")
except ValueError:
    pass
try:
    c.set("no-equals-sign")
    raise AssertionError("a bad set accepted")
except keel.Refused as e:
    assert "PATH=VALUE" in str(e), e
c.resume()
try:
    c.step(1)
    raise AssertionError("a step while running")
except keel.Refused as e:
    assert "paused" in str(e), e

# drags: a force held over three leases, kept alive by the client's waits
before = c.wait_stats(5.0)
d = c.drag_force(0, (1.0, 0.0, 0.0))
c.sleep(1.5)
held = c.wait_stats(5.0)
assert held.active_drags == 1 and held.expired_drags == before.expired_drags, held.as_dict()
x = c.wait_new_state(5.0).velocities[0][0]
assert x > 0.5, x
d.update((0.0, 1.0, 0.0))
d.release()
c.wait_stats_where(lambda s: s.active_drags == 0, 5.0)
# a mouse spring to a point, the server's defaults
sp = c.drag_to(1, (1.0, 2.0, 0.0))
c.wait_stats_where(lambda s: s.active_drags == 1, 5.0)
c.sleep(0.3)
sp.release()
# refused with the server's reason
for args, why in [((2, (1e9, 0, 0)), "force above")]:
    try:
        c.drag_force(*args)
        raise AssertionError("accepted " + repr(args))
    except keel.Refused as e:
        assert why in str(e), e
# not a vector of three finite numbers: refused here, before anything is sent (a NaN
# update ended the drag at the server while it stayed active here; "123" was (1, 2, 3))
held = c.drag_force(2, (1, 0, 0))
for bad, err in [((float("nan"), 0, 0), ValueError), ("123", TypeError)]:
    for call in (lambda: c.drag_force(2, bad), lambda: held.update(bad)):
        try:
            call()
            raise AssertionError("accepted " + repr(bad))
        except err as e:
            assert "3-vector" in str(e), e
assert held.active
held.release()
# a drag as a context manager is released at the block's end, an exception's too
try:
    with c.drag_force(2, (1, 0, 0)) as scoped:
        assert scoped.active
        raise KeyError("inside")
except KeyError:
    pass
assert not scoped.active
# a timeout that is not a number of seconds >= 0 is an error, not a wait for good
for bad in [float("nan"), -1.0, "1", None]:
    for call in (lambda: c.sleep(bad), lambda: c.wait_state(bad), lambda: c.ping(bad)):
        try:
            call()
            raise AssertionError("timeout accepted: " + repr(bad))
        except ValueError as e:
            assert "seconds" in str(e), e
# a count the wire's u64 cannot hold is an error, not a wrapped count
for n in [2**64 + 3, -1]:
    try:
        c.request(4, count=n)
        raise AssertionError("count accepted: " + repr(n))
    except ValueError as e:
        assert "2^64" in str(e), e
try:
    c.drag_force(99, (1, 0, 0))
    raise AssertionError("an index out of range accepted")
except ValueError as e:
    assert "out of range" in str(e), e
assert c.wait_stats(5.0).rejected_by() == {{"force_over_limit": 1}}

# bad input: clear errors
try:
    keel.Client("bad/ns", 0.1)
    raise AssertionError("a bad namespace accepted")
except ValueError:
    pass
try:
    keel.Client("{ns}-nobody", 0.2)
    raise AssertionError("a server where there is none")
except keel.NoServer:
    pass

# shutdown: answered, then the server goes away and waits say so
c.shutdown()
gone = False
for _ in range(100):  # the states already published, then the goodbye
    try:
        c.wait_new_state(10.0)
    except keel.ServerGone:
        gone = True
        break
assert gone, "no ServerGone after shutdown"
c.close()
# a closed client's calls are KeelErrors, not AttributeErrors from inside
for call in (lambda: c.sleep(0.1), lambda: c.node_id, lambda: c.wait_state(0.1)):
    try:
        call()
        raise AssertionError("a closed client answered")
    except keel.KeelError as e:
        assert "closed" in str(e), e
print("ok")
"#,
        ns = server.ns,
        other = other.display()
    );
    run_python(&py, &code);
    assert!(server.wait_exit().success(), "the server shut down cleanly");
}

#[test]
fn the_python_examples_step_in_lockstep_and_drag_from_a_script() {
    let Some(py) = python() else { return };
    let server = Server::with_scene(
        "pyexamples",
        &scene_file(&namespace("pyexamples-scene"), &free_particles(2)),
        &[],
    );
    let lock = Command::new(&py)
        .current_dir(python_dir())
        .args([
            "examples/lockstep.py",
            "--namespace",
            &server.ns,
            "--steps",
            "5",
        ])
        .stdin(Stdio::null())
        .output()
        .expect("lockstep.py");
    assert!(lock.status.success(), "{}", stderr(&lock));
    let lines: Vec<Value> = String::from_utf8_lossy(&lock.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("JSON"))
        .collect();
    assert_eq!(lines.len(), 5);
    for w in lines.windows(2) {
        assert_eq!(w[1]["step"].as_u64(), w[0]["step"].as_u64().map(|s| s + 1));
        assert_eq!(w[1]["paused"], Value::Bool(true));
    }
    let mut c = server.client();
    assert!(!c.ping().expect("status").paused, "resumed at the end");
    // Ended by a signal mid-run (SIGTERM: CI may run with SIGINT ignored; the package turns
    // both into KeyboardInterrupt), it resumes the server and says so, exit 130; it left the
    // server paused, with a traceback.
    let mut long = Command::new(&py)
        .current_dir(python_dir())
        .args(["examples/lockstep.py", "--namespace", &server.ns])
        .args(["--steps", "10000000"])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("lockstep.py");
    let mut first = String::new();
    std::io::BufRead::read_line(
        &mut std::io::BufReader::new(long.stdout.as_mut().expect("stdout")),
        &mut first,
    )
    .expect("a first line");
    assert!(first.contains("\"step\""), "{first}");
    let killed = Command::new("kill")
        .args(["-TERM", &long.id().to_string()])
        .status()
        .expect("kill");
    assert!(killed.success());
    // Bounded: a lockstep.py that ignored the signal would hang the test run.
    let pid = long.id();
    let (tx, rx) = std::sync::mpsc::channel();
    std::thread::spawn(move || {
        let _ = tx.send(long.wait_with_output());
    });
    let out = match rx.recv_timeout(TIMEOUT) {
        Ok(out) => out.expect("lockstep.py ends"),
        Err(_) => {
            keel_tests::signal(pid, "KILL");
            panic!("lockstep.py did not end within {TIMEOUT:?} of SIGTERM");
        }
    };
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(130), "{err}");
    assert!(err.contains("interrupted; the server is resumed"), "{err}");
    assert!(!err.contains("Traceback"), "{err}");
    assert!(
        !c.ping().expect("status").paused,
        "resumed after the signal"
    );

    let drag = Command::new(&py)
        .current_dir(python_dir())
        .args(["examples/drag.py", "--namespace", &server.ns])
        .args(["--particle", "1", "--force", "0,3,0", "--for", "1.0"])
        .stdin(Stdio::null())
        .output()
        .expect("drag.py");
    assert!(drag.status.success(), "{}", stderr(&drag));
    let v: Value = serde_json::from_slice(&drag.stdout).expect("JSON");
    assert_eq!(v["active_drags"], 1, "held for a second: {v}");
    let (y0, y1) = (
        v["before"][1].as_f64().expect("y"),
        v["after"][1].as_f64().expect("y"),
    );
    assert!(y1 > y0 + 0.5, "3 N on 1 kg for 1 s moves it up: {v}");
    let spring = Command::new(&py)
        .current_dir(python_dir())
        .args(["examples/drag.py", "--namespace", &server.ns])
        .args(["--particle", "0", "--to", "0,1e9,0", "--for", "0.2"])
        .stdin(Stdio::null())
        .output()
        .expect("drag.py");
    assert_eq!(spring.status.code(), Some(1), "a target too far is refused");
    assert!(
        stderr(&spring).contains("target farther"),
        "{}",
        stderr(&spring)
    );
}

#[test]
fn python_wire_structs_match_protocol_md_and_any_slice_length_convention() {
    let Some(py) = python() else { return };
    let doc = Path::new(env!("CARGO_MANIFEST_DIR")).join("../docs/protocol.md");
    let code = format!(
        r#"
import ctypes, re
from keel import wire
doc = open("{doc}").read().splitlines()
by_name = {{t.type_name(): t for t in wire.STRUCTS}}
seen = set()
for i, line in enumerate(doc):
    m = re.match(r'### `(keel::\w+)`', line)
    if not m:
        continue
    name = m.group(1)
    t = by_name[name]
    size = int(re.search(r": (\d+) bytes", doc[i + 2]).group(1))
    assert ctypes.sizeof(t) == size, (name, ctypes.sizeof(t), size)
    j = next(k for k in range(i, len(doc)) if doc[k].startswith("| offset | field |"))
    rows = []
    for row in doc[j + 2:]:
        if not row.startswith("|"):
            break
        cells = [c.strip() for c in row.strip().strip("|").split(" | ")]
        rows.append((int(cells[0]), cells[1].strip("`"), int(cells[3])))
    fields = [(getattr(t, f).offset, f, getattr(t, f).size) for f, _ in t._fields_]
    assert rows == fields, (name, rows, fields)
    seen.add(name)
assert seen == set(by_name), seen ^ set(by_name)
# The refusal codes and names are the doc's.
codes = {{int(r.split("|")[1]): r.split("`")[1] for r in doc if r.startswith("| ") and "`refusal::" in r}}
assert {{k: "refusal::" + v.upper() for k, (v, _) in wire.REFUSALS.items()}} == codes, codes

# iceoryx2's Python Slice.len() is bytes in 0.10 (issue #1533), elements once fixed: both are
# taken, anything else refused.
P = wire.Particle
assert wire.slice_bytes(1024, 1024 * 48, P, "s") == 1024 * 48
assert wire.slice_bytes(1024, 1024, P, "s") == 1024 * 48
assert wire.slice_bytes(0, 0, P, "s") == 0
for bad in (21, 1023, 1025, 1024 * 48 + 1):
    try:
        wire.slice_bytes(1024, bad, P, "state sample")
        raise AssertionError(bad)
    except wire.WireError as e:
        assert "1024 elements" in str(e), e
print("ok")
"#,
        doc = doc.display()
    );
    run_python(&py, &code);
}

#[test]
fn ctrl_c_ends_a_python_clients_wait_and_releases_its_drag() {
    let Some(py) = python() else { return };
    let server = Server::with_scene(
        "pysigint",
        &scene_file(&namespace("pysigint-scene"), &free_particles(2)),
        &["--lease-ms", "60000"],
    );
    let mut c = server.client();
    let code = format!(
        // SIGINT as a terminal leaves it: the harness may start this with SIGINT ignored
        // (a background job's), which the package keeps, as Python does (CI ran so).
        "import signal\nsignal.signal(signal.SIGINT, signal.default_int_handler)\n\
         import keel\nwith keel.Client('{ns}', 20.0) as c:\n    d = c.drag_force(1, (0.0, 1.0, 0.0))\n    \
         print('holding', flush=True)\n    try:\n        c.sleep(60.0)\n    except KeyboardInterrupt:\n        \
         print('interrupted', flush=True)\n        raise\n",
        ns = server.ns
    );
    let mut child = Command::new(&py)
        .current_dir(python_dir())
        .args(["-c", &code])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("python");
    // Once it sleeps holding the drag (its start confirmed).
    let mut stdout = BufReader::new(child.stdout.take().expect("piped"));
    let mut line = String::new();
    stdout.read_line(&mut line).expect("python's first line");
    assert_eq!(line.trim(), "holding", "{line}");
    let before = c
        .wait_stats_where(TIMEOUT, |s| s.active_drags == 1)
        .expect("the Python drag is held");
    keel_tests::signal(child.id(), "INT");
    let start = Instant::now();
    while child.try_wait().expect("python").is_none() {
        if start.elapsed() > TIMEOUT {
            let _ = child.kill();
            panic!("Ctrl-C did not end the Python client's sleep");
        }
        std::thread::sleep(Duration::from_millis(20));
    }
    let mut text = String::new();
    std::io::Read::read_to_string(&mut stdout, &mut text).expect("python's output");
    let out = child.wait_with_output().expect("python's stderr");
    assert!(text.contains("interrupted"), "{text}\n{}", stderr(&out));
    // Released by the client (an end), not ended by its death or the minute-long lease.
    let after = c
        .wait_stats_where(TIMEOUT, |s| s.active_drags == 0)
        .expect("the drag ends");
    assert_eq!(
        after.expired_drags, before.expired_drags,
        "released, not expired"
    );
}

/// keel_subscribe.py ends with an error when the server goes away before its --count (it
/// once exited 0 without a word, the stream's going quiet taken for its end), and refuses a
/// --count below 1 (it printed one state and exited 0).
#[test]
fn keel_subscribe_reports_a_server_that_went_away_and_refuses_a_count_below_one() {
    let Some(py) = python() else { return };
    let bad = Command::new(&py)
        .current_dir(python_dir())
        .args(["keel_subscribe.py", "--count", "0"])
        .stdin(Stdio::null())
        .output()
        .expect("running keel_subscribe.py");
    assert_eq!(bad.status.code(), Some(2), "{}", stderr(&bad));
    assert!(stderr(&bad).contains("--count"), "{}", stderr(&bad));

    let mut server = Server::with_scene("pygone", &scene("spring-chain.toml"), &[]);
    let mut sub = Command::new(&py)
        .current_dir(python_dir())
        .args([
            "keel_subscribe.py",
            "--namespace",
            &server.ns,
            "--timeout",
            "3",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting keel_subscribe.py");
    let mut lines = BufReader::new(sub.stdout.take().unwrap()).lines();
    let first = lines.next().expect("a first state").expect("a line");
    assert!(first.contains("\"tick\""), "{first}");
    server.signal("INT");
    assert!(server.wait_exit().success());
    for _ in lines.by_ref() {}
    let out = sub.wait_with_output().expect("keel_subscribe.py ends");
    let err = String::from_utf8_lossy(&out.stderr);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(err.contains("the server went away"), "{err}");
}

/// Found from outside: a view of a state read after its client closed segfaulted Python; a
/// released drag's `update` restarted it unseen; a drag client kept its `stats` subscriber
/// for good (24 filled the server's slots); numpy integers were refused as indices; a closed
/// client failed with an AttributeError; and requests to a server that had shut down waited
/// their whole timeout and raised Timeout instead of ServerGone.
#[test]
fn the_python_client_outlives_close_and_names_what_it_cannot_do() {
    let Some(py) = python() else { return };
    let mut server = Server::with_scene(
        "pyclose",
        &scene_file(&namespace("pyclose-scene"), &free_particles(3)),
        &[],
    );
    let code = format!(
        r#"
import os, signal, keel, numpy as np
NS = "{ns}"
with keel.Client(NS) as c:
    s = c.wait_state()
    p, v = s.positions, s.velocities
# The views outlive the client: still readable, still finite numbers.
assert np.isfinite(p[2][1]) and np.isfinite(v[0][0]), (p, v)
c = keel.Client(NS)
d = c.drag_force(np.int64(1), (0.0, 1.0, 0.0))
assert c._stats_sub is None, "the confirmation's stats subscriber was given back"
d.release()
for again in (lambda: d.update((0.0, 2.0, 0.0)), d.refresh):
    try:
        again()
        raise SystemExit("a released drag was sent again")
    except keel.KeelError as e:
        assert "released" in str(e), e
for bad in (True, 1.5, -1):
    try:
        c.step(bad)
        raise SystemExit(f"step({{bad!r}}) was sent")
    except ValueError as e:
        assert "step count" in str(e), e
c.close()
try:
    c.ping()
    raise SystemExit("a closed client sent a request")
except keel.KeelError as e:
    assert "closed" in str(e), e
c = keel.Client(NS)
c.wait_state()
os.kill({pid}, signal.SIGTERM)
import time
time.sleep(1.0)
try:
    c.request(2, timeout=30.0)  # pause, with a timeout far past the server's going
    raise SystemExit("a gone server answered")
except keel.ServerGone as e:
    print("gone:", e)
c.close()
print("ok")
"#,
        ns = server.ns,
        pid = server.pid(),
    );
    // Another client sends a bad command every few milliseconds meanwhile: its refusals
    // must not fail the Python client's drag (confirmed by the server's list of held drags).
    let spammer = Spammer::start(&server.ns);
    run_python(&py, &code);
    assert!(spammer.stop() > 0);
    assert!(server.wait_exit().success());
}

/// A client's drags end with its server: after ServerGone, its waits resend none of them to
/// a server started since in the namespace (they did: the old client's force landed on the
/// fresh scene; found from outside), and each says it was released.
#[test]
fn a_python_clients_drags_end_with_its_server_and_reach_no_server_after_it() {
    let Some(py) = python() else { return };
    let mut server = Server::with_scene(
        "pyrestart",
        &scene_file(&namespace("pyrestart-scene"), &free_particles(2)),
        &[],
    );
    let code = format!(
        r#"
import subprocess, keel
c = keel.Client("{ns}", 20.0)
d = c.drag_force(0, (1.0, 0.0, 0.0))
c.shutdown()
gone = False
for _ in range(200):
    try:
        c.wait_new_state(10.0)
    except keel.ServerGone:
        gone = True
        break
assert gone and not d.active
try:
    d.refresh()
    raise AssertionError("a drag of a gone server refreshed")
except keel.KeelError as e:
    assert "released" in str(e), e
# The old server said goodbye; it is gone once its process has exited (reaped).
import os, time
for _ in range(400):
    try:
        os.kill({old_pid}, 0)
        time.sleep(0.05)
    except ProcessLookupError:
        break
log = open("{log}", "w+")
new = subprocess.Popen(
    ["{server}", "run", "--namespace", "{ns}", "--scene", "{scene}"],
    stdout=subprocess.DEVNULL, stderr=log,
)
try:
    try:
        watcher = keel.Client("{ns}", 20.0)
    except keel.KeelError as e:
        log.seek(0)
        raise AssertionError(f"{{e}}; the new server ({{new.poll()}}) said: {{log.read()}}")
    # The old client's waits go on (they may say the server is gone again, or not).
    for _ in range(10):
        try:
            c.sleep(0.1)
        except keel.KeelError:
            pass
    st = watcher.wait_stats_where(lambda s: s.tick > 30, 10.0)
    assert st.active_drags == 0, st
    watcher.shutdown()
    watcher.close()
finally:
    try:
        new.wait(20)
    finally:
        if new.poll() is None:
            new.kill()
assert new.returncode == 0, new.returncode
c.close()
print("ok")
"#,
        ns = server.ns,
        server = server_bin().display(),
        scene = scene_file(&namespace("pyrestart-scene2"), &free_particles(2)).display(),
        old_pid = server.pid(),
        log = std::env::temp_dir()
            .join(format!("keel-test-{}-new.stderr", server.ns))
            .display(),
    );
    // Reaped as soon as it exits: a zombie's pid still counts as a running server, and the
    // script's new server would refuse to start beside it.
    let reaper = std::thread::spawn(move || server.wait_exit());
    run_python(&py, &code);
    assert!(reaper.join().unwrap().success());
}
