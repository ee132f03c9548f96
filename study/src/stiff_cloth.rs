//! `keel-study stiff-cloth`: issue 13's stiff cloth, the shipped 32 x 32 cloth with its
//! stretch springs at 1e4 N/m (scenes/cloth.toml with `cloth.stretch=1e4`, the study's
//! guards off), falling from flat for [`END_TIME`]. Between particles of 1/1024 kg the
//! stretch springs oscillate at w = sqrt(2 k / m) = 4525 rad/s, so an explicit method is held
//! to h < 2.8 / w = 6.2e-4 s by stability while the cloth's motion is slow.
//!
//! Not a problem of the full study (`study accuracy` runs every method over the whole h,
//! tolerance and adaptive sweeps, and an implicit method on 1024 particles at the smallest
//! h or the tightest tolerance takes minutes): a reduced set of runs, each timed and
//! compared as the study does ([`sweep::row`], [`sweep::adaptive_row`]), against a
//! reference that is the cheapest honest one here: adaptive rodas4 at rtol = atol =
//! [`REFERENCE_TOL`] (solves at the study's TIGHT, 1e-10), checked against the same at ten times the tolerance.
//! The cheapest implicit and the cheapest explicit run reaching error 1e-2 and 1e-4 are
//! printed with their ratio.

use std::time::Instant;

use keel_sim::adapt::Controller;
use keel_sim::{IntegratorKind, Simulation, State};

use super::problems::{scene, Problem, Rate, Reference, CLOTH};
use super::references::{energy_of, relative_error, Bound, RefState};
use super::sweep::{adaptive_row, configured, row, Row, Sweep, Timing, TIGHT};

pub const END_TIME: f64 = 0.25;
pub const STRETCH: f64 = 1e4;
pub const REFERENCE_TOL: f64 = 1e-7;

/// The problem (its `reference` field names the method; the reference itself is computed by
/// [`reference`]).
pub fn problem() -> Result<Problem, String> {
    Ok(Problem {
        name: "cloth-32-stretch-1e4",
        description: "stiff: the cloth scene as shipped (32 x 32, 1 kg) with stretch springs at 1e4 N/m, falling",
        scene: scene(
            CLOTH,
            "scenes/cloth.toml",
            &[format!("cloth.stretch={STRETCH:?}")],
        )?,
        end_time: END_TIME,
        reference: Reference::Computed {
            method: IntegratorKind::Rodas4,
            steps: 0,
        },
        rate: Rate::Oscillation {
            omega: (2.0 * STRETCH * 1024.0).sqrt(),
            decay: 0.0,
        },
        steps: Vec::new(),
        tolerance_steps: 32,
        smooth: false,
        peer: false,
    })
}

/// Adaptive rodas4 at `tol` to the end time, solves at TIGHT: the end state, the size of
/// the motion along the way, the steps and the seconds it took.
fn adaptive_run(p: &Problem, tol: f64) -> Result<(State, Bound, u64, f64), String> {
    let method = IntegratorKind::Rodas4;
    let h0 = p.end_time / p.tolerance_steps as f64;
    let scene = configured(&p.scene, method, h0, TIGHT)?
        .with_overrides(&[
            format!("integrator.rtol={tol:?}"),
            format!("integrator.atol={tol:?}"),
        ])
        .map_err(|e| e.to_string())?;
    let mut sim = Simulation::new(scene).map_err(|e| e.to_string())?;
    let mut c = Controller::new(method, h0);
    let mut bound = Bound::new(sim.state().len());
    bound.include(sim.state());
    let t = Instant::now();
    let mut steps = 0u64;
    while sim.time() < p.end_time * (1.0 - 1e-12) {
        let r = sim.step_adaptive(&mut c, p.end_time - sim.time());
        if r.rejected || r.at_min_dt {
            return Err(format!(
                "the reference run failed at t = {}: {r:?}",
                sim.time()
            ));
        }
        steps += 1;
        bound.include(sim.state());
        if steps % 50 == 0 {
            eprintln!(
                "  reference at tol {tol:e}: t = {:.4} s, {steps} steps",
                sim.time()
            );
        }
    }
    Ok((sim.state().clone(), bound, steps, t.elapsed().as_secs_f64()))
}

/// The reference and a line describing it.
pub fn reference(p: &Problem) -> Result<(RefState, String), String> {
    let (state, bound, steps, seconds) = adaptive_run(p, REFERENCE_TOL)?;
    let (check, _, check_steps, _) = adaptive_run(p, 10.0 * REFERENCE_TOL)?;
    let self_check = relative_error(&check, &state, bound.scale);
    let energy = energy_of(&p.scene, &state)?;
    let e0 = energy_of(&p.scene, &p.scene.initial_state())?;
    let line = format!(
        "reference: adaptive rodas4 at rtol = atol = {REFERENCE_TOL:e} ({steps} steps, {seconds:.1} s); \
         the same at {:e} ({check_steps} steps) differs from it by {self_check:.2e}",
        10.0 * REFERENCE_TOL
    );
    Ok((
        RefState {
            state,
            energy,
            self_check: Some(self_check),
            energy_scale: e0.abs().max(energy.abs()).max(f64::MIN_POSITIVE),
            bound,
        },
        line,
    ))
}

/// The runs: adaptive at rtol = atol in 1e-1 .. 1e-6 for every method with an estimate
/// except the first-order explicit ones (their runs to 1e-4 on this problem take millions of
/// steps), and fixed h for rk4 (at and below its stable step) and rodas4, ros34pw2,
/// implicit-euler (down to 1/1024 of the end time).
pub fn runs(p: &Problem, reference: &RefState, timing: Timing) -> Result<Vec<Row>, String> {
    let mut rows = Vec::new();
    let adaptive = [
        IntegratorKind::Rk4,
        IntegratorKind::ImplicitEuler,
        IntegratorKind::Bdf2,
        IntegratorKind::Ros34pw2,
        IntegratorKind::Rodas4,
    ];
    for method in adaptive {
        for e in 1..=6 {
            let tol = 10f64.powi(-e);
            // First-order implicit methods at the tightest tolerances: too many steps.
            if method == IntegratorKind::ImplicitEuler && e > 4 {
                continue;
            }
            let r = adaptive_row(p, method, tol, reference, timing)?;
            eprintln!(
                "  {} adaptive tol {tol:e}: {} steps, error {:.2e}, {:.3e} s/s",
                method.name(),
                r.steps,
                r.error,
                r.cpu_per_sim_second
            );
            rows.push(r);
        }
    }
    let fixed: [(IntegratorKind, std::ops::RangeInclusive<u32>); 4] = [
        (IntegratorKind::Rk4, 9..=13),
        (IntegratorKind::ImplicitEuler, 4..=10),
        (IntegratorKind::Ros34pw2, 3..=9),
        (IntegratorKind::Rodas4, 3..=9),
    ];
    for (method, powers) in fixed {
        for k in powers {
            let n = 1u64 << k;
            let r = row(p, method, n, TIGHT, Sweep::Step, reference, timing)?;
            eprintln!(
                "  {} h = T/{n}: stable {}, error {:.2e}, {:.3e} s/s",
                method.name(),
                r.stable,
                r.error,
                r.cpu_per_sim_second
            );
            rows.push(r);
        }
    }
    Ok(rows)
}

/// The cheapest stable run with error at most `level`, among the implicit (or explicit) ones.
pub fn cheapest(rows: &[Row], level: f64, implicit: bool) -> Option<&Row> {
    rows.iter()
        .filter(|r| r.stable && r.error <= level)
        .filter(|r| IntegratorKind::parse(&r.method).is_some_and(|k| k.is_explicit() != implicit))
        .min_by(|a, b| a.cpu_per_sim_second.total_cmp(&b.cpu_per_sim_second))
}

fn describe(r: &Row) -> String {
    match r.sweep {
        Sweep::Adaptive => format!(
            "{} adaptive, tol = {:e} ({} steps): {:.3e} s per simulated second, error {:.2e}",
            r.method, r.tolerance, r.steps, r.cpu_per_sim_second, r.error
        ),
        _ => format!(
            "{} h = {:.3e} ({} steps): {:.3e} s per simulated second, error {:.2e}",
            r.method, r.h, r.steps, r.cpu_per_sim_second, r.error
        ),
    }
}

/// Runs it all; prints the findings on standard output and writes the rows as CSV.
pub fn study(out: &std::path::Path) -> Result<(), String> {
    let start = Instant::now();
    let p = problem()?;
    let (reference, line) = reference(&p)?;
    println!("{}: {}", p.name, p.description);
    println!("{line}");
    let rows = runs(
        &p,
        &reference,
        Timing {
            min_time: 0.0,
            min_reps: 2,
        },
    )?;
    for level in [1e-2, 1e-4] {
        let imp = cheapest(&rows, level, true);
        let exp = cheapest(&rows, level, false);
        println!("error <= {level:e}:");
        println!("  implicit: {}", imp.map_or("none".to_string(), describe));
        println!("  explicit: {}", exp.map_or("none".to_string(), describe));
        if let (Some(i), Some(e)) = (imp, exp) {
            println!(
                "  explicit over implicit: {:.1}x",
                e.cpu_per_sim_second / i.cpu_per_sim_second
            );
        }
    }
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    super::report::write_csv(out, &rows)?;
    println!(
        "{} runs in {:.0} s; wrote {}",
        rows.len(),
        start.elapsed().as_secs_f64(),
        out.display()
    );
    Ok(())
}
