//! The accuracy-budgeted tick (`runtime.step_budget`) and the error fields of the wire, with
//! the real server: without a budget a tick is one step and says its estimate; with a budget
//! and a loose target a tick takes one substep and is not budget-limited; a target the budget
//! cannot meet makes every tick budget-limited, with more than one substep, never more attempts
//! than the budget's limit, the published estimate above the tolerance, and the whole tick
//! span covered each tick (the run never falls behind real time for accuracy); the state
//! header says what the stats say for the same tick.

use std::time::{Duration, Instant};

use keel_client::Client;
use keel_proto::Stats;
use keel_tests::{scene, Server};

const WAIT: Duration = keel_tests::TIMEOUT;
/// The oscillator's h: one tick of the 30 Hz server.
const SPAN: f64 = 1.0 / 30.0;

/// `n` consecutive stats samples of running ticks (each the newest when read).
fn running_stats(c: &mut Client, n: usize) -> Vec<Stats> {
    let mut out = Vec::new();
    let mut last = 0;
    while out.len() < n {
        let s = c
            .wait_stats_where(WAIT, |s| s.tick > last && s.paused == 0)
            .expect("stats");
        last = s.tick;
        out.push(s);
    }
    out
}

/// Waits until the stats say the scene's budget is `budget` (a `set` swapped in).
fn stats_with_budget(c: &mut Client, budget: f64, generation: u64) -> Stats {
    c.wait_stats_where(WAIT, |s| {
        s.step_budget == budget && s.generation >= generation && s.substeps > 0
    })
    .expect("stats of the budgeted scene")
}

/// Reads stats and states while running until `n` ticks were seen on both; each pair must
/// agree on the accuracy fields. The state of a tick is published just before its stats, so
/// the newest state when a tick's stats arrive is that tick's (unless the next tick was
/// already published: then the pair is skipped).
fn header_matches_stats(c: &mut Client, n: usize) {
    c.subscribe_state().expect("state subscriber");
    let mut matched = 0;
    let mut last = 0;
    let deadline = Instant::now() + WAIT;
    while matched < n {
        assert!(
            Instant::now() < deadline,
            "only {matched} ticks seen on both"
        );
        let s = c
            .wait_stats_where(WAIT, |s| s.tick > last && s.paused == 0)
            .expect("stats");
        last = s.tick;
        let Some(st) = c.try_state().expect("state") else {
            continue;
        };
        let h = st.header;
        if h.tick != s.tick {
            continue;
        }
        assert_eq!(h.substeps, s.substeps, "tick {}", h.tick);
        assert_eq!(h.error_estimate, s.error_estimate, "tick {}", h.tick);
        assert_eq!(h.budget_limited, s.budget_limited, "tick {}", h.tick);
        assert!(h.error_estimate.is_finite());
        matched += 1;
    }
}

#[test]
fn a_budgeted_tick_meets_a_loose_target_in_one_substep_and_says_when_the_budget_limits_it() {
    let oscillator = scene("oscillator.toml");
    let dt = format!("integrator.dt={SPAN:?}");
    let server = Server::with_scene("budget", &oscillator, &["--rate", "30", "--set", &dt]);
    let mut c = server.client();

    // No budget: today's tick, one step of h, with its estimate on the wire.
    for s in running_stats(&mut c, 5) {
        assert_eq!(s.step_budget, 0.0);
        assert_eq!((s.substeps, s.substep_limit, s.budget_limited), (1, 0, 0));
        assert!(
            s.error_estimate > 0.0 && s.error_estimate.is_finite(),
            "{s:?}"
        );
    }
    header_matches_stats(&mut c, 3);

    // A budget of a quarter of the period and a loose target: one substep a tick, within it.
    let g = c.ping().unwrap().generation;
    c.set("integrator.atol=1.0").unwrap();
    c.set("integrator.rtol=1.0").unwrap();
    c.set("runtime.step_budget=0.25").unwrap();
    stats_with_budget(&mut c, 0.25, g + 3);
    for s in running_stats(&mut c, 20) {
        assert_eq!(s.step_budget, 0.25);
        assert_eq!(s.substeps, 1, "{s:?}");
        assert_eq!(s.budget_limited, 0, "{s:?}");
        assert_eq!(s.budget_limited_ticks, 0, "{s:?}");
        assert!(s.substep_limit >= 1, "{s:?}");
        assert!(s.error_estimate <= 1.0, "{s:?}");
    }
    header_matches_stats(&mut c, 3);

    // A target no budget meets (implicit Euler's local error ~ 50 h^2 m against 1e-12 m
    // needs some 10^5 substeps a tick): every tick budget-limited, more than one substep,
    // never more attempts than the limit, the estimate above the tolerance.
    let g = c.ping().unwrap().generation;
    c.set("integrator.atol=1e-12").unwrap();
    c.set("integrator.rtol=0.0").unwrap();
    let first = c
        .wait_stats_where(WAIT, |s| {
            s.generation >= g + 2 && s.budget_limited != 0 && s.substep_limit > 1
        })
        .expect("a budget-limited tick");
    let ticks = running_stats(&mut c, 30);
    for s in &ticks {
        assert_eq!(s.budget_limited, 1, "{s:?}");
        assert!(s.substeps > 1, "{s:?}");
        assert!(s.substeps + s.error_rejections <= s.substep_limit, "{s:?}");
        assert!(s.substep_limit >= 1, "{s:?}");
        assert!(
            s.error_estimate > 1.0,
            "the estimate is above the tolerance: {s:?}"
        );
        assert!(s.max_error_estimate >= s.error_estimate, "{s:?}");
        assert!(s.substep_seconds > 0.0, "{s:?}");
    }
    // Each tick covered its whole span: simulated time advances one span per tick (it never
    // falls behind real time for accuracy), and the budgeted ticks are counted.
    let (a, b) = (&first, ticks.last().unwrap());
    let advanced = b.sim_time - a.sim_time;
    let expected = (b.tick - a.tick) as f64 * SPAN;
    assert!(
        (advanced - expected).abs() <= 1e-9 * expected.max(1.0),
        "{advanced} s over {} ticks, expected {expected} s",
        b.tick - a.tick
    );
    assert!(
        b.budget_limited_ticks >= a.budget_limited_ticks + 30,
        "{b:?}"
    );
    // The tick rate holds: the substeps fit the budget, so no tick overran for them. (A
    // tick preempted by another process may still be late: a tenth of the ticks is allowed
    // for that; a budget the server ignored would miss nearly every period.)
    let missed = b.missed_ticks - a.missed_ticks;
    assert!(
        missed * 10 <= b.tick - a.tick,
        "{missed} periods missed over {} ticks",
        b.tick - a.tick
    );
    header_matches_stats(&mut c, 3);
    let st = c.wait_new_state(WAIT).unwrap();
    assert_eq!(st.header.budget_limited, 1);
    assert!(st.header.substeps > 1 && st.header.error_estimate > 1.0);

    // keel watch says the same: the state's and the stats' accuracy fields.
    let out = server.keel(&["watch", "--stats", "--count", "1"]);
    let line: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("one JSON line of stats");
    assert_eq!(line["budget_limited"], true, "{line}");
    assert!(line["substeps"].as_u64().unwrap() > 1, "{line}");
    assert!(line["error_estimate"].as_f64().unwrap() > 1.0, "{line}");
    assert_eq!(line["step_budget"], 0.25, "{line}");
    let out = server.keel(&["watch", "--count", "1"]);
    let line: serde_json::Value =
        serde_json::from_slice(&out.stdout).expect("one JSON line of state");
    assert_eq!(line["budget_limited"], true, "{line}");
    assert!(line["substeps"].as_u64().unwrap() > 1, "{line}");

    // A bad budget is refused naming the key, and the running scene goes on as it was.
    let err = c.set("runtime.step_budget=1.5").unwrap_err().to_string();
    assert!(err.contains("runtime.step_budget"), "{err}");
    let s = running_stats(&mut c, 1).pop().unwrap();
    assert_eq!(s.step_budget, 0.25);
    assert_eq!(s.budget_limited, 1);
}

/// A budgeted tick on a scene no single step of the span can take (rk4 on the stiff
/// particle-on-line: the span is 186 times its stable step) advances from the first tick and
/// after a reset and a `set`: the first tick of a scene starts from a probe's cost, and a
/// reset or `set` keeps what was measured. It took one attempt over the whole span there,
/// which stalled the run at its first tick and after every reset or set (found from
/// outside).
#[test]
fn a_budgeted_tick_advances_from_the_first_tick_where_one_step_of_the_span_cannot() {
    let server = Server::with_scene(
        "budgetstiff",
        &scene("particle-on-line.toml"),
        &[
            "--set",
            "runtime.step_budget=0.5",
            "--set",
            "integrator.method=\"rk4\"",
        ],
    );
    let mut c = server.client();
    for what in ["start", "reset", "set"] {
        match what {
            "reset" => drop(c.reset().expect("reset")),
            "set" => drop(c.set("effects.penalty.k=1e9").expect("set")),
            _ => {}
        }
        let s0 = c.wait_stats(WAIT).unwrap();
        let s = c
            .wait_stats_where(WAIT, |s| s.tick >= s0.tick + 10)
            .unwrap();
        assert!(
            s.stalls == s0.stalls && s.stalled == 0 && s.steps > s0.steps,
            "{what}: {s0:?} then {s:?}"
        );
    }
    drop(c);
    drop(server);

    // A no-op `set` on the oscillator keeps the measured cost and the controller: the ticks
    // after it meet the target as those before (the first after it was one step over the
    // span, at 1960 times the target; found from outside).
    let server = Server::with_scene(
        "budgetset",
        &scene("oscillator.toml"),
        &[
            "--set",
            "runtime.step_budget=0.5",
            "--set",
            "integrator.rtol=1e-6",
            "--set",
            "integrator.atol=1e-6",
        ],
    );
    let mut c = server.client();
    let before = c
        .wait_stats_where(WAIT, |s| s.tick > 30 && s.substeps > 1)
        .unwrap();
    let generation = c.set("effects.anchors.0.k=100.0").expect("set").generation;
    let mut last = 0;
    for _ in 0..5 {
        let s = c
            .wait_stats_where(WAIT, |s| {
                s.generation == generation && s.tick > last && s.substeps > 0
            })
            .unwrap();
        last = s.tick;
        assert!(
            s.error_estimate <= 1.0 && s.budget_limited == 0,
            "a tick after the set: {s:?} (before it: {before:?})"
        );
    }
}
