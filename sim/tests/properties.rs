//! Property tests (issue 5): random small scenes (chains, small cloths, particle-on-line)
//! with parameters drawn over many decades and random drags. The implicit integrators stay
//! finite and energy-bounded; explicit integrators only ever run where the guards allow.
//! Case counts are kept small: these run in debug mode with the rest of the suite.

use keel_sim::effects::{ConstantForce, MouseSpring};
use keel_sim::{Scene, Simulation, Vec3};
use proptest::prelude::*;

/// 10^e for e drawn uniformly: a parameter spread over decades.
fn decades(lo: f64, hi: f64) -> impl Strategy<Value = f64> {
    (lo.log10()..hi.log10()).prop_map(|e| 10f64.powf(e))
}

#[derive(Clone, Debug)]
enum Shape {
    /// A chain pinned at particle 0: masses and stiffnesses per particle and spring.
    Chain { masses: Vec<f64>, k: Vec<f64> },
    /// An nx x ny cloth pinned at two corners.
    Cloth {
        nx: usize,
        ny: usize,
        mass: f64,
        k: f64,
    },
    /// The particle-on-line: penalty k on a particle of mass m, pulled by f.
    Line { mass: f64, k: f64, f: f64 },
}

#[derive(Clone, Debug)]
struct Drag {
    particle: usize,
    force: Vec3,
    /// A mouse spring to `force` (as a target offset) instead of a constant force.
    spring: bool,
    /// Steps it is held before it is released.
    held: usize,
}

#[derive(Clone, Debug)]
struct Case {
    shape: Shape,
    h: f64,
    damping: f64,
    drags: Vec<Drag>,
}

fn shape() -> impl Strategy<Value = Shape> {
    prop_oneof![
        (2usize..5)
            .prop_flat_map(|n| (
                prop::collection::vec(decades(1e-6, 1e3), n),
                prop::collection::vec(decades(1e0, 1e12), n - 1)
            ))
            .prop_map(|(masses, k)| Shape::Chain { masses, k }),
        (2usize..4, 2usize..4, decades(1e-6, 1e3), decades(1e0, 1e12))
            .prop_map(|(nx, ny, mass, k)| Shape::Cloth { nx, ny, mass, k }),
        (decades(1e-6, 1e3), decades(1e0, 1e12), decades(1e0, 1e8))
            .prop_map(|(mass, k, f)| Shape::Line { mass, k, f }),
    ]
}

fn drag() -> impl Strategy<Value = Drag> {
    (
        0usize..16,
        prop::array::uniform3(-1.0f64..1.0),
        decades(1e0, 1e6),
        any::<bool>(),
        0usize..8,
    )
        .prop_map(|(particle, dir, size, spring, held)| Drag {
            particle,
            force: Vec3::from(dir) * size,
            spring,
            held,
        })
}

fn case() -> impl Strategy<Value = Case> {
    (
        shape(),
        decades(1e-6, 1.0),
        prop_oneof![Just(0.0), decades(1e-3, 1e3)],
        prop::collection::vec(drag(), 0..3),
    )
        .prop_map(|(shape, h, damping, drags)| Case {
            shape,
            h,
            damping,
            drags,
        })
}

/// The scene text of a case, with integrator `method`.
fn scene_text(c: &Case, method: &str) -> String {
    let mut t = format!("[integrator]\nmethod = \"{method}\"\ndt = {:e}\n", c.h);
    match &c.shape {
        Shape::Chain { masses, k } => {
            for (i, m) in masses.iter().enumerate() {
                t += &format!("[[particles]]\nposition = [{i}.0, 0.0, 0.0]\nmass = {m:e}\n");
            }
            for (i, k) in k.iter().enumerate() {
                t += &format!(
                    "[[effects.springs]]\nbetween = [{i}, {}]\nk = {k:e}\ndamping = {:e}\n",
                    i + 1,
                    c.damping
                );
            }
            t += "[effects.gravity]\n[[constraints]]\nkind = \"pin\"\nparticles = [0]\n";
        }
        Shape::Cloth { nx, ny, mass, k } => {
            t += &format!(
                "[cloth]\nnx = {nx}\nny = {ny}\ntotal_mass = {:e}\nstretch = {k:e}\n\
                 shear = {k:e}\nbend = {:e}\ndamping = {:e}\n[effects.gravity]\n",
                mass * (nx * ny) as f64,
                k / 10.0,
                c.damping
            );
        }
        Shape::Line { mass, k, f } => {
            t += &format!(
                "[[particles]]\nposition = [0.0, 0.0, 0.0]\nmass = {mass:e}\n\
                 [effects.penalty]\nk = {k:e}\n\
                 [[effects.constant_forces]]\nparticle = 0\nforce = [{:e}, {:e}, 0.0]\n\
                 [[constraints]]\nkind = \"plane\"\nparticles = [0]\nnormal = [0.0, 0.0, 1.0]\n",
                0.8 * f,
                0.6 * f
            );
        }
    }
    t
}

/// Applies the drags still held at step `n` (particles wrapped into range).
fn apply_drags(sim: &mut Simulation, c: &Case, n: usize) {
    let count = sim.state().len();
    let held = c.drags.iter().filter(|d| n < d.held);
    let forces: Vec<ConstantForce> = held
        .clone()
        .filter(|d| !d.spring)
        .map(|d| ConstantForce {
            particle: d.particle % count,
            force: d.force,
        })
        .collect();
    let springs: Vec<MouseSpring> = held
        .filter(|d| d.spring)
        .map(|d| {
            let i = d.particle % count;
            MouseSpring {
                particle: i,
                target: sim.state().x[i] + d.force * 1e-3,
                stiffness: 400.0,
                max_force: d.force.norm(),
            }
        })
        .collect();
    sim.set_drags(forces.into_iter(), springs.into_iter());
}

const STEPS: usize = 12;

/// Runs a case; checks finiteness, the pins and the guard's energy bound on every step, and
/// returns the number of accepted steps.
fn run(c: &Case, sim: &mut Simulation) -> Result<usize, TestCaseError> {
    let pins: Vec<(usize, Vec3)> = (0..sim.state().len())
        .filter(|&i| sim.constraints().is_pinned(i))
        .map(|i| (i, sim.state().x[i]))
        .collect();
    let mut accepted = 0;
    // Once no drag is held, a chain or a cloth is unforced (gravity and springs are
    // potentials; the line's scene force does work, so not the line): from there an implicit
    // method's energy may not rise above what it was at the release by more than the solves'
    // tolerance can put in. A bound of this test's own, not the guard's budget (which the
    // guard enforces, so checking it alone could not fail). Explicit methods are not held to
    // it: symplectic Euler's energy oscillates, and they have no solve tolerance.
    // Nor is bdf2: it is G-stable (its contraction is in a norm of two steps, y_n and
    // y_n-1), so the energy of one state may rise from step to step while that norm falls,
    // and its history carries the forced steps' acceleration past the release (bug 7). Nor
    // is the seed's linearised implicit-euler: on a stiff spring that swings it stretches the
    // spring and gains energy (found here: 0 -> 131 J in 5 steps for 413 kg on 3.7e11 N/m
    // at h = 0.21 s), which only the guard's budget bounds (docs/stability.md, "Limitations
    // seen"). implicit-newton solves the step exactly, a minimisation: held to it.
    let unforced_after_release = sim.integrator() == keel_sim::IntegratorKind::ImplicitNewton
        && !matches!(c.shape, Shape::Line { .. });
    let released_at = c.drags.iter().map(|d| d.held).max().unwrap_or(0);
    let mut released: Option<f64> = None;
    let mut scale: f64 = 0.0;
    for n in 0..STEPS {
        apply_drags(sim, c, n);
        let start = sim.energy();
        if n == released_at && unforced_after_release {
            released = Some(start);
        }
        let r = sim.step();
        let s = sim.state();
        prop_assert!(s.is_finite(), "step {n}: non-finite state {r:?}");
        prop_assert!(r.energy.is_finite(), "step {n}: non-finite energy {r:?}");
        for (i, x) in &pins {
            prop_assert_eq!(s.x[*i], *x, "step {}: pin {} moved", n, i);
        }
        if !r.rejected {
            accepted += 1;
            scale = scale.max(s.kinetic_energy() + r.energy.abs() + start.abs());
            if let Some(e0) = released {
                let tol = {
                    let spec = &sim.scene().spec;
                    spec.solver.tolerance.max(spec.integrator.newton_tolerance)
                };
                let allowed = (20.0 * tol + 1e-12) * scale;
                prop_assert!(
                    r.energy - e0 <= allowed,
                    "step {n}: unforced since step {released_at}, the energy rose from {e0:e} \
                     to {:e} (allowed {allowed:e}) {r:?}",
                    r.energy
                );
            }
            // Energy-bounded: never above the initial energy plus the drags' work by more
            // than the guard's gain times the run's energy scale, unless the step did not
            // raise the energy it started from (a state left above that bound by a drag's
            // release may go on, but not gain).
            let w = sim.energy_watch();
            let gain = sim.scene().spec.guard.max_energy_gain;
            let scale = sim.energy_scale();
            prop_assert!(
                r.energy - w.budget <= gain * scale * (1.0 + 1e-12) || r.energy <= start,
                "step {n}: energy {:e} over the budget {:e} (scale {scale:e}) {r:?}",
                r.energy,
                w.budget
            );
        }
    }
    Ok(accepted)
}

fn build(c: &Case, method: &str, sets: &[&str]) -> Result<Simulation, keel_sim::SceneError> {
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Scene::from_text(&scene_text(c, method), "<property>")
        .and_then(|s| s.with_overrides(&sets))
        .and_then(|s| s.build())
}

proptest! {
    #![proptest_config(ProptestConfig {
        // 4096 cases: about 2 s for both tests in the test profile (256 took 0.3 s).
        cases: 4096,
        // Shrinking reruns whole simulations: keep it short.
        max_shrink_iters: 64,
        // Failures are kept as regression tests by hand (below), not in files; a fixed seed
        // so that the suite runs the same cases every time (bug 7 below was outside
        // them: random seeds found it once in six runs of 4096 cases; fixed since).
        failure_persistence: None,
        rng_seed: proptest::test_runner::RngSeed::Fixed(0x6b65_656c),
        ..ProptestConfig::default()
    })]

    /// Implicit integrators: finite, pins exact, energy within the budget, on every scene.
    #[test]
    fn implicit_integrators_stay_finite_and_bounded(
        c in case(),
        method in prop::sample::select(vec!["implicit-euler", "implicit-newton", "bdf2"]),
    ) {
        let mut sim = build(&c, method, &[]).map_err(|e| TestCaseError::fail(e.to_string()))?;
        // Every step advances: none refused, the run never stalls, t = n h at the end.
        let accepted = run(&c, &mut sim)?;
        prop_assert_eq!(accepted, STEPS, "{} of {} steps accepted; stall {:?}", accepted, STEPS, sim.stall());
        prop_assert!((sim.time() - STEPS as f64 * c.h).abs() <= 1e-9 * STEPS as f64 * c.h);
    }

    /// Explicit integrators with guard.refuse_unstable_explicit: either the build is refused
    /// naming integrator.dt, or every step stays finite and energy-bounded.
    #[test]
    fn explicit_integrators_run_only_where_the_guards_allow(
        c in case(),
        method in prop::sample::select(vec!["explicit-euler", "symplectic-euler", "rk4"]),
    ) {
        match build(&c, method, &["guard.refuse_unstable_explicit=true"]) {
            Err(e) => {
                prop_assert_eq!(e.field.as_str(), "integrator.dt", "{}", e);
                // ... and only when h really is above the estimate.
                let sim = build(&c, method, &[]).map_err(|e| TestCaseError::fail(e.to_string()))?;
                let limit = sim.explicit_step_limit().unwrap();
                prop_assert!(c.h > limit, "refused at h = {} below the limit {}", c.h, limit);
            }
            Ok(mut sim) => {
                let limit = sim.explicit_step_limit().unwrap();
                prop_assert!(c.h <= limit, "h = {} above the limit {} yet built", c.h, limit);
                // Within its stable step, an explicit method's steps are all taken.
                let accepted = run(&c, &mut sim)?;
                prop_assert_eq!(accepted, STEPS, "h = {} within the limit {}", c.h, limit);
            }
        }
    }
}

/// Found by `implicit_integrators_stay_finite_and_bounded` (when it also asked that some
/// step be accepted): a 2 x 3 cloth with h^2 k/m = 1.2e15 under gravity at h = 1 s. The
/// linearised step stretches the stiff springs as they swing (a blow-up the guard rightly
/// refuses), and every later step used to be the same refused computation: the simulation
/// never moved (docs/stability.md, core bug 3). Fixed by the globalised Newton the guard
/// now retries with: every step is taken.
#[test]
fn bug_stiff_cloth_at_h_1_never_takes_a_step() {
    let c = Case {
        shape: Shape::Cloth {
            nx: 2,
            ny: 3,
            mass: 0.00026372301435993,
            k: 323494319068.5508,
        },
        h: 1.0,
        damping: 0.0,
        drags: vec![],
    };
    let mut frozen = Vec::new();
    for method in ["implicit-euler", "implicit-newton", "bdf2"] {
        let mut sim = build(&c, method, &[]).unwrap();
        let reports: Vec<_> = (0..STEPS).map(|_| sim.step()).collect();
        let accepted = reports.iter().filter(|r| !r.rejected).count();
        eprintln!(
            "{method}: {accepted} of {STEPS} accepted, first {:?}",
            reports[0]
        );
        if accepted < STEPS {
            frozen.push(method);
        }
    }
    assert!(frozen.is_empty(), "steps refused: {frozen:?}");
}

/// Found by `implicit_integrators_stay_finite_and_bounded` once it asked that every step
/// advance (bug 5 of docs/stability.md, fixed): a 1 kg + 5e-6 kg chain (k = 1 N/m) at h = 1 s
/// with a mouse spring held for one step on particle 6 % 2 = 0, the pinned one. The spring
/// moved nothing, but its potential (9.3e4 J) stood in the budget and in the energy scales,
/// so the linearised step that made 39 J from nothing (the light end falling 9.8 m against
/// its spring) passed; the release took the 9.3e4 J out again and every later step was
/// refused. A drag on a pinned particle is now left out: the run is the drag-free run, to
/// the bit, and every step advances.
#[test]
fn a_drag_on_a_pinned_particle_moves_nothing_and_leaves_the_guards_alone() {
    let flung = Case {
        shape: Shape::Chain {
            masses: vec![1.0, 5.250349255766318e-6],
            k: vec![1.0],
        },
        h: 1.0,
        damping: 0.0,
        drags: vec![Drag {
            particle: 6,
            force: Vec3::new(0.0, 0.0, -21568.625344316002),
            spring: true,
            held: 1,
        }],
    };
    let free = Case {
        drags: Vec::new(),
        ..flung.clone()
    };
    for method in ["implicit-euler", "implicit-newton", "bdf2"] {
        let mut sim = build(&flung, method, &[]).unwrap();
        let accepted = run(&flung, &mut sim).unwrap();
        assert_eq!(accepted, STEPS, "{method}: stall {:?}", sim.stall());
        let mut alone = build(&free, method, &[]).unwrap();
        assert_eq!(run(&free, &mut alone).unwrap(), STEPS, "{method}, no drag");
        assert_eq!(
            sim.state().x,
            alone.state().x,
            "{method}: the drag moved something"
        );
        assert_eq!(sim.state().v, alone.state().v, "{method}");
        assert_eq!(
            sim.energy_watch().budget,
            alone.energy_watch().budget,
            "{method}"
        );
    }
}

/// Found by the property test under random seeds (once in six runs of 4096 cases), bug 7 of
/// docs/stability.md (fixed): bdf2 on the penalty line, a 1e-4 kg particle pushed by
/// run-time forces of 4.2e4 N (two steps) and 1.8e4 N (six steps) at h = 1 s. After the
/// second release the state stood 2.38e12 J above the budget, within an allowance that
/// shrank as the particle moved back, and every step from it was refused: the run stalled at
/// step 8. A step that does not raise the energy is now no blow-up: every step advances.
#[test]
fn bdf2_on_a_line_keeps_stepping_after_constant_forces_are_released() {
    let c = Case {
        shape: Shape::Line {
            mass: 0.00010403575575117021,
            k: 711678598.5162735,
            f: 2062.372031332189,
        },
        h: 1.0,
        damping: 0.0,
        drags: vec![
            Drag {
                particle: 0,
                force: Vec3::new(-41631.27631039621, 0.0, 0.0),
                spring: false,
                held: 2,
            },
            Drag {
                particle: 0,
                force: Vec3::new(18025.442064286595, 0.0, 0.0),
                spring: false,
                held: 6,
            },
        ],
    };
    let mut sim = build(&c, "bdf2", &[]).unwrap();
    let accepted = run(&c, &mut sim).unwrap();
    assert_eq!(accepted, STEPS, "stall {:?}", sim.stall());
}

/// Found by the same property test under random seeds (4096 cases): a 3 x 2 cloth of
/// 3.5 g particles (k = 359 N/m, h = 0.035 s) whose corner a mouse spring pulls towards a
/// target 87 m away for two steps. The spring's potential (5.3e3 J) stood in the budget; the
/// linearised steps under it left the cloth 41 J above the budget the release left (-6.5
/// J), more than the guard's allowance (6.6 J), and every later step was refused. A drag
/// change that leaves the state above the budget by more than the allowance now makes the
/// state's energy the budget: every step advances, and after the release the budget covers
/// the energy.
#[test]
fn a_cloth_flung_by_a_mouse_spring_keeps_stepping_after_the_release() {
    let c = Case {
        shape: Shape::Cloth {
            nx: 3,
            ny: 2,
            mass: 0.0035408086691878877,
            k: 359.1727064932842,
        },
        h: 0.03542429413711613,
        damping: 0.0,
        drags: vec![Drag {
            particle: 5,
            force: Vec3::new(0.0, -17287.212244125327, 85056.92910625586),
            spring: true,
            held: 2,
        }],
    };
    for method in ["implicit-euler", "implicit-newton", "bdf2"] {
        let mut sim = build(&c, method, &[]).unwrap();
        for n in 0..STEPS {
            apply_drags(&mut sim, &c, n);
            if n == 2 {
                // Just released: the budget covers the state's energy.
                let e = sim.energy();
                let w = sim.energy_watch();
                assert!(
                    e <= w.budget,
                    "{method}: energy {e:e} above the budget {:e}",
                    w.budget
                );
            }
            let r = sim.step();
            assert!(
                !r.rejected,
                "{method}: step {n} refused, stall {:?}",
                sim.stall()
            );
        }
        assert!((sim.time() - STEPS as f64 * c.h).abs() <= 1e-12, "{method}");
    }
}
