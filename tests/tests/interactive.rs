//! The interactive server, end to end: the real `keel-server run` driven by client
//! processes (`keel`) and by the client library, each test under its own namespace.
//! Assertions count ticks and steps, never wall time; timeouts are generous.

use std::process::Stdio;
use std::time::Duration;

use keel_client::Error;
use keel_proto::{action, drag_kind, op, ControlRequest, DragCommand};
use keel_tests::*;

const WAIT: Duration = TIMEOUT;

fn particle_on_line(tag: &str, extra: &[&str]) -> Server {
    // The scene's own constant force is switched off: only the drag pulls.
    let mut args = vec!["--set", "effects.constant_forces.0.force=[0.0, 0.0, 0.0]"];
    args.extend_from_slice(extra);
    Server::with_scene(tag, &scene("particle-on-line.toml"), &args)
}

#[test]
fn a_drag_pulls_the_particle_along_the_line_and_stops_accelerating_when_released() {
    // A long lease: the test steps by hand and must not race it.
    let server = particle_on_line("line", &["--paused", "--lease-ms", "60000"]);
    let mut c = server.client();
    let s0 = c.wait_state(WAIT).expect("the initial state");
    assert_eq!(s0.particles[0].velocity, [0.0; 3]);

    // F = (60, 30, 0) N on 1 kg: x accelerates at 60 m/s^2, the penalty holds y near 0.
    let drag = c.drag_force(0, [60.0, 30.0, 0.0]).unwrap();
    c.wait_stats_where(WAIT, |s| s.active_drags == 1).unwrap();
    let st = c.step(10).expect("step 10");
    let s1 = c
        .wait_state_where(WAIT, |s| s.header.steps == st.steps)
        .unwrap();
    let p = s1.particles[0];
    let dt = 1.0 / 60.0;
    // Backward Euler under a constant force: v = F t / m exactly.
    assert!((p.velocity[0] - 60.0 * 10.0 * dt).abs() < 1e-6, "{p:?}");
    assert!(p.position[0] > 0.5, "pulled along x: {p:?}");
    assert!(p.position[1].abs() < 1e-6, "stays near the axis: {p:?}");
    assert!(p.position[2].abs() < 1e-12, "stays in its plane: {p:?}");

    c.release(drag).unwrap();
    c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    let st = c.step(10).unwrap();
    let s2 = c
        .wait_state_where(WAIT, |s| s.header.steps == st.steps)
        .unwrap();
    let q = s2.particles[0];
    assert!(
        (q.velocity[0] - p.velocity[0]).abs() < 1e-9,
        "no acceleration after the release: {p:?} -> {q:?}"
    );
    assert!(q.position[0] > p.position[0] + 9.0 * dt * p.velocity[0]);
    assert!(q.position[1].abs() < 1e-6);
}

#[test]
fn pause_step_n_resume_advances_exactly_n_ticks() {
    let server = Server::with_scene("step", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let paused = c.pause().unwrap();
    assert!(paused.paused);
    let done = c.step(7).expect("step 7");
    assert_eq!(done.steps, paused.steps + 7);
    // Twenty more ticks pass: nothing moves while paused.
    let t = c.wait_stats(WAIT).unwrap().tick;
    let later = c.wait_stats_where(WAIT, |s| s.tick >= t + 20).unwrap();
    assert_eq!(later.steps, paused.steps + 7);
    let s = c.wait_state(WAIT).unwrap();
    assert_eq!(s.header.steps, paused.steps + 7);

    // Step needs the pause; after resume it runs again.
    c.resume().unwrap();
    assert!(matches!(c.step(1), Err(Error::Refused(_))));
    c.wait_stats_where(WAIT, |s| s.steps > paused.steps + 7 + 5)
        .unwrap();
}

#[test]
fn a_late_joiner_gets_the_latest_state_and_the_scene_at_once() {
    let server = Server::with_scene("late", &scene("spring-chain.toml"), &[]);
    let mut first = server.client();
    first.wait_stats_where(WAIT, |s| s.steps >= 20).unwrap();
    first.subscribe_state().unwrap();
    let paused = first.pause().unwrap();
    // Paused: no new state is published from here on, only the history can deliver it.
    let last = first
        .wait_state_where(WAIT, |s| s.header.steps == paused.steps)
        .unwrap();

    let mut late = server.client();
    let s = late.wait_state(WAIT).expect("the history sample");
    assert_eq!(s.header.steps, paused.steps);
    assert_eq!(s.particles, last.particles);
    let scene = late.scene(WAIT).expect("the scene from history");
    assert_eq!(scene.header.name(), "spring-chain");
    assert_eq!(scene.header.particle_count, 6);
    let edges: Vec<_> = scene.edges().collect();
    assert_eq!(edges, vec![(0, 1), (1, 2), (2, 3), (3, 4), (4, 5)]);
    assert_eq!(scene.pinned().collect::<Vec<_>>(), vec![0]);
}

#[test]
fn a_client_killed_in_mid_drag_leaves_no_force_behind() {
    let server = Server::with_scene(
        "kill",
        &scene_file(&namespace("kill-scene"), &free_particles(1)),
        &[],
    );
    let mut c = server.client();
    let mut dragger = server.spawn_keel(
        &["drag", "--particle", "0", "--force", "20,0,0"],
        Stdio::null(),
    );
    c.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the drag starts");
    // Mid-drag: the particle is accelerating.
    let a = c.wait_state(WAIT).unwrap();
    let b = c
        .wait_state_where(WAIT, |s| s.header.steps > a.header.steps)
        .unwrap();
    assert!(b.particles[0].velocity[0] > a.particles[0].velocity[0]);

    dragger.kill().unwrap(); // SIGKILL: no chance to release
    dragger.wait().unwrap();
    let killed_at = c.wait_stats(WAIT).unwrap();
    let gone = c
        .wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("the drag ends");
    // Within the lease (500 ms = 30 ticks at 60 Hz), with room for a loaded machine.
    assert!(
        gone.tick - killed_at.tick <= 45,
        "the drag lasted {} ticks after the kill",
        gone.tick - killed_at.tick
    );
    assert_eq!(gone.expired_drags, killed_at.expired_drags + 1);
    // No force: the velocity stays put.
    let s1 = c
        .wait_state_where(WAIT, |s| s.header.tick > gone.tick)
        .unwrap();
    let s2 = c
        .wait_state_where(WAIT, |s| s.header.steps >= s1.header.steps + 5)
        .unwrap();
    assert_eq!(s1.particles[0].velocity, s2.particles[0].velocity);
}

#[test]
fn two_clients_drag_different_particles_at_once() {
    let server = Server::with_scene(
        "two",
        &scene_file(&namespace("two-scene"), &free_particles(3)),
        &[],
    );
    let mut c = server.client();
    let mut a = server.spawn_keel(
        &["drag", "--particle", "0", "--force", "10,0,0"],
        Stdio::null(),
    );
    let mut b = server.spawn_keel(
        &[
            "drag",
            "--particle",
            "2",
            "--to",
            "2,-5,0",
            "--stiffness",
            "50",
        ],
        Stdio::null(),
    );
    c.wait_stats_where(WAIT, |s| s.active_drags == 2)
        .expect("both drags active");
    let s0 = c.wait_state(WAIT).unwrap();
    let s1 = c
        .wait_state_where(WAIT, |s| s.header.steps >= s0.header.steps + 10)
        .unwrap();
    let (p0, p1, p2) = (s1.particles[0], s1.particles[1], s1.particles[2]);
    assert!(p0.velocity[0] > s0.particles[0].velocity[0], "{p0:?}");
    assert_eq!(p0.velocity[1], 0.0);
    assert!(p2.position[1] < s0.particles[2].position[1], "{p2:?}");
    assert!(p2.position[1] < 0.0 && p2.position[0] == 2.0, "{p2:?}");
    assert_eq!(p1.velocity, [0.0; 3], "the undragged particle stays");
    for child in [&mut a, &mut b] {
        keel_tests::signal(child.id(), "INT"); // Ctrl-C: each releases its drag
        assert!(child.wait().unwrap().success());
    }
    let st = c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    assert_eq!(st.expired_drags, 0, "released, not expired");
}

#[test]
fn bad_input_is_rejected_counted_or_answered_while_the_server_keeps_ticking() {
    let server = particle_on_line("bad", &[]);
    let mut c = server.client();
    let base = c.wait_stats(WAIT).unwrap();

    // Drags: every command below is refused and counted, none applied.
    let good = DragCommand {
        action: action::START,
        kind: drag_kind::FORCE,
        particle: 0,
        vector: [1.0, 0.0, 0.0],
        ..Default::default()
    };
    let bad = [
        DragCommand {
            particle: 1,
            ..good
        }, // out of range
        DragCommand {
            particle: u64::MAX,
            ..good
        },
        DragCommand {
            vector: [f64::NAN, 0.0, 0.0],
            ..good
        },
        DragCommand {
            vector: [0.0, f64::INFINITY, 0.0],
            ..good
        },
        DragCommand {
            vector: [1e12, 0.0, 0.0],
            ..good
        }, // beyond the clamp
        DragCommand { kind: 7, ..good },   // unknown kind
        DragCommand { action: 9, ..good }, // unknown action
        DragCommand {
            kind: drag_kind::SPRING,
            stiffness: -1.0,
            ..good
        },
        DragCommand {
            kind: drag_kind::SPRING,
            vector: [1e300, 0.0, 0.0],
            ..good
        }, // target beyond the clamp
    ];
    for cmd in bad {
        c.send_drag_command(cmd).unwrap();
        // One per tick, so the buffer never overflows.
        let t = c.wait_stats(WAIT).unwrap().tick;
        c.wait_stats_where(WAIT, |s| s.tick > t).unwrap();
    }
    let after = c
        .wait_stats_where(WAIT, |s| s.rejected_drags >= base.rejected_drags + 9)
        .unwrap();
    assert_eq!(after.rejected_drags, base.rejected_drags + 9);
    assert_eq!(after.active_drags, 0);
    let s = c.wait_state(WAIT).unwrap();
    assert_eq!(s.particles[0].velocity, [0.0; 3], "nothing was applied");

    // Control: each answered with an error naming it.
    let refused = |r: Result<keel_client::Status, Error>, needle: &str| match r {
        Err(Error::Refused(m)) => assert!(m.contains(needle), "`{m}` lacks `{needle}`"),
        other => panic!("expected a refusal naming `{needle}`, got {other:?}"),
    };
    refused(c.request(ControlRequest::new(999), WAIT), "unknown");
    refused(c.step(3), "paused");
    refused(c.set_rate(f64::NAN), "rate");
    refused(c.set_rate(0.0), "rate");
    refused(c.set("solver.nonsense=3"), "nonsense");
    refused(c.set("no equals sign"), "PATH=VALUE");
    refused(c.set("integrator.dt=nan"), "finite");
    let mut long = ControlRequest::new(op::LOAD_TEXT);
    long.text_len = u32::MAX;
    refused(c.request(long, WAIT), "text_len 4294967295 is over");
    let mut bad_utf8 = ControlRequest::new(op::SET_VALUE);
    bad_utf8.text[..2].copy_from_slice(&[0xff, 0xfe]);
    bad_utf8.text_len = 2;
    refused(c.request(bad_utf8, WAIT), "UTF-8");
    // The answers came between two ticks: wait for the stats of a later one.
    let now = c.ping().unwrap();
    let st = c.wait_stats_where(WAIT, |s| s.tick > now.tick).unwrap();
    assert_eq!(st.rejected_controls, base.rejected_controls + 9);

    // The CLI says so and exits non-zero; also when there is no server.
    let o = server.keel(&["step", "0"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("refused"), "{}", stderr(&o));
    let o = server.keel(&[
        "drag",
        "--particle",
        "0",
        "--force",
        "1e12,0,0",
        "--for",
        "1s",
    ]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("rejected"), "{}", stderr(&o));
    let o = server.keel(&["drag", "--particle", "0", "--force", "1,x,0"]);
    assert!(!o.status.success());
    let o = std::process::Command::new(keel_bin())
        .args([
            "--namespace",
            &namespace("nobody"),
            "--timeout",
            "200ms",
            "status",
        ])
        .output()
        .unwrap();
    assert!(!o.status.success());
    assert!(stderr(&o).contains("no keel server"), "{}", stderr(&o));

    // Still ticking and stepping.
    let end = c.wait_stats(WAIT).unwrap();
    c.wait_stats_where(WAIT, |s| s.steps >= end.steps + 10)
        .expect("the server keeps stepping");
}

#[test]
fn a_subscriber_that_stops_reading_does_not_block_the_tick() {
    let server = Server::with_scene("slow", &scene("spring-chain.toml"), &["--rate", "200"]);
    // Two stalled readers: a library subscriber never read, and a `keel watch` process whose
    // stdout nobody reads (it blocks on the full pipe and stops taking samples).
    let mut stalled = server.client();
    stalled.subscribe_state().unwrap();
    let mut watch = server.spawn_keel(&["watch"], Stdio::piped());

    let mut c = server.client();
    let first = c.wait_state(WAIT).unwrap();
    let mut last = first.header.tick;
    for _ in 0..400 {
        let s = c
            .wait_state_where(WAIT, |s| s.header.tick > last)
            .expect("states keep coming");
        last = s.header.tick;
    }
    // 400 states in a row: the ticks never waited on the stalled readers (a blocked send
    // would hang, and `wait_state_where` time out). No wall-clock bound on a tick here: a
    // tick's time is measured in benches/ipc.rs, not asserted in a test.
    // The stalled subscriber gets the newest state, not an old one: overflow, not a queue.
    let newest = stalled.try_state().unwrap().expect("a state");
    assert!(
        newest.header.tick >= last,
        "{} < {last}",
        newest.header.tick
    );
    let _ = watch.kill();
    let _ = watch.wait();
}

#[test]
fn a_broken_scene_load_answers_an_error_and_the_old_scene_keeps_running() {
    let server = Server::with_scene("load", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let before = c.ping().unwrap();
    let cases = [
        c.load_text("this is [[ not toml"),
        c.load_text(
            "[integrator]\ndt = -1.0\n[[particles]]\nposition = [0.0, 0.0, 0.0]\nmass = 1.0\n",
        ),
        c.load_path("/nonexistent/scene.toml"),
        c.load_text(&free_particles(2).replace("mass = 1.0", "mass = -1.0")),
    ];
    let needles = ["TOML", "integrator.dt", "cannot read", "mass"];
    for (r, needle) in cases.into_iter().zip(needles) {
        match r {
            Err(Error::Refused(m)) => assert!(m.contains(needle), "`{m}` lacks `{needle}`"),
            other => panic!("expected a refusal naming {needle}, got {other:?}"),
        }
    }
    let o = server.keel(&["load", "/nonexistent/scene.toml"]);
    assert!(!o.status.success());

    let now = c.ping().unwrap();
    assert_eq!(now.generation, before.generation);
    assert_eq!(now.particle_count, 6);
    assert!(!now.paused);
    c.wait_stats_where(WAIT, |s| s.steps >= now.steps + 10)
        .expect("the old scene keeps running");
    assert_eq!(c.scene(WAIT).unwrap().header.name(), "spring-chain");

    // A good load still works afterwards, and is published.
    let loaded = c.load_text(&free_particles(2)).unwrap();
    assert_eq!(loaded.generation, before.generation + 1);
    let scene = c.wait_scene_after(before.generation, WAIT).unwrap();
    assert_eq!(scene.header.particle_count, 2);
}

#[test]
fn a_crashed_server_is_cleaned_up_by_the_next_and_a_clean_stop_leaves_nothing() {
    let ns = namespace("crash");
    let chain = scene("spring-chain.toml");
    let mut crashed = Server::start_in(&ns, &["--scene", chain.to_str().unwrap()]);
    crashed.signal("KILL");
    crashed.wait_exit();
    assert!(!leftovers(&ns).is_empty(), "a SIGKILL leaves files behind");

    let mut next = Server::start_in(&ns, &[]);
    let mut c = next.client();
    assert_eq!(
        c.ping().unwrap().particle_count,
        32 * 32,
        "the default cloth"
    );
    drop(c);
    next.signal("TERM");
    assert!(next.wait_exit().success());
    assert_eq!(leftovers(&ns), Vec::<String>::new());
}

#[test]
fn clients_notice_when_the_server_goes_away() {
    for sig in ["TERM", "KILL"] {
        let mut server = Server::with_scene("gone", &scene("spring-chain.toml"), &[]);
        let mut c = server.client();
        c.wait_stats(WAIT).unwrap();
        let mut d = c.drag_force(1, [1.0, 0.0, 0.0]).unwrap();
        server.signal(sig);
        server.wait_exit();
        let r = c.wait_stats_where(WAIT, |_| false);
        assert!(matches!(r, Err(Error::ServerGone { .. })), "{sig}: {r:?}");
        // The drag ended with its server: no refresh or update of it reaches a server
        // started since (an update of an unknown drag starts it).
        let r = c.refresh(&mut d);
        assert!(matches!(r, Err(Error::ServerGone { .. })), "{sig}: {r:?}");
        let r = c.update_drag(&mut d, [2.0, 0.0, 0.0]);
        assert!(matches!(r, Err(Error::ServerGone { .. })), "{sig}: {r:?}");
        let r = c.ping();
        assert!(
            matches!(r, Err(Error::ServerGone { .. }) | Err(Error::Timeout(_))),
            "{sig}: {r:?}"
        );
    }
}

/// A server that is there but does not answer in time (stopped here, as a server in a long
/// step of a huge scene is busy) is named busy, not absent: "no keel server" sent users
/// looking for a server that was running (found from outside).
#[test]
fn a_server_that_does_not_answer_in_time_is_named_busy_not_absent() {
    let server = Server::with_scene("busy", &scene("spring-chain.toml"), &[]);
    server.client().ping().unwrap();
    signal(server.pid(), "STOP");
    let o = std::process::Command::new(keel_tests::keel_bin())
        .args(["--namespace", &server.ns, "--timeout", "1s", "status"])
        .output()
        .unwrap();
    signal(server.pid(), "CONT");
    let e = stderr(&o);
    assert!(!o.status.success(), "{e}");
    assert!(
        e.contains("took the ping but did not answer") && e.contains("busy"),
        "{e}"
    );
    assert!(!e.contains("no keel server"), "{e}");
    server.client().ping().expect("it answers once it goes on");
}

#[test]
fn a_script_runs_its_timed_commands_and_names_the_line_that_fails() {
    let server = Server::with_scene(
        "script",
        &scene_file(&namespace("script-scene"), &free_particles(1)),
        &["--paused"],
    );
    let mut c = server.client();
    let before = c.ping().unwrap();
    let ok = scene_file(
        &namespace("script-ok"),
        "# pause, step, drag while stepping, release\n\
         0s    pause\n\
         +0s   step 4\n\
         +0s   drag --particle 0 --force 6,0,0 --for 300ms\n\
         +50ms step 3\n",
    );
    let o = server.keel(&["script", ok.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let after = c.ping().unwrap();
    assert_eq!(after.steps, before.steps + 7);
    // The drag acted during the last 3 steps only: v = F t / m.
    let s = c.wait_state(WAIT).unwrap();
    assert!(
        (s.particles[0].velocity[0] - 6.0 * 3.0 / 60.0).abs() < 1e-9,
        "{s:?}"
    );
    c.wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("the script released its drag at its end");

    let bad = scene_file(
        &namespace("script-bad"),
        "0s pause\n0.1s step 0\n0.2s resume\n",
    );
    let o = server.keel(&["script", bad.to_str().unwrap()]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("line 2"), "{}", stderr(&o));
    assert!(
        c.ping().unwrap().paused,
        "the script stopped at the failing line"
    );
}

/// A drag held by a script acts through a later line's long wait (a `step` of 1 s, twice
/// the drag's lease); a full stdout is an error naming it, not a panic; a server that goes
/// away (killed) during a line is reported with that line.
#[test]
fn a_script_holds_its_drags_through_a_long_step_and_names_the_line_the_server_left_at() {
    let server = Server::with_scene(
        "scripthold",
        &scene_file(&namespace("scripthold-scene"), &free_particles(1)),
        &["--paused"],
    );
    let mut c = server.client();
    let before = c.ping().unwrap();
    let expired = c.wait_stats(WAIT).unwrap().expired_drags;
    let hold = scene_file(
        &namespace("scripthold-ok"),
        "0s    drag --particle 0 --force 6,0,0\n\
         +50ms step 60\n",
    );
    let o = server.keel(&["script", hold.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(c.ping().unwrap().steps, before.steps + 60);
    // The force acted in all 60 steps (1 s at 60 Hz): v = F t / m, and no lease ran out.
    let s = c.wait_state(WAIT).unwrap();
    assert!(
        (s.particles[0].velocity[0] - 6.0).abs() < 1e-9,
        "{:?}",
        s.particles[0]
    );
    let st = c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    assert_eq!(st.expired_drags, expired, "released, not expired: {st:?}");

    // A timed drag ends at its time during the later line's wait, not at the line's end:
    // 200 ms of force in a step of 1 s.
    c.reset().unwrap();
    let timed = scene_file(
        &namespace("scripthold-timed"),
        "0s    drag --particle 0 --force 6,0,0 --for 200ms\n\
         +50ms step 60\n",
    );
    let o = server.keel(&["script", timed.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let v = c.wait_state(WAIT).unwrap().particles[0].velocity[0];
    // F / m over the steps the force acted: some, far fewer than 60 (6.0).
    assert!(v > 0.0 && v < 3.0, "v = {v}");

    // stdout on a full disk.
    for args in [&["status"][..], &["watch", "--count", "1"]] {
        let o = std::process::Command::new(keel_tests::keel_bin())
            .args(["--namespace", &server.ns, "--timeout", "20s"])
            .args(args)
            .stdout(std::fs::File::create("/dev/full").unwrap())
            .output()
            .unwrap();
        assert_eq!(o.status.code(), Some(1), "{args:?}: {}", stderr(&o));
        assert_eq!(
            stderr(&o).trim(),
            "keel: writing to stdout: No space left on device (os error 28)",
            "{args:?}"
        );
    }

    // The server goes during a step: the error names the line.
    let long = scene_file(&namespace("scripthold-gone"), "0s status\n0s step 100000\n");
    let script = std::process::Command::new(keel_tests::keel_bin())
        .args(["--namespace", &server.ns, "--timeout", "20s", "script"])
        .arg(&long)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    c.wait_stats_where(WAIT, |s| s.steps >= before.steps + 63)
        .expect("the step runs");
    // (A shutdown answers the step, "interrupted by shutdown", with its line; a death
    // answers nothing.)
    signal(server.pid(), "KILL");
    let o = script.wait_with_output().unwrap();
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("line 2: the keel server of namespace") && e.contains("went away"),
        "{e}"
    );
}

/// A script holds every drag it starts: 20 at once, past the drag service's old 8-command
/// buffer (each refresh round's commands pushed the others' out before the server read
/// them, and 12 of the 20 expired, the script exiting 0; found from outside), released at
/// its end, none expired. And a load that leaves a dragged particle out of range fails the
/// script naming it, as `keel drag` does (the script went on, exit 0). A script that
/// cannot be read or parsed fails before connecting: no server needed.
#[test]
fn a_script_holds_twenty_drags_and_fails_when_a_load_removes_a_dragged_particle() {
    let server = Server::with_scene(
        "scriptmany",
        &scene_file(&namespace("scriptmany-scene"), &free_particles(20)),
        &[],
    );
    let mut c = server.client();
    let expired = c.wait_stats(WAIT).unwrap().expired_drags;
    let mut text: String = (0..20)
        .map(|i| format!("+0s drag --particle {i} --force 0,0.01,0\n"))
        .collect();
    text += "+1500ms status\n";
    let many = scene_file(&namespace("scriptmany-drags"), &text);
    let script = std::process::Command::new(keel_tests::keel_bin())
        .args(["--namespace", &server.ns, "--timeout", "20s", "script"])
        .arg(&many)
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    let held = c.wait_stats_where(WAIT, |s| s.active_drags == 20);
    let o = script.wait_with_output().unwrap();
    assert!(o.status.success(), "{}", stderr(&o));
    held.expect("the script held its 20 drags at once");
    let st = c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    assert_eq!(st.expired_drags, expired, "released, not expired: {st:?}");

    let chain = keel_tests::scene("spring-chain.toml");
    let gone = scene_file(
        &namespace("scriptmany-gone"),
        &format!(
            "0s drag --particle 10 --force 0,0.01,0\n+300ms load {}\n+3s status\n",
            chain.display()
        ),
    );
    let o = server.keel(&["script", gone.to_str().unwrap()]);
    assert!(!o.status.success());
    let e = stderr(&o);
    assert!(
        e.contains("particle 10 is out of range of its 6 particles"),
        "{e}"
    );

    // Read and parsed before connecting: a syntax error or a missing file, no server.
    let bad = scene_file(&namespace("scriptmany-bad"), "0s pause\n+1s rate 0\n");
    for (file, says) in [
        (bad.to_str().unwrap(), "line 2: rate 0"),
        ("/nonexistent/s.keel", "cannot read"),
    ] {
        let o = std::process::Command::new(keel_tests::keel_bin())
            .args([
                "--namespace",
                &namespace("scriptmany-none"),
                "--timeout",
                "20s",
            ])
            .args(["script", file])
            .output()
            .unwrap();
        let e = stderr(&o);
        assert!(!o.status.success() && e.contains(says), "{file}: {e}");
    }
}

/// decay-1d (v' = -10 v) under explicit Euler at h = 100 s: unstable at h and at every substep
/// of the guards' retries (h / 64 = 1.6 s > 0.2 s), so the first step fails every fallback.
const STALLING: [&str; 4] = [
    "--set",
    "integrator.method=\"explicit-euler\"",
    "--set",
    "integrator.dt=100",
];

#[test]
fn a_step_that_fails_every_fallback_stalls_the_server_once_until_the_scene_changes() {
    let decay = scene("decay-1d.toml");
    let mut args = vec!["--scene", decay.to_str().unwrap(), "--lease-ms", "60000"];
    args.extend_from_slice(&STALLING);
    let (server, log) = Server::start_logged("stall", &args);
    let mut c = server.client();
    c.subscribe_state().unwrap();

    // Stalled at the first step: one event, however many ticks it lasts.
    let first = c.wait_stats_where(WAIT, |s| s.stalled == 1).unwrap();
    assert_eq!(first.stalls, 1, "{first:?}");
    let later = c
        .wait_stats_where(WAIT, |s| s.tick >= first.tick + 40)
        .unwrap();
    assert_eq!(later.stalled, 1, "still stalled: {later:?}");
    assert_eq!(later.stalls, 1, "one event, not one per tick: {later:?}");
    assert_eq!(later.rejected_steps, 1, "{later:?}");
    assert_eq!((later.steps, later.sim_time), (0, 0.0), "{later:?}");
    assert!(later.energy.is_finite() && (later.energy - 0.5).abs() < 1e-12);
    // The last good state (the initial one) is still published every tick, unchanged.
    let s = c
        .wait_state_where(WAIT, |s| s.header.tick >= later.tick)
        .unwrap();
    assert_eq!(s.header.steps, 0);
    assert_eq!(s.particles[0].position, [0.0; 3]);
    assert_eq!(s.particles[0].velocity, [1.0, 0.0, 0.0]);
    let t = s.header.tick;
    let s = c.wait_state_where(WAIT, |s| s.header.tick > t).unwrap();
    assert_eq!(s.particles[0].velocity, [1.0, 0.0, 0.0]);
    // A status (a ping) says the simulation is stalled and why (it said "pong", while the
    // stats alone showed the stall; found from outside).
    let status = c.ping().unwrap();
    assert!(
        status
            .message
            .starts_with("pong; stalled: step 1 (t = 0 s) cannot be taken"),
        "{}",
        status.message
    );
    // A `step` request while stalled is refused: its ticks would take no step (it answered
    // "stepped 5 tick(s)", found from outside).
    c.pause().unwrap();
    match c.step(5) {
        Err(Error::Refused(m)) => assert!(m.contains("stalled"), "{m}"),
        other => panic!("a step while stalled: {other:?}"),
    }
    c.resume().unwrap();

    // A drag changes the scene: the core clears the stall and retries, which stalls again
    // (a new event); so does its release, and a reset.
    let drag = c.drag_force(0, [1.0, 0.0, 0.0]).unwrap();
    let st = c
        .wait_stats_where(WAIT, |s| s.active_drags == 1 && s.stalls == 2)
        .unwrap();
    assert_eq!(st.stalled, 1);
    c.release(drag).unwrap();
    c.wait_stats_where(WAIT, |s| s.active_drags == 0 && s.stalls == 3)
        .unwrap();
    c.reset().unwrap();
    let st = c.wait_stats_where(WAIT, |s| s.stalls == 4).unwrap();
    assert_eq!((st.stalled, st.steps), (1, 0), "{st:?}");

    // A stable h (h k = 0.5): `set` rebuilds the simulation, which steps again.
    let set = c.set("integrator.dt=0.05").unwrap();
    let st = c
        .wait_stats_where(WAIT, |s| s.stalled == 0 && s.steps >= 10)
        .unwrap();
    assert_eq!(st.stalls, 4, "{st:?}");
    assert_eq!(st.rejected_steps, 4, "{st:?}");
    let s = c
        .wait_state_where(WAIT, |s| {
            s.header.generation == set.generation && s.header.steps >= 10
        })
        .unwrap();
    let v = s.particles[0].velocity[0];
    let exact = (1.0f64 - 0.05 * 10.0).powi(s.header.steps as i32);
    assert!(
        (v - exact).abs() <= 1e-12,
        "v = {v}, explicit Euler gives {exact}"
    );

    // Unstable again: a fifth event; then a load of the stable scene runs.
    c.set("integrator.dt=100").unwrap();
    let st = c
        .wait_stats_where(WAIT, |s| s.stalled == 1 && s.stalls == 5)
        .unwrap();
    let frozen = st.steps;
    let loaded = c.load_path(decay.to_str().unwrap()).unwrap();
    let st = c
        .wait_stats_where(WAIT, |s| {
            s.generation == loaded.generation && s.stalled == 0 && s.steps >= 10
        })
        .unwrap();
    assert_eq!(st.stalls, 5, "{st:?}");
    assert!(frozen >= 10, "the stall kept the steps it had: {frozen}");

    // A step that stalls on its way ends then, with an error: paused, made unstable, then
    // asked for 5 ticks, of which the first stalls (a sixth event).
    c.pause().unwrap();
    c.set("integrator.method=\"explicit-euler\"").unwrap();
    let before = c.set("integrator.dt=100").unwrap();
    match c.step(5) {
        Err(Error::Refused(m)) => assert!(m.contains("interrupted by a stall"), "{m}"),
        other => panic!("a step that stalls: {other:?}"),
    }
    let st = c.wait_stats_where(WAIT, |s| s.stalls == 6).unwrap();
    assert_eq!(
        (st.stalled, st.steps),
        (1, before.steps),
        "no step taken: {st:?}"
    );

    // One line on stderr per stall event, with the core's message.
    drop(c);
    drop(server);
    let text = std::fs::read_to_string(&log).unwrap();
    let lines: Vec<_> = text.lines().filter(|l| l.contains("stalled:")).collect();
    assert_eq!(lines.len(), 6, "one line per stall event:\n{text}");
    for l in &lines {
        assert!(
            l.contains("step ") && l.contains("t = ") && l.contains("energy rise check failed"),
            "{l}"
        );
    }
    let _ = std::fs::remove_file(&log);
}

/// `keel drag` ends with an error when a load leaves its particle out of range: the server
/// refused every refresh, and the drag client went on silently and exited 0 (found from
/// outside).
#[test]
fn keel_drag_fails_when_a_load_leaves_its_particle_out_of_range() {
    let server = Server::with_scene(
        "drag-gone",
        &scene_file(&namespace("drag-gone-scene"), &free_particles(8)),
        &[],
    );
    let mut c = server.client();
    let mut dragger = std::process::Command::new(keel_bin())
        .args(["--namespace", &server.ns, "drag", "--particle", "7"])
        .args(["--force", "1,0,0", "--for", "20s"])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting keel drag");
    c.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the drag starts");
    let small = scene_file(&namespace("drag-gone-small"), &free_particles(2));
    let out = server.keel(&["load", small.to_str().unwrap()]);
    assert!(out.status.success(), "{}", stderr(&out));
    let t0 = std::time::Instant::now();
    let status = loop {
        if let Some(s) = dragger.try_wait().unwrap() {
            break s;
        }
        assert!(
            t0.elapsed() < Duration::from_secs(10),
            "keel drag went on after its particle left the scene"
        );
        std::thread::sleep(Duration::from_millis(50));
    };
    let mut err = String::new();
    std::io::Read::read_to_string(dragger.stderr.as_mut().unwrap(), &mut err).unwrap();
    assert_eq!(status.code(), Some(1), "{err}");
    assert!(
        err.contains("particle 7 is out of range of its 2 particles"),
        "{err}"
    );
}
