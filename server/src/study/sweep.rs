//! One measured run: a problem with one integrator, h and solver tolerance, timed and
//! compared with the reference; and the stability probe of the explicit methods.

use std::time::Instant;

use super::problems::Problem;
use super::references::{relative_error, RefState};
use crate::sim::{IntegratorKind, Scene, Simulation, State};

/// Which sweep a row belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sweep {
    /// h varies, solver at a tight tolerance.
    Step,
    /// Solver (and Newton) tolerance varies at a frame-sized h.
    Tolerance,
    /// diffsol, adaptive, its tolerance varies.
    Peer,
}

impl Sweep {
    pub fn name(self) -> &'static str {
        match self {
            Sweep::Step => "h",
            Sweep::Tolerance => "tolerance",
            Sweep::Peer => "peer",
        }
    }
}

/// Solver and Newton tolerance of the h sweep: tight enough not to hide the truncation error
/// above 1e-9, loose enough for Newton's relative residual to reach it at the smallest h.
pub const TIGHT: f64 = 1e-10;

/// One row of the results.
#[derive(Clone, Debug)]
pub struct Row {
    pub problem: &'static str,
    pub method: String,
    pub sweep: Sweep,
    /// The fixed step (for diffsol: end time / steps taken, its mean step).
    pub h: f64,
    pub steps: u64,
    pub tolerance: f64,
    pub stable: bool,
    pub error: f64,
    pub energy_error: f64,
    /// Time of the run (one thread, monotonic clock) per simulated second.
    pub cpu_per_sim_second: f64,
    pub newton_per_step: f64,
    pub linear_per_step: f64,
    /// Steps whose solve or Newton loop stopped at its iteration cap.
    pub unconverged_steps: u64,
    /// The core's own estimate said h is over the explicit limit.
    pub over_core_limit: bool,
}

/// What a run measures.
pub struct Measured {
    pub state: State,
    /// No step refused or retried, and (explicit) the end state within the motion's size.
    pub stable: bool,
    pub seconds_per_run: f64,
    pub newton: u64,
    pub linear: u64,
    pub unconverged: u64,
    pub over_core_limit: bool,
}

fn configured(
    scene: &Scene,
    method: IntegratorKind,
    h: f64,
    tolerance: f64,
) -> Result<Scene, String> {
    scene
        .with_overrides(&[
            format!("integrator.method={}", method.name()),
            format!("integrator.dt={h:?}"),
            format!("solver.tolerance={tolerance:?}"),
            format!("integrator.newton_tolerance={tolerance:?}"),
        ])
        .map_err(|e| e.to_string())
}

/// Runs `steps` steps of h = horizon / steps, repeated until `min_time` has passed (small
/// runs take microseconds: one alone would time the clock).
pub fn run(
    p: &Problem,
    method: IntegratorKind,
    steps: u64,
    tolerance: f64,
    horizon: f64,
    reference: &RefState,
    min_time: f64,
) -> Result<Measured, String> {
    let h = horizon / steps as f64;
    let scene = configured(&p.scene, method, h, tolerance)?;
    let initial = scene.initial_state();
    let mut total = 0.0;
    let mut reps = 0u32;
    loop {
        let mut sim = Simulation::new(scene.clone()).map_err(|e| e.to_string())?;
        let (mut newton, mut linear, mut unconverged) = (0u64, 0u64, 0u64);
        let mut refused = false;
        let mut over = false;
        let t = Instant::now();
        for _ in 0..steps {
            let r = sim.step();
            newton += u64::from(r.newton_iterations);
            linear += u64::from(r.iterations);
            unconverged += u64::from(!r.converged);
            over |= r.over_stability_limit;
            if r.rejected || r.retries > 0 {
                refused = true;
                break;
            }
        }
        total += t.elapsed().as_secs_f64();
        reps += 1;
        let state = sim.state().clone();
        let blown =
            method.is_explicit() && !(relative_error(&state, &reference.state, &initial) <= 1.0);
        let stable = !refused && state.is_finite() && !blown;
        if !stable || total >= min_time || reps >= 10_000 {
            return Ok(Measured {
                state,
                stable,
                seconds_per_run: total / f64::from(reps),
                newton,
                linear,
                unconverged,
                over_core_limit: over,
            });
        }
    }
}

/// A row of the h or tolerance sweep.
pub fn row(
    p: &Problem,
    method: IntegratorKind,
    steps: u64,
    tolerance: f64,
    sweep: Sweep,
    reference: &RefState,
    min_time: f64,
) -> Result<Row, String> {
    let m = run(p, method, steps, tolerance, p.end_time, reference, min_time)?;
    let initial = p.scene.initial_state();
    let energy = super::references::energy_of(&p.scene, &m.state).unwrap_or(f64::NAN);
    let per_step = |n: u64| n as f64 / steps as f64;
    Ok(Row {
        problem: p.name,
        method: method.name().to_string(),
        sweep,
        h: p.end_time / steps as f64,
        steps,
        tolerance,
        stable: m.stable,
        error: relative_error(&m.state, &reference.state, &initial),
        energy_error: ((energy - reference.energy) / reference.energy_scale).abs(),
        cpu_per_sim_second: m.seconds_per_run / p.end_time,
        newton_per_step: per_step(m.newton),
        linear_per_step: per_step(m.linear),
        unconverged_steps: m.unconverged,
        over_core_limit: m.over_core_limit,
    })
}

/// The stability probe of an explicit method: the largest h = horizon / n that stays stable
/// over the horizon, by bisection on n (assuming stability is monotone in h). None when no n
/// up to `max_steps` is stable.
pub struct Probe {
    pub largest_stable_h: Option<f64>,
    /// The smallest h found unstable (None when even h = horizon was stable).
    pub smallest_unstable_h: Option<f64>,
    pub core_estimate: Option<f64>,
}

pub fn probe(
    p: &Problem,
    method: IntegratorKind,
    reference: &RefState,
    max_steps: u64,
) -> Result<Probe, String> {
    let horizon = p.probe_time;
    let stable = |n: u64| -> Result<bool, String> {
        Ok(run(p, method, n, TIGHT, horizon, reference, 0.0)?.stable)
    };
    let core_estimate = Simulation::new(configured(&p.scene, method, horizon, TIGHT)?)
        .map_err(|e| e.to_string())?
        .explicit_step_limit();
    if stable(1)? {
        return Ok(Probe {
            largest_stable_h: Some(horizon),
            smallest_unstable_h: None,
            core_estimate,
        });
    }
    // Double n until stable, then bisect between the last unstable and the first stable n.
    let mut lo = 1u64;
    let mut hi = 2u64;
    while !stable(hi)? {
        lo = hi;
        hi *= 2;
        if hi > max_steps {
            return Ok(Probe {
                largest_stable_h: None,
                smallest_unstable_h: Some(horizon / lo as f64),
                core_estimate,
            });
        }
    }
    while hi - lo > 1 {
        let mid = lo + (hi - lo) / 2;
        if stable(mid)? {
            hi = mid;
        } else {
            lo = mid;
        }
    }
    Ok(Probe {
        largest_stable_h: Some(horizon / hi as f64),
        smallest_unstable_h: Some(horizon / lo as f64),
        core_estimate,
    })
}
