//! Direct solve through faer's sparse Cholesky (LL^T) of the filtered system.
//!
//! The constraint filter is honoured by factoring S A S + (I - S) against S b: SPD whenever A
//! is, and its solution has no component in the constrained directions. The scalar CSC
//! pattern (lower triangle) and the fill-reducing symbolic analysis are built once per scene;
//! each step refills the values in place through a precomputed block -> value map and refactors.

use super::SolveStats;
use crate::clock::Clock;
use crate::constraints::Constraints;
use crate::matrix::BlockMatrix;
use crate::sizes::check_allocation;
use crate::state::{try_filled, try_zeros};
use crate::{Mat3, Vec3};
use faer::dyn_stack::{MemBuffer, MemStack, StackReq};
use faer::linalg::cholesky::llt::factor::LltRegularization;
use faer::sparse::linalg::cholesky::{
    factorize_symbolic_cholesky, CholeskySymbolicParams, LltRef, SymbolicCholesky,
    SymmetricOrdering,
};
use faer::sparse::{SparseColMatRef, SymbolicSparseColMat};
use faer::{Conj, MatMut, Par, Side};

pub struct Cholesky {
    /// A solve whose relative residual exceeds this is reported as not converged.
    pub tolerance: f64,
    pattern: SymbolicSparseColMat<usize>,
    values: Vec<f64>,
    /// For block slot k, entry 3a+b: index of scalar (3i+a, 3j+b) in `values`, or NONE.
    map: Vec<u32>,
    symbolic: SymbolicCholesky<usize>,
    l_values: Vec<f64>,
    scratch: MemBuffer,
    rhs: Vec<f64>,
    residual_scratch: Vec<Vec3>,
    /// `l_values` holds the factor of the last setup (a solve may reuse it).
    factored: bool,
    /// Numeric factorisations so far.
    pub setups: u64,
    /// The stopwatch of a factorisation's seconds (clock.rs).
    pub clock: Clock,
}

const NONE: u32 = u32::MAX;

impl Cholesky {
    /// The pattern and symbolic analysis of `a`'s filtered system. Every buffer is allocated
    /// fallibly, and the factor's size, known after the symbolic analysis, is checked against
    /// the memory available before it is allocated: an error names the bytes asked for.
    pub fn new(a: &BlockMatrix, tolerance: f64) -> Result<Self, String> {
        let n = 3 * a.dim();
        let what = |part: &str| format!("the Cholesky's {part} ({} particles)", a.dim());
        // Lower-triangle scalar entries, by column.
        let mut col_count = try_filled(n + 1, 0usize, &what("pattern"))?;
        let each_entry = |f: &mut dyn FnMut(usize, usize, usize, usize)| {
            for i in 0..a.dim() {
                let (s, e) = (a.row_start()[i] as usize, a.row_start()[i + 1] as usize);
                for k in s..e {
                    let j = a.cols()[k] as usize;
                    for ra in 0..3 {
                        for cb in 0..3 {
                            let (row, col) = (3 * i + ra, 3 * j + cb);
                            if row >= col {
                                f(k, 3 * ra + cb, row, col);
                            }
                        }
                    }
                }
            }
        };
        each_entry(&mut |_, _, _, col| col_count[col + 1] += 1);
        for c in 0..n {
            col_count[c + 1] += col_count[c];
        }
        let col_ptr = col_count;
        let nnz = col_ptr[n];
        let mut fill = try_filled(n + 1, 0usize, &what("pattern"))?;
        fill.copy_from_slice(&col_ptr);
        let mut row_idx = try_filled(nnz, 0usize, &what("pattern"))?;
        let mut map = try_filled(9 * a.block_count(), NONE, &what("value map"))?;
        // Rows come in increasing order per column because block rows are visited in order.
        each_entry(&mut |k, e, row, col| {
            let at = fill[col];
            fill[col] += 1;
            row_idx[at] = row;
            map[9 * k + e] = at as u32;
        });
        let pattern = SymbolicSparseColMat::new_checked(n, n, col_ptr, None, row_idx);
        let symbolic = factorize_symbolic_cholesky(
            pattern.as_ref(),
            Side::Lower,
            SymmetricOrdering::Amd,
            CholeskySymbolicParams::default(),
        )
        .map_err(|e| format!("symbolic Cholesky failed: {e:?}"))?;
        let req = StackReq::any_of(&[
            symbolic.factorize_numeric_llt_scratch::<f64>(Par::Seq, Default::default()),
            symbolic.solve_in_place_scratch::<f64>(1, Par::Seq),
        ]);
        // The factor and the scratch, whose size only the symbolic analysis tells: checked
        // against the memory available (overcommit would let a try_reserve of them succeed).
        let factor_bytes = (symbolic.len_val() as u64)
            .saturating_mul(8)
            .saturating_add(req.size_bytes() as u64);
        check_allocation(
            factor_bytes,
            &format!(
                "the Cholesky factor of {} particles ({} nonzeros)",
                a.dim(),
                symbolic.len_val()
            ),
        )?;
        let scratch = MemBuffer::try_new(req).map_err(|_| {
            format!(
                "out of memory: {} needs {} bytes",
                what("scratch"),
                req.size_bytes()
            )
        })?;
        Ok(Cholesky {
            tolerance,
            l_values: try_filled(symbolic.len_val(), 0.0, &what("factor"))?,
            values: try_filled(nnz, 0.0, &what("values"))?,
            map,
            symbolic,
            pattern,
            scratch,
            rhs: try_filled(n, 0.0, &what("right-hand side"))?,
            residual_scratch: try_zeros(a.dim(), &what("residual"))?,
            factored: false,
            setups: 0,
            clock: Clock::ON,
        })
    }

    /// Nonzeros of the factor L.
    pub fn factor_nnz(&self) -> usize {
        self.symbolic.len_val()
    }

    fn fill_values(&mut self, a: &BlockMatrix, c: &Constraints) {
        for i in 0..a.dim() {
            let si = c.filter_of(i);
            let (s, e) = (a.row_start()[i] as usize, a.row_start()[i + 1] as usize);
            for k in s..e {
                let j = a.cols()[k] as usize;
                let sj = c.filter_of(j);
                let mut blk = a.block(k);
                if si.is_some() || sj.is_some() {
                    let id = Mat3::identity();
                    blk = si.unwrap_or(&id) * blk * sj.unwrap_or(&id);
                    if i == j {
                        blk += id - si.unwrap_or(&id);
                    }
                }
                for ra in 0..3 {
                    for cb in 0..3 {
                        let at = self.map[9 * k + 3 * ra + cb];
                        if at != NONE {
                            self.values[at as usize] = blk[(ra, cb)];
                        }
                    }
                }
            }
        }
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

    /// [`Cholesky::solve`], factoring `a` first when `setup` is set, else solving with the
    /// factor of the previous solve (the caller promises `a` has not changed since: a
    /// Rosenbrock method's stages share one matrix).
    pub fn solve_with(
        &mut self,
        a: &BlockMatrix,
        b: &[Vec3],
        c: &Constraints,
        x: &mut [Vec3],
        setup: bool,
    ) -> SolveStats {
        // The clock only around a factorisation (a solve that reuses one reads none).
        let refactor = setup || !self.factored;
        let t = if refactor { self.clock } else { Clock::OFF }.mark();
        let factor = if refactor {
            self.factored = false;
            self.setups += 1;
            self.fill_values(a, c);
            let stack = MemStack::new(&mut self.scratch);
            let mat = SparseColMatRef::new(self.pattern.as_ref(), &self.values);
            self.symbolic
                .factorize_numeric_llt(
                    &mut self.l_values,
                    mat,
                    Side::Lower,
                    LltRegularization::default(),
                    Par::Seq,
                    stack,
                    Default::default(),
                )
                .map(|_| ())
        } else {
            Ok(())
        };
        let llt = match factor {
            Ok(()) => {
                self.factored = true;
                LltRef::new(&self.symbolic, &self.l_values)
            }
            Err(_) => {
                return SolveStats {
                    iterations: 0,
                    residual: f64::INFINITY,
                    converged: false,
                    at_rounding_floor: false,
                    setup_seconds: t.elapsed(),
                    negative_curvature: false,
                }
            }
        };
        let setup_seconds = t.elapsed();
        for (i, bi) in b.iter().enumerate() {
            let v = c.filter_of(i).map_or(*bi, |s| s * bi);
            self.rhs[3 * i..3 * i + 3].copy_from_slice(v.as_slice());
        }
        let n = self.rhs.len();
        let stack = MemStack::new(&mut self.scratch);
        llt.solve_in_place_with_conj(
            Conj::No,
            MatMut::from_column_major_slice_mut(&mut self.rhs, n, 1),
            Par::Seq,
            stack,
        );
        for (i, xi) in x.iter_mut().enumerate() {
            *xi = Vec3::new(self.rhs[3 * i], self.rhs[3 * i + 1], self.rhs[3 * i + 2]);
        }
        c.filter(x);
        let residual = super::relative_residual(a, b, c, x, &mut self.residual_scratch);
        let b_norm = c.filtered_norm(b);
        let floor = if residual > self.tolerance {
            super::pcg::exact_rounding_floor(a, x, b_norm)
        } else {
            0.0
        };
        SolveStats {
            iterations: 1,
            residual,
            converged: residual <= self.tolerance,
            at_rounding_floor: residual > self.tolerance && residual * b_norm <= floor,
            setup_seconds,
            negative_curvature: false,
        }
    }
}
