//! The connection to one server: its ports, the control round trip, drags and the waits.

use std::time::{Duration, Instant};

use iceoryx2::config::Config;
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::port::client::Client as RrClient;
use iceoryx2::port::listener::{Listener, ListenerWaitError};
use iceoryx2::port::notifier::Notifier;
use iceoryx2::port::publisher::Publisher;
use iceoryx2::port::subscriber::Subscriber;
use iceoryx2::prelude::*;
use iceoryx2::service::port_factory::{event, publish_subscribe, request_response};
use iceoryx2_bb_posix::signal::SignalHandler;

use keel_proto::services::{self, limits, update, CONTROL_TIMEOUT};
use keel_proto::DRAG_REFRESH_MS;
use keel_proto::{action, drag_kind, join_id, op, split_id, ControlRequest, ControlResponse};
use keel_proto::{DragCommand, Namespace, Particle, SceneHeader, SceneItem, StateHeader, Stats};

use crate::error::{ipc, Error};

/// A request's timeout when no server port took it (none exists, or not yet).
const NOBODY_TOOK: &str = "no server took the control request";
/// How long a connecting client waits for the answer to one ping before it sends another.
const PING_RETRY: Duration = Duration::from_secs(1);

type S = ipc::Service;

/// How long a wait blocks at most before it checks the server's liveness again.
const WAIT_SLICE: Duration = Duration::from_millis(100);
/// How long a load or `set` may take to answer: the server builds the scene off its tick
/// thread, and a scene file of tens of MB takes a second or more to read, parse and build.
const LOAD_TIMEOUT: Duration = Duration::from_secs(60);
/// How often the server node's liveness is looked up while waiting.
const ALIVE_CHECK: Duration = Duration::from_millis(250);

/// The server's state as a control answer reports it.
#[derive(Clone, Debug, PartialEq)]
pub struct Status {
    pub tick: u64,
    pub steps: u64,
    pub generation: u64,
    pub particle_count: u64,
    pub rate_hz: f64,
    pub paused: bool,
    pub message: String,
}

impl From<&ControlResponse> for Status {
    fn from(r: &ControlResponse) -> Self {
        Status {
            tick: r.tick,
            steps: r.steps,
            generation: r.generation,
            particle_count: r.particle_count,
            rate_hz: r.rate_hz,
            paused: r.paused != 0,
            message: r.message().to_string(),
        }
    }
}

/// A copy of one published state.
#[derive(Clone, Debug, PartialEq)]
pub struct StateSample {
    pub header: StateHeader,
    pub particles: Vec<Particle>,
}

impl StateSample {
    /// A copy of a received sample: its header, and the particles its count says (never more
    /// than the payload holds).
    fn copy_of(header: StateHeader, payload: &[Particle]) -> StateSample {
        let n = (header.particle_count as usize).min(payload.len());
        StateSample {
            header,
            particles: payload[..n].to_vec(),
        }
    }
}

/// A copy of the published scene: everything to draw besides the particles (see
/// `keel_proto::item` for the kinds).
#[derive(Clone, Debug, PartialEq)]
pub struct SceneTopology {
    pub header: SceneHeader,
    pub items: Vec<SceneItem>,
}

impl SceneTopology {
    /// The items of one kind (`keel_proto::item`).
    pub fn of_kind(&self, kind: u32) -> impl Iterator<Item = &SceneItem> + '_ {
        self.items.iter().filter(move |i| i.kind == kind)
    }

    /// The penalty line (`effects.penalty`), if the scene has one: its `point`, unit
    /// `direction` and stiffness `value`.
    pub fn penalty_line(&self) -> Option<&SceneItem> {
        self.of_kind(keel_proto::item::PENALTY_LINE).next()
    }

    pub fn edges(&self) -> impl Iterator<Item = (u32, u32)> + '_ {
        self.items
            .iter()
            .filter(|i| i.kind == keel_proto::item::EDGE)
            .map(|i| (i.a, i.b))
    }

    pub fn pinned(&self) -> impl Iterator<Item = u32> + '_ {
        self.items
            .iter()
            .filter(|i| i.kind == keel_proto::item::PIN)
            .map(|i| i.a)
    }
}

/// A drag this client holds: the last command sent, resent by [`Client::refresh`].
#[derive(Clone, Debug)]
pub struct Drag {
    cmd: DragCommand,
}

impl Drag {
    pub fn particle(&self) -> u64 {
        self.cmd.particle
    }

    pub fn handle(&self) -> u32 {
        self.cmd.handle
    }
}

pub struct Client {
    ns: Namespace,
    // Ports first: they must go before their services and the node.
    control: RrClient<S, ControlRequest, (), ControlResponse, ()>,
    control_request: Notifier<S>,
    control_reply: Listener<S>,
    updates: Listener<S>,
    drag: Option<Publisher<S, DragCommand, ()>>,
    state: Option<Subscriber<S, [Particle], StateHeader>>,
    scene: Option<Subscriber<S, [SceneItem], SceneHeader>>,
    stats: Option<Subscriber<S, Stats, ()>>,
    state_service: publish_subscribe::PortFactory<S, [Particle], StateHeader>,
    scene_service: publish_subscribe::PortFactory<S, [SceneItem], SceneHeader>,
    stats_service: publish_subscribe::PortFactory<S, Stats, ()>,
    drag_service: publish_subscribe::PortFactory<S, DragCommand, ()>,
    _control_service: request_response::PortFactory<S, ControlRequest, (), ControlResponse, ()>,
    _events: [event::PortFactory<S>; 3],
    node: Node<S>,
    config: Config,
    /// SIGINT and SIGTERM end waits with [`Error::Interrupted`] (see [`Client::connect_with`]).
    handle_signals: bool,
    /// A termination request (SIGINT, SIGTERM) arrived; iceoryx2 reports it once, so it is
    /// kept here for every later wait.
    terminated: bool,
    server_node: u128,
    last_alive_check: Instant,
    /// The last liveness check did not see the server's node alive (one miss is not enough:
    /// see [`Connection::check_alive`]).
    missed_alive: bool,
    next_handle: u32,
    /// Drags of handles up to this one were started before the server last went away
    /// ([`Client::gone`]): refused.
    stale_handles: u32,
    seq: u64,
    /// Drags refreshed during this client's own waits for an answer ([`Client::keep_refreshed`]),
    /// and when they were last.
    kept: Vec<(DragCommand, Option<Instant>)>,
    kept_refreshed: Instant,
    latest_scene: Option<SceneTopology>,
    /// The newest state received, while it says the server is paused: what a wait for the
    /// state returns while no new one comes.
    paused_state: Option<StateSample>,
    /// The particle count of the server's scene at the last answer.
    pub particle_count: u64,
}

impl Drop for Client {
    /// The last one out (the server gone) removes iceoryx2's node counter; the ports,
    /// services and node go right after, with the fields.
    fn drop(&mut self) {
        // A server that died leaves its node behind: clean it up first.
        let _ = self.node.try_cleanup_dead_nodes();
        services::remove_node_counter(&self.ns, 1);
    }
}

struct Services {
    state: publish_subscribe::PortFactory<S, [Particle], StateHeader>,
    scene: publish_subscribe::PortFactory<S, [SceneItem], SceneHeader>,
    stats: publish_subscribe::PortFactory<S, Stats, ()>,
    drag: publish_subscribe::PortFactory<S, DragCommand, ()>,
    control: request_response::PortFactory<S, ControlRequest, (), ControlResponse, ()>,
    updates: event::PortFactory<S>,
    request: event::PortFactory<S>,
    reply: event::PortFactory<S>,
}

/// The limit a port or service of this kind ran into, if the iceoryx2 error `e` says so
/// (its variants are named `ExceedsMax...`), else the plain iceoryx2 error.
fn limit_or_ipc<E: std::fmt::Debug>(port: &'static str) -> impl Fn(E) -> Error {
    move |e| {
        let name = format!("{e:?}");
        full(port, &name).unwrap_or_else(|| Error::Ipc(format!("{port}: {name}")))
    }
}

/// [`Error::Full`] when `iceoryx2_error` names a limit, saying which and how it is sized.
fn full(port: &'static str, iceoryx2_error: &str) -> Option<Error> {
    use keel_proto::services::{MAX_CONTROL_CLIENTS, MAX_DRAG_PUBLISHERS, MAX_NODES};
    use keel_proto::services::{MAX_STATS_SUBSCRIBERS, MAX_SUBSCRIBERS};
    let (what, limit, sizing) = if iceoryx2_error.contains("ExceedsMaxSupportedSubscribers") {
        if port == "stats subscriber" {
            let sizing = format!(
                "{} watchers + {} viewers + {} drag clients confirming a start",
                limits::WATCHERS,
                limits::VIEWERS,
                limits::DRAG_STARTS
            );
            ("`stats` subscriber slots", MAX_STATS_SUBSCRIBERS, sizing)
        } else {
            let what = if port == "scene subscriber" {
                "`scene` subscriber slots"
            } else {
                "`state` subscriber slots"
            };
            let sizing = format!(
                "{} watchers + {} viewers",
                limits::WATCHERS,
                limits::VIEWERS
            );
            (what, MAX_SUBSCRIBERS, sizing)
        }
    } else if iceoryx2_error.contains("ExceedsMaxSupportedPublishers") {
        let sizing = format!(
            "{} drag clients + {} viewers",
            limits::DRAG_CLIENTS,
            limits::VIEWERS
        );
        ("drag-client slots", MAX_DRAG_PUBLISHERS, sizing)
    } else if iceoryx2_error.contains("ExceedsMaxSupportedClients") {
        let sizing = format!(
            "{} drag clients + {} watchers + {} viewers + {} other commands",
            limits::DRAG_CLIENTS,
            limits::WATCHERS,
            limits::VIEWERS,
            limits::COMMANDS
        );
        ("control-client slots", MAX_CONTROL_CLIENTS, sizing)
    } else if iceoryx2_error.contains("ExceedsMaxNumberOfNodes")
        || iceoryx2_error.contains("ExceedsMaxSupportedListeners")
        || iceoryx2_error.contains("ExceedsMaxSupportedNotifiers")
    {
        let sizing = format!(
            "{} servers + {MAX_CONTROL_CLIENTS} clients of every kind",
            limits::SERVERS
        );
        ("process slots (iceoryx2 nodes)", MAX_NODES, sizing)
    } else {
        return None;
    };
    Some(Error::Full {
        what,
        limit,
        sizing,
    })
}

/// Opens (never creates: only the server does) every service of the namespace. The error is
/// [`Error::Full`] when the services are there but have no room for one more process, else the
/// iceoryx2 error as text (the services may not exist yet).
fn open_services(node: &Node<S>, ns: &Namespace) -> Result<Services, Result<String, Error>> {
    let e = |what: &str, err: &dyn std::fmt::Debug| {
        let name = format!("{err:?}");
        match full("service", &name) {
            Some(f) => Err(f),
            None => Ok(format!("{what}: {name}")),
        }
    };
    Ok(Services {
        state: services::state(node, ns)
            .open()
            .map_err(|x| e("state", &x))?,
        scene: services::scene(node, ns)
            .open()
            .map_err(|x| e("scene", &x))?,
        stats: services::stats(node, ns)
            .open()
            .map_err(|x| e("stats", &x))?,
        drag: services::drag(node, ns).open().map_err(|x| e("drag", &x))?,
        control: services::control(node, ns)
            .open()
            .map_err(|x| e("control", &x))?,
        updates: services::updates(node, ns)
            .open()
            .map_err(|x| e("updates", &x))?,
        request: services::control_request(node, ns)
            .open()
            .map_err(|x| e("control-request", &x))?,
        reply: services::control_reply(node, ns)
            .open()
            .map_err(|x| e("control-reply", &x))?,
    })
}

impl Client {
    /// Connects to the server of `namespace`, waiting up to `timeout` for it to appear and
    /// answer. Fails with [`Error::NoServer`] when it does not.
    pub fn connect(namespace: &str, timeout: Duration) -> Result<Client, Error> {
        Self::connect_with(namespace, timeout, false)
    }

    /// As [`Client::connect`]; with `handle_signals`, SIGINT and SIGTERM no longer end the
    /// process but make waits return [`Error::Interrupted`] and [`Client::idle`] false, so
    /// the caller can release its drags first (the `keel` CLI does).
    pub fn connect_with(
        namespace: &str,
        timeout: Duration,
        handle_signals: bool,
    ) -> Result<Client, Error> {
        iceoryx2::prelude::set_log_level_from_env_or(LogLevel::Error);
        let ns = Namespace::new(namespace).map_err(|e| Error::Invalid(e.to_string()))?;
        let config = ns.config();
        let node = NodeBuilder::new()
            .name(&NodeName::new("keel-client").map_err(ipc("node name"))?)
            .config(&config)
            .signal_handling_mode(if handle_signals {
                SignalHandlingMode::HandleTerminationRequests
            } else {
                SignalHandlingMode::Disabled
            })
            .create::<S>()
            .map_err(ipc("cannot create the iceoryx2 node"))?;
        // A SIGCONT after a SIGTERM (`timeout`, systemd) no longer erases it.
        if handle_signals && services::keep_termination_requests(&node) {
            drop(node);
            services::remove_node_counter(&ns, 0);
            return Err(Error::Interrupted);
        }
        let start = Instant::now();
        let svc = loop {
            match open_services(&node, &ns) {
                Ok(s) => break s,
                Err(Err(full)) => {
                    services::remove_node_counter(&ns, 1);
                    return Err(full);
                }
                Err(Ok(detail)) if start.elapsed() >= timeout => {
                    // Nobody here: leave no trace of this attempt either.
                    services::remove_node_counter(&ns, 1);
                    return Err(Error::NoServer {
                        namespace: ns.to_string(),
                        detail: format!("waited {timeout:?}; {detail}"),
                    });
                }
                // Ctrl-C or SIGTERM while waiting for a server ends the wait.
                Err(_) if handle_signals && SignalHandler::termination_requested() => {
                    services::remove_node_counter(&ns, 1);
                    return Err(Error::Interrupted);
                }
                Err(_) => std::thread::sleep(Duration::from_millis(20)),
            }
        };
        let control = svc
            .control
            .client_builder()
            .create()
            .map_err(limit_or_ipc("control client"))?;
        let control_request = svc
            .request
            .notifier_builder()
            .create()
            .map_err(limit_or_ipc("control-request notifier"))?;
        let control_reply = svc
            .reply
            .listener_builder()
            .create()
            .map_err(limit_or_ipc("control-reply listener"))?;
        let updates = svc
            .updates
            .listener_builder()
            .create()
            .map_err(limit_or_ipc("updates listener"))?;
        let mut c = Client {
            ns,
            control,
            control_request,
            control_reply,
            updates,
            drag: None,
            state: None,
            scene: None,
            stats: None,
            state_service: svc.state,
            scene_service: svc.scene,
            stats_service: svc.stats,
            drag_service: svc.drag,
            _control_service: svc.control,
            _events: [svc.updates, svc.request, svc.reply],
            node,
            config,
            handle_signals,
            terminated: false,
            server_node: 0,
            last_alive_check: Instant::now(),
            missed_alive: false,
            next_handle: 0,
            stale_handles: 0,
            kept: Vec::new(),
            kept_refreshed: Instant::now(),
            seq: 0,
            latest_scene: None,
            paused_state: None,
            particle_count: 0,
        };
        // iceoryx2 installs its signal handlers on first use: now, so that a Ctrl-C from
        // here on is a termination request, not the end of the process.
        c.termination_requested();
        // Services can outlive a crashed server: only an answer proves one is there.
        // A ping a server took but did not answer is sent again every PING_RETRY: the port
        // that took it may be a server's that is shutting down, while the next one starts
        // (a client connecting then waited for good; the Python client's test of a restart
        // found it).
        let wait = timeout
            .saturating_sub(start.elapsed())
            .max(Duration::from_millis(500));
        let deadline = Instant::now() + wait;
        // The last try says: a port that took a ping and went (a server that shut down,
        // none after it) is no server.
        let taken = loop {
            let left = deadline.saturating_duration_since(Instant::now());
            let taken = match c.request(ControlRequest::new(op::PING), left.min(PING_RETRY)) {
                Ok(_) => return Ok(c),
                Err(Error::Timeout(m)) => m != NOBODY_TOOK,
                Err(e) => return Err(e),
            };
            if Instant::now() >= deadline {
                break taken;
            }
        };
        if !taken {
            return Err(Error::NoServer {
                namespace: c.ns.to_string(),
                detail: "its services exist but nobody answers".into(),
            });
        }
        // A server's port took the ping: the server lives, but its loop is busy (a step of
        // a huge scene, a retried step; found from outside: a 62 500-particle cloth's
        // retried step took 30 s, and every client said no server was there).
        Err(Error::Timeout(format!(
            "the keel server of namespace `{}` took the ping but did not answer within {:.1} \
             s: it is busy (a long step or load); try a longer --timeout",
            c.ns,
            wait.as_secs_f64()
        )))
    }

    pub fn namespace(&self) -> &str {
        self.ns.as_str()
    }

    /// The iceoryx2 node of this client (its id goes into drag commands).
    pub fn node_id(&self) -> u128 {
        self.node.id().value()
    }

    // ---- control ---------------------------------------------------------------------

    /// Sends a control request and waits for its answer.
    pub fn request(&mut self, req: ControlRequest, timeout: Duration) -> Result<Status, Error> {
        let start = Instant::now();
        let mut pending = self.send_request(&req)?;
        loop {
            // Sent before the server's port existed (it is starting): nobody will answer
            // this one, so send it again.
            if pending.number_of_server_connections() == 0 {
                std::thread::sleep(Duration::from_millis(10));
                self.check_alive()?;
                if start.elapsed() >= timeout {
                    return Err(Error::Timeout(NOBODY_TOOK.into()));
                }
                pending = self.send_request(&req)?;
                continue;
            }
            if let Some(resp) = pending.receive().map_err(ipc("receiving an answer"))? {
                let r = resp.payload();
                let node = join_id(r.server_node);
                if node != self.server_node {
                    self.missed_alive = false;
                }
                self.server_node = node;
                self.particle_count = r.particle_count;
                let status = Status::from(r);
                return if r.ok == 1 {
                    Ok(status)
                } else {
                    Err(Error::Refused(status.message))
                };
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(Error::Timeout(format!(
                    "the server took the control request but did not answer within {:.1} s \
                     (it is busy: a long step or load); with this client gone a step is cut \
                     short and a load or set is not swapped in",
                    timeout.as_secs_f64()
                )));
            }
            let _ = self.control_reply.timed_wait(|_| {}, left.min(WAIT_SLICE));
            self.refresh_kept()?;
            // Ctrl-C or SIGTERM ends the wait (a `keel step` of many ticks at a slow rate
            // waits long); dropping the pending request tells the server, which then cuts a
            // step short instead of stepping on for nobody.
            if self.termination_requested() {
                return Err(Error::Interrupted);
            }
            self.check_alive()?;
        }
    }

    fn send_request(
        &mut self,
        req: &ControlRequest,
    ) -> Result<
        iceoryx2::pending_response::PendingResponse<S, ControlRequest, (), ControlResponse, ()>,
        Error,
    > {
        let pending = self
            .control
            .send_copy(*req)
            .map_err(ipc("sending a control request"))?;
        let _ = self.control_request.notify();
        Ok(pending)
    }

    fn simple(&mut self, op: u32) -> Result<Status, Error> {
        self.request(ControlRequest::new(op), CONTROL_TIMEOUT)
    }

    pub fn ping(&mut self) -> Result<Status, Error> {
        self.simple(op::PING)
    }

    pub fn pause(&mut self) -> Result<Status, Error> {
        self.simple(op::PAUSE)
    }

    pub fn resume(&mut self) -> Result<Status, Error> {
        self.simple(op::RESUME)
    }

    pub fn reset(&mut self) -> Result<Status, Error> {
        self.simple(op::RESET)
    }

    /// The server starts recording the session to `path` (a file on the server's side; MCAP,
    /// docs/record.md).
    pub fn record_start(&mut self, path: &str) -> Result<Status, Error> {
        let r = ControlRequest::with_text(op::RECORD_START, path).map_err(Error::Invalid)?;
        self.request(r, CONTROL_TIMEOUT)
    }

    /// Ends the server's recording.
    pub fn record_stop(&mut self) -> Result<Status, Error> {
        self.simple(op::RECORD_STOP)
    }

    pub fn shutdown(&mut self) -> Result<Status, Error> {
        self.simple(op::SHUTDOWN)
    }

    /// Advances exactly `n` ticks (the server must be paused); answers when they are done.
    pub fn step(&mut self, n: u64) -> Result<Status, Error> {
        let mut r = ControlRequest::new(op::STEP);
        r.count = n;
        // The ticks run on the schedule: allow for them at a slow rate.
        let status = self.ping()?;
        let run = Duration::from_secs_f64(n as f64 / status.rate_hz.max(0.1));
        self.request(r, CONTROL_TIMEOUT + run * 2)
    }

    pub fn set_rate(&mut self, hz: f64) -> Result<Status, Error> {
        let mut r = ControlRequest::new(op::SET_RATE);
        r.value = hz;
        self.request(r, CONTROL_TIMEOUT)
    }

    /// Sets a scene value by dotted path: `PATH=VALUE`.
    pub fn set(&mut self, path_value: &str) -> Result<Status, Error> {
        let r = ControlRequest::with_text(op::SET_VALUE, path_value).map_err(Error::Invalid)?;
        self.request(r, LOAD_TIMEOUT)
    }

    /// Loads a scene from its TOML text.
    pub fn load_text(&mut self, text: &str) -> Result<Status, Error> {
        let r = ControlRequest::with_text(op::LOAD_TEXT, text).map_err(Error::Invalid)?;
        self.request(r, LOAD_TIMEOUT)
    }

    /// Loads a scene file the server reads itself (give an absolute path).
    pub fn load_path(&mut self, path: &str) -> Result<Status, Error> {
        let r = ControlRequest::with_text(op::LOAD_PATH, path).map_err(Error::Invalid)?;
        self.request(r, LOAD_TIMEOUT)
    }

    // ---- liveness --------------------------------------------------------------------

    /// Fails with [`Error::ServerGone`] when the server's node no longer lives: listed dead,
    /// or not listed, at two checks in a row. Looks it up at most every 250 ms; cheap to call
    /// often. A node whose state iceoryx2 cannot tell (`Inaccessible`, `Undefined`) counts
    /// as alive, and so does a single miss: a client once reported a live server gone in a
    /// loaded test run (the server ran on to the test's end).
    pub fn check_alive(&mut self) -> Result<(), Error> {
        if self.server_node == 0 || self.last_alive_check.elapsed() < ALIVE_CHECK {
            return Ok(());
        }
        self.last_alive_check = Instant::now();
        let id = self.server_node;
        let mut alive = false;
        let listed = Node::<S>::list(&self.config, |state| {
            let seen = match &state {
                NodeState::Alive(view) => iceoryx2::node::NodeView::id(view).value() == id,
                NodeState::Inaccessible(node) | NodeState::Undefined(node) => node.value() == id,
                NodeState::Dead(_) => false,
            };
            if seen {
                alive = true;
                return CallbackProgression::Stop;
            }
            CallbackProgression::Continue
        });
        if listed.is_err() || alive {
            self.missed_alive = false;
            return Ok(());
        }
        if std::mem::replace(&mut self.missed_alive, true) {
            return Err(self.gone());
        }
        Ok(())
    }

    /// The ServerGone error; the drags this client keeps refreshed itself
    /// ([`Client::keep_refreshed`]) end with the server, so a later wait sends none of them
    /// to a server started since (the Python client's waits resent an old drag to a new
    /// server; found from outside).
    ///
    /// The caller's own drags of that server end too: [`Client::refresh`] and
    /// [`Client::update_drag`] refuse them (an update of an unknown drag starts it, so one
    /// sent to a server started since in the namespace would start the old force there;
    /// found in review, as in the Python client).
    fn gone(&mut self) -> Error {
        self.kept.clear();
        self.stale_handles = self.next_handle;
        Error::ServerGone {
            namespace: self.ns.to_string(),
        }
    }

    /// True once SIGINT or SIGTERM arrived and the client handles signals (otherwise they
    /// end the process as usual). Cheap: called around every blocking wait.
    pub fn termination_requested(&mut self) -> bool {
        if self.handle_signals && !self.terminated {
            self.terminated = SignalHandler::termination_requested();
        }
        self.terminated
    }

    /// After a wait was cut short by a signal: whether it was a termination request. iceoryx2
    /// records the signals it catches; it catches SIGINT and SIGTERM not only for a node that
    /// handles them but also whenever it has created shared memory (a drag publisher), so a
    /// client that leaves signals alone can still get here on Ctrl-C, and must end its wait
    /// then, while SIGCONT and the like are no reason to.
    fn interrupted_by_termination(&mut self) -> bool {
        if !self.terminated {
            self.terminated = SignalHandler::termination_requested();
        }
        self.terminated
    }

    /// Blocks on the server's update events until `poll` yields, the timeout passes, or the
    /// server goes away. A signal that interrupts the wait ends it with
    /// [`Error::Interrupted`] when it is a termination request (SIGINT, SIGTERM, with
    /// `handle_signals`); any other (SIGCONT after a SIGSTOP, SIGWINCH, ...) is no reason to
    /// stop: the wait goes on, to the same deadline.
    fn wait_until<T>(
        &mut self,
        timeout: Duration,
        mut poll: impl FnMut(&mut Self) -> Result<Option<T>, Error>,
        what: &str,
    ) -> Result<T, Error> {
        let start = Instant::now();
        loop {
            if let Some(v) = poll(self)? {
                return Ok(v);
            }
            // Also a signal that came while not waiting (during `poll`, or the printing).
            if self.termination_requested() {
                return Err(Error::Interrupted);
            }
            let left = timeout.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Err(Error::Timeout(format!("no {what} within {timeout:?}")));
            }
            let mut bye = false;
            let r = self.updates.timed_wait(
                |e| bye |= e.id.as_value() == update::BYE,
                left.min(WAIT_SLICE),
            );
            if bye {
                return Err(self.gone());
            }
            self.refresh_kept()?;
            match r {
                Ok(_) => {}
                Err(ListenerWaitError::InterruptSignal) => {
                    if self.interrupted_by_termination() {
                        return Err(Error::Interrupted);
                    }
                }
                Err(e) => return Err(Error::Ipc(format!("waiting for {what}: {e:?}"))),
            }
            self.check_alive()?;
        }
    }

    /// Waits up to `d` doing nothing but watching the server; false when a termination
    /// request (Ctrl-C, SIGTERM) arrived (see [`Client::connect_with`]). Other signals (SIGCONT
    /// after a SIGSTOP) do not cut it short.
    pub fn idle(&mut self, d: Duration) -> Result<bool, Error> {
        let start = Instant::now();
        loop {
            let left = d.saturating_sub(start.elapsed());
            if left.is_zero() {
                return Ok(true);
            }
            self.refresh_kept()?;
            match self.node.wait(left.min(WAIT_SLICE)) {
                // A process-directed signal goes to any one thread: a Ctrl-C that another
                // thread took (a viewer's window thread) interrupts no sleep here, and a node
                // that does not handle signals does not look at it, so look here.
                Ok(()) => {
                    if self.interrupted_by_termination() {
                        return Ok(false);
                    }
                }
                Err(NodeWaitFailure::TerminationRequest) => {
                    self.terminated = true;
                    return Ok(false);
                }
                Err(NodeWaitFailure::Interrupt) => {
                    if self.interrupted_by_termination() {
                        return Ok(false);
                    }
                }
            }
            let mut bye = false;
            let _ = self
                .updates
                .try_wait(|e| bye |= e.id.as_value() == update::BYE);
            if bye {
                return Err(self.gone());
            }
            self.check_alive()?;
        }
    }

    // ---- state, scene, stats -------------------------------------------------------------

    fn state_port(&mut self) -> Result<&Subscriber<S, [Particle], StateHeader>, Error> {
        if self.state.is_none() {
            let s = self
                .state_service
                .subscriber_builder()
                .create()
                .map_err(limit_or_ipc("state subscriber"))?;
            self.state = Some(s);
        }
        Ok(self.state.as_ref().expect("just created"))
    }

    /// Subscribes to the state now (a late joiner gets the latest state at once).
    pub fn subscribe_state(&mut self) -> Result<(), Error> {
        self.state_port().map(|_| ())
    }

    /// The newest state that arrived since the last call, if any (never blocks).
    pub fn try_state(&mut self) -> Result<Option<StateSample>, Error> {
        let port = self.state_port()?;
        let mut latest = None;
        while let Some(sample) = port.receive().map_err(ipc("receiving the state"))? {
            latest = Some(StateSample::copy_of(
                *sample.user_header(),
                sample.payload(),
            ));
        }
        if let Some(s) = &latest {
            self.paused_state = (s.header.paused != 0).then(|| s.clone());
        }
        Ok(latest)
    }

    /// Waits for the next state (the latest one at once for a new subscriber). While the
    /// server is paused no new state comes: then this returns the current one at once (the
    /// newest received, which says `paused`), again on every call.
    pub fn wait_state(&mut self, timeout: Duration) -> Result<StateSample, Error> {
        self.subscribe_state()?;
        self.wait_until(
            timeout,
            |c| Ok(c.try_state()?.or_else(|| c.paused_state.clone())),
            "state",
        )
    }

    /// Waits for a state this client has not seen yet (the latest one at once for a new
    /// subscriber), paused or not: what `keel watch` prints, each state once.
    pub fn wait_new_state(&mut self, timeout: Duration) -> Result<StateSample, Error> {
        self.subscribe_state()?;
        self.wait_until(timeout, |c| c.try_state(), "new state")
    }

    /// The oldest state received and not yet taken (None when there is none), keeping the
    /// paused state as [`Client::try_state`] does.
    fn try_next_state(&mut self) -> Result<Option<StateSample>, Error> {
        let port = self.state_port()?;
        let Some(sample) = port.receive().map_err(ipc("receiving the state"))? else {
            return Ok(None);
        };
        let s = StateSample::copy_of(*sample.user_header(), sample.payload());
        self.paused_state = (s.header.paused != 0).then(|| s.clone());
        Ok(Some(s))
    }

    /// Waits for the next state in the order the server sent them: every state this
    /// subscriber receives, once (what `keel watch` and `keel record --out` write). Where
    /// [`Client::wait_new_state`] takes the newest of those waiting, this takes the oldest,
    /// so two states sent back to back (a reset's between two ticks, then the tick's) are
    /// both given. A reader slower than the server still loses the oldest beyond the
    /// subscriber's buffer of 2 (the server never waits for a subscriber).
    pub fn wait_next_state(&mut self, timeout: Duration) -> Result<StateSample, Error> {
        self.subscribe_state()?;
        self.wait_until(timeout, |c| c.try_next_state(), "next state")
    }

    /// Waits for a state that satisfies `pred`: a new one, or the current one while the
    /// server is paused (as [`Client::wait_state`]).
    pub fn wait_state_where(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&StateSample) -> bool,
    ) -> Result<StateSample, Error> {
        self.subscribe_state()?;
        self.wait_until(
            timeout,
            |c| {
                let s = c.try_state()?.or_else(|| c.paused_state.clone());
                Ok(s.filter(|s| pred(s)))
            },
            "matching state",
        )
    }

    fn try_scene(&mut self) -> Result<Option<SceneTopology>, Error> {
        if self.scene.is_none() {
            let s = self
                .scene_service
                .subscriber_builder()
                .create()
                .map_err(limit_or_ipc("scene subscriber"))?;
            self.scene = Some(s);
        }
        let port = self.scene.as_ref().expect("just created");
        let mut fresh = None;
        while let Some(sample) = port.receive().map_err(ipc("receiving the scene"))? {
            fresh = Some(SceneTopology {
                header: *sample.user_header(),
                items: sample.payload().to_vec(),
            });
        }
        if fresh.is_some() {
            self.latest_scene = fresh.clone();
        }
        Ok(fresh)
    }

    /// The newest topology: at once when known, else waits for it.
    pub fn scene(&mut self, timeout: Duration) -> Result<SceneTopology, Error> {
        self.try_scene()?;
        if let Some(s) = &self.latest_scene {
            return Ok(s.clone());
        }
        self.wait_until(timeout, |c| c.try_scene(), "scene")
    }

    /// Waits for a topology newer than `generation`.
    pub fn wait_scene_after(
        &mut self,
        generation: u64,
        timeout: Duration,
    ) -> Result<SceneTopology, Error> {
        self.wait_until(
            timeout,
            |c| {
                c.try_scene()?;
                Ok(c.latest_scene
                    .clone()
                    .filter(|s| s.header.generation > generation))
            },
            "new scene",
        )
    }

    /// The newest stats sample since the last call, if any.
    pub fn try_stats(&mut self) -> Result<Option<Stats>, Error> {
        if self.stats.is_none() {
            let s = self
                .stats_service
                .subscriber_builder()
                .create()
                .map_err(limit_or_ipc("stats subscriber"))?;
            self.stats = Some(s);
        }
        let port = self.stats.as_ref().expect("just created");
        let mut latest = None;
        while let Some(sample) = port.receive().map_err(ipc("receiving stats"))? {
            latest = Some(*sample.payload());
        }
        Ok(latest)
    }

    /// Gives the `stats` subscriber back (the next stats call takes a new one), so that a
    /// client that looked at the stats once does not hold one of the server's slots.
    pub fn unsubscribe_stats(&mut self) {
        self.stats = None;
    }

    pub fn wait_stats(&mut self, timeout: Duration) -> Result<Stats, Error> {
        self.wait_until(timeout, |c| c.try_stats(), "stats")
    }

    /// Waits for stats that satisfy `pred`.
    pub fn wait_stats_where(
        &mut self,
        timeout: Duration,
        mut pred: impl FnMut(&Stats) -> bool,
    ) -> Result<Stats, Error> {
        self.wait_until(
            timeout,
            |c| Ok(c.try_stats()?.filter(|s| pred(s))),
            "matching stats",
        )
    }

    // ---- drags ---------------------------------------------------------------------------

    /// Sends one drag command as is (no checks: the server validates).
    pub fn send_drag_command(&mut self, mut cmd: DragCommand) -> Result<(), Error> {
        if self.drag.is_none() {
            let p = self
                .drag_service
                .publisher_builder()
                .create()
                .map_err(limit_or_ipc("drag publisher"))?;
            self.drag = Some(p);
        }
        self.seq += 1;
        cmd.seq = self.seq;
        if cmd.client_node == [0; 2] {
            cmd.client_node = split_id(self.node_id());
        }
        self.drag
            .as_ref()
            .expect("just created")
            .send_copy(cmd)
            .map_err(ipc("sending a drag"))?;
        Ok(())
    }

    fn start(
        &mut self,
        particle: u64,
        kind: u32,
        vector: [f64; 3],
        stiffness: f64,
    ) -> Result<Drag, Error> {
        self.next_handle += 1;
        let cmd = DragCommand {
            handle: self.next_handle,
            action: action::START,
            kind,
            particle,
            vector,
            stiffness,
            ..Default::default()
        };
        self.send_drag_command(cmd)?;
        Ok(Drag { cmd })
    }

    /// Starts a constant force (N) on a particle. Refresh it within the lease (500 ms).
    pub fn drag_force(&mut self, particle: u64, force: [f64; 3]) -> Result<Drag, Error> {
        self.start(particle, drag_kind::FORCE, force, 0.0)
    }

    /// Starts a mouse spring pulling a particle to `target` (stiffness per unit mass, 1/s^2;
    /// None for the default).
    pub fn drag_to(
        &mut self,
        particle: u64,
        target: [f64; 3],
        stiffness: Option<f64>,
    ) -> Result<Drag, Error> {
        self.start(
            particle,
            drag_kind::SPRING,
            target,
            stiffness.unwrap_or(0.0),
        )
    }

    /// Moves a drag on: the new force or target.
    pub fn update_drag(&mut self, drag: &mut Drag, vector: [f64; 3]) -> Result<(), Error> {
        self.check_not_stale(drag)?;
        drag.cmd.action = action::UPDATE;
        drag.cmd.vector = vector;
        if let Some(k) = self
            .kept
            .iter_mut()
            .find(|(c, _)| c.handle == drag.cmd.handle)
        {
            k.0 = drag.cmd;
        }
        self.send_drag_command(drag.cmd)
    }

    /// Resends the drag unchanged, so its lease does not run out.
    pub fn refresh(&mut self, drag: &mut Drag) -> Result<(), Error> {
        self.check_not_stale(drag)?;
        drag.cmd.action = action::UPDATE;
        self.send_drag_command(drag.cmd)
    }

    /// ServerGone for a drag started before this client last saw its server go.
    fn check_not_stale(&self, drag: &Drag) -> Result<(), Error> {
        if drag.cmd.handle <= self.stale_handles {
            return Err(Error::ServerGone {
                namespace: self.ns.to_string(),
            });
        }
        Ok(())
    }

    /// The unique id of this client's drag publisher (created with its first drag command):
    /// with a drag's handle, what `Stats::held_drags` lists while the server holds it.
    pub fn drag_publisher(&self) -> Option<u128> {
        self.drag.as_ref().map(|p| p.id().value())
    }

    /// Whether `stats` lists `drag` among the drags the server holds.
    pub fn holds(&self, stats: &Stats, drag: &Drag) -> bool {
        let Some(me) = self.drag_publisher().map(split_id) else {
            return false;
        };
        let n = (stats.active_drags as usize).min(keel_proto::HELD_DRAG_SLOTS);
        stats.held_drags[..n]
            .iter()
            .any(|h| h.publisher == me && h.handle == drag.handle())
    }

    /// Keeps `drag` refreshed while this client waits (for a control request's answer, a
    /// state or stats, or in `idle`), until `until` if given (then it is ended), so that its
    /// lease does not run out meanwhile, as `keel script` holds its drags while a later line
    /// runs (a long `step`); the caller may refresh it too. [`Client::release`] ends it.
    pub fn keep_refreshed(&mut self, drag: &Drag, until: Option<Instant>) {
        self.kept.retain(|(c, _)| c.handle != drag.cmd.handle);
        self.kept.push((drag.cmd, until));
    }

    /// Refreshes the kept drags when a refresh period has passed since the last time, and
    /// ends those whose time is up.
    fn refresh_kept(&mut self) -> Result<(), Error> {
        if self.kept.is_empty()
            || self.kept_refreshed.elapsed() < Duration::from_millis(DRAG_REFRESH_MS)
        {
            return Ok(());
        }
        let now = Instant::now();
        self.kept_refreshed = now;
        let mut k = 0;
        while k < self.kept.len() {
            let (mut cmd, until) = self.kept[k];
            if until.is_some_and(|u| u <= now) {
                self.kept.swap_remove(k);
                cmd.action = action::END;
                self.send_drag_command(cmd)?;
                continue;
            }
            cmd.action = action::UPDATE;
            self.send_drag_command(cmd)?;
            k += 1;
        }
        Ok(())
    }

    pub fn release(&mut self, drag: Drag) -> Result<(), Error> {
        self.kept.retain(|(c, _)| c.handle != drag.cmd.handle);
        let mut cmd = drag.cmd;
        cmd.action = action::END;
        self.send_drag_command(cmd)
    }
}
