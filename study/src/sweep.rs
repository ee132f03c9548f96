//! One measured run: a problem with one integrator, h and solver tolerance, timed and
//! compared with the reference; and the stability probe of the explicit methods.

use std::time::Instant;

use super::problems::Problem;
use super::references::{relative_error, Bound, Profile, RefState};
use keel_sim::{IntegratorKind, Scene, Simulation, State};

/// Which sweep a row belongs to.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Sweep {
    /// h varies, solver at a tight tolerance.
    Step,
    /// Solver (and Newton) tolerance varies at a frame-sized h.
    Tolerance,
    /// diffsol, adaptive, its tolerance varies.
    Peer,
    /// Keel's own adaptive stepping (`Simulation::step_adaptive`, the PI controller on each
    /// method's embedded estimate), `integrator.rtol` = `atol` = the tolerance.
    Adaptive,
}

impl Sweep {
    pub fn name(self) -> &'static str {
        match self {
            Sweep::Step => "h",
            Sweep::Tolerance => "tolerance",
            Sweep::Peer => "peer",
            Sweep::Adaptive => "adaptive",
        }
    }
}

/// Solver and Newton tolerance of the h sweep: tight enough not to hide the truncation error
/// above 1e-9, loose enough for Newton's relative residual to reach it at the smallest h.
pub const TIGHT: f64 = 1e-10;

/// The adaptive sweep's solver and Newton tolerance, as a fraction of its target rtol = atol:
/// CVODE's factor for its Newton test (0.1 of the error target). The solves' tolerance is
/// relative to the step's right-hand side, whose size is that of the step's change, not of
/// the state the target is relative to, so a stage's error stays far below the target. On the
/// stiff cloth (`keel-study stiff-cloth`, docs/accuracy/update.md) the stable Rosenbrock rows
/// ended at the same errors to 2-3 digits with 1e-2, 1e-1 and 1 times tol, with the same
/// steps; bdf2's Newton took other steps and ended no worse; 1e-1 cost about a third less
/// than 1e-2.
pub const ADAPTIVE_SOLVE: f64 = 1e-1;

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

/// How long to time a run.
#[derive(Clone, Copy, Debug)]
pub struct Timing {
    pub min_time: f64,
    pub min_reps: u32,
}

impl Timing {
    pub const ONCE: Timing = Timing {
        min_time: 0.0,
        min_reps: 1,
    };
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

pub fn configured(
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

/// Runs `steps` steps of h, repeated until `min_time` has passed and at least `min_reps`
/// times (small runs take microseconds: one alone would time the clock); the time is the
/// fastest repetition's, the least disturbed by other work on the machine. `bound`: the size of the reference motion
/// over the run, which an explicit run that grows out of is unstable.
#[allow(clippy::too_many_arguments)]
pub fn run(
    p: &Problem,
    method: IntegratorKind,
    h: f64,
    steps: u64,
    tolerance: f64,
    bound: &Bound,
    timing: Timing,
) -> Result<Measured, String> {
    let scene = configured(&p.scene, method, h, tolerance)?;
    let mut total = 0.0;
    let mut fastest = f64::INFINITY;
    let mut reps = 0u32;
    loop {
        let mut sim = Simulation::new(scene.clone()).map_err(|e| e.to_string())?;
        // The study times whole runs, not a step's parts: no clock inside the step.
        sim.set_timing(false);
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
        let elapsed = t.elapsed().as_secs_f64();
        total += elapsed;
        fastest = fastest.min(elapsed);
        reps += 1;
        let state = sim.state().clone();
        // Any method: with the guards off an implicit one can blow up too (the Rosenbrock
        // methods on the cloth at large h end at errors of 1e3 to 1e13).
        let blown = bound.exceeded_by(&state);
        let stable = !refused && state.is_finite() && !blown;
        if !stable || (total >= timing.min_time && reps >= timing.min_reps) || reps >= 10_000 {
            return Ok(Measured {
                state,
                stable,
                seconds_per_run: fastest,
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
    timing: Timing,
) -> Result<Row, String> {
    let h = p.end_time / steps as f64;
    let m = run(p, method, h, steps, tolerance, &reference.bound, timing)?;
    let energy = super::references::energy_of(&p.scene, &m.state).unwrap_or(f64::NAN);
    let per_step = |n: u64| n as f64 / steps as f64;
    Ok(Row {
        problem: p.name,
        method: method.name().to_string(),
        sweep,
        h,
        steps,
        tolerance,
        stable: m.stable,
        error: relative_error(&m.state, &reference.state, reference.bound.scale),
        energy_error: ((energy - reference.energy) / reference.energy_scale).abs(),
        cpu_per_sim_second: m.seconds_per_run / p.end_time,
        newton_per_step: per_step(m.newton),
        linear_per_step: per_step(m.linear),
        unconverged_steps: m.unconverged,
        over_core_limit: m.over_core_limit,
    })
}

/// Steps of a stability probe: a per-step growth g shows as g^200, so the limit found is
/// where g passes about 1 + ln(2)/200.
pub const PROBE_STEPS: u64 = 200;
/// The probe's bracket, around the core's estimate e of the limit: [e / 1e4, 4 e].
pub const PROBE_ABOVE: f64 = 4.0;
const PROBE_BELOW: f64 = 1e-4;

/// The stability probe of an explicit method: the largest h for which PROBE_STEPS steps stay
/// inside the reference motion, by bisection on log h (assuming stability is monotone in h).
pub struct Probe {
    /// None: unstable even at the bracket's low end.
    pub largest_stable_h: Option<f64>,
    /// None: stable even at the bracket's high end.
    pub smallest_unstable_h: Option<f64>,
    pub core_estimate: Option<f64>,
}

/// The core's estimate of an explicit method's stable step on a problem.
pub fn core_estimate(p: &Problem, method: IntegratorKind) -> Result<Option<f64>, String> {
    Ok(
        Simulation::new(configured(&p.scene, method, p.end_time, TIGHT)?)
            .map_err(|e| e.to_string())?
            .explicit_step_limit(),
    )
}

pub fn probe(p: &Problem, method: IntegratorKind, profile: &Profile) -> Result<Probe, String> {
    let core = core_estimate(p, method)?;
    // The core says 0 for explicit Euler on an undamped oscillation (stable at no h): the
    // probe then brackets around the oscillation's own scale, symplectic Euler's 2/w.
    let centre = match core {
        Some(0.0) => core_estimate(p, IntegratorKind::SymplecticEuler)?,
        c => c,
    };
    let Some(estimate) = centre.filter(|e| e.is_finite() && *e > 0.0) else {
        return Err(format!(
            "{}: no explicit step estimate for {}",
            p.name,
            method.name()
        ));
    };
    let stable = |h: f64| -> Result<bool, String> {
        let horizon = h * PROBE_STEPS as f64;
        let bound = profile
            .at(horizon)
            .ok_or_else(|| format!("{}: the probe's reference is too short", p.name))?;
        Ok(run(p, method, h, PROBE_STEPS, TIGHT, bound, Timing::ONCE)?.stable)
    };
    let (mut lo, mut hi) = (estimate * PROBE_BELOW, estimate * PROBE_ABOVE);
    if !stable(lo)? {
        return Ok(Probe {
            largest_stable_h: None,
            smallest_unstable_h: Some(lo),
            core_estimate: core,
        });
    }
    if stable(hi)? {
        return Ok(Probe {
            largest_stable_h: Some(hi),
            smallest_unstable_h: None,
            core_estimate: core,
        });
    }
    // Geometric bisection to a relative width of 1e-4.
    while hi / lo > 1.0 + 1e-4 {
        let mid = (lo * hi).sqrt();
        if stable(mid)? {
            lo = mid;
        } else {
            hi = mid;
        }
    }
    Ok(Probe {
        largest_stable_h: Some(lo),
        smallest_unstable_h: Some(hi),
        core_estimate: core,
    })
}

/// A row of the adaptive sweep: `method` with adaptive steps from a first h of
/// T / `p.tolerance_steps` to the end time, at rtol = atol = `tol`, the solver and Newton at
/// [`ADAPTIVE_SOLVE`] times `tol` (tied to the target, as an adaptive code ties its Newton
/// and linear tolerances to rtol and atol: CVODE's 0.1 and 0.05, diffsol's from rtol and
/// atol; not TIGHT, at which the stiff cloth's rodas4 run at tol 1e-3 took 4.6 times the
/// time of 1e-2 x tol for the same steps and error: docs/accuracy/update.md). Unstable: a step refused or
/// retried, one accepted at the controller's smallest h above the tolerance, or an
/// end state out of the reference motion.
pub fn adaptive_row(
    p: &Problem,
    method: IntegratorKind,
    tol: f64,
    reference: &RefState,
    timing: Timing,
) -> Result<Row, String> {
    let h0 = p.end_time / p.tolerance_steps as f64;
    let scene = configured(&p.scene, method, h0, tol * ADAPTIVE_SOLVE)?
        .with_overrides(&[
            format!("integrator.rtol={tol:?}"),
            format!("integrator.atol={tol:?}"),
            "integrator.adaptive=true".to_string(),
        ])
        .map_err(|e| e.to_string())?;
    let mut total = 0.0;
    let mut fastest = f64::INFINITY;
    let mut reps = 0u32;
    loop {
        let mut sim = Simulation::new(scene.clone()).map_err(|e| e.to_string())?;
        sim.set_timing(false);
        let mut c = sim.controller(h0);
        let (mut newton, mut linear, mut unconverged) = (0u64, 0u64, 0u64);
        let mut refused = false;
        let mut over = false;
        let t = Instant::now();
        // At most 10^7 steps: an explicit method on a stiff problem pays for stability.
        let mut steps = 0u64;
        while sim.time() < p.end_time * (1.0 - 1e-12) && steps < 10_000_000 {
            let r = sim.step_adaptive(&mut c, p.end_time - sim.time());
            steps += 1;
            newton += u64::from(r.newton_iterations);
            linear += u64::from(r.iterations);
            unconverged += u64::from(!r.converged);
            over |= r.over_stability_limit;
            if r.rejected || r.retries > 0 || r.at_min_dt {
                refused = true;
                break;
            }
        }
        let elapsed = t.elapsed().as_secs_f64();
        total += elapsed;
        fastest = fastest.min(elapsed);
        reps += 1;
        let state = sim.state().clone();
        let blown = reference.bound.exceeded_by(&state);
        let stable =
            !refused && state.is_finite() && !blown && sim.time() >= p.end_time * (1.0 - 1e-9);
        if !stable || (total >= timing.min_time && reps >= timing.min_reps) || reps >= 10_000 {
            let energy = super::references::energy_of(&p.scene, &state).unwrap_or(f64::NAN);
            let per_step = |n: u64| n as f64 / steps.max(1) as f64;
            return Ok(Row {
                problem: p.name,
                method: method.name().to_string(),
                sweep: Sweep::Adaptive,
                h: p.end_time / steps.max(1) as f64,
                steps,
                tolerance: tol,
                stable,
                error: relative_error(&state, &reference.state, reference.bound.scale),
                energy_error: ((energy - reference.energy) / reference.energy_scale).abs(),
                cpu_per_sim_second: fastest / p.end_time,
                newton_per_step: per_step(newton),
                linear_per_step: per_step(linear),
                unconverged_steps: unconverged,
                over_core_limit: over,
            });
        }
    }
}
