//! Every effect's Jacobians against central finite differences of its force, and its
//! (df/dx) w product against the assembled blocks: each registered effect as its registry
//! example builds it (so a new effect is checked with no change here), and each effect in the
//! regimes its own tests below pick.

// Index loops mirror the (i, j) of the Jacobian blocks.
#![allow(clippy::needless_range_loop)]

use keel_sim::effects::*;
use keel_sim::matrix::{BlockMatrix, Sym3};
use keel_sim::{Mat3, Scene, State, Vec3};

fn state(n: usize) -> State {
    // Deterministic, irregular positions and velocities.
    let x = (0..n)
        .map(|i| {
            let t = i as f64;
            Vec3::new(
                0.7 * t + 0.1 * (3.0 * t).sin(),
                0.3 * (t * 1.7).cos() - 0.2,
                0.25 * t.sin(),
            )
        })
        .collect();
    let v = (0..n)
        .map(|i| {
            let t = i as f64;
            Vec3::new((2.0 * t).cos(), 0.5 * t.sin() - 0.3, 0.2 * (t + 1.0).cos())
        })
        .collect();
    State {
        x,
        v,
        mass: (0..n).map(|i| 0.5 + i as f64 * 0.25).collect(),
    }
}

/// The assembled df/dx (or df/dv) as dense n x n blocks, negative eigenvalues clamped.
fn jacobian(e: &mut dyn Effect, s: &State, wrt_x: bool) -> Vec<Vec<Mat3>> {
    jacobian_as(e, s, wrt_x, Projection::Clamp)
}

/// The assembled df/dx (or df/dv) as dense n x n blocks, with `projection`.
fn jacobian_as(
    e: &mut dyn Effect,
    s: &State,
    wrt_x: bool,
    projection: Projection,
) -> Vec<Vec<Mat3>> {
    let n = s.len();
    let mut pairs = Vec::new();
    e.couplings(&mut pairs);
    let mut m = BlockMatrix::from_couplings(n, &pairs);
    e.bind(&mut m);
    m.reset_to_mass(&vec![0.0; n]);
    let mut f = vec![Vec3::zeros(); n];
    let mut dw = vec![Vec3::zeros(); n];
    let mut lin = Linearization {
        f: &mut f,
        matrix: &mut m,
        cx: if wrt_x { 1.0 } else { 0.0 },
        cv: if wrt_x { 0.0 } else { 1.0 },
        w: None,
        dfdx_w: &mut dw,
        frame: None,
        projection,
        products_only: false,
        reuse: Reuse::Fresh,
    };
    e.linearize(s, &mut lin);
    let mut dense = vec![vec![Mat3::zeros(); n]; n];
    for i in 0..n {
        for j in 0..n {
            if let Some(k) = m.slot(i as u32, j as u32) {
                dense[i][j] = m.block(k);
            }
        }
    }
    dense
}

fn force(e: &dyn Effect, s: &State) -> Vec<Vec3> {
    let mut f = vec![Vec3::zeros(); s.len()];
    e.add_force(s, &mut f);
    f
}

fn check(name: &str, e: Box<dyn Effect>, s: &State) {
    check_as(name, e, s, &[true, false], Projection::Clamp);
}

/// The Jacobians in `wrt` (x: true, v: false) against finite differences, with `projection`.
fn check_as(name: &str, mut e: Box<dyn Effect>, s: &State, wrt: &[bool], projection: Projection) {
    let n = s.len();
    for &wrt_x in wrt {
        let jac = jacobian_as(&mut *e, s, wrt_x, projection);
        let h = 1e-6;
        for j in 0..n {
            for c in 0..3 {
                let (mut sp, mut sm) = (s.clone(), s.clone());
                let (p, m) = if wrt_x {
                    (&mut sp.x, &mut sm.x)
                } else {
                    (&mut sp.v, &mut sm.v)
                };
                p[j][c] += h;
                m[j][c] -= h;
                let (fp, fm) = (force(&*e, &sp), force(&*e, &sm));
                for i in 0..n {
                    let fd = (fp[i] - fm[i]) / (2.0 * h);
                    let an = jac[i][j].column(c).into_owned();
                    let scale = 1.0 + fd.norm().max(an.norm());
                    assert!(
                        (fd - an).norm() <= 1e-6 * scale,
                        "{name}: d f_{i} / d {}_{j}[{c}]: finite difference {fd:?}, Jacobian {an:?}",
                        if wrt_x { "x" } else { "v" }
                    );
                }
            }
        }
    }
    // The linearisation's force equals add_force, and its (df/dx) w equals the blocks times w.
    let jac = jacobian_as(&mut *e, s, true, projection);
    let mut pairs = Vec::new();
    e.couplings(&mut pairs);
    let mut m = BlockMatrix::from_couplings(n, &pairs);
    e.bind(&mut m);
    let w: Vec<Vec3> = (0..n)
        .map(|i| Vec3::new(1.0, -0.5 * i as f64, 0.25))
        .collect();
    let mut f = vec![Vec3::zeros(); n];
    let mut dw = vec![Vec3::zeros(); n];
    let mut lin = Linearization {
        f: &mut f,
        matrix: &mut m,
        cx: 1.0,
        cv: 0.0,
        w: Some(&w),
        dfdx_w: &mut dw,
        frame: None,
        projection,
        products_only: false,
        reuse: Reuse::Fresh,
    };
    e.linearize(s, &mut lin);
    let f_ref = force(&*e, s);
    for i in 0..n {
        assert!(
            (f[i] - f_ref[i]).norm() <= 1e-12 * (1.0 + f_ref[i].norm()),
            "{name}: force of linearize"
        );
        let kw: Vec3 = (0..n).map(|j| jac[i][j] * w[j]).sum();
        assert!(
            (dw[i] - kw).norm() <= 1e-9 * (1.0 + kw.norm()),
            "{name}: (df/dx) w at {i}"
        );
    }
}

#[test]
fn gravity() {
    check(
        "gravity",
        Box::new(Gravity {
            g: Vec3::new(0.0, -9.81, 0.0),
        }),
        &state(3),
    );
}

#[test]
fn air_drag() {
    check("air_drag", Box::new(AirDrag { c: 0.7 }), &state(3));
}

#[test]
fn anchor_springs() {
    let anchors = vec![
        Anchor {
            particle: 0,
            point: Vec3::new(1.0, 2.0, 3.0),
            k: 5.0,
        },
        Anchor {
            particle: 2,
            point: Vec3::zeros(),
            k: 50.0,
        },
    ];
    check(
        "anchor_springs",
        Box::new(AnchorSprings { anchors }),
        &state(3),
    );
}

#[test]
fn springs_in_tension() {
    // Stretched springs (rest shorter than the distance): the Jacobian is exact. Damping's
    // dependence on x is left out of the Jacobian by design, so it is checked with c = 0 in x
    // and with damping in v below.
    let s = state(4);
    let springs = vec![
        Spring {
            i: 0,
            j: 1,
            k: 30.0,
            damping: 0.0,
            rest: 0.2,
        },
        Spring {
            i: 1,
            j: 3,
            k: 7.0,
            damping: 0.0,
            rest: 0.5,
        },
        Spring {
            i: 0,
            j: 2,
            k: 1.0,
            damping: 0.0,
            rest: 0.0,
        },
    ];
    check("springs", Box::new(Springs::new(springs)), &s);
}

#[test]
fn spring_damping_velocity_jacobian() {
    let s = state(2);
    let mut e = Springs::new(vec![Spring {
        i: 0,
        j: 1,
        k: 0.0,
        damping: 3.0,
        rest: 0.1,
    }]);
    let jac = jacobian(&mut e, &s, false);
    let d = s.x[0] - s.x[1];
    let u = d / d.norm();
    let expect = -(u * u.transpose()) * 3.0;
    assert!((jac[0][0] - expect).norm() < 1e-12 && (jac[0][1] + expect).norm() < 1e-12);
}

#[test]
fn compressed_spring_jacobian_is_projected_negative_semidefinite() {
    let s = state(2);
    let l = (s.x[0] - s.x[1]).norm();
    let mut e = Springs::new(vec![Spring {
        i: 0,
        j: 1,
        k: 10.0,
        damping: 0.0,
        rest: 3.0 * l,
    }]);
    let jac = jacobian(&mut e, &s, true);
    let eig = jac[0][0].symmetric_eigenvalues();
    assert!(eig.iter().all(|&ev| ev <= 1e-12), "eigenvalues {eig:?}");
    // The force itself stays exact: it pushes the particles apart.
    let f = force(&e, &s);
    assert!(f[0].dot(&(s.x[0] - s.x[1])) > 0.0);
}

#[test]
fn coincident_particles_give_finite_forces_and_jacobians() {
    let mut s = state(2);
    s.x[1] = s.x[0];
    for rest in [0.0, 1.0] {
        let mut e = Springs::new(vec![Spring {
            i: 0,
            j: 1,
            k: 10.0,
            damping: 1.0,
            rest,
        }]);
        let jac = jacobian(&mut e, &s, true);
        assert!(force(&e, &s)
            .iter()
            .all(|f| f.iter().all(|c| c.is_finite())));
        assert!(jac
            .iter()
            .flatten()
            .all(|b| b.iter().all(|c| c.is_finite())));
    }
}

/// A products-only pass that replays a `Reuse::Keep` assembly's springs gives the products
/// of one that recomputes them, bit for bit: in tension, under compression (each
/// projection), at zero rest length and with coincident ends (the general path).
#[test]
fn a_replayed_spring_product_equals_the_recomputed_one_bit_for_bit() {
    let mut s = state(6);
    s.x[5] = s.x[4];
    let l12 = (s.x[1] - s.x[2]).norm();
    let spring = |i, j, k, damping, rest| Spring {
        i,
        j,
        k,
        damping,
        rest,
    };
    let mut e = Springs::new(vec![
        spring(0, 1, 30.0, 0.5, 0.2),
        spring(1, 2, 10.0, 0.25, 3.0 * l12),
        spring(0, 2, 1.0, 0.0, 0.0),
        spring(2, 3, 5.0, 1.0, 0.7),
        spring(4, 5, 10.0, 1.0, 1.0),
        spring(5, 4, 10.0, 1.0, 0.0),
    ]);
    let n = s.len();
    let mut pairs = Vec::new();
    e.couplings(&mut pairs);
    let mut m = BlockMatrix::from_couplings(n, &pairs);
    e.bind(&mut m);
    let w0: Vec<Vec3> = (0..n).map(|i| Vec3::new(0.3, i as f64, -0.1)).collect();
    let w1: Vec<Vec3> = (0..n)
        .map(|i| Vec3::new(1.0 / (1.0 + i as f64), -0.5 * i as f64, 0.25))
        .collect();
    let share: Vec<f64> = s.mass.iter().map(|m| m / 3.0).collect();
    let g = 0.05;
    for projection in [
        Projection::Clamp,
        Projection::Share(&share),
        Projection::Exact,
    ] {
        let pass = |e: &Springs, m: &mut BlockMatrix, w: &[Vec3], products_only, reuse| {
            let mut f = vec![Vec3::zeros(); n];
            let mut dw = vec![Vec3::zeros(); n];
            let mut lin = Linearization {
                f: &mut f,
                matrix: m,
                cx: -g * g,
                cv: -g,
                w: Some(w),
                dfdx_w: &mut dw,
                frame: None,
                projection,
                products_only,
                reuse,
            };
            e.linearize(&s, &mut lin);
            dw
        };
        let fresh = pass(&e, &mut m, &w1, true, Reuse::Fresh);
        m.reset_to_mass(&s.mass);
        pass(&e, &mut m, &w0, false, Reuse::Keep);
        let replayed = pass(&e, &mut m, &w1, true, Reuse::Replay);
        let bits = |v: &[Vec3]| -> Vec<u64> { v.iter().flatten().map(|c| c.to_bits()).collect() };
        assert_eq!(bits(&fresh), bits(&replayed), "{projection:?}");
        assert!(fresh.iter().any(|v| v.norm() > 0.0));
    }
}

/// The springs of an assembly shared between two threads give the one-thread assembly to
/// the bit: the force, (df/dx) w, every stored block and the kept axes (a replay after each
/// gives the same products), with every projection, with and without a damping frame; over
/// springs that join the two halves of the particles, compressed ones, zero rest lengths,
/// coincident ends, a pair written twice and from both ends.
#[test]
fn springs_assembled_on_two_threads_are_the_one_thread_bits() {
    let n = 600;
    let mut s = state(n);
    s.x[5] = s.x[4];
    s.x[n / 2] = s.x[n / 2 - 1];
    let mut springs = vec![
        Spring {
            i: 4,
            j: 5,
            k: 10.0,
            damping: 1.0,
            rest: 1.0,
        },
        Spring {
            i: n / 2 - 1,
            j: n / 2,
            k: 10.0,
            damping: 1.0,
            rest: 0.0,
        },
        Spring {
            i: n / 2,
            j: n / 2 - 1,
            k: 3.0,
            damping: 0.5,
            rest: 0.3,
        },
    ];
    for k in 0..2500usize {
        let i = (k * 7) % n;
        let j = if k % 5 == 0 {
            (i + n / 2 + k % 3) % n
        } else {
            (i + 1 + (k * 13) % 37) % n
        };
        let l = (s.x[i] - s.x[j]).norm();
        springs.push(Spring {
            i,
            j,
            k: 5.0 + (k % 11) as f64,
            damping: 0.1 * (k % 4) as f64,
            rest: if k % 17 == 0 {
                0.0
            } else {
                l * (0.5 + 0.25 * (k % 5) as f64)
            },
        });
    }
    assert!(springs.len() >= SPLIT_SPRINGS);
    let mut e = Springs::new(springs);
    let mut pairs = Vec::new();
    e.couplings(&mut pairs);
    let mut m = BlockMatrix::from_couplings(n, &pairs);
    e.bind(&mut m);
    let w: Vec<Vec3> = (0..n)
        .map(|i| Vec3::new(0.3, (i as f64).sin(), -0.1))
        .collect();
    let w1: Vec<Vec3> = (0..n)
        .map(|i| Vec3::new(1.0 / (1.0 + i as f64), 0.5, 0.25))
        .collect();
    let frame: Vec<Vec3> =
        s.x.iter()
            .map(|x| x * 1.01 + Vec3::new(0.0, 0.02, 0.0))
            .collect();
    let share: Vec<f64> = s.mass.iter().map(|m| m / 3.0).collect();
    let mut moved = s.clone();
    for (k, x) in moved.x.iter_mut().enumerate() {
        *x += Vec3::new(0.01 * (k as f64).cos(), 0.02, -0.01);
    }
    let mut helper = keel_sim::solve::helper::Helper::new().unwrap();
    let g = 0.05;
    let bits = |v: &[Vec3]| -> Vec<u64> { v.iter().flatten().map(|c| c.to_bits()).collect() };
    for projection in [
        Projection::Clamp,
        Projection::Share(&share),
        Projection::Exact,
    ] {
        for frame in [None, Some(&frame[..])] {
            let pass = |s: &State,
                        m: &mut BlockMatrix,
                        two: Option<&mut keel_sim::solve::helper::Helper>,
                        w: &[Vec3],
                        products_only: bool| {
                let (mut f, mut dw) = (vec![Vec3::zeros(); n], vec![Vec3::zeros(); n]);
                if !products_only {
                    m.reset_to_mass(&s.mass);
                }
                let mut lin = Linearization {
                    f: &mut f,
                    matrix: m,
                    cx: -g * g,
                    cv: -g,
                    w: Some(w),
                    dfdx_w: &mut dw,
                    frame: if products_only { None } else { frame },
                    projection,
                    products_only,
                    reuse: if products_only {
                        Reuse::Replay
                    } else {
                        Reuse::Keep
                    },
                };
                match two {
                    Some(h) => e.linearize_two(s, &mut lin, h),
                    None => e.linearize(s, &mut lin),
                }
                let blocks: Vec<u64> = m
                    .stored_blocks()
                    .iter()
                    .flat_map(|b| {
                        b.get()
                            .map(f64::to_bits)
                            .iter()
                            .copied()
                            .collect::<Vec<_>>()
                    })
                    .collect();
                (bits(&f), bits(&dw), blocks)
            };
            let one = pass(&s, &mut m, None, &w, false);
            let replay_one = pass(&s, &mut m, None, &w1, true);
            // Before the two-thread pass, nothing of the one-thread pass's may be left for
            // it to pass on: the kept axes are those of another state, and every pair block
            // is NaN (the fill before an assembly resets the diagonal blocks only), so an
            // axis or a block the two threads missed differs.
            pass(&moved, &mut m, None, &w, false);
            for &(i, j) in &pairs {
                m.set_pair(i, j, &Sym3::diagonal(f64::NAN));
            }
            let two = pass(&s, &mut m, Some(&mut helper), &w, false);
            let replay_two = pass(&s, &mut m, None, &w1, true);
            let what = format!("{projection:?}, frame {}", frame.is_some());
            assert!(
                one.0.iter().any(|&b| b != 0) && one.1.iter().any(|&b| b != 0),
                "{what}"
            );
            assert!(one.0 == two.0, "{what}: the force differs");
            assert!(one.1 == two.1, "{what}: (df/dx) w differs");
            assert!(one.2 == two.2, "{what}: the blocks differ");
            assert!(
                replay_one.1 == replay_two.1,
                "{what}: a replay of the kept axes differs"
            );
        }
    }
    // The force-and-potential pass at a step's end, likewise, and its potential is the
    // potential's own sum.
    let (mut f1, mut f2) = (vec![Vec3::zeros(); n], vec![Vec3::zeros(); n]);
    let u1 = e.add_force_and_potential(&s, &mut f1);
    let u2 = e.add_force_and_potential_two(&s, &mut f2, &mut helper);
    assert!(u1 > 0.0 && f1.iter().any(|v| v.norm() > 0.0));
    assert_eq!(u1.to_bits(), u2.to_bits());
    assert_eq!(u1.to_bits(), e.potential(&s).to_bits());
    assert!(bits(&f1) == bits(&f2), "the end pass's force differs");
}

#[test]
fn line_penalty() {
    check(
        "penalty",
        Box::new(LinePenalty::new(
            vec![0, 2],
            1e3,
            Vec3::new(0.0, 0.1, 0.0),
            Vec3::new(1.0, 0.5, 0.0),
        )),
        &state(3),
    );
}

#[test]
fn constant_forces() {
    let forces = vec![ConstantForce {
        particle: 1,
        force: Vec3::new(3.0, 4.0, 0.0),
    }];
    check(
        "constant_forces",
        Box::new(ConstantForces { forces }),
        &state(3),
    );
}

#[test]
fn mouse_springs_free_and_clamped() {
    let s = state(3);
    let springs = vec![
        // Near the target: unclamped.
        MouseSpring {
            particle: 0,
            target: s.x[0] + Vec3::new(0.01, 0.0, 0.0),
            stiffness: 100.0,
            max_force: 1e3,
        },
        // Far from it: the force is clamped.
        MouseSpring {
            particle: 2,
            target: Vec3::new(10.0, 5.0, -3.0),
            stiffness: 100.0,
            max_force: 2.0,
        },
    ];
    check("mouse_springs", Box::new(MouseSprings { springs }), &s);
}

#[test]
fn ground_contact() {
    let mut s = state(3);
    s.x[1].y = -0.3; // penetrating
    s.x[0].y = 0.5; // above
    check(
        "ground",
        Box::new(GroundContact {
            normal: Vec3::y(),
            height: 0.0,
            k: 1e3,
            damping: 2.0,
        }),
        &s,
    );
}

/// Every registered effect, built by the scene from its registry example (`Schema::EXAMPLE`)
/// on three particles, checked at another state with the exact Hessian (no projection): df/dx
/// at rest (a damping force's dependence on x is left out of the Jacobian by design, and
/// vanishes with the velocities), df/dv in motion.
#[test]
fn every_registered_effect_from_its_example() {
    let moving = state(3);
    let mut text = String::from("[integrator]\ndt = 0.01\n");
    for (x, m) in moving.x.iter().zip(&moving.mass) {
        // The scene's positions differ from the checked ones: defaults taken from them (anchor
        // points, rest lengths) are not at rest there.
        let p = x * 0.8;
        text += &format!(
            "[[particles]]\nposition = [{:?}, {:?}, {:?}]\nmass = {m:?}\n",
            p.x, p.y, p.z
        );
    }
    let mut at_rest = moving.clone();
    at_rest.v.iter_mut().for_each(|v| *v = Vec3::zeros());
    for (key, example) in EffectsSpec::EXAMPLES {
        let scene = Scene::from_text(&format!("{text}[effects]\n{key} = {example}\n"), key)
            .unwrap_or_else(|e| panic!("{e}"));
        let built = scene.effects(&scene.initial_state());
        assert_eq!(built.len(), 1, "{key}");
        let rebuilt = || scene.effects(&scene.initial_state()).pop().unwrap();
        check_as(key, rebuilt(), &at_rest, &[true], Projection::Exact);
        check_as(key, rebuilt(), &moving, &[false], Projection::Exact);
    }
}
