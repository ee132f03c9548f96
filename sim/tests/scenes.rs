//! Scene files: every shipped scene loads; bad input is refused with an error naming the file
//! and the field; `--set` reaches any value by its dotted path.

mod common;
use keel_sim::{Scene, SceneError, Simulation};

fn load(text: &str) -> Result<Simulation, SceneError> {
    Scene::from_text(text, "test.toml").and_then(|s| s.build())
}

fn refused(text: &str, field: &str, words: &str) {
    let e = match load(text) {
        Ok(_) => panic!("accepted:\n{text}"),
        Err(e) => e,
    };
    assert_eq!(e.origin, "test.toml");
    assert_eq!(e.field, field, "{e}");
    assert!(
        e.to_string().contains(words),
        "`{e}` should mention `{words}`"
    );
}

const ONE: &str = r#"
[integrator]
dt = 0.01
[[particles]]
position = [0.0, 0.0, 0.0]
mass = 1.0
"#;

#[test]
fn every_shipped_scene_loads_and_steps() {
    let dir = format!("{}/../scenes", env!("CARGO_MANIFEST_DIR"));
    let mut count = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let mut scene = Scene::from_file(&path).unwrap_or_else(|e| panic!("{e}"));
            // Keep big cloths small in debug tests.
            if scene
                .spec
                .cloth
                .as_ref()
                .is_some_and(|c| c.nx * c.ny > 1024)
            {
                scene = scene
                    .with_overrides(&["cloth.nx=8".into(), "cloth.ny=8".into()])
                    .unwrap();
            }
            let mut sim = scene.build().unwrap_or_else(|e| panic!("{e}"));
            let r = sim.step();
            assert!(!r.rejected, "{}", path.display());
            count += 1;
        }
    }
    assert!(count >= 5);
}

#[test]
fn the_default_scene_is_the_cloth() {
    let s = Scene::default_scene();
    assert!(s.spec.cloth.is_some());
    assert!(s.build().is_ok());
}

#[test]
fn unknown_field_is_named() {
    refused(
        &format!("{ONE}\n[effects.gravity]\ng = [0.0, -9.8, 0.0]\nstrength = 2.0\n"),
        "effects.gravity.strength",
        "unknown field `strength`",
    );
}

#[test]
fn unknown_effect_is_named() {
    refused(
        &format!("{ONE}\n[effects.magnetism]\nk = 1.0\n"),
        "effects.magnetism",
        "unknown field `magnetism`",
    );
}

#[test]
fn unknown_integrator_is_named() {
    refused(
        &ONE.replace("dt = 0.01", "dt = 0.01\nmethod = \"leapfrog\""),
        "integrator.method",
        "unknown variant `leapfrog`",
    );
}

#[test]
fn zero_or_negative_mass_is_refused() {
    refused(
        &ONE.replace("mass = 1.0", "mass = 0.0"),
        "particles.0.mass",
        "mass must be > 0",
    );
    refused(
        &ONE.replace("mass = 1.0", "mass = -2.0"),
        "particles.0.mass",
        "mass must be > 0",
    );
}

#[test]
fn index_out_of_range_is_refused() {
    refused(
        &format!("{ONE}\n[[effects.constant_forces]]\nparticle = 3\nforce = [1.0, 0.0, 0.0]\n"),
        "effects.constant_forces.0.particle",
        "particle 3 is out of range (the scene has 1)",
    );
    refused(
        &format!("{ONE}\n[[constraints]]\nkind = \"pin\"\nparticles = [0, 1]\n"),
        "constraints.0.particles.1",
        "out of range",
    );
}

#[test]
fn nan_and_inf_are_refused() {
    refused(
        &ONE.replace("[0.0, 0.0, 0.0]", "[0.0, nan, 0.0]"),
        "particles.0.position.1",
        "finite",
    );
    refused(
        &ONE.replace("dt = 0.01", "dt = inf"),
        "integrator.dt",
        "finite",
    );
}

#[test]
fn empty_scene_is_refused() {
    refused("[integrator]\ndt = 0.01\n", "particles", "no particles");
    refused("", "", "missing field `integrator`");
}

#[test]
fn non_positive_step_is_refused() {
    refused(
        &ONE.replace("dt = 0.01", "dt = 0.0"),
        "integrator.dt",
        "> 0",
    );
    refused(
        &ONE.replace("dt = 0.01", "dt = -1.0"),
        "integrator.dt",
        "> 0",
    );
}

#[test]
fn threads_other_than_one_or_two_are_refused() {
    for n in ["0", "3"] {
        refused(
            &format!("{ONE}[solver]\nthreads = {n}\n"),
            "solver.threads",
            "1 or 2",
        );
    }
}

#[test]
fn syntax_errors_name_the_file_and_line() {
    let e = load("[integrator\ndt = 1").err().unwrap();
    let m = e.to_string();
    assert!(m.starts_with("test.toml: line 1, column "), "{m}");
    assert!(m.contains(": not valid TOML: "), "{m}");
    assert!(m.ends_with("at `[integrator`"), "the line quoted: {m}");
}

#[test]
fn wrong_types_name_the_field() {
    refused(
        &ONE.replace("mass = 1.0", "mass = \"heavy\""),
        "particles.0.mass",
        "invalid type",
    );
}

#[test]
fn set_reaches_values_by_dotted_path() {
    let s = common::scene(
        "particle-on-line",
        &[
            "effects.penalty.k=1e6",
            "effects.constant_forces.0.force=[1.0, 2.0, 0.0]",
            "integrator.method=rk4",
        ],
    );
    assert_eq!(s.spec.effects.penalty.as_ref().unwrap().k, 1e6);
    assert_eq!(s.spec.effects.constant_forces[0].force, [1.0, 2.0, 0.0]);
    assert_eq!(s.spec.integrator.method.name(), "rk4");
    // An effect the scene did not list can be added by path.
    let s = common::scene("particle-on-line", &["effects.gravity.g=[0.0, -1.0, 0.0]"]);
    assert!(s.build().unwrap().effect_names().contains(&"gravity"));
}

#[test]
fn set_errors_name_the_path_and_leave_the_scene_alone() {
    let base = common::scene("spring-chain", &[]);
    let e = base
        .with_overrides(&["effects.springs.9.k=1".into()])
        .unwrap_err();
    assert_eq!(e.field, "effects.springs.9.k");
    assert!(e.message.contains("out of range"), "{e}");
    let e = base
        .with_overrides(&["effects.springs.0.k=-1".into()])
        .unwrap_err();
    assert_eq!(e.field, "effects.springs.0.k");
    let e = base.with_overrides(&["integrator.dt".into()]).unwrap_err();
    assert!(e.message.contains("PATH=VALUE"));
    let e = base
        .with_overrides(&["effects.springs.0.stiffnes=3".into()])
        .unwrap_err();
    assert!(e.to_string().contains("unknown field `stiffnes`"), "{e}");
    // A number out of f64's range, or NaN as Rust spells it, is judged as a number, by the
    // field's own check: not "invalid type: string".
    for v in ["1e400", "-1e400", "NaN"] {
        let e = base
            .with_overrides(&[format!("integrator.dt={v}")])
            .unwrap_err();
        assert_eq!(e.field, "integrator.dt", "{v}: {e}");
        assert!(e.message.contains("finite"), "{v}: {e}");
    }
    let e = base
        .with_overrides(&["guard.max_substeps=0".into()])
        .unwrap_err();
    assert_eq!(e.field, "guard.max_substeps", "{e}");
    assert_eq!(base.spec.effects.springs[0].k, 10.0);
}

#[test]
fn a_scene_holds_exactly_the_effects_it_lists() {
    let line = common::sim("particle-on-line", &[]);
    assert_eq!(line.effect_names(), vec!["penalty", "constant_forces"]);
    // One particle, no couplings: the system matrix is a single diagonal block.
    assert_eq!(line.matrix().block_count(), 1);
    let cloth = common::sim("cloth", &["cloth.nx=4", "cloth.ny=4"]);
    assert_eq!(cloth.effect_names(), vec!["gravity", "air_drag", "springs"]);
}

/// A scene written back to TOML (what an override starts from) reads as the same scene, for
/// every shipped scene: an override changes the value it names and nothing else.
#[test]
fn every_shipped_scene_reads_the_same_from_its_written_back_toml() {
    let dir = format!("{}/../scenes", env!("CARGO_MANIFEST_DIR"));
    let mut count = 0;
    for entry in std::fs::read_dir(dir).unwrap() {
        let path = entry.unwrap().path();
        if path.extension().is_some_and(|e| e == "toml") {
            let scene = Scene::from_file(&path).unwrap_or_else(|e| panic!("{e}"));
            let table = keel_sim::scene::overrides::to_table(&scene.spec).unwrap();
            let back = Scene::from_table(table, &scene.origin).unwrap_or_else(|e| panic!("{e}"));
            assert_eq!(
                format!("{:?}", back.spec),
                format!("{:?}", scene.spec),
                "{}",
                path.display()
            );
            count += 1;
        }
    }
    assert!(count >= 5);
}

/// `Simulation::new` takes the scene's plain blueprint as well as the scene: the same states,
/// bit for bit; a blueprint's values are the simulation's.
#[test]
fn a_blueprint_builds_the_same_simulation_as_its_scene() {
    let scene = common::scene("spring-chain", &[]);
    let mut from_scene = Simulation::new(scene.clone()).unwrap();
    let blueprint = scene.clone().blueprint().unwrap();
    assert_eq!(blueprint.state.len(), 6);
    assert_eq!(blueprint.effects.len(), from_scene.effect_names().len());
    let mut from_blueprint = Simulation::new(blueprint).unwrap();
    for _ in 0..20 {
        from_scene.step();
        from_blueprint.step();
    }
    assert_eq!(from_scene.state().x, from_blueprint.state().x);
    assert_eq!(from_scene.state().v, from_blueprint.state().v);
    assert_eq!(from_blueprint.scene().spec.name, "spring-chain");
    // A value changed in the blueprint is the simulation's.
    let mut blueprint = scene.blueprint().unwrap();
    blueprint.integrator.dt = 0.125;
    assert_eq!(Simulation::new(blueprint).unwrap().dt(), 0.125);
}

#[test]
fn load_scene_applies_sets_then_the_integrator_and_the_step() {
    use keel_sim::scene::load_scene;
    let path = format!("{}/../scenes/decay-1d.toml", env!("CARGO_MANIFEST_DIR"));
    let s = load_scene(
        Some(path.as_ref()),
        &["integrator.dt=0.5".into(), "effects.air_drag.c=2".into()],
        Some("rk4"),
        Some(0.25),
    )
    .unwrap();
    assert_eq!(s.spec.integrator.method.name(), "rk4");
    assert_eq!(s.spec.integrator.dt, 0.25);
    assert_eq!(s.spec.effects.air_drag.as_ref().unwrap().c, 2.0);
    assert!(load_scene(None, &[], None, None)
        .unwrap()
        .spec
        .cloth
        .is_some());
    let e = load_scene(None, &[], Some("leapfrog"), None).unwrap_err();
    assert!(
        e.starts_with("--integrator: unknown integrator `leapfrog`"),
        "{e}"
    );
    let e = load_scene(None, &["cloth.nx=1".into()], None, None).unwrap_err();
    assert_eq!(e, "<default cloth scene>: cloth: nx and ny must be >= 2");
    let e = load_scene(Some("/nonexistent/x.toml".as_ref()), &[], None, None).unwrap_err();
    assert!(e.starts_with("/nonexistent/x.toml: "), "{e}");
}

/// An override reaches a value the file left to its default, and a table or an array the
/// scene does not list is absent (created by the path, as in the file).
#[test]
fn set_reaches_defaulted_values_and_adds_unlisted_tables() {
    let base = common::scene("spring-chain", &[]);
    let s = base
        .with_overrides(&["particles.0.velocity.1=2".into()])
        .unwrap();
    assert_eq!(s.spec.particles[0].velocity, [0.0, 2.0, 0.0]);
    let s = base.with_overrides(&["solver.threads=2".into()]).unwrap();
    assert_eq!(s.spec.solver.threads, 2);
    assert_eq!(
        s.spec.solver.max_iterations,
        base.spec.solver.max_iterations
    );
    // No anchors listed: a path into them creates a table, which is not an array.
    let e = base
        .with_overrides(&["effects.anchors.0.k=1".into()])
        .unwrap_err();
    assert_eq!(e.field, "effects.anchors");
    assert!(e.message.contains("expected a sequence"), "{e}");
}

/// A line or plane constraint and the ground act along their direction whatever its finite
/// length: a direction of 1e200 was squared to infinity and normalised to zero, so the
/// constraint or the ground silently did nothing (the particle fell through), and one of
/// 1e-170 was squared to zero and refused as "must not be zero" (found from outside).
#[test]
fn a_direction_of_any_finite_length_constrains_as_its_unit_vector() {
    let run = |extra: &str| {
        let text = format!("{ONE}[effects.gravity]\n{extra}");
        let mut sim = load(&text).unwrap_or_else(|e| panic!("{extra}: {e}"));
        for _ in 0..100 {
            let r = sim.step();
            assert!(!r.rejected, "{extra}: {r:?}");
        }
        sim.state().x[0]
    };
    let line =
        |d: &str| format!("[[constraints]]\nkind = \"line\"\nparticles = [0]\ndirection = {d}\n");
    let plane =
        |n: &str| format!("[[constraints]]\nkind = \"plane\"\nparticles = [0]\nnormal = {n}\n");
    let ground = |n: &str| format!("[effects.ground]\nk = 1e5\nnormal = {n}\n");
    for (what, make, unit) in [
        ("line", &line as &dyn Fn(&str) -> String, "[1.0, 0.0, 0.0]"),
        ("plane", &plane, "[0.0, 1.0, 0.0]"),
        ("ground", &ground, "[0.0, 1.0, 0.0]"),
    ] {
        let want = run(&make(unit));
        assert!(want.y > -0.01, "{what}: held at y = {}", want.y);
        for scaled in ["1e200", "1e-170", "5e-324"] {
            let v = unit.replace("1.0", scaled);
            let got = run(&make(&v));
            assert!(
                (got - want).norm() <= 1e-12,
                "{what} along {v}: {got:?} against {want:?}"
            );
        }
    }
}

/// Overrides are validated together, after the last: a cloth added to a scene without one by
/// its fields one at a time builds (each override was validated alone, so `cloth.nx=4` was
/// refused for the cloth's missing `ny`; found from outside). A bad list still names its
/// field.
#[test]
fn overrides_that_are_valid_only_together_build_together() {
    let base = Scene::from_text(ONE, "test.toml").unwrap();
    let sets: Vec<String> = [
        "cloth.nx=4",
        "cloth.ny=4",
        "cloth.stretch=10.0",
        "cloth.shear=10.0",
        "cloth.bend=1.0",
    ]
    .iter()
    .map(|s| s.to_string())
    .collect();
    let scene = base.with_overrides(&sets).unwrap_or_else(|e| panic!("{e}"));
    assert_eq!(scene.particle_count(), 1 + 16);
    scene.build().unwrap_or_else(|e| panic!("{e}"));
    let e = base
        .with_overrides(&sets[..1])
        .expect_err("a cloth without ny");
    assert!(e.to_string().contains("ny"), "{e}");
    let e = base
        .with_overrides(&["particles.0.mass=-1".to_string()])
        .expect_err("a negative mass");
    assert_eq!(e.field, "particles.0.mass", "{e}");
}

/// A step too small for f64's h^2 is refused naming the smallest: at h = 1e-170 Newton's step
/// was "converged" with v left at 0 (found from outside). Live, `set_dt` refuses it too.
#[test]
fn a_step_whose_square_underflows_is_refused_naming_the_smallest() {
    refused(
        &ONE.replace("dt = 0.01", "dt = 1e-170"),
        "integrator.dt",
        "below the smallest, 1e-140 s",
    );
    let mut sim = load(ONE).unwrap();
    let e = sim.set_dt(1e-170).unwrap_err();
    assert!(e.contains("below the smallest step"), "{e}");
    assert!(load(&ONE.replace("dt = 0.01", "dt = 1e-140")).is_ok());
}
