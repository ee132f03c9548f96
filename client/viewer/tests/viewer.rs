//! The viewer's tests: the real `keel-viewer` window under Xvfb against the real server, a
//! mouse drag made with xdotool, and the result read back from the server's state. The X
//! harness (Xvfb, the viewer and its probe, xdotool) is keel-tests' `x11`.

use std::path::Path;
use std::time::{Duration, Instant};

use keel_tests::x11::*;
use keel_tests::*;
use serde_json::Value;

/// The keel-viewer binary cargo built for this package's tests.
const VIEWER: &str = env!("CARGO_BIN_EXE_keel-viewer");

const WAIT: Duration = TIMEOUT;

fn particle_on_line(tag: &str) -> Server {
    // The scene's own force is switched off: only the mouse moves the particle.
    Server::with_scene(
        tag,
        &scene("particle-on-line.toml"),
        &["--set", "effects.constant_forces.0.force=[0.0, 0.0, 0.0]"],
    )
}

#[test]
fn a_mouse_drag_in_the_viewer_pulls_the_particle_along_the_line_and_ends_on_release() {
    let Some(()) = tools() else { return };
    let x = Xvfb::start();
    let mut server = particle_on_line("view");
    let viewer = Viewer::start(&x, Path::new(VIEWER), &server.ns, None);
    let mut c = server.client();
    let s0 = c.wait_state(WAIT).expect("a state");
    assert_eq!(s0.particles[0].position, [0.0; 3], "at rest at the origin");

    // Grab the particle and pull it 250 px to the right: a spring to the cursor, in the
    // view plane (z = 0), so toward +x along the line.
    let p = viewer.particle_at(0);
    press_and_move(&x, &viewer, p, (p.0 + 250.0, p.1 + 40.0));
    let st = c
        .wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the viewer's drag reached the server");
    assert_eq!(st.rejected_drags, 0);
    let moved = c
        .wait_state_where(WAIT, |s| s.particles[0].position[0] > 0.5)
        .expect("the particle follows the cursor along x");
    let q = moved.particles[0];
    assert!(
        q.position[1].abs() < 1e-3,
        "the penalty holds it on the line although the cursor is below it: {q:?}"
    );
    assert_eq!(q.position[2], 0.0, "stays in its plane: {q:?}");
    let probe = viewer.wait_probe("the drag, held", |v| {
        v["dragging"] == 0 && v["hold"] == "held"
    });
    assert_eq!(probe["conn"], "connected");
    assert_eq!(
        probe["drag_kind"], "spring",
        "a plain drag is a mouse spring"
    );
    // The particle is drawn where it now is: to the right of where it was grabbed.
    let drawn = viewer.particle_at(0);
    assert!(drawn.0 > p.0 + 20.0, "drawn at {drawn:?}, grabbed at {p:?}");

    x.run("xdotool", &["mouseup", "1"]);
    c.wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("the release ends the drag");
    viewer.wait_probe("the release", |v| v["dragging"].is_null());

    // The server goes away: the viewer says so; a new server comes: it reconnects.
    server.signal("TERM");
    let _ = server.wait_exit();
    viewer.wait_probe("the lost server", |v| v["conn"] == "lost");
    let ns = server.ns.clone();
    drop(server);
    let server = Server::start_in(
        &ns,
        &[
            "--scene",
            scene("particle-on-line.toml").to_str().expect("utf-8"),
            "--set",
            "effects.constant_forces.0.force=[0.0, 0.0, 0.0]",
        ],
    );
    viewer.wait_probe("the reconnection", |v| {
        v["conn"] == "connected" && v["tick"].as_u64().is_some_and(|t| t > 0)
    });
    // And drags again through the new connection.
    let mut c2 = server.client();
    let p = viewer.particle_at(0);
    press_and_move(&x, &viewer, p, (p.0 + 100.0, p.1));
    c2.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("a drag after the reconnection");
    x.run("xdotool", &["mouseup", "1"]);
    c2.wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("released");
    // The clients and the viewer, which outlived the first server, go before the second:
    // its guard then finds no live process in the namespace and removes its files.
    drop(c2);
    drop(c);
    drop(viewer);
}

#[test]
fn dragging_the_cloth_with_shift_applies_a_constant_force_and_a_screenshot_shows_it() {
    let Some(()) = tools() else { return };
    let x = Xvfb::start();
    let server = Server::with_scene("viewcloth", &scene("cloth.toml"), &[]);
    let viewer = Viewer::start(&x, Path::new(VIEWER), &server.ns, None);
    let mut c = server.client();
    let topo = c.scene(WAIT).expect("the scene");
    let pinned: Vec<u32> = topo.pinned().collect();
    // The corner farthest from the pins hangs free.
    let corner = [0usize, 31, 32 * 31, 32 * 32 - 1]
        .into_iter()
        .find(|i| !pinned.contains(&(*i as u32)))
        .expect("a free corner");
    // Let it fall a little first, so the picture shows a draped cloth.
    let t0 = c.wait_stats(WAIT).expect("stats").tick;
    c.wait_stats_where(WAIT, |s| s.tick > t0 + 40)
        .expect("ticks");
    // Held still while the mouse aims (the swinging corner would leave the cursor behind),
    // and once the viewer draws the paused cloth: a paused server republishes its state with
    // the pause, before answering, and no other after it, so the view is still once it shows
    // that one.
    let paused = c.pause().expect("pause");
    let last = c
        .wait_state_where(WAIT, |s| s.header.steps == paused.steps)
        .expect("the paused state");
    viewer.wait_probe("the paused cloth", |v| v["tick"] == last.header.tick);

    let p = viewer.particle_at(corner);
    let aim_canvas = viewer.probe().map(|v| v["canvas"].clone());
    // No window manager gives the window the keyboard: focus it, or Shift goes nowhere.
    x.run("xdotool", &["windowfocus", "--sync", &viewer.window]);
    x.run("xdotool", &["keydown", "shift"]);
    press_and_move(&x, &viewer, p, (p.0 - 60.0, p.1 - 120.0));
    x.run("xdotool", &["keyup", "shift"]);
    c.wait_stats_where(WAIT, |s| s.active_drags == 1)
        .expect("the constant-force drag reached the server");
    let resumed = c.resume().expect("resume");
    // Particles are 10 px apart: the press grabs the corner or a neighbour of it.
    let near_corner = |i: u64| {
        let (r, c, cr, cc) = (i / 32, i % 32, corner as u64 / 32, corner as u64 % 32);
        r.abs_diff(cr) <= 2 && c.abs_diff(cc) <= 2
    };
    // Which particle the press grabbed, where the viewer saw the press, and where it drew
    // the grabbed particle and the corner: a failure seen once (2026-12-17) grabbed particle
    // 81, far from the corner, and its last probe did not say where the press was.
    let probe = viewer.wait_probe("a grabbed particle", |v| v["dragging"].is_u64());
    let at = |v: &Value| -> (f64, f64) {
        (
            v[0].as_f64().unwrap_or(f64::NAN),
            v[1].as_f64().unwrap_or(f64::NAN),
        )
    };
    let grabbed = probe["dragging"].as_u64().expect("a grabbed particle");
    let seen = at(&probe["pressed_at"]);
    let drawn = |i: u64| at(&probe["screen"][i as usize]);
    let why = format!(
        "pressed at {p:?} (window pixels), seen at {seen:?}; grabbed {grabbed} drawn at {:?}, \
         corner {corner} drawn at {:?}; canvas {} (at the aim: {aim_canvas:?})",
        drawn(grabbed),
        drawn(corner as u64),
        probe["canvas"]
    );
    assert!(
        (seen.0 - p.0).abs() <= 1.5 && (seen.1 - p.1).abs() <= 1.5,
        "the viewer saw the press elsewhere: {why}"
    );
    assert!(
        near_corner(grabbed),
        "the press grabbed a particle far from the corner: {why}"
    );
    assert_eq!(probe["conn"], "connected");
    assert_eq!(
        probe["drag_kind"], "force",
        "Shift makes it a constant force"
    );
    // The force pulls for 40 steps (2/3 s at 60 Hz), and the viewer draws the result.
    let pulled = c
        .wait_stats_where(WAIT, |s| s.steps >= resumed.steps + 40)
        .expect("steps under the force");
    viewer.wait_probe("the pulled cloth", |v| {
        v["tick"].as_u64().is_some_and(|t| t >= pulled.tick)
    });

    let shots = workspace_dir().join("target/viewer-shots");
    std::fs::create_dir_all(&shots).expect("the screenshot folder");
    let png = shots.join("cloth-drag.png");
    x.run("import", &["-window", "root", png.to_str().expect("utf-8")]);
    let bytes = std::fs::read(&png).expect("the screenshot");
    assert!(bytes.starts_with(b"\x89PNG\r\n\x1a\n"));
    // A drawn window, not a blank screen: a flat image compresses to almost nothing.
    assert!(bytes.len() > 20_000, "screenshot of {} bytes", bytes.len());

    x.run("xdotool", &["mouseup", "1"]);
    let st = c
        .wait_stats_where(WAIT, |s| s.active_drags == 0)
        .expect("the release ends the drag");
    assert_eq!(
        st.rejected_drags, 0,
        "the viewer's commands were all accepted"
    );
    assert_eq!(st.rejected_steps, 0, "the cloth survived the drag");
}

#[test]
fn the_viewer_draws_a_penalty_line_given_without_direction_and_survives_a_stop() {
    let Some(()) = tools() else { return };
    let x = Xvfb::start();
    // The shipped particle-on-line without its direction (the scene format's default, the x
    // axis) and under a name no file in scenes/ has: the line can only come from the wire.
    let text = std::fs::read_to_string(scene("particle-on-line.toml"))
        .expect("the scene")
        .replace("direction = [1.0, 0.0, 0.0]\n", "")
        .replace("name = \"particle-on-line\"", "name = \"unaimed\"");
    assert!(!text.contains("\ndirection"), "{text}");
    let ns = namespace("viewnodir");
    let path = scene_file(&ns, &text);
    let server = Server::start_in(&ns, &["--scene", path.to_str().expect("utf-8")]);
    let mut viewer = Viewer::start(&x, Path::new(VIEWER), &server.ns, None);
    let probe = viewer.wait_probe("the penalty line", |v| v["penalty_line"].is_object());
    let line = &probe["penalty_line"];
    let v3 = |v: &Value| -> Vec<f64> {
        let a = v.as_array().expect("three numbers");
        a.iter().map(|x| x.as_f64().expect("a number")).collect()
    };
    assert_eq!(v3(&line["direction"]), [1.0, 0.0, 0.0], "{line}");
    assert_eq!(v3(&line["point"]), [0.0, 0.0, 0.0], "{line}");
    assert_eq!(line["k"].as_f64(), Some(1e9), "{line}");

    // Stopped and continued, the viewer is still connected and follows the ticks.
    let mut c = server.client();
    let pid = viewer.child.id();
    signal(pid, "STOP");
    let t = c.wait_stats(WAIT).expect("stats").tick;
    c.wait_stats_where(WAIT, |s| s.tick >= t + 30)
        .expect("ticks while the viewer is stopped");
    signal(pid, "CONT");
    viewer.wait_probe("ticks after SIGCONT", |v| {
        v["conn"] == "connected" && v["tick"].as_u64().is_some_and(|k| k > t + 30)
    });
    assert!(
        viewer.child.try_wait().expect("the viewer").is_none(),
        "the viewer still runs after SIGCONT"
    );
    // A server restarted in the namespace with another scene starts again at generation 1:
    // the old scene's line goes (keyed by the generation alone, it stayed on the cloth, and
    // so did the camera; found from outside).
    c.shutdown().expect("shutdown");
    drop(c);
    let mut server = server;
    assert!(server.wait_exit().success());
    let _cloth = Server::start_in(&ns, &[]);
    let p = viewer.wait_probe("the restarted server's cloth", |v| {
        v["conn"] == "connected" && v["screen"].as_array().is_some_and(|s| s.len() == 1024)
    });
    assert!(p["penalty_line"].is_null(), "{}", p["penalty_line"]);
    // Ctrl-C closes it.
    signal(pid, "INT");
    let start = Instant::now();
    let status = loop {
        if let Some(st) = viewer.child.try_wait().expect("the viewer") {
            break st;
        }
        assert!(start.elapsed() < WAIT, "the viewer ignored SIGINT");
        std::thread::sleep(Duration::from_millis(20));
    };
    eprintln!("keel-viewer after SIGINT: {status:?}");
    let _ = std::fs::remove_file(&path);
}

/// A server without room for the viewer's state subscriber (every `state` slot taken) is
/// said to be full, not gone ("the server went away", found from outside), and the viewer
/// connects by itself once a slot is free.
#[test]
fn a_full_server_is_shown_full_and_the_viewer_connects_once_there_is_room() {
    let Some(()) = tools() else { return };
    let x = Xvfb::start();
    let server = particle_on_line("viewfull");
    let mut holders = Vec::new();
    while holders.len() < keel_proto::services::MAX_SUBSCRIBERS {
        let mut c = server.client();
        c.subscribe_state().expect("a state slot");
        holders.push(c);
    }
    let viewer = Viewer::start(&x, Path::new(VIEWER), &server.ns, None);
    viewer.wait_probe("the full server", |v| v["conn"] == "full");
    holders.pop();
    viewer.wait_probe("the connection once a slot is free", |v| {
        v["conn"] == "connected" && v["tick"].as_u64().is_some_and(|t| t > 0)
    });
    drop(holders);
    drop(viewer);
}

/// A drag the server refuses (a mouse spring stiffer than its `--max-drag-stiffness`) is
/// drawn as not held, not as taken: the probe says "not held" while the gesture goes on, and
/// the server holds nothing and counts the refusal.
#[test]
fn a_drag_the_server_refuses_is_shown_not_held() {
    let Some(()) = tools() else { return };
    let x = Xvfb::start();
    // The viewer's springs start at 1e4/s^2.
    let server = Server::with_scene(
        "viewrefuse",
        &scene("particle-on-line.toml"),
        &[
            "--set",
            "effects.constant_forces.0.force=[0.0, 0.0, 0.0]",
            "--max-drag-stiffness",
            "100",
        ],
    );
    let viewer = Viewer::start(&x, Path::new(VIEWER), &server.ns, None);
    let mut c = server.client();
    c.wait_state(WAIT).expect("a state");
    let p = viewer.particle_at(0);
    press_and_move(&x, &viewer, p, (p.0 + 150.0, p.1));
    let st = c
        .wait_stats_where(WAIT, |s| {
            s.rejected_drags_by[keel_proto::refusal::STIFFNESS_OUT_OF_RANGE as usize] > 0
        })
        .expect("the server refuses the viewer's spring");
    assert_eq!(st.active_drags, 0, "nothing held: {st:?}");
    let probe = viewer.wait_probe("the refused drag", |v| {
        v["dragging"] == 0 && v["hold"] == "not held"
    });
    assert_eq!(probe["drag_kind"], "spring");
    x.run("xdotool", &["mouseup", "1"]);
    viewer.wait_probe("the release", |v| {
        v["dragging"].is_null() && v["hold"].is_null()
    });
    drop(viewer);
}

/// A probe path that cannot be written and a scenes directory that is not one are said
/// before the window opens (exit status 2), not silently ignored: no X server is needed.
#[test]
fn a_bad_probe_path_or_scenes_directory_is_named_before_the_window_opens() {
    for (args, says) in [
        (
            ["--probe", "/nonexistent-keel-dir/probe.json"],
            "--probe /nonexistent-keel-dir/probe.json: cannot write it",
        ),
        (
            ["--scenes", "/nonexistent-keel-dir"],
            "--scenes /nonexistent-keel-dir: not a directory",
        ),
    ] {
        let out = std::process::Command::new(VIEWER)
            .args(args)
            .env_remove("DISPLAY")
            .env_remove("WAYLAND_DISPLAY")
            .output()
            .expect("the viewer runs");
        let err = String::from_utf8_lossy(&out.stderr);
        assert_eq!(out.status.code(), Some(2), "{args:?}: {err}");
        assert!(err.contains(says), "{args:?}: {err}");
    }
}
