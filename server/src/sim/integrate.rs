//! The integrators, behind one interface: [`Integrator::step`] advances the state by h.
//!
//! Explicit: `explicit-euler`, `symplectic-euler`, `rk4` evaluate forces only; a constrained
//! particle's acceleration is filtered (S a), so hard constraints hold for them too.
//! Implicit: one family. The unknown is v1, with x1 = x_hat + gamma v1 and
//!   M (v1 - v_hat) = gamma f(x1, v1).
//! Backward Euler: gamma = h, x_hat = x0, v_hat = v0. BDF2: gamma = 2h/3,
//! x_hat = (4 x0 - x_prev)/3, v_hat = (4 v0 - v_prev)/3 (second order and L-stable: stiff modes
//! are damped as by backward Euler, which implicit midpoint does not do; see docs/architecture.md).
//! `implicit-euler` is the seed's linearised step: one solve of
//!   (M - gamma D - gamma^2 K) dv = M (v_hat - v0) + gamma (f0 + gamma K w),  w = (x_hat - x0)/gamma + v0,
//! which for backward Euler is Baraff & Witkin's (M - h D - h^2 K) dv = h (f0 + h K v0).
//! `implicit-newton` and `bdf2` go on with Newton iterations on the residual
//! g = M (v1 - v_hat) - gamma f(x1, v1) until ||S g|| <= tol ||S b||.

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::assemble::assemble;
use super::constraints::Constraints;
use super::effects::EffectSet;
use super::matrix::BlockMatrix;
use super::solve::{LinearSolver, SolveStats};
use super::{State, StepReport, Vec3};

#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize, Hash)]
#[serde(rename_all = "kebab-case")]
pub enum IntegratorKind {
    ExplicitEuler,
    SymplecticEuler,
    Rk4,
    ImplicitEuler,
    ImplicitNewton,
    Bdf2,
}

impl IntegratorKind {
    pub const ALL: [IntegratorKind; 6] = [
        IntegratorKind::ExplicitEuler,
        IntegratorKind::SymplecticEuler,
        IntegratorKind::Rk4,
        IntegratorKind::ImplicitEuler,
        IntegratorKind::ImplicitNewton,
        IntegratorKind::Bdf2,
    ];

    pub fn name(self) -> &'static str {
        match self {
            IntegratorKind::ExplicitEuler => "explicit-euler",
            IntegratorKind::SymplecticEuler => "symplectic-euler",
            IntegratorKind::Rk4 => "rk4",
            IntegratorKind::ImplicitEuler => "implicit-euler",
            IntegratorKind::ImplicitNewton => "implicit-newton",
            IntegratorKind::Bdf2 => "bdf2",
        }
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
}

/// Settings of the Newton loop (implicit-newton, bdf2).
#[derive(Clone, Copy, Debug)]
pub struct NewtonSettings {
    pub tolerance: f64,
    pub max_iterations: u32,
}

pub struct Integrator {
    pub kind: IntegratorKind,
    pub newton: NewtonSettings,
    f: Vec<Vec3>,
    dfdx_w: Vec<Vec3>,
    w: Vec<Vec3>,
    b: Vec<Vec3>,
    dv: Vec<Vec3>,
    delta: Vec<Vec3>,
    x0: Vec<Vec3>,
    v0: Vec<Vec3>,
    x_hat: Vec<Vec3>,
    v_hat: Vec<Vec3>,
    /// The state one step back, and the h it was stepped with (BDF2's history).
    x_prev: Vec<Vec3>,
    v_prev: Vec<Vec3>,
    prev_h: Option<f64>,
    stage: State,
    kx: [Vec<Vec3>; 4],
    kv: [Vec<Vec3>; 4],
}

impl Integrator {
    pub fn new(kind: IntegratorKind, newton: NewtonSettings, s: &State) -> Self {
        let z = vec![Vec3::zeros(); s.len()];
        Integrator {
            kind,
            newton,
            f: z.clone(),
            dfdx_w: z.clone(),
            w: z.clone(),
            b: z.clone(),
            dv: z.clone(),
            delta: z.clone(),
            x0: z.clone(),
            v0: z.clone(),
            x_hat: z.clone(),
            v_hat: z.clone(),
            x_prev: z.clone(),
            v_prev: z.clone(),
            prev_h: None,
            stage: s.clone(),
            kx: [z.clone(), z.clone(), z.clone(), z.clone()],
            kv: [z.clone(), z.clone(), z.clone(), z],
        }
    }

    /// Forgets the history (BDF2) and the warm start: after a reset, a load or a refused step.
    pub fn forget(&mut self) {
        self.prev_h = None;
        self.dv.fill(Vec3::zeros());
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
        match self.kind {
            IntegratorKind::ExplicitEuler => self.explicit_euler(m, s, h, false),
            IntegratorKind::SymplecticEuler => self.explicit_euler(m, s, h, true),
            IntegratorKind::Rk4 => self.rk4(m, s, h),
            IntegratorKind::ImplicitEuler => self.implicit(m, solver, matrix, s, h, false, false),
            IntegratorKind::ImplicitNewton => self.implicit(m, solver, matrix, s, h, false, true),
            IntegratorKind::Bdf2 => self.implicit(m, solver, matrix, s, h, true, true),
        }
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

    fn explicit_euler(&mut self, m: &Model, s: &mut State, h: f64, symplectic: bool) -> StepReport {
        let t = Instant::now();
        Self::acceleration(m, s, &mut self.f, &mut self.kv[0]);
        for ((x, v), a) in s.x.iter_mut().zip(s.v.iter_mut()).zip(&self.kv[0]) {
            if symplectic {
                *v += a * h;
                *x += *v * h;
            } else {
                *x += *v * h;
                *v += a * h;
            }
        }
        explicit_report(t)
    }

    fn rk4(&mut self, m: &Model, s: &mut State, h: f64) -> StepReport {
        let t = Instant::now();
        self.kx[0].copy_from_slice(&s.v);
        Self::acceleration(m, s, &mut self.f, &mut self.kv[0]);
        for (stage, c) in [(1, 0.5 * h), (2, 0.5 * h), (3, h)] {
            for i in 0..s.len() {
                self.stage.x[i] = s.x[i] + self.kx[stage - 1][i] * c;
                self.stage.v[i] = s.v[i] + self.kv[stage - 1][i] * c;
            }
            self.kx[stage].copy_from_slice(&self.stage.v);
            Self::acceleration(m, &self.stage, &mut self.f, &mut self.kv[stage]);
        }
        let c = h / 6.0;
        for i in 0..s.len() {
            s.x[i] += (self.kx[0][i] + (self.kx[1][i] + self.kx[2][i]) * 2.0 + self.kx[3][i]) * c;
            s.v[i] += (self.kv[0][i] + (self.kv[1][i] + self.kv[2][i]) * 2.0 + self.kv[3][i]) * c;
        }
        explicit_report(t)
    }

    #[allow(clippy::too_many_arguments)]
    fn implicit(
        &mut self,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
        bdf2: bool,
        newton: bool,
    ) -> StepReport {
        let mut report = StepReport {
            converged: true,
            ..Default::default()
        };
        self.x0.copy_from_slice(&s.x);
        self.v0.copy_from_slice(&s.v);
        let gamma = if bdf2 && self.prev_h == Some(h) {
            for i in 0..s.len() {
                self.x_hat[i] = (self.x0[i] * 4.0 - self.x_prev[i]) / 3.0;
                self.v_hat[i] = (self.v0[i] * 4.0 - self.v_prev[i]) / 3.0;
            }
            2.0 * h / 3.0
        } else {
            self.x_hat.copy_from_slice(&self.x0);
            self.v_hat.copy_from_slice(&self.v0);
            h
        };
        for i in 0..s.len() {
            self.w[i] = (self.x_hat[i] - self.x0[i]) / gamma + self.v0[i];
        }

        // The linearised step about (x0, v0).
        let t = Instant::now();
        assemble(
            m.effects,
            s,
            gamma,
            Some(&self.w),
            matrix,
            &mut self.f,
            &mut self.dfdx_w,
        );
        for i in 0..s.len() {
            self.b[i] = (self.v_hat[i] - self.v0[i]) * s.mass[i]
                + (self.f[i] + self.dfdx_w[i] * gamma) * gamma;
        }
        let t_solve = Instant::now();
        report.assemble_seconds += (t_solve - t).as_secs_f64();
        let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.dv);
        report.solve_seconds += t_solve.elapsed().as_secs_f64();
        absorb_solve(&mut report, &stats);
        report.newton_iterations = 1;
        self.update(s, gamma);

        if newton {
            let mut scale = m.constraints.filtered_norm(&self.b);
            if scale == 0.0 {
                scale = f64::MIN_POSITIVE;
            }
            let mut newton_converged = false;
            loop {
                let t = Instant::now();
                assemble(
                    m.effects,
                    s,
                    gamma,
                    None,
                    matrix,
                    &mut self.f,
                    &mut self.dfdx_w,
                );
                // Right-hand side -g = gamma f - M (v1 - v_hat).
                for i in 0..s.len() {
                    self.b[i] = self.f[i] * gamma - (s.v[i] - self.v_hat[i]) * s.mass[i];
                }
                report.assemble_seconds += t.elapsed().as_secs_f64();
                let g = m.constraints.filtered_norm(&self.b);
                report.residual = g / scale;
                if g <= self.newton.tolerance * scale {
                    newton_converged = true;
                    break;
                }
                if report.newton_iterations >= self.newton.max_iterations || !g.is_finite() {
                    break;
                }
                let t_solve = Instant::now();
                self.delta.fill(Vec3::zeros());
                let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.delta);
                report.solve_seconds += t_solve.elapsed().as_secs_f64();
                report.iterations += stats.iterations;
                report.converged &= stats.converged;
                report.at_rounding_floor |= stats.at_rounding_floor;
                report.setup_seconds += stats.setup_seconds;
                report.newton_iterations += 1;
                for i in 0..s.len() {
                    self.dv[i] += self.delta[i];
                }
                self.update(s, gamma);
            }
            report.converged &= newton_converged;
        }

        self.x_prev.copy_from_slice(&self.x0);
        self.v_prev.copy_from_slice(&self.v0);
        self.prev_h = Some(h);
        report
    }

    /// v1 = v0 + dv, x1 = x_hat + gamma v1.
    fn update(&mut self, s: &mut State, gamma: f64) {
        for i in 0..s.len() {
            s.v[i] = self.v0[i] + self.dv[i];
            s.x[i] = self.x_hat[i] + s.v[i] * gamma;
        }
    }
}

fn explicit_report(t: Instant) -> StepReport {
    StepReport {
        converged: true,
        solve_seconds: t.elapsed().as_secs_f64(),
        ..Default::default()
    }
}

fn absorb_solve(r: &mut StepReport, s: &SolveStats) {
    r.iterations += s.iterations;
    r.residual = s.residual;
    r.converged &= s.converged;
    r.at_rounding_floor |= s.at_rounding_floor;
    r.setup_seconds += s.setup_seconds;
}
