//! Gravity: f = m g, constant, so no Jacobian.

use serde::{Deserialize, Serialize};

use super::{Build, Check, Effect, Linearization, Refusal, Schema};
use crate::{State, Vec3};

/// `[effects.gravity]`: a uniform field.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields, default)]
pub struct GravitySpec {
    /// The acceleration g (m/s^2, default [0, -9.81, 0]): each particle feels m g.
    pub g: [f64; 3],
}

impl Default for GravitySpec {
    fn default() -> Self {
        GravitySpec {
            g: [0.0, -9.81, 0.0],
        }
    }
}

impl Schema for Option<GravitySpec> {
    const EXAMPLE: &'static str = "{ g = [0.5, -9.81, 0.25] }";

    fn validate(&self, _at: &str, _cx: &Check) -> Result<(), Refusal> {
        Ok(())
    }

    fn build(&self, _cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        Ok(self
            .as_ref()
            .map(|g| Box::new(Gravity { g: g.g.into() }) as Box<dyn Effect>))
    }
}

pub struct Gravity {
    pub g: Vec3,
}

impl Effect for Gravity {
    fn name(&self) -> &'static str {
        "gravity"
    }

    fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for (fi, m) in f.iter_mut().zip(&s.mass) {
            *fi += self.g * *m;
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        // No Jacobian: a products-only pass has nothing to do here.
        if !lin.products_only {
            self.add_force(s, lin.f);
        }
    }

    fn potential(&self, s: &State) -> f64 {
        s.x.iter()
            .zip(&s.mass)
            .map(|(x, m)| -m * self.g.dot(x))
            .sum()
    }

    fn work_scale(&self, s: &State, reference: &[Vec3]) -> f64 {
        s.x.iter()
            .zip(reference)
            .zip(&s.mass)
            .map(|((x, r), m)| (m * self.g.dot(&(x - r))).abs())
            .sum()
    }

    fn potential_magnitude(&self, s: &State) -> f64 {
        s.x.iter()
            .zip(&s.mass)
            .map(|(x, m)| (m * self.g.dot(x)).abs())
            .sum()
    }
}
