//! The bridge beside the server. Three threads, each with its own iceoryx2 node (ports are
//! not `Send`):
//! - `out`: woken by the server's `updates` events, it puts every `state`, `scene` and
//!   `stats` sample into Zenoh (and keeps the latest of each for bridges that join later);
//!   when the server goes (its BYE, or its node no longer alive) it puts a BYE.
//! - `control`: answers the Zenoh control queries by sending them to the server's `control`
//!   service, one at a time as the server does; a query whose client bridge says its client
//!   stopped waiting (`control/cancel`) has its pending answer dropped, as a local client
//!   that ends drops its own, so the server cuts a `step` short.
//! - `drag`: republishes the drag commands that arrive over Zenoh, one `drag` publisher per
//!   remote client, so that the server keeps them apart as it keeps local clients apart.

use std::collections::HashMap;
use std::sync::mpsc;
use std::sync::{Arc, Mutex};
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::node::NodeView;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::prelude::*;
use keel_proto::services::{self, update, SERVER_NODE_NAME};
use keel_proto::Stats;
use keel_proto::{join_id, split_id, ControlRequest, ControlResponse, DragCommand, Namespace};
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::query::Query;
use zenoh::{Session, Wait};

use crate::{key, node, open_services, stopping, wire};

type S = ipc::Service;

/// The latest sample of each stream, for a bridge that joins (or rejoins) later.
#[derive(Default)]
struct Latest {
    scene: Option<ZBytes>,
    stats: Option<ZBytes>,
    state: Option<ZBytes>,
}

pub fn start(ns: &Namespace, session: &Session) -> Result<Vec<JoinHandle<()>>, String> {
    let latest = Arc::new(Mutex::new(Latest::default()));
    let zerr = |what: &'static str| move |e: zenoh::Error| format!("zenoh {what}: {e}");

    // Bridges that join later ask for the latest samples.
    let l = latest.clone();
    let (k_scene, k_stats, k_state) = (
        key(ns, "latest/scene"),
        key(ns, "latest/stats"),
        key(ns, "latest/state"),
    );
    let latest_q = session
        .declare_queryable(key(ns, "latest/*"))
        .callback(move |q: Query| {
            let l = l.lock().expect("latest");
            for (k, v) in [
                (&k_scene, &l.scene),
                (&k_stats, &l.stats),
                (&k_state, &l.state),
            ] {
                if let Some(v) = v {
                    let _ = q.reply(k.as_str(), v.clone()).wait();
                }
            }
        })
        .wait()
        .map_err(zerr("latest queryable"))?;

    // Two control keys, so that access control can tell them apart by key: `control/ping`
    // carries PING only (what every client sends on connecting, and a watcher needs),
    // `control/command` every request (docs/remote.md, "Access control").
    let (ctl_tx, ctl_rx) = mpsc::channel::<(Query, bool)>();
    let mut control_q = Vec::new();
    for (what, ping_only) in [(CONTROL_PING, true), (CONTROL_COMMAND, false)] {
        let tx = ctl_tx.clone();
        control_q.push(
            session
                .declare_queryable(key(ns, what))
                .callback(move |q| {
                    let _ = tx.send((q, ping_only));
                })
                .wait()
                .map_err(zerr("control queryable"))?,
        );
    }
    drop(ctl_tx);
    // The client bridges put the token of a query whose client stopped waiting (docs/remote.md).
    let cancelled = Arc::new(Cancelled::default());
    let c = cancelled.clone();
    let cancel_sub = session
        .declare_subscriber(key(ns, CONTROL_CANCEL))
        .callback(move |s| {
            if let Some(token) = wire::token(&s.payload().to_bytes()) {
                c.add(token);
            }
        })
        .wait()
        .map_err(zerr("cancel subscriber"))?;

    let (drag_tx, drag_rx) = mpsc::channel::<ZBytes>();
    let drag_sub = session
        .declare_subscriber(key(ns, "drag"))
        .callback(move |s| {
            let _ = drag_tx.send(s.payload().clone());
        })
        .wait()
        .map_err(zerr("drag subscriber"))?;

    // The client bridges follow this token: it comes and goes with this bridge.
    let token = session
        .liveliness()
        .declare_token(key(ns, "bridge/server"))
        .wait()
        .map_err(zerr("liveliness token"))?;

    let mut threads = Vec::new();
    let (n, s) = (ns.clone(), session.clone());
    // The drag publishers this bridge made for remote clients, by their id here: the remote
    // client's own publisher id, which `Stats::held_drags` is rewritten to on the way out so
    // that a remote client finds its drags there (it confirms a start by them).
    let remote_ids: RemoteIds = Arc::default();
    let ids = remote_ids.clone();
    threads.push(spawn("out", move || {
        let _keep = (latest_q, token);
        out(&n, &s, &latest, &ids)
    })?);
    // CONTROL_WORKERS threads, each with its own control client, take the queries in turn:
    // a long `step` from one host holds one of them, and the others answer every other
    // host's pings and commands meanwhile (a `resume` that cuts the step short too). With
    // one thread, a remote `step` locked every other remote host out, each told there was
    // no server (found from outside). A client bridge sends one query at a time, so its
    // own requests stay in order.
    let ctl_rx = Arc::new(Mutex::new(ctl_rx));
    let keep = Arc::new((control_q, cancel_sub, session.clone()));
    for _ in 0..CONTROL_WORKERS {
        let (n, rx, c, k) = (ns.clone(), ctl_rx.clone(), cancelled.clone(), keep.clone());
        threads.push(spawn("control", move || {
            let _keep = k;
            control(&n, &rx, &c)
        })?);
    }
    let n = ns.clone();
    threads.push(spawn("drag", move || {
        let _keep = drag_sub;
        drag(&n, drag_rx, &remote_ids)
    })?);
    Ok(threads)
}

pub fn spawn(
    name: &'static str,
    f: impl FnOnce() -> Result<(), String> + Send + 'static,
) -> Result<JoinHandle<()>, String> {
    std::thread::Builder::new()
        .name(name.into())
        .spawn(move || {
            if let Err(e) = f() {
                eprintln!("keel-bridge: {name}: {e}");
            }
        })
        .map_err(|e| format!("cannot start the {name} thread: {e}"))
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> String {
    move |e| format!("{what}: {e:?}")
}

/// The id of the live node of the server's name in the namespace, if any.
fn live_server(config: &iceoryx2::config::Config) -> Option<u128> {
    let mut alive = None;
    let _ = Node::<S>::list(config, |state| {
        if let NodeState::Alive(view) = &state {
            if view
                .details()
                .as_ref()
                .is_some_and(|d| d.name().as_str() == SERVER_NODE_NAME)
            {
                alive = Some(view.id().value());
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    alive
}

/// Whether the node of id `id` is listed in a state iceoryx2 cannot tell (inaccessible,
/// undefined): not known dead.
fn unreadable(config: &iceoryx2::config::Config, id: u128) -> bool {
    let mut found = false;
    let _ = Node::<S>::list(config, |state| {
        if let NodeState::Inaccessible(node) | NodeState::Undefined(node) = &state {
            if node.value() == id {
                found = true;
                return CallbackProgression::Stop;
            }
        }
        CallbackProgression::Continue
    });
    found
}

/// What one check of the namespace's server finds.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Seen {
    /// A live node of the server's name, of this id.
    Alive(u128),
    /// Not seen alive, but not judged gone: a node iceoryx2 cannot read with the id last seen
    /// alive, or a first miss.
    Unsure,
    Gone,
}

/// The server as its bridge judges it, the way the clients judge a local one (docs/client.md):
/// gone only when two checks in a row find no live node of the server's name, and a node
/// iceoryx2 cannot read with the id last seen alive counts as there. A bridge that took one
/// miss for a death told every remote client "the server went away" while the server ran on
/// (the README's test run and a fresh-clone CI run, in keel-bridge's tls test).
#[derive(Default)]
struct ServerWatch {
    last: Option<u128>,
    missed: bool,
}

impl ServerWatch {
    fn check(&mut self, config: &iceoryx2::config::Config) -> Seen {
        match live_server(config) {
            Some(id) => {
                self.last = Some(id);
                self.missed = false;
                Seen::Alive(id)
            }
            None if self.last.is_some_and(|id| unreadable(config, id)) => {
                self.missed = false;
                Seen::Unsure
            }
            None if !std::mem::replace(&mut self.missed, true) => Seen::Unsure,
            None => {
                *self = ServerWatch::default();
                Seen::Gone
            }
        }
    }
}

/// This bridge's drag publisher ids -> the remote clients' own.
type RemoteIds = Arc<Mutex<HashMap<u128, u128>>>;

/// `held_drags` as the remote clients know themselves: a drag held through one of this
/// bridge's publishers names the remote client's publisher instead.
fn translate(stats: &mut Stats, ids: &Mutex<HashMap<u128, u128>>) {
    let ids = ids.lock().expect("remote ids");
    let n = (stats.active_drags as usize).min(stats.held_drags.len());
    for h in &mut stats.held_drags[..n] {
        if let Some(&remote) = ids.get(&join_id(h.publisher)) {
            h.publisher = split_id(remote);
        }
    }
}

fn out(
    ns: &Namespace,
    session: &Session,
    latest: &Mutex<Latest>,
    ids: &Mutex<HashMap<u128, u128>>,
) -> Result<(), String> {
    let node = node(ns)?;
    let config = ns.config();
    let svc = open_services(&node, ns)?;
    let state = svc
        .state
        .subscriber_builder()
        .create()
        .map_err(ipc("state subscriber"))?;
    let scene = svc
        .scene
        .subscriber_builder()
        .create()
        .map_err(ipc("scene subscriber"))?;
    let stats = svc
        .stats
        .subscriber_builder()
        .create()
        .map_err(ipc("stats subscriber"))?;
    let updates = svc
        .updates
        .listener_builder()
        .create()
        .map_err(ipc("updates listener"))?;

    let zerr = |what: &'static str| move |e: zenoh::Error| format!("zenoh {what}: {e}");
    // State and stats: the latest wins. Under congestion a whole sample is dropped here, in
    // the bridge, never a part of one; the server never waits for the link (iceoryx2's safe
    // overflow drops for a slow bridge).
    let pub_state = session
        .declare_publisher(key(ns, "state"))
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .wait()
        .map_err(zerr("state publisher"))?;
    let pub_stats = session
        .declare_publisher(key(ns, "stats"))
        .congestion_control(CongestionControl::Drop)
        .express(true)
        .wait()
        .map_err(zerr("stats publisher"))?;
    // The scene and the BYE must arrive.
    let pub_scene = session
        .declare_publisher(key(ns, "scene"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr("scene publisher"))?;
    let pub_bye = session
        .declare_publisher(key(ns, "bye"))
        .congestion_control(CongestionControl::Block)
        .wait()
        .map_err(zerr("bye publisher"))?;

    let mut server_seen = false;
    let mut watch = ServerWatch::default();
    let mut last_alive_check = Instant::now();
    while !stopping() {
        let mut bye = false;
        let _ = updates.timed_wait(
            |e| bye |= e.id.as_value() == update::BYE,
            Duration::from_millis(100),
        );
        let _ = updates.try_wait(|e| bye |= e.id.as_value() == update::BYE);
        while let Ok(Some(s)) = scene.receive() {
            let z = ZBytes::from(wire::frame(s.user_header(), s.payload()));
            latest.lock().expect("latest").scene = Some(z.clone());
            let _ = pub_scene.put(z).wait();
            server_seen = true;
        }
        while let Ok(Some(s)) = state.receive() {
            let z = ZBytes::from(wire::frame(s.user_header(), s.payload()));
            latest.lock().expect("latest").state = Some(z.clone());
            let _ = pub_state.put(z).wait();
            server_seen = true;
        }
        while let Ok(Some(s)) = stats.receive() {
            let mut st: Stats = *s.payload();
            translate(&mut st, ids);
            let z = ZBytes::from(wire::bytes_of(&st).to_vec());
            latest.lock().expect("latest").stats = Some(z.clone());
            let _ = pub_stats.put(z).wait();
            server_seen = true;
        }
        // A killed server sends no BYE: its node is found dead instead (two checks, 100 ms
        // apart).
        if server_seen && !bye && last_alive_check.elapsed() >= Duration::from_millis(100) {
            last_alive_check = Instant::now();
            bye = watch.check(&config) == Seen::Gone;
        }
        if bye && server_seen {
            server_seen = false;
            watch = ServerWatch::default();
            *latest.lock().expect("latest") = Latest::default();
            let _ = pub_bye.put(ZBytes::from(Vec::new())).wait();
            eprintln!("keel-bridge: the server of `{ns}` is gone");
        }
    }
    Ok(())
}

/// How long a forwarded request may wait for the server's answer. The remote client has its
/// own timeout (5 s for most requests, 60 s for a load) and gives up first.
const ANSWER_TIMEOUT: Duration = Duration::from_secs(130);

/// The control keys under `keel/NS/`: PING alone, and every request.
pub const CONTROL_PING: &str = "control/ping";
pub const CONTROL_COMMAND: &str = "control/command";
/// The key a client bridge puts a query's token on when its client stopped waiting.
pub const CONTROL_CANCEL: &str = "control/cancel";

/// The tokens of the last queries whose clients stopped waiting (a few: a cancel may come
/// before its query is taken from the queue, so the one being forwarded is not enough).
#[derive(Default)]
struct Cancelled(Mutex<std::collections::VecDeque<u64>>);

impl Cancelled {
    const KEPT: usize = 64;

    fn add(&self, token: u64) {
        let mut q = self.0.lock().expect("cancelled tokens");
        if q.len() == Self::KEPT {
            q.pop_front();
        }
        q.push_back(token);
    }

    /// Whether the query of `token` (0: a query without one, never cancelled) was cancelled.
    fn has(&self, token: u64) -> bool {
        token != 0 && self.0.lock().expect("cancelled tokens").contains(&token)
    }
}

/// The control threads of a server's bridge: at most this many remote requests are at the
/// server at once (each thread holds one of the server's control clients: docs/remote.md).
pub const CONTROL_WORKERS: usize = 4;

fn control(
    ns: &Namespace,
    queries: &Mutex<mpsc::Receiver<(Query, bool)>>,
    cancelled: &Cancelled,
) -> Result<(), String> {
    let node = node(ns)?;
    let config = ns.config();
    let control_svc = services::control(&node, ns)
        .open_or_create()
        .map_err(ipc("control service"))?;
    let request_svc = services::control_request(&node, ns)
        .open_or_create()
        .map_err(ipc("control-request service"))?;
    let reply_svc = services::control_reply(&node, ns)
        .open_or_create()
        .map_err(ipc("control-reply service"))?;
    let client = control_svc
        .client_builder()
        .create()
        .map_err(ipc("control client"))?;
    let notify = request_svc
        .notifier_builder()
        .create()
        .map_err(ipc("control-request notifier"))?;
    let replies = reply_svc
        .listener_builder()
        .create()
        .map_err(ipc("control-reply listener"))?;

    while !stopping() {
        let next = queries
            .lock()
            .expect("control queries")
            .recv_timeout(Duration::from_millis(100));
        let (q, ping_only) = match next {
            Ok(q) => q,
            Err(mpsc::RecvTimeoutError::Timeout) => continue,
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        };
        let req = q
            .payload()
            .and_then(|p| wire::read::<ControlRequest>(&p.to_bytes()));
        let Some(req) = req else {
            let _ = q
                .reply_err(ZBytes::from(format!(
                    "a control request is {} bytes (this bridge's keel-proto)",
                    std::mem::size_of::<ControlRequest>()
                )))
                .wait();
            continue;
        };
        if ping_only && req.op != keel_proto::op::PING {
            let _ = q
                .reply_err(ZBytes::from(format!(
                    "{CONTROL_PING} carries PING only, not op {}",
                    req.op
                )))
                .wait();
            continue;
        }
        let token = q
            .attachment()
            .and_then(|a| wire::token(&a.to_bytes()))
            .unwrap_or(0);
        let stop = || cancelled.has(token);
        match forward(&client, &notify, &replies, &config, &req, &stop) {
            Ok(resp) => {
                let _ = q
                    .reply(
                        q.key_expr().clone(),
                        ZBytes::from(wire::bytes_of(&resp).to_vec()),
                    )
                    .wait();
            }
            Err(e) => {
                let _ = q.reply_err(ZBytes::from(e)).wait();
            }
        }
    }
    Ok(())
}

/// Sends one request to the local server and waits for its answer, as keel-client does;
/// drops the pending answer (which cuts a `step` short at the server) once `stopped` says
/// the remote client stopped waiting.
fn forward(
    client: &iceoryx2::port::client::Client<S, ControlRequest, (), ControlResponse, ()>,
    notify: &iceoryx2::port::notifier::Notifier<S>,
    replies: &iceoryx2::port::listener::Listener<S>,
    config: &iceoryx2::config::Config,
    req: &ControlRequest,
    stopped: &dyn Fn() -> bool,
) -> Result<ControlResponse, String> {
    if stopped() {
        return Err("the remote client stopped waiting".into());
    }
    let start = Instant::now();
    let send = || -> Result<_, String> {
        let p = client
            .send_copy(*req)
            .map_err(|e| format!("sending the control request: {e:?}"))?;
        let _ = notify.notify();
        Ok(p)
    };
    let mut server = live_server(config);
    let mut watch = ServerWatch {
        last: server,
        missed: false,
    };
    let mut pending = send()?;
    let mut last_check = Instant::now();
    loop {
        if start.elapsed() > ANSWER_TIMEOUT {
            return Err("no answer from the server".into());
        }
        if stopped() {
            drop(pending);
            return Err("the remote client stopped waiting".into());
        }
        if pending.number_of_server_connections() == 0 {
            // Sent before the server's port existed: send it again once one does.
            std::thread::sleep(Duration::from_millis(10));
            if start.elapsed() > Duration::from_secs(5) {
                return Err("no server in the namespace".into());
            }
            pending = send()?;
            continue;
        }
        if let Ok(Some(r)) = pending.receive() {
            return Ok(*r.payload());
        }
        let _ = replies.timed_wait(|_| {}, Duration::from_millis(50));
        if last_check.elapsed() > Duration::from_millis(250) {
            last_check = Instant::now();
            match watch.check(config) {
                Seen::Gone => return Err("the server died before it answered".into()),
                // Another server than the one sent to (a restart): the request may sit with
                // the dead one's port; the new one gets it again.
                Seen::Alive(now) if Some(now) != server => {
                    server = Some(now);
                    pending = send()?;
                }
                _ => {}
            }
        }
    }
}

/// A remote client's drag publisher, and when it last sent.
struct RemoteClient {
    publisher: Publisher<S, DragCommand, ()>,
    last: Instant,
}

/// A remote client's publisher that has sent nothing for this long is dropped (its drags
/// ended with the lease long before).
const REMOTE_IDLE: Duration = Duration::from_secs(5);

fn drag(
    ns: &Namespace,
    commands: mpsc::Receiver<ZBytes>,
    ids: &Mutex<HashMap<u128, u128>>,
) -> Result<(), String> {
    let node = node(ns)?;
    let own = split_id(node.id().value());
    let svc = services::drag(&node, ns)
        .open_or_create()
        .map_err(ipc("drag service"))?;
    let mut clients: HashMap<(u128, u128), RemoteClient> = HashMap::new();
    let mut refused_publisher = false;
    // Malformed payloads are logged once, then counted: a peer putting junk on the key
    // logged a line each (2000 in a run; found from outside), where the server logs a
    // client's first refusal only.
    let mut malformed = 0u64;
    while !stopping() {
        match commands.recv_timeout(Duration::from_millis(500)) {
            Ok(z) => {
                let Some((origin, publisher, mut cmd)) = wire::drag_unframe(&z.to_bytes()) else {
                    malformed += 1;
                    if malformed == 1 {
                        eprintln!(
                            "keel-bridge: dropped a drag payload of {} bytes (not this \
                             bridge's keel-proto DragCommand); more are counted, not logged",
                            z.len()
                        );
                    }
                    continue;
                };
                // The client bridge checked the sender's identity in its domain and sends
                // the zero node for a command that failed it: the server refuses that one
                // (not_senders_node) and counts it. Any other becomes this node's own.
                if cmd.client_node != [0; 2] {
                    cmd.client_node = own;
                }
                let c = match clients.entry((origin, publisher)) {
                    std::collections::hash_map::Entry::Occupied(o) => o.into_mut(),
                    std::collections::hash_map::Entry::Vacant(v) => {
                        match svc.publisher_builder().create() {
                            Ok(p) => {
                                let mine = p.id().value();
                                ids.lock().expect("remote ids").insert(mine, publisher);
                                v.insert(RemoteClient {
                                    publisher: p,
                                    last: Instant::now(),
                                })
                            }
                            Err(e) => {
                                if !refused_publisher {
                                    eprintln!(
                                        "keel-bridge: no drag publisher for a remote client: \
                                         {e:?}"
                                    );
                                    refused_publisher = true;
                                }
                                continue;
                            }
                        }
                    }
                };
                c.last = Instant::now();
                let _ = c.publisher.send_copy(cmd);
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        clients.retain(|_, c| {
            let keep = c.last.elapsed() < REMOTE_IDLE;
            if !keep {
                ids.lock()
                    .expect("remote ids")
                    .remove(&c.publisher.id().value());
            }
            keep
        });
    }
    if malformed > 1 {
        eprintln!("keel-bridge: dropped {malformed} malformed drag payloads in all");
    }
    Ok(())
}
