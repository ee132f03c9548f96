//! The estimator check: each method's embedded error estimate against its true local error,
//! on the problems with a closed form. One step of h from the exact state at t0 (bdf2 given
//! the exact state at t0 - h as its history), its `error_estimate` against the weighted RMS
//! norm of the true local error y1 - y(t0 + h) with the same scales (atol = 1e-6, rtol =
//! 1e-3, sc = atol + rtol max(|y0|, |y1|), over the free coordinates), for h = T / n,
//! n in [`STEPS`], and t0 at [`STARTS`] points of [h, T - h]. Samples whose true error is at
//! the rounding level (norm below [`FLOOR`]) are left out. Every method is checked with
//! its embedded estimate, and rk4, ros34pw2 and rodas4 also with step doubling
//! (`integrator.estimate = "doubling"`: the step of h is then two kept steps of h/2).

use keel_sim::{Estimate, IntegratorKind, Simulation, State};

use super::problems::{exact_state, Problem, Reference};
use super::sweep::{configured, TIGHT};

pub const STEPS: [u64; 3] = [16, 64, 256];
pub const STARTS: usize = 12;
pub const FLOOR: f64 = 1e-6;
const ATOL: f64 = 1e-6;
const RTOL: f64 = 1e-3;

pub struct Check {
    pub method: IntegratorKind,
    pub estimate: Estimate,
    pub samples: usize,
    /// Estimated over true local error.
    pub median: f64,
    pub p05: f64,
    pub p95: f64,
}

/// Free coordinates of a scene (two per unconstrained direction of each particle), from its
/// constraints.
fn free_coordinates(p: &Problem) -> f64 {
    let n = p.scene.spec.particle_count() as f64;
    let removed: f64 = p
        .scene
        .spec
        .constraints
        .iter()
        .map(|c| {
            let per = match c.kind {
                keel_sim::scene::ConstraintKind::Pin => 3.0,
                keel_sim::scene::ConstraintKind::Line => 2.0,
                keel_sim::scene::ConstraintKind::Plane => 1.0,
            };
            per * c.particles.len() as f64
        })
        .sum();
    2.0 * (3.0 * n - removed)
}

fn weighted(y0: &State, y1: &State, exact: &State, free: f64) -> f64 {
    let mut sum = 0.0;
    for i in 0..y1.len() {
        for c in 0..3 {
            let sx = ATOL + RTOL * y0.x[i][c].abs().max(y1.x[i][c].abs());
            let sv = ATOL + RTOL * y0.v[i][c].abs().max(y1.v[i][c].abs());
            sum += ((y1.x[i][c] - exact.x[i][c]) / sx).powi(2)
                + ((y1.v[i][c] - exact.v[i][c]) / sv).powi(2);
        }
    }
    (sum / free).sqrt()
}

fn quantile(sorted: &[f64], q: f64) -> f64 {
    if sorted.is_empty() {
        return f64::NAN;
    }
    let i = (q * (sorted.len() - 1) as f64).round() as usize;
    sorted[i.min(sorted.len() - 1)]
}

/// The check of every method over the smooth problems with a closed form.
pub fn check(problems: &[Problem]) -> Result<Vec<Check>, String> {
    let mut out = Vec::new();
    let runs = IntegratorKind::ALL
        .into_iter()
        .map(|k| (k, Estimate::Embedded))
        .chain(
            IntegratorKind::ALL
                .into_iter()
                .filter(|k| k.doubles())
                .map(|k| (k, Estimate::Doubling)),
        );
    for (method, estimate) in runs {
        let mut ratios = Vec::new();
        for p in problems.iter().filter(|p| p.smooth) {
            let Reference::Exact(f) = p.reference else {
                continue;
            };
            let free = free_coordinates(p);
            for n in STEPS {
                let h = p.end_time / n as f64;
                let scene = configured(&p.scene, method, h, TIGHT)?
                    .with_overrides(&[
                        format!("integrator.rtol={RTOL:?}"),
                        format!("integrator.atol={ATOL:?}"),
                        format!("integrator.estimate={}", estimate.name()),
                    ])
                    .map_err(|e| e.to_string())?;
                let mut sim = Simulation::new(scene).map_err(|e| e.to_string())?;
                sim.set_timing(false);
                let template = sim.state().clone();
                for j in 0..STARTS {
                    let t0 = h + (p.end_time - 2.0 * h) * j as f64 / STARTS as f64;
                    let y0 = exact_state(f, t0, &template);
                    sim.set_motion(&y0)?;
                    sim.set_time(t0, 1);
                    if method == IntegratorKind::Bdf2 {
                        sim.set_history(&exact_state(f, t0 - h, &template), h);
                    }
                    let r = sim.step();
                    if r.rejected || !sim.state().is_finite() {
                        continue;
                    }
                    let exact = exact_state(f, t0 + h, &template);
                    let truth = weighted(&y0, sim.state(), &exact, free);
                    if truth > FLOOR && r.error_estimate.is_finite() {
                        ratios.push(r.error_estimate / truth);
                    }
                }
            }
        }
        ratios.sort_by(f64::total_cmp);
        out.push(Check {
            method,
            estimate,
            samples: ratios.len(),
            median: quantile(&ratios, 0.5),
            p05: quantile(&ratios, 0.05),
            p95: quantile(&ratios, 0.95),
        });
    }
    Ok(out)
}

/// The checks as a markdown table (the report's section and `keel-study estimator`).
pub fn table(checks: &[Check]) -> String {
    let mut o = String::from(
        "| method | estimate | samples | median | 5% | 95% |\n|---|---|---|---|---|---|\n",
    );
    for c in checks {
        o.push_str(&format!(
            "| {} | {} | {} | {:.3} | {:.3} | {:.3} |\n",
            c.method.name(),
            c.estimate.name(),
            c.samples,
            c.median,
            c.p05,
            c.p95
        ));
    }
    o
}
