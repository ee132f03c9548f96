//! The seed's claims (Baraff, "Implicit Methods", SIGGRAPH 2001), each a test.

mod common;
use common::sim;

/// decay-1d: x' = -k x with k = 10, carried by the particle's velocity along x.
const K: f64 = 10.0;

fn decay_run(method: &str, h: f64, steps: usize) -> Vec<f64> {
    let mut s = sim(
        "decay-1d",
        &[
            &format!("integrator.method={method}"),
            &format!("integrator.dt={h}"),
            // The raw integrator: these tests are about what it does unguarded.
            "guard.enabled=false",
        ],
    );
    let mut xs = vec![s.state().v[0].x];
    for _ in 0..steps {
        let r = s.step();
        assert!(!r.rejected || method == "explicit-euler");
        xs.push(s.state().v[0].x);
    }
    xs
}

#[test]
fn explicit_euler_decays_monotonically_below_one_over_k() {
    let xs = decay_run("explicit-euler", 0.5 / K, 30);
    assert!(xs.windows(2).all(|w| w[1] > 0.0 && w[1] < w[0]), "{xs:?}");
}

#[test]
fn explicit_euler_oscillates_between_one_and_two_over_k() {
    for h in [1.2 / K, 1.5 / K, 1.9 / K] {
        let xs = decay_run("explicit-euler", h, 40);
        for w in xs.windows(2) {
            assert!(
                w[0] * w[1] < 0.0,
                "h = {h}: the sign must alternate: {xs:?}"
            );
            assert!(w[1].abs() < w[0].abs(), "h = {h}: |x| must shrink");
        }
        // Exactly the seed's (1 - hk)^n.
        for (n, x) in xs.iter().enumerate() {
            let exact = (1.0 - h * K).powi(n as i32);
            assert!((x - exact).abs() <= 1e-12 * exact.abs().max(1e-300) + 1e-300);
        }
    }
}

#[test]
fn explicit_euler_explodes_above_two_over_k() {
    for h in [2.1 / K, 3.0 / K] {
        let xs = decay_run("explicit-euler", h, 60);
        for w in xs.windows(2) {
            assert!(w[1].abs() > w[0].abs(), "h = {h}: |x| must grow: {xs:?}");
        }
        assert!(xs.last().unwrap().abs() > 1e2, "h = {h}");
    }
}

#[test]
fn implicit_euler_is_exact_to_rounding_for_every_h() {
    for h in [1e-4, 0.05, 0.15, 0.25, 1.0, 10.0, 1e3] {
        // Stop before x^2 underflows (the solver's norms square their vectors).
        let steps = (50.0f64).min(100.0 / (1.0 + h * K).log10()) as usize;
        let xs = decay_run("implicit-euler", h, steps);
        for (n, x) in xs.iter().enumerate() {
            let exact = (1.0 + h * K).powi(-(n as i32));
            // The step computes v1 = v0 + dv with dv ~ -v0 hk/(1+hk): the cancellation costs a
            // factor (1 + hk) of rounding per step, and the errors add up over n steps.
            let rel = (x - exact).abs() / exact;
            let rounding = 4.0 * f64::EPSILON * (1.0 + h * K) * (n as f64 + 1.0);
            assert!(rel <= rounding, "h = {h}, n = {n}: {x} vs {exact}");
        }
        assert!(
            xs.windows(2).all(|w| w[1] > 0.0 && w[1] <= w[0]),
            "monotone decay"
        );
    }
}

/// particle-on-line with k = 1e9 and a 1e4 N drag [8000, 6000], h = 1/60.
#[test]
fn particle_on_line_implicit_holds_the_line_and_follows_the_drag() {
    let (k, fx, fy, m, h) = (1e9, 8000.0, 6000.0, 1.0, 1.0 / 60.0);
    let mut s = sim(
        "particle-on-line",
        &["effects.penalty.k=1e9", "integrator.method=implicit-euler"],
    );
    assert_eq!(s.dt(), h);
    for n in 1..=120 {
        let r = s.step();
        assert!(r.converged && !r.rejected);
        let p = s.state().x[0];
        assert!(
            p.y.abs() <= fy / k * 1.01,
            "step {n}: y = {} > f_y/k = {}",
            p.y,
            fy / k
        );
        // x follows f_x t^2 / (2m) to first order in h: backward Euler gives exactly
        // a t (t + h) / 2, an error of a t h / 2.
        let (t, a) = (n as f64 * h, fx / m);
        let err = p.x - a * t * t / 2.0;
        assert!(
            (err - a * t * h / 2.0).abs() <= 1e-9 * p.x,
            "step {n}: x = {}",
            p.x
        );
    }
}

#[test]
fn particle_on_line_first_order_error_halves_with_h() {
    let err_at_1s = |h: f64| {
        let mut s = sim("particle-on-line", &[&format!("integrator.dt={h}")]);
        let steps = (1.0 / h).round() as usize;
        for _ in 0..steps {
            s.step();
        }
        (s.state().x[0].x - 8000.0 / 2.0).abs()
    };
    let (e1, e2) = (err_at_1s(1.0 / 60.0), err_at_1s(1.0 / 120.0));
    let order = (e1 / e2).log2();
    assert!((order - 1.0).abs() < 0.05, "observed order {order}");
}

#[test]
fn particle_on_line_explicit_euler_blows_up_at_a_frame_step() {
    let mut s = sim(
        "particle-on-line",
        &["integrator.method=explicit-euler", "guard.enabled=false"],
    );
    let limit = s.explicit_step_limit().unwrap();
    assert!(limit < 1e-4, "stable step of k = 1e9 on 1 kg: {limit}");
    let mut blew_up = false;
    for _ in 0..200 {
        let r = s.step();
        assert!(r.over_stability_limit);
        let y = s.state().x[0].y;
        if r.rejected || y.abs() > 1e3 * 6000.0 / 1e9 {
            blew_up = true;
            break;
        }
    }
    assert!(blew_up, "explicit Euler at h = 1/60 must leave the line");
    assert!(s.state().is_finite(), "never hands on a non-finite state");
}

#[test]
fn hard_line_holds_to_1e9_at_any_force_and_step() {
    for h in [1e-4, 1.0 / 60.0, 1.0, 100.0] {
        for force in ["[8000.0, 6000.0, 0.0]", "[1e8, -1e12, 3e9]"] {
            for method in [
                "implicit-euler",
                "implicit-newton",
                "bdf2",
                "rk4",
                "symplectic-euler",
            ] {
                let mut s = sim(
                    "particle-on-line-hard",
                    &[
                        &format!("integrator.dt={h}"),
                        &format!("effects.constant_forces.0.force={force}"),
                        &format!("integrator.method={method}"),
                        "guard.enabled=false",
                    ],
                );
                for _ in 0..50 {
                    let r = s.step();
                    assert!(!r.rejected, "{method}, h = {h}, F = {force}: refused {r:?}");
                    let p = s.state().x[0];
                    let off = (p.y * p.y + p.z * p.z).sqrt();
                    assert!(
                        off < 1e-9,
                        "{method}, h = {h}, F = {force}: off the line by {off}"
                    );
                }
                assert!(s.state().x[0].x > 0.0, "and it moves along the line");
            }
        }
    }
}

#[test]
fn one_stiff_spring_limits_the_explicit_step_of_the_whole_chain() {
    let soft = sim(
        "spring-chain",
        &[
            "effects.springs.2.k=10.0",
            "integrator.method=symplectic-euler",
        ],
    );
    let stiff = sim("spring-chain", &["integrator.method=symplectic-euler"]);
    let (ls, lh) = (
        soft.explicit_step_limit().unwrap(),
        stiff.explicit_step_limit().unwrap(),
    );
    assert!(lh < ls / 20.0, "stiff {lh} vs soft {ls}");
    // Above that limit the explicit chain blows up; the implicit chain at a frame step does not.
    let mut ex = sim(
        "spring-chain",
        &[
            "integrator.method=symplectic-euler",
            "integrator.dt=0.03",
            "guard.enabled=false",
        ],
    );
    let mut im = sim(
        "spring-chain",
        &["integrator.method=implicit-euler", "integrator.dt=0.03"],
    );
    let (mut ex_bad, e0) = (false, im.energy());
    for _ in 0..300 {
        ex_bad |= ex.step().rejected || ex.energy().abs() > 1e6;
        let r = im.step();
        assert!(r.converged && !r.rejected);
        assert!(
            im.energy() <= e0 + 1e-9,
            "implicit Euler never gains energy here"
        );
    }
    assert!(ex_bad, "explicit chain above its speed limit must blow up");
}
