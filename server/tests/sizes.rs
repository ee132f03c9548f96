//! Sizes and memory through the real `keel-server simulate`: a size that overflows, a scene file
//! over the limit and a scene too big for the machine each exit 1 with a message naming it,
//! never an abort or a backtrace. (The caps and the estimate themselves: sim/tests/sizes.rs.)

use std::path::PathBuf;
use std::process::{Command, Output};

use keel_sim::sizes::{MAX_SCENE_FILE_BYTES, MEMORY_LIMIT_VAR};
use keel_sim::Scene;

fn run(args: &[&str], env: &[(&str, &str)]) -> Output {
    let mut cmd = Command::new(env!("CARGO_BIN_EXE_keel-server"));
    cmd.args(args).env("RUST_BACKTRACE", "1");
    for (k, v) in env {
        cmd.env(k, v);
    }
    cmd.output().expect("run keel-server")
}

/// A clean failure: a non-zero exit code (not a signal), the words in stderr, no panic.
fn clean_failure(out: &Output, words: &[&str]) -> String {
    let stderr = String::from_utf8_lossy(&out.stderr).to_string();
    assert!(
        out.status.code().is_some_and(|c| c != 0),
        "expected a non-zero exit, got {:?}; stderr:\n{stderr}",
        out.status
    );
    for w in words {
        assert!(stderr.contains(w), "stderr should mention `{w}`:\n{stderr}");
    }
    for bad in [
        "panicked",
        "backtrace",
        "stack backtrace",
        "memory allocation of",
    ] {
        assert!(!stderr.contains(bad), "stderr has `{bad}`:\n{stderr}");
    }
    stderr
}

fn temp_dir(name: &str) -> PathBuf {
    let dir = std::env::temp_dir().join(format!("keel-sizes-{name}-{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    dir
}

#[test]
fn an_overflowing_cloth_nx_is_an_error_not_an_abort() {
    // 4611686018427387905 * 4 wraps to 4 in unchecked usize arithmetic.
    let out = run(
        &[
            "simulate",
            "--set",
            "cloth.nx=4611686018427387905",
            "--set",
            "cloth.ny=4",
            "--steps",
            "1",
        ],
        &[],
    );
    let stderr = clean_failure(&out, &["cloth.nx", "4611686018427387905", "cap"]);
    assert!(out.stdout.is_empty(), "no state written: {stderr}");
}

#[test]
fn a_scene_file_over_64_mib_is_refused_before_reading() {
    let dir = temp_dir("big");
    let path = dir.join("huge.toml");
    // Sparse: no disk or memory is used for the zeros.
    let f = std::fs::File::create(&path).unwrap();
    f.set_len(MAX_SCENE_FILE_BYTES + 1).unwrap();
    drop(f);
    let e = Scene::from_file(&path).unwrap_err();
    let text = e.to_string();
    assert!(text.contains("huge.toml"), "{text}");
    assert!(text.contains("64.0 MiB (67108864 bytes)"), "{text}");
    assert!(text.contains("67108865 bytes"), "{text}");

    // The same through the binary (headless load_scene), with a 1 GiB sparse file.
    let f = std::fs::OpenOptions::new().write(true).open(&path).unwrap();
    f.set_len(1 << 30).unwrap();
    drop(f);
    let out = run(
        &[
            "simulate",
            "--scene",
            path.to_str().unwrap(),
            "--steps",
            "1",
        ],
        &[],
    );
    clean_failure(&out, &["huge.toml", "over the limit", "64.0 MiB"]);
    std::fs::remove_dir_all(&dir).unwrap();
}

#[test]
fn a_100000_by_32_multigrid_cloth_is_a_memory_error_not_an_abort() {
    // The budget is set to 1 GiB so the test neither depends on the machine nor builds a
    // multi-GB scene: the estimate refuses it before anything big is allocated.
    let out = run(
        &[
            "simulate",
            "--set",
            "cloth.nx=100000",
            "--set",
            "cloth.ny=32",
            "--set",
            "solver.preconditioner=multigrid",
            "--steps",
            "1",
        ],
        &[(MEMORY_LIMIT_VAR, "1073741824")],
    );
    clean_failure(
        &out,
        &["out of memory", "3200000 particles", "1.0 GiB", "estimated"],
    );
}

#[test]
fn a_scene_that_fits_the_budget_builds() {
    let out = run(
        &["simulate", "--set", "cloth.nx=10", "--steps", "1"],
        &[(MEMORY_LIMIT_VAR, "1073741824")],
    );
    assert!(
        out.status.success(),
        "{}",
        String::from_utf8_lossy(&out.stderr)
    );
}

#[test]
fn a_memory_limit_that_is_not_a_number_is_an_error_not_ignored() {
    // It was ignored, and the machine's MemAvailable used instead: a limit set for a scene
    // silently did not apply (found from outside).
    for bad in ["abc", "1.5e9", "-1", ""] {
        let out = run(
            &["simulate", "--set", "cloth.nx=10", "--steps", "1"],
            &[(MEMORY_LIMIT_VAR, bad)],
        );
        clean_failure(&out, &["KEEL_MEMORY_LIMIT", "whole number of bytes"]);
    }
}
