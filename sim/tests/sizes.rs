//! Sizes and memory: every size is checked against the caps with checked arithmetic, the scene
//! file has a size limit, a scene too big for the machine is refused by an up-front estimate.
//! Also the multigrid on thin grids (coarsening by node count along the axis that still can,
//! never a dense bottom over BOTTOM_NODES). That none of these aborts the real process:
//! server/tests/sizes.rs.

mod common;
use common::sim;

use std::path::{Path, PathBuf};

use keel_sim::sizes::{
    check_memory, cloth_spring_count, estimate_bytes, mem_available, memory_limit, read_bounded,
    SolverMemory, MAX_PARTICLES, MAX_SPRINGS,
};
use keel_sim::solve::multigrid::BOTTOM_NODES;
use keel_sim::solve::LinearSolver;
use keel_sim::{Scene, Simulation};

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("keel-sizes-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

// ---- Caps, with checked arithmetic -------------------------------------------------------

#[test]
fn size_errors_name_the_field() {
    let base = Scene::default_scene();
    let err = |sets: &[&str]| {
        let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
        base.with_overrides(&sets).map(|_| ()).unwrap_err()
    };
    let e = err(&["cloth.nx=4611686018427387905", "cloth.ny=4"]);
    assert_eq!(e.field, "cloth.nx", "{e}");
    let e = err(&["cloth.ny=18446744073709551615"]);
    assert_eq!(e.field, "cloth.ny", "{e}");
    let cloth = |nx: usize, ny: usize| {
        let text = format!(
            "[integrator]\ndt = 0.01\n[cloth]\nnx = {nx}\nny = {ny}\n\
             stretch = 1.0\nshear = 1.0\nbend = 1.0\n"
        );
        Scene::from_text(&text, "t.toml").map(|_| ()).unwrap_err()
    };
    // Each under the cap, the product over it (and over u32).
    let e = cloth(3_000_000, 3_000_000);
    assert_eq!(e.field, "cloth", "{e}");
    assert!(e.to_string().contains("3000000 x 3000000"), "{e}");
    // Just over the cap, without overflow.
    let e = cloth(2000, 2001);
    assert_eq!(e.field, "cloth", "{e}");
    assert!(e.message.contains(&MAX_PARTICLES.to_string()), "{e}");
    // The cloth at the cap plus one listed particle: the total is over it.
    let text = r#"
        [integrator]
        dt = 0.01
        [[particles]]
        position = [0.0, 0.0, 0.0]
        mass = 1.0
        [cloth]
        nx = 2000
        ny = 2000
        stretch = 1.0
        shear = 1.0
        bend = 1.0
    "#;
    let e = Scene::from_text(text, "t.toml").unwrap_err();
    assert_eq!(e.field, "particles", "{e}");
    assert!(e.message.contains("1 listed particles and 4000000"), "{e}");
    // At the cap, the scene is accepted (not built).
    let s = base
        .with_overrides(&["cloth.nx=2000".into(), "cloth.ny=2000".into()])
        .unwrap();
    assert_eq!(s.particle_count(), MAX_PARTICLES);
    assert!(s.spring_count() <= MAX_SPRINGS);
}

#[test]
fn cloth_spring_count_matches_the_springs_built_and_never_overflows() {
    for (nx, ny) in [(2, 2), (2, 21), (3, 50), (7, 5)] {
        let s = common::scene(
            "cloth",
            &[&format!("cloth.nx={nx}"), &format!("cloth.ny={ny}")],
        );
        let sim = s.build().unwrap();
        assert_eq!(s.spring_count(), cloth_spring_count(nx, ny).unwrap());
        // The matrix holds the diagonal and both triangles of each distinct spring.
        assert_eq!(
            sim.matrix().block_count(),
            nx * ny + 2 * cloth_spring_count(nx, ny).unwrap(),
            "{nx} x {ny}"
        );
    }
    assert_eq!(cloth_spring_count(usize::MAX, 4), None);
    assert_eq!(cloth_spring_count(1 << 40, 1 << 40), None);
}

// ---- The scene file's size limit ---------------------------------------------------------

#[test]
fn the_bounded_read_takes_up_to_the_limit_and_no_more() {
    let dir = temp_dir("bounded");
    let path = dir.join("s.toml");
    std::fs::write(&path, "x = 1\n").unwrap();
    assert_eq!(read_bounded(&path, 6).unwrap(), "x = 1\n");
    let e = read_bounded(&path, 5).unwrap_err();
    assert!(e.contains("over the limit of 5 bytes"), "{e}");
    let e = read_bounded(Path::new("/nonexistent/keel.toml"), 5).unwrap_err();
    assert!(e.starts_with("cannot read"), "{e}");
    std::fs::remove_dir_all(&dir).unwrap();
}

// ---- The memory estimate -----------------------------------------------------------------

#[test]
fn the_estimate_of_a_big_cloth_is_refused_on_a_small_machine() {
    let (n, springs) = (100_000 * 32, cloth_spring_count(100_000, 32).unwrap());
    let mg = estimate_bytes(n, springs, SolverMemory::Multigrid);
    let bj = estimate_bytes(n, springs, SolverMemory::Pcg);
    let chol = estimate_bytes(n, springs, SolverMemory::Cholesky);
    assert_eq!(mg.particles, n);
    assert_eq!(mg.blocks, (n + 2 * springs) as u64);
    // Several GB: the state, springs and blocks alone are about a kilobyte per particle.
    assert!(bj.bytes > 3_000_000_000, "{bj:?}");
    assert!(mg.bytes > bj.bytes && chol.bytes > bj.bytes);
    let e = check_memory(&mg, Some(8 << 30)).unwrap_err();
    assert!(e.contains("out of memory"), "{e}");
    assert!(e.contains("3200000 particles"), "{e}");
    assert!(e.contains(&format!("({} bytes)", mg.bytes)), "{e}");
    assert!(e.contains("8.0 GiB"), "{e}");
    assert!(check_memory(&mg, Some(mg.bytes)).is_ok());
    assert!(check_memory(&mg, None).is_ok(), "unknown memory: no check");
    // Absurd sizes saturate instead of wrapping.
    let huge = estimate_bytes(usize::MAX, usize::MAX, SolverMemory::Multigrid);
    assert_eq!(huge.bytes, u64::MAX);
    assert!(check_memory(&huge, Some(u64::MAX - 1)).is_err());
}

#[test]
fn the_estimate_is_within_reach_of_what_a_small_scene_allocates() {
    // Not a measurement, but the counts it is built from: a kilobyte or so per particle.
    let s = common::scene("cloth", &["cloth.nx=30", "cloth.ny=30"]);
    let e = s.size_estimate();
    assert_eq!(e.particles, 900);
    assert_eq!(e.springs, s.spring_count());
    assert!(e.bytes > 900 * 1000 && e.bytes < 900 * 10_000, "{e:?}");
}

#[test]
fn meminfo_is_read_in_kib() {
    let text = "MemTotal:       24683540 kB\nMemFree: 1 kB\nMemAvailable:   23017460 kB\n";
    assert_eq!(mem_available(text), Some(23017460 * 1024));
    assert_eq!(mem_available("MemTotal: 5 kB\n"), None);
    assert_eq!(mem_available("MemAvailable: lots kB\n"), None);
}

#[test]
fn a_memory_limit_is_a_whole_number_of_bytes() {
    assert_eq!(memory_limit(" 1073741824\n"), Ok(1073741824));
    for bad in ["abc", "1.5e9", "-1", "", "1 GiB"] {
        let e = memory_limit(bad).unwrap_err();
        assert!(
            e.contains("KEEL_MEMORY_LIMIT") && e.contains(&format!("{bad:?}")),
            "{e}"
        );
    }
}

// ---- Multigrid on thin grids -------------------------------------------------------------

fn multigrid_levels(sim: &Simulation) -> Vec<usize> {
    match sim.solver() {
        LinearSolver::Pcg(p) => p.multigrid().map_or(Vec::new(), |m| m.level_sizes()),
        LinearSolver::Cholesky(_) => panic!("not PCG"),
    }
}

/// Steps a thin cloth with multigrid PCG, against Cholesky.
fn thin_cloth_converges(nx: usize, ny: usize, steps: usize) -> Vec<usize> {
    let sets = |extra: &'static str| {
        vec![
            format!("cloth.nx={nx}"),
            format!("cloth.ny={ny}"),
            "solver.tolerance=1e-10".to_string(),
            extra.to_string(),
        ]
    };
    let build = |extra| {
        let sets = sets(extra);
        let sets: Vec<&str> = sets.iter().map(String::as_str).collect();
        sim("cloth", &sets)
    };
    let mut mg = build("solver.preconditioner=multigrid");
    let mut chol = build("solver.kind=cholesky");
    let levels = multigrid_levels(&mg);
    assert!(
        levels.len() >= 2,
        "{nx} x {ny}: a hierarchy, got {levels:?}"
    );
    assert!(
        *levels.last().unwrap() <= BOTTOM_NODES,
        "{nx} x {ny}: bottom {levels:?}"
    );
    for step in 0..steps {
        let (rm, rc) = (mg.step(), chol.step());
        assert!(
            rm.converged && rc.converged,
            "{nx} x {ny} step {step}: {rm:?}"
        );
        assert_eq!(rm.retries, 0, "{nx} x {ny} step {step}: {rm:?}");
        let scale = chol.state().v.iter().map(|v| v.norm()).fold(0.0, f64::max);
        for (a, b) in mg.state().v.iter().zip(&chol.state().v) {
            assert!((a - b).norm() <= 1e-6 * scale, "{nx} x {ny} step {step}");
        }
        let c = chol.state().clone();
        mg.set_motion(&c).unwrap();
    }
    levels
}

#[test]
fn multigrid_on_a_2_by_21_cloth() {
    // 42 nodes: above the bottom, but nx = 2 cannot coarsen; y alone does.
    let levels = thin_cloth_converges(2, 21, 10);
    assert_eq!(levels, vec![42, 22]);
}

#[test]
fn multigrid_on_a_3_by_50_cloth() {
    let levels = thin_cloth_converges(3, 50, 10);
    assert_eq!(levels[0], 150);
    assert!(levels.len() >= 3, "{levels:?}");
}

#[test]
fn multigrid_on_a_long_thin_cloth_coarsens_its_long_side() {
    // 2 x 1500: semi-coarsening down to the bottom, about log2(1500 / 20) levels below.
    let levels = thin_cloth_converges(2, 1500, 3);
    assert!(levels.len() >= 7, "{levels:?}");
    // And the other way round, with a wider short side (the short side coarsens to 2 first).
    let levels = thin_cloth_converges(1000, 6, 3);
    assert!(levels.len() >= 7, "{levels:?}");
}

#[test]
fn no_grid_shape_builds_a_dense_bottom_over_bottom_nodes() {
    let mut shapes: Vec<(usize, usize)> = Vec::new();
    for nx in 2..=6 {
        for ny in 2..=70 {
            shapes.push((nx, ny));
        }
    }
    shapes.extend([(2, 5000), (5000, 2), (3, 3000), (7, 700), (41, 2)]);
    for (nx, ny) in shapes {
        let s = common::scene(
            "cloth",
            &[
                &format!("cloth.nx={nx}"),
                &format!("cloth.ny={ny}"),
                "solver.preconditioner=multigrid",
            ],
        );
        let sim = s.build().unwrap_or_else(|e| panic!("{nx} x {ny}: {e}"));
        let levels = multigrid_levels(&sim);
        if nx * ny <= BOTTOM_NODES {
            assert!(
                levels.is_empty(),
                "{nx} x {ny}: block-Jacobi, got {levels:?}"
            );
        } else {
            assert!(levels.len() >= 2, "{nx} x {ny}: {levels:?}");
            assert!(
                *levels.last().unwrap() <= BOTTOM_NODES,
                "{nx} x {ny}: {levels:?}"
            );
            // Every level is strictly smaller than the one above it.
            assert!(
                levels.windows(2).all(|w| w[1] < w[0]),
                "{nx} x {ny}: {levels:?}"
            );
        }
    }
}
