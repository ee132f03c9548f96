//! `keel-server run --realtime` and `--cpu N` with the real binary: the tick thread (and only
//! it) gets SCHED_FIFO and the CPU where the system permits, or the server says what it
//! refused and runs on; a load is still built (the loader keeps normal scheduling) and
//! answered; a CPU the process cannot use is an error before anything starts.

use std::process::{Command, Stdio};
use std::time::Duration;

use keel_tests::{scene, server_bin, Server};

const WAIT: Duration = keel_tests::TIMEOUT;

/// (name, scheduling policy, allowed CPUs) of each thread of `pid`, from /proc.
fn threads(pid: u32) -> Vec<(String, u32, String)> {
    let mut out = Vec::new();
    for e in std::fs::read_dir(format!("/proc/{pid}/task")).unwrap() {
        let dir = e.unwrap().path();
        let comm = std::fs::read_to_string(dir.join("comm")).unwrap_or_default();
        let stat = std::fs::read_to_string(dir.join("stat")).unwrap_or_default();
        // Fields after "pid (comm) ": the policy is field 41, the 39th after the comm.
        let Some((_, rest)) = stat.rsplit_once(')') else {
            continue;
        };
        let policy = rest
            .split_whitespace()
            .nth(38)
            .and_then(|p| p.parse().ok())
            .unwrap_or(u32::MAX);
        let status = std::fs::read_to_string(dir.join("status")).unwrap_or_default();
        let cpus = status
            .lines()
            .find_map(|l| l.strip_prefix("Cpus_allowed_list:"))
            .unwrap_or("")
            .trim()
            .to_string();
        out.push((comm.trim().to_string(), policy, cpus));
    }
    out
}

#[test]
fn a_cpu_the_process_cannot_use_is_an_error_naming_the_ones_it_can() {
    let ns = keel_tests::namespace("badcpu");
    let out = Command::new(server_bin())
        .args(["run", "--namespace", &ns, "--cpu", "100000"])
        .stdin(Stdio::null())
        .output()
        .unwrap();
    let err = keel_tests::stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{err}");
    assert!(
        err.starts_with("keel-server: --cpu 100000: not one of the CPUs this process may run on ("),
        "{err}"
    );
    assert!(keel_tests::leftovers(&ns).is_empty(), "nothing was created");
    let out = Command::new(server_bin())
        .args(["run", "--namespace", &ns, "--realtime-priority", "0"])
        .output()
        .unwrap();
    assert!(
        keel_tests::stderr(&out).contains("--realtime-priority must be between 1 and 99"),
        "{out:?}"
    );
    // A lease of 0 ms (every drag would end before its first refresh) is refused too.
    let out = Command::new(server_bin())
        .args(["run", "--namespace", &ns, "--lease-ms", "0"])
        .output()
        .unwrap();
    assert_eq!(out.status.code(), Some(1), "{out:?}");
    assert!(
        keel_tests::stderr(&out).contains("--lease-ms must be >= 1"),
        "{out:?}"
    );
    assert!(keel_tests::leftovers(&ns).is_empty(), "nothing was created");
}

#[test]
fn realtime_gives_the_tick_thread_sched_fifo_and_its_cpu_or_says_what_was_refused() {
    let (server, log) = Server::start_logged(
        "realtime",
        &[
            "--scene",
            scene("spring-chain.toml").to_str().unwrap(),
            "--rate",
            "200",
            "--realtime",
            "--cpu",
            "0",
        ],
    );
    let mut c = server.client();
    let t = c.wait_stats(WAIT).unwrap().tick;
    c.wait_stats_where(WAIT, |s| s.tick >= t + 20).unwrap();
    let text = std::fs::read_to_string(&log).unwrap();
    assert!(
        text.contains("keel-server: the tick thread is pinned to CPU 0"),
        "{text}"
    );
    let pid = server.pid();
    let all = threads(pid);
    let main = all
        .iter()
        .find(|t| t.0 == "keel-server")
        .expect("the tick thread");
    assert_eq!(main.2, "0", "pinned: {all:?}");
    const SCHED_OTHER: u32 = 0;
    const SCHED_FIFO: u32 = 1;
    if text.contains("--realtime: the tick thread runs at SCHED_FIFO priority 20") {
        assert_eq!(main.1, SCHED_FIFO, "{all:?}");
    } else {
        // Refused: said so, with what would permit it, and the run goes on.
        assert!(
            text.contains("--realtime: the system refused SCHED_FIFO priority 20 (")
                && text.contains("CAP_SYS_NICE"),
            "{text}"
        );
        assert_eq!(main.1, SCHED_OTHER, "{all:?}");
    }
    assert!(
        text.contains("--realtime: memory locked")
            || text.contains("--realtime: the system refused to lock the memory ("),
        "{text}"
    );
    // Every other thread keeps normal scheduling on every CPU the process has.
    let loader = all
        .iter()
        .find(|t| t.0 == "keel-loader")
        .expect("the loader");
    assert_eq!(loader.1, SCHED_OTHER, "{all:?}");
    for t in all.iter().filter(|t| t.0 != "keel-server") {
        assert_eq!(t.1, SCHED_OTHER, "{t:?} of {all:?}");
    }

    // A load is built and answered while the tick thread runs at its priority.
    let loaded = c.load_path(scene("cloth.toml").to_str().unwrap()).unwrap();
    assert_eq!(loaded.particle_count, 1024);
    let _ = std::fs::remove_file(&log);
}
