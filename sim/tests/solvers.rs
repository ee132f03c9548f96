//! The linear solvers and the implicit integrators on real scenes.

mod common;
use common::sim;
use keel_sim::Vec3;

/// A small cloth: 8 x 8 keeps debug-mode tests fast.
const SMALL_CLOTH: [&str; 2] = ["cloth.nx=8", "cloth.ny=8"];

fn cloth(extra: &[&str]) -> keel_sim::Simulation {
    let mut sets: Vec<&str> = SMALL_CLOTH.to_vec();
    sets.extend_from_slice(extra);
    sim("cloth", &sets)
}

#[test]
fn pcg_and_cholesky_agree_to_the_tolerance_on_the_same_step() {
    let tol = 1e-10;
    let t = format!("solver.tolerance={tol}");
    let mut pcg = cloth(&[&t, "solver.kind=pcg", "solver.max_iterations=5000"]);
    let mut chol = cloth(&[&t, "solver.kind=cholesky"]);
    for step in 0..20 {
        let (rp, rc) = (pcg.step(), chol.step());
        assert!(rp.converged && rc.converged, "step {step}: {rp:?} {rc:?}");
        assert!(rp.residual <= tol && rc.residual <= tol);
        // Same state in, same step out: compare the velocities, then resynchronise.
        let (vp, vc) = (&pcg.state().v, &chol.state().v);
        let scale = vc.iter().map(|v| v.norm()).fold(0.0, f64::max);
        for (a, b) in vp.iter().zip(vc) {
            assert!(
                (a - b).norm() <= 1e-6 * scale,
                "step {step}: {a:?} vs {b:?}"
            );
        }
        let c = chol.state().clone();
        pcg.set_motion(&c).unwrap();
    }
}

#[test]
fn multigrid_pcg_agrees_with_cholesky_and_needs_few_iterations() {
    let sets = |extra: &'static str| {
        [
            "cloth.nx=20",
            "cloth.ny=20",
            "solver.tolerance=1e-10",
            extra,
        ]
    };
    let mut mg = sim("cloth", &sets("solver.preconditioner=multigrid"));
    let mut bj = sim("cloth", &sets("solver.preconditioner=block-jacobi"));
    let mut chol = sim("cloth", &sets("solver.kind=cholesky"));
    let (mut it_mg, mut it_bj) = (0, 0);
    for step in 0..15 {
        let (rm, rb, rc) = (mg.step(), bj.step(), chol.step());
        assert!(
            rm.converged && rb.converged && rc.converged,
            "step {step}: {rm:?}"
        );
        assert_eq!(rm.retries, 0);
        it_mg += rm.iterations;
        it_bj += rb.iterations;
        let scale = chol.state().v.iter().map(|v| v.norm()).fold(0.0, f64::max);
        for (a, b) in mg.state().v.iter().zip(&chol.state().v) {
            assert!((a - b).norm() <= 1e-6 * scale, "step {step}");
        }
        let c = chol.state().clone();
        mg.set_motion(&c).unwrap();
        bj.set_motion(&c).unwrap();
    }
    assert!(
        it_mg * 4 < it_bj,
        "multigrid {it_mg} vs block-Jacobi {it_bj} iterations"
    );
}

/// Steps `mg` beside `chol` from the same state each step: both converge, the guards judge
/// both alike (a stiff cloth's step may be retried), and the velocities agree to 1e-6 of the
/// largest; then `mg` takes Cholesky's state.
fn follow_cholesky(
    mg: &mut keel_sim::Simulation,
    chol: &mut keel_sim::Simulation,
    steps: usize,
    what: &str,
) {
    for step in 0..steps {
        let (rm, rc) = (mg.step(), chol.step());
        assert!(rm.converged && rc.converged, "{what}, step {step}: {rm:?}");
        assert_eq!(rm.retries, rc.retries, "{what}, step {step}: {rm:?} {rc:?}");
        let scale = chol.state().v.iter().map(|v| v.norm()).fold(0.0, f64::max);
        for (a, b) in mg.state().v.iter().zip(&chol.state().v) {
            assert!((a - b).norm() <= 1e-6 * scale, "{what}, step {step}");
        }
        let c = chol.state().clone();
        mg.set_motion(&c).unwrap();
    }
}

/// The hierarchy starts in f32; a system whose diagonal outgrows the mass by more than f32
/// can carry (a cloth 10^4 times stiffer) moves it to f64, and the solve stays as exact.
#[test]
fn multigrid_moves_to_f64_when_the_system_is_too_stiff_for_f32() {
    for (stiffness, precision) in [("100", "f32"), ("1e6", "f64")] {
        let sets = |extra: &'static str| {
            let mut v = vec![
                "cloth.nx=12".to_string(),
                "cloth.ny=12".to_string(),
                "solver.tolerance=1e-10".to_string(),
                "solver.max_iterations=2000".to_string(),
                extra.to_string(),
            ];
            for spring in ["stretch", "shear", "bend"] {
                v.push(format!("cloth.{spring}={stiffness}"));
            }
            v
        };
        let (mg_sets, chol_sets) = (
            sets("solver.preconditioner=multigrid"),
            sets("solver.kind=cholesky"),
        );
        let mut mg = sim("cloth", &as_str(&mg_sets));
        let mut chol = sim("cloth", &as_str(&chol_sets));
        assert_eq!(mg.solver().multigrid_precision(), Some("f32"));
        follow_cholesky(&mut mg, &mut chol, 10, &format!("k {stiffness}"));
        assert_eq!(
            mg.solver().multigrid_precision(),
            Some(precision),
            "k {stiffness}"
        );
    }
}

/// An f32 hierarchy stores each block in its symmetric form. A particle held to a tilted
/// plane makes its filtered blocks S_i A_ij S_j unsymmetric, which that form does not hold:
/// the first setup moves the hierarchy to f64, and the solve agrees with Cholesky as on a
/// free cloth. The free cloth stays in f32.
#[test]
fn a_cloth_on_a_tilted_plane_moves_multigrid_to_f64_and_agrees_with_cholesky() {
    let path = format!("{}/../scenes/cloth.toml", env!("CARGO_MANIFEST_DIR"));
    let text = std::fs::read_to_string(path).unwrap();
    let planar = format!(
        "{text}\n[[constraints]]\nkind = \"plane\"\nparticles = [3, 4, 5, 20, 21]\nnormal = [0.3, 1.0, 0.2]\n"
    );
    for (scene_text, precision) in [(&text, "f32"), (&planar, "f64")] {
        let build = |extra: &str| {
            let sets: Vec<String> = [
                "cloth.nx=12",
                "cloth.ny=12",
                "solver.tolerance=1e-10",
                "solver.max_iterations=2000",
                extra,
            ]
            .iter()
            .map(|s| s.to_string())
            .collect();
            let scene = keel_sim::Scene::from_text(scene_text, "cloth")
                .and_then(|s| s.with_overrides(&sets))
                .unwrap_or_else(|e| panic!("{e}"));
            keel_sim::Simulation::new(scene).unwrap_or_else(|e| panic!("{e}"))
        };
        let mut mg = build("solver.preconditioner=multigrid");
        let mut chol = build("solver.kind=cholesky");
        assert_eq!(mg.solver().multigrid_precision(), Some("f32"));
        follow_cholesky(&mut mg, &mut chol, 10, precision);
        assert_eq!(mg.solver().multigrid_precision(), Some(precision));
    }
}

/// With its products on two threads PCG takes the same steps: the halves of A p are the
/// same sums in the same order; and so with the V-cycles on two threads, on a cloth wide
/// enough for its finest level to be split (160 nodes a row).
#[test]
fn two_threads_give_the_same_steps_as_one() {
    for (nx, ny, pc) in [
        (12, 12, "solver.preconditioner=block-jacobi"),
        (12, 12, "solver.preconditioner=multigrid"),
        (160, 5, "solver.preconditioner=multigrid"),
    ] {
        let (nx, ny) = (format!("cloth.nx={nx}"), format!("cloth.ny={ny}"));
        let mut one = cloth(&[&nx, &ny, pc]);
        let mut two = cloth(&[&nx, &ny, pc, "solver.threads=2"]);
        // 30 steps: the multigrid's kept coarse levels (`solver.coarse_reuse`, default 3)
        // are kept, refreshed and tried again on both alike.
        let mut kept = 0;
        for step in 0..30 {
            let (r1, r2) = (one.step(), two.step());
            assert!(r1.converged, "{nx} {ny} {pc}, step {step}: {r1:?}");
            assert_eq!(r1.iterations, r2.iterations, "{nx} {ny} {pc}, step {step}");
            let k = one.solver().reused_coarse_levels();
            assert_eq!(
                k,
                two.solver().reused_coarse_levels(),
                "{nx} {ny} {pc}, step {step}"
            );
            kept += k as u32;
            let (a, b) = (one.state(), two.state());
            let differs = (0..a.len()).find(|&i| a.x[i] != b.x[i] || a.v[i] != b.v[i]);
            assert_eq!(
                differs, None,
                "{nx} {ny} {pc}, step {step}: the first particle that differs"
            );
        }
        assert_eq!(
            kept > 0,
            pc.ends_with("multigrid"),
            "{nx} {ny} {pc}: kept {kept}"
        );
    }
}

fn as_str(v: &[String]) -> Vec<&str> {
    v.iter().map(|s| s.as_str()).collect()
}

#[test]
fn multigrid_needs_a_grid() {
    let e = keel_sim::Simulation::new(common::scene(
        "spring-chain",
        &["solver.preconditioner=multigrid"],
    ))
    .err()
    .unwrap();
    assert_eq!(e.field, "solver.preconditioner");
}

#[test]
fn pinned_particles_stay_exactly_fixed() {
    for kind in ["pcg", "cholesky"] {
        for method in [
            "implicit-euler",
            "implicit-newton",
            "bdf2",
            "rk4",
            "symplectic-euler",
            "explicit-euler",
        ] {
            let dt = if method.contains("euler") && !method.starts_with("implicit") {
                "integrator.dt=0.001"
            } else {
                "integrator.dt=0.0166"
            };
            let mut s = cloth(&[
                &format!("solver.kind={kind}"),
                &format!("integrator.method={method}"),
                dt,
            ]);
            let pins: Vec<usize> = (0..s.state().len())
                .filter(|&i| s.constraints().is_pinned(i))
                .collect();
            assert_eq!(pins.len(), 2);
            let x0: Vec<Vec3> = pins.iter().map(|&i| s.state().x[i]).collect();
            for _ in 0..30 {
                s.step();
            }
            for (k, &i) in pins.iter().enumerate() {
                assert_eq!(s.state().x[i], x0[k], "{kind}/{method}: pin {i} moved");
                assert_eq!(s.state().v[i], Vec3::zeros());
            }
            // ... while the rest of the cloth fell.
            assert!(s.centre_of_mass().y < -1e-3, "{kind}/{method}");
        }
    }
}

#[test]
fn cloth_50_implicit_steps_stay_finite_with_bounded_energy() {
    let mut s = cloth(&["integrator.dt=0.016666666666666666"]);
    let e0 = s.energy();
    for step in 0..50 {
        let r = s.step();
        assert!(!r.rejected && r.energy.is_finite(), "step {step}");
        // Gravity, damping and backward Euler only take energy out.
        assert!(
            r.energy <= e0 + 1e-6,
            "step {step}: energy {} above the initial {e0}",
            r.energy
        );
    }
    assert!(s.state().is_finite());
}

#[test]
fn the_default_cloth_at_32_x_32_steps_in_debug_too() {
    let mut s = sim("cloth", &[]);
    for _ in 0..5 {
        let r = s.step();
        assert!(r.converged && !r.rejected, "{r:?}");
    }
}

#[test]
fn newton_converges_to_its_tolerance_and_reports_it() {
    let mut s = sim(
        "spring-chain",
        &[
            "integrator.method=implicit-newton",
            "integrator.newton_tolerance=1e-10",
            "integrator.dt=0.05",
        ],
    );
    for _ in 0..40 {
        let r = s.step();
        assert!(r.converged, "{r:?}");
        assert!(r.residual <= 1e-10);
        assert!(r.newton_iterations >= 1);
    }
    // A Newton loop capped at one iteration cannot reach 1e-14 on this stiff chain, and says so.
    let mut capped = sim(
        "spring-chain",
        &[
            "integrator.method=implicit-newton",
            "integrator.newton_tolerance=1e-14",
            "integrator.newton_max_iterations=1",
            "integrator.dt=0.05",
        ],
    );
    let unconverged = (0..40).filter(|_| !capped.step().converged).count();
    assert!(unconverged > 0);
}

#[test]
fn a_starved_pcg_reports_not_converged() {
    let mut s = cloth(&[
        "solver.max_iterations=1",
        "solver.tolerance=1e-12",
        "guard.retry_unconverged=false",
    ]);
    // The first step from flat rest is solved exactly in one iteration (A = M in the vertical
    // direction there); from then on one iteration cannot reach 1e-12.
    s.step();
    let reports: Vec<_> = (0..10).map(|_| s.step()).collect();
    assert!(
        reports
            .iter()
            .all(|r| !r.converged && !r.rejected && r.iterations <= 1 && r.retries == 0),
        "{reports:?}"
    );
    assert!(s.state().is_finite());
}

#[test]
fn the_guard_retries_a_starved_pcg_with_the_globalised_newton() {
    let mut s = cloth(&["solver.max_iterations=1", "solver.tolerance=1e-12"]);
    s.step();
    let tolerance = s.scene().spec.integrator.newton_tolerance;
    for _ in 0..10 {
        let r = s.step();
        assert_eq!(r.unconverged, 1, "{r:?}");
        // Newton's loop converges though each inner solve is one PCG iteration (an inexact
        // Newton method): the first retry takes the step.
        assert_eq!(r.retries, 1, "the Newton retry: {r:?}");
        assert!(r.newton_iterations > 1, "{r:?}");
        assert!(
            r.converged && r.residual <= tolerance,
            "the Newton retry converged: {r:?}"
        );
        assert!(!r.rejected);
    }
}

/// Error at t = 1 of the undamped spring chain's soft part against a fine reference.
fn chain_error(method: &str, h: f64) -> f64 {
    let sets = |m: &str, h: f64| {
        vec![
            format!("integrator.method={m}"),
            format!("integrator.dt={h}"),
            "effects.springs.2.k=10.0".to_string(),
            "solver.tolerance=1e-13".to_string(),
            "integrator.newton_tolerance=1e-12".to_string(),
        ]
    };
    let run = |m: &str, h: f64| {
        let s = sets(m, h);
        let refs: Vec<&str> = s.iter().map(|x| x.as_str()).collect();
        let mut sim = sim("spring-chain", &refs);
        for _ in 0..(1.0 / h).round() as usize {
            sim.step();
        }
        sim.state().x.clone()
    };
    let reference = run("rk4", 1e-4);
    let got = run(method, h);
    got.iter()
        .zip(&reference)
        .map(|(a, b)| (a - b).norm())
        .fold(0.0, f64::max)
}

#[test]
fn observed_orders_of_convergence() {
    for (method, order, h) in [
        ("implicit-euler", 1.0, 0.01),
        ("implicit-newton", 1.0, 0.01),
        ("bdf2", 2.0, 0.01),
        ("rk4", 4.0, 0.05),
        ("symplectic-euler", 1.0, 0.01),
    ] {
        let (e1, e2) = (chain_error(method, h), chain_error(method, h / 2.0));
        let observed = (e1 / e2).log2();
        assert!(
            (observed - order).abs() < 0.3,
            "{method}: observed order {observed:.2}, expected {order} ({e1:e} -> {e2:e})"
        );
    }
}

/// implicit-euler's warm start (the last dv, extrapolated after two steps of the same h:
/// `keel_sim::integrate::WARM_EXTRAPOLATION`) belongs to the run: a load (`set_motion`)
/// forgets it with the rest of the history, so the steps after a load are those of a fresh
/// simulation given the same state, bit for bit, also after a run long enough to
/// extrapolate; and every step of a run that extrapolates converges to the tolerance.
#[test]
fn implicit_eulers_warm_start_is_forgotten_on_a_load() {
    let sets = [
        "cloth.nx=16",
        "cloth.ny=16",
        "integrator.method=implicit-euler",
    ];
    let mut a = sim("cloth-100", &sets);
    for k in 0..8 {
        let r = a.step();
        assert!(r.converged && r.retries == 0, "step {k}: {r:?}");
    }
    let loaded = a.state().clone();
    a.set_motion(&loaded).unwrap();
    let mut b = sim("cloth-100", &sets);
    b.set_motion(&loaded).unwrap();
    for k in 0..4 {
        let (ra, rb) = (a.step(), b.step());
        assert!(ra.converged && rb.converged, "step {k}: {ra:?} {rb:?}");
        assert!(
            a.state() == b.state(),
            "step {k} after the load: the states differ"
        );
    }
}

/// `solver.coarse_reuse` (the multigrid keeping its coarse levels for a few setups,
/// refreshed when they cost iterations): every step still converges to the tolerance, the
/// levels are kept in most steps of a swinging cloth, and after 2 s the cloth is as far
/// from a tight solve's (tol 1e-8) as the fresh levels' at the same tolerance is, within
/// 1.5x: the tolerance, not the reuse, decides the error. Two threads decide alike:
/// `two_threads_give_the_same_steps_as_one` runs with the default reuse.
#[test]
fn kept_coarse_levels_keep_the_tolerances_accuracy() {
    let base = [
        "cloth.nx=32",
        "cloth.ny=32",
        "solver.preconditioner=multigrid",
    ];
    let run = |extra: &[&str]| {
        let mut sets = base.to_vec();
        sets.extend_from_slice(extra);
        let mut s = sim("cloth-100", &sets);
        let mut kept = 0;
        for step in 0..120 {
            let r = s.step();
            assert!(
                r.converged && !r.rejected && r.retries == 0,
                "{extra:?}, step {step}: {r:?}"
            );
            kept += s.solver().reused_coarse_levels() as u32;
        }
        (s, kept)
    };
    let (tight, _) = run(&["solver.coarse_reuse=0", "solver.tolerance=1e-8"]);
    let dist = |a: &keel_sim::Simulation| {
        (0..a.state().len())
            .map(|i| (a.state().x[i] - tight.state().x[i]).norm())
            .fold(0.0f64, f64::max)
    };
    for tol in ["solver.tolerance=1e-2", "solver.tolerance=1e-3"] {
        let (fresh, none) = run(&["solver.coarse_reuse=0", tol]);
        let (reused, kept) = run(&["solver.coarse_reuse=3", tol]);
        assert_eq!(none, 0);
        let (e_fresh, e_reused) = (dist(&fresh), dist(&reused));
        eprintln!("{tol}: kept {kept} of 120; error {e_reused:e}, fresh {e_fresh:e}");
        assert!(kept >= 40, "{tol}: kept in {kept} of 120 setups");
        // The kept levels were used: the run is another one.
        assert!(reused.state() != fresh.state(), "{tol}: the same steps");
        assert!(
            e_reused > 0.0 && e_reused < 1.5 * e_fresh,
            "{tol}: {e_reused:e} against {e_fresh:e}"
        );
    }
}
