//! Service names under a namespace, the iceoryx2 config of a namespace, and the builders of
//! every service with all its settings. The server creates each service with these builders
//! and clients open them with the same ones: the first creator fixes a service's settings, and
//! an opener that asks for more than that fails, so both sides must ask for the same.

use std::fmt;
use std::time::Duration;

use iceoryx2::config::Config;
use iceoryx2::prelude::*;
use iceoryx2::service::builder::{event, publish_subscribe, request_response};

use crate::types::{ControlRequest, ControlResponse, DragCommand, Particle, SceneHeader};
use crate::types::{SceneItem, StateHeader, Stats};

pub const DEFAULT_NAMESPACE: &str = "keel";
/// The server's node name; a live node of this name means a server runs in the namespace.
pub const SERVER_NODE_NAME: &str = "keel-server";

/// Event ids on the `updates` event service: what the server just published.
pub mod update {
    pub const STATE: usize = 1;
    pub const SCENE: usize = 2;
    pub const STATS: usize = 3;
    /// Sent once when the server shuts down cleanly.
    pub const BYE: usize = 4;
}

// ---- settings -------------------------------------------------------------------------------

/// How many clients of each kind a server takes at once: every service limit below is sized
/// from this one table (docs/protocol.md, "Limits"), so that 32 drag clients, 16 watchers and
/// 4 viewers fit together, and a client turned away is told which of these it ran into.
pub mod limits {
    /// `keel drag` and other drag clients: one publisher on `drag` each. A drag client takes
    /// a `stats` subscriber only for the few ticks that confirm its drag was taken (one of
    /// [`DRAG_STARTS`]), never for its life.
    pub const DRAG_CLIENTS: usize = 32;
    /// `keel watch`, `keel record`, the Python subscriber: one subscriber on `state` or
    /// `stats` (or `scene`) each.
    pub const WATCHERS: usize = 16;
    /// `keel-viewer`: one subscriber on each of `state`, `scene` and `stats`.
    pub const VIEWERS: usize = 4;
    /// Drag clients confirming their start at the same moment (each holds a `stats`
    /// subscriber for about two ticks; one that finds none free retries).
    pub const DRAG_STARTS: usize = 4;
    /// Clients that only send control requests (`keel status`, `pause`, `load`, `script`...)
    /// at once, besides all of the above (which send some too).
    pub const COMMANDS: usize = 10;
    /// Servers registered on a service: the running one, and a restarted one while the dead
    /// one's ports are still registered.
    pub const SERVERS: usize = 2;
}

/// Drag clients that can be connected at once (each holds one publisher on `drag`).
pub const MAX_DRAG_CLIENTS: usize = limits::DRAG_CLIENTS;
/// Publishers on `drag`: the drag clients and the viewers (a viewer drags with the mouse).
pub const MAX_DRAG_PUBLISHERS: usize = limits::DRAG_CLIENTS + limits::VIEWERS;
/// Subscribers to each of `state` and `scene`: the watchers and the viewers.
pub const MAX_SUBSCRIBERS: usize = limits::WATCHERS + limits::VIEWERS;
/// Subscribers to `stats`: the watchers, the viewers and the drag clients confirming a start.
pub const MAX_STATS_SUBSCRIBERS: usize = MAX_SUBSCRIBERS + limits::DRAG_STARTS;
/// Control clients at once: every client process holds one.
pub const MAX_CONTROL_CLIENTS: usize =
    limits::DRAG_CLIENTS + limits::WATCHERS + limits::VIEWERS + limits::COMMANDS;
/// Processes (nodes) that can open a service at once: the servers plus every client.
pub const MAX_NODES: usize = limits::SERVERS + MAX_CONTROL_CLIENTS;
/// Drag commands buffered per client between two ticks; with safe overflow the oldest go.
/// Every command carries the whole drag, so only a drag's latest one matters: the buffer
/// holds one refresh of the most drags a client can hold (a simulation holds 64 in all,
/// [`crate::HELD_DRAG_SLOTS`]), which a client sends in a burst every 100 ms. At 8, a
/// script holding 20 drags kept 8, the others' refreshes pushed out before the server's
/// tick read them, so they expired (found from outside).
pub const DRAG_BUFFER: usize = crate::HELD_DRAG_SLOTS;
/// How long a client waits for a control answer by default.
pub const CONTROL_TIMEOUT: Duration = Duration::from_secs(5);

// ---- namespace ------------------------------------------------------------------------------

/// The environment variable naming this process's iceoryx2 domain (empty or unset: the
/// default domain). Processes of different domains never see each other's nodes or services,
/// even in the same namespace on the same host: `keel-bridge` carries a namespace between
/// domains (and hosts), and tests play two hosts on one machine with two domains.
pub const DOMAIN_ENV: &str = "KEEL_DOMAIN";

#[derive(Clone, Debug, PartialEq, Eq)]
pub struct Namespace {
    name: String,
    /// From [`DOMAIN_ENV`]; None for the default domain.
    domain: Option<String>,
}

/// 1 to 48 characters of [A-Za-z0-9_-]: a namespace or a domain becomes part of file names.
fn valid_name(name: &str) -> bool {
    !name.is_empty()
        && name.len() <= 48
        && name
            .bytes()
            .all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

/// The domain named by [`DOMAIN_ENV`]: None when unset or empty, an error naming the
/// variable when it is not 1 to 48 characters of A-Z, a-z, 0-9, _ and -.
pub fn domain_from_env() -> Result<Option<String>, NamespaceError> {
    match std::env::var(DOMAIN_ENV) {
        Ok(d) if d.is_empty() => Ok(None),
        Ok(d) if valid_name(&d) => Ok(Some(d)),
        Ok(d) => Err(NamespaceError(format!(
            "{DOMAIN_ENV}=`{d}`: use 1 to 48 characters of A-Z, a-z, 0-9, _ and -"
        ))),
        Err(std::env::VarError::NotPresent) => Ok(None),
        Err(std::env::VarError::NotUnicode(_)) => Err(NamespaceError(format!(
            "{DOMAIN_ENV} is not UTF-8: use 1 to 48 characters of A-Z, a-z, 0-9, _ and -"
        ))),
    }
}

#[derive(Debug)]
pub struct NamespaceError(pub String);

impl fmt::Display for NamespaceError {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl std::error::Error for NamespaceError {}

impl Namespace {
    /// 1 to 48 characters of [A-Za-z0-9_-]: it becomes part of file names. In the domain
    /// named by [`DOMAIN_ENV`] (fails when that variable is not a valid name).
    pub fn new(name: &str) -> Result<Self, NamespaceError> {
        Self::in_domain(name, domain_from_env()?.as_deref())
    }

    /// As [`Namespace::new`] in the given domain (None: the default one), whatever the
    /// environment says.
    pub fn in_domain(name: &str, domain: Option<&str>) -> Result<Self, NamespaceError> {
        if !valid_name(name) {
            return Err(NamespaceError(format!(
                "namespace `{name}`: use 1 to 48 characters of A-Z, a-z, 0-9, _ and -"
            )));
        }
        if let Some(d) = domain.filter(|d| !valid_name(d)) {
            return Err(NamespaceError(format!(
                "domain `{d}`: use 1 to 48 characters of A-Z, a-z, 0-9, _ and -"
            )));
        }
        Ok(Namespace {
            name: name.to_string(),
            domain: domain.map(str::to_string),
        })
    }

    pub fn as_str(&self) -> &str {
        &self.name
    }

    /// The iceoryx2 domain ([`DOMAIN_ENV`]); None for the default one.
    pub fn domain(&self) -> Option<&str> {
        self.domain.as_deref()
    }

    /// The iceoryx2 config of this namespace: its own file prefix, so servers and clients of
    /// different namespaces never see each other's nodes or services, even by accident.
    pub fn config(&self) -> Config {
        let mut cfg = Config::global_config().clone();
        cfg.global.prefix = FileName::new(self.file_prefix().as_bytes())
            .expect("a validated namespace makes a valid file name");
        cfg
    }

    /// `keel.NAMESPACE.` (`keel-DOMAIN.NAMESPACE.` in a domain other than the default): the
    /// start of every file iceoryx2 creates for this namespace. Namespaces and domains have
    /// no dots, so no namespace's prefix starts another's, in any domain.
    pub fn file_prefix(&self) -> String {
        match &self.domain {
            None => format!("keel.{}.", self.name),
            Some(d) => format!("keel-{d}.{}.", self.name),
        }
    }

    /// `NAMESPACE/what`.
    pub fn service_name(&self, what: &str) -> ServiceName {
        ServiceName::new(&format!("{}/{what}", self.name))
            .expect("a validated namespace makes a valid service name")
    }
}

/// Keeps a SIGTERM or SIGINT from being forgotten. iceoryx2's signal handler records only
/// the last signal it caught, and it catches SIGCONT and SIGURG too; `timeout` and systemd
/// send SIGCONT right after SIGTERM, which then overwrote the termination request before
/// the loop read it: a server sent the two back to back ran on in 2 of 10 tries here, and a
/// bridge under `timeout` ran 10 minutes (found from outside). iceoryx2 installs its handlers at its
/// first look at the record, so this looks once through `node` (which must handle
/// termination requests), then gives SIGCONT and SIGURG their default actions back (go on;
/// ignore), which never reach the record. Only those two: the others iceoryx2 catches keep
/// its handling. Returns whether a SIGINT or SIGTERM had already come (that look took it).
pub fn keep_termination_requests(node: &Node<ipc::Service>) -> bool {
    let asked = matches!(
        node.wait(std::time::Duration::ZERO),
        Err(iceoryx2::node::NodeWaitFailure::TerminationRequest)
    );
    for sig in [libc::SIGCONT, libc::SIGURG] {
        // SAFETY: setting a signal's disposition to its default is async-signal-safe and
        // touches no memory of this process.
        unsafe {
            libc::signal(sig, libc::SIG_DFL);
        }
    }
    asked
}

/// Removes the one file iceoryx2 keeps on purpose after its last node of a namespace is gone
/// (a 16-byte node counter in /dev/shm), so that short-lived namespaces (tests) leave nothing
/// behind. Does nothing while more than `own` nodes (the caller's own, still alive) exist.
pub fn remove_node_counter(ns: &Namespace, own: usize) {
    let mut nodes = 0;
    let _ = Node::<ipc::Service>::list(&ns.config(), |_| {
        nodes += 1;
        CallbackProgression::Continue
    });
    if nodes > own {
        return;
    }
    let prefix = ns.file_prefix();
    if let Ok(dir) = std::fs::read_dir("/dev/shm") {
        for entry in dir.flatten() {
            let name = entry.file_name();
            let name = name.to_string_lossy();
            if name.starts_with(&prefix) && name.ends_with(".global_mgmt") {
                let _ = std::fs::remove_file(entry.path());
            }
        }
    }
}

impl Default for Namespace {
    fn default() -> Self {
        Namespace {
            name: DEFAULT_NAMESPACE.to_string(),
            domain: None,
        }
    }
}

impl fmt::Display for Namespace {
    fn fmt(&self, f: &mut fmt::Formatter) -> fmt::Result {
        f.write_str(&self.name)
    }
}

// ---- builders -------------------------------------------------------------------------------

/// `state`: the particles with a header. History 1 so a late joiner gets the latest state at
/// once; safe overflow so a subscriber that stops reading never stalls the server.
pub fn state<S: Service>(
    node: &Node<S>,
    ns: &Namespace,
) -> publish_subscribe::Builder<[Particle], StateHeader, S> {
    node.service_builder(&ns.service_name("state"))
        .publish_subscribe::<[Particle]>()
        .user_header::<StateHeader>()
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .max_publishers(limits::SERVERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
}

/// `scene`: the topology, published at each load; history 1 for late joiners.
pub fn scene<S: Service>(
    node: &Node<S>,
    ns: &Namespace,
) -> publish_subscribe::Builder<[SceneItem], SceneHeader, S> {
    node.service_builder(&ns.service_name("scene"))
        .publish_subscribe::<[SceneItem]>()
        .user_header::<SceneHeader>()
        .history_size(1)
        .subscriber_max_buffer_size(2)
        .subscriber_max_borrowed_samples(1)
        .enable_safe_overflow(true)
        .max_publishers(limits::SERVERS)
        .max_subscribers(MAX_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
}

/// `stats`: one sample per tick.
pub fn stats<S: Service>(
    node: &Node<S>,
    ns: &Namespace,
) -> publish_subscribe::Builder<Stats, (), S> {
    node.service_builder(&ns.service_name("stats"))
        .publish_subscribe::<Stats>()
        .history_size(1)
        .subscriber_max_buffer_size(4)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .max_publishers(limits::SERVERS)
        .max_subscribers(MAX_STATS_SUBSCRIBERS)
        .max_nodes(MAX_NODES)
}

/// `drag`: many publishers (one per client), one subscriber (the server).
pub fn drag<S: Service>(
    node: &Node<S>,
    ns: &Namespace,
) -> publish_subscribe::Builder<DragCommand, (), S> {
    node.service_builder(&ns.service_name("drag"))
        .publish_subscribe::<DragCommand>()
        .history_size(0)
        .subscriber_max_buffer_size(DRAG_BUFFER)
        .subscriber_max_borrowed_samples(2)
        .enable_safe_overflow(true)
        .max_publishers(MAX_DRAG_PUBLISHERS)
        .max_subscribers(limits::SERVERS)
        .max_nodes(MAX_NODES)
}

/// `control`: request-response, one answer per request.
pub fn control<S: Service>(
    node: &Node<S>,
    ns: &Namespace,
) -> request_response::Builder<ControlRequest, (), ControlResponse, (), S> {
    node.service_builder(&ns.service_name("control"))
        .request_response::<ControlRequest, ControlResponse>()
        .max_active_requests_per_client(2)
        .max_response_buffer_size(2)
        .max_servers(limits::SERVERS)
        .max_clients(MAX_CONTROL_CLIENTS)
        .max_nodes(MAX_NODES)
}

/// `updates`: the server notifies after each publish (ids in [`update`]); clients block on it.
pub fn updates<S: Service>(node: &Node<S>, ns: &Namespace) -> event::Builder<S> {
    node.service_builder(&ns.service_name("updates"))
        .event()
        .max_notifiers(limits::SERVERS)
        .max_listeners(MAX_NODES)
        .max_nodes(MAX_NODES)
        .event_id_max_value(8)
}

/// `control-request`: clients notify after sending a request, to wake the server.
pub fn control_request<S: Service>(node: &Node<S>, ns: &Namespace) -> event::Builder<S> {
    node.service_builder(&ns.service_name("control-request"))
        .event()
        .max_notifiers(MAX_NODES)
        .max_listeners(limits::SERVERS)
        .max_nodes(MAX_NODES)
        .event_id_max_value(8)
}

/// `control-reply`: the server notifies after answering, to wake the waiting clients.
pub fn control_reply<S: Service>(node: &Node<S>, ns: &Namespace) -> event::Builder<S> {
    node.service_builder(&ns.service_name("control-reply"))
        .event()
        .max_notifiers(limits::SERVERS)
        .max_listeners(MAX_NODES)
        .max_nodes(MAX_NODES)
        .event_id_max_value(8)
}

#[cfg(test)]
mod domain {
    use super::Namespace;

    #[test]
    fn a_domain_gets_its_own_file_prefix_and_bad_names_are_named() {
        let a = Namespace::in_domain("demo", None).unwrap();
        let b = Namespace::in_domain("demo", Some("hostb")).unwrap();
        assert_eq!(a.file_prefix(), "keel.demo.");
        assert_eq!(b.file_prefix(), "keel-hostb.demo.");
        assert_eq!(b.domain(), Some("hostb"));
        assert_ne!(a, b);
        // Neither prefix starts the other, nor another namespace's in any domain.
        let c = Namespace::in_domain("demo-x", Some("hostb")).unwrap();
        assert!(!c.file_prefix().starts_with(&b.file_prefix()));
        let e = Namespace::in_domain("demo", Some("host.b")).unwrap_err();
        assert!(e.to_string().contains("domain `host.b`"), "{e}");
        let e = Namespace::in_domain("", Some("b")).unwrap_err();
        assert!(e.to_string().contains("namespace ``"), "{e}");
    }
}
