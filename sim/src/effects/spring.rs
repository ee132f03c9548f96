//! Springs between two particles, with damping along the spring.
//!
//! f_i = -k (l - L) u - c ((v_i - v_j) . u) u, f_j = -f_i, with d = x_i - x_j, l = |d|, u = d/l.
//! df_i/dx_i = -k [u u^T + max(0, 1 - L/l) (I - u u^T)]: the transverse term is clamped under
//! compression so the system matrix stays positive definite (the force itself stays exact).
//! df_i/dv_i = -c u u^T. The damping force's dependence on x is left out of the Jacobian, as in
//! Baraff & Witkin.

use serde::{Deserialize, Serialize};

use std::cell::RefCell;

use super::{
    non_negative, outer, Build, Check, Effect, Linearization, PairSink, Projection, Rates,
    Refusal, Reuse, Schema,
};
use crate::matrix::{BlockMatrix, PairSlots, Sym3};
use crate::solve::helper::Helper;
use crate::{Mat3, State, Vec3};

/// `[[effects.springs]]`: a spring between two particles. The cloth's springs join these, after
/// them, in the one `springs` effect.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SpringSpec {
    /// The two particles (indices, required, different).
    pub between: [usize; 2],
    /// The stiffness k (N/m, required, >= 0): -k (l - L) u along the spring.
    pub k: f64,
    /// The damping c along the spring (N s/m, default 0, >= 0): -c (dv . u) u.
    #[serde(default = "defaults::damping")]
    pub damping: f64,
    /// The rest length L (m, default: the initial distance, >= 0).
    pub rest_length: Option<f64>,
}

impl Default for SpringSpec {
    fn default() -> Self {
        SpringSpec {
            between: [0, 1],
            k: 0.0,
            damping: 0.0,
            rest_length: None,
        }
    }
}

super::serde_defaults!(defaults: SpringSpec { damping: f64 });

impl Schema for Vec<SpringSpec> {
    // The second is compressed on the test state (rest length above the distance).
    const EXAMPLE: &'static str = "[{ between = [0, 1], k = 50.0, damping = 0.5, rest_length = 0.4 }, \
         { between = [1, 2], k = 20.0, damping = 0.25, rest_length = 3.0 }, \
         { between = [0, 2], k = 5.0 }]";

    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal> {
        for (k, sp) in self.iter().enumerate() {
            let between = || format!("{at}.{k}.between");
            cx.index(between, sp.between[0])?;
            cx.index(between, sp.between[1])?;
            if sp.between[0] == sp.between[1] {
                return Err((between(), "a spring needs two different particles".into()));
            }
            non_negative(|| format!("{at}.{k}.k"), sp.k)?;
            non_negative(|| format!("{at}.{k}.damping"), sp.damping)?;
            if let Some(l) = sp.rest_length {
                non_negative(|| format!("{at}.{k}.rest_length"), l)?;
            }
        }
        Ok(())
    }

    /// The listed springs, then the generated ones (the cloth's), in one effect; the buffer
    /// for all of them is reserved fallibly.
    fn build(&self, cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        let x = &cx.state.x;
        let count = self.len().saturating_add(cx.generated_springs.count);
        let mut springs: Vec<Spring> = Vec::new();
        springs.try_reserve_exact(count).map_err(|_| {
            format!(
                "out of memory: {count} springs need {} bytes",
                count.saturating_mul(std::mem::size_of::<Spring>())
            )
        })?;
        springs.extend(self.iter().map(|sp| {
            let [i, j] = sp.between;
            Spring {
                i,
                j,
                k: sp.k,
                damping: sp.damping,
                rest: sp.rest_length.unwrap_or_else(|| (x[i] - x[j]).norm()),
            }
        }));
        (cx.generated_springs.append)(x, &mut springs);
        Ok((!springs.is_empty()).then(|| Box::new(Springs::new(springs)) as Box<dyn Effect>))
    }
}

#[derive(Clone, Debug)]
pub struct Spring {
    pub i: usize,
    pub j: usize,
    pub k: f64,
    pub damping: f64,
    pub rest: f64,
}

pub struct Springs {
    pub springs: Vec<Spring>,
    slots: Vec<PairSlots>,
    /// The linearisation the last [`Reuse::Keep`] assembly computed, for the products passes
    /// that replay it ([`Reuse::Replay`]). Written by assemblies only (`linearize` takes
    /// `&self`; an effect is `Send`, not `Sync`, so a `RefCell` is enough).
    kept: RefCell<Kept>,
    /// Each spring's potential energy as the last two-thread force pass computed it, summed
    /// afterwards in the springs' order (`add_force_and_potential_two`); allocated at bind
    /// for scenes of [`SPLIT_SPRINGS`] springs or more.
    energies: RefCell<Vec<f64>>,
    /// Which springs each thread of a two-thread pass walks, planned at bind.
    halves: Halves,
}

/// The springs each thread of a two-thread pass walks ([`TwoThreads`]): per thread, the
/// runs of consecutive springs with an end among its particles (a cloth's springs are laid
/// out kind by kind in grid order, so a few runs), and the particle count they were planned
/// for (0: not planned; the passes then run on one thread).
#[derive(Default)]
struct Halves {
    n: usize,
    springs: usize,
    runs: [Vec<(u32, u32)>; 2],
}

impl Halves {
    fn of(springs: &[Spring], n: usize) -> Halves {
        let owner = |p: usize| usize::from(p >= n / 2);
        let mut runs = [Vec::new(), Vec::new()];
        for (me, runs) in runs.iter_mut().enumerate() {
            let mut open: Option<usize> = None;
            for (k, s) in springs.iter().enumerate() {
                let mine = owner(s.i) == me || owner(s.j) == me;
                match (mine, open) {
                    (true, None) => open = Some(k),
                    (false, Some(a)) => {
                        runs.push((a as u32, k as u32));
                        open = None;
                    }
                    _ => {}
                }
            }
            if let Some(a) = open {
                runs.push((a as u32, springs.len() as u32));
            }
        }
        Halves {
            n,
            springs: springs.len(),
            runs,
        }
    }

    /// Whether the plan is for these springs over a state of `n` particles.
    fn planned_for(&self, n: usize, springs: usize) -> bool {
        self.n == n && n > 0 && self.springs == springs
    }
}

/// A spring's df/dx = kt I + ku u u^T as an assembly on the axis path computed it
/// ([`Linearization::pair_axis`]). u = 0 (never a unit direction) marks a spring the assembly
/// took on the general path (no direction, or a damping frame given): a replay recomputes it.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Axis {
    u: Vec3,
    kt: f64,
    ku: f64,
}

impl Axis {
    /// Bit for bit (NaN included), for the debug check of a replay.
    #[cfg(debug_assertions)]
    fn bits(&self) -> [u64; 5] {
        let (u, kt, ku) = (self.u, self.kt, self.ku);
        [u.x, u.y, u.z, kt, ku].map(f64::to_bits)
    }
}

const GENERAL: Axis = Axis {
    u: Vec3::new(0.0, 0.0, 0.0),
    kt: 0.0,
    ku: 0.0,
};

/// What a replay checks of the assembly it follows: its cx and cv (bits), its projection
/// (the kind, and a share's buffer), and the state's position buffer.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
struct Stamp {
    cx: u64,
    cv: u64,
    projection: (u8, usize, usize),
    x: (usize, usize),
}

impl Stamp {
    fn of(st: &State, lin: &Linearization) -> Stamp {
        let projection = match lin.projection {
            Projection::Clamp => (0, 0, 0),
            Projection::Share(share) => (1, share.as_ptr() as usize, share.len()),
            Projection::Exact => (2, 0, 0),
        };
        Stamp {
            cx: lin.cx.to_bits(),
            cv: lin.cv.to_bits(),
            projection,
            x: (st.x.as_ptr() as usize, st.x.len()),
        }
    }
}

#[derive(Default)]
struct Kept {
    /// One per spring (allocated at `bind`).
    axes: Vec<Axis>,
    /// The assembly the axes are of; None when the last assembly kept nothing.
    stamp: Option<Stamp>,
}

/// Below this length (relative to the rest length) a spring has no direction.
const DEGENERATE: f64 = 1e-12;

/// How much of a negative transverse eigenvalue, as a fraction t of k (-t k), a spring may keep
/// in the Hessian of a step with matrix scale c2 = gamma^2 and still leave the system matrix
/// positive definite, given its ends' inertia shares a and b (kg): the pair's transverse
/// block [[a - c, c], [c, b - c]] (c = c2 t k) is positive definite iff c < ab / (a + b).
/// Half of that is used: a margin against rounding and the other springs' parts, and what
/// gives the projected Hessian A >= M / 2, on which Newton's bound on an inexact step's
/// decrement rests (2 r^T M^-1 r, newton.rs).
/// Why: the projection to 0 turns Newton into a slow fixed-point iteration wherever springs
/// are compressed (a cloth that recoils or folds); the exact block, where the inertia can
/// carry it, keeps Newton quadratic there.
fn keepable(a: f64, b: f64, c2: f64, k: f64) -> f64 {
    if a <= 0.0 || b <= 0.0 || c2 <= 0.0 || k <= 0.0 {
        return 0.0;
    }
    0.5 * (a * b / (a + b)) / (c2 * k)
}

/// Direction and length of a spring, or None when the particles coincide.
fn direction(s: &Spring, x: &[Vec3]) -> (Vec3, f64, Option<Vec3>) {
    let d = x[s.i] - x[s.j];
    let l = d.norm();
    let u = (l > DEGENERATE * s.rest.max(1e-6)).then(|| d / l);
    (d, l, u)
}

impl Springs {
    pub fn new(springs: Vec<Spring>) -> Self {
        Springs {
            springs,
            slots: Vec::new(),
            kept: RefCell::default(),
            energies: RefCell::default(),
            halves: Halves::default(),
        }
    }

    /// One spring's force (unless products only), blocks and product; the axis it took on
    /// the common path, None on the general one.
    #[inline(always)]
    fn linearize_one<L: PairSink>(
        s: &Spring,
        slots: &PairSlots,
        st: &State,
        lin: &mut L,
    ) -> Option<Axis> {
        let (d, l, u) = direction(s, &st.x);
        if let (Some(u), None) = (u, lin.frame()) {
            // The common case, damping along the spring's own direction: both blocks are
            // a I + b u u^T, so the pair's block is too, written from six products.
            let transverse = Self::transverse(s, l, lin);
            // A products-only pass (a Rosenbrock stage's K w) needs no force.
            if !lin.products_only() {
                let dv = st.v[s.i] - st.v[s.j];
                let fe = if s.rest == 0.0 {
                    -d * s.k
                } else {
                    -u * (s.k * (l - s.rest))
                };
                let fi = fe - u * (s.damping * dv.dot(&u));
                lin.add_force(s.i, s.j, fi);
            }
            // kx = -k ((1 - t) u u^T + t I), dvv = -c u u^T.
            let axis = Axis {
                u,
                kt: -s.k * transverse,
                ku: -s.k * (1.0 - transverse),
            };
            lin.pair_axis(s.i, s.j, slots, &u, axis.kt, axis.ku, -s.damping);
            return Some(axis);
        }
        // The damping's direction: at the frame when one is given (Linearization::frame).
        let ud = match lin.frame() {
            Some(frame) => direction(s, frame).2,
            None => u,
        };
        let (fe, kx) = match u {
            Some(u) => {
                let uu = outer(&u);
                // Under compression the exact Hessian's transverse eigenvalue k (1 - L/l)
                // is negative. Projected to 0 it keeps the system matrix SPD; with an
                // inertia share it is kept as far as the ends' inertia allows.
                let transverse = Self::transverse(s, l, lin);
                let kx = -(uu + (Mat3::identity() - uu) * transverse) * s.k;
                let f = if s.rest == 0.0 {
                    -d * s.k
                } else {
                    -u * (s.k * (l - s.rest))
                };
                (f, kx)
            }
            // Coincident ends: only a zero-length spring has a (linear) force there.
            None if s.rest == 0.0 => (-d * s.k, Mat3::from_diagonal_element(-s.k)),
            None => (Vec3::zeros(), Mat3::zeros()),
        };
        let (fd, dvv) = match ud {
            Some(ud) if s.damping != 0.0 => {
                let dv = st.v[s.i] - st.v[s.j];
                (-ud * (s.damping * dv.dot(&ud)), outer(&ud) * -s.damping)
            }
            _ => (Vec3::zeros(), Mat3::zeros()),
        };
        lin.add_force(s.i, s.j, fe + fd);
        lin.pair_xv(s.i, s.j, slots, &kx, &dvv);
        None
    }

    /// `linearize_one` out of line, for the springs a replay recomputes (rare: no
    /// direction).
    #[inline(never)]
    fn linearize_general(s: &Spring, slots: &PairSlots, st: &State, lin: &mut Linearization) {
        Self::linearize_one(s, slots, st, lin);
    }

    /// A products-only pass replaying the kept axes: the product of `pair_axis` with the
    /// assembly's u, kt and ku (the same arithmetic, so the same bits); the springs the
    /// assembly took on the general path are recomputed. False (nothing done) when the kept
    /// linearisation is not of this state, cx, cv and projection.
    fn replay(&self, st: &State, lin: &mut Linearization) -> bool {
        let kept = self.kept.borrow();
        let fits = kept.stamp == Some(Stamp::of(st, lin)) && kept.axes.len() == self.springs.len();
        debug_assert!(
            fits,
            "a replay of the springs' linearisation that follows no assembly keeping it at \
             this state, cx, cv and projection"
        );
        if !fits {
            return false;
        }
        for ((s, slots), a) in self.springs.iter().zip(&self.slots).zip(&kept.axes) {
            if a.u == GENERAL.u {
                Self::linearize_general(s, slots, st, lin);
                continue;
            }
            #[cfg(debug_assertions)]
            {
                let (_, l, u) = direction(s, &st.x);
                let transverse = Self::transverse(s, l, lin);
                let fresh = Axis {
                    u: u.unwrap_or(GENERAL.u),
                    kt: -s.k * transverse,
                    ku: -s.k * (1.0 - transverse),
                };
                debug_assert!(
                    fresh.bits() == a.bits(),
                    "a replayed spring ({}, {}) differs from its linearisation at this state: \
                     kept {a:?}, now {fresh:?}",
                    s.i,
                    s.j
                );
            }
            lin.pair_axis(s.i, s.j, slots, &a.u, a.kt, a.ku, -s.damping);
        }
        true
    }

    /// The transverse stiffness of a spring of length l as a fraction of k (its exact value
    /// 1 - L/l, negative under compression, as the projection keeps it).
    #[inline]
    fn transverse<L: PairSink>(s: &Spring, l: f64, lin: &L) -> f64 {
        // Under compression the exact Hessian's transverse eigenvalue k (1 - L/l) is
        // negative. Projected to 0 it keeps the system matrix SPD; with an inertia share it
        // is kept as far as the ends' inertia allows.
        let exact = 1.0 - s.rest / l;
        match lin.projection() {
            Projection::Clamp => exact.max(0.0),
            Projection::Share(share) => {
                exact.max(-keepable(share[s.i], share[s.j], -lin.cx(), s.k))
            }
            Projection::Exact => exact,
        }
    }

    /// Force on particle i (f_j is its negative).
    fn force(s: &Spring, st: &State) -> Vec3 {
        Self::force_and_length(s, st).0
    }

    /// The spring's force and its length |x_i - x_j|.
    #[inline(always)]
    fn force_and_length(s: &Spring, st: &State) -> (Vec3, f64) {
        let (d, l, u) = direction(s, &st.x);
        if s.rest == 0.0 {
            // A zero-length spring is linear: f = -k d, defined even when l = 0.
            let dv = st.v[s.i] - st.v[s.j];
            let f = -d * s.k - u.map_or(Vec3::zeros(), |u| u * (s.damping * dv.dot(&u)));
            return (f, l);
        }
        let f = match u {
            Some(u) => {
                let dv = st.v[s.i] - st.v[s.j];
                -u * (s.k * (l - s.rest) + s.damping * dv.dot(&u))
            }
            None => Vec3::zeros(),
        };
        (f, l)
    }
}

/// Scenes with fewer springs than this assemble them on one thread even with two: a spring
/// costs about 300 instructions, so 2048 springs are about 150 us, against the few
/// microseconds of a handoff.
pub const SPLIT_SPRINGS: usize = 2048;

/// An assembly's buffers shared by the two threads of [`Springs::linearize_two`].
///
/// Why the bits are the one thread's: each thread walks, in order, the springs with an end
/// among its particles (the first half of the particles are thread 0's; the runs of them
/// planned at bind, [`Halves`]), writing only its own entries ([`Half`]): a particle's force,
/// (df/dx) w and diagonal block by the particle's owner, a pair's block (and its kept axis)
/// by the owner of its lower-numbered particle. So every entry gets the adds of the one-
/// thread walk, in its order, from one thread; the springs that join the two halves (a
/// band about two grid rows wide on a cloth) are linearised by both.
struct TwoThreads<'a> {
    f: *mut Vec3,
    dfdx_w: *mut Vec3,
    n: usize,
    blocks: *mut Sym3,
    blocks_len: usize,
    axes: *mut Axis,
    cx: f64,
    cv: f64,
    w: Option<&'a [Vec3]>,
    frame: Option<&'a [Vec3]>,
    projection: Projection<'a>,
    /// Particles below `mid` are thread 0's.
    mid: usize,
}

// SAFETY: the threads write disjoint entries through the pointers (the ownership above) and
// read only the shared, unchanging `w`, `frame` and `projection`.
unsafe impl Sync for TwoThreads<'_> {}

impl<'a> TwoThreads<'a> {
    /// `lin`'s buffers and the kept axes (null: not kept), for a state of `n` particles.
    ///
    /// # Safety
    /// While the result lives, `lin`'s force, product and matrix buffers and `axes` (one
    /// per spring, or null) must be used through it only, and must outlive it.
    unsafe fn of(lin: &mut Linearization<'a>, axes: *mut Axis, n: usize) -> Self {
        assert!(lin.f.len() == n && (lin.w.is_none() || lin.dfdx_w.len() == n));
        let (blocks, blocks_len) = lin.matrix.stored_blocks_ptr();
        TwoThreads {
            f: lin.f.as_mut_ptr(),
            dfdx_w: lin.dfdx_w.as_mut_ptr(),
            n,
            blocks,
            blocks_len,
            axes,
            cx: lin.cx,
            cv: lin.cv,
            w: lin.w,
            frame: lin.frame,
            projection: lin.projection,
            mid: n / 2,
        }
    }
}

/// The buffers of a two-thread force pass (`add_force_and_potential_two`).
struct ForcePass {
    f: *mut Vec3,
    n: usize,
    energies: *mut f64,
    /// Particles below `mid` are thread 0's.
    mid: usize,
}

// SAFETY: the threads write disjoint entries (an end's force by its owner, a spring's energy
// by its pair's owner).
unsafe impl Sync for ForcePass {}

/// One thread's view of a two-thread assembly ([`TwoThreads`]): it writes an entry only if
/// it owns the index written ([`Half::owns`]).
struct Half<'t, 'a> {
    two: &'t TwoThreads<'a>,
    /// This thread (0 or 1).
    me: usize,
}

impl Half<'_, '_> {
    /// Whether particle `p`'s entries (its force, product and diagonal block) are this
    /// thread's; a pair's are its lower particle's owner's.
    #[inline(always)]
    fn owns(&self, p: usize) -> bool {
        usize::from(p >= self.two.mid) == self.me
    }
}

impl PairSink for Half<'_, '_> {
    #[inline(always)]
    fn cx(&self) -> f64 {
        self.two.cx
    }
    #[inline(always)]
    fn cv(&self) -> f64 {
        self.two.cv
    }
    #[inline(always)]
    fn w(&self) -> Option<&[Vec3]> {
        self.two.w
    }
    #[inline(always)]
    fn frame(&self) -> Option<&[Vec3]> {
        self.two.frame
    }
    #[inline(always)]
    fn projection(&self) -> Projection<'_> {
        self.two.projection
    }
    #[inline(always)]
    fn products_only(&self) -> bool {
        false
    }
    #[inline(always)]
    fn add_force(&mut self, i: usize, j: usize, fi: Vec3) {
        let t = self.two;
        assert!(i < t.n && j < t.n);
        // SAFETY: in bounds; an end's force is written by its owner alone (ownership taken
        // from the index written, as in `add_pair`).
        unsafe {
            if self.owns(i) {
                *t.f.add(i) += fi;
            }
            if self.owns(j) {
                *t.f.add(j) -= fi;
            }
        }
    }
    #[inline(always)]
    fn add_pair(&mut self, slots: &PairSlots, b: &Sym3) {
        let t = self.two;
        let (ii, jj, pair) = (slots.ii as usize, slots.jj as usize, slots.pair as usize);
        assert!(ii < t.blocks_len && jj < t.blocks_len && pair < t.blocks_len);
        // Ownership from the slots themselves (diagonal block ii is particle ii's; the pair
        // block is the pair's alone), not from the spring's ends: those are the same for a
        // bound spring, and a spring edited after its bind cannot make two threads write
        // one block.
        // SAFETY: in bounds; a diagonal block is written by its particle's owner alone, a
        // pair's by the owner of its lower-numbered particle (as `BlockMatrix::add_pair`).
        unsafe {
            if self.owns(ii) {
                *t.blocks.add(ii) += b;
            }
            if self.owns(jj) {
                *t.blocks.add(jj) += b;
            }
            if self.owns(ii.min(jj)) {
                let p = t.blocks.add(pair);
                if slots.first {
                    *p = *b;
                } else {
                    *p += b;
                }
            }
        }
    }
    #[inline(always)]
    fn add_product(&mut self, i: usize, j: usize, kw: Vec3) {
        let t = self.two;
        assert!(i < t.n && j < t.n);
        // SAFETY: in bounds (`TwoThreads::of` checked the length); an end's product is
        // written by its owner alone (ownership from the index written).
        unsafe {
            if self.owns(i) {
                *t.dfdx_w.add(i) += kw;
            }
            if self.owns(j) {
                *t.dfdx_w.add(j) -= kw;
            }
        }
    }
}

impl Effect for Springs {
    fn name(&self) -> &'static str {
        "springs"
    }

    fn add_force(&self, st: &State, f: &mut [Vec3]) {
        for s in &self.springs {
            let fi = Self::force(s, st);
            f[s.i] += fi;
            f[s.j] -= fi;
        }
    }

    /// One pass: each spring's length serves its force and its energy. The sum runs in the
    /// springs' order from the same start as [`Springs::potential`]'s, so it is that sum.
    fn add_force_and_potential(&self, st: &State, f: &mut [Vec3]) -> f64 {
        // -0.0: where `Iterator::sum` of f64 starts.
        let mut energy = -0.0;
        for s in &self.springs {
            let (fi, l) = Self::force_and_length(s, st);
            f[s.i] += fi;
            f[s.j] -= fi;
            energy += 0.5 * s.k * (l - s.rest).powi(2);
        }
        energy
    }

    /// The springs' forces on two threads, each spring's energy by the owner of its pair
    /// (as in [`TwoThreads`]), then summed on this thread in the springs' order: the sum
    /// of [`Springs::potential`], bit for bit. Fewer than [`SPLIT_SPRINGS`] springs (or
    /// no bind yet): on this thread.
    fn add_force_and_potential_two(&self, st: &State, f: &mut [Vec3], helper: &mut Helper) -> f64 {
        let mut energies = self.energies.borrow_mut();
        if energies.len() != self.springs.len() || !self.halves.planned_for(st.len(), self.springs.len()) {
            drop(energies);
            return self.add_force_and_potential(st, f);
        }
        assert!(f.len() == st.len());
        let out = ForcePass {
            f: f.as_mut_ptr(),
            n: f.len(),
            energies: energies.as_mut_ptr(),
            mid: st.len() / 2,
        };
        // The closure takes the whole struct (Sync), not its pointer fields one by one.
        let (out, springs, halves) = (&out, &self.springs[..], &self.halves);
        let half = |me: usize| {
            let owner = |p: usize| usize::from(p >= out.mid);
            let walk = halves.runs[me].iter().flat_map(|&(a, b)| a as usize..b as usize);
            for (k, s) in walk.map(|k| (k, &springs[k])) {
                let (i, j) = (owner(s.i) == me, owner(s.j) == me);
                if !(i || j) {
                    continue;
                }
                let (fi, l) = Self::force_and_length(s, st);
                assert!(s.i < out.n && s.j < out.n);
                // SAFETY: in bounds; an end's force is written by its owner alone, a
                // spring's energy by the owner of its lower end (`energies` has one a
                // spring, borrowed above for the whole join).
                unsafe {
                    if i {
                        *out.f.add(s.i) += fi;
                    }
                    if j {
                        *out.f.add(s.j) -= fi;
                    }
                    if owner(s.i.min(s.j)) == me {
                        out.energies.add(k).write(0.5 * s.k * (l - s.rest).powi(2));
                    }
                }
            }
        };
        helper.join(|| half(0), &|| half(1));
        // -0.0: where `Iterator::sum` of f64 starts, as in `add_force_and_potential`.
        let mut energy = -0.0;
        for e in energies.iter() {
            energy += e;
        }
        energy
    }

    /// An assembly's springs on two threads, to the bits of one ([`TwoThreads`]); a
    /// products pass, or a scene of fewer than [`SPLIT_SPRINGS`] springs, on this one.
    fn linearize_two(&self, st: &State, lin: &mut Linearization, helper: &mut Helper) {
        if lin.products_only || !self.halves.planned_for(st.len(), self.springs.len()) {
            return self.linearize(st, lin);
        }
        assert!(
            self.slots.len() == self.springs.len(),
            "a spring assembly before its bind"
        );
        let mut kept = self.kept.borrow_mut();
        let keep = lin.reuse == Reuse::Keep && kept.axes.len() == self.springs.len();
        kept.stamp = keep.then(|| Stamp::of(st, lin));
        let axes = if keep {
            kept.axes.as_mut_ptr()
        } else {
            std::ptr::null_mut()
        };
        // SAFETY: `lin` and `kept` are borrowed for this whole function and used only
        // through `two` until the join below returns; `two` is dropped at its end.
        let two = unsafe { TwoThreads::of(lin, axes, st.len()) };
        let (springs, all_slots, halves) = (&self.springs[..], &self.slots[..], &self.halves);
        let half = |me: usize| {
            let walk = halves.runs[me].iter().flat_map(|&(a, b)| a as usize..b as usize);
            for (k, (s, slots)) in walk.map(|k| (k, (&springs[k], &all_slots[k]))) {
                let mut out = Half { two: &two, me };
                if !(out.owns(s.i) || out.owns(s.j)) {
                    continue;
                }
                let axis = Self::linearize_one(s, slots, st, &mut out);
                if out.owns(s.i.min(s.j)) && keep {
                    // SAFETY: spring k's axis is written by its pair's owner alone, and
                    // `kept.axes` (borrowed above, for the whole join) has one a spring.
                    unsafe { two.axes.add(k).write(axis.unwrap_or(GENERAL)) };
                }
            }
        };
        helper.join(|| half(0), &|| half(1));
    }

    fn linearize(&self, st: &State, lin: &mut Linearization) {
        if lin.products_only && lin.reuse == Reuse::Replay && self.replay(st, lin) {
            return;
        }
        // An assembly keeps its axes when asked to, and otherwise forgets the kept ones; a
        // products pass leaves them alone.
        let mut kept = (!lin.products_only).then(|| self.kept.borrow_mut());
        let axes: &mut [Axis] = match kept.as_deref_mut() {
            Some(kept) => {
                let keep = lin.reuse == Reuse::Keep && kept.axes.len() == self.springs.len();
                kept.stamp = keep.then(|| Stamp::of(st, lin));
                if keep {
                    &mut kept.axes
                } else {
                    &mut []
                }
            }
            None => &mut [],
        };
        for (k, (s, slots)) in self.springs.iter().zip(&self.slots).enumerate() {
            let axis = Self::linearize_one(s, slots, st, lin);
            if let Some(a) = axes.get_mut(k) {
                *a = axis.unwrap_or(GENERAL);
            }
        }
    }

    fn dissipation(&self, st: &State, frame: &[Vec3]) -> f64 {
        self.springs
            .iter()
            .filter(|s| s.damping != 0.0)
            .filter_map(|s| {
                let u = direction(s, frame).2?;
                let dv = st.v[s.i] - st.v[s.j];
                Some(0.5 * s.damping * dv.dot(&u).powi(2))
            })
            .sum()
    }

    fn potential(&self, st: &State) -> f64 {
        self.springs
            .iter()
            .map(|s| {
                let l = (st.x[s.i] - st.x[s.j]).norm();
                0.5 * s.k * (l - s.rest).powi(2)
            })
            .sum()
    }

    fn couplings(&self, out: &mut Vec<(u32, u32)>) {
        out.extend(self.springs.iter().map(|s| (s.i as u32, s.j as u32)));
    }

    fn bind(&mut self, m: &mut BlockMatrix) {
        // Every assembly writes every spring's pair (pair_axis or pair_xv, zeros included).
        self.slots = self
            .springs
            .iter()
            .map(|s| m.claim_pair(s.i as u32, s.j as u32))
            .collect();
        // Room for an assembly's axes now, so that the steady-state step allocates nothing.
        *self.kept.get_mut() = Kept {
            axes: vec![GENERAL; self.springs.len()],
            stamp: None,
        };
        // And for the two-thread passes (used or not: a scene does not know its threads).
        let split = self.springs.len() >= SPLIT_SPRINGS && self.springs.len() <= u32::MAX as usize;
        *self.energies.get_mut() = if split {
            vec![0.0; self.springs.len()]
        } else {
            Vec::new()
        };
        self.halves = if split {
            Halves::of(&self.springs, m.dim())
        } else {
            Halves::default()
        };
    }

    fn rates(&self, st: &State) -> Rates {
        self.springs.iter().fold(Rates::default(), |r, s| {
            let inv_m = 1.0 / st.mass[s.i] + 1.0 / st.mass[s.j];
            r.max(Rates {
                stiffness: s.k * inv_m,
                damping: s.damping * inv_m,
                // Both ends move: the pair's stiffness as its particles feel it.
                spring_constant: 2.0 * s.k,
            })
        })
    }
}
