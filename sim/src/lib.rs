//! The physics core: deterministic, free of IPC, allocation-free per step.
//!
//! One step, in file order:
//! [`state`] (positions, velocities, masses) -> [`effects`] (each gives its force and its
//! Jacobians) -> [`assemble`] (the system A dv = b of the implicit step) -> [`solve`]
//! (filtered PCG or sparse Cholesky, honouring [`constraints`]) -> [`integrate`] (the
//! integrators, which drive the loop above). [`scene`] reads a TOML scene and compiles it into
//! the [`scene::Blueprint`] a [`Simulation`] is built from; [`guard`] judges each step; [`report`] is what a step tells about itself.

pub mod adapt;
pub mod assemble;
pub mod clock;
pub mod constraints;
pub mod effects;
pub mod guard;
pub mod integrate;
pub mod matrix;
pub mod report;
pub mod scene;
pub mod simulation;
pub mod sizes;
pub mod solve;
pub mod state;

pub use guard::Stall;
pub use integrate::{Estimate, IntegratorKind, Tolerances};
pub use report::StepReport;
pub use scene::{Scene, SceneError};
pub use simulation::Simulation;
pub use state::State;

/// A 3-vector of f64: positions, velocities, forces.
pub type Vec3 = nalgebra::Vector3<f64>;
/// A 3x3 block of a Jacobian or of the system matrix.
pub type Mat3 = nalgebra::Matrix3<f64>;
