//! Geometric multigrid V-cycle as a PCG preconditioner, for grid scenes (the cloth).
//!
//! Levels coarsen the nx x ny grid by two in each direction that still has three nodes or
//! more (keeping both edges; a thin grid goes on coarsening along its long side alone) until a
//! level has at most [`BOTTOM_NODES`] nodes, with
//! bilinear prolongation P (scalar weights times I3) and Galerkin coarse operators
//! A_c = P^T A_f P. Level 0 is a copy of the filtered system A_f = S A S + (I - S), so pins
//! and other constraints are seen by every level and no sweep needs to filter. Smoothing is
//! a symmetric block Gauss-Seidel sweep on each side of the coarse correction (a forward and
//! a backward sweep before, fused with the residual; the same after), three passes over a
//! level's blocks a cycle (cycle.rs); the bottom level is solved by a dense Cholesky (of
//! L |D| L^T where the bottom is indefinite, setup.rs). With a zero initial guess and an
//! SPD A this V-cycle is a fixed symmetric positive definite operator, which CG needs.
//!
//! The hierarchy is kept in f32 while the system is mild enough (the diagonal at most
//! [`F32_STIFFNESS_LIMIT`] times the mass, in size) and every block of level 0 is exactly
//! symmetric: a preconditioner needs no more digits, and an f32 block is then its diagonal and three
//! off-diagonal values in two four-lane registers ([`Sym`]), 32 bytes (48 in the f64 system), a
//! product three register multiplies and two shuffles. A symmetric block of (j, i) is the
//! block of (i, j), so a level keeps one block per pair, as the system matrix does, and its
//! two slots index it ([`Csr::index`]): the sweeps and the Galerkin products stream half the
//! blocks, the setup fills and sums half (a 316 x 316 cloth step 9% faster, its setup 29 ->
//! 21 ms; docs/performance.md). The V-cycle and the setup stream
//! these blocks (at 100k particles, bound by memory): with them a cloth-100 step takes 12%
//! (32 x 32) to 25% (100 x 100) less time than with 48-byte blocks of three padded columns
//! (docs/performance.md). A stiffer system switches the hierarchy to f64 (the same symmetric
//! form, 64 bytes a block), a filter that projects (a line or plane constraint: S_i A_ij S_j
//! is not symmetric) to f64 in three columns ([`Any64`], 96 bytes), for good (once, at the
//! setup that sees it). Structures and the Galerkin plans are built once per scene; each
//! step refills values in place: no allocation. A step's setup may keep the coarse levels
//! of the one before and refill level 0 alone (`solver.coarse_reuse`, [`Reuse`]: while
//! they cost no CG iteration).
//!
//! The files, by when they run: `plan.rs` once per scene (the coarse grids, the structures,
//! the Galerkin plans, the buffers), `setup.rs` every step (level 0, the smoother inverses,
//! the Galerkin products, the bottom's factor), `cycle.rs` every CG iteration (the V-cycle;
//! `split.rs` the same cycle on two threads, `solver.threads = 2`, on grids wide enough),
//! and `blocks.rs` the arithmetic of the blocks and vectors they run in. This file
//! declares the types, each with why it is laid out so, and the public [`Multigrid`].

use std::ops::{Add, AddAssign, Mul, Sub};

use wide::{f32x4, f64x4};

use crate::constraints::Constraints;
use crate::matrix::{BlockMatrix, Sym3};
use crate::state::{try_filled, try_with_capacity};
use crate::{Mat3, Vec3};

use super::helper::Helper;

mod blocks;
mod cycle;
mod plan;
mod setup;
mod split;

/// Where the grid is among the particles: particle `offset + j nx + i` is node (i, j).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GridHint {
    pub nx: usize,
    pub ny: usize,
    pub offset: usize,
}

/// Stop coarsening at this many nodes; solve the bottom densely. The dense bottom is never
/// larger than this: a grid that cannot coarsen below it gets no hierarchy (block-Jacobi).
pub const BOTTOM_NODES: usize = 40;

/// Largest |a_00| + |a_11| + |a_22| of a diagonal block over m_i kept in f32 (the trace for
/// an SPD block). Rounding the operator to f32 perturbs it by about 6e-8 of its size; at
/// this ratio that stays a few percent of the mass term, so the levels of an SPD A remain
/// positive definite. A setup past it moves the hierarchy to f64 for good (one rebuild,
/// which allocates).
pub const F32_STIFFNESS_LIMIT: f64 = 1e5;

/// The scalar a hierarchy is stored in, its four-lane vector and its block: f32 and f64
/// hierarchies store each block in the symmetric form [`Sym`] (32 and 64 bytes), [`Any64`]
/// ones (f64 too) as three columns, [`Cols`] (96 bytes), which hold any block.
trait Real: Copy + Default + 'static {
    type X4: Copy
        + Default
        + Add<Output = Self::X4>
        + Sub<Output = Self::X4>
        + Mul<Output = Self::X4>
        + AddAssign;
    type Block: Blk<Self>;
    fn of(x: f64) -> Self;
    fn get(self) -> f64;
    fn splat(x: Self) -> Self::X4;
    fn pack(a: [Self; 4]) -> Self::X4;
    fn lanes(x: Self::X4) -> [Self; 4];
}

/// f64 for a hierarchy whose level 0 has an unsymmetric block (a line or plane filter):
/// its blocks are three columns, [`Cols`].
#[derive(Clone, Copy, Default)]
struct Any64(f64);

/// A 3-vector in four lanes (the fourth stays zero).
#[derive(Clone, Copy, Default)]
struct V4<T: Real>(T::X4);

/// A 3x3 block in a hierarchy's storage.
type Block<T> = <T as Real>::Block;

/// What the levels do with a block: the sweeps' products, the Galerkin sums, the conversions.
trait Blk<T: Real>: Copy + Default {
    /// Whether the block of (j, i) is the block of (i, j) itself, so that a level keeps one
    /// block for both slots of a pair ([`Csr::index`]): true of a symmetric block, false of
    /// columns (there the block of (j, i) is the transpose).
    const SHARED: bool;
    /// Whether `m` is stored exactly (else [`Blk::of`] keeps an approximation of it).
    fn holds(m: &Mat3) -> bool;
    fn of(m: &Mat3) -> Self;
    fn get(&self) -> Mat3;
    /// self x.
    fn mul(&self, x: &V4<T>) -> V4<T>;
    /// s - self x.
    #[inline(always)]
    fn sub_mul(&self, s: &V4<T>, x: &V4<T>) -> V4<T> {
        V4(s.0 - self.mul(x).0)
    }
    fn transpose(&self) -> Self;
    /// self += w b.
    fn add_scaled(&mut self, w: T, b: &Self);
    /// An exactly symmetric block (always held by either kind).
    fn of_sym(s: &Sym3) -> Self {
        Self::of(&s.get())
    }
    /// -self, exactly.
    #[inline(always)]
    fn negated(&self) -> Self {
        let mut z = Self::default();
        z.add_scaled(T::of(-1.0), self);
        z
    }
}

/// Any 3x3 block as three columns of four lanes (the fourth lane of each stays zero), so a
/// block-vector product is three whole-register multiplies and adds.
#[derive(Clone, Copy, Default)]
struct Cols<T: Real>([T::X4; 3]);

/// An exactly symmetric 3x3 block in two vectors of four lanes, 32 bytes in f32 and 64 in
/// f64 where [`Cols`] takes 48 and 96: the diagonal (A00, A11, A22) and the off-diagonal
/// (A01, A12, A20). Every block of a hierarchy in f32 or f64 is one: a spring's block is
/// built exactly symmetric (`Linearization::pair_axis`), every other effect's too, a pin's
/// filter keeps or zeroes a block whole, and a Galerkin block is a weighted sum of them. A
/// filter that projects (a particle on a line or plane) makes S_i A_ij S_j unsymmetric: the
/// setup that meets one moves the hierarchy to [`Any64`] ([`Multigrid::setup`]).
///
/// The product is y = D x + O (x1, x2, x0) + O' (x2, x0, x1), O' = (A02, A10, A21) being O
/// rotated: two rotations of x and one of O, where three columns need three broadcasts of
/// x, so as many shuffles for a third fewer bytes. The sums run in another order than
/// [`Cols`]' (lane 1 adds A11 x1 first, not A10 x0), so the V-cycle rounds differently
/// from one over columns, within the precision's rounding.
#[derive(Clone, Copy, Default)]
struct Sym<T: Real> {
    d: T::X4,
    o: T::X4,
}

/// A level's block-sparse structure (CSR, both triangles, diagonal present).
struct Csr {
    rows: Vec<u32>,
    cols: Vec<u32>,
    diag: Vec<u32>,
    /// Per slot, the index of its block among the level's stored blocks. Shared blocks
    /// ([`Blk::SHARED`]): the BlockMatrix's own numbering, each diagonal block and each
    /// pair's one block, so the two slots of a pair read one block (the sweeps and the
    /// Galerkin product stream half the blocks, and the setup computes half); columns: the
    /// slot itself.
    index: Vec<u32>,
    /// How many blocks the level stores.
    stored: usize,
    /// The largest j - i over the blocks (i, j): how far ahead of its row a row reaches.
    reach: usize,
}

/// One level's transfer to the next coarser one, and the plan of its Galerkin product.
///
/// A_c = P^T A P is computed a fine row at a time: row i of A P, one entry per coarse column
/// it reaches (a local accumulator, summed in registers), each scattered, weighted, into the
/// coarse rows of i's parents as soon as it is summed. A P never goes to memory. A_c is
/// symmetric: only its upper triangle is accumulated, and each block below the diagonal is
/// then the transpose of its mirror (half the scatter, and A_c exactly symmetric). So a
/// coarse column left of every parent of the row is never needed, and the plan leaves it out.
///
/// Both halves of a row's product are flat lists (the plan is made once per scene, the
/// product every step): the gather walks one list of (block, accumulator, weight), grouped by
/// accumulator, not the row's blocks and then each column's parents, and the scatter one of
/// (coarse slot, accumulator, weight); `runs` counts each accumulator's share of both. Each
/// accumulator and each coarse block gets the adds of the nested walk in its order, so the
/// same sums, in far fewer instructions (docs/performance.md). A gather entry is one packed
/// u32 and a weight a byte's index into the level's few distinct weights (bilinear P has
/// three: 1, 1/2, 1/4), so the plan streams 4 bytes a gather, not 8: at 100k particles the
/// setup is bound by memory, and 8-byte entries made it 10% slower there. Every entry is
/// checked once, when the plan is made, and `galerkin_row` reads without bounds checks.
struct Transfer<T: Real> {
    /// The parents of fine node i are `parents[parent_start[i]..parent_start[i + 1]]`.
    parent_start: Vec<u32>,
    parents: Vec<(u32, T)>,
    /// Row i's local accumulators are `local_start[i]..local_start[i + 1]` (as counts).
    local_start: Vec<u32>,
    /// The distinct weights of P, which the gather and the scatter index.
    weights: Vec<T>,
    /// Row i's gather is `gather[gather_start[i]..gather_start[i + 1]]`: for each block of the
    /// row and each parent of its column that is a kept accumulator, (the block's offset in
    /// the row, the local accumulator, the parent's weight), packed by [`Gather`]; grouped by
    /// accumulator, each group in the row's order.
    gather_start: Vec<u32>,
    gather: Vec<u32>,
    /// Row i's scatter is `scatter[scatter_start[i]..scatter_start[i + 1]]`: (coarse slot,
    /// local accumulator, the weight of the row's parent), for the coarse blocks on and above
    /// the diagonal only.
    scatter_start: Vec<u32>,
    scatter: Vec<(u32, u16, u16)>,
    /// (slot below the diagonal, slot of its transpose above it) of every coarse block below.
    mirror: Vec<(u32, u32)>,
    /// Per local accumulator of each row (row i's are `local_start[i]..`): how many gathers
    /// it sums and how many coarse blocks it is scattered to. A row's gathers and scatters
    /// are grouped by accumulator, in the accumulators' order.
    runs: Vec<(u16, u16)>,
    /// How many blocks the coarse level stores (what the scatter's slots index).
    coarse_stored: usize,
}

/// A gather entry packed in a u32: the block's offset in its row (12 bits), the local
/// accumulator (12 bits), the weight's index (8 bits).
struct Gather;

struct Level<T: Real> {
    n: usize,
    csr: Csr,
    a: Vec<Block<T>>,
    dinv: Vec<Block<T>>,
    x: Vec<V4<T>>,
    b: Vec<V4<T>>,
    r: Vec<V4<T>>,
    /// A smoothing's forward sums b_i - sum_{j<i} A_ij x_j, then the presmoothing's changes
    /// (cycle.rs).
    t: Vec<V4<T>>,
    down: Option<Transfer<T>>,
    /// The level's grid: (nx, ny, offset of node (0, 0)).
    grid: (usize, usize, usize),
    /// The level's rows shared between two threads for the V-cycle (`split.rs`), once
    /// planned.
    split: Option<split::LevelSplit<T>>,
    /// The level's setup shared between two threads (setup.rs), once planned.
    setup_split: Option<setup::SetupSplit>,
}

/// The levels in one precision, and the bottom's dense factor (3m x 3m, row-major).
struct Levels<T: Real> {
    levels: Vec<Level<T>>,
    dense: Vec<f64>,
    dense_n: usize,
    /// Per level-0 row, whether it or a column of it has a filter, as of the last setup:
    /// such a row takes `setup::fill_row`, every other one `setup::fill_free_row` (A's
    /// blocks converted, no filter looked up).
    filtered: Vec<bool>,
    /// The two threads' counters of a split V-cycle.
    rendezvous: split::Rendezvous,
}

enum Hierarchy {
    Single(Levels<f32>),
    Double(Levels<f64>),
    DoubleAny(Levels<Any64>),
}

/// One level's share of a V-cycle's bytes ([`Multigrid::level_bytes`]).
#[derive(Clone, Copy, Debug)]
pub struct LevelBytes {
    pub nodes: usize,
    /// The blocks the level stores (a pair's two slots share one when the blocks are
    /// symmetric).
    pub blocks: usize,
    pub bytes: usize,
}

pub struct Multigrid {
    hierarchy: Hierarchy,
    /// Set when the f64 rebuild could not be had (out of memory): the f32 hierarchy stays.
    f64_refused: bool,
    grid: GridHint,
    /// Level 0's masses, to tell when the system is too stiff for f32.
    mass: Vec<f64>,
    /// Levels narrower than this are swept by one thread; None: every cycle on one thread.
    split_width: Option<usize>,
    /// When a setup may keep the coarse levels of an earlier one (`solver.coarse_reuse`).
    reuse: Reuse,
}

/// The coarse levels' reuse (`solver.coarse_reuse`): a setup may refresh level 0 alone (its
/// filtered copy of A and its smoother inverses) and keep the coarse levels, their Galerkin
/// products and the bottom factor, of an earlier setup, at most `max` setups in a row.
///
/// Why it is sound: for an SPD A the V-cycle stays a symmetric positive definite
/// preconditioner with any SPD coarse operators (the same P restricts and prolongs, the
/// smoothing is symmetric), so CG converges to the same tolerance with the same stopping
/// test; only how fast changes.
/// Why it pays: on a cloth the Galerkin products are about half of a setup and a setup a
/// sixth to a quarter of a step, while the coarse correction of one step ago is most often
/// as good as a fresh one (the stiff springs turn little in a step). Where it is not (a
/// 316 x 316 cloth, whose coarse levels carry most of its slow modes), the tries fail and
/// back off.
///
/// When it refreshes (every rule reads only iteration counts, the solve's tolerance and cap,
/// and the filters, so one and two threads decide alike, to the same bits): the first solve
/// after a reusing setup that takes more iterations than the first solve after the last
/// fresh setup, or stops unconverged other than at a direction of negative curvature or the
/// rounding floor (A's, not the levels'), makes the next `wait` setups fresh (1, doubled at
/// each failed try up to [`MAX_BACKOFF`], back to 1 after a try that held), so where kept
/// levels cost iterations the tries become rare; a fresh setup whose solve does not
/// converge gives no measure and makes the next fresh too. A kept solve is capped at
/// [`Multigrid::kept_limit`] iterations; stopped there (or by a non-finite V-cycle), PCG
/// sets up fresh levels and goes on from its x (`Pcg::solve_from`). A setup keeps only for
/// a solve at the fresh solve's tolerance (Newton's forcing terms change it) whose
/// iteration cap leaves room for the capped try and a fresh solve after it
/// ([`Multigrid::prepare`]). Other filters (for a caller that changes them: a
/// `Simulation`'s are fixed), a rebuilt hierarchy (f32 to f64), a load, a
/// reset or a refused step ([`Multigrid::forget_reuse`]) make the next setup fresh; a
/// forgotten reuse starts over entirely, backoff included, so a simulation rebased on a
/// state decides as a new one does (a replay's determinism, docs/record.md).
#[derive(Clone, Copy, Debug, Default)]
struct Reuse {
    /// The most setups in a row that keep the coarse levels (0: every setup is fresh).
    max: u32,
    /// Setups since the last fresh one.
    run: u32,
    /// The coarse levels are those of a fresh setup of this hierarchy.
    valid: bool,
    /// The latest setup kept the coarse levels.
    reused: bool,
    /// The first solve after the latest setup has been seen.
    observed: bool,
    /// Its iterations, after the last fresh setup, and the tolerance it ran at (bits).
    fresh_iterations: u32,
    fresh_tolerance: u64,
    /// The next solve's tolerance (bits) and iteration cap ([`Multigrid::prepare`]).
    tolerance: u64,
    cap: u32,
    /// The next setup must be fresh.
    refresh: bool,
    /// Fresh setups to take before the next try, and the wait after a failed try.
    wait: u32,
    backoff: u32,
    /// The filters of the last fresh setup, hashed.
    filters: u64,
}

/// The longest wait between tries of a reuse that failed each time (setups).
pub const MAX_BACKOFF: u32 = 32;

/// A hash of the filters (particle and the filter's bits, in order), FNV-1a.
fn filters_hash(c: &Constraints) -> u64 {
    let mut h = 0xcbf2_9ce4_8422_2325u64;
    let mut add = |x: u64| {
        h ^= x;
        h = h.wrapping_mul(0x0000_0100_0000_01b3);
    };
    for (i, s) in c.constrained() {
        add(i as u64);
        for v in s.iter() {
            add(v.to_bits());
        }
    }
    h
}

impl Reuse {
    /// Whether this setup keeps the coarse levels; updates the run.
    fn decide(&mut self, filters: u64) -> bool {
        // Room for a kept try at its limit and a fresh solve of fresh + 2 after it.
        let room = 3u64 * self.fresh_iterations as u64 + 4 <= self.cap as u64;
        let keep = self.max > 0
            && self.valid
            && !self.refresh
            && self.wait == 0
            && self.run < self.max
            && filters == self.filters
            && self.tolerance == self.fresh_tolerance
            && room;
        if keep {
            self.run += 1;
        } else {
            self.run = 0;
            self.wait = self.wait.saturating_sub(1);
            self.filters = filters;
            self.valid = true;
        }
        self.refresh = false;
        self.reused = keep;
        self.observed = false;
        keep
    }

    /// Starts over, as a new hierarchy does (backoff included), keeping the settings and
    /// the next solve's tolerance and cap.
    fn forget(&mut self) {
        *self = Reuse {
            max: self.max,
            tolerance: self.tolerance,
            cap: self.cap,
            ..Reuse::default()
        };
    }

    /// A fresh setup's solve that went on from a kept try's x: seen, but its iterations are
    /// not a fresh solve's (they started nearer), so the last fresh count stays.
    fn observe_restart(&mut self) {
        self.observed = true;
    }

    /// The first solve after a setup: its iterations, whether it converged, and whether it
    /// stopped for A's sake (a direction of negative curvature, the rounding floor), which
    /// kept levels are not to blame for. A fresh solve that did not converge gives no
    /// measure, and the next setup is fresh too.
    fn observe(&mut self, iterations: u32, converged: bool, stopped_by_a: bool) {
        if self.observed {
            return;
        }
        self.observed = true;
        if !self.reused {
            if converged {
                self.fresh_iterations = iterations;
                self.fresh_tolerance = self.tolerance;
            } else {
                self.refresh = true;
            }
        } else if !(converged || stopped_by_a) || iterations > self.fresh_iterations {
            self.refresh = true;
            self.backoff = self.backoff.clamp(1, MAX_BACKOFF);
            self.wait = self.backoff;
            self.backoff = (2 * self.backoff).min(MAX_BACKOFF);
        } else {
            self.backoff = 1;
        }
    }
}

impl Multigrid {
    /// Builds the hierarchy for the system matrix `a` over a grid (in f32 until a setup finds
    /// the system too stiff for it). None when the grid is too small to coarsen (or cannot be
    /// coarsened to [`BOTTOM_NODES`]); an error when its buffers cannot be allocated (naming
    /// the level's size and the bytes asked for).
    pub fn new(a: &BlockMatrix, grid: GridHint, mass: &[f64]) -> Result<Option<Self>, String> {
        let Some(levels) = Levels::<f32>::new(a, grid)? else {
            return Ok(None);
        };
        let mut m = try_with_capacity(mass.len(), "the multigrid's masses")?;
        m.extend_from_slice(mass);
        Ok(Some(Multigrid {
            hierarchy: Hierarchy::Single(levels),
            f64_refused: false,
            grid,
            mass: m,
            split_width: None,
            reuse: Reuse::default(),
        }))
    }

    /// Plans the V-cycles and the setups for two threads ([`Multigrid::apply`] and
    /// [`Multigrid::setup`] with a helper): the rows of each level at least
    /// [`split::MIN_WIDTH`] nodes wide shared between them in a cycle (`split.rs`), and each
    /// level of at least [`setup::SPLIT_ROWS`] rows shared in the setup (setup.rs); the
    /// results are the same bits. Allocates; an error names what could not be had (the
    /// cycles then stay on one thread).
    pub fn split_cycles(&mut self) -> Result<(), String> {
        self.split_cycles_from(split::MIN_WIDTH)
    }

    /// [`Multigrid::split_cycles`] from levels `min_width` nodes wide (tests split narrow
    /// ones).
    fn split_cycles_from(&mut self, min_width: usize) -> Result<(), String> {
        match &mut self.hierarchy {
            Hierarchy::Single(h) => split::plan(&mut h.levels, min_width)?,
            Hierarchy::Double(h) => split::plan(&mut h.levels, min_width)?,
            Hierarchy::DoubleAny(h) => split::plan(&mut h.levels, min_width)?,
        }
        match &mut self.hierarchy {
            Hierarchy::Single(h) => setup::plan_split(&mut h.levels, setup::SPLIT_ROWS)?,
            Hierarchy::Double(h) => setup::plan_split(&mut h.levels, setup::SPLIT_ROWS)?,
            Hierarchy::DoubleAny(h) => setup::plan_split(&mut h.levels, setup::SPLIT_ROWS)?,
        }
        self.split_width = Some(min_width);
        Ok(())
    }

    pub fn level_count(&self) -> usize {
        match &self.hierarchy {
            Hierarchy::Single(h) => h.levels.len(),
            Hierarchy::Double(h) => h.levels.len(),
            Hierarchy::DoubleAny(h) => h.levels.len(),
        }
    }

    /// The node count of each level, finest first (level 0 counts every particle).
    pub fn level_sizes(&self) -> Vec<usize> {
        match &self.hierarchy {
            Hierarchy::Single(h) => h.levels.iter().map(|l| l.n).collect(),
            Hierarchy::Double(h) => h.levels.iter().map(|l| l.n).collect(),
            Hierarchy::DoubleAny(h) => h.levels.iter().map(|l| l.n).collect(),
        }
    }

    /// "f32" or "f64": the precision the hierarchy is in now.
    pub fn precision(&self) -> &'static str {
        match &self.hierarchy {
            Hierarchy::Single(_) => "f32",
            Hierarchy::Double(_) | Hierarchy::DoubleAny(_) => "f64",
        }
    }

    pub fn grid(&self) -> GridHint {
        self.grid
    }

    /// Bytes one V-cycle (`apply`) reads and writes, for bandwidth figures.
    pub fn cycle_bytes(&self) -> usize {
        match &self.hierarchy {
            Hierarchy::Single(h) => h.cycle_bytes(),
            Hierarchy::Double(h) => h.cycle_bytes(),
            Hierarchy::DoubleAny(h) => h.cycle_bytes(),
        }
    }

    /// Of [`Multigrid::cycle_bytes`], each level's part, finest first: (nodes, blocks,
    /// bytes). The rest of the cycle's bytes are r's conversion in and z's out on level 0.
    pub fn level_bytes(&self) -> Vec<LevelBytes> {
        match &self.hierarchy {
            Hierarchy::Single(h) => h.level_bytes(),
            Hierarchy::Double(h) => h.level_bytes(),
            Hierarchy::DoubleAny(h) => h.level_bytes(),
        }
    }

    /// Lets a setup keep the coarse levels of an earlier one, at most `max` setups in a row
    /// (`solver.coarse_reuse`, [`Reuse`]); 0: every setup is fresh (the default here).
    pub fn reuse_coarse_levels(&mut self, max: u32) {
        self.reuse = Reuse {
            max,
            ..Reuse::default()
        };
    }

    /// The next setup is fresh, and the reuse starts over (a load, a reset, a refused step:
    /// the solves after it are those of a new hierarchy).
    pub fn forget_reuse(&mut self) {
        self.reuse.forget();
    }

    /// The first solve after a setup, as CG ended it: a reusing setup whose solve took more
    /// iterations than the last fresh one's, or stopped unconverged for the levels' sake
    /// (not at negative curvature or the rounding floor), makes the next one fresh; so
    /// does a fresh setup whose solve did not converge (no measure).
    pub fn observe(&mut self, s: &crate::solve::SolveStats) {
        self.reuse.observe(
            s.iterations,
            s.converged,
            s.negative_curvature || s.at_rounding_floor,
        );
    }

    /// After a fresh setup that took over a kept try's solve ([`Multigrid::kept_limit`]):
    /// the solve is seen, the last fresh solve's iterations stay the measure.
    pub fn observe_restart(&mut self) {
        self.reuse.observe_restart();
    }

    /// Before a setup: the tolerance and the iteration cap of the solve that follows. A setup
    /// keeps the coarse levels only at the last fresh solve's tolerance, and only when the
    /// cap leaves room for a kept try at its limit and a fresh solve after it.
    pub fn prepare(&mut self, tolerance: f64, cap: u32) {
        self.reuse.tolerance = tolerance.to_bits();
        self.reuse.cap = cap;
    }

    /// Whether the latest setup kept the coarse levels of an earlier one.
    pub fn reused_coarse_levels(&self) -> bool {
        self.reuse.reused
    }

    /// After a setup that kept the coarse levels, the iterations its first solve may take
    /// before PCG gives them up for a fresh setup ([`Reuse`]): twice the last fresh solve's,
    /// plus 2. None after a fresh setup.
    pub fn kept_limit(&self) -> Option<u32> {
        (self.reuse.reused && !self.reuse.observed).then(|| {
            self.reuse
                .fresh_iterations
                .saturating_mul(2)
                .saturating_add(2)
        })
    }

    /// Per step: the filtered copy of A, Galerkin products down the hierarchy, smoother
    /// inverses, bottom factor (or level 0 alone, when [`Reuse`] keeps the coarse levels);
    /// with a helper on two threads where the setups are planned for them
    /// ([`Multigrid::split_cycles`]), to the same bits.
    pub fn setup(&mut self, a: &BlockMatrix, c: &Constraints, mut helper: Option<&mut Helper>) {
        let keep = self.reuse.max > 0 && self.reuse.decide(filters_hash(c));
        // A move to f64 (too stiff for f32) or to f64 columns (a block the symmetric form
        // does not hold: a line or plane filter) rebuilds the hierarchy once (this allocates;
        // it is not the steady state). If the memory cannot be had, the hierarchy stays as it
        // is (a weaker preconditioner, not an abort).
        let held = match &mut self.hierarchy {
            Hierarchy::Single(h) => {
                let (stiffness, held) = h.setup_on(a, c, &self.mass, helper.as_deref_mut(), keep);
                if (stiffness <= F32_STIFFNESS_LIMIT && held) || self.f64_refused {
                    return;
                }
                held
            }
            Hierarchy::Double(h) => {
                let (_, held) = h.setup_on(a, c, &self.mass, helper.as_deref_mut(), keep);
                if held || self.f64_refused {
                    return;
                }
                false
            }
            Hierarchy::DoubleAny(h) => {
                h.setup_on(a, c, &self.mass, helper.as_deref_mut(), keep);
                return;
            }
        };
        let rebuilt = if held {
            Levels::<f64>::new(a, self.grid).map(|l| l.map(Hierarchy::Double))
        } else {
            Levels::<Any64>::new(a, self.grid).map(|l| l.map(Hierarchy::DoubleAny))
        };
        match rebuilt {
            // Set up the new hierarchy (an f64 one whose blocks turn out unsymmetric moves on
            // to f64 columns there: at most two rebuilds).
            Ok(Some(h)) => {
                self.hierarchy = h;
                // The new levels have no coarse levels to keep.
                self.forget_reuse();
                // A plan that cannot be had leaves the new levels' cycles on one thread.
                if let Some(min) = self.split_width {
                    let _ = self.split_cycles_from(min);
                }
                self.setup(a, c, helper);
            }
            _ => self.f64_refused = true,
        }
    }

    /// z = V-cycle(r) on the filtered system (r filtered); with a helper on two threads
    /// when the cycles are planned for them ([`Multigrid::split_cycles`]), to the same bits.
    pub fn apply(
        &mut self,
        c: &Constraints,
        r: &[Vec3],
        z: &mut [Vec3],
        helper: Option<&mut Helper>,
    ) {
        match (&mut self.hierarchy, helper) {
            (Hierarchy::Single(h), Some(t)) => h.apply_two(r, z, t),
            (Hierarchy::Double(h), Some(t)) => h.apply_two(r, z, t),
            (Hierarchy::DoubleAny(h), Some(t)) => h.apply_two(r, z, t),
            (Hierarchy::Single(h), None) => h.apply(r, z),
            (Hierarchy::Double(h), None) => h.apply(r, z),
            (Hierarchy::DoubleAny(h), None) => h.apply(r, z),
        }
        c.filter(z);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::constraints::Constraint;

    /// The symmetric block, in f32 and f64: what it holds, its round trip, its product
    /// against the f64 matrix (to the precision's rounding) and its weighted sum; the fourth
    /// lane stays zero.
    fn symmetric_block_behaves<T: Real>(eps: f64) {
        #[rustfmt::skip]
        let m = Mat3::new(
            4.0, -1.5, 0.25,
            -1.5, 3.0, 2.0,
            0.25, 2.0, 5.5,
        );
        assert!(Sym::<T>::holds(&m));
        let mut skew = m;
        skew[(2, 0)] += 1e-12;
        assert!(!Sym::<T>::holds(&skew));
        let b = Sym::<T>::of(&m);
        assert_eq!(b.get(), m);
        assert_eq!(b.transpose().get(), m);
        for x in [
            Vec3::new(1.0, 0.0, 0.0),
            Vec3::new(0.0, 1.0, 0.0),
            Vec3::new(0.0, 0.0, 1.0),
            Vec3::new(0.3, -2.0, 7.0),
        ] {
            let y = b.mul(&V4::of(&x));
            assert_eq!(T::lanes(y.0)[3].get(), 0.0);
            let want = m * x;
            assert!((y.get() - want).norm() <= eps * want.norm(), "{x:?}");
            let s = b.sub_mul(&V4::of(&want), &V4::of(&x));
            assert!(s.get().norm() <= eps * want.norm());
        }
        let mut sum = Sym::<T>::of(&m);
        sum.add_scaled(T::of(0.5), &Sym::<T>::of(&(m * 2.0)));
        assert_eq!(sum.get(), m * 2.0);
    }

    #[test]
    fn a_symmetric_block_multiplies_like_its_matrix_and_refuses_an_unsymmetric_one() {
        symmetric_block_behaves::<f32>(1e-6);
        symmetric_block_behaves::<f64>(1e-15);
    }

    #[test]
    fn a_gather_entry_unpacks_to_what_was_packed_and_refuses_what_does_not_fit() {
        for (offset, at, weight) in [(0, 0, 0), (12, 48, 2), (4095, 4095, 255), (1, 4095, 0)] {
            let g = Gather::pack(offset, at, weight).expect("fits");
            assert_eq!(Gather::unpack(g), (offset, at, weight));
        }
        assert_eq!(Gather::pack(4096, 0, 0), None);
        assert_eq!(Gather::pack(0, 4096, 0), None);
        assert_eq!(Gather::pack(0, 0, 256), None);
    }

    /// The couplings of an nx x ny grid: each node to its right and lower neighbours, and
    /// with `diagonal` to its lower-right one.
    fn grid_pairs(nx: usize, ny: usize, diagonal: bool) -> Vec<(u32, u32)> {
        let mut pairs = Vec::new();
        for j in 0..ny {
            for i in 0..nx {
                let p = (j * nx + i) as u32;
                if i + 1 < nx {
                    pairs.push((p, p + 1));
                }
                if j + 1 < ny {
                    pairs.push((p, p + nx as u32));
                    if diagonal && i + 1 < nx {
                        pairs.push((p, p + nx as u32 + 1));
                    }
                }
            }
        }
        pairs
    }

    /// An SPD system on an nx x ny grid: each node coupled to its right, lower and
    /// lower-right neighbours by a symmetric pair block (distinct values), the diagonal the
    /// mass plus its pairs' blocks.
    fn grid_system(nx: usize, ny: usize) -> BlockMatrix {
        let pairs = grid_pairs(nx, ny, true);
        let mut a = BlockMatrix::from_couplings(nx * ny, &pairs);
        a.reset_to_mass(&vec![0.5; nx * ny]);
        for (k, &(i, j)) in pairs.iter().enumerate() {
            let t = k as f64 * 0.37;
            let u = Vec3::new(t.cos(), t.sin(), 0.3).normalize();
            let b = Sym3::of(&(Mat3::identity() * 0.2 + u * u.transpose() * (1.0 + t.sin())));
            a.add_pair(&a.pair_slots(i, j), &b);
        }
        a
    }

    /// A hierarchy whose pairs share one symmetric block gives the V-cycle of one that keeps
    /// a block per slot (columns, transposes below the diagonal), pins included: f64 against
    /// f64 to rounding, f32 to f32's.
    #[test]
    fn shared_symmetric_levels_give_the_cycle_of_levels_with_a_block_per_slot() {
        let (nx, ny) = (13usize, 11usize);
        let n = nx * ny;
        let a = grid_system(nx, ny);
        let c = Constraints::new(n, &[(0, Constraint::Pin), (nx - 1, Constraint::Pin)]);
        let grid = GridHint { nx, ny, offset: 0 };
        let mass = vec![0.5; n];
        let r: Vec<Vec3> = (0..n)
            .map(|i| {
                let t = i as f64;
                Vec3::new((0.7 * t).sin(), (1.3 * t).cos(), 0.1 * t - 3.0)
            })
            .collect();
        let mut r_filtered = r.clone();
        c.filter(&mut r_filtered);
        fn cycle<T: Real>(
            a: &BlockMatrix,
            c: &Constraints,
            grid: GridHint,
            mass: &[f64],
            r: &[Vec3],
        ) -> (Vec<Vec3>, usize) {
            let mut l = Levels::<T>::new(a, grid).unwrap().expect("a hierarchy");
            let (_, held) = l.setup(a, c, mass);
            assert!(held);
            let mut z = vec![Vec3::zeros(); r.len()];
            l.apply(r, &mut z);
            (z, l.levels[0].a.len())
        }
        let (cols, cols_blocks) = cycle::<Any64>(&a, &c, grid, &mass, &r_filtered);
        let (shared, shared_blocks) = cycle::<f64>(&a, &c, grid, &mass, &r_filtered);
        let (single, _) = cycle::<f32>(&a, &c, grid, &mass, &r_filtered);
        assert_eq!(cols_blocks, a.block_count());
        assert_eq!(shared_blocks, a.stored_block_count());
        assert!(shared_blocks < cols_blocks);
        let scale = cols.iter().map(|v| v.norm()).fold(0.0, f64::max);
        assert!(scale > 0.0);
        for i in 0..n {
            assert!((shared[i] - cols[i]).norm() <= 1e-12 * scale, "node {i}");
            assert!((single[i] - cols[i]).norm() <= 1e-5 * scale, "node {i}");
        }
        // The pins stay out of the correction.
        assert_eq!(shared[0], Vec3::zeros());
        assert_eq!(shared[nx - 1], Vec3::zeros());
    }

    /// The setup's fast path for rows no filter reaches writes the blocks `fill_row` writes
    /// there, bit for bit; the rows next to the pins take `fill_row` itself.
    #[test]
    fn level_zero_rows_without_filters_are_the_filtered_rows_bits() {
        fn check<T: Real>() {
            let (nx, ny) = (9usize, 7usize);
            let n = nx * ny;
            let a = grid_system(nx, ny);
            let c = Constraints::new(n, &[(0, Constraint::Pin), (31, Constraint::Pin)]);
            let mass = vec![0.5; n];
            let mut l = Levels::<T>::new(&a, GridHint { nx, ny, offset: 0 })
                .unwrap()
                .expect("a hierarchy");
            l.setup(&a, &c, &mass);
            assert!(l.filtered.iter().any(|&f| f) && l.filtered.iter().any(|&f| !f));
            let fast: Vec<Mat3> = l.levels[0].a.iter().map(|b| b.get()).collect();
            for (i, &m) in mass.iter().enumerate() {
                setup::fill_row(&mut l.levels[0], &a, &c, i, m);
            }
            for (k, b) in l.levels[0].a.iter().enumerate() {
                let (x, y) = (b.get(), fast[k]);
                assert!(
                    x.iter()
                        .zip(y.iter())
                        .all(|(p, q)| p.to_bits() == q.to_bits()),
                    "stored block {k}: {x} against {y}"
                );
            }
        }
        check::<f32>();
        check::<f64>();
    }

    /// A V-cycle split between two threads gives the one-thread cycle to the bit: every
    /// precision, grids of odd and even sides, pins, a grid after other particles, every level
    /// split (from 2 nodes wide) or only the wide ones, and cycle after cycle (the counters
    /// start again each time). With no level wide enough the cycle stays on one thread.
    #[test]
    fn a_cycle_on_two_threads_gives_the_one_thread_cycle_bit_for_bit() {
        fn check<T: Real>(nx: usize, ny: usize, offset: usize, min_width: usize) {
            let n = offset + nx * ny;
            // Off-grid particles first, coupled to the grid's first node.
            let mut pairs: Vec<(u32, u32)> = grid_pairs(nx, ny, true)
                .into_iter()
                .map(|(i, j)| (i + offset as u32, j + offset as u32))
                .collect();
            pairs.extend((0..offset as u32).map(|p| (p, offset as u32)));
            let mut a = BlockMatrix::from_couplings(n, &pairs);
            a.reset_to_mass(&vec![0.5; n]);
            for (k, &(i, j)) in pairs.iter().enumerate() {
                let t = k as f64 * 0.37;
                let u = Vec3::new(t.cos(), t.sin(), 0.3).normalize();
                let b = Mat3::identity() * 0.2 + u * u.transpose() * (1.0 + t.sin());
                a.add_pair(&a.pair_slots(i, j), &Sym3::of(&b));
            }
            let c = Constraints::new(n, &[(offset, Constraint::Pin), (n - 1, Constraint::Pin)]);
            let grid = GridHint { nx, ny, offset };
            let mass = vec![0.5; n];
            let mut one = Levels::<T>::new(&a, grid).unwrap().expect("a hierarchy");
            let mut two = Levels::<T>::new(&a, grid).unwrap().expect("a hierarchy");
            split::plan(&mut two.levels, min_width).unwrap();
            let shared = two
                .levels
                .iter()
                .filter(|l| l.split.as_ref().unwrap().shared());
            assert_eq!(
                shared.count() > 0,
                nx >= min_width,
                "{nx} wide, split from {min_width}"
            );
            one.setup(&a, &c, &mass);
            two.setup(&a, &c, &mass);
            let mut helper = Helper::new().unwrap();
            for round in 0..4 {
                let mut r: Vec<Vec3> = (0..n)
                    .map(|i| {
                        let t = (i + 7 * round) as f64;
                        Vec3::new((0.7 * t).sin(), (1.3 * t).cos(), 0.1 * t - 3.0)
                    })
                    .collect();
                c.filter(&mut r);
                let (mut z1, mut z2) = (vec![Vec3::zeros(); n], vec![Vec3::repeat(9.0); n]);
                one.apply(&r, &mut z1);
                two.apply_two(&r, &mut z2, &mut helper);
                assert!(z1.iter().any(|v| *v != Vec3::zeros()));
                for i in 0..n {
                    assert_eq!(
                        z1[i].map(f64::to_bits),
                        z2[i].map(f64::to_bits),
                        "{nx} x {ny} at {offset}, split from {min_width}, round {round}, node {i}"
                    );
                }
            }
        }
        for (nx, ny, offset) in [(13, 11, 0), (20, 17, 0), (16, 16, 3), (40, 9, 0)] {
            for min_width in [2, 12, 30] {
                check::<f32>(nx, ny, offset, min_width);
                check::<f64>(nx, ny, offset, min_width);
                check::<Any64>(nx, ny, offset, min_width);
            }
        }
    }

    /// The reuse's decisions: at most `max` kept setups in a row; a kept setup whose solve
    /// takes more iterations than the fresh one's (or fails) makes the next 1, 2, 4 ...
    /// setups fresh, back to 1 after a try that held; other filters, another tolerance, a
    /// cap without room for a kept try and a fresh solve, and a forgotten reuse make a
    /// setup fresh; a kept solve stopped by A (negative curvature, the rounding floor)
    /// within the fresh count holds; a fresh solve that did not converge makes the next
    /// setup fresh.
    #[test]
    fn kept_coarse_levels_are_refreshed_when_they_cost_iterations() {
        let mut r = Reuse {
            max: 3,
            cap: 1000,
            ..Reuse::default()
        };
        // A setup, then its first solve: `fresh` iterations after a fresh setup, `kept` after
        // one that kept the coarse levels (converged unless `ok` is false; else stopped by A
        // if `by_a`). Returns whether the setup kept them.
        let step = |r: &mut Reuse, filters: u64, fresh: u32, kept: u32, ok: bool, by_a: bool| {
            let keep = r.decide(filters);
            r.observe(if keep { kept } else { fresh }, ok, by_a);
            r.observe(99, false, false); // later solves of the same setup are not read
            keep
        };
        let run = |r: &mut Reuse, filters: u64, fresh: u32, kept: u32, ok: bool| {
            step(r, filters, fresh, kept, ok, false)
        };
        let seq: Vec<bool> = (0..6).map(|_| run(&mut r, 7, 2, 2, true)).collect();
        assert_eq!(
            seq,
            [false, true, true, true, false, true],
            "at most 3 in a row"
        );
        // Kept setups that cost an iteration: each failed try waits 1, 2, 4 fresh setups.
        let seq: Vec<bool> = (0..12).map(|_| run(&mut r, 7, 2, 3, true)).collect();
        assert_eq!(
            seq,
            [true, false, true, false, false, true, false, false, false, false, true, false],
            "backoff 1, 2, 4"
        );
        // A try that holds resets the wait to 1.
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(run(&mut r, 7, 2, 2, true), "the try after a wait of 8");
        assert!(run(&mut r, 7, 2, 3, true)); // fails
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(
            run(&mut r, 7, 2, 2, true),
            "one fresh setup after the reset"
        );
        // An unconverged solve fails a try even with fewer iterations.
        assert!(run(&mut r, 7, 2, 1, false));
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(
            run(&mut r, 7, 2, 2, true),
            "a wait of 1 after the try that held"
        );
        // From a forgotten reuse: a kept solve stopped by A (negative curvature, the
        // rounding floor) within the fresh iterations holds; past them it fails. A fresh
        // solve that does not converge gives no measure: the next setup is fresh too.
        r.forget();
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(step(&mut r, 7, 2, 1, false, true), "kept");
        assert!(run(&mut r, 7, 2, 2, true), "the try stopped by A held");
        assert!(run(&mut r, 7, 2, 2, true));
        assert!(!step(&mut r, 7, 0, 0, false, true), "fresh: 3 in a row");
        assert!(
            !run(&mut r, 7, 2, 2, true),
            "fresh: the fresh solve before failed"
        );
        assert!(run(&mut r, 7, 2, 2, true));
        assert!(step(&mut r, 7, 2, 3, false, true)); // fails: 3 > 2
        assert!(!run(&mut r, 7, 2, 2, true));
        assert!(run(&mut r, 7, 2, 2, true));
        // Other filters: fresh at once; so after forgetting.
        assert!(!run(&mut r, 8, 2, 2, true));
        assert!(run(&mut r, 8, 2, 2, true));
        // Another tolerance than the fresh solve's: fresh (and that fresh solve's tolerance
        // is the measure from then on).
        r.tolerance = 1e-3f64.to_bits();
        assert!(!run(&mut r, 8, 2, 2, true));
        assert!(run(&mut r, 8, 2, 2, true));
        // A cap without room for a kept try (2 x 2 + 2) and a fresh solve (2 + 2): fresh.
        r.cap = 9;
        assert!(!run(&mut r, 8, 2, 2, true));
        r.cap = 10;
        assert!(run(&mut r, 8, 2, 2, true));
        r.forget();
        assert!(!run(&mut r, 8, 2, 2, true));
        // max 0 never keeps.
        let mut r = Reuse {
            cap: 1000,
            ..Reuse::default()
        };
        assert!((0..5).all(|_| !run(&mut r, 7, 1, 1, true)));
    }

    /// The bottom's factor on dense matrices: an SPD one gives the plain Cholesky factor to
    /// the bit; an indefinite one (signs +, then -) its L D L^T, L sqrt|D| with
    /// L sqrt|D| diag(sign) (L sqrt|D|)^T = A; a zero pivot (a zero row and column, and a
    /// pivot that cancels to rounding) gives a factor of A's size, and the solve with it a
    /// finite result (the old clamp to 1e-150 gave entries of 5e149 there).
    #[test]
    fn the_bottom_factor_is_cholesky_on_spd_and_ldlt_with_signs_otherwise() {
        let n = 6;
        let lower = |d: &[f64]| -> Vec<f64> {
            (0..n * n)
                .map(|k| if k % n <= k / n { d[k] } else { 0.0 })
                .collect()
        };
        // A = B B^T + 0.5 I, SPD; the reference Cholesky as the factor's loops were.
        let b: Vec<f64> = (0..n * n)
            .map(|k| ((k * 7 % 11) as f64 - 5.0) * 0.3)
            .collect();
        let mut spd = vec![0.0; n * n];
        for i in 0..n {
            for j in 0..n {
                spd[i * n + j] = (0..n).map(|k| b[i * n + k] * b[j * n + k]).sum::<f64>()
                    + if i == j { 0.5 } else { 0.0 };
            }
        }
        let mut reference = spd.clone();
        for j in 0..n {
            let mut s = reference[j * n + j];
            for k in 0..j {
                s -= reference[j * n + k] * reference[j * n + k];
            }
            let p = s.sqrt();
            reference[j * n + j] = p;
            for i in j + 1..n {
                let mut s = reference[i * n + j];
                for k in 0..j {
                    s -= reference[i * n + k] * reference[j * n + k];
                }
                reference[i * n + j] = s / p;
            }
        }
        let mut factor = spd.clone();
        setup::factor_dense(&mut factor, n);
        let bits = |d: &[f64]| lower(d).iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&factor), bits(&reference), "SPD: the Cholesky bits");
        // Indefinite: the SPD matrix with its last three rows and columns' diagonal made
        // very negative, so the first pivots are positive and the later ones negative.
        let mut indefinite = spd.clone();
        for j in 3..n {
            indefinite[j * n + j] -= 100.0;
        }
        let mut l = indefinite.clone();
        setup::factor_dense(&mut l, n);
        let l = lower(&l);
        // Each pivot's sign, from the factor: A's diagonal minus the signed squares before.
        let mut sign = vec![0.0; n];
        for j in 0..n {
            let s = indefinite[j * n + j]
                - (0..j)
                    .map(|k| l[j * n + k] * l[j * n + k] * sign[k])
                    .sum::<f64>();
            sign[j] = s.signum();
        }
        assert_eq!(sign, [1.0, 1.0, 1.0, -1.0, -1.0, -1.0]);
        for i in 0..n {
            for j in 0..n {
                let back: f64 = (0..n).map(|k| l[i * n + k] * sign[k] * l[j * n + k]).sum();
                let want = indefinite[i * n + j];
                assert!(
                    (back - want).abs() <= 1e-12 * 100.0,
                    "({i}, {j}): {back} against {want}"
                );
            }
        }
        // A zero row and column (row 2), and a pivot that cancels to rounding (row 4 a copy
        // of row 3 where A is 2 x 2 [[1, 1], [1, 1]]).
        let mut singular = vec![0.0; n * n];
        let entries = [
            (0, 0, 2.0),
            (1, 1, 3.0),
            (3, 3, 1.0),
            (3, 4, 1.0),
            (4, 3, 1.0),
            (4, 4, 1.0),
            (5, 5, -4.0),
            (5, 0, 0.5),
            (0, 5, 0.5),
            (5, 4, 0.5),
            (4, 5, 0.5),
        ];
        for (i, j, v) in entries {
            singular[i * n + j] = v;
        }
        setup::factor_dense(&mut singular, n);
        // No row divided by a rounding residue: the factor stays of A's size.
        assert!(
            lower(&singular).iter().all(|v| v.abs() < 1e3),
            "{singular:?}"
        );
        let rhs: Vec<V4<f64>> = (0..n / 3)
            .map(|i| V4::of(&Vec3::new(1.0, -2.0, 0.5 + i as f64)))
            .collect();
        let mut out = vec![V4::of(&Vec3::zeros()); n / 3];
        cycle::solve_dense(&singular, n, &rhs, &mut out);
        assert!(out.iter().all(|x| x.get().iter().all(|v| v.is_finite())));
    }

    /// On an indefinite system (Newton's matrix where springs are compressed: the mass minus
    /// a spring stiffness that outweighs it), the bottom's L |D| L^T factor leaves the
    /// V-cycle finite, and CG meets A's negative curvature itself instead of a NaN
    /// direction. In both precisions, on one and two threads (the cycles split), to the same
    /// bits. (With the old clamp, a pivot of 1e-150, every V-cycle here gave NaN.)
    #[test]
    fn an_indefinite_bottom_leaves_the_cycle_finite_and_cg_finds_the_negative_curvature() {
        let (nx, ny) = (24, 20);
        let n = nx * ny;
        let pairs = grid_pairs(nx, ny, true);
        let mass = vec![0.5; n];
        let c = Constraints::new(n, &[(0, Constraint::Pin)]);
        let r: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new((i as f64).sin(), 1.0, (0.3 * i as f64).cos()))
            .collect();
        // Springs of -5 N/m (their blocks negated) on 0.5 kg: f32 levels; of -5e6 N/m
        // (a diagonal over 1e5 times the mass): f64 levels.
        for k in [5.0, 5e6] {
            let mut a = BlockMatrix::from_couplings(n, &pairs);
            a.reset_to_mass(&mass);
            for (idx, &(i, j)) in pairs.iter().enumerate() {
                let t = idx as f64 * 0.37;
                let u = Vec3::new(t.cos(), t.sin(), 0.3).normalize();
                let b = (Mat3::identity() * 0.2 + u * u.transpose()) * -k;
                a.add_pair(&a.pair_slots(i, j), &Sym3::of(&b));
            }
            let mut cycles = Vec::new();
            for threads in [1, 2] {
                let mut mg = Multigrid::new(&a, GridHint { nx, ny, offset: 0 }, &mass)
                    .unwrap()
                    .unwrap();
                let mut helper = (threads == 2).then(|| Helper::new().unwrap());
                if helper.is_some() {
                    mg.split_cycles_from(8).unwrap();
                }
                mg.setup(&a, &c, helper.as_mut());
                assert_eq!(mg.precision(), if k > 1e5 { "f64" } else { "f32" });
                let mut z = vec![Vec3::zeros(); n];
                mg.apply(&c, &r, &mut z, helper.as_mut());
                assert!(
                    z.iter().all(|zi| zi.iter().all(|v| v.is_finite())),
                    "k {k}, {threads} thread(s): a non-finite V-cycle"
                );
                assert!(z.iter().any(|zi| *zi != Vec3::zeros()));
                cycles.push(z);
            }
            assert!(
                cycles[0] == cycles[1],
                "k {k}: two threads' V-cycle differs from one thread's"
            );
            let mg = Multigrid::new(&a, GridHint { nx, ny, offset: 0 }, &mass)
                .unwrap()
                .unwrap();
            let mut pcg = super::super::pcg::Pcg::with_multigrid(n, 1e-8, 1000, mg);
            let mut x = vec![Vec3::zeros(); n];
            let s = pcg.solve(&a, &r, &c, &mut x);
            let precision = pcg.multigrid().unwrap().precision();
            assert_eq!(precision, if k > 1e5 { "f64" } else { "f32" });
            assert!(
                s.negative_curvature && s.residual.is_finite(),
                "k {k}: {s:?}"
            );
        }
    }

    /// A solve on kept coarse levels that a changed system has made poor stops at its limit
    /// (`Multigrid::kept_limit`), sets up fresh levels and goes on from its x to the
    /// tolerance, in the iterations left; that setup is the fresh one the failed try asks
    /// for, and the next tries again. On one and two threads (the cycles split), to the same
    /// bits; a cap without room keeps nothing; a kept solve stopped at negative curvature is
    /// not restarted.
    #[test]
    fn a_kept_solve_past_its_limit_goes_on_from_fresh_levels() {
        let (nx, ny) = (24, 20);
        let n = nx * ny;
        let pairs = grid_pairs(nx, ny, true);
        let mass = vec![0.5; n];
        let fill = |a: &mut BlockMatrix, k: f64, turn: f64| {
            a.reset_to_mass(&mass);
            for (idx, &(i, j)) in pairs.iter().enumerate() {
                let t = idx as f64 * 0.37 + turn;
                let u = Vec3::new(t.cos(), t.sin(), 0.3).normalize();
                let b = (Mat3::identity() * 0.2 + u * u.transpose()) * k;
                a.add_pair(&a.pair_slots(i, j), &Sym3::of(&b));
            }
        };
        let c = Constraints::new(n, &[(0, Constraint::Pin)]);
        let b: Vec<Vec3> = (0..n)
            .map(|i| Vec3::new((i as f64).sin(), 1.0, (0.3 * i as f64).cos()))
            .collect();
        let residual = |a: &BlockMatrix, x: &[Vec3]| {
            let mut ax = vec![Vec3::zeros(); n];
            a.mul(x, &mut ax);
            let mut r: Vec<Vec3> = b.iter().zip(&ax).map(|(b, ax)| b - ax).collect();
            c.filter(&mut r);
            let mut sb = b.clone();
            c.filter(&mut sb);
            crate::state::norm(&r) / crate::state::norm(&sb)
        };
        // A fresh solve on a stiff system, then solves on a far softer one along other
        // directions, where the kept coarse levels are 1e4 times too stiff (their corrections
        // too small to carry the smooth error). Returns the last solve's x.
        // The stiff system, and a PCG on a multigrid that keeps up to 3 setups' levels.
        let stiff = || {
            let mut a = BlockMatrix::from_couplings(n, &pairs);
            fill(&mut a, 1e6, 0.0);
            let mut mg = Multigrid::new(&a, GridHint { nx, ny, offset: 0 }, &mass)
                .unwrap()
                .unwrap();
            mg.reuse_coarse_levels(3);
            (a, super::super::pcg::Pcg::with_multigrid(n, 1e-8, 1000, mg))
        };
        let run = |threads: u32, cap: Option<u32>| {
            let (mut a, mut pcg) = stiff();
            if threads == 2 {
                pcg.use_second_thread().unwrap();
                // The V-cycles split too (the grid is narrower than split::MIN_WIDTH).
                pcg.multigrid_mut().unwrap().split_cycles_from(8).unwrap();
            }
            let mut x = vec![Vec3::zeros(); n];
            let fresh = pcg.solve(&a, &b, &c, &mut x);
            let kept = |p: &super::super::pcg::Pcg| p.multigrid().unwrap().reused_coarse_levels();
            assert!(fresh.converged && !kept(&pcg));
            let limit = 2 * fresh.iterations + 2;
            fill(&mut a, 1e2, 2.0);
            x.fill(Vec3::zeros());
            let setups = pcg.setups;
            if let Some(cap) = cap {
                // No room for a kept try at its limit and a fresh solve after it: fresh.
                assert!(3 * fresh.iterations + 4 > cap);
                pcg.max_iterations = cap;
                let s = pcg.solve(&a, &b, &c, &mut x);
                assert!(
                    s.converged && !kept(&pcg) && pcg.setups - setups == 1,
                    "{s:?}"
                );
                assert_eq!(pcg.max_iterations, cap);
                return x;
            }
            let s = pcg.solve(&a, &b, &c, &mut x);
            assert_eq!(
                pcg.setups - setups,
                2,
                "a kept setup, then a fresh one: {s:?}"
            );
            assert!(s.converged && s.iterations > limit, "{s:?}, limit {limit}");
            assert!(residual(&a, &x) <= 1e-8, "{}", residual(&a, &x));
            assert_eq!(pcg.max_iterations, 1000, "the cap restored");
            // The fresh setup the failed try asked for was the restart's, and the restart's
            // iterations (from a nearer x) are not taken as a fresh solve's: the next two
            // setups keep this system's levels, and they serve.
            for k in 0..2 {
                x.fill(Vec3::zeros());
                let again = pcg.solve(&a, &b, &c, &mut x);
                assert!(again.converged && kept(&pcg), "solve {k} after: {again:?}");
                assert!(again.iterations <= fresh.iterations, "{again:?}");
            }
            x
        };
        let one = run(1, None);
        let two = run(2, None);
        assert!(
            one.iter().zip(&two).all(|(p, q)| p == q),
            "two threads differ"
        );
        run(1, Some(30));
        // Kept levels on a system made indefinite: CG stops at a direction of negative
        // curvature, A's whatever the levels, and the solve is not restarted.
        let (mut a, mut pcg) = stiff();
        let mut x = vec![Vec3::zeros(); n];
        assert!(pcg.solve(&a, &b, &c, &mut x).converged);
        fill(&mut a, -10.0, 0.0);
        x.fill(Vec3::zeros());
        let setups = pcg.setups;
        let s = pcg.solve(&a, &b, &c, &mut x);
        assert!(
            s.negative_curvature && pcg.multigrid().unwrap().reused_coarse_levels(),
            "{s:?}"
        );
        assert_eq!(pcg.setups - setups, 1, "no restart at negative curvature");
    }

    /// A setup shared between two threads gives the one-thread levels to the bit: every
    /// precision, grids of odd and even sides, pins (level 0's filtered rows), a grid after
    /// other particles, every level split or only the larger ones; each level's blocks and
    /// inverses, the bottom's factor, and the stiffness and held flags it reports. Three
    /// rounds: the second starts from the first's values, the third keeps the coarse levels
    /// of the second (`Reuse`), which must stay its bits while level 0 is a fresh setup's.
    #[test]
    fn a_setup_on_two_threads_gives_the_one_thread_levels_bit_for_bit() {
        fn level_bits<T: Real>(levels: &[Level<T>]) -> Vec<u64> {
            let mut out = Vec::new();
            for level in levels {
                for b in level.a.iter().chain(&level.dinv) {
                    out.extend(b.get().iter().map(|x| x.to_bits()));
                }
            }
            out
        }
        fn bits<T: Real>(l: &Levels<T>) -> Vec<u64> {
            let mut out = level_bits(&l.levels);
            out.extend(l.dense.iter().map(|x| x.to_bits()));
            out
        }
        /// The coarse levels and the bottom factor: what a setup that keeps them leaves.
        fn coarse_bits<T: Real>(l: &Levels<T>) -> Vec<u64> {
            let mut out = level_bits(&l.levels[1..]);
            out.extend(l.dense.iter().map(|x| x.to_bits()));
            out
        }
        fn check<T: Real>(nx: usize, ny: usize, offset: usize, min_rows: usize) {
            let n = offset + nx * ny;
            let mut pairs: Vec<(u32, u32)> = grid_pairs(nx, ny, true)
                .into_iter()
                .map(|(i, j)| (i + offset as u32, j + offset as u32))
                .collect();
            pairs.extend((0..offset as u32).map(|p| (p, offset as u32)));
            let mut a = BlockMatrix::from_couplings(n, &pairs);
            let mass: Vec<f64> = (0..n).map(|i| 0.5 + 0.01 * i as f64).collect();
            let c = Constraints::new(n, &[(offset, Constraint::Pin), (n - 1, Constraint::Pin)]);
            let grid = GridHint { nx, ny, offset };
            let mut one = Levels::<T>::new(&a, grid).unwrap().expect("a hierarchy");
            let mut two = Levels::<T>::new(&a, grid).unwrap().expect("a hierarchy");
            setup::plan_split(&mut two.levels, min_rows).unwrap();
            let split = two
                .levels
                .iter()
                .filter(|l| l.setup_split.is_some())
                .count();
            let wanted = one
                .levels
                .iter()
                .rev()
                .skip(1)
                .filter(|l| l.n >= min_rows)
                .count();
            assert!(
                split > 0 && split == wanted,
                "{nx} x {ny}: {split} levels split"
            );
            let mut helper = Helper::new().unwrap();
            // Rounds 0 and 1 fresh; round 2 keeps the coarse levels of round 1 (`Reuse`).
            for round in 0..3 {
                let keep = round == 2;
                let kept = coarse_bits(&one);
                a.reset_to_mass(&mass);
                for (k, &(i, j)) in pairs.iter().enumerate() {
                    let t = (k + 5 * round) as f64 * 0.37;
                    let u = Vec3::new(t.cos(), t.sin(), 0.3).normalize();
                    let b = Mat3::identity() * 0.2 + u * u.transpose() * (1.0 + t.sin());
                    a.add_pair(&a.pair_slots(i, j), &Sym3::of(&b));
                }
                let r1 = one.setup_on(&a, &c, &mass, None, keep);
                let r2 = two.setup_on(&a, &c, &mass, Some(&mut helper), keep);
                assert_eq!(
                    (r1.0.to_bits(), r1.1),
                    (r2.0.to_bits(), r2.1),
                    "{nx} x {ny} at {offset}, round {round}"
                );
                assert!(r1.0 > 0.0);
                let (b1, b2) = (bits(&one), bits(&two));
                assert!(b1.iter().any(|&x| x != 0));
                let first = (0..b1.len()).find(|&k| b1[k] != b2[k]);
                assert_eq!(
                    first, None,
                    "{nx} x {ny} at {offset}, split from {min_rows} rows, round {round}: the \
                     first value that differs"
                );
                if keep {
                    // Level 0 is this matrix's, the coarse levels and the factor round 1's.
                    assert!(
                        coarse_bits(&one) == kept,
                        "{nx} x {ny}: a kept level changed"
                    );
                    let mut fresh = Levels::<T>::new(&a, grid).unwrap().unwrap();
                    let r = fresh.setup_on(&a, &c, &mass, None, false);
                    assert_eq!((r.0.to_bits(), r.1), (r1.0.to_bits(), r1.1));
                    assert!(
                        level_bits(&fresh.levels[..1]) == level_bits(&one.levels[..1]),
                        "{nx} x {ny}: level 0 of a setup that keeps the coarse levels"
                    );
                    assert!(
                        coarse_bits(&fresh) != kept,
                        "{nx} x {ny}: the matrix changed"
                    );
                }
            }
        }
        for (nx, ny, offset) in [(13, 11, 0), (20, 17, 0), (16, 16, 3), (40, 9, 0)] {
            for min_rows in [2, 100] {
                check::<f32>(nx, ny, offset, min_rows);
                check::<f64>(nx, ny, offset, min_rows);
                check::<Any64>(nx, ny, offset, min_rows);
            }
        }
    }

    /// The V-cycle is the fixed symmetric positive operator M that CG needs:
    /// <M r1, r2> = <r1, M r2> to the precision's rounding and <M r, r> > 0, in every
    /// precision, with pins. (With the smoothing after the coarse correction in the order of
    /// the one before it, B then F, the two products differ by 1e-3 of their scale: tried.)
    /// And as an iteration x += M (b - A x) it converges, by at least 3x a cycle on these
    /// grids (one sweep a side, the cycle before symmetric smoothing, fell to 2.6x on the
    /// third cycle at 32 x 32).
    #[test]
    fn the_cycle_is_a_symmetric_positive_operator_that_converges() {
        fn check<T: Real>(nx: usize, ny: usize, asymmetry: f64) {
            let n = nx * ny;
            let pairs = grid_pairs(nx, ny, true);
            let mut a = BlockMatrix::from_couplings(n, &pairs);
            a.reset_to_mass(&vec![0.5; n]);
            for (k, &(i, j)) in pairs.iter().enumerate() {
                let t = k as f64 * 0.37;
                let u = Vec3::new(t.cos(), t.sin(), 0.3).normalize();
                let b = Mat3::identity() * 20.0 + u * u.transpose() * (100.0 + 50.0 * t.sin());
                a.add_pair(&a.pair_slots(i, j), &Sym3::of(&b));
            }
            let c = Constraints::new(n, &[(0, Constraint::Pin), (n - 1, Constraint::Pin)]);
            let grid = GridHint { nx, ny, offset: 0 };
            let mut l = Levels::<T>::new(&a, grid).unwrap().expect("a hierarchy");
            l.setup(&a, &c, &vec![0.5; n]);
            let vector = |seed: f64| -> Vec<Vec3> {
                let mut r: Vec<Vec3> = (0..n)
                    .map(|i| {
                        let t = i as f64 + seed;
                        Vec3::new((0.7 * t).sin(), (1.3 * t).cos(), (0.1 * t).sin() - 0.2)
                    })
                    .collect();
                c.filter(&mut r);
                r
            };
            let dot = |p: &[Vec3], q: &[Vec3]| p.iter().zip(q).map(|(x, y)| x.dot(y)).sum::<f64>();
            let norm = |p: &[Vec3]| dot(p, p).sqrt();
            let (r1, r2) = (vector(0.0), vector(5.5));
            let (mut z1, mut z2) = (vec![Vec3::zeros(); n], vec![Vec3::zeros(); n]);
            l.apply(&r1, &mut z1);
            l.apply(&r2, &mut z2);
            let (p, q) = (dot(&z1, &r2), dot(&r1, &z2));
            let scale = norm(&z1) * norm(&r2);
            assert!(
                (p - q).abs() <= asymmetry * scale,
                "{nx} x {ny}: <M r1, r2> = {p}, <r1, M r2> = {q}, scale {scale}"
            );
            assert!(dot(&z1, &r1) > 0.0 && dot(&z2, &r2) > 0.0);
            // x += M (b - A x), from zero: the residual falls by 3x a cycle or more.
            let b = r1;
            let (mut x, mut r, mut z, mut ax) = (
                vec![Vec3::zeros(); n],
                b.clone(),
                vec![Vec3::zeros(); n],
                vec![Vec3::zeros(); n],
            );
            for cycle in 0..4 {
                let before = norm(&r);
                l.apply(&r, &mut z);
                for (xi, zi) in x.iter_mut().zip(&z) {
                    *xi += zi;
                }
                a.mul(&x, &mut ax);
                for ((ri, bi), ai) in r.iter_mut().zip(&b).zip(&ax) {
                    *ri = bi - ai;
                }
                c.filter(&mut r);
                assert!(
                    norm(&r) * 3.0 <= before,
                    "{nx} x {ny}, cycle {cycle}: residual {before} -> {}",
                    norm(&r)
                );
            }
        }
        for (nx, ny) in [(17, 13), (32, 32)] {
            check::<f32>(nx, ny, 1e-5);
            check::<f64>(nx, ny, 1e-12);
            check::<Any64>(nx, ny, 1e-12);
        }
    }

    #[test]
    fn a_grid_levels_plan_indexes_the_three_bilinear_weights() {
        // A 9 x 6 grid with 4-neighbour couplings: the bilinear P of every level has the
        // weights 1, 1/2 and 1/4 and no others, each stored once.
        let (nx, ny) = (9usize, 6usize);
        let pairs = grid_pairs(nx, ny, false);
        let a = BlockMatrix::from_couplings(nx * ny, &pairs);
        let grid = GridHint { nx, ny, offset: 0 };
        let levels = Levels::<f32>::new(&a, grid).unwrap().expect("a hierarchy");
        let transfers: Vec<_> = levels
            .levels
            .iter()
            .filter_map(|l| l.down.as_ref())
            .collect();
        assert!(!transfers.is_empty());
        for t in transfers {
            let mut w = t.weights.clone();
            w.sort_by(|a, b| b.total_cmp(a));
            assert_eq!(w, vec![1.0, 0.5, 0.25]);
            for &g in &t.gather {
                assert!(Gather::unpack(g).2 < t.weights.len());
            }
        }
    }
}
