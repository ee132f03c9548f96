//! Ground-plane penalty contact: below the plane n . x = height, a spring pushes back along n
//! and damps the normal velocity. f = (k depth - c (n . v)) n, df/dx = -k n n^T,
//! df/dv = -c n n^T while in contact; nothing above the plane.

use serde::{Deserialize, Serialize};

use super::{
    non_negative, non_zero, outer, Build, Check, Effect, Linearization, Rates, Refusal, Schema,
};
use crate::{State, Vec3};

/// `[effects.ground]`: a penalty plane every particle is kept above.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct GroundSpec {
    /// The plane's offset along the normal (m, default 0): the plane is n . x = height.
    #[serde(default = "defaults::height")]
    pub height: f64,
    /// The plane's normal n, pointing out of the ground (default [0, 1, 0], not zero;
    /// normalised).
    #[serde(default = "defaults::normal")]
    pub normal: [f64; 3],
    /// The contact stiffness k (N/m, required, >= 0): a particle at depth d feels k d n.
    pub k: f64,
    /// The contact damping c (N s/m, default 0, >= 0): -c (n . v) n while in contact.
    #[serde(default = "defaults::damping")]
    pub damping: f64,
}

impl Default for GroundSpec {
    fn default() -> Self {
        GroundSpec {
            height: 0.0,
            normal: [0.0, 1.0, 0.0],
            k: 0.0,
            damping: 0.0,
        }
    }
}

super::serde_defaults!(defaults: GroundSpec {
    height: f64,
    normal: [f64; 3],
    damping: f64,
});

impl Schema for Option<GroundSpec> {
    const EXAMPLE: &'static str =
        "{ k = 300.0, damping = 2.0, height = 0.1, normal = [0.2, 1.0, -0.1] }";

    fn validate(&self, at: &str, _cx: &Check) -> Result<(), Refusal> {
        let Some(g) = self else { return Ok(()) };
        non_negative(|| format!("{at}.k"), g.k)?;
        non_negative(|| format!("{at}.damping"), g.damping)?;
        non_zero(|| format!("{at}.normal"), g.normal)
    }

    fn build(&self, _cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        Ok(self.as_ref().map(|g| {
            Box::new(GroundContact {
                normal: crate::unit(Vec3::from(g.normal)).unwrap_or_else(Vec3::y),
                height: g.height,
                k: g.k,
                damping: g.damping,
            }) as Box<dyn Effect>
        }))
    }
}

pub struct GroundContact {
    pub normal: Vec3,
    pub height: f64,
    pub k: f64,
    pub damping: f64,
}

impl GroundContact {
    fn depth(&self, x: &Vec3) -> f64 {
        self.height - self.normal.dot(x)
    }
}

impl Effect for GroundContact {
    fn name(&self) -> &'static str {
        "ground"
    }

    fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for ((fi, x), v) in f.iter_mut().zip(&s.x).zip(&s.v) {
            let depth = self.depth(x);
            if depth > 0.0 {
                *fi += self.normal * (self.k * depth - self.damping * self.normal.dot(v));
            }
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        let nn = outer(&self.normal);
        let (kx, dv) = (nn * -self.k, nn * -self.damping);
        let frame = lin.frame.unwrap_or(&s.x);
        for (i, framed) in frame.iter().enumerate() {
            let depth = self.depth(&s.x[i]);
            if depth > 0.0 {
                lin.f[i] += self.normal * (self.k * depth);
                lin.diag_x(i, &kx);
            }
            // The damping acts where the frame touches the ground (see Linearization::frame).
            if self.depth(framed) > 0.0 {
                lin.f[i] -= self.normal * (self.damping * self.normal.dot(&s.v[i]));
                lin.diag_v(i, &dv);
            }
        }
    }

    fn dissipation(&self, s: &State, frame: &[Vec3]) -> f64 {
        frame
            .iter()
            .zip(&s.v)
            .filter(|(x, _)| self.depth(x) > 0.0)
            .map(|(_, v)| 0.5 * self.damping * self.normal.dot(v).powi(2))
            .sum()
    }

    fn potential(&self, s: &State) -> f64 {
        s.x.iter()
            .map(|x| 0.5 * self.k * self.depth(x).max(0.0).powi(2))
            .sum()
    }

    fn rates(&self, s: &State) -> Rates {
        let m_min = s.mass.iter().cloned().fold(f64::INFINITY, f64::min);
        Rates {
            stiffness: self.k / m_min,
            damping: self.damping / m_min,
            spring_constant: self.k,
        }
    }
}
