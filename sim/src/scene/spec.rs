//! The schema: what a scene file may say, as serde types. The first of the scene's stages
//! (spec, overrides, validate, build: see `mod.rs`).
//!
//! Why here, apart: the types are the format's one definition. Serde refuses what they do not
//! name (`deny_unknown_fields` everywhere), so a misspelt key is an error naming its path, not
//! a silently ignored line. Each field says its unit, default and effect; defaults live in
//! each spec's one `Default` impl (a spec whose every field has one takes `#[serde(default)]`
//! on the struct; one with required fields takes the others from it field by field). The
//! effects' specs are in their own files (`effects/*.rs`); the cloth's in `cloth.rs`.
//!
//! Limit cases: what a type cannot say is left to validation (`validate.rs`): ranges (h > 0,
//! masses > 0), indices against the particle count, finiteness (checked on the TOML before
//! this stage, so that the error names the element: `particles.0.position.1`). A field a
//! scene omits and a field set to its default are the same scene. The types also serialize,
//! so that a scene can be written back to TOML for the overrides: a listed array or table
//! that is empty or absent is left out, so that writing back does not add it.

use serde::{Deserialize, Serialize};

use super::cloth::ClothSpec;
use crate::effects::{serde_defaults, EffectsSpec, Listed};
use crate::guard::GuardSpec;
use crate::integrate::{Estimate, IntegratorKind};

fn unlisted<T: Listed>(t: &T) -> bool {
    !t.is_listed()
}

#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SceneSpec {
    /// For people and viewers (default "").
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub name: String,
    /// For people (default "").
    #[serde(default, skip_serializing_if = "String::is_empty")]
    pub description: String,
    /// The integrator and the step (required).
    pub integrator: IntegratorSpec,
    /// The linear solver of the implicit integrators (default: PCG with block-Jacobi).
    #[serde(default)]
    pub solver: SolverSpec,
    /// The listed particles, indices 0.. (default none).
    #[serde(default, skip_serializing_if = "unlisted")]
    pub particles: Vec<ParticleSpec>,
    /// A cloth grid, its particles after the listed ones (default none).
    #[serde(skip_serializing_if = "unlisted")]
    pub cloth: Option<ClothSpec>,
    /// The forces: only what is listed runs (default none).
    #[serde(default)]
    pub effects: EffectsSpec,
    /// Hard constraints (default none).
    #[serde(default, skip_serializing_if = "unlisted")]
    pub constraints: Vec<ConstraintSpec>,
    /// The runtime guards (default on).
    #[serde(default)]
    pub guard: GuardSpec,
    /// The server's `run` (default: one step of `integrator.substeps` a tick).
    #[serde(default, skip_serializing_if = "RuntimeSpec::is_default")]
    pub runtime: RuntimeSpec,
}

/// `[runtime]`: what `keel-server run` does with the scene each tick.
#[derive(Clone, Debug, Default, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct RuntimeSpec {
    /// The share of the tick period the stepping may use (default 0: no budget, each tick
    /// takes `integrator.substeps` steps of `dt`; else in (0, 1]): each tick covers its span,
    /// `substeps` x `dt`, with adaptive substeps (the PI controller of `integrator.adaptive`)
    /// at the target `integrator.rtol`/`atol`, but no more of them than the server's running
    /// cost estimate says fit this share of the period; when the target needs more, the
    /// tick takes the substeps that fit, above the tolerance, and says it is budget-limited.
    pub step_budget: f64,
}

impl RuntimeSpec {
    pub fn is_default(&self) -> bool {
        *self == RuntimeSpec::default()
    }
}

/// `[integrator]`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct IntegratorSpec {
    /// The integrator (default implicit-euler).
    #[serde(default = "integrator_defaults::method")]
    pub method: IntegratorKind,
    /// The step h (s, required, > 0; the value of `Default` is only a placeholder).
    pub dt: f64,
    /// Steps per server tick (default 1, >= 1): a tick advances substeps * dt.
    #[serde(default = "integrator_defaults::substeps")]
    pub substeps: u32,
    /// Newton's stopping ratio of decrements (default 1e-10, > 0), for implicit-newton and
    /// bdf2.
    #[serde(default = "integrator_defaults::newton_tolerance")]
    pub newton_tolerance: f64,
    /// Newton iterations a step may take (default 30, >= 1).
    #[serde(default = "integrator_defaults::newton_max_iterations")]
    pub newton_max_iterations: u32,
    /// The absolute tolerance of the error estimate (m for positions, m/s for velocities;
    /// default 1e-6, > 0): each step's embedded error estimate is the weighted RMS norm of
    /// the estimated local error e, sqrt(mean_i (e_i / (atol + rtol max(|y0_i|, |y1_i|)))^2)
    /// over the free coordinates (`StepReport::error_estimate`; <= 1: within tolerance).
    #[serde(default = "integrator_defaults::atol")]
    pub atol: f64,
    /// The relative tolerance of the error estimate (default 1e-3, >= 0); see `atol`.
    #[serde(default = "integrator_defaults::rtol")]
    pub rtol: f64,
    /// How each step's error is estimated (default "embedded"): "embedded", the method's
    /// own companion at no or one force evaluation's cost (for rk4, ros34pw2 and rodas4 the
    /// error of their lower-order companion: an upper bound of theirs as h -> 0, 6-19x above
    /// it in the study's estimator check, but 1160x below rk4's on the spring chain's first
    /// step from rest, where the companion's low-order terms vanish); or "doubling", for those three, the step taken as two half
    /// steps plus one whole step for Richardson's estimate of the kept solution's own error
    /// (within 3x of it; 1.5x the work of the half steps). The other methods ignore it.
    #[serde(default)]
    pub estimate: Estimate,
    /// Adaptive stepping in `keel-server simulate` (default false): h is chosen each step by
    /// a PI controller so that the error estimate stays at or below 1 (a step above it is
    /// rejected and retaken with a smaller h); `dt` is then the first step's h.
    #[serde(default = "integrator_defaults::adaptive")]
    pub adaptive: bool,
}

impl Default for IntegratorSpec {
    fn default() -> Self {
        IntegratorSpec {
            method: IntegratorKind::ImplicitEuler,
            dt: 0.01,
            substeps: 1,
            newton_tolerance: 1e-10,
            newton_max_iterations: 30,
            atol: 1e-6,
            rtol: 1e-3,
            estimate: Estimate::Embedded,
            adaptive: false,
        }
    }
}

serde_defaults!(integrator_defaults: IntegratorSpec {
    method: IntegratorKind,
    substeps: u32,
    newton_tolerance: f64,
    newton_max_iterations: u32,
    atol: f64,
    rtol: f64,
    adaptive: bool,
});

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum SolverKind {
    Pcg,
    Cholesky,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum PreconditionerSpec {
    None,
    Jacobi,
    BlockJacobi,
    Multigrid,
}

/// `[solver]`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct SolverSpec {
    /// PCG or sparse Cholesky (default pcg).
    pub kind: SolverKind,
    /// Relative residual ||S r|| / ||S b|| to stop at (default 1e-6, > 0).
    pub tolerance: f64,
    /// PCG's iteration cap (default 1000, >= 1).
    pub max_iterations: u32,
    /// PCG's preconditioner (default block-jacobi).
    pub preconditioner: PreconditionerSpec,
    /// Start PCG from the previous step's dv, with implicit-euler extrapolated from the two
    /// before after two steps of the same h (default true; false: from zero every step).
    pub warm_start: bool,
    /// 1, or 2 to share PCG's products A p, the multigrid setups and V-cycles and the
    /// springs' passes with a second thread, to the same bits (default 1; with Cholesky
    /// nothing is shared; docs/scenes.md).
    pub threads: u32,
    /// With the multigrid preconditioner: how many setups in a row may keep the coarse
    /// levels (their Galerkin products and bottom factor) of the setup before, refreshing
    /// level 0 alone, at the last fresh solve's tolerance and with room in
    /// `max_iterations`; kept levels that cost CG iterations are rebuilt at the next setup,
    /// and a kept solve past its limit goes on from fresh levels (default 3; 0: every setup
    /// rebuilds every level; docs/scenes.md).
    pub coarse_reuse: u32,
}

impl Default for SolverSpec {
    fn default() -> Self {
        SolverSpec {
            kind: SolverKind::Pcg,
            tolerance: 1e-6,
            max_iterations: 1000,
            preconditioner: PreconditionerSpec::BlockJacobi,
            warm_start: true,
            threads: 1,
            coarse_reuse: 3,
        }
    }
}

/// `[[particles]]`.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ParticleSpec {
    /// The initial position (m, required).
    pub position: [f64; 3],
    /// The initial velocity (m/s, default 0).
    #[serde(default)]
    pub velocity: [f64; 3],
    /// The mass (kg, required, > 0).
    pub mass: f64,
}

#[derive(Clone, Copy, Debug, Deserialize, Serialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum ConstraintKind {
    Pin,
    Line,
    Plane,
}

/// `[[constraints]]`: lines and planes pass through each particle's initial position.
#[derive(Clone, Debug, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ConstraintSpec {
    pub kind: ConstraintKind,
    /// The particles constrained (indices).
    pub particles: Vec<usize>,
    /// The line's direction (kind = "line", required there, not zero).
    pub direction: Option<[f64; 3]>,
    /// The plane's normal (kind = "plane", required there, not zero).
    pub normal: Option<[f64; 3]>,
}

impl SceneSpec {
    /// Number of particles: the listed ones, then the cloth's (saturating; a validated scene
    /// has at most [`crate::sizes::MAX_PARTICLES`]).
    pub fn particle_count(&self) -> usize {
        self.particles
            .len()
            .saturating_add(self.cloth.as_ref().map_or(0, |c| c.nx.saturating_mul(c.ny)))
    }

    /// Number of springs the cloth generates (saturating).
    pub fn cloth_spring_count(&self) -> usize {
        self.cloth.as_ref().map_or(0, |c| {
            crate::sizes::cloth_spring_count(c.nx, c.ny).unwrap_or(usize::MAX)
        })
    }

    /// Number of springs: the listed ones, then the cloth's (saturating; a validated scene has
    /// at most [`crate::sizes::MAX_SPRINGS`]).
    pub fn spring_count(&self) -> usize {
        self.effects
            .springs
            .len()
            .saturating_add(self.cloth_spring_count())
    }
}
