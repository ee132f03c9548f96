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

/// The unit vector along `v`, or None for the zero vector (and a non-finite one). Scaled by
/// its largest component first, so that a direction of any finite length works: `normalize`
/// squares the components, which overflows from about 1.3e154 (a line along [1e200, 0, 0]
/// became the zero vector, and its constraint silently nothing) and underflows below about
/// 1e-154 (a direction [1e-170, 0, 0] was refused as zero).
pub fn unit(v: Vec3) -> Option<Vec3> {
    let scale = v.amax();
    if scale == 0.0 || !v.iter().all(|c| c.is_finite()) {
        return None;
    }
    Some((v / scale).normalize())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn a_direction_of_any_finite_length_has_its_unit_vector() {
        for s in [1e-320, 1e-200, 1e-170, 1.0, 1e150, 1e200, 1e308] {
            let u = unit(Vec3::new(s, 0.0, 0.0)).unwrap();
            assert_eq!(u, Vec3::x(), "{s:e}");
            let u = unit(Vec3::new(s, s, 0.0)).unwrap();
            assert!(
                (u - Vec3::new(1.0, 1.0, 0.0).normalize()).norm() < 1e-15,
                "{s:e}: {u}"
            );
        }
        assert_eq!(unit(Vec3::zeros()), None);
        assert_eq!(unit(Vec3::new(f64::INFINITY, 0.0, 0.0)), None);
        assert_eq!(unit(Vec3::new(f64::NAN, 1.0, 0.0)), None);
    }
}
