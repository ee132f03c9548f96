//! The system matrix: 3x3 blocks in CSR, both triangles indexed, each coupled pair's block
//! stored once, every block as its six symmetric values.
//!
//! Every effect writes a pair (i, j) as the pattern (+B at ii and jj, -B at ij and ji) (see
//! `Linearization::pair` in effects/mod.rs), so A_ij = A_ji = -B_ij, where B_ij sums what the
//! effects coupling i and j wrote. The matrix keeps n diagonal blocks and one block B per
//! pair: a spring's assembly writes three blocks, not four (and sets its pair's block, which
//! it claimed, so the fill before the assembly skips it: [`BlockMatrix::claim_pair`]), and
//! the product A x streams each pair's block once from
//! memory (on a grid, its second row reads it again from cache: a row's pairs reach a few
//! grid rows ahead). Every block is exactly symmetric, so each is kept as six values
//! ([`Sym3`], 48 bytes, not 72). The CSR keeps both triangles' column indices, and per slot
//! the index of its block, so the product still visits each row's blocks in column order
//! and its sums are the same as with four full blocks, bit for bit: acc - B x is
//! acc + (-B) x exactly, and [`Sym3::mul`] sums a row as the full block's product does.
//!
//! The structure is built once per scene from the couplings the effects declare; each step
//! only the values are refilled in place, through indices the effects looked up at bind time.

use super::state::{try_filled, try_with_capacity};
use super::{Mat3, Vec3};

#[derive(Clone, Debug)]
pub struct BlockMatrix {
    n: usize,
    row_start: Vec<u32>,
    cols: Vec<u32>,
    /// Per slot: the index of its block in `blocks` (the row i for the diagonal slot of row
    /// i, n + the pair's number for the others; the two slots of a pair share it).
    index: Vec<u32>,
    /// The n diagonal blocks, then B of each coupled pair (A_ij = A_ji = -B).
    blocks: Vec<Sym3>,
    /// The slot of each row's diagonal block.
    diag: Vec<u32>,
    /// Per pair, whether an effect writes it first in every assembly ([`BlockMatrix::claim_pair`]):
    /// such a block is set, not added to, by that writer, and the fill before an assembly
    /// skips it.
    claimed: Vec<bool>,
    /// How many pairs are not claimed (the fill zeroes those).
    unclaimed: usize,
}

/// Where a coupled pair (i, j) writes: its two diagonal blocks and its pair block B (A_ij =
/// A_ji = -B), as indices into the matrix's stored blocks; `first` when this writer claimed
/// the pair block ([`BlockMatrix::claim_pair`]) and so sets it rather than adding to it.
#[derive(Clone, Copy, Debug, Default)]
pub struct PairSlots {
    pub ii: u32,
    pub jj: u32,
    pub pair: u32,
    pub first: bool,
}

/// A symmetric 3x3 block in six values, 48 bytes where a [`Mat3`] takes 72: the diagonal
/// (A00, A11, A22) and the off-diagonal (A01, A12, A20). Every block the effects write is
/// exactly symmetric (a spring's is built from the six products u_r u_c, the others are
/// multiples of I, of u u^T or of I - u u^T, whose mirrored entries are the same products),
/// so the matrix keeps only these six; [`Sym3::of`] checks the symmetry in debug builds.
///
/// The product sums each row left to right, (A_r0 x0 + A_r1 x1) + A_r2 x2, as nalgebra's
/// 3x3 product does: the same bits as the full block's product.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Sym3 {
    pub d: [f64; 3],
    pub o: [f64; 3],
}

impl Sym3 {
    pub const ZERO: Sym3 = Sym3 {
        d: [0.0; 3],
        o: [0.0; 3],
    };

    /// m I.
    pub fn diagonal(m: f64) -> Self {
        Sym3 {
            d: [m; 3],
            o: [0.0; 3],
        }
    }

    /// The symmetric block (xx, yy, zz; xy, yz, zx).
    #[inline(always)]
    pub fn new(xx: f64, yy: f64, zz: f64, xy: f64, yz: f64, zx: f64) -> Self {
        Sym3 {
            d: [xx, yy, zz],
            o: [xy, yz, zx],
        }
    }

    /// The upper triangle of `m`, which must be symmetric (checked in debug builds; a NaN
    /// mirrors a NaN: a system f64 cannot hold, h = 1e300, is the guards' to refuse, not a
    /// broken effect's block).
    #[inline(always)]
    pub fn of(m: &Mat3) -> Self {
        let mirrored = |a: f64, b: f64| a == b || (a.is_nan() && b.is_nan());
        debug_assert!(
            mirrored(m[(0, 1)], m[(1, 0)])
                && mirrored(m[(1, 2)], m[(2, 1)])
                && mirrored(m[(2, 0)], m[(0, 2)]),
            "an unsymmetric block for the system matrix: {m}"
        );
        Sym3::new(
            m[(0, 0)],
            m[(1, 1)],
            m[(2, 2)],
            m[(0, 1)],
            m[(1, 2)],
            m[(2, 0)],
        )
    }

    /// The full block.
    pub fn get(&self) -> Mat3 {
        let ([a, d, f], [b, e, c]) = (self.d, self.o);
        #[rustfmt::skip]
        let m = Mat3::new(
            a, b, c,
            b, d, e,
            c, e, f,
        );
        m
    }

    /// self x, each row summed left to right.
    #[inline(always)]
    pub fn mul(&self, x: &Vec3) -> Vec3 {
        let ([a, d, f], [b, e, c]) = (self.d, self.o);
        Vec3::new(
            a * x.x + b * x.y + c * x.z,
            b * x.x + d * x.y + e * x.z,
            c * x.x + e * x.y + f * x.z,
        )
    }
}

impl std::ops::AddAssign<&Sym3> for Sym3 {
    #[inline(always)]
    fn add_assign(&mut self, b: &Sym3) {
        for k in 0..3 {
            self.d[k] += b.d[k];
            self.o[k] += b.o[k];
        }
    }
}

impl std::ops::AddAssign<Sym3> for Sym3 {
    #[inline(always)]
    fn add_assign(&mut self, b: Sym3) {
        *self += &b;
    }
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
        drop(entries);
        let slots = cols.len();
        let mut m = BlockMatrix {
            n,
            row_start,
            cols,
            index: try_filled(slots, 0u32, &what("block indices"))?,
            blocks: Vec::new(),
            diag: Vec::new(),
            claimed: Vec::new(),
            unclaimed: 0,
        };
        let mut diag = try_with_capacity(n, &what("diagonal"))?;
        diag.extend((0..n as u32).map(|i| m.slot(i, i).expect("diagonal present") as u32));
        m.diag = diag;
        // The pairs in the order of their upper slots (row by row); a lower slot (i, j), j < i,
        // takes the index of its mirror (j, i), numbered when row j was.
        let mut stored = n as u32;
        for i in 0..n {
            for k in m.row(i) {
                let j = m.cols[k] as usize;
                m.index[k] = match j.cmp(&i) {
                    std::cmp::Ordering::Equal => i as u32,
                    std::cmp::Ordering::Greater => {
                        stored += 1;
                        stored - 1
                    }
                    std::cmp::Ordering::Less => {
                        let mirror = m.slot(j as u32, i as u32).expect("both triangles");
                        m.index[mirror]
                    }
                };
            }
        }
        m.blocks = try_filled(stored as usize, Sym3::ZERO, &what("blocks"))?;
        m.unclaimed = stored as usize - n;
        m.claimed = try_filled(m.unclaimed, false, &what("pair claims"))?;
        Ok(m)
    }

    pub fn dim(&self) -> usize {
        self.n
    }

    /// The 3x3 blocks of A, both triangles: its slots (fewer are stored, see the header).
    pub fn block_count(&self) -> usize {
        self.cols.len()
    }

    /// Per slot, the index of its stored block: the row for a diagonal slot, n + the pair's
    /// number for the others (a pair's two slots share it).
    pub fn block_index(&self) -> &[u32] {
        &self.index
    }

    /// The stored blocks, numbered as [`BlockMatrix::block_index`] numbers them (a pair's
    /// block is -A_ij).
    pub fn stored_blocks(&self) -> &[Sym3] {
        &self.blocks
    }

    /// The stored blocks as a raw pointer and their count, for two threads that each write
    /// their own blocks of one assembly (the springs' `linearize_two`).
    pub(crate) fn stored_blocks_ptr(&mut self) -> (*mut Sym3, usize) {
        (self.blocks.as_mut_ptr(), self.blocks.len())
    }

    /// The blocks kept: n diagonal ones and one per coupled pair.
    pub fn stored_block_count(&self) -> usize {
        self.blocks.len()
    }

    pub fn row_start(&self) -> &[u32] {
        &self.row_start
    }

    pub fn cols(&self) -> &[u32] {
        &self.cols
    }

    fn row(&self, i: usize) -> std::ops::Range<usize> {
        self.row_start[i] as usize..self.row_start[i + 1] as usize
    }

    /// The slot of block (i, j), if the structure has it.
    pub fn slot(&self, i: u32, j: u32) -> Option<usize> {
        let r = self.row(i as usize);
        let a = r.start;
        self.cols[r].binary_search(&j).ok().map(|k| a + k)
    }

    pub fn diag_slot(&self, i: usize) -> usize {
        self.diag[i] as usize
    }

    /// Where the pair (i, j), i != j, writes. Panics if the structure has no such coupling.
    pub fn pair_slots(&self, i: u32, j: u32) -> PairSlots {
        let k = self.slot(i, j).expect("coupling declared before bind");
        assert!(i != j, "a pair couples two particles");
        PairSlots {
            ii: i,
            jj: j,
            pair: self.index[k],
            first: false,
        }
    }

    /// [`BlockMatrix::pair_slots`] for an effect that will write the pair in every assembly
    /// (every one that is not products-only): the first to claim a pair gets `first`, sets
    /// its block, and spares the fill before the assembly from zeroing it; later claimants
    /// add. The effects claim at bind time in the order they are assembled in
    /// ([`crate::effects::EffectSet::bind`], which first releases every claim).
    pub fn claim_pair(&mut self, i: u32, j: u32) -> PairSlots {
        let mut slots = self.pair_slots(i, j);
        let claim = &mut self.claimed[slots.pair as usize - self.n];
        if !*claim {
            *claim = true;
            self.unclaimed -= 1;
            slots.first = true;
        }
        slots
    }

    /// Forgets every claim: the fill zeroes every pair block again.
    pub fn release_claims(&mut self) {
        self.claimed.fill(false);
        self.unclaimed = self.claimed.len();
    }

    /// Block (i, j) of A at slot `slot`: the diagonal block, or -B of the slot's pair.
    #[inline]
    pub fn block(&self, slot: usize) -> Mat3 {
        match self.stored_block(slot) {
            (b, false) => b.get(),
            (b, true) => -b.get(),
        }
    }

    /// The block stored for slot `slot`, and whether A's block there is its negation (a
    /// pair's slot) rather than itself (a diagonal slot).
    #[inline]
    pub fn stored_block(&self, slot: usize) -> (&Sym3, bool) {
        let b = self.index[slot] as usize;
        (&self.blocks[b], b >= self.n)
    }

    /// Diagonal block i.
    #[inline]
    pub fn diag_block(&self, i: usize) -> Mat3 {
        self.blocks[i].get()
    }

    /// Diagonal block i, to write.
    #[inline]
    pub fn diag_mut(&mut self, i: usize) -> &mut Sym3 {
        &mut self.blocks[i]
    }

    /// Adds b to a pair's three blocks: A_ii and A_jj gain b, A_ij and A_ji lose it.
    #[inline(always)]
    pub fn add_pair(&mut self, slots: &PairSlots, b: &Sym3) {
        self.blocks[slots.ii as usize] += b;
        self.blocks[slots.jj as usize] += b;
        if slots.first {
            self.blocks[slots.pair as usize] = *b;
        } else {
            self.blocks[slots.pair as usize] += b;
        }
    }

    /// Sets A_ij = A_ji = -b, for a coupled pair i != j (tests, hand-built systems).
    pub fn set_pair(&mut self, i: u32, j: u32, b: &Sym3) {
        let p = self.pair_slots(i, j).pair as usize;
        self.blocks[p] = *b;
    }

    /// Sets the diagonal to the mass matrix and every pair block nobody claimed to zero (a
    /// claimed one is set by its first writer: [`BlockMatrix::claim_pair`]).
    pub fn reset_to_mass(&mut self, mass: &[f64]) {
        let (diag, pairs) = self.blocks.split_at_mut(self.n);
        for (d, &m) in diag.iter_mut().zip(mass) {
            *d = Sym3::diagonal(m);
        }
        if self.unclaimed == pairs.len() {
            pairs.fill(Sym3::ZERO);
        } else if self.unclaimed > 0 {
            for (b, _) in pairs.iter_mut().zip(&self.claimed).filter(|(_, &c)| !c) {
                *b = Sym3::ZERO;
            }
        }
    }

    /// y = A x.
    pub fn mul(&self, x: &[Vec3], y: &mut [Vec3]) {
        self.mul_rows(0, x, y);
    }

    /// Rows first.. of A x into y (as many rows as y holds). Each row in column order: the
    /// pairs left of the diagonal, the diagonal, the pairs right of it.
    pub fn mul_rows(&self, first: usize, x: &[Vec3], y: &mut [Vec3]) {
        assert!(
            x.len() == self.n && first + y.len() <= self.n,
            "mul_rows: rows {first}..{} of a {}-row matrix times {} values",
            first + y.len(),
            self.n,
            x.len()
        );
        let (blocks, x) = (self.blocks.as_slice(), x);
        // Row i's pairs in a..b (the diagonal slot d in between left out) as -B x_j.
        // SAFETY (both gathers): every index is < blocks.len() and every column < n = x.len()
        // (the constructor made them so and nothing changes them).
        let pairs = |acc: &mut Vec3, index: &[u32], cols: &[u32]| {
            for (&p, &j) in index.iter().zip(cols) {
                unsafe {
                    *acc -= blocks
                        .get_unchecked(p as usize)
                        .mul(x.get_unchecked(j as usize));
                }
            }
        };
        for (i, yi) in (first..).zip(y.iter_mut()) {
            let (a, d, b) = (
                self.row_start[i] as usize,
                self.diag[i] as usize,
                self.row_start[i + 1] as usize,
            );
            let mut acc = Vec3::zeros();
            pairs(&mut acc, &self.index[a..d], &self.cols[a..d]);
            acc += blocks[i].mul(&x[i]);
            pairs(&mut acc, &self.index[d + 1..b], &self.cols[d + 1..b]);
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
                acc += self.block(k).abs() * x[self.cols[k] as usize].abs();
            }
            sum += acc.norm_squared();
        }
        sum.sqrt()
    }

    /// Bytes one `mul` reads from the matrix and the vectors, for bandwidth figures: per
    /// slot its column, its block index and the gathered x_j; each stored block once (a
    /// pair's second row reads it from cache); per row its start, x_i and y_i.
    pub fn mul_bytes(&self) -> usize {
        let (slots, stored) = (self.cols.len(), self.blocks.len());
        slots * (4 + 4 + std::mem::size_of::<Vec3>())
            + stored * std::mem::size_of::<Sym3>()
            + self.n * (4 + 2 * std::mem::size_of::<Vec3>())
    }
}

#[cfg(test)]
impl BlockMatrix {
    /// A chain of `n` particles for the solvers' unit tests: particle i's diagonal block
    /// `diag(i)` I, each neighbour pair's block -I.
    pub(crate) fn test_chain(n: usize, diag: impl Fn(usize) -> f64) -> BlockMatrix {
        let pairs: Vec<(u32, u32)> = (0..n as u32 - 1).map(|i| (i, i + 1)).collect();
        let mut a = BlockMatrix::from_couplings(n, &pairs);
        for i in 0..n {
            *a.diag_mut(i) = Sym3::diagonal(diag(i));
        }
        for &(i, j) in &pairs {
            a.set_pair(i, j, &Sym3::diagonal(1.0));
        }
        a
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    /// A symmetric 3x3 block whose six values are distinct and depend on `seed`.
    fn block(seed: f64) -> Sym3 {
        Sym3::new(
            seed,
            seed + 0.5,
            seed - 0.25,
            0.125 * seed + 1.0,
            -0.375,
            0.75 * seed,
        )
    }

    #[test]
    fn a_symmetric_block_is_its_matrix_and_multiplies_like_it_bit_for_bit() {
        #[rustfmt::skip]
        let m = Mat3::new(
            4.0, -1.5, 0.1,
            -1.5, 3.0, 2.0 / 3.0,
            0.1, 2.0 / 3.0, 5.5,
        );
        let s = Sym3::of(&m);
        assert_eq!(s.get(), m);
        for x in [Vec3::new(0.3, -1.0 / 7.0, 1e5), Vec3::new(-2.5, 1e-9, 3.0)] {
            assert_eq!(s.mul(&x), m * x, "{x}");
        }
        let mut t = Sym3::diagonal(2.0);
        t += &s;
        assert_eq!(t.get(), m + Mat3::identity() * 2.0);
    }

    #[test]
    fn a_pair_is_stored_once_and_read_as_minus_its_block_from_both_triangles() {
        // Repeated, reversed couplings: three distinct pairs.
        let pairs = [(0, 2), (2, 0), (1, 2), (0, 2), (3, 1)];
        let mut m = BlockMatrix::from_couplings(4, &pairs);
        assert_eq!(m.block_count(), 4 + 2 * 3);
        assert_eq!(m.stored_block_count(), 4 + 3);
        for &(i, j) in &pairs {
            assert_eq!(
                m.pair_slots(i, j).pair,
                m.pair_slots(j, i).pair,
                "({i}, {j})"
            );
        }
        m.reset_to_mass(&[1.0, 2.0, 3.0, 4.0]);
        for (k, &(i, j)) in [(0u32, 2u32), (1, 2), (1, 3)].iter().enumerate() {
            let slots = m.pair_slots(i, j);
            m.add_pair(&slots, &block(k as f64 + 1.0));
        }
        // The dense matrix the pattern (+B at ii and jj, -B at ij and ji) makes.
        let mut dense = [[Mat3::zeros(); 4]; 4];
        for (i, d) in [1.0, 2.0, 3.0, 4.0].into_iter().enumerate() {
            dense[i][i] = Mat3::from_diagonal_element(d);
        }
        for (k, &(i, j)) in [(0usize, 2usize), (1, 2), (1, 3)].iter().enumerate() {
            let b = block(k as f64 + 1.0).get();
            dense[i][i] += b;
            dense[j][j] += b;
            dense[i][j] -= b;
            dense[j][i] -= b;
        }
        for (i, row) in dense.iter().enumerate() {
            for (j, want) in row.iter().enumerate() {
                match m.slot(i as u32, j as u32) {
                    Some(k) => assert_eq!(m.block(k), *want, "({i}, {j})"),
                    None => assert_eq!(*want, Mat3::zeros(), "({i}, {j}) missing"),
                }
            }
        }
        // The product, whole and by rows, is the dense one.
        let x: Vec<Vec3> = (0..4)
            .map(|i| Vec3::new(1.0 + i as f64, -0.5 * i as f64, 0.25 - i as f64))
            .collect();
        let mut y = vec![Vec3::zeros(); 4];
        m.mul(&x, &mut y);
        let mut tail = vec![Vec3::zeros(); 2];
        m.mul_rows(2, &x, &mut tail);
        for i in 0..4 {
            let want: Vec3 = (0..4).map(|j| dense[i][j] * x[j]).sum();
            assert!((y[i] - want).norm() <= 1e-12 * want.norm(), "row {i}");
            if i >= 2 {
                assert_eq!(tail[i - 2], y[i], "row {i} alone");
            }
        }
        // A diagonal block is written where it is read.
        *m.diag_mut(3) += Sym3::diagonal(1.0);
        assert_eq!(m.diag_block(3), dense[3][3] + Mat3::identity());
        assert_eq!(m.block(m.diag_slot(3)), dense[3][3] + Mat3::identity());
    }

    /// A claimed pair's first writer sets its block and later ones add, so an assembly
    /// without zeroing it gives the same matrix; an unclaimed pair is still zeroed.
    #[test]
    fn a_claimed_pair_is_set_by_its_first_writer_and_the_rest_still_zeroed() {
        let mut m = BlockMatrix::from_couplings(3, &[(0, 1), (1, 2), (0, 2)]);
        // Two writers of (0, 1), one of (1, 2); (0, 2) is written now and then, unclaimed.
        let writers = [m.claim_pair(0, 1), m.claim_pair(1, 0), m.claim_pair(1, 2)];
        assert_eq!(writers.map(|w| w.first), [true, false, true]);
        let stray = m.pair_slots(0, 2);
        assert!(!stray.first);
        for round in 0..3 {
            m.reset_to_mass(&[1.0; 3]);
            let seed = |k: usize| round as f64 * 10.0 + k as f64;
            for (k, w) in writers.iter().enumerate() {
                m.add_pair(w, &block(seed(k)));
            }
            if round == 1 {
                m.add_pair(&stray, &block(-5.0));
            }
            let slot = |i, j| m.slot(i, j).unwrap();
            let mut b01 = block(seed(0));
            b01 += &block(seed(1));
            assert_eq!(m.block(slot(0, 1)), -b01.get(), "round {round}");
            assert_eq!(m.block(slot(2, 1)), -block(seed(2)).get(), "round {round}");
            let b02 = if round == 1 {
                block(-5.0).get()
            } else {
                Mat3::zeros()
            };
            assert_eq!(m.block(slot(0, 2)), -b02, "round {round}");
        }
        // Released, every pair is zeroed again.
        m.release_claims();
        m.reset_to_mass(&[1.0; 3]);
        assert_eq!(m.block(m.slot(0, 1).unwrap()), Mat3::zeros());
    }

    #[test]
    #[should_panic(expected = "a pair couples two particles")]
    fn a_particle_is_no_pair_with_itself() {
        BlockMatrix::from_couplings(2, &[(0, 1)]).pair_slots(1, 1);
    }

    #[test]
    #[should_panic(expected = "times 3 values")]
    fn a_product_with_a_vector_of_the_wrong_size_is_refused() {
        let m = BlockMatrix::from_couplings(2, &[(0, 1)]);
        m.mul(&[Vec3::zeros(); 3], &mut [Vec3::zeros(); 2]);
    }
}
