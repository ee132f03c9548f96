//! `keel-study stiff-cloth`: issue 13's stiff cloth, the shipped 32 x 32 cloth with its
//! stretch springs at 1e4 N/m (scenes/cloth.toml with `cloth.stretch=1e4`, the study's
//! guards off), falling from flat for [`END_TIME`]. Between particles of 1/1024 kg the
//! stretch springs oscillate at w = sqrt(2 k / m) = 4525 rad/s, so an explicit method is held
//! to h < 2.8 / w = 6.2e-4 s by stability while the cloth's motion is slow.
//!
//! Not a problem of the full study (`study accuracy` runs every method over the whole h,
//! tolerance and adaptive sweeps, and an implicit method on 1024 particles at the smallest
//! h or the tightest tolerance takes minutes): a reduced set of runs, each timed and
//! compared as the study does ([`sweep::row`], [`sweep::adaptive_row`]), against the
//! cheapest honest reference here, rk4 far inside its stability limit (see [`reference`]).
//! The cheapest implicit and the cheapest explicit run reaching error 1e-2 and 1e-4 are
//! printed with their ratio.
//!
//! Measured (2026-12-16, 23:41, load about 2 from another build; 35 runs, 36 s): the
//! explicit method wins. At error <= 1e-2 rk4 adaptive at tol 1e-3 (569 steps, error 3.3e-4)
//! takes 0.56 s per simulated second, the best implicit run, adaptive rodas4 at tol 1e-3 (97
//! steps, error 2.7e-3), 2.13 s: 3.8x dearer. At 1e-4 no implicit run qualifies (the closest:
//! adaptive rodas4 at 1e-4, 277 steps, 3.5e-4). The same rodas4 run took 13.8 s (24.6x rk4's)
//! with the adaptive rows' solves at TIGHT, and 2.96-3.13 s with them at 1e-2 x tol
//! ([`super::sweep::ADAPTIVE_SOLVE`] is 1e-1 now; docs/accuracy/update.md).
//!
//! Why: the problem is stiff by a small factor only. rk4 at its stable step (h = T/1024
//! stable, T/512 not) takes about 570 steps; the implicit methods need about 100 for 1e-2,
//! and a step of theirs costs 20 to 30 rk4 steps (one assembly, one multigrid setup, four or
//! six solves on 1024 particles). At 1e-4 the error counts the stretch springs' vibration,
//! which the fall excites (m g / k = 1e-6 m a spring, a few 1e-3 m/s a particle: over 1024
//! particles, an estimated 1e-3 of the error's scale max_t ||y_ref|| = 67) and the springs'
//! damping has not removed by T: a method that damps it
//! is out, so every method has to resolve it, at h w of about 1, where rk4 already steps for
//! stability. The Rosenbrock methods at fixed h >= T/64 end far off (errors 1e3 to 1e10: with
//! the guards off, the linearisation of the rotating stretch springs at a large h is not
//! corrected by Newton), and implicit Euler, stable but damped and first order, ends at
//! 1.5e-1 at T/16 to 3.8e-2 at T/256. A stiffer cloth does not turn it round: at stretch
//! 1e6 adaptive rodas4 at tol 1e-2 takes 189 steps (25 ms each; the estimate resolves the
//! vibration), where rk4's stable step would take an estimated 4000 (not run;
//! docs/accuracy/update.md has the command).

use std::time::Instant;

use keel_sim::IntegratorKind;

use super::problems::{scene, Problem, Rate, Reference, CLOTH};
use super::references::RefState;
use super::sweep::{adaptive_row, row, Row, Sweep, Timing, TIGHT};

pub const END_TIME: f64 = 0.25;
pub const STRETCH: f64 = 1e4;
pub const REFERENCE_STEPS: u64 = 1 << 13;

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
            method: IntegratorKind::Rk4,
            steps: REFERENCE_STEPS,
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

/// The reference: rk4 at h = T / [`REFERENCE_STEPS`] (h w = 0.04, far inside its stability
/// limit h w < 2.8), checked against half the steps, through the study's own
/// [`super::references::reference`]; and a line describing it. An adaptive rodas4 reference at
/// rtol = atol = 1e-7 was tried first and is far dearer: it resolves the stretch springs'
/// vibration (amplitude about m g / k = 1e-6 m, 4.5e-3 m/s), taking h of about 1e-4 s with
/// six solves of 1024 particles each, 0.2 s a step on a loaded machine (200 steps reached
/// t = 0.049 s).
pub fn reference(p: &Problem) -> Result<(RefState, String), String> {
    let t = Instant::now();
    let r = super::references::reference(p, p.end_time)?;
    let line = format!(
        "reference: rk4 at h = {:.3e} ({REFERENCE_STEPS} steps, both runs {:.1} s); half the steps differ from it by {:.2e}",
        p.end_time / REFERENCE_STEPS as f64,
        t.elapsed().as_secs_f64(),
        r.self_check.unwrap_or(f64::NAN)
    );
    Ok((r, line))
}

/// The runs: adaptive at rtol = atol in 1e-1 .. 1e-4 for rk4 and the implicit methods with
/// an estimate of order above one (the first-order explicit ones would take millions of
/// steps), and fixed h for rk4 (around its stable step) and the Rosenbrock methods and
/// implicit Euler (h from T/8 or T/16 down).
pub fn runs(p: &Problem, reference: &RefState, timing: Timing) -> Result<Vec<Row>, String> {
    let mut rows = Vec::new();
    let adaptive = [
        IntegratorKind::Rk4,
        IntegratorKind::Ros34pw2,
        IntegratorKind::Rodas4,
        IntegratorKind::Bdf2,
    ];
    for method in adaptive {
        for e in 1..=4 {
            let tol = 10f64.powi(-e);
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
        (IntegratorKind::Rk4, 8..=11),
        (IntegratorKind::ImplicitEuler, 4..=8),
        (IntegratorKind::Ros34pw2, 3..=7),
        (IntegratorKind::Rodas4, 3..=7),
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

/// What the stiff cloth's runs found: the reference's description, every run, and per error
/// level the cheapest implicit and explicit runs reaching it.
pub struct Findings {
    pub description: String,
    pub reference: String,
    pub rows: Vec<Row>,
    /// (level, cheapest implicit, cheapest explicit).
    pub levels: Vec<(f64, Option<Row>, Option<Row>)>,
    pub seconds: f64,
}

impl Findings {
    /// One line per level: both runs and their ratio.
    pub fn lines(&self) -> Vec<String> {
        self.levels
            .iter()
            .map(|(level, imp, exp)| {
                let ratio = match (imp, exp) {
                    (Some(i), Some(e)) => {
                        let r = e.cpu_per_sim_second / i.cpu_per_sim_second;
                        if r > 1.0 {
                            format!("the explicit run costs {r:.1}x the implicit one: met")
                        } else {
                            format!("the explicit run is {:.1}x cheaper: not met", 1.0 / r)
                        }
                    }
                    (None, Some(_)) => "no implicit run reaches it: not met".to_string(),
                    (Some(_), None) => "no explicit run reaches it: met".to_string(),
                    (None, None) => "no run reaches it".to_string(),
                };
                format!(
                    "at {level:e}: implicit {}; explicit {}; {ratio}",
                    imp.as_ref().map_or("none".to_string(), describe),
                    exp.as_ref().map_or("none".to_string(), describe)
                )
            })
            .collect()
    }
}

/// The reference and every run, timed once each (`progress`: a line per run on standard
/// error).
pub fn measure() -> Result<Findings, String> {
    let start = Instant::now();
    let p = problem()?;
    let (reference, line) = reference(&p)?;
    let rows = runs(&p, &reference, Timing::ONCE)?;
    let levels = [1e-2, 1e-4]
        .into_iter()
        .map(|level| {
            (
                level,
                cheapest(&rows, level, true).cloned(),
                cheapest(&rows, level, false).cloned(),
            )
        })
        .collect();
    Ok(Findings {
        description: format!("{}: {}", p.name, p.description),
        reference: line,
        rows,
        levels,
        seconds: start.elapsed().as_secs_f64(),
    })
}

/// Runs it all; prints the findings on standard output and writes the rows as CSV.
pub fn study(out: &std::path::Path) -> Result<(), String> {
    let f = measure()?;
    println!("{}", f.description);
    println!("{}", f.reference);
    for line in f.lines() {
        println!("error {line}");
    }
    if let Some(dir) = out.parent() {
        std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    }
    super::report::write_csv(out, &f.rows)?;
    println!(
        "{} runs in {:.0} s; wrote {}",
        f.rows.len(),
        f.seconds,
        out.display()
    );
    Ok(())
}
