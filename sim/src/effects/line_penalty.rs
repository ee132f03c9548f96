//! Penalty to a line: f = -k P (x - p), P = I - d d^T, the seed's particle-on-line force
//! [0, -k y, 0] for the x axis. df/dx = -k P.

use serde::{Deserialize, Serialize};

use super::{
    non_negative, non_zero, outer, Build, Check, Effect, Linearization, Rates, Refusal, Schema,
};
use crate::{Mat3, State, Vec3};

/// `[effects.penalty]`: particles held near a line by a penalty spring.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct PenaltySpec {
    /// The stiffness k (N/m, required, >= 0): a particle feels -k P (x - p).
    pub k: f64,
    /// The particles held (indices, default every particle).
    pub particles: Option<Vec<usize>>,
    /// A point p of the line (m, default [0, 0, 0]).
    #[serde(default = "defaults::point")]
    pub point: [f64; 3],
    /// The line's direction d (default [1, 0, 0], not zero; normalised); P = I - d d^T.
    #[serde(default = "defaults::direction")]
    pub direction: [f64; 3],
}

impl Default for PenaltySpec {
    fn default() -> Self {
        PenaltySpec {
            k: 0.0,
            particles: None,
            point: [0.0; 3],
            direction: [1.0, 0.0, 0.0],
        }
    }
}

super::serde_defaults!(defaults: PenaltySpec {
    point: [f64; 3],
    direction: [f64; 3],
});

impl Schema for Option<PenaltySpec> {
    const EXAMPLE: &'static str =
        "{ k = 1000.0, particles = [0, 2], point = [0.0, 0.5, 0.0], direction = [1.0, 0.5, 0.0] }";

    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal> {
        let Some(p) = self else { return Ok(()) };
        non_negative(|| format!("{at}.k"), p.k)?;
        for (k, &i) in p.particles.iter().flatten().enumerate() {
            cx.index(|| format!("{at}.particles.{k}"), i)?;
        }
        non_zero(|| format!("{at}.direction"), p.direction)
    }

    fn build(&self, cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        Ok(self.as_ref().map(|p| {
            let particles = p
                .particles
                .clone()
                .unwrap_or_else(|| (0..cx.state.len()).collect());
            Box::new(LinePenalty::new(
                particles,
                p.k,
                p.point.into(),
                p.direction.into(),
            )) as Box<dyn Effect>
        }))
    }
}

pub struct LinePenalty {
    pub particles: Vec<usize>,
    pub k: f64,
    pub point: Vec3,
    /// The line's unit direction.
    pub direction: Vec3,
    /// Projector onto the plane normal to the line.
    pub normal_projector: Mat3,
}

impl LinePenalty {
    pub fn new(particles: Vec<usize>, k: f64, point: Vec3, direction: Vec3) -> Self {
        let d = crate::unit(direction).unwrap_or_else(Vec3::x);
        LinePenalty {
            particles,
            k,
            point,
            direction: d,
            normal_projector: Mat3::identity() - outer(&d),
        }
    }

    fn offset(&self, x: &Vec3) -> Vec3 {
        self.normal_projector * (x - self.point)
    }
}

impl Effect for LinePenalty {
    fn name(&self) -> &'static str {
        "penalty"
    }

    fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for &i in &self.particles {
            f[i] -= self.offset(&s.x[i]) * self.k;
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        let kx = self.normal_projector * -self.k;
        for &i in &self.particles {
            lin.f[i] -= self.offset(&s.x[i]) * self.k;
            lin.diag_x(i, &kx);
        }
    }

    fn potential(&self, s: &State) -> f64 {
        self.particles
            .iter()
            .map(|&i| 0.5 * self.k * self.offset(&s.x[i]).norm_squared())
            .sum()
    }

    fn rates(&self, s: &State) -> Rates {
        let stiffness = self
            .particles
            .iter()
            .map(|&i| self.k / s.mass[i])
            .fold(0.0, f64::max);
        Rates {
            stiffness,
            damping: 0.0,
            spring_constant: if self.particles.is_empty() { 0.0 } else { self.k },
        }
    }
}
