//! keel-bridge: Keel's services across hosts over Zenoh (docs/remote.md).
//!
//! One bridge runs beside the server (`--side server`): it subscribes to the server's
//! `state`, `scene` and `stats` and puts every sample into Zenoh, answers control queries by
//! forwarding them to the server's `control` service, and republishes the drag commands
//! that come over Zenoh on the server's `drag` service. One bridge runs on each other host
//! (`--side client`): it creates the same services (keel_proto's builders) in its own
//! iceoryx2 domain and mirrors them, so every existing client works there unchanged.

mod client_side;
mod server_side;
mod wire;

use std::process::ExitCode;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

use clap::{Parser, ValueEnum};
use iceoryx2::node::{NodeView, NodeWaitFailure};
use iceoryx2::prelude::*;
use keel_proto::Namespace;
use zenoh::Wait;

#[derive(Clone, Copy, Debug, PartialEq, Eq, ValueEnum)]
pub enum Side {
    /// Beside the keel-server: carries its services out.
    Server,
    /// On another host: mirrors the server's services for the clients there.
    Client,
}

/// Keel's services across hosts: one bridge beside the server (`--side server`), one on
/// each host of its clients (`--side client`), joined by Zenoh. Multicast scouting is off:
/// the bridges find each other by `--listen` / `--connect` only.
#[derive(Parser, Debug)]
#[command(name = "keel-bridge", version)]
struct Args {
    /// The Keel namespace carried (the same on both hosts).
    #[arg(long, default_value = keel_proto::DEFAULT_NAMESPACE)]
    namespace: String,
    /// Which end this bridge is.
    #[arg(long, value_enum)]
    side: Side,
    /// Zenoh endpoint to listen on, e.g. `tls/0.0.0.0:7447` (repeatable).
    #[arg(long)]
    listen: Vec<String>,
    /// Zenoh endpoint of the other bridge, e.g. `tls/server-host:7447` (repeatable).
    #[arg(long)]
    connect: Vec<String>,
    /// A Zenoh config file (JSON5) for everything else (access control, buffers, ...); the
    /// flags above override its `listen` and `connect`. Without `--listen` a bridge listens
    /// only on the file's `listen` endpoints (none without a file), and gossip is off.
    #[arg(long)]
    config: Option<std::path::PathBuf>,
    /// Allow non-TLS endpoints (`tcp/...`): anybody who reaches the port gets the services.
    #[arg(long)]
    insecure: bool,
    /// This host's certificate (PEM), presented to the other bridge (mutual TLS).
    #[arg(long)]
    tls_cert: Option<std::path::PathBuf>,
    /// Its private key (PEM).
    #[arg(long)]
    tls_key: Option<std::path::PathBuf>,
    /// The certificate authority (PEM) whose certificates are let in.
    #[arg(long)]
    tls_ca: Option<std::path::PathBuf>,
    /// Server side: a host whose certificate's common name is CN gets every service
    /// (watch, drags, control). With --allow or --allow-watch, Zenoh's access control is on
    /// and denies by default: a host not named gets nothing, even with a certificate of the
    /// --tls-ca. Repeatable.
    #[arg(long, value_name = "CN")]
    allow: Vec<String>,
    /// Server side: a host whose certificate's common name is CN gets the read side only:
    /// state, scene and stats (`keel watch`, the viewer's picture, Python subscribers); its
    /// drags and control requests never reach the server. Repeatable.
    #[arg(long = "allow-watch", value_name = "CN")]
    allow_watch: Vec<String>,
}

/// Set on SIGINT / SIGTERM: every thread of the bridge ends its loop.
pub static STOP: AtomicBool = AtomicBool::new(false);

pub fn stopping() -> bool {
    STOP.load(Ordering::Relaxed)
}

/// The Zenoh key of a service of the namespace: `keel/NS/what`.
pub fn key(ns: &Namespace, what: &str) -> String {
    format!("keel/{}/{what}", ns.as_str())
}

/// An iceoryx2 node of the bridge in its domain's namespace. Signals are the main thread's.
pub fn node(ns: &Namespace) -> Result<Node<ipc::Service>, String> {
    NodeBuilder::new()
        .name(&NodeName::new("keel-bridge").map_err(|e| format!("node name: {e:?}"))?)
        .config(&ns.config())
        .signal_handling_mode(SignalHandlingMode::Disabled)
        .create::<ipc::Service>()
        .map_err(|e| format!("cannot create the iceoryx2 node: {e:?}"))
}

type PubSub<P, H> =
    iceoryx2::service::port_factory::publish_subscribe::PortFactory<ipc::Service, P, H>;

/// The four services a bridge carries one way or the other, opened (or created, on a host
/// whose server is not up yet) with keel_proto's builders, so both ends agree with the
/// server on every setting.
pub struct Services {
    pub state: PubSub<[keel_proto::Particle], keel_proto::StateHeader>,
    pub scene: PubSub<[keel_proto::SceneItem], keel_proto::SceneHeader>,
    pub stats: PubSub<keel_proto::Stats, ()>,
    pub updates: iceoryx2::service::port_factory::event::PortFactory<ipc::Service>,
}

pub fn open_services(node: &Node<ipc::Service>, ns: &Namespace) -> Result<Services, String> {
    use keel_proto::services;
    Ok(Services {
        state: services::state(node, ns)
            .open_or_create()
            .map_err(|e| format!("state service: {e:?}"))?,
        scene: services::scene(node, ns)
            .open_or_create()
            .map_err(|e| format!("scene service: {e:?}"))?,
        stats: services::stats(node, ns)
            .open_or_create()
            .map_err(|e| format!("stats service: {e:?}"))?,
        updates: services::updates(node, ns)
            .open_or_create()
            .map_err(|e| format!("updates service: {e:?}"))?,
    })
}

fn zenoh_config(a: &Args) -> Result<zenoh::Config, String> {
    let acl = if a.allow.is_empty() && a.allow_watch.is_empty() {
        None
    } else if a.side != Side::Server {
        return Err(
            "--allow and --allow-watch are the server side's (the host whose \
                    services are carried)"
                .into(),
        );
    } else {
        Some(access_control(
            &key_prefix(&a.namespace),
            &a.allow,
            &a.allow_watch,
        )?)
    };
    let mut cfg = match &a.config {
        Some(p) => zenoh::Config::from_file(p).map_err(|e| {
            format!(
                "--config {}: {}",
                p.display(),
                without_source_location(&e.to_string())
            )
        })?,
        None => zenoh::Config::default(),
    };
    let set = |cfg: &mut zenoh::Config, k: &str, v: String| {
        cfg.insert_json5(k, &v)
            .map_err(|e| format!("zenoh config `{k}` = {v}: {e}"))
    };
    set(&mut cfg, "mode", "\"peer\"".into())?;
    set(&mut cfg, "scouting/multicast/enabled", "false".into())?;
    // A 10k-particle state is 480 kB, eight 64 kB batches: Zenoh's default data queue of two
    // batches drops one under a short stall (congestion control `Drop`, docs/remote.md). The
    // largest queue, 16 batches (1 MB), holds two such states; kept if --config sets another.
    let q = "transport/link/tx/queue/size/data";
    if cfg.get_json(q).ok().as_deref() == Some("2") {
        set(&mut cfg, q, "16".into())?;
    }
    // Zenoh's own refusal of a malformed endpoint is a debug dump with its source path:
    // checked here first, by the flag's name.
    for (flag, eps) in [("--listen", &a.listen), ("--connect", &a.connect)] {
        for e in eps.iter() {
            let well_formed = e.split_once('/').is_some_and(|(proto, addr)| {
                !proto.is_empty()
                    && addr.rsplit_once(':').is_some_and(|(h, p)| {
                        !h.is_empty()
                            && p.split('#')
                                .next()
                                .is_some_and(|p| p.parse::<u16>().is_ok())
                    })
            });
            if !well_formed {
                return Err(format!(
                    "{flag} `{e}`: not a Zenoh endpoint (PROTOCOL/HOST:PORT, e.g. \
                     tcp/127.0.0.1:7447 or tls/host.example:7447)"
                ));
            }
        }
    }
    let list = |eps: &[String]| -> String {
        let q: Vec<String> = eps.iter().map(|e| format!("{e:?}")).collect();
        format!("[{}]", q.join(","))
    };
    // Zenoh's peer mode listens on `tcp/[::]:0` unless told otherwise: a plain-TCP port on
    // every interface, which gossip would then announce to every host that connects. A
    // bridge listens only where it is told (`--listen`, or the `--config` file's own), and
    // announces nobody: the bridges find each other by their endpoints alone.
    // A file that does not say `listen` keeps Zenoh's default there (a file tuning a buffer
    // opened that plain-TCP port: found from outside), so the default counts as unsaid.
    let unsaid = cfg.get_json("listen/endpoints").ok()
        == zenoh::Config::default().get_json("listen/endpoints").ok();
    if !a.listen.is_empty() {
        set(&mut cfg, "listen/endpoints", list(&a.listen))?;
    } else if a.config.is_none() || unsaid {
        set(&mut cfg, "listen/endpoints", "[]".into())?;
    }
    if !a.connect.is_empty() {
        set(&mut cfg, "connect/endpoints", list(&a.connect))?;
    }
    set(&mut cfg, "scouting/gossip/enabled", "false".into())?;
    // A list, or (as in Zenoh's defaults and a config file may have it) one per mode: the
    // peer's, the bridge's mode.
    let endpoints = |k: &str| -> Vec<String> {
        let Some(v) = cfg
            .get_json(k)
            .ok()
            .and_then(|j| serde_json::from_str::<serde_json::Value>(&j).ok())
        else {
            return Vec::new();
        };
        let v = match v {
            serde_json::Value::Object(mut m) => m.remove("peer").unwrap_or_default(),
            v => v,
        };
        serde_json::from_value::<Vec<String>>(v).unwrap_or_default()
    };
    let listen = endpoints("listen/endpoints");
    let connect = endpoints("connect/endpoints");
    if listen.is_empty() && connect.is_empty() {
        return Err(
            "give --listen ENDPOINT or --connect ENDPOINT (or both), e.g. \
                    --listen tls/0.0.0.0:7447"
                .into(),
        );
    }
    let open: Vec<&String> = listen
        .iter()
        .chain(&connect)
        .filter(|e| !e.starts_with("tls/"))
        .collect();
    if !open.is_empty() && !a.insecure {
        return Err(format!(
            "refusing the non-TLS endpoint(s) {open:?}: anybody who reaches them would get the \
             namespace's services and could drive the server; use tls/HOST:PORT with \
             --tls-cert, --tls-key and --tls-ca, or pass --insecure"
        ));
    }
    let uses_tls = listen.iter().chain(&connect).any(|e| e.starts_with("tls/"));
    let tls = [
        ("--tls-cert", &a.tls_cert),
        ("--tls-key", &a.tls_key),
        ("--tls-ca", &a.tls_ca),
    ];
    if tls.iter().any(|(_, v)| v.is_some()) || (uses_tls && a.config.is_none()) {
        for (flag, v) in tls {
            if v.is_none() {
                return Err(if uses_tls {
                    format!("a tls/ endpoint needs {flag} (mutual TLS)")
                } else {
                    format!(
                        "--tls-cert, --tls-key and --tls-ca go together (mutual TLS, on tls/ \
                         endpoints): {flag} is missing"
                    )
                });
            }
        }
        for (flag, p) in tls.iter().filter_map(|(f, v)| v.as_ref().map(|p| (f, p))) {
            if !p.is_file() {
                return Err(format!("{flag} {}: no such file", p.display()));
            }
            check_pem(flag, p)?;
        }
        let path = |p: &Option<std::path::PathBuf>| format!("{:?}", p.as_ref().unwrap());
        let t = "transport/link/tls";
        set(
            &mut cfg,
            &format!("{t}/root_ca_certificate"),
            path(&a.tls_ca),
        )?;
        set(
            &mut cfg,
            &format!("{t}/listen_certificate"),
            path(&a.tls_cert),
        )?;
        set(
            &mut cfg,
            &format!("{t}/listen_private_key"),
            path(&a.tls_key),
        )?;
        set(
            &mut cfg,
            &format!("{t}/connect_certificate"),
            path(&a.tls_cert),
        )?;
        set(
            &mut cfg,
            &format!("{t}/connect_private_key"),
            path(&a.tls_key),
        )?;
        set(&mut cfg, &format!("{t}/enable_mtls"), "true".into())?;
    }
    if let Some(acl) = acl {
        if !open.is_empty() {
            return Err(format!(
                "--allow / --allow-watch name hosts by their certificate, and the non-TLS \
                 endpoint(s) {open:?} carry none: use tls/ endpoints only"
            ));
        }
        set(&mut cfg, "access_control", acl)?;
    }
    Ok(cfg)
}

/// Zenoh's error text without the ` at /path/to/file.rs:LINE` it carries (where in Zenoh's
/// source it was raised: noise to a user), wherever it stands: at the end, before a `.` or
/// a `]` (a port in use ended `... tcp.rs:61.]`, which an end-only strip missed; found from
/// outside). A configuration error that dumps the whole configuration as JSON says so
/// briefly instead: zenoh names no field there.
fn without_source_location(e: &str) -> String {
    let mut out = String::with_capacity(e.len());
    let mut rest = e;
    while let Some(k) = rest.find(" at ") {
        let after = &rest[k + 4..];
        let token_end = after.find(char::is_whitespace).unwrap_or(after.len());
        let token = after[..token_end].trim_end_matches(['.', ']', ')', ',']);
        let is_location = token.rsplit_once(".rs:").is_some_and(|(path, line)| {
            !path.is_empty() && !line.is_empty() && line.bytes().all(|b| b.is_ascii_digit())
        });
        if is_location {
            out.push_str(&rest[..k]);
            rest = &after[token.len()..];
            // "key. at x.rs:5." keeps one full stop.
            if out.ends_with('.') && rest.starts_with('.') {
                rest = &rest[1..];
            }
        } else {
            out.push_str(&rest[..k + 4]);
            rest = after;
        }
    }
    out.push_str(rest);
    if let Some(k) = out.find("Invalid configuration: {") {
        out.truncate(k);
        out.push_str(
            "invalid configuration (zenoh does not say which value: check --config's values \
             against zenoh 1.10's DEFAULT_CONFIG.json5)",
        );
    }
    out
}

/// The namespace's key prefix, `keel/NS`, for a namespace not yet validated (the caller's
/// `Namespace::new` reports a bad one first).
fn key_prefix(ns: &str) -> String {
    format!("keel/{ns}")
}

/// Zenoh's access control (docs/remote.md, "Access control"): deny by default; each rule
/// allows only what one direction needs, checked on this bridge's links.
/// - read (every host named): in, its subscriptions to `state`, `scene`, `stats` and `bye`,
///   its queries of `latest/*` and `control/ping` and its liveliness subscription and query
///   of `bridge/server`; out, the samples put there, the replies, the liveliness token and
///   the queryables' declarations. So a watcher cannot put a state, a BYE or a reply.
/// - command (`--allow` only): in, the drags put on `drag`, the cancels put on
///   `control/cancel` and the queries of `control/command`; out, the drag subscriber's and that queryable's declarations (a
///   watcher is not even told they exist) and the replies.
fn access_control(prefix: &str, full: &[String], watch: &[String]) -> Result<String, String> {
    for cn in full.iter().chain(watch) {
        if cn.trim().is_empty() {
            return Err("--allow / --allow-watch: an empty certificate name".into());
        }
    }
    if let Some(cn) = full.iter().find(|cn| watch.contains(cn)) {
        return Err(format!(
            "`{cn}` is given to both --allow and --allow-watch: name each host once"
        ));
    }
    let keys =
        |ks: &[&str]| -> Vec<String> { ks.iter().map(|k| format!("{prefix}/{k}")).collect() };
    let read = keys(&[
        "state",
        "scene",
        "stats",
        "bye",
        "latest/*",
        "bridge/server",
        server_side::CONTROL_PING,
    ]);
    let command = keys(&[
        server_side::CONTROL_COMMAND,
        server_side::CONTROL_CANCEL,
        "drag",
    ]);
    let rule = |id: &str, keys: &[String], flow: &str, messages: &[&str]| {
        serde_json::json!({
            "id": id,
            "key_exprs": keys,
            "messages": messages,
            "flows": [flow],
            "permission": "allow",
        })
    };
    let rules = [
        rule(
            "read-in",
            &read,
            "ingress",
            &[
                "declare_subscriber",
                "query",
                "declare_liveliness_subscriber",
                "liveliness_query",
            ],
        ),
        rule(
            "read-out",
            &read,
            "egress",
            &["put", "reply", "declare_queryable", "liveliness_token"],
        ),
        rule("command-in", &command, "ingress", &["put", "query"]),
        rule(
            "command-out",
            &command,
            "egress",
            &["declare_subscriber", "declare_queryable", "reply"],
        ),
    ];
    let mut subjects = Vec::new();
    let mut policies = Vec::new();
    if !full.is_empty() {
        subjects.push(serde_json::json!({"id": "full", "cert_common_names": full}));
        policies.push(serde_json::json!({
            "rules": ["read-in", "read-out", "command-in", "command-out"],
            "subjects": ["full"],
        }));
    }
    if !watch.is_empty() {
        subjects.push(serde_json::json!({"id": "watch", "cert_common_names": watch}));
        policies.push(serde_json::json!({"rules": ["read-in", "read-out"], "subjects": ["watch"]}));
    }
    Ok(serde_json::json!({
        "enabled": true,
        "default_permission": "deny",
        "rules": rules,
        "subjects": subjects,
        "policies": policies,
    })
    .to_string())
}

/// Refuses a client-side bridge that would meet company in this domain's namespace: a live
/// keel-server (the bridge would feed the link's states back into the server's own
/// services), or another bridge of either side (a second client bridge sends every local
/// client each state twice; a server-side one is the server's). Both were seen: repeated and
/// old ticks on a local `keel watch`. A client bridge belongs on a host, or in a KEEL_DOMAIN,
/// of its own. (Server-side bridges may share a host: each serves the clients that connect
/// to its endpoint.) A second keel-server is refused the same way (server/src/runtime/
/// ports.rs, `clean_stale`).
fn refuse_company(ns: &Namespace, side: Side) -> Result<(), String> {
    if side != Side::Client {
        return Ok(());
    }
    let mut bridge = None;
    let mut server = None;
    Node::<ipc::Service>::list(&ns.config(), |state| {
        if let NodeState::Alive(view) = state {
            if let Some(d) = view.details() {
                match d.name().as_str() {
                    "keel-bridge" => bridge = Some(d.process_id().value()),
                    keel_proto::services::SERVER_NODE_NAME => server = Some(d.process_id().value()),
                    _ => {}
                }
            }
        }
        CallbackProgression::Continue
    })
    .map_err(|e| format!("cannot list the iceoryx2 nodes: {e:?}"))?;
    let domain = ns.domain().map_or_else(
        || "the default domain".to_string(),
        |d| format!("domain `{d}`"),
    );
    if let Some(pid) = server {
        return Err(format!(
            "a keel-server runs in namespace `{ns}` of {domain} (pid {pid}): a client-side \
             bridge stands in for a remote server, so it runs where no server does (on \
             another host, or in another KEEL_DOMAIN: docs/remote.md)"
        ));
    }
    if let Some(pid) = bridge {
        return Err(format!(
            "a keel-bridge already runs in namespace `{ns}` of {domain} (pid {pid}): one \
             client-side bridge a host (or KEEL_DOMAIN) and namespace, or every state \
             arrives twice"
        ));
    }
    Ok(())
}

/// Whether a TLS file holds what its flag needs, in PEM: a certificate (`--tls-cert`,
/// `--tls-ca`) or a private key (`--tls-key`). Zenoh reads them only when a link is made: on
/// the client side a garbage file failed silently at every try, for good, and on the server
/// side it was named by a symptom ("peer sent no certificates"), not by the file.
fn check_pem(flag: &str, p: &std::path::Path) -> Result<(), String> {
    let text = std::fs::read(p).map_err(|e| format!("{flag} {}: {e}", p.display()))?;
    let text = String::from_utf8_lossy(&text);
    let (want, what) = if flag == "--tls-key" {
        ("PRIVATE KEY-----", "a private key")
    } else {
        ("-----BEGIN CERTIFICATE-----", "a certificate")
    };
    if text.contains("-----BEGIN ") && text.contains(want) {
        Ok(())
    } else {
        Err(format!(
            "{flag} {}: not {what} in PEM (no `{}` block)",
            p.display(),
            if flag == "--tls-key" {
                "-----BEGIN ... PRIVATE KEY-----"
            } else {
                "-----BEGIN CERTIFICATE-----"
            }
        ))
    }
}

fn run(a: Args) -> Result<(), String> {
    iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
    let ns = Namespace::new(&a.namespace).map_err(|e| e.to_string())?;
    refuse_company(&ns, a.side)?;
    let cfg = zenoh_config(&a)?;
    // Zenoh's error (e.g. `failed to lookup address information`) does not name the
    // endpoint it failed on: say which were asked for.
    let asked = |key: &str| cfg.get_json(key).unwrap_or_else(|_| "?".into());
    let endpoints = format!(
        "listen {}, connect {}",
        asked("listen/endpoints"),
        asked("connect/endpoints")
    );
    let session = zenoh::open(cfg).wait().map_err(|e| {
        format!(
            "cannot open the zenoh session ({endpoints}): {}",
            without_source_location(&e.to_string())
        )
    })?;
    // The main thread's node only watches for SIGINT / SIGTERM.
    let main_node = NodeBuilder::new()
        .name(&NodeName::new("keel-bridge").map_err(|e| format!("node name: {e:?}"))?)
        .config(&ns.config())
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<ipc::Service>()
        .map_err(|e| format!("cannot create the iceoryx2 node: {e:?}"))?;
    // A SIGCONT after a SIGTERM (`timeout`, systemd) no longer erases it.
    let stop_at_once = keel_proto::services::keep_termination_requests(&main_node);
    let domain = ns
        .domain()
        .map(|d| format!(" (domain `{d}`)"))
        .unwrap_or_default();
    eprintln!(
        "keel-bridge: {:?} side of namespace `{ns}`{domain}, zenoh id {}",
        a.side,
        session.zid()
    );
    let threads = match a.side {
        Side::Server => server_side::start(&ns, &session)?,
        Side::Client => client_side::start(&ns, &session)?,
    };
    loop {
        if stop_at_once {
            break;
        }
        // SIGINT / SIGTERM end the wait with a termination request; other signals do not.
        if let Err(NodeWaitFailure::TerminationRequest) = main_node.wait(Duration::from_millis(100))
        {
            break;
        }
        if let Some(t) = threads.iter().find(|t| t.is_finished()) {
            let name = t.thread().name().unwrap_or("?").to_string();
            STOP.store(true, Ordering::Relaxed);
            for t in threads {
                let _ = t.join();
            }
            return Err(format!("its {name} thread ended"));
        }
    }
    STOP.store(true, Ordering::Relaxed);
    for t in threads {
        let _ = t.join();
    }
    let _ = session.close().wait();
    drop(main_node);
    keel_proto::services::remove_node_counter(&ns, 0);
    Ok(())
}

fn main() -> ExitCode {
    let args = Args::parse();
    match run(args) {
        Ok(()) => ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("keel-bridge: {e}");
            ExitCode::FAILURE
        }
    }
}

#[cfg(test)]
mod tests {
    use super::without_source_location;
    use clap::Parser;

    /// A `--config` file that says no `listen` leaves the bridge listening nowhere, not on
    /// Zenoh's default (a plain-TCP port on every interface); one that says it keeps it.
    #[test]
    fn a_config_file_without_listen_opens_no_port() {
        let dir = std::env::temp_dir().join(format!("keel-bridge-cfg-{}", std::process::id()));
        std::fs::create_dir_all(&dir).unwrap();
        for (text, want) in [
            ("{}", "[]"),
            (
                "{ transport: { link: { tx: { queue: { size: { data: 8 } } } } } }",
                "[]",
            ),
            (
                "{ listen: { endpoints: [\"tcp/127.0.0.1:27499\"] } }",
                "[\"tcp/127.0.0.1:27499\"]",
            ),
        ] {
            let f = dir.join("z.json5");
            std::fs::write(&f, text).unwrap();
            let a = super::Args::try_parse_from([
                "keel-bridge",
                "--side",
                "client",
                "--connect",
                "tcp/127.0.0.1:27498",
                "--insecure",
                "--config",
                f.to_str().unwrap(),
            ])
            .unwrap();
            let cfg = super::zenoh_config(&a).unwrap();
            let got = cfg.get_json("listen/endpoints").unwrap();
            let got: serde_json::Value = serde_json::from_str(&got).unwrap();
            let want: serde_json::Value = serde_json::from_str(want).unwrap();
            assert_eq!(got, want, "{text}");
        }
        std::fs::remove_dir_all(&dir).unwrap();
    }

    /// Zenoh's source locations go wherever they stand; other " at " text stays.
    #[test]
    fn zenoh_errors_lose_their_source_locations() {
        let cases = [
            (
                "Can not create a new TCP listener bound to tcp/127.0.0.1:17401: [Address already in use (os error 98) at /root/.cargo/registry/src/index.crates.io-1949cf8c6b5b557f/zenoh-link-commons-1.10.2/src/tcp.rs:61.]",
                "Can not create a new TCP listener bound to tcp/127.0.0.1:17401: [Address already in use (os error 98).]",
            ),
            (
                "No such file or directory (os error 2) at /root/.cargo/registry/src/x/zenoh-config-1.10.2/src/lib.rs:1507.",
                "No such file or directory (os error 2).",
            ),
            ("Missing TLS private key. at /a/b/utils.rs:532.", "Missing TLS private key."),
            ("bound at 10:00, at noon", "bound at 10:00, at noon"),
        ];
        for (raw, clean) in cases {
            assert_eq!(without_source_location(raw), clean, "{raw}");
        }
        let dump = without_source_location("Invalid configuration: {\"mode\":\"peer\"}");
        assert!(dump.contains("does not say which value"), "{dump}");
    }
}
