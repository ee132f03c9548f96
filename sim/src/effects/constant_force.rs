//! Constant external forces: a client's drag [f_x, f_y, f_z] on one particle. No Jacobian.

use serde::{Deserialize, Serialize};

use super::{Build, Check, Effect, Linearization, Refusal, Schema};
use crate::{State, Vec3};

/// `[[effects.constant_forces]]`: a constant force on one particle.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct ConstantForceSpec {
    /// The particle (index, required).
    pub particle: usize,
    /// The force F (N, required): constant, with potential -F . x.
    pub force: [f64; 3],
}

impl Default for ConstantForceSpec {
    fn default() -> Self {
        ConstantForceSpec {
            particle: 0,
            force: [0.0; 3],
        }
    }
}

impl Schema for Vec<ConstantForceSpec> {
    const EXAMPLE: &'static str = "[{ particle = 1, force = [8000.0, 6000.0, -50.0] }]";

    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal> {
        for (k, c) in self.iter().enumerate() {
            cx.index(|| format!("{at}.{k}.particle"), c.particle)?;
        }
        Ok(())
    }

    fn build(&self, _cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        if self.is_empty() {
            return Ok(None);
        }
        let forces = self
            .iter()
            .map(|c| ConstantForce {
                particle: c.particle,
                force: c.force.into(),
            })
            .collect();
        Ok(Some(Box::new(ConstantForces { forces })))
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct ConstantForce {
    pub particle: usize,
    pub force: Vec3,
}

pub struct ConstantForces {
    pub forces: Vec<ConstantForce>,
}

impl Effect for ConstantForces {
    fn name(&self) -> &'static str {
        "constant_forces"
    }

    fn add_force(&self, _s: &State, f: &mut [Vec3]) {
        for c in &self.forces {
            f[c.particle] += c.force;
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        // No Jacobian: a products-only pass has nothing to do here.
        if !lin.products_only {
            self.add_force(s, lin.f);
        }
    }

    /// The potential of a constant force, -F . x, so that energy is conserved under it.
    fn potential(&self, s: &State) -> f64 {
        self.forces
            .iter()
            .map(|c| -c.force.dot(&s.x[c.particle]))
            .sum()
    }

    fn work_scale(&self, s: &State, reference: &[Vec3]) -> f64 {
        self.forces
            .iter()
            .map(|c| {
                c.force
                    .dot(&(s.x[c.particle] - reference[c.particle]))
                    .abs()
            })
            .sum()
    }

    fn potential_magnitude(&self, s: &State) -> f64 {
        self.forces
            .iter()
            .map(|c| c.force.dot(&s.x[c.particle]).abs())
            .sum()
    }
}
