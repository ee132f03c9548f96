//! A running simulation: the scene's state, effects, constraints, matrix, solver and
//! integrator, stepped by [`Simulation::step`] with no allocation.
//!
//! A fixed-h step the guards refuse goes down the retry ladder ([`Simulation::step`]). An
//! adaptive step (`step_adaptive`, `tick_budgeted`) does not: a refused attempt is retaken
//! with a smaller h like one above the tolerance (the refusals of the Rosenbrock methods on
//! the cloth, a buckling that a smaller h removes, cost ~13 implicit-newton solves a step
//! on the ladder; docs/performance.md). The limit cases, where the ladder still runs: h at
//! the controller's floor, `adapt::MAX_REFUSALS` refusals in one step, and an attempt whose
//! h a budgeted tick forces. So a step never loops: each rejection cuts h, the refusals
//! are bounded per step, and a step that fails the ladder stalls the run as a fixed-h one
//! does (`adaptive_attempt`; tests in sim/tests/rosenbrock.rs).

use super::adapt::{Controller, MAX_REFUSALS};
use super::clock::Clock;
use super::constraints::Constraints;
use super::effects::{ConstantForce, Effect, EffectSet, MouseSpring, Rates};
use super::guard::{judge, EnergyWatch, GuardSpec, Stall, StepStart, Verdict};
use super::integrate::{Estimate, Integrator, IntegratorKind, Model, NewtonSettings, Tolerances};
use super::matrix::BlockMatrix;
use super::scene::{Blueprint, Scene, SceneError, SolverKind};
use super::solve::{Cholesky, LinearSolver, Multigrid, Pcg, Preconditioner};
use super::{State, StepReport, Vec3};

/// Capacity reserved for run-time drags, so adding one never allocates in the tick.
pub const MAX_DRAGS: usize = 64;

/// Above this many particles, the guards' ladder skips its direct rung after a Newton that
/// solved every linear system it met ([`StepReport::solve_stopped_short`] false) and still
/// failed: the direct solver's Newton would take about the same iterations, at a factor each,
/// and a large system's factors take seconds. A 62 500-particle cloth's first drag (0.5 N on
/// a 1.6e-5 kg particle, a linearised step that blew up) spent most of a tick of tens of
/// seconds there, 30 factors of an unconverged Newton, while the server answered no client
/// (found from outside; the test below counts the rungs at 100 x 100). On small systems the
/// rung stays: a factor
/// costs milliseconds, and the exact solves catch what PCG's relative residual misses on
/// an ill-conditioned system (k = 1e6..1e12 N/m at h = 1 s in sim/tests/stability.rs, where
/// the substeps' PCG reported converged at 1e5 times the tolerance).
pub const DIRECT_RETRY_SKIP_ABOVE: usize = 4096;

pub struct Simulation {
    /// The scene the simulation was built from, typed (no TOML): what a `set` in mid-run
    /// starts from, and what the topology and the name are read from.
    scene: Scene,
    initial: State,
    state: State,
    /// The state before the current step: what a refused step falls back to.
    last_good: State,
    effects: EffectSet,
    constraints: Constraints,
    matrix: BlockMatrix,
    solver: LinearSolver,
    integrator: Integrator,
    dt: f64,
    substeps: u32,
    time: f64,
    steps: u64,
    rates: Rates,
    warm_start: bool,
    guard: GuardSpec,
    watch: EnergyWatch,
    /// The direct solver a failing PCG step is retried with, built on first need, and its
    /// tolerance (the scene's solver tolerance).
    fallback: Option<LinearSolver>,
    fallback_tolerance: f64,
    /// Set when a step failed every fallback: the run cannot advance until the scene changes
    /// (a drag, a value, the integrator, h, a reset or the motion); cleared by those changes.
    stall: Option<Stall>,
    /// The positions the energy watch started at (for the work of the linear potentials).
    watch_origin: Vec<Vec3>,
    /// Scratch for the drags of [`Simulation::set_drags`], to see whether they changed.
    spare_forces: Vec<ConstantForce>,
    spare_springs: Vec<MouseSpring>,
    /// Per particle, mass over its number of pair couplings (see [`Model::inertia_share`]).
    inertia_share: Vec<f64>,
    /// The energy the current step started from (the guards' per-step check).
    step_start: StepStart,
    /// The energy of the current state when known (the last step's), so that the next step
    /// does not evaluate it again; cleared when the state or the drags change from outside.
    known_energy: Option<f64>,
}

impl Simulation {
    /// Builds the simulation a [`Blueprint`] describes, or a [`Scene`] (compiled into its
    /// blueprint first, [`Scene::blueprint`]).
    pub fn new<B>(blueprint: B) -> Result<Self, SceneError>
    where
        B: TryInto<Blueprint>,
        SceneError: From<B::Error>,
    {
        let Blueprint {
            source: scene,
            mut state,
            effects,
            constraints,
            integrator: stepping,
            solver: solver_spec,
            preconditioner,
            grid,
            guard,
        } = blueprint.try_into()?;
        let scene_error = |field: &str, message: String| SceneError {
            origin: scene.origin.clone(),
            field: field.into(),
            message,
        };
        let constraints = Constraints::new(state.len(), &constraints);
        // Initial velocities obey the constraints.
        constraints.filter(&mut state.v);
        let mut effects = EffectSet::new(effects);
        effects.drag_forces.forces.reserve(MAX_DRAGS);
        effects.drag_springs.springs.reserve(MAX_DRAGS);
        let mut matrix = BlockMatrix::try_from_couplings(state.len(), &effects.couplings())
            .map_err(|m| scene_error("particles", m))?;
        effects.bind(&mut matrix);
        let (tol, cap) = (solver_spec.tolerance, solver_spec.max_iterations);
        let mut solver = match (solver_spec.kind, preconditioner) {
            (SolverKind::Pcg, Preconditioner::Multigrid) => {
                let grid = grid.ok_or_else(|| {
                    scene_error(
                        "solver.preconditioner",
                        "multigrid needs a [cloth] grid".into(),
                    )
                })?;
                // A grid too small to coarsen is solved as well by block-Jacobi.
                let mg = Multigrid::new(&matrix, grid, &state.mass)
                    .map_err(|m| scene_error("solver.preconditioner", m))?;
                LinearSolver::Pcg(
                    match mg {
                        Some(mg) => Pcg::try_with_multigrid(state.len(), tol, cap, mg),
                        None => Pcg::try_new(state.len(), tol, cap, Preconditioner::BlockJacobi),
                    }
                    .map_err(|m| scene_error("solver", m))?,
                )
            }
            (SolverKind::Pcg, pc) => LinearSolver::Pcg(
                Pcg::try_new(state.len(), tol, cap, pc).map_err(|m| scene_error("solver", m))?,
            ),
            (SolverKind::Cholesky, _) => LinearSolver::Cholesky(Box::new(
                Cholesky::new(&matrix, tol).map_err(|m| scene_error("solver.kind", m))?,
            )),
        };
        if let LinearSolver::Pcg(p) = &mut solver {
            p.reuse_coarse_levels(solver_spec.coarse_reuse);
        }
        if let (LinearSolver::Pcg(p), 2) = (&mut solver, solver_spec.threads) {
            p.use_second_thread().map_err(|e| {
                scene_error(
                    "solver.threads",
                    format!("cannot start a second thread: {e}"),
                )
            })?;
        }
        let mut integrator = Integrator::new(
            stepping.method,
            NewtonSettings {
                tolerance: stepping.newton_tolerance,
                max_iterations: stepping.newton_max_iterations,
            },
            &state,
        )
        .map_err(|m| scene_error("particles", m))?;
        integrator.tolerances = Tolerances {
            atol: stepping.atol,
            rtol: stepping.rtol,
        };
        integrator.estimate = stepping.estimate;
        let rates = effects.rates(&state);
        let watch = start_watch(&effects, &state, rates);
        let limit = integrator.kind.stable_step(rates.stiffness, rates.damping);
        let dt = stepping.dt;
        if let Some(limit) = limit.filter(|&l| guard.refuse_unstable_explicit && dt > l) {
            return Err(SceneError {
                origin: scene.origin.clone(),
                field: "integrator.dt".into(),
                message: format!(
                    "h = {dt} exceeds the estimated stable step {limit:.3e} of {} on this scene \
                     (guard.refuse_unstable_explicit is set)",
                    integrator.kind.name()
                ),
            });
        }
        let copy = |what: &str| {
            state
                .try_clone(what)
                .map_err(|m| scene_error("particles", m))
        };
        let (initial, last_good) = (copy("the initial state")?, copy("the last good state")?);
        let watch_origin = super::state::try_copy(&state.x, "the energy watch's positions")
            .map_err(|m| scene_error("particles", m))?;
        Ok(Simulation {
            guard,
            watch,
            fallback: None,
            stall: None,
            watch_origin,
            spare_forces: Vec::with_capacity(MAX_DRAGS),
            spare_springs: Vec::with_capacity(MAX_DRAGS),
            inertia_share: inertia_shares(&state, &effects.couplings()),
            step_start: StepStart::default(),
            known_energy: None,
            dt,
            substeps: stepping.substeps,
            warm_start: solver_spec.warm_start,
            fallback_tolerance: solver_spec.tolerance,
            initial,
            last_good,
            state,
            effects,
            constraints,
            matrix,
            solver,
            integrator,
            time: 0.0,
            steps: 0,
            rates,
            scene,
        })
    }

    /// One step of h, judged by the guards (see [`super::guard`]): a bad step is retried
    /// (implicit-euler, ros34pw2, rodas4: with the globalised Newton; PCG: with the direct
    /// solver; then with growing substeps: `retry_ladder`); a step that still blows up is
    /// refused, the last good state kept, and the simulation stalls ([`Simulation::stall`])
    /// until the scene changes: while
    /// stalled, a step does nothing and reports `stalled`. A step that is only unconverged
    /// after the retries is kept (it is finite and energy-bounded) and reported as not
    /// converged, unless it did not move the velocities at all (then it stalls: a frozen
    /// run, docs/stability.md bug 8); so does a step whose solve met a system f64 cannot
    /// hold (`StepReport::non_finite_solve`), after its retries.
    pub fn step(&mut self) -> StepReport {
        self.step_guarded(false).0
    }

    /// [`Simulation::step`], or with `refuse` (the adaptive steps): a first attempt the guards
    /// would send down the retry ladder for a blow-up, a non-finite value or an unconverged
    /// solve is not retried: the state, energy and integrator are back at the step's start,
    /// time and step count unchanged, and the verdict is returned for the caller to retake
    /// the step with a smaller h. (A step only too fast still goes down the ladder: a smaller
    /// h does not slow the motion.) Returns the report and the first attempt's verdict.
    fn step_guarded(&mut self, refuse: bool) -> (StepReport, Verdict) {
        // A step the clock cannot take: h below the resolution of t (t + h == t). Taken, it
        // would move the state while the time stood still (an adaptive run at t = 1e16 took
        // 2420 steps at one t; found from outside), and a run to a given time would never end.
        if self.stall.is_none() && self.time + self.dt == self.time && self.dt > 0.0 {
            self.stall = Some(Stall {
                step: self.steps + 1,
                time: self.time,
                check: "time",
                value: self.dt,
                particle: None,
            });
        }
        if self.stall.is_some() {
            let report = StepReport {
                rejected: true,
                stalled: true,
                energy: self.known_energy.unwrap_or_else(|| self.energy()),
                over_stability_limit: self
                    .explicit_step_limit()
                    .is_some_and(|limit| self.dt > limit),
                ..Default::default()
            };
            return (report, Verdict::Good);
        }
        self.last_good.copy_motion_from(&self.state);
        self.step_start = StepStart {
            judged: true,
            energy: self.known_energy.unwrap_or_else(|| self.energy()),
            kinetic: self.state.kinetic_energy(),
            work: 0.0,
        };
        if !self.warm_start {
            self.integrator.forget();
        }
        let kind = self.integrator.kind;
        let mut report = self.attempt(kind, self.dt, 1, false);
        report.over_stability_limit = self
            .explicit_step_limit()
            .is_some_and(|limit| self.dt > limit);
        let mut energy = self.energy_after_step();
        let mut verdict = self.judge(kind, energy, &report);
        let first = verdict;
        if refuse && refusable(verdict) {
            self.state.copy_motion_from(&self.last_good);
            self.integrator.forget();
            self.solver.forget();
            self.known_energy = Some(self.step_start.energy);
            report.converged = false;
            report.energy = self.step_start.energy;
            return (report, verdict);
        }
        if verdict != Verdict::Good {
            match verdict {
                Verdict::Unconverged => report.unconverged += 1,
                _ => report.blow_ups += 1,
            }
            let (ladder, rungs) = self.retry_ladder();
            // Whether the attempt before a rung solved every linear system it met: then, on a
            // large system, the direct rung is skipped (DIRECT_RETRY_SKIP_ABOVE).
            let mut solved_all = !report.solve_stopped_short && !report.non_finite_solve;
            let mut previous_kind = kind;
            for &(retry_kind, substeps, direct) in &ladder[..rungs] {
                if verdict == Verdict::Good {
                    break;
                }
                if direct
                    && previous_kind == retry_kind
                    && solved_all
                    && self.state.len() > DIRECT_RETRY_SKIP_ABOVE
                {
                    continue;
                }
                self.state.copy_motion_from(&self.last_good);
                self.integrator.forget();
                self.solver.forget();
                let retry = self.attempt(retry_kind, self.dt / substeps as f64, substeps, direct);
                report.retries += 1;
                report.add_work(&retry);
                report.residual = retry.residual;
                report.error_estimate = retry.error_estimate;
                report.converged = retry.converged;
                report.at_rounding_floor = retry.at_rounding_floor;
                report.non_finite_solve = retry.non_finite_solve;
                energy = self.energy_after_step();
                verdict = self.judge(retry_kind, energy, &retry);
                solved_all = !retry.solve_stopped_short && !retry.non_finite_solve;
                previous_kind = retry_kind;
            }
            self.integrator.forget();
            self.solver.forget();
        }
        // The step's last attempt (the last rung, when it was retried) is unconverged and left
        // the velocities exactly where the step started: no solve moved them (a solve that
        // gave up, a Newton whose line search cut the step to nothing; seen on a particle of
        // 1e-300 kg). Accepted, such a step would be taken again the same way, and every
        // step after it: the run would freeze with every step "accepted". So it stalls, with
        // the last relative residual as the offending value, whether the guards retry
        // unconverged steps or not (`guard.retry_unconverged`, `guard.enabled`): a run that
        // cannot advance is an error either way.
        let frozen = matches!(verdict, Verdict::Unconverged | Verdict::Good)
            && !report.converged
            && !report.at_rounding_floor
            && self.state.v == self.last_good.v;
        if verdict == Verdict::TooFast {
            let limit = self.guard.max_speed;
            for v in &mut self.state.v {
                let speed = v.norm();
                if speed > limit {
                    *v *= limit / speed;
                }
            }
            report.speed_clamps += 1;
            // The clamped state is no longer the solution of the step's system.
            report.converged = false;
            energy = self.energy();
        }
        if frozen || matches!(verdict, Verdict::NonFinite | Verdict::BlowUp) {
            let mut stall = self.describe_stall(verdict, energy);
            if frozen {
                (stall.check, stall.value, stall.particle) = ("unconverged", report.residual, None);
            }
            self.stall = Some(stall);
            self.state.copy_motion_from(&self.last_good);
            report.rejected = true;
            report.stalled = true;
            report.converged = false;
            report.error_estimate = 0.0;
            energy = self.step_start.energy;
        } else {
            self.time += self.dt;
            self.steps += 1;
        }
        report.energy = energy;
        self.known_energy = Some(energy);
        (report, first)
    }

    /// The retries of a bad step, in order: (integrator, substeps, direct solver).
    ///
    /// Above [`DIRECT_RETRY_SKIP_ABOVE`] particles, the direct rung is skipped when the
    /// Newton before it solved every linear system it met (`step_guarded`).
    fn retry_ladder(&self) -> ([(IntegratorKind, u32, bool); 8], usize) {
        let kind = self.integrator.kind;
        // Implicit retries solve the step exactly: the globalised Newton. The linearly
        // implicit methods (the seed's step, the Rosenbrock method) are retried with it: a
        // minimisation, it cannot gain energy where their linearisation did.
        let linearised = matches!(
            kind,
            IntegratorKind::ImplicitEuler | IntegratorKind::Ros34pw2 | IntegratorKind::Rodas4
        );
        let exact = if linearised {
            IntegratorKind::ImplicitNewton
        } else {
            kind
        };
        let mut ladder = [(kind, 1, false); 8];
        let mut n = 0;
        // A cheaper first rung for ros34pw2, itself at 4 substeps kept when the energy did
        // not rise, was tried and reverted: -21% instructions a step at 32 x 32 but more
        // retried steps, setups and CG iterations at 100 x 100 (the cheaper retry leaves a
        // trajectory that buckles again); docs/performance.md, "Issue 16, refused steps".
        if linearised {
            ladder[n] = (exact, 1, false);
            n += 1;
        }
        if !kind.is_explicit() && matches!(self.solver, LinearSolver::Pcg(_)) {
            ladder[n] = (exact, 1, true);
            n += 1;
        }
        let growth = self.guard.retry_substeps.max(2);
        let mut substeps = growth;
        while substeps <= self.guard.max_substeps && n < ladder.len() {
            ladder[n] = (exact, substeps, false);
            n += 1;
            substeps = substeps.saturating_mul(4);
        }
        (ladder, n)
    }

    /// What refused the step, from the failed state (before the last good one is restored).
    fn describe_stall(&self, verdict: Verdict, energy: f64) -> Stall {
        let s = &self.state;
        let bad = |p: &Vec3| p.iter().filter(|c| !c.is_finite()).count();
        let count: usize = s.x.iter().chain(&s.v).map(bad).sum();
        let (check, value, particle) = if count > 0 {
            let first = (0..s.len()).find(|&i| bad(&s.x[i]) + bad(&s.v[i]) > 0);
            ("non-finite state", count as f64, first)
        } else if verdict == Verdict::NonFinite || !energy.is_finite() {
            // The state is finite: its energy overflowed, or a solve met a system f64 cannot
            // hold. Either way the largest force says what is out of range.
            let mut f = vec![Vec3::zeros(); s.len()];
            self.effects.add_force(s, &mut f);
            // A pinned particle's force moves nothing (the filter removes it): not named.
            let largest = (0..s.len())
                .filter(|&i| !self.constraints.is_pinned(i))
                .max_by(|&a, &b| f[a].amax().total_cmp(&f[b].amax()));
            let check = if energy.is_finite() {
                "non-finite system"
            } else {
                "non-finite energy"
            };
            (check, largest.map_or(0.0, |i| f[i].amax()), largest)
        } else {
            let fastest = (0..s.len()).max_by(|&a, &b| {
                let ke = |i: usize| s.mass[i] * s.v[i].norm_squared();
                ke(a).total_cmp(&ke(b))
            });
            ("energy rise", energy - self.watch.budget, fastest)
        };
        Stall {
            step: self.steps + 1,
            time: self.time,
            check,
            value,
            particle,
        }
    }

    fn judge(&self, kind: IntegratorKind, energy: f64, r: &StepReport) -> Verdict {
        if r.non_finite_solve {
            // A system f64 cannot hold: the solve gave up, so the state is finite but did not
            // move as it should (see `StepReport::non_finite_solve`).
            return Verdict::NonFinite;
        }
        let minimising = matches!(kind, IntegratorKind::ImplicitNewton | IntegratorKind::Bdf2);
        let start = StepStart {
            judged: !minimising,
            work: self.effects.work_scale(&self.state, &self.last_good.x),
            ..self.step_start
        };
        judge(
            &self.guard,
            &self.state,
            energy,
            &self.watch,
            self.effects.work_scale(&self.state, &self.watch_origin),
            &start,
            r.converged,
            r.at_rounding_floor,
        )
    }

    /// Runs `substeps` steps of h of `kind`, with the scene's solver or the direct one.
    fn attempt(&mut self, kind: IntegratorKind, h: f64, substeps: u32, direct: bool) -> StepReport {
        if direct && self.fallback.is_none() {
            // Built once, on the first step that needs it (the symbolic analysis allocates).
            self.fallback = Cholesky::new(&self.matrix, self.fallback_tolerance)
                .ok()
                .map(|c| {
                    let mut solver = LinearSolver::Cholesky(Box::new(c));
                    solver.set_clock(self.integrator.clock);
                    solver
                });
        }
        let model = Model {
            effects: &self.effects,
            constraints: &self.constraints,
            inertia_share: &self.inertia_share,
        };
        let solver = match (direct, self.fallback.as_mut()) {
            (true, Some(f)) => f,
            _ => &mut self.solver,
        };
        let mut total = StepReport::default();
        for k in 0..substeps {
            let r =
                self.integrator
                    .step_as(kind, &model, solver, &mut self.matrix, &mut self.state, h);
            if k == 0 {
                total = r;
            } else {
                total.absorb(&r);
            }
            if !self.state.is_finite() {
                total.converged = false;
                break;
            }
        }
        total
    }

    /// One adaptive step (`integrator.adaptive`): the step is taken with the controller's
    /// h (no longer than `max_h`, e.g. what is left to an end time), and retaken with a
    /// smaller h while its error estimate is above 1 (each such rejection counted in
    /// `error_rejections`); the accepted error estimate sets the next h (see
    /// [`crate::adapt`]). An attempt the guards would refuse (blow-up, non-finite,
    /// unconverged) is retaken the same way, with h cut by `adapt::REFUSAL_FACTOR`, and
    /// counted in `refusal_rejections`, not retried by the guards' ladder; at the
    /// controller's floor, or after `adapt::MAX_REFUSALS` such refusals in the step, the
    /// attempt goes down the ladder, and one that fails it ends the step as
    /// [`Simulation::step`] does (a stall). The report counts the work of every attempt.
    /// After the call, [`Simulation::dt`] is the h the accepted step was taken with.
    /// `guard.refuse_unstable_explicit` is not consulted for the controller's h: an
    /// explicit method past its stability limit shows as a growing estimate and a smaller h.
    pub fn step_adaptive(&mut self, controller: &mut Controller, max_h: f64) -> StepReport {
        let (mut rejections, mut refusals) = (0, 0);
        let mut spent = StepReport::default();
        loop {
            let h = controller.h().min(max_h);
            let (mut report, done) = self.adaptive_attempt(controller, h, false, refusals);
            if report.rejected || report.stalled || done {
                report.error_rejections = rejections;
                report.refusal_rejections = refusals;
                report.add_work(&spent);
                return report;
            }
            // Rejected for accuracy or refused: a smaller h.
            if report.refusal_rejections > 0 {
                refusals += 1;
            } else {
                rejections += 1;
            }
            spent.add_work(&report);
        }
    }

    /// One attempt of an adaptive step of `h` (the building block of
    /// [`Simulation::step_adaptive`] and [`Simulation::tick_budgeted`]), `refusals` the
    /// attempts of this step the guards refused so far. Returns its report and whether the
    /// attempt is final: true when it is accepted (estimate <= 1, h at the controller's
    /// floor, or `accept_any`: the controller then takes its estimate for the next h;
    /// `at_min_dt` flags one accepted at the floor above the tolerance) or the guards
    /// refused it after their retry ladder (a stall, as in [`Simulation::step`]); false when
    /// it was rejected: for accuracy, or (its `refusal_rejections` 1) because the guards would
    /// have refused it, while h is above the floor, the attempt is not `accept_any` and
    /// `refusals` < [`crate::adapt::MAX_REFUSALS`] (otherwise it goes down the ladder as a
    /// fixed-h step does). A rejected attempt leaves the state, time and step count at the
    /// step's start and the controller's h smaller. [`Simulation::dt`] is `h` afterwards.
    pub fn adaptive_attempt(
        &mut self,
        controller: &mut Controller,
        h: f64,
        accept_any: bool,
        refusals: u32,
    ) -> (StepReport, bool) {
        self.dt = h;
        let floor = controller.at_floor(h);
        let may_refuse = !accept_any && !floor && refusals < MAX_REFUSALS;
        let (mut report, verdict) = self.step_guarded(may_refuse);
        if report.rejected || report.stalled {
            return (report, true);
        }
        if may_refuse && refusable(verdict) {
            // Refused: step_guarded left everything at the step's start.
            controller.refuse(h);
            report.refusal_rejections = 1;
            return (report, false);
        }
        if report.error_estimate <= 1.0 || floor || accept_any {
            controller.accept(report.error_estimate, h);
            report.at_min_dt = floor && report.error_estimate > 1.0;
            return (report, true);
        }
        // Rejected for accuracy: back to the step's start.
        self.state.copy_motion_from(&self.last_good);
        self.time -= h;
        self.steps -= 1;
        self.known_energy = Some(self.step_start.energy);
        self.integrator.forget();
        self.solver.forget();
        controller.reject(report.error_estimate, h);
        (report, false)
    }

    /// One budgeted server tick (`runtime.step_budget`): covers the tick's span, the scene's
    /// `substeps` x `dt`, with adaptive substeps of `controller` at the scene's tolerances,
    /// in at most `max_attempts` attempts (accepted or rejected; at least 1). Each attempt
    /// takes the controller's h (cut to what is left of the span), unless that would leave
    /// more of the span than the attempts left can cover at it: then it takes the rest over
    /// the attempts left and keeps it whatever its estimate, flagged `budget_limited` when
    /// the estimate is above 1. So the tick always advances the whole span (the run never
    /// falls behind real time for accuracy), and in no more attempts than the budget. The
    /// report sums the substeps' work; its `error_estimate` is the largest of the accepted
    /// substeps' (each one's local error against the tolerance: <= 1 when the target was
    /// met), `error_rejections` the attempts rejected for accuracy, `refusal_rejections`
    /// those the guards would have refused (as in [`Simulation::adaptive_attempt`]: an
    /// attempt whose h the budget forces goes down the retry ladder instead). A stall ends
    /// the tick early, as in [`Simulation::step`]. [`Simulation::dt`] is the tick's h again
    /// afterwards. No clock is read: the same `max_attempts` give the same states.
    pub fn tick_budgeted(&mut self, controller: &mut Controller, max_attempts: u32) -> StepReport {
        let h0 = self.dt;
        let span = h0 * f64::from(self.substeps);
        let end = self.time + span;
        let max_attempts = max_attempts.max(1);
        let mut total = StepReport {
            converged: true,
            ..Default::default()
        };
        let mut largest: f64 = 0.0;
        let mut attempts = 0;
        // The refusals of the current substep (see `adaptive_attempt`).
        let mut refusals = 0;
        let mut stalled = false;
        loop {
            let rest = end - self.time;
            if rest <= 1e-12 * span {
                break;
            }
            let left = max_attempts - attempts;
            // The h that covers the rest in the attempts left.
            let needed = rest / f64::from(left);
            let wanted = controller.h().min(rest);
            let (h, forced) = if left == 1 {
                (rest, true)
            } else if wanted < needed {
                (needed, true)
            } else {
                (wanted, false)
            };
            let (mut r, done) = self.adaptive_attempt(controller, h, forced, refusals);
            attempts += 1;
            if r.rejected || r.stalled {
                total.absorb(&r);
                stalled = true;
                break;
            }
            if done {
                r.budget_limited = forced && r.error_estimate > 1.0;
                largest = largest.max(r.error_estimate);
                total.absorb(&r);
                refusals = 0;
            } else if r.refusal_rejections > 0 {
                refusals += 1;
                total.refusal_rejections += 1;
                total.add_work(&r);
            } else {
                total.error_rejections += 1;
                total.add_work(&r);
            }
            if attempts >= max_attempts {
                break;
            }
        }
        if !stalled {
            // The sum of the substeps' h is the span to rounding: the tick ends on it.
            self.time = end;
            total.error_estimate = largest;
        }
        self.dt = h0;
        total
    }

    /// Gives BDF2 one step of history: `prev`, the state `h_prev` before the current one
    /// (e.g. the exact solution there, to measure its local error).
    pub fn set_history(&mut self, prev: &State, h_prev: f64) {
        self.integrator.set_history(prev, h_prev);
    }

    /// How the steps' error is estimated (`integrator.estimate`).
    pub fn estimate(&self) -> Estimate {
        self.integrator.estimate
    }

    /// A step-size controller for this simulation's integrator and estimate, starting at
    /// `h0` (the exponents follow the estimate's order: see [`crate::adapt`]).
    pub fn controller(&self, h0: f64) -> Controller {
        Controller::for_estimate(self.integrator.kind, self.integrator.estimate, h0)
    }

    /// The error estimate's tolerances (`integrator.atol`, `integrator.rtol`).
    pub fn tolerances(&self) -> Tolerances {
        self.integrator.tolerances
    }

    /// Sets the error estimate's tolerances; refuses atol <= 0 or rtol < 0 naming the field.
    pub fn set_tolerances(&mut self, t: Tolerances) -> Result<(), String> {
        if !(t.atol > 0.0 && t.atol.is_finite()) {
            return Err(format!(
                "integrator.atol must be a finite number > 0, got {}",
                t.atol
            ));
        }
        if !(t.rtol >= 0.0 && t.rtol.is_finite()) {
            return Err(format!(
                "integrator.rtol must be a finite number >= 0, got {}",
                t.rtol
            ));
        }
        self.integrator.tolerances = t;
        Ok(())
    }

    /// One server tick: the scene's substeps.
    pub fn tick(&mut self) -> StepReport {
        let mut report = self.step();
        for _ in 1..self.substeps {
            let r = self.step();
            report.absorb(&r);
        }
        report
    }

    /// Why the run cannot advance, when it cannot: [`Simulation::step`] then takes no step
    /// (it reports `stalled`) until a change of the scene clears this.
    pub fn stall(&self) -> Option<&Stall> {
        self.stall.as_ref()
    }

    pub fn state(&self) -> &State {
        &self.state
    }

    /// The scene's initial state (what [`Simulation::reset`] returns to); constrained lines
    /// and planes pass through its positions.
    pub fn initial_state(&self) -> &State {
        &self.initial
    }

    /// The effects: the scene's, by type through [`EffectSet::find`] and its typed
    /// accessors, and the run-time drags.
    pub fn effects(&self) -> &EffectSet {
        &self.effects
    }

    pub fn time(&self) -> f64 {
        self.time
    }

    pub fn steps(&self) -> u64 {
        self.steps
    }

    pub fn dt(&self) -> f64 {
        self.dt
    }

    pub fn substeps(&self) -> u32 {
        self.substeps
    }

    pub fn scene(&self) -> &Scene {
        &self.scene
    }

    pub fn constraints(&self) -> &Constraints {
        &self.constraints
    }

    pub fn solver(&self) -> &LinearSolver {
        &self.solver
    }

    pub fn matrix(&self) -> &BlockMatrix {
        &self.matrix
    }

    /// Per particle, mass over its number of pair couplings (see [`Model::inertia_share`]).
    pub fn inertia_share(&self) -> &[f64] {
        &self.inertia_share
    }

    pub fn effect_names(&self) -> Vec<&'static str> {
        self.effects.names()
    }

    pub fn integrator(&self) -> IntegratorKind {
        self.integrator.kind
    }

    pub fn set_integrator(&mut self, kind: IntegratorKind) {
        self.integrator.set_kind(kind);
        self.stall = None;
    }

    /// Whether a step times its parts: the report's `assemble_seconds`, `solve_seconds` and
    /// `setup_seconds` (on by default). Off, they are 0 and a step reads no clock, which
    /// saves about a third of a one-particle rodas4 step (clock.rs); the results are the
    /// same, bit for bit.
    pub fn set_timing(&mut self, on: bool) {
        let clock = Clock::new(on);
        self.integrator.clock = clock;
        self.solver.set_clock(clock);
        if let Some(f) = self.fallback.as_mut() {
            f.set_clock(clock);
        }
    }

    pub fn timing(&self) -> bool {
        self.integrator.clock.is_on()
    }

    /// Changes h in mid-run (BDF2 goes on in its variable-step form when h grows by at most
    /// 2x, else restarts with a backward Euler step).
    pub fn set_dt(&mut self, dt: f64) -> Result<(), String> {
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(format!("h must be a finite number > 0, got {dt}"));
        }
        if dt < crate::integrate::MIN_STEP {
            return Err(format!(
                "h = {dt:e} s is below the smallest step, {:e} s (h^2 leaves f64's range)",
                crate::integrate::MIN_STEP
            ));
        }
        if let Some(limit) = self.explicit_step_limit() {
            if self.guard.refuse_unstable_explicit && dt > limit {
                return Err(format!(
                    "h = {dt} exceeds the estimated stable step {limit:.3e} of {}",
                    self.integrator.kind.name()
                ));
            }
        }
        self.dt = dt;
        // The scene says the h the simulation runs at: a recording started after this change
        // writes [`Simulation::scene`] as its session's scene, and a replay built from the
        // old h diverged from its first tick (found from outside).
        self.scene.spec.integrator.dt = dt;
        self.stall = None;
        Ok(())
    }

    pub fn energy(&self) -> f64 {
        self.state.kinetic_energy() + self.effects.potential(&self.state)
    }

    /// [`Simulation::energy`] right after a step, taking the potential the step's estimate
    /// computed at this state where it did (the same value: one pass over the springs
    /// fewer).
    fn energy_after_step(&self) -> f64 {
        match self.integrator.end_potential() {
            Some(p) => {
                debug_assert_eq!(
                    p.to_bits(),
                    self.effects.potential(&self.state).to_bits(),
                    "the step's potential is not the state's"
                );
                self.state.kinetic_energy() + p
            }
            None => self.energy(),
        }
    }

    /// Back to the scene's initial state, time 0, drags kept.
    pub fn reset(&mut self) {
        self.state.copy_motion_from(&self.initial);
        self.integrator.forget();
        self.solver.forget();
        self.time = 0.0;
        self.steps = 0;
        self.restart_watch();
    }

    /// Starts the energy bookkeeping afresh at the current state (and clears a stall: the
    /// state was changed from outside).
    fn restart_watch(&mut self) {
        self.watch = start_watch(&self.effects, &self.state, self.rates);
        self.watch_origin.copy_from_slice(&self.state.x);
        self.stall = None;
        self.known_energy = None;
    }

    /// The guards' energy bookkeeping (budget and scale).
    pub fn energy_watch(&self) -> EnergyWatch {
        self.watch
    }

    /// The scale the guards judge an energy rise against at the current state: the start's
    /// scale, |budget| and the work of the linear potentials since the start.
    pub fn energy_scale(&self) -> f64 {
        self.watch
            .scale(self.effects.work_scale(&self.state, &self.watch_origin))
    }

    /// Replaces the state's positions and velocities (same particle count), e.g. to keep
    /// the motion when a scene value is changed in mid-run.
    pub fn set_motion(&mut self, from: &State) -> Result<(), String> {
        if from.len() != self.state.len() {
            return Err(format!(
                "the state has {} particles, this scene {}",
                from.len(),
                self.state.len()
            ));
        }
        self.state.copy_motion_from(from);
        self.constraints.filter(&mut self.state.v);
        self.integrator.forget();
        self.solver.forget();
        self.restart_watch();
        Ok(())
    }

    pub fn set_time(&mut self, time: f64, steps: u64) {
        self.time = time;
        self.steps = steps;
    }

    /// The largest stable h of an explicit integrator on this scene (None when implicit).
    pub fn explicit_step_limit(&self) -> Option<f64> {
        self.integrator
            .kind
            .stable_step(self.rates.stiffness, self.rates.damping)
    }

    /// A warning when the explicit integrator's h is over [`Self::explicit_step_limit`]
    /// (None when implicit or within it): what `keel-server simulate` prints before the run
    /// and the server at its start and with a load or set that makes it so.
    pub fn stability_warning(&self) -> Option<String> {
        match self.explicit_step_limit() {
            Some(0.0) => Some(format!(
                "{} is unstable at every h on this scene (an undamped oscillation): expect a \
                 blow-up",
                self.integrator.kind.name()
            )),
            Some(limit) if self.dt > limit => Some(format!(
                "h = {} exceeds the estimated stable step {limit:.3e} of {} on this scene \
                 (from its stiffest effect and lightest mass): expect a blow-up",
                self.dt,
                self.integrator.kind.name()
            )),
            _ => None,
        }
    }

    /// Replaces the run-time drags; no allocation within [`MAX_DRAGS`]. Drags that differ
    /// from the current ones clear a stall: the scene changed, so the step may go now.
    ///
    /// A drag on a pinned particle is left out: the filter removes its force, so it moves
    /// nothing and its potential is a constant. Counted, that constant entered the budget
    /// and the energy scales the guards judge steps by, however large (a mouse spring held
    /// 21 m from a pinned particle: 9.3e4 J beside a chain's 1e-4 J), so a step that made
    /// 39 J from nothing passed, and after the release, which takes the constant out of the
    /// budget again, every step was refused (docs/stability.md, bug 5).
    pub fn set_drags(
        &mut self,
        forces: impl Iterator<Item = ConstantForce>,
        springs: impl Iterator<Item = MouseSpring>,
    ) {
        let c = &self.constraints;
        self.spare_forces.clear();
        self.spare_forces
            .extend(forces.filter(|f| !c.is_pinned(f.particle)).take(MAX_DRAGS));
        self.spare_springs.clear();
        self.spare_springs
            .extend(springs.filter(|s| !c.is_pinned(s.particle)).take(MAX_DRAGS));
        if self.spare_forces == self.effects.drag_forces.forces
            && self.spare_springs == self.effects.drag_springs.springs
        {
            return;
        }
        // The energy the drags' potentials gain or lose here is work put in from outside.
        let before = self.drag_potential();
        std::mem::swap(&mut self.effects.drag_forces.forces, &mut self.spare_forces);
        std::mem::swap(
            &mut self.effects.drag_springs.springs,
            &mut self.spare_springs,
        );
        let work = self.drag_potential() - before;
        self.watch.budget += work;
        self.stall = None;
        // The drags' work is counted as their potentials' change, but they acted through
        // the steps they were held for, whose discrete work differs: a linearised step under
        // a strong mouse spring can leave the system more energy than the spring's potential
        // lost, accepted while the spring's potential stood in the budget and its scale.
        // Once a change (a release) takes that potential out, such a state can stand above
        // the budget by more than the guard's allowance, and every step from it would be
        // refused for energy it did not add: the run would stall for good. Then the budget
        // is the state's energy (docs/stability.md, bug 5). A state within the allowance
        // keeps its budget, so a slow blow-up is not excused by a moving drag.
        let energy = self.energy();
        self.known_energy = Some(energy);
        let allowance = self.guard.max_energy_gain * self.energy_scale();
        if energy - self.watch.budget > allowance {
            self.watch.budget = energy;
        }
    }

    fn drag_potential(&self) -> f64 {
        self.effects.drag_forces.potential(&self.state)
            + self.effects.drag_springs.potential(&self.state)
    }

    /// Centre of mass, for tests and reports.
    pub fn centre_of_mass(&self) -> Vec3 {
        let m: f64 = self.state.mass.iter().sum();
        self.state
            .x
            .iter()
            .zip(&self.state.mass)
            .map(|(x, mi)| x * *mi)
            .sum::<Vec3>()
            / m
    }
}

/// Whether an adaptive step retakes an attempt with this verdict with a smaller h (see
/// [`Simulation::adaptive_attempt`]).
fn refusable(verdict: Verdict) -> bool {
    matches!(
        verdict,
        Verdict::NonFinite | Verdict::BlowUp | Verdict::Unconverged
    )
}

/// The energy bookkeeping at the state `s`: the budget is its energy; the scale its kinetic
/// energy plus the magnitude of every potential term, plus the rounding floor of the energy
/// at these positions (the stiffest coupling, k in N/m, moved by eps |x| at each particle).
///
/// The floor is taken from the stiffness itself (`Rates::spring_constant`), not from the
/// fastest rate k/m times the total mass: with equal masses the two agree, but with a light
/// particle the rate's product grows with the mass ratio. A 1e-40 kg particle on a 10 N/m spring of
/// a 5 kg chain made that floor about 1e13 J, and a step that put 1992 J into the light
/// particle's spring was accepted (`a_light_particle_does_not_raise_the_energy_floor`).
fn start_watch(effects: &EffectSet, s: &State, rates: Rates) -> EnergyWatch {
    let kinetic = s.kinetic_energy();
    let magnitude = kinetic + effects.potential_magnitude(s);
    let reach = s.x.iter().map(|x| x.amax()).fold(0.0, f64::max);
    let resolution = f64::EPSILON * reach;
    let floor = 16.0 * (rates.spring_constant * s.len() as f64 * resolution * resolution)
        + 16.0 * f64::EPSILON * magnitude;
    EnergyWatch::start(kinetic + effects.potential(s), magnitude + floor)
}

/// Each particle's mass over the number of pair couplings it takes part in (its own mass when
/// it has none): the inertia each of its springs may count on (see [`Model::inertia_share`]).
fn inertia_shares(s: &State, couplings: &[(u32, u32)]) -> Vec<f64> {
    let mut degree = vec![0u32; s.len()];
    for &(i, j) in couplings {
        degree[i as usize] += 1;
        degree[j as usize] += 1;
    }
    s.mass
        .iter()
        .zip(&degree)
        .map(|(m, d)| m / f64::from((*d).max(1)))
        .collect()
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The Rosenbrock stages' projected starts are used, and they save iterations: the same
    /// ros34pw2 and rodas4 steps with every stage's PCG solve from zero take more CG
    /// iterations (the cloth at 16 x 16, multigrid at 1e-6, 10 steps), and both runs' steps
    /// converge without retries.
    #[test]
    fn rosenbrock_stages_started_from_the_earlier_stages_take_fewer_iterations() {
        for method in ["ros34pw2", "rodas4"] {
            let run = |project: bool| {
                let sets: Vec<String> = [
                    "cloth.nx=16",
                    "cloth.ny=16",
                    "solver.preconditioner=multigrid",
                    "solver.tolerance=1e-6",
                    &format!("integrator.method={method}"),
                ]
                .iter()
                .map(|s| s.to_string())
                .collect();
                let scene = Scene::default_scene().with_overrides(&sets).unwrap();
                let mut sim = Simulation::new(scene).unwrap();
                sim.integrator.project_stages = project;
                let mut iterations = 0;
                for k in 0..10 {
                    let r = sim.step();
                    assert!(r.converged && r.retries == 0, "{method}, step {k}: {r:?}");
                    iterations += r.iterations;
                }
                iterations
            };
            let (projected, from_zero) = (run(true), run(false));
            assert!(
                projected < from_zero,
                "{method}: {projected} CG iterations with projected starts, {from_zero} from zero"
            );
        }
    }

    /// The default scene's cloth at 8 x 8 and h = 0.002 s with these overrides, its
    /// stopwatch on or off.
    fn cloth_8x8(sets: &[&str], timing: bool) -> Simulation {
        let sets: Vec<String> = ["cloth.nx=8", "cloth.ny=8", "integrator.dt=0.002"]
            .iter()
            .chain(sets)
            .map(|s| s.to_string())
            .collect();
        let mut sim =
            Simulation::new(Scene::default_scene().with_overrides(&sets).unwrap()).unwrap();
        sim.set_timing(timing);
        sim
    }

    /// A step without its stopwatch (`set_timing(false)`) takes the same steps, bit for bit,
    /// and reports 0 seconds; with it, the seconds of its parts (the cloth at 8 x 8, five
    /// steps of each kind of step, on PCG with multigrid and on Cholesky).
    #[test]
    fn a_step_without_its_stopwatch_is_the_same_step_with_no_times() {
        for solver in ["pcg", "cholesky"] {
            for method in ["implicit-euler", "implicit-newton", "rodas4", "rk4"] {
                let run = |timing: bool| {
                    let mut sim = cloth_8x8(
                        &[
                            "solver.preconditioner=multigrid",
                            &format!("solver.kind={solver}"),
                            &format!("integrator.method={method}"),
                        ],
                        timing,
                    );
                    assert_eq!(sim.timing(), timing);
                    let (mut seconds, mut setup, mut iterations) = (0.0, 0.0, 0);
                    for k in 0..5 {
                        let r = sim.step();
                        assert!(r.converged, "{solver}, {method}, step {k}: {r:?}");
                        seconds += r.assemble_seconds + r.solve_seconds;
                        setup += r.setup_seconds;
                        iterations += r.iterations;
                    }
                    let bits: Vec<u64> = sim
                        .state()
                        .x
                        .iter()
                        .chain(&sim.state().v)
                        .flat_map(|v| v.iter().map(|c| c.to_bits()).collect::<Vec<_>>())
                        .collect();
                    (bits, iterations, seconds, setup)
                };
                let (on, off) = (run(true), run(false));
                let what = format!("{solver}, {method}");
                assert!(on.0 == off.0 && on.1 == off.1, "{what}: the steps differ");
                assert_eq!(
                    (off.2, off.3),
                    (0.0, 0.0),
                    "{what}: times without the clock"
                );
                assert!(on.2 > 0.0, "{what}: no time with the clock");
                if method != "rk4" {
                    assert!(on.3 > 0.0, "{what}: no setup time with the clock");
                }
            }
        }
        // The direct solver a failing PCG step is retried with, built on that first need
        // (`attempt`), gets the setting too: PCG capped at one iteration cannot meet 1e-12
        // once the cloth moves, nor can Newton on it in three iterations, so steps go down
        // the guard's ladder to the rung with the direct solver.
        let run = |timing: bool| {
            let mut sim = cloth_8x8(
                &[
                    "solver.preconditioner=block-jacobi",
                    "solver.max_iterations=1",
                    "solver.tolerance=1e-12",
                    "integrator.newton_max_iterations=3",
                ],
                timing,
            );
            let (mut seconds, mut setup, mut retries) = (0.0, 0.0, 0);
            for k in 0..10 {
                let r = sim.step();
                assert!(r.converged, "step {k}: {r:?}");
                seconds += r.assemble_seconds + r.solve_seconds;
                setup += r.setup_seconds;
                retries += r.retries;
            }
            assert!(retries > 0 && sim.fallback.is_some(), "no direct retry");
            (seconds, setup)
        };
        let (on, off) = (run(true), run(false));
        assert_eq!(
            off,
            (0.0, 0.0),
            "the direct retry's times without the clock"
        );
        assert!(
            on.0 > 0.0 && on.1 > 0.0,
            "the direct retry's times with it: {on:?}"
        );
    }

    /// The guards' ladder skips its direct rung after a Newton that solved every linear
    /// system and still did not converge: the direct solver would take the same iterations,
    /// a factor each. cloth-100's first drag (0.5 N on a 1e-4 kg particle, from the flat
    /// cloth) blows up the linearised step; Newton at h is unconverged after its 30
    /// iterations with every PCG solve converged; 4 substeps take the step. Before, the
    /// direct rung ran its 30 factors in between (found from outside: 30 s at 250 x 250).
    #[test]
    fn a_newton_that_solved_every_system_is_not_retried_with_the_direct_solver() {
        let path =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../scenes/cloth-100.toml");
        let mut sim = Simulation::new(Scene::from_file(&path).unwrap()).unwrap();
        for k in 0..2 {
            let r = sim.step();
            assert!(r.converged && r.retries == 0, "step {k}: {r:?}");
        }
        sim.set_drags(
            std::iter::once(ConstantForce {
                particle: 5,
                force: Vec3::new(0.0, 0.5, 0.0),
            }),
            std::iter::empty(),
        );
        let r = sim.step();
        assert!(r.converged && !r.rejected, "{r:?}");
        assert_eq!(
            (r.blow_ups, r.retries),
            (1, 2),
            "the Newton rung, then 4 substeps: {r:?}"
        );
        assert!(
            sim.fallback.is_none(),
            "the direct rung ran, after a Newton whose solves all converged"
        );
    }
}
