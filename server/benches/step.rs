//! Per-step cost of the implicit cloth step (32x32, 100x100, 316x316) with each solver, the
//! CG iterations per step, and per CG iteration the bytes touched over the time (effective
//! bandwidth) next to a plain streaming read of the same bytes, measured in the same run.
//! Also: what a scene does not list costs nothing (particle-on-line vs. cloth machinery).
//!
//! cargo bench -p keel-server --bench step [-- FILTER]   (FILTER matches a row's label)

use std::hint::black_box;
use std::time::{Duration, Instant};

use keel_server::sim::{Scene, Simulation};

fn scene(name: &str, sets: &[String]) -> Scene {
    let path = format!("{}/../scenes/{name}.toml", env!("CARGO_MANIFEST_DIR"));
    Scene::from_file(path.as_ref())
        .and_then(|s| s.with_overrides(sets))
        .unwrap_or_else(|e| panic!("{e}"))
}

fn median(xs: &mut [f64]) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[xs.len() / 2]
}

/// GB/s of a plain sum over `bytes` bytes of f64, best of a few passes.
fn stream_read(bytes: usize) -> f64 {
    let v = vec![1.0f64; bytes / 8];
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        black_box(v.iter().sum::<f64>());
        best = best.min(t.elapsed().as_secs_f64());
    }
    bytes as f64 / best / 1e9
}

/// Bytes one filtered PCG iteration touches: the matrix-vector product plus the vector
/// passes of the loop (dots, axpys, preconditioner with its 3x3 inverse blocks).
fn pcg_bytes_per_iteration(sim: &Simulation) -> usize {
    let n = sim.state().len();
    let vec3 = 24;
    // q = A p (in mul_bytes), p.q (2), x += a p, r -= a q (6), r.r (1), z = P r (2 + the
    // 72-byte blocks), r.z (2), p = z + b p (3).
    sim.matrix().mul_bytes() + n * (16 * vec3 + 72)
}

struct Row {
    label: String,
    particles: usize,
    ms_step: f64,
    iterations: f64,
    assemble_ms: f64,
    solve_ms: f64,
    ms_iter: f64,
    gbs: f64,
    stream_gbs: f64,
}

fn bench_cloth(
    n: usize,
    solver: &str,
    tolerance: &str,
    warm: usize,
    measure: usize,
    budget: Duration,
) -> Row {
    let sets = vec![
        format!("cloth.nx={n}"),
        format!("cloth.ny={n}"),
        format!("solver.kind={solver}"),
        format!("solver.tolerance={tolerance}"),
        "solver.max_iterations=2000".to_string(),
    ];
    let mut sim = scene("cloth", &sets).build().unwrap();
    for _ in 0..warm {
        sim.step();
    }
    let (mut ms, mut its, mut asm, mut sol) = (Vec::new(), 0.0, Vec::new(), Vec::new());
    let start = Instant::now();
    while ms.len() < measure && (ms.len() < 2 || start.elapsed() < budget) {
        let t = Instant::now();
        let r = sim.step();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        its += r.iterations as f64;
        asm.push(r.assemble_seconds * 1e3);
        sol.push(r.solve_seconds * 1e3);
    }
    let steps = ms.len() as f64;
    let iterations = its / steps;
    let solve_ms = median(&mut sol);
    let bytes = pcg_bytes_per_iteration(&sim);
    let (ms_iter, gbs) = if solver == "pcg" && iterations > 0.0 {
        let per = solve_ms / iterations;
        (per, bytes as f64 / (per * 1e-3) / 1e9)
    } else {
        (f64::NAN, f64::NAN)
    };
    Row {
        label: format!("cloth {n}x{n} {solver} tol {tolerance}"),
        particles: n * n,
        ms_step: median(&mut ms),
        iterations,
        assemble_ms: median(&mut asm),
        solve_ms,
        ms_iter,
        gbs,
        stream_gbs: stream_read(bytes),
    }
}

fn bench_small(name: &str, sets: &[String], steps: usize) -> f64 {
    let mut sim = scene(name, sets).build().unwrap();
    for _ in 0..100 {
        sim.step();
    }
    let mut best = f64::INFINITY;
    for _ in 0..5 {
        let t = Instant::now();
        for _ in 0..steps {
            black_box(sim.step());
        }
        best = best.min(t.elapsed().as_secs_f64() / steps as f64);
    }
    best * 1e9
}

fn main() {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    let want = |label: &str| filter.as_ref().is_none_or(|f| label.contains(f.as_str()));

    println!("## What a scene does not list costs nothing (ns/step, best of 5)");
    println!("| scene | ns/step |");
    println!("| --- | --- |");
    let smalls: [(&str, &str, Vec<String>); 4] = [
        ("particle-on-line", "particle-on-line", vec![]),
        ("particle-on-line-hard", "particle-on-line-hard", vec![]),
        ("spring-chain (6 particles)", "spring-chain", vec![]),
        (
            "cloth 2x2 (smallest cloth)",
            "cloth",
            vec!["cloth.nx=2".into(), "cloth.ny=2".into()],
        ),
    ];
    for (label, name, sets) in smalls {
        if want(label) {
            println!("| {label} | {:.0} |", bench_small(name, &sets, 20_000));
        }
    }

    println!();
    println!("## Implicit Euler cloth step, h = 1/60, from flat (median ms/step)");
    println!("| case | particles | ms/step | CG iterations/step | assembly ms | solve ms | ms/CG iteration | GB/s per CG iteration | stream read GB/s (same bytes) |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let cases: Vec<(usize, &str, &str, usize, usize, u64)> = vec![
        (32, "pcg", "1e-3", 30, 60, 10),
        (32, "cholesky", "1e-3", 30, 60, 10),
        (100, "pcg", "1e-3", 30, 30, 20),
        (100, "cholesky", "1e-3", 5, 10, 20),
        (316, "pcg", "1e-3", 3, 5, 60),
        (316, "cholesky", "1e-3", 1, 2, 60),
    ];
    for (n, solver, tol, warm, measure, secs) in cases {
        let label = format!("cloth {n}x{n} {solver} tol {tol}");
        if !want(&label) {
            continue;
        }
        let r = bench_cloth(n, solver, tol, warm, measure, Duration::from_secs(secs));
        println!(
            "| {} | {} | {:.2} | {:.1} | {:.2} | {:.2} | {:.3} | {:.1} | {:.1} |",
            r.label,
            r.particles,
            r.ms_step,
            r.iterations,
            r.assemble_ms,
            r.solve_ms,
            r.ms_iter,
            r.gbs,
            r.stream_gbs
        );
    }
}
