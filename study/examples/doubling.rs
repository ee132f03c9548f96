//! What step doubling (`integrator.estimate = "doubling"`) costs against the embedded
//! estimate, on the study's smooth problems with diffsol's tolerances: adaptive runs of rk4,
//! ros34pw2 and rodas4 at rtol = atol = TOL, as the study's adaptive sweep runs them
//! (`keel_study::sweep::adaptive_row`: error at T against the problem's reference, time per
//! simulated second, median of repetitions for at least 0.2 s), both estimates in turn in
//! one process:
//!   cargo run --release -p keel-study --example doubling [PROBLEM ...]
//! (default: oscillator, damped-oscillator, spring-chain). Prints one markdown row per run.

use keel_sim::IntegratorKind;
use keel_study::problems::problems;
use keel_study::references::reference;
use keel_study::sweep::{adaptive_row, Timing};

fn main() -> Result<(), String> {
    let mut names: Vec<String> = std::env::args().skip(1).collect();
    if names.is_empty() {
        names = ["oscillator", "damped-oscillator", "spring-chain"]
            .map(String::from)
            .to_vec();
    }
    let timing = Timing {
        min_time: 0.2,
        min_reps: 3,
    };
    println!(
        "| problem | method | tol | estimate | steps | error at T | s per simulated s | stable |"
    );
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for p in problems(false)?
        .into_iter()
        .filter(|p| names.iter().any(|n| n == p.name))
    {
        let r = reference(&p, p.end_time)?;
        let mut doubled = p.clone();
        doubled.scene = p
            .scene
            .with_overrides(&["integrator.estimate=doubling".to_string()])
            .map_err(|e| e.to_string())?;
        for method in [
            IntegratorKind::Rk4,
            IntegratorKind::Ros34pw2,
            IntegratorKind::Rodas4,
        ] {
            for tol in [1e-2, 1e-4, 1e-6, 1e-8] {
                for (label, q) in [("embedded", &p), ("doubling", &doubled)] {
                    let row = adaptive_row(q, method, tol, &r, timing)?;
                    println!(
                        "| {} | {} | {tol:e} | {label} | {} | {:.2e} | {:.3e} | {} |",
                        p.name,
                        method.name(),
                        row.steps,
                        row.error,
                        row.cpu_per_sim_second,
                        row.stable
                    );
                }
            }
        }
    }
    Ok(())
}
