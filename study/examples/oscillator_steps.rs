//! Keel's best implicit runs on the study's oscillator, in a loop, for a profiler:
//!   cargo build --release -p keel-study --example oscillator_steps
//!   valgrind --tool=callgrind target/release/examples/oscillator_steps adaptive 1e-2 2000
//!   perf record -g target/release/examples/oscillator_steps fixed 32 200000
//! `adaptive TOL REPS`: rodas4 adaptive at rtol = atol = TOL from h0 = T/64 (the study's
//! adaptive row); `fixed N REPS`: rodas4 at h = T/N (the study's h sweep). Prints the time per
//! simulated second of the fastest repetition and the steps taken. The steps time their
//! parts as the server's do; KEEL_UNTIMED=1 turns that off, as the study does
//! (`Simulation::set_timing`).

use std::time::Instant;

use keel_sim::IntegratorKind;
use keel_study::problems::problems;
use keel_study::sweep::{configured, TIGHT};

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args.get(1).map(String::as_str).unwrap_or("adaptive");
    let value: f64 = args.get(2).and_then(|s| s.parse().ok()).unwrap_or(1e-2);
    let reps: u32 = args.get(3).and_then(|s| s.parse().ok()).unwrap_or(1000);
    let method = args
        .get(4)
        .and_then(|s| IntegratorKind::parse(s))
        .unwrap_or(IntegratorKind::Rodas4);
    let all = problems(false).expect("the study's problems");
    let p = all
        .iter()
        .find(|p| p.name == "oscillator")
        .expect("oscillator");
    let timing = std::env::var_os("KEEL_UNTIMED").is_none();
    let mut fastest = f64::INFINITY;
    let mut steps = 0u64;
    let mut its = 0u64;
    for _ in 0..reps {
        match mode {
            "adaptive" => {
                let h0 = p.end_time / p.tolerance_steps as f64;
                let scene = configured(&p.scene, method, h0, TIGHT.min(value * 1e-2))
                    .unwrap()
                    .with_overrides(&[
                        format!("integrator.rtol={value:?}"),
                        format!("integrator.atol={value:?}"),
                        "integrator.adaptive=true".to_string(),
                    ])
                    .unwrap();
                let mut sim = keel_sim::Simulation::new(scene).unwrap();
                sim.set_timing(timing);
                let mut c = sim.controller(h0);
                let t = Instant::now();
                steps = 0;
                while sim.time() < p.end_time * (1.0 - 1e-12) {
                    let r = sim.step_adaptive(&mut c, p.end_time - sim.time());
                    its += u64::from(r.error_rejections);
                    steps += 1;
                }
                fastest = fastest.min(t.elapsed().as_secs_f64());
            }
            _ => {
                let n = value as u64;
                let scene = configured(&p.scene, method, p.end_time / n as f64, TIGHT).unwrap();
                let mut sim = keel_sim::Simulation::new(scene).unwrap();
                sim.set_timing(timing);
                let t = Instant::now();
                for _ in 0..n {
                    let r = sim.step();
                    its += u64::from(r.iterations);
                }
                steps = n;
                fastest = fastest.min(t.elapsed().as_secs_f64());
            }
        }
    }
    eprintln!("linear iterations (fixed) or rejections (adaptive, all repetitions): {its}");
    println!(
        "{} {mode} {value}: {steps} steps, {:.3e} s per simulated second ({:.0} ns a step)",
        method.name(),
        fastest / p.end_time,
        fastest / steps as f64 * 1e9
    );
}
