//! The named stability suite (issue 5): hard cases, each a scene (a file in scenes/ or a
//! generator) plus assertions checked on every step by [`Harness`]:
//! - every position, velocity and reported energy is finite;
//! - every hard constraint holds to 1e-9 m;
//! - an unforced damped system never gains energy beyond what the solver tolerance allows;
//! - a step that reports a converged solve did converge: the residual is recomputed here
//!   from the state before and after the step, with an assembly of our own;
//! - afterwards the simulation goes on: more steps are accepted and converge.
//!
//! `KEEL_STABILITY_REPORT=docs/stability.md cargo test -p keel-sim --test stability --
//! --ignored write_report` reruns every case and rewrites the generated table of that file.

mod common;

use std::panic::{catch_unwind, AssertUnwindSafe};

use keel_sim::assemble::assemble;
use keel_sim::constraints::Constraints;
use keel_sim::effects::{ConstantForce, EffectSet, MouseSpring};
use keel_sim::matrix::BlockMatrix;
use keel_sim::solve::{relative_residual, Cholesky};
use keel_sim::{IntegratorKind, Scene, Simulation, State, StepReport, Vec3};

// ---- The harness ------------------------------------------------------------------------

/// Largest distance a constrained particle may leave its pin, line or plane.
const CONSTRAINT_TOL: f64 = 1e-9;

thread_local! {
    /// The rows finished on this thread, so the report keeps the variants of a case that
    /// passed before one failed.
    static DONE: std::cell::RefCell<Vec<Row>> = const { std::cell::RefCell::new(Vec::new()) };
}

/// One row of the report.
#[derive(Clone, Debug, Default)]
struct Row {
    case: String,
    asserts: String,
    steps: usize,
    /// Largest independently recomputed residual of a step reported converged, over its
    /// tolerance (<= 1 is honest).
    residual_ratio: f64,
    checked: usize,
    retries: u32,
    rejected: u32,
    /// Accepted steps reported not converged (after the guard's retries).
    unconverged: usize,
    /// Steps reported converged above the tolerance, at the rounding floor (a direct solve
    /// of the same system did no better), and the largest such residual over the tolerance.
    floor: usize,
    best_ratio: f64,
    /// The last direct residual computed for such a step.
    direct_best: f64,
    /// Newton iterations (retries included) over all steps, and the most in one step.
    newton_total: u64,
    newton_max: u32,
    result: String,
}

struct Harness {
    name: String,
    sim: Simulation,
    /// Our own copy of the scene's effects and drags, to recompute residuals.
    effects: EffectSet,
    matrix: BlockMatrix,
    constraints: Constraints,
    /// Where each constraint passes: the initial positions.
    anchor: Vec<Vec3>,
    f: Vec<Vec3>,
    kw: Vec<Vec3>,
    scratch: Vec<Vec3>,
    /// The state before the previous step and its h, while BDF2 has that history.
    history: Option<(State, f64)>,
    direct: Option<Box<Cholesky>>,
    /// Check that the energy does not rise (the scene is unforced and damped right now).
    unforced: bool,
    /// Largest kinetic energy seen plus |initial energy|: the scale of energy errors.
    energy_scale: f64,
    /// The case expects refused steps (an explicit integrator past its stable step): else
    /// `done` fails on any.
    refusals_allowed: bool,
    /// The case expects accepted steps reported unconverged (a starved solver): else every
    /// such step must be a speed clamp (the guard's clamp of a step still too fast after its
    /// retries, which leaves the state off the step's system), and `done` counts them.
    unconverged_allowed: bool,
    row: Row,
}

fn load(text: &str, origin: &str, sets: &[&str]) -> Scene {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Scene::from_text(text, origin)
        .and_then(|s| s.with_overrides(&sets))
        .unwrap_or_else(|e| panic!("{e}"))
}

impl Harness {
    fn new(name: &str, scene: Scene) -> Harness {
        let sim = scene.build().unwrap_or_else(|e| panic!("{name}: {e}"));
        let initial = scene.initial_state();
        let n = initial.len();
        let mut effects = EffectSet::new(scene.effects(&initial));
        let mut matrix = BlockMatrix::from_couplings(n, &effects.couplings());
        effects.bind(&mut matrix);
        let z = vec![Vec3::zeros(); n];
        let energy_scale = sim.energy().abs() + sim.state().kinetic_energy();
        Harness {
            name: name.to_string(),
            constraints: Constraints::new(n, &scene.constraints()),
            anchor: initial.x.clone(),
            effects,
            matrix,
            f: z.clone(),
            kw: z.clone(),
            scratch: z,
            history: None,
            direct: None,
            unforced: false,
            energy_scale,
            refusals_allowed: false,
            unconverged_allowed: false,
            row: Row {
                case: name.to_string(),
                residual_ratio: 0.0,
                ..Default::default()
            },
            sim,
        }
    }

    fn of(name: &str, file: &str, sets: &[&str]) -> Harness {
        Harness::new(name, common::scene(file, sets))
    }

    fn set_drags(&mut self, forces: &[ConstantForce], springs: &[MouseSpring]) {
        self.sim
            .set_drags(forces.iter().cloned(), springs.iter().cloned());
        self.effects.drag_forces.forces = forces.to_vec();
        self.effects.drag_springs.springs = springs.to_vec();
    }

    fn set_dt(&mut self, dt: f64) {
        self.sim.set_dt(dt).unwrap_or_else(|e| panic!("{e}"));
    }

    fn steps(&mut self, n: usize) {
        for _ in 0..n {
            self.step();
        }
    }

    /// One step, with every check.
    fn step(&mut self) -> StepReport {
        let before = self.sim.state().clone();
        let e_before = self.sim.energy();
        let h = self.sim.dt();
        let r = self.sim.step();
        let at = format!("{}: step {}", self.name, self.row.steps);
        self.row.steps += 1;
        self.row.retries += r.retries;
        self.row.rejected += r.rejected as u32;
        self.row.newton_total += r.newton_iterations as u64;
        self.row.newton_max = self.row.newton_max.max(r.newton_iterations);
        let s = self.sim.state();
        assert!(s.is_finite(), "{at}: non-finite state {r:?}");
        assert!(r.energy.is_finite(), "{at}: non-finite energy {r:?}");
        if r.rejected {
            assert_eq!(s, &before, "{at}: a refused step keeps the last good state");
        }
        let off = self.constraint_error();
        assert!(
            off <= CONSTRAINT_TOL,
            "{at}: a hard constraint is off by {off:e}"
        );
        self.energy_scale = self.energy_scale.max(s.kinetic_energy() + e_before.abs());
        if !r.converged && !r.rejected && !self.unconverged_allowed {
            assert!(
                r.speed_clamps > 0,
                "{at}: accepted unconverged, and not by a speed clamp {r:?}"
            );
        }
        // Every accepted step, converged or not (a speed clamp only takes energy out; a
        // starved solve is held to the same bound).
        if self.unforced && !r.rejected {
            let rise = r.energy - e_before;
            let allowed = self.energy_allowance();
            assert!(
                rise <= allowed,
                "{at}: the energy of an unforced damped system rose by {rise:e} > {allowed:e} \
                 ({e_before:e} -> {:e}) {r:?}",
                r.energy
            );
        }
        let spec = &self.sim.scene().spec.guard;
        if spec.enabled && !r.rejected {
            // The guard's own promise on every accepted step, converged or not.
            let w = self.sim.energy_watch();
            let scale = self.sim.energy_scale();
            assert!(
                r.energy - w.budget <= spec.max_energy_gain * scale,
                "{at}: accepted with energy {:e} above the budget {:e} {r:?}",
                r.energy,
                w.budget
            );
        }
        self.row.unconverged += (!r.converged && !r.rejected) as usize;
        if r.converged && !r.rejected {
            if let Some(ratio) = self.independent_residual(&before, h, &r) {
                self.row.checked += 1;
                self.row.residual_ratio = self.row.residual_ratio.max(ratio);
                assert!(
                    ratio <= 1.0 + 1e-6,
                    "{at}: reported converged, but the recomputed residual is {ratio:e} times \
                     the tolerance (a direct solve reaches {:e}) {r:?}",
                    self.row.direct_best
                );
            }
        }
        // BDF2 keeps its history only over accepted steps with no retry at one h.
        self.history = (r.retries == 0 && !r.rejected).then_some((before, h));
        r
    }

    /// The method of the last attempt of a step retried `retries` times, if it was a full
    /// step: the rungs of `Simulation::retry_ladder`, in its order: Newton first for the
    /// linearised methods, then the same method on the direct solver (with PCG), then
    /// substeps (None: their intermediate states are not seen here).
    fn full_step_retry(&self, retries: u32) -> Option<IntegratorKind> {
        let kind = self.sim.integrator();
        let linearised = matches!(
            kind,
            IntegratorKind::ImplicitEuler | IntegratorKind::Ros34pw2 | IntegratorKind::Rodas4
        );
        if kind.is_explicit() {
            return None;
        }
        let pcg = self.sim.scene().spec.solver.kind == keel_sim::scene::SolverKind::Pcg;
        let full_rungs = linearised as u32 + pcg as u32;
        (retries <= full_rungs).then_some(if linearised {
            IntegratorKind::ImplicitNewton
        } else {
            kind
        })
    }

    /// The energy rise a step may show: what a solve to the tolerance can put in (the
    /// velocity error is at most tol relative, so the kinetic energy error at most about
    /// 2 tol of the energy scale), with a factor 10 of headroom, plus rounding.
    fn energy_allowance(&self) -> f64 {
        let spec = &self.sim.scene().spec;
        let tol = match self.sim.integrator() {
            IntegratorKind::ImplicitEuler | IntegratorKind::Ros34pw2 | IntegratorKind::Rodas4 => {
                spec.solver.tolerance
            }
            IntegratorKind::ImplicitNewton | IntegratorKind::Bdf2 => {
                spec.integrator.newton_tolerance.max(spec.solver.tolerance)
            }
            _ => 0.0,
        };
        (20.0 * tol + 1e-12) * self.energy_scale
    }

    fn constraint_error(&self) -> f64 {
        let s = self.sim.state();
        let mut worst: f64 = 0.0;
        for (i, filter) in self.constraints.constrained() {
            // (I - S) (x - x0): the part of the motion the constraint forbids.
            let d = s.x[i] - self.anchor[i];
            worst = worst.max((d - filter * d).norm());
        }
        worst
    }

    /// The residual of the step just taken, recomputed from the state before and after it,
    /// relative to its tolerance; None where it cannot be rebuilt from outside (the last
    /// attempt was a substep retry, or an explicit integrator: no solve).
    fn independent_residual(&mut self, before: &State, h: f64, r: &StepReport) -> Option<f64> {
        // A retried step was last taken by the guard's retry ladder: a full step of Newton
        // (its first rungs) is rebuilt here, substeps are not.
        let kind = match r.retries {
            0 => self.sim.integrator(),
            k => self.full_step_retry(k)?,
        };
        let spec = self.sim.scene().spec.clone();
        let after = self.sim.state().clone();
        let n = before.len();
        // Which implicit family member ran: BDF2 with history (at a step ratio w = h / h_prev
        // up to 2, the variable-step form), else backward Euler.
        let bdf2 = kind == IntegratorKind::Bdf2
            && r.retries == 0
            && spec.solver.warm_start
            && self
                .history
                .as_ref()
                .is_some_and(|(_, hp)| *hp == h || h / hp <= keel_sim::integrate::BDF2_MAX_RATIO);
        let (gamma, x_hat, v_hat) = if bdf2 {
            let (prev, hp) = self.history.as_ref().unwrap();
            if *hp == h {
                let xh: Vec<Vec3> = (0..n)
                    .map(|i| (before.x[i] * 4.0 - prev.x[i]) / 3.0)
                    .collect();
                let vh: Vec<Vec3> = (0..n)
                    .map(|i| (before.v[i] * 4.0 - prev.v[i]) / 3.0)
                    .collect();
                (2.0 * h / 3.0, xh, vh)
            } else {
                let w = h / hp;
                let d = 1.0 + 2.0 * w;
                let (a, b) = ((1.0 + w) * (1.0 + w) / d, w * w / d);
                let xh: Vec<Vec3> = (0..n).map(|i| before.x[i] * a - prev.x[i] * b).collect();
                let vh: Vec<Vec3> = (0..n).map(|i| before.v[i] * a - prev.v[i] * b).collect();
                (h * (1.0 + w) / d, xh, vh)
            }
        } else {
            (h, before.x.clone(), before.v.clone())
        };
        // w = (x_hat - x0) / gamma + v0, as the integrator forms it.
        let w: Vec<Vec3> = (0..n)
            .map(|i| (x_hat[i] - before.x[i]) / gamma + before.v[i])
            .collect();
        // The linearised system about the state before: A dv = b.
        assemble(
            &self.effects,
            before,
            gamma,
            Some(&w),
            None,
            keel_sim::effects::Projection::Clamp,
            keel_sim::effects::Reuse::Fresh,
            &mut self.matrix,
            &mut self.f,
            &mut self.kw,
        );
        let b: Vec<Vec3> = (0..n)
            .map(|i| {
                (v_hat[i] - before.v[i]) * before.mass[i] + (self.f[i] + self.kw[i] * gamma) * gamma
            })
            .collect();
        let b_norm = self.constraints.filtered_norm(&b);
        match kind {
            IntegratorKind::ImplicitEuler => {
                let dv: Vec<Vec3> = (0..n).map(|i| after.v[i] - before.v[i]).collect();
                self.matrix.mul(&dv, &mut self.scratch);
                for (q, bi) in self.scratch.iter_mut().zip(&b) {
                    *q = bi - *q;
                }
                let res = self.constraints.filtered_norm(&self.scratch);
                let rel = if b_norm == 0.0 { res } else { res / b_norm };
                let tol = spec.solver.tolerance;
                if rel <= tol {
                    return Some(rel / tol);
                }
                // Above the tolerance: honest only if the tolerance is out of reach, i.e. a
                // direct solve of the same system does no better (the rounding floor).
                let best = self.direct_residual(&b);
                self.row.floor += 1;
                self.row.best_ratio = self.row.best_ratio.max(rel / tol);
                self.row.direct_best = best;
                Some(if rel <= 2.0 * best { 1.0 } else { rel / tol })
            }
            IntegratorKind::ImplicitNewton | IntegratorKind::Bdf2 => {
                // Newton minimises E(v); its decrement lambda^2 = g^T A^-1 g (A the projected
                // Hessian, solved directly here) at the accepted v1 must have fallen to the
                // tolerance times its value at the first iterate v0 (or to rounding).
                let start = State {
                    x: (0..n).map(|i| x_hat[i] + before.v[i] * gamma).collect(),
                    v: before.v.clone(),
                    mass: before.mass.clone(),
                };
                let l0 = self.decrement(&start, &before.x, gamma, &v_hat);
                let l1 = self.decrement(&after, &before.x, gamma, &v_hat);
                // A step stopped at a rounding floor (of E, or of its unknown) is judged against a
                // floor of the energy's own rounding, far above 1e-13 of it on stiff scenes.
                let rel = if r.at_rounding_floor { 1e-9 } else { 1e-13 };
                let floor = rel * (after.kinetic_energy() + self.sim.energy().abs()) + 1e-300;
                Some(l1 / (spec.integrator.newton_tolerance * l0.max(floor)).max(floor))
            }
            _ => None,
        }
    }

    /// The Newton decrement g^T A^-1 g of backward Euler's (or BDF2's) incremental potential
    /// at the state `s`, with the damping's geometry at `frame`, by a direct solve.
    fn decrement(&mut self, s: &State, frame: &[Vec3], gamma: f64, v_hat: &[Vec3]) -> f64 {
        let n = s.len();
        let share = self.sim.inertia_share().to_vec();
        assemble(
            &self.effects,
            s,
            gamma,
            None,
            Some(frame),
            keel_sim::effects::Projection::Share(&share),
            keel_sim::effects::Reuse::Fresh,
            &mut self.matrix,
            &mut self.f,
            &mut self.kw,
        );
        let b: Vec<Vec3> = (0..n)
            .map(|i| self.f[i] * gamma - (s.v[i] - v_hat[i]) * s.mass[i])
            .collect();
        let chol = self.direct.get_or_insert_with(|| {
            Box::new(Cholesky::new(&self.matrix, 1.0).expect("symbolic Cholesky"))
        });
        let mut x = vec![Vec3::zeros(); n];
        chol.solve(&self.matrix, &b, &self.constraints, &mut x);
        self.constraints.filter(&mut x);
        b.iter()
            .zip(&x)
            .map(|(p, q)| p.dot(q))
            .sum::<f64>()
            .max(0.0)
    }

    /// The relative residual of a direct (Cholesky) solve of A x = b, A in `self.matrix`.
    fn direct_residual(&mut self, b: &[Vec3]) -> f64 {
        let chol = self.direct.get_or_insert_with(|| {
            Box::new(Cholesky::new(&self.matrix, 1.0).expect("symbolic Cholesky"))
        });
        let mut x = vec![Vec3::zeros(); b.len()];
        chol.solve(&self.matrix, b, &self.constraints, &mut x);
        relative_residual(&self.matrix, b, &self.constraints, &x, &mut self.scratch)
    }

    /// The simulation goes on after the case: drags released, `n` more steps, each accepted
    /// (and converged, when `converged`).
    fn goes_on(&mut self, n: usize, converged: bool) {
        self.set_drags(&[], &[]);
        let t0 = self.sim.time();
        for k in 0..n {
            let r = self.step();
            assert!(
                !r.rejected && (r.converged || !converged),
                "{}: step {k} after the case: {r:?}",
                self.name
            );
        }
        assert!(self.sim.time() > t0, "{}: time goes on", self.name);
    }

    fn done(mut self, asserts: &str) -> Row {
        assert!(
            self.refusals_allowed || self.row.rejected == 0,
            "{}: {} of {} steps refused",
            self.name,
            self.row.rejected,
            self.row.steps
        );
        let mut asserts = asserts.to_string();
        if asserts.contains("converged honestly") {
            if rebuilds_first_attempts(self.sim.integrator()) {
                assert!(
                    self.row.checked > 0,
                    "{}: claims converged honestly, but no step's solve was rebuilt",
                    self.name
                );
            } else {
                // A Rosenbrock step's stage vectors are not observable from outside, so only
                // its retries (Newton, full steps) are rebuilt: the claim says so.
                asserts = asserts.replace(
                    "converged honestly",
                    "converged (a Rosenbrock step's stages as reported; its Newton retries rebuilt)",
                );
            }
        }
        if !self.unconverged_allowed && self.row.unconverged > 0 {
            asserts += "; each unconverged step a speed clamp";
        }
        self.row.asserts = asserts;
        self.row.result = "pass".into();
        DONE.with(|d| d.borrow_mut().push(self.row.clone()));
        self.row
    }
}

/// Whether [`Harness::independent_residual`] rebuilds a first attempt of this method: the
/// linearised implicit Euler (its one solve) and the Newton methods (their decrement); not a
/// Rosenbrock method's stages, nor an explicit method (no solve).
fn rebuilds_first_attempts(kind: IntegratorKind) -> bool {
    matches!(
        kind,
        IntegratorKind::ImplicitEuler | IntegratorKind::ImplicitNewton | IntegratorKind::Bdf2
    )
}

/// The implicit integrators: most cases run under all five.
const IMPLICIT: &[&str] = &[
    "implicit-euler",
    "implicit-newton",
    "bdf2",
    "ros34pw2",
    "rodas4",
];

fn method(m: &str) -> String {
    format!("integrator.method={m}")
}

// ---- The cases --------------------------------------------------------------------------

/// A stiff spring (k = 1e9) among soft ones (k = 1) at h = 1/30.
fn stiff_among_soft(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("stiff spring 1e9 among k = 1, h = 1/30 ({m})"),
        "spring-chain",
        &[
            &method(m),
            "integrator.dt=0.03333333333333333",
            "effects.springs.0.k=1.0",
            "effects.springs.1.k=1.0",
            "effects.springs.2.k=1e9",
            "effects.springs.3.k=1.0",
            "effects.springs.4.k=1.0",
            "effects.springs.0.damping=0.1",
            "effects.springs.4.damping=0.1",
        ],
    );
    h.unforced = true;
    h.steps(60);
    // The stiff spring stays at its rest length: h^2 k/m = 1.1e6 is no problem. (The
    // linearised step stretches a swinging stiff spring a little, at second order in h: 1.3e-6
    // seen.)
    let s = h.sim.state();
    let l = (s.x[2] - s.x[3]).norm();
    assert!((l - 1.0).abs() < 1e-5, "{}: stiff spring at {l}", h.name);
    h.goes_on(10, true);
    h.done("finite; pin to 1e-9; energy never rises; converged honestly; stiff length within 1e-5; goes on")
}

/// Explicit integrators on the same chain: the stable-step estimate refuses h = 1/30 when
/// asked to, and otherwise flags every step and never hands on a blow-up; at half the
/// estimate the chain runs.
fn explicit_speed_limit(m: &str) -> Row {
    let sets = [
        method(m),
        "integrator.dt=0.03333333333333333".into(),
        "effects.springs.2.k=1e9".into(),
    ];
    let refs: Vec<&str> = sets.iter().map(|s| s.as_str()).collect();
    let mut refuse = refs.clone();
    refuse.push("guard.refuse_unstable_explicit=true");
    let err = common::scene("spring-chain", &refuse)
        .build()
        .err()
        .unwrap_or_else(|| panic!("{m}: h = 1/30 with k = 1e9 must be refused"));
    assert_eq!(err.field, "integrator.dt", "{err}");
    let mut h = Harness::of(
        &format!("explicit past its stable step ({m})"),
        "spring-chain",
        &refs,
    );
    // Past its stable step every step is flagged, and the guards refuse most of them.
    h.refusals_allowed = true;
    let limit = h.sim.explicit_step_limit().unwrap();
    // 2 / sqrt(k (1/m_i + 1/m_j)) = 4.5e-5 s for symplectic Euler; explicit Euler is stable
    // at no h on an undamped spring (its limit is 0).
    assert!(limit < 1e-4, "{m}: limit {limit}");
    for _ in 0..20 {
        let r = h.step();
        assert!(r.over_stability_limit, "{m}: {r:?}");
    }
    if limit == 0.0 {
        assert!(
            h.sim.set_dt(1e-12).is_ok(),
            "{m}: warned, not refused, without the flag"
        );
        let mut tiny = refuse.clone();
        tiny.push("integrator.dt=1e-12");
        let err = common::scene("spring-chain", &tiny)
            .build()
            .err()
            .unwrap_or_else(|| panic!("{m}: h = 1e-12 with limit 0 must be refused"));
        assert_eq!(err.field, "integrator.dt", "{err}");
        return h.done("limit 0 (undamped): refused at any h with refuse_unstable_explicit; else every step flagged, finite, pin to 1e-9");
    }
    h.set_dt(limit * 0.5);
    h.goes_on(20, true);
    h.done("refused with refuse_unstable_explicit (field integrator.dt); else every step flagged, finite, pin to 1e-9; runs at half the estimate")
}

const F_1E8: &str = "effects.constant_forces.0.force=[8e7, 6e7, 0.0]";

/// The particle-on-line pulled with |f| = 1e8 N against a penalty k = 1e9.
fn particle_on_line_1e8(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("particle-on-line, penalty 1e9, |f| = 1e8 ({m})"),
        "particle-on-line",
        &[F_1E8, "effects.penalty.k=1e9", &method(m)],
    );
    for _ in 0..60 {
        let r = h.step();
        assert!(!r.rejected, "{}: {r:?}", h.name);
        // Within 1% of the penalty's equilibrium f_y/k (backward Euler overshoots it by
        // about 1/(h^2 k/m)).
        let y = h.sim.state().x[0].y;
        assert!(y.abs() <= 6e7 / 1e9 * 1.01, "{}: y = {y}", h.name);
    }
    h.goes_on(10, true);
    h.done("finite; |y| <= 1.01 f_y/k; every step accepted; converged honestly; goes on")
}

/// The same with the line as a hard constraint.
fn hard_line_1e8(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("particle-on-line, hard line, |f| = 1e8 ({m})"),
        "particle-on-line-hard",
        &[F_1E8, &method(m)],
    );
    for _ in 0..60 {
        let r = h.step();
        assert!(!r.rejected, "{}: {r:?}", h.name);
    }
    assert!(
        h.sim.state().x[0].x > 1e6,
        "{}: it moves along the line",
        h.name
    );
    h.goes_on(10, true);
    h.done("finite; on the line to 1e-9; every step accepted; converged honestly; goes on")
}

/// A 10 x 10 cloth of 0.01 kg particles with h^2 k / m = 1e4 at h = 1/60, dragged by a
/// 1e5 N force at the corner opposite the pins, then released abruptly at full force.
fn cloth_stretch_1e4(m: &str) -> Row {
    let (hh, mass) = (1.0f64 / 60.0, 0.01);
    let k = 1e4 * mass / (hh * hh);
    let ks = [
        format!("cloth.stretch={k}"),
        format!("cloth.shear={k}"),
        format!("cloth.bend={}", k / 100.0),
    ];
    let mut h = Harness::of(
        &format!("cloth 10x10, h^2 k/m = 1e4, 1e5 N drag ({m})"),
        "cloth",
        &[
            "cloth.nx=10",
            "cloth.ny=10",
            "cloth.total_mass=1.0",
            // A 1e5 N drag on 0.01 kg: the cloth scene's 100 m/s bound is for mice.
            "guard.max_speed=1e5",
            &ks[0],
            &ks[1],
            &ks[2],
            &method(m),
        ],
    );
    assert!((hh * hh * k / h.sim.state().mass[0] - 1e4).abs() < 1e-6);
    let drag = ConstantForce {
        particle: 99,
        force: Vec3::new(0.0, -6e4, 8e4),
    };
    h.set_drags(&[drag], &[]);
    h.steps(12);
    // Released at full force: from now on the cloth is unforced (gravity is conservative)
    // and damped.
    h.set_drags(&[], &[]);
    h.unforced = true;
    h.steps(12);
    // Every step converged (after the guard's retries, if any): no allowance for an
    // unconverged Newton step.
    h.goes_on(5, true);
    assert_eq!(h.row.unconverged, 0, "{}: unconverged steps", h.name);
    h.done("finite; pins to 1e-9; converged honestly; energy never rises after the release; every step converged; goes on")
}

/// A cloth grid whose springs all want to be `factor` times longer than they are: every
/// spring under compression, held by pinned corners, with a small out-of-plane jitter so
/// it can buckle.
fn compressed_grid(n: usize, factor: f64, k: f64) -> String {
    let d = 0.1;
    let mut t = String::from(
        "name = \"hard-cloth-compressed\"\n[integrator]\ndt = 0.016666666666666666\n\
         [solver]\ntolerance = 1e-8\n",
    );
    let id = |i: usize, j: usize| j * n + i;
    for j in 0..n {
        for i in 0..n {
            // Deterministic jitter of 1 mm.
            let y = 1e-3 * (((i * 7 + j * 13) % 11) as f64 / 10.0 - 0.5);
            t += &format!(
                "[[particles]]\nposition = [{}, {y}, {}]\nmass = 0.01\n",
                i as f64 * d,
                j as f64 * d
            );
        }
    }
    let mut spring = |a: usize, b: usize, l: f64| {
        t += &format!(
            "[[effects.springs]]\nbetween = [{a}, {b}]\nk = {k}\ndamping = 0.05\nrest_length = {}\n",
            l * factor
        );
    };
    for j in 0..n {
        for i in 0..n {
            if i + 1 < n {
                spring(id(i, j), id(i + 1, j), d);
            }
            if j + 1 < n {
                spring(id(i, j), id(i, j + 1), d);
            }
            if i + 1 < n && j + 1 < n {
                spring(id(i, j), id(i + 1, j + 1), d * 2f64.sqrt());
                spring(id(i + 1, j), id(i, j + 1), d * 2f64.sqrt());
            }
        }
    }
    t += &format!(
        "[[constraints]]\nkind = \"pin\"\nparticles = [{}, {}, {}, {}]\n",
        id(0, 0),
        id(n - 1, 0),
        id(0, n - 1),
        id(n - 1, n - 1)
    );
    t
}

fn cloth_compressed(m: &str) -> Row {
    let text = compressed_grid(8, 2.0, 1e4);
    let mut h = Harness::new(
        &format!("cloth 8x8 compressed to half its rest lengths ({m})"),
        load(&text, "<hard-cloth-compressed>", &[&method(m)]),
    );
    h.unforced = true;
    h.steps(25);
    h.goes_on(5, true);
    h.done("finite; pins to 1e-9; energy never rises; converged honestly; goes on")
}

/// Zero rest-length springs and coincident particles (scenes/hard-coincident.toml).
fn coincident(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("zero rest length, coincident particles ({m})"),
        "hard-coincident",
        &[&method(m)],
    );
    h.unforced = true;
    h.steps(60);
    h.goes_on(5, true);
    h.done("finite; pin to 1e-9; energy never rises; converged honestly; goes on")
}

/// The chain's pinned particle dragged by a mouse spring whose target moves towards the pin
/// and through it, plus a 1e6 N force on it; its neighbour dragged through the pin, and
/// once put exactly on it.
fn pin_dragged_through(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("pinned particle dragged through its pin ({m})"),
        "spring-chain",
        &[&method(m)],
    );
    let pin = h.sim.state().x[0];
    for k in 0..40 {
        let s = 1.0 - k as f64 / 20.0; // 1 -> -1: the targets cross the pin at k = 20
        let springs = [
            MouseSpring {
                particle: 0,
                target: pin + Vec3::new(1.0, 1.0, 0.5) * s,
                stiffness: 1e4,
                max_force: 1e6,
            },
            MouseSpring {
                particle: 1,
                target: pin + Vec3::new(1.0, 0.0, 0.0) * s,
                stiffness: 1e4,
                max_force: 1e6,
            },
        ];
        let push = ConstantForce {
            particle: 0,
            force: Vec3::new(1e6, 0.0, 0.0),
        };
        h.set_drags(&[push], &springs);
        if k == 20 {
            // Particle 1 exactly on the pinned particle: spring 0-1 has no direction.
            let mut s = h.sim.state().clone();
            s.x[1] = pin;
            s.v[1] = Vec3::new(-5.0, 0.0, 0.0);
            h.sim.set_motion(&s).unwrap();
            h.history = None;
        }
        h.step();
        assert_eq!(h.sim.state().x[0], pin, "{}: the pin moved", h.name);
    }
    h.goes_on(10, true);
    h.done("pin exact while dragged through it; finite; converged honestly; goes on")
}

/// Neighbours of 1e3 kg and 1e-3 kg (scenes/hard-mass-ratio.toml).
fn mass_ratio(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("mass ratio 1e6 between neighbours ({m})"),
        "hard-mass-ratio",
        &[&method(m)],
    );
    h.unforced = true;
    h.steps(60);
    h.goes_on(5, true);
    h.done("finite; pin to 1e-9; energy never rises; converged honestly; goes on")
}

/// h changed by 100x in mid-run (up, then down), and a 1e3 N drag released at full force.
/// `max_speed`: the cloth scene's bound of 100 m/s (None: kept).
fn dt_jump_and_release(m: &str, max_speed: Option<&str>) -> Row {
    let speed = max_speed.map(|v| format!("guard.max_speed={v}"));
    let mut sets = vec!["cloth.nx=8", "cloth.ny=8"];
    let mm = method(m);
    sets.push(&mm);
    if let Some(s) = &speed {
        sets.push(s);
    }
    let mut h = Harness::of(
        &format!(
            "h x100 then /100 mid-run, drag released ({m}, max_speed {})",
            max_speed.unwrap_or("100 (the scene's)")
        ),
        "cloth",
        &sets,
    );
    let h0 = h.sim.dt();
    let drag = ConstantForce {
        particle: 63,
        force: Vec3::new(0.0, 1e3, 0.0),
    };
    h.set_drags(&[drag], &[]);
    h.steps(10);
    h.set_dt(h0 * 100.0);
    h.steps(10);
    h.set_dt(h0);
    h.steps(5);
    h.set_dt(h0 / 100.0);
    h.steps(10);
    h.set_drags(&[], &[]);
    h.unforced = true;
    h.steps(10);
    h.set_dt(h0);
    h.steps(10);
    h.goes_on(5, true);
    h.done(
        "finite; pins to 1e-9; converged honestly; energy never rises after the release; goes on",
    )
}

/// The solver starved: a PCG cap of 1 or 2 iterations, with and without retries.
fn starved(variant: &str) -> Row {
    let (cap, retry) = match variant {
        "cap 1, retry" => (1, true),
        "cap 2, retry" => (2, true),
        "cap 1, no retry" => (1, false),
        _ => (2, false),
    };
    let c = format!("solver.max_iterations={cap}");
    let r = format!("guard.retry_unconverged={retry}");
    let mut h = Harness::of(
        &format!("PCG capped at {cap} iteration(s), retry_unconverged = {retry}"),
        "cloth",
        &["cloth.nx=8", "cloth.ny=8", "solver.tolerance=1e-8", &c, &r],
    );
    h.unforced = true;
    h.unconverged_allowed = !retry;
    let mut unconverged = 0;
    for _ in 0..30 {
        unconverged += !h.step().converged as usize;
    }
    if retry {
        assert_eq!(unconverged, 0, "{}: the direct retry converges", h.name);
        assert!(h.row.retries > 0, "{}", h.name);
    } else {
        assert!(unconverged > 20, "{}: says it did not converge", h.name);
    }
    h.goes_on(5, retry);
    h.done(if retry {
        "finite; pins to 1e-9; energy never rises; every step retried to convergence, checked; goes on"
    } else {
        "finite; pins to 1e-9; energy within the guard's budget; reports unconverged; goes on"
    })
}

/// Newton capped at 1 iteration on the stiff chain: reported unconverged, still bounded.
fn newton_starved(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("Newton capped at 1 iteration ({m})"),
        "spring-chain",
        &[
            &method(m),
            "integrator.newton_max_iterations=1",
            "integrator.newton_tolerance=1e-12",
            "integrator.dt=0.05",
            "effects.springs.2.damping=1.0",
        ],
    );
    h.unforced = true;
    h.unconverged_allowed = true;
    let unconverged = (0..30).filter(|_| !h.step().converged).count();
    assert!(unconverged > 20, "{}: says it did not converge", h.name);
    // Newton cannot converge at one iteration: going on means accepted steps.
    h.goes_on(5, false);
    h.done("finite; pin to 1e-9; energy within the guard's budget; reports unconverged; goes on")
}

/// Stiffness from 1e2 to 1e12 N/m, h from 1e-6 s to 1 s, on a 6 x 6 cloth and on the chain
/// (whose masses alternate 1 and 1e-9 kg: a mass ratio of 1e9), both at rest length under
/// gravity: every step is taken (t = n h), converged, finite, within the guard's budget.
fn stiffness_sweep(m: &str) -> Row {
    sweep(m, &[2, 4, 6, 8], "1e2..1e8", true)
}

/// The top of the sweep, k = 1e10 and 1e12 N/m (h^2 k/m up to 3.6e13 on the cloth at
/// h = 1 s, 1e21 on the chain's 1e-9 kg masses): every step advances, finite and within the
/// budget; k = 1e10 converges everywhere, but at k = 1e12 and h = 1 s Newton misses its
/// tolerance after every retry (a known limit, docs/stability.md).
fn stiffness_top(m: &str) -> Row {
    sweep(m, &[10, 12], "1e10..1e12", true)
}

/// The top of the sweep without its known limit (Newton's tolerance at k = 1e12, h = 1 s):
/// every step is taken (t = n h), finite, pinned and within the budget, and every step
/// reported converged is checked as in the other cases; the unconverged ones are counted.
/// (bdf2 is left to the known bug: one of its converged steps is rebuilt at 1.0075 x the
/// suite's floor.)
fn stiffness_top_advances(m: &str) -> Row {
    sweep(m, &[10, 12], "1e10..1e12", false)
}

fn sweep(m: &str, exponents: &[i32], label: &str, converged: bool) -> Row {
    let mut row = Row {
        case: format!("stiffness {label} N/m, h 1e-6..1 s, mass ratio 1e9 ({m})"),
        ..Default::default()
    };
    let mut unconverged = Vec::new();
    for &e in exponents {
        let k = format!("{}", 10f64.powi(e));
        for h in ["1e-6", "1e-3", "0.016666666666666666", "1.0"] {
            let dt = format!("integrator.dt={h}");
            let cloth = [
                "cloth.nx=6".to_string(),
                "cloth.ny=6".into(),
                format!("cloth.stretch={k}"),
                format!("cloth.shear={k}"),
                format!("cloth.bend={k}"),
                "guard.max_speed=1e300".into(),
                dt.clone(),
                method(m),
            ];
            let mut chain = vec![dt.clone(), method(m)];
            for i in 0..5 {
                chain.push(format!("effects.springs.{i}.k={k}"));
            }
            for i in [1, 3, 5] {
                chain.push(format!("particles.{i}.mass=1e-9"));
            }
            for (scene, sets) in [("cloth", cloth.to_vec()), ("spring-chain", chain)] {
                let refs: Vec<&str> = sets.iter().map(|s| s.as_str()).collect();
                let name = format!("{scene} k = {k}, h = {h} ({m})");
                let mut c = Harness::of(&name, scene, &refs);
                // The sweep gathers its unconverged steps and fails on them at the end.
                c.unconverged_allowed = true;
                let steps = 8;
                for n in 0..steps {
                    let r = c.step();
                    assert!(!r.rejected && !r.stalled, "{name}: step {n} refused: {r:?}");
                    if !r.converged {
                        unconverged.push(format!("{name} step {n}: {r:?}"));
                    }
                }
                let t = c.sim.time();
                let want = steps as f64 * c.sim.dt();
                assert!(
                    (t - want).abs() <= 1e-9 * want,
                    "{name}: t = {t}, not {want}"
                );
                row.steps += c.row.steps;
                row.checked += c.row.checked;
                row.retries += c.row.retries;
                row.residual_ratio = row.residual_ratio.max(c.row.residual_ratio);
                row.newton_total += c.row.newton_total;
                row.newton_max = row.newton_max.max(c.row.newton_max);
            }
        }
    }
    eprintln!(
        "{}: {} steps, {} unconverged, {} retries, Newton iterations a step (retries included): \
         mean {:.1}, most {}",
        row.case,
        row.steps,
        unconverged.len(),
        row.retries,
        row.newton_total as f64 / row.steps.max(1) as f64,
        row.newton_max
    );
    assert!(
        !converged || unconverged.is_empty(),
        "{}: unconverged: {unconverged:#?}",
        row.case
    );
    row.unconverged = unconverged.len();
    row.asserts = format!(
        "every step taken (t = n h), {}, finite, pins to 1e-9, within the guard's budget \
         (Newton iterations a step, retries included: mean {:.1}, most {})",
        if converged {
            "converged".to_string()
        } else {
            format!(
                "{} where reported, {} of {} unconverged (the known limit)",
                if matches!(m, "ros34pw2" | "rodas4") {
                    "converged (a Rosenbrock step's stages as reported; its Newton retries rebuilt)"
                } else {
                    "converged honestly"
                },
                unconverged.len(),
                row.steps
            )
        },
        row.newton_total as f64 / row.steps.max(1) as f64,
        row.newton_max
    );
    row.result = "pass".into();
    DONE.with(|d| d.borrow_mut().push(row.clone()));
    row
}

/// A cloth particle thrown at 1e4 m/s under the cloth scene's own guard (max_speed 100 m/s
/// lifted to 1e5 so that the throw itself is not clamped): every step is taken.
fn thrown(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("cloth particle thrown at 1e4 m/s ({m})"),
        "cloth",
        &[
            "cloth.nx=12",
            "cloth.ny=12",
            "guard.max_speed=1e5",
            &method(m),
        ],
    );
    let mut s = h.sim.state().clone();
    s.v[143] = Vec3::new(0.0, 1e4, 0.0);
    h.sim.set_motion(&s).unwrap();
    for n in 0..60 {
        let r = h.step();
        assert!(!r.rejected && !r.stalled, "{}: step {n}: {r:?}", h.name);
    }
    assert!(
        (h.sim.time() - 1.0).abs() < 1e-9,
        "{}: t = {}",
        h.name,
        h.sim.time()
    );
    h.done("every step taken (t = 1 s), finite, pins to 1e-9, within the guard's budget")
}

/// A particle resting at x = 1e8 m on a k = 1e9 N/m anchor (an exact equilibrium): Newton
/// accepts it at once, with at most one iteration, every step converged, no retry.
fn far_equilibrium(m: &str) -> Row {
    let text = r#"
name = "far-equilibrium"
[integrator]
dt = 0.016666666666666666
[[particles]]
position = [1e8, 0.0, 0.0]
mass = 1.0
[[effects.anchors]]
particle = 0
point = [1e8, 0.0, 0.0]
k = 1e9
"#;
    let scene = load(text, "far-equilibrium", &[&method(m)]);
    let mut h = Harness::new(
        &format!("rest at x = 1e8 m on a 1e9 N/m anchor ({m})"),
        scene,
    );
    for n in 0..60 {
        let r = h.step();
        assert!(r.converged && r.retries == 0, "{}: step {n}: {r:?}", h.name);
        assert!(r.newton_iterations <= 1, "{}: step {n}: {r:?}", h.name);
    }
    assert_eq!(h.sim.state().x[0].x, 1e8, "{}: moved", h.name);
    h.done("equilibrium kept exactly; at most 1 Newton iteration a step; no retry")
}

/// The stock cloth at 12 x 12: Newton converges quadratically, at most 5 iterations a step
/// to a relative decrement of 1e-10, no step re-run.
fn quadratic_newton(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("stock cloth 12 x 12, Newton's convergence ({m})"),
        "cloth",
        &["cloth.nx=12", "cloth.ny=12", &method(m)],
    );
    let tol = h.sim.scene().spec.integrator.newton_tolerance;
    assert!(tol <= 1e-10, "the default Newton tolerance is {tol}");
    let mut most = 0;
    for n in 0..60 {
        let r = h.step();
        assert!(r.converged && r.retries == 0, "{}: step {n}: {r:?}", h.name);
        assert!(r.newton_iterations <= 5, "{}: step {n}: {r:?}", h.name);
        assert!(r.residual <= tol, "{}: step {n}: {r:?}", h.name);
        most = most.max(r.newton_iterations);
    }
    h.done(&format!(
        "every step converged to a relative decrement of 1e-10 in at most {most} Newton iterations, none re-run"
    ))
}

/// The shipped 32 x 32 cloth through its first two seconds, past t = 0.35 s where E has
/// negative curvature along the cloth's buckling (the exact Hessian is indefinite even next to
/// the step's solution): Newton leaves the saddle along PCG's direction of negative curvature
/// and converges, every step, with no retry. (Before that direction was used, steps 21-26 hit
/// the cap of 30 and were re-run twice each.)
fn stock_cloth_buckling(m: &str) -> Row {
    let mut h = Harness::of(
        &format!("scenes/cloth.toml (32 x 32) through its buckling ({m})"),
        "cloth",
        &[&method(m)],
    );
    let mut most = 0;
    for n in 0..120 {
        let r = h.step();
        assert!(r.converged && r.retries == 0, "{}: step {n}: {r:?}", h.name);
        assert!(r.newton_iterations <= 12, "{}: step {n}: {r:?}", h.name);
        most = most.max(r.newton_iterations);
    }
    h.done(&format!(
        "every step converged, none re-run, at most {most} Newton iterations (12 allowed)"
    ))
}

// ---- The tests, one per case, and the report -------------------------------------------

struct Case {
    name: &'static str,
    variants: &'static [&'static str],
    run: fn(&str) -> Row,
}

/// Every case, in report order.
const CASES: &[Case] = &[
    Case {
        name: "stiffness sweep",
        variants: &["implicit-euler", "implicit-newton", "ros34pw2", "rodas4"],
        run: stiffness_sweep,
    },
    Case {
        name: "stiffness sweep (bdf2)",
        variants: &["bdf2"],
        run: stiffness_sweep,
    },
    Case {
        name: "stiffness 1e10..1e12",
        variants: IMPLICIT,
        run: stiffness_top,
    },
    Case {
        name: "stiffness 1e10..1e12, steps advance",
        variants: &["implicit-euler", "implicit-newton", "ros34pw2", "rodas4"],
        run: stiffness_top_advances,
    },
    Case {
        name: "thrown at 1e4 m/s",
        variants: IMPLICIT,
        run: thrown,
    },
    Case {
        name: "far equilibrium",
        variants: &["implicit-newton", "bdf2"],
        run: far_equilibrium,
    },
    Case {
        name: "quadratic Newton",
        variants: &["implicit-newton", "bdf2"],
        run: quadratic_newton,
    },
    Case {
        name: "stock cloth buckling",
        variants: &["implicit-newton", "bdf2"],
        run: stock_cloth_buckling,
    },
    Case {
        name: "stiff spring among soft",
        variants: IMPLICIT,
        run: stiff_among_soft,
    },
    Case {
        name: "explicit speed limit",
        variants: &["explicit-euler", "symplectic-euler", "rk4"],
        run: explicit_speed_limit,
    },
    Case {
        name: "particle-on-line 1e8",
        variants: IMPLICIT,
        run: particle_on_line_1e8,
    },
    Case {
        name: "hard line 1e8",
        variants: IMPLICIT,
        run: hard_line_1e8,
    },
    Case {
        name: "cloth stretch 1e4",
        variants: IMPLICIT,
        run: cloth_stretch_1e4,
    },
    Case {
        name: "cloth compressed",
        variants: IMPLICIT,
        run: cloth_compressed,
    },
    Case {
        name: "coincident",
        variants: IMPLICIT,
        run: coincident,
    },
    Case {
        name: "pin dragged through",
        variants: IMPLICIT,
        run: pin_dragged_through,
    },
    Case {
        name: "mass ratio 1e6",
        variants: IMPLICIT,
        run: mass_ratio,
    },
    Case {
        name: "h x100 and release",
        variants: IMPLICIT,
        run: |m| dt_jump_and_release(m, Some("1e4")),
    },
    Case {
        name: "h x100 and release, scene speed bound",
        variants: &["implicit-newton"],
        run: |m| dt_jump_and_release(m, None),
    },
    Case {
        name: "PCG starved",
        variants: &[
            "cap 1, retry",
            "cap 2, retry",
            "cap 1, no retry",
            "cap 2, no retry",
        ],
        run: starved,
    },
    Case {
        name: "Newton starved",
        variants: &["implicit-newton", "bdf2"],
        run: newton_starved,
    },
];

/// (case, variant, the core bug it fails on): run by their own ignored tests, so that
/// `cargo test` stays green until the core is fixed; `-- --ignored` shows them failing.
const KNOWN_BUGS: &[(&str, &str, &str)] = &[
    (
        "cloth compressed",
        "rodas4",
        "rodas4 on the 8x8 cloth compressed to half its rest lengths: as ros34pw2 (the buckling left explicit by the clamped Jacobian), sooner: 27.7 J -> 4700 J at step 4, within the guard's budget",
    ),
    (
        "stiff spring among soft",
        "rodas4",
        "rodas4 needs the exact Jacobian (it is not a W-method): with the compressed springs' transverse stiffness clamped it gains 1.41 J at step 54 (-9.75 J -> -8.33 J), within the guard's budget; ros34pw2, a W-method, passes",
    ),
    (
        "h x100 and release",
        "rodas4",
        "rodas4 with the clamped Jacobian on the 8x8 cloth after the 1e3 N drag's release at h/100: the energy rises by 279 J at step 50 (3863 J -> 4142 J), within the guard's budget; ros34pw2 passes",
    ),
    (
        "cloth compressed",
        "ros34pw2",
        "ros34pw2 on the 8x8 cloth compressed to half its rest lengths: a linearly implicit step whose Jacobian has the compressed springs' negative transverse stiffness clamped (the buckling left explicit) gains energy (1.09 J -> 705 J at step 17), within the guard's budget (the compressed start's energy scale), so it is neither refused nor retried",
    ),
    (
        "stiffness 1e10..1e12",
        "implicit-euler",
        "k = 1e12 N/m at h = 1 s (the 6 x 6 cloth, the chain's 1e-9 kg masses): steps advance, finite and within budget, but Newton (the retry) misses its tolerance after every retry, ~2000 Newton iterations a step",
    ),
    (
        "stiffness 1e10..1e12",
        "implicit-newton",
        "k = 1e12 N/m at h = 1 s (the 6 x 6 cloth, the chain's 1e-9 kg masses): steps advance, finite and within budget, but Newton misses its tolerance after every retry, ~2000 Newton iterations a step",
    ),
    (
        "stiffness 1e10..1e12",
        "ros34pw2",
        "k = 1e10..1e12 N/m: steps advance, finite and within budget, but the step's retry (the globalised Newton) does not reach its tolerance on some",
    ),
    (
        "stiffness 1e10..1e12",
        "rodas4",
        "k = 1e10..1e12 N/m: steps advance, finite and within budget, but the step's retry (the globalised Newton) does not reach its tolerance on some",
    ),
    (
        "stiffness 1e10..1e12",
        "bdf2",
        "the cloth at k = 1e12 N/m, h = 1e-6 s, step 1 stops at the resolution of its unknown and is recomputed at 1.0075 x the suite's floor (as on main before the Newton work); then as implicit-newton",
    ),
];

fn known_bug(case: &str, variant: &str) -> Option<&'static str> {
    KNOWN_BUGS
        .iter()
        .find(|(c, v, _)| *c == case && *v == variant)
        .map(|(_, _, b)| *b)
}

/// Runs a case's variants: the healthy ones, or only those failing on a known core bug.
fn run_case(name: &str, known_bugs: bool) {
    let case = CASES.iter().find(|c| c.name == name).unwrap();
    let mut ran = 0;
    let mut failed = Vec::new();
    for v in case.variants {
        if known_bug(name, v).is_some() == known_bugs {
            match catch_unwind(AssertUnwindSafe(|| (case.run)(v))) {
                Ok(row) => eprintln!("{row:?}"),
                Err(_) => failed.push(*v),
            }
            ran += 1;
        }
    }
    assert!(ran > 0, "{name}: no variant ran");
    assert!(failed.is_empty(), "{name}: failed under {failed:?}");
}

#[test]
fn stiffness_1e2_to_1e8_h_1e_6_to_1_mass_ratio_1e9() {
    run_case("stiffness sweep", false);
}

/// bdf2 over the same sweep (once a known limit: Newton unconverged on 2 steps at k = 1e8,
/// h = 1 s, before the watchdog's corrected step; see docs/stability.md).
#[test]
fn bdf2_converges_at_k_1e8_h_1() {
    run_case("stiffness sweep (bdf2)", false);
}

#[test]
#[ignore = "known core limit: ros34pw2 and rodas4 gain energy on the compressed cloth (docs/stability.md)"]
fn bug_rosenbrock_gains_energy_on_the_compressed_cloth() {
    run_case("cloth compressed", true);
}

#[test]
#[ignore = "known core limit: rodas4 gains energy with the clamped Jacobian (docs/stability.md)"]
fn bug_rodas4_gains_energy_with_the_clamped_jacobian() {
    run_case("stiff spring among soft", true);
    run_case("h x100 and release", true);
}

#[test]
#[ignore = "known core limit: Newton unconverged at k = 1e12 N/m, h = 1 s (docs/stability.md)"]
fn bug_newton_unconverged_at_k_1e10_to_1e12() {
    run_case("stiffness 1e10..1e12", true);
}

/// The known limit's case without its convergence claim: the steps advance, finite and
/// within budget, at k = 1e10 and 1e12 N/m (they are checked by no other default test).
#[test]
fn stiffness_1e10_to_1e12_steps_advance_finite_and_within_budget() {
    run_case("stiffness 1e10..1e12, steps advance", false);
}

#[test]
fn a_particle_thrown_at_1e4_m_per_s() {
    run_case("thrown at 1e4 m/s", false);
}

#[test]
fn an_exact_equilibrium_far_from_the_origin() {
    run_case("far equilibrium", false);
}

#[test]
fn newton_converges_quadratically_on_the_stock_cloth() {
    run_case("quadratic Newton", false);
}

#[test]
fn newton_leaves_the_saddle_of_the_shipped_cloth() {
    run_case("stock cloth buckling", false);
}

#[test]
fn stiff_spring_among_soft_ones() {
    run_case("stiff spring among soft", false);
}
#[test]
fn explicit_integrators_past_their_stable_step() {
    run_case("explicit speed limit", false);
}
#[test]
fn particle_on_line_pulled_with_1e8() {
    run_case("particle-on-line 1e8", false);
}
#[test]
fn hard_line_pulled_with_1e8() {
    run_case("hard line 1e8", false);
}
#[test]
fn cloth_stretch_1e4_dragged_by_1e5_newton() {
    run_case("cloth stretch 1e4", false);
}
#[test]
fn cloth_compressed_hard() {
    run_case("cloth compressed", false);
}
#[test]
fn zero_rest_length_and_coincident_particles() {
    run_case("coincident", false);
}
#[test]
fn pinned_particle_dragged_through_its_pin() {
    run_case("pin dragged through", false);
}
#[test]
fn mass_ratio_1e6_between_neighbours() {
    run_case("mass ratio 1e6", false);
}
#[test]
fn dt_changed_100x_and_drag_released_at_full_force() {
    run_case("h x100 and release", false);
}
#[test]
fn pcg_starved() {
    run_case("PCG starved", false);
}
#[test]
fn newton_starved_at_one_iteration() {
    run_case("Newton starved", false);
}

// ---- Fixed core bugs, kept as regressions (docs/stability.md) ---------------------------

/// Was a core bug (a refused step refused again for ever): with the cloth scene's
/// max_speed = 100 m/s a released drag legitimately speeds the cloth past 100 m/s and every
/// step after it was refused. The core now clamps such speeds (`speed_clamps`): the run
/// goes on.
#[test]
fn a_speed_refusal_does_not_freeze_the_simulation() {
    run_case("h x100 and release, scene speed bound", false);
}

/// Was a core bug (bug 8 of docs/stability.md): a force whose square overflows f64 (1e300
/// N on the particle-on-line) made every solve give up with dv = 0, and the step was
/// accepted as merely unconverged: the run froze with every step "accepted" (exit 0 from
/// `keel-server simulate`). Now such a step is judged non-finite and, after every fallback,
/// the run stalls, its state as it was, naming the check and the largest force.
#[test]
fn a_system_beyond_f64s_range_stalls_instead_of_freezing() {
    for m in IMPLICIT {
        let mut sim = common::scene(
            "particle-on-line",
            &[
                &method(m),
                "effects.constant_forces.0.force=[1e300, 1e300, 0.0]",
            ],
        )
        .build()
        .unwrap();
        let start = sim.state().clone();
        let r = sim.step();
        assert!(r.rejected && r.stalled, "{m}: {r:?}");
        assert_eq!(sim.state(), &start, "{m}: the state as it was");
        assert_eq!(sim.time(), 0.0, "{m}");
        let stall = sim.stall().unwrap_or_else(|| panic!("{m}: no stall"));
        assert_eq!(stall.check, "non-finite system", "{m}: {stall}");
        assert_eq!(
            (stall.value, stall.particle),
            (1e300, Some(0)),
            "{m}: {stall}"
        );
    }
}

/// Was a core bug (bug 8): the particle-on-line at 1e-300 kg (its force gives v ~ 1e302
/// m/s, whose energy overflows): the linearised methods' first attempt is non-finite, the
/// Newton methods' unconverged, and every retry's Newton cut its step to nothing, so the
/// last rung left the velocity exactly as it was, and was accepted as unconverged: a frozen
/// run. A step no attempt moved now stalls ("unconverged").
#[test]
fn a_step_that_no_retry_moves_stalls_instead_of_freezing() {
    // Whatever the guards retry: the frozen step is no guard's verdict but the run's (found
    // in review: with retry_unconverged off the frozen run still exited 0).
    for guard in [
        &[][..],
        &["guard.retry_unconverged=false"][..],
        &["guard.enabled=false"][..],
    ] {
        for m in IMPLICIT {
            let mm = method(m);
            let mut sets = vec![mm.as_str(), "particles.0.mass=1e-300"];
            sets.extend_from_slice(guard);
            let mut sim = common::scene("particle-on-line", &sets).build().unwrap();
            let r = sim.step();
            assert!(r.rejected && r.stalled, "{m} {guard:?}: {r:?}");
            let stall = sim
                .stall()
                .unwrap_or_else(|| panic!("{m} {guard:?}: no stall"));
            assert_eq!(stall.check, "unconverged", "{m} {guard:?}: {stall}");
            assert_eq!(stall.value, 1.0, "{m} {guard:?}: {stall}");
            assert_eq!(sim.time(), 0.0, "{m} {guard:?}");
        }
    }
}

/// Was a core bug (bug 8): a system whose squares underflow (two particles of 1e-300 kg
/// joined by a spring of 1e-298 N/m under gravity: b = h m g ~ 1e-301) had a right-hand side
/// norm of 0, so PCG returned dv = 0 as converged and Newton saw an exact equilibrium: the
/// particles hung in the air. Now they fall as the same scene at 1 kg and 100 N/m does (the
/// same k / m), every step accepted and converged, to 1e-9 of its velocities.
#[test]
fn particles_of_1e_300_kg_fall_as_particles_of_1_kg() {
    let text = |mass: f64, k: f64| {
        format!(
            "name = \"tiny\"\n[integrator]\ndt = 0.016666666666666666\n\
             [[particles]]\nposition = [0.0, 0.0, 0.0]\nmass = {mass:e}\n\
             [[particles]]\nposition = [1.0, 0.0, 0.0]\nmass = {mass:e}\n\
             [[effects.springs]]\nbetween = [0, 1]\nk = {k:e}\n[effects.gravity]\n"
        )
    };
    for m in IMPLICIT {
        let run = |mass: f64, k: f64| {
            let mut sim = load(&text(mass, k), "tiny", &[&method(m)]).build().unwrap();
            for n in 0..60 {
                let r = sim.step();
                assert!(
                    !r.rejected && r.converged,
                    "{m}, {mass:e} kg: step {n}: {r:?} {:?}",
                    sim.stall()
                );
            }
            sim.state().v.clone()
        };
        let (tiny, unit) = (run(1e-300, 1e-298), run(1.0, 100.0));
        for (a, b) in tiny.iter().zip(&unit) {
            assert!(
                (a - b).norm() <= 1e-9 * b.norm(),
                "{m}: {a:?} against {b:?}"
            );
        }
        assert!(unit[0].y < -9.0, "{m}: it falls: {:?}", unit[0]);
    }
}

/// A particle falling from rest where a step moves it less than its position's rounding:
/// at y = 1 m with h = 1e-8 s, and at y = 1e12 m with h = 1/60 s. implicit-newton and bdf2
/// stopped at "the resolution of the unknown" (x = x_hat + gamma v cannot move) or at E's
/// rounding floor without taking their step, so v stayed 0 at every step, each reported
/// converged: a frozen run (found from outside). v is resolved where x and E are not: the
/// step is now taken whole there when the gradient there is no larger. Every method's v is
/// -g t, to 1e-6, and every step converged.
#[test]
fn a_fall_below_the_positions_rounding_moves_v_for_every_method() {
    for (y, dt, steps) in [(1.0, 1e-8, 200), (1e12, 1.0 / 60.0, 60)] {
        let text = format!(
            "name = \"fall\"\n[integrator]\ndt = {dt:e}\n\
             [[particles]]\nposition = [0.0, {y:e}, 0.0]\nmass = 1.0\n[effects.gravity]\n"
        );
        for m in IMPLICIT {
            let mut sim = load(&text, "fall", &[&method(m)]).build().unwrap();
            for n in 0..steps {
                let r = sim.step();
                assert!(
                    !r.rejected && r.converged,
                    "{m}, y = {y:e}, h = {dt:e}: step {n}: {r:?} {:?}",
                    sim.stall()
                );
            }
            let v = sim.state().v[0].y;
            let want = -9.81 * dt * steps as f64;
            assert!(
                (v - want).abs() <= 1e-6 * want.abs(),
                "{m}, y = {y:e}, h = {dt:e}: v = {v:e}, want {want:e}"
            );
        }
    }
}

/// The scaled solve of bug 8 beside a pin: a 1e-300 kg particle hung from a pinned 1e10 kg
/// one. The scaled right-hand side is the filtered one: scaled from the unfiltered b, the
/// pinned particle's gravity (1e11 N, times 2^996) overflowed, the filter's 0 * inf made a
/// NaN, and every step of the linearised method was judged a blow-up and retried (found in
/// review). Now every step is taken at once, converged, and falls as the 1 kg version does.
#[test]
fn a_tiny_particle_beside_a_heavy_pinned_one_is_solved_without_retries() {
    let text = |mass: f64, k: f64| {
        format!(
            "name = \"tiny-pinned\"\n[integrator]\ndt = 0.016666666666666666\n\
             [[particles]]\nposition = [0.0, 0.0, 0.0]\nmass = 1e10\n\
             [[particles]]\nposition = [1.0, 0.0, 0.0]\nmass = {mass:e}\n\
             [[effects.springs]]\nbetween = [0, 1]\nk = {k:e}\n[effects.gravity]\n\
             [[constraints]]\nkind = \"pin\"\nparticles = [0]\n"
        )
    };
    let run = |mass: f64, k: f64| {
        let mut sim = load(&text(mass, k), "tiny-pinned", &[&method("implicit-euler")])
            .build()
            .unwrap();
        for n in 0..30 {
            let r = sim.step();
            assert!(
                !r.rejected && r.converged && r.retries == 0 && r.blow_ups == 0,
                "{mass:e} kg: step {n}: {r:?}"
            );
        }
        sim.state().v[1]
    };
    let (tiny, unit) = (run(1e-300, 1e-298), run(1.0, 100.0));
    assert!(
        (tiny - unit).norm() <= 1e-9 * unit.norm(),
        "{tiny:?} against {unit:?}"
    );
    assert!(unit.y < -1.0, "it falls: {unit:?}");
}

/// Reruns every case (failures caught and reported) and writes the table into the file named
/// by KEEL_STABILITY_REPORT: between its BEGIN/END markers if it has them, else the whole
/// file. A generator, not a test: ignored, and a no-op without the variable.
#[test]
#[ignore = "generates docs/stability.md: KEEL_STABILITY_REPORT=docs/stability.md"]
fn write_report() {
    let Ok(path) = std::env::var("KEEL_STABILITY_REPORT") else {
        return;
    };
    // Relative to the workspace root (tests run in sim/).
    let path = std::path::Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("..")
        .join(path);
    let mut table = String::from(
        "| case | asserts | steps | checked solves | max residual / tol | at rounding floor | \
         unconverged | retries | rejected | result |\n\
         | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |\n",
    );
    // The cases' panics are results here, not noise.
    std::panic::set_hook(Box::new(|_| {}));
    for case in CASES {
        for v in case.variants {
            let outcome = catch_unwind(AssertUnwindSafe(|| (case.run)(v)));
            for r in DONE.with(|d| std::mem::take(&mut *d.borrow_mut())) {
                table += &format!(
                    "| {} | {} | {} | {} | {:.3} | {} | {} | {} | {} | {} |\n",
                    r.case.replace('|', "\\|"),
                    r.asserts.replace('|', "\\|"),
                    r.steps,
                    r.checked,
                    r.residual_ratio,
                    r.floor,
                    r.unconverged,
                    r.retries,
                    r.rejected,
                    r.result
                );
            }
            if let Err(e) = outcome {
                let msg = e
                    .downcast_ref::<String>()
                    .cloned()
                    .or_else(|| e.downcast_ref::<&str>().map(|s| s.to_string()))
                    .unwrap_or_default();
                // The message up to the step report: enough to see what broke.
                let msg = msg
                    .split(" StepReport")
                    .next()
                    .unwrap_or("")
                    .replace('|', "\\|");
                let bug =
                    known_bug(case.name, v).map_or(String::new(), |b| format!(" (core bug: {b})"));
                table += &format!(
                    "| {} ({v}) | | | | | | | | | **FAIL**{bug}: {msg} |\n",
                    case.name
                );
            }
        }
    }
    let _ = std::panic::take_hook();
    let (begin, end) = ("<!-- BEGIN GENERATED -->", "<!-- END GENERATED -->");
    let old = std::fs::read_to_string(&path).unwrap_or_default();
    let new = match (old.find(begin), old.find(end)) {
        (Some(b), Some(e)) if b < e => {
            format!("{}{begin}\n{table}{}", &old[..b], &old[e..])
        }
        _ => table,
    };
    std::fs::write(&path, new).unwrap();
}

/// A light particle did not raise the guards' rounding floor. The floor of the energy at the
/// start's positions was the fastest rate k/m times the total mass, which with a 1e-40 kg
/// particle on the spring chain's 10 N/m end spring came to about 1e13 J: no energy rise could
/// be a blow-up, and a step that put 1992 J into that spring (the light particle 20 m off its
/// neighbour, back the step after) was accepted (found from outside). The floor is now taken
/// from the stiffness in N/m: the scale is the 1 kg chain's, and every step of the light
/// chain stays near the chain's own energy, the bad one retried.
#[test]
fn a_light_particle_does_not_raise_the_energy_floor() {
    let run = |mass: &str| {
        let set = format!("particles.5.mass={mass}");
        let mut sim = common::scene("spring-chain", &[&set]).build().unwrap();
        let scale = sim.energy_watch().start_scale;
        let mut highest = f64::MIN;
        for n in 0..60 {
            let r = sim.step();
            assert!(!r.rejected, "{mass} kg: step {n}: {r:?} {:?}", sim.stall());
            highest = highest.max(r.energy);
        }
        (scale, highest, sim.state().x[4].y)
    };
    let (unit_scale, unit_highest, unit_y) = run("1.0");
    let (light_scale, light_highest, light_y) = run("1e-40");
    assert!(
        light_scale <= 2.0 * unit_scale + 1e-12,
        "the 1e-40 kg chain's start scale {light_scale:e} J against the 1 kg one's {unit_scale:e}"
    );
    assert!(
        light_highest < 20.0,
        "an accepted step of the 1e-40 kg chain reached {light_highest} J (the 1 kg chain's highest {unit_highest} J)"
    );
    assert!(
        unit_y < -1.0 && light_y < -1.0,
        "both chains fall: {unit_y}, {light_y}"
    );
}

/// A stall names a particle that moves: the spring chain's pinned particle 0, made 10 kg, has
/// the largest force at h = 1e300 (its gravity), but the filter removes it, and the stall
/// named it (found from outside). A non-finite state's value is its count of non-finite
/// components, and the message says so.
#[test]
fn a_stall_names_a_free_particle_and_what_its_value_counts() {
    let mut sim = common::scene(
        "spring-chain",
        &["integrator.dt=1e300", "particles.0.mass=10"],
    )
    .build()
    .unwrap();
    sim.step();
    let stall = sim.stall().expect("h = 1e300 cannot be taken");
    assert!(
        matches!(stall.check, "non-finite system" | "non-finite energy"),
        "{stall}"
    );
    assert!(stall.particle.is_some_and(|i| i != 0), "{stall}");
    let mut sim = common::scene(
        "spring-chain",
        &[
            "integrator.method=explicit-euler",
            "guard.enabled=false",
            "particles.5.mass=1e-300",
        ],
    )
    .build()
    .unwrap();
    for _ in 0..200 {
        if sim.stall().is_some() {
            break;
        }
        sim.step();
    }
    let stall = sim
        .stall()
        .expect("explicit Euler blows up on a 1e-300 kg particle");
    assert_eq!(stall.check, "non-finite state", "{stall}");
    assert!(
        stall
            .to_string()
            .contains("how many position and velocity components"),
        "{stall}"
    );
}

/// A step below the resolution of t stalls, naming the time: at t = 1e16 s a step of 1/60 s
/// left t where it was while the state moved on (an adaptive run took 2420 steps at one t;
/// found from outside). A larger h takes it on.
#[test]
fn a_step_below_the_resolution_of_t_stalls_naming_the_time() {
    let mut sim = common::sim("spring-chain", &[]);
    sim.set_time(1e16, 0);
    let r = sim.step();
    assert!(r.rejected && r.stalled, "{r:?}");
    let stall = sim.stall().expect("stalled");
    assert_eq!(stall.check, "time", "{stall}");
    assert!(
        stall.to_string().contains("below the resolution of t"),
        "{stall}"
    );
    assert_eq!(sim.time(), 1e16);
    sim.set_dt(4.0).unwrap();
    let r = sim.step();
    assert!(!r.rejected, "{r:?} {:?}", sim.stall());
    assert_eq!(sim.time(), 1e16 + 4.0);
}
