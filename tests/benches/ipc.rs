//! Server and IPC benchmarks (figures in docs/performance.md, "Server and IPC"):
//!
//! ```text
//! cargo build --release -p keel-server       # latency and wakeup start this binary
//! cargo bench -p keel-tests --bench ipc -- latency --rate 60   # drag sent -> first state showing it
//! cargo bench -p keel-tests --bench ipc -- latency --rate 1000
//! cargo bench -p keel-tests --bench ipc -- wakeup --rate 1000  # state sent -> subscriber awake
//! cargo bench -p keel-tests --bench ipc -- publish             # publish vs memcpy, 1k/10k/100k
//! cargo build --release -p keel-client --bin keel                 # realtime starts this one too
//! cargo bench -p keel-tests --bench ipc -- realtime --rate 1000 --seconds 60 --drags 16 --watchers 4
//! ```
//!
//! `realtime` runs the server twice in one run, without and then with `--realtime`, each time
//! with `--drags` `keel drag` and `--watchers` `keel watch` processes (the real binaries), and
//! reports overruns and missed periods over `--seconds` (the server's own counts, `Stats`) and
//! the longest gap between consecutive published ticks (their `sent_unix_ns`, as this process
//! sees them).
//!
//! `latency` and `wakeup` start the real `keel-server` (target/release/, beside this bench's deps/ directory)
//! on one free particle under a fresh namespace; `publish` runs the server's publish code in
//! this process against a subscriber.

use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use keel_client::Client;
use keel_proto::{action, drag_kind, DragCommand, Namespace, Particle, Stats};
use keel_server::runtime::ports::Ports;
use keel_server::runtime::publish::{unix_ns, Counters, Publisher};
use keel_sim::{Scene, Simulation};

fn percentile(xs: &mut [f64], p: f64) -> f64 {
    xs.sort_by(|a, b| a.total_cmp(b));
    let i = ((xs.len() as f64 - 1.0) * p).round() as usize;
    xs[i]
}

fn arg(args: &[String], name: &str, default: f64) -> f64 {
    args.windows(2)
        .find(|w| w[0] == name)
        .and_then(|w| w[1].parse().ok())
        .unwrap_or(default)
}

const FREE_PARTICLE: &str = "name = \"free\"\n[integrator]\nmethod = \"implicit-euler\"\n\
    dt = 0.001\n[[particles]]\nposition = [0.0, 0.0, 0.0]\nmass = 1.0\n";

struct Server(Child);

impl Drop for Server {
    fn drop(&mut self) {
        let _ = Command::new("kill")
            .args(["-TERM", &self.0.id().to_string()])
            .status();
        let _ = self.0.wait();
    }
}

fn start_server(ns: &str, rate: f64) -> (Server, Client) {
    let exe = std::env::current_exe().unwrap();
    let bin = exe.parent().unwrap().parent().unwrap().join("keel-server");
    let scene = std::env::temp_dir().join(format!("{ns}.toml"));
    std::fs::write(&scene, FREE_PARTICLE).unwrap();
    let child = Command::new(&bin)
        .args(["run", "--namespace", ns, "--rate", &rate.to_string()])
        .arg("--scene")
        .arg(&scene)
        .stderr(Stdio::null())
        .spawn()
        .unwrap_or_else(|e| panic!("{}: {e} (build keel-server first)", bin.display()));
    let c = Client::connect(ns, Duration::from_secs(10)).expect("the server starts");
    (Server(child), c)
}

/// Drag sent -> first published state whose velocity change shows it. The force flips sign
/// each round, so "shows it" is the sign of the per-tick velocity change.
fn latency(rate: f64, rounds: usize) {
    let ns = format!("bench-lat-{}", std::process::id());
    let (_server, mut c) = start_server(&ns, rate);
    c.subscribe_state().unwrap();
    let mut cmd = DragCommand {
        action: action::START,
        kind: drag_kind::FORCE,
        handle: 1,
        ..Default::default()
    };
    let mut prev = c.wait_state(Duration::from_secs(5)).unwrap();
    let mut lat = Vec::new();
    let mut sign = 1.0;
    let period = 1.0 / rate;
    for round in 0..rounds + 5 {
        // Decorrelate from the tick phase.
        let jitter = (round as f64 * 0.618_034).fract() * period;
        std::thread::sleep(Duration::from_secs_f64(jitter));
        cmd.vector = [sign * 10.0, 0.0, 0.0];
        let sent = Instant::now();
        c.send_drag_command(cmd).unwrap();
        cmd.action = action::UPDATE;
        loop {
            let s = c.wait_state(Duration::from_secs(5)).unwrap();
            let dv = s.particles[0].velocity[0] - prev.particles[0].velocity[0];
            let fresh = s.header.steps == prev.header.steps + 1;
            prev = s;
            if fresh && dv * sign > 0.0 {
                break;
            }
        }
        if round >= 5 {
            lat.push(sent.elapsed().as_secs_f64() * 1e6);
        }
        sign = -sign;
    }
    let stats = c.wait_stats(Duration::from_secs(5)).unwrap();
    println!(
        "latency rate={rate} Hz rounds={rounds}: p50 {:.0} us, p99 {:.0} us (period {:.0} us, \
         step {:.1} us, tick {:.1} us, overruns {})",
        percentile(&mut lat, 0.5),
        percentile(&mut lat, 0.99),
        period * 1e6,
        stats.step_seconds * 1e6,
        stats.tick_seconds * 1e6,
        stats.overruns
    );
}

/// State sent (the wall clock in its header) -> the subscriber's wait returns.
fn wakeup(rate: f64, samples: usize) {
    let ns = format!("bench-wake-{}", std::process::id());
    let (_server, mut c) = start_server(&ns, rate);
    c.subscribe_state().unwrap();
    let mut last = c.wait_state(Duration::from_secs(5)).unwrap().header.tick;
    let mut lat = Vec::new();
    while lat.len() < samples {
        let s = c.wait_state(Duration::from_secs(5)).unwrap();
        let now = unix_ns();
        // Only states that arrived while we were waiting (not ones already buffered).
        if s.header.tick == last + 1 {
            lat.push(now.saturating_sub(s.header.sent_unix_ns) as f64 / 1e3);
        }
        last = s.header.tick;
    }
    println!(
        "wakeup rate={rate} Hz samples={samples}: p50 {:.0} us, p99 {:.0} us",
        percentile(&mut lat, 0.5),
        percentile(&mut lat, 0.99)
    );
}

/// The server's state publish (loan, header, copy of positions and velocities with the
/// finiteness check, send, notify) against a plain memcpy of the same bytes.
fn publish() {
    for side in [32usize, 100, 317] {
        let n = side * side;
        let ns = Namespace::new(&format!("bench-pub-{}-{n}", std::process::id())).unwrap();
        let text = format!(
            "name = \"grid\"\n[integrator]\ndt = 0.01\n[cloth]\nnx = {side}\nny = {side}\n\
             stretch = 1.0\nshear = 1.0\nbend = 1.0\n"
        );
        let sim = Simulation::new(Scene::from_text(&text, "bench").unwrap()).unwrap();
        let ports = Ports::create(&ns, n, 1).unwrap();
        let mut publisher = Publisher::new();
        // One subscriber, so the publish is not skipped; it is drained now and then.
        let sub = ports.state_service.subscriber_builder().create().unwrap();
        let c = Counters {
            tick: 0,
            generation: 1,
            paused: false,
            accuracy: Default::default(),
        };
        let src: Vec<Particle> = (0..n)
            .map(|i| Particle {
                position: sim.state().x[i].into(),
                velocity: sim.state().v[i].into(),
            })
            .collect();
        let mut dst = vec![Particle::default(); n];
        let reps = (20_000_000 / n).clamp(50, 20_000);
        let best = |f: &mut dyn FnMut()| {
            let mut times = Vec::new();
            for _ in 0..5 {
                let t = Instant::now();
                for _ in 0..reps {
                    f();
                }
                times.push(t.elapsed().as_secs_f64() / reps as f64);
            }
            percentile(&mut times, 0.5) * 1e6
        };
        let mut sent = 0;
        let t_pub = best(&mut || {
            publisher.state_stale = true;
            sent += publisher.state(&ports, &sim, c) as usize;
            while let Ok(Some(_)) = sub.receive() {}
        });
        let t_copy = best(&mut || {
            dst.copy_from_slice(std::hint::black_box(&src));
            std::hint::black_box(&mut dst);
        });
        // The fixed costs inside a publish: the wake-up event, and loan + send of an
        // untouched sample (plus draining it, as above).
        let t_notify = best(&mut || {
            let _ = ports.updates.notify();
        });
        let t_loan_send = best(&mut || {
            let sample = ports.state.loan_slice_uninit(n).unwrap();
            // SAFETY: benchmark only: the bytes are never read as particles.
            let sample = unsafe { sample.assume_init() };
            sample.send().unwrap();
            while let Ok(Some(_)) = sub.receive() {}
        });
        // The same bytes memcpy'd into the loaned sample (the copy publish makes, without the
        // interleaving and the check), sent and drained: the destination is shared memory.
        let t_loan_copy = best(&mut || {
            let sample = ports.state.loan_slice_uninit(n).unwrap();
            let sample = sample.write_from_slice(std::hint::black_box(&src));
            sample.send().unwrap();
            while let Ok(Some(_)) = sub.receive() {}
        });
        assert!(sent > 0);
        if side == 32 {
            // The per-tick stats sample (with its held_drags list), as the server sends it
            // (`send_copy` and the notify), drained by one subscriber, against a memcpy of
            // its bytes.
            let stats_sub = keel_proto::services::stats(&ports.node, &ns)
                .open()
                .unwrap()
                .subscriber_builder()
                .create()
                .unwrap();
            let stats = Stats::default();
            let mut received = 0;
            let t_stats = best(&mut || {
                publisher.stats(&ports, std::hint::black_box(&stats));
                while let Ok(Some(_)) = stats_sub.receive() {
                    received += 1;
                }
            });
            let (src, mut dst) = (vec![Stats::default(); 64], vec![Stats::default(); 64]);
            let mut k = 0;
            let t_stats_copy = best(&mut || {
                dst[k % 64] = std::hint::black_box(src[k % 64]);
                std::hint::black_box(&mut dst);
                k += 1;
            });
            assert!(received > 0);
            println!(
                "stats publish ({} B): publish {t_stats:.2} us, memcpy {t_stats_copy:.3} us",
                std::mem::size_of::<Stats>()
            );
        }
        drop(sub);
        drop(ports);
        keel_server::runtime::ports::remove_leftovers(&ns);
        println!(
            "publish n={n} ({} kB): publish {t_pub:.2} us, memcpy {t_copy:.2} us, ratio {:.2}; \
             fixed: notify {t_notify:.2} us, loan+send {t_loan_send:.2} us; \
             copy part {:.2} us, ratio {:.2}; loan+memcpy+send {t_loan_copy:.2} us",
            n * 48 / 1000,
            t_pub / t_copy,
            t_pub - t_notify - t_loan_send,
            (t_pub - t_notify - t_loan_send) / t_copy
        );
    }
}

fn bin(name: &str) -> std::path::PathBuf {
    let exe = std::env::current_exe().unwrap();
    exe.parent().unwrap().parent().unwrap().join(name)
}

fn load_average() -> String {
    std::fs::read_to_string("/proc/loadavg")
        .unwrap_or_default()
        .split_whitespace()
        .take(3)
        .collect::<Vec<_>>()
        .join(" ")
}

/// Overruns and missed periods at `rate` under `drags` drag clients and `watchers` state
/// watchers, without and with `--realtime`, one after the other.
fn realtime(rate: f64, seconds: f64, drags: usize, watchers: usize) {
    let (server_bin, keel_bin) = (bin("keel-server"), bin("keel"));
    for path in [&server_bin, &keel_bin] {
        assert!(
            path.exists(),
            "{}: build it first (cargo build --release)",
            path.display()
        );
    }
    let mut scene =
        String::from("name = \"free\"\n[integrator]\nmethod = \"implicit-euler\"\ndt = 0.001\n");
    for i in 0..drags.max(1) {
        scene += &format!("[[particles]]\nposition = [{i}.0, 0.0, 0.0]\nmass = 1.0\n");
    }
    println!(
        "realtime: {rate} Hz, {drags} drags, {watchers} watchers, {seconds} s each, {} particles",
        drags.max(1)
    );
    for realtime in [false, true] {
        let ns = format!("bench-rt-{}-{realtime}", std::process::id());
        let scene_path = std::env::temp_dir().join(format!("{ns}.toml"));
        std::fs::write(&scene_path, &scene).unwrap();
        let log = std::env::temp_dir().join(format!("{ns}.stderr"));
        let mut cmd = Command::new(&server_bin);
        cmd.args(["run", "--namespace", &ns, "--rate", &rate.to_string()])
            .arg("--scene")
            .arg(&scene_path)
            .stderr(std::fs::File::create(&log).unwrap());
        if realtime {
            cmd.arg("--realtime");
        }
        let _server = Server(cmd.spawn().unwrap());
        let mut c = Client::connect(&ns, Duration::from_secs(10)).expect("the server starts");
        let keel = |args: &[&str]| {
            Command::new(&keel_bin)
                .args(["--namespace", &ns, "--timeout", "30s"])
                .args(args)
                .stdin(Stdio::null())
                .stdout(Stdio::null())
                .spawn()
                .unwrap()
        };
        let mut children: Vec<Child> = (0..drags)
            .map(|i| keel(&["drag", "--particle", &i.to_string(), "--force", "0,0.001,0"]))
            .chain((0..watchers).map(|_| keel(&["watch"])))
            .collect();
        c.wait_stats_where(Duration::from_secs(60), |s| {
            s.active_drags as usize == drags
        })
        .expect("every drag in force");
        c.subscribe_state().unwrap();
        let s0 = c.wait_stats(Duration::from_secs(5)).unwrap();
        let mut last = c.wait_state(Duration::from_secs(5)).unwrap().header;
        let (mut worst, mut gaps) = (0.0f64, Vec::new());
        let start = Instant::now();
        while start.elapsed().as_secs_f64() < seconds {
            let h = c.wait_state(Duration::from_secs(5)).unwrap().header;
            let d = h.tick.saturating_sub(last.tick).max(1) as f64;
            let gap = h.sent_unix_ns.saturating_sub(last.sent_unix_ns) as f64 / 1e3 / d;
            worst = worst.max(gap);
            gaps.push(gap);
            last = h;
        }
        let s1 = c.wait_stats(Duration::from_secs(5)).unwrap();
        let ticks = s1.tick - s0.tick;
        let (overruns, missed) = (s1.overruns - s0.overruns, s1.missed_ticks - s0.missed_ticks);
        let periods = (start.elapsed().as_secs_f64() * rate).round();
        println!(
            "  {:<12} ticks {ticks}, overruns {overruns} ({:.2}% of ticks), missed periods \
             {missed} ({:.2}%), gap between published ticks p50 {:.0} us / p99 {:.0} us / \
             max {:.1} ms, server's longest gap since start {:.1} ms, load average {}",
            if realtime { "--realtime" } else { "normal" },
            100.0 * overruns as f64 / ticks.max(1) as f64,
            100.0 * missed as f64 / periods.max(1.0),
            percentile(&mut gaps, 0.5),
            percentile(&mut gaps, 0.99),
            worst / 1e3,
            s1.max_tick_gap_seconds * 1e3,
            load_average()
        );
        for line in std::fs::read_to_string(&log).unwrap_or_default().lines() {
            if line.contains("--realtime") || line.contains("pinned") {
                println!("    {line}");
            }
        }
        for ch in &children {
            let _ = Command::new("kill")
                .args(["-INT", &ch.id().to_string()])
                .status();
        }
        for ch in &mut children {
            let _ = ch.wait();
        }
        let _ = std::fs::remove_file(&scene_path);
        let _ = std::fs::remove_file(&log);
    }
}

fn main() {
    iceoryx2::prelude::set_log_level(iceoryx2::prelude::LogLevel::Error);
    // `cargo bench` appends `--bench`.
    let args: Vec<String> = std::env::args().filter(|a| a != "--bench").collect();
    match args.get(1).map(String::as_str) {
        Some("latency") => latency(
            arg(&args, "--rate", 60.0),
            arg(&args, "--rounds", 300.0) as usize,
        ),
        Some("wakeup") => wakeup(
            arg(&args, "--rate", 1000.0),
            arg(&args, "--samples", 2000.0) as usize,
        ),
        Some("publish") => publish(),
        Some("realtime") => realtime(
            arg(&args, "--rate", 1000.0),
            arg(&args, "--seconds", 60.0),
            arg(&args, "--drags", 16.0) as usize,
            arg(&args, "--watchers", 4.0) as usize,
        ),
        _ => eprintln!(
            "usage: cargo bench -p keel-tests --bench ipc -- \
             latency|wakeup|publish|realtime [--rate HZ]"
        ),
    }
}
