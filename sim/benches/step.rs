//! Per-step cost of the implicit step of `scenes/cloth-100.toml` at 32x32, 100x100 and
//! 316x316 with each solver, the CG iterations per step, the preconditioner's setup, and per
//! CG iteration the bytes touched over the time (effective bandwidth) next to a plain
//! streaming read of the same bytes, measured in the same run.
//! Also: what a scene does not list costs nothing (particle-on-line vs. cloth machinery), and
//! (`newton`) what implicit-newton and bdf2 cost against implicit-euler, on the cloths and on
//! the stiff cases of sim/tests/stability.rs: ms/step, steps/s, Newton and CG iterations;
//! (`rosenbrock`) what a stage of ros34pw2 and rodas4 costs beyond the first.
//!
//! cargo bench -p keel-sim --bench step [-- FILTER]   (FILTER matches a row's label, its end
//! if it ends in '$';
//! `strain` runs the correctness check against h/10; `bits` prints a hash of the states of
//! 40 steps of five multigrid cloths (a change that should keep every bit keeps every hash:
//! run it before and after); KEEL_BENCH_STEPS=N measures exactly N
//! steps per row, e.g. for `valgrind --tool=callgrind`; KEEL_BENCH_SETS="key=value ..." adds
//! scene overrides to every cloth row)

use std::hint::black_box;
use std::time::{Duration, Instant};

use keel_sim::solve::multigrid::LevelBytes;
use keel_sim::solve::{LinearSolver, Pcg};
use keel_sim::Scene;

mod common;
use common::stream_read;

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

struct Row {
    label: String,
    particles: usize,
    ms_step: f64,
    iterations: f64,
    assemble_ms: f64,
    solve_ms: f64,
    setup_ms: f64,
    precision: &'static str,
    ms_iter: f64,
    mb_iter: f64,
    gbs: f64,
    stream_gbs: f64,
    /// Of a CG iteration's bytes: the product A p, the vector passes, and each multigrid
    /// level's part of the V-cycle (finest first; empty without multigrid).
    split: Option<(usize, usize, Vec<LevelBytes>)>,
}

struct Case {
    n: usize,
    solver: &'static str,
    preconditioner: &'static str,
    tolerance: &'static str,
    threads: u32,
    warm: usize,
    measure: usize,
    budget: Duration,
}

fn sets(
    n: usize,
    solver: &str,
    preconditioner: &str,
    tolerance: &str,
    threads: u32,
) -> Vec<String> {
    vec![
        format!("solver.threads={threads}"),
        format!("cloth.nx={n}"),
        format!("cloth.ny={n}"),
        format!("solver.kind={solver}"),
        format!("solver.preconditioner={preconditioner}"),
        format!("solver.tolerance={tolerance}"),
        "solver.max_iterations=2000".to_string(),
    ]
}

fn label(c: &Case) -> String {
    match c.solver {
        "cholesky" => format!("cloth-100 at {0}x{0} cholesky", c.n),
        _ => format!(
            "cloth-100 at {0}x{0} pcg {1} tol {2}{3}",
            c.n,
            c.preconditioner,
            c.tolerance,
            if c.threads == 2 { ", 2 threads" } else { "" }
        ),
    }
}

fn bench_cloth(c: &Case) -> Row {
    let (n, solver, warm, measure, budget) = (c.n, c.solver, c.warm, c.measure, c.budget);
    // KEEL_BENCH_STEPS=N: exactly N measured steps whatever they take (for instruction
    // counts under valgrind, where the time budget would cut the run short).
    let (measure, budget) = match std::env::var("KEEL_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok())
    {
        Some(steps) => (steps, Duration::MAX),
        None => (measure, budget),
    };
    let mut sets = sets(n, solver, c.preconditioner, c.tolerance, c.threads);
    // KEEL_BENCH_SETS="key=value ...": more overrides for every cloth row (after the row's
    // own), e.g. "cloth.stretch=1e6" for a cloth stiff enough for an f64 hierarchy.
    if let Ok(more) = std::env::var("KEEL_BENCH_SETS") {
        sets.extend(more.split_whitespace().map(str::to_string));
    }
    let mut sim = scene("cloth-100", &sets).build().unwrap();
    for _ in 0..warm {
        sim.step();
    }
    let (mut ms, mut its, mut asm, mut sol, mut setup) =
        (Vec::new(), 0.0, Vec::new(), Vec::new(), Vec::new());
    let start = Instant::now();
    while ms.len() < measure && (ms.len() < 2 || start.elapsed() < budget) {
        let t = Instant::now();
        let r = sim.step();
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        its += r.iterations as f64;
        asm.push(r.assemble_seconds * 1e3);
        sol.push(r.solve_seconds * 1e3);
        setup.push(r.setup_seconds * 1e3);
    }
    let steps = ms.len() as f64;
    let iterations = its / steps;
    let (solve_ms, setup_ms) = (median(&mut sol), median(&mut setup));
    // The loop runs `iterations` times; before it, one product and one preconditioner
    // application more: iterations + 1 of them share the solve's time after the setup.
    let bytes = sim.solver().bytes_per_iteration(sim.matrix());
    let (ms_iter, gbs, mb_iter) = match bytes {
        Some(bytes) if iterations > 0.0 => {
            let per = (solve_ms - setup_ms) / (iterations + 1.0);
            (per, bytes as f64 / (per * 1e-3) / 1e9, bytes as f64 / 1e6)
        }
        _ => (f64::NAN, f64::NAN, f64::NAN),
    };
    let split = match sim.solver() {
        LinearSolver::Pcg(p) => p.multigrid().map(|m| {
            let passes =
                sim.matrix().dim() * Pcg::MULTIGRID_PASSES * std::mem::size_of::<keel_sim::Vec3>();
            (sim.matrix().mul_bytes(), passes, m.level_bytes())
        }),
        LinearSolver::Cholesky(_) => None,
    };
    Row {
        split,
        label: label(c),
        particles: n * n,
        ms_step: median(&mut ms),
        iterations,
        assemble_ms: median(&mut asm),
        solve_ms,
        setup_ms,
        precision: sim.solver().multigrid_precision().unwrap_or("f64"),
        ms_iter,
        mb_iter,
        gbs,
        stream_gbs: bytes.map_or(f64::NAN, stream_read),
    }
}

/// Where a multigrid CG iteration's bytes go, and the floor they set: the solve after its
/// setup moves (iterations + 1) times them, so at the streaming read's rate of the same run it
/// takes at least `floor` ms. A step cannot be faster than that floor plus its assembly and
/// setup, whatever the code, without fewer bytes a level or fewer iterations.
fn floor_table(rows: &[(&str, &str, &str, Row)]) {
    let mg: Vec<&Row> = rows
        .iter()
        .filter(|(_, p, _, r)| *p == "multigrid" && r.split.is_some())
        .map(|(.., r)| r)
        .collect();
    if mg.is_empty() {
        return;
    }
    println!();
    println!("## Where a multigrid CG iteration's bytes go, and the solve's streaming floor (one thread)");
    println!("| case | A p MB | vector passes MB | V-cycle MB by level, finest first (nodes, stored blocks a node) | MB/CG iteration | solve after setup ms | floor ms: (iterations + 1) x MB / stream | solve / floor |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- |");
    for r in mg {
        let Some((product, passes, levels)) = &r.split else {
            continue;
        };
        let by_level: Vec<String> = levels
            .iter()
            .map(|l| {
                format!(
                    "{:.2} ({}, {:.1})",
                    l.bytes as f64 / 1e6,
                    l.nodes,
                    l.blocks as f64 / l.nodes as f64
                )
            })
            .collect();
        let floor = (r.iterations + 1.0) * r.mb_iter / 1e3 / r.stream_gbs * 1e3;
        let solve = r.solve_ms - r.setup_ms;
        println!(
            "| {} | {:.2} | {:.2} | {} | {:.2} | {:.2} | {:.2} | {:.2} |",
            r.label,
            *product as f64 / 1e6,
            *passes as f64 / 1e6,
            by_level.join(" + "),
            r.mb_iter,
            solve,
            floor,
            solve / floor
        );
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

/// One integrator on one scene, from its start: `warm` steps, then `measure` steps timed one
/// by one. Every step's report is kept: the Newton and CG iterations, retries, stalls.
struct NewtonRow {
    ms_median: f64,
    ms_max: f64,
    steps_per_s: f64,
    newton_mean: f64,
    newton_max: u32,
    cg_mean: f64,
    retries: u32,
    unconverged_steps: usize,
    stalled_steps: usize,
}

fn bench_newton(scene: Scene, warm: usize, measure: usize) -> NewtonRow {
    let mut sim = scene.build().unwrap_or_else(|e| panic!("{e}"));
    for _ in 0..warm {
        sim.step();
    }
    let (mut ms, mut newton, mut cg) = (Vec::new(), 0u64, 0u64);
    let (mut newton_max, mut retries, mut unconverged, mut stalled) = (0, 0, 0, 0);
    let start = Instant::now();
    for _ in 0..measure {
        let t = Instant::now();
        let r = black_box(sim.step());
        ms.push(t.elapsed().as_secs_f64() * 1e3);
        newton += r.newton_iterations as u64;
        cg += r.iterations as u64;
        newton_max = newton_max.max(r.newton_iterations);
        retries += r.retries;
        unconverged += usize::from(!r.converged);
        stalled += usize::from(r.stalled);
    }
    let total = start.elapsed().as_secs_f64();
    let ms_max = ms.iter().cloned().fold(0.0, f64::max);
    NewtonRow {
        ms_median: median(&mut ms),
        ms_max,
        steps_per_s: measure as f64 / total,
        newton_mean: newton as f64 / measure as f64,
        newton_max,
        cg_mean: cg as f64 / measure as f64,
        retries,
        unconverged_steps: unconverged,
        stalled_steps: stalled,
    }
}

/// The Newton table: the cloths under the three implicit integrators, then the stiff cases.
fn newton_table(want: &dyn Fn(&str) -> bool) {
    println!();
    println!("## Newton: implicit-newton and bdf2 against implicit-euler (from the scene's start; ms/step median and max of the measured steps)");
    println!("| case | integrator | steps (warm + measured) | ms/step | max ms/step | steps/s | Newton iterations/step | max Newton iterations | CG iterations/step | retries | unconverged steps | stalled steps |");
    println!("| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |");
    let far = "name = \"far-equilibrium\"\n[integrator]\ndt = 0.016666666666666666\n\
        [[particles]]\nposition = [1e8, 0.0, 0.0]\nmass = 1.0\n\
        [[effects.anchors]]\nparticle = 0\npoint = [1e8, 0.0, 0.0]\nk = 1e9\n";
    let stiff_chain: Vec<String> = (0..5)
        .map(|i| format!("effects.springs.{i}.k=1e8"))
        .chain([1, 3, 5].map(|i| format!("particles.{i}.mass=1e-9")))
        .chain(["integrator.dt=1.0".to_string()])
        .collect();
    let s = |v: &[&str]| v.iter().map(|s| s.to_string()).collect::<Vec<String>>();
    // (label, scene file or None for the far equilibrium, sets, warm, measured)
    type NewtonCase<'a> = (&'a str, Option<&'a str>, Vec<String>, usize, usize);
    let cases: Vec<NewtonCase> = vec![
        (
            "cloth-100 at 32x32 (multigrid, tol 1e-2)",
            Some("cloth-100"),
            s(&["cloth.nx=32", "cloth.ny=32"]),
            0,
            60,
        ),
        (
            "cloth-100 at 100x100 (multigrid, tol 1e-2)",
            Some("cloth-100"),
            vec![],
            0,
            30,
        ),
        (
            "scenes/cloth.toml (32x32, block-jacobi)",
            Some("cloth"),
            vec![],
            0,
            60,
        ),
        (
            "scenes/cloth.toml at 12x12",
            Some("cloth"),
            s(&["cloth.nx=12", "cloth.ny=12"]),
            0,
            60,
        ),
        (
            "cloth 6x6, k = 1e8, h = 1 s",
            Some("cloth"),
            s(&[
                "cloth.nx=6",
                "cloth.ny=6",
                "cloth.stretch=1e8",
                "cloth.shear=1e8",
                "cloth.bend=1e8",
                "guard.max_speed=1e300",
                "integrator.dt=1.0",
            ]),
            0,
            8,
        ),
        (
            "chain k = 1e8, mass ratio 1e9, h = 1 s",
            Some("spring-chain"),
            stiff_chain,
            0,
            8,
        ),
        (
            "cloth 12x12, stretch 1e6, h = 0.5 s",
            Some("cloth"),
            s(&[
                "cloth.nx=12",
                "cloth.ny=12",
                "cloth.stretch=1e6",
                "integrator.dt=0.5",
            ]),
            0,
            20,
        ),
        ("rest at x = 1e8 m on a 1e9 N/m anchor", None, vec![], 0, 60),
    ];
    for (label, file, sets, warm, measure) in &cases {
        for method in ["implicit-euler", "implicit-newton", "bdf2"] {
            let row = format!("{label} | {method}");
            if !want(&format!("newton {row}")) {
                continue;
            }
            let mut sets = sets.clone();
            sets.push(format!("integrator.method={method}"));
            let sc = match file {
                Some(f) => scene(f, &sets),
                None => Scene::from_text(far, "far-equilibrium")
                    .and_then(|s| s.with_overrides(&sets))
                    .unwrap_or_else(|e| panic!("{e}")),
            };
            let r = bench_newton(sc, *warm, *measure);
            println!(
                "| {row} | {warm} + {measure} | {:.2} | {:.2} | {:.0} | {:.2} | {} | {:.1} | {} | {} | {} |",
                r.ms_median, r.ms_max, r.steps_per_s, r.newton_mean, r.newton_max, r.cg_mean,
                r.retries, r.unconverged_steps, r.stalled_steps
            );
        }
    }
}

/// The Rosenbrock methods against the one-stage implicit Euler on cloth-100 (warm start,
/// after a warm-up, multigrid at the scene's tolerance): ms/step, the assembly, setup and
/// solve parts, CG iterations and setups per step, and what each stage beyond the first costs
/// as a share of the one-stage step ((ms - ms_euler) / (stages - 1) / ms_euler).
/// A row runs when the filter matches "rosenbrock cloth-100 at NxN | METHOD" (so `rosenbrock`
/// runs them all, `rosenbrock cloth-100 at 32x32 | rodas4` one); KEEL_BENCH_STEPS=N measures N
/// steps per row after the 30 warm-up steps (for instruction counts under valgrind);
/// KEEL_BENCH_SETS adds overrides here too (e.g. "solver.tolerance=1e-4").
fn rosenbrock_table(want: &dyn Fn(&str) -> bool) {
    let row = |n: usize, method: &str| format!("rosenbrock cloth-100 at {n}x{n} | {method}");
    let methods = ["implicit-euler", "ros34pw2", "rodas4"];
    if ![32usize, 100]
        .iter()
        .any(|&n| methods.iter().any(|m| want(&row(n, m))))
    {
        return;
    }
    let fixed_steps: Option<usize> = std::env::var("KEEL_BENCH_STEPS")
        .ok()
        .and_then(|s| s.parse().ok());
    println!();
    println!("## Rosenbrock: a stage beyond the first against a one-stage implicit-Euler step (cloth-100, multigrid, tol 1e-2, median and mean ms/step after 30 warm-up steps; the mean counts the guard's retries)");
    println!("| case | integrator | stages | ms/step | mean ms/step | assembly ms | solve ms | of which setup ms | CG iterations/step | setups/step | retries | retried steps | per extra stage / one-stage step | the same on the means |");
    println!(
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    for n in [32usize, 100] {
        let (mut euler_ms, mut euler_mean) = (f64::NAN, f64::NAN);
        for (method, stages) in [("implicit-euler", 1usize), ("ros34pw2", 4), ("rodas4", 6)] {
            if !want(&row(n, method)) {
                continue;
            }
            let mut sets = vec![
                format!("cloth.nx={n}"),
                format!("cloth.ny={n}"),
                format!("integrator.method={method}"),
            ];
            if let Ok(more) = std::env::var("KEEL_BENCH_SETS") {
                sets.extend(more.split_whitespace().map(str::to_string));
            }
            let mut sim = scene("cloth-100", &sets).build().unwrap();
            for _ in 0..30 {
                sim.step();
            }
            let setups0 = sim.solver().setups();
            let steps = fixed_steps.unwrap_or(if n == 32 { 200 } else { 40 });
            let (mut ms, mut asm, mut sol, mut setup, mut its) =
                (Vec::new(), Vec::new(), Vec::new(), Vec::new(), 0u64);
            let (mut retries, mut retried) = (0, 0);
            for _ in 0..steps {
                let t = Instant::now();
                let r = black_box(sim.step());
                ms.push(t.elapsed().as_secs_f64() * 1e3);
                asm.push(r.assemble_seconds * 1e3);
                sol.push(r.solve_seconds * 1e3);
                setup.push(r.setup_seconds * 1e3);
                its += r.iterations as u64;
                retries += r.retries;
                retried += usize::from(r.retries > 0);
            }
            let mean = ms.iter().sum::<f64>() / ms.len() as f64;
            let setups = (sim.solver().setups() - setups0) as f64 / steps as f64;
            let m = median(&mut ms);
            if stages == 1 {
                (euler_ms, euler_mean) = (m, mean);
            }
            let share = |m: f64, euler: f64| {
                if stages > 1 {
                    format!("{:.0}%", 100.0 * (m - euler) / (stages - 1) as f64 / euler)
                } else {
                    "-".to_string()
                }
            };
            let (extra, extra_mean) = (share(m, euler_ms), share(mean, euler_mean));
            println!(
                "| cloth-100 at {n}x{n} | {method} | {stages} | {m:.2} | {mean:.2} | {:.2} | {:.2} | {:.2} | {:.1} | {setups:.2} | {retries} | {retried} | {extra} | {extra_mean} |",
                median(&mut asm),
                median(&mut sol),
                median(&mut setup),
                its as f64 / steps as f64,
            );
        }
    }
}

fn main() {
    let filter: Option<String> = std::env::args().skip(1).find(|a| !a.starts_with('-'));
    // A FILTER ending in '$' must match the end of the label (one row of a pair of twins).
    let want = |label: &str| {
        filter.as_ref().is_none_or(|f| match f.strip_suffix('$') {
            Some(end) => label.ends_with(end),
            None => label.contains(f.as_str()),
        })
    };

    println!("## What a scene does not list costs nothing (ns/step, best of 5)");
    println!("| scene | ns/step |");
    println!("| --- | --- |");
    // The rodas4 rows: a Rosenbrock step where a solve from zero is exact (one particle) and
    // where it iterates (the chain), whose fixed costs a cloth row does not show.
    let rodas4 = || vec!["integrator.method=rodas4".to_string()];
    let smalls: [(&str, &str, Vec<String>); 6] = [
        ("particle-on-line", "particle-on-line", vec![]),
        ("particle-on-line, rodas4", "particle-on-line", rodas4()),
        ("particle-on-line-hard", "particle-on-line-hard", vec![]),
        ("spring-chain (6 particles)", "spring-chain", vec![]),
        (
            "spring-chain (6 particles), rodas4",
            "spring-chain",
            rodas4(),
        ),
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
    println!(
        "## Implicit Euler step of cloth-100, h = 1/60, from flat (median ms/step; one thread unless the case says 2)"
    );
    println!("| case | particles | ms/step | CG iterations/step | assembly ms | solve ms | of which setup ms | preconditioner precision | ms/CG iteration | ns/CG iteration/particle | MB/CG iteration | GB/s per CG iteration | stream read GB/s (same bytes) | stream / achieved |");
    println!(
        "| --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- | --- |"
    );
    let case = |n, solver, preconditioner, tolerance, warm, measure, secs| Case {
        n,
        solver,
        preconditioner,
        tolerance,
        threads: 1,
        warm,
        measure,
        budget: Duration::from_secs(secs),
    };
    let cases = [
        case(32, "pcg", "block-jacobi", "1e-3", 30, 200, 10),
        case(32, "pcg", "block-jacobi", "1e-2", 30, 200, 10),
        case(32, "pcg", "multigrid", "1e-3", 30, 200, 10),
        case(32, "pcg", "multigrid", "1e-2", 30, 200, 10),
        case(32, "cholesky", "block-jacobi", "1e-3", 30, 60, 10),
        case(100, "pcg", "block-jacobi", "1e-3", 30, 30, 20),
        case(100, "pcg", "block-jacobi", "1e-2", 30, 30, 20),
        case(100, "pcg", "multigrid", "1e-3", 30, 60, 20),
        case(100, "pcg", "multigrid", "1e-2", 30, 60, 20),
        case(100, "cholesky", "block-jacobi", "1e-3", 5, 10, 20),
        case(316, "pcg", "block-jacobi", "1e-3", 3, 5, 60),
        case(316, "pcg", "multigrid", "1e-3", 3, 8, 60),
        case(316, "pcg", "multigrid", "1e-2", 3, 8, 60),
        case(316, "cholesky", "block-jacobi", "1e-3", 1, 2, 60),
    ];
    // PCG at tolerance 1e-2 also with its products A p on two threads (solver.threads = 2).
    let cases: Vec<Case> = cases
        .into_iter()
        .flat_map(|c| {
            let twin =
                (c.solver == "pcg" && c.tolerance == "1e-2").then_some(Case { threads: 2, ..c });
            std::iter::once(c).chain(twin)
        })
        .collect();
    let mut rows = Vec::new();
    for c in &cases {
        if !want(&label(c)) {
            continue;
        }
        let r = bench_cloth(c);
        println!(
            "| {} | {} | {:.2} | {:.1} | {:.2} | {:.2} | {:.2} | {} | {:.3} | {:.1} | {:.2} | {:.1} | {:.1} | {:.2} |",
            r.label,
            r.particles,
            r.ms_step,
            r.iterations,
            r.assemble_ms,
            r.solve_ms,
            r.setup_ms,
            r.precision,
            r.ms_iter,
            r.ms_iter * 1e6 / r.particles as f64,
            r.mb_iter,
            r.gbs,
            r.stream_gbs,
            r.stream_gbs / r.gbs
        );
        // The plot shows the one-thread rows (two threads: docs/performance.md, Threads).
        if c.threads == 1 {
            rows.push((c.solver, c.preconditioner, c.tolerance, r));
        }
    }
    floor_table(&rows);
    if let Ok(path) = std::env::var("KEEL_BENCH_PLOT") {
        // cargo runs benches in the package's directory: a relative path is taken from the
        // workspace root, where the command is typed.
        let path = match std::path::Path::new(&path).is_relative() {
            true => format!("{}/../{path}", env!("CARGO_MANIFEST_DIR")),
            false => path,
        };
        match plot(&path, &rows) {
            Ok(()) => println!("\n(plot written to {path})"),
            Err(e) => eprintln!("plot {path}: {e}"),
        }
    }

    newton_table(&want);
    rosenbrock_table(&want);
    bits_table(&want);

    if want("strain") {
        println!();
        println!(
            "## Correctness: edge strain of cloth-100 after 2 s against h/10 with tolerance 1e-8"
        );
        println!(
            "| size | run | mean strain | max strain | mean vs reference | max vs reference |"
        );
        println!("| --- | --- | --- | --- | --- | --- |");
        for n in [100, 32] {
            let size = format!("cloth.nx={n}");
            let size_y = format!("cloth.ny={n}");
            let reference = strain_after(
                &[
                    &size,
                    &size_y,
                    "solver.preconditioner=multigrid",
                    "solver.tolerance=1e-8",
                    "integrator.dt=0.0016666666666666668",
                ],
                1200,
            );
            println!(
                "| {n}x{n} | h/10, multigrid, tol 1e-8 (reference) | {:.5} | {:.5} | - | - |",
                reference.0, reference.1
            );
            for (name, pc, tol) in [
                ("h, multigrid, tol 1e-2", "multigrid", "1e-2"),
                ("h, multigrid, tol 1e-3", "multigrid", "1e-3"),
                ("h, block-jacobi, tol 1e-3", "block-jacobi", "1e-3"),
            ] {
                let (pc, tol) = (
                    format!("solver.preconditioner={pc}"),
                    format!("solver.tolerance={tol}"),
                );
                let (mean, max) = strain_after(&[&size, &size_y, &pc, &tol], 120);
                println!(
                    "| {n}x{n} | {name} | {mean:.5} | {max:.5} | {:+.1}% | {:+.1}% |",
                    100.0 * (mean / reference.0 - 1.0),
                    100.0 * (max / reference.1 - 1.0)
                );
            }
        }
    }
}

/// `bits`: a hash (FNV-1a over the bits of every x and v after each step) of 40 steps of
/// cloth-100 with multigrid in each of its forms: f32 on an even and an odd grid, f64 (a
/// system too stiff for f32), a level split between two threads, and rodas4's stages. Not a
/// check: equal hashes before and after a change say it kept every bit of these runs, which
/// docs/stability.md's tables (no multigrid among them) do not.
fn bits_table(want: &dyn Fn(&str) -> bool) {
    let configs: [(&str, &[&str]); 5] = [
        ("32x32, f32", &["cloth.nx=32", "cloth.ny=32"]),
        ("41x23, f32", &["cloth.nx=41", "cloth.ny=23"]),
        (
            "32x32, f64 (stretch and shear 1e5 N/m)",
            &[
                "cloth.nx=32",
                "cloth.ny=32",
                "cloth.stretch=1e5",
                "cloth.shear=1e5",
            ],
        ),
        (
            "160x5, 2 threads (a split level)",
            &["cloth.nx=160", "cloth.ny=5", "solver.threads=2"],
        ),
        (
            "24x24, rodas4",
            &["cloth.nx=24", "cloth.ny=24", "integrator.method=rodas4"],
        ),
    ];
    let label = |name: &str| format!("bits | cloth-100 at {name}");
    if !configs.iter().any(|(name, _)| want(&label(name))) {
        return;
    }
    println!();
    println!("## Bits: a hash of 40 steps' states (multigrid, the scene's tolerance)");
    println!("| case | precision | hash | CG iterations | unconverged steps |");
    println!("| --- | --- | --- | --- | --- |");
    for (name, sets) in configs {
        if !want(&label(name)) {
            continue;
        }
        let mut sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        sets.push("solver.preconditioner=multigrid".into());
        let mut sim = scene("cloth-100", &sets).build().unwrap();
        let (mut hash, mut iterations, mut unconverged) = (0xcbf29ce484222325u64, 0, 0);
        for _ in 0..40 {
            let r = sim.step();
            iterations += r.iterations;
            unconverged += usize::from(!r.converged);
            let st = sim.state();
            for (x, v) in st.x.iter().zip(&st.v) {
                for b in x.iter().chain(v.iter()).map(|c| c.to_bits()) {
                    hash = (hash ^ b).wrapping_mul(0x100000001b3);
                }
            }
        }
        let precision = sim.solver().multigrid_precision().unwrap_or("-");
        println!(
            "| {} | {precision} | {hash:016x} | {iterations} | {unconverged} |",
            label(name)
        );
    }
}

/// Mean and max strain |l - L|/L of the structural edges of cloth-100 after `steps` steps.
fn strain_after(sets: &[&str], steps: usize) -> (f64, f64) {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    let scene = scene("cloth-100", &sets);
    let c = scene.spec.cloth.clone().unwrap();
    let mut sim = scene.build().unwrap();
    for _ in 0..steps {
        sim.step();
    }
    let x = &sim.state().x;
    let (dx, dz) = (c.width / (c.nx - 1) as f64, c.height / (c.ny - 1) as f64);
    let (mut sum, mut max, mut count) = (0.0, 0.0f64, 0);
    for j in 0..c.ny {
        for i in 0..c.nx {
            let p = j * c.nx + i;
            for (q, rest) in [
                (i + 1 < c.nx).then(|| (p + 1, dx)),
                (j + 1 < c.ny).then(|| (p + c.nx, dz)),
            ]
            .into_iter()
            .flatten()
            {
                let strain = ((x[p] - x[q]).norm() - rest).abs() / rest;
                sum += strain;
                max = max.max(strain);
                count += 1;
            }
        }
    }
    (sum / count as f64, max)
}

/// ms/step against particle count, log-log, one line per solver configuration.
fn plot(
    path: &str,
    rows: &[(&'static str, &'static str, &'static str, Row)],
) -> Result<(), Box<dyn std::error::Error>> {
    use plotters::prelude::*;
    let root = SVGBackend::new(path, (900, 600)).into_drawing_area();
    root.fill(&WHITE)?;
    let mut chart = ChartBuilder::on(&root)
        .caption(
            "Implicit Euler cloth step, h = 1/60 (one core)",
            ("sans-serif", 22),
        )
        .margin(20)
        .x_label_area_size(50)
        .y_label_area_size(70)
        .build_cartesian_2d(
            (500f64..200_000f64).log_scale(),
            (0.1f64..100_000f64).log_scale(),
        )?;
    chart
        .configure_mesh()
        .x_desc("particles")
        .y_desc("ms per step")
        .draw()?;
    // One line per configuration, in order of first appearance (Cholesky ignores the rest).
    let key = |r: &(&'static str, &'static str, &'static str, Row)| match r.0 {
        "cholesky" => ("cholesky", "", ""),
        _ => (r.0, r.1, r.2),
    };
    let mut configs: Vec<(&str, &str, &str)> = Vec::new();
    for r in rows {
        if !configs.contains(&key(r)) {
            configs.push(key(r));
        }
    }
    let colours = [RED, BLUE, GREEN, BLACK, MAGENTA, CYAN];
    for (k, cfg) in configs.iter().enumerate() {
        let pts: Vec<(f64, f64)> = rows
            .iter()
            .filter(|r| key(r) == *cfg)
            .map(|r| (r.3.particles as f64, r.3.ms_step))
            .collect();
        let colour = colours[k % colours.len()];
        let name = match cfg.0 {
            "cholesky" => "faer sparse Cholesky".to_string(),
            _ => format!("PCG, {}, tol {}", cfg.1, cfg.2),
        };
        chart
            .draw_series(LineSeries::new(pts.clone(), colour.stroke_width(2)))?
            .label(name)
            .legend(move |(x, y)| {
                PathElement::new(vec![(x, y), (x + 20, y)], colour.stroke_width(2))
            });
        chart.draw_series(pts.iter().map(|&p| Circle::new(p, 4, colour.filled())))?;
    }
    let budget = [(500.0, 16.7), (200_000.0, 16.7)];
    chart
        .draw_series(LineSeries::new(budget, BLACK.mix(0.4)))?
        .label("16.7 ms (60 Hz)")
        .legend(|(x, y)| PathElement::new(vec![(x, y), (x + 20, y)], BLACK.mix(0.4)));
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .draw()?;
    root.present()?;
    Ok(())
}
