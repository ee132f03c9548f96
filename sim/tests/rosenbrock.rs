//! Issue 16: the Rosenbrock methods on the shipped cloth at the scene's h: why their steps are
//! refused there, and what a stage's solve starts from.

mod common;

/// The refusals of ros34pw2 and rodas4 on cloth-100 at 32x32 (h = 1/60; 56 and 54 blow-ups
/// in steps 30..230) are the method failing at this h, not a spurious guard: with the guard
/// off the energy of the falling cloth, which the exact motion loses monotonically (rk4 at
/// h/64), rises more than 1 J above its flat start within 20 steps (what is asserted; it
/// passes 1 kJ soon after), while the same method at h/4 takes no retry and its energy falls
/// monotonically over the same 17 steps of h (asserted; it also follows rk4's energy to 3
/// digits there, which is not).
/// (What grows is a buckling of the compressed cloth that the clamped Jacobian leaves to the
/// explicit part of the method: docs/stability.md, bug 6.)
#[test]
fn the_rosenbrock_methods_blow_up_on_the_cloth_at_h_and_not_at_a_quarter_of_it() {
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        let sets = ["cloth.nx=32", "cloth.ny=32", &m, "guard.enabled=false"];
        let mut sim = common::sim("cloth-100", &sets);
        let start = sim.energy();
        let mut peak = f64::NEG_INFINITY;
        for _ in 0..20 {
            peak = peak.max(sim.step().energy);
        }
        assert!(
            peak > start + 1.0,
            "{method} at h: the energy peaked at {peak} J from {start} J: no blow-up"
        );
        let dt = format!("integrator.dt={:?}", 1.0 / 240.0);
        let mut sim = common::sim("cloth-100", &["cloth.nx=32", "cloth.ny=32", &m, &dt]);
        let mut last = sim.energy();
        for k in 0..4 * 17 {
            let r = sim.step();
            assert_eq!(r.retries, 0, "{method} at h/4, step {k}: {r:?}");
            assert!(
                r.energy <= last + 1e-9,
                "{method} at h/4, step {k}: the energy rose {last} -> {}",
                r.energy
            );
            last = r.energy;
        }
    }
}

/// A Rosenbrock step depends on its start only: its stage solves start from zero or from
/// this step's earlier stages, not from the previous step's stages (a warm start that saved
/// no iteration on the cloth and made a step's inexact solves, and so its result, depend on
/// the step before). A simulation that
/// continues and one given the same state afresh take the same next step, bit for bit.
/// With every setup fresh (`solver.coarse_reuse = 0`): kept coarse levels make the
/// preconditioner, and so the inexact solves, depend on the steps before by design (a load
/// forgets them, as it forgets implicit Euler's warm start).
#[test]
fn a_rosenbrock_step_does_not_depend_on_the_previous_steps_stages() {
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        let sets = ["cloth.nx=16", "cloth.ny=16", &m, "solver.coarse_reuse=0"];
        let mut a = common::sim("cloth-100", &sets);
        for _ in 0..5 {
            a.step();
        }
        let mut b = common::sim("cloth-100", &sets);
        b.set_motion(a.state()).unwrap();
        let (ra, rb) = (a.step(), b.step());
        assert_eq!((ra.retries, rb.retries), (0, 0), "{method}: {ra:?} {rb:?}");
        assert_eq!(a.state(), b.state(), "{method}: the next steps differ");
    }
}

/// An adaptive Rosenbrock run on the same buckling cloth (h0 = 1/60, rtol = atol = 1e-2,
/// 1 s): a step the guards would refuse is rejected and retaken at a smaller h
/// (`refusal_rejections`, `adapt::REFUSAL_FACTOR`), never sent down the guards' retry
/// ladder (implicit-newton, the direct solver, substeps) above the controller's floor; the
/// run reaches its end without a stall or a step at the floor, the energy never rises above
/// the flat start (the falling cloth only loses energy), and the refusals are bounded (at
/// most `adapt::MAX_REFUSALS` a step, and one in ten steps at most; 1 in 124 steps when
/// written, for both methods). Before the
/// refusals, every such step took the ladder's implicit-newton retry (`retries` > 0).
#[test]
fn an_adaptive_rosenbrock_run_on_the_buckling_cloth_cuts_h_instead_of_retrying() {
    use keel_sim::adapt::{Controller, MAX_REFUSALS};
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        let sets = [
            "cloth.nx=32",
            "cloth.ny=32",
            &m,
            "integrator.adaptive=true",
            "integrator.rtol=1e-2",
            "integrator.atol=1e-2",
        ];
        let mut sim = common::sim("cloth-100", &sets);
        let start = sim.energy();
        let mut c = Controller::new(sim.integrator(), sim.dt());
        let (end, mut steps, mut refusals) = (1.0, 0u64, 0u64);
        while sim.time() < end * (1.0 - 1e-12) {
            let r = sim.step_adaptive(&mut c, end - sim.time());
            steps += 1;
            assert!(
                steps < 2000,
                "{method}: {steps} steps by t = {}",
                sim.time()
            );
            assert!(
                !r.stalled && !r.rejected,
                "{method}: {r:?} {:?}",
                sim.stall()
            );
            assert!(!r.at_min_dt, "{method}: a step at the floor: {r:?}");
            assert_eq!(
                r.retries, 0,
                "{method}, step {steps}: the retry ladder: {r:?}"
            );
            assert!(r.refusal_rejections <= MAX_REFUSALS, "{method}: {r:?}");
            assert!(
                r.energy <= start + 1e-6,
                "{method}, step {steps}: the energy rose {start} -> {}",
                r.energy
            );
            refusals += u64::from(r.refusal_rejections);
        }
        assert_eq!(refusals, c.refusals(), "{method}");
        assert!(
            refusals <= steps / 10,
            "{method}: {refusals} refusals in {steps} steps"
        );
        eprintln!(
            "{method}: {steps} steps, {refusals} refusals, {} rejections for accuracy",
            c.counts().1
        );
    }
}

/// A run that no h can take ends in the guards' stall with its message, not in a loop of
/// ever smaller attempts: explicit Euler from rest under gravity gains m (g h)^2 / 2 of
/// energy every step, whatever h, and the scene allows no gain (max_energy_gain 1e-300).
/// An adaptive step refuses `MAX_REFUSALS` attempts (h cut by `REFUSAL_FACTOR` each), then
/// the attempt after them goes down the retry ladder, fails it and stalls; the step and a
/// budgeted tick report it, and the stall names the check.
#[test]
fn an_adaptive_run_that_no_h_can_take_stalls_with_a_message() {
    use keel_sim::adapt::{Controller, MAX_REFUSALS, REFUSAL_FACTOR};
    use keel_sim::{Scene, Simulation};
    let text = r#"
        name = "unstoppable"
        [integrator]
        method = "explicit-euler"
        dt = 0.01
        adaptive = true
        [[particles]]
        position = [0.0, 0.0, 0.0]
        mass = 1.0
        [effects.gravity]
        g = [0.0, -9.81, 0.0]
        [guard]
        max_energy_gain = 1e-300
    "#;
    let scene = Scene::from_text(text, "test").unwrap();
    for budgeted in [false, true] {
        let mut sim = Simulation::new(scene.clone()).unwrap();
        let mut c = Controller::new(sim.integrator(), sim.dt());
        let r = if budgeted {
            sim.tick_budgeted(&mut c, 1000)
        } else {
            sim.step_adaptive(&mut c, f64::INFINITY)
        };
        assert!(r.stalled && r.rejected, "budgeted {budgeted}: {r:?}");
        assert_eq!(
            r.refusal_rejections, MAX_REFUSALS,
            "budgeted {budgeted}: {r:?}"
        );
        assert_eq!(c.refusals(), u64::from(MAX_REFUSALS));
        assert!(r.retries > 0, "budgeted {budgeted}: no ladder: {r:?}");
        // The ladder's attempt took h0 cut MAX_REFUSALS times (a budgeted tick puts its h
        // back afterwards).
        let h = 0.01 * REFUSAL_FACTOR.powi(MAX_REFUSALS as i32);
        assert!(
            budgeted || (sim.dt() - h).abs() < 1e-12 * h,
            "h {}",
            sim.dt()
        );
        let stall = sim.stall().expect("a stall");
        let message = stall.to_string();
        assert!(
            message.contains("cannot be taken after every fallback")
                && message.contains("energy rise"),
            "{message}"
        );
        assert_eq!((sim.steps(), sim.time()), (0, 0.0), "budgeted {budgeted}");
        // Stalled, the next step takes no attempt at all.
        let again = sim.step_adaptive(&mut c, f64::INFINITY);
        assert!(again.stalled, "{again:?}");
        assert_eq!(c.refusals(), u64::from(MAX_REFUSALS));
    }
}

/// A later stage's PCG solve starts from the earlier stages' solutions, projected, and from
/// that guess's residual as the earlier solves' residuals give it, without a product A x
/// (`galerkin_weights` in sim/src/integrate/rosenbrock.rs). PCG trusts that residual: were it
/// not the guess's, it would converge to another stage. So at a tight tolerance the steps
/// equal those with Cholesky's exact stages (to 1e-9 of the cloth's extent and of its
/// speeds, over 10 steps, for both methods, with block-Jacobi and with multigrid).
#[test]
fn pcg_stages_started_from_the_earlier_stages_give_the_exact_stages_steps() {
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        for pc in ["block-jacobi", "multigrid"] {
            let p = format!("solver.preconditioner={pc}");
            let base = ["cloth.nx=12", "cloth.ny=12", &m, "integrator.dt=0.005"];
            let mut pcg = common::sim(
                "cloth-100",
                &[&base[..], &[&p, "solver.tolerance=1e-12"]].concat(),
            );
            let mut exact = common::sim(
                "cloth-100",
                &[&base[..], &["solver.kind=cholesky"]].concat(),
            );
            let extent = pcg
                .state()
                .x
                .iter()
                .map(|x| (x - pcg.state().x[0]).norm())
                .fold(0.0, f64::max);
            for k in 0..10 {
                let (a, b) = (pcg.step(), exact.step());
                assert!(
                    a.converged && a.retries == 0 && b.retries == 0,
                    "{method}, {pc}, step {k}: {a:?} {b:?}"
                );
                let (sa, sb) = (pcg.state(), exact.state());
                let dx =
                    sa.x.iter()
                        .zip(&sb.x)
                        .map(|(p, q)| (p - q).norm())
                        .fold(0.0, f64::max);
                let vmax = sb.v.iter().map(|v| v.norm()).fold(0.0, f64::max);
                let dv =
                    sa.v.iter()
                        .zip(&sb.v)
                        .map(|(p, q)| (p - q).norm())
                        .fold(0.0, f64::max);
                assert!(
                    dx <= 1e-9 * extent && dv <= 1e-9 * vmax.max(1.0),
                    "{method}, {pc}, step {k}: |dx| {dx:e} of {extent}, |dv| {dv:e} of {vmax}"
                );
            }
        }
    }
}
