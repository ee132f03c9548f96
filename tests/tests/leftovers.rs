//! Tests leave nothing behind: however a test ends (passing, failing with its server and
//! clients up, its server SIGKILLed, a bigger scene loaded so the state publisher regrew, an
//! overloaded server stopped by SIGTERM, a Python client), no file of its namespaces stays in
//! /dev/shm or iceoryx2's folders once its servers are gone ([`keel_tests::NamespaceGuard`]).
//! Checked over every namespace this test process made (it runs this one test, so no other
//! test of the process is running meanwhile), never over other processes' namespaces, which
//! may be in use by tests running in parallel.

use std::panic::{catch_unwind, AssertUnwindSafe};
use std::path::{Path, PathBuf};
use std::process::{Command, Stdio};
use std::time::Duration;

use keel_tests::*;

const WAIT: Duration = TIMEOUT;

/// Every resource of a `keel.t-*` namespace made by this process (`namespace()` puts the pid
/// in each name).
fn own_leftovers() -> Vec<String> {
    let own = format!("-{}-", std::process::id());
    let mut out = Vec::new();
    let mut scan = |dir: &Path| {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with("keel.t-") && name.contains(&own) {
                out.push(e.path().display().to_string());
            }
            if e.path().is_dir() {
                if let Ok(sub) = std::fs::read_dir(e.path()) {
                    for s in sub.flatten() {
                        let n = s.file_name().to_string_lossy().into_owned();
                        if n.starts_with("keel.t-") && n.contains(&own) {
                            out.push(s.path().display().to_string());
                        }
                    }
                }
            }
        }
    };
    scan(Path::new("/dev/shm"));
    scan(&iceoryx2_dir());
    scan(&iceoryx2_dir().join("nodes"));
    scan(&iceoryx2_dir().join("services"));
    out
}

fn python() -> Option<PathBuf> {
    match std::env::var_os("KEEL_PYTHON") {
        Some(p) if Path::new(&p).exists() => Some(PathBuf::from(p)),
        _ => {
            assert!(
                std::env::var("CI").ok().as_deref() != Some("true"),
                "in CI KEEL_PYTHON must be set (.ci/run makes the venv)"
            );
            eprintln!("SKIPPED the Python case: KEEL_PYTHON is not set");
            None
        }
    }
}

#[test]
fn however_a_test_ends_no_file_of_its_namespaces_remains() {
    let chain = scene("spring-chain.toml");
    let chain = chain.to_str().expect("a UTF-8 path");
    let mut made = Vec::new();

    // A passing run: a client, a drag, a keel process.
    {
        let ns = namespace("lo-clean");
        made.push(ns.clone());
        let s = Server::start_in(&ns, &["--scene", chain]);
        let mut c = s.client();
        let d = c.drag_force(1, [0.0, 1.0, 0.0]).expect("a drag");
        c.wait_stats_where(WAIT, |st| st.active_drags == 1)
            .expect("taken");
        c.release(d).expect("released");
        assert!(s.keel(&["status"]).status.success());
    }

    // A failing test: it panics with its server and a client up.
    {
        let ns = namespace("lo-panic");
        made.push(ns.clone());
        let r = catch_unwind(AssertUnwindSafe(|| {
            let s = Server::start_in(&ns, &["--scene", chain]);
            let mut c = s.client();
            c.wait_state(WAIT).expect("a state");
            panic!("a test failing on purpose, its server and client up");
        }));
        assert!(r.is_err());
        assert_eq!(leftovers(&ns), Vec::<String>::new(), "after a failed test");
    }

    // A crashed server: SIGKILL leaves its files, the guard removes them.
    {
        let ns = namespace("lo-crash");
        made.push(ns.clone());
        let mut s = Server::start_in(&ns, &["--scene", chain]);
        s.signal("KILL");
        s.wait_exit();
        assert!(!leftovers(&ns).is_empty(), "a SIGKILL leaves files behind");
    }

    // A bigger scene loaded: the state publisher regrows its shared memory.
    {
        let ns = namespace("lo-regrow");
        made.push(ns.clone());
        let small = scene_file(&ns, &free_particles(1));
        let s = Server::start_in(&ns, &["--scene", small.to_str().expect("UTF-8")]);
        let mut c = s.client();
        let loaded = c
            .load_path(scene("cloth.toml").to_str().expect("UTF-8"))
            .expect("the cloth loads");
        let st = c
            .wait_state_where(WAIT, |st| st.header.generation == loaded.generation)
            .expect("the cloth's state");
        assert_eq!(st.particles.len(), 32 * 32);
        let _ = std::fs::remove_file(small);
    }

    // An overloaded server (every tick overruns, so the loop never waits in the WaitSet, where
    // SIGTERM used to be noticed) still stops cleanly on SIGTERM, leaving nothing by itself.
    {
        let ns = namespace("lo-overload");
        made.push(ns.clone());
        let s = Server::start_in(
            &ns,
            &[
                "--scene",
                scene("cloth.toml").to_str().expect("UTF-8"),
                "--rate",
                "10000",
            ],
        );
        let mut s = s;
        let mut c = s.client();
        let a = c.wait_stats(WAIT).expect("stats");
        c.wait_stats_where(WAIT, |st| st.overruns >= a.overruns + 20)
            .expect("overruns");
        drop(c);
        s.signal("TERM");
        assert!(s.wait_exit().success(), "a clean stop, overloaded");
        // The server's own cleanup, before the guard's: nothing left.
        assert_eq!(leftovers(&ns), Vec::<String>::new(), "after a clean stop");
    }

    // A server refusing its options at start (after its scene was read): nothing left. The
    // checks after the ports were made left a file of the namespace in /dev/shm.
    for (tag, args) in [
        ("lo-every", &["--record-every", "0"][..]),
        ("lo-rec", &["--record", "/nonexistent-keel-dir/x.mcap"][..]),
    ] {
        let ns = namespace(tag);
        let out = Command::new(server_bin())
            .args(["run", "--namespace", &ns, "--scene", chain])
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("keel-server");
        assert_eq!(out.status.code(), Some(1), "{args:?}: {}", stderr(&out));
        assert_eq!(leftovers(&ns), Vec::<String>::new(), "{args:?}");
    }

    // A Python client of the keel package.
    if let Some(py) = python() {
        let ns = namespace("lo-python");
        made.push(ns.clone());
        let s = Server::start_in(&ns, &["--scene", chain]);
        let code = format!(
            "import keel\nwith keel.Client('{ns}', 20.0) as c:\n    c.wait_state(5.0)\n    \
             d = c.drag_force(1, (0.0, 1.0, 0.0))\n    c.sleep(0.3)\n    d.release()\nprint('ok')"
        );
        let out = Command::new(py)
            .current_dir(workspace_dir().join("client/python"))
            .args(["-c", &code])
            .stdin(Stdio::null())
            .output()
            .expect("python");
        assert!(out.status.success(), "{}", stderr(&out));
        drop(s);
        // keel_subscribe with no server: exit 2, and nothing of the namespace left (its node
        // was held by the exception's traceback, past the node counter's removal).
        let ns = namespace("lo-subscribe");
        made.push(ns.clone());
        let out = Command::new(python().expect("python"))
            .current_dir(workspace_dir().join("client/python"))
            .args([
                "keel_subscribe.py",
                "--namespace",
                &ns,
                "--count",
                "1",
                "--timeout",
                "1",
            ])
            .stdin(Stdio::null())
            .output()
            .expect("python");
        assert_eq!(out.status.code(), Some(2), "{}", stderr(&out));
        assert!(stderr(&out).contains("no keel server"), "{}", stderr(&out));
        assert_eq!(leftovers(&ns), Vec::<String>::new(), "after keel_subscribe");
    }

    for ns in &made {
        assert_eq!(leftovers(ns), Vec::<String>::new(), "namespace {ns}");
    }
    assert_eq!(
        own_leftovers(),
        Vec::<String>::new(),
        "every namespace of this process"
    );
}
