//! The accuracy-budgeted tick on the shipped cloth (issue 13's target "with a tolerance that
//! the budget allows, the achieved estimate is at or below it on 99% of ticks"), driven by a
//! step-count budget (`Simulation::tick_budgeted`'s `max_attempts`, what the server's
//! `runtime.step_budget` turns its wall-time share into), so no clock is read and the result
//! is the same on every machine.

mod common;

use keel_sim::adapt::Controller;
use keel_sim::effects::MouseSpring;
use keel_sim::Vec3;

/// The free edge's middle particle of the 32 x 32 cloth (pinned at (0, 0) and (31, 0)).
const DRAGGED: usize = 31 * 32 + 16;

/// The mouse spring's stiffness per unit mass (1/s^2): k = 9.8 N/m on the particle's 1/1024 kg,
/// enough to hold up a good part of the 1 kg cloth (the viewer's default, 400, is a light
/// touch that the cloth's weight pulls away from the cursor).
const STIFFNESS: f64 = 1e4;

/// Where the mouse is at time t: a slow loop below and in front of the free edge, as a hand
/// drags (it reaches 0.4 m to either side; the cloth is 1 m wide).
fn mouse(t: f64) -> Vec3 {
    Vec3::new(0.4 * (0.5 * t).sin(), -0.3 + 0.3 * (0.7 * t).cos(), 0.9)
}

/// scenes/cloth.toml (its implicit Euler, multigrid PCG, h = 1/60 s, one tick a frame) with
/// a mouse spring ([`STIFFNESS`]) following a moving cursor for 60 simulated seconds at
/// 60 Hz, each tick budgeted at rtol = atol = 1e-2 (m, m/s) within at most LIMIT attempts.
/// That target needs 1 to 11 attempts a tick here (9895 substeps over the 3600 ticks): the
/// limit allows it, so the budget is not what sets the accuracy. Asserted: no tick takes more
/// attempts than LIMIT; every tick covers its 1/60 s; the budget-limited flag is rare (at
/// most 1% of ticks: it says the limit, not the target, set the accuracy; measured: none);
/// and the achieved estimate (the largest of a tick's substeps', the weighted RMS norm: <= 1
/// is at or under the tolerance) is at or under 1 on at least 99% of ticks (measured: all,
/// the largest 0.86). About 20 s of CPU in the test profile; printed with
/// `cargo test -p keel-sim --test budget -- --nocapture`.
#[test]
fn with_a_tolerance_the_budget_allows_the_estimate_is_within_it_on_99_percent_of_ticks() {
    const LIMIT: u32 = 24;
    const TICKS: usize = 60 * 60;
    let mut sim = common::sim("cloth", &["integrator.rtol=1e-2", "integrator.atol=1e-2"]);
    let span = sim.dt() * f64::from(sim.substeps());
    assert!((span - 1.0 / 60.0).abs() < 1e-15, "{span}");
    let mut c = Controller::new(sim.integrator(), span);
    let (mut within, mut limited, mut most, mut substeps) = (0usize, 0usize, 0u64, 0u64);
    let mut worst: f64 = 0.0;
    for k in 0..TICKS {
        let t0 = sim.time();
        sim.set_drags(
            std::iter::empty(),
            std::iter::once(MouseSpring {
                particle: DRAGGED,
                target: mouse(t0),
                stiffness: STIFFNESS,
                max_force: MouseSpring::DEFAULT_MAX_FORCE,
            }),
        );
        let n0 = sim.steps();
        let r = sim.tick_budgeted(&mut c, LIMIT);
        assert!(!r.stalled && !r.rejected, "tick {k}: {r:?}");
        let n = sim.steps() - n0;
        let attempts = n + u64::from(r.error_rejections);
        assert!(
            attempts <= u64::from(LIMIT),
            "tick {k}: {attempts} attempts over the limit {LIMIT}"
        );
        assert!(
            (sim.time() - t0 - span).abs() <= 1e-9 * span.max(t0),
            "tick {k}"
        );
        most = most.max(attempts);
        substeps += n;
        within += usize::from(r.error_estimate <= 1.0);
        limited += usize::from(r.budget_limited);
        worst = worst.max(r.error_estimate);
    }
    println!(
        "cloth, rtol = atol = 1e-2, limit {LIMIT}: {TICKS} ticks, {within} within the \
         tolerance, {limited} budget-limited, {substeps} substeps (at most {most} attempts a \
         tick), largest estimate {worst:.3}"
    );
    // The target made the controller work: more than one substep on many ticks (an accepted
    // substep not forced by the limit is within the tolerance by construction, so without
    // this the check below would hold for a controller that never adapts).
    assert!(
        substeps > 2 * TICKS as u64 && most > 1,
        "{substeps} substeps in {TICKS} ticks (at most {most} a tick): the controller did not adapt"
    );
    assert!(
        limited * 100 <= TICKS,
        "{limited} of {TICKS} ticks budget-limited: the limit, not the target, set the accuracy"
    );
    assert!(
        within * 100 >= 99 * TICKS,
        "only {within} of {TICKS} ticks within the tolerance (largest estimate {worst})"
    );
    // The cloth followed the mouse: the dragged particle ends near the cursor.
    let d = (sim.state().x[DRAGGED] - mouse(sim.time())).norm();
    println!("the dragged particle ends {d:.3} m from the mouse");
    assert!(d < 0.5, "the dragged particle is {d} m from the mouse");
}
