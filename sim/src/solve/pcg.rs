//! Filtered preconditioned conjugate gradient (Baraff & Witkin 1998, section 5.3).
//!
//! dv starts from the caller's guess (the previous steps' dv: a warm start; or a Rosenbrock
//! stage's projected guess with its residual, [`Pcg::solve_from`]) filtered into the
//! constraint subspace; every search direction and residual is filtered, so constrained
//! components never move. Stops when ||S r|| <= tol ||S b|| or at the iteration cap, or
//! when the residual is down to the rounding floor of A x (see [`rounding_floor`]): a
//! right-hand side that is a small difference of large forces (a penalty balancing a drag)
//! cannot be solved to a relative tolerance below that, and is then solved as well as it can be.

use std::sync::Mutex;

use super::helper::Helper;
use super::multigrid::Multigrid;
use super::SolveStats;
use crate::clock::Clock;
use crate::constraints::Constraints;
use crate::matrix::BlockMatrix;
use crate::state::{dot, try_filled, try_zeros};
use crate::{Mat3, Vec3};

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Preconditioner {
    None,
    /// The scalar diagonal.
    Jacobi,
    /// The inverse of each particle's (filtered) 3x3 diagonal block.
    BlockJacobi,
    /// A geometric multigrid V-cycle (grid scenes; see [`super::multigrid`]).
    Multigrid,
}

pub struct Pcg {
    pub tolerance: f64,
    pub max_iterations: u32,
    pub preconditioner: Preconditioner,
    multigrid: Option<Box<Multigrid>>,
    /// Preconditioner setups so far (a solve with `setup` set is one).
    pub setups: u64,
    /// The stopwatch of a setup's seconds (clock.rs).
    pub clock: Clock,
    /// With `solver.threads = 2`: the thread that computes the second half of each A p.
    helper: Option<Helper>,
    inv_diag: Vec<Mat3>,
    /// Largest Frobenius norm of a diagonal block, for the rounding floor.
    diag_max: f64,
    r: Vec<Vec3>,
    z: Vec<Vec3>,
    p: Vec<Vec3>,
    q: Vec<Vec3>,
    /// A right-hand side scaled by a power of two, for a system whose norm underflows
    /// ([`Pcg::solve_from_inner`]); allocated on the first such solve only.
    scaled: Vec<Vec3>,
}

/// A right-hand side whose largest component is below this has a squared norm that may
/// underflow: its solve runs on the system scaled by a power of two.
const UNDERFLOW: f64 = 1e-150;

impl Pcg {
    /// Panics if the memory cannot be had; [`Pcg::try_new`] reports it instead.
    pub fn new(n: usize, tolerance: f64, max_iterations: u32, pc: Preconditioner) -> Self {
        Self::try_new(n, tolerance, max_iterations, pc).unwrap_or_else(|e| panic!("{e}"))
    }

    /// A PCG for `n` particles, its vectors allocated fallibly: an error names the size and
    /// the bytes asked for.
    pub fn try_new(
        n: usize,
        tolerance: f64,
        max_iterations: u32,
        pc: Preconditioner,
    ) -> Result<Self, String> {
        let what = format!("PCG's vectors ({n} particles)");
        let zeros = || try_zeros(n, &what);
        Ok(Pcg {
            tolerance,
            max_iterations,
            preconditioner: pc,
            multigrid: None,
            setups: 0,
            clock: Clock::ON,
            helper: None,
            inv_diag: try_filled(
                n,
                Mat3::identity(),
                &format!("PCG's inverse diagonal blocks ({n} particles)"),
            )?,
            diag_max: 0.0,
            r: zeros()?,
            z: zeros()?,
            p: zeros()?,
            scaled: Vec::new(),
            q: zeros()?,
        })
    }

    /// A PCG preconditioned by the given multigrid hierarchy. Panics if the memory cannot be
    /// had; [`Pcg::try_with_multigrid`] reports it instead.
    pub fn with_multigrid(n: usize, tolerance: f64, max_iterations: u32, mg: Multigrid) -> Self {
        Self::try_with_multigrid(n, tolerance, max_iterations, mg).unwrap_or_else(|e| panic!("{e}"))
    }

    /// [`Pcg::with_multigrid`], allocated fallibly.
    pub fn try_with_multigrid(
        n: usize,
        tolerance: f64,
        max_iterations: u32,
        mg: Multigrid,
    ) -> Result<Self, String> {
        let mut p = Pcg::try_new(n, tolerance, max_iterations, Preconditioner::Multigrid)?;
        p.multigrid = Some(Box::new(mg));
        Ok(p)
    }

    /// Computes the products A p, a multigrid's setups and, on a wide enough grid, its
    /// V-cycles on two threads (this one and a helper) from now on, and lends the helper to
    /// the assemblies ([`Pcg::helper`]); the results are the same bits.
    pub fn use_second_thread(&mut self) -> std::io::Result<()> {
        if let Some(mg) = self.multigrid.as_mut() {
            mg.split_cycles().map_err(std::io::Error::other)?;
        }
        self.helper = Some(Helper::new()?);
        Ok(())
    }

    /// The second thread, once [`Pcg::use_second_thread`] has started it.
    pub fn helper(&mut self) -> Option<&mut Helper> {
        self.helper.as_mut()
    }

    /// The multigrid hierarchy, if this PCG uses one.
    pub fn multigrid(&self) -> Option<&Multigrid> {
        self.multigrid.as_deref()
    }

    /// The multigrid hierarchy, to change its plan in a test.
    #[cfg(test)]
    pub(crate) fn multigrid_mut(&mut self) -> Option<&mut Multigrid> {
        self.multigrid.as_deref_mut()
    }

    pub fn multigrid_levels(&self) -> usize {
        self.multigrid.as_ref().map_or(0, |m| m.level_count())
    }

    /// The vector passes of one iteration with multigrid, counted in n-vectors read or
    /// written (p.q; x += alpha p and r -= alpha q; r.r; r.z; p = z + beta p; z.q for the
    /// flexible beta, which block-Jacobi's fixed beta does without: two fewer).
    pub const MULTIGRID_PASSES: usize = 16;

    /// Bytes one iteration of the loop reads and writes: the product A p, the vector passes
    /// ([`Pcg::MULTIGRID_PASSES`]) and the preconditioner.
    pub fn bytes_per_iteration(&self, a: &BlockMatrix) -> usize {
        let n = a.dim();
        let vec3 = std::mem::size_of::<Vec3>();
        let (passes, preconditioner) = match &self.multigrid {
            Some(mg) => (Self::MULTIGRID_PASSES, mg.cycle_bytes()),
            None => (
                Self::MULTIGRID_PASSES - 2,
                n * (2 * vec3 + std::mem::size_of::<Mat3>()),
            ),
        };
        a.mul_bytes() + n * passes * vec3 + preconditioner
    }

    /// The multigrid hierarchy's precision ("f32" or "f64"), if there is one.
    pub fn multigrid_precision(&self) -> Option<&'static str> {
        self.multigrid.as_ref().map(|m| m.precision())
    }

    fn build_preconditioner(&mut self, a: &BlockMatrix, c: &Constraints) {
        self.setups += 1;
        self.diag_max = 0.0;
        // A V-cycle inverts its own (filtered, f32 or f64) diagonal blocks in its setup.
        let needs_inverses = self.multigrid.is_none();
        for (i, inv) in self.inv_diag.iter_mut().enumerate() {
            let d = a.diag_block(i);
            self.diag_max = self.diag_max.max(d.norm());
            if !needs_inverses {
                continue;
            }
            *inv = match self.preconditioner {
                Preconditioner::None => Mat3::identity(),
                Preconditioner::Jacobi => {
                    Mat3::from_diagonal(&d.diagonal().map(|x| if x > 0.0 { 1.0 / x } else { 1.0 }))
                }
                Preconditioner::BlockJacobi | Preconditioner::Multigrid => {
                    d.try_inverse().unwrap_or_else(Mat3::identity)
                }
            };
        }
        if let Some(mg) = self.multigrid.as_mut() {
            mg.setup(a, c, self.helper.as_mut());
        }
        if self.preconditioner == Preconditioner::BlockJacobi {
            // On a constrained particle invert S A_ii S + (I - S): the block as the filtered
            // system sees it.
            for (i, s) in c.constrained() {
                let d = a.diag_block(i);
                let fd = s * d * s + (Mat3::identity() - s);
                self.inv_diag[i] = fd.try_inverse().unwrap_or_else(Mat3::identity);
            }
        }
    }

    fn precondition(&mut self, c: &Constraints) {
        if let Some(mg) = self.multigrid.as_mut() {
            mg.apply(c, &self.r, &mut self.z, self.helper.as_mut());
            return;
        }
        for ((z, r), m) in self.z.iter_mut().zip(&self.r).zip(&self.inv_diag) {
            *z = m * r;
        }
        c.filter(&mut self.z);
    }

    pub fn solve(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
    ) -> SolveStats {
        self.solve_with(a, b, c, x, true)
    }

    /// [`Pcg::solve`], building the preconditioner for `a` first when `setup` is set, else
    /// keeping the one of the previous solve (the caller promises `a` has not changed since:
    /// a Rosenbrock method's stages share one matrix).
    pub fn solve_with(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
        setup: bool,
    ) -> SolveStats {
        self.solve_from(a, b, c, x, setup, None)
    }

    /// The residual S (b - A x) the last solve ended with (its recurrence's, as CG's stopping
    /// test reads it): with the solve's S b, S A x without a product (a Rosenbrock stage's
    /// starting guess, [`super::LinearSolver::solve_again_from`]).
    pub fn residual(&self) -> &[Vec3] {
        &self.r
    }

    /// The block-diagonal shortcut's condition: block-Jacobi on an A with no pair couplings
    /// (by its structure), whose preconditioner is then A's exact filtered inverse where
    /// every block is positive definite. The shortcut solves by one application from zero
    /// and ignores the guess in `x`, whatever its checks then find.
    pub fn exact_in_one(&self, a: &BlockMatrix) -> bool {
        self.preconditioner == Preconditioner::BlockJacobi && a.block_count() == a.dim()
    }

    /// [`Pcg::solve_with`] from the guess in `x` whose residual S (b - A x) the caller knows
    /// (`residual`, filtered), so without the product A x a nonzero guess costs; None: from
    /// the guess as [`Pcg::solve_with`] starts (a product A x unless it is zero). With
    /// `setup` and a multigrid whose setup kept its coarse levels (`solver.coarse_reuse`), the
    /// solve is capped at [`Multigrid::kept_limit`]; stopped there (or by a non-finite
    /// V-cycle), it sets up fresh levels (a second setup, counted) and goes on from its x
    /// with the iterations left.
    pub fn solve_from(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
        setup: bool,
        residual: Option<&[Vec3]>,
    ) -> SolveStats {
        // The clock only around a setup (a solve that reuses one reads none).
        let setup_seconds = if setup {
            if let Some(mg) = self.multigrid.as_mut() {
                mg.prepare(self.tolerance, self.max_iterations);
            }
            let t = self.clock.mark();
            self.build_preconditioner(a, c);
            t.elapsed()
        } else {
            0.0
        };
        let kept = self
            .multigrid
            .as_ref()
            .filter(|_| setup)
            .and_then(|m| m.kept_limit());
        let cap = self.max_iterations;
        if let Some(limit) = kept {
            // The setup kept only if the cap has room for this and a fresh solve after it.
            debug_assert!(limit < cap);
            self.max_iterations = limit.min(cap);
        }
        let mut first = self.solve_from_inner(a, b, c, x, residual);
        first.setup_seconds = setup_seconds;
        self.max_iterations = cap;
        // The first solve after a setup tells the multigrid whether kept coarse levels
        // still serve (its `Reuse`).
        if let (true, Some(mg)) = (setup, self.multigrid.as_mut()) {
            mg.observe(&first);
        }
        // Kept coarse levels that did not serve: stopped at their limit, or by a non-finite
        // direction (a V-cycle that overflowed; docs/performance.md, "coarse levels kept",
        // has the case that needed it). Not at a direction of negative curvature (A's,
        // whatever the levels: Newton uses it), at the rounding floor (x's and A's), or on a
        // non-finite b (its residual is NaN: nothing to solve). Then a fresh setup, and on
        // from this x (a non-finite one from zero) with the iterations left, at least the
        // last fresh solve's plus 2 (`Reuse::decide`).
        match kept {
            Some(_)
                if !first.converged
                    && !first.negative_curvature
                    && !first.at_rounding_floor
                    && first.residual.is_finite() => {}
            _ => return first,
        }
        self.max_iterations = cap - first.iterations;
        let t = self.clock.mark();
        self.build_preconditioner(a, c);
        let refresh_seconds = t.elapsed();
        let mut second = self.solve_from_inner(a, b, c, x, None);
        self.max_iterations = cap;
        if let Some(mg) = self.multigrid.as_mut() {
            mg.observe_restart();
        }
        second.iterations += first.iterations;
        second.setup_seconds = setup_seconds + refresh_seconds;
        second
    }

    /// Forgets what the multigrid's coarse-level reuse learnt: the next setup is fresh.
    pub fn forget(&mut self) {
        if let Some(mg) = self.multigrid.as_mut() {
            mg.forget_reuse();
        }
    }

    /// Lets the multigrid keep its coarse levels for at most `max` setups in a row
    /// (`solver.coarse_reuse`); nothing without a multigrid.
    pub fn reuse_coarse_levels(&mut self, max: u32) {
        if let Some(mg) = self.multigrid.as_mut() {
            mg.reuse_coarse_levels(max);
        }
    }

    /// The solve after its setup (setup_seconds 0: the caller sets them).
    fn solve_from_inner(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
        residual: Option<&[Vec3]>,
    ) -> SolveStats {
        let setup_seconds = 0.0;
        c.filter(x);
        // Filtered right-hand side norm, using r as scratch.
        self.r.copy_from_slice(b);
        c.filter(&mut self.r);
        let b_norm = dot(&self.r, &self.r).sqrt();
        if b_norm < UNDERFLOW {
            // A tiny right-hand side (a particle of 1e-300 kg under gravity: b = h m g) whose
            // squares underflow, so its norm reads 0 and CG would stop at x = 0 while the
            // solution is not small (dv = b / m). Solved as A (s x) = s b with s a power of
            // two, exact in every operation of CG, then x = (s x) / s. (A is not scaled: an
            // f32 V-cycle may still overflow on it, which PCG's restart on fresh levels and
            // then the guards' retries handle as for any other system.) The warm start, and
            // a residual given with it, is dropped: scaled, it could overflow.
            let big = self
                .r
                .iter()
                .flat_map(|v| v.iter())
                .fold(0.0f64, |m, c| m.max(c.abs()));
            if big > 0.0 && big < UNDERFLOW {
                let k = (-big.log2().floor()).min(1000.0) as i32;
                let (up, down) = (2f64.powi(k), 2f64.powi(-k));
                let mut scaled = std::mem::take(&mut self.scaled);
                scaled.resize(b.len(), Vec3::zeros());
                // From the filtered b (in r): a pinned particle's component, which the
                // filter drops, could overflow when scaled, and 0 * inf is NaN.
                for (o, ri) in scaled.iter_mut().zip(&self.r) {
                    *o = ri * up;
                }
                x.fill(Vec3::zeros());
                let stats = self.solve_from_inner(a, &scaled, c, x, None);
                self.scaled = scaled;
                for xi in x.iter_mut() {
                    *xi *= down;
                }
                for ri in self.r.iter_mut() {
                    *ri *= down;
                }
                return stats;
            }
        }
        if b_norm == 0.0 || !b_norm.is_finite() {
            x.fill(Vec3::zeros());
            return SolveStats {
                iterations: 0,
                residual: if b_norm == 0.0 { 0.0 } else { f64::NAN },
                converged: b_norm == 0.0,
                at_rounding_floor: false,
                setup_seconds,
                negative_curvature: false,
            };
        }
        let wanted = self.tolerance * b_norm;
        // From a zero guess the residual is S b, already in r: no product A x.
        let mut r_norm = b_norm;
        // The shortcut's application, when CG goes on from it: counted as the first
        // iteration, and against the cap.
        let mut shortcut = 0;
        if self.exact_in_one(a) {
            // No pair couplings (one particle, or particles held only by anchors, drags and
            // fields): A is block-diagonal and the block-Jacobi preconditioner its exact
            // (filtered) inverse, so z = P S b is the solution, which CG from zero reaches in
            // its first iteration (alpha = r.z / z.A z = 1). Taken directly, without the
            // loop's bookkeeping (a tiny system's solve is mostly that), and counted as that
            // one iteration; checked as CG checks it: along z the curvature must be positive
            // and the residual within the tolerance, else CG goes on from here as usual.
            self.precondition(c);
            x.copy_from_slice(&self.z);
            product(self.helper.as_mut(), a, x, &mut self.q);
            let curvature = dot(x, &self.q);
            for ((r, bi), q) in self.r.iter_mut().zip(b).zip(&self.q) {
                *r = bi - q;
            }
            c.filter(&mut self.r);
            r_norm = dot(&self.r, &self.r).sqrt();
            if !(curvature > 0.0 && curvature.is_finite()) {
                // As CG's first iteration would end: x stays at zero, p = z keeps the
                // direction of negative curvature for a caller that can use it (Newton),
                // and r is x's residual, S b.
                x.fill(Vec3::zeros());
                self.p.copy_from_slice(&self.z);
                self.r.copy_from_slice(b);
                c.filter(&mut self.r);
                return SolveStats {
                    iterations: 0,
                    residual: 1.0,
                    converged: false,
                    at_rounding_floor: false,
                    setup_seconds,
                    negative_curvature: curvature.is_finite(),
                };
            }
            if r_norm <= wanted {
                return SolveStats {
                    iterations: 1,
                    residual: r_norm / b_norm,
                    converged: true,
                    at_rounding_floor: false,
                    setup_seconds,
                    negative_curvature: false,
                };
            }
            shortcut = 1;
        } else if let Some(r0) = residual {
            self.r.copy_from_slice(r0);
            r_norm = dot(&self.r, &self.r).sqrt();
        } else if x.iter().any(|xi| *xi != Vec3::zeros()) {
            product(self.helper.as_mut(), a, x, &mut self.q);
            for ((r, bi), q) in self.r.iter_mut().zip(b).zip(&self.q) {
                *r = bi - q;
            }
            c.filter(&mut self.r);
            r_norm = dot(&self.r, &self.r).sqrt();
        }
        // A cheap over-estimate of the rounding floor first; the exact one (a product with
        // |A|) only once the residual gets down to the cheap one.
        let mut floor = rounding_floor(self.diag_max, x);
        let mut floor_is_exact = false;
        if r_norm > b_norm || r_norm.is_nan() {
            // A warm start worse than zero (or not finite): start from zero instead.
            x.fill(Vec3::zeros());
            self.r.copy_from_slice(b);
            c.filter(&mut self.r);
            r_norm = b_norm;
        }
        self.precondition(c);
        let mut rz = dot(&self.r, &self.z);
        // A preconditioner indefinite along r (r . z <= 0: block-Jacobi's or a smoother's
        // inverses of Newton's indefinite diagonal blocks) gives way to r itself for the
        // iteration, and the direction restarts (beta = 0). Without it, r . z = 0 takes
        // alpha = 0 and then a 0 / 0 beta; r . z < 0 steps with alpha < 0 along a direction
        // the residual's norm says nothing of. A non-finite r . z (a V-cycle that
        // overflowed: NaN, or -inf) is left to end the solve, for `solve_from`'s fresh
        // levels. (docs/performance.md, "the breakdown rule", has what it changed.)
        let mut restarted = rz <= 0.0 && rz.is_finite();
        if restarted {
            self.z.copy_from_slice(&self.r);
            rz = dot(&self.r, &self.r);
        }
        self.p.copy_from_slice(&self.z);
        let mut iterations = shortcut;
        let mut negative_curvature = false;
        while r_norm > wanted && iterations < self.max_iterations {
            if !floor_is_exact && r_norm <= NEAR_FLOOR * b_norm {
                // The cheap floor grows with x, and from a zero guess it started at 0: near
                // the floor, take it from the current x (and at least the b part of the
                // exact one), so a tolerance below it stops there, not at the cap.
                floor = rounding_floor(self.diag_max, x).max(16.0 * f64::EPSILON * b_norm);
            }
            if r_norm <= floor {
                if floor_is_exact {
                    break;
                }
                floor = exact_rounding_floor(a, x, b_norm);
                floor_is_exact = true;
                if r_norm <= floor {
                    break;
                }
            }
            product(self.helper.as_mut(), a, &self.p, &mut self.q);
            c.filter(&mut self.q);
            let pq = dot(&self.p, &self.q);
            if pq <= 0.0 || !pq.is_finite() {
                // Not positive definite along p: report non-convergence, and keep p for a
                // caller that can use a direction of negative curvature (Newton).
                negative_curvature = pq.is_finite();
                break;
            }
            let alpha = rz / pq;
            for ((xi, ri), (pi, qi)) in x
                .iter_mut()
                .zip(self.r.iter_mut())
                .zip(self.p.iter().zip(&self.q))
            {
                *xi += pi * alpha;
                *ri -= qi * alpha;
            }
            iterations += 1;
            r_norm = dot(&self.r, &self.r).sqrt();
            if r_norm <= wanted || iterations >= self.max_iterations {
                // Done: the next direction (a preconditioner application, a V-cycle with
                // multigrid) would not be used.
                break;
            }
            self.precondition(c);
            let mut rz_new = dot(&self.r, &self.z);
            // As before the loop: r where the preconditioner is indefinite along it.
            let restart = rz_new <= 0.0 && rz_new.is_finite();
            if restart {
                self.z.copy_from_slice(&self.r);
                rz_new = dot(&self.r, &self.r);
            }
            // The multigrid hierarchy may be in f32, so not exactly the same operator every
            // time: the flexible (Polak-Ribiere) beta, z_new . (r_new - r_old) / rz_old with
            // r_new - r_old = -alpha q, keeps CG converging (Notay 2000). Equal to
            // rz_new / rz for a fixed preconditioner.
            // After a restart the last direction was r, not the preconditioned z, so the
            // fixed beta's z_new . r_old = 0 does not hold: the flexible one then.
            let beta = if restart {
                0.0
            } else if self.multigrid.is_some() || restarted {
                -alpha * dot(&self.z, &self.q) / rz
            } else {
                rz_new / rz
            };
            restarted = restart;
            rz = rz_new;
            for (pi, zi) in self.p.iter_mut().zip(&self.z) {
                *pi = zi + *pi * beta;
            }
        }
        let residual = r_norm / b_norm;
        if r_norm > wanted && !floor_is_exact {
            floor = exact_rounding_floor(a, x, b_norm);
        }
        SolveStats {
            iterations,
            residual,
            converged: r_norm <= wanted,
            at_rounding_floor: r_norm > wanted && r_norm <= floor,
            setup_seconds,
            negative_curvature,
        }
    }

    /// The last search direction: after a solve that reported `negative_curvature`, one along
    /// which p^T A p <= 0.
    pub fn curvature_direction(&self) -> &[Vec3] {
        &self.p
    }
}

/// y = A x, the second half of the rows on the helper thread if there is one.
fn product(helper: Option<&mut Helper>, a: &BlockMatrix, x: &[Vec3], y: &mut [Vec3]) {
    let Some(helper) = helper else {
        return a.mul(x, y);
    };
    let mid = y.len() / 2;
    let (lo, hi) = y.split_at_mut(mid);
    let hi = Mutex::new(hi);
    helper.join(|| a.mul_rows(0, x, lo), &|| {
        a.mul_rows(mid, x, &mut hi.lock().unwrap_or_else(|p| p.into_inner()))
    });
}

/// An over-estimate of the rounding error of a residual b - A x: eps ||A|| ||x|| with
/// ||A|| bounded by a few times the largest diagonal block.
/// Below this relative residual the cheap rounding floor is taken again from the current x.
const NEAR_FLOOR: f64 = 1e-8;

fn rounding_floor(diag_max: f64, x: &[Vec3]) -> f64 {
    16.0 * f64::EPSILON * diag_max * dot(x, x).sqrt()
}

/// The rounding error of a residual b - A x, elementwise: a few eps (|| |A| |x| || + ||b||).
/// A residual below it is noise: no solver can do better for this right-hand side.
pub fn exact_rounding_floor(a: &BlockMatrix, x: &[Vec3], b_norm: f64) -> f64 {
    4.0 * f64::EPSILON * (a.abs_mul_norm(x) + b_norm)
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::matrix::Sym3;

    /// Two particles without couplings, each block `d` times the identity.
    fn diagonal(d: [f64; 2]) -> BlockMatrix {
        let mut a = BlockMatrix::from_couplings(2, &[]);
        for (i, di) in d.into_iter().enumerate() {
            *a.diag_mut(i) = Sym3::diagonal(di);
        }
        a
    }

    #[test]
    fn a_block_diagonal_system_is_solved_in_one_application() {
        let a = diagonal([2.0, 4.0]);
        let c = Constraints::new(2, &[]);
        let mut pcg = Pcg::new(2, 1e-12, 100, Preconditioner::BlockJacobi);
        let b = [Vec3::new(2.0, 4.0, 6.0), Vec3::new(4.0, 8.0, -4.0)];
        let mut x = [Vec3::zeros(); 2];
        let st = pcg.solve(&a, &b, &c, &mut x);
        assert!(st.converged && st.iterations == 1, "{st:?}");
        assert!((x[0] - Vec3::new(1.0, 2.0, 3.0)).norm() < 1e-14, "{x:?}");
        assert!((x[1] - Vec3::new(1.0, 2.0, -1.0)).norm() < 1e-14, "{x:?}");
    }

    /// What the Rosenbrock stages' rule rests on (`projects_stages`): on a block-diagonal A,
    /// block-Jacobi PCG ignores its starting guess, given with its residual or not; the
    /// same x, bit for bit, and the same iterations as from zero.
    #[test]
    fn a_block_diagonal_solve_ignores_its_guess() {
        let a = diagonal([3.0, 7.0]);
        let c = Constraints::new(2, &[]);
        let mut pcg = Pcg::new(2, 1e-8, 100, Preconditioner::BlockJacobi);
        assert!(pcg.exact_in_one(&a));
        let b = [Vec3::new(2.0, 4.0, 6.0), Vec3::new(4.0, 8.0, -4.0)];
        let mut zero = [Vec3::zeros(); 2];
        let from_zero = pcg.solve(&a, &b, &c, &mut zero);
        let guess = [Vec3::new(0.1, 1.0 / 3.0, 2.9), Vec3::new(0.7, 1.9, -0.3)];
        let mut r = [Vec3::zeros(); 2];
        a.mul(&guess, &mut r);
        for (ri, bi) in r.iter_mut().zip(&b) {
            *ri = bi - *ri;
        }
        for residual in [None, Some(&r[..])] {
            let mut x = guess;
            let st = pcg.solve_from(&a, &b, &c, &mut x, false, residual);
            assert!(
                st.converged && st.iterations == from_zero.iterations,
                "{st:?}"
            );
            assert_eq!(x, zero, "with residual {residual:?}");
        }
    }

    /// A block-diagonal A whose shortcut does not solve it (a singular block, which
    /// block-Jacobi leaves uninverted): CG goes on from the shortcut's x, and the shortcut's
    /// application counts as the first iteration. [[1, 1, 0], [1, 1, 0], [0, 0, 1]] x =
    /// (1, 1, 0): the shortcut's x = b leaves r = (-1, -1, 0); one CG step from there reaches
    /// (0.5, 0.5, 0).
    #[test]
    fn a_shortcut_that_does_not_solve_counts_as_the_first_iteration() {
        let mut a = diagonal([1.0, 1.0]);
        *a.diag_mut(0) = Sym3::new(1.0, 1.0, 1.0, 1.0, 0.0, 0.0);
        let c = Constraints::new(2, &[]);
        let b = [Vec3::new(1.0, 1.0, 0.0), Vec3::new(2.0, 0.0, 0.0)];
        let mut pcg = Pcg::new(2, 1e-12, 100, Preconditioner::BlockJacobi);
        let mut x = [Vec3::zeros(); 2];
        let st = pcg.solve(&a, &b, &c, &mut x);
        assert!(st.converged && st.iterations == 2, "{st:?}");
        assert!((x[0] - Vec3::new(0.5, 0.5, 0.0)).norm() < 1e-14, "{x:?}");
        assert!((x[1] - Vec3::new(2.0, 0.0, 0.0)).norm() < 1e-14, "{x:?}");
        // With a cap of one iteration, the shortcut's application is that one.
        let mut capped = Pcg::new(2, 1e-12, 1, Preconditioner::BlockJacobi);
        let mut x = [Vec3::zeros(); 2];
        let st = capped.solve(&a, &b, &c, &mut x);
        assert!(!st.converged && st.iterations == 1, "{st:?}");
    }

    /// An indefinite block-diagonal A (a negative block): not converged, with the direction
    /// of negative curvature kept, as CG's first iteration ends, even though z solves it.
    #[test]
    fn a_negative_block_is_reported_as_negative_curvature_not_solved() {
        let a = diagonal([-2.0, -2.0]);
        let c = Constraints::new(2, &[]);
        let mut pcg = Pcg::new(2, 1e-6, 100, Preconditioner::BlockJacobi);
        let b = [Vec3::new(1.0, 0.0, 0.0), Vec3::new(0.0, 1.0, 0.0)];
        let mut x = [Vec3::zeros(); 2];
        let st = pcg.solve(&a, &b, &c, &mut x);
        assert!(!st.converged && st.negative_curvature, "{st:?}");
        assert_eq!(x, [Vec3::zeros(); 2]);
    }

    /// Two particles coupled by A_01 = A_10 = -0.5 I, particle 1's block I and particle 0's
    /// diag(1, d, 1) at row y (d < 0: an indefinite block, as Newton's can be), solved from
    /// zero by block-Jacobi PCG to 1e-8 in at most 50 iterations.
    fn block_jacobi_on_a_coupled_pair(d: f64, b: &[Vec3; 2]) -> (BlockMatrix, Pcg, SolveStats) {
        let mut a = BlockMatrix::from_couplings(2, &[(0, 1)]);
        *a.diag_mut(0) = Sym3::new(1.0, d, 1.0, 0.0, 0.0, 0.0);
        *a.diag_mut(1) = Sym3::diagonal(1.0);
        // set_pair sets A_01 = A_10 = -b.
        a.set_pair(0, 1, &Sym3::diagonal(0.5));
        let c = Constraints::new(2, &[]);
        let mut pcg = Pcg::new(2, 1e-8, 50, Preconditioner::BlockJacobi);
        let mut x = [Vec3::zeros(); 2];
        let st = pcg.solve(&a, b, &c, &mut x);
        (a, pcg, st)
    }

    /// An indefinite preconditioner along the residual (block-Jacobi on Newton's matrix, a
    /// diagonal block with a negative eigenvalue): r . z = 0 here, exactly, with r != 0, and
    /// z^T A z > 0. Without the breakdown rule PCG takes alpha = 0 (no step), then
    /// beta = 0 / 0, and stops on a NaN direction, unconverged and with no direction of
    /// curvature for Newton (tried); with it, z = r, along which A curves down: the solve
    /// ends there with that direction, checked with the matrix here.
    #[test]
    fn a_preconditioner_indefinite_along_the_residual_gives_way_to_the_residual() {
        // z = D^-1 b = ((1, -2, 0), (1, 1, 1)): r . z = 1 - 4 + 3 = 0, z^T A z = -3 + 3 +
        // 2 (-0.5) (-1) = 1; r^T A r = -3 + 3 + 2 (-0.5) 3 = -3.
        let b = [Vec3::new(1.0, 2.0, 0.0), Vec3::new(1.0, 1.0, 1.0)];
        let (a, pcg, st) = block_jacobi_on_a_coupled_pair(-1.0, &b);
        assert!(!st.converged && st.negative_curvature, "{st:?}");
        assert!(st.residual.is_finite(), "{st:?}");
        let p = pcg.curvature_direction().to_vec();
        let mut ap = vec![Vec3::zeros(); 2];
        a.mul(&p, &mut ap);
        let pap = dot(&p, &ap);
        assert!(
            pap < 0.0 && p.iter().all(|v| v.iter().all(|c| c.is_finite())),
            "{p:?} {pap}"
        );
    }

    /// After a restart (the direction was r, the preconditioner being indefinite along it)
    /// the next beta is the flexible one, -alpha z . q / (r . z)_old = -z . A p / p . A p,
    /// which makes the next direction A-conjugate to the restart's. The fixed beta
    /// (r . z)_new / (r . z)_old assumes z_new . r_old = 0, which holds only when the last
    /// direction was built from z. On the coupled pair with d = -1 and this b (found by a
    /// search of small integer b in a replica of the loop): no restart before the first
    /// iteration, one after it, then a third iteration that ends at negative curvature; the
    /// third direction is A-conjugate to the second to rounding. With the fixed beta there
    /// it is not (p2 . A p1 = -107 against |p2| |A p1| = 228, in the replica), A curves up
    /// along p2, and the solve goes on to a fourth direction: with the fixed beta after a
    /// restart the test fails at its count of iterations (tried).
    #[test]
    fn after_a_restart_the_next_direction_is_conjugate_to_the_restarts() {
        let b = [Vec3::new(-2.0, -3.0, -3.0), Vec3::new(2.0, 3.0, -3.0)];
        // Block-Jacobi's z = D^-1 r, D = (diag(1, -1, 1), I).
        let z_of = |r: &[Vec3]| [Vec3::new(r[0].x, -r[0].y, r[0].z), r[1]];
        let solve_capped = |cap: u32| {
            let mut a = BlockMatrix::from_couplings(2, &[(0, 1)]);
            *a.diag_mut(0) = Sym3::new(1.0, -1.0, 1.0, 0.0, 0.0, 0.0);
            *a.diag_mut(1) = Sym3::diagonal(1.0);
            a.set_pair(0, 1, &Sym3::diagonal(0.5));
            let c = Constraints::new(2, &[]);
            let mut pcg = Pcg::new(2, 1e-12, cap, Preconditioner::BlockJacobi);
            let mut x = [Vec3::zeros(); 2];
            let st = pcg.solve(&a, &b, &c, &mut x);
            let p = pcg.curvature_direction().to_vec();
            let r = pcg.residual().to_vec();
            (a, st, p, r)
        };
        // The premises: r0 . z0 > 0 (no restart at the start), r1 . z1 < 0 (a restart after
        // the first iteration), and the second direction is r1 itself.
        assert!(dot(&b, &z_of(&b)) > 0.0);
        let (_, st1, _, r1) = solve_capped(1);
        assert!(!st1.converged && st1.iterations == 1, "{st1:?}");
        let rz1 = dot(&r1, &z_of(&r1));
        assert!(rz1 < 0.0, "r1 . z1 = {rz1}");
        let (a, st2, p1, _) = solve_capped(2);
        assert!(!st2.converged && st2.iterations == 2, "{st2:?}");
        assert_eq!(p1, r1, "the direction after the restart is the residual");
        // The third iteration meets negative curvature along p2, the direction after the
        // restart's, which the solve keeps.
        let (_, st, p2, _) = solve_capped(50);
        assert!(
            !st.converged && st.negative_curvature && st.iterations == 2,
            "{st:?}"
        );
        let mut ap1 = vec![Vec3::zeros(); 2];
        a.mul(&p1, &mut ap1);
        let conj = dot(&p2, &ap1);
        let scale = dot(&p2, &p2).sqrt() * dot(&ap1, &ap1).sqrt();
        assert!(
            conj.abs() <= 1e-12 * scale,
            "p2 . A p1 = {conj} against |p2| |A p1| = {scale}"
        );
    }

    /// A preconditioner whose output is not finite (here block-Jacobi's inverse of a block
    /// with a -1e-310 pivot at row y, so r . z = -inf; with multigrid, a V-cycle that overflowed) is
    /// not taken for an indefinite one: the solve ends at once, unconverged and with no
    /// direction of curvature, which is what makes `solve_from` restart on fresh levels.
    #[test]
    fn a_non_finite_preconditioner_ends_the_solve_and_is_not_given_way_to() {
        let b = [Vec3::new(1.0, 1.0, 1.0), Vec3::new(1.0, 1.0, 1.0)];
        let (_, _, st) = block_jacobi_on_a_coupled_pair(-1e-310, &b);
        assert!(
            !st.converged && !st.negative_curvature && st.iterations == 0,
            "{st:?}"
        );
    }

    /// A solve given its guess's residual (a Rosenbrock stage's, [`Pcg::solve_from`]) is the
    /// solve from that guess that computes the residual itself, bit for bit, without the
    /// product; and its final residual is S (b - A x) of the x it returns.
    #[test]
    fn a_solve_from_a_guess_and_its_residual_is_the_solve_from_that_guess() {
        let n = 40;
        let a = BlockMatrix::test_chain(n, |i| 4.0 + (i % 3) as f64);
        let c = Constraints::new(n, &[]);
        let b: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new(1.0 + i as f64, -(i as f64).sqrt(), 0.5))
            .collect();
        let guess: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new(0.2 * i as f64, 0.1, -0.05 * i as f64))
            .collect();
        let mut ax = vec![Vec3::zeros(); n];
        a.mul(&guess, &mut ax);
        let r0: Vec<Vec3> = b.iter().zip(&ax).map(|(b, q)| b - q).collect();
        let mut pcg = Pcg::new(n, 1e-6, 100, Preconditioner::Jacobi);
        let (mut x1, mut x2) = (guess.clone(), guess.clone());
        let s1 = pcg.solve_with(&a, &b, &c, &mut x1, true);
        let s2 = pcg.solve_from(&a, &b, &c, &mut x2, false, Some(&r0));
        assert!(s1.converged && s1.iterations > 1, "{s1:?}");
        let s1 = SolveStats {
            setup_seconds: 0.0,
            ..s1
        };
        assert_eq!((s1, &x1), (s2, &x2));
        a.mul(&x2, &mut ax);
        for ((r, b), q) in pcg.residual().iter().zip(&b).zip(&ax) {
            assert!((r - (b - q)).norm() < 1e-12, "{r} against {}", b - q);
        }
    }

    /// From a zero guess a tolerance below the rounding floor stops at the floor, not at the
    /// iteration cap (the cheap floor, 0 at x = 0, is taken again near the floor).
    #[test]
    fn a_tolerance_below_the_rounding_floor_stops_at_the_floor_from_zero() {
        let n = 64;
        let a = BlockMatrix::test_chain(n, |_| 4.0);
        let c = Constraints::new(n, &[]);
        let mut pcg = Pcg::new(n, 1e-300, 10_000, Preconditioner::Jacobi);
        let b: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new(1.0 + i as f64, -(i as f64).sqrt(), 0.5))
            .collect();
        let mut x = vec![Vec3::zeros(); n];
        let st = pcg.solve(&a, &b, &c, &mut x);
        assert!(st.at_rounding_floor, "{st:?}");
        assert!(st.iterations < 1000, "ran to {} iterations", st.iterations);
    }
}
