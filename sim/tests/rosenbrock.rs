//! Issue 16: what a refused Rosenbrock step costs on the shipped cloth at the scene's h.

mod common;

/// ros34pw2 and rodas4 on cloth-100 at 32x32 (multigrid, tol 1e-2, h = 1/60): once the cloth
/// buckles (t > 0.2 s) the guards refuse some steps, a real failure of the method at this h
/// (the buckling the clamped Jacobian leaves explicit grows several-fold a step; at h/2 there
/// are 3 refusals in 200 steps, at h/4 none: docs/stability.md, bug 6). Each is retried once,
/// by the seed's one-stage step: one assembly, one preconditioner setup and one solve beyond
/// the step's stages, where the Newton retry took ~13 of each. No step stalls, and a retried
/// step ends with less energy than it started with.
#[test]
fn a_refused_rosenbrock_step_on_the_cloth_is_retried_with_one_solve() {
    for (method, stages) in [("ros34pw2", 4), ("rodas4", 6)] {
        let m = format!("integrator.method={method}");
        let mut sim = common::sim("cloth-100", &["cloth.nx=32", "cloth.ny=32", &m]);
        let mut before = sim.energy();
        let mut retried = 0;
        for k in 0..40 {
            let setups = sim.solver().setups();
            let r = sim.step();
            assert!(!r.stalled && !r.rejected, "{method} step {k}: {r:?}");
            let setups = sim.solver().setups() - setups;
            let (retries, solves) = (r.retries, r.newton_iterations);
            if retries > 0 {
                retried += 1;
                assert_eq!(
                    (retries, solves, setups),
                    (1, stages + 1, 2),
                    "{method} step {k}: (retries, solves, setups) {r:?}"
                );
            } else {
                assert_eq!((solves, setups), (stages, 1), "{method} step {k}: {r:?}");
            }
            if retries > 0 {
                // The seed's step dissipates: the retried step ends below its start.
                assert!(
                    r.energy <= before,
                    "{method} step {k}: the retry raised the energy from {before} to {}",
                    r.energy
                );
            }
            before = r.energy;
        }
        assert!(
            retried > 0,
            "{method}: no step refused in 40: the test no longer reaches the retry"
        );
    }
}
