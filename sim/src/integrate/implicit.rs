//! Implicit: one family. The unknown is v1, with x1 = x_hat + gamma v1 and
//!   M (v1 - v_hat) = gamma f(x1, v1).
//! Backward Euler: gamma = h, x_hat = x0, v_hat = v0. BDF2: gamma = 2h/3,
//! x_hat = (4 x0 - x_prev)/3, v_hat = (4 v0 - v_prev)/3 (second order and L-stable: stiff modes
//! are damped as by backward Euler, which implicit midpoint does not do; see docs/architecture.md);
//! after a change of h by w = h/h_prev <= 2 the variable-step form (see `Integrator::begin`).
//!
//! `implicit-euler` is the seed's linearised step: one solve of
//!   (M - gamma D - gamma^2 K) dv = M (v_hat - v0) + gamma (f0 + gamma K w),  w = (x_hat - x0)/gamma + v0,
//! which for backward Euler is Baraff & Witkin's (M - h D - h^2 K) dv = h (f0 + h K v0).
//!
//! This file: the family's unknowns at a step's start and its history at the end
//! (`Integrator::begin`, `Integrator::end`), BDF2's step-ratio limit and error constants,
//! and the linearised step with its warm start. The exact solve of the same equation is
//! `newton.rs`.

use super::*;

/// The largest step ratio h / h_prev at which BDF2 keeps its history: variable-step BDF2 is
/// zero-stable for ratios below 1 + sqrt(2) (Hairer, Norsett & Wanner I, III.5); above 2 the
/// step restarts with backward Euler.
pub const BDF2_MAX_RATIO: f64 = 2.0;

/// The seed's step's warm start after two steps of the same h in a row: the last dv plus
/// this share of its change from the one before, dv + c (dv - dv_prev). dv is h times the
/// step's mean acceleration, which a smooth motion changes steadily from step to step, so the
/// trend is a better guess than the last value; but each dv also carries its solve's error
/// (up to the tolerance, 1e-2 of it on the shipped cloth), which a full linear extrapolation
/// (c = 1) doubles. The step still ends at its solve's tolerance; the start decides how many
/// iterations that takes, and where within the tolerance the solve lands. Measured (CG
/// iterations a step of cloth-100 at the scene's tolerance, `KEEL_BENCH_STEPS=100`, after
/// the 30 warm-up steps, docs/performance.md, 2026-12-24):
/// at 32 x 32 c = 0: 1.42, 0.25: 1.28, 0.5: 1.15, 0.75: 1.16; at 100 x 100 2.01, 1.85, 1.82,
/// 1.83; c = 1 was worse than 0.5 at both.
pub const WARM_EXTRAPOLATION: f64 = 0.5;

/// (P, C) of the variable-step BDF2 at ratio w: y(h) - y_p = P h^3 y''' for its predictor,
/// y(h) - y1 = C h^3 y''' for BDF2 itself.
pub fn bdf2_error_constants(w: f64) -> (f64, f64) {
    let p = (1.0 + 1.0 / w) / 6.0;
    let c = 1.0 / 6.0 - 1.0 / (6.0 * w * (1.0 + 2.0 * w)) - (1.0 + w) / (2.0 * (1.0 + 2.0 * w));
    (p, c)
}

impl Integrator {
    /// Saves (x0, v0) and forms x_hat, v_hat; returns gamma (BDF2 only with a history of the
    /// same h, else backward Euler).
    pub(super) fn begin(&mut self, s: &State, h: f64, bdf2: bool) -> f64 {
        self.x0.copy_from_slice(&s.x);
        self.v0.copy_from_slice(&s.v);
        self.bdf2_ratio = None;
        match (bdf2, self.prev_h) {
            (true, Some(hp)) if hp == h => {
                self.bdf2_ratio = Some(1.0);
                for i in 0..s.len() {
                    self.x_hat[i] = (self.x0[i] * 4.0 - self.x_prev[i]) / 3.0;
                    self.v_hat[i] = (self.v0[i] * 4.0 - self.v_prev[i]) / 3.0;
                }
                2.0 * h / 3.0
            }
            (true, Some(hp)) if hp > 0.0 && h / hp <= BDF2_MAX_RATIO => {
                // Variable-step BDF2, w = h / h_prev: the quadratic through y_prev, y0, y1
                // with its slope at t1 equal to F(y1):
                //   y1 - (1+w)^2/(1+2w) y0 + w^2/(1+2w) y_prev = h (1+w)/(1+2w) F(y1)
                // (Hairer, Norsett & Wanner I, III.5), the same form with
                // gamma = h (1+w)/(1+2w).
                let w = h / hp;
                self.bdf2_ratio = Some(w);
                let d = 1.0 + 2.0 * w;
                let (a, b) = ((1.0 + w) * (1.0 + w) / d, w * w / d);
                for i in 0..s.len() {
                    self.x_hat[i] = self.x0[i] * a - self.x_prev[i] * b;
                    self.v_hat[i] = self.v0[i] * a - self.v_prev[i] * b;
                }
                h * (1.0 + w) / d
            }
            _ => {
                self.x_hat.copy_from_slice(&self.x0);
                self.v_hat.copy_from_slice(&self.v0);
                h
            }
        }
    }

    /// Keeps this step's start as BDF2's history.
    pub(super) fn end(&mut self, h: f64) {
        self.x_prev.copy_from_slice(&self.x0);
        self.v_prev.copy_from_slice(&self.v0);
        self.prev_h = Some(h);
    }

    /// The seed's linearised step (`implicit-euler`): one solve about (x0, v0), warm-started
    /// from the last steps' dv (see [`WARM_EXTRAPOLATION`]).
    pub(super) fn linearised(
        &mut self,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
    ) -> StepReport {
        let mut report = StepReport {
            converged: true,
            ..Default::default()
        };
        // Backward Euler's x_hat = x0 and v_hat = v0 (begin without BDF2), so w = v0 and
        // M (v_hat - v0) = 0: the start is copied once and read in their place.
        self.x0.copy_from_slice(&s.x);
        self.v0.copy_from_slice(&s.v);
        self.bdf2_ratio = None;
        let gamma = h;
        let t = self.clock.mark();
        assemble_on(
            m.effects,
            s,
            gamma,
            Some(&self.v0),
            None,
            Projection::Clamp,
            Reuse::Fresh,
            matrix,
            &mut self.f,
            &mut self.dfdx_w,
            solver.helper(),
        );
        for i in 0..s.len() {
            self.b[i] = (self.f[i] + self.dfdx_w[i] * gamma) * gamma;
        }
        let t_solve = self.clock.mark();
        report.assemble_seconds += t.until(t_solve);
        // The warm start: after two steps of this h in a row, the last dv extrapolated
        // (see [`WARM_EXTRAPOLATION`]); else the last dv as it is.
        let extrapolate = self.linear_run >= 2 && self.linear_h == h;
        for (d, p) in self.dv.iter_mut().zip(self.dv_prev.iter_mut()) {
            let last = *d;
            if extrapolate {
                *d = last + (last - *p) * WARM_EXTRAPOLATION;
            }
            *p = last;
        }
        let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.dv);
        if self.linear_run > 0 && self.linear_h == h {
            self.linear_run = self.linear_run.saturating_add(1);
        } else {
            self.linear_run = 1;
            self.linear_h = h;
        }
        report.solve_seconds += t_solve.elapsed();
        absorb_solve(&mut report, &stats);
        report.newton_iterations = 1;
        // f is f(x0, v0): the acceleration at the start, for the estimate.
        for i in 0..s.len() {
            self.a0[i] = self.f[i] / s.mass[i];
        }
        m.constraints.filter(&mut self.a0);
        // v1 = v0 + dv, x1 = x0 + h v1 ([`Integrator::update`] with x_hat = x0).
        for i in 0..s.len() {
            s.v[i] = self.v0[i] + self.dv[i];
            s.x[i] = self.x0[i] + s.v[i] * gamma;
        }
        self.trapezoid_difference(m, s, h, solver.helper());
        self.end(h);
        report
    }
}
