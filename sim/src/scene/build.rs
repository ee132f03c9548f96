//! The build: a validated scene compiled into its [`Blueprint`], the plain data
//! [`crate::Simulation::new`] takes. The last of the scene's stages (spec, overrides, validate,
//! build: see `mod.rs`).
//!
//! Why a blueprint: the scene says what to simulate in the file's terms (a cloth, defaults,
//! indices into the grid); the simulation needs it in its own (a state, boxed effects, one
//! constraint per particle, the solver's settings). Compiling here keeps the flow one way,
//! scene -> blueprint -> simulation: the simulation never calls back into the scene, and
//! keeps the typed scene only as its source (for a `set` in mid-run, the topology, the name).
//!
//! Limit cases: out of memory is an error, never an abort. The estimate is checked first
//! (with overcommit a try_reserve beyond the RAM succeeds), then the state and the springs
//! are allocated fallibly; the errors name the field the size comes from (`particles`,
//! `effects`) and the bytes. The order of everything built here (particles listed then
//! generated, effects in registry order, springs listed then generated, constraints listed
//! then the cloth's pins) is part of the results, bit for bit.

use std::convert::Infallible;

use super::spec::{ConstraintKind, IntegratorSpec, PreconditionerSpec, SolverKind, SolverSpec};
use super::{Scene, SceneError};
use crate::constraints::Constraint;
use crate::effects::{Build, Effect, GeneratedSprings};
use crate::guard::GuardSpec;
use crate::sizes::{self, SizeEstimate, SolverMemory};
use crate::solve::{GridHint, Preconditioner};
use crate::state::try_filled;
use crate::{State, Vec3};

/// What [`crate::Simulation::new`] builds from: plain data, compiled by [`Scene::blueprint`]
/// from a validated scene. A blueprint changed by hand is taken as it is: its indices must be
/// in range and its values within what `validate.rs` checks.
pub struct Blueprint {
    /// The scene compiled, kept by the simulation as its source ([`crate::Simulation::scene`]).
    pub source: Scene,
    /// The initial state (velocities not yet filtered by the constraints).
    pub state: State,
    /// The scene's effects, in registry order.
    pub effects: Vec<Box<dyn Effect>>,
    /// The hard constraints, one per constrained particle.
    pub constraints: Vec<(usize, Constraint)>,
    pub integrator: IntegratorSpec,
    pub solver: SolverSpec,
    pub preconditioner: Preconditioner,
    /// The cloth grid, for the multigrid preconditioner.
    pub grid: Option<GridHint>,
    pub guard: GuardSpec,
}

impl TryFrom<Scene> for Blueprint {
    type Error = SceneError;

    fn try_from(scene: Scene) -> Result<Blueprint, SceneError> {
        scene.blueprint()
    }
}

/// A blueprint is its own blueprint: [`crate::Simulation::new`] takes either.
impl From<Infallible> for SceneError {
    fn from(never: Infallible) -> SceneError {
        match never {}
    }
}

impl Scene {
    /// The blueprint of this scene: memory checked, state, effects and constraints built.
    pub fn blueprint(self) -> Result<Blueprint, SceneError> {
        let error = |field: &str, message: String| SceneError {
            origin: self.origin.clone(),
            field: field.into(),
            message,
        };
        sizes::available_memory()
            .and_then(|available| sizes::check_memory(&self.size_estimate(), available))
            .map_err(|m| error("", m))?;
        let state = self
            .try_initial_state()
            .map_err(|m| error("particles", m))?;
        let constraints = self.constraints();
        let effects = self.try_effects(&state).map_err(|m| error("effects", m))?;
        let spec = &self.spec;
        Ok(Blueprint {
            state,
            effects,
            constraints,
            integrator: spec.integrator.clone(),
            solver: spec.solver.clone(),
            preconditioner: self.preconditioner(),
            grid: self.grid_hint(),
            guard: spec.guard.clone(),
            source: self,
        })
    }

    /// The up-front estimate of the bytes this scene needs (see [`sizes`]).
    pub fn size_estimate(&self) -> SizeEstimate {
        let solver = match (self.spec.solver.kind, self.spec.solver.preconditioner) {
            (SolverKind::Pcg, PreconditionerSpec::Multigrid) => SolverMemory::Multigrid,
            (SolverKind::Pcg, _) => SolverMemory::Pcg,
            (SolverKind::Cholesky, _) => SolverMemory::Cholesky,
        };
        sizes::estimate_bytes(self.particle_count(), self.spring_count(), solver)
    }

    /// The initial state: listed particles first, then the cloth grid (row-major, i fastest).
    /// Panics if the memory cannot be had; [`Scene::try_initial_state`] reports it instead.
    pub fn initial_state(&self) -> State {
        self.try_initial_state().unwrap_or_else(|e| panic!("{e}"))
    }

    /// The initial state, allocated fallibly: an error names the bytes asked for.
    pub fn try_initial_state(&self) -> Result<State, String> {
        let n = self.particle_count();
        let mut s = State {
            x: try_filled(n, Vec3::zeros(), "the positions")?,
            v: try_filled(n, Vec3::zeros(), "the velocities")?,
            mass: try_filled(n, 0.0, "the masses")?,
        };
        for (k, p) in self.spec.particles.iter().enumerate() {
            s.x[k] = p.position.into();
            s.v[k] = p.velocity.into();
            s.mass[k] = p.mass;
        }
        if let Some(c) = &self.spec.cloth {
            c.place(self.spec.particles.len(), &mut s);
        }
        Ok(s)
    }

    /// The effects the scene lists, and nothing else, at the positions of `s`. Panics if the
    /// memory cannot be had; [`Scene::try_effects`] reports it instead.
    pub fn effects(&self, s: &State) -> Vec<Box<dyn Effect>> {
        self.try_effects(s).unwrap_or_else(|e| panic!("{e}"))
    }

    /// The effects, the springs' buffer allocated fallibly.
    pub fn try_effects(&self, s: &State) -> Result<Vec<Box<dyn Effect>>, String> {
        let base = self.spec.particles.len();
        let cloth = self.spec.cloth.as_ref();
        let append = |x: &[Vec3], out: &mut Vec<_>| {
            if let Some(c) = cloth {
                c.springs(base, x, out);
            }
        };
        let cx = Build {
            state: s,
            generated_springs: GeneratedSprings {
                count: self.spec.cloth_spring_count(),
                append: &append,
            },
        };
        self.spec.effects.build(&cx)
    }

    /// The hard constraints, the cloth's pins included.
    pub fn constraints(&self) -> Vec<(usize, Constraint)> {
        let mut out = Vec::new();
        for c in &self.spec.constraints {
            let kind = match c.kind {
                ConstraintKind::Pin => Constraint::Pin,
                ConstraintKind::Line => Constraint::Line {
                    direction: crate::unit(Vec3::from(c.direction.unwrap_or([1.0, 0.0, 0.0])))
                        .unwrap_or_else(Vec3::x),
                },
                ConstraintKind::Plane => Constraint::Plane {
                    normal: crate::unit(Vec3::from(c.normal.unwrap_or([0.0, 0.0, 1.0])))
                        .unwrap_or_else(Vec3::z),
                },
            };
            out.extend(c.particles.iter().map(|&i| (i, kind)));
        }
        if let Some(c) = &self.spec.cloth {
            out.extend(
                c.pinned(self.spec.particles.len())
                    .map(|i| (i, Constraint::Pin)),
            );
        }
        out
    }

    pub fn preconditioner(&self) -> Preconditioner {
        match self.spec.solver.preconditioner {
            PreconditionerSpec::None => Preconditioner::None,
            PreconditionerSpec::Jacobi => Preconditioner::Jacobi,
            PreconditionerSpec::BlockJacobi => Preconditioner::BlockJacobi,
            PreconditionerSpec::Multigrid => Preconditioner::Multigrid,
        }
    }

    /// The cloth grid, for the multigrid preconditioner.
    pub fn grid_hint(&self) -> Option<GridHint> {
        self.spec.cloth.as_ref().map(|c| GridHint {
            nx: c.nx,
            ny: c.ny,
            offset: self.spec.particles.len(),
        })
    }
}
