//! The integrators, behind one interface: [`Integrator::step`] advances the state by h.
//! One file a family:
//! - `explicit.rs`: `explicit-euler`, `symplectic-euler`, `rk4`, which evaluate forces only;
//! - `implicit.rs`: the implicit family's unknowns (backward Euler's and BDF2's x_hat, v_hat,
//!   gamma) and the seed's linearised step, `implicit-euler`;
//! - `newton.rs`: `implicit-newton` and `bdf2`, the same equation solved exactly as a
//!   minimisation of the incremental potential;
//! - `rosenbrock.rs`: `ros34pw2` and `rodas4`, linearly implicit, and their tableaus.
//!
//! This file keeps what they share: the kinds and their settings, the integrator's buffers,
//! the dispatch of a step ([`Integrator::step_as`]), step doubling, and each step's error
//! estimate.
//!
//! Every step leaves an estimate of its local error, y1 minus a companion solution, normed
//! with the scene's atol/rtol into `StepReport::error_estimate` (`Integrator::error_norm`):
//! the Euler methods against the trapezoidal step through their end point (one more force
//! evaluation), rk4 against its embedded third-order formula (one more), bdf2 by Milne's
//! device, the Rosenbrock methods against their embedded solutions (no extra work). The
//! companion is of higher order for the Euler methods and bdf2 (the estimate is their local
//! error to leading order), of lower order for rk4 and the Rosenbrock methods (the estimate
//! is the companion's error, above theirs as h -> 0 on a smooth solution; not at every state:
//! where the solution's low-order derivatives vanish, as on the spring chain released from
//! rest, rk4's fell 1160x below its true local error). sim/tests/accuracy.rs measures both.
//!
//! For those three the scene may ask for step doubling instead (`integrator.estimate =
//! "doubling"`, [`Estimate::Doubling`], `Integrator::doubled`): the step of h is taken as two
//! steps of h/2 (the kept solution) and once whole, and the kept solution's own error is
//! estimated by Richardson's formula, (y_halves - y_whole) / (2^p - 1), p the method's order
//! (Hairer, Norsett & Wanner I, II.4, "Richardson extrapolation"). The estimate is then of
//! the state handed on, to leading order (not an upper bound of it), at 1.5 times the work
//! of the two half steps: three steps, each with its own assembly and setup. Limit cases: a
//! whole step that blows up while the halves do not gives the largest finite estimate
//! (f64::MAX: far above any tolerance, and never a NaN in a published header); the Euler
//! methods and bdf2 keep their estimate, which is already of their own error; and an
//! explicit method on a stiff scene: the kept halves are stable up to twice the whole
//! step's limit, and an unstable mode shows in the estimate only in proportion to its
//! amplitude, so at a loose tolerance the controller can grow h past the halves' limit
//! before it shows (rk4 on the study's spring chain at 1e-2, docs/accuracy/update.md); the
//! embedded companion, which diverges from rk4 near the limit, does not let it.

use serde::{Deserialize, Serialize};

use super::assemble::{assemble_on, dfdx_product};
use super::clock::{Clock, Mark};
use super::constraints::Constraints;
use super::effects::{EffectSet, Projection, Reuse};
use super::matrix::{BlockMatrix, Sym3};
use super::solve::helper::Helper;
use super::solve::{LinearSolver, SolveStats};
use super::state::{dot, try_filled, try_zeros};
use super::{State, StepReport, Vec3};

mod explicit;
mod implicit;
mod newton;
mod rosenbrock;

pub use implicit::{bdf2_error_constants, BDF2_MAX_RATIO, WARM_EXTRAPOLATION};
pub use rosenbrock::{Tableau, Transformed, MAX_STAGES, RODAS4, ROS34PW2};

/// The smallest step h a scene or a `set` may ask for (s). The implicit steps scale by h^2,
/// which leaves f64's normal range below about 1.5e-154 s; the guards' substep retries (down
/// to h / 64) and the adaptive controller's floor (h x 1e-8) take h lower still, so 1e-140
/// keeps every h the core takes above that. Below it Newton's gradient at h = 1e-170
/// underflowed to zero and the step was "converged" with v unchanged: a fall that did not
/// fall (found from outside).
pub const MIN_STEP: f64 = 1e-140;

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "kebab-case")]
pub enum IntegratorKind {
    ExplicitEuler,
    SymplecticEuler,
    Rk4,
    ImplicitEuler,
    ImplicitNewton,
    Bdf2,
    /// ROS34PW2 (Rang & Angermann 2005): Rosenbrock-W, 4 stages, order 3, embedded order
    /// 2, L-stable and stiffly accurate.
    #[serde(rename = "ros34pw2")]
    Ros34pw2,
    /// RODAS4 (Hairer & Wanner): Rosenbrock, 6 stages, order 4, embedded order 3,
    /// L-stable and stiffly accurate.
    Rodas4,
}

impl IntegratorKind {
    pub const ALL: [IntegratorKind; 8] = [
        IntegratorKind::ExplicitEuler,
        IntegratorKind::SymplecticEuler,
        IntegratorKind::Rk4,
        IntegratorKind::ImplicitEuler,
        IntegratorKind::ImplicitNewton,
        IntegratorKind::Bdf2,
        IntegratorKind::Ros34pw2,
        IntegratorKind::Rodas4,
    ];

    pub fn name(self) -> &'static str {
        match self {
            IntegratorKind::ExplicitEuler => "explicit-euler",
            IntegratorKind::SymplecticEuler => "symplectic-euler",
            IntegratorKind::Rk4 => "rk4",
            IntegratorKind::ImplicitEuler => "implicit-euler",
            IntegratorKind::ImplicitNewton => "implicit-newton",
            IntegratorKind::Bdf2 => "bdf2",
            IntegratorKind::Ros34pw2 => "ros34pw2",
            IntegratorKind::Rodas4 => "rodas4",
        }
    }

    /// The classical order of the method (of the state it hands on).
    pub fn order(self) -> u32 {
        match self {
            IntegratorKind::ExplicitEuler
            | IntegratorKind::SymplecticEuler
            | IntegratorKind::ImplicitEuler
            | IntegratorKind::ImplicitNewton => 1,
            IntegratorKind::Bdf2 => 2,
            IntegratorKind::Ros34pw2 => 3,
            IntegratorKind::Rk4 | IntegratorKind::Rodas4 => 4,
        }
    }

    /// The order of the error estimate: the estimate is O(h^(q+1)). The estimate's
    /// companion is of higher order than the method for the Euler methods and BDF2 (the
    /// estimate is then asymptotically the method's own local error), of lower order for
    /// rk4 and the Rosenbrock methods (it is then the companion's, an upper bound of the
    /// method's as h -> 0 on a smooth solution, not at every state: see the module header). The step-size controller's exponents use q + 1.
    pub fn estimate_order(self) -> u32 {
        match self {
            IntegratorKind::Rk4 | IntegratorKind::Rodas4 => 3,
            IntegratorKind::Ros34pw2 => 2,
            k => k.order(),
        }
    }

    /// Whether `integrator.estimate = "doubling"` changes this method's estimate: the
    /// methods whose embedded companion is of lower order than they are.
    pub fn doubles(self) -> bool {
        matches!(
            self,
            IntegratorKind::Rk4 | IntegratorKind::Ros34pw2 | IntegratorKind::Rodas4
        )
    }

    /// The order of the error estimate under `estimate`: with step doubling, that of the
    /// method's own local error (the estimate is O(h^(p+1))).
    pub fn estimate_order_with(self, estimate: Estimate) -> u32 {
        if estimate == Estimate::Doubling && self.doubles() {
            self.order()
        } else {
            self.estimate_order()
        }
    }

    /// A Rosenbrock method: linearly implicit, every stage a solve with one matrix.
    pub fn is_rosenbrock(self) -> bool {
        matches!(self, IntegratorKind::Ros34pw2 | IntegratorKind::Rodas4)
    }

    pub fn parse(s: &str) -> Option<IntegratorKind> {
        Self::ALL.into_iter().find(|k| k.name() == s)
    }

    pub fn is_explicit(self) -> bool {
        matches!(
            self,
            IntegratorKind::ExplicitEuler | IntegratorKind::SymplecticEuler | IntegratorKind::Rk4
        )
    }

    /// Largest stable h for an explicit method, given the scene's fastest stiffness (k/m)
    /// and damping (c/m) rates. Decay x' = -l x needs h l below the method's real-axis bound
    /// (2 for the Euler methods, 2.785 for RK4). Oscillation at w = sqrt(k/m) with damping
    /// rate d = c/m: symplectic Euler needs h w < 2, RK4 h w < 2.828, and explicit Euler,
    /// whose |1 + h lambda|^2 = 1 - h d + h^2 w^2, needs h < d / w^2: without damping it is
    /// stable at no h at all (the limit is then 0).
    pub fn stable_step(self, stiffness: f64, damping: f64) -> Option<f64> {
        let omega = stiffness.sqrt();
        let limit = match self {
            IntegratorKind::ExplicitEuler => {
                let oscillation = if stiffness > 0.0 {
                    damping / stiffness
                } else {
                    f64::INFINITY
                };
                (2.0 / damping).min(oscillation)
            }
            IntegratorKind::SymplecticEuler => (2.0 / damping).min(2.0 / omega),
            IntegratorKind::Rk4 => (2.785 / damping).min(2.828 / omega),
            _ => return None,
        };
        Some(limit)
    }
}

/// The parts of a simulation an integrator reads.
pub struct Model<'a> {
    pub effects: &'a EffectSet,
    pub constraints: &'a Constraints,
    /// Per particle, mass over its number of pair couplings: what Newton's Hessian may keep
    /// of a compressed spring's negative eigenvalue (see `effects/spring.rs`).
    pub inertia_share: &'a [f64],
}

/// Settings of the Newton loop (implicit-newton, bdf2).
#[derive(Clone, Copy, Debug)]
pub struct NewtonSettings {
    /// The relative Newton decrement lambda_k^2 / lambda_0^2 at which the iteration stops.
    pub tolerance: f64,
    /// Newton iterations (linear solves) a step may take.
    pub max_iterations: u32,
}

/// The tolerances the error estimate is scaled by (scene keys `integrator.atol`, `rtol`).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Tolerances {
    /// m for positions, m/s for velocities (> 0).
    pub atol: f64,
    /// Relative (>= 0).
    pub rtol: f64,
}

impl Default for Tolerances {
    fn default() -> Self {
        Tolerances {
            atol: 1e-6,
            rtol: 1e-3,
        }
    }
}

/// How a step's error is estimated (scene key `integrator.estimate`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "kebab-case")]
pub enum Estimate {
    /// The method's own companion (see the module header): no extra step. For rk4 and the
    /// Rosenbrock methods it is the error of their lower-order companion, an upper bound of
    /// theirs as h -> 0 (6-19x above it at the study's steps; not at every state: see the
    /// module header).
    #[default]
    Embedded,
    /// Step doubling for rk4, ros34pw2 and rodas4: two half steps kept, one whole step for
    /// the estimate, Richardson's formula; about 1.5x the work of the half steps. The other
    /// methods keep their embedded estimate.
    Doubling,
}

impl Estimate {
    pub fn name(self) -> &'static str {
        match self {
            Estimate::Embedded => "embedded",
            Estimate::Doubling => "doubling",
        }
    }
}

pub struct Integrator {
    pub kind: IntegratorKind,
    pub newton: NewtonSettings,
    /// What the error estimate is scaled by.
    pub tolerances: Tolerances,
    /// How it is formed (embedded or step doubling).
    pub estimate: Estimate,
    /// The estimated local error of the last step, positions and velocities (filtered).
    ex: Vec<Vec3>,
    ev: Vec<Vec3>,
    /// Accelerations S M^-1 f at the step's start and end, for the estimates.
    a0: Vec<Vec3>,
    a1: Vec<Vec3>,
    f: Vec<Vec3>,
    dfdx_w: Vec<Vec3>,
    w: Vec<Vec3>,
    b: Vec<Vec3>,
    dv: Vec<Vec3>,
    delta: Vec<Vec3>,
    /// A direction of negative curvature of E from a failed solve with the exact Hessian.
    curvature: Vec<Vec3>,
    /// The watchdog's corrected step (see [`Integrator::corrected`]).
    correction: Vec<Vec3>,
    x0: Vec<Vec3>,
    v0: Vec<Vec3>,
    x_hat: Vec<Vec3>,
    v_hat: Vec<Vec3>,
    /// The potential energy at the state the last [`Integrator::step_as`] left, when its
    /// estimate evaluated the force there (one pass gives both: [`Integrator::end_potential`]).
    end_potential: Option<f64>,
    /// The state one step back, and the h it was stepped with (BDF2's history).
    x_prev: Vec<Vec3>,
    v_prev: Vec<Vec3>,
    prev_h: Option<f64>,
    /// This step's h / h_prev when it is a BDF2 step (None: backward Euler).
    bdf2_ratio: Option<f64>,
    stage: State,
    /// Step doubling's start (x, v) and its whole step's result.
    x_start: Vec<Vec3>,
    v_start: Vec<Vec3>,
    x_whole: Vec<Vec3>,
    v_whole: Vec<Vec3>,
    /// RK4's stages, or a Rosenbrock method's transformed stages (ux, uv).
    kx: [Vec<Vec3>; MAX_STAGES],
    kv: [Vec<Vec3>; MAX_STAGES],
    /// A Rosenbrock step's S A uv_i, stage by stage (but the last), from each PCG solve's
    /// residual: the later stages' starting guesses (see [`Integrator::rosenbrock`]).
    aq: [Vec<Vec3>; MAX_STAGES - 1],
    /// A stage's starting guess's residual S (b - A uv).
    r0: Vec<Vec3>,
    /// The seed's step's warm start: the dv of the step before the last one, and how many
    /// linearised steps of `linear_h` in a row left `dv` and `dv_prev` (see
    /// [`WARM_EXTRAPOLATION`]).
    dv_prev: Vec<Vec3>,
    linear_run: u32,
    linear_h: f64,
    /// Whether a Rosenbrock stage's PCG solve may start from the earlier stages projected
    /// (true: where `rosenbrock::projects_stages` also says so) or always from zero: off only
    /// in the core's tests, which compare the two.
    pub(crate) project_stages: bool,
    /// The stopwatch of the report's assembly and solve seconds (clock.rs).
    pub clock: Clock,
}

impl Integrator {
    /// The integrator's buffers for the state `s`, allocated fallibly (an error names the
    /// bytes asked for).
    pub fn new(kind: IntegratorKind, newton: NewtonSettings, s: &State) -> Result<Self, String> {
        let n = s.len();
        let z = || try_zeros(n, "the integrator's vectors");
        Ok(Integrator {
            kind,
            newton,
            tolerances: Tolerances::default(),
            estimate: Estimate::Embedded,
            ex: z()?,
            ev: z()?,
            a0: z()?,
            a1: z()?,
            f: z()?,
            dfdx_w: z()?,
            w: z()?,
            b: z()?,
            dv: z()?,
            delta: z()?,
            curvature: z()?,
            correction: z()?,
            x0: z()?,
            v0: z()?,
            x_hat: z()?,
            v_hat: z()?,
            x_prev: z()?,
            v_prev: z()?,
            prev_h: None,
            end_potential: None,
            bdf2_ratio: None,
            stage: State {
                x: z()?,
                v: z()?,
                mass: try_filled(n, 0.0, "the integrator's masses")?,
            },
            x_start: z()?,
            v_start: z()?,
            x_whole: z()?,
            v_whole: z()?,
            kx: [z()?, z()?, z()?, z()?, z()?, z()?],
            kv: [z()?, z()?, z()?, z()?, z()?, z()?],
            aq: [z()?, z()?, z()?, z()?, z()?],
            r0: z()?,
            dv_prev: z()?,
            linear_run: 0,
            linear_h: 0.0,
            project_stages: true,
            clock: Clock::ON,
        })
    }

    /// Forgets the history (BDF2) and the warm start: after a reset, a load or a refused step.
    pub fn forget(&mut self) {
        self.prev_h = None;
        self.end_potential = None;
        self.dv.fill(Vec3::zeros());
        self.linear_run = 0;
        for k in self.kv.iter_mut() {
            k.fill(Vec3::zeros());
        }
    }

    /// The potential energy at the state the last step left (`EffectSet::potential` there,
    /// bit for bit), if the step's estimate evaluated the force at it (implicit and explicit
    /// Euler, the Newton methods' trapezoidal estimate); None otherwise. Valid until the state
    /// or the effects change: the caller reads it right after the step.
    pub fn end_potential(&self) -> Option<f64> {
        self.end_potential
    }

    /// Gives BDF2 one step of history: the state one step of `h` before the current one
    /// (e.g. from an exact solution, to measure BDF2's local error).
    pub fn set_history(&mut self, prev: &State, h: f64) {
        self.x_prev.copy_from_slice(&prev.x);
        self.v_prev.copy_from_slice(&prev.v);
        self.prev_h = Some(h);
    }

    pub fn set_kind(&mut self, kind: IntegratorKind) {
        self.kind = kind;
        self.forget();
    }

    pub fn step(
        &mut self,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
    ) -> StepReport {
        self.step_as(self.kind, m, solver, matrix, s, h)
    }

    /// One step with `kind` in place of the integrator's own: the guards retry a refused
    /// `implicit-euler` step with `implicit-newton`.
    pub fn step_as(
        &mut self,
        kind: IntegratorKind,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
    ) -> StepReport {
        self.end_potential = None;
        if self.estimate == Estimate::Doubling && kind.doubles() {
            return self.doubled(kind, m, solver, matrix, s, h);
        }
        let mut report = self.plain(kind, m, solver, matrix, s, h);
        report.error_estimate = self.error_norm(m, s);
        report
    }

    /// One step of `kind`, leaving its embedded estimate's error vector in (ex, ev) and its
    /// start in (x0, v0), the norm not yet taken.
    fn plain(
        &mut self,
        kind: IntegratorKind,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
    ) -> StepReport {
        if kind != IntegratorKind::ImplicitEuler {
            // dv is no longer a run of the seed's steps.
            self.linear_run = 0;
        }
        match kind {
            IntegratorKind::ExplicitEuler => self.explicit_euler(m, s, h, false),
            IntegratorKind::SymplecticEuler => self.explicit_euler(m, s, h, true),
            IntegratorKind::Rk4 => self.rk4(m, s, h),
            IntegratorKind::ImplicitEuler => self.linearised(m, solver, matrix, s, h),
            IntegratorKind::ImplicitNewton => self.newton(m, solver, matrix, s, h, false),
            IntegratorKind::Bdf2 => self.newton(m, solver, matrix, s, h, true),
            IntegratorKind::Ros34pw2 => {
                let t = ROS34PW2.transformed();
                self.rosenbrock(&t, m, solver, matrix, s, h)
            }
            IntegratorKind::Rodas4 => self.rosenbrock(&RODAS4, m, solver, matrix, s, h),
        }
    }

    /// A step of h by step doubling (`integrator.estimate = "doubling"`): the whole step from
    /// y0 (kept aside), then two steps of h/2 from y0, which are kept; the estimate of their
    /// error is (y_halves - y_whole) / (2^p - 1), Richardson's formula for a method of order
    /// p: with local errors C h^(p+1), the halves err by 2 C (h/2)^(p+1) to leading order and
    /// the whole step by C h^(p+1), and their difference is (2^p - 1) times the former. The
    /// report is the halves' (as substeps), with the whole step's work added.
    fn doubled(
        &mut self,
        kind: IntegratorKind,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
    ) -> StepReport {
        self.x_start.copy_from_slice(&s.x);
        self.v_start.copy_from_slice(&s.v);
        let whole = self.plain(kind, m, solver, matrix, s, h);
        self.x_whole.copy_from_slice(&s.x);
        self.v_whole.copy_from_slice(&s.v);
        s.x.copy_from_slice(&self.x_start);
        s.v.copy_from_slice(&self.v_start);
        let mut report = self.plain(kind, m, solver, matrix, s, 0.5 * h);
        if s.is_finite() {
            let second = self.plain(kind, m, solver, matrix, s, 0.5 * h);
            report.absorb(&second);
        } else {
            report.converged = false;
        }
        report.add_work(&whole);
        let c = 1.0 / (2f64.powi(kind.order() as i32) - 1.0);
        for i in 0..s.len() {
            self.ex[i] = (s.x[i] - self.x_whole[i]) * c;
            self.ev[i] = (s.v[i] - self.v_whole[i]) * c;
        }
        m.constraints.filter(&mut self.ex);
        m.constraints.filter(&mut self.ev);
        // The norm's scales are taken over the step's start and end.
        self.x0.copy_from_slice(&self.x_start);
        self.v0.copy_from_slice(&self.v_start);
        let e = self.error_norm(m, s);
        report.error_estimate = if e.is_finite() { e } else { f64::MAX };
        report
    }

    /// The weighted RMS norm of the estimated local error (ex, ev) (Hairer, Norsett &
    /// Wanner, Solving ODEs I, 2nd ed., II.4 (4.11)):
    ///   sqrt(1/N sum_i (e_i / sc_i)^2),  sc_i = atol + rtol max(|y0_i|, |y1_i|),
    /// y = (x, v) coordinate by coordinate, y0 the step's start (x0, v0), y1 its result,
    /// N the free coordinates (two per unconstrained direction of each particle: a pinned
    /// particle counts none, one on a line two). Every error vector is filtered, so the
    /// constrained coordinates add nothing to the sum.
    fn error_norm(&self, m: &Model, s: &State) -> f64 {
        let Tolerances { atol, rtol } = self.tolerances;
        // Each coordinate's (ex / sc, ev / sc), summed as squares divided by `scale`.
        let sum_over = |scale: f64| {
            let mut sum = 0.0;
            let mut big = 0.0f64;
            for i in 0..s.len() {
                for c in 0..3 {
                    let sx = atol + rtol * self.x0[i][c].abs().max(s.x[i][c].abs());
                    let sv = atol + rtol * self.v0[i][c].abs().max(s.v[i][c].abs());
                    let (rx, rv) = (self.ex[i][c] / sx, self.ev[i][c] / sv);
                    big = big.max(rx.abs()).max(rv.abs());
                    sum += (rx / scale).powi(2) + (rv / scale).powi(2);
                }
            }
            (sum, big)
        };
        let (mut sum, big) = sum_over(1.0);
        // Squares past f64's range (an error of 1e-140 against atol = 1e-300) or below its
        // normal numbers:
        // the same norm scaled by the largest ratio (the common case keeps its bits).
        let mut scale = 1.0;
        if (sum.is_infinite() || (sum < f64::MIN_POSITIVE && big > 0.0)) && big.is_finite() {
            scale = big;
            sum = sum_over(scale).0;
        }
        let removed: f64 = m
            .constraints
            .constrained()
            .map(|(_, f)| 3.0 - f.trace())
            .sum();
        let free = 2.0 * (3.0 * s.len() as f64 - removed);
        if free > 0.5 {
            scale * (sum / free).sqrt()
        } else {
            0.0
        }
    }

    /// (ex, ev) = y1 - y0 - h/2 (F(y0) + F(y1)): the step's difference from the trapezoidal
    /// rule through its own end point, F(y) = (v, S M^-1 f). The trapezoidal rule is of
    /// order 2 (its local error O(h^3)) for any end point accurate to O(h^2), so for a
    /// first-order method this is its local error to leading order (the estimate of
    /// explicit Euler is Heun's, Hairer, Norsett & Wanner I, II.4). Needs a0 (the
    /// acceleration at y0) and x0, v0; evaluates a1 at y1.
    fn trapezoid_difference(&mut self, m: &Model, s: &State, h: f64, helper: Option<&mut Helper>) {
        self.f.fill(Vec3::zeros());
        let potential = m.effects.add_force_and_potential_on(s, &mut self.f, helper);
        for ((a, fi), mass) in self.a1.iter_mut().zip(&self.f).zip(&s.mass) {
            *a = fi / *mass;
        }
        m.constraints.filter(&mut self.a1);
        self.end_potential = Some(potential);
        for i in 0..s.len() {
            self.ex[i] = s.x[i] - self.x0[i] - (self.v0[i] + s.v[i]) * (0.5 * h);
            self.ev[i] = s.v[i] - self.v0[i] - (self.a0[i] + self.a1[i]) * (0.5 * h);
        }
        m.constraints.filter(&mut self.ex);
        m.constraints.filter(&mut self.ev);
    }

    /// a = S M^-1 f(s), into `out`, using `f` as scratch.
    fn acceleration(m: &Model, s: &State, f: &mut [Vec3], out: &mut [Vec3]) {
        f.fill(Vec3::zeros());
        m.effects.add_force(s, f);
        for ((a, fi), mass) in out.iter_mut().zip(f.iter()).zip(&s.mass) {
            *a = fi / *mass;
        }
        m.constraints.filter(out);
    }
}
fn absorb_solve(r: &mut StepReport, s: &SolveStats) {
    r.iterations += s.iterations;
    r.residual = s.residual;
    r.converged &= s.converged;
    r.at_rounding_floor |= s.at_rounding_floor;
    r.non_finite_solve |= s.non_finite();
    r.setup_seconds += s.setup_seconds;
}
