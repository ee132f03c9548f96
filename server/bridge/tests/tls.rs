//! Access control: the bridges over Zenoh's TLS transport with mutual authentication,
//! certificates made here with rcgen. A bridge with a certificate of the right authority gets
//! the services; one whose certificate another authority signed is refused by the server's
//! bridge, and the server sees no command from it.

mod common;

use std::path::{Path, PathBuf};
use std::process::{Child, Stdio};
use std::time::Duration;

use common::*;
use keel_client::proto::Stats;
use keel_client::Client;
use keel_tests::{free_particles, namespace, scene_file, stderr, Server};
use rcgen::{BasicConstraints, CertificateParams, CertifiedIssuer, DnType, IsCa, KeyPair};

/// A certificate authority's PEM, and a certificate (for `localhost` and 127.0.0.1) with its
/// key signed by it, written to `dir` as `NAME-ca.pem`, `NAME.pem`, `NAME-key.pem`.
struct Pki {
    ca: PathBuf,
    cert: PathBuf,
    key: PathBuf,
}

fn authority(dir: &Path, name: &str) -> (CertifiedIssuer<'static, KeyPair>, PathBuf) {
    let mut p = CertificateParams::new(Vec::<String>::new()).unwrap();
    p.is_ca = IsCa::Ca(BasicConstraints::Unconstrained);
    p.distinguished_name
        .push(DnType::CommonName, format!("keel test CA {name}"));
    let ca = CertifiedIssuer::self_signed(p, KeyPair::generate().unwrap()).unwrap();
    let path = write(dir, &format!("{name}-ca.pem"), &ca.pem());
    (ca, path)
}

fn host_cert(
    dir: &Path,
    name: &str,
    ca: &CertifiedIssuer<'static, KeyPair>,
    ca_path: &Path,
) -> Pki {
    let key = KeyPair::generate().unwrap();
    let mut p =
        CertificateParams::new(vec!["localhost".to_string(), "127.0.0.1".to_string()]).unwrap();
    p.distinguished_name
        .push(DnType::CommonName, format!("keel host {name}"));
    let cert = p.signed_by(&key, ca).unwrap();
    Pki {
        ca: ca_path.to_path_buf(),
        cert: write(dir, &format!("{name}.pem"), &cert.pem()),
        key: write(dir, &format!("{name}-key.pem"), &key.serialize_pem()),
    }
}

fn tls_args<'a>(side: &'a str, how: &'a str, ep: &'a str, p: &'a Pki) -> Vec<&'a str> {
    vec![
        "--side",
        side,
        how,
        ep,
        "--tls-cert",
        p.cert.to_str().unwrap(),
        "--tls-key",
        p.key.to_str().unwrap(),
        "--tls-ca",
        p.ca.to_str().unwrap(),
    ]
}

/// A 50 N drag of particle 0 for 2 s from `domain`'s host, in the background: a host that
/// may not drag tries it.
fn try_drag(domain: &str, ns: &str) -> Child {
    spawn_keel_in(
        domain,
        ns,
        &[
            "drag",
            "--particle",
            "0",
            "--force",
            "50,0,0",
            "--for",
            "2s",
        ],
        Stdio::null(),
    )
}

/// Since `before` the server took no command at all (nothing held, refused or paused) and
/// its free particle has not moved; `drag` (a [`try_drag`]) is ended first.
fn nothing_reached(c: &mut Client, before: &Stats, mut drag: Child) {
    let _ = drag.kill();
    let _ = drag.wait();
    let after = c
        .wait_stats_where(WAIT, |s| s.tick >= before.tick + 10)
        .unwrap();
    assert_eq!(after.paused, 0, "{after:?}");
    assert_eq!(after.active_drags, 0, "{after:?}");
    assert_eq!(
        after.rejected_drags, before.rejected_drags,
        "no drag command reached the server"
    );
    assert_eq!(after.rejected_controls, before.rejected_controls);
    let s = c.wait_state(WAIT).unwrap();
    assert_eq!(s.particles[0].velocity, [0.0; 3], "no force reached it");
}

/// A 50 N drag of particle 0 for 300 ms from `domain`'s host, which the server must feel.
fn drag_reaches_the_server(domain: &str, ns: &str, c: &mut Client) {
    let o = keel_in(
        domain,
        ns,
        "20s",
        &[
            "drag",
            "--particle",
            "0",
            "--force",
            "50,0,0",
            "--for",
            "300ms",
        ],
    );
    assert!(o.status.success(), "{}", stderr(&o));
    let s = c
        .wait_state_where(WAIT, |s| s.particles[0].velocity[0] > 0.0)
        .unwrap();
    assert!(s.particles[0].velocity[0] > 0.0);
}

/// A server with one free particle, a directory for certificates, the lab's authority and
/// host A's certificate (for the server's bridge), which each test starts from.
struct Lab {
    server: Server,
    dir: PathBuf,
    ca: CertifiedIssuer<'static, KeyPair>,
    ca_path: PathBuf,
    a_pki: Pki,
}

fn lab(tag: &str) -> Lab {
    let server = Server::with_scene(
        tag,
        &scene_file(&namespace(&format!("{tag}-scene")), &free_particles(1)),
        &[],
    );
    let dir = std::env::temp_dir().join(format!("keel-test-pki-{}", server.ns));
    std::fs::create_dir_all(&dir).unwrap();
    let (ca, ca_path) = authority(&dir, "lab");
    let a_pki = host_cert(&dir, "a", &ca, &ca_path);
    Lab {
        server,
        dir,
        ca,
        ca_path,
        a_pki,
    }
}

#[test]
fn mutual_tls_lets_the_right_certificate_in_and_refuses_another() {
    let Lab {
        server,
        dir,
        ca,
        ca_path,
        a_pki,
    } = lab("rtls");
    let (other_ca, other_path) = authority(&dir, "other");
    let b_pki = host_cert(&dir, "b", &ca, &ca_path);
    // An intruder trusts the lab's CA but holds a certificate of another authority.
    let mut intruder = host_cert(&dir, "intruder", &other_ca, &other_path);
    intruder.ca = ca_path.clone();

    let port = free_port();
    let listen = format!("tls/127.0.0.1:{port}");
    let connect = format!("tls/localhost:{port}");
    let _a = Bridge::start(
        &server.ns,
        None,
        &tls_args("server", "--listen", &listen, &a_pki),
    );
    let b = domain("tlsb");
    let _bb = Bridge::start(
        &server.ns,
        Some(&b),
        &tls_args("client", "--connect", &connect, &b_pki),
    );
    let status = wait_remote_status(&b, &server.ns);
    assert_eq!(status["particle_count"], 1, "{status}");

    let mut c = server.client();
    let before = c.wait_stats(WAIT).unwrap();
    let x = domain("tlsx");
    let mut intr = Bridge::start(
        &server.ns,
        Some(&x),
        &tls_args("client", "--connect", &connect, &intruder),
    );
    // Its clients find nobody answering, and their drags go nowhere.
    let o = keel_in(&x, &server.ns, "3s", &["status"]);
    assert!(!o.status.success(), "the intruder got an answer");
    let drag = try_drag(&x, &server.ns);
    std::thread::sleep(Duration::from_secs(2));
    nothing_reached(&mut c, &before, drag);
    // It kept trying: refused by the handshake, not crashed.
    assert!(
        intr.child.as_mut().unwrap().try_wait().unwrap().is_none(),
        "the intruder's bridge exited: {}",
        intr.log()
    );
    drop(intr);

    // The lab's host still works, a drag included.
    drag_reaches_the_server(&b, &server.ns, &mut c);
    let _ = std::fs::remove_dir_all(&dir);
}

/// Zenoh's access control on the server's bridge (`--allow`, `--allow-watch`): every host
/// below holds a certificate of the lab's authority, so TLS lets each one in; the rules then
/// give the host named by `--allow` everything, the one named by `--allow-watch` the states
/// but no say over the server, and the one not named nothing at all.
#[test]
fn access_control_gives_each_named_host_its_share_and_the_others_nothing() {
    let Lab {
        server,
        dir,
        ca,
        ca_path,
        a_pki,
    } = lab("racl");
    let port = free_port();
    let listen = format!("tls/127.0.0.1:{port}");
    let connect = format!("tls/localhost:{port}");
    let mut args = tls_args("server", "--listen", &listen, &a_pki);
    args.extend([
        "--allow",
        "keel host full",
        "--allow-watch",
        "keel host watch",
    ]);
    let _a = Bridge::start(&server.ns, None, &args);
    let mut hosts = Vec::new();
    for name in ["full", "watch", "other"] {
        let pki = host_cert(&dir, name, &ca, &ca_path);
        let d = domain(&format!("acl{name}"));
        let b = Bridge::start(
            &server.ns,
            Some(&d),
            &tls_args("client", "--connect", &connect, &pki),
        );
        hosts.push((d, b));
    }
    let (full, watch, other) = (&hosts[0].0, &hosts[1].0, &hosts[2].0);

    // The full host is answered; the watcher sees the states.
    let status = wait_remote_status(full, &server.ns);
    assert_eq!(status["particle_count"], 1, "{status}");
    let o = keel_in(watch, &server.ns, "20s", &["watch", "--count", "3"]);
    assert!(o.status.success(), "{}", stderr(&o));
    let lines = json_lines(&o);
    assert_eq!(lines.len(), 3);
    assert!(lines
        .iter()
        .all(|l| l["positions"].as_array().unwrap().len() == 1));

    let mut c = server.client();
    let before = c.wait_stats(WAIT).unwrap();
    // The watcher may not pause the server, nor drag its particle; the other host gets no
    // state and no answer.
    let o = keel_in(watch, &server.ns, "3s", &["pause"]);
    assert!(!o.status.success(), "the watcher paused the server");
    // Its `keel drag` says its drag did not reach the server (it exited 0, having done
    // nothing).
    let o = keel_in(
        watch,
        &server.ns,
        "10s",
        &[
            "drag",
            "--particle",
            "0",
            "--force",
            "50,0,0",
            "--for",
            "2s",
        ],
    );
    assert!(!o.status.success(), "the watcher's drag counted as taken");
    assert!(
        stderr(&o).contains("the server does not hold the drag, and refused nothing"),
        "{}",
        stderr(&o)
    );
    let drag = try_drag(watch, &server.ns);
    let o = keel_in(other, &server.ns, "3s", &["watch", "--count", "1"]);
    assert!(!o.status.success(), "the host not named got a state");
    let o = keel_in(other, &server.ns, "3s", &["status"]);
    assert!(!o.status.success(), "the host not named got an answer");
    nothing_reached(&mut c, &before, drag);

    // The full host drags, pauses and resumes.
    drag_reaches_the_server(full, &server.ns, &mut c);
    for (cmd, paused) in [("pause", 1), ("resume", 0)] {
        let o = keel_in(full, &server.ns, "20s", &[cmd]);
        assert!(o.status.success(), "{cmd}: {}", stderr(&o));
        c.wait_stats_where(WAIT, |s| s.paused == paused)
            .unwrap_or_else(|e| panic!("{cmd} from the full host: {e}"));
    }
    let _ = std::fs::remove_dir_all(&dir);
}

#[test]
fn access_control_needs_tls_and_the_server_side() {
    let ep = format!("tcp/127.0.0.1:{}", free_port());
    // A TLS file that is not PEM of its kind is named at start, on either side (a client
    // bridge ran on for good, failing silently at every try).
    let junk = std::env::temp_dir().join(format!("keel-bridge-junk-{}.pem", std::process::id()));
    std::fs::write(&junk, "garbage\n").unwrap();
    let junk = junk.to_str().unwrap().to_string();
    let tls_ep = format!("tls/localhost:{}", free_port());
    for (args, says) in [
        (
            vec![
                "--side",
                "client",
                "--connect",
                &tls_ep,
                "--tls-cert",
                &junk,
                "--tls-key",
                &junk,
                "--tls-ca",
                &junk,
            ],
            "--tls-cert",
        ),
        (
            vec![
                "--side",
                "client",
                "--connect",
                &ep,
                "--insecure",
                "--tls-cert",
                &junk,
            ],
            "go together",
        ),
        (
            vec![
                "--side",
                "server",
                "--listen",
                &ep,
                "--insecure",
                "--allow",
                "x",
            ],
            "tls/",
        ),
        (
            vec![
                "--side",
                "client",
                "--connect",
                &ep,
                "--insecure",
                "--allow-watch",
                "x",
            ],
            "server side",
        ),
        (
            vec![
                "--side",
                "server",
                "--listen",
                "tls/127.0.0.1:1",
                "--allow",
                "x",
                "--allow-watch",
                "x",
            ],
            "both --allow and --allow-watch",
        ),
    ] {
        let o = std::process::Command::new(bridge_bin())
            .args(&args)
            .output()
            .unwrap();
        assert!(!o.status.success(), "{args:?}");
        let e = stderr(&o);
        assert!(e.contains(says), "{args:?}: {e}");
        assert!(!e.contains("panicked"), "{e}");
    }
    let _ = std::fs::remove_file(&junk);
}
