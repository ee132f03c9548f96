//! Geometric multigrid V-cycle as a PCG preconditioner, for grid scenes (the cloth).
//!
//! Levels coarsen the nx x ny grid by two in each direction that still has three nodes or
//! more (keeping both edges; a thin grid goes on coarsening along its long side alone) until a
//! level has at most [`BOTTOM_NODES`] nodes, with
//! bilinear prolongation P (scalar weights times I3) and Galerkin coarse operators
//! A_c = P^T A_f P. Level 0 is a copy of the filtered system A_f = S A S + (I - S), so pins
//! and other constraints are seen by every level and no sweep needs to filter. Smoothing is
//! one symmetric block Gauss-Seidel sweep (forward before, fused with the residual; backward
//! after); the bottom level is solved by a dense Cholesky. With a zero initial guess this
//! V-cycle is a fixed symmetric positive definite operator, which CG needs.
//!
//! The hierarchy is kept in f32 while the system is mild enough (the diagonal at most
//! [`F32_STIFFNESS_LIMIT`] times the mass) and every block of level 0 is exactly symmetric:
//! a preconditioner needs no more digits, and an f32 block is then its diagonal and three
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
//! step refills values in place: no allocation.

use std::ops::{Add, AddAssign, Mul, Sub};

use wide::{f32x4, f64x4};

use crate::constraints::Constraints;
use crate::matrix::{BlockMatrix, Sym3};
use crate::state::{try_filled, try_with_capacity};
use crate::{Mat3, Vec3};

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

/// Largest trace(A_ii) / m_i kept in f32. Rounding the operator to f32 perturbs it by about
/// 6e-8 of its size; at this ratio that stays a few percent of the mass term, so every level
/// remains positive definite.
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

impl Real for f32 {
    type X4 = f32x4;
    type Block = Sym<f32>;
    fn of(x: f64) -> Self {
        x as f32
    }
    fn get(self) -> f64 {
        self as f64
    }
    fn splat(x: Self) -> f32x4 {
        f32x4::splat(x)
    }
    fn pack(a: [Self; 4]) -> f32x4 {
        f32x4::new(a)
    }
    fn lanes(x: f32x4) -> [Self; 4] {
        x.to_array()
    }
}

impl Real for f64 {
    type X4 = f64x4;
    type Block = Sym<f64>;
    fn of(x: f64) -> Self {
        x
    }
    fn get(self) -> f64 {
        self
    }
    fn splat(x: Self) -> f64x4 {
        f64x4::splat(x)
    }
    fn pack(a: [Self; 4]) -> f64x4 {
        f64x4::new(a)
    }
    fn lanes(x: f64x4) -> [Self; 4] {
        x.to_array()
    }
}

/// f64 for a hierarchy whose level 0 has an unsymmetric block (a line or plane filter):
/// its blocks are three columns, [`Cols`].
#[derive(Clone, Copy, Default)]
struct Any64(f64);

impl Real for Any64 {
    type X4 = f64x4;
    type Block = Cols<Any64>;
    fn of(x: f64) -> Self {
        Any64(x)
    }
    fn get(self) -> f64 {
        self.0
    }
    fn splat(x: Self) -> f64x4 {
        f64x4::splat(x.0)
    }
    fn pack(a: [Self; 4]) -> f64x4 {
        f64x4::new(a.map(|x| x.0))
    }
    fn lanes(x: f64x4) -> [Self; 4] {
        x.to_array().map(Any64)
    }
}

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

impl<T: Real> Blk<T> for Cols<T> {
    const SHARED: bool = false;

    fn holds(_: &Mat3) -> bool {
        true
    }

    fn of(m: &Mat3) -> Self {
        let col = |c: usize| {
            T::pack([
                T::of(m[(0, c)]),
                T::of(m[(1, c)]),
                T::of(m[(2, c)]),
                T::default(),
            ])
        };
        Cols([col(0), col(1), col(2)])
    }

    fn get(&self) -> Mat3 {
        let cols = self.0.map(T::lanes);
        Mat3::from_fn(|r, c| cols[c][r].get())
    }

    #[inline(always)]
    fn mul(&self, x: &V4<T>) -> V4<T> {
        let l = T::lanes(x.0);
        V4(self.0[0] * T::splat(l[0]) + self.0[1] * T::splat(l[1]) + self.0[2] * T::splat(l[2]))
    }

    fn transpose(&self) -> Self {
        let c = self.0.map(T::lanes);
        let col = |r: usize| T::pack([c[0][r], c[1][r], c[2][r], T::default()]);
        Cols([col(0), col(1), col(2)])
    }

    #[inline(always)]
    fn add_scaled(&mut self, w: T, b: &Self) {
        let w = T::splat(w);
        for c in 0..3 {
            self.0[c] += w * b.0[c];
        }
    }
}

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

impl<T: Real> Blk<T> for Sym<T> {
    const SHARED: bool = true;

    fn holds(m: &Mat3) -> bool {
        m[(0, 1)] == m[(1, 0)] && m[(1, 2)] == m[(2, 1)] && m[(2, 0)] == m[(0, 2)]
    }

    /// The diagonal and (A01, A12, A20): of an unsymmetric `m`, a symmetric neighbour (the
    /// smoother's inverse diagonal blocks, which a computed inverse leaves symmetric to
    /// rounding only, are kept so).
    fn of(m: &Mat3) -> Self {
        let f = |r: usize, c: usize| T::of(m[(r, c)]);
        Sym {
            d: T::pack([f(0, 0), f(1, 1), f(2, 2), T::default()]),
            o: T::pack([f(0, 1), f(1, 2), f(2, 0), T::default()]),
        }
    }

    #[inline(always)]
    fn of_sym(s: &Sym3) -> Self {
        let f = |v: [f64; 3]| T::pack([T::of(v[0]), T::of(v[1]), T::of(v[2]), T::default()]);
        Sym {
            d: f(s.d),
            o: f(s.o),
        }
    }

    fn get(&self) -> Mat3 {
        let (d, o) = (T::lanes(self.d), T::lanes(self.o));
        Sym3 {
            d: [d[0].get(), d[1].get(), d[2].get()],
            o: [o[0].get(), o[1].get(), o[2].get()],
        }
        .get()
    }

    /// Each rotation keeps its fourth lane in place (zero in x and in O), so it is one
    /// shuffle of one register.
    #[inline(always)]
    fn mul(&self, x: &V4<T>) -> V4<T> {
        let [x0, x1, x2, x3] = T::lanes(x.0);
        let [o0, o1, o2, o3] = T::lanes(self.o);
        let next = T::pack([x1, x2, x0, x3]);
        let after = T::pack([x2, x0, x1, x3]);
        let o_after = T::pack([o2, o0, o1, o3]);
        V4(self.d * x.0 + self.o * next + o_after * after)
    }

    fn transpose(&self) -> Self {
        *self
    }

    #[inline(always)]
    fn add_scaled(&mut self, w: T, b: &Self) {
        let w = T::splat(w);
        self.d += w * b.d;
        self.o += w * b.o;
    }
}

impl<T: Real> V4<T> {
    fn of(v: &Vec3) -> Self {
        V4(T::pack([T::of(v.x), T::of(v.y), T::of(v.z), T::default()]))
    }

    fn get(&self) -> Vec3 {
        let l = T::lanes(self.0);
        Vec3::new(l[0].get(), l[1].get(), l[2].get())
    }

    #[inline(always)]
    fn add_scaled(&mut self, w: T, y: &V4<T>) {
        self.0 += T::splat(w) * y.0;
    }
}

/// Coarse nodes along one axis: every other fine node, and the last one.
fn coarse_positions(n: usize) -> Vec<usize> {
    let mut c: Vec<usize> = (0..n).step_by(2).collect();
    if *c.last().unwrap() != n - 1 {
        c.push(n - 1);
    }
    c
}

/// Linear interpolation weights of fine node f from the coarse positions.
fn weights_1d(c: &[usize], f: usize) -> Vec<(usize, f64)> {
    match c.binary_search(&f) {
        Ok(k) => vec![(k, 1.0)],
        Err(k) => {
            let (lo, hi) = (c[k - 1], c[k]);
            let t = (f - lo) as f64 / (hi - lo) as f64;
            vec![(k - 1, 1.0 - t), (k, t)]
        }
    }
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

impl Csr {
    /// The structure of `m`, its pairs' blocks shared between their two slots or not.
    fn of(m: &BlockMatrix, shared: bool) -> Result<Self, String> {
        let what = format!("a multigrid level's structure ({} nodes)", m.dim());
        let mut rows = try_with_capacity(m.row_start().len(), &what)?;
        rows.extend_from_slice(m.row_start());
        let reach = (0..m.dim())
            .filter(|&i| rows[i + 1] > rows[i])
            .map(|i| (m.cols()[rows[i + 1] as usize - 1] as usize).saturating_sub(i))
            .max()
            .unwrap_or(0);
        let mut cols = try_with_capacity(m.cols().len(), &what)?;
        cols.extend_from_slice(m.cols());
        let mut diag = try_with_capacity(m.dim(), &what)?;
        diag.extend((0..m.dim()).map(|i| m.diag_slot(i) as u32));
        let mut index = try_with_capacity(m.cols().len(), &what)?;
        let stored = if shared {
            index.extend_from_slice(m.block_index());
            m.stored_block_count()
        } else {
            index.extend(0..m.cols().len() as u32);
            m.cols().len()
        };
        // Every index and column in range, checked once here: a structure that is not fails
        // when the hierarchy is built, not in a sweep.
        assert!(
            index.iter().all(|&k| (k as usize) < stored)
                && cols.iter().all(|&j| (j as usize) < m.dim()),
            "a multigrid level's structure indexes outside its blocks or nodes"
        );
        Ok(Csr {
            rows,
            cols,
            diag,
            index,
            stored,
            reach,
        })
    }

    /// The stored block of row i's diagonal.
    fn diag_block(&self, i: usize) -> usize {
        self.index[self.diag[i] as usize] as usize
    }

    fn row(&self, i: usize) -> std::ops::Range<usize> {
        self.rows[i] as usize..self.rows[i + 1] as usize
    }
}

/// One level's transfer to the next coarser one, and the plan of its Galerkin product.
///
/// A_c = P^T A P is computed a fine row at a time: row i of A P gathers into a few local
/// accumulators (one per coarse column it reaches), which are then scattered, weighted, into
/// the coarse rows of i's parents. A P never goes to memory. A_c is symmetric: only its upper
/// triangle is accumulated, and each block below the diagonal is then the transpose of its
/// mirror (half the scatter, and A_c exactly symmetric).
///
/// Both halves of a row's product are flat lists (the plan is made once per scene, the
/// product every step): the gather walks one list of (block, accumulator, weight), not the
/// row's blocks and then each column's parents, and the scatter one of (coarse slot,
/// accumulator, weight). Same operations in the same order as the nested walk, so the same
/// sums, in a fifth fewer instructions at 32 x 32 (docs/performance.md). A gather entry is
/// one packed u32 and a weight a byte's index into the level's few distinct weights
/// (bilinear P has three: 1, 1/2, 1/4), so the plan streams 4 bytes a gather, not 8: at 100k
/// particles the setup is bound by memory, and 8-byte entries made it 10% slower there.
struct Transfer<T: Real> {
    /// The parents of fine node i are `parents[parent_start[i]..parent_start[i + 1]]`.
    parent_start: Vec<u32>,
    parents: Vec<(u32, T)>,
    /// Row i's local accumulators are `local_start[i]..local_start[i + 1]` (as counts).
    local_start: Vec<u32>,
    /// The distinct weights of P, which the gather and the scatter index.
    weights: Vec<T>,
    /// Row i's gather is `gather[gather_start[i]..gather_start[i + 1]]`: for each block of the
    /// row and each parent of its column, in order, (the block's offset in the row, the local
    /// accumulator, the parent's weight), packed by [`Gather`].
    gather_start: Vec<u32>,
    gather: Vec<u32>,
    /// Row i's scatter is `scatter[scatter_start[i]..scatter_start[i + 1]]`: (coarse slot,
    /// local accumulator, the weight of the row's parent), for the coarse blocks on and above
    /// the diagonal only.
    scatter_start: Vec<u32>,
    scatter: Vec<(u32, u16, u16)>,
    /// (slot below the diagonal, slot of its transpose above it) of every coarse block below.
    mirror: Vec<(u32, u32)>,
    /// The local accumulators, as many as the row that reaches most coarse columns needs.
    acc: Vec<Block<T>>,
}

/// A gather entry packed in a u32: the block's offset in its row (12 bits), the local
/// accumulator (12 bits), the weight's index (8 bits).
struct Gather;

impl Gather {
    const BITS: u32 = 12;
    const MASK: u32 = (1 << Self::BITS) - 1;

    /// None when a field does not fit (a row of more than 4096 blocks or coarse columns, or
    /// more than 256 distinct weights): the plan then gives up, and the scene has no multigrid.
    fn pack(offset: usize, at: usize, weight: usize) -> Option<u32> {
        let limit = 1usize << Self::BITS;
        (offset < limit && at < limit && weight < 256).then_some(
            offset as u32 | (at as u32) << Self::BITS | (weight as u32) << (2 * Self::BITS),
        )
    }

    #[inline(always)]
    fn unpack(g: u32) -> (usize, usize, usize) {
        (
            (g & Self::MASK) as usize,
            (g >> Self::BITS & Self::MASK) as usize,
            (g >> (2 * Self::BITS)) as usize,
        )
    }
}

/// The index of `w` among `weights`, added if new.
fn weight_index<T: Real>(weights: &mut Vec<T>, w: f64) -> usize {
    let w = T::of(w);
    match weights.iter().position(|&x| x.get() == w.get()) {
        Some(k) => k,
        None => {
            weights.push(w);
            weights.len() - 1
        }
    }
}

impl<T: Real> Transfer<T> {
    fn parents_of(&self, i: usize) -> &[(u32, T)] {
        &self.parents[self.parent_start[i] as usize..self.parent_start[i + 1] as usize]
    }
}

struct Level<T: Real> {
    n: usize,
    csr: Csr,
    a: Vec<Block<T>>,
    dinv: Vec<Block<T>>,
    x: Vec<V4<T>>,
    b: Vec<V4<T>>,
    r: Vec<V4<T>>,
    down: Option<Transfer<T>>,
}

/// The levels in one precision, and the bottom's dense factor (3m x 3m, row-major).
struct Levels<T: Real> {
    levels: Vec<Level<T>>,
    dense: Vec<f64>,
    dense_n: usize,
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
        }))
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

    /// Per step: the filtered copy of A, Galerkin products down the hierarchy, smoother
    /// inverses, bottom factor.
    pub fn setup(&mut self, a: &BlockMatrix, c: &Constraints) {
        // A move to f64 (too stiff for f32) or to f64 columns (a block the symmetric form
        // does not hold: a line or plane filter) rebuilds the hierarchy once (this allocates;
        // it is not the steady state). If the memory cannot be had, the hierarchy stays as it
        // is (a weaker preconditioner, not an abort).
        let held = match &mut self.hierarchy {
            Hierarchy::Single(h) => {
                let (stiffness, held) = h.setup(a, c, &self.mass);
                if (stiffness <= F32_STIFFNESS_LIMIT && held) || self.f64_refused {
                    return;
                }
                held
            }
            Hierarchy::Double(h) => {
                let (_, held) = h.setup(a, c, &self.mass);
                if held || self.f64_refused {
                    return;
                }
                false
            }
            Hierarchy::DoubleAny(h) => {
                h.setup(a, c, &self.mass);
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
                self.setup(a, c);
            }
            _ => self.f64_refused = true,
        }
    }

    /// z = V-cycle(r) on the filtered system (r filtered).
    pub fn apply(&mut self, c: &Constraints, r: &[Vec3], z: &mut [Vec3]) {
        match &mut self.hierarchy {
            Hierarchy::Single(h) => h.apply(r, z),
            Hierarchy::Double(h) => h.apply(r, z),
            Hierarchy::DoubleAny(h) => h.apply(r, z),
        }
        c.filter(z);
    }
}

impl<T: Real> Levels<T> {
    fn new(a: &BlockMatrix, grid: GridHint) -> Result<Option<Self>, String> {
        let n = a.dim();
        let nodes = grid.nx.saturating_mul(grid.ny);
        if grid.offset.saturating_add(nodes) > n || nodes <= BOTTOM_NODES {
            return Ok(None);
        }
        let mut levels = Vec::new();
        let mut csr = Csr::of(a, Block::<T>::SHARED)?;
        let (mut nx, mut ny, mut fine_n) = (grid.nx, grid.ny, n);
        loop {
            let (depth, blocks) = (levels.len(), csr.stored);
            let what = |part: &str| {
                format!("multigrid level {depth} ({fine_n} nodes, {blocks} blocks): {part}")
            };
            let zeros = || try_filled(fine_n, V4::default(), &what("vectors"));
            let mut level = Level {
                n: fine_n,
                a: try_filled(blocks, Block::<T>::default(), &what("blocks"))?,
                dinv: try_filled(fine_n, Block::<T>::default(), &what("inverse diagonal"))?,
                x: zeros()?,
                b: zeros()?,
                r: zeros()?,
                csr,
                down: None,
            };
            // Level 0 always coarsens (it has more than BOTTOM_NODES grid nodes); a coarser
            // level is all grid.
            if !levels.is_empty() && fine_n <= BOTTOM_NODES {
                levels.push(level);
                break;
            }
            // An axis of fewer than 3 nodes keeps them all (coarse_positions is the identity).
            let (cx, cy) = (coarse_positions(nx), coarse_positions(ny));
            let (cnx, cny) = (cx.len(), cy.len());
            let coarse_n = cnx * cny;
            if coarse_n >= nx * ny {
                // Cannot coarsen (only for grids of at most 2 x 2, never above BOTTOM_NODES).
                return Ok(None);
            }
            // Level 0 maps grid nodes through the offset; off-grid nodes have no parents.
            let offset = if levels.is_empty() { grid.offset } else { 0 };
            let mut node_parents: Vec<Vec<(u32, f64)>> =
                try_filled(fine_n, Vec::new(), &what("prolongation"))?;
            for j in 0..ny {
                let wy = weights_1d(&cy, j);
                for i in 0..nx {
                    for &(ci, wa) in &weights_1d(&cx, i) {
                        for &(cj, wb) in &wy {
                            node_parents[offset + j * nx + i]
                                .push(((cj * cnx + ci) as u32, wa * wb));
                        }
                    }
                }
            }
            let Some((transfer, coarse)) = Transfer::plan(&level.csr, &node_parents, coarse_n)?
            else {
                return Ok(None);
            };
            level.down = Some(transfer);
            levels.push(level);
            csr = coarse;
            fine_n = coarse_n;
            nx = cnx;
            ny = cny;
        }
        let bottom = levels.last().unwrap().n;
        debug_assert!(bottom <= BOTTOM_NODES);
        if bottom > BOTTOM_NODES {
            return Ok(None);
        }
        let dense_n = 3 * bottom;
        Ok(Some(Levels {
            levels,
            dense: try_filled(dense_n * dense_n, 0.0, "the multigrid's dense bottom")?,
            dense_n,
        }))
    }

    fn level_bytes(&self) -> Vec<LevelBytes> {
        use std::mem::size_of;
        let (block, v4) = (size_of::<Block<T>>(), size_of::<V4<T>>());
        let level = |l: &Level<T>| {
            let bytes = match &l.down {
                // The bottom: forward and backward substitution read the dense factor's
                // lower triangle once each.
                None => self.dense_n * self.dense_n * 8 + 2 * l.n * v4,
                // Two sweeps over the blocks, their columns and the inverse diagonal; the
                // rows; b, x and r (x written twice, read by both sweeps); restriction and
                // prolongation read the parents and the vectors on both levels.
                Some(t) => {
                    let sweeps =
                        2 * (l.csr.cols.len() * (4 + 4) + l.a.len() * block + l.n * (block + 8));
                    let vectors = 8 * l.n * v4;
                    let transfer =
                        2 * (t.parents.len() * size_of::<(u32, T)>() + l.n * (4 + 2 * v4));
                    sweeps + vectors + transfer
                }
            };
            LevelBytes {
                nodes: l.n,
                blocks: l.a.len(),
                bytes,
            }
        };
        self.levels.iter().map(level).collect()
    }

    fn cycle_bytes(&self) -> usize {
        let v4 = std::mem::size_of::<V4<T>>();
        let levels: usize = self.level_bytes().iter().map(|l| l.bytes).sum();
        // r in and z out (f64), converted to and from level 0.
        levels + self.levels[0].n * 2 * (24 + v4)
    }

    /// One pass per level, a row at a time: on level 0 the row of S A S + (I - S) in T, then
    /// the row's smoother inverse and its part of the Galerkin product (the row is still in
    /// cache for both); last the bottom factor. Returns max_i trace(A_ii) / m_i, and whether
    /// T's blocks held level 0 exactly.
    fn setup(&mut self, a: &BlockMatrix, c: &Constraints, mass: &[f64]) -> (f64, bool) {
        let mut stiffness = 0.0f64;
        let mut held = true;
        for l in 0..self.levels.len() {
            let (fine, rest) = self.levels.split_at_mut(l + 1);
            let level = &mut fine[l];
            let mut coarse = rest.first_mut().map(|c| &mut c.a);
            if let Some(coarse) = coarse.as_deref_mut() {
                coarse.fill(Block::<T>::default());
            }
            for i in 0..level.n {
                if l == 0 {
                    let m = mass.get(i).copied().unwrap_or(0.0);
                    let (k, row_held) = fill_row(level, a, c, i, m);
                    stiffness = stiffness.max(k);
                    held &= row_held;
                }
                let d = level.a[level.csr.diag_block(i)].get();
                level.dinv[i] = Block::<T>::of(&d.try_inverse().unwrap_or_else(Mat3::identity));
                if let (Some(t), Some(coarse)) = (level.down.as_mut(), coarse.as_deref_mut()) {
                    galerkin_row(t, &level.csr, &level.a, coarse, i);
                }
            }
            if let (Some(t), Some(coarse)) = (level.down.as_ref(), coarse) {
                for &(below, above) in &t.mirror {
                    coarse[below as usize] = coarse[above as usize].transpose();
                }
            }
        }
        self.factor_bottom();
        (stiffness, held)
    }

    fn factor_bottom(&mut self) {
        let bottom = self.levels.last().unwrap();
        let n = self.dense_n;
        self.dense.fill(0.0);
        for i in 0..bottom.n {
            for k in bottom.csr.row(i) {
                let j = bottom.csr.cols[k] as usize;
                let blk = bottom.a[bottom.csr.index[k] as usize].get();
                for r in 0..3 {
                    for q in 0..3 {
                        self.dense[(3 * i + r) * n + 3 * j + q] = blk[(r, q)];
                    }
                }
            }
        }
        // In-place Cholesky (lower triangle); a non-positive pivot is clamped so the
        // preconditioner stays defined (CG then reports what it can reach).
        // The rows' leading parts as zipped slices: the same products in the same order as
        // indexed loops, without a bounds check each.
        let d = &mut self.dense;
        for j in 0..n {
            let (above, below) = d.split_at_mut((j + 1) * n);
            let row_j = &mut above[j * n..];
            let mut s = row_j[j];
            for &x in &row_j[..j] {
                s -= x * x;
            }
            let pivot = if s > 0.0 { s.sqrt() } else { 1e-300f64.sqrt() };
            row_j[j] = pivot;
            let row_j = &row_j[..j];
            for row_i in below.chunks_exact_mut(n) {
                let mut s = row_i[j];
                for (a, b) in row_i[..j].iter().zip(row_j) {
                    s -= a * b;
                }
                row_i[j] = s / pivot;
            }
        }
    }

    fn solve_bottom(&mut self) {
        let n = self.dense_n;
        let level = self.levels.last_mut().unwrap();
        let (d, x, b) = (&self.dense, &mut level.x, &level.b);
        let mut y = [0.0f64; 3 * BOTTOM_NODES];
        for i in 0..n {
            let mut s = T::lanes(b[i / 3].0)[i % 3].get();
            for (a, yk) in d[i * n..i * n + i].iter().zip(&y[..i]) {
                s -= a * yk;
            }
            y[i] = s / d[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = y[i];
            // Column i below the diagonal: d[k n + i] for k > i.
            let column = d[i..].iter().skip((i + 1) * n).step_by(n);
            for (a, yk) in column.zip(&y[i + 1..n]) {
                s -= a * yk;
            }
            y[i] = s / d[i * n + i];
        }
        for (i, xi) in x.iter_mut().enumerate() {
            *xi = V4::of(&Vec3::new(y[3 * i], y[3 * i + 1], y[3 * i + 2]));
        }
    }

    fn apply(&mut self, r: &[Vec3], z: &mut [Vec3]) {
        for (b, ri) in self.levels[0].b.iter_mut().zip(r) {
            *b = V4::of(ri);
        }
        self.cycle(0);
        for (zi, x) in z.iter_mut().zip(&self.levels[0].x) {
            *zi = x.get();
        }
    }

    fn cycle(&mut self, l: usize) {
        if l + 1 == self.levels.len() {
            self.solve_bottom();
            return;
        }
        let (fine, coarse) = self.levels.split_at_mut(l + 1);
        let (f, cl) = (&mut fine[l], &mut coarse[0]);
        presmooth_and_residual(f);
        let t = f.down.as_ref().unwrap();
        cl.b.fill(V4::default());
        for (i, ri) in f.r.iter().enumerate() {
            for &(ic, w) in t.parents_of(i) {
                cl.b[ic as usize].add_scaled(w, ri);
            }
        }
        self.cycle(l + 1);
        let (fine, coarse) = self.levels.split_at_mut(l + 1);
        let (f, cl) = (&mut fine[l], &coarse[0]);
        let t = f.down.as_ref().unwrap();
        for (i, xi) in f.x.iter_mut().enumerate() {
            for &(ic, w) in t.parents_of(i) {
                xi.add_scaled(w, &cl.x[ic as usize]);
            }
        }
        backward_gauss_seidel(f);
    }
}

impl<T: Real> Transfer<T> {
    /// The Galerkin plan of one level, and the coarse level's structure. None if a fine row
    /// reaches more coarse columns than a u16 counts; an error if the memory cannot be had.
    fn plan(
        fine: &Csr,
        node_parents: &[Vec<(u32, f64)>],
        coarse_n: usize,
    ) -> Result<Option<(Self, Csr)>, String> {
        let what = format!(
            "the multigrid transfer of {} nodes to {coarse_n}",
            node_parents.len()
        );
        let total_parents: usize = node_parents.iter().map(Vec::len).sum();
        let mut parent_start = try_with_capacity(node_parents.len() + 1, &what)?;
        parent_start.push(0u32);
        let mut parents = try_with_capacity(total_parents, &what)?;
        for ps in node_parents {
            parents.extend(ps.iter().map(|&(p, w)| (p, T::of(w))));
            parent_start.push(parents.len() as u32);
        }
        let mut local_start = try_with_capacity(node_parents.len() + 1, &what)?;
        local_start.push(0u32);
        let mut gather_start = try_with_capacity(node_parents.len() + 1, &what)?;
        gather_start.push(0u32);
        // About parents-per-column gathers per block and parents^2 pairs per row: reserved
        // up front (they grow, fallibly, if the guess is short).
        let mut gather: Vec<u32> = try_with_capacity(fine.cols.len().saturating_mul(4), &what)?;
        let mut weights: Vec<T> = Vec::new();
        let mut pairs: Vec<(u32, u32)> =
            try_with_capacity(node_parents.len().saturating_mul(16), &what)?;
        let mut max_local = 0;
        for (i, row_parents) in node_parents.iter().enumerate() {
            let mut local: Vec<u32> = Vec::new();
            if !row_parents.is_empty() {
                let row = fine.row(i);
                for k in row.clone() {
                    for &(jc, w) in &node_parents[fine.cols[k] as usize] {
                        let at = local.iter().position(|&c| c == jc).unwrap_or_else(|| {
                            local.push(jc);
                            local.len() - 1
                        });
                        let weight = weight_index(&mut weights, w);
                        let Some(entry) = Gather::pack(k - row.start, at, weight) else {
                            return Ok(None);
                        };
                        if gather.len() == gather.capacity() {
                            gather
                                .try_reserve(gather.len().max(64))
                                .map_err(|_| format!("out of memory: {what}"))?;
                        }
                        gather.push(entry);
                    }
                }
                pairs
                    .try_reserve(local.len() * row_parents.len())
                    .map_err(|_| format!("out of memory: {what}"))?;
                for &jc in &local {
                    for &(ic, _) in row_parents {
                        pairs.push((ic, jc));
                    }
                }
            }
            max_local = max_local.max(local.len());
            local_start.push(local_start.last().unwrap() + local.len() as u32);
            gather_start.push(gather.len() as u32);
        }
        let coarse = BlockMatrix::try_from_couplings(coarse_n, &pairs)?;
        let coarse_csr = Csr::of(&coarse, Block::<T>::SHARED)?;
        // The scatter of the upper triangle, row by row in the order `pairs` was made (each
        // local accumulator, each parent of the row).
        let mut scatter_start = try_with_capacity(node_parents.len() + 1, &what)?;
        scatter_start.push(0u32);
        let mut scatter = try_with_capacity(pairs.len() / 2 + node_parents.len(), &what)?;
        let mut at = 0;
        for (i, row_parents) in node_parents.iter().enumerate() {
            let locals = (local_start[i + 1] - local_start[i]) as usize;
            let count = if row_parents.is_empty() { 0 } else { locals };
            for l in 0..count {
                for &(_, w) in row_parents {
                    let (ic, jc) = pairs[at];
                    at += 1;
                    if ic <= jc {
                        let slot = coarse.slot(ic, jc).expect("declared");
                        let stored = coarse_csr.index[slot];
                        if scatter.len() == scatter.capacity() {
                            scatter
                                .try_reserve(scatter.len().max(64))
                                .map_err(|_| format!("out of memory: {what}"))?;
                        }
                        let weight = weight_index(&mut weights, w) as u16;
                        scatter.push((stored, l as u16, weight));
                    }
                }
            }
            scatter_start.push(scatter.len() as u32);
        }
        debug_assert_eq!(at, pairs.len());
        // Shared blocks: a block below the diagonal is the one above. Columns: its transpose,
        // copied after the scatter.
        let below = if Block::<T>::SHARED {
            0
        } else {
            coarse.block_count() / 2
        };
        let mut mirror = try_with_capacity(below, &what)?;
        for r in (0..coarse_n).filter(|_| !Block::<T>::SHARED) {
            let (a, b) = (
                coarse.row_start()[r] as usize,
                coarse.row_start()[r + 1] as usize,
            );
            for k in a..b {
                let c = coarse.cols()[k];
                if (c as usize) < r {
                    let above = coarse.slot(c, r as u32).expect("symmetric structure") as u32;
                    mirror.push((k as u32, above));
                }
            }
        }
        let transfer = Transfer {
            parent_start,
            parents,
            local_start,
            weights,
            gather_start,
            gather,
            scatter_start,
            scatter,
            mirror,
            acc: try_filled(max_local, Block::<T>::default(), &what)?,
        };
        Ok(Some((transfer, coarse_csr)))
    }
}

/// Row i of level 0 = S A S + (I - S), in T (with shared blocks, the part on and above the
/// diagonal). Returns trace(A_ii) / m_i (0 for no mass), and whether T's blocks hold the row
/// exactly ([`Blk::holds`]).
fn fill_row<T: Real>(
    level: &mut Level<T>,
    a: &BlockMatrix,
    c: &Constraints,
    i: usize,
    m: f64,
) -> (f64, bool) {
    let si = c.filter_of(i);
    let mut held = true;
    for k in level.csr.row(i) {
        let j = level.csr.cols[k] as usize;
        // A shared block of (i, j), j < i, is the one row j wrote for (j, i): S_j A_ji S_i
        // is the transpose of S_i A_ij S_j, and equal to it when held.
        if Block::<T>::SHARED && j < i {
            continue;
        }
        level.a[level.csr.index[k] as usize] = match (si, c.filter_of(j)) {
            (None, None) => {
                // The stored block, converted, then negated for a pair's slot (exact), not
                // converted from the negated Mat3: fewer instructions.
                let (b, negated) = a.stored_block(k);
                let blk = Block::<T>::of_sym(b);
                if negated {
                    blk.negated()
                } else {
                    blk
                }
            }
            (si, sj) => {
                let blk = &a.block(k);
                let l = si.map_or(*blk, |s| s * blk);
                let mut f = sj.map_or(l, |s| l * s);
                if i == j {
                    f += Mat3::identity() - si.copied().unwrap_or_else(Mat3::identity);
                }
                held &= Block::<T>::holds(&f);
                Block::<T>::of(&f)
            }
        };
    }
    let stiffness = if m > 0.0 {
        a.diag_block(i).trace() / m
    } else {
        0.0
    };
    (stiffness, held)
}

/// Row i's part of A_c = P^T A P: row i of A P into the local accumulators, then each,
/// weighted, into the coarse rows of i's parents (on and above the diagonal).
fn galerkin_row<T: Real>(
    t: &mut Transfer<T>,
    csr: &Csr,
    a: &[Block<T>],
    coarse: &mut [Block<T>],
    i: usize,
) {
    let (g0, g1) = (t.gather_start[i] as usize, t.gather_start[i + 1] as usize);
    if g0 == g1 {
        return;
    }
    let locals = (t.local_start[i + 1] - t.local_start[i]) as usize;
    let acc = &mut t.acc[..locals];
    acc.fill(Block::<T>::default());
    let (row, weights) = (&csr.index[csr.row(i)], &t.weights);
    for &g in &t.gather[g0..g1] {
        let (k, at, w) = Gather::unpack(g);
        acc[at].add_scaled(weights[w], &a[row[k] as usize]);
    }
    let (s0, s1) = (t.scatter_start[i] as usize, t.scatter_start[i + 1] as usize);
    for &(slot, l, w) in &t.scatter[s0..s1] {
        coarse[slot as usize].add_scaled(weights[w as usize], &acc[l as usize]);
    }
}

/// A forward block Gauss-Seidel sweep from x = 0, and the residual r = b - A x after it.
///
/// From a zero guess the sweep only needs the lower triangle (x_j = 0 for j > i when row i is
/// updated), and then D x_i = s_i (the row's right-hand side), so the residual is just
/// r_i = -sum_{j > i} A_ij x_j: the two together cost one pass over the matrix, not two.
/// The residual of row i - reach is taken right after row i is swept (its x_j are all known
/// then), while that row is still in cache: the matrix streams from memory once.
fn presmooth_and_residual<T: Real>(f: &mut Level<T>) {
    let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
    let (b, x, r) = (&f.b, &mut f.x, &mut f.r);
    let lag = csr.reach;
    for i in 0..f.n {
        let (r0, d) = (csr.rows[i] as usize, csr.diag[i] as usize);
        x[i] = dinv[i].mul(&row_sub(b[i], a, &csr.index[r0..d], &csr.cols[r0..d], x));
        if i >= lag {
            r[i - lag] = upper_residual(csr, a, i - lag, x);
        }
    }
    let tail = f.n.saturating_sub(lag);
    for (i, ri) in r.iter_mut().enumerate().skip(tail) {
        *ri = upper_residual(csr, a, i, x);
    }
}

/// s - sum_k A_k x[cols[k]], A_k = blocks[index[k]]: a row's part of a sweep (its block
/// indices and columns as zipped slices).
#[inline(always)]
fn row_sub<T: Real>(
    s: V4<T>,
    blocks: &[Block<T>],
    index: &[u32],
    cols: &[u32],
    x: &[V4<T>],
) -> V4<T> {
    let mut s = s;
    for (&k, &j) in index.iter().zip(cols) {
        s = blocks[k as usize].sub_mul(&s, &x[j as usize]);
    }
    s
}

/// -sum_{j > i} A_ij x_j: row i's residual after a forward sweep from zero.
#[inline(always)]
fn upper_residual<T: Real>(csr: &Csr, a: &[Block<T>], i: usize, x: &[V4<T>]) -> V4<T> {
    let (d, r1) = (csr.diag[i] as usize + 1, csr.rows[i + 1] as usize);
    row_sub(V4::default(), a, &csr.index[d..r1], &csr.cols[d..r1], x)
}

/// A backward block Gauss-Seidel sweep, x_i = D_i^-1 (b_i - sum_{j != i} A_ij x_j) for i from
/// last to first.
fn backward_gauss_seidel<T: Real>(f: &mut Level<T>) {
    let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
    let (b, x) = (&f.b, &mut f.x);
    for i in (0..f.n).rev() {
        let (r0, d, r1) = (
            csr.rows[i] as usize,
            csr.diag[i] as usize,
            csr.rows[i + 1] as usize,
        );
        let s = row_sub(b[i], a, &csr.index[r0..d], &csr.cols[r0..d], x);
        let s = row_sub(s, a, &csr.index[d + 1..r1], &csr.cols[d + 1..r1], x);
        x[i] = dinv[i].mul(&s);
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
