//! Effects: the forces a scene calls for, one module each, all behind [`Effect`].
//!
//! An effect gives its force f(x, v), its Jacobians df/dx and df/dv as 3x3 blocks (added into
//! the system matrix through [`Linearization`]), its potential energy, and the stiffness and
//! damping rates that bound an explicit integrator's step.
//!
//! Each effect's file also owns its part of the scene format: its `Spec` (the serde schema
//! of `[effects.<key>]`, each field documented with its unit, default and effect, the defaults
//! in the spec's one `Default` impl), and its [`Schema`] impl (validation against the scene,
//! and the build of the effect). The registry at the end of this file lists every effect in
//! one line: its scene key, its module and what the key holds. The key is the effect's
//! [`Effect::name`]. Adding an effect is adding its file and its registry line (and its row in
//! docs/scenes.md, which a test checks).

use serde::{Deserialize, Serialize};

use super::matrix::{BlockMatrix, PairSlots, Sym3};
use super::solve::helper::Helper;
use super::state::State;
use super::{Mat3, Vec3};

/// The fastest rates an effect imposes, for the explicit step limit.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Rates {
    /// Largest stiffness over mass, k/m (1/s^2): the square of the fastest oscillation.
    pub stiffness: f64,
    /// Largest damping over mass, c/m (1/s): the fastest decay.
    pub damping: f64,
    /// Largest stiffness of any one coupling as its particles feel it (N/m), whatever the
    /// masses: k for a coupling to a fixed point (anchor, line, ground), 2k for a pair spring
    /// (both ends move; so with equal masses m it is `stiffness` times m). With the positions'
    /// resolution it sets the rounding floor of the energy, which `stiffness` times a mass
    /// would overstate by the scene's mass ratio.
    pub spring_constant: f64,
}

impl Rates {
    pub fn max(self, o: Rates) -> Rates {
        Rates {
            stiffness: self.stiffness.max(o.stiffness),
            damping: self.damping.max(o.damping),
            spring_constant: self.spring_constant.max(o.spring_constant),
        }
    }
}

/// `Any` so that a reader can find an effect by its type ([`EffectSet::find`]) instead of by
/// its name.
pub trait Effect: Send + std::any::Any {
    /// The effect's name: its key under `[effects]` in a scene file (the registry's test
    /// holds every effect to it).
    fn name(&self) -> &'static str;

    /// Adds the force at (x, v) into `f`.
    fn add_force(&self, s: &State, f: &mut [Vec3]);

    /// Adds the force, and `cx df/dx + cv df/dv` into the matrix, and optionally df/dx w.
    fn linearize(&self, s: &State, lin: &mut Linearization);

    /// [`Effect::linearize`] with a second thread to share it, to the same bits (the
    /// springs share an assembly's springs: spring.rs); by default on this thread alone.
    fn linearize_two(&self, s: &State, lin: &mut Linearization, _helper: &mut Helper) {
        self.linearize(s, lin);
    }

    /// Potential energy at x (0 for dissipative or non-conservative effects).
    fn potential(&self, _s: &State) -> f64 {
        0.0
    }

    /// [`Effect::add_force`], returning [`Effect::potential`] at the same state, bit for
    /// bit. An effect whose two passes share their geometry (the springs: each spring's
    /// length) overrides it to make one pass.
    fn add_force_and_potential(&self, s: &State, f: &mut [Vec3]) -> f64 {
        self.add_force(s, f);
        self.potential(s)
    }

    /// [`Effect::add_force_and_potential`] with a second thread to share it, to the same
    /// bits (the springs share theirs: spring.rs); by default on this thread alone.
    fn add_force_and_potential_two(&self, s: &State, f: &mut [Vec3], _helper: &mut Helper) -> f64 {
        self.add_force_and_potential(s, f)
    }

    /// A magnitude of the potential's terms, sum |U_term|, for rounding floors: what the
    /// computed potential is accurate to a few eps of. The default, |U|, is right for sums of
    /// non-negative terms; a linear potential (gravity, constant forces) overrides it.
    fn potential_magnitude(&self, s: &State) -> f64 {
        self.potential(s).abs()
    }

    /// The work the effect's linear potential can have done since the positions `reference`:
    /// sum |F_i . (x_i - reference_i)| for a constant force F_i (gravity, constant forces),
    /// 0 for every other effect. The guards' energy scale grows by it, so that energy an
    /// explicit integrator legitimately converts (a falling particle) is not called a
    /// blow-up, while a blow-up's own kinetic energy does not widen the scale.
    fn work_scale(&self, _s: &State, _reference: &[Vec3]) -> f64 {
        0.0
    }

    /// The dissipation potential D(v) = 1/2 v^T C v of the effect's damping forces
    /// f_d = -C v, with C taken at the positions `frame` (the start of the implicit step):
    /// the damping part of the incremental potential backward Euler minimises. 0 for an
    /// effect without damping. Consistent with [`Effect::linearize`] given the same frame.
    fn dissipation(&self, _s: &State, _frame: &[Vec3]) -> f64 {
        0.0
    }

    /// Off-diagonal couplings (i, j) this effect's Jacobians need. Diagonals always exist.
    fn couplings(&self, _out: &mut Vec<(u32, u32)>) {}

    /// Called once the matrix structure exists: look up and keep the slots of the blocks. An
    /// effect that writes a pair in every assembly claims it ([`BlockMatrix::claim_pair`]).
    fn bind(&mut self, _m: &mut BlockMatrix) {}

    fn rates(&self, _s: &State) -> Rates {
        Rates::default()
    }
}

/// What the effects write into while the system is assembled.
///
/// Every block an effect hands over (k and d below) must be exactly symmetric, mirrored
/// entries equal to the bit: the matrix keeps six values a block ([`Sym3`]), and debug
/// builds (the README's test run) check each block. A Jacobian of a conservative force
/// (a Hessian) and a damping matrix are symmetric in exact arithmetic; build them from
/// symmetric pieces (multiples of I, of u u^T, of I - u u^T) so that they stay so.
pub struct Linearization<'a> {
    pub f: &'a mut [Vec3],
    pub matrix: &'a mut BlockMatrix,
    /// Scale of df/dx in the matrix (the implicit step uses -h^2).
    pub cx: f64,
    /// Scale of df/dv in the matrix (the implicit step uses -h).
    pub cv: f64,
    /// The matrix is left alone: a pass for the product (df/dx) w only
    /// ([`crate::assemble::dfdx_product`]), with the Jacobian `cx`, `cv` and `projection`
    /// would put into the matrix; an effect may leave `f` alone then (the caller does not
    /// read it).
    pub products_only: bool,
    /// When set, (df/dx) w is accumulated into `dfdx_w`.
    pub w: Option<&'a [Vec3]>,
    pub dfdx_w: &'a mut [Vec3],
    /// The positions a damping force takes its geometry from (a spring's direction, whether
    /// a particle touches the ground). None: the state's own positions. The Newton solve of
    /// an implicit step passes the step's start, so that the damping force is -C(x0) v, the
    /// gradient of [`Effect::dissipation`], and the step stays a minimisation.
    pub frame: Option<&'a [Vec3]>,
    /// What an effect does with a negative eigenvalue of its exact Hessian (a compressed
    /// spring's transverse one).
    pub projection: Projection<'a>,
    /// Whether the pass keeps its linearisation for later products passes, or replays the
    /// one kept ([`Reuse`]). [`Reuse::Replay`] is only for a products-only pass that follows
    /// a [`Reuse::Keep`] assembly at the same state, `cx`, `cv` and `projection`, with no
    /// other assembly in between ([`crate::assemble::dfdx_product`]): the effects then
    /// take what the assembly computed as the Jacobian at this state.
    pub reuse: Reuse,
}

/// What a pass may keep of an effect's linearisation, or take from a kept one.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Reuse {
    /// Everything from the state; an assembly forgets what an earlier one kept.
    Fresh,
    /// An assembly that keeps the parts of its linearisation a products pass needs (the
    /// springs: per spring its direction u and its coefficients kt, ku at the state).
    Keep,
    /// A products-only pass at the state, `cx`, `cv` and `projection` of the last assembly,
    /// which was a [`Reuse::Keep`] one: the effects replay what it kept instead of
    /// recomputing it, with the same arithmetic (the same results, bit for bit). The caller
    /// promises the state did not change; the springs check `cx`, the projection and the
    /// state's buffer (a mismatch recomputes, and fails a debug assertion), and in debug
    /// builds recompute every replayed spring and compare.
    Replay,
}

/// How the effects' Hessians enter the system matrix.
#[derive(Clone, Copy, Debug)]
pub enum Projection<'a> {
    /// Negative eigenvalues projected to 0: the matrix is SPD at any stiffness (the seed's
    /// linearised step).
    Clamp,
    /// Negative eigenvalues kept as far as the particles' inertia carries them: per
    /// particle, its mass over the number of pair couplings it has (kg), the share of its
    /// inertia a pair effect may set against a negative eigenvalue and keep the matrix
    /// positive definite (see `spring.rs`).
    Share(&'a [f64]),
    /// The exact Hessian, which may be indefinite: Newton's first choice (quadratic
    /// convergence), left for `Share` when the solve finds no descent direction.
    Exact,
}

impl Linearization<'_> {
    /// df_i/dx_i = k (a block on particle i only).
    pub fn diag_x(&mut self, i: usize, k: &Mat3) {
        if !self.products_only {
            *self.matrix.diag_mut(i) += Sym3::of(&(k * self.cx));
        }
        if let Some(w) = self.w {
            self.dfdx_w[i] += k * w[i];
        }
    }

    /// df_i/dv_i = d.
    pub fn diag_v(&mut self, i: usize, d: &Mat3) {
        if !self.products_only {
            *self.matrix.diag_mut(i) += Sym3::of(&(d * self.cv));
        }
    }

    /// A pair interaction with df_i/dx_i = k = df_j/dx_j and df_i/dx_j = -k = df_j/dx_i.
    pub fn pair_x(&mut self, i: usize, j: usize, slots: &PairSlots, k: &Mat3) {
        if !self.products_only {
            self.pair(slots, &Sym3::of(&(k * self.cx)));
        }
        if let Some(w) = self.w {
            let kw = k * (w[i] - w[j]);
            self.dfdx_w[i] += kw;
            self.dfdx_w[j] -= kw;
        }
    }

    /// +b at ii and jj, -b at ij and ji: the one pattern a pair writes, which lets the
    /// matrix keep a pair's block once (matrix.rs).
    #[inline]
    fn pair(&mut self, slots: &PairSlots, b: &Sym3) {
        self.matrix.add_pair(slots, b);
    }
}

/// Where a pair effect's linearisation goes: a [`Linearization`], or one thread's share of
/// one in a two-thread assembly (spring.rs), which writes only its own particles' entries.
/// A pair's arithmetic (`pair_axis`, `pair_xv`) is written once, here, over the three
/// writes each kind of sink makes its own way.
pub trait PairSink {
    fn cx(&self) -> f64;
    fn cv(&self) -> f64;
    fn w(&self) -> Option<&[Vec3]>;
    /// [`Linearization::frame`].
    fn frame(&self) -> Option<&[Vec3]>;
    fn projection(&self) -> Projection<'_>;
    /// [`Linearization::products_only`].
    fn products_only(&self) -> bool;
    /// f_i += fi, f_j -= fi.
    fn add_force(&mut self, i: usize, j: usize, fi: Vec3);
    /// +b at ii and jj, -b at ij and ji ([`BlockMatrix::add_pair`]).
    fn add_pair(&mut self, slots: &PairSlots, b: &Sym3);
    /// (df/dx w)_i += kw, (df/dx w)_j -= kw.
    fn add_product(&mut self, i: usize, j: usize, kw: Vec3);

    /// A pair interaction in both x (df_i/dx_i = k = df_j/dx_j, df_i/dx_j = -k = df_j/dx_i)
    /// and v (block d), written once.
    #[inline(always)]
    fn pair_xv(&mut self, i: usize, j: usize, slots: &PairSlots, k: &Mat3, d: &Mat3) {
        if !self.products_only() {
            self.add_pair(slots, &Sym3::of(&(k * self.cx() + d * self.cv())));
        }
        if let Some(kw) = self.w().map(|w| k * (w[i] - w[j])) {
            self.add_product(i, j, kw);
        }
    }

    /// A pair interaction along a unit axis u: df/dx = kt I + ku u u^T (as k in `pair_xv`),
    /// df/dv = dv u u^T. The block is built from the six products u_r u_c, so it is exactly
    /// symmetric, and (df/dx) w takes one dot product.
    #[allow(clippy::too_many_arguments)]
    #[inline(always)]
    fn pair_axis(
        &mut self,
        i: usize,
        j: usize,
        slots: &PairSlots,
        u: &Vec3,
        kt: f64,
        ku: f64,
        dv: f64,
    ) {
        if !self.products_only() {
            let (cx, cv) = (self.cx(), self.cv());
            let (a, b) = (kt * cx, ku * cx + dv * cv);
            let (xx, yy, zz) = (u.x * u.x * b + a, u.y * u.y * b + a, u.z * u.z * b + a);
            let (xy, xz, yz) = (u.x * u.y * b, u.x * u.z * b, u.y * u.z * b);
            self.add_pair(slots, &Sym3::new(xx, yy, zz, xy, yz, xz));
        }
        let kw = self.w().map(|w| {
            let dw = w[i] - w[j];
            dw * kt + u * (ku * u.dot(&dw))
        });
        if let Some(kw) = kw {
            self.add_product(i, j, kw);
        }
    }
}

impl PairSink for Linearization<'_> {
    #[inline(always)]
    fn cx(&self) -> f64 {
        self.cx
    }
    #[inline(always)]
    fn cv(&self) -> f64 {
        self.cv
    }
    #[inline(always)]
    fn w(&self) -> Option<&[Vec3]> {
        self.w
    }
    #[inline(always)]
    fn frame(&self) -> Option<&[Vec3]> {
        self.frame
    }
    #[inline(always)]
    fn projection(&self) -> Projection<'_> {
        self.projection
    }
    #[inline(always)]
    fn products_only(&self) -> bool {
        self.products_only
    }
    #[inline(always)]
    fn add_force(&mut self, i: usize, j: usize, fi: Vec3) {
        self.f[i] += fi;
        self.f[j] -= fi;
    }
    #[inline(always)]
    fn add_pair(&mut self, slots: &PairSlots, b: &Sym3) {
        self.pair(slots, b);
    }
    #[inline(always)]
    fn add_product(&mut self, i: usize, j: usize, kw: Vec3) {
        self.dfdx_w[i] += kw;
        self.dfdx_w[j] -= kw;
    }
}

/// u u^T for a unit vector u.
pub(crate) fn outer(u: &Vec3) -> Mat3 {
    u * u.transpose()
}

/// The effects of one scene, plus the drags clients apply at run time. Only what the scene
/// lists is here: an absent effect costs nothing, and empty drag lists cost a branch.
pub struct EffectSet {
    pub scene: Vec<Box<dyn Effect>>,
    pub drag_forces: ConstantForces,
    pub drag_springs: MouseSprings,
}

impl EffectSet {
    pub fn new(scene: Vec<Box<dyn Effect>>) -> Self {
        EffectSet {
            scene,
            drag_forces: ConstantForces { forces: Vec::new() },
            drag_springs: MouseSprings::default(),
        }
    }

    fn each(&self) -> impl Iterator<Item = &dyn Effect> {
        let drags: [&dyn Effect; 2] = [&self.drag_forces, &self.drag_springs];
        self.scene.iter().map(|e| &**e).chain(drags)
    }

    pub fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for e in self.each() {
            e.add_force(s, f);
        }
    }

    pub fn linearize(&self, s: &State, lin: &mut Linearization) {
        for e in self.each() {
            e.linearize(s, lin);
        }
    }

    /// [`EffectSet::linearize`], with a helper on two threads where an effect can share its
    /// part ([`Effect::linearize_two`]), to the same bits.
    pub fn linearize_on(&self, s: &State, lin: &mut Linearization, helper: Option<&mut Helper>) {
        match helper {
            None => self.linearize(s, lin),
            Some(h) => {
                for e in self.each() {
                    e.linearize_two(s, lin, h);
                }
            }
        }
    }

    pub fn potential(&self, s: &State) -> f64 {
        self.each().map(|e| e.potential(s)).sum()
    }

    /// [`EffectSet::add_force`], returning [`EffectSet::potential`] at the same state (the
    /// same sum, bit for bit), in one pass where an effect can.
    pub fn add_force_and_potential(&self, s: &State, f: &mut [Vec3]) -> f64 {
        self.each().map(|e| e.add_force_and_potential(s, f)).sum()
    }

    /// [`EffectSet::add_force_and_potential`], with a helper on two threads where an effect
    /// can share its part ([`Effect::add_force_and_potential_two`]), to the same bits.
    pub fn add_force_and_potential_on(
        &self,
        s: &State,
        f: &mut [Vec3],
        helper: Option<&mut Helper>,
    ) -> f64 {
        match helper {
            None => self.add_force_and_potential(s, f),
            Some(h) => self
                .each()
                .map(|e| e.add_force_and_potential_two(s, f, h))
                .sum(),
        }
    }

    pub fn potential_magnitude(&self, s: &State) -> f64 {
        self.each().map(|e| e.potential_magnitude(s)).sum()
    }

    pub fn work_scale(&self, s: &State, reference: &[Vec3]) -> f64 {
        self.each().map(|e| e.work_scale(s, reference)).sum()
    }

    pub fn dissipation(&self, s: &State, frame: &[Vec3]) -> f64 {
        self.each().map(|e| e.dissipation(s, frame)).sum()
    }

    /// The fastest rates of the scene's own effects (drags are bounded separately).
    pub fn rates(&self, s: &State) -> Rates {
        self.scene
            .iter()
            .fold(Rates::default(), |r, e| r.max(e.rates(s)))
    }

    pub fn couplings(&self) -> Vec<(u32, u32)> {
        let mut out = Vec::new();
        for e in &self.scene {
            e.couplings(&mut out);
        }
        out
    }

    /// Binds the scene's effects in their assembly order, every earlier claim released (the
    /// drags write no pairs).
    pub fn bind(&mut self, m: &mut BlockMatrix) {
        m.release_claims();
        for e in &mut self.scene {
            e.bind(m);
        }
    }

    pub fn names(&self) -> Vec<&'static str> {
        self.scene.iter().map(|e| e.name()).collect()
    }

    /// The scene's effect of type `T`, if it has one (each kind appears at most once).
    pub fn find<T: Effect>(&self) -> Option<&T> {
        self.scene
            .iter()
            .find_map(|e| (&**e as &dyn std::any::Any).downcast_ref::<T>())
    }

    /// Every spring of the scene (its own and its cloth's), empty when it has none.
    pub fn springs(&self) -> &[Spring] {
        self.find::<Springs>().map_or(&[], |s| &s.springs)
    }

    /// The penalty line, if the scene has one.
    pub fn penalty(&self) -> Option<&LinePenalty> {
        self.find::<LinePenalty>()
    }

    /// The ground contact plane, if the scene has one.
    pub fn ground(&self) -> Option<&GroundContact> {
        self.find::<GroundContact>()
    }

    /// The scene's anchor springs, empty when it has none.
    pub fn anchors(&self) -> &[Anchor] {
        self.find::<AnchorSprings>().map_or(&[], |a| &a.anchors)
    }
}

// ---- The schema: what a scene's `[effects]` may hold -----------------------------------

/// A value refused by validation: the dotted path of the field, and why.
pub type Refusal = (String, String);

/// What an effect's validation checks its values against.
pub struct Check {
    /// Particles in the scene, listed and generated (the cloth's).
    pub particles: usize,
}

impl Check {
    /// `i` is a particle of the scene. The field's path is formed only on a refusal.
    pub fn index(&self, field: impl FnOnce() -> String, i: usize) -> Result<(), Refusal> {
        if i >= self.particles {
            let n = self.particles;
            Err((
                field(),
                format!("particle {i} is out of range (the scene has {n})"),
            ))
        } else {
            Ok(())
        }
    }
}

/// `v >= 0`.
pub fn non_negative(field: impl FnOnce() -> String, v: f64) -> Result<(), Refusal> {
    if v < 0.0 {
        Err((field(), "must be >= 0".into()))
    } else {
        Ok(())
    }
}

/// `v > 0`.
pub fn positive(field: impl FnOnce() -> String, v: f64) -> Result<(), Refusal> {
    if v <= 0.0 {
        Err((field(), "must be > 0".into()))
    } else {
        Ok(())
    }
}

/// A direction (normalised where it is used): not the zero vector.
pub fn non_zero(field: impl FnOnce() -> String, v: [f64; 3]) -> Result<(), Refusal> {
    if crate::unit(Vec3::from(v)).is_none() {
        Err((field(), "must not be zero".into()))
    } else {
        Ok(())
    }
}

/// What an effect's build takes from the scene.
pub struct Build<'a> {
    /// The initial state: anchor points and rest lengths default to its positions.
    pub state: &'a State,
    /// The springs the scene's generator (the cloth) makes, added after the listed ones.
    pub generated_springs: GeneratedSprings<'a>,
}

/// Springs a generator makes: how many, and a function that appends them (given the initial
/// positions) to a vector with room for them.
pub struct GeneratedSprings<'a> {
    pub count: usize,
    pub append: &'a dyn Fn(&[Vec3], &mut Vec<Spring>),
}

/// How the value under `[effects.<key>]` is checked and built: implemented, in each effect's
/// file, for `Option<Spec>` (a table) or `Vec<Spec>` (an array of tables).
pub trait Schema {
    /// A typical value of the key, in TOML (an inline table, or an array of them): the
    /// registry's tests build every effect from it (its Jacobians, its name, the peer).
    const EXAMPLE: &'static str;

    /// Checks the values against the scene; a refusal names the field under `at`, the key's
    /// dotted path (`effects.<key>`).
    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal>;

    /// The effect, or None when the scene does not list it (an absent effect costs nothing).
    /// An error is out of memory, with the bytes asked for.
    fn build(&self, cx: &Build) -> Result<Option<Box<dyn Effect>>, String>;
}

/// A key of the registry is listed when its table is there or its array is not empty (an
/// unlisted key is left out when a scene is written back to TOML).
pub trait Listed {
    fn is_listed(&self) -> bool;
}

impl<T> Listed for Option<T> {
    fn is_listed(&self) -> bool {
        self.is_some()
    }
}

impl<T> Listed for Vec<T> {
    fn is_listed(&self) -> bool {
        !self.is_empty()
    }
}

fn unlisted<T: Listed>(t: &T) -> bool {
    !t.is_listed()
}

/// A registry entry listing its spec's `Default` once: `Some(default)`, or `[default]`.
pub trait DefaultEntry {
    fn default_entry() -> Self;
}

impl<T: Default> DefaultEntry for Option<T> {
    fn default_entry() -> Self {
        Some(T::default())
    }
}

impl<T: Default> DefaultEntry for Vec<T> {
    fn default_entry() -> Self {
        vec![T::default()]
    }
}

/// Serde's field defaults, taken from a spec's one `Default` impl:
/// `serde_defaults!(defaults: Spec { a: f64 })` writes `mod defaults { fn a() -> f64 }`
/// returning `Spec::default().a`, for `#[serde(default = "defaults::a")]`. (A spec whose
/// every field has a default uses `#[serde(default)]` on the struct instead.)
macro_rules! serde_defaults {
    ($module:ident: $spec:ident { $($field:ident: $ty:ty),* $(,)? }) => {
        mod $module {
            #[allow(unused_imports)]
            use super::*;
            $(
                pub(super) fn $field() -> $ty {
                    <super::$spec as Default>::default().$field
                }
            )*
        }
    };
}
pub(crate) use serde_defaults;

/// The registry: one line per effect, `key: module => what the key holds`. Writes the
/// modules, the `[effects]` table ([`EffectsSpec`], unknown keys refused), its validation and
/// its build. The order is the order the effects are built, validated and summed in: it is
/// part of the results, bit for bit.
macro_rules! registry {
    ($($key:ident: $module:ident => $entry:ty,)*) => {
        $(
            mod $module;
            pub use $module::*;
        )*

        /// `[effects]`: one key per registered effect, each documented in its own file.
        #[derive(Clone, Debug, Default, Deserialize, Serialize)]
        #[serde(deny_unknown_fields)]
        pub struct EffectsSpec {
            $(
                #[serde(default, skip_serializing_if = "unlisted")]
                pub $key: $entry,
            )*
        }

        impl EffectsSpec {
            /// Every registered key, in registry order.
            pub const KEYS: &'static [&'static str] = &[$(stringify!($key)),*];

            /// Every registered key with its [`Schema::EXAMPLE`].
            pub const EXAMPLES: &'static [(&'static str, &'static str)] =
                &[$((stringify!($key), <$entry as Schema>::EXAMPLE)),*];

            /// The keys this scene lists, in registry order.
            pub fn listed(&self) -> Vec<&'static str> {
                let mut out = Vec::new();
                $(
                    if self.$key.is_listed() {
                        out.push(stringify!($key));
                    }
                )*
                out
            }

            /// An `[effects]` table listing `key` alone, with its spec's `Default` once (None
            /// for a key not registered).
            pub fn with_default(key: &str) -> Option<EffectsSpec> {
                let mut e = EffectsSpec::default();
                match key {
                    $(stringify!($key) => e.$key = DefaultEntry::default_entry(),)*
                    _ => return None,
                }
                Some(e)
            }

            /// Every listed effect's values, checked against the scene.
            pub fn validate(&self, cx: &Check) -> Result<(), Refusal> {
                $(self.$key.validate(concat!("effects.", stringify!($key)), cx)?;)*
                Ok(())
            }

            /// The listed effects, and nothing else.
            pub fn build(&self, cx: &Build) -> Result<Vec<Box<dyn Effect>>, String> {
                let mut out: Vec<Box<dyn Effect>> = Vec::new();
                $(out.extend(self.$key.build(cx)?);)*
                Ok(out)
            }
        }
    };
}

registry! {
    gravity: gravity => Option<GravitySpec>,
    air_drag: air_drag => Option<AirDragSpec>,
    anchors: anchor_spring => Vec<AnchorSpec>,
    springs: spring => Vec<SpringSpec>,
    penalty: line_penalty => Option<PenaltySpec>,
    constant_forces: constant_force => Vec<ConstantForceSpec>,
    mouse_springs: mouse_spring => Vec<MouseSpringSpec>,
    ground: ground_contact => Option<GroundSpec>,
}
