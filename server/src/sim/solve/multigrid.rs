//! Geometric multigrid V-cycle as a PCG preconditioner, for grid scenes (the cloth).
//!
//! Levels coarsen the nx x ny grid by two in each direction (keeping both edges), with
//! bilinear prolongation P (scalar weights times I3) and Galerkin coarse operators
//! A_c = P^T A_f P, where A_f = S A S + (I - S) is the filtered fine system, so pins and other
//! constraints are seen by every level. Smoothing is one symmetric block Gauss-Seidel sweep
//! (forward before, fused with the residual; backward after), the bottom level is solved by a dense Cholesky. With a
//! zero initial guess this V-cycle is a fixed symmetric positive definite operator, which CG
//! needs. Structures and the two-stage Galerkin plans (A P, then P^T (A P)) are built once per
//! scene; each step refills values in place: no allocation.

use std::collections::HashMap;

use crate::sim::constraints::Constraints;
use crate::sim::matrix::BlockMatrix;
use crate::sim::{Mat3, Vec3};

/// Where the grid is among the particles: particle `offset + j nx + i` is node (i, j).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub struct GridHint {
    pub nx: usize,
    pub ny: usize,
    pub offset: usize,
}

const NONE: u32 = u32::MAX;
/// Stop coarsening at this many nodes; solve the bottom densely.
const BOTTOM_NODES: usize = 40;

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

/// One level's transfer to the next coarser one, and the plans of its Galerkin product.
struct Transfer {
    /// For each fine node, up to four (coarse node, weight); unused entries have NONE.
    parents: Vec<[(u32, f64); 4]>,
    /// Stage 1, B = A_f P: (fine slot, B slot, weight) for free fine columns...
    ap_plan: Vec<(u32, u32, f64)>,
    /// ... and (fine slot, B slot, weight, fine column j) for constrained ones (A_ij S_j).
    ap_filtered: Vec<(u32, u32, f64, u32)>,
    b: Vec<Mat3>,
    /// The fine row of each B slot (for the left filter of stage 2).
    b_row: Vec<u32>,
    /// Stage 2, A_c = P^T B: (B slot, coarse slot, weight).
    ptap_plan: Vec<(u32, u32, f64)>,
    /// The (I - S) part of constrained fine nodes: (fine node, coarse slot, w_I w_J).
    identity_plan: Vec<(u32, u32, f64)>,
}

struct Level {
    /// The operator on coarse levels (level 0 uses the system matrix itself).
    a: Option<BlockMatrix>,
    n: usize,
    dinv: Vec<Mat3>,
    x: Vec<Vec3>,
    b: Vec<Vec3>,
    r: Vec<Vec3>,
    to_coarse: Option<Transfer>,
}

pub struct Multigrid {
    levels: Vec<Level>,
    /// The bottom level's dense matrix (3m x 3m, row-major), factored in place each setup.
    dense: Vec<f64>,
    dense_n: usize,
    /// Level 0 nodes off the grid (listed particles) get block-Jacobi only.
    grid: GridHint,
}

impl Multigrid {
    /// Builds the hierarchy for the system matrix `a` over a grid. None when the grid is too
    /// small to coarsen.
    pub fn new(a: &BlockMatrix, c: &Constraints, grid: GridHint) -> Option<Self> {
        let n = a.dim();
        if grid.offset + grid.nx * grid.ny > n || grid.nx * grid.ny <= BOTTOM_NODES {
            return None;
        }
        let mut levels = Vec::new();
        let mut fine_a: Option<BlockMatrix> = None;
        let (mut nx, mut ny) = (grid.nx, grid.ny);
        let mut fine_n = n;
        loop {
            let zeros = vec![Vec3::zeros(); fine_n];
            let mut level = Level {
                a: fine_a.take(),
                n: fine_n,
                dinv: vec![Mat3::identity(); fine_n],
                x: zeros.clone(),
                b: zeros.clone(),
                r: zeros,
                to_coarse: None,
            };
            if nx * ny <= BOTTOM_NODES || nx < 3 || ny < 3 {
                levels.push(level);
                break;
            }
            let (cx, cy) = (coarse_positions(nx), coarse_positions(ny));
            let (cnx, cny) = (cx.len(), cy.len());
            // Level 0 maps grid nodes through the offset; off-grid nodes have no parents.
            let offset = if levels.is_empty() { grid.offset } else { 0 };
            let mut parents = vec![[(NONE, 0.0); 4]; fine_n];
            for j in 0..ny {
                let wy = weights_1d(&cy, j);
                for i in 0..nx {
                    let wx = weights_1d(&cx, i);
                    let mut k = 0;
                    for &(ci, a_) in &wx {
                        for &(cj, b_) in &wy {
                            parents[offset + j * nx + i][k] = ((cj * cnx + ci) as u32, a_ * b_);
                            k += 1;
                        }
                    }
                }
            }
            let constrained = levels.is_empty();
            let filter_index = |j: usize| -> u32 {
                if constrained && c.filter_of(j).is_some() {
                    j as u32
                } else {
                    NONE
                }
            };
            // Stage 1 structure: B = A P, rows fine, columns coarse.
            let current = level.a.as_ref().unwrap_or(a);
            let mut b_slots: HashMap<(u32, u32), u32> = HashMap::new();
            let mut b_row = Vec::new();
            let mut ap_plan = Vec::new();
            let mut ap_filtered = Vec::new();
            for i in 0..fine_n {
                let (s, e) = (
                    current.row_start()[i] as usize,
                    current.row_start()[i + 1] as usize,
                );
                for k in s..e {
                    let j = current.cols()[k] as usize;
                    for &(jc, w) in parents[j].iter().filter(|p| p.0 != NONE) {
                        let len = b_slots.len() as u32;
                        let slot = *b_slots.entry((i as u32, jc)).or_insert_with(|| {
                            b_row.push(i as u32);
                            len
                        });
                        match filter_index(j) {
                            NONE => ap_plan.push((k as u32, slot, w)),
                            fj => ap_filtered.push((k as u32, slot, w, fj)),
                        }
                    }
                }
            }
            // Stage 2 structure: A_c = P^T B.
            let mut pairs = Vec::new();
            let mut entries = Vec::new();
            for (&(i, jc), &slot) in &b_slots {
                for &(ic, w) in parents[i as usize].iter().filter(|p| p.0 != NONE) {
                    pairs.push((ic, jc));
                    entries.push((slot, ic, jc, w));
                }
            }
            let mut identity_entries = Vec::new();
            if constrained {
                for (i, _) in c.constrained() {
                    let ps: Vec<(u32, f64)> =
                        parents[i].iter().copied().filter(|p| p.0 != NONE).collect();
                    for &(ic, wi) in &ps {
                        for &(jc, wj) in &ps {
                            pairs.push((ic, jc));
                            identity_entries.push((i as u32, ic, jc, wi * wj));
                        }
                    }
                }
            }
            let coarse_n = cnx * cny;
            let coarse = BlockMatrix::from_couplings(coarse_n, &pairs);
            let slot = |ic: u32, jc: u32| coarse.slot(ic, jc).expect("declared") as u32;
            let mut ptap_plan: Vec<(u32, u32, f64)> = entries
                .iter()
                .map(|&(b, ic, jc, w)| (b, slot(ic, jc), w))
                .collect();
            ptap_plan.sort_unstable_by_key(|e| e.1);
            let identity_plan = identity_entries
                .iter()
                .map(|&(i, ic, jc, w)| (i, slot(ic, jc), w))
                .collect();
            level.to_coarse = Some(Transfer {
                parents,
                ap_plan,
                ap_filtered,
                b: vec![Mat3::zeros(); b_slots.len()],
                b_row,
                ptap_plan,
                identity_plan,
            });
            levels.push(level);
            fine_a = Some(coarse);
            fine_n = coarse_n;
            nx = cnx;
            ny = cny;
        }
        let dense_n = 3 * levels.last().unwrap().n;
        Some(Multigrid {
            levels,
            dense: vec![0.0; dense_n * dense_n],
            dense_n,
            grid,
        })
    }

    pub fn level_count(&self) -> usize {
        self.levels.len()
    }

    /// Per step: Galerkin products down the hierarchy, smoother inverses, bottom factor.
    pub fn setup(&mut self, a: &BlockMatrix, c: &Constraints) {
        for l in 0..self.levels.len() {
            let (fine, rest) = self.levels.split_at_mut(l + 1);
            let level = &mut fine[l];
            let op = level.a.as_ref().unwrap_or(a);
            // Smoother: inverse diagonal blocks of the filtered operator.
            for (i, d) in level.dinv.iter_mut().enumerate() {
                let blk = op.block(op.diag_slot(i));
                let blk = match (l, c.filter_of(i)) {
                    (0, Some(s)) => s * blk * s + (Mat3::identity() - s),
                    _ => *blk,
                };
                *d = blk.try_inverse().unwrap_or_else(Mat3::identity);
            }
            let Some(t) = level.to_coarse.as_mut() else {
                continue;
            };
            let coarse = rest[0].a.as_mut().expect("coarse levels own their matrix");
            t.b.fill(Mat3::zeros());
            for &(k, bs, w) in &t.ap_plan {
                t.b[bs as usize] += op.block(k as usize) * w;
            }
            for &(k, bs, w, j) in &t.ap_filtered {
                t.b[bs as usize] += op.block(k as usize) * c.filter_of(j as usize).unwrap() * w;
            }
            if l == 0 {
                for (bs, &i) in t.b_row.iter().enumerate() {
                    if let Some(s) = c.filter_of(i as usize) {
                        t.b[bs] = s * t.b[bs];
                    }
                }
            }
            coarse.reset_to_mass(&[]);
            for &(bs, cs, w) in &t.ptap_plan {
                *coarse.block_mut(cs as usize) += t.b[bs as usize] * w;
            }
            for &(i, cs, w) in &t.identity_plan {
                let s = c.filter_of(i as usize).unwrap();
                *coarse.block_mut(cs as usize) += (Mat3::identity() - s) * w;
            }
        }
        self.factor_bottom();
    }

    fn factor_bottom(&mut self) {
        let bottom = self.levels.last().unwrap();
        let m = bottom.a.as_ref().expect("the bottom is a coarse level");
        let n = self.dense_n;
        self.dense.fill(0.0);
        for i in 0..m.dim() {
            let (s, e) = (m.row_start()[i] as usize, m.row_start()[i + 1] as usize);
            for k in s..e {
                let j = m.cols()[k] as usize;
                let blk = m.block(k);
                for r in 0..3 {
                    for q in 0..3 {
                        self.dense[(3 * i + r) * n + 3 * j + q] = blk[(r, q)];
                    }
                }
            }
        }
        // In-place Cholesky (lower triangle); a non-positive pivot is clamped so the
        // preconditioner stays defined (CG then reports what it can reach).
        let d = &mut self.dense;
        for j in 0..n {
            let mut s = d[j * n + j];
            for k in 0..j {
                s -= d[j * n + k] * d[j * n + k];
            }
            let pivot = if s > 0.0 { s.sqrt() } else { 1e-300f64.sqrt() };
            d[j * n + j] = pivot;
            for i in j + 1..n {
                let mut s = d[i * n + j];
                for k in 0..j {
                    s -= d[i * n + k] * d[j * n + k];
                }
                d[i * n + j] = s / pivot;
            }
        }
    }

    fn solve_bottom(&mut self) {
        let n = self.dense_n;
        let level = self.levels.last_mut().unwrap();
        let (d, x, b) = (&self.dense, &mut level.x, &level.b);
        let mut y = [0.0f64; 3 * BOTTOM_NODES];
        for i in 0..n {
            let mut s = b[i / 3][i % 3];
            for k in 0..i {
                s -= d[i * n + k] * y[k];
            }
            y[i] = s / d[i * n + i];
        }
        for i in (0..n).rev() {
            let mut s = y[i];
            for k in i + 1..n {
                s -= d[k * n + i] * y[k];
            }
            y[i] = s / d[i * n + i];
        }
        for (i, xi) in x.iter_mut().enumerate() {
            *xi = Vec3::new(y[3 * i], y[3 * i + 1], y[3 * i + 2]);
        }
    }

    /// z = V-cycle(r) on the filtered system.
    pub fn apply(&mut self, a: &BlockMatrix, c: &Constraints, r: &[Vec3], z: &mut [Vec3]) {
        self.levels[0].b.copy_from_slice(r);
        self.cycle(0, a, c);
        z.copy_from_slice(&self.levels[0].x);
        c.filter(z);
    }

    fn cycle(&mut self, l: usize, a: &BlockMatrix, c: &Constraints) {
        if l + 1 == self.levels.len() {
            self.solve_bottom();
            return;
        }
        let filtered = l == 0;
        {
            let level = &mut self.levels[l];
            let op = level.a.as_ref().unwrap_or(a);
            presmooth_and_residual(
                op,
                &level.dinv,
                &level.b,
                &mut level.x,
                &mut level.r,
                c,
                filtered,
            );
        }
        {
            let (fine, coarse) = self.levels.split_at_mut(l + 1);
            let (f, cl) = (&fine[l], &mut coarse[0]);
            let t = f.to_coarse.as_ref().unwrap();
            cl.b.fill(Vec3::zeros());
            for (ri, ps) in f.r.iter().zip(&t.parents) {
                for &(ic, w) in ps.iter().filter(|p| p.0 != NONE) {
                    cl.b[ic as usize] += ri * w;
                }
            }
        }
        self.cycle(l + 1, a, c);
        let (fine, coarse) = self.levels.split_at_mut(l + 1);
        let (f, cl) = (&mut fine[l], &coarse[0]);
        let t = f.to_coarse.as_ref().unwrap();
        for (xi, ps) in f.x.iter_mut().zip(&t.parents) {
            for &(ic, w) in ps.iter().filter(|p| p.0 != NONE) {
                *xi += cl.x[ic as usize] * w;
            }
        }
        if filtered {
            c.filter(&mut f.x);
        }
        let op = f.a.as_ref().unwrap_or(a);
        backward_gauss_seidel(op, &f.dinv, &f.b, &mut f.x, c, filtered);
    }

    pub fn grid(&self) -> GridHint {
        self.grid
    }
}

/// A forward block Gauss-Seidel sweep from x = 0, and the residual r = S (b - A x) after it.
///
/// From a zero guess the sweep only needs the lower triangle (x_j = 0 for j > i when row i is
/// updated), and then D x_i = s_i (the row's right-hand side), so the residual is just
/// r_i = -S_i sum_{j > i} A_ij x_j: the two together cost one pass over the matrix, not two.
fn presmooth_and_residual(
    a: &BlockMatrix,
    dinv: &[Mat3],
    b: &[Vec3],
    x: &mut [Vec3],
    r: &mut [Vec3],
    c: &Constraints,
    filtered: bool,
) {
    let (rows, cols, blocks) = (a.row_start(), a.cols(), a.blocks());
    for i in 0..a.dim() {
        let mut s = b[i];
        let (start, diag) = (rows[i] as usize, a.diag_slot(i));
        for k in start..diag {
            s -= blocks[k] * x[cols[k] as usize];
        }
        x[i] = relax(dinv, c, filtered, i, s);
    }
    for i in 0..a.dim() {
        let mut ri = Vec3::zeros();
        for k in a.diag_slot(i) + 1..rows[i + 1] as usize {
            ri -= blocks[k] * x[cols[k] as usize];
        }
        r[i] = ri;
    }
    if filtered {
        c.filter(r);
    }
}

/// A backward block Gauss-Seidel sweep, x_i = D_i^-1 (b_i - sum_{j != i} A_ij x_j) for i from
/// last to first; on the filtered level each update is filtered (x stays in the subspace, so
/// A x = A S x there).
fn backward_gauss_seidel(
    a: &BlockMatrix,
    dinv: &[Mat3],
    b: &[Vec3],
    x: &mut [Vec3],
    c: &Constraints,
    filtered: bool,
) {
    let (rows, cols, blocks) = (a.row_start(), a.cols(), a.blocks());
    for i in (0..a.dim()).rev() {
        // b_i - sum over the whole row, with the diagonal term added back: one plain loop.
        let mut s = b[i] + a.block(a.diag_slot(i)) * x[i];
        for k in rows[i] as usize..rows[i + 1] as usize {
            s -= blocks[k] * x[cols[k] as usize];
        }
        x[i] = relax(dinv, c, filtered, i, s);
    }
}

/// The Gauss-Seidel update of row i, x_i = D_i^-1 s, filtered on the fine level.
fn relax(dinv: &[Mat3], c: &Constraints, filtered: bool, i: usize, s: Vec3) -> Vec3 {
    let xi = dinv[i] * s;
    match (filtered, c.filter_of(i)) {
        (true, Some(f)) => f * xi,
        _ => xi,
    }
}
