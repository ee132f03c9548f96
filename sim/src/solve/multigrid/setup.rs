//! Every step: level 0 as the filtered system S A S + (I - S) in the hierarchy's precision,
//! each level's smoother inverses, the Galerkin products A_c = P^T A P down the levels, and
//! the bottom's dense Cholesky factor. One pass a level, a row at a time, while the row is
//! in cache; no allocation.
//!
//! On two threads (`solver.threads = 2`, [`SetupSplit`]) a level wide enough takes two
//! passes, each shared: level 0's rows and the inverses by halves of the rows, then the
//! Galerkin product by halves of the coarse level. Why the bits are the one thread's: a
//! row's fill and inverse read only that row, and each coarse block is summed by one thread,
//! the owner of its upper slot's row, from the same fine rows in the same ascending order
//! (a fine row's accumulator is summed in the plan's order whichever thread sums it). The
//! fine rows whose parents straddle the two halves are gathered by both threads, each
//! scattering only into its own blocks: a band of about two grid rows computed twice.
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering::Relaxed};

use super::*;

impl<T: Real> Levels<T> {
    /// One pass per level, a row at a time: on level 0 the row of S A S + (I - S) in T, then
    /// the row's smoother inverse and its part of the Galerkin product (the row is still in
    /// cache for both); last the bottom factor. Returns max_i diagonal_size(A_ii) / m_i, and
    /// whether T's blocks held level 0 exactly.
    #[cfg(test)]
    pub(super) fn setup(&mut self, a: &BlockMatrix, c: &Constraints, mass: &[f64]) -> (f64, bool) {
        self.setup_on(a, c, mass, None, false)
    }

    /// [`Levels::setup`]; with a helper, the levels planned for two threads
    /// ([`plan_split`]) are set up on both, to the same bits. With `keep`, level 0 alone
    /// (its rows and smoother inverses): the coarse levels and the bottom factor stay those
    /// of the setup before (`Reuse`, mod.rs).
    pub(super) fn setup_on(
        &mut self,
        a: &BlockMatrix,
        c: &Constraints,
        mass: &[f64],
        mut helper: Option<&mut Helper>,
        keep: bool,
    ) -> (f64, bool) {
        let mut stiffness = 0.0f64;
        let mut held = true;
        // The rows a filter reaches: a filtered node's own and its columns' (the structure is
        // symmetric, so those are the rows that have it as a column).
        self.filtered.fill(false);
        let level0 = &self.levels[0];
        for p in c.filtered().filter(|&p| p < level0.n) {
            self.filtered[p] = true;
            for k in level0.csr.row(p) {
                self.filtered[level0.csr.cols[k] as usize] = true;
            }
        }
        let levels = if keep { 1 } else { self.levels.len() };
        for l in 0..levels {
            let (fine, rest) = self.levels.split_at_mut(l + 1);
            let level = &mut fine[l];
            let mut coarse = rest.first_mut().filter(|_| !keep).map(|c| &mut c.a);
            if let Some(h) = helper.as_deref_mut() {
                if level.setup_split.is_some() && (keep || coarse.is_some()) {
                    let (k, level_held) = setup_two(
                        h,
                        level,
                        coarse.as_deref_mut().map(|v| v.as_mut_slice()),
                        a,
                        c,
                        mass,
                        &self.filtered,
                        l == 0,
                    );
                    stiffness = stiffness.max(k);
                    held &= level_held;
                    continue;
                }
            }
            if let Some(coarse) = coarse.as_deref_mut() {
                coarse.fill(Block::<T>::default());
            }
            for i in 0..level.n {
                if l == 0 {
                    let m = mass.get(i).copied().unwrap_or(0.0);
                    let (k, row_held) = if Block::<T>::SHARED && !self.filtered[i] {
                        (fill_free_row(level, a, i, m), true)
                    } else {
                        fill_row(level, a, c, i, m)
                    };
                    stiffness = stiffness.max(k);
                    held &= row_held;
                }
                let d = level.a[level.csr.diag_block(i)].get();
                level.dinv[i] = Block::<T>::of(&d.try_inverse().unwrap_or_else(Mat3::identity));
                if let (Some(t), Some(coarse)) = (level.down.as_ref(), coarse.as_deref_mut()) {
                    galerkin_row(t, &level.csr, &level.a, coarse, i);
                }
            }
            if let (Some(t), Some(coarse)) = (level.down.as_ref(), coarse) {
                for &(below, above) in &t.mirror {
                    coarse[below as usize] = coarse[above as usize].transpose();
                }
            }
        }
        if !keep {
            self.factor_bottom();
        }
        (stiffness, held)
    }

    pub(super) fn factor_bottom(&mut self) {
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
        factor_dense(&mut self.dense, n);
    }
}

/// The bottom's factor, in place in `d` (n x n, row-major, the lower triangle written):
/// L D L^T = A with a sign per pivot, d_j = sign_j p_j^2, stored as L sqrt|D|, so that
/// [`cycle::solve_dense`]'s two substitutions apply (L |D| L^T)^-1: A^-1 where A is positive
/// definite, (-A)^-1 where it is negative definite, and an SPD matrix's inverse where it is
/// indefinite (Newton's matrices where springs are compressed). The bottom solve is then
/// symmetric positive definite whatever A is, and CG meets A's negative curvature itself
/// (the V-cycle as a whole is positive definite where the levels' diagonal blocks are, as
/// they are for an SPD A). A pivot at or below rounding of the terms it is the difference
/// of (|a_jj| + sum_k L_jk^2 |d_k|) takes their size instead, and one with nothing to its
/// size is 1, so no row is divided by a rounding residue. Without pivoting, L D L^T has no
/// bound on its growth: a nearly singular indefinite bottom can still give large values,
/// but a zero or rounding-level pivot no longer does. (Before, a non-positive pivot was
/// clamped to 1e-150: the rows below were divided by it, the factor filled with
/// infinities, and every V-cycle on it gave NaN.) An SPD A (the mass on its diagonal)
/// keeps every pivot positive and far above rounding, every sign 1, and the plain
/// Cholesky factor to the bit: while every sign so far is 1, the plain loops run.
/// The rows' leading parts as zipped slices: the same products in the same order as indexed
/// loops, without a bounds check each.
pub(super) fn factor_dense(d: &mut [f64], n: usize) {
    debug_assert!(n <= 3 * BOTTOM_NODES && d.len() >= n * n);
    let mut sign = [1.0f64; 3 * BOTTOM_NODES];
    let mut definite = true;
    for j in 0..n {
        let (above, below) = d.split_at_mut((j + 1) * n);
        let row_j = &mut above[j * n..];
        let a_jj = row_j[j];
        let mut s = a_jj;
        let scale = if definite {
            for &x in &row_j[..j] {
                s -= x * x;
            }
            // Every earlier sign 1: the sum taken off is a_jj - s.
            a_jj.abs() + (a_jj - s).abs()
        } else {
            let mut squares = 0.0;
            for (&x, &g) in row_j[..j].iter().zip(&sign[..j]) {
                s -= x * x * g;
                squares += x * x;
            }
            a_jj.abs() + squares
        };
        let (pivot, g) = if s.abs() > f64::EPSILON * scale {
            (s.abs().sqrt(), if s > 0.0 { 1.0 } else { -1.0 })
        } else if scale > 0.0 {
            (scale.sqrt(), 1.0)
        } else {
            (1.0, 1.0)
        };
        sign[j] = g;
        definite &= g > 0.0;
        row_j[j] = pivot;
        let row_j = &row_j[..j];
        let signed = pivot * g;
        for row_i in below.chunks_exact_mut(n) {
            let mut s = row_i[j];
            if definite {
                for (a, b) in row_i[..j].iter().zip(row_j) {
                    s -= a * b;
                }
            } else {
                for ((a, b), &g) in row_i[..j].iter().zip(row_j).zip(&sign[..j]) {
                    s -= a * b * g;
                }
            }
            row_i[j] = s / signed;
        }
    }
}

/// The size of a diagonal block for the f32 limit, |a_00| + |a_11| + |a_22|: its trace
/// for an SPD block (the same sum, so the same bits), and for an indefinite one a size
/// that its entries' signs cannot cancel (a diagonal of +1e7 and -1e7 times the mass needs
/// f64 as much as one of +1e7).
fn diagonal_size(d: &Mat3) -> f64 {
    d[(0, 0)].abs() + d[(1, 1)].abs() + d[(2, 2)].abs()
}

/// Row i of level 0 where neither i nor a column of the row has a filter, with shared
/// blocks: the row's stored blocks on and above the diagonal, A's own numbering, converted
/// (a pair's negated). The same blocks [`fill_row`] writes there, with no filter looked up.
/// Returns [`diagonal_size`] / m_i (0 for no mass).
pub(super) fn fill_free_row<T: Real>(
    level: &mut Level<T>,
    a: &BlockMatrix,
    i: usize,
    m: f64,
) -> f64 {
    // SAFETY: `out` is level.a, borrowed mutably for this call alone.
    unsafe { fill_free_row_into(&level.csr, Out::<T>::of(&mut level.a), a, i, m) }
}

/// [`fill_free_row`] into `out`, the level's blocks.
///
/// # Safety
/// While it runs nothing else reads or writes row i's blocks on and above the diagonal.
unsafe fn fill_free_row_into<T: Real>(
    csr: &Csr,
    out: Out<T>,
    a: &BlockMatrix,
    i: usize,
    m: f64,
) -> f64 {
    debug_assert!(Block::<T>::SHARED);
    let (diag, end) = (csr.diag[i] as usize, csr.rows[i + 1] as usize);
    let blocks = a.stored_blocks();
    out.set(i, Block::<T>::of_sym(&blocks[i]));
    // The matrix numbers the pairs in the order of their upper slots, row by row
    // (`BlockMatrix::try_from_couplings`), so row i's pairs right of the diagonal are the
    // consecutive stored blocks from the first one's: two zipped slices.
    if diag + 1 < end {
        let first = csr.index[diag + 1] as usize;
        let count = end - diag - 1;
        debug_assert!(
            (0..count).all(|k| csr.index[diag + 1 + k] as usize == first + k),
            "row {i}'s pairs are not consecutive stored blocks"
        );
        let (to, from) = (out.slice(first, count), &blocks[first..first + count]);
        for (t, b) in to.iter_mut().zip(from) {
            *t = Block::<T>::of_sym(b).negated();
        }
    }
    if m > 0.0 {
        diagonal_size(&a.diag_block(i)) / m
    } else {
        0.0
    }
}

/// Row i of level 0 = S A S + (I - S), in T (with shared blocks, the part on and above the
/// diagonal). Returns [`diagonal_size`] / m_i (0 for no mass), and whether T's blocks hold
/// the row exactly ([`Blk::holds`]).
pub(super) fn fill_row<T: Real>(
    level: &mut Level<T>,
    a: &BlockMatrix,
    c: &Constraints,
    i: usize,
    m: f64,
) -> (f64, bool) {
    // SAFETY: `out` is level.a, borrowed mutably for this call alone.
    unsafe { fill_row_into(&level.csr, Out::<T>::of(&mut level.a), a, c, i, m) }
}

/// [`fill_row`] into `out`, the level's blocks.
///
/// # Safety
/// While it runs nothing else reads or writes the blocks row i writes: its own slots' (with
/// shared blocks, those on and above the diagonal).
unsafe fn fill_row_into<T: Real>(
    csr: &Csr,
    out: Out<T>,
    a: &BlockMatrix,
    c: &Constraints,
    i: usize,
    m: f64,
) -> (f64, bool) {
    let si = c.filter_of(i);
    let mut held = true;
    for k in csr.row(i) {
        let j = csr.cols[k] as usize;
        // A shared block of (i, j), j < i, is the one row j wrote for (j, i): S_j A_ji S_i
        // is the transpose of S_i A_ij S_j, and equal to it when held.
        if Block::<T>::SHARED && j < i {
            continue;
        }
        let blk = match (si, c.filter_of(j)) {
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
        out.set(csr.index[k] as usize, blk);
    }
    let stiffness = if m > 0.0 {
        diagonal_size(&a.diag_block(i)) / m
    } else {
        0.0
    };
    (stiffness, held)
}

/// Row i's part of A_c = P^T A P: for each coarse column the row reaches, its entry of row
/// i of A P summed in registers, then added, weighted, into the coarse rows of i's parents
/// (on and above the diagonal). Each accumulator gets its adds in the plan's order and each
/// coarse block at most one add a row, in row order: the sums of a gather into memory
/// followed by a scatter, bit for bit.
pub(super) fn galerkin_row<T: Real>(
    t: &Transfer<T>,
    csr: &Csr,
    a: &[Block<T>],
    coarse: &mut [Block<T>],
    i: usize,
) {
    // SAFETY: `coarse` is borrowed mutably for this call alone.
    unsafe { galerkin_row_into::<T, false>(t, csr, a, Out::of(coarse), i, |_| true) }
}

/// [`galerkin_row`] into the coarse blocks `mine` keeps (by stored index) only; with
/// `SKIP`, an accumulator none of whose blocks are kept is not summed (the one-thread row,
/// which keeps every block, does not look).
///
/// # Safety
/// While it runs nothing else reads or writes the coarse blocks `mine` keeps.
#[inline(always)]
unsafe fn galerkin_row_into<T: Real, const SKIP: bool>(
    t: &Transfer<T>,
    csr: &Csr,
    a: &[Block<T>],
    coarse: Out<T>,
    i: usize,
    mine: impl Fn(u32) -> bool,
) {
    let (mut g, mut s) = (t.gather_start[i] as usize, t.scatter_start[i] as usize);
    let runs = &t.runs[t.local_start[i] as usize..t.local_start[i + 1] as usize];
    let (row, weights) = (&csr.index[csr.row(i)], &t.weights);
    assert!(
        a.len() == csr.stored && coarse.len == t.coarse_stored,
        "a Galerkin row over blocks its plan was not made for"
    );
    // SAFETY (every unchecked read): the plan checked every entry once, when it was made
    // (`Transfer::plan`): a row's runs count exactly its gathers and scatters, a gather's
    // offset is inside its row and its weight among the weights, a scatter's slot is a
    // coarse block; and the level's CSR indexes only its `stored` blocks (Csr::of). The
    // assert above ties the blocks to those counts.
    for &(gn, sn) in runs {
        let (gathers, scatters) = unsafe {
            (
                t.gather.get_unchecked(g..g + gn as usize),
                t.scatter.get_unchecked(s..s + sn as usize),
            )
        };
        g += gn as usize;
        s += sn as usize;
        if SKIP && !scatters.iter().any(|&(slot, _, _)| mine(slot)) {
            continue;
        }
        let mut sum = Block::<T>::default();
        for &e in gathers {
            let (k, _, w) = Gather::unpack(e);
            unsafe {
                let b = a.get_unchecked(*row.get_unchecked(k) as usize);
                sum.add_scaled(*weights.get_unchecked(w), b);
            }
        }
        for &(slot, _, w) in scatters {
            if mine(slot) {
                unsafe {
                    (*coarse.ptr.add(slot as usize))
                        .add_scaled(*weights.get_unchecked(w as usize), &sum);
                }
            }
        }
    }
}

/// A level's blocks written through a raw pointer: in a two-thread setup each thread writes
/// its own rows' (or its own coarse) blocks of one level at once, which `&mut` slices of the
/// whole level cannot say. Each use states which blocks it alone touches.
#[derive(Clone, Copy)]
struct Out<T: Real> {
    ptr: *mut Block<T>,
    len: usize,
}

impl<T: Real> Out<T> {
    fn of(blocks: &mut [Block<T>]) -> Self {
        Out {
            ptr: blocks.as_mut_ptr(),
            len: blocks.len(),
        }
    }

    /// # Safety
    /// Nothing else reads or writes blocks first..first + count while the slice lives.
    unsafe fn slice<'b>(self, first: usize, count: usize) -> &'b mut [Block<T>] {
        assert!(first <= self.len && count <= self.len - first);
        unsafe { std::slice::from_raw_parts_mut(self.ptr.add(first), count) }
    }

    /// # Safety
    /// Nothing else reads or writes block k meanwhile.
    unsafe fn set(self, k: usize, b: Block<T>) {
        assert!(k < self.len);
        unsafe { self.ptr.add(k).write(b) }
    }

    /// # Safety
    /// Nothing writes block k meanwhile.
    unsafe fn get(self, k: usize) -> Block<T> {
        assert!(k < self.len);
        unsafe { self.ptr.add(k).read() }
    }

    /// # Safety
    /// Nothing writes any of the blocks while the slice lives.
    unsafe fn all<'b>(self) -> &'b [Block<T>] {
        unsafe { std::slice::from_raw_parts(self.ptr, self.len) }
    }
}

/// Levels with fewer rows than this are set up on one thread even with two: a row's fill,
/// inverse and Galerkin part cost about half a microsecond here, so 256 rows are about 60
/// us a thread against the few microseconds of the two handoffs.
pub const SPLIT_ROWS: usize = 256;

/// A level's setup on two threads: its first pass (level 0's fill and the inverses) by
/// halves of the rows, its Galerkin product by halves of the coarse level.
pub(super) struct SetupSplit {
    /// Rows below `mid` are thread 0's in the first pass, the rest thread 1's.
    mid: usize,
    /// The coarse blocks below `coarse_mid` are zeroed by thread 0, the rest by thread 1.
    coarse_mid: usize,
    /// Per coarse stored block, the thread that sums it: the owner of its upper slot's
    /// coarse row (rows below half the coarse level's are thread 0's).
    owner: Vec<u8>,
    /// The fine rows each thread's Galerkin pass visits: every row with a scatter into one of
    /// its blocks, ascending.
    rows: [(usize, usize); 2],
}

/// Plans the two-thread setup of every level with at least `min_rows` rows and a coarser
/// level below it (allocates; an error names what could not be had).
pub(super) fn plan_split<T: Real>(levels: &mut [Level<T>], min_rows: usize) -> Result<(), String> {
    for l in 0..levels.len() {
        let (fine, rest) = levels.split_at_mut(l + 1);
        let level = &mut fine[l];
        level.setup_split = None;
        let (Some(t), Some(coarse)) = (level.down.as_ref(), rest.first()) else {
            continue;
        };
        if level.n < min_rows {
            continue;
        }
        let what = format!(
            "a two-thread setup of multigrid level {l} ({} nodes)",
            level.n
        );
        let mut owner = try_filled(coarse.csr.stored, 0u8, &what)?;
        let half = coarse.n / 2;
        for row in 0..coarse.n {
            for k in coarse.csr.row(row) {
                if coarse.csr.cols[k] as usize >= row {
                    owner[coarse.csr.index[k] as usize] = u8::from(row >= half);
                }
            }
        }
        let mut rows = [(usize::MAX, 0usize); 2];
        for i in 0..level.n {
            let scatters = t.scatter_start[i] as usize..t.scatter_start[i + 1] as usize;
            for &(slot, _, _) in &t.scatter[scatters] {
                let r = &mut rows[owner[slot as usize] as usize];
                *r = (r.0.min(i), r.1.max(i + 1));
            }
        }
        for r in &mut rows {
            if r.0 > r.1 {
                *r = (0, 0);
            }
        }
        level.setup_split = Some(SetupSplit {
            mid: level.n / 2,
            coarse_mid: coarse.csr.stored / 2,
            owner,
            rows,
        });
    }
    Ok(())
}

/// One level's setup on two threads ([`SetupSplit`]), then the mirrored coarse blocks on
/// this one. Returns what [`Levels::setup`] gathers of the level's rows: max
/// diagonal_size(A_ii) / m_i and whether T held them (level 0; else 0 and true).
#[allow(clippy::too_many_arguments)]
fn setup_two<T: Real>(
    helper: &mut Helper,
    level: &mut Level<T>,
    coarse: Option<&mut [Block<T>]>,
    a: &BlockMatrix,
    c: &Constraints,
    mass: &[f64],
    filtered: &[bool],
    level0: bool,
) -> (f64, bool) {
    let Level {
        n,
        csr,
        a: blocks,
        dinv,
        down: Some(t),
        setup_split: Some(split),
        ..
    } = level
    else {
        unreachable!("a two-thread setup of a level without its plan");
    };
    assert!(dinv.len() == *n && filtered.len() >= if level0 { *n } else { 0 });
    // Without the coarse level (its Galerkin product kept from an earlier setup) the first
    // pass alone, into no coarse blocks.
    let galerkin = coarse.is_some();
    let coarse = coarse.unwrap_or_default();
    let job = LevelJob {
        a,
        c,
        mass,
        filtered,
        level0,
        n: *n,
        csr,
        blocks: Out::of(blocks),
        dinv: Out::of(dinv),
        down: t,
        coarse: Out::of(coarse),
        galerkin,
        split,
        stiffness: [AtomicU64::new(0), AtomicU64::new(0)],
        held: [AtomicBool::new(true), AtomicBool::new(true)],
    };
    helper.join(|| job.first(0), &|| job.first(1));
    if galerkin {
        helper.join(|| job.galerkin(0), &|| job.galerkin(1));
        for &(below, above) in &t.mirror {
            coarse[below as usize] = coarse[above as usize].transpose();
        }
    }
    let k = |me: usize| f64::from_bits(job.stiffness[me].load(Relaxed));
    (
        k(0).max(k(1)),
        job.held[0].load(Relaxed) && job.held[1].load(Relaxed),
    )
}

/// What both threads of a level's setup read, and the blocks they write ([`Out`]).
struct LevelJob<'a, T: Real> {
    a: &'a BlockMatrix,
    c: &'a Constraints,
    mass: &'a [f64],
    filtered: &'a [bool],
    level0: bool,
    n: usize,
    csr: &'a Csr,
    blocks: Out<T>,
    dinv: Out<T>,
    down: &'a Transfer<T>,
    coarse: Out<T>,
    /// Whether this setup sums the Galerkin product (else `coarse` is empty and untouched).
    galerkin: bool,
    split: &'a SetupSplit,
    /// Each thread's max diagonal_size(A_ii) / m_i (bits) and whether its rows were held.
    stiffness: [AtomicU64; 2],
    held: [AtomicBool; 2],
}

// SAFETY: the two threads write disjoint blocks through the pointers (`first`: their own
// rows' and their own half of the coarse blocks; `galerkin`: the coarse blocks they own);
// a thread reads the other's blocks only after the pass that writes them has been joined
// (within `first`, a row's inverse reads the diagonal block its own thread just wrote).
unsafe impl<T: Real> Sync for LevelJob<'_, T> {}

impl<T: Real> LevelJob<'_, T> {
    /// Thread `me`'s rows of the first pass: on level 0 each row of S A S + (I - S), then
    /// each row's smoother inverse; and its half of the coarse blocks set to zero.
    fn first(&self, me: usize) {
        let s = self.split;
        let (rows, zero) = if me == 0 {
            (0..s.mid, 0..s.coarse_mid)
        } else {
            (s.mid..self.n, s.coarse_mid..self.coarse.len)
        };
        // SAFETY: the halves of the coarse blocks are disjoint, and the coarse level is not
        // read in this pass.
        if self.galerkin {
            unsafe { self.coarse.slice(zero.start, zero.len()) }.fill(Block::<T>::default());
        }
        let (mut stiffness, mut held) = (0.0f64, true);
        for i in rows {
            // SAFETY: row i is this thread's: the blocks it writes (its own slots, or with
            // shared blocks those on and above the diagonal) and its inverse are written by
            // no other row, and its diagonal block is read only here.
            unsafe {
                if self.level0 {
                    let m = self.mass.get(i).copied().unwrap_or(0.0);
                    let (k, row_held) = if Block::<T>::SHARED && !self.filtered[i] {
                        (
                            fill_free_row_into(self.csr, self.blocks, self.a, i, m),
                            true,
                        )
                    } else {
                        fill_row_into(self.csr, self.blocks, self.a, self.c, i, m)
                    };
                    stiffness = stiffness.max(k);
                    held &= row_held;
                }
                let d = self.blocks.get(self.csr.diag_block(i)).get();
                self.dinv.set(
                    i,
                    Block::<T>::of(&d.try_inverse().unwrap_or_else(Mat3::identity)),
                );
            }
        }
        self.stiffness[me].store(stiffness.to_bits(), Relaxed);
        self.held[me].store(held, Relaxed);
    }

    /// Thread `me`'s part of the Galerkin product: its fine rows, ascending, summed into the
    /// coarse blocks it owns.
    fn galerkin(&self, me: usize) {
        let (lo, hi) = self.split.rows[me];
        let owner = &self.split.owner;
        assert!(owner.len() == self.coarse.len);
        // SAFETY: the first pass, which wrote the level's blocks, is over (joined); each
        // coarse block is owned by one thread, which alone writes it.
        unsafe {
            let blocks = self.blocks.all();
            for i in lo..hi {
                galerkin_row_into::<T, true>(self.down, self.csr, blocks, self.coarse, i, |slot| {
                    *owner.get_unchecked(slot as usize) == me as u8
                });
            }
        }
    }
}
