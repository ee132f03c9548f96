//! `keel-server simulate`, the real binary: a run that stalls ends with an error; a run
//! without the steps' stopwatch writes the same states with no times.

use std::process::{Command, Output};

use keel_tests::*;

/// `keel-server simulate` on decay-1d under explicit Euler at h = `dt`, 50 steps.
fn simulate_decay_explicit(dt: &str) -> Output {
    Command::new(server_bin())
        .args(["simulate", "--scene"])
        .arg(scene("decay-1d.toml"))
        .args(["--set", "integrator.method=\"explicit-euler\"", "--dt", dt])
        .args(["--steps", "50"])
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("running keel-server simulate")
}

/// A force whose square overflows f64: the run once froze, every record a state that did not
/// move and "accepted", exit 0 (docs/stability.md, bug 8). Now it stalls at step 1 naming
/// the check and the force, exit 1, and writes no frozen states.
#[test]
fn a_run_whose_numbers_leave_f64s_range_stalls_with_a_message_not_a_frozen_success() {
    let out = Command::new(server_bin())
        .args(["simulate", "--scene"])
        .arg(scene("particle-on-line.toml"))
        .args([
            "--set",
            "effects.constant_forces.0.force=[1e300, 1e300, 0.0]",
        ])
        .args(["--steps", "20"])
        .env("RUST_BACKTRACE", "1")
        .output()
        .expect("running keel-server simulate");
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let last = err.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("keel-server: step 1 (t = 0 s) cannot be taken after every fallback")
            && last.contains(
                "non-finite system check failed, largest offending value 1e300 (particle 0)"
            ),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");
    // The initial state and the refused step's record (the last good state), nothing more.
    let stdout = String::from_utf8(out.stdout).unwrap();
    assert_eq!(stdout.lines().count(), 2, "{stdout}");
}

/// An adaptive run whose tolerances no step can meet (rtol 0, atol 1e-300) ends with an
/// error at the controller's smallest step, naming the step, the estimate and the
/// tolerances; it went on at 1e-10 s steps, each above them, and a run to 0.1 s would have
/// taken 1e9 of them, exit 0 (found from outside).
#[test]
fn an_adaptive_run_whose_tolerances_cannot_be_met_ends_with_an_error() {
    let out = Command::new(server_bin())
        .args(["simulate", "--scene"])
        .arg(scene("oscillator.toml"))
        .args([
            "--adaptive",
            "--rtol",
            "0",
            "--atol",
            "1e-300",
            "--duration",
            "0.1",
        ])
        .output()
        .expect("running keel-server simulate");
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.contains("step 1 (t = 0 s)")
            && err.contains("at the controller's smallest step")
            && err.contains("(rtol 0e0, atol 1e-300) cannot be met"),
        "{err}"
    );
    // The initial state and the step at the floor.
    assert_eq!(String::from_utf8(out.stdout).unwrap().lines().count(), 2);
}

/// An error estimate against a tolerance so small that its squares overflow (atol 1e-160:
/// the oscillator's error over it is 1e157) is computed, not written as `null` (JSON) or
/// `inf` (CSV): the norm is taken scaled when its squares leave f64's range.
#[test]
fn an_error_estimate_whose_squares_overflow_is_written_as_a_number() {
    for format in ["jsonl", "csv"] {
        let out = Command::new(server_bin())
            .args(["simulate", "--scene"])
            .arg(scene("oscillator.toml"))
            .args([
                "--steps", "2", "--atol", "1e-160", "--rtol", "0", "--format", format,
            ])
            .output()
            .expect("running keel-server simulate");
        assert!(out.status.success(), "{}", stderr(&out));
        let text = String::from_utf8(out.stdout).unwrap();
        let last = text.lines().last().expect("a record");
        let estimate: f64 = if format == "jsonl" {
            let v: serde_json::Value = serde_json::from_str(last).unwrap();
            v["error_estimate"].as_f64().expect("a number")
        } else {
            last.split(',').nth(4).unwrap().parse().unwrap()
        };
        assert!(
            estimate.is_finite() && estimate > 1e150,
            "{format}: {estimate:e} in {last:.200}"
        );
    }
}

#[test]
fn a_stalled_headless_run_exits_non_zero_naming_the_step_the_time_and_the_check() {
    // decay-1d (v' = -10 v) under explicit Euler at h = 100 s: unstable at every substep of
    // the guards' retries (h / 64 = 1.6 s > 0.2 s), so step 1 fails every fallback.
    let out = simulate_decay_explicit("100");
    let err = stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    let last = err.lines().last().unwrap_or_default();
    assert!(
        last.starts_with("keel-server: step 1 (t = 0 s) cannot be taken after every fallback")
            && last.contains("energy rise check failed"),
        "{err}"
    );
    assert!(
        !err.contains("panicked") && !err.contains("backtrace"),
        "{err}"
    );

    // The records: the initial state, then the refused step's (the last good state,
    // stalled), and nothing after.
    let stdout = String::from_utf8(out.stdout).unwrap();
    let records: Vec<serde_json::Value> = stdout
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect();
    assert_eq!(records.len(), 2, "{stdout}");
    assert_eq!(records[0]["guard"]["stalled"], false);
    let r = &records[1];
    assert_eq!(r["guard"]["stalled"], true, "{r}");
    assert_eq!(r["guard"]["rejected"], true, "{r}");
    assert!(r["guard"]["retries"].as_u64().unwrap() >= 3, "{r}");
    assert_eq!(r["step"], 0, "{r}");
    assert_eq!(r["velocities"][0][0], 1.0, "the last good state: {r}");
    assert!(r["solver"]["line_search_cuts"].is_u64(), "{r}");

    // A stable h runs to its end, exit 0.
    let ok = simulate_decay_explicit("0.05");
    assert!(ok.status.success(), "{}", stderr(&ok));
    assert_eq!(String::from_utf8(ok.stdout).unwrap().lines().count(), 51);
}

/// `--no-timing`: the same states as a timed run, bit for bit (the JSON numbers print every
/// f64 exactly), and every step's assemble_ms, solve_ms and setup_ms 0; timed, some are not.
#[test]
fn a_run_without_the_steps_stopwatch_writes_the_same_states_and_no_times() {
    let run = |timing: bool| {
        let mut c = Command::new(server_bin());
        c.args(["simulate", "--scene"])
            .arg(scene("particle-on-line.toml"))
            .args(["--integrator", "rodas4", "--steps", "20"]);
        if !timing {
            c.arg("--no-timing");
        }
        let out = c.output().expect("running keel-server simulate");
        assert!(out.status.success(), "{}", stderr(&out));
        String::from_utf8(out.stdout)
            .unwrap()
            .lines()
            .map(|l| serde_json::from_str::<serde_json::Value>(l).expect("a JSON line"))
            .collect::<Vec<_>>()
    };
    let (timed, untimed) = (run(true), run(false));
    assert_eq!(timed.len(), 21);
    assert_eq!(untimed.len(), 21);
    let times = |r: &serde_json::Value| -> Vec<f64> {
        ["assemble_ms", "solve_ms", "setup_ms"]
            .iter()
            .map(|k| r["solver"][k].as_f64().expect("a time"))
            .collect()
    };
    for (k, (a, b)) in timed.iter().zip(&untimed).enumerate() {
        for key in ["positions", "velocities", "energy", "error_estimate"] {
            assert_eq!(a[key], b[key], "record {k}, {key}");
        }
        assert!(times(b).iter().all(|&t| t == 0.0), "record {k}: {b}");
    }
    assert!(
        timed[1..].iter().any(|r| times(r).iter().any(|&t| t > 0.0)),
        "no time in the timed run"
    );
}

/// Numbers given to `simulate`'s options are judged by name: a negative one by the scene's
/// own check (it once got clap's "unexpected argument '-1' found"), NaN and inf by the flag
/// (they once read "invalid type: string \"NaN\""). Exit status 1, no panic.
#[test]
fn simulates_bad_numbers_are_errors_naming_the_option_or_field() {
    for (args, want) in [
        (&["--dt", "-1"][..], "integrator.dt: the step h must be > 0"),
        (&["--rtol", "-1"][..], "integrator.rtol:"),
        (&["--dt", "nan"][..], "--dt must be a finite number"),
        (&["--atol", "inf"][..], "--atol must be a finite number"),
        (
            &["--set", "integrator.dt=1e400"][..],
            "integrator.dt: must be a finite number",
        ),
    ] {
        let out = Command::new(server_bin())
            .args(["simulate", "--scene"])
            .arg(scene("oscillator.toml"))
            .args(args)
            .args(["--steps", "2"])
            .output()
            .expect("running keel-server simulate");
        let err = stderr(&out);
        assert_eq!(out.status.code(), Some(1), "{args:?}: {err}");
        assert!(err.contains(want), "{args:?}: {err}");
        assert!(!err.contains("panicked"), "{args:?}: {err}");
    }
}

/// A run ended by a signal keeps what it wrote but its last second, and its initial state
/// always: with sparse output (`--every` 1e8) everything sat in the buffer, and a signal left
/// an empty file. Also a run to a tiny duration takes its step (1e-17 s took none).
#[test]
fn a_simulate_run_ended_by_a_signal_keeps_its_initial_state_and_tiny_durations_step() {
    let out = std::env::temp_dir().join(format!("keel-sim-signal-{}.jsonl", std::process::id()));
    let child = Command::new(server_bin())
        .args(["simulate", "--scene"])
        .arg(scene("oscillator.toml"))
        .args([
            "--duration",
            "1e9",
            "--dt",
            "1",
            "--every",
            "100000000",
            "--out",
        ])
        .arg(&out)
        .spawn()
        .expect("simulate starts");
    // Killed however the test ends: a run of 1e9 steps left behind would outlive it.
    struct KillOnDrop(std::process::Child);
    impl Drop for KillOnDrop {
        fn drop(&mut self) {
            let _ = self.0.kill();
            let _ = self.0.wait();
        }
    }
    let mut child = KillOnDrop(child);
    let start = std::time::Instant::now();
    while std::fs::metadata(&out).map_or(0, |m| m.len()) == 0 {
        assert!(start.elapsed() < TIMEOUT, "no initial state written");
        std::thread::sleep(std::time::Duration::from_millis(20));
    }
    let killed = Command::new("kill")
        // SIGTERM: CI may run the tests with SIGINT ignored (a background job's).
        .args(["-TERM", &child.0.id().to_string()])
        .status()
        .expect("kill");
    assert!(killed.success());
    let _ = child.0.wait();
    let text = std::fs::read_to_string(&out).expect("the output");
    let first: serde_json::Value =
        serde_json::from_str(text.lines().next().expect("a line")).expect("a whole JSON line");
    assert_eq!(first["step"], 0, "{first}");
    let _ = std::fs::remove_file(&out);
    for extra in [&[][..], &["--adaptive"][..]] {
        let o = Command::new(server_bin())
            .args(["simulate", "--scene"])
            .arg(scene("oscillator.toml"))
            .args(["--duration", "1e-12"])
            .args(extra)
            .output()
            .expect("simulate");
        assert!(o.status.success(), "{extra:?}: {}", stderr(&o));
        let text = String::from_utf8_lossy(&o.stdout);
        let last: serde_json::Value =
            serde_json::from_str(text.lines().last().expect("a line")).expect("JSON");
        assert!(last["step"].as_u64() >= Some(1), "{extra:?}: {last}");
        assert!(last["t"].as_f64() >= Some(1e-12), "{extra:?}: {last}");
    }
}
