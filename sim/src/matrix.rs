//! The symmetric block-sparse system matrix: 3x3 blocks in CSR, both triangles stored.
//!
//! The structure is built once per scene from the couplings the effects declare; each step
//! only the values are refilled in place, through slots the effects looked up at bind time.

use super::state::{try_filled, try_with_capacity};
use super::{Mat3, Vec3};

#[derive(Clone, Debug)]
pub struct BlockMatrix {
    n: usize,
    row_start: Vec<u32>,
    cols: Vec<u32>,
    blocks: Vec<Mat3>,
    diag: Vec<u32>,
}

/// Where the four blocks of a coupled pair (i, j) live.
#[derive(Clone, Copy, Debug, Default)]
pub struct PairSlots {
    pub ii: u32,
    pub jj: u32,
    pub ij: u32,
    pub ji: u32,
}

impl BlockMatrix {
    /// The structure for `n` particles: every diagonal block, plus (i, j) and (j, i) for each
    /// coupled pair. Pairs may repeat and come in any order. Panics if the memory cannot be
    /// had; [`BlockMatrix::try_from_couplings`] reports it instead.
    pub fn from_couplings(n: usize, pairs: &[(u32, u32)]) -> Self {
        Self::try_from_couplings(n, pairs).unwrap_or_else(|e| panic!("{e}"))
    }

    /// [`BlockMatrix::from_couplings`], allocated fallibly: an error names the matrix size
    /// and the bytes asked for (also when the blocks do not fit the u32 indices).
    pub fn try_from_couplings(n: usize, pairs: &[(u32, u32)]) -> Result<Self, String> {
        let most = pairs
            .len()
            .checked_mul(2)
            .and_then(|p| p.checked_add(n))
            .filter(|&m| u32::try_from(m).is_ok() && u32::try_from(n).is_ok())
            .ok_or_else(|| {
                format!(
                    "the matrix of {n} particles and {} couplings has more blocks than its \
                     32-bit indices count",
                    pairs.len()
                )
            })?;
        let what = |part: &str| format!("the system matrix's {part} ({n} particles)");
        let mut entries: Vec<(u32, u32)> = try_with_capacity(most, &what("build entries"))?;
        entries.extend((0..n as u32).map(|i| (i, i)));
        for &(i, j) in pairs {
            if i != j {
                entries.push((i, j));
                entries.push((j, i));
            }
        }
        entries.sort_unstable();
        entries.dedup();
        let mut row_start = try_filled(n + 1, 0u32, &what("rows"))?;
        for &(i, _) in &entries {
            row_start[i as usize + 1] += 1;
        }
        for i in 0..n {
            row_start[i + 1] += row_start[i];
        }
        let mut cols: Vec<u32> = try_with_capacity(entries.len(), &what("columns"))?;
        cols.extend(entries.iter().map(|&(_, j)| j));
        let blocks = try_filled(entries.len(), Mat3::zeros(), &what("blocks"))?;
        drop(entries);
        let mut m = BlockMatrix {
            n,
            row_start,
            cols,
            blocks,
            diag: Vec::new(),
        };
        let mut diag = try_with_capacity(n, &what("diagonal"))?;
        diag.extend((0..n as u32).map(|i| m.slot(i, i).expect("diagonal present") as u32));
        m.diag = diag;
        Ok(m)
    }

    pub fn dim(&self) -> usize {
        self.n
    }

    pub fn block_count(&self) -> usize {
        self.blocks.len()
    }

    pub fn row_start(&self) -> &[u32] {
        &self.row_start
    }

    pub fn cols(&self) -> &[u32] {
        &self.cols
    }

    pub fn blocks(&self) -> &[Mat3] {
        &self.blocks
    }

    /// The slot of block (i, j), if the structure has it.
    pub fn slot(&self, i: u32, j: u32) -> Option<usize> {
        let (a, b) = (
            self.row_start[i as usize] as usize,
            self.row_start[i as usize + 1] as usize,
        );
        self.cols[a..b].binary_search(&j).ok().map(|k| a + k)
    }

    pub fn diag_slot(&self, i: usize) -> usize {
        self.diag[i] as usize
    }

    pub fn pair_slots(&self, i: u32, j: u32) -> PairSlots {
        let get = |a, b| self.slot(a, b).expect("coupling declared before bind") as u32;
        PairSlots {
            ii: get(i, i),
            jj: get(j, j),
            ij: get(i, j),
            ji: get(j, i),
        }
    }

    pub fn block(&self, slot: usize) -> &Mat3 {
        &self.blocks[slot]
    }

    pub fn block_mut(&mut self, slot: usize) -> &mut Mat3 {
        &mut self.blocks[slot]
    }

    /// Sets the diagonal to the mass matrix and every other block to zero.
    pub fn reset_to_mass(&mut self, mass: &[f64]) {
        self.blocks.fill(Mat3::zeros());
        for (i, &m) in mass.iter().enumerate() {
            self.blocks[self.diag[i] as usize] = Mat3::from_diagonal_element(m);
        }
    }

    /// y = A x.
    pub fn mul(&self, x: &[Vec3], y: &mut [Vec3]) {
        self.mul_rows(0, x, y);
    }

    /// Rows first.. of A x into y (as many rows as y holds).
    pub fn mul_rows(&self, first: usize, x: &[Vec3], y: &mut [Vec3]) {
        for (i, yi) in (first..).zip(y.iter_mut()) {
            let (a, b) = (self.row_start[i] as usize, self.row_start[i + 1] as usize);
            let mut acc = Vec3::zeros();
            // Zipped slices: only the gather from x is bounds-checked.
            for (blk, &j) in self.blocks[a..b].iter().zip(&self.cols[a..b]) {
                acc += blk * x[j as usize];
            }
            *yi = acc;
        }
    }

    /// || |A| |x| ||: the size of the terms a product A x sums, elementwise. eps times this
    /// is the rounding error of computing A x (and so of a residual b - A x).
    pub fn abs_mul_norm(&self, x: &[Vec3]) -> f64 {
        let mut sum = 0.0;
        for i in 0..self.n {
            let (a, b) = (self.row_start[i] as usize, self.row_start[i + 1] as usize);
            let mut acc = Vec3::zeros();
            for k in a..b {
                acc += self.blocks[k].abs() * x[self.cols[k] as usize].abs();
            }
            sum += acc.norm_squared();
        }
        sum.sqrt()
    }

    /// Bytes one `mul` reads from the matrix and the vectors, for bandwidth figures.
    pub fn mul_bytes(&self) -> usize {
        let nb = self.blocks.len();
        nb * (std::mem::size_of::<Mat3>() + 4 + std::mem::size_of::<Vec3>())
            + self.n * (4 + 2 * std::mem::size_of::<Vec3>())
    }
}
