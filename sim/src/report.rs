//! What one step tells about itself: solver work, timings, energy and guard actions.

use serde::Serialize;

#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize)]
pub struct StepReport {
    /// Linear-solver iterations over the whole step (all Newton iterations and substeps).
    pub iterations: u32,
    /// Newton iterations: linear solves of the Newton loop (implicit-newton, bdf2; 0 when the
    /// step started at an equilibrium), 1 for the linearised step, the stage solves (4 or 6)
    /// for the Rosenbrock methods, 0 for explicit integrators.
    pub newton_iterations: u32,
    /// Halvings of the step length in Newton's line search, over the whole step.
    pub line_search_cuts: u32,
    /// Newton left the exact Hessian for the projected one (it was indefinite).
    pub projected: bool,
    /// Relative residual of the last linear solve; for implicit-newton and bdf2 the final
    /// relative Newton decrement lambda^2 / lambda_0^2 (or ||S g|| / ||S g_0|| when the loop
    /// stopped on the gradient).
    pub residual: f64,
    /// Every solve (and Newton loop) of the step reached its tolerance.
    pub converged: bool,
    /// A solve stopped short of its tolerance at the rounding floor of A x (then the guards
    /// do not retry: nothing would do better).
    pub at_rounding_floor: bool,
    /// A solve of the step met a system f64 cannot hold: its right-hand side's norm (or its
    /// residual's) is not finite, e.g. a force of 1e300 N (whose square overflows). The
    /// guards judge such a step as non-finite, whatever its state: a solve that gives up
    /// leaves the velocity unchanged, which accepted as merely unconverged would freeze
    /// the run (docs/stability.md, bug 8). Not on the wire.
    #[serde(skip)]
    pub non_finite_solve: bool,
    /// A linear solve of the step's Newton iterations stopped short of its tolerance (PCG at
    /// its iteration cap, or broken down) other than on an indefinite Hessian, which Newton
    /// projects. When it did not, the direct solver would take the same Newton iterations:
    /// the guards' ladder skips its direct rung then (a 62 500-particle cloth's first drag
    /// spent 30 s there on 30 Cholesky factors of the same unconverged Newton; found from
    /// outside). Not on the wire.
    #[serde(skip)]
    pub solve_stopped_short: bool,
    pub assemble_seconds: f64,
    pub solve_seconds: f64,
    /// Of solve_seconds, the time spent building preconditioners or numeric factors.
    pub setup_seconds: f64,
    /// Total energy after the step: kinetic plus the potentials of the effects.
    pub energy: f64,
    /// The step's embedded error estimate: the weighted RMS norm of its estimated local
    /// error, scaled by the scene's `integrator.atol` and `rtol` (<= 1: within the
    /// tolerance; see `Integrator::error_norm`). Summed over the substeps of a tick or a
    /// retry (to first order the local error of the composite step); 0 for a refused step
    /// and the initial state.
    pub error_estimate: f64,
    /// Adaptive stepping: attempts of this step rejected because their error estimate was
    /// above 1 (each retaken with a smaller h).
    pub error_rejections: u32,
    /// Adaptive stepping: attempts of this step the guards would have refused (non-finite,
    /// an energy rise, an unconverged solve), rejected and retaken with a smaller h instead of
    /// going down the retry ladder (`adapt::REFUSAL_FACTOR`, at most `adapt::MAX_REFUSALS` a
    /// step). Not on the wire: the server's stats count `error_rejections` only.
    pub refusal_rejections: u32,
    /// Adaptive stepping: the step was accepted above the tolerance at the controller's
    /// smallest h (`adapt::MIN_DT_RATIO` times the first h).
    pub at_min_dt: bool,
    /// A budgeted tick ([`super::Simulation::tick_budgeted`]) accepted a substep above the
    /// tolerance because its substep budget allowed no smaller one: the budget, not the
    /// target, set the accuracy.
    pub budget_limited: bool,
    /// Guard: the step was refused and the last good state kept.
    pub rejected: bool,
    /// Guard: retries of the step, with substeps or with the direct solver.
    pub retries: u32,
    /// Guard: a blow-up (non-finite value, speed or energy jump) was detected.
    pub blow_ups: u32,
    /// Guard: a solve that did not converge was detected (and retried).
    pub unconverged: u32,
    /// Guard: velocities clamped to the scene's max_speed.
    pub speed_clamps: u32,
    /// An explicit integrator ran with h above the scene's estimated stability limit.
    pub over_stability_limit: bool,
    /// Guard: the step could not be taken after every fallback. The state is the last good
    /// one and the simulation is stalled until the scene changes; [`super::Simulation::stall`]
    /// says which check failed.
    pub stalled: bool,
}

impl StepReport {
    /// Adds the work of another attempt (its iterations and times), whatever became of it: a
    /// retry, a substep, an attempt the error controller rejected.
    pub fn add_work(&mut self, o: &StepReport) {
        self.iterations += o.iterations;
        self.newton_iterations += o.newton_iterations;
        self.line_search_cuts += o.line_search_cuts;
        self.assemble_seconds += o.assemble_seconds;
        self.solve_seconds += o.solve_seconds;
        self.setup_seconds += o.setup_seconds;
    }

    /// Folds the report of a sub-step into this one.
    pub fn absorb(&mut self, o: &StepReport) {
        self.add_work(o);
        self.projected |= o.projected;
        self.residual = o.residual;
        self.converged &= o.converged;
        self.at_rounding_floor |= o.at_rounding_floor;
        self.non_finite_solve |= o.non_finite_solve;
        self.solve_stopped_short |= o.solve_stopped_short;
        self.energy = o.energy;
        self.error_estimate += o.error_estimate;
        self.error_rejections += o.error_rejections;
        self.refusal_rejections += o.refusal_rejections;
        self.at_min_dt |= o.at_min_dt;
        self.budget_limited |= o.budget_limited;
        self.rejected |= o.rejected;
        self.retries += o.retries;
        self.blow_ups += o.blow_ups;
        self.unconverged += o.unconverged;
        self.speed_clamps += o.speed_clamps;
        self.over_stability_limit |= o.over_stability_limit;
        self.stalled |= o.stalled;
    }
}
