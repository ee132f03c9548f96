//! Signals to the real `keel` client processes, against a real server: Ctrl-C (SIGINT) ends
//! `keel watch` cleanly with exit status 0; a watch or a drag stopped (SIGSTOP) and continued
//! (SIGCONT) goes on as if nothing happened (the SIGCONT interrupts its wait, which is no
//! reason to end it); a drag client stopped past its lease loses the drag on the server and
//! takes it up again with its next refresh once continued.

use std::io::{BufRead, BufReader, Lines};
use std::process::{Child, ChildStdout, ExitStatus, Stdio};
use std::time::{Duration, Instant};

use keel_tests::{keel_bin, scene, signal, Server};

const WAIT: Duration = keel_tests::TIMEOUT;

/// The process state letter from /proc (R, S, T for stopped, ...).
fn proc_state(pid: u32) -> Option<char> {
    let stat = std::fs::read_to_string(format!("/proc/{pid}/stat")).ok()?;
    // "pid (comm) S ...": the state follows the last ')'.
    stat.rsplit_once(')')?.1.trim_start().chars().next()
}

/// Waits until the process is in state `want` (polling /proc: no event tells a stop).
fn wait_state(pid: u32, want: char) {
    let start = Instant::now();
    while proc_state(pid) != Some(want) {
        assert!(
            start.elapsed() < WAIT,
            "process {pid} never got to state {want}"
        );
        std::thread::sleep(Duration::from_millis(5));
    }
}

fn wait_exit(child: &mut Child) -> ExitStatus {
    let start = Instant::now();
    loop {
        if let Some(st) = child.try_wait().unwrap() {
            return st;
        }
        if start.elapsed() > WAIT {
            let _ = child.kill();
            panic!("the process did not exit");
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

fn tick_of(line: &str) -> u64 {
    let v: serde_json::Value = serde_json::from_str(line).expect("a JSON line");
    v["tick"].as_u64().expect("a tick")
}

/// Starts `keel --namespace NS ARGS...` with its stdout and stderr as given.
fn spawn_keel(server: &Server, args: &[&str], stdout: Stdio, stderr: Stdio) -> Child {
    std::process::Command::new(keel_bin())
        .args(["--namespace", &server.ns, "--timeout", "20s"])
        .args(args)
        .stdin(Stdio::null())
        .stdout(stdout)
        .stderr(stderr)
        .spawn()
        .expect("starting keel")
}

struct Watch {
    child: Child,
    lines: Lines<BufReader<ChildStdout>>,
}

impl Watch {
    fn start(server: &Server, args: &[&str]) -> Watch {
        let mut cmd = vec!["watch"];
        cmd.extend_from_slice(args);
        let mut child = spawn_keel(server, &cmd, Stdio::piped(), Stdio::piped());
        let lines = BufReader::new(child.stdout.take().unwrap()).lines();
        Watch { child, lines }
    }

    fn next_tick(&mut self) -> u64 {
        let line = self
            .lines
            .next()
            .expect("keel watch ended early")
            .expect("reading keel watch");
        tick_of(&line)
    }

    fn stderr(&mut self) -> String {
        let mut s = String::new();
        use std::io::Read;
        if let Some(mut e) = self.child.stderr.take() {
            let _ = e.read_to_string(&mut s);
        }
        s
    }
}

#[test]
fn ctrl_c_ends_keel_watch_with_exit_status_0() {
    let server = Server::with_scene("sigint", &scene("spring-chain.toml"), &[]);
    for args in [&[][..], &["--stats"][..]] {
        let mut w = Watch::start(&server, args);
        let t = w.next_tick();
        assert!(w.next_tick() > t);
        signal(w.child.id(), "INT");
        let st = wait_exit(&mut w.child);
        let err = w.stderr();
        assert_eq!(
            st.code(),
            Some(0),
            "keel watch {args:?} at Ctrl-C: {st:?}, {err}"
        );
        assert!(err.is_empty(), "nothing on stderr: {err}");
    }
}

#[test]
fn a_watch_stopped_and_continued_keeps_watching_to_the_same_deadline() {
    let server = Server::with_scene("sigstop", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    for args in [&[][..], &["--stats"][..]] {
        let mut w = Watch::start(&server, args);
        let pid = w.child.id();
        let first = w.next_tick();
        signal(pid, "STOP");
        wait_state(pid, 'T');
        // Stopped while the server goes on for 30 ticks (half a second at 60 Hz).
        let t = c.wait_stats(WAIT).unwrap().tick;
        c.wait_stats_where(WAIT, |s| s.tick >= t + 30).unwrap();
        signal(pid, "CONT");
        // It goes on printing newer states: the SIGCONT that interrupted its wait was retried.
        let mut last = first;
        let mut newer = 0;
        while newer < 5 {
            let tick = w.next_tick();
            assert!(tick >= last, "ticks in order: {tick} after {last}");
            if tick > t + 30 {
                newer += 1;
            }
            last = tick;
        }
        assert!(
            w.child.try_wait().unwrap().is_none(),
            "keel watch {args:?} still runs after SIGCONT"
        );
        signal(pid, "INT");
        let st = wait_exit(&mut w.child);
        let err = w.stderr();
        assert_eq!(st.code(), Some(0), "keel watch {args:?}: {st:?}, {err}");
        assert!(!err.contains("timed out"), "{err}");
    }
}

#[test]
fn a_drag_stopped_and_continued_is_still_held_and_ctrl_c_releases_it() {
    let server = Server::with_scene("sigdrag", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let mut drag = spawn_keel(
        &server,
        &["drag", "--particle", "5", "--force", "0,1,0"],
        Stdio::null(),
        Stdio::piped(),
    );
    let pid = drag.id();
    c.wait_stats_where(WAIT, |s| s.active_drags == 1).unwrap();
    signal(pid, "STOP");
    wait_state(pid, 'T');
    // Stopped for 10 ticks, well inside the 500 ms lease.
    let t = c.wait_stats(WAIT).unwrap().tick;
    c.wait_stats_where(WAIT, |s| s.tick >= t + 10).unwrap();
    signal(pid, "CONT");
    // A second and a half later (past three leases) it still holds the drag: it refreshes.
    let t = c.wait_stats(WAIT).unwrap().tick;
    let st = c.wait_stats_where(WAIT, |s| s.tick >= t + 90).unwrap();
    assert!(
        drag.try_wait().unwrap().is_none(),
        "keel drag still runs after SIGCONT"
    );
    assert_eq!(st.active_drags, 1, "{st:?}");
    signal(pid, "INT");
    let status = wait_exit(&mut drag);
    assert_eq!(status.code(), Some(0), "{status:?}");
    let st = c
        .wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("Ctrl-C released the drag");
    assert_eq!(st.expired_drags, 0, "released, not expired: {st:?}");
}

#[test]
fn a_drag_stopped_past_its_lease_expires_and_resumes_when_continued() {
    // A short lease, so that a stop of half a second outlasts it.
    let server = Server::with_scene(
        "sigdraglease",
        &scene("spring-chain.toml"),
        &["--lease-ms", "150"],
    );
    let mut c = server.client();
    let mut drag = spawn_keel(
        &server,
        &["drag", "--particle", "5", "--force", "0,1,0"],
        Stdio::null(),
        Stdio::piped(),
    );
    let pid = drag.id();
    c.wait_stats_where(WAIT, |s| s.active_drags == 1).unwrap();
    signal(pid, "STOP");
    wait_state(pid, 'T');
    // The lease runs out while the client is stopped: the server ends the drag.
    let st = c
        .wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("the stopped client's drag expired");
    assert_eq!(st.expired_drags, 1, "{st:?}");
    signal(pid, "CONT");
    // Its next refresh carries the whole drag, and an update of an unknown drag starts it:
    // the drag is back, and the client goes on holding it.
    c.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the continued client's drag is back");
    let t = c.wait_stats(WAIT).unwrap().tick;
    let st = c.wait_stats_where(WAIT, |s| s.tick >= t + 30).unwrap();
    assert_eq!(st.active_drags, 1, "still held: {st:?}");
    assert_eq!(st.expired_drags, 1, "no second expiry: {st:?}");
    assert!(drag.try_wait().unwrap().is_none(), "keel drag still runs");
    signal(pid, "INT");
    let status = wait_exit(&mut drag);
    let mut err = String::new();
    use std::io::Read;
    let _ = drag.stderr.take().unwrap().read_to_string(&mut err);
    assert_eq!(status.code(), Some(0), "{status:?}: {err}");
    c.wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("Ctrl-C released the drag");
}

#[test]
fn sigterm_stops_a_server_whose_every_tick_overruns() {
    // The 100 x 100 cloth at 10 kHz: every tick ends past the next deadline, so the loop never
    // waits (where it used to be the only place that noticed a termination request).
    let mut server = Server::with_scene(
        "sigtermbusy",
        &scene("cloth-100.toml"),
        &["--rate", "10000"],
    );
    let mut c = server.client();
    let st = c.wait_stats_where(WAIT, |s| s.overruns >= 20).unwrap();
    assert!(
        st.overruns * 2 >= st.tick,
        "most ticks overrun: {} of {}",
        st.overruns,
        st.tick
    );
    drop(c);
    server.signal("TERM");
    let status = server.wait_exit();
    assert_eq!(status.code(), Some(0), "{status:?}");
}

#[test]
fn a_server_stopped_and_continued_goes_on_ticking() {
    // At 60 Hz the loop spends its time in the WaitSet's epoll, which a SIGCONT cuts short;
    // that interruption once made the server shut down.
    let mut server = Server::with_scene("sigstopserver", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let pid = server.pid();
    for _ in 0..3 {
        let t = c.wait_stats(WAIT).unwrap().tick;
        signal(pid, "STOP");
        wait_state(pid, 'T');
        std::thread::sleep(Duration::from_millis(100));
        signal(pid, "CONT");
        c.wait_stats_where(WAIT, |s| s.tick >= t + 20)
            .expect("the continued server ticks on");
    }
    assert!(c.ping().is_ok(), "and answers");
    drop(c);
    server.signal("TERM");
    let status = server.wait_exit();
    assert_eq!(status.code(), Some(0), "{status:?}");
}

/// SIGTERM (as Ctrl-C) ends a `keel step` of many ticks, which once went on waiting for all
/// of them (and ignored both signals); the server, its client gone, cuts the step short
/// instead of stepping on for nobody, and takes the next step as usual.
#[test]
fn sigterm_ends_a_long_keel_step_and_the_server_stops_stepping() {
    let server = Server::with_scene(
        "stepterm",
        &scene("spring-chain.toml"),
        &["--paused", "--rate", "20"],
    );
    let mut c = server.client();
    let mut step = spawn_keel(&server, &["step", "1000000"], Stdio::null(), Stdio::piped());
    let s0 = c.wait_stats(WAIT).unwrap();
    c.wait_stats_where(WAIT, |s| s.steps >= s0.steps + 3)
        .expect("the step runs");
    signal(step.id(), "TERM");
    let st = wait_exit(&mut step);
    let mut err = String::new();
    std::io::Read::read_to_string(&mut step.stderr.take().unwrap(), &mut err).unwrap();
    assert_eq!(st.code(), Some(1), "{st:?} {err}");
    assert_eq!(err.trim(), "keel: interrupted", "{err}");
    // The steps stop: two stats 20 ticks apart with the same step count (the server sees
    // the client's pending answer dropped at its next tick).
    keel_tests::steps_stop(&mut c, s0.tick).unwrap_or_else(|steps| {
        panic!("the server still steps for a client that left: step {steps}")
    });
    let r = c.step(3).expect("a new step");
    assert!(r.message.contains("stepped 3"), "{r:?}");
}

/// `timeout` and systemd send SIGCONT right after SIGTERM. iceoryx2 records only the last
/// signal it catches, SIGCONT among them, so the SIGCONT erased the termination request and
/// the server ran on (2 of 10 tries, found from outside). Ten tries, each SIGTERM followed by
/// a SIGCONT at once: the server ends every time.
#[test]
fn sigterm_then_sigcont_as_timeout_sends_them_stops_the_server() {
    for i in 0..10 {
        let mut server =
            Server::with_scene(&format!("sigtermcont{i}"), &scene("spring-chain.toml"), &[]);
        let mut c = server.client();
        c.wait_state(WAIT).expect("a state");
        drop(c);
        let pid = server.pid() as libc::pid_t;
        // SAFETY: signals to the child this test started, by its pid.
        unsafe {
            libc::kill(pid, libc::SIGTERM);
            libc::kill(pid, libc::SIGCONT);
        }
        let status = server.wait_exit();
        assert_eq!(status.code(), Some(0), "try {i}: {status:?}");
    }
}
