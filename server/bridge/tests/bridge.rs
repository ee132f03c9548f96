//! Keel across two "hosts" (two iceoryx2 domains on this machine) through two real
//! keel-bridge processes over real Zenoh on 127.0.0.1: the real server on host A, the real
//! `keel` CLI on host B. The server's own view (an in-process client on host A) checks what
//! host B did. Assertions count ticks and steps, never wall time, but for one lower bound: a
//! client is not told its server is gone before the link grace (slowness only makes it later).

mod common;

use std::process::Stdio;
use std::time::{Duration, Instant};

use common::*;
use keel_tests::{free_particles, namespace, scene, scene_file, stderr, Server};

/// The shipped particle-on-line with its own force off: only the drags move the particle.
fn particle_on_line(tag: &str) -> Server {
    Server::with_scene(
        tag,
        &scene("particle-on-line.toml"),
        &["--set", "effects.constant_forces.0.force=[0.0, 0.0, 0.0]"],
    )
}

#[test]
fn host_b_sees_nothing_of_host_a_without_the_bridges() {
    let server = Server::with_scene("iso", &scene("spring-chain.toml"), &[]);
    let b = domain("iso");
    // Same namespace, same machine, the other domain: no server there.
    let o = keel_in(&b, &server.ns, "1s", &["status"]);
    assert!(!o.status.success(), "host B reached host A directly");
    assert!(
        stderr(&o).contains("no keel server"),
        "unexpected error: {}",
        stderr(&o)
    );
    // Through the bridges it answers, with the server's own counters.
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    let status = wait_remote_status(&b, &server.ns);
    assert_eq!(status["particle_count"], 6, "{status}");
    let local = server.client().ping().expect("local ping");
    assert!(status["tick"].as_u64().unwrap() <= local.tick);
}

/// A client-side bridge that would meet company is refused: beside the live server (in its
/// domain) it fed the link's states back into the server's own services, and a second one
/// on a host gave every local client each state twice (both seen from outside: repeated
/// and old ticks on `keel watch`).
#[test]
fn a_client_bridge_beside_the_server_or_another_client_bridge_is_refused() {
    let server = Server::with_scene("company", &scene("spring-chain.toml"), &[]);
    let b = domain("company");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let args = ["--side", "client", "--connect", &ep, "--insecure"];
    // In the server's own domain.
    let mut beside = Bridge::start(&server.ns, None, &args);
    assert!(!beside.wait_exit().success());
    assert!(
        beside.log().contains("a keel-server runs in namespace"),
        "{}",
        beside.log()
    );
    // A second client bridge in host B's domain.
    let mut second = Bridge::start(&server.ns, Some(&b), &args);
    assert!(!second.wait_exit().success());
    assert!(
        second
            .log()
            .contains("a keel-bridge already runs in namespace"),
        "{}",
        second.log()
    );
    // Host B is served as before.
    let status = wait_remote_status(&b, &server.ns);
    assert_eq!(status["particle_count"], 6, "{status}");
}

#[test]
fn a_remote_drag_pulls_the_particle_on_line_along_x_and_it_stays_near_the_axis() {
    let server = particle_on_line("rline");
    let b = domain("rline");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let mut c = server.client();
    let mut drag = spawn_keel_in(
        &b,
        &server.ns,
        &[
            "drag",
            "--particle",
            "0",
            "--force",
            "60,30,0",
            "--for",
            "3s",
        ],
        Stdio::null(),
    );
    let s = c
        .wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the remote drag reaches the server");
    assert_eq!(s.rejected_drags, 0, "taken, not refused: {s:?}");
    let a = c
        .wait_state_where(WAIT, |st| st.header.tick > s.tick)
        .unwrap();
    let later = c
        .wait_state_where(WAIT, |st| st.header.steps >= a.header.steps + 10)
        .unwrap();
    let (p, q) = (a.particles[0], later.particles[0]);
    assert!(
        q.velocity[0] > p.velocity[0] + 5.0,
        "accelerated: {p:?} -> {q:?}"
    );
    assert!(q.position[0] > p.position[0], "pulled along x: {q:?}");
    assert!(q.position[1].abs() < 1e-6, "stays near the axis: {q:?}");
    assert!(q.position[2].abs() < 1e-12, "stays in its plane: {q:?}");
    assert!(drag.wait().unwrap().success(), "keel drag ends cleanly");
    let end = c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    assert_eq!(
        end.expired_drags, 0,
        "released by its client, not by the lease"
    );
}

#[test]
fn remote_pause_step_5_resume_advances_exactly_5_ticks() {
    let server = Server::with_scene("rstep", &scene("spring-chain.toml"), &[]);
    let b = domain("rstep");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let mut c = server.client();
    let o = keel_in(&b, &server.ns, "20s", &["pause"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let paused: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(paused["paused"], true, "{paused}");
    let steps = paused["step"].as_u64().unwrap();
    let o = keel_in(&b, &server.ns, "20s", &["step", "5"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stepped: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stepped["step"].as_u64().unwrap(), steps + 5, "{stepped}");
    // Twenty ticks later, still exactly 5 more, as the server sees it.
    let t = c.wait_stats(WAIT).unwrap().tick;
    let st = c.wait_stats_where(WAIT, |s| s.tick >= t + 20).unwrap();
    assert_eq!(st.steps, steps + 5, "{st:?}");
    assert_eq!(st.paused, 1);
    let o = keel_in(&b, &server.ns, "20s", &["resume"]);
    assert!(o.status.success(), "{}", stderr(&o));
    c.wait_stats_where(WAIT, |s| s.steps > steps + 5 + 5)
        .expect("running again");
    // A refused request comes back refused, with the server's message.
    let o = keel_in(&b, &server.ns, "20s", &["step", "1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("paused"), "{}", stderr(&o));
}

/// A remote client that stops waiting for its `step` (killed here, as a Ctrl-C ends it) has
/// its query cancelled at the server's bridge, which drops the pending answer: the server
/// cuts the step short as it does for a local client that leaves.
#[test]
fn a_remote_step_whose_client_is_killed_stops_at_the_server() {
    let server = Server::with_scene(
        "rstepkill",
        &scene("spring-chain.toml"),
        &["--paused", "--rate", "20"],
    );
    let b = domain("rstepkill");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let mut c = server.client();
    let s0 = c.wait_stats(WAIT).unwrap();
    let mut step = spawn_keel_in(&b, &server.ns, &["step", "1000000"], Stdio::null());
    c.wait_stats_where(WAIT, |s| s.steps >= s0.steps + 3)
        .expect("the remote step runs");
    step.kill().unwrap();
    step.wait().unwrap();
    let a = keel_tests::steps_stop(&mut c, s0.tick).unwrap_or_else(|steps| {
        panic!("the server still steps for a remote client that left: step {steps}")
    });
    // The link still carries requests.
    let o = keel_in(&b, &server.ns, "20s", &["step", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let stepped: serde_json::Value = serde_json::from_slice(&o.stdout).unwrap();
    assert_eq!(stepped["step"].as_u64().unwrap(), a.steps + 3, "{stepped}");
}

/// A long remote `step` from one host leaves the other hosts their requests: host C pings
/// and resumes (cutting B's step short) while B's step runs. With one control thread at the
/// server's bridge, C was told there was no server until B's step ended (found from
/// outside). And a client bridge stopped (SIGINT) while its host's step runs cancels it and
/// exits at once: it waited out the bridges' 130 s, the server stepping on.
#[test]
fn a_long_remote_step_leaves_other_hosts_their_requests_and_a_stopped_bridge_cancels_it() {
    let server = Server::with_scene(
        "rsteptwo",
        &scene("spring-chain.toml"),
        &["--paused", "--rate", "20"],
    );
    let (b, c_dom) = (domain("rsteptwo-b"), domain("rsteptwo-c"));
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let client_side = ["--side", "client", "--connect", ep.as_str(), "--insecure"];
    let _a = Bridge::start(
        &server.ns,
        None,
        &["--side", "server", "--listen", &ep, "--insecure"],
    );
    let mut bb = Bridge::start(&server.ns, Some(&b), &client_side);
    let _cc = Bridge::start(&server.ns, Some(&c_dom), &client_side);
    wait_remote_status(&b, &server.ns);
    wait_remote_status(&c_dom, &server.ns);
    let mut c = server.client();
    let s0 = c.wait_stats(WAIT).unwrap();
    let step = std::process::Command::new(keel_tests::keel_bin())
        .env(keel_proto::services::DOMAIN_ENV, &b)
        .args([
            "--namespace",
            &server.ns,
            "--timeout",
            "20s",
            "step",
            "1000000",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::null())
        .stderr(Stdio::piped())
        .spawn()
        .unwrap();
    c.wait_stats_where(WAIT, |s| s.steps >= s0.steps + 3)
        .expect("B's remote step runs");
    let o = keel_in(&c_dom, &server.ns, "20s", &["status"]);
    assert!(
        o.status.success(),
        "C's status during B's step: {}",
        stderr(&o)
    );
    let o = keel_in(&c_dom, &server.ns, "20s", &["resume"]);
    assert!(
        o.status.success(),
        "C's resume during B's step: {}",
        stderr(&o)
    );
    let o = step.wait_with_output().unwrap();
    assert!(!o.status.success(), "B's step was cut short");
    assert!(
        stderr(&o).contains("interrupted by a resume"),
        "{}",
        stderr(&o)
    );

    // B's bridge stopped while B's step runs: the step is cancelled, the bridge ends.
    let o = keel_in(&b, &server.ns, "20s", &["pause"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let s1 = c.wait_stats(WAIT).unwrap();
    let mut step = spawn_keel_in(&b, &server.ns, &["step", "1000000"], Stdio::null());
    c.wait_stats_where(WAIT, |s| s.steps >= s1.steps + 3)
        .expect("B's second remote step runs");
    keel_tests::signal(bb.pid(), "INT");
    let st = bb.wait_exit();
    assert!(st.success(), "B's bridge: {st:?}\n{}", bb.log());
    keel_tests::steps_stop(&mut c, s1.tick).unwrap_or_else(|steps| {
        panic!("the server still steps for a stopped bridge's client: step {steps}")
    });
    let _ = step.kill();
    let _ = step.wait();
}

#[test]
fn a_remote_watch_sees_the_cloth_at_the_servers_rate_and_a_late_joiner_gets_it_at_once() {
    // At 20 Hz, not the default 60: a state every 50 ms leaves the bridges and the watcher
    // time to keep up on a loaded machine (at 60 Hz one run of the bridge tests beside
    // callgrind and a release build saw more than 5 of 120 states missed). What is checked
    // is that the link forwards every state, not how fast the machine is.
    let server = Server::with_scene("rwatch", &scene("cloth.toml"), &["--rate", "20"]);
    let particles = server.client().ping().unwrap().particle_count;
    let b = domain("rwatch");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let o = keel_in(&b, &server.ns, "20s", &["watch", "--count", "60"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = json_lines(&o);
    assert_eq!(lines.len(), 60);
    let ticks: Vec<u64> = lines.iter().map(|l| l["tick"].as_u64().unwrap()).collect();
    assert!(ticks.windows(2).all(|w| w[1] > w[0]), "in order: {ticks:?}");
    let span = ticks[59] - ticks[0];
    // Every tick's state, or nearly: a state per tick is the server's rate.
    assert!(span <= 62, "60 states over {span} ticks: {ticks:?}");
    for l in &lines {
        assert_eq!(l["positions"].as_array().unwrap().len() as u64, particles);
    }
    let o = keel_in(
        &b,
        &server.ns,
        "20s",
        &["watch", "--stats", "--count", "30"],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let stats = json_lines(&o);
    let st: Vec<u64> = stats.iter().map(|l| l["tick"].as_u64().unwrap()).collect();
    assert!(st[29] - st[0] <= 32, "a stats sample per tick: {st:?}");

    // Paused, nothing new is published: a watcher that joins host B now still gets the
    // server's latest state, and a bridge that joins now gets it too.
    let paused = server.client().pause().unwrap();
    let b2 = domain("rwatch2");
    let (_a2, _bb2) = insecure_pair(&server.ns, &b2);
    wait_remote_status(&b2, &server.ns);
    for d in [&b, &b2] {
        let o = keel_in(d, &server.ns, "20s", &["watch", "--count", "1"]);
        assert!(o.status.success(), "{}", stderr(&o));
        let l = &json_lines(&o)[0];
        assert_eq!(l["step"].as_u64().unwrap(), paused.steps, "{}", l["step"]);
        assert_eq!(l["paused"], true);
    }
}

#[test]
fn sigkill_of_the_remote_drag_client_then_of_its_bridge_releases_the_force() {
    let server = Server::with_scene(
        "rkill",
        &scene_file(&namespace("rkill-scene"), &free_particles(1)),
        &[],
    );
    let b = domain("rkill");
    let (_a, mut bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let mut c = server.client();
    let lease_ticks = 30; // 500 ms at 60 Hz

    // The client dies: its bridge sees its node dead and ends the drag.
    let mut dragger = spawn_keel_in(
        &b,
        &server.ns,
        &["drag", "--particle", "0", "--force", "20,0,0"],
        Stdio::null(),
    );
    c.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the remote drag starts");
    dragger.kill().unwrap();
    dragger.wait().unwrap();
    let killed = c.wait_stats(WAIT).unwrap();
    let gone = c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    eprintln!(
        "remote client SIGKILL: its drag ended {} ticks later",
        gone.tick - killed.tick
    );
    assert!(
        gone.tick - killed.tick <= lease_ticks + 15,
        "the drag lasted {} ticks after the kill",
        gone.tick - killed.tick
    );
    let s1 = c
        .wait_state_where(WAIT, |s| s.header.tick > gone.tick)
        .unwrap();
    let s2 = c
        .wait_state_where(WAIT, |s| s.header.steps >= s1.header.steps + 5)
        .unwrap();
    assert_eq!(
        s1.particles[0].velocity, s2.particles[0].velocity,
        "no force"
    );

    // The bridge dies under a live client: the server's lease ends the drag.
    let mut dragger = spawn_keel_in(
        &b,
        &server.ns,
        &["drag", "--particle", "0", "--force", "20,0,0"],
        Stdio::null(),
    );
    c.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the second remote drag starts");
    bb.kill();
    let killed = c.wait_stats(WAIT).unwrap();
    let gone = c.wait_stats_where(WAIT, |s| s.active_drags == 0).unwrap();
    eprintln!(
        "client bridge SIGKILL: the drag ended {} ticks later",
        gone.tick - killed.tick
    );
    assert!(
        gone.tick - killed.tick <= lease_ticks + 15,
        "the drag lasted {} ticks after the bridge's kill",
        gone.tick - killed.tick
    );
    assert_eq!(gone.expired_drags, killed.expired_drags + 1, "by the lease");
    let _ = dragger.kill();
    let _ = dragger.wait();
}

#[test]
fn a_server_restarted_on_host_a_is_found_again_by_host_b() {
    let ns = namespace("rrestart");
    let b = domain("rrestart");
    let (_a, _bb) = insecure_pair(&ns, &b);
    let mut first = Server::start_in(
        &ns,
        &["--scene", scene("spring-chain.toml").to_str().unwrap()],
    );
    let s = wait_remote_status(&b, &ns);
    assert_eq!(s["particle_count"], 6);
    first.signal("KILL");
    first.wait_exit();
    drop(first);
    // A remote client now finds nobody answering.
    let o = keel_in(&b, &ns, "1s", &["status"]);
    assert!(!o.status.success(), "answered with no server");
    let _second = Server::start_in(&ns, &["--scene", scene("cloth.toml").to_str().unwrap()]);
    let s = wait_remote_status(&b, &ns);
    assert!(
        s["particle_count"].as_u64().unwrap() > 6,
        "the new server's scene: {s}"
    );
    let o = keel_in(&b, &ns, "20s", &["watch", "--count", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let l = json_lines(&o);
    assert!(l[0]["positions"].as_array().unwrap().len() > 6);
}

#[test]
fn a_non_tls_endpoint_is_refused_without_insecure() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let mut a = Bridge::start("t-insecure", None, &["--side", "server", "--listen", &ep]);
    let st = a.wait_exit();
    assert!(!st.success());
    let log = a.log();
    assert!(log.contains("--insecure") && log.contains(&ep), "{log}");
    // A tls endpoint without its certificates: named.
    let ep = format!("tls/127.0.0.1:{}", free_port());
    let mut a = Bridge::start("t-insecure", None, &["--side", "server", "--listen", &ep]);
    assert!(!a.wait_exit().success());
    assert!(a.log().contains("--tls-cert"), "{}", a.log());
    // A malformed endpoint is named by its flag (Zenoh's own refusal was a debug dump).
    for bad in ["garbage", "tcp/127.0.0.1", "tcp/127.0.0.1:99999"] {
        let mut a = Bridge::start(
            "t-insecure",
            None,
            &["--side", "server", "--listen", bad, "--insecure"],
        );
        assert!(!a.wait_exit().success(), "{bad}");
        let log = a.log();
        assert!(
            log.contains(&format!("--listen `{bad}`: not a Zenoh endpoint"))
                && !log.contains(".rs:"),
            "{bad}: {log}"
        );
    }
    // A well-formed endpoint Zenoh cannot open (no such address): named, without Zenoh's
    // source location.
    let bad = "tcp/999.1.1.1:7447";
    let mut a = Bridge::start(
        "t-insecure",
        None,
        &["--side", "server", "--listen", bad, "--insecure"],
    );
    assert!(!a.wait_exit().success(), "{bad}");
    let log = a.log();
    assert!(
        log.contains(&format!("listen [\"{bad}\"]")) && !log.contains(".rs:"),
        "{bad}: {log}"
    );
}

/// The Python package (client/python) on host B, through the bridges: its `keel.Client`
/// pauses the server and the subscriber script reads the cloth. Needs `KEEL_PYTHON` (a venv
/// with the package, made by .ci/run); skips without it, except in CI.
#[test]
fn the_python_package_works_on_host_b() {
    let python = match std::env::var_os("KEEL_PYTHON") {
        Some(p) if std::path::Path::new(&p).exists() => p,
        _ => {
            assert!(
                std::env::var("CI").ok().as_deref() != Some("true"),
                "KEEL_PYTHON is not set: in CI the Python tests must run"
            );
            eprintln!("SKIPPED: KEEL_PYTHON is not set (a venv with client/python installed)");
            return;
        }
    };
    let server = Server::with_scene("rpy", &scene("cloth.toml"), &[]);
    let particles = server.client().ping().unwrap().particle_count;
    let b = domain("rpy");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../client/python");
    let o = std::process::Command::new(&python)
        .env(keel_proto::services::DOMAIN_ENV, &b)
        .arg(dir.join("keel_subscribe.py"))
        .args(["--namespace", &server.ns, "--count", "5", "--timeout", "20"])
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = json_lines(&o);
    assert_eq!(lines.len(), 5);
    assert_eq!(
        lines[0]["positions"].as_array().unwrap().len() as u64,
        particles
    );
    let code = format!(
        "import keel\nc = keel.Client({:?}, timeout=20)\ns = c.pause()\nprint(int(s.paused))\n",
        server.ns
    );
    let o = std::process::Command::new(&python)
        .env(keel_proto::services::DOMAIN_ENV, &b)
        .args(["-c", &code])
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", stderr(&o));
    assert_eq!(String::from_utf8_lossy(&o.stdout).trim(), "1");
    let st = server.client().wait_stats(WAIT).unwrap();
    assert_eq!(st.paused, 1, "paused from host B's Python");

    // Drag identity across the link: a host-B client naming no node (or another's) is
    // refused by the server for that reason and counted; its own node is taken.
    let code = format!(
        "import keel, time\nfrom keel.wire import DragCommand\n\
         c = keel.Client({:?}, timeout=20)\n\
         other = keel.Client({:?}, timeout=20)\n\
         for node in ([0, 1], [other.node_id >> 64, other.node_id & (2**64 - 1)]):\n\
         \x20   d = DragCommand(handle=1, action=1, kind=1, particle=0)\n\
         \x20   d.vector[0] = 5.0\n\
         \x20   d.client_node[0], d.client_node[1] = node\n\
         \x20   c.send_drag_command(d)\n\
         \x20   time.sleep(0.3)\n",
        server.ns, server.ns
    );
    let before = server.client().wait_stats(WAIT).unwrap();
    let o = std::process::Command::new(&python)
        .env(keel_proto::services::DOMAIN_ENV, &b)
        .args(["-c", &code])
        .output()
        .expect("running python");
    assert!(o.status.success(), "{}", stderr(&o));
    let code11 = keel_proto::refusal::NOT_SENDERS_NODE as usize;
    let after = server
        .client()
        .wait_stats_where(WAIT, |s| s.rejected_drags >= before.rejected_drags + 2)
        .expect("both refused and counted");
    assert_eq!(
        after.rejected_drags_by[code11],
        before.rejected_drags_by[code11] + 2,
        "{after:?}"
    );
    assert_eq!(after.active_drags, 0);
}

#[test]
fn a_stalled_remote_subscriber_blocks_neither_the_server_nor_other_remote_clients() {
    let server = Server::with_scene("rstall", &scene("cloth.toml"), &[]);
    let b = domain("rstall");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    // Two stalled readers on host B: a `keel watch` whose pipe nobody reads, and one stopped.
    let mut unread = spawn_keel_in(&b, &server.ns, &["watch"], Stdio::piped());
    let mut stopped = spawn_keel_in(&b, &server.ns, &["watch"], Stdio::null());
    std::thread::sleep(std::time::Duration::from_millis(500));
    keel_tests::signal(stopped.id(), "STOP");
    let mut c = server.client();
    let mut last = c.wait_state(WAIT).unwrap().header.tick;
    let start = last;
    // 200 states in a row on host A: the server kept its pace. Taken in order
    // (`wait_next_state`): the newest of those waiting, as `wait_state_where` takes, skips a
    // tick whenever this reader falls one behind under load, and the wait for it never ends.
    for _ in 0..200 {
        let s = c.wait_next_state(WAIT).expect("every tick's state");
        assert_eq!(s.header.tick, last + 1, "every tick's state, in order");
        last = s.header.tick;
    }
    // Host B still gets fresh states meanwhile.
    let o = keel_in(&b, &server.ns, "20s", &["watch", "--count", "2"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let ticks: Vec<u64> = json_lines(&o)
        .iter()
        .map(|l| l["tick"].as_u64().unwrap())
        .collect();
    assert!(
        ticks[0] >= start + 200,
        "a fresh state on host B: {ticks:?}"
    );
    // (Every tick's state above, and fresh ones on host B: nothing waited on the stopped
    // subscribers. No wall-clock bound on a tick: that is a benchmark's.)
    keel_tests::signal(stopped.id(), "CONT");
    for p in [&mut unread, &mut stopped] {
        let _ = p.kill();
        let _ = p.wait();
    }
}

#[test]
fn remote_load_set_and_reset_reach_the_server_and_bad_input_is_answered() {
    let server = Server::with_scene("rload", &scene("spring-chain.toml"), &[]);
    let b = domain("rload");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    let before = wait_remote_status(&b, &server.ns);
    let cloth = scene("cloth.toml");
    let o = keel_in(&b, &server.ns, "20s", &["load", cloth.to_str().unwrap()]);
    assert!(o.status.success(), "{}", stderr(&o));
    let mut c = server.client();
    let st = c.ping().unwrap();
    assert!(st.particle_count > 6, "the cloth is loaded: {st:?}");
    assert!(st.generation > before["generation"].as_u64().unwrap());
    // The new scene's states reach host B.
    let o = keel_in(&b, &server.ns, "20s", &["watch", "--count", "1"]);
    let l = &json_lines(&o)[0];
    assert_eq!(l["generation"].as_u64().unwrap(), st.generation);
    assert_eq!(
        l["positions"].as_array().unwrap().len() as u64,
        st.particle_count
    );
    let o = keel_in(&b, &server.ns, "20s", &["set", "integrator.dt=0.01"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let o = keel_in(&b, &server.ns, "20s", &["reset"]);
    assert!(o.status.success(), "{}", stderr(&o));
    // A bad value comes back refused with the server's words; the scene keeps running.
    let o = keel_in(&b, &server.ns, "20s", &["set", "integrator.dt=-1"]);
    assert!(!o.status.success());
    assert!(stderr(&o).contains("integrator.dt"), "{}", stderr(&o));
    let after = c.ping().unwrap();
    assert_eq!(after.particle_count, st.particle_count);
    c.wait_stats_where(WAIT, |s| s.steps > after.steps + 3)
        .expect("still running");
}

/// The viewer on host B, unchanged: it finds the server through the bridges, draws the
/// particle, and a mouse drag in its window pulls the particle on host A along its line.
#[test]
fn the_viewer_on_host_b_drags_the_particle_on_host_a() {
    use keel_tests::x11::{press_and_move, tools, Viewer, Xvfb};
    let Some(()) = tools() else { return };
    let server = particle_on_line("rview");
    let b = domain("rview");
    let (_a, _bb) = insecure_pair(&server.ns, &b);
    wait_remote_status(&b, &server.ns);
    let x = Xvfb::start();
    let viewer = Viewer::start(&x, &keel_tests::viewer_bin(), &server.ns, Some(&b));
    let mut c = server.client();
    let p = viewer.particle_at(0);
    press_and_move(&x, &viewer, p, (p.0 + 250.0, p.1 + 40.0));
    let st = c
        .wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the remote viewer's drag reached the server");
    assert_eq!(st.rejected_drags, 0, "{st:?}");
    let moved = c
        .wait_state_where(WAIT, |s| s.particles[0].position[0] > 0.5)
        .expect("the particle follows the remote cursor along x");
    let q = moved.particles[0];
    assert!(q.position[1].abs() < 1e-3, "held on its line: {q:?}");
    // The viewer draws where the particle now is, from the states that came over the link.
    let drawn = viewer.particle_at(0);
    assert!(drawn.0 > p.0 + 20.0, "drawn at {drawn:?}, grabbed at {p:?}");
    x.run("xdotool", &["mouseup", "1"]);
    c.wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("the release ends the drag on host A");
    drop(viewer);
}

/// The TCP ports a process listens on, from /proc: its sockets' inodes matched against the
/// LISTEN entries (state 0A) of /proc/net/tcp and tcp6.
fn listening_ports(pid: u32) -> Vec<u16> {
    let inodes: Vec<String> = std::fs::read_dir(format!("/proc/{pid}/fd"))
        .expect("the bridge's fds")
        .flatten()
        .filter_map(|e| std::fs::read_link(e.path()).ok())
        .filter_map(|l| {
            let l = l.to_string_lossy().into_owned();
            l.strip_prefix("socket:[")
                .and_then(|r| r.strip_suffix(']'))
                .map(str::to_string)
        })
        .collect();
    let mut ports = Vec::new();
    for table in ["/proc/net/tcp", "/proc/net/tcp6"] {
        for line in std::fs::read_to_string(table)
            .unwrap_or_default()
            .lines()
            .skip(1)
        {
            let f: Vec<&str> = line.split_whitespace().collect();
            if f.len() > 9 && f[3] == "0A" && inodes.iter().any(|i| i == f[9]) {
                let port = f[1].rsplit(':').next().unwrap_or("0");
                ports.push(u16::from_str_radix(port, 16).unwrap_or(0));
            }
        }
    }
    ports
}

/// A bridge listens only where it is told: the client side, given only `--connect`, has no
/// listening socket (Zenoh's peer default would be a plain-TCP port on every interface,
/// announced by gossip to whoever connects), and the server side only its `--listen` port.
#[test]
fn a_bridge_listens_only_where_it_is_told() {
    let server = Server::with_scene("rlisten", &scene("spring-chain.toml"), &[]);
    let b = domain("rlisten");
    let port = free_port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let a = Bridge::start(
        &server.ns,
        None,
        &["--side", "server", "--listen", &ep, "--insecure"],
    );
    let bb = Bridge::start(
        &server.ns,
        Some(&b),
        &["--side", "client", "--connect", &ep, "--insecure"],
    );
    // Joined (so both sessions are fully up) before the sockets are read.
    wait_remote_status(&b, &server.ns);
    assert_eq!(listening_ports(a.pid()), vec![port], "the server side's");
    assert_eq!(
        listening_ports(bb.pid()),
        Vec::<u16>::new(),
        "the client side listens"
    );
}

/// The server's bridge killed: its liveliness token goes, and a client on host B is told the
/// server is gone once the bridge has been off the link for the grace (2 s), not at once; the
/// client bridge's log says what it saw.
#[test]
fn a_killed_servers_bridge_ends_the_remote_clients_after_the_link_grace() {
    let ns = namespace("rgrace");
    let b = domain("rgrace");
    let (mut a, bb) = insecure_pair(&ns, &b);
    let _server = Server::start_in(
        &ns,
        &["--scene", scene("particle-on-line.toml").to_str().unwrap()],
    );
    wait_remote_status(&b, &ns);
    let mut watch = spawn_keel_in(&b, &ns, &["watch"], Stdio::null());
    // It streams (a watch that ended already would have failed here).
    std::thread::sleep(Duration::from_millis(500));
    assert!(watch.try_wait().unwrap().is_none(), "the watch ended early");
    a.kill();
    let killed = Instant::now();
    let status = loop {
        if let Some(st) = watch.try_wait().unwrap() {
            break st;
        }
        assert!(
            killed.elapsed() < Duration::from_secs(20),
            "the remote watch did not end; its bridge: {}",
            bb.log()
        );
        std::thread::sleep(Duration::from_millis(20));
    };
    let after = killed.elapsed();
    assert!(
        !status.success(),
        "the watch ended well with its server gone"
    );
    assert!(
        after >= Duration::from_millis(1900),
        "told gone after {after:?}, within the grace; its bridge: {}",
        bb.log()
    );
    let log = bb.log();
    assert!(log.contains("left the link"), "{log}");
    assert!(log.contains("off the link for"), "{log}");
}
