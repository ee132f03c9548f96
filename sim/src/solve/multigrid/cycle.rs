//! A V-cycle, PCG's preconditioner application. On each level: a symmetric block
//! Gauss-Seidel smoothing from zero (a forward sweep, then a backward one) fused with the
//! residual, the restriction, the coarser level's cycle, the prolongation, and a symmetric
//! smoothing again (forward, then backward); the dense bottom solved by forward and backward
//! substitution.
//!
//! Why this order: CG needs the cycle to be a fixed symmetric operator, so the smoothing after
//! the coarse correction is the adjoint of the one before it: before, F then B; after, the
//! adjoint of B (an F) then that of F (a B). Why two sweeps a side, not one: they cut the CG
//! iterations of a cloth step by about a third (cloth-100, tol 1e-2: 3.1 -> 2.2 a step at
//! 100 x 100, 2.0 -> 1.3 at 32 x 32; docs/performance.md), and with the two sums below a
//! level's smoothing reads its matrix three times a cycle, where one sweep a side read it
//! twice.
//!
//! The two sums that make a second sweep cheap: a forward sweep keeps each row's
//! t_i = b_i - sum_{j<i} A_ij x_j (lower neighbours new), so the backward sweep after it needs
//! only the upper part, x_i = D_i^-1 (t_i - sum_{j>i} A_ij x_j). And after a forward sweep
//! from zero and a backward one, b - A x is the lower part applied to the backward sweep's
//! change d = x_backward - x_forward: r_i = -sum_{j<i} A_ij d_j (the backward row's upper sum
//! and D x_i cancel against t_i). So the presmoothing reads each row's lower blocks for the
//! forward sweep, its upper ones for the backward sweep and its lower ones again for the
//! residual, the last `reach` rows behind the backward sweep, while they are in cache.
//!
//! Limit cases: a level of one row (no neighbours) gives x = D^-1 b and r = 0; the bottom
//! (at most `BOTTOM_NODES` nodes) is solved exactly, so a two-level cycle's coarse correction
//! is exact.

use super::*;

impl<T: Real> Levels<T> {
    pub(super) fn solve_bottom(&mut self) {
        let level = self.levels.last_mut().unwrap();
        solve_dense(&self.dense, self.dense_n, &level.b, &mut level.x);
    }

    /// z = V-cycle(r) on two threads: the cycle of [`Levels::apply`] to the bit (`split.rs`).
    /// On one thread when no level is split (all too narrow, or not planned) or the levels
    /// are too many.
    pub(super) fn apply_two(&mut self, r: &[Vec3], z: &mut [Vec3], helper: &mut Helper) {
        let count = self.levels.len();
        let planned = self.levels.iter().all(|l| l.split.is_some());
        let shared = self
            .levels
            .iter()
            .any(|l| l.split.as_ref().is_some_and(|s| s.shared()));
        if count > split::MAX_LEVELS || !planned || !shared {
            return self.apply(r, z);
        }
        assert!(r.len() == self.levels[0].n && z.len() == self.levels[0].n);
        let mut vecs = [split::Vecs::null(); split::MAX_LEVELS];
        for (v, l) in vecs.iter_mut().zip(self.levels.iter_mut()) {
            *v = split::Vecs::of(l);
        }
        self.rendezvous.reset();
        let cycle = split::Cycle {
            levels: &self.levels,
            vecs: &vecs[..count],
            dense: &self.dense,
            dense_n: self.dense_n,
            rendezvous: &self.rendezvous,
            r,
            z: z.as_mut_ptr(),
        };
        helper.join(|| cycle.run(0), &|| cycle.run(1));
    }

    pub(super) fn apply(&mut self, r: &[Vec3], z: &mut [Vec3]) {
        for (b, ri) in self.levels[0].b.iter_mut().zip(r) {
            *b = V4::of(ri);
        }
        self.cycle(0);
        for (zi, x) in z.iter_mut().zip(&self.levels[0].x) {
            *zi = x.get();
        }
    }

    pub(super) fn cycle(&mut self, l: usize) {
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
        postsmooth(f);
    }
}

/// The smoothing before the coarse correction: a forward block Gauss-Seidel sweep from
/// x = 0, a backward sweep, and the residual r = b - A x after them.
///
/// From a zero guess the forward sweep needs only the lower triangle, and keeps
/// t_i = b_i - sum_{j<i} A_ij x_j; the backward sweep needs only the upper one,
/// x_i = D_i^-1 (t_i - sum_{j>i} A_ij x_j), and leaves in t_i the row's change d_i; the
/// residual is then r_i = -sum_{j<i} A_ij d_j (the module's header). Row k's residual needs
/// the changes of rows k - reach.. k - 1, so it is taken right after the backward sweep has
/// done row k - reach, while those rows are still in cache.
pub(super) fn presmooth_and_residual<T: Real>(f: &mut Level<T>) {
    let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
    let (b, x, t, r) = (&f.b, &mut f.x, &mut f.t, &mut f.r);
    assert_sweepable(csr, a, x);
    // With t as long as x, the residual's unchecked reads of t are in bounds too.
    let n = x.len();
    assert!(t.len() == n && r.len() == n && b.len() == n);
    assert_rows(csr, dinv.len(), n);
    for i in 0..n {
        // SAFETY (here and below): `assert_sweepable`.
        let s = unsafe { lower_sub(csr, a, i, b[i], x) };
        t[i] = s;
        x[i] = dinv[i].mul(&s);
    }
    let lag = csr.reach;
    for i in (0..n).rev() {
        let s = unsafe { upper_sub(csr, a, i, t[i], x) };
        let xi = dinv[i].mul(&s);
        t[i] = V4(xi.0 - x[i].0);
        x[i] = xi;
        if i + lag < n {
            r[i + lag] = unsafe { lower_sub(csr, a, i + lag, V4::default(), t) };
        }
    }
    for (k, rk) in r.iter_mut().enumerate().take(lag.min(n)) {
        *rk = unsafe { lower_sub(csr, a, k, V4::default(), t) };
    }
}

/// The smoothing after the coarse correction, the adjoint of [`presmooth_and_residual`]'s: a
/// forward block Gauss-Seidel sweep, x_i = D_i^-1 (b_i - sum_{j<i} A_ij x_j - sum_{j>i} A_ij
/// x_j), keeping t_i = b_i - sum_{j<i} A_ij x_j, then a backward one from t over the upper
/// triangle alone.
pub(super) fn postsmooth<T: Real>(f: &mut Level<T>) {
    let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
    let (b, x, t) = (&f.b, &mut f.x, &mut f.t);
    assert_sweepable(csr, a, x);
    let n = x.len();
    assert!(t.len() == n && b.len() == n);
    assert_rows(csr, dinv.len(), n);
    for i in 0..n {
        // SAFETY (here and below): `assert_sweepable`.
        let s = unsafe { lower_sub(csr, a, i, b[i], x) };
        t[i] = s;
        let s = unsafe { upper_sub(csr, a, i, s, x) };
        x[i] = dinv[i].mul(&s);
    }
    for i in (0..n).rev() {
        let s = unsafe { upper_sub(csr, a, i, t[i], x) };
        x[i] = dinv[i].mul(&s);
    }
}

/// That a level's blocks and x are the ones its CSR indexes: `Csr::of` checked that every
/// block index is below `stored` and every column below the node count, so with these two
/// lengths every read of [`row_sub`] is in bounds.
#[inline(always)]
fn assert_sweepable<T: Real>(csr: &Csr, a: &[Block<T>], x: &[V4<T>]) {
    assert!(
        a.len() == csr.stored && x.len() == csr.diag.len(),
        "a sweep over blocks or a vector its level's structure was not made for"
    );
}

/// That the level's row starts, diagonal slots and inverse diagonal blocks are one a row
/// (`rows` one more): stated once, so that the compiler drops the per-row bounds checks of
/// the sweeps' loops over 0..n (the same arithmetic, so the same bits).
#[inline(always)]
fn assert_rows(csr: &Csr, dinv: usize, n: usize) {
    assert!(
        csr.rows.len() == n + 1 && csr.diag.len() == n && dinv == n,
        "a level's rows, diagonal slots and inverse diagonal of other lengths than its nodes"
    );
}

/// s - sum_k A_k x[cols[k]], A_k = blocks[index[k]]: a row's part of a sweep (its block
/// indices and columns as zipped slices), read without bounds checks.
///
/// # Safety
/// Every index[k] < blocks.len() and every cols[k] < x.len(): so for a level's own slices
/// after [`assert_sweepable`].
#[inline(always)]
pub(super) unsafe fn row_sub<T: Real>(
    s: V4<T>,
    blocks: &[Block<T>],
    index: &[u32],
    cols: &[u32],
    x: &[V4<T>],
) -> V4<T> {
    let mut s = s;
    for (&k, &j) in index.iter().zip(cols) {
        // SAFETY: the caller's.
        let (b, xj) = unsafe {
            (
                blocks.get_unchecked(k as usize),
                x.get_unchecked(j as usize),
            )
        };
        s = b.sub_mul(&s, xj);
    }
    s
}

/// Slots lo..hi of the level's block indices and columns, unchecked.
///
/// # Safety
/// lo <= hi <= the slot count: for lo and hi among row i's start, diagonal slot (and the one
/// after it) and end, which `Csr::of` checked are ascending within the slots.
#[inline(always)]
unsafe fn slots(csr: &Csr, lo: usize, hi: usize) -> (&[u32], &[u32]) {
    // SAFETY: the caller's; `Csr::of` checked that index is as long as cols.
    unsafe {
        (
            csr.index.get_unchecked(lo..hi),
            csr.cols.get_unchecked(lo..hi),
        )
    }
}

/// s - sum_{j > i} A_ij x_j: row i's upper part.
///
/// # Safety
/// As [`row_sub`]'s, for the level's `a` and a vector of its length.
#[inline(always)]
pub(super) unsafe fn upper_sub<T: Real>(
    csr: &Csr,
    a: &[Block<T>],
    i: usize,
    s: V4<T>,
    x: &[V4<T>],
) -> V4<T> {
    let (d, r1) = (csr.diag[i] as usize + 1, csr.rows[i + 1] as usize);
    // SAFETY: the caller's.
    unsafe {
        let (index, cols) = slots(csr, d, r1);
        row_sub(s, a, index, cols, x)
    }
}

/// s - sum_{j < i} A_ij x_j: row i's lower part (from s = 0 over the backward sweep's changes
/// d, the presmoothing's residual).
///
/// # Safety
/// As [`row_sub`]'s, for the level's `a` and a vector of its length.
#[inline(always)]
pub(super) unsafe fn lower_sub<T: Real>(
    csr: &Csr,
    a: &[Block<T>],
    i: usize,
    s: V4<T>,
    x: &[V4<T>],
) -> V4<T> {
    let (r0, d) = (csr.rows[i] as usize, csr.diag[i] as usize);
    // SAFETY: the caller's.
    unsafe {
        let (index, cols) = slots(csr, r0, d);
        row_sub(s, a, index, cols, x)
    }
}

/// The bottom's solve: forward and backward substitution with the dense factor `d` (n x n,
/// lower triangle) of b into x.
pub(super) fn solve_dense<T: Real>(d: &[f64], n: usize, b: &[V4<T>], x: &mut [V4<T>]) {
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
