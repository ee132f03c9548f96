//! Mouse springs: drag a particle towards a target point, as interactive tools do.
//!
//! k_m = stiffness * m (mass-scaled, so every particle follows the cursor alike), critically
//! damped with c_m = 2 sqrt(k_m m), and the spring force clamped to `max_force`. Integrated
//! implicitly, so even a stiff mouse spring stays stable.
//! Unclamped: f = -k_m d - c_m v, df/dx = -k_m I. Clamped (|k_m d| > F): f = -F d/|d| - c_m v,
//! df/dx = -(F/|d|)(I - u u^T). df/dv = -c_m I.

use serde::{Deserialize, Serialize};

use super::{outer, positive, Build, Check, Effect, Linearization, Rates, Refusal, Schema};
use crate::{Mat3, State, Vec3};

/// `[[effects.mouse_springs]]`: a particle pulled to a target as a client's drag pulls it.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct MouseSpringSpec {
    /// The particle (index, required).
    pub particle: usize,
    /// The point it is pulled to (m, required).
    pub target: [f64; 3],
    /// Stiffness per unit mass (1/s^2, default 400, > 0): k = stiffness m, critically damped.
    #[serde(default = "defaults::stiffness")]
    pub stiffness: f64,
    /// The largest spring force (N, default 1e4, > 0): beyond it the pull is constant.
    #[serde(default = "defaults::max_force")]
    pub max_force: f64,
}

impl Default for MouseSpringSpec {
    fn default() -> Self {
        MouseSpringSpec {
            particle: 0,
            target: [0.0; 3],
            stiffness: MouseSpring::DEFAULT_STIFFNESS,
            max_force: MouseSpring::DEFAULT_MAX_FORCE,
        }
    }
}

super::serde_defaults!(defaults: MouseSpringSpec {
    stiffness: f64,
    max_force: f64,
});

impl Schema for Vec<MouseSpringSpec> {
    // The second is clamped on the test state (its pull, k |d|, is above max_force).
    const EXAMPLE: &'static str = "[{ particle = 0, target = [0.5, 1.0, 0.0], stiffness = 50.0 }, \
         { particle = 2, target = [4.0, -3.0, 1.0], stiffness = 400.0, max_force = 20.0 }]";

    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal> {
        for (k, m) in self.iter().enumerate() {
            cx.index(|| format!("{at}.{k}.particle"), m.particle)?;
            positive(|| format!("{at}.{k}.stiffness"), m.stiffness)?;
            positive(|| format!("{at}.{k}.max_force"), m.max_force)?;
        }
        Ok(())
    }

    fn build(&self, _cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        if self.is_empty() {
            return Ok(None);
        }
        let springs = self
            .iter()
            .map(|m| MouseSpring {
                particle: m.particle,
                target: m.target.into(),
                stiffness: m.stiffness,
                max_force: m.max_force,
            })
            .collect();
        Ok(Some(Box::new(MouseSprings { springs })))
    }
}

#[derive(Clone, Debug, PartialEq)]
pub struct MouseSpring {
    pub particle: usize,
    pub target: Vec3,
    /// Stiffness per unit mass (1/s^2).
    pub stiffness: f64,
    pub max_force: f64,
}

impl MouseSpring {
    /// The stiffness per unit mass (1/s^2) of a mouse spring that names none: in a scene file
    /// (`effects.mouse_springs`) and in a drag command (0), where the server also announces it
    /// on the wire (`SceneHeader::drag_stiffness`). The one home of this default.
    pub const DEFAULT_STIFFNESS: f64 = 400.0;
    /// The force limit (N) of a mouse spring that names none (a server started with a lower
    /// `--max-drag-force` uses that for drags).
    pub const DEFAULT_MAX_FORCE: f64 = 1e4;

    fn gains(&self, m: f64) -> (f64, f64) {
        let k = self.stiffness * m;
        (k, 2.0 * (k * m).sqrt())
    }

    /// (spring force, df/dx) at position x.
    fn spring(&self, x: &Vec3, m: f64) -> (Vec3, Mat3) {
        let (k, _) = self.gains(m);
        let d = x - self.target;
        let l = d.norm();
        if k * l <= self.max_force {
            (-d * k, Mat3::from_diagonal_element(-k))
        } else {
            let u = d / l;
            let f = self.max_force;
            (-u * f, (Mat3::identity() - outer(&u)) * (-f / l))
        }
    }

    fn energy(&self, x: &Vec3, m: f64) -> f64 {
        let (k, _) = self.gains(m);
        let l = (x - self.target).norm();
        let r0 = self.max_force / k;
        if l <= r0 {
            0.5 * k * l * l
        } else {
            0.5 * k * r0 * r0 + self.max_force * (l - r0)
        }
    }
}

#[derive(Default)]
pub struct MouseSprings {
    pub springs: Vec<MouseSpring>,
}

impl Effect for MouseSprings {
    fn name(&self) -> &'static str {
        "mouse_springs"
    }

    fn add_force(&self, s: &State, f: &mut [Vec3]) {
        for ms in &self.springs {
            let i = ms.particle;
            let (_, c) = ms.gains(s.mass[i]);
            f[i] += ms.spring(&s.x[i], s.mass[i]).0 - s.v[i] * c;
        }
    }

    fn linearize(&self, s: &State, lin: &mut Linearization) {
        for ms in &self.springs {
            let i = ms.particle;
            let (_, c) = ms.gains(s.mass[i]);
            let (fs, kx) = ms.spring(&s.x[i], s.mass[i]);
            lin.f[i] += fs - s.v[i] * c;
            lin.diag_x(i, &kx);
            lin.diag_v(i, &Mat3::from_diagonal_element(-c));
        }
    }

    fn potential(&self, s: &State) -> f64 {
        self.springs
            .iter()
            .map(|ms| ms.energy(&s.x[ms.particle], s.mass[ms.particle]))
            .sum()
    }

    fn dissipation(&self, s: &State, _frame: &[Vec3]) -> f64 {
        self.springs
            .iter()
            .map(|ms| {
                let i = ms.particle;
                0.5 * ms.gains(s.mass[i]).1 * s.v[i].norm_squared()
            })
            .sum()
    }

    fn rates(&self, s: &State) -> Rates {
        self.springs.iter().fold(Rates::default(), |r, ms| {
            r.max(Rates {
                stiffness: ms.stiffness,
                damping: 2.0 * ms.stiffness.sqrt(),
                spring_constant: ms.gains(s.mass[ms.particle]).0,
            })
        })
    }
}
