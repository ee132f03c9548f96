//! Linear solvers for A dv = b within the constraint filter.
//!
//! [`pcg`]: Baraff & Witkin's filtered preconditioned conjugate gradient, warm-started.
//! [`cholesky`]: faer's sparse Cholesky of the filtered system, symbolic analysis once.
//! [`multigrid`]: a geometric multigrid V-cycle, PCG's preconditioner on grid scenes.

pub mod cholesky;
pub mod helper;
pub mod multigrid;
pub mod pcg;

use super::clock::Clock;
use super::constraints::Constraints;
use super::matrix::BlockMatrix;
use super::Vec3;

pub use cholesky::Cholesky;
pub use multigrid::{GridHint, Multigrid};
pub use pcg::{Pcg, Preconditioner};

/// What one linear solve reports.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct SolveStats {
    pub iterations: u32,
    /// Final filtered residual relative to the filtered right-hand side.
    pub residual: f64,
    /// The residual reached tol ||S b||.
    pub converged: bool,
    /// Stopped short of the tolerance at the rounding floor of A x: more iterations, substeps
    /// or another solver cannot do better for this right-hand side.
    pub at_rounding_floor: bool,
    /// Of the solve's time, the part spent building the preconditioner (PCG) or the numeric
    /// factor (Cholesky).
    pub setup_seconds: f64,
    /// PCG stopped on a direction p with p^T A p <= 0: A is not positive definite, and
    /// [`LinearSolver::curvature_direction`] is that p.
    pub negative_curvature: bool,
}

impl SolveStats {
    /// The system could not be solved in f64: its right-hand side's norm overflowed (or was
    /// NaN), or the arithmetic did on the way; a solve reports that as a NaN residual.
    pub fn non_finite(&self) -> bool {
        self.residual.is_nan()
    }
}

// One per simulation (and one fallback), never in a collection: the size of its PCG
// variant costs nothing, and a box would put a pointer chase in front of every solve.
#[allow(clippy::large_enum_variant)]
pub enum LinearSolver {
    Pcg(Pcg),
    Cholesky(Box<Cholesky>),
}

impl LinearSolver {
    /// Solves A x = b with x filtered; `x` holds the initial guess on entry.
    pub fn solve(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
    ) -> SolveStats {
        match self {
            LinearSolver::Pcg(p) => p.solve(a, b, c, x),
            LinearSolver::Cholesky(ch) => ch.solve(a, b, c, x),
        }
    }

    /// [`LinearSolver::solve`] with the preconditioner (PCG) or factor (Cholesky) of the
    /// previous solve: `a` must not have changed since. One setup serves every stage of a
    /// Rosenbrock step.
    pub fn solve_again(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
    ) -> SolveStats {
        match self {
            LinearSolver::Pcg(p) => p.solve_with(a, b, c, x, false),
            LinearSolver::Cholesky(ch) => ch.solve_with(a, b, c, x, false),
        }
    }

    /// [`LinearSolver::solve_again`] from the guess in `x`, whose filtered residual
    /// S (b - A x) is `residual` (PCG starts from it without a product A x; Cholesky solves
    /// exactly and needs neither).
    pub fn solve_again_from(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
        residual: &[Vec3],
    ) -> SolveStats {
        match self {
            LinearSolver::Pcg(p) => p.solve_from(a, b, c, x, false, Some(residual)),
            LinearSolver::Cholesky(ch) => ch.solve_with(a, b, c, x, false),
        }
    }

    /// True when a solve of `a` does not use the starting guess in `x`: Cholesky (a direct
    /// solve), and PCG where it takes its block-diagonal shortcut ([`Pcg::exact_in_one`]).
    /// A guess can save such a solve nothing.
    pub fn ignores_guess(&self, a: &BlockMatrix) -> bool {
        match self {
            LinearSolver::Pcg(p) => p.exact_in_one(a),
            LinearSolver::Cholesky(_) => true,
        }
    }

    /// The filtered residual S (b - A x) the last PCG solve ended with (None for Cholesky,
    /// whose solves are exact).
    pub fn residual(&self) -> Option<&[Vec3]> {
        match self {
            LinearSolver::Pcg(p) => Some(p.residual()),
            LinearSolver::Cholesky(_) => None,
        }
    }

    /// After a solve that reported `negative_curvature`: the direction along which A is not
    /// positive (filtered). None for Cholesky, which only fails.
    pub fn curvature_direction(&self) -> Option<&[Vec3]> {
        match self {
            LinearSolver::Pcg(p) => Some(p.curvature_direction()),
            LinearSolver::Cholesky(_) => None,
        }
    }

    /// Sets the stopwatch of the setups' seconds (clock.rs).
    pub fn set_clock(&mut self, clock: Clock) {
        match self {
            LinearSolver::Pcg(p) => p.clock = clock,
            LinearSolver::Cholesky(ch) => ch.clock = clock,
        }
    }

    /// The second thread of a PCG on two (`solver.threads = 2`), for an assembly to share
    /// (`assemble_on`); None on one thread and for Cholesky.
    pub fn helper(&mut self) -> Option<&mut helper::Helper> {
        match self {
            LinearSolver::Pcg(p) => p.helper(),
            LinearSolver::Cholesky(_) => None,
        }
    }

    /// Forgets what the solver learnt from earlier solves that a new start must not use
    /// (the multigrid's kept coarse levels: its next setup is fresh). Cholesky keeps nothing.
    pub fn forget(&mut self) {
        if let LinearSolver::Pcg(p) = self {
            p.forget();
        }
    }

    /// Whether the latest setup kept the multigrid's coarse levels of an earlier one
    /// (`solver.coarse_reuse`); false without a multigrid.
    pub fn reused_coarse_levels(&self) -> bool {
        match self {
            LinearSolver::Pcg(p) => p.multigrid().is_some_and(|m| m.reused_coarse_levels()),
            LinearSolver::Cholesky(_) => false,
        }
    }

    /// Preconditioner setups (PCG) or numeric factorisations (Cholesky) so far.
    pub fn setups(&self) -> u64 {
        match self {
            LinearSolver::Pcg(p) => p.setups,
            LinearSolver::Cholesky(ch) => ch.setups,
        }
    }

    /// The relative tolerance of a solve.
    pub fn tolerance(&self) -> f64 {
        match self {
            LinearSolver::Pcg(p) => p.tolerance,
            LinearSolver::Cholesky(ch) => ch.tolerance,
        }
    }

    /// Sets the relative tolerance of the solves that follow (Newton's forcing term).
    pub fn set_tolerance(&mut self, tolerance: f64) {
        match self {
            LinearSolver::Pcg(p) => p.tolerance = tolerance,
            LinearSolver::Cholesky(ch) => ch.tolerance = tolerance,
        }
    }

    /// Bytes one PCG iteration touches (None for Cholesky).
    pub fn bytes_per_iteration(&self, a: &BlockMatrix) -> Option<usize> {
        match self {
            LinearSolver::Pcg(p) => Some(p.bytes_per_iteration(a)),
            LinearSolver::Cholesky(_) => None,
        }
    }

    /// The multigrid hierarchy's precision ("f32" or "f64"), when PCG uses one.
    pub fn multigrid_precision(&self) -> Option<&'static str> {
        match self {
            LinearSolver::Pcg(p) => p.multigrid_precision(),
            LinearSolver::Cholesky(_) => None,
        }
    }

    pub fn name(&self) -> &'static str {
        match self {
            LinearSolver::Pcg(_) => "pcg",
            LinearSolver::Cholesky(_) => "cholesky",
        }
    }
}

/// || S (b - A x) || / || S b ||, using `scratch` for A x.
pub fn relative_residual(
    a: &BlockMatrix,
    b: &[Vec3],
    c: &Constraints,
    x: &[Vec3],
    scratch: &mut [Vec3],
) -> f64 {
    a.mul(x, scratch);
    for (r, bi) in scratch.iter_mut().zip(b) {
        *r = bi - *r;
    }
    c.filter(scratch);
    let rn = super::state::norm(scratch);
    scratch.copy_from_slice(b);
    c.filter(scratch);
    let bn = super::state::norm(scratch);
    if bn == 0.0 {
        rn
    } else {
        rn / bn
    }
}
