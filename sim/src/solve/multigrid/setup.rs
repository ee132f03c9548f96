//! Every step: level 0 as the filtered system S A S + (I - S) in the hierarchy's precision,
//! each level's smoother inverses, the Galerkin products A_c = P^T A P down the levels, and
//! the bottom's dense Cholesky factor. One pass a level, a row at a time, while the row is
//! in cache; no allocation.

use super::*;

impl<T: Real> Levels<T> {
    /// One pass per level, a row at a time: on level 0 the row of S A S + (I - S) in T, then
    /// the row's smoother inverse and its part of the Galerkin product (the row is still in
    /// cache for both); last the bottom factor. Returns max_i trace(A_ii) / m_i, and whether
    /// T's blocks held level 0 exactly.
    pub(super) fn setup(&mut self, a: &BlockMatrix, c: &Constraints, mass: &[f64]) -> (f64, bool) {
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
        self.factor_bottom();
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
}

/// Row i of level 0 where neither i nor a column of the row has a filter, with shared
/// blocks: the row's stored blocks on and above the diagonal, A's own numbering, converted
/// (a pair's negated). The same blocks [`fill_row`] writes there, with no filter looked up.
/// Returns trace(A_ii) / m_i (0 for no mass).
pub(super) fn fill_free_row<T: Real>(
    level: &mut Level<T>,
    a: &BlockMatrix,
    i: usize,
    m: f64,
) -> f64 {
    debug_assert!(Block::<T>::SHARED);
    let (diag, end) = (level.csr.diag[i] as usize, level.csr.rows[i + 1] as usize);
    let blocks = a.stored_blocks();
    level.a[i] = Block::<T>::of_sym(&blocks[i]);
    // The matrix numbers the pairs in the order of their upper slots, row by row
    // (`BlockMatrix::try_from_couplings`), so row i's pairs right of the diagonal are the
    // consecutive stored blocks from the first one's: two zipped slices.
    if diag + 1 < end {
        let first = level.csr.index[diag + 1] as usize;
        let count = end - diag - 1;
        debug_assert!(
            (0..count).all(|k| level.csr.index[diag + 1 + k] as usize == first + k),
            "row {i}'s pairs are not consecutive stored blocks"
        );
        let (to, from) = (
            &mut level.a[first..first + count],
            &blocks[first..first + count],
        );
        for (t, b) in to.iter_mut().zip(from) {
            *t = Block::<T>::of_sym(b).negated();
        }
    }
    if m > 0.0 {
        a.diag_block(i).trace() / m
    } else {
        0.0
    }
}

/// Row i of level 0 = S A S + (I - S), in T (with shared blocks, the part on and above the
/// diagonal). Returns trace(A_ii) / m_i (0 for no mass), and whether T's blocks hold the row
/// exactly ([`Blk::holds`]).
pub(super) fn fill_row<T: Real>(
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
    let (mut g, mut s) = (t.gather_start[i] as usize, t.scatter_start[i] as usize);
    let runs = &t.runs[t.local_start[i] as usize..t.local_start[i + 1] as usize];
    let (row, weights) = (&csr.index[csr.row(i)], &t.weights);
    assert!(
        a.len() == csr.stored && coarse.len() == t.coarse_stored,
        "a Galerkin row over blocks its plan was not made for"
    );
    // SAFETY (every unchecked read): the plan checked every entry once, when it was made
    // (`Transfer::plan`): a row's runs count exactly its gathers and scatters, a gather's
    // offset is inside its row and its weight among the weights, a scatter's slot is a
    // coarse block; and the level's CSR indexes only its `stored` blocks (Csr::of). The
    // assert above ties the blocks to those counts.
    for &(gn, sn) in runs {
        let mut sum = Block::<T>::default();
        let (gathers, scatters) = unsafe {
            (
                t.gather.get_unchecked(g..g + gn as usize),
                t.scatter.get_unchecked(s..s + sn as usize),
            )
        };
        for &e in gathers {
            let (k, _, w) = Gather::unpack(e);
            unsafe {
                let b = a.get_unchecked(*row.get_unchecked(k) as usize);
                sum.add_scaled(*weights.get_unchecked(w), b);
            }
        }
        for &(slot, _, w) in scatters {
            unsafe {
                coarse
                    .get_unchecked_mut(slot as usize)
                    .add_scaled(*weights.get_unchecked(w as usize), &sum);
            }
        }
        g += gn as usize;
        s += sn as usize;
    }
}
