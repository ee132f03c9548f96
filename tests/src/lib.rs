//! keel-tests: integration tests of the real binaries over real iceoryx2 (`tests/`), and this
//! lib, their harness, shared with the viewer's tests (`client/viewer/tests/`): it starts the
//! real `keel-server` and `keel` binaries, each test under its own namespace.
//!
//! Finding the binaries: a package's integration tests see only its own binaries
//! (`CARGO_BIN_EXE_*`), so the harness runs one `cargo build --workspace --bin keel-server
//! --bin keel` per test process, in the profile of the test run (`test`, or `release` under
//! `cargo test --release`), and takes them from the target directory next to the test
//! executable: `<target>/<profile dir>/deps/<test>` -> `<target>/<profile dir>`. After `cargo
//! test --workspace` it is a no-op but for linking `keel` once: same packages selected, so the
//! same features, and the same profile, so the same artifacts (a `-p` subset or the `dev`
//! profile would build the whole dependency tree a second time). The `cargo` that runs the
//! tests is `env!("CARGO")`; `CARGO_TARGET_DIR` is honoured because the inner cargo inherits
//! the environment.

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::sync::OnceLock;
use std::time::{Duration, Instant};

use iceoryx2::prelude::*;
use keel_client::Client;

pub mod x11;

/// Generous: the machine may be loaded; tests measure ticks, not wall time.
pub const TIMEOUT: Duration = Duration::from_secs(30);

fn bin_dir() -> &'static PathBuf {
    static DIR: OnceLock<PathBuf> = OnceLock::new();
    DIR.get_or_init(|| {
        let exe = std::env::current_exe().expect("the test executable's path");
        let dir = exe
            .parent()
            .and_then(Path::parent)
            .expect("<target>/<profile>/deps/<test>")
            .to_path_buf();
        let release = dir.file_name().is_some_and(|n| n == "release");
        let mut cmd = Command::new(option_env!("CARGO").unwrap_or("cargo"));
        cmd.current_dir(workspace_dir()).args([
            "build",
            "--workspace",
            "--bin",
            "keel-server",
            "--bin",
            "keel",
            "--profile",
            if release { "release" } else { "test" },
        ]);
        let status = cmd.status().expect("running cargo build for the binaries");
        assert!(
            status.success(),
            "cargo build of keel-server and keel failed"
        );
        dir
    })
}

/// The `keel-viewer` binary, built as [`bin_dir`] builds the others (once per test process),
/// for tests of packages other than the viewer's (a viewer on another host, the bridge's).
pub fn viewer_bin() -> PathBuf {
    static BUILT: OnceLock<PathBuf> = OnceLock::new();
    BUILT
        .get_or_init(|| {
            let dir = bin_dir();
            let release = dir.file_name().is_some_and(|n| n == "release");
            let status = Command::new(option_env!("CARGO").unwrap_or("cargo"))
                .current_dir(workspace_dir())
                // With the viewer's own test target: a build of the binary alone resolves the
                // dependencies' features without the dev-dependencies' (cargo's resolver 2),
                // so after `cargo test --workspace` it rebuilt egui and its tree (54 s of a CI
                // run); with a test target selected they are those of the test build, and
                // there it is already built.
                .args([
                    "build",
                    "--workspace",
                    "--bin",
                    "keel-viewer",
                    "--test",
                    "viewer",
                    "--profile",
                ])
                .arg(if release { "release" } else { "test" })
                .status()
                .expect("running cargo build for keel-viewer");
            assert!(status.success(), "cargo build of keel-viewer failed");
            dir.join("keel-viewer")
        })
        .clone()
}

pub fn server_bin() -> PathBuf {
    bin_dir().join("keel-server")
}

pub fn keel_bin() -> PathBuf {
    bin_dir().join("keel")
}

/// The workspace's root folder.
pub fn workspace_dir() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .parent()
        .expect("keel-tests sits in the workspace")
        .to_path_buf()
}

/// A scene of the workspace's `scenes/` folder.
pub fn scene(name: &str) -> PathBuf {
    workspace_dir().join("scenes").join(name)
}

/// A namespace no other test (or test run) uses.
pub fn namespace(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "t-{tag}-{}-{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A scene written to a temporary file (the server takes a path).
pub fn scene_file(ns: &str, text: &str) -> PathBuf {
    let p = std::env::temp_dir().join(format!("keel-test-{ns}.toml"));
    std::fs::write(&p, text).expect("writing a scene file");
    p
}

/// Free particles on the x axis, no effects at all: a force is all that moves them.
pub fn free_particles(n: usize) -> String {
    let mut s = String::from(
        "name = \"free\"\n[integrator]\nmethod = \"implicit-euler\"\ndt = 0.016666666666666666\n",
    );
    for i in 0..n {
        s += &format!("[[particles]]\nposition = [{i}.0, 0.0, 0.0]\nmass = 1.0\n");
    }
    s
}

/// Removes every file of a namespace from /dev/shm and iceoryx2's folders when dropped, so a
/// test leaves nothing behind however it ends (a panic unwinds through it), once no process
/// of the namespace lives (else it leaves them: they are in use). [`Server`] holds one and
/// drops it after its server has exited.
pub struct NamespaceGuard {
    pub ns: String,
}

impl NamespaceGuard {
    pub fn new(ns: &str) -> Self {
        NamespaceGuard { ns: ns.to_string() }
    }
}

impl Drop for NamespaceGuard {
    fn drop(&mut self) {
        match live_nodes(&self.ns) {
            0 => remove_namespace(&self.ns),
            // Another process of the namespace still runs (a viewer that outlives its first
            // server, to reconnect to the next): its files are its own, left to it and to
            // the guard of the next server.
            n => eprintln!(
                "keel-tests: namespace `{}` still has {n} live iceoryx2 node(s): its files stay",
                self.ns
            ),
        }
    }
}

/// The namespace's iceoryx2 nodes whose process lives (a killed process's node is dead).
pub fn live_nodes(ns: &str) -> usize {
    let Ok(ns) = keel_client::proto::Namespace::new(ns) else {
        return 0;
    };
    let mut alive = 0;
    let _ = Node::<ipc::Service>::list(&ns.config(), |state| {
        if let NodeState::Alive(_) = state {
            alive += 1;
        }
        CallbackProgression::Continue
    });
    alive
}

/// Deletes what [`leftovers`] finds for the namespace, and the node folders that held it.
pub fn remove_namespace(ns: &str) {
    let nodes = iceoryx2_dir().join("nodes");
    for f in leftovers(ns) {
        let p = Path::new(&f);
        let _ = std::fs::remove_file(p);
        // iceoryx2 keeps a node's files in nodes/<node id>/, one node (so one namespace) per
        // folder: it goes once empty (remove_dir refuses a folder that is not).
        if let Some(dir) = p.parent().filter(|d| d.parent() == Some(nodes.as_path())) {
            let _ = std::fs::remove_dir(dir);
        }
    }
}

/// iceoryx2's folder under the temp directory (its default config).
pub fn iceoryx2_dir() -> PathBuf {
    std::env::temp_dir().join("iceoryx2")
}

pub struct Server {
    pub ns: String,
    child: Option<Child>,
    /// Last: the files go once the server has.
    _guard: NamespaceGuard,
}

impl Server {
    /// Starts `keel-server run` with these arguments under a fresh namespace and waits until
    /// it answers.
    pub fn start(tag: &str, args: &[&str]) -> Server {
        let ns = namespace(tag);
        Self::start_in(&ns, args)
    }

    pub fn start_in(ns: &str, args: &[&str]) -> Server {
        Self::start_with_stderr(ns, args, Stdio::inherit())
    }

    /// As [`Server::start`], with the server's stderr written to a file (returned), for tests
    /// that check what the server logs.
    pub fn start_logged(tag: &str, args: &[&str]) -> (Server, PathBuf) {
        let ns = namespace(tag);
        let log = std::env::temp_dir().join(format!("keel-test-{ns}.stderr"));
        let file = std::fs::File::create(&log).expect("creating the server's log file");
        (Self::start_with_stderr(&ns, args, Stdio::from(file)), log)
    }

    fn start_with_stderr(ns: &str, args: &[&str], stderr: Stdio) -> Server {
        let child = Command::new(server_bin())
            .args(["run", "--namespace", ns])
            .args(args)
            .stdin(Stdio::null())
            .stderr(stderr)
            .spawn()
            .expect("starting keel-server");
        let s = Server {
            ns: ns.to_string(),
            child: Some(child),
            _guard: NamespaceGuard::new(ns),
        };
        // Ready when a client gets an answer.
        s.client();
        s
    }

    pub fn with_scene(tag: &str, scene: &Path, extra: &[&str]) -> Server {
        let path = scene.to_str().expect("a UTF-8 path");
        let mut args = vec!["--scene", path];
        args.extend_from_slice(extra);
        Self::start(tag, &args)
    }

    pub fn client(&self) -> Client {
        Client::connect(&self.ns, TIMEOUT).expect("connecting to the test server")
    }

    /// Runs `keel --namespace NS ARGS...` to its end.
    pub fn keel(&self, args: &[&str]) -> Output {
        Command::new(keel_bin())
            .args(["--namespace", &self.ns, "--timeout", "20s"])
            .args(args)
            .stdin(Stdio::null())
            .output()
            .expect("running keel")
    }

    /// Starts `keel --namespace NS ARGS...` in the background.
    pub fn spawn_keel(&self, args: &[&str], stdout: Stdio) -> Child {
        Command::new(keel_bin())
            .args(["--namespace", &self.ns, "--timeout", "20s"])
            .args(args)
            .stdin(Stdio::null())
            .stdout(stdout)
            .spawn()
            .expect("starting keel")
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("running").id()
    }

    /// Sends a signal by name (TERM, KILL, STOP, CONT) to the server.
    pub fn signal(&self, sig: &str) {
        signal(self.pid(), sig);
    }

    /// Waits for the server to exit (after a signal or shutdown); its exit status.
    pub fn wait_exit(&mut self) -> std::process::ExitStatus {
        let mut child = self.child.take().expect("running");
        let start = Instant::now();
        loop {
            if let Some(st) = child.try_wait().expect("waiting for the server") {
                return st;
            }
            if start.elapsed() > TIMEOUT {
                let _ = child.kill();
                panic!("the server did not exit");
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

impl Drop for Server {
    /// Stops the server (SIGTERM; SIGKILL if it is not gone within [`TIMEOUT`]), then the
    /// guard removes the namespace's files, also when the test failed. A server that had to
    /// be killed fails the test, unless it is failing already.
    fn drop(&mut self) {
        let Some(mut child) = self.child.take() else {
            return;
        };
        let _ = Command::new("kill")
            .args(["-TERM", &child.id().to_string()])
            .status();
        let start = Instant::now();
        let mut killed = false;
        while child.try_wait().ok().flatten().is_none() {
            if start.elapsed() > TIMEOUT {
                let _ = child.kill();
                let _ = child.wait();
                killed = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if killed && !std::thread::panicking() {
            panic!("the server of `{}` did not stop on SIGTERM", self.ns);
        }
    }
}

pub fn signal(pid: u32, sig: &str) {
    let ok = Command::new("kill")
        .args([&format!("-{sig}"), &pid.to_string()])
        .status()
        .expect("running kill")
        .success();
    assert!(ok, "kill -{sig} {pid} failed");
}

pub fn stderr(o: &Output) -> String {
    String::from_utf8_lossy(&o.stderr).into_owned()
}

/// Files under /dev/shm and the iceoryx2 temp folder (its sockets, nodes/, nodes/<id>/,
/// services/) that belong to the namespace.
pub fn leftovers(ns: &str) -> Vec<String> {
    let prefix = format!("keel.{ns}.");
    let mut out = Vec::new();
    let mut scan = |dir: &Path| {
        let Ok(rd) = std::fs::read_dir(dir) else {
            return;
        };
        for e in rd.flatten() {
            let name = e.file_name().to_string_lossy().into_owned();
            if name.starts_with(&prefix) {
                out.push(e.path().display().to_string());
            }
        }
    };
    scan(Path::new("/dev/shm"));
    let tmp = iceoryx2_dir();
    // The folder itself holds the event services' sockets (`.event`).
    scan(&tmp);
    for sub in ["nodes", "services"] {
        scan(&tmp.join(sub));
    }
    if let Ok(rd) = std::fs::read_dir(tmp.join("nodes")) {
        for e in rd.flatten() {
            scan(&e.path());
        }
    }
    out
}

/// Waits until the server's steps stop: two stats 20 ticks apart with the same step count
/// (a cut `step` stops at the server's next tick). The stats where they stopped, or, as the
/// error, the step count when they still ran 2000 ticks past `from_tick`.
pub fn steps_stop(c: &mut Client, from_tick: u64) -> Result<keel_proto::Stats, u64> {
    let mut a = c.wait_stats(TIMEOUT).expect("stats");
    loop {
        let b = c
            .wait_stats_where(TIMEOUT, |s| s.tick >= a.tick + 20)
            .expect("the server ticks on");
        if b.steps == a.steps {
            return Ok(b);
        }
        if b.tick > from_tick + 2000 {
            return Err(b.steps);
        }
        a = b;
    }
}

/// Another client of the namespace sending a refused drag command (a particle index out of
/// any scene's range) every 5 ms, on a thread of its own, until stopped: its refusals count
/// in every tick's stats.
pub struct Spammer {
    stop: std::sync::Arc<std::sync::atomic::AtomicBool>,
    thread: Option<std::thread::JoinHandle<u64>>,
}

impl Spammer {
    pub fn start(ns: &str) -> Spammer {
        let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
        let (ns, flag) = (ns.to_string(), stop.clone());
        let thread = std::thread::spawn(move || {
            let mut c = Client::connect(&ns, TIMEOUT).expect("the spammer connects");
            let bad = keel_proto::DragCommand {
                action: keel_proto::action::START,
                kind: keel_proto::drag_kind::FORCE,
                particle: 1_000_000_000,
                ..Default::default()
            };
            let mut sent = 0u64;
            while !flag.load(Ordering::Relaxed) {
                if c.send_drag_command(bad).is_err() {
                    break; // the server went
                }
                sent += 1;
                std::thread::sleep(Duration::from_millis(5));
            }
            sent
        });
        Spammer {
            stop,
            thread: Some(thread),
        }
    }

    /// Stops it; the commands it sent.
    pub fn stop(mut self) -> u64 {
        self.stop.store(true, Ordering::Relaxed);
        self.thread
            .take()
            .map_or(0, |t| t.join().expect("the spammer"))
    }
}

impl Drop for Spammer {
    fn drop(&mut self) {
        self.stop.store(true, Ordering::Relaxed);
    }
}
