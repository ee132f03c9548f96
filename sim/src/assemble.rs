//! Assembly of the implicit step's linear system.
//!
//! For an implicit step with unknown v1 and x1 = x_hat + gamma v1 (backward Euler: gamma = h,
//! x_hat = x0; BDF2: gamma = 2h/3), linearised about (x, v):
//!   A = M - gamma df/dv - gamma^2 df/dx,
//! and the effects also give f(x, v) and, when asked, (df/dx) w for the right-hand side.
//! One pass over the effects fills all three (a fused assembly): no effect is visited twice.

use super::effects::{EffectSet, Linearization, Projection, Reuse};
use super::matrix::BlockMatrix;
use super::solve::helper::Helper;
use super::{State, Vec3};

/// Fills `matrix` with A, `f` with the force and, if `w` is given, `dfdx_w` with (df/dx) w.
/// `frame`: the positions the damping forces take their geometry from (None: `s.x`; see
/// [`Linearization::frame`]); `projection`: see [`Projection`]. `reuse`: [`Reuse::Keep`]
/// to keep the linearisation for [`dfdx_product`]s that replay it, [`Reuse::Fresh`]
/// otherwise (`Replay` is for products passes only).
#[allow(clippy::too_many_arguments)]
pub fn assemble(
    effects: &EffectSet,
    s: &State,
    gamma: f64,
    w: Option<&[Vec3]>,
    frame: Option<&[Vec3]>,
    projection: Projection,
    reuse: Reuse,
    matrix: &mut BlockMatrix,
    f: &mut [Vec3],
    dfdx_w: &mut [Vec3],
) {
    assemble_on(
        effects, s, gamma, w, frame, projection, reuse, matrix, f, dfdx_w, None,
    );
}

/// [`assemble`], with a helper on two threads where the effects can share their part
/// ([`EffectSet::linearize_on`]: the springs), to the same bits.
#[allow(clippy::too_many_arguments)]
pub fn assemble_on(
    effects: &EffectSet,
    s: &State,
    gamma: f64,
    w: Option<&[Vec3]>,
    frame: Option<&[Vec3]>,
    projection: Projection,
    reuse: Reuse,
    matrix: &mut BlockMatrix,
    f: &mut [Vec3],
    dfdx_w: &mut [Vec3],
    helper: Option<&mut Helper>,
) {
    debug_assert!(
        reuse != Reuse::Replay,
        "an assembly computes its linearisation"
    );
    matrix.reset_to_mass(&s.mass);
    f.fill(Vec3::zeros());
    dfdx_w.fill(Vec3::zeros());
    let mut lin = Linearization {
        f,
        matrix,
        cx: -gamma * gamma,
        cv: -gamma,
        w,
        dfdx_w,
        frame,
        projection,
        products_only: false,
        reuse,
    };
    effects.linearize_on(s, &mut lin, helper);
}

/// (df/dx)(s) w into `dfdx_w`, the matrix left as it is (a Rosenbrock stage's right-hand
/// side needs the product with the step's Jacobian for a new w while the stages share the
/// assembled matrix). `f` is scratch (the effects may add their force at `s` to it, or skip
/// it: springs, gravity, constant forces and air drag do). The Jacobian is the one
/// [`assemble`] puts into the matrix with the same `gamma` and `projection` at the same
/// state.
///
/// `replay`: the pass follows an [`assemble`] with [`Reuse::Keep`] at this same state `s`
/// (unchanged since), `gamma` and `projection`, with no other assembly in between (a
/// Rosenbrock step's stages after its one assembly at y0): the springs then replay the
/// direction and coefficients that assembly computed for each spring instead of recomputing
/// them, which gives the same products bit for bit. Checked cheaply (gamma, the projection
/// and the state's buffer: a mismatch recomputes, and fails a debug assertion); debug builds
/// also recompute each replayed spring and compare. `false`: everything from `s`.
#[allow(clippy::too_many_arguments)]
pub fn dfdx_product(
    effects: &EffectSet,
    s: &State,
    gamma: f64,
    w: &[Vec3],
    projection: Projection,
    replay: bool,
    matrix: &mut BlockMatrix,
    f: &mut [Vec3],
    dfdx_w: &mut [Vec3],
) {
    f.fill(Vec3::zeros());
    dfdx_w.fill(Vec3::zeros());
    let mut lin = Linearization {
        f,
        matrix,
        cx: -gamma * gamma,
        cv: -gamma,
        w: Some(w),
        dfdx_w,
        frame: None,
        projection,
        products_only: true,
        reuse: if replay { Reuse::Replay } else { Reuse::Fresh },
    };
    effects.linearize(s, &mut lin);
}
