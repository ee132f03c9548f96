//! The bridge on a client's host: it creates the server's services in its own iceoryx2
//! domain, with keel_proto's builders, and mirrors them. Three threads, each with its own
//! node:
//! - `mirror`: publishes on `state`, `scene` and `stats` what arrives over Zenoh, in order,
//!   and notifies `updates` as the server does (BYE included). When the server's bridge
//!   appears it first asks it for the latest scene, stats and state, so a late joiner here
//!   gets them at once.
//! - `control`: serves the `control` service by querying Zenoh; the answer names this
//!   bridge's node as the server's, so the clients here watch a node they can see. A client
//!   that stops waiting (ends, or dies) before its answer comes has its query cancelled at
//!   the server's bridge (`control/cancel`), which cuts a `step` short as for a local one.
//! - `drag`: forwards the drag commands of the clients here, after the server's identity
//!   check (docs/protocol.md, "Identity") done here, where the senders' nodes are visible,
//!   and ends the drags of a client whose node dies here.

use std::collections::{HashMap, HashSet};
use std::sync::mpsc;
use std::thread::JoinHandle;
use std::time::{Duration, Instant};

use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use keel_proto::services::{self, update};
use keel_proto::{action, join_id, split_id, ControlRequest, ControlResponse, DragCommand};
use keel_proto::{Namespace, Particle, SceneHeader, SceneItem, StateHeader, Stats};
use zenoh::bytes::ZBytes;
use zenoh::qos::CongestionControl;
use zenoh::sample::SampleKind;
use zenoh::{Session, Wait};

use crate::server_side::{spawn, CONTROL_CANCEL, CONTROL_COMMAND, CONTROL_PING};
use crate::{key, node, open_services, stopping, wire, PubSub};

type S = ipc::Service;

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
enum Kind {
    State,
    Scene,
    Stats,
}

enum Msg {
    /// A sample as the server's bridge put it.
    Live(Kind, ZBytes),
    /// The server is gone: its bridge said so (the server's BYE, or its node found dead).
    Bye,
    /// The server's bridge left the link (its liveliness token went): the server is taken
    /// for gone unless the bridge is back within [`LINK_GRACE`].
    Left,
    /// The server's bridge is there (again): ask it for the latest samples.
    Joined,
}

/// How long the server's bridge may be off the link before this host's clients are told the
/// server is gone. A token that goes and comes back within it (a transient loss of the
/// link) ends nobody; the clients see no states meanwhile.
pub const LINK_GRACE: Duration = Duration::from_secs(2);

pub fn start(ns: &Namespace, session: &Session) -> Result<Vec<JoinHandle<()>>, String> {
    let zerr = |what: &'static str| move |e: zenoh::Error| format!("zenoh {what}: {e}");
    let (tx, rx) = mpsc::channel::<Msg>();
    let mut subs = Vec::new();
    for (what, kind) in [
        ("state", Kind::State),
        ("scene", Kind::Scene),
        ("stats", Kind::Stats),
    ] {
        let tx = tx.clone();
        subs.push(
            session
                .declare_subscriber(key(ns, what))
                .callback(move |s| {
                    let _ = tx.send(Msg::Live(kind, s.payload().clone()));
                })
                .wait()
                .map_err(zerr("subscriber"))?,
        );
    }
    let t = tx.clone();
    subs.push(
        session
            .declare_subscriber(key(ns, "bye"))
            .callback(move |_| {
                let _ = t.send(Msg::Bye);
            })
            .wait()
            .map_err(zerr("bye subscriber"))?,
    );
    let t = tx;
    let alive = session
        .liveliness()
        .declare_subscriber(key(ns, "bridge/server"))
        .history(true)
        .callback(move |s| {
            let _ = t.send(match s.kind() {
                SampleKind::Put => Msg::Joined,
                SampleKind::Delete => Msg::Left,
            });
        })
        .wait()
        .map_err(zerr("liveliness subscriber"))?;
    let drag_pub = session
        .declare_publisher(key(ns, "drag"))
        .congestion_control(CongestionControl::Block)
        .express(true)
        .wait()
        .map_err(zerr("drag publisher"))?;

    let mut threads = Vec::new();
    let (n, s) = (ns.clone(), session.clone());
    threads.push(spawn("mirror", move || {
        let _keep = (subs, alive);
        mirror(&n, &s, rx)
    })?);
    let (n, s) = (ns.clone(), session.clone());
    threads.push(spawn("control", move || control(&n, &s))?);
    let n = ns.clone();
    threads.push(spawn("drag", move || drag(&n, &drag_pub))?);
    Ok(threads)
}

fn ipc<E: std::fmt::Debug>(what: &'static str) -> impl Fn(E) -> String {
    move |e| format!("{what}: {e:?}")
}

struct Mirror {
    state: Option<Publisher<S, [Particle], StateHeader>>,
    scene: Option<Publisher<S, [SceneItem], SceneHeader>>,
    stats: Publisher<S, Stats, ()>,
    updates: iceoryx2::port::notifier::Notifier<S>,
    state_svc: PubSub<[Particle], StateHeader>,
    scene_svc: PubSub<[SceneItem], SceneHeader>,
    /// (generation, tick) of the last state published since the server (re)appeared: a
    /// "latest" answer no newer than that is not published (it would go back in time).
    last_state: Option<(u64, u64)>,
    bad_payloads: u64,
    /// Live states received over the link, and the ticks between two of them (of one server
    /// run, with steps taken between them) whose states never came: dropped under congestion
    /// on the way. Logged at exit.
    live_states: u64,
    ticks_missed: u64,
    /// The steps of the last state published (its header's `steps`).
    last_steps: u64,
}

impl Mirror {
    fn notify(&self, id: usize) {
        let _ = self.updates.notify_with_custom_event_id(EventId::new(id));
    }

    fn bad(&mut self, kind: Kind, len: usize) {
        self.bad_payloads += 1;
        if self.bad_payloads == 1 {
            eprintln!(
                "keel-bridge: dropped a {kind:?} payload of {len} bytes (not a sample of this \
                 bridge's keel-proto: build both bridges from the same version)"
            );
        }
    }

    fn publish(&mut self, kind: Kind, z: &ZBytes, latest: bool) -> Result<(), String> {
        let b = z.to_bytes();
        match kind {
            Kind::State => {
                let Some(f) = wire::unframe::<StateHeader, Particle>(&b) else {
                    self.bad(kind, b.len());
                    return Ok(());
                };
                let at = (f.header.generation, f.header.tick);
                if latest && self.last_state.is_some_and(|l| l >= at) {
                    return Ok(());
                }
                if !latest {
                    self.live_states += 1;
                    // A tick gap is a loss only as far as steps were taken in it: while paused
                    // the server's ticks go on and it publishes nothing (docs/protocol.md),
                    // and a resume's state comes with the pause's steps (a 3 s pause counted
                    // 180 lost; found from outside). So the states missed are the ticks'
                    // worth of the steps not seen, at most the gap.
                    if let Some((g, t)) = self.last_state {
                        let per_tick = u64::from(f.header.substeps.max(1));
                        let stepped = f.header.steps.saturating_sub(self.last_steps) / per_tick;
                        if g == at.0 && at.1 > t + 1 && stepped > 1 {
                            self.ticks_missed += (stepped - 1).min(at.1 - t - 1);
                        }
                    }
                }
                self.last_steps = f.header.steps;
                self.last_state = Some(at);
                if self.state.is_none() {
                    self.state = Some(
                        self.state_svc
                            .publisher_builder()
                            .initial_max_slice_len(f.count.max(1))
                            .allocation_strategy(AllocationStrategy::PowerOfTwo)
                            .create()
                            .map_err(ipc("state publisher"))?,
                    );
                }
                let p = self.state.as_ref().expect("just created");
                let mut s = p
                    .loan_slice_uninit(f.count)
                    .map_err(ipc("loaning a state sample"))?;
                *s.user_header_mut() = f.header;
                wire::fill(s.payload_mut(), f.items);
                // SAFETY: `fill` wrote every element.
                let s = unsafe { s.assume_init() };
                s.send().map_err(ipc("sending a state sample"))?;
                self.notify(update::STATE);
            }
            Kind::Scene => {
                let Some(f) = wire::unframe::<SceneHeader, SceneItem>(&b) else {
                    self.bad(kind, b.len());
                    return Ok(());
                };
                if self.scene.is_none() {
                    self.scene = Some(
                        self.scene_svc
                            .publisher_builder()
                            .initial_max_slice_len(f.count.max(1))
                            .allocation_strategy(AllocationStrategy::PowerOfTwo)
                            .create()
                            .map_err(ipc("scene publisher"))?,
                    );
                }
                let p = self.scene.as_ref().expect("just created");
                let mut s = p
                    .loan_slice_uninit(f.count)
                    .map_err(ipc("loaning a scene sample"))?;
                *s.user_header_mut() = f.header;
                wire::fill(s.payload_mut(), f.items);
                // SAFETY: `fill` wrote every element.
                let s = unsafe { s.assume_init() };
                s.send().map_err(ipc("sending a scene sample"))?;
                self.notify(update::SCENE);
            }
            Kind::Stats => {
                let Some(st) = wire::read::<Stats>(&b) else {
                    self.bad(kind, b.len());
                    return Ok(());
                };
                self.stats
                    .send_copy(st)
                    .map_err(ipc("sending a stats sample"))?;
                self.notify(update::STATS);
            }
        }
        Ok(())
    }

    fn update_connections(&self) {
        if let Some(p) = &self.state {
            let _ = p.update_connections();
        }
        if let Some(p) = &self.scene {
            let _ = p.update_connections();
        }
        let _ = self.stats.update_connections();
    }
}

fn mirror(ns: &Namespace, session: &Session, rx: mpsc::Receiver<Msg>) -> Result<(), String> {
    let node = node(ns)?;
    let svc = open_services(&node, ns)?;
    let mut m = Mirror {
        state: None,
        scene: None,
        stats: svc
            .stats
            .publisher_builder()
            .create()
            .map_err(ipc("stats publisher"))?,
        updates: svc
            .updates
            .notifier_builder()
            .create()
            .map_err(ipc("updates notifier"))?,
        state_svc: svc.state,
        scene_svc: svc.scene,
        last_state: None,
        bad_payloads: 0,
        live_states: 0,
        ticks_missed: 0,
        last_steps: 0,
    };
    let latest_key = key(ns, "latest/*");
    let mut last_update = Instant::now();
    // Since when the server's bridge is off the link, while within LINK_GRACE.
    let mut left: Option<Instant> = None;
    while !stopping() {
        if left.is_some_and(|t| t.elapsed() >= LINK_GRACE) {
            left = None;
            eprintln!(
                "keel-bridge: the server's bridge of `{ns}` has been off the link for {LINK_GRACE:?}: \
                 the server is gone for this host's clients"
            );
            m.last_state = None;
            m.notify(update::BYE);
        }
        match rx.recv_timeout(Duration::from_millis(50)) {
            Ok(Msg::Live(kind, z)) => m.publish(kind, &z, false)?,
            Ok(Msg::Bye) => {
                left = None;
                eprintln!("keel-bridge: the server's bridge of `{ns}` says the server is gone");
                m.last_state = None;
                m.notify(update::BYE);
            }
            Ok(Msg::Left) => {
                if left.is_none() {
                    eprintln!(
                        "keel-bridge: the server's bridge of `{ns}` left the link; waiting up to \
                         {LINK_GRACE:?} for it"
                    );
                    left = Some(Instant::now());
                }
            }
            Ok(Msg::Joined) => {
                if left.take().is_some() {
                    eprintln!("keel-bridge: the server's bridge of `{ns}` is back on the link");
                }
                m.last_state = None;
                let replies = session
                    .get(&latest_key)
                    .consolidation(zenoh::query::ConsolidationMode::None)
                    .timeout(Duration::from_secs(5))
                    .wait()
                    .map_err(|e| format!("zenoh get {latest_key}: {e}"))?;
                let mut got = Vec::new();
                while let Ok(r) = replies.recv() {
                    if let Ok(s) = r.result() {
                        let kind = match s.key_expr().as_str().rsplit('/').next() {
                            Some("scene") => Kind::Scene,
                            Some("stats") => Kind::Stats,
                            Some("state") => Kind::State,
                            _ => continue,
                        };
                        got.push((kind, s.payload().clone()));
                    }
                }
                // The scene first: a state is read against its scene.
                got.sort_by_key(|(k, _)| *k != Kind::Scene);
                for (kind, z) in got {
                    m.publish(kind, &z, true)?;
                }
            }
            Err(mpsc::RecvTimeoutError::Timeout) => {}
            Err(mpsc::RecvTimeoutError::Disconnected) => break,
        }
        // New subscribers here get the history even while nothing arrives (paused).
        if last_update.elapsed() >= Duration::from_millis(50) {
            last_update = Instant::now();
            m.update_connections();
        }
    }
    eprintln!(
        "keel-bridge: {} states over the link, {} ticks' states not received",
        m.live_states, m.ticks_missed
    );
    Ok(())
}

/// Longest a request waits for the server's bridge to answer (clients give up earlier).
const QUERY_TIMEOUT: Duration = Duration::from_secs(130);
/// How long a request that nobody answered is asked again (while its client waits; a
/// killed client cannot say it stopped waiting, so not longer than this).
const RETRY_FOR: Duration = Duration::from_secs(20);

fn control(ns: &Namespace, session: &Session) -> Result<(), String> {
    let node = node(ns)?;
    let config = ns.config();
    let own = split_id(node.id().value());
    let control_svc = services::control(&node, ns)
        .open_or_create()
        .map_err(ipc("control service"))?;
    let request_svc = services::control_request(&node, ns)
        .open_or_create()
        .map_err(ipc("control-request service"))?;
    let reply_svc = services::control_reply(&node, ns)
        .open_or_create()
        .map_err(ipc("control-reply service"))?;
    let requests = request_svc
        .listener_builder()
        .create()
        .map_err(ipc("control-request listener"))?;
    let replied = reply_svc
        .notifier_builder()
        .create()
        .map_err(ipc("control-reply notifier"))?;
    // Last, as the server does: clients take an answer as "the server is ready".
    let server = control_svc
        .server_builder()
        .create()
        .map_err(ipc("control server"))?;
    let (k_ping, k_command) = (key(ns, CONTROL_PING), key(ns, CONTROL_COMMAND));
    let k_cancel = key(ns, CONTROL_CANCEL);
    // Each query's token, for its cancel: unique among the client bridges of a server (this
    // node's id, then a count).
    let mut token = {
        let id = node.id().value();
        ((id as u64) ^ ((id >> 64) as u64)) | 1
    };
    let mut unanswered_logged = false;
    while !stopping() {
        let _ = requests.timed_wait(|_| {}, Duration::from_millis(100));
        let _ = requests.try_wait(|_| {});
        while let Ok(Some(active)) = server.receive() {
            let req: ControlRequest = *active.payload();
            let started = Instant::now();
            let k = if req.op == keel_proto::op::PING {
                &k_ping
            } else {
                &k_command
            };
            token = token.wrapping_add(2);
            // A client that ends drops its pending answer; one that is killed leaves it to
            // the cleanup of its dead node's resources, done here while it is waited for.
            let last_scan = std::cell::Cell::new(Instant::now());
            // A bridge told to stop waits for nobody: its query is cancelled (so the server's
            // bridge drops the request, and the server cuts a step it started) and the
            // bridge ends. It waited out the query's 130 s with a remote `step` running on
            // (found from outside).
            let waiting = || {
                if last_scan.get().elapsed() >= LIVENESS_CHECK {
                    last_scan.set(Instant::now());
                    remove_dead_nodes(&config);
                }
                active.is_connected() && !stopping()
            };
            let q = Query {
                key: k,
                cancel: &k_cancel,
                token,
            };
            let (mut answer, mut error) = ask(session, &q, &req, &waiting);
            // No server's bridge reached yet (the link is coming up, the server restarting):
            // ask again while the client still waits, as a local client resends a request
            // sent before the server's port existed.
            while answer.is_none()
                && active.is_connected()
                && !stopping()
                && started.elapsed() < RETRY_FOR
            {
                std::thread::sleep(Duration::from_millis(200));
                (answer, error) = ask(session, &q, &req, &waiting);
            }
            match answer {
                Some(mut resp) => {
                    // The clients here watch the server's liveness through this node.
                    resp.server_node = own;
                    let _ = active.send_copy(resp);
                    let _ = replied.notify();
                }
                None => {
                    // No answer, as from a namespace whose server is gone: the client times
                    // out ("its services exist but nobody answers"). A client that stopped
                    // waiting wants none.
                    if !unanswered_logged && active.is_connected() && !stopping() {
                        eprintln!("keel-bridge: a control request went unanswered: {error}");
                        unanswered_logged = true;
                    }
                }
            }
        }
    }
    Ok(())
}

/// Removes the resources of the dead nodes in the namespace (a killed client's ports).
fn remove_dead_nodes(config: &iceoryx2::config::Config) {
    let _ = Node::<S>::list(config, |state| {
        if let NodeState::Dead(view) = state {
            let _ = view.try_remove_stale_resources();
        }
        CallbackProgression::Continue
    });
}

/// Where a control query goes, and the token its cancel names.
struct Query<'a> {
    key: &'a str,
    cancel: &'a str,
    token: u64,
}

/// One control query over Zenoh: the server's answer, or why there is none. While it waits
/// it checks that its client still does (`waiting`); once not, it cancels the query at the
/// server's bridge and gives up.
fn ask(
    session: &Session,
    q: &Query,
    req: &ControlRequest,
    waiting: &dyn Fn() -> bool,
) -> (Option<ControlResponse>, String) {
    let mut answer = None;
    let mut error = String::from("no server's bridge answered");
    let token = q.token.to_le_bytes().to_vec();
    match session
        .get(q.key)
        .payload(ZBytes::from(wire::bytes_of(req).to_vec()))
        .attachment(ZBytes::from(token.clone()))
        .timeout(QUERY_TIMEOUT)
        .wait()
    {
        Ok(replies) => {
            let deadline = Instant::now() + QUERY_TIMEOUT;
            loop {
                let r = match replies.recv_timeout(Duration::from_millis(100)) {
                    Ok(Some(r)) => r,
                    // Its client stopped waiting: the server's bridge drops the request.
                    Ok(None) if !waiting() => {
                        let _ = session
                            .put(q.cancel, ZBytes::from(token))
                            .congestion_control(CongestionControl::Block)
                            .wait();
                        error = "the client stopped waiting".into();
                        break;
                    }
                    Ok(None) if Instant::now() < deadline => continue,
                    // The query's end (its timeout, or every reply in).
                    _ => break,
                };
                match r.result() {
                    Ok(s) => {
                        answer = wire::read::<ControlResponse>(&s.payload().to_bytes());
                        if answer.is_none() {
                            error = format!(
                                "an answer of {} bytes (not this bridge's keel-proto)",
                                s.payload().len()
                            );
                        }
                    }
                    Err(e) => error = String::from_utf8_lossy(&e.payload().to_bytes()).into(),
                }
                if answer.is_some() {
                    break;
                }
            }
        }
        Err(e) => error = format!("zenoh get: {e}"),
    }
    (answer, error)
}

/// How often the drag subscriber is read: commands wait at most this long here.
const DRAG_POLL: Duration = Duration::from_millis(1);
/// How often the nodes of clients holding drags are checked, as the server does.
const LIVENESS_CHECK: Duration = Duration::from_millis(100);
/// Publishers remembered after they are no longer listed (as the server: its last 64).
const SEEN_MAX: usize = 64;

/// The drags a local client holds, by the publisher that sent them.
struct Holder {
    node: u128,
    handles: HashSet<u32>,
}

fn drag(ns: &Namespace, out: &zenoh::pubsub::Publisher<'_>) -> Result<(), String> {
    let node = node(ns)?;
    let origin = node.id().value();
    let config = ns.config();
    let svc = services::drag(&node, ns)
        .open_or_create()
        .map_err(ipc("drag service"))?;
    let sub = svc
        .subscriber_builder()
        .create()
        .map_err(ipc("drag subscriber"))?;
    let mut seen: HashMap<u128, u128> = HashMap::new();
    let mut holders: HashMap<u128, Holder> = HashMap::new();
    let mut last_check = Instant::now();
    let send = |publisher: u128, cmd: &DragCommand| {
        let _ = out
            .put(ZBytes::from(wire::drag_frame(origin, publisher, cmd)))
            .wait();
    };
    while !stopping() {
        std::thread::sleep(DRAG_POLL);
        while let Ok(Some(s)) = sub.receive() {
            let publisher = s.origin();
            let pid = publisher.value();
            let mut cmd = *s.payload();
            // The sender's node as the drag service registers its publisher.
            let mut sender = None;
            svc.dynamic_config().list_publishers(|d| {
                if d.publisher_id == publisher {
                    sender = Some(d.node_id.value());
                    CallbackProgression::Stop
                } else {
                    CallbackProgression::Continue
                }
            });
            if let Some(n) = sender {
                if seen.len() >= SEEN_MAX && !seen.contains_key(&pid) {
                    seen.clear();
                }
                seen.insert(pid, n);
            }
            let sender = sender.or_else(|| seen.get(&pid).copied());
            let claimed = join_id(cmd.client_node);
            let genuine = sender == Some(claimed) && claimed != 0;
            if cmd.action != action::END {
                if genuine {
                    let h = holders.entry(pid).or_insert_with(|| Holder {
                        node: claimed,
                        handles: HashSet::new(),
                    });
                    h.handles.insert(cmd.handle);
                } else {
                    // The server refuses and counts a command naming no node.
                    cmd.client_node = [0; 2];
                }
            } else if let Some(h) = holders.get_mut(&pid) {
                h.handles.remove(&cmd.handle);
            }
            send(pid, &cmd);
        }
        holders.retain(|_, h| !h.handles.is_empty());
        if !holders.is_empty() && last_check.elapsed() >= LIVENESS_CHECK {
            last_check = Instant::now();
            let mut alive = HashSet::new();
            let listed = Node::<S>::list(&config, |state| {
                if let NodeState::Alive(v) = &state {
                    alive.insert(iceoryx2::node::NodeView::id(v).value());
                }
                CallbackProgression::Continue
            });
            if listed.is_ok() {
                holders.retain(|&pid, h| {
                    if alive.contains(&h.node) {
                        return true;
                    }
                    // Its client died here: end its drags now, not a lease later.
                    for &handle in &h.handles {
                        let end = DragCommand {
                            client_node: split_id(h.node),
                            handle,
                            action: action::END,
                            ..Default::default()
                        };
                        send(pid, &end);
                    }
                    false
                });
            }
        }
    }
    Ok(())
}
