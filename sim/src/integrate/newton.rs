//! `implicit-newton` and `bdf2` solve the same equation exactly, as a minimisation (Martin et
//! al. 2011; Gast et al. 2015): v1 minimises the incremental potential
//!   E(v) = 1/2 (v - v_hat)^T M (v - v_hat) + U(x_hat + gamma v) + gamma D(v),
//! U the effects' potential, D(v) = 1/2 v^T C(x0) v the damping's dissipation potential with
//! its geometry frozen at the step's start (so the damping force is -C(x0) v, and E exists).
//! grad E = M (v - v_hat) - gamma f = g, the residual above; the Hessian is the system matrix
//! A = M + gamma C + gamma^2 K with each effect's K projected to positive semi-definite (a
//! spring's transverse eigenvalue k (1 - L/l) clamped at 0 under compression), so A is SPD at
//! any stiffness and the Newton direction -A^-1 g descends. A backtracking (Armijo) line
//! search on E accepts only iterates that lower E: the step cannot gain energy through the
//! linearisation, however stiff the scene or large h. The inner solve is the scene's (filtered
//! PCG, multigrid or Cholesky) with an Eisenstat-Walker forcing term (the relative tolerance
//! of solve k is min(scene tolerance, ||S g_k|| / ||S g_0||)), so the iteration converges
//! quadratically. Where E's exact Hessian is indefinite (PCG meets p^T A p <= 0: a cloth that
//! buckles) the step is the projected Hessian's plus that direction of negative curvature,
//! scaled to the step's M-norm and turned downhill, so Newton leaves a saddle of E instead of
//! creeping along it; the exact Hessian is tried again once a projected step is taken whole.
//! Stiff springs that rotate defeat the plain line search: Newton's direction is tangent to
//! the circle a stiff spring may move on, so the full step stretches the spring by |d|^2/2l
//! and E rises by k times its square; backtracking then creeps (alpha ~ 1e-4 on a 1e10 N/m
//! chain at h = 1 s, a few centi-joules of E per iteration, unconverged after 30). So when
//! the full step is refused, a watchdog step (Chamberlain et al. 1982; the second-order
//! correction against the Maratos effect) is tried first: one more Newton step c from
//! v + delta, with its own assembly, and v + delta + c is accepted if E there is below the
//! Armijo bound of delta; else the backtracking goes on along delta as before. And once a
//! line search has cut, the next steps are Levenberg-Marquardt damped in the mass metric,
//! (A + mu M) delta = -g (a trust region in the kinetic-energy norm, `DAMPING_GROWTH`): the
//! damping shortens the rotation (soft, inertial directions) and leaves the correction along
//! a stiff spring (where A is stiff) whole, which the line search cannot do; mu falls tenfold
//! after each full step and convergence is only judged on undamped steps.
//! It stops when the undamped Newton decrement lambda^2 = -g . delta has fallen to
//! `newton_tolerance` times a reference (the full step is then taken if the line search
//! takes it whole, else the iterate is kept: E cannot tell that step's decrease from its
//! rounding), when lambda^2 / 2 is at the rounding floor of E, when the Newton step is below
//! the resolution of the unknown (it moves no particle
//! by more than a few eps of |x_hat| + gamma |v|, the rounding of x = x_hat + gamma v itself),
//! or when g = 0 exactly (no solve at all). After an inner solve that stopped short of its
//! tolerance (a capped PCG), these tests take lambda^2 + |delta . r| + 2 r^T M^-1 r, r the
//! solve's residual, for lambda^2: the decrement's possible error is counted, since
//! g^T A^-1 g = lambda^2 + delta . r + r^T A^-1 r and the projected Hessian has A >= M / 2;
//! a step below the resolution whose sum is above the tolerance is unconverged. (With 1e-9
//! kg particles r^T M^-1 r can be far above lambda^2: docs/performance.md, "the breakdown
//! rule".) (A test of ||S g|| against a rounding floor of g was dropped: that floor is set
//! by the stiff directions, gamma k eps |x|, while a 1e-9 kg particle's soft direction can
//! hold a residual below it that is still far from solved.)
//! The reference is the smaller of the first decrement and twice the magnitude of E's terms
//! with the particles left at x0: the first iterate x_hat + gamma v0 of a stiff scene at a
//! long step can stretch its springs to E = 1e10 J for a step whose energies are 1e1 J, and
//! 1e-10 of that first decrement is not a converged step.
//! Where this is not enough (k = 1e12 N/m at h = 1 s; docs/stability.md, Limitations): the
//! transverse stiffness k (1 - L/l) is the iterate's own, ~0 near rest length, so the
//! iterate crawls along E's curved valley, and with 1e-9 kg masses A's condition exceeds
//! 1/eps while the springs are slack.
//! Limit cases: E is bounded below (the inertia term grows quadratically, gravity and constant
//! forces linearly), so the line search always finds a decrease unless the direction is not
//! one (an inner solve that failed): then the step is reported unconverged and the guards
//! take over (`super::Simulation::step`).

use super::*;

/// Armijo's sufficient-decrease constant of the line search.
const ARMIJO: f64 = 1e-4;
/// How often a Newton step goes back from the projected Hessian to the exact one.
const EXACT_RETRIES: u32 = 4;
/// How far the line search lengthens a step along a direction of negative curvature.
const MAX_EXPANSION: f64 = 1048576.0;
/// Halvings of the line search before it gives up (a step of 2^-40 of Newton's).
const MAX_HALVINGS: u32 = 40;
/// Levenberg-Marquardt damping of the Newton step in the mass metric, (A + mu M) delta = -g:
/// after a line search that had to cut to alpha, mu grows to max(10 mu, alpha^-1/2); after a
/// full step it falls tenfold, to 0 below 1/10. A trust region in the kinetic-energy norm:
/// a stiff spring that rotates keeps its Newton correction along its length (where A is
/// stiff, mu M changes nothing) while the rotation, along the soft inertial directions, is
/// shortened, which the line search cannot do (it shortens both). Convergence is only judged
/// on undamped steps.
const DAMPING_GROWTH: f64 = 10.0;
/// Rounding floors: a few eps of the magnitudes a quantity is computed from.
const FLOOR_EPS: f64 = 16.0 * f64::EPSILON;

impl Integrator {
    /// Backward Euler (or BDF2) as the minimisation of E (see the module's header).
    pub(super) fn newton(
        &mut self,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        h: f64,
        bdf2: bool,
    ) -> StepReport {
        let mut report = StepReport::default();
        let gamma = self.begin(s, h, bdf2);
        // The acceleration at the start, for the estimate.
        Self::acceleration(m, s, &mut self.f, &mut self.a0);
        self.stage.mass.copy_from_slice(&s.mass);
        // The first iterate: v = v0, x = x_hat + gamma v0.
        self.dv.fill(Vec3::zeros());
        self.update(s, gamma);
        let (mut e, mut e_mag) = self.incremental_potential(m, Trial::Current(&s.v), gamma);
        // The step's energy scale: the magnitude of E's terms with the particles where they
        // are (x = x0). The decrement is judged against the smaller of its first value and
        // twice this: a first iterate that carries a stiff scene's motion on over a long step
        // can stretch its springs to E = 1e10 J for a step whose energies are 1e1 J, and a
        // decrement 1e-10 of that first one would still be 1 J.
        for i in 0..s.len() {
            self.delta[i] = (self.x0[i] - self.x_hat[i]) / gamma - self.v0[i];
        }
        m.constraints.filter(&mut self.delta);
        let energy_scale = 2.0 * self.incremental_potential(m, Trial::Along(1.0), gamma).1;
        let base_tolerance = solver.tolerance();
        let (mut g0, mut lambda0) = (0.0, 0.0);
        let mut converged = false;
        // The exact Hessian first (near a minimum it is positive definite, and Newton
        // quadratic); the projected one once a solve with the exact one finds no descent
        // direction (E has negative curvature there: a cloth that folds). The projected
        // Hessian is not E's, so with it Newton converges only linearly: once a projected
        // iteration takes its full step (the iterate is near the minimum, where E's own
        // Hessian is positive definite again) the exact one is tried again, at most
        // EXACT_RETRIES times a step (each failed try costs one truncated solve).
        let mut exact = true;
        let mut exact_tries = 0;
        let mut have_curvature = false;
        // Levenberg-Marquardt damping in the mass metric: the step solves (A + mu M) delta =
        // -g (see DAMPING_GROWTH). 0 until a line search has to cut.
        let mut damping = 0.0;
        loop {
            let t = self.clock.mark();
            assemble_on(
                m.effects,
                s,
                gamma,
                None,
                Some(&self.x0),
                if exact {
                    Projection::Exact
                } else {
                    Projection::Share(m.inertia_share)
                },
                Reuse::Fresh,
                matrix,
                &mut self.f,
                &mut self.dfdx_w,
                solver.helper(),
            );
            // b = -g = gamma f - M (v - v_hat).
            for i in 0..s.len() {
                self.b[i] = self.f[i] * gamma - (s.v[i] - self.v_hat[i]) * s.mass[i];
            }
            report.assemble_seconds += t.elapsed();
            let g = m.constraints.filtered_norm(&self.b);
            if !g.is_finite() || !e.is_finite() {
                // The gradient's norm or the energy overflows f64 (a force of 1e300 N): no
                // step can be computed, and the state stays where it was; the guards judge
                // that as non-finite (`StepReport::non_finite_solve`), not as unconverged.
                report.non_finite_solve = true;
                break;
            }
            if report.newton_iterations == 0 {
                g0 = g;
            }
            report.residual = if g0 > 0.0 { g / g0 } else { 0.0 };
            if g == 0.0 {
                // An exact equilibrium: nothing to solve.
                converged = true;
                break;
            }
            if report.newton_iterations >= self.newton.max_iterations {
                break;
            }
            // Eisenstat-Walker forcing: solve as accurately as the gradient has fallen.
            let forcing = if report.newton_iterations == 0 {
                base_tolerance
            } else {
                base_tolerance.min((g / g0).max(1e-14))
            };
            if damping > 0.0 {
                for i in 0..s.len() {
                    *matrix.diag_mut(i) += Sym3::diagonal(damping * s.mass[i]);
                }
            }
            solver.set_tolerance(forcing);
            let t_solve = self.clock.mark();
            self.delta.fill(Vec3::zeros());
            let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.delta);
            solver.set_tolerance(base_tolerance);
            report.solve_seconds += t_solve.elapsed();
            report.iterations += stats.iterations;
            report.setup_seconds += stats.setup_seconds;
            report.non_finite_solve |= stats.non_finite();
            report.newton_iterations += 1;
            // The Newton decrement: lambda^2 = -g . delta = delta^T A delta.
            let lambda2 = dot(&self.b, &self.delta);
            if lambda2 == 0.0 && stats.converged {
                converged = true;
                break;
            }
            let solved = stats.converged || stats.at_rounding_floor;
            report.solve_stopped_short |= !(solved || stats.negative_curvature);
            let failed = !(lambda2 > 0.0 && lambda2.is_finite() && solved);
            if failed && exact {
                // The exact Hessian is indefinite here (or the solve failed on it): project.
                // PCG's direction of negative curvature is kept: near a saddle of E (a cloth
                // about to buckle) the projected Newton step alone creeps away from it, the
                // step along that direction leaves it.
                exact = false;
                report.projected = true;
                have_curvature = false;
                if stats.negative_curvature {
                    if let Some(d) = solver.curvature_direction() {
                        self.curvature.copy_from_slice(d);
                        have_curvature = true;
                    }
                }
                continue;
            }
            // How far the decrement lambda^2 = b . delta (b = -g) may be below the iterate's
            // own, b^T A^-1 b = lambda^2 + delta . r + r^T A^-1 r with r = b - A delta the
            // solve's residual: 0 for a solve to its tolerance (the forcing term makes the
            // rest of the order of lambda^2 times it), else |delta . r| + 2 r^T M^-1 r. Here
            // A is the projected Hessian (an unconverged exact solve projects, above), and the
            // projection keeps a spring's negative stiffness to half of what its ends'
            // inertia shares carry (`keepable`, spring.rs), so A >= M / 2 and
            // r^T A^-1 r <= 2 r^T M^-1 r. An inexact Newton iteration whose solve stopped
            // short (a capped PCG) may still converge, but only with this counted: with 1e-9
            // kg particles r^T M^-1 r can be far above lambda^2.
            let unsure = if solved {
                0.0
            } else {
                match solver.residual() {
                    Some(r) => {
                        let rm: f64 = r
                            .iter()
                            .zip(&s.mass)
                            .map(|(r, m)| r.norm_squared() / m)
                            .sum();
                        dot(&self.delta, r).abs() + 2.0 * rm
                    }
                    None => f64::INFINITY,
                }
            };
            if !have_curvature && lambda2 > 0.0 && self.below_resolution(gamma) {
                if damping > 0.0 {
                    // Judged on Newton's own step only.
                    damping = 0.0;
                    continue;
                }
                // The Newton step moves no particle by more than the rounding of its position
                // x = x_hat + gamma v: E cannot judge it (its change is below E's rounding),
                // but v itself is resolved far finer, so a solved step is taken whole and
                // ends the iteration (left out, a particle falling from rest at h = 1e-8 s,
                // or at x = 1e12 m, kept v = 0 every step, each reported converged). After a
                // solve that stopped short, with the decrement's possible error above the
                // tolerance, the same state would give the same step again: unconverged.
                converged = solved || lambda2 + unsure <= self.newton.tolerance * lambda0;
                report.at_rounding_floor =
                    converged && lambda2 + unsure > self.newton.tolerance * lambda0;
                if solved {
                    self.take_whole(m, s, gamma);
                }
                break;
            }
            let projected_step = !exact;
            let mut lambda2 = lambda2;
            let mut combined = false;
            if have_curvature && lambda2 > 0.0 && lambda2.is_finite() {
                // delta + d, d the curvature direction scaled to delta's M-norm and turned
                // downhill (b = -g): a descent direction along which E curves down.
                have_curvature = false;
                let (mut dm, mut sm, mut bd) = (0.0, 0.0, 0.0);
                for i in 0..s.len() {
                    dm += s.mass[i] * self.curvature[i].norm_squared();
                    sm += s.mass[i] * self.delta[i].norm_squared();
                    bd += self.b[i].dot(&self.curvature[i]);
                }
                if dm > 0.0 && dm.is_finite() {
                    let scale = (sm / dm).sqrt() * if bd < 0.0 { -1.0 } else { 1.0 };
                    for i in 0..s.len() {
                        self.delta[i] += self.curvature[i] * scale;
                    }
                    lambda2 = dot(&self.b, &self.delta);
                    combined = true;
                }
            }
            if !(lambda2 > 0.0 && lambda2.is_finite()) {
                break; // not a descent direction: the inner solve failed
            }
            if lambda0 == 0.0 {
                lambda0 = if energy_scale > 0.0 {
                    lambda2.min(energy_scale)
                } else {
                    lambda2
                };
            }
            let e_floor = FLOOR_EPS * e_mag;
            // Backtracking line search on E from the full Newton step.
            let mut alpha = 1.0;
            let mut accepted = None;
            let mut corrected = false;
            let mut small = false;
            for cut in 0..=MAX_HALVINGS {
                let (e_new, mag_new) = self.incremental_potential(m, Trial::Along(alpha), gamma);
                if e_new <= e - ARMIJO * alpha * lambda2 + e_floor {
                    accepted = Some((e_new, mag_new));
                    break;
                }
                if cut == 0
                    && damping == 0.0
                    && !combined
                    && lambda2 + unsure <= self.newton.tolerance * lambda0
                {
                    // The iterate is converged already (its own decrement is within the
                    // tolerance); E cannot tell the step's decrease from its rounding.
                    small = true;
                    break;
                }
                if cut == 0 && !combined && report.newton_iterations < self.newton.max_iterations {
                    let target = e - ARMIJO * lambda2 + e_floor;
                    if let Some(found) =
                        self.corrected(m, solver, matrix, s, gamma, forcing, target, &mut report)
                    {
                        accepted = Some(found);
                        corrected = true;
                        break;
                    }
                }
                alpha *= 0.5;
                report.line_search_cuts += 1;
            }
            if combined && alpha == 1.0 {
                // Along a direction of negative curvature E falls faster the further one goes
                // (until the springs stiffen again): lengthen the step while E keeps falling.
                while let Some((e_best, _)) = accepted {
                    if alpha >= MAX_EXPANSION {
                        break;
                    }
                    let (e_new, mag_new) =
                        self.incremental_potential(m, Trial::Along(2.0 * alpha), gamma);
                    if e_new >= e_best - ARMIJO * alpha * lambda2 {
                        break;
                    }
                    alpha *= 2.0;
                    accepted = Some((e_new, mag_new));
                }
            }
            if small {
                converged = true;
                report.residual = (lambda2 + unsure) / lambda0;
                break;
            }
            let Some((e_new, mag_new)) = accepted else {
                if damping > 0.0 {
                    damping = 0.0;
                    continue;
                }
                // No decrease along delta: E is at its rounding floor (the decrease Newton
                // predicts is within a few times it: converged as far as E can tell; a
                // solved step is then taken whole, as below the resolution above, for v is
                // resolved where E is not), or delta is wrong (unconverged).
                converged = 0.5 * (lambda2 + unsure) <= 4.0 * e_floor;
                report.at_rounding_floor = converged;
                if converged && solved && !combined {
                    self.take_whole(m, s, gamma);
                }
                break;
            };
            for i in 0..s.len() {
                self.dv[i] += self.delta[i] * alpha;
            }
            if corrected {
                for i in 0..s.len() {
                    self.dv[i] += self.correction[i];
                }
            }
            self.update(s, gamma);
            (e, e_mag) = (e_new, mag_new);
            if projected_step && alpha == 1.0 && exact_tries < EXACT_RETRIES {
                exact = true;
                exact_tries += 1;
            }
            let undamped = damping == 0.0;
            if alpha < 1.0 && !combined {
                // The line search had to cut: damp the next steps (shorter along the soft,
                // inertial directions, whole along the stiff ones).
                damping = (damping * DAMPING_GROWTH).max(alpha.sqrt().recip());
            } else if alpha == 1.0 {
                // A full step (the watchdog's included). Near the solution, where a damped
                // decrement bounds the undamped one (for the projected Hessian, A >= M / 2,
                // so A + mu M <= (1 + 2 mu) A and g^T A^-1 g <= (1 + 2 mu) g^T (A + mu M)^-1 g)
                // within the tolerance, undamped at once (the factor was 1 + mu, from A >= M,
                // until 2026-12-24: the stability suite is the same with either).
                damping = if damping * DAMPING_GROWTH <= 1.0
                    || (1.0 + 2.0 * damping) * lambda2 <= self.newton.tolerance * lambda0
                {
                    0.0
                } else {
                    damping / DAMPING_GROWTH
                };
            }
            if undamped
                && ((alpha == 1.0
                    && !combined
                    && !corrected
                    && lambda2 + unsure <= self.newton.tolerance * lambda0)
                    || 0.5 * (lambda2 + unsure) <= e_floor)
            {
                // The step just taken was Newton's own and its decrement small: converged
                // (quadratically, the next decrement is of the order of its square).
                converged = true;
                report.residual = (lambda2 + unsure) / lambda0;
                break;
            }
        }
        report.converged = converged && s.is_finite();
        if let Some(w) = self.bdf2_ratio {
            // BDF2: Milne's device with the explicit predictor through y_prev and y0 with
            // slope F(y0), y_p = y0 + h F0 + w^2 (y_prev - y0 + h_prev F0) (the leapfrog
            // y_prev + 2 h F0 at w = 1), of order 2 like BDF2. Their local errors are
            // y(h) - y_p = P h^3 y''' with P = (1 + 1/w)/6, and y(h) - y1 = C h^3 y''' with
            // BDF2's error constant C = 1/6 - 1/(6w(1+2w)) - (1+w)/(2(1+2w)) (-2/9 at
            // w = 1), so y1 - y(h) = -C/(P - C) (y1 - y_p) to leading order: 2/5 (y1 - y_p)
            // at constant h (Hairer, Norsett & Wanner I, III.7 on Milne's device).
            let (p, c) = bdf2_error_constants(w);
            let factor = -c / (p - c);
            let hp = h / w;
            for i in 0..s.len() {
                let xp = self.x0[i]
                    + self.v0[i] * h
                    + (self.x_prev[i] - self.x0[i] + self.v0[i] * hp) * (w * w);
                let vp = self.v0[i]
                    + self.a0[i] * h
                    + (self.v_prev[i] - self.v0[i] + self.a0[i] * hp) * (w * w);
                self.ex[i] = (s.x[i] - xp) * factor;
                self.ev[i] = (s.v[i] - vp) * factor;
            }
            m.constraints.filter(&mut self.ex);
            m.constraints.filter(&mut self.ev);
        } else {
            self.trapezoid_difference(m, s, h, solver.helper());
        }
        self.end(h);
        report
    }

    /// The watchdog's corrected step, tried when the full Newton step delta is refused: a
    /// Newton step c from y = v + delta (its own assembly, projected Hessian, the same
    /// forcing), accepted as v + delta + c if E there meets `target` (the Armijo decrease of
    /// delta itself). Returns E and its magnitude there, with c in `correction`; the state is
    /// left at v either way.
    #[allow(clippy::too_many_arguments)]
    fn corrected(
        &mut self,
        m: &Model,
        solver: &mut LinearSolver,
        matrix: &mut BlockMatrix,
        s: &mut State,
        gamma: f64,
        forcing: f64,
        target: f64,
        report: &mut StepReport,
    ) -> Option<(f64, f64)> {
        for i in 0..s.len() {
            s.v[i] = self.v0[i] + self.dv[i] + self.delta[i];
            s.x[i] = self.x_hat[i] + s.v[i] * gamma;
        }
        let t = self.clock.mark();
        assemble_on(
            m.effects,
            s,
            gamma,
            None,
            Some(&self.x0),
            Projection::Share(m.inertia_share),
            Reuse::Fresh,
            matrix,
            &mut self.f,
            &mut self.dfdx_w,
            solver.helper(),
        );
        for i in 0..s.len() {
            self.b[i] = self.f[i] * gamma - (s.v[i] - self.v_hat[i]) * s.mass[i];
        }
        report.assemble_seconds += t.elapsed();
        let base_tolerance = solver.tolerance();
        solver.set_tolerance(forcing);
        let t_solve = self.clock.mark();
        self.correction.fill(Vec3::zeros());
        let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.correction);
        solver.set_tolerance(base_tolerance);
        report.solve_seconds += t_solve.elapsed();
        report.iterations += stats.iterations;
        report.setup_seconds += stats.setup_seconds;
        report.non_finite_solve |= stats.non_finite();
        report.newton_iterations += 1;
        report.solve_stopped_short |=
            !(stats.converged || stats.at_rounding_floor || stats.negative_curvature);
        let lambda2 = dot(&self.b, &self.correction);
        let mut found = None;
        if lambda2 > 0.0 && lambda2.is_finite() && (stats.converged || stats.at_rounding_floor) {
            for i in 0..s.len() {
                s.v[i] += self.correction[i];
            }
            let (e_new, mag_new) = self.incremental_potential(m, Trial::Current(&s.v), gamma);
            if e_new <= target {
                found = Some((e_new, mag_new));
            }
        }
        self.update(s, gamma);
        found
    }

    /// E(v) and the magnitude of its terms (for its rounding floor), at x = x_hat + gamma v.
    fn incremental_potential(&mut self, m: &Model, v: Trial, gamma: f64) -> (f64, f64) {
        let stage = &mut self.stage;
        let mut inertia = 0.0;
        let mut magnitude = 0.0;
        for i in 0..stage.len() {
            let vi = match v {
                Trial::Current(s) => s[i],
                Trial::Along(alpha) => self.v0[i] + self.dv[i] + self.delta[i] * alpha,
            };
            let mi = stage.mass[i];
            stage.v[i] = vi;
            stage.x[i] = self.x_hat[i] + vi * gamma;
            inertia += 0.5 * mi * (vi - self.v_hat[i]).norm_squared();
            magnitude += 0.5 * mi * (vi.norm_squared() + self.v_hat[i].norm_squared());
        }
        let u = m.effects.potential(stage);
        let d = gamma * m.effects.dissipation(stage, &self.x0);
        let e = inertia + u + d;
        (
            e,
            magnitude + m.effects.potential_magnitude(stage) + d.abs(),
        )
    }

    /// Whether the Newton step `delta` is below the resolution of the unknown: per particle,
    /// |delta_i| <= a few eps of |x_hat_i| / gamma + |v_i|, the velocity change that moves
    /// x_i = x_hat_i + gamma v_i by its own rounding.
    fn below_resolution(&self, gamma: f64) -> bool {
        (0..self.delta.len()).all(|i| {
            let v = self.v0[i] + self.dv[i];
            self.delta[i].norm() <= FLOOR_EPS * (self.x_hat[i].norm() / gamma + v.norm())
        })
    }

    /// The full Newton step delta, taken where E cannot judge it (at its rounding floor), if
    /// the gradient there is no larger than here: v is resolved where E is not, and the
    /// gradient judges the step at v's resolution (at k = 1e12 N/m the rounding of x alone
    /// can make the step's gradient larger: then it is not taken).
    fn take_whole(&mut self, m: &Model, s: &mut State, gamma: f64) {
        let here = self.gradient_norm(m, Trial::Along(0.0), gamma);
        let there = self.gradient_norm(m, Trial::Along(1.0), gamma);
        if there <= here {
            for i in 0..s.len() {
                self.dv[i] += self.delta[i];
            }
            self.update(s, gamma);
        }
    }

    /// ||S g|| at v0 + dv + alpha delta, the forces at its x (the damping's at that geometry:
    /// both ends of a comparison alike), with `correction` as the scratch buffer.
    fn gradient_norm(&mut self, m: &Model, v: Trial, gamma: f64) -> f64 {
        let stage = &mut self.stage;
        for i in 0..stage.len() {
            let vi = match v {
                Trial::Current(s) => s[i],
                Trial::Along(alpha) => self.v0[i] + self.dv[i] + self.delta[i] * alpha,
            };
            stage.v[i] = vi;
            stage.x[i] = self.x_hat[i] + vi * gamma;
        }
        let g = &mut self.correction;
        g.fill(Vec3::zeros());
        m.effects.add_force(stage, g);
        for (i, gi) in g.iter_mut().enumerate() {
            *gi = *gi * gamma - (stage.v[i] - self.v_hat[i]) * stage.mass[i];
        }
        m.constraints.filtered_norm(g)
    }

    /// v1 = v0 + dv, x1 = x_hat + gamma v1.
    fn update(&mut self, s: &mut State, gamma: f64) {
        for i in 0..s.len() {
            s.v[i] = self.v0[i] + self.dv[i];
            s.x[i] = self.x_hat[i] + s.v[i] * gamma;
        }
    }
}

/// Where the incremental potential is evaluated: at the given velocities, or at
/// v0 + dv + alpha delta along the Newton direction.
#[derive(Clone, Copy)]
enum Trial<'a> {
    Current(&'a [Vec3]),
    Along(f64),
}
