//! A V-cycle, PCG's preconditioner application: on each level a forward block Gauss-Seidel
//! sweep from zero fused with the residual, the restriction, the coarser level's cycle, the
//! prolongation and a backward sweep; the dense bottom solved by forward and backward
//! substitution. Forward and backward sweeps make the cycle a fixed symmetric operator,
//! which CG needs.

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
        backward_gauss_seidel(f);
    }
}

/// A forward block Gauss-Seidel sweep from x = 0, and the residual r = b - A x after it.
///
/// From a zero guess the sweep only needs the lower triangle (x_j = 0 for j > i when row i is
/// updated), and then D x_i = s_i (the row's right-hand side), so the residual is just
/// r_i = -sum_{j > i} A_ij x_j: the two together cost one pass over the matrix, not two.
/// The residual of row i - reach is taken right after row i is swept (its x_j are all known
/// then), while that row is still in cache: the matrix streams from memory once.
pub(super) fn presmooth_and_residual<T: Real>(f: &mut Level<T>) {
    let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
    let (b, x, r) = (&f.b, &mut f.x, &mut f.r);
    assert_sweepable(csr, a, x);
    let lag = csr.reach;
    for i in 0..f.n {
        let (r0, d) = (csr.rows[i] as usize, csr.diag[i] as usize);
        // SAFETY (here and below): `assert_sweepable`.
        let s = unsafe { row_sub(b[i], a, &csr.index[r0..d], &csr.cols[r0..d], x) };
        x[i] = dinv[i].mul(&s);
        if i >= lag {
            r[i - lag] = unsafe { upper_residual(csr, a, i - lag, x) };
        }
    }
    let tail = f.n.saturating_sub(lag);
    for (i, ri) in r.iter_mut().enumerate().skip(tail) {
        *ri = unsafe { upper_residual(csr, a, i, x) };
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

/// -sum_{j > i} A_ij x_j: row i's residual after a forward sweep from zero.
///
/// # Safety
/// As [`row_sub`]'s, for the level's `a` and `x`.
#[inline(always)]
pub(super) unsafe fn upper_residual<T: Real>(
    csr: &Csr,
    a: &[Block<T>],
    i: usize,
    x: &[V4<T>],
) -> V4<T> {
    let (d, r1) = (csr.diag[i] as usize + 1, csr.rows[i + 1] as usize);
    // SAFETY: the caller's.
    unsafe { row_sub(V4::default(), a, &csr.index[d..r1], &csr.cols[d..r1], x) }
}

/// A backward block Gauss-Seidel sweep, x_i = D_i^-1 (b_i - sum_{j != i} A_ij x_j) for i from
/// last to first.
pub(super) fn backward_gauss_seidel<T: Real>(f: &mut Level<T>) {
    let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
    let (b, x) = (&f.b, &mut f.x);
    assert_sweepable(csr, a, x);
    for i in (0..f.n).rev() {
        let (r0, d, r1) = (
            csr.rows[i] as usize,
            csr.diag[i] as usize,
            csr.rows[i + 1] as usize,
        );
        // SAFETY (both): `assert_sweepable`.
        let s = unsafe { row_sub(b[i], a, &csr.index[r0..d], &csr.cols[r0..d], x) };
        let s = unsafe { row_sub(s, a, &csr.index[d + 1..r1], &csr.cols[d + 1..r1], x) };
        x[i] = dinv[i].mul(&s);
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
