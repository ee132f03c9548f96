//! Anchor springs: f = -k (x - p), the seed's -k x; a pin that can stretch. df/dx = -k I.

use serde::{Deserialize, Serialize};

use super::{non_negative, Build, Check, Effect, Linearization, Rates, Refusal, Schema};
use crate::{Mat3, State, Vec3};

/// `[[effects.anchors]]`: one particle tied to a point by a zero-length spring.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AnchorSpec {
    /// The particle (index, required).
    pub particle: usize,
    /// The point p it is tied to (m, default: the particle's initial position).
    pub point: Option<[f64; 3]>,
    /// The stiffness k (N/m, required, >= 0): the particle feels -k (x - p).
    pub k: f64,
}

impl Default for AnchorSpec {
    fn default() -> Self {
        AnchorSpec {
            particle: 0,
            point: None,
            k: 0.0,
        }
    }
}

impl Schema for Vec<AnchorSpec> {
    const EXAMPLE: &'static str =
        "[{ particle = 0, k = 40.0 }, { particle = 1, point = [0.5, 1.0, -0.5], k = 7.0 }]";

    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal> {
        for (k, a) in self.iter().enumerate() {
            cx.index(|| format!("{at}.{k}.particle"), a.particle)?;
            non_negative(|| format!("{at}.{k}.k"), a.k)?;
        }
        Ok(())
    }

    fn build(&self, cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        if self.is_empty() {
            return Ok(None);
        }
        let anchors = self
            .iter()
            .map(|a| Anchor {
                particle: a.particle,
                point: a.point.map_or(cx.state.x[a.particle], Vec3::from),
                k: a.k,
            })
            .collect();
        Ok(Some(Box::new(AnchorSprings { anchors })))
    }
}

#[derive(Clone, Debug)]
pub struct Anchor {
    pub particle: usize,
    pub point: Vec3,
    pub k: f64,
}

pub struct AnchorSprings {
    pub anchors: Vec<Anchor>,
}

impl Effect for AnchorSprings {
    fn name(&self) -> &'static str {
        "anchors"
    }

    fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for a in &self.anchors {
            f[a.particle] -= (s.x[a.particle] - a.point) * a.k;
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        for a in &self.anchors {
            lin.f[a.particle] -= (s.x[a.particle] - a.point) * a.k;
            lin.diag_x(a.particle, &Mat3::from_diagonal_element(-a.k));
        }
    }

    fn potential(&self, s: &State) -> f64 {
        self.anchors
            .iter()
            .map(|a| 0.5 * a.k * (s.x[a.particle] - a.point).norm_squared())
            .sum()
    }

    fn rates(&self, s: &State) -> Rates {
        let stiffness = self
            .anchors
            .iter()
            .map(|a| a.k / s.mass[a.particle])
            .fold(0.0, f64::max);
        Rates {
            stiffness,
            damping: 0.0,
            spring_constant: self.anchors.iter().map(|a| a.k).fold(0.0, f64::max),
        }
    }
}
