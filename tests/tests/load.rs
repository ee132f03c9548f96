//! A big `load` does not block the tick, with the real server and real `keel` processes: a
//! 32 MB scene file is read, parsed and built off the tick thread while a drag runs, the ticks
//! keep their schedule meanwhile (measured through the published states: their `tick` and
//! `sent_unix_ns`), and the load is answered; a load that fails leaves the running scene as it
//! was; a load still reading its file (a named pipe) holds up neither the ticks nor other
//! requests, and a second load or `set` is refused until it is answered; a TOML error on a
//! 40 KB line comes back whole and short.

use std::fmt::Write as _;
use std::process::{Child, Command, Stdio};
use std::time::Duration;

use keel_tests::{keel_bin, scene, scene_file, Server};

const WAIT: Duration = keel_tests::TIMEOUT;
const RATE_HZ: f64 = 20.0;

/// `n` free particles whose x coordinates are written with about `digits` digits each (a
/// float TOML and serde read digit by digit), so that the file is big for few particles: the
/// scene is slow to read and parse, quick to step and to publish.
fn big_scene(n: usize, digits: usize) -> String {
    let mut s =
        String::from("name = \"big\"\n[integrator]\nmethod = \"implicit-euler\"\ndt = 0.05\n");
    let tail = "3".repeat(digits);
    for i in 0..n {
        let _ = write!(
            s,
            "[[particles]]\nposition = [{i}.{tail}, 0.0, 0.0]\nmass = 1.0\n"
        );
    }
    s
}

/// A named pipe as a scene file, and the receiver of its writing end: the server's read of
/// it lasts until the test writes the scene and closes it, and opening it for writing (on a
/// thread of its own) returns once the server opened it for reading, that is once the load
/// is under way.
fn scene_pipe(
    server: &Server,
) -> (
    std::path::PathBuf,
    std::sync::mpsc::Receiver<std::io::Result<std::fs::File>>,
) {
    let fifo = std::env::temp_dir().join(format!("keel-test-{}.fifo", server.ns));
    let made = Command::new("mkfifo")
        .arg(&fifo)
        .status()
        .expect("running mkfifo");
    assert!(made.success());
    let (tx, rx) = std::sync::mpsc::channel();
    let writer_path = fifo.clone();
    std::thread::spawn(move || {
        let _ = tx.send(std::fs::OpenOptions::new().write(true).open(&writer_path));
    });
    (fifo, rx)
}

fn spawn_keel(server: &Server, args: &[&str]) -> Child {
    Command::new(keel_bin())
        .args(["--namespace", &server.ns, "--timeout", "20s"])
        .args(args)
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .expect("starting keel")
}

#[test]
fn a_32_mb_scene_loads_while_the_ticks_keep_their_schedule_and_a_bad_load_changes_nothing() {
    let server = Server::with_scene(
        "bigload",
        &scene("spring-chain.toml"),
        &["--rate", &RATE_HZ.to_string()],
    );
    let mut c = server.client();
    let mut drag = spawn_keel(&server, &["drag", "--particle", "1", "--force", "0,1,0"]);
    c.wait_stats_where(WAIT, |s| s.active_drags == 1).unwrap();

    // A load that fails: refused with its reason, the running scene kept.
    let before = c.ping().unwrap();
    let bad = scene_file(
        &format!("{}-bad", server.ns),
        &keel_tests::free_particles(3).replace("mass = 1.0", "mass = -1.0"),
    );
    let err = c.load_path(bad.to_str().unwrap()).unwrap_err().to_string();
    assert!(err.contains("mass"), "{err}");
    let after = c.ping().unwrap();
    assert_eq!(after.generation, before.generation, "nothing changed");
    assert_eq!(after.particle_count, before.particle_count);
    assert_eq!(c.wait_stats(WAIT).unwrap().active_drags, 1, "the drag kept");

    let text = big_scene(20_000, 1640);
    assert!(text.len() >= 32 << 20, "{} bytes", text.len());
    let path = scene_file(&format!("{}-big", server.ns), &text);
    drop(text);

    c.subscribe_state().unwrap();
    let first = c.wait_state(WAIT).unwrap().header;
    let mut load = spawn_keel(&server, &["load", path.to_str().unwrap()]);
    // Every published state from just before the load to a while after it was answered.
    let mut seen = vec![(first.tick, first.sent_unix_ns, first.generation)];
    let mut answered_at = None;
    loop {
        let s = c.wait_state(WAIT).unwrap().header;
        seen.push((s.tick, s.sent_unix_ns, s.generation));
        if answered_at.is_none() && load.try_wait().unwrap().is_some() {
            answered_at = Some(s.tick);
        }
        if answered_at.is_some_and(|t| s.tick >= t + 10) {
            break;
        }
        assert!(seen.len() < 100_000, "the load was never answered");
    }
    let out = load.wait_with_output().unwrap();
    let stdout = String::from_utf8_lossy(&out.stdout);
    assert!(
        out.status.success(),
        "{stdout} {}",
        String::from_utf8_lossy(&out.stderr)
    );
    let v: serde_json::Value = serde_json::from_str(stdout.trim()).unwrap();
    assert_eq!(v["particle_count"], 20_000, "{v}");
    let new_generation = v["generation"].as_u64().unwrap();
    assert!(
        seen.iter().any(|s| s.2 == new_generation),
        "the new scene's states arrived"
    );

    // The load took several periods (or this test would prove nothing): ticks went on being
    // published while it was built.
    let during = seen
        .iter()
        .filter(|s| s.2 < new_generation && s.0 > first.tick)
        .count();
    assert!(
        during >= 3,
        "only {during} ticks while the load ran: {seen:?}"
    );

    // No stall longer than two periods, from the server's own clock at publishing. A pair of
    // states the test did not see back to back (it was slow to read) spans `d` ticks; it is
    // allowed one period per tick more.
    let period_ns = 1e9 / RATE_HZ;
    let mut worst = 0.0f64;
    let mut skipped = 0;
    for w in seen.windows(2) {
        let (d, gap) = (w[1].0 - w[0].0, (w[1].1 - w[0].1) as f64);
        // The load's answer republishes the state of the tick it was swapped in after (the
        // new generation's, docs/protocol.md: a request's change is published before its
        // answer): the one tick seen twice, once per generation.
        if d == 0 && w[1].2 > w[0].2 {
            continue;
        }
        assert!(d >= 1, "ticks in order: {w:?}");
        if d > 1 {
            skipped += 1;
        }
        let allowed = (d as f64 + 1.0) * period_ns;
        assert!(
            gap <= allowed,
            "a stall: ticks {} -> {} published {:.1} ms apart (period {:.0} ms)",
            w[0].0,
            w[1].0,
            gap / 1e6,
            period_ns / 1e6
        );
        if gap / d as f64 > 1.2 * period_ns {
            eprintln!("ticks {} -> {}: {:.1} ms", w[0].0, w[1].0, gap / 1e6);
        }
        worst = worst.max(gap / d as f64);
    }
    assert!(
        skipped * 10 <= seen.len(),
        "{skipped} of {} pairs not back to back",
        seen.len()
    );
    eprintln!(
        "{} ticks seen across the load ({during} while it ran), longest gap per tick {:.1} ms",
        seen.len(),
        worst / 1e6
    );

    // The drag client goes on: its next refresh starts the drag again in the new scene.
    let st = c
        .wait_stats_where(WAIT, |s| {
            s.generation == new_generation && s.active_drags == 1
        })
        .unwrap();
    eprintln!(
        "the server's own count: {} overruns, {} missed periods, longest tick gap {:.1} ms",
        st.overruns,
        st.missed_ticks,
        st.max_tick_gap_seconds * 1e3
    );
    keel_tests::signal(drag.id(), "INT");
    assert!(drag.wait().unwrap().success());
    let _ = std::fs::remove_file(&path);
    let _ = std::fs::remove_file(&bad);
}

#[test]
fn a_toml_error_on_a_40_kb_line_arrives_whole_and_short_over_the_control_service() {
    let server = Server::with_scene("tomlerr", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let before = c.ping().unwrap();
    // One line of 40 KB that breaks at its very end.
    let text = format!(
        "name = \"long\"\n[integrator]\nmethod = \"implicit-euler\"\ndt = 0.01\n\
         xs = [{}oops]\n",
        "1.0, ".repeat(8000)
    );
    assert!(text.len() > 40_000 && text.len() <= keel_proto::CONTROL_TEXT_MAX);
    let err = match c.load_text(&text) {
        Err(keel_client::Error::Refused(m)) => m,
        other => panic!("expected a refusal, got {other:?}"),
    };
    // Whole: file, line, column, reason and the context up to its closing quote, all well
    // inside the 1 KiB a control answer carries.
    assert!(
        err.starts_with("<scene text>: line 5, column 40007: not valid TOML: "),
        "{err}"
    );
    assert!(err.ends_with("oops]`"), "cut off: {err}");
    assert!(err.len() <= 300, "{} bytes: {err}", err.len());
    assert!(err.len() < keel_proto::CONTROL_MESSAGE_MAX);
    assert_eq!(
        c.ping().unwrap().generation,
        before.generation,
        "nothing loaded"
    );

    // The CLI names the file it sent.
    let path = keel_tests::scene_file(&server.ns, &text);
    let out = server.keel(&["load", path.to_str().unwrap()]);
    let stderr = keel_tests::stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    let want = format!("{}: line 5, column 40007: not valid TOML: ", path.display());
    assert!(stderr.contains(&want), "`{stderr}` lacks `{want}`");
    assert!(stderr.len() <= 400 + want.len(), "{stderr}");
    let _ = std::fs::remove_file(&path);

    // An endless file: the CLI reads no more than a request carries and sends the path; the
    // server's bounded read refuses it (the CLI once read /dev/zero until the kernel killed
    // it at 23.6 GB).
    let out = server.keel(&["load", "/dev/zero"]);
    let stderr = keel_tests::stderr(&out);
    assert_eq!(out.status.code(), Some(1), "{stderr}");
    assert!(
        stderr.contains("/dev/zero") && stderr.contains("over the limit of 64.0 MiB"),
        "{stderr}"
    );
    assert_eq!(c.ping().unwrap().generation, before.generation);
}

#[test]
fn a_load_still_reading_blocks_neither_the_ticks_nor_other_requests_and_a_second_waits_its_turn() {
    let server = Server::with_scene("fifoload", &scene("spring-chain.toml"), &[]);
    let mut c = server.client();
    let before = c.ping().unwrap();
    let (fifo, rx) = scene_pipe(&server);
    let (ns, path) = (server.ns.clone(), fifo.to_str().unwrap().to_string());
    let loading = std::thread::spawn(move || {
        let mut l = keel_client::Client::connect(&ns, WAIT).unwrap();
        l.load_path(&path)
    });
    let mut writer = rx
        .recv_timeout(WAIT)
        .expect("the server opened the scene file")
        .unwrap();

    // The load is under way: the ticks go on, other requests are answered, and another load
    // or set is refused until this one is answered.
    let t = c.wait_stats(WAIT).unwrap().tick;
    c.wait_stats_where(WAIT, |s| s.tick >= t + 30).unwrap();
    assert_eq!(c.ping().unwrap().generation, before.generation);
    for r in [
        c.set("effects.gravity.g=[0.0, -1.0, 0.0]"),
        c.load_text(&keel_tests::free_particles(2)),
    ] {
        match r {
            Err(keel_client::Error::Refused(m)) => {
                assert!(m.contains("a load or set is already in progress"), "{m}")
            }
            other => panic!("expected a refusal, got {other:?}"),
        }
    }
    assert_eq!(
        c.ping().unwrap().generation,
        before.generation,
        "nothing changed"
    );

    // The scene arrives: the load is built, swapped in and answered.
    use std::io::Write;
    writer
        .write_all(keel_tests::free_particles(7).as_bytes())
        .unwrap();
    drop(writer);
    let loaded = loading.join().unwrap().expect("the load answered");
    assert_eq!(loaded.particle_count, 7);
    assert_eq!(loaded.generation, before.generation + 1);
    // And the next one is taken.
    let set = c.set("effects.gravity.g=[0.0, -1.0, 0.0]").unwrap();
    assert_eq!(set.generation, loaded.generation + 1);
    let _ = std::fs::remove_file(&fifo);
}

/// A load whose client left before it was built (it timed out: its pending answer dropped)
/// is not swapped in, as a `step` whose client left is cut short: a 4M-particle load swapped
/// in 80 s after its `keel` was interrupted (found from outside). The scene file is a named
/// pipe, so the build waits until the client has gone.
#[test]
fn a_load_whose_client_left_before_it_was_built_is_not_swapped_in() {
    let (server, log) = Server::start_logged(
        "leftload",
        &["--scene", scene("spring-chain.toml").to_str().unwrap()],
    );
    let mut c = server.client();
    let before = c.ping().unwrap();
    let (fifo, rx) = scene_pipe(&server);
    // The loading client gives up after 200 ms, with the server still reading the pipe.
    {
        let mut l = keel_client::Client::connect(&server.ns, WAIT).unwrap();
        let req = keel_proto::ControlRequest::with_text(
            keel_proto::op::LOAD_PATH,
            fifo.to_str().unwrap(),
        )
        .unwrap();
        match l.request(req, Duration::from_millis(200)) {
            Err(keel_client::Error::Timeout(m)) => {
                assert!(m.contains("a load or set is not swapped in"), "{m}")
            }
            other => panic!("expected a timeout, got {other:?}"),
        }
    }
    let mut writer = rx
        .recv_timeout(WAIT)
        .expect("the server opened the scene file")
        .unwrap();
    use std::io::Write;
    writer
        .write_all(keel_tests::free_particles(7).as_bytes())
        .unwrap();
    drop(writer);
    let start = std::time::Instant::now();
    while !std::fs::read_to_string(&log)
        .unwrap_or_default()
        .contains("is not swapped in")
    {
        assert!(start.elapsed() < WAIT, "the server never dropped the load");
        std::thread::sleep(Duration::from_millis(20));
    }
    let now = c.ping().unwrap();
    assert_eq!(now.generation, before.generation, "{now:?}");
    assert_eq!(now.particle_count, before.particle_count, "{now:?}");
    // The next load is taken.
    let loaded = c.load_text(&keel_tests::free_particles(3)).unwrap();
    assert_eq!(loaded.particle_count, 3);
    let _ = std::fs::remove_file(&fifo);
    let _ = std::fs::remove_file(&log);
}
