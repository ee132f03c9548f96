//! Issue 16: the Rosenbrock methods on the shipped cloth at the scene's h: why their steps are
//! refused there, and what a stage's solve starts from.

mod common;

/// The refusals of ros34pw2 and rodas4 on cloth-100 at 32x32 (h = 1/60; 56 and 54 blow-ups
/// in steps 30..230) are the method failing at this h, not a spurious guard: with the guard
/// off the energy of the falling cloth, which the exact motion loses monotonically (rk4 at
/// h/64), rises more than 1 J above its flat start within 20 steps (what is asserted; it
/// passes 1 kJ soon after), while the same method at h/4 takes no retry and its energy falls
/// monotonically over the same 17 steps of h (asserted; it also follows rk4's energy to 3
/// digits there, which is not).
/// (What grows is a buckling of the compressed cloth that the clamped Jacobian leaves to the
/// explicit part of the method: docs/stability.md, bug 6.)
#[test]
fn the_rosenbrock_methods_blow_up_on_the_cloth_at_h_and_not_at_a_quarter_of_it() {
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        let sets = ["cloth.nx=32", "cloth.ny=32", &m, "guard.enabled=false"];
        let mut sim = common::sim("cloth-100", &sets);
        let start = sim.energy();
        let mut peak = f64::NEG_INFINITY;
        for _ in 0..20 {
            peak = peak.max(sim.step().energy);
        }
        assert!(
            peak > start + 1.0,
            "{method} at h: the energy peaked at {peak} J from {start} J: no blow-up"
        );
        let dt = format!("integrator.dt={:?}", 1.0 / 240.0);
        let mut sim = common::sim("cloth-100", &["cloth.nx=32", "cloth.ny=32", &m, &dt]);
        let mut last = sim.energy();
        for k in 0..4 * 17 {
            let r = sim.step();
            assert_eq!(r.retries, 0, "{method} at h/4, step {k}: {r:?}");
            assert!(
                r.energy <= last + 1e-9,
                "{method} at h/4, step {k}: the energy rose {last} -> {}",
                r.energy
            );
            last = r.energy;
        }
    }
}

/// A Rosenbrock step depends on its start only: its stage solves start from zero, not from
/// the previous step's stages (a warm start that saved no iteration on the cloth and made a
/// step's inexact solves, and so its result, depend on the step before). A simulation that
/// continues and one given the same state afresh take the same next step, bit for bit.
#[test]
fn a_rosenbrock_step_does_not_depend_on_the_previous_steps_stages() {
    for method in ["ros34pw2", "rodas4"] {
        let m = format!("integrator.method={method}");
        let sets = ["cloth.nx=16", "cloth.ny=16", &m];
        let mut a = common::sim("cloth-100", &sets);
        for _ in 0..5 {
            a.step();
        }
        let mut b = common::sim("cloth-100", &sets);
        b.set_motion(a.state()).unwrap();
        let (ra, rb) = (a.step(), b.step());
        assert_eq!((ra.retries, rb.retries), (0, 0), "{method}: {ra:?} {rb:?}");
        assert_eq!(a.state(), b.state(), "{method}: the next steps differ");
    }
}
