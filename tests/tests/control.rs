//! Control as data, with the real server over real iceoryx2: a change of h goes to the
//! running simulation (same solver helper thread, motion and drags kept), any other `set`
//! rebuilds it; a refused `set` changes nothing; the real-time factor is current right after
//! a resume; refused drags keep their reason in the server's log.

use std::time::Duration;

use keel_client::Error;
use keel_proto::{action, drag_kind, DragCommand};
use keel_tests::{scene, stderr, Server};

const WAIT: Duration = keel_tests::TIMEOUT;

/// The thread ids of the server's PCG helper thread (named `keel-solver-helper`, which
/// /proc cuts to 15 bytes).
fn helper_threads(pid: u32) -> Vec<String> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(format!("/proc/{pid}/task")).expect("the server's threads") {
        let e = e.unwrap();
        let comm = std::fs::read_to_string(e.path().join("comm")).unwrap_or_default();
        if comm.trim_end().starts_with("keel-solver") {
            out.push(e.file_name().to_string_lossy().into_owned());
        }
    }
    out.sort();
    out
}

/// The helper threads once `pred` holds for them: a thread names itself once it runs (Rust's
/// std sets the name from inside the new thread), so /proc may show a just-spawned helper
/// under the process's name for a moment (seen once under a loaded full suite).
fn helper_threads_once(pid: u32, pred: impl Fn(&[String]) -> bool) -> Vec<String> {
    let start = std::time::Instant::now();
    loop {
        let h = helper_threads(pid);
        if pred(&h) || start.elapsed() > WAIT {
            return h;
        }
        std::thread::sleep(Duration::from_millis(10));
    }
}

#[test]
fn set_dt_changes_h_in_the_running_simulation_and_any_other_set_rebuilds_it() {
    let server = Server::with_scene(
        "setdt",
        &scene("spring-chain.toml"),
        &["--set", "solver.threads=2", "--lease-ms", "60000"],
    );
    let mut c = server.client();
    let helper = helper_threads_once(server.pid(), |h| h.len() == 1);
    assert_eq!(helper.len(), 1, "one PCG helper thread: {helper:?}");
    let drag = c.drag_force(5, [0.0, 1.0, 0.0]).unwrap();
    c.wait_stats_where(WAIT, |s| s.active_drags == 1 && s.steps >= 10)
        .unwrap();
    let before = c.pause().unwrap();
    let old_scene = c.scene(WAIT).unwrap();
    let h0 = 1.0 / 60.0;
    assert!((old_scene.header.tick_seconds - h0).abs() < 1e-15);
    let s0 = c
        .wait_state_where(WAIT, |s| s.header.steps == before.steps)
        .unwrap();

    let set = c.set("integrator.dt = 0.005").unwrap();
    assert_eq!(set.message, "set integrator.dt=0.005");
    assert_eq!(set.generation, before.generation + 1, "a new generation");
    assert_eq!(set.steps, before.steps, "the step count goes on");
    let sc = c.wait_scene_after(before.generation, WAIT).unwrap();
    assert_eq!(
        sc.header.tick_seconds, 0.005,
        "the scene announces the new h"
    );
    assert_eq!(sc.items, old_scene.items, "the same drawing");
    // Nothing was rebuilt: the same helper thread, the same motion, the drag still held.
    assert_eq!(
        helper_threads(server.pid()),
        helper,
        "the helper thread was kept"
    );
    let s1 = c
        .wait_state_where(WAIT, |s| s.header.generation == set.generation)
        .unwrap();
    assert_eq!(s1.particles, s0.particles, "the motion is kept");
    assert_eq!(s1.header.sim_time, s0.header.sim_time);

    // One tick at the new h.
    let stepped = c.step(1).unwrap();
    assert_eq!(stepped.steps, before.steps + 1);
    let st = c
        .wait_stats_where(WAIT, |s| s.steps == before.steps + 1)
        .unwrap();
    assert!(
        (st.sim_time - (s0.header.sim_time + 0.005)).abs() < 1e-12,
        "t = {} after one step of 0.005 from {}",
        st.sim_time,
        s0.header.sim_time
    );
    assert_eq!(st.active_drags, 1, "the drag is kept");

    // A refused h changes nothing: no new generation, h as it was.
    match c.set("integrator.dt=-1") {
        Err(Error::Refused(m)) => assert!(m.contains("integrator.dt"), "{m}"),
        other => panic!("expected a refusal, got {other:?}"),
    }
    let now = c.ping().unwrap();
    assert_eq!(now.generation, set.generation);
    assert_eq!(c.scene(WAIT).unwrap().header.tick_seconds, 0.005);

    // Any other value rebuilds the simulation, helper thread included; h stays the one set.
    let g = c.set("effects.gravity.g=[0.0, -1.0, 0.0]").unwrap();
    assert_eq!(g.generation, set.generation + 1);
    let sc = c.wait_scene_after(set.generation, WAIT).unwrap();
    assert_eq!(
        sc.header.tick_seconds, 0.005,
        "the rebuilt scene keeps the h set"
    );
    let rebuilt = helper_threads_once(server.pid(), |h| h.len() == 1 && h != helper.as_slice());
    assert_eq!(rebuilt.len(), 1, "{rebuilt:?}");
    assert_ne!(rebuilt, helper, "a rebuild starts a new helper thread");
    c.release(drag).unwrap();
}

#[test]
fn the_real_time_factor_is_current_from_the_first_ticks_after_a_resume() {
    let server = Server::with_scene("rtf", &scene("spring-chain.toml"), &["--paused"]);
    let mut c = server.client();
    // Paused for over a second: the factor is 0.
    let t = c.wait_stats(WAIT).unwrap().tick;
    let paused = c.wait_stats_where(WAIT, |s| s.tick >= t + 70).unwrap();
    assert_eq!((paused.paused, paused.real_time_factor), (1, 0.0));
    let resumed = c.resume().unwrap();
    // Every tick from the second one on reports the run's own factor (about 1 at 60 Hz; the
    // factor once stayed 0 for up to a second after a resume): above 0, and below 5 (a wrong
    // formula, sim time over the period say, would give 60). No lower bound that a
    // slow machine could miss: the factor's size is the machine's, not the server's.
    let mut seen = 0;
    while seen < 8 {
        let s = c.wait_stats(WAIT).unwrap();
        if s.tick < resumed.tick + 2 || s.paused == 1 {
            continue;
        }
        assert!(
            s.real_time_factor > 0.0 && s.real_time_factor < 5.0,
            "tick {} ({} after the resume): real_time_factor {}",
            s.tick,
            s.tick - resumed.tick,
            s.real_time_factor
        );
        seen += 1;
    }
}

#[test]
fn a_refused_drag_keeps_its_reason_in_the_log_once_per_client() {
    let particle_on_line = scene("particle-on-line.toml");
    let (server, log) =
        Server::start_logged("refusal", &["--scene", particle_on_line.to_str().unwrap()]);
    let mut a = server.client();
    let mut b = server.client();
    let base = a.wait_stats(WAIT).unwrap();
    let good = DragCommand {
        action: action::START,
        kind: drag_kind::FORCE,
        particle: 0,
        vector: [1.0, 0.0, 0.0],
        ..Default::default()
    };
    // Client a: out of range, then non-finite (counted, not logged); client b: a bad kind.
    let sends = [
        (
            0,
            DragCommand {
                particle: 7,
                ..good
            },
        ),
        (
            0,
            DragCommand {
                vector: [f64::NAN, 0.0, 0.0],
                ..good
            },
        ),
        (1, DragCommand { kind: 9, ..good }),
    ];
    for (who, cmd) in sends {
        let c = if who == 0 { &mut a } else { &mut b };
        c.send_drag_command(cmd).unwrap();
        let t = c.wait_stats(WAIT).unwrap().tick;
        c.wait_stats_where(WAIT, |s| s.tick > t).unwrap();
    }
    let st = a
        .wait_stats_where(WAIT, |s| s.rejected_drags >= base.rejected_drags + 3)
        .unwrap();
    assert_eq!(st.rejected_drags, base.rejected_drags + 3);
    drop(a);
    drop(b);
    drop(server);
    let text = std::fs::read_to_string(&log).unwrap();
    let refusals: Vec<_> = text
        .lines()
        .filter(|l| l.contains("refused a drag command"))
        .collect();
    assert_eq!(refusals.len(), 2, "one line per client:\n{text}");
    assert!(
        refusals[0].contains("particle 7") && refusals[0].contains("particle index out of range"),
        "{}",
        refusals[0]
    );
    assert!(refusals[1].contains("unknown kind"), "{}", refusals[1]);
    let summary = text
        .lines()
        .find(|l| l.contains("drag command(s) refused"))
        .unwrap_or_else(|| panic!("the shutdown summary:\n{text}"));
    for part in [
        "3 drag command(s) refused",
        "1 unknown kind",
        "1 particle index out of range",
        "1 non-finite vector",
    ] {
        assert!(summary.contains(part), "`{summary}` lacks `{part}`");
    }
    let _ = std::fs::remove_file(&log);
}

/// Another client's refused commands in the same ticks (one sending a bad index every few
/// milliseconds) do not fail a good drag's start: `keel drag` confirms its drag by the
/// server's list of held drags, not by the refusal counts, which are every client's (it once
/// failed with the other's reason, its drag left in force for a lease). The Python client
/// confirms the same way (tests/tests/python.rs).
#[test]
fn another_clients_refusals_do_not_fail_a_drags_start() {
    let server = Server::with_scene("spamrefuse", &scene("particle-on-line.toml"), &[]);
    let spammer = keel_tests::Spammer::start(&server.ns);
    let mut c = server.client();
    let base = c.wait_stats(WAIT).unwrap();
    c.wait_stats_where(WAIT, |s| s.rejected_drags > base.rejected_drags)
        .expect("the spammer's refusals are counted");
    for _ in 0..3 {
        let o = server.keel(&[
            "drag",
            "--particle",
            "0",
            "--force",
            "1,0,0",
            "--for",
            "100ms",
        ]);
        assert!(o.status.success(), "{}", stderr(&o));
    }
    // A drag the server does refuse still fails with its reason, beside the spammer's.
    let o = server.keel(&[
        "drag",
        "--particle",
        "0",
        "--force",
        "1e9,0,0",
        "--for",
        "100ms",
    ]);
    assert!(!o.status.success());
    assert!(
        stderr(&o).contains("force above --max-drag-force"),
        "{}",
        stderr(&o)
    );
    assert!(spammer.stop() > 0);
    let end = c
        .wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("every drag ended");
    assert_eq!(
        end.expired_drags, base.expired_drags,
        "released, not expired"
    );
}

/// An explicit integrator over its estimated stable step is warned about by the server as
/// by `keel-server simulate`: at its start on its stderr, and with a `set` that takes h over
/// it, in the answer the client prints too (the server did not warn at all; found from
/// outside). A `set` within the limit carries no warning. (Symplectic Euler: explicit Euler
/// is unstable at every h on the undamped chain, and is warned about so.)
#[test]
fn the_server_warns_of_an_explicit_step_over_its_stable_limit() {
    let chain = scene("spring-chain.toml");
    let (server, log) = Server::start_logged(
        "unstable-explicit",
        &[
            "--scene",
            chain.to_str().unwrap(),
            "--set",
            "integrator.method=symplectic-euler",
            "--paused",
        ],
    );
    let within = server.keel(&["set", "integrator.dt=0.001"]);
    assert!(within.status.success(), "{}", stderr(&within));
    let text = String::from_utf8_lossy(&within.stdout).to_string() + &stderr(&within);
    assert!(!text.contains("warning"), "{text}");
    let over = server.keel(&["set", "integrator.dt=0.02"]);
    assert!(over.status.success(), "{}", stderr(&over));
    let text = String::from_utf8_lossy(&over.stdout).to_string() + &stderr(&over);
    assert!(
        text.contains("warning: h = 0.02 exceeds the estimated stable step")
            && text.contains("symplectic-euler"),
        "{text}"
    );
    drop(server);
    let log = std::fs::read_to_string(&log).unwrap();
    assert!(
        log.contains(
            "keel-server: warning: h = 0.016666666666666666 exceeds the estimated stable step"
        ),
        "{log}"
    );
}
