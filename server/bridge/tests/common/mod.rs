//! Two "hosts" on one machine: host A is the default iceoryx2 domain, where the test's
//! real keel-server runs (started by keel-tests' harness); host B is another domain
//! (`KEEL_DOMAIN`), which sees nothing of A. A bridge per host, joined by real Zenoh on a
//! 127.0.0.1 port picked free at run time; the clients of host B are the real `keel` CLI
//! run with B's `KEEL_DOMAIN`.

#![allow(dead_code)]

use std::path::{Path, PathBuf};
use std::process::{Child, Command, Output, Stdio};
use std::sync::atomic::{AtomicU32, Ordering};
use std::time::{Duration, Instant};

use keel_proto::services::DOMAIN_ENV;

pub const WAIT: Duration = keel_tests::TIMEOUT;

pub fn bridge_bin() -> PathBuf {
    PathBuf::from(env!("CARGO_BIN_EXE_keel-bridge"))
}

/// A TCP port of 127.0.0.1 nobody listens on right now.
pub fn free_port() -> u16 {
    std::net::TcpListener::bind("127.0.0.1:0")
        .expect("binding a free port")
        .local_addr()
        .expect("its address")
        .port()
}

/// A domain no other test uses: another "host".
pub fn domain(tag: &str) -> String {
    static N: AtomicU32 = AtomicU32::new(0);
    format!(
        "{tag}{}x{}",
        std::process::id(),
        N.fetch_add(1, Ordering::Relaxed)
    )
}

/// A keel-bridge process, stopped (SIGTERM, then SIGKILL) when dropped; the files of its
/// domain's namespace go with it once nothing of that domain lives.
pub struct Bridge {
    pub child: Option<Child>,
    pub log: PathBuf,
    ns: String,
    domain: Option<String>,
}

impl Bridge {
    /// `keel-bridge --namespace NS ARGS...` in `domain` (None: the default one, host A).
    pub fn start(ns: &str, domain: Option<&str>, args: &[&str]) -> Bridge {
        let log = std::env::temp_dir().join(format!(
            "keel-test-bridge-{ns}-{}-{}.stderr",
            domain.unwrap_or("default"),
            rand_tag()
        ));
        let file = std::fs::File::create(&log).expect("creating the bridge's log");
        let mut cmd = Command::new(bridge_bin());
        cmd.args(["--namespace", ns])
            .args(args)
            .stdin(Stdio::null())
            .stderr(Stdio::from(file));
        match domain {
            Some(d) => cmd.env(DOMAIN_ENV, d),
            None => cmd.env_remove(DOMAIN_ENV),
        };
        let child = cmd.spawn().expect("starting keel-bridge");
        Bridge {
            child: Some(child),
            log,
            ns: ns.to_string(),
            domain: domain.map(str::to_string),
        }
    }

    pub fn pid(&self) -> u32 {
        self.child.as_ref().expect("running").id()
    }

    pub fn log(&self) -> String {
        std::fs::read_to_string(&self.log).unwrap_or_default()
    }

    /// SIGKILL: no chance to clean up.
    pub fn kill(&mut self) {
        if let Some(mut c) = self.child.take() {
            let _ = c.kill();
            let _ = c.wait();
        }
    }

    /// Waits for it to exit by itself; its status.
    pub fn wait_exit(&mut self) -> std::process::ExitStatus {
        let mut c = self.child.take().expect("running");
        let start = Instant::now();
        loop {
            if let Some(st) = c.try_wait().expect("waiting for the bridge") {
                return st;
            }
            if start.elapsed() > WAIT {
                let _ = c.kill();
                panic!("the bridge did not exit; its log: {}", self.log());
            }
            std::thread::sleep(Duration::from_millis(20));
        }
    }
}

fn rand_tag() -> u128 {
    static N: AtomicU32 = AtomicU32::new(0);
    (std::process::id() as u128) << 32 | N.fetch_add(1, Ordering::Relaxed) as u128
}

impl Drop for Bridge {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            keel_tests::signal(c.id(), "TERM");
            let start = Instant::now();
            while c.try_wait().ok().flatten().is_none() {
                if start.elapsed() > WAIT {
                    let _ = c.kill();
                    let _ = c.wait();
                    break;
                }
                std::thread::sleep(Duration::from_millis(20));
            }
        }
        if let Some(d) = &self.domain {
            remove_domain_files(&format!("keel-{d}.{}.", self.ns));
        }
        // A failing test shows what its bridges logged (the log goes with the bridge).
        if std::thread::panicking() {
            eprintln!(
                "keel-tests: the bridge of `{}` on host {} logged:\n{}",
                self.ns,
                self.domain.as_deref().unwrap_or("A"),
                self.log()
            );
        }
        let _ = std::fs::remove_file(&self.log);
    }
}

/// Removes a domain's files of a namespace (by their prefix) from /dev/shm and iceoryx2's
/// folders, as keel-tests' guard does for the default domain.
pub fn remove_domain_files(prefix: &str) {
    let tmp = keel_tests::iceoryx2_dir();
    let mut dirs: Vec<PathBuf> = vec!["/dev/shm".into(), tmp.clone()];
    dirs.push(tmp.join("services"));
    dirs.push(tmp.join("nodes"));
    if let Ok(rd) = std::fs::read_dir(tmp.join("nodes")) {
        dirs.extend(rd.flatten().map(|e| e.path()));
    }
    for d in dirs {
        let Ok(rd) = std::fs::read_dir(&d) else {
            continue;
        };
        for e in rd.flatten() {
            if e.file_name().to_string_lossy().starts_with(prefix) {
                let _ = std::fs::remove_file(e.path());
            }
        }
        if d.parent() == Some(tmp.join("nodes").as_path()) {
            let _ = std::fs::remove_dir(&d);
        }
    }
}

/// A pair of bridges over plain TCP (`--insecure`): A beside the server, B in `domain`.
pub fn insecure_pair(ns: &str, domain: &str) -> (Bridge, Bridge) {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    let a = Bridge::start(
        ns,
        None,
        &["--side", "server", "--listen", &ep, "--insecure"],
    );
    let b = Bridge::start(
        ns,
        Some(domain),
        &["--side", "client", "--connect", &ep, "--insecure"],
    );
    (a, b)
}

/// `keel --namespace NS --timeout T ARGS...` in `domain`, to its end.
pub fn keel_in(domain: &str, ns: &str, timeout: &str, args: &[&str]) -> Output {
    Command::new(keel_tests::keel_bin())
        .env(DOMAIN_ENV, domain)
        .args(["--namespace", ns, "--timeout", timeout])
        .args(args)
        .stdin(Stdio::null())
        .output()
        .expect("running keel")
}

/// `keel ...` in `domain`, in the background.
pub fn spawn_keel_in(domain: &str, ns: &str, args: &[&str], stdout: Stdio) -> Child {
    Command::new(keel_tests::keel_bin())
        .env(DOMAIN_ENV, domain)
        .args(["--namespace", ns, "--timeout", "20s"])
        .args(args)
        .stdin(Stdio::null())
        .stdout(stdout)
        .spawn()
        .expect("starting keel")
}

/// `keel status` in `domain` until it answers (the bridges join within seconds).
pub fn wait_remote_status(domain: &str, ns: &str) -> serde_json::Value {
    let start = Instant::now();
    loop {
        let o = keel_in(domain, ns, "20s", &["status"]);
        if o.status.success() {
            return serde_json::from_slice(&o.stdout).expect("status JSON");
        }
        assert!(
            start.elapsed() < WAIT * 2,
            "no answer through the bridges: {}",
            keel_tests::stderr(&o)
        );
        std::thread::sleep(Duration::from_millis(200));
    }
}

/// The JSON lines of a finished `keel watch`.
pub fn json_lines(o: &Output) -> Vec<serde_json::Value> {
    String::from_utf8_lossy(&o.stdout)
        .lines()
        .map(|l| serde_json::from_str(l).expect("a JSON line"))
        .collect()
}

pub fn write(dir: &Path, name: &str, text: &str) -> PathBuf {
    let p = dir.join(name);
    std::fs::write(&p, text).expect("writing a file");
    p
}
