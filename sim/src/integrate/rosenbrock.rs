//! Linearly implicit: `ros34pw2` and `rodas4`, Rosenbrock methods of order 3 and 4 whose
//! stages are solves with the seed's matrix at gamma_R h: one assembly and one solver setup
//! a step (`Integrator::rosenbrock`). Being linearisations, their refused steps are retried
//! with `implicit-newton`, as the seed's are.
//!
//! This file: the tableaus (the standard form, and the transformed one the step runs in),
//! their order conditions (checked in its tests), and the step.

use super::*;

/// A Rosenbrock method in Hairer & Wanner's form (Solving ODEs II, 2nd ed., IV.7 (7.4)):
///   (I - gamma h J) k_i = h F(y0 + sum_j alpha_ij k_j) + h J sum_j gamma_ij k_j,
///   y1 = y0 + sum_i b_i k_i,  the embedded y1_hat = y0 + sum_i b_hat_i k_i.
/// It is run in the transformed variables u_i = sum_j gamma_ij k_j (IV.7 (7.25)), which need
/// no product with J outside the matrix: see [`Integrator::rosenbrock`].
/// The most stages a Rosenbrock method here has (rodas4).
pub const MAX_STAGES: usize = 6;

#[derive(Clone, Copy, Debug)]
pub struct Tableau {
    pub stages: usize,
    pub gamma: f64,
    /// Strictly lower triangular.
    pub alpha: [[f64; MAX_STAGES]; MAX_STAGES],
    /// Strictly lower triangular (the diagonal is `gamma`).
    pub gammas: [[f64; MAX_STAGES]; MAX_STAGES],
    pub b: [f64; MAX_STAGES],
    pub b_hat: [f64; MAX_STAGES],
}

/// A row of a tableau, zero-padded to [`MAX_STAGES`].
const fn row(v: &[f64]) -> [f64; MAX_STAGES] {
    let mut r = [0.0; MAX_STAGES];
    let mut i = 0;
    while i < v.len() {
        r[i] = v[i];
        i += 1;
    }
    r
}

/// ROS34PW2: J. Rang and L. Angermann, "New Rosenbrock W-methods of order 3 for partial
/// differential algebraic equations of index 1", BIT 45 (2005) 761-787, Table 4.1 (the
/// decimals as in MATLODE's Coefficients_ROS34PW2.m). A W-method (order 3 with any
/// approximation of the Jacobian in the matrix, here the compressed springs' clamped one,
/// and tolerant of PCG's inexact solves), L-stable and stiffly accurate (b = the last row
/// of alpha + gamma), embedded order 2. The order conditions are checked in this file's
/// tests. (Not ROS3P, Lang & Verwer 2001: its alpha_21 + gamma_21 = 0 makes k2 = k1 on a
/// linear problem, so its embedded estimate is identically 0 on the closed-form problems,
/// and it is not L-stable.)
#[allow(clippy::excessive_precision)] // the decimals as published
pub const ROS34PW2: Tableau = Tableau {
    stages: 4,
    gamma: 4.3586652150845900e-1,
    alpha: [
        row(&[]),
        row(&[8.7173304301691801e-1]),
        row(&[8.4457060015369423e-1, -1.1299064236484185e-1]),
        row(&[0.0, 0.0, 1.0]),
        row(&[]),
        row(&[]),
    ],
    gammas: [
        row(&[]),
        row(&[-8.7173304301691801e-1]),
        row(&[-9.0338057013044082e-1, 5.4180672388095326e-2]),
        row(&[
            2.4212380706095346e-1,
            -1.2232505839045147,
            5.4526025533510214e-1,
        ]),
        row(&[]),
        row(&[]),
    ],
    b: row(&[
        2.4212380706095346e-1,
        -1.2232505839045147,
        1.5452602553351020,
        4.3586652150845900e-1,
    ]),
    b_hat: row(&[
        3.7810903145819369e-1,
        -9.6042292212423178e-2,
        5.0e-1,
        2.1793326075422950e-1,
    ]),
};

/// A tableau in the transformed variables (IV.7 (7.25)): a = alpha Gamma^-1,
/// c = diag(1/gamma) - Gamma^-1 (strictly lower), m = b Gamma^-1, e = (b - b_hat) Gamma^-1.
#[derive(Clone, Copy, Debug)]
pub struct Transformed {
    pub stages: usize,
    pub gamma: f64,
    pub a: [[f64; MAX_STAGES]; MAX_STAGES],
    pub c: [[f64; MAX_STAGES]; MAX_STAGES],
    pub m: [f64; MAX_STAGES],
    pub e: [f64; MAX_STAGES],
}

/// RODAS4: Hairer & Wanner, Solving ODEs II, 2nd ed., VI.4 (the method RODAS), as in
/// E. Hairer's rodas.f (subroutine ROCOE, METH = 1) and in KPP's Rodas4 (A. Sandu): 6
/// stages, order 4, L-stable and stiffly accurate, embedded order 3; given there in the
/// transformed variables, so here too (a_6j = a_5j for j <= 4, a_65 = 1; m = (a_51..a_54,
/// 1, 1); the estimate is the last stage, e = (0, 0, 0, 0, 0, 1)). Order 4 with the exact
/// Jacobian (not a W-method). The order conditions of the back-transformed tableau are
/// checked in this file's tests.
#[allow(clippy::excessive_precision)] // the decimals as published
pub const RODAS4: Transformed = {
    const A5: [f64; 4] = [
        1.221224509226641,
        6.019134481288629,
        1.253708332932087e1,
        -6.878860361058950e-1,
    ];
    Transformed {
        stages: 6,
        gamma: 0.25,
        a: [
            row(&[]),
            row(&[1.544]),
            row(&[9.466785280815826e-1, 2.557011698983284e-1]),
            row(&[3.314825187068521, 2.896124015972201, 9.986419139977817e-1]),
            row(&A5),
            row(&[A5[0], A5[1], A5[2], A5[3], 1.0]),
        ],
        c: [
            row(&[]),
            row(&[-5.6688]),
            row(&[-2.430093356833875, -2.063599157091915e-1]),
            row(&[
                -1.073529058151375e-1,
                -9.594562251023355,
                -2.047028614809616e1,
            ]),
            row(&[
                7.496443313967647,
                -1.024680431464352e1,
                -3.399990352819905e1,
                1.170890893206160e1,
            ]),
            row(&[
                8.083246795921522,
                -7.981132988064893,
                -3.152159432874371e1,
                1.631930543123136e1,
                -6.058818238834054,
            ]),
        ],
        m: row(&[A5[0], A5[1], A5[2], A5[3], 1.0, 1.0]),
        e: row(&[0.0, 0.0, 0.0, 0.0, 0.0, 1.0]),
    }
};

impl Tableau {
    #[allow(clippy::needless_range_loop)] // the tableau's formulas, index by index
    pub fn transformed(&self) -> Transformed {
        let n = self.stages;
        // Gamma^-1, Gamma lower triangular with gamma on the diagonal.
        let mut inv = [[0.0; MAX_STAGES]; MAX_STAGES];
        for i in 0..n {
            inv[i][i] = 1.0 / self.gamma;
            for j in 0..i {
                let mut sum = 0.0;
                for (k, row) in inv.iter().enumerate().take(i).skip(j) {
                    sum += self.gammas[i][k] * row[j];
                }
                inv[i][j] = -sum / self.gamma;
            }
        }
        let mut t = Transformed {
            stages: n,
            gamma: self.gamma,
            a: [[0.0; MAX_STAGES]; MAX_STAGES],
            c: [[0.0; MAX_STAGES]; MAX_STAGES],
            m: [0.0; MAX_STAGES],
            e: [0.0; MAX_STAGES],
        };
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    t.a[i][j] += self.alpha[i][k] * inv[k][j];
                }
                if j < i {
                    t.c[i][j] = -inv[i][j];
                }
                t.m[j] += self.b[i] * inv[i][j];
                t.e[j] += (self.b[i] - self.b_hat[i]) * inv[i][j];
            }
        }
        t
    }
}

impl Transformed {
    /// Back to the standard form (for the order conditions): Gamma = (diag(1/gamma) - c)^-1,
    /// alpha = a Gamma, b = m Gamma, b_hat = (m - e) Gamma.
    #[allow(clippy::needless_range_loop)]
    pub fn standard(&self) -> Tableau {
        let n = self.stages;
        // Gamma: the inverse of the lower triangular L = diag(1/gamma) - c.
        let l = |i: usize, j: usize| {
            if i == j {
                1.0 / self.gamma
            } else {
                -self.c[i][j]
            }
        };
        let mut g = [[0.0; MAX_STAGES]; MAX_STAGES];
        for i in 0..n {
            g[i][i] = self.gamma;
            for j in 0..i {
                let mut sum = 0.0;
                for k in j..i {
                    sum += l(i, k) * g[k][j];
                }
                g[i][j] = -sum * self.gamma;
            }
        }
        let mut t = Tableau {
            stages: n,
            gamma: self.gamma,
            alpha: [[0.0; MAX_STAGES]; MAX_STAGES],
            gammas: [[0.0; MAX_STAGES]; MAX_STAGES],
            b: [0.0; MAX_STAGES],
            b_hat: [0.0; MAX_STAGES],
        };
        for i in 0..n {
            for j in 0..n {
                for k in 0..n {
                    t.alpha[i][j] += self.a[i][k] * g[k][j];
                }
                if j < i {
                    t.gammas[i][j] = g[i][j];
                }
                t.b[j] += self.m[i] * g[i][j];
                t.b_hat[j] += (self.m[i] - self.e[i]) * g[i][j];
            }
        }
        t
    }
}

impl Integrator {
    /// A Rosenbrock step of `tab`, reduced to the velocity unknowns as the seed's step is.
    /// With y = (x, v), F(y) = (v, M^-1 f), J = [[0, I], [M^-1 K, M^-1 D]] at y0 (K = df/dx
    /// with compressed springs clamped, D = df/dv) and g = gamma h, the transformed stage
    ///   (1/g I - J) u_i = F(Y_i) + sum_j c_ij/h u_j =: (rx, rv),  Y_i = y0 + sum_j a_ij u_j,
    /// is, on eliminating its position part ux = g (rx + uv),
    ///   (M - g D - g^2 K) uv = g (M rv + g K rx)
    ///                        = g (f(Y_i) + sum_j c_ij/h M uv_j + g K rx),
    /// the seed's matrix with gamma = g: assembled once at y0, and one preconditioner setup
    /// (or Cholesky factor) serves every stage; each stage is one solve with a new
    /// right-hand side, one force evaluation at Y_i and one product K rx (an effects pass
    /// that leaves the matrix alone; stage 1's rx = v0, whose product comes with the
    /// assembly). The assembly keeps the springs' linearisation at y0 (`Reuse::Keep`: per
    /// spring its direction u and coefficients kt, ku) and each stage's products pass
    /// replays it (`dfdx_product` with `replay`: K rx from dw = rx_i - rx_j as
    /// dw kt + u (ku u.dw), no direction, sqrt or division recomputed), which is valid
    /// because every stage's K is the one at y0 with the same gamma and projection, and
    /// gives the same bits. y1 = y0 + sum m_i u_i; the error estimate is y1 - y1_hat =
    /// sum e_i u_i. The filter S holds on every stage (the solves are filtered, and every
    /// u is made of filtered vectors). With PCG a stage after the first starts its solve
    /// from the earlier stages' uv projected onto its system ([`galerkin_weights`]; not
    /// where the solve ignores its guess, [`projects_stages`]), and
    /// from that guess's residual, taken from the earlier solves' residuals without a
    /// product with the matrix.
    pub(super) fn rosenbrock(
        &mut self,
        t: &Transformed,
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
        let g = t.gamma * h;
        self.x0.copy_from_slice(&s.x);
        self.v0.copy_from_slice(&s.v);
        self.stage.mass.copy_from_slice(&s.mass);
        // Two clock reads a stage, while the step's stopwatch runs (clock.rs): the end of a
        // stage's solve is the start of the next stage's assembly (a tiny system's step is
        // about a microsecond, and a clock read is tens of ns).
        let mut clock = self.clock.mark();
        assemble_on(
            m.effects,
            s,
            g,
            Some(&self.v0),
            None,
            Projection::Clamp,
            Reuse::Keep,
            matrix,
            &mut self.f,
            &mut self.dfdx_w,
            solver.helper(),
        );
        let n = s.len();
        let project = projects_stages(self.project_stages, solver, matrix);
        // uv_j . A uv_l of the stages so far.
        let mut gram = [[0.0; MAX_STAGES]; MAX_STAGES];
        for i in 0..t.stages {
            if i > 0 {
                // The stage state Y_i, its force, rx and K rx.
                for p in 0..n {
                    let (mut x, mut v) = (self.x0[p], self.v0[p]);
                    let mut rx = Vec3::zeros();
                    for j in 0..i {
                        x += self.kx[j][p] * t.a[i][j];
                        v += self.kv[j][p] * t.a[i][j];
                        rx += self.kx[j][p] * (t.c[i][j] / h);
                    }
                    self.stage.x[p] = x;
                    self.stage.v[p] = v;
                    self.w[p] = v + rx;
                }
                self.f.fill(Vec3::zeros());
                m.effects.add_force(&self.stage, &mut self.f);
                dfdx_product(
                    m.effects,
                    s,
                    g,
                    &self.w,
                    Projection::Clamp,
                    true,
                    matrix,
                    &mut self.delta,
                    &mut self.dfdx_w,
                );
            }
            // Where `project`, a later stage's solve starts from the earlier stages'
            // solutions projected (`galerkin_weights`), for which this pass also takes
            // u_j . b.
            let mut ub = [0.0; MAX_STAGES];
            for p in 0..n {
                let mut momentum = Vec3::zeros();
                for j in 0..i {
                    momentum += self.kv[j][p] * (t.c[i][j] / h);
                }
                let b = (self.f[p] + momentum * s.mass[p] + self.dfdx_w[p] * g) * g;
                self.b[p] = b;
                if project {
                    for (u, kv) in ub.iter_mut().zip(&self.kv[..i]) {
                        *u += kv[p].dot(&b);
                    }
                }
            }
            let clock_solve = self.clock.mark();
            report.assemble_seconds += clock.until(clock_solve);
            // The first stage, and every stage not projected (Cholesky, or a solve that
            // ignores its guess: `projects_stages`), from zero (a warm start from
            // the same stage of the previous step saved no iteration on cloth-100: 2.06
            // against 2.04 a stage at 32x32, and cost PCG a product A x).
            let stats = if i == 0 {
                self.kv[0].fill(Vec3::zeros());
                solver.solve(matrix, &self.b, m.constraints, &mut self.kv[0])
            } else if project {
                // uv = sum y_j uv_j, and its residual S (b - A uv) from the S A uv_j, so
                // without a product A uv (u_j and S A u_j are filtered, so u_j . b is
                // u_j . S b and S b - sum y_j S A u_j is S of b - sum y_j S A u_j).
                let y = galerkin_weights(&gram, &ub, i);
                let (done, rest) = self.kv.split_at_mut(i);
                for p in 0..n {
                    let (mut x, mut r) = (Vec3::zeros(), self.b[p]);
                    for j in (0..i).filter(|&j| y[j] != 0.0) {
                        x += done[j][p] * y[j];
                        r -= self.aq[j][p] * y[j];
                    }
                    rest[0][p] = x;
                    self.r0[p] = r;
                }
                m.constraints.filter(&mut self.r0);
                solver.solve_again_from(matrix, &self.b, m.constraints, &mut rest[0], &self.r0)
            } else {
                self.kv[i].fill(Vec3::zeros());
                solver.solve_again(matrix, &self.b, m.constraints, &mut self.kv[i])
            };
            // For the stages after: S A uv_i = S b - S (b - A uv_i), the solve's residual,
            // and the Gram matrix's row uv_l . A uv_i (l <= i).
            if let (true, Some(r)) = (project && i + 1 < t.stages, solver.residual()) {
                let mut row = [0.0; MAX_STAGES];
                for (p, (b, r)) in self.b.iter().zip(r).enumerate() {
                    let q = b - r;
                    self.aq[i][p] = q;
                    for (l, g) in row.iter_mut().enumerate().take(i + 1) {
                        *g += self.kv[l][p].dot(&q);
                    }
                }
                m.constraints.filter(&mut self.aq[i]);
                for (l, g) in row.iter().enumerate().take(i + 1) {
                    gram[i][l] = *g;
                    gram[l][i] = *g;
                }
            }
            clock = self.clock.mark();
            report.solve_seconds += clock_solve.until(clock);
            absorb_solve(&mut report, &stats);
            report.newton_iterations += 1;
            // ux_i = g (rx + uv_i); rx is v0 on the first stage.
            for p in 0..n {
                let rx = if i == 0 { self.v0[p] } else { self.w[p] };
                self.kx[i][p] = (rx + self.kv[i][p]) * g;
            }
        }
        for p in 0..n {
            let (mut x, mut v) = (self.x0[p], self.v0[p]);
            let (mut ex, mut ev) = (Vec3::zeros(), Vec3::zeros());
            for i in 0..t.stages {
                x += self.kx[i][p] * t.m[i];
                v += self.kv[i][p] * t.m[i];
                ex += self.kx[i][p] * t.e[i];
                ev += self.kv[i][p] * t.e[i];
            }
            s.x[p] = x;
            s.v[p] = v;
            self.ex[p] = ex;
            self.ev[p] = ev;
        }
        m.constraints.filter(&mut self.ex);
        m.constraints.filter(&mut self.ev);
        self.prev_h = None;
        report.converged &= s.is_finite();
        report
    }
}

/// Whether a stage after the first starts its solve from the earlier stages' projection
/// (`enabled`: the integrator's switch): only with PCG, whose residual gives S A uv without
/// a product (see [`galerkin_weights`]), and not where the solve ignores its guess
/// ([`LinearSolver::ignores_guess`]: block-Jacobi on a block-diagonal A, one particle or
/// particles held only by anchors, drags and fields, which PCG solves by one application
/// from zero). There the projection's passes and its small Cholesky were about a fifth of
/// the instructions of a one-particle rodas4 step (15.0k against 11.8k without,
/// docs/accuracy/update.md), for the same iterations and results.
fn projects_stages(enabled: bool, solver: &LinearSolver, a: &BlockMatrix) -> bool {
    // Cholesky (no residual either) ignores a guess too.
    enabled && !solver.ignores_guess(a)
}

/// The weights y of a stage's starting guess sum_j y_j u_j, u_j the `k` earlier stages'
/// solutions (filtered): the Galerkin projection of A u = b onto their span, which makes the
/// guess's error A-orthogonal to it, the least A-norm error the span holds (P. F. Fischer,
/// "Projection techniques for iterative solution of Ax = b with successive right-hand
/// sides", 1998): G y = c with G_jl = u_j . A u_l (`gram`, each row taken once, when its
/// stage is solved, A u_l from the solve's residual) and c_j = u_j . b (`ub`). The stages of
/// one step share A, and a later stage's right-hand side is largely made of the earlier
/// ones'. A solution u_j (nearly) in the span of the earlier ones is left out (its pivot
/// below 1e-6 of its diagonal: the part of u_j A-orthogonal to them under 1e-3 of it), so
/// the small system is never singular and its weights stay small enough that the earlier
/// solves' residual drift, which the guess's residual adds up with them, stays negligible;
/// with every u_j left out, or a weight not finite, the guess is zero, as without a
/// projection.
#[allow(clippy::needless_range_loop)] // a small dense system, index by index
fn galerkin_weights(
    gram: &[[f64; MAX_STAGES]; MAX_STAGES],
    ub: &[f64; MAX_STAGES],
    k: usize,
) -> [f64; MAX_STAGES] {
    let (g, c) = (gram, ub);
    // Cholesky G = L L^T over the kept columns.
    let mut l = [[0.0; MAX_STAGES]; MAX_STAGES];
    let mut keep = [false; MAX_STAGES];
    for j in 0..k {
        let mut d = g[j][j];
        for m in 0..j {
            d -= l[j][m] * l[j][m];
        }
        if !(g[j][j] > 0.0 && d > 1e-6 * g[j][j] && d.is_finite()) {
            continue;
        }
        keep[j] = true;
        let d = d.sqrt();
        l[j][j] = d;
        for r in j + 1..k {
            let mut s = g[r][j];
            for m in 0..j {
                s -= l[r][m] * l[j][m];
            }
            l[r][j] = s / d;
        }
    }
    // L z = c, then L^T y = z; a left-out column's weight stays 0.
    let mut y = [0.0; MAX_STAGES];
    for j in 0..k {
        if keep[j] {
            let mut s = c[j];
            for m in 0..j {
                s -= l[j][m] * y[m];
            }
            y[j] = s / l[j][j];
        }
    }
    for j in (0..k).rev() {
        if keep[j] {
            let mut s = y[j];
            for m in j + 1..k {
                s -= l[m][j] * y[m];
            }
            y[j] = s / l[j][j];
        }
    }
    if y.iter().all(|v| v.is_finite()) {
        y
    } else {
        [0.0; MAX_STAGES]
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The order conditions of a Rosenbrock method (Hairer & Wanner II, IV.7, Table 7.1)
    /// with beta_ij = alpha_ij + gamma_ij (i > j), alpha_i = sum_j alpha_ij,
    /// beta'_i = sum_j beta_ij: order 1: sum b_i = 1; 2: sum b_i beta'_i = 1/2 - gamma;
    /// 3: sum b_i alpha_i^2 = 1/3 and sum b_i beta_ij beta'_j = 1/6 - gamma + gamma^2.
    fn conditions(t: &Tableau, b: &[f64; MAX_STAGES]) -> [f64; 8] {
        let n = t.stages;
        let g = t.gamma;
        let alpha: Vec<f64> = (0..n).map(|i| t.alpha[i].iter().sum()).collect();
        let beta = |i: usize, j: usize| t.alpha[i][j] + t.gammas[i][j];
        let beta1: Vec<f64> = (0..n).map(|i| (0..i).map(|j| beta(i, j)).sum()).collect();
        let s1: f64 = b[..n].iter().sum();
        let s2: f64 = (0..n).map(|i| b[i] * beta1[i]).sum();
        let s3: f64 = (0..n).map(|i| b[i] * alpha[i] * alpha[i]).sum();
        let s4: f64 = (0..n)
            .map(|i| b[i] * (0..i).map(|j| beta(i, j) * beta1[j]).sum::<f64>())
            .sum();
        // Order 4: sum b_i alpha_i^3 = 1/4, sum b_i alpha_i alpha_ij beta'_j = 1/8 - gamma/3,
        // sum b_i beta_ij alpha_j^2 = 1/12 - gamma/3,
        // sum b_i beta_ij beta_jk beta'_k = 1/24 - gamma/2 + 3/2 gamma^2 - gamma^3.
        let s5: f64 = (0..n).map(|i| b[i] * alpha[i].powi(3)).sum();
        let s6: f64 = (0..n)
            .map(|i| b[i] * alpha[i] * (0..i).map(|j| t.alpha[i][j] * beta1[j]).sum::<f64>())
            .sum();
        let s7: f64 = (0..n)
            .map(|i| {
                b[i] * (0..i)
                    .map(|j| beta(i, j) * alpha[j] * alpha[j])
                    .sum::<f64>()
            })
            .sum();
        let s8: f64 = (0..n)
            .map(|i| {
                b[i] * (0..i)
                    .map(|j| beta(i, j) * (0..j).map(|k| beta(j, k) * beta1[k]).sum::<f64>())
                    .sum::<f64>()
            })
            .sum();
        [
            s1 - 1.0,
            s2 - (0.5 - g),
            s3 - 1.0 / 3.0,
            s4 - (1.0 / 6.0 - g + g * g),
            s5 - 0.25,
            s6 - (0.125 - g / 3.0),
            s7 - (1.0 / 12.0 - g / 3.0),
            s8 - (1.0 / 24.0 - g / 2.0 + 1.5 * g * g - g * g * g),
        ]
    }

    #[test]
    fn rodas4_meets_the_conditions_of_order_4_and_its_embedded_method_of_order_3() {
        let t = RODAS4.standard();
        for (k, d) in conditions(&t, &t.b).iter().enumerate() {
            assert!(d.abs() < 1e-12, "condition {k} of order 4: off by {d:e}");
        }
        let embedded = conditions(&t, &t.b_hat);
        for (k, d) in embedded[..4].iter().enumerate() {
            assert!(
                d.abs() < 1e-12,
                "condition {k} of order 3 (embedded): off by {d:e}"
            );
        }
        assert!(embedded[4..].iter().any(|d| d.abs() > 1e-3));
        // And back: the transformed form of the standard one is RODAS4 itself.
        let back = t.transformed();
        for i in 0..6 {
            assert!((back.m[i] - RODAS4.m[i]).abs() < 1e-10, "m_{i}");
            for j in 0..i {
                assert!((back.c[i][j] - RODAS4.c[i][j]).abs() < 1e-9, "c_{i}{j}");
                assert!((back.a[i][j] - RODAS4.a[i][j]).abs() < 1e-10, "a_{i}{j}");
            }
        }
    }

    #[test]
    fn ros34pw2_meets_the_conditions_of_order_3_and_its_embedded_method_of_order_2() {
        let t = ROS34PW2;
        let main = conditions(&t, &t.b);
        for (k, d) in main[..4].iter().enumerate() {
            assert!(d.abs() < 1e-14, "condition {k} of order 3: off by {d:e}");
        }
        let embedded = conditions(&t, &t.b_hat);
        assert!(embedded[0].abs() < 1e-14 && embedded[1].abs() < 1e-14);
        // Not of order 3: the estimate would not see the third-order error.
        assert!(embedded[2].abs() > 1e-3 || embedded[3].abs() > 1e-3);
        // Stiffly accurate: b_i = alpha_4i + gamma_4i (gamma_44 = gamma).
        for i in 0..4 {
            let last = t.alpha[3][i] + if i == 3 { t.gamma } else { t.gammas[3][i] };
            assert!((t.b[i] - last).abs() < 1e-14, "b_{i}");
        }
    }

    /// Which solvers a stage's projection is for: not Cholesky, and not block-Jacobi PCG on
    /// a block-diagonal A, whose solve ignores a guess (its one-application shortcut).
    #[test]
    fn stages_are_projected_only_where_the_solve_uses_its_guess() {
        use crate::solve::{Cholesky, Pcg, Preconditioner};
        let diagonal = BlockMatrix::from_couplings(2, &[]);
        let mut coupled = BlockMatrix::from_couplings(2, &[(0, 1)]);
        for i in 0..2 {
            *coupled.diag_mut(i) = Sym3::diagonal(2.0);
        }
        coupled.set_pair(0, 1, &Sym3::diagonal(0.5));
        let pcg = |p| LinearSolver::Pcg(Pcg::new(2, 1e-8, 50, p));
        let block_jacobi = pcg(Preconditioner::BlockJacobi);
        // Block-Jacobi inverts a block-diagonal A exactly: nothing for a guess to save.
        assert!(!projects_stages(true, &block_jacobi, &diagonal));
        assert!(projects_stages(true, &block_jacobi, &coupled));
        assert!(!projects_stages(false, &block_jacobi, &coupled));
        // Point Jacobi leaves a block-diagonal A's off-diagonal entries to CG's iterations.
        assert!(projects_stages(
            true,
            &pcg(Preconditioner::Jacobi),
            &diagonal
        ));
        let cholesky = LinearSolver::Cholesky(Box::new(Cholesky::new(&coupled, 1e-8).unwrap()));
        assert!(!projects_stages(true, &cholesky, &coupled));
    }

    /// A later stage's starting guess: the Galerkin projection onto the earlier stages'
    /// solutions. A right-hand side in their image is solved exactly by it; a solution
    /// that depends on the others is left out (weight 0), not a singular system; for any
    /// other right-hand side the guess's residual is orthogonal to every u_j.
    #[test]
    fn a_stage_guess_is_the_galerkin_projection_onto_the_earlier_stages() {
        let n = 7;
        let a = BlockMatrix::test_chain(n, |i| 4.0 + i as f64);
        let vec = |f: &dyn Fn(f64) -> Vec3| -> Vec<Vec3> { (0..n).map(|i| f(i as f64)).collect() };
        let u0 = vec(&|i| Vec3::new(1.0, i, -0.5 * i));
        let u1 = vec(&|i| Vec3::new(i * i, 0.3, 1.0 - i));
        let u2 = vec(&|i| Vec3::new((i * 1.7).sin(), (i * 0.3).cos(), 2.0));
        let u3: Vec<Vec3> = u0.iter().zip(&u1).map(|(p, q)| p * 2.0 - q).collect();
        let times_a = |u: &[Vec3]| {
            let mut q = vec![Vec3::zeros(); n];
            a.mul(u, &mut q);
            q
        };
        let combine = |u: &[Vec<Vec3>], y: &[f64]| -> Vec<Vec3> {
            (0..n)
                .map(|p| u.iter().zip(y).map(|(u, y)| u[p] * *y).sum())
                .collect()
        };
        let u = vec![u0, u1, u2, u3];
        let q: Vec<Vec<Vec3>> = u.iter().map(|u| times_a(u)).collect();
        // As the step takes them: row l of G once, u_j . b for each right-hand side.
        let mut gram = [[0.0; MAX_STAGES]; MAX_STAGES];
        for l in 0..4 {
            for j in 0..=l {
                gram[l][j] = dot(&u[j], &q[l]);
                gram[j][l] = gram[l][j];
            }
        }
        let galerkin_weights = |k: usize, b: &[Vec3]| {
            let mut ub = [0.0; MAX_STAGES];
            for j in 0..k {
                ub[j] = dot(&u[j], b);
            }
            galerkin_weights(&gram, &ub, k)
        };
        let want = [0.5, -3.0, 0.25];
        let b = times_a(&combine(&u[..3], &want));
        let y = galerkin_weights(3, &b);
        for j in 0..3 {
            assert!((y[j] - want[j]).abs() < 1e-10, "y_{j} = {}", y[j]);
        }
        let y = galerkin_weights(4, &b);
        assert_eq!(y[3], 0.0, "the dependent u_3 is left out: {y:?}");
        let x = combine(&u, &y[..4]);
        let exact = combine(&u[..3], &want);
        for (p, e) in x.iter().zip(&exact) {
            assert!((p - e).norm() < 1e-9, "{p} against {e}");
        }
        let other = vec(&|i| Vec3::new(1.0 / (1.0 + i), i.sqrt(), -1.0));
        let y = galerkin_weights(3, &other);
        let ax = times_a(&combine(&u[..3], &y[..3]));
        let r: Vec<Vec3> = other.iter().zip(&ax).map(|(b, q)| b - q).collect();
        for (j, uj) in u[..3].iter().enumerate() {
            let d = dot(uj, &r);
            assert!(
                d.abs() < 1e-10 * dot(uj, uj).sqrt() * dot(&r, &r).sqrt(),
                "u_{j} . r = {d}"
            );
        }
    }

    #[test]
    fn the_transformed_tableau_reproduces_the_weights() {
        // m Gamma = b: y1 = y0 + sum b_i k_i = y0 + sum m_i u_i with u = Gamma k.
        let t = ROS34PW2;
        let tr = t.transformed();
        for j in 0..MAX_STAGES {
            let mut b = 0.0;
            for i in 0..MAX_STAGES {
                let g = if i == j {
                    t.gamma
                } else if i > j {
                    t.gammas[i][j]
                } else {
                    0.0
                };
                b += tr.m[i] * g;
            }
            assert!((b - t.b[j]).abs() < 1e-13, "b_{j}: {b} vs {}", t.b[j]);
        }
    }
}
