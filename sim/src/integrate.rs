//! The integrators, behind one interface: [`Integrator::step`] advances the state by h.
//!
//! Explicit: `explicit-euler`, `symplectic-euler`, `rk4` evaluate forces only; a constrained
//! particle's acceleration is filtered (S a), so hard constraints hold for them too.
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
//! or when g = 0 exactly (no solve at all). (A test of ||S g|| against a rounding floor of g
//! was dropped: that floor is set by the stiff directions, gamma k eps |x|, while a 1e-9 kg
//! particle's soft direction can hold a residual below it that is still far from solved.)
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
//!
//! Linearly implicit: `ros34pw2` and `rodas4`, Rosenbrock methods of order 3 and 4 whose
//! stages are solves with the seed's matrix at gamma_R h: one assembly and one solver setup
//! a step (`Integrator::rosenbrock`). Being linearisations, their refused steps are retried
//! with `implicit-newton`, as the seed's are.
//!
//! Every step leaves an estimate of its local error, y1 minus a companion solution, normed
//! with the scene's atol/rtol into `StepReport::error_estimate` (`Integrator::error_norm`):
//! the Euler methods against the trapezoidal step through their end point (one more force
//! evaluation), rk4 against its embedded third-order formula (one more), bdf2 by Milne's
//! device, the Rosenbrock methods against their embedded solutions (no extra work). The
//! companion is of higher order for the Euler methods and bdf2 (the estimate is their local
//! error to leading order), of lower order for rk4 and the Rosenbrock methods (the estimate
//! is the companion's error, above theirs). sim/tests/accuracy.rs measures both.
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

use std::time::Instant;

use serde::{Deserialize, Serialize};

use super::assemble::{assemble, dfdx_product};
use super::constraints::Constraints;
use super::effects::{EffectSet, Projection, Reuse};
use super::matrix::{BlockMatrix, Sym3};
use super::solve::{LinearSolver, SolveStats};
use super::state::{dot, try_filled, try_zeros};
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
    /// method's as h -> 0). The step-size controller's exponents use q + 1.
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
    /// theirs (6-19x above it at the study's steps).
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

/// The largest step ratio h / h_prev at which BDF2 keeps its history: variable-step BDF2 is
/// zero-stable for ratios below 1 + sqrt(2) (Hairer, Norsett & Wanner I, III.5); above 2 the
/// step restarts with backward Euler.
pub const BDF2_MAX_RATIO: f64 = 2.0;

/// (P, C) of the variable-step BDF2 at ratio w: y(h) - y_p = P h^3 y''' for its predictor,
/// y(h) - y1 = C h^3 y''' for BDF2 itself.
pub fn bdf2_error_constants(w: f64) -> (f64, f64) {
    let p = (1.0 + 1.0 / w) / 6.0;
    let c = 1.0 / 6.0 - 1.0 / (6.0 * w * (1.0 + 2.0 * w)) - (1.0 + w) / (2.0 * (1.0 + 2.0 * w));
    (p, c)
}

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
        })
    }

    /// Forgets the history (BDF2) and the warm start: after a reset, a load or a refused step.
    pub fn forget(&mut self) {
        self.prev_h = None;
        self.end_potential = None;
        self.dv.fill(Vec3::zeros());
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
        let mut sum = 0.0;
        for i in 0..s.len() {
            for c in 0..3 {
                let sx = atol + rtol * self.x0[i][c].abs().max(s.x[i][c].abs());
                let sv = atol + rtol * self.v0[i][c].abs().max(s.v[i][c].abs());
                sum += (self.ex[i][c] / sx).powi(2) + (self.ev[i][c] / sv).powi(2);
            }
        }
        let removed: f64 = m
            .constraints
            .constrained()
            .map(|(_, f)| 3.0 - f.trace())
            .sum();
        let free = 2.0 * (3.0 * s.len() as f64 - removed);
        if free > 0.5 {
            (sum / free).sqrt()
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
    fn trapezoid_difference(&mut self, m: &Model, s: &State, h: f64) {
        self.f.fill(Vec3::zeros());
        let potential = m.effects.add_force_and_potential(s, &mut self.f);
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

    fn explicit_euler(&mut self, m: &Model, s: &mut State, h: f64, symplectic: bool) -> StepReport {
        let t = Instant::now();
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
        self.trapezoid_difference(m, s, h);
        explicit_report(t)
    }

    fn rk4(&mut self, m: &Model, s: &mut State, h: f64) -> StepReport {
        let t = Instant::now();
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

    /// Saves (x0, v0) and forms x_hat, v_hat; returns gamma (BDF2 only with a history of the
    /// same h, else backward Euler).
    fn begin(&mut self, s: &State, h: f64, bdf2: bool) -> f64 {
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
    fn end(&mut self, h: f64) {
        self.x_prev.copy_from_slice(&self.x0);
        self.v_prev.copy_from_slice(&self.v0);
        self.prev_h = Some(h);
    }

    /// The seed's linearised step (`implicit-euler`): one solve about (x0, v0).
    fn linearised(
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
        let t = Instant::now();
        assemble(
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
        );
        for i in 0..s.len() {
            self.b[i] = (self.f[i] + self.dfdx_w[i] * gamma) * gamma;
        }
        let t_solve = Instant::now();
        report.assemble_seconds += (t_solve - t).as_secs_f64();
        let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.dv);
        report.solve_seconds += t_solve.elapsed().as_secs_f64();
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
        self.trapezoid_difference(m, s, h);
        self.end(h);
        report
    }

    /// Backward Euler (or BDF2) as the minimisation of E (see the module's header).
    fn newton(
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
            let t = Instant::now();
            assemble(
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
            );
            // b = -g = gamma f - M (v - v_hat).
            for i in 0..s.len() {
                self.b[i] = self.f[i] * gamma - (s.v[i] - self.v_hat[i]) * s.mass[i];
            }
            report.assemble_seconds += t.elapsed().as_secs_f64();
            let g = m.constraints.filtered_norm(&self.b);
            if !g.is_finite() || !e.is_finite() {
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
            let t_solve = Instant::now();
            self.delta.fill(Vec3::zeros());
            let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.delta);
            solver.set_tolerance(base_tolerance);
            report.solve_seconds += t_solve.elapsed().as_secs_f64();
            report.iterations += stats.iterations;
            report.setup_seconds += stats.setup_seconds;
            report.newton_iterations += 1;
            // The Newton decrement: lambda^2 = -g . delta = delta^T A delta.
            let lambda2 = dot(&self.b, &self.delta);
            if lambda2 == 0.0 && stats.converged {
                converged = true;
                break;
            }
            let failed = !(lambda2 > 0.0 && lambda2.is_finite())
                || !(stats.converged || stats.at_rounding_floor);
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
            if !have_curvature && lambda2 > 0.0 && self.below_resolution(gamma) {
                if damping > 0.0 {
                    // Judged on Newton's own step only.
                    damping = 0.0;
                    continue;
                }
                // The Newton step moves no particle by more than the rounding of its position
                // x = x_hat + gamma v: v1 is determined by the step's equation only to that
                // resolution, and a step below it cannot be taken in floating point.
                converged = true;
                report.at_rounding_floor = lambda2 > self.newton.tolerance * lambda0;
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
                    && lambda2 <= self.newton.tolerance * lambda0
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
                report.residual = lambda2 / lambda0;
                break;
            }
            let Some((e_new, mag_new)) = accepted else {
                if damping > 0.0 {
                    damping = 0.0;
                    continue;
                }
                // No decrease along delta: E is at its rounding floor (the decrease Newton
                // predicts is within a few times it: converged as far as E can tell), or
                // delta is wrong (unconverged).
                converged = 0.5 * lambda2 <= 4.0 * e_floor;
                report.at_rounding_floor = converged;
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
                // decrement bounds the undamped one (M <= A, so g^T A^-1 g <=
                // (1 + mu) g^T (A + mu M)^-1 g) within the tolerance, undamped at once.
                damping = if damping * DAMPING_GROWTH <= 1.0
                    || (1.0 + damping) * lambda2 <= self.newton.tolerance * lambda0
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
                    && lambda2 <= self.newton.tolerance * lambda0)
                    || 0.5 * lambda2 <= e_floor)
            {
                // The step just taken was Newton's own and its decrement small: converged
                // (quadratically, the next decrement is of the order of its square).
                converged = true;
                report.residual = lambda2 / lambda0;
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
            self.trapezoid_difference(m, s, h);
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
        let t = Instant::now();
        assemble(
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
        );
        for i in 0..s.len() {
            self.b[i] = self.f[i] * gamma - (s.v[i] - self.v_hat[i]) * s.mass[i];
        }
        report.assemble_seconds += t.elapsed().as_secs_f64();
        let base_tolerance = solver.tolerance();
        solver.set_tolerance(forcing);
        let t_solve = Instant::now();
        self.correction.fill(Vec3::zeros());
        let stats = solver.solve(matrix, &self.b, m.constraints, &mut self.correction);
        solver.set_tolerance(base_tolerance);
        report.solve_seconds += t_solve.elapsed().as_secs_f64();
        report.iterations += stats.iterations;
        report.setup_seconds += stats.setup_seconds;
        report.newton_iterations += 1;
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
    /// u is made of filtered vectors).
    fn rosenbrock(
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
        // Two clock reads a stage: the end of a stage's solve is the start of the next
        // stage's assembly (a tiny system's step is a few hundred ns, and a clock read is
        // tens of ns).
        let mut clock = Instant::now();
        assemble(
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
        );
        let n = s.len();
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
            for p in 0..n {
                let mut momentum = Vec3::zeros();
                for j in 0..i {
                    momentum += self.kv[j][p] * (t.c[i][j] / h);
                }
                self.b[p] = (self.f[p] + momentum * s.mass[p] + self.dfdx_w[p] * g) * g;
            }
            let clock_solve = Instant::now();
            report.assemble_seconds += (clock_solve - clock).as_secs_f64();
            // From zero: the same stage of the previous step, as a warm start, saved no
            // iteration on cloth-100 (2.06 against 2.04 a stage at 32x32), and a zero guess
            // saves PCG its first product A x.
            self.kv[i].fill(Vec3::zeros());
            let stats = if i == 0 {
                solver.solve(matrix, &self.b, m.constraints, &mut self.kv[i])
            } else {
                solver.solve_again(matrix, &self.b, m.constraints, &mut self.kv[i])
            };
            clock = Instant::now();
            report.solve_seconds += (clock - clock_solve).as_secs_f64();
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
