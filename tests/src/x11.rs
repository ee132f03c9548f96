//! The viewer's harness, shared by the viewer's tests (client/viewer/tests/viewer.rs) and the
//! bridge's (a viewer on another host): the real `keel-viewer` window under a private Xvfb,
//! mouse drags made with xdotool.
//!
//! Needs Xvfb, xdotool and ImageMagick's `import` (.ci/run installs them). Without them
//! [`tools`] says to skip, except in CI (CI=true), where that is a failure.
//!
//! Where to press: the viewer runs with `--probe FILE` and writes there where it draws each
//! particle (window coordinates), whether it is connected and what it drags.

use std::io::{BufRead, BufReader};
use std::path::{Path, PathBuf};
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

use keel_client::proto::services::DOMAIN_ENV;
use serde_json::Value;

use crate::TIMEOUT;

fn have(tool: &str) -> bool {
    Command::new("sh")
        .args(["-c", &format!("command -v {tool}")])
        .stdout(Stdio::null())
        .status()
        .is_ok_and(|s| s.success())
}

/// None (skip) when the X tools are missing outside CI.
pub fn tools() -> Option<()> {
    let missing: Vec<&str> = ["Xvfb", "xdotool", "import"]
        .into_iter()
        .filter(|t| !have(t))
        .collect();
    if missing.is_empty() {
        return Some(());
    }
    assert!(
        std::env::var("CI").ok().as_deref() != Some("true"),
        "{missing:?} missing: in CI the viewer tests must run (.ci/run installs them)"
    );
    eprintln!(
        "SKIPPED: {missing:?} not installed; `apt-get install xvfb xdotool imagemagick \
         libgl1-mesa-dri` to run the viewer tests"
    );
    None
}

/// A private X server; `-displayfd` picks a free display, so tests can run side by side.
pub struct Xvfb {
    child: Child,
    pub display: String,
}

impl Xvfb {
    pub fn start() -> Xvfb {
        let mut child = Command::new("Xvfb")
            .args([
                "-screen",
                "0",
                "1280x800x24",
                "-nolisten",
                "tcp",
                "-displayfd",
                "1",
            ])
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::null())
            .spawn()
            .expect("starting Xvfb");
        // It prints the display number once it accepts clients (slow on a loaded machine).
        let mut line = String::new();
        BufReader::new(child.stdout.take().expect("piped"))
            .read_line(&mut line)
            .expect("reading Xvfb's display number");
        let n = line.trim();
        assert!(
            !n.is_empty() && n.bytes().all(|b| b.is_ascii_digit()),
            "Xvfb gave no display number: {line:?}"
        );
        Xvfb {
            child,
            display: format!(":{n}"),
        }
    }

    /// Runs an X tool on this display.
    pub fn run(&self, prog: &str, args: &[&str]) -> String {
        let out = Command::new(prog)
            .args(args)
            .env("DISPLAY", &self.display)
            .stdin(Stdio::null())
            .output()
            .unwrap_or_else(|e| panic!("running {prog}: {e}"));
        assert!(
            out.status.success(),
            "{prog} {args:?}: {}",
            String::from_utf8_lossy(&out.stderr)
        );
        String::from_utf8_lossy(&out.stdout).into_owned()
    }
}

impl Drop for Xvfb {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
    }
}

pub struct Viewer {
    pub child: Child,
    probe: PathBuf,
    pub window: String,
}

impl Viewer {
    /// The viewer `bin` on `x`'s display, in namespace `ns` of `domain`'s host (None: the
    /// default domain; `KEEL_DOMAIN` otherwise), writing its probe.
    pub fn start(x: &Xvfb, bin: &Path, ns: &str, domain: Option<&str>) -> Viewer {
        let probe = std::env::temp_dir().join(format!("keel-viewer-probe-{ns}.json"));
        let _ = std::fs::remove_file(&probe);
        let mut cmd = Command::new(bin);
        cmd.args(["--namespace", ns, "--size", "1100x720", "--probe"])
            .arg(&probe)
            .env("DISPLAY", &x.display)
            .stdin(Stdio::null());
        match domain {
            Some(d) => cmd.env(DOMAIN_ENV, d),
            None => cmd.env_remove(DOMAIN_ENV),
        };
        let child = cmd.spawn().expect("starting keel-viewer");
        // No window manager: the window sits at the origin, its client area is the window.
        let title = format!("^keel-viewer: {ns}$");
        let window = x
            .run(
                "xdotool",
                &["search", "--sync", "--onlyvisible", "--name", &title],
            )
            .lines()
            .next()
            .expect("the viewer's window id")
            .to_string();
        Viewer {
            child,
            probe,
            window,
        }
    }

    pub fn probe(&self) -> Option<Value> {
        let text = std::fs::read_to_string(&self.probe).ok()?;
        serde_json::from_str(&text).ok()
    }

    pub fn wait_probe(&self, what: &str, pred: impl Fn(&Value) -> bool) -> Value {
        let start = Instant::now();
        loop {
            if let Some(v) = self.probe().filter(|v| pred(v)) {
                return v;
            }
            assert!(
                start.elapsed() < TIMEOUT,
                "the viewer never showed {what}; last probe {:?}",
                self.probe()
            );
            std::thread::sleep(Duration::from_millis(50));
        }
    }

    /// Where particle `i` is drawn, in window pixels.
    pub fn particle_at(&self, i: usize) -> (f64, f64) {
        let v = self.wait_probe("the particles", |v| {
            v["conn"] == "connected" && v["screen"].as_array().is_some_and(|s| s.len() > i)
        });
        let p = &v["screen"][i];
        (p[0].as_f64().expect("x"), p[1].as_f64().expect("y"))
    }
}

impl Drop for Viewer {
    fn drop(&mut self) {
        let _ = self.child.kill();
        let _ = self.child.wait();
        let _ = std::fs::remove_file(&self.probe);
    }
}

/// Presses at `from` (window pixels), moves to `to` in steps, and leaves the button down. Paced
/// like a hand (about 0.6 s in all): the probe does not show the pointer, so there is no event
/// to wait for between the motions.
pub fn press_and_move(x: &Xvfb, v: &Viewer, from: (f64, f64), to: (f64, f64)) {
    let at = |p: (f64, f64)| [format!("{:.0}", p.0), format!("{:.0}", p.1)];
    let [fx, fy] = at(from);
    x.run("xdotool", &["mousemove", "--window", &v.window, &fx, &fy]);
    std::thread::sleep(Duration::from_millis(200));
    x.run("xdotool", &["mousedown", "1"]);
    std::thread::sleep(Duration::from_millis(100));
    for k in 1..=10 {
        let s = k as f64 / 10.0;
        let [tx, ty] = at((from.0 + (to.0 - from.0) * s, from.1 + (to.1 - from.1) * s));
        x.run("xdotool", &["mousemove", "--window", &v.window, &tx, &ty]);
        std::thread::sleep(Duration::from_millis(30));
    }
}
