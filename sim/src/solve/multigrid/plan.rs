//! Built once per scene: the coarse grids (every other node along each axis, both edges
//! kept), the bilinear prolongation's weights, each level's CSR structure, the Galerkin
//! product's flat plan (the gather and the scatter of every fine row, [`Transfer`]) and the
//! levels with their buffers, all allocated fallibly. Of this file only the accessors (a
//! CSR row and its diagonal, a node's parents, a gather entry's fields) run in a step, read
//! by `setup.rs` and `cycle.rs`; and the byte counts the bench reports.

use super::*;

/// Coarse nodes along one axis: every other fine node, and the last one.
pub(super) fn coarse_positions(n: usize) -> Vec<usize> {
    let mut c: Vec<usize> = (0..n).step_by(2).collect();
    if *c.last().unwrap() != n - 1 {
        c.push(n - 1);
    }
    c
}

/// Linear interpolation weights of fine node f from the coarse positions.
pub(super) fn weights_1d(c: &[usize], f: usize) -> Vec<(usize, f64)> {
    match c.binary_search(&f) {
        Ok(k) => vec![(k, 1.0)],
        Err(k) => {
            let (lo, hi) = (c[k - 1], c[k]);
            let t = (f - lo) as f64 / (hi - lo) as f64;
            vec![(k - 1, 1.0 - t), (k, t)]
        }
    }
}

impl Csr {
    /// The structure of `m`, its pairs' blocks shared between their two slots or not.
    pub(super) fn of(m: &BlockMatrix, shared: bool) -> Result<Self, String> {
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
        // Every index and column in range, and every row's slots (rows ascending to the last
        // slot, each diagonal slot inside its row), checked once here: a structure that is
        // not fails when the hierarchy is built, not in a sweep, and the sweeps read their
        // rows' slots unchecked (cycle.rs, `slots`).
        assert!(
            index.iter().all(|&k| (k as usize) < stored)
                && cols.iter().all(|&j| (j as usize) < m.dim()),
            "a multigrid level's structure indexes outside its blocks or nodes"
        );
        assert!(
            index.len() == cols.len()
                && rows.len() == m.dim() + 1
                && rows.last().is_some_and(|&e| e as usize == cols.len())
                && rows.windows(2).all(|w| w[0] <= w[1])
                && (0..m.dim()).all(|i| rows[i] <= diag[i] && diag[i] < rows[i + 1]),
            "a multigrid level's rows are not ascending slot ranges around their diagonal"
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
    pub(super) fn diag_block(&self, i: usize) -> usize {
        self.index[self.diag[i] as usize] as usize
    }

    pub(super) fn row(&self, i: usize) -> std::ops::Range<usize> {
        self.rows[i] as usize..self.rows[i + 1] as usize
    }
}

impl Gather {
    const BITS: u32 = 12;
    const MASK: u32 = (1 << Self::BITS) - 1;

    /// None when a field does not fit (a row of more than 4096 blocks or coarse columns, or
    /// more than 256 distinct weights): the plan then gives up, and the scene has no multigrid.
    pub(super) fn pack(offset: usize, at: usize, weight: usize) -> Option<u32> {
        let limit = 1usize << Self::BITS;
        (offset < limit && at < limit && weight < 256).then_some(
            offset as u32 | (at as u32) << Self::BITS | (weight as u32) << (2 * Self::BITS),
        )
    }

    #[inline(always)]
    pub(super) fn unpack(g: u32) -> (usize, usize, usize) {
        (
            (g & Self::MASK) as usize,
            (g >> Self::BITS & Self::MASK) as usize,
            (g >> (2 * Self::BITS)) as usize,
        )
    }
}

/// The index of `w` among `weights`, added if new.
pub(super) fn weight_index<T: Real>(weights: &mut Vec<T>, w: f64) -> usize {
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
    pub(super) fn parents_of(&self, i: usize) -> &[(u32, T)] {
        &self.parents[self.parent_start[i] as usize..self.parent_start[i + 1] as usize]
    }
}

impl<T: Real> Levels<T> {
    pub(super) fn new(a: &BlockMatrix, grid: GridHint) -> Result<Option<Self>, String> {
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
            let offset = if levels.is_empty() { grid.offset } else { 0 };
            let mut level = Level {
                grid: (nx, ny, offset),
                split: None,
                setup_split: None,
                n: fine_n,
                a: try_filled(blocks, Block::<T>::default(), &what("blocks"))?,
                dinv: try_filled(fine_n, Block::<T>::default(), &what("inverse diagonal"))?,
                x: zeros()?,
                b: zeros()?,
                r: zeros()?,
                t: zeros()?,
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
        let filtered = try_filled(levels[0].n, false, "the multigrid's filtered rows")?;
        Ok(Some(Levels {
            levels,
            dense: try_filled(dense_n * dense_n, 0.0, "the multigrid's dense bottom")?,
            dense_n,
            filtered,
            rendezvous: split::Rendezvous::default(),
        }))
    }

    pub(super) fn level_bytes(&self) -> Vec<LevelBytes> {
        use std::mem::size_of;
        let (block, v4) = (size_of::<Block<T>>(), size_of::<V4<T>>());
        let level = |l: &Level<T>| {
            let bytes = match &l.down {
                // The bottom: forward and backward substitution read the dense factor's
                // lower triangle once each.
                None => self.dense_n * self.dense_n * 8 + 2 * l.n * v4,
                // The smoothings (cycle.rs) read the blocks and their columns three times
                // (before: the lower slots, the upper ones, the lower ones again for the
                // residual; after: whole rows, then the upper slots), the inverse diagonal
                // and the rows four times (a sweep each); b, x, t and r 16 times (reads and
                // writes); restriction and prolongation read the parents and the vectors on
                // both levels.
                Some(t) => {
                    let sweeps = 3 * (l.csr.cols.len() * (4 + 4) + l.a.len() * block)
                        + 4 * l.n * (block + 8);
                    let vectors = 16 * l.n * v4;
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

    pub(super) fn cycle_bytes(&self) -> usize {
        let v4 = std::mem::size_of::<V4<T>>();
        let levels: usize = self.level_bytes().iter().map(|l| l.bytes).sum();
        // r in and z out (f64), converted to and from level 0.
        levels + self.levels[0].n * 2 * (24 + v4)
    }
}

impl<T: Real> Transfer<T> {
    /// The Galerkin plan of one level, and the coarse level's structure. None if a fine row
    /// reaches more coarse columns than a u16 counts; an error if the memory cannot be had.
    pub(super) fn plan(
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
        // Per kept accumulator, row by row: (its gathers, its scatters), filled below.
        let mut runs: Vec<(u16, u16)> = Vec::new();
        // Per row: all its coarse columns, and each one's accumulator among the kept ones.
        let mut row_locals: Vec<Vec<Option<u16>>> = try_with_capacity(node_parents.len(), &what)?;
        for (i, row_parents) in node_parents.iter().enumerate() {
            let mut local: Vec<u32> = Vec::new();
            let row_gather = gather.len();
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
            // Only the upper triangle is scattered, so a column left of every parent of the
            // row (jc < min ic) is never read: its accumulator and its gathers are dropped.
            // The kept accumulators get the same adds in the same order (the same bits).
            let lowest = row_parents
                .iter()
                .map(|&(ic, _)| ic)
                .min()
                .unwrap_or(u32::MAX);
            let mut kept = 0u16;
            let remap: Vec<Option<u16>> = local
                .iter()
                .map(|&jc| {
                    (jc >= lowest).then(|| {
                        kept += 1;
                        kept - 1
                    })
                })
                .collect();
            let mut w = row_gather;
            for r in row_gather..gather.len() {
                let (k, at, weight) = Gather::unpack(gather[r]);
                if let Some(at) = remap[at] {
                    gather[w] = Gather::pack(k, at as usize, weight).expect("fits as before");
                    w += 1;
                }
            }
            gather.truncate(w);
            // Each accumulator's gathers together, in their order (a stable sort): the
            // product then sums one accumulator in registers and scatters it at once.
            gather[row_gather..].sort_by_key(|&g| Gather::unpack(g).1);
            runs.try_reserve(kept as usize)
                .map_err(|_| format!("out of memory: {what}"))?;
            for l in 0..kept as usize {
                let count = gather[row_gather..]
                    .iter()
                    .filter(|&&g| Gather::unpack(g).1 == l)
                    .count();
                let Ok(count) = u16::try_from(count) else {
                    return Ok(None);
                };
                runs.push((count, 0));
            }
            local_start.push(local_start.last().unwrap() + kept as u32);
            gather_start.push(gather.len() as u32);
            row_locals.push(remap);
        }
        let coarse = BlockMatrix::try_from_couplings(coarse_n, &pairs)?;
        let coarse_csr = Csr::of(&coarse, Block::<T>::SHARED)?;
        // The scatter of the upper triangle, row by row in the order `pairs` was made (each
        // local accumulator, each parent of the row).
        let mut scatter_start = try_with_capacity(node_parents.len() + 1, &what)?;
        scatter_start.push(0u32);
        let mut scatter = try_with_capacity(pairs.len() / 2 + node_parents.len(), &what)?;
        let mut at = 0;
        // (A row without parents has no columns.)
        for (i, (row_parents, remap)) in node_parents.iter().zip(&row_locals).enumerate() {
            for &kept in remap {
                for &(_, w) in row_parents {
                    let (ic, jc) = pairs[at];
                    at += 1;
                    if ic <= jc {
                        let l = kept.expect("a column right of a parent is kept");
                        runs[local_start[i] as usize + l as usize].1 += 1;
                        let slot = coarse.slot(ic, jc).expect("declared");
                        let stored = coarse_csr.index[slot];
                        if scatter.len() == scatter.capacity() {
                            scatter
                                .try_reserve(scatter.len().max(64))
                                .map_err(|_| format!("out of memory: {what}"))?;
                        }
                        let weight = weight_index(&mut weights, w) as u16;
                        scatter.push((stored, l, weight));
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
        // Every entry in range, checked once here, so that `galerkin_row` reads without
        // bounds checks.
        let weights_n = weights.len();
        for i in 0..node_parents.len() {
            let (row, locals) = (fine.row(i).len(), local_start[i + 1] - local_start[i]);
            let gathers = &gather[gather_start[i] as usize..gather_start[i + 1] as usize];
            let scatters = &scatter[scatter_start[i] as usize..scatter_start[i + 1] as usize];
            let counts = &runs[local_start[i] as usize..local_start[i + 1] as usize];
            let (gn, sn) = counts
                .iter()
                .fold((0, 0), |(g, s), &(a, b)| (g + a as usize, s + b as usize));
            assert!(
                gn == gathers.len()
                    && sn == scatters.len()
                    && gathers.iter().all(|&g| {
                        let (k, at, w) = Gather::unpack(g);
                        k < row && at < locals as usize && w < weights_n
                    })
                    && scatters.iter().all(|&(slot, l, w)| {
                        (slot as usize) < coarse_csr.stored
                            && u32::from(l) < locals
                            && (w as usize) < weights_n
                    }),
                "a Galerkin plan entry of row {i} out of range"
            );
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
            runs,
            coarse_stored: coarse_csr.stored,
        };
        Ok(Some((transfer, coarse_csr)))
    }
}
