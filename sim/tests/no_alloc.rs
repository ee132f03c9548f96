//! The steady-state step allocates nothing: counted by a global allocator.

use std::alloc::{GlobalAlloc, Layout, System};
use std::sync::atomic::{AtomicUsize, Ordering};

use keel_sim::effects::{ConstantForce, MouseSpring};
use keel_sim::{IntegratorKind, Scene, Vec3};

struct Counting;
static ALLOCS: AtomicUsize = AtomicUsize::new(0);

unsafe impl GlobalAlloc for Counting {
    unsafe fn alloc(&self, l: Layout) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.alloc(l) }
    }
    unsafe fn dealloc(&self, p: *mut u8, l: Layout) {
        unsafe { System.dealloc(p, l) }
    }
    unsafe fn realloc(&self, p: *mut u8, l: Layout, n: usize) -> *mut u8 {
        ALLOCS.fetch_add(1, Ordering::Relaxed);
        unsafe { System.realloc(p, l, n) }
    }
}

#[global_allocator]
static GLOBAL: Counting = Counting;

fn scene(name: &str, sets: &[&str]) -> Scene {
    let path = format!("{}/../scenes/{name}.toml", env!("CARGO_MANIFEST_DIR"));
    let sets: Vec<String> = sets.iter().map(|s| s.to_string()).collect();
    Scene::from_file(path.as_ref())
        .unwrap()
        .with_overrides(&sets)
        .unwrap()
}

#[test]
fn steady_state_steps_do_not_allocate() {
    // One test (not several) so no other test thread allocates while we count.
    let cases: &[(&str, &[&str])] = &[
        ("cloth", &["cloth.nx=8", "cloth.ny=8"]),
        (
            "cloth",
            &["cloth.nx=8", "cloth.ny=8", "solver.kind=cholesky"],
        ),
        (
            "cloth",
            &["cloth.nx=8", "cloth.ny=8", "integrator.method=bdf2"],
        ),
        (
            "cloth",
            &[
                "cloth.nx=16",
                "cloth.ny=16",
                "solver.preconditioner=multigrid",
            ],
        ),
        (
            "cloth",
            &[
                "cloth.nx=16",
                "cloth.ny=16",
                "solver.preconditioner=multigrid",
                "solver.threads=2",
            ],
        ),
        // Wide enough for the V-cycles to be split between the threads too.
        (
            "cloth",
            &[
                "cloth.nx=160",
                "cloth.ny=4",
                "solver.preconditioner=multigrid",
                "solver.threads=2",
            ],
        ),
        (
            "cloth",
            &[
                "cloth.nx=8",
                "cloth.ny=8",
                "integrator.method=implicit-newton",
            ],
        ),
        (
            "spring-chain",
            &["integrator.method=rk4", "integrator.dt=0.001"],
        ),
        (
            "spring-chain",
            &["integrator.method=explicit-euler", "integrator.dt=0.001"],
        ),
        (
            "spring-chain",
            &["integrator.method=symplectic-euler", "integrator.dt=0.001"],
        ),
        (
            "cloth",
            &["cloth.nx=8", "cloth.ny=8", "integrator.method=ros34pw2"],
        ),
        (
            "cloth",
            &[
                "cloth.nx=8",
                "cloth.ny=8",
                "integrator.method=ros34pw2",
                "solver.kind=cholesky",
            ],
        ),
        (
            "cloth",
            &[
                "cloth.nx=16",
                "cloth.ny=16",
                "integrator.method=ros34pw2",
                "solver.preconditioner=multigrid",
            ],
        ),
        (
            "spring-chain",
            &["integrator.method=ros34pw2", "integrator.dt=0.01"],
        ),
        (
            "cloth",
            &["cloth.nx=8", "cloth.ny=8", "integrator.method=rodas4"],
        ),
        (
            "cloth",
            &[
                "cloth.nx=8",
                "cloth.ny=8",
                "integrator.method=rodas4",
                "solver.kind=cholesky",
            ],
        ),
        (
            "cloth",
            &[
                "cloth.nx=16",
                "cloth.ny=16",
                "integrator.method=rodas4",
                "solver.preconditioner=multigrid",
            ],
        ),
        ("particle-on-line", &[]),
        ("particle-on-line-hard", &[]),
    ];
    for (name, sets) in cases {
        let mut sim = scene(name, sets).build().unwrap();
        for _ in 0..3 {
            sim.step(); // warm-up: first-use buffers
        }
        // Three windows of 20 steps, the fewest allocations counted: an allocation of the
        // steady-state step shows in every window, a stray one of another thread (the last
        // case's helper thread ending, the test harness) in one at most.
        let mut fewest = usize::MAX;
        for _ in 0..3 {
            let before = ALLOCS.load(Ordering::Relaxed);
            for k in 0..20 {
                // Drags change every step, as they do when a client drags.
                let f = Vec3::new(k as f64, 1.0, 0.0);
                sim.set_drags(
                    std::iter::once(ConstantForce {
                        particle: 0,
                        force: f,
                    }),
                    std::iter::once(MouseSpring {
                        particle: 1 % sim.state().len(),
                        target: f,
                        stiffness: 100.0,
                        max_force: 10.0,
                    }),
                );
                let r = sim.tick();
                // A refused or stalled step allocates nothing for the wrong reason.
                assert!(!r.rejected, "{name}: a refused step {r:?}");
            }
            fewest = fewest.min(ALLOCS.load(Ordering::Relaxed) - before);
        }
        assert_eq!(
            fewest, 0,
            "{name} {sets:?}: {fewest} allocations in 20 steps"
        );
    }
    // Adaptive steps (the controller, its rejections) of every method with an estimate,
    // and of those with step doubling (`integrator.estimate`) with it.
    let runs = IntegratorKind::ALL
        .into_iter()
        .map(|k| (k, "embedded"))
        .chain(
            IntegratorKind::ALL
                .into_iter()
                .filter(|k| k.doubles())
                .map(|k| (k, "doubling")),
        );
    for (kind, estimate) in runs {
        let m = format!("integrator.method={}", kind.name());
        let e = format!("integrator.estimate={estimate}");
        let mut sim = scene(
            "spring-chain",
            &[&m, &e, "integrator.dt=0.001", "integrator.rtol=1e-4"],
        )
        .build()
        .unwrap();
        let mut c = sim.controller(sim.dt());
        for _ in 0..3 {
            sim.step_adaptive(&mut c, f64::INFINITY);
        }
        let mut fewest = usize::MAX;
        for _ in 0..3 {
            let before = ALLOCS.load(Ordering::Relaxed);
            for _ in 0..20 {
                sim.step_adaptive(&mut c, f64::INFINITY);
            }
            fewest = fewest.min(ALLOCS.load(Ordering::Relaxed) - before);
        }
        let (_, rejected) = c.counts();
        assert_eq!(
            fewest, 0,
            "adaptive {kind:?} {estimate} ({rejected} rejections): {fewest} allocations in 20 steps"
        );
        // The server's budgeted tick (runtime.step_budget): adaptive substeps within a count
        // of attempts, some forced by it.
        let mut c = sim.controller(sim.dt());
        let mut fewest = usize::MAX;
        for _ in 0..3 {
            let before = ALLOCS.load(Ordering::Relaxed);
            for _ in 0..10 {
                sim.tick_budgeted(&mut c, 8);
            }
            fewest = fewest.min(ALLOCS.load(Ordering::Relaxed) - before);
        }
        assert_eq!(
            fewest, 0,
            "budgeted tick {kind:?} {estimate}: {fewest} allocations in 10 ticks"
        );
    }
}
