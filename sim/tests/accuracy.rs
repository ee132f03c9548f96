//! Accuracy you can ask for (issue 13): each integrator's embedded error estimate against
//! the exact local error, the observed order of the Rosenbrock method, and adaptive
//! stepping's global error against its tolerance, on the closed-form problems
//! (scenes/decay-1d.toml: v' = -k v, k = 10 1/s; scenes/oscillator.toml: x'' = -w^2 x,
//! w = 10 rad/s; the same with air drag c = 2 N s/m).

mod common;

use keel_sim::adapt::Controller;
use keel_sim::{Estimate, IntegratorKind, Simulation, State, Tolerances};

#[derive(Clone, Copy, Debug)]
enum Problem {
    Decay,
    Oscillator,
    Damped,
}

impl Problem {
    const ALL: [Problem; 3] = [Problem::Decay, Problem::Oscillator, Problem::Damped];

    /// (x, v) along the line at time t.
    fn exact(self, t: f64) -> (f64, f64) {
        match self {
            Problem::Decay => {
                let e = (-10.0 * t).exp();
                ((1.0 - e) / 10.0, e)
            }
            Problem::Oscillator => {
                let w = 10.0f64;
                ((w * t).cos(), -w * (w * t).sin())
            }
            Problem::Damped => {
                // x'' = -w^2 x - 2 g x', g = c/2m = 1, from x = 1, v = 0.
                let (w2, g) = (100.0f64, 1.0f64);
                let wd = (w2 - g * g).sqrt();
                let e = (-g * t).exp();
                let (s, c) = (wd * t).sin_cos();
                (e * (c + g / wd * s), -e * w2 / wd * s)
            }
        }
    }

    fn sim(self, kind: IntegratorKind, h: f64, extra: &[&str]) -> Simulation {
        let m = format!("integrator.method={}", kind.name());
        let dt = format!("integrator.dt={h:?}");
        // Tight solves, so that what is measured is the method, not the solver.
        let mut sets = vec![
            m.as_str(),
            dt.as_str(),
            "solver.tolerance=1e-13",
            "integrator.newton_tolerance=1e-14",
        ];
        sets.extend_from_slice(extra);
        match self {
            Problem::Decay => common::sim("decay-1d", &sets),
            Problem::Oscillator => common::sim("oscillator", &sets),
            Problem::Damped => {
                sets.push("effects.air_drag.c=2.0");
                common::sim("oscillator", &sets)
            }
        }
    }

    /// The simulation's state with the exact solution at t.
    fn state_at(self, sim: &Simulation, t: f64) -> State {
        let mut s = sim.state().clone();
        let (x, v) = self.exact(t);
        s.x[0].x = x;
        s.v[0].x = v;
        s
    }
}

/// The weighted RMS norm of the error (ex, ev) of a step from (x0, v0) to (x1, v1), as the
/// issue defines it (Hairer's sc = atol + rtol max(|y0|, |y1|)), over the one free direction.
fn weighted(t: Tolerances, y0: (f64, f64), y1: (f64, f64), e: (f64, f64)) -> f64 {
    let sx = t.atol + t.rtol * y0.0.abs().max(y1.0.abs());
    let sv = t.atol + t.rtol * y0.1.abs().max(y1.1.abs());
    (((e.0 / sx).powi(2) + (e.1 / sv).powi(2)) / 2.0).sqrt()
}

/// One step of h from the exact state at t0 (BDF2 given the exact state at t0 - h as its
/// history): (the reported estimate, the exact local error in the same norm).
fn one_step(p: Problem, kind: IntegratorKind, h: f64, t0: f64) -> (f64, f64) {
    one_step_after(p, kind, h, h, t0)
}

/// [`one_step`], BDF2's history `h_prev` back.
fn one_step_after(p: Problem, kind: IntegratorKind, h: f64, h_prev: f64, t0: f64) -> (f64, f64) {
    one_step_with(p, kind, h, h_prev, t0, &[])
}

/// [`one_step_after`] with more scene overrides.
fn one_step_with(
    p: Problem,
    kind: IntegratorKind,
    h: f64,
    h_prev: f64,
    t0: f64,
    extra: &[&str],
) -> (f64, f64) {
    let mut sim = p.sim(kind, h, extra);
    let start = p.state_at(&sim, t0);
    sim.set_motion(&start).unwrap();
    if kind == IntegratorKind::Bdf2 {
        let prev = p.state_at(&sim, t0 - h_prev);
        sim.set_history(&prev, h_prev);
    }
    let r = sim.step();
    assert!(!r.rejected && r.converged, "{p:?} {kind:?}: {r:?}");
    let (x1, v1) = (sim.state().x[0].x, sim.state().v[0].x);
    let exact = p.exact(t0 + h);
    let y0 = p.exact(t0);
    let truth = weighted(sim.tolerances(), y0, (x1, v1), (x1 - exact.0, v1 - exact.1));
    (r.error_estimate, truth)
}

/// Methods whose estimate's companion is of higher order (the estimate is the method's own
/// local error to leading order), and those whose companion is of lower order (the estimate
/// is the companion's error: an upper bound of the method's that grows relative to it as
/// h -> 0).
const OWN: [IntegratorKind; 5] = [
    IntegratorKind::ExplicitEuler,
    IntegratorKind::SymplecticEuler,
    IntegratorKind::ImplicitEuler,
    IntegratorKind::ImplicitNewton,
    IntegratorKind::Bdf2,
];
const EMBEDDED_LOWER: [IntegratorKind; 3] = [
    IntegratorKind::Rk4,
    IntegratorKind::Ros34pw2,
    IntegratorKind::Rodas4,
];

#[test]
fn every_integrator_has_an_estimate() {
    for kind in IntegratorKind::ALL {
        assert!(
            OWN.contains(&kind) || EMBEDDED_LOWER.contains(&kind),
            "{kind:?} is not in the estimate tests"
        );
    }
}

/// The estimate of a method whose companion is of higher order, against the exact local
/// error, at h w = 0.05 and 0.0125: within 10% (the leading-order terms agree; the next
/// order is what is left: 0.6-5.5% measured at h w = 0.05, under 1.5% at 0.0125).
#[test]
fn the_estimate_is_the_local_error_for_the_euler_methods_and_bdf2() {
    for p in Problem::ALL {
        for kind in OWN {
            for h in [5e-3, 1.25e-3] {
                let (est, truth) = one_step(p, kind, h, 0.13);
                let ratio = est / truth;
                eprintln!("{p:?} {kind:?} h = {h}: estimate {est:.4e}, exact {truth:.4e}, ratio {ratio:.3}");
                assert!(
                    (0.9..=1.1).contains(&ratio),
                    "{p:?} {kind:?} h = {h}: estimate {est:e}, exact local error {truth:e}"
                );
            }
        }
    }
}

/// Variable-step BDF2 (h / h_prev = 1/2, 3/2, 2): its Milne estimate with the variable
/// predictor against the exact local error, within 10% at h w = 0.0125.
#[test]
fn the_variable_step_bdf2_estimate_is_its_local_error() {
    for p in Problem::ALL {
        for w in [0.5, 1.5, 2.0] {
            let h = 1.25e-3;
            let (est, truth) = one_step_after(p, IntegratorKind::Bdf2, h, h / w, 0.13);
            let ratio = est / truth;
            eprintln!(
                "{p:?} bdf2 w = {w}: estimate {est:.4e}, exact {truth:.4e}, ratio {ratio:.3}"
            );
            assert!(
                (0.9..=1.1).contains(&ratio),
                "{p:?} w = {w}: {est:e} vs {truth:e}"
            );
        }
    }
}

/// rk4, ros34pw2 and rodas4 estimate with their lower-order embedded companion: the
/// estimate is at least the method's exact local error, and is itself of the companion's
/// order (halving h divides it by 2^(q+1) within 15%, q = 3 for rk4 and rodas4, 2 for
/// ros34pw2), so it is the companion's local error, not noise.
#[test]
fn the_embedded_estimate_bounds_the_local_error_of_rk4_and_the_rosenbrock_methods() {
    for p in Problem::ALL {
        for kind in EMBEDDED_LOWER {
            let q = kind.estimate_order() as i32;
            let mut last: Option<f64> = None;
            for h in [1e-2, 5e-3, 2.5e-3] {
                let (est, truth) = one_step(p, kind, h, 0.13);
                eprintln!(
                    "{p:?} {kind:?} h = {h}: estimate {est:.4e}, exact {truth:.4e}, ratio {:.3}",
                    est / truth
                );
                assert!(
                    est >= truth,
                    "{p:?} {kind:?} h = {h}: estimate {est:e} < exact {truth:e}"
                );
                if let Some(prev) = last {
                    let rate = prev / est;
                    let want = 2f64.powi(q + 1);
                    assert!(
                        (rate / want - 1.0).abs() < 0.15,
                        "{p:?} {kind:?} h = {h}: the estimate fell by {rate}, not {want}"
                    );
                }
                last = Some(est);
            }
        }
    }
}

/// With `integrator.estimate = "doubling"` rk4 and the Rosenbrock methods estimate the
/// error of the solution they keep (two steps of h/2), by Richardson's formula: the
/// estimate is that solution's exact local error to leading order, within 25% at h w = 0.1
/// and 0.05 (the embedded estimate is 6-80x above it there, the test above).
#[test]
fn step_doubling_estimates_the_kept_solutions_own_error() {
    for p in Problem::ALL {
        for kind in EMBEDDED_LOWER {
            for h in [1e-2, 5e-3] {
                let (est, truth) =
                    one_step_with(p, kind, h, h, 0.13, &["integrator.estimate=doubling"]);
                let ratio = est / truth;
                eprintln!("{p:?} {kind:?} doubling h = {h}: estimate {est:.4e}, exact {truth:.4e}, ratio {ratio:.3}");
                assert!(
                    (0.8..=1.25).contains(&ratio),
                    "{p:?} {kind:?} h = {h}: estimate {est:e}, exact local error {truth:e}"
                );
            }
        }
    }
}

/// The state a doubled step keeps is bit for bit that of two plain steps of h/2, and the
/// estimate's order is the method's own (the controller's exponent follows it).
#[test]
fn a_doubled_step_keeps_two_half_steps() {
    for kind in EMBEDDED_LOWER {
        let p = Problem::Damped;
        let h = 1e-2;
        let mut doubled = p.sim(kind, h, &["integrator.estimate=doubling"]);
        let mut halves = p.sim(kind, h / 2.0, &[]);
        for _ in 0..20 {
            let r = doubled.step();
            assert!(!r.rejected && r.converged, "{kind:?}: {r:?}");
            halves.step();
            halves.step();
            assert_eq!(doubled.state().x, halves.state().x, "{kind:?}");
            assert_eq!(doubled.state().v, halves.state().v, "{kind:?}");
        }
        assert_eq!(kind.estimate_order_with(Estimate::Doubling), kind.order());
    }
    // The others keep their own estimate.
    for kind in OWN {
        assert_eq!(
            kind.estimate_order_with(Estimate::Doubling),
            kind.estimate_order()
        );
    }
}

/// The global error at T = 1 s of `kind` at a fixed h: |y(T) - y_exact(T)|.
fn global_error(p: Problem, kind: IntegratorKind, h: f64, t_end: f64) -> f64 {
    let mut sim = p.sim(kind, h, &[]);
    let n = (t_end / h).round() as usize;
    for _ in 0..n {
        let r = sim.step();
        assert!(!r.rejected, "{p:?} {kind:?}: {r:?}");
    }
    let (x, v) = p.exact(sim.time());
    let s = sim.state();
    ((s.x[0].x - x).powi(2) + (s.v[0].x - v).powi(2)).sqrt()
}

/// The observed orders of the Rosenbrock methods (least-squares slope of log error against
/// log h over five halvings of h) within 10% of theory (3 for ros34pw2, 4 for rodas4) on
/// the three closed-form problems.
#[test]
fn the_rosenbrock_methods_converge_at_their_order() {
    for (kind, h0) in [
        (IntegratorKind::Ros34pw2, 1.0 / 20.0),
        (IntegratorKind::Rodas4, 1.0 / 10.0),
    ] {
        for p in Problem::ALL {
            let hs: Vec<f64> = (0..5).map(|k| h0 / 2f64.powi(k)).collect();
            let pts: Vec<(f64, f64)> = hs
                .iter()
                .map(|&h| (h.ln(), global_error(p, kind, h, 1.0).ln()))
                .collect();
            let n = pts.len() as f64;
            let (mx, my) = (
                pts.iter().map(|q| q.0).sum::<f64>() / n,
                pts.iter().map(|q| q.1).sum::<f64>() / n,
            );
            let slope = pts.iter().map(|q| (q.0 - mx) * (q.1 - my)).sum::<f64>()
                / pts.iter().map(|q| (q.0 - mx).powi(2)).sum::<f64>();
            let order = f64::from(kind.order());
            eprintln!(
                "{p:?}: {kind:?} observed order {slope:.3} (errors {:?})",
                pts.iter().map(|q| q.1.exp()).collect::<Vec<_>>()
            );
            assert!(
                (slope - order).abs() <= 0.1 * order,
                "{p:?} {kind:?}: observed order {slope}"
            );
        }
    }
}

/// Adaptive runs to T = 1 s exactly with rtol = atol = tol: (global error at T, steps).
fn adaptive_run(p: Problem, kind: IntegratorKind, tol: f64, estimate: Estimate) -> (f64, u64) {
    let r = format!("integrator.rtol={tol:?}");
    let a = format!("integrator.atol={tol:?}");
    let e = format!("integrator.estimate={}", estimate.name());
    let mut sim = p.sim(kind, 1e-3, &[&r, &a, &e, "integrator.adaptive=true"]);
    let mut c = sim.controller(sim.dt());
    let t_end = 1.0;
    while sim.time() < t_end * (1.0 - 1e-12) {
        let rep = sim.step_adaptive(&mut c, t_end - sim.time());
        assert!(!rep.rejected && !rep.at_min_dt, "{p:?} {kind:?}: {rep:?}");
        assert!(
            rep.error_estimate <= 1.0,
            "{p:?} {kind:?}: accepted above tolerance"
        );
    }
    let (x, v) = p.exact(sim.time());
    let s = sim.state();
    let err = ((s.x[0].x - x).powi(2) + (s.v[0].x - v).powi(2)).sqrt();
    (err, c.counts().0)
}

/// A tenfold tighter tolerance lowers the global error of an adaptive run on the two
/// oscillators by 3x to 30x for the higher-order methods (rk4, ros34pw2, rodas4). Theory says by
/// 10^(p/(q+1)) for a method of order p whose estimate is of order q (the controller holds the
/// local error estimate, O(h^(q+1)), at the tolerance, and the global error is O(h^p)): 10x
/// for rk4 and rodas4 (4/4) and ros34pw2 (3/3), 10^(2/3) = 4.6x for bdf2 (variable-step, 2/2);
/// for the first-order methods sqrt(10) = 3.16x, so there the test asks for 2.5x to 4x. With
/// step doubling (rk4, ros34pw2, rodas4) the estimate is of order p: 10^(p/(p+1)), 6.3x and
/// 5.6x.
#[test]
fn a_tenfold_tolerance_moves_the_global_error_3x_to_30x() {
    let runs = IntegratorKind::ALL
        .into_iter()
        .map(|k| (k, Estimate::Embedded))
        .chain(EMBEDDED_LOWER.into_iter().map(|k| (k, Estimate::Doubling)));
    for (kind, estimate) in runs {
        for p in [Problem::Oscillator, Problem::Damped] {
            let tols = [1e-4, 1e-5, 1e-6];
            let runs: Vec<(f64, u64)> = tols
                .iter()
                .map(|&t| adaptive_run(p, kind, t, estimate))
                .collect();
            let window = match kind.estimate_order_with(estimate) {
                1 => 2.5..=4.0,
                _ => 3.0..=30.0,
            };
            for k in 1..tols.len() {
                let ratio = runs[k - 1].0 / runs[k].0;
                eprintln!(
                    "{p:?} {kind:?} {estimate:?}: tol {:e} -> {:e}: error {:.3e} -> {:.3e} ({ratio:.2}x), steps {} -> {}",
                    tols[k - 1], tols[k], runs[k - 1].0, runs[k].0, runs[k - 1].1, runs[k].1
                );
                assert!(
                    window.contains(&ratio),
                    "{p:?} {kind:?} {estimate:?}: tol {:e} -> {:e} changed the error by {ratio}x, not {window:?}",
                    tols[k - 1],
                    tols[k]
                );
            }
        }
    }
}

#[test]
fn bad_tolerances_are_refused_naming_the_field() {
    let path = format!("{}/../scenes/decay-1d.toml", env!("CARGO_MANIFEST_DIR"));
    for (set, field) in [
        ("integrator.atol=-1e-6", "integrator.atol"),
        ("integrator.atol=0.0", "integrator.atol"),
        ("integrator.rtol=-0.1", "integrator.rtol"),
        ("integrator.estimate=richardson", "integrator.estimate"),
    ] {
        let err = keel_sim::Scene::from_file(path.as_ref())
            .and_then(|s| s.with_overrides(&[set.to_string()]))
            .err()
            .unwrap_or_else(|| panic!("{set} accepted"));
        assert_eq!(err.field, field, "{err}");
    }
    let mut sim = common::sim("decay-1d", &[]);
    let e = sim
        .set_tolerances(Tolerances {
            atol: -1.0,
            rtol: 0.0,
        })
        .unwrap_err();
    assert!(e.contains("integrator.atol"), "{e}");
}

/// A Rosenbrock step's stages share one matrix: one preconditioner setup (PCG: block-Jacobi,
/// multigrid) or one Cholesky factor per step, and as many solves as stages (4 for
/// ros34pw2, 6 for rodas4). With every multigrid setup fresh (`solver.coarse_reuse = 0`):
/// a kept setup given up in mid-solve adds a second (docs/scenes.md).
#[test]
fn one_setup_serves_every_stage_of_a_rosenbrock_step() {
    for (method, stages) in [("ros34pw2", 4), ("rodas4", 6)] {
        let m = format!("integrator.method={method}");
        for solver in [
            "solver.kind=pcg",
            "solver.kind=cholesky",
            "solver.preconditioner=multigrid",
        ] {
            let sets = [m.as_str(), solver];
            let mut all = vec!["cloth.nx=8", "cloth.ny=8", "solver.coarse_reuse=0"];
            all.extend_from_slice(&sets);
            let mut sim = common::sim("cloth", &all);
            let before = sim.solver().setups();
            let steps = 10;
            for _ in 0..steps {
                let r = sim.step();
                assert_eq!(r.retries, 0, "{sets:?}: {r:?}");
                assert_eq!(r.newton_iterations, stages, "{sets:?}: a solve per stage");
            }
            assert_eq!(sim.solver().setups() - before, steps, "{sets:?}");
        }
    }
    // The implicit-newton step, for contrast, sets up once per Newton iteration.
    let mut sim = common::sim(
        "cloth",
        &[
            "cloth.nx=8",
            "cloth.ny=8",
            "integrator.method=implicit-newton",
        ],
    );
    let r = sim.step();
    assert_eq!(sim.solver().setups(), u64::from(r.newton_iterations));
}

/// The Rosenbrock methods are deterministic: the same scene and drags give the same states
/// bit for bit, also with PCG's products on two threads and with adaptive steps.
#[test]
fn the_rosenbrock_methods_are_deterministic() {
    use keel_sim::effects::ConstantForce;
    use keel_sim::Vec3;
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        let run = |threads: &str, adaptive: bool| {
            let mut sim = common::sim(
                "cloth",
                &[
                    "cloth.nx=10",
                    "cloth.ny=10",
                    &m,
                    threads,
                    "integrator.rtol=1e-4",
                ],
            );
            let mut c = Controller::new(sim.integrator(), sim.dt());
            for k in 0..20 {
                sim.set_drags(
                    std::iter::once(ConstantForce {
                        particle: 99,
                        force: Vec3::new(0.0, k as f64, 1.0),
                    }),
                    std::iter::empty(),
                );
                let r = if adaptive {
                    sim.step_adaptive(&mut c, f64::INFINITY)
                } else {
                    sim.step()
                };
                // Equal states of steps that were all refused would prove nothing.
                assert!(!r.rejected, "{m}: step {k} refused {r:?}");
            }
            (sim.state().clone(), sim.time())
        };
        for adaptive in [false, true] {
            let a = run("solver.threads=1", adaptive);
            let b = run("solver.threads=1", adaptive);
            let c = run("solver.threads=2", adaptive);
            assert_eq!(a, b, "{method} adaptive={adaptive}: two runs differ");
            assert_eq!(
                a, c,
                "{method} adaptive={adaptive}: two threads differ from one"
            );
        }
    }
}

/// The seed's point, adaptively: on the spring chain (soft springs 10 N/m, gravity) with its
/// stiff spring at 1e4 and at 1e6 N/m, from rest to T = 1 s at rtol = atol = 1e-3, adaptive
/// rk4 pays for stability (its step count grows like sqrt(k): 45 -> 450 measured) while the
/// L-stable Rosenbrock methods barely notice (ros34pw2 16 -> 28, rodas4 14 -> 16), and the
/// chain's slow motion (its centre of mass) ends the same to 1e-3 m. What they do not
/// resolve is the stiff spring's own vibration, which they damp: at k = 1e6 the stiff pair
/// ends 1.4e-2 m (ros34pw2) and 1.5e-3 m (rodas4) from rk4's, and their estimates, which
/// compare two damped solutions, do not see it (printed, not asserted).
#[test]
fn on_a_stiff_chain_the_rosenbrock_methods_take_far_fewer_adaptive_steps_than_rk4() {
    let run = |kind: IntegratorKind, k: &str| {
        let m = format!("integrator.method={}", kind.name());
        let stiff = format!("effects.springs.2.k={k}");
        let mut sim = common::sim(
            "spring-chain",
            &[
                &m,
                &stiff,
                "integrator.dt=1e-3",
                "integrator.rtol=1e-3",
                "integrator.atol=1e-3",
            ],
        );
        let mut c = Controller::new(kind, sim.dt());
        while sim.time() < 1.0 - 1e-12 {
            let r = sim.step_adaptive(&mut c, 1.0 - sim.time());
            assert!(!r.rejected && !r.at_min_dt, "{kind:?} k = {k}: {r:?}");
        }
        (c.counts().0, sim.centre_of_mass(), sim.state().x.clone())
    };
    for k in ["1e4", "1e6"] {
        let (n_rk4, com_rk4, x_rk4) = run(IntegratorKind::Rk4, k);
        for kind in [IntegratorKind::Ros34pw2, IntegratorKind::Rodas4] {
            let (n, com, x) = run(kind, k);
            let pair = (x[2] - x_rk4[2]).norm().max((x[3] - x_rk4[3]).norm());
            eprintln!(
                "k = {k}: rk4 {n_rk4} steps, {kind:?} {n}; centre of mass {:.2e} m, stiff pair {pair:.2e} m from rk4's",
                (com - com_rk4).norm()
            );
            assert!(
                (com - com_rk4).norm() < 1e-3,
                "k = {k} {kind:?}: centre of mass {com} vs rk4's {com_rk4}"
            );
            if k == "1e6" {
                assert!(10 * n <= n_rk4, "k = {k}: {kind:?} {n} steps, rk4 {n_rk4}");
            }
        }
    }
}

/// One budgeted tick (`Simulation::tick_budgeted`, the server's `runtime.step_budget`) of the
/// oscillator's span 1/30 s with `attempts` at most, at tolerance `tol`: its report, the
/// accepted substeps and the time it advanced.
fn budgeted_tick(
    sim: &mut Simulation,
    c: &mut Controller,
    attempts: u32,
) -> (keel_sim::StepReport, u64, f64) {
    let (t0, n0) = (sim.time(), sim.steps());
    let r = sim.tick_budgeted(c, attempts);
    (r, sim.steps() - n0, sim.time() - t0)
}

/// The budgeted tick never takes more attempts than its budget, always covers its whole
/// span, keeps the tick's h, meets a loose target in one substep and a reachable one within
/// the tolerance, and says when the budget, not the target, set the accuracy.
#[test]
fn the_budgeted_tick_covers_its_span_within_its_attempts_and_says_when_the_budget_limits_it() {
    let span = 1.0 / 30.0;
    for kind in IntegratorKind::ALL {
        let run = |tol: f64, attempts: u32, ticks: usize| {
            let r = format!("integrator.rtol={tol:?}");
            let a = format!("integrator.atol={tol:?}");
            let mut sim = Problem::Oscillator.sim(kind, span, &[&r, &a]);
            let mut c = Controller::new(kind, span);
            let mut out = Vec::new();
            for _ in 0..ticks {
                let (rep, substeps, advanced) = budgeted_tick(&mut sim, &mut c, attempts);
                assert!(!rep.stalled, "{kind:?}: {rep:?}");
                assert!(
                    (advanced - span).abs() <= 1e-12,
                    "{kind:?} tol {tol}: advanced {advanced}"
                );
                assert!(
                    substeps + u64::from(rep.error_rejections) <= u64::from(attempts),
                    "{kind:?} tol {tol}: {substeps} substeps, {} rejections, budget {attempts}",
                    rep.error_rejections
                );
                assert_eq!(sim.dt(), span, "the tick's h is kept");
                out.push((rep, substeps));
            }
            (out, sim)
        };
        // Loose: one substep, within the tolerance.
        let (ticks, _) = run(10.0, 50, 10);
        for (rep, substeps) in &ticks[1..] {
            assert_eq!(*substeps, 1, "{kind:?} loose: {rep:?}");
            assert!(
                !rep.budget_limited && rep.error_estimate <= 1.0,
                "{kind:?}: {rep:?}"
            );
        }
        // Tight with one attempt: one substep of the whole span, above it, budget-limited.
        let (ticks, _) = run(1e-9, 1, 5);
        for (rep, substeps) in &ticks {
            assert_eq!(*substeps, 1);
            assert!(
                rep.budget_limited && rep.error_estimate > 1.0,
                "{kind:?}: {rep:?}"
            );
        }
        // Tight with 6 attempts: more substeps, each at most the budget, still limited.
        let (ticks, _) = run(1e-9, 6, 5);
        for (rep, substeps) in &ticks {
            assert!(*substeps > 1, "{kind:?}: {substeps}");
            assert!(
                rep.budget_limited && rep.error_estimate > 1.0,
                "{kind:?}: {rep:?}"
            );
        }
    }
    // A target the budget allows: every tick (after the controller's first) within it, more
    // than one substep, not budget-limited; and the same attempts give the same states.
    let tol = 1e-5;
    let r = format!("integrator.rtol={tol:?}");
    let a = format!("integrator.atol={tol:?}");
    let mut states = Vec::new();
    for _ in 0..2 {
        let mut sim = Problem::Oscillator.sim(IntegratorKind::Rodas4, span, &[&r, &a]);
        let mut c = Controller::new(IntegratorKind::Rodas4, span);
        for k in 0..30 {
            let (rep, substeps, _) = budgeted_tick(&mut sim, &mut c, 200);
            if k > 0 {
                assert!(substeps > 1, "{rep:?}");
                assert!(!rep.budget_limited && rep.error_estimate <= 1.0, "{rep:?}");
            }
        }
        states.push((sim.state().x[0].x.to_bits(), sim.state().v[0].x.to_bits()));
    }
    assert_eq!(states[0], states[1]);
}

/// Why the estimate of rk4 and the Rosenbrock methods overstates their local error (issue 13
/// asks for 3x): it is the error of the embedded lower-order solution, while the step keeps
/// the higher-order one, so estimated over true grows as h shrinks (like h^(q - p), 1/h for
/// an embedded order one below). One step from the exact oscillator state at t0 = 0.3 s;
/// printed with `cargo test -p keel-sim --test accuracy estimate_over_true -- --nocapture`.
#[test]
fn estimate_over_true_grows_as_h_shrinks_for_rk4_and_the_rosenbrock_methods() {
    for kind in [
        IntegratorKind::Rk4,
        IntegratorKind::Ros34pw2,
        IntegratorKind::Rodas4,
    ] {
        let ratio = |n: u32| {
            let h = 1.0 / f64::from(n);
            let p = Problem::Oscillator;
            let mut sim = p.sim(kind, h, &["integrator.rtol=0.0", "integrator.atol=1.0"]);
            let t0 = 0.3;
            let s = p.state_at(&sim, t0);
            sim.set_motion(&s).unwrap();
            let r = sim.step();
            let (x, v) = p.exact(t0 + h);
            let (ex, ev) = (sim.state().x[0].x - x, sim.state().v[0].x - v);
            let truth = ((ex * ex + ev * ev) / 2.0).sqrt();
            r.error_estimate / truth
        };
        let all: Vec<(u32, f64)> = [16, 32, 64, 128, 256].map(|n| (n, ratio(n))).to_vec();
        println!("{kind:?}: estimated / true local error by n = 1/h: {all:.2?}");
        assert!(
            all[4].1 > 2.0 * all[0].1,
            "{kind:?}: the ratio does not grow as h shrinks: {all:?}"
        );
    }
}

/// The embedded estimate bounds the local error only as h -> 0 on a smooth solution, not at
/// a given h and state: on the spring chain released from rest (scenes/spring-chain.toml)
/// the first step's sideways sag stretches the pinned spring by about y^2 / 2L, y = g t^2 / 2,
/// so its force grows like t^4 and the low-order terms the companion's error is made of
/// vanish there. rk4's embedded estimate then falls three orders of magnitude below the
/// true local error, while step doubling still estimates the kept solution's own error.
/// The truth: the same method's 64 steps of h / 64 (its error is 64^4 times smaller).
#[test]
fn rk4s_embedded_estimate_can_fall_far_below_the_local_error_and_doubling_does_not() {
    let h = 1.0 / 60.0;
    let tol = ["integrator.rtol=0.0", "integrator.atol=1.0"];
    let step = |kind: IntegratorKind, n: u32, extra: &[&str]| {
        let m = format!("integrator.method={}", kind.name());
        let dt = format!("integrator.dt={:?}", h / f64::from(n));
        let mut sets = vec![m.as_str(), dt.as_str(), "solver.tolerance=1e-13"];
        sets.extend_from_slice(&tol);
        sets.extend_from_slice(extra);
        let mut sim = common::sim("spring-chain", &sets);
        let mut last = None;
        for _ in 0..n {
            let r = sim.step();
            assert!(!r.rejected && r.converged, "{kind:?}: {r:?}");
            last = Some(r.error_estimate);
        }
        (sim.state().clone(), last.unwrap())
    };
    for kind in EMBEDDED_LOWER {
        let (reference, _) = step(kind, 64, &[]);
        // RMS over the free coordinates (particle 0 is pinned), as the estimate's norm with
        // atol = 1 m and m/s, rtol = 0.
        let truth = |s: &State| {
            let mut sum = 0.0;
            for i in 1..s.x.len() {
                sum += (s.x[i] - reference.x[i]).norm_squared();
                sum += (s.v[i] - reference.v[i]).norm_squared();
            }
            (sum / (6.0 * (s.x.len() - 1) as f64)).sqrt()
        };
        let (one, embedded) = step(kind, 1, &[]);
        let (halves, doubled) = step(kind, 1, &["integrator.estimate=doubling"]);
        let (e1, e2) = (truth(&one), truth(&halves));
        eprintln!(
            "{kind:?}: embedded {embedded:.3e} against {e1:.3e} ({:.2e}x); doubling {doubled:.3e} \
             against {e2:.3e} ({:.3}x)",
            embedded / e1,
            doubled / e2
        );
        assert!(
            (0.8..=1.25).contains(&(doubled / e2)),
            "{kind:?}: doubling estimated {doubled:e}, the kept solution's error is {e2:e}"
        );
        if kind == IntegratorKind::Rk4 {
            assert!(
                embedded < 1e-2 * e1,
                "rk4's embedded estimate {embedded:e} is no longer far below the error {e1:e}: \
                 docs/scenes.md's `atol` row says it is"
            );
        }
    }
}
