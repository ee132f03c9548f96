//! The explicit integrators: `explicit-euler`, `symplectic-euler` and `rk4` evaluate forces
//! only (no matrix, no solve); a constrained particle's acceleration is filtered (S a), so
//! hard constraints hold for them too. Their speed limit is the stiffest mode's: on
//! x' = -k x explicit Euler oscillates for h > 1/k and explodes for h > 2/k
//! (`IntegratorKind::stable_step` gives each method's limit).

use super::*;

impl Integrator {
    pub(super) fn explicit_euler(
        &mut self,
        m: &Model,
        s: &mut State,
        h: f64,
        symplectic: bool,
    ) -> StepReport {
        let t = self.clock.mark();
        self.x0.copy_from_slice(&s.x);
        self.v0.copy_from_slice(&s.v);
        Self::acceleration(m, s, &mut self.f, &mut self.a0);
        for ((x, v), a) in s.x.iter_mut().zip(s.v.iter_mut()).zip(&self.a0) {
            if symplectic {
                *v += a * h;
                *x += *v * h;
            } else {
                *x += *v * h;
                *v += a * h;
            }
        }
        // The estimate: the difference from Heun's (trapezoidal) step through this end
        // point, one more force evaluation.
        self.trapezoid_difference(m, s, h, None);
        explicit_report(t)
    }

    pub(super) fn rk4(&mut self, m: &Model, s: &mut State, h: f64) -> StepReport {
        let t = self.clock.mark();
        self.stage.mass.copy_from_slice(&s.mass);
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
        self.x0.copy_from_slice(&s.x);
        self.v0.copy_from_slice(&s.v);
        for i in 0..s.len() {
            s.x[i] += (self.kx[0][i] + (self.kx[1][i] + self.kx[2][i]) * 2.0 + self.kx[3][i]) * c;
            s.v[i] += (self.kv[0][i] + (self.kv[1][i] + self.kv[2][i]) * 2.0 + self.kv[3][i]) * c;
        }
        // The estimate: the embedded third-order formula with a fifth, first-same-as-last
        // stage k5 = F(y1), b_hat = (1/6, 1/3, 1/3, 0, 1/6) (it meets the four conditions of
        // order 3 and not those of order 4; Hairer, Norsett & Wanner I, II.4 on embedded
        // formulas): y1 - y1_hat = h/6 (k4 - k5).
        Self::acceleration(m, s, &mut self.f, &mut self.a1);
        for i in 0..s.len() {
            self.ex[i] = (self.kx[3][i] - s.v[i]) * c;
            self.ev[i] = (self.kv[3][i] - self.a1[i]) * c;
        }
        m.constraints.filter(&mut self.ex);
        m.constraints.filter(&mut self.ev);
        explicit_report(t)
    }
}

fn explicit_report(t: Mark) -> StepReport {
    StepReport {
        converged: true,
        solve_seconds: t.elapsed(),
        ..Default::default()
    }
}
