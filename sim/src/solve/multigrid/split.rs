//! Two threads in one V-cycle (`solver.threads = 2`), computing the one-thread cycle's bits.
//!
//! Why the bits are the same. Each row of a sweep is computed from its own sums in its row's
//! column order (cycle.rs); only which values of x it reads matters. A forward block
//! Gauss-Seidel row reads its lower neighbours' new values and its upper neighbours' values
//! from before the sweep; a backward row its upper neighbours' new values (from the forward
//! sum t, cycle.rs, it reads nothing else). So any order of the rows in which every row comes
//! after its lower neighbours computes a forward sweep's values to the bit: an upper neighbour
//! of row i waits for row i, so it is still old when row i reads it. Likewise any order that
//! puts every row after its upper neighbours computes a backward sweep's. The presmoothing's
//! residual reads the backward sweep's changes of a row's lower neighbours, all done once the
//! sweep is. Restriction sums each coarse b over its fine rows in their order, prolongation
//! adds each fine x's parents in theirs: each row summed by one thread, in that order, gives
//! the one-thread sums.
//!
//! How the rows are shared. On each level thread 1 owns the right half of every grid row
//! (columns nx/2 and up) and thread 0 the rest. Each thread sweeps its rows in the
//! one-thread order; before a row it waits until the other thread has done the rows that row
//! needs (planned once per hierarchy, [`Share`]). A thread publishes its count of rows done
//! only after a row the other waits for, and at the end of a sweep, so the two cores share a
//! cache line a few times per grid row, not per node. On a grid this is a wavefront: thread
//! 1 sweeps the right half of row r while thread 0 sweeps the left half of row r + 1, and
//! the handoffs are the nodes at the middle column. Between a level's sweeps, before its
//! residual and around its transfers both threads meet (a two-thread barrier); the dense
//! bottom is thread 0's.
//!
//! What it buys, and where: the handoffs cost about 150 ns each way on this kind of machine
//! (`cargo bench -p keel-sim --bench cores`), twice per grid row, so a level gains only where
//! half a grid row is several microseconds of work. One V-cycle of a grid system, two
//! threads against one, alternated in one process (docs/performance.md, "Issue 16, two
//! threads that keep one thread's bits"): 0.75-0.88 at 316 x 316, 0.89-0.90 at 200 x 200,
//! 1.00-1.43 at 100 x 100. So a level narrower than [`MIN_WIDTH`] nodes is all thread 0's,
//! and a hierarchy with no level that wide runs its cycles on one thread
//! ([`super::Levels::apply_two`]).
//!
//! Limit cases: nodes off the grid (level 0's particles outside the cloth) are thread 0's;
//! a thread without rows on a level only meets the barriers. A panic on either thread sets a
//! flag that turns the other's waits into a panic too, so a bug ends the solve instead of
//! hanging it.

use std::hint::spin_loop;
use std::sync::atomic::{AtomicBool, AtomicU64, Ordering};

use super::{Blk, Csr, Level, Real, V4};
use crate::state::{try_copy, try_filled};
use crate::Vec3;

/// Levels whose grid rows are narrower than this are swept by thread 0 alone. A 316 x 316
/// cloth's levels are 316, 159, 80, ... nodes wide: its two finest are split; none of a
/// 100 x 100 cloth's is.
pub const MIN_WIDTH: usize = 150;

/// The most levels a split cycle handles (a deeper hierarchy runs on one thread). A grid
/// coarsens by about two per axis a level, so 32 levels are far beyond any memory.
pub const MAX_LEVELS: usize = 32;

/// One thread's rows of a level, and what each row waits for.
struct Share {
    /// The rows, ascending.
    rows: Vec<u32>,
    /// Forward sweep, per row: how many of the other thread's rows it needs done first.
    fwd_wait: Vec<u32>,
    /// Forward sweep: publish the count after this row (the other thread waits for it).
    fwd_signal: Vec<bool>,
    /// Backward sweep, per row in backward order (`rows` reversed): the other's rows needed.
    bwd_wait: Vec<u32>,
    bwd_signal: Vec<bool>,
}

/// A level's two shares, and the restriction into it as gathers.
pub struct LevelSplit<T: Real> {
    share: [Share; 2],
    /// The fine nodes of the next finer level that restrict into node i of this one, with
    /// their weights, fine rows ascending: `children[child_start[i]..child_start[i + 1]]`.
    child_start: Vec<u32>,
    children: Vec<(u32, T)>,
}

#[repr(align(128))]
#[derive(Default)]
struct Line(AtomicU64);

/// The two threads' counters: rows done (over every sweep of a cycle) and barriers met.
#[derive(Default)]
pub struct Rendezvous {
    done: [Line; 2],
    met: [Line; 2],
    failed: AtomicBool,
}

impl<T: Real> LevelSplit<T> {
    /// Whether thread 1 has rows on this level.
    pub fn shared(&self) -> bool {
        !self.share[1].rows.is_empty()
    }
}

impl Rendezvous {
    /// Before a cycle, on the calling thread (the helper's job is posted after this).
    pub fn reset(&self) {
        for l in self.done.iter().chain(&self.met) {
            l.0.store(0, Ordering::Relaxed);
        }
        self.failed.store(false, Ordering::Relaxed);
    }
}

/// Which thread owns each node of a level of `n` nodes over an nx x ny grid at `offset`.
fn owners(
    n: usize,
    (nx, ny, offset): (usize, usize, usize),
    min_width: usize,
) -> Result<Vec<u8>, String> {
    let mut owner = try_filled(n, 0u8, "a split cycle's owners")?;
    if nx < min_width.max(2) {
        return Ok(owner);
    }
    for j in 0..ny {
        for i in nx / 2..nx {
            owner[offset + j * nx + i] = 1;
        }
    }
    Ok(owner)
}

/// The shares of a level with structure `csr` and owners `owner`.
fn shares(csr: &Csr, owner: &[u8]) -> Result<[Share; 2], String> {
    let n = owner.len();
    let what = "a split cycle's schedule";
    let mut pos = try_filled(n, 0u32, what)?;
    let ones = owner.iter().filter(|&&t| t == 1).count();
    let mut rows = [
        crate::state::try_with_capacity(n - ones, what)?,
        crate::state::try_with_capacity(ones, what)?,
    ];
    for (i, &t) in owner.iter().enumerate() {
        pos[i] = rows[t as usize].len() as u32;
        rows[t as usize].push(i as u32);
    }
    let len = [rows[0].len(), rows[1].len()];
    let empty = |t: usize| -> Result<Share, String> {
        Ok(Share {
            rows: Vec::new(),
            fwd_wait: try_filled(len[t], 0, what)?,
            fwd_signal: try_filled(len[t], false, what)?,
            bwd_wait: try_filled(len[t], 0, what)?,
            bwd_signal: try_filled(len[t], false, what)?,
        })
    };
    let mut share = [empty(0)?, empty(1)?];
    for t in 0..2 {
        let o = 1 - t;
        for (p, &i) in rows[t].iter().enumerate() {
            let i = i as usize;
            let (mut fwd, mut bwd) = (0u32, 0u32);
            for k in csr.row(i) {
                let j = csr.cols[k] as usize;
                if owner[j] as usize == t {
                    continue;
                }
                if j < i {
                    fwd = fwd.max(pos[j] + 1);
                } else if j > i {
                    // The other sweeps backward: its row j comes at len - 1 - pos[j].
                    bwd = bwd.max(len[o] as u32 - pos[j]);
                }
            }
            share[t].fwd_wait[p] = fwd;
            share[t].bwd_wait[len[t] - 1 - p] = bwd;
            for (need, forward) in [(fwd, true), (bwd, false)] {
                if need > 0 {
                    let q = need as usize - 1;
                    let signal = if forward {
                        &mut share[o].fwd_signal
                    } else {
                        &mut share[o].bwd_signal
                    };
                    signal[q] = true;
                }
            }
        }
    }
    let [r0, r1] = rows;
    share[0].rows = r0;
    share[1].rows = r1;
    Ok(share)
}

/// Plans the split of every level of a hierarchy (levels narrower than `min_width` nodes
/// all thread 0's). Allocates; an error names what could not be had.
pub fn plan<T: Real>(levels: &mut [Level<T>], min_width: usize) -> Result<(), String> {
    for l in 0..levels.len() {
        let owner = owners(levels[l].n, levels[l].grid, min_width)?;
        let share = shares(&levels[l].csr, &owner)?;
        let n = levels[l].n;
        let (mut child_start, mut children) = (Vec::new(), Vec::new());
        if l > 0 {
            let fine = &levels[l - 1];
            let t = fine.down.as_ref().expect("a finer level has a transfer");
            let mut count = try_filled(n + 1, 0u32, "a split cycle's restriction")?;
            for &(ic, _) in &t.parents {
                count[ic as usize + 1] += 1;
            }
            for i in 0..n {
                count[i + 1] += count[i];
            }
            let mut at = try_copy(&count, "a split cycle's restriction")?;
            children = try_filled(t.parents.len(), (0u32, T::default()), "a split cycle")?;
            for i in 0..fine.n {
                for &(ic, w) in t.parents_of(i) {
                    children[at[ic as usize] as usize] = (i as u32, w);
                    at[ic as usize] += 1;
                }
            }
            child_start = count;
        }
        levels[l].split = Some(LevelSplit {
            share,
            child_start,
            children,
        });
    }
    Ok(())
}

/// A level's vectors as raw pointers: both threads write them, each its own rows.
#[derive(Clone, Copy)]
pub struct Vecs<T: Real> {
    pub x: *mut V4<T>,
    pub b: *mut V4<T>,
    pub r: *mut V4<T>,
    pub t: *mut V4<T>,
}

impl<T: Real> Vecs<T> {
    pub fn of(l: &mut Level<T>) -> Self {
        Vecs {
            x: l.x.as_mut_ptr(),
            b: l.b.as_mut_ptr(),
            r: l.r.as_mut_ptr(),
            t: l.t.as_mut_ptr(),
        }
    }

    pub fn null() -> Self {
        Vecs {
            x: std::ptr::null_mut(),
            b: std::ptr::null_mut(),
            r: std::ptr::null_mut(),
            t: std::ptr::null_mut(),
        }
    }
}

/// Everything a split cycle reads, and where it writes: shared by the two threads.
pub struct Cycle<'a, T: Real> {
    pub levels: &'a [Level<T>],
    pub vecs: &'a [Vecs<T>],
    pub dense: &'a [f64],
    pub dense_n: usize,
    pub rendezvous: &'a Rendezvous,
    pub r: &'a [Vec3],
    pub z: *mut Vec3,
}

// SAFETY: the raw pointers are written by both threads at disjoint rows only; a row the other
// thread reads is published (Release) before it is read (Acquire), as `run` lays out.
unsafe impl<T: Real> Sync for Cycle<'_, T> {}

/// One thread's state in a cycle: its count of rows done, the bases of the current sweep,
/// the last count seen of the other thread, the barriers met.
struct Me<'a> {
    me: usize,
    rv: &'a Rendezvous,
    mine: u64,
    theirs: u64,
    seen: u64,
    met: u64,
}

impl Me<'_> {
    fn check(&self) {
        if self.rv.failed.load(Ordering::Relaxed) {
            panic!("the other thread of a two-thread V-cycle panicked");
        }
    }

    /// Waits until the other thread's count reaches `target`.
    #[inline(always)]
    fn wait(&mut self, target: u64) {
        if self.seen >= target {
            return;
        }
        self.slow_wait(target);
    }

    /// The wait itself, out of line: the sweeps' loops keep only the comparison.
    #[inline(never)]
    fn slow_wait(&mut self, target: u64) {
        while self.seen < target {
            self.seen = self.rv.done[1 - self.me].0.load(Ordering::Acquire);
            if self.seen < target {
                self.check();
                spin_loop();
            }
        }
    }

    #[inline(always)]
    fn publish(&self, count: u64) {
        self.rv.done[self.me].0.store(count, Ordering::Release);
    }

    /// The bases of a sweep over a level whose shares hold `own` and `other` rows.
    fn sweep(&mut self, own: usize, other: usize) -> (u64, u64) {
        let bases = (self.mine, self.theirs);
        self.mine += own as u64;
        self.theirs += other as u64;
        bases
    }

    fn meet(&mut self) {
        self.met += 1;
        self.rv.met[self.me].0.store(self.met, Ordering::Release);
        while self.rv.met[1 - self.me].0.load(Ordering::Acquire) < self.met {
            self.check();
            spin_loop();
        }
    }
}

/// Sets the failed flag if its thread unwinds.
struct Failed<'a>(&'a AtomicBool);

impl Drop for Failed<'_> {
    fn drop(&mut self) {
        if std::thread::panicking() {
            self.0.store(true, Ordering::Relaxed);
        }
    }
}

/// s - sum_k A_k x[cols[k]] with x read through a pointer (the other thread writes other
/// rows of x meanwhile): the one-thread `row_sub`.
///
/// # Safety
/// Every x[cols[k]] is in bounds and not being written.
#[inline(always)]
unsafe fn row_sub<T: Real>(
    s: V4<T>,
    blocks: &[<T as Real>::Block],
    index: &[u32],
    cols: &[u32],
    x: *const V4<T>,
) -> V4<T> {
    let mut s = s;
    for (&k, &j) in index.iter().zip(cols) {
        // SAFETY: the caller's.
        s = blocks[k as usize].sub_mul(&s, unsafe { &*x.add(j as usize) });
    }
    s
}

impl<T: Real> Cycle<'_, T> {
    /// Thread `me`'s half of the V-cycle (0 on the caller, 1 on the helper).
    pub fn run(&self, me: usize) {
        let _failed = Failed(&self.rendezvous.failed);
        let mut m = Me {
            me,
            rv: self.rendezvous,
            mine: 0,
            theirs: 0,
            seen: 0,
            met: 0,
        };
        let last = self.levels.len() - 1;
        let split = |l: usize| self.levels[l].split.as_ref().expect("planned");
        // SAFETY (every block below): each thread writes only its own rows of x, b, r and z;
        // a row of another thread is read only after that thread published it (a count or a
        // barrier), and no row is written after the other may have started reading it.
        for &i in &split(0).share[me].rows {
            let i = i as usize;
            unsafe { *self.vecs[0].b.add(i) = V4::of(&self.r[i]) };
        }
        for l in 0..last {
            self.presmooth_and_residual(&mut m, l);
            m.meet();
            let (v, c) = (self.vecs[l], split(l + 1));
            for &ic in &c.share[me].rows {
                let ic = ic as usize;
                let mut b = V4::default();
                let (c0, c1) = (c.child_start[ic] as usize, c.child_start[ic + 1] as usize);
                for &(i, w) in &c.children[c0..c1] {
                    b.add_scaled(w, unsafe { &*v.r.add(i as usize) });
                }
                unsafe { *self.vecs[l + 1].b.add(ic) = b };
            }
        }
        m.meet();
        if me == 0 {
            let (bottom, v) = (&self.levels[last], self.vecs[last]);
            // SAFETY: between two barriers, thread 1 touches no vector of the bottom.
            let (b, x) = unsafe {
                (
                    std::slice::from_raw_parts(v.b, bottom.n),
                    std::slice::from_raw_parts_mut(v.x, bottom.n),
                )
            };
            super::cycle::solve_dense(self.dense, self.dense_n, b, x);
        }
        m.meet();
        for l in (0..last).rev() {
            let (f, v, vc) = (&self.levels[l], self.vecs[l], self.vecs[l + 1]);
            let t = f
                .down
                .as_ref()
                .expect("a level above the bottom has a transfer");
            for &i in &split(l).share[me].rows {
                let i = i as usize;
                let xi = unsafe { &mut *v.x.add(i) };
                for &(ic, w) in t.parents_of(i) {
                    xi.add_scaled(w, unsafe { &*vc.x.add(ic as usize) });
                }
            }
            m.meet();
            self.postsmooth(&mut m, l);
            m.meet();
        }
        for &i in &split(0).share[me].rows {
            let i = i as usize;
            unsafe { *self.z.add(i) = (*self.vecs[0].x.add(i)).get() };
        }
    }

    /// Level l, its vectors, this thread's share of it, and the sweep's bases (this thread's
    /// count and the other's before it).
    fn sweep(&self, m: &mut Me, l: usize) -> (&Level<T>, Vecs<T>, &Share, u64, u64) {
        let (f, v) = (&self.levels[l], self.vecs[l]);
        let split = f.split.as_ref().expect("planned");
        let (sh, other) = (&split.share[m.me], &split.share[1 - m.me]);
        let (mine, theirs) = m.sweep(sh.rows.len(), other.rows.len());
        (f, v, sh, mine, theirs)
    }

    /// cycle.rs's `presmooth_and_residual`: the forward sweep from zero (keeping the sums t),
    /// the backward sweep over the upper blocks (leaving the changes in t), and, once both
    /// threads are done, the residual of this thread's rows from their lower neighbours'
    /// changes.
    fn presmooth_and_residual(&self, m: &mut Me, l: usize) {
        self.forward(m, l, false);
        m.meet();
        self.backward(m, l, true);
        m.meet();
        let (f, v) = (&self.levels[l], self.vecs[l]);
        let (csr, a) = (&f.csr, &f.a);
        let split = f.split.as_ref().expect("planned");
        for &i in &split.share[m.me].rows {
            let i = i as usize;
            let (r0, d) = (csr.rows[i] as usize, csr.diag[i] as usize);
            // SAFETY: every change is written (the barrier), row i is ours.
            unsafe {
                *v.r.add(i) = row_sub(V4::default(), a, &csr.index[r0..d], &csr.cols[r0..d], v.t)
            };
        }
    }

    /// cycle.rs's `postsmooth`: a forward sweep over whole rows (keeping the sums t), then the
    /// backward sweep over the upper blocks.
    fn postsmooth(&self, m: &mut Me, l: usize) {
        self.forward(m, l, true);
        m.meet();
        self.backward(m, l, false);
    }

    /// A forward sweep of this thread's rows: t_i = b_i - sum_{j<i} A_ij x_j, then x_i =
    /// D_i^-1 t_i from zero (`whole` false: the upper neighbours are zero) or
    /// D_i^-1 (t_i - sum_{j>i} A_ij x_j).
    fn forward(&self, m: &mut Me, l: usize, whole: bool) {
        let (f, v, sh, mine, theirs) = self.sweep(m, l);
        let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
        for (p, &i) in sh.rows.iter().enumerate() {
            let i = i as usize;
            m.wait(theirs + sh.fwd_wait[p] as u64);
            let (r0, d, r1) = (
                csr.rows[i] as usize,
                csr.diag[i] as usize,
                csr.rows[i + 1] as usize,
            );
            // SAFETY: the lower neighbours are swept (the wait), the upper ones wait for this
            // row, row i is ours.
            unsafe {
                let s = row_sub(*v.b.add(i), a, &csr.index[r0..d], &csr.cols[r0..d], v.x);
                *v.t.add(i) = s;
                let s = if whole {
                    row_sub(s, a, &csr.index[d + 1..r1], &csr.cols[d + 1..r1], v.x)
                } else {
                    s
                };
                *v.x.add(i) = dinv[i].mul(&s);
            }
            if sh.fwd_signal[p] {
                m.publish(mine + p as u64 + 1);
            }
        }
        m.publish(mine + sh.rows.len() as u64);
    }

    /// A backward sweep of this thread's rows after a forward one: x_i = D_i^-1 (t_i -
    /// sum_{j>i} A_ij x_j), leaving in t_i the row's change when `changes`.
    fn backward(&self, m: &mut Me, l: usize, changes: bool) {
        let (f, v, sh, mine, theirs) = self.sweep(m, l);
        let (csr, a, dinv) = (&f.csr, &f.a, &f.dinv);
        for (p, &i) in sh.rows.iter().rev().enumerate() {
            let i = i as usize;
            m.wait(theirs + sh.bwd_wait[p] as u64);
            let (d, r1) = (csr.diag[i] as usize, csr.rows[i + 1] as usize);
            // SAFETY: the upper neighbours are swept (the wait), the lower ones wait for this
            // row, row i is ours.
            unsafe {
                let s = row_sub(
                    *v.t.add(i),
                    a,
                    &csr.index[d + 1..r1],
                    &csr.cols[d + 1..r1],
                    v.x,
                );
                let xi = dinv[i].mul(&s);
                if changes {
                    *v.t.add(i) = V4(xi.0 - (*v.x.add(i)).0);
                }
                *v.x.add(i) = xi;
            }
            if sh.bwd_signal[p] {
                m.publish(mine + p as u64 + 1);
            }
        }
        m.publish(mine + sh.rows.len() as u64);
    }
}
