//! `keel-server simulate` and issue 13: every JSON record carries the step's error
//! estimate; `--rtol`/`--atol` scale it; `--adaptive` ends exactly at the duration with every
//! accepted step within tolerance; bad tolerances are errors naming the field.

use std::process::Command;

fn simulate(args: &[&str]) -> (bool, Vec<serde_json::Value>, String) {
    let scene = format!("{}/../scenes/oscillator.toml", env!("CARGO_MANIFEST_DIR"));
    let out = Command::new(env!("CARGO_BIN_EXE_keel-server"))
        .args(["simulate", "--scene", &scene])
        .args(args)
        .output()
        .expect("run keel-server");
    let records = String::from_utf8_lossy(&out.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    (
        out.status.success(),
        records,
        String::from_utf8_lossy(&out.stderr).into(),
    )
}

fn estimate(r: &serde_json::Value) -> f64 {
    r["error_estimate"]
        .as_f64()
        .unwrap_or_else(|| panic!("no error_estimate in {r}"))
}

#[test]
fn every_record_carries_the_error_estimate_scaled_by_the_tolerances() {
    for method in [
        "explicit-euler",
        "symplectic-euler",
        "rk4",
        "implicit-euler",
        "implicit-newton",
        "bdf2",
        "ros34pw2",
        "rodas4",
    ] {
        let (ok, loose, err) = simulate(&[
            "--integrator",
            method,
            "--steps",
            "5",
            "--rtol",
            "1e-2",
            "--atol",
            "1e-2",
        ]);
        assert!(ok, "{err}");
        let (ok, tight, err) = simulate(&[
            "--integrator",
            method,
            "--steps",
            "5",
            "--rtol",
            "1e-4",
            "--atol",
            "1e-4",
        ]);
        assert!(ok, "{err}");
        assert_eq!(loose.len(), 6);
        assert_eq!(estimate(&loose[0]), 0.0, "the initial state has no step");
        for (a, b) in loose.iter().zip(&tight).skip(1) {
            let (ea, eb) = (estimate(a), estimate(b));
            assert!(ea > 0.0 && ea.is_finite(), "{method}: {a}");
            // The same states, both tolerances 100 times tighter: each component's scale
            // atol + rtol max(|y0|, |y1|) is 100 times smaller, so the estimate is 100 times
            // larger, to rounding (the states are the same: the tolerances do not steer a
            // fixed-step run).
            let ratio = eb / ea;
            assert!((ratio - 100.0).abs() <= 1e-9 * 100.0, "{method}: {ratio}");
        }
    }
}

#[test]
fn adaptive_runs_end_at_the_duration_within_tolerance() {
    let (ok, records, err) = simulate(&[
        "--integrator",
        "ros34pw2",
        "--adaptive",
        "--rtol",
        "1e-5",
        "--atol",
        "1e-5",
        "--duration",
        "1",
        "--dt",
        "0.001",
    ]);
    assert!(ok, "{err}");
    let last = records.last().unwrap();
    assert!((last["t"].as_f64().unwrap() - 1.0).abs() < 1e-12, "{last}");
    // The controller grows h from the first 0.001 s (to about 0.005 s here).
    let dts: Vec<f64> = records[1..]
        .iter()
        .map(|r| r["dt"].as_f64().unwrap())
        .collect();
    assert!(
        dts.iter().any(|&h| h > 0.004),
        "the controller grew h from 0.001: {dts:?}"
    );
    for r in &records[1..] {
        assert!(estimate(r) <= 1.0, "{r}");
    }
}

#[test]
fn a_negative_tolerance_is_an_error_naming_the_field() {
    for (flag, field) in [("--atol", "integrator.atol"), ("--rtol", "integrator.rtol")] {
        let arg = format!("{flag}=-1e-3");
        let (ok, _, err) = simulate(&[&arg, "--steps", "1"]);
        assert!(!ok && err.contains(field), "{flag}: {err}");
    }
}

/// `--estimate doubling`: rk4's step of h is two kept steps of h/2 (the records are those of
/// a run at h/2, every other one), and its estimate is of that solution's own error, well
/// below the embedded companion's (6x and more above rk4's error); a bad value is an error
/// naming the field.
#[test]
fn step_doubling_keeps_the_half_steps_and_estimates_their_error() {
    let run = |args: &[&str]| {
        let (ok, records, err) = simulate(args);
        assert!(ok, "{args:?}: {err}");
        records
    };
    let doubled = run(&[
        "--integrator",
        "rk4",
        "--dt",
        "0.01",
        "--steps",
        "10",
        "--estimate",
        "doubling",
    ]);
    let halves = run(&[
        "--integrator",
        "rk4",
        "--dt",
        "0.005",
        "--steps",
        "20",
        "--every",
        "2",
    ]);
    let embedded = run(&["--integrator", "rk4", "--dt", "0.01", "--steps", "10"]);
    assert_eq!(doubled.len(), 11);
    assert_eq!(halves.len(), 11);
    for ((d, h), e) in doubled.iter().zip(&halves).zip(&embedded).skip(1) {
        for key in ["positions", "velocities"] {
            assert!(d[key].is_array(), "no {key} in {d}");
            assert_eq!(d[key], h[key], "{d} vs {h}");
        }
        let (td, th) = (d["t"].as_f64().unwrap(), h["t"].as_f64().unwrap());
        assert!((td - th).abs() < 1e-12, "t {td} vs {th}");
        let (ed, ee) = (estimate(d), estimate(e));
        assert!(ed > 0.0 && ed * 3.0 < ee, "doubling {ed}, embedded {ee}");
    }
    let (ok, _, err) = simulate(&["--estimate", "richardson", "--steps", "1"]);
    assert!(!ok && err.contains("integrator.estimate"), "{err}");
}
