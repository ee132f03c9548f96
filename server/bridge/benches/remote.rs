//! Keel across the bridge against Keel locally, in the same run (figures in
//! docs/performance.md, "Across hosts"; not timed tests):
//!
//! ```text
//! cargo build --profile test -p keel-server -p keel-bridge   # the binaries it starts
//! cargo bench -p keel-bridge --bench remote --profile test -- latency --rate 60 --rounds 200
//! cargo bench -p keel-bridge --bench remote --profile test -- latency --rate 1000 --rounds 1000
//! cargo bench -p keel-bridge --bench remote --profile test -- throughput --side 32 --seconds 10
//! cargo bench -p keel-bridge --bench remote --profile test -- throughput --side 100 --seconds 10
//! cargo bench -p keel-bridge --bench remote --profile test -- throughput --side 317 --seconds 10
//! cargo bench -p keel-bridge --bench remote --profile test -- throughput --side 100 --free
//! ```
//!
//! (`--side` 32, 100, 317: 1024, 10k, 100k particles.) The binaries are taken from the
//! bench's own profile directory (`target/debug/` for `--profile test`, whose dependencies
//! are built at opt-level 3; `target/release/` for a plain `cargo bench`).
//!
//! Two "hosts" on this machine: the real keel-server and a server-side keel-bridge in the
//! default iceoryx2 domain, a client-side keel-bridge in another (`KEEL_DOMAIN`), joined by
//! Zenoh over TCP on 127.0.0.1 (both binaries from the bench's profile directory). A local client (domain
//! A) and a remote client (domain B) run at once, in two threads of this process.
//!
//! - `latency`: each client drags its own particle with a force that flips sign each round
//!   and times the command to the first state showing it (as tests/benches/ipc.rs), and
//!   times each fresh state from the server's send (`sent_unix_ns`) to its receipt.
//! - `throughput`: a cloth of side x side particles at 60 Hz (`--free`: as many particles
//!   without springs, whose step cannot slow the server's rate); each host reads every state
//!   sample from its own subscriber (not a client's "latest", which skips a sample when two
//!   arrive between reads) and counts them against the server's ticks, with the ticks that
//!   never arrived; the bridges' CPU (from /proc).

use std::process::{Child, Command, Stdio};
use std::sync::{Arc, Barrier};
use std::time::{Duration, Instant, SystemTime, UNIX_EPOCH};

use iceoryx2::prelude::*;
use keel_client::Client;
use keel_proto::services::DOMAIN_ENV;
use keel_proto::{action, drag_kind, DragCommand, Namespace};

fn percentile(xs: &mut [f64], p: f64) -> f64 {
    if xs.is_empty() {
        return f64::NAN;
    }
    xs.sort_by(|a, b| a.total_cmp(b));
    xs[((xs.len() as f64 - 1.0) * p).round() as usize]
}

fn arg(args: &[String], name: &str, default: f64) -> f64 {
    args.windows(2)
        .find(|w| w[0] == name)
        .map(|w| w[1].parse().expect("a number"))
        .unwrap_or(default)
}

fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .unwrap()
        .as_nanos() as u64
}

struct Proc(Child);

impl Drop for Proc {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let _ = self.0.wait();
    }
}

/// User + system CPU seconds of a process so far.
fn cpu_seconds(pid: u32) -> f64 {
    let s = std::fs::read_to_string(format!("/proc/{pid}/stat")).unwrap_or_default();
    let rest = s.rsplit(')').next().unwrap_or("");
    let f: Vec<&str> = rest.split_whitespace().collect();
    let t = |i: usize| f.get(i).and_then(|x| x.parse::<f64>().ok()).unwrap_or(0.0);
    // Fields 14 and 15 of stat (utime, stime), counted after the `)`: 12 and 13 here.
    (t(11) + t(12)) / 100.0
}

struct Hosts {
    ns: String,
    domain: String,
    bridges: [Proc; 2],
    _server: Proc,
    /// The client-side bridge's log: at its exit it says how many states came over the
    /// link and how many ticks' states did not.
    client_log: std::path::PathBuf,
}

fn profile_bin(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().parent().unwrap().join(name)
}

fn hosts(tag: &str, scene_text: &str, rate: f64) -> Hosts {
    let ns = format!("bench-{tag}-{}", std::process::id());
    let domain = format!("benchb{}", std::process::id());
    let scene = std::env::temp_dir().join(format!("{ns}.toml"));
    std::fs::write(&scene, scene_text).unwrap();
    let server = Command::new(profile_bin("keel-server"))
        .args(["run", "--namespace", &ns, "--rate", &rate.to_string()])
        .arg("--scene")
        .arg(&scene)
        .env_remove(DOMAIN_ENV)
        .stderr(Stdio::null())
        .spawn()
        .expect("keel-server beside the bench (cargo build -p keel-server, same profile)");
    let port = std::net::TcpListener::bind("127.0.0.1:0")
        .unwrap()
        .local_addr()
        .unwrap()
        .port();
    let ep = format!("tcp/127.0.0.1:{port}");
    let bridge = |side: &str, how: &str, domain: Option<&str>| {
        let mut c = Command::new(profile_bin("keel-bridge"));
        let log = std::fs::File::create(std::env::temp_dir().join(format!("{ns}-{side}.log")))
            .expect("a bridge log in the temp dir");
        c.args(["--namespace", &ns, "--side", side, how, &ep, "--insecure"])
            .stderr(log);
        match domain {
            Some(d) => c.env(DOMAIN_ENV, d),
            None => c.env_remove(DOMAIN_ENV),
        };
        Proc(
            c.spawn()
                .expect("keel-bridge beside the bench (cargo build -p keel-bridge, same profile)"),
        )
    };
    let a = bridge("server", "--listen", None);
    let b = bridge("client", "--connect", Some(&domain));
    Hosts {
        client_log: std::env::temp_dir().join(format!("{ns}-client.log")),
        ns,
        domain,
        bridges: [a, b],
        _server: Proc(server),
    }
}

/// A client of the default domain (local) or of the remote one. The domain is read from the
/// environment when connecting; the threads connect one after another (barrier).
fn connect(h_ns: &str, domain: Option<&str>) -> Client {
    match domain {
        Some(d) => std::env::set_var(DOMAIN_ENV, d),
        None => std::env::remove_var(DOMAIN_ENV),
    }
    let c = Client::connect(h_ns, Duration::from_secs(30)).expect("connecting");
    std::env::remove_var(DOMAIN_ENV);
    c
}

/// A subscriber of the state service of `domain`'s host (None: the default domain), with
/// its node; the domain is read from the environment, as in [`connect`].
fn state_subscriber(
    ns: &str,
    domain: Option<&str>,
) -> (
    Node<ipc::Service>,
    iceoryx2::port::subscriber::Subscriber<
        ipc::Service,
        [keel_proto::Particle],
        keel_proto::StateHeader,
    >,
) {
    match domain {
        Some(d) => std::env::set_var(DOMAIN_ENV, d),
        None => std::env::remove_var(DOMAIN_ENV),
    }
    let ns = Namespace::new(ns).unwrap();
    std::env::remove_var(DOMAIN_ENV);
    let node = NodeBuilder::new()
        .config(&ns.config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .unwrap();
    let sub = keel_proto::services::state(&node, &ns)
        .open()
        .unwrap()
        .subscriber_builder()
        .create()
        .unwrap();
    (node, sub)
}

struct Latencies {
    command_us: Vec<f64>,
    state_us: Vec<f64>,
}

fn drag_rounds(c: &mut Client, particle: u64, rate: f64, rounds: usize) -> Latencies {
    c.subscribe_state().unwrap();
    let mut cmd = DragCommand {
        action: action::START,
        kind: drag_kind::FORCE,
        handle: 1,
        particle,
        ..Default::default()
    };
    let i = particle as usize;
    let mut prev = c.wait_state(Duration::from_secs(10)).unwrap();
    let mut out = Latencies {
        command_us: Vec::new(),
        state_us: Vec::new(),
    };
    let mut sign = 1.0;
    let period = 1.0 / rate;
    for round in 0..rounds + 5 {
        let jitter = (round as f64 * 0.618_034).fract() * period;
        std::thread::sleep(Duration::from_secs_f64(jitter));
        cmd.vector = [sign * 10.0, 0.0, 0.0];
        let sent = Instant::now();
        c.send_drag_command(cmd).unwrap();
        cmd.action = action::UPDATE;
        loop {
            let s = c.wait_state(Duration::from_secs(10)).unwrap();
            let now = unix_ns();
            if s.header.tick == prev.header.tick + 1 && round >= 5 {
                out.state_us
                    .push(now.saturating_sub(s.header.sent_unix_ns) as f64 / 1e3);
            }
            let dv = s.particles[i].velocity[0] - prev.particles[i].velocity[0];
            let fresh = s.header.steps == prev.header.steps + 1;
            prev = s;
            if fresh && dv * sign > 0.0 {
                break;
            }
        }
        if round >= 5 {
            out.command_us.push(sent.elapsed().as_secs_f64() * 1e6);
        }
        sign = -sign;
    }
    out
}

fn two_free_particles() -> String {
    let mut s = String::from(
        "name = \"free\"\n[integrator]\nmethod = \"implicit-euler\"\ndt = 0.016666666666666666\n",
    );
    for i in 0..2 {
        s += &format!("[[particles]]\nposition = [{i}.0, 0.0, 0.0]\nmass = 1.0\n");
    }
    s
}

fn latency(rate: f64, rounds: usize) {
    let h = hosts("lat", &two_free_particles(), rate);
    let cpu0: Vec<f64> = h.bridges.iter().map(|b| cpu_seconds(b.0.id())).collect();
    let t0 = Instant::now();
    let barrier = Arc::new(Barrier::new(2));
    let run = |particle: u64, domain: Option<String>| {
        let ns = h.ns.clone();
        let barrier = barrier.clone();
        move || {
            // Connect in turn: the domain is taken from the environment.
            if particle == 1 {
                barrier.wait();
            }
            let mut c = connect(&ns, domain.as_deref());
            if particle == 0 {
                barrier.wait();
            }
            drag_rounds(&mut c, particle, rate, rounds)
        }
    };
    let local = std::thread::spawn(run(0, None));
    let remote = std::thread::spawn(run(1, Some(h.domain.clone())));
    let mut local = local.join().unwrap();
    let mut remote = remote.join().unwrap();
    let wall = t0.elapsed().as_secs_f64();
    let cpu: Vec<f64> = h
        .bridges
        .iter()
        .zip(&cpu0)
        .map(|(b, c0)| (cpu_seconds(b.0.id()) - c0) / wall * 100.0)
        .collect();
    println!("latency at {rate} Hz, {rounds} rounds (local and remote at once):");
    for (name, l) in [("local", &mut local), ("remote", &mut remote)] {
        println!(
            "  {name:6}: command-to-state p50 {:.0} us, p99 {:.0} us; state sent-to-received \
             p50 {:.0} us, p99 {:.0} us ({} states)",
            percentile(&mut l.command_us, 0.5),
            percentile(&mut l.command_us, 0.99),
            percentile(&mut l.state_us, 0.5),
            percentile(&mut l.state_us, 0.99),
            l.state_us.len()
        );
    }
    println!(
        "  bridge CPU: server side {:.1}%, client side {:.1}% of a core",
        cpu[0], cpu[1]
    );
}

fn throughput(side: usize, seconds: f64, free: bool) {
    let n = side * side;
    let text = if free {
        // The same number of particles without springs: a step of microseconds, so the
        // server keeps its rate at any size and the link alone is measured.
        let mut t = String::from(
            "name = \"free\"\n[integrator]\nmethod = \"implicit-euler\"\n\
             dt = 0.016666666666666666\n",
        );
        for i in 0..n {
            t += &format!(
                "[[particles]]\nposition = [{}.0, {}.0, 0.0]\nmass = 1.0\n",
                i % side,
                i / side
            );
        }
        t
    } else {
        format!(
            "name = \"grid\"\n[integrator]\ndt = 0.016666666666666666\n[cloth]\nnx = {side}\n\
             ny = {side}\nstretch = 1.0\nshear = 1.0\nbend = 1.0\n"
        )
    };
    let h = hosts(&format!("tp{n}"), &text, 60.0);
    let barrier = Arc::new(Barrier::new(3));
    let run = |domain: Option<String>, first: bool| {
        let ns = h.ns.clone();
        let barrier = barrier.clone();
        move || {
            if !first {
                barrier.wait();
            }
            let mut c = connect(&ns, domain.as_deref());
            // Every sample, read from a subscriber of the host's own state service.
            let (node, sub) = state_subscriber(&ns, domain.as_deref());
            let s0 = c.wait_new_state(Duration::from_secs(60)).unwrap();
            if first {
                barrier.wait();
            }
            // Wait for the start together, drop what queued meanwhile (stale samples would
            // count as late), then count for `seconds`.
            barrier.wait();
            while sub.receive().unwrap().is_some() {}
            let start = Instant::now();
            let (mut got, mut bytes, mut lat) = (0u64, 0u64, Vec::new());
            let (mut first_tick, mut last_tick) = (None, s0.header.tick);
            let mut missing = 0u64;
            while start.elapsed().as_secs_f64() < seconds {
                let Some(s) = sub.receive().unwrap() else {
                    std::thread::sleep(Duration::from_micros(300));
                    continue;
                };
                let now = unix_ns();
                let hd = *s.user_header();
                if hd.tick <= last_tick && first_tick.is_some() {
                    panic!("out of order: {} after {last_tick}", hd.tick);
                }
                assert_eq!(s.payload().len(), hd.particle_count as usize, "whole");
                if first_tick.is_some() {
                    missing += hd.tick - last_tick - 1;
                }
                first_tick.get_or_insert(hd.tick);
                last_tick = hd.tick;
                got += 1;
                bytes += (s.payload().len() * 48) as u64;
                lat.push(now.saturating_sub(hd.sent_unix_ns) as f64 / 1e3);
            }
            drop(sub);
            drop(node);
            let stats = c.wait_stats(Duration::from_secs(5)).unwrap();
            (
                got,
                bytes,
                last_tick - first_tick.unwrap_or(last_tick) + 1,
                lat,
                stats,
                missing,
            )
        }
    };
    let local = std::thread::spawn(run(None, true));
    let remote = std::thread::spawn(run(Some(h.domain.clone()), false));
    // Both connected (the remote one connects after the first wait), then the start.
    barrier.wait();
    barrier.wait();
    let cpu0: Vec<f64> = h.bridges.iter().map(|b| cpu_seconds(b.0.id())).collect();
    let t0 = Instant::now();
    let mut local = local.join().unwrap();
    let mut remote = remote.join().unwrap();
    let wall = t0.elapsed().as_secs_f64();
    let cpu: Vec<f64> = h
        .bridges
        .iter()
        .zip(&cpu0)
        .map(|(b, c0)| (cpu_seconds(b.0.id()) - c0) / wall * 100.0)
        .collect();
    println!(
        "throughput, {n} particles ({} kB a state), {seconds} s; server at {:.1} Hz, step {:.1} ms:",
        n * 48 / 1000,
        remote.4.rate_hz,
        remote.4.step_seconds * 1e3
    );
    for (name, r) in [("local", &mut local), ("remote", &mut remote)] {
        println!(
            "  {name:6}: {} states of {} ticks sent, {} missing ({:.1}/s, {:.1} MB/s), \
             sent-to-received p50 {:.2} ms, p99 {:.2} ms",
            r.0,
            r.2,
            r.5,
            r.0 as f64 / seconds,
            r.1 as f64 / seconds / 1e6,
            percentile(&mut r.3, 0.5) / 1e3,
            percentile(&mut r.3, 0.99) / 1e3
        );
    }
    println!(
        "  bridge CPU: server side {:.1}%, client side {:.1}% of a core",
        cpu[0], cpu[1]
    );
    let log = h.client_log.clone();
    drop(h);
    let text = std::fs::read_to_string(&log).unwrap_or_default();
    for l in text.lines().filter(|l| l.contains("over the link")) {
        println!("  client-side bridge, whole run: {l}");
    }
    let _ = std::fs::remove_file(&log);
}

fn main() {
    let args: Vec<String> = std::env::args().collect();
    let mode = args
        .iter()
        .skip(1)
        .find(|a| !a.starts_with('-'))
        .cloned()
        .unwrap_or_default();
    match mode.as_str() {
        "latency" => latency(
            arg(&args, "--rate", 60.0),
            arg(&args, "--rounds", 300.0) as usize,
        ),
        "throughput" => throughput(
            arg(&args, "--side", 32.0) as usize,
            arg(&args, "--seconds", 10.0),
            args.iter().any(|a| a == "--free"),
        ),
        _ => {
            eprintln!("usage: remote (latency [--rate HZ] [--rounds N] | throughput [--side S] [--seconds T] [--free])");
        }
    }
}
