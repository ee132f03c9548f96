//! A running simulation: the scene's state, effects, constraints, matrix, solver and
//! integrator, stepped by [`Simulation::step`] with no allocation.

use super::constraints::Constraints;
use super::effects::{ConstantForce, EffectSet, MouseSpring, Rates};
use super::integrate::{Integrator, IntegratorKind, Model, NewtonSettings};
use super::matrix::BlockMatrix;
use super::scene::{Scene, SceneError, SolverKind};
use super::solve::{Cholesky, LinearSolver, Pcg};
use super::{State, StepReport, Vec3};

/// Capacity reserved for run-time drags, so adding one never allocates in the tick.
pub const MAX_DRAGS: usize = 64;

pub struct Simulation {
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
}

impl Simulation {
    pub fn new(scene: Scene) -> Result<Self, SceneError> {
        let spec = &scene.spec;
        let mut state = scene.initial_state();
        let constraints = Constraints::new(state.len(), &scene.constraints());
        // Initial velocities obey the constraints.
        constraints.filter(&mut state.v);
        let mut effects = EffectSet::new(scene.effects(&state));
        effects.drag_forces.forces.reserve(MAX_DRAGS);
        effects.drag_springs.springs.reserve(MAX_DRAGS);
        let matrix = BlockMatrix::from_couplings(state.len(), &effects.couplings());
        effects.bind(&matrix);
        let solver = match spec.solver.kind {
            SolverKind::Pcg => LinearSolver::Pcg(Pcg::new(
                state.len(),
                spec.solver.tolerance,
                spec.solver.max_iterations,
                scene.preconditioner(),
            )),
            SolverKind::Cholesky => LinearSolver::Cholesky(Box::new(
                Cholesky::new(&matrix, spec.solver.tolerance).map_err(|message| SceneError {
                    origin: scene.origin.clone(),
                    field: "solver.kind".into(),
                    message,
                })?,
            )),
        };
        let integrator = Integrator::new(
            spec.integrator.method,
            NewtonSettings {
                tolerance: spec.integrator.newton_tolerance,
                max_iterations: spec.integrator.newton_max_iterations,
            },
            &state,
        );
        let rates = effects.rates(&state);
        Ok(Simulation {
            dt: spec.integrator.dt,
            substeps: spec.integrator.substeps,
            warm_start: spec.solver.warm_start,
            initial: state.clone(),
            last_good: state.clone(),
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

    /// One step of h. A step that produced a non-finite value is refused: the last good
    /// state is kept and the report says so.
    pub fn step(&mut self) -> StepReport {
        self.last_good.copy_motion_from(&self.state);
        if !self.warm_start {
            self.integrator.forget();
        }
        let model = Model {
            effects: &self.effects,
            constraints: &self.constraints,
        };
        let mut report = self.integrator.step(
            &model,
            &mut self.solver,
            &mut self.matrix,
            &mut self.state,
            self.dt,
        );
        report.over_stability_limit = self
            .explicit_step_limit()
            .is_some_and(|limit| self.dt > limit);
        if !self.state.is_finite() {
            self.state.copy_motion_from(&self.last_good);
            self.integrator.forget();
            report.rejected = true;
            report.converged = false;
        } else {
            self.time += self.dt;
            self.steps += 1;
        }
        report.energy = self.energy();
        report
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

    pub fn state(&self) -> &State {
        &self.state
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

    pub fn matrix(&self) -> &BlockMatrix {
        &self.matrix
    }

    pub fn effect_names(&self) -> Vec<&'static str> {
        self.effects.names()
    }

    pub fn integrator(&self) -> IntegratorKind {
        self.integrator.kind
    }

    pub fn set_integrator(&mut self, kind: IntegratorKind) {
        self.integrator.set_kind(kind);
    }

    /// Changes h in mid-run (BDF2 restarts with a backward Euler step).
    pub fn set_dt(&mut self, dt: f64) -> Result<(), String> {
        if !(dt > 0.0 && dt.is_finite()) {
            return Err(format!("h must be a finite number > 0, got {dt}"));
        }
        self.dt = dt;
        Ok(())
    }

    pub fn energy(&self) -> f64 {
        self.state.kinetic_energy() + self.effects.potential(&self.state)
    }

    /// Back to the scene's initial state, time 0, drags kept.
    pub fn reset(&mut self) {
        self.state.copy_motion_from(&self.initial);
        self.integrator.forget();
        self.time = 0.0;
        self.steps = 0;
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

    /// Replaces the run-time drags; no allocation within [`MAX_DRAGS`].
    pub fn set_drags(
        &mut self,
        forces: impl Iterator<Item = ConstantForce>,
        springs: impl Iterator<Item = MouseSpring>,
    ) {
        let f = &mut self.effects.drag_forces.forces;
        f.clear();
        f.extend(forces.take(MAX_DRAGS));
        let s = &mut self.effects.drag_springs.springs;
        s.clear();
        s.extend(springs.take(MAX_DRAGS));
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
