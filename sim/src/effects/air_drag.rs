//! Air drag: f = -c v on every particle (c in N s/m), df/dv = -c I.
//!
//! On a lone particle this is the seed's test equation: v' = -(c/m) v.

use serde::{Deserialize, Serialize};

use super::{non_negative, Build, Check, Effect, Linearization, Rates, Refusal, Schema};
use crate::{Mat3, State, Vec3};

/// `[effects.air_drag]`: linear drag on every particle.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct AirDragSpec {
    /// The drag coefficient c (N s/m, required, >= 0): each particle feels -c v.
    pub c: f64,
}

impl Default for AirDragSpec {
    fn default() -> Self {
        AirDragSpec { c: 0.0 }
    }
}

impl Schema for Option<AirDragSpec> {
    const EXAMPLE: &'static str = "{ c = 0.3 }";

    fn validate(&self, at: &str, _cx: &Check) -> Result<(), Refusal> {
        match self {
            Some(d) => non_negative(|| format!("{at}.c"), d.c),
            None => Ok(()),
        }
    }

    fn build(&self, _cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        Ok(self
            .as_ref()
            .map(|d| Box::new(AirDrag { c: d.c }) as Box<dyn Effect>))
    }
}

pub struct AirDrag {
    pub c: f64,
}

impl Effect for AirDrag {
    fn name(&self) -> &'static str {
        "air_drag"
    }

    fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for (fi, v) in f.iter_mut().zip(&s.v) {
            *fi -= v * self.c;
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        // Only df/dv: a products-only pass (df/dx w) has nothing to do here.
        if lin.products_only {
            return;
        }
        self.add_force(s, lin.f);
        let d = Mat3::from_diagonal_element(-self.c);
        for i in 0..s.len() {
            lin.diag_v(i, &d);
        }
    }

    fn dissipation(&self, s: &State, _frame: &[Vec3]) -> f64 {
        0.5 * self.c * s.v.iter().map(|v| v.norm_squared()).sum::<f64>()
    }

    fn rates(&self, s: &State) -> Rates {
        let m_min = s.mass.iter().cloned().fold(f64::INFINITY, f64::min);
        Rates {
            stiffness: 0.0,
            damping: self.c / m_min,
            spring_constant: 0.0,
        }
    }
}
