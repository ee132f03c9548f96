//! Springs between two particles, with damping along the spring.
//!
//! f_i = -k (l - L) u - c ((v_i - v_j) . u) u, f_j = -f_i, with d = x_i - x_j, l = |d|, u = d/l.
//! df_i/dx_i = -k [u u^T + max(0, 1 - L/l) (I - u u^T)]: the transverse term is clamped under
//! compression so the system matrix stays positive definite (the force itself stays exact).
//! df_i/dv_i = -c u u^T. The damping force's dependence on x is left out of the Jacobian, as in
//! Baraff & Witkin.

use serde::{Deserialize, Serialize};

use super::{
    non_negative, outer, Build, Check, Effect, Linearization, Projection, Rates, Refusal, Schema,
};
use crate::matrix::{BlockMatrix, PairSlots};
use crate::{Mat3, State, Vec3};

/// `[[effects.springs]]`: a spring between two particles. The cloth's springs join these, after
/// them, in the one `springs` effect.
#[derive(Clone, Debug, PartialEq, Deserialize, Serialize)]
#[serde(deny_unknown_fields)]
pub struct SpringSpec {
    /// The two particles (indices, required, different).
    pub between: [usize; 2],
    /// The stiffness k (N/m, required, >= 0): -k (l - L) u along the spring.
    pub k: f64,
    /// The damping c along the spring (N s/m, default 0, >= 0): -c (dv . u) u.
    #[serde(default = "defaults::damping")]
    pub damping: f64,
    /// The rest length L (m, default: the initial distance, >= 0).
    pub rest_length: Option<f64>,
}

impl Default for SpringSpec {
    fn default() -> Self {
        SpringSpec {
            between: [0, 1],
            k: 0.0,
            damping: 0.0,
            rest_length: None,
        }
    }
}

super::serde_defaults!(defaults: SpringSpec { damping: f64 });

impl Schema for Vec<SpringSpec> {
    // The second is compressed on the test state (rest length above the distance).
    const EXAMPLE: &'static str = "[{ between = [0, 1], k = 50.0, damping = 0.5, rest_length = 0.4 }, \
         { between = [1, 2], k = 20.0, damping = 0.25, rest_length = 3.0 }, \
         { between = [0, 2], k = 5.0 }]";

    fn validate(&self, at: &str, cx: &Check) -> Result<(), Refusal> {
        for (k, sp) in self.iter().enumerate() {
            let between = || format!("{at}.{k}.between");
            cx.index(between, sp.between[0])?;
            cx.index(between, sp.between[1])?;
            if sp.between[0] == sp.between[1] {
                return Err((between(), "a spring needs two different particles".into()));
            }
            non_negative(|| format!("{at}.{k}.k"), sp.k)?;
            non_negative(|| format!("{at}.{k}.damping"), sp.damping)?;
            if let Some(l) = sp.rest_length {
                non_negative(|| format!("{at}.{k}.rest_length"), l)?;
            }
        }
        Ok(())
    }

    /// The listed springs, then the generated ones (the cloth's), in one effect; the buffer
    /// for all of them is reserved fallibly.
    fn build(&self, cx: &Build) -> Result<Option<Box<dyn Effect>>, String> {
        let x = &cx.state.x;
        let count = self.len().saturating_add(cx.generated_springs.count);
        let mut springs: Vec<Spring> = Vec::new();
        springs.try_reserve_exact(count).map_err(|_| {
            format!(
                "out of memory: {count} springs need {} bytes",
                count.saturating_mul(std::mem::size_of::<Spring>())
            )
        })?;
        springs.extend(self.iter().map(|sp| {
            let [i, j] = sp.between;
            Spring {
                i,
                j,
                k: sp.k,
                damping: sp.damping,
                rest: sp.rest_length.unwrap_or_else(|| (x[i] - x[j]).norm()),
            }
        }));
        (cx.generated_springs.append)(x, &mut springs);
        Ok((!springs.is_empty()).then(|| Box::new(Springs::new(springs)) as Box<dyn Effect>))
    }
}

#[derive(Clone, Debug)]
pub struct Spring {
    pub i: usize,
    pub j: usize,
    pub k: f64,
    pub damping: f64,
    pub rest: f64,
}

pub struct Springs {
    pub springs: Vec<Spring>,
    slots: Vec<PairSlots>,
}

/// Below this length (relative to the rest length) a spring has no direction.
const DEGENERATE: f64 = 1e-12;

/// How much of a negative transverse eigenvalue, as a fraction t of k (-t k), a spring may keep
/// in the Hessian of a step with matrix scale c2 = gamma^2 and still leave the system matrix
/// positive definite, given its ends' inertia shares a and b (kg): the pair's transverse
/// block [[a - c, c], [c, b - c]] (c = c2 t k) is positive definite iff c < ab / (a + b).
/// Half of that is used: a margin against rounding and the other springs' parts.
/// Why: the projection to 0 turns Newton into a slow fixed-point iteration wherever springs
/// are compressed (a cloth that recoils or folds); the exact block, where the inertia can
/// carry it, keeps Newton quadratic there.
fn keepable(a: f64, b: f64, c2: f64, k: f64) -> f64 {
    if a <= 0.0 || b <= 0.0 || c2 <= 0.0 || k <= 0.0 {
        return 0.0;
    }
    0.5 * (a * b / (a + b)) / (c2 * k)
}

/// Direction and length of a spring, or None when the particles coincide.
fn direction(s: &Spring, x: &[Vec3]) -> (Vec3, f64, Option<Vec3>) {
    let d = x[s.i] - x[s.j];
    let l = d.norm();
    let u = (l > DEGENERATE * s.rest.max(1e-6)).then(|| d / l);
    (d, l, u)
}

impl Springs {
    pub fn new(springs: Vec<Spring>) -> Self {
        Springs {
            springs,
            slots: Vec::new(),
        }
    }

    /// The transverse stiffness of a spring of length l as a fraction of k (its exact value
    /// 1 - L/l, negative under compression, as the projection keeps it).
    #[inline]
    fn transverse(&self, s: &Spring, l: f64, lin: &Linearization) -> f64 {
        // Under compression the exact Hessian's transverse eigenvalue k (1 - L/l) is
        // negative. Projected to 0 it keeps the system matrix SPD; with an inertia share it
        // is kept as far as the ends' inertia allows.
        let exact = 1.0 - s.rest / l;
        match lin.projection {
            Projection::Clamp => exact.max(0.0),
            Projection::Share(share) => exact.max(-keepable(share[s.i], share[s.j], -lin.cx, s.k)),
            Projection::Exact => exact,
        }
    }

    /// Force on particle i (f_j is its negative).
    fn force(s: &Spring, st: &State) -> Vec3 {
        let (d, l, u) = direction(s, &st.x);
        if s.rest == 0.0 {
            // A zero-length spring is linear: f = -k d, defined even when l = 0.
            let dv = st.v[s.i] - st.v[s.j];
            return -d * s.k - u.map_or(Vec3::zeros(), |u| u * (s.damping * dv.dot(&u)));
        }
        match u {
            Some(u) => {
                let dv = st.v[s.i] - st.v[s.j];
                -u * (s.k * (l - s.rest) + s.damping * dv.dot(&u))
            }
            None => Vec3::zeros(),
        }
    }
}

impl Effect for Springs {
    fn name(&self) -> &'static str {
        "springs"
    }

    fn add_force(&self, st: &State, f: &mut [Vec3]) {
        for s in &self.springs {
            let fi = Self::force(s, st);
            f[s.i] += fi;
            f[s.j] -= fi;
        }
    }

    fn linearize(&self, st: &State, lin: &mut Linearization) {
        for (s, slots) in self.springs.iter().zip(&self.slots) {
            let (d, l, u) = direction(s, &st.x);
            if let (Some(u), None) = (u, lin.frame) {
                // The common case, damping along the spring's own direction: both blocks are
                // a I + b u u^T, so the pair's block is too, written from six products.
                let transverse = self.transverse(s, l, lin);
                // A products-only pass (a Rosenbrock stage's K w) needs no force.
                if !lin.products_only {
                    let dv = st.v[s.i] - st.v[s.j];
                    let fe = if s.rest == 0.0 {
                        -d * s.k
                    } else {
                        -u * (s.k * (l - s.rest))
                    };
                    let fi = fe - u * (s.damping * dv.dot(&u));
                    lin.f[s.i] += fi;
                    lin.f[s.j] -= fi;
                }
                // kx = -k ((1 - t) u u^T + t I), dvv = -c u u^T.
                lin.pair_axis(
                    s.i,
                    s.j,
                    slots,
                    &u,
                    -s.k * transverse,
                    -s.k * (1.0 - transverse),
                    -s.damping,
                );
                continue;
            }
            // The damping's direction: at the frame when one is given (Linearization::frame).
            let ud = match lin.frame {
                Some(frame) => direction(s, frame).2,
                None => u,
            };
            let (fe, kx) = match u {
                Some(u) => {
                    let uu = outer(&u);
                    // Under compression the exact Hessian's transverse eigenvalue k (1 - L/l)
                    // is negative. Projected to 0 it keeps the system matrix SPD; with an
                    // inertia share it is kept as far as the ends' inertia allows.
                    let transverse = self.transverse(s, l, lin);
                    let kx = -(uu + (Mat3::identity() - uu) * transverse) * s.k;
                    let f = if s.rest == 0.0 {
                        -d * s.k
                    } else {
                        -u * (s.k * (l - s.rest))
                    };
                    (f, kx)
                }
                // Coincident ends: only a zero-length spring has a (linear) force there.
                None if s.rest == 0.0 => (-d * s.k, Mat3::from_diagonal_element(-s.k)),
                None => (Vec3::zeros(), Mat3::zeros()),
            };
            let (fd, dvv) = match ud {
                Some(ud) if s.damping != 0.0 => {
                    let dv = st.v[s.i] - st.v[s.j];
                    (-ud * (s.damping * dv.dot(&ud)), outer(&ud) * -s.damping)
                }
                _ => (Vec3::zeros(), Mat3::zeros()),
            };
            let fi = fe + fd;
            lin.f[s.i] += fi;
            lin.f[s.j] -= fi;
            lin.pair_xv(s.i, s.j, slots, &kx, &dvv);
        }
    }

    fn dissipation(&self, st: &State, frame: &[Vec3]) -> f64 {
        self.springs
            .iter()
            .filter(|s| s.damping != 0.0)
            .filter_map(|s| {
                let u = direction(s, frame).2?;
                let dv = st.v[s.i] - st.v[s.j];
                Some(0.5 * s.damping * dv.dot(&u).powi(2))
            })
            .sum()
    }

    fn potential(&self, st: &State) -> f64 {
        self.springs
            .iter()
            .map(|s| {
                let l = (st.x[s.i] - st.x[s.j]).norm();
                0.5 * s.k * (l - s.rest).powi(2)
            })
            .sum()
    }

    fn couplings(&self, out: &mut Vec<(u32, u32)>) {
        out.extend(self.springs.iter().map(|s| (s.i as u32, s.j as u32)));
    }

    fn bind(&mut self, m: &BlockMatrix) {
        self.slots = self
            .springs
            .iter()
            .map(|s| m.pair_slots(s.i as u32, s.j as u32))
            .collect();
    }

    fn rates(&self, st: &State) -> Rates {
        self.springs.iter().fold(Rates::default(), |r, s| {
            let inv_m = 1.0 / st.mass[s.i] + 1.0 / st.mass[s.j];
            r.max(Rates {
                stiffness: s.k * inv_m,
                damping: s.damping * inv_m,
            })
        })
    }
}
