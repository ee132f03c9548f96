//! The loop: wait (WaitSet with the time left, woken early by control requests), answer the
//! control requests, and on each due tick: drags -> step -> publish -> schedule.

use std::sync::mpsc::{Receiver, TryRecvError};
use std::sync::Arc;
use std::time::{Duration, Instant};

use iceoryx2::active_request::ActiveRequest;
use iceoryx2::node::NodeWaitFailure;
use iceoryx2::prelude::*;
use iceoryx2::waitset::WaitSetRunResult;
use keel_proto::{split_id, ControlRequest, ControlResponse, Namespace, Stats};

use super::budget::Budget;
use super::commands::{Control, Outcome};
use super::drags::{Drags, Refusal, Senders};
use super::liveness::Liveness;
use super::loader::{Built, DragDefaults, Job, Loader};
use super::ports::Ports;
use super::publish::{Counters, Publisher};
use super::ticker::{Ticker, Wait};
use super::topology::{topology, Announce, Topology};
use super::DragLimits;
use crate::record::format::Command as Logged;
use crate::record::Recorder;
use keel_sim::{Scene, Simulation, StepReport};

type S = ipc::Service;
type Request = ActiveRequest<S, ControlRequest, (), ControlResponse, ()>;

/// How often the loop looks for a finished load while one is being built (the loader does
/// not wake the WaitSet).
const LOAD_POLL: Duration = Duration::from_millis(5);

/// A load or `set` being built on the loader thread; answered when it is swapped in.
struct Loading {
    result: Receiver<Result<Built, String>>,
    request: Option<Request>,
}

/// Everything the loop changes, apart from the iceoryx2 ports. Changed only by the tick and
/// by [`Runtime::apply`].
pub struct Runtime {
    sim: Simulation,
    /// The scene as loaded and `set` so far: what the next `set` starts from (a change of h
    /// goes to the running simulation, which keeps the scene it was built from). Shared with
    /// the loader thread of a `set`, so that nothing copies it on the tick thread.
    scene: Arc<Scene>,
    /// The load or `set` being built off the tick thread, if any (one at a time).
    loading: Option<Loading>,
    loader: Loader,
    ticker: Ticker,
    drags: Drags,
    /// The nodes of the drag publishers seen lately (see [`Senders`]).
    senders: Senders,
    publisher: Publisher,
    topology: Topology,
    /// The topology must be (re)published.
    scene_stale: bool,
    paused: bool,
    /// Ticks of a `step` request still to run, of `step_total`.
    steps_left: u64,
    step_total: u64,
    step_interrupted: Option<&'static str>,
    generation: u64,
    tick: u64,
    rejected_controls: u64,
    /// Times the simulation entered the stalled state (see [`Runtime::stalled`]); a refused
    /// step always stalls, so this is also the count of refused steps.
    stalls: u64,
    last_report: StepReport,
    /// The budgeted tick (`runtime.step_budget`) and the accuracy each tick achieved.
    budget: Budget,
    last_step_seconds: f64,
    last_tick_seconds: f64,
    dead: Vec<u128>,
    liveness: Liveness,
    server_node: [u64; 2],
    /// The session recording being written, if any (docs/record.md).
    recorder: Option<Recorder>,
    /// A recording's full state every this many ticks.
    record_every: u64,
}

/// How long `record stop` waits for the writer to finish the file.
const RECORD_STOP_WAIT: Duration = Duration::from_secs(2);

impl Runtime {
    /// The simulation is stalled: a step failed every fallback and the core takes no step
    /// (the last good state is kept and republished) until a drag, `set`, `load` or `reset`
    /// changes the scene; the core clears the stall itself on each of those.
    pub fn stalled(&self) -> bool {
        self.sim.stall().is_some()
    }

    pub fn has_pending_step(&self) -> bool {
        self.steps_left > 0
    }

    /// Cuts a running `step` short; its request is answered with the reason.
    fn interrupt_step(&mut self, reason: &'static str) {
        if self.steps_left > 0 {
            self.steps_left = 0;
            self.step_interrupted = Some(reason);
        }
    }

    /// Carries out one control request; an error changes nothing. A change of the core is
    /// recorded (when recording) as effective before the next tick's step.
    pub fn apply(&mut self, c: Control, now: Instant) -> Result<Outcome, String> {
        let logged = match &c {
            Control::Pause => Some(Logged::Pause),
            Control::Resume => Some(Logged::Resume),
            Control::Step { ticks } => Some(Logged::Step { ticks: *ticks }),
            Control::Reset => Some(Logged::Reset),
            Control::SetRate { hz } => Some(Logged::Rate { hz: *hz }),
            // Loads and sets are recorded when swapped in (`swap_in`).
            _ => None,
        };
        let outcome = self.carry_out(c, now)?;
        if let (Some(r), Some(l)) = (&mut self.recorder, logged) {
            r.command(self.tick + 1, l);
        }
        Ok(outcome)
    }

    fn carry_out(&mut self, c: Control, now: Instant) -> Result<Outcome, String> {
        match c {
            // The stall, where there is one: `keel status` is where a user looks first, and
            // a `set` that leaves the simulation unable to step answers ok (found from outside).
            Control::Ping => Ok(Outcome::Done(match self.sim.stall() {
                Some(stall) => format!("pong; stalled: {stall}"),
                None => "pong".into(),
            })),
            Control::Pause => {
                self.paused = true;
                // Republished with `paused` set: a paused server's state says so.
                self.publisher.state_stale = true;
                Ok(Outcome::Done("paused".into()))
            }
            Control::Resume => {
                self.paused = false;
                self.interrupt_step("a resume");
                self.publisher.state_stale = true;
                Ok(Outcome::Done("running".into()))
            }
            Control::Step { ticks } => {
                if !self.paused {
                    return Err("step needs the server paused (send pause first)".into());
                }
                if self.has_pending_step() {
                    return Err("a step is already in progress".into());
                }
                if self.stalled() {
                    // Its ticks would take no step: an answer of "stepped" would be false.
                    return Err("the simulation is stalled: no step can be taken until a \
                                drag, set, load or reset changes the scene"
                        .into());
                }
                self.steps_left = ticks;
                Ok(Outcome::Stepping)
            }
            Control::Reset => {
                self.interrupt_step("reset");
                self.sim.reset();
                self.budget.clear();
                self.publisher.state_stale = true;
                Ok(Outcome::Done("reset".into()))
            }
            Control::LoadPath(path) => self.start_load(Job::Path(path)),
            Control::LoadText(text) => self.start_load(Job::Text(text)),
            Control::SetValue { path, value } => self.start_load(Job::Set {
                base: Arc::clone(&self.scene),
                path,
                value,
            }),
            Control::SetRate { hz } => {
                // Checked where a request is parsed; a replayed one comes from a file.
                let hz = super::check_rate(hz)?;
                self.ticker.set_rate(hz, now);
                Ok(Outcome::Done(format!("rate {hz} Hz")))
            }
            Control::Shutdown => {
                self.interrupt_step("shutdown");
                Ok(Outcome::Shutdown)
            }
            Control::RecordStart(path) => self.start_recording(&path).map(Outcome::Done),
            Control::RecordStop => self.stop_recording().map(Outcome::Done),
        }
    }

    /// Starts recording to `path` from the next tick on: the simulation is rebased on its own
    /// state (`record::rebase`: integrator history and warm start forgotten), as the replay
    /// will be, and the drags it holds are the recording's first.
    pub fn start_recording(&mut self, path: &str) -> Result<String, String> {
        if let Some(r) = &self.recorder {
            return Err(format!(
                "already recording to {} (record stop first)",
                r.path()
            ));
        }
        let rec = Recorder::start(
            path,
            self.record_every,
            &self.sim,
            self.tick + 1,
            self.paused,
            self.steps_left,
            self.ticker.rate_hz(),
        )?;
        let state = self.sim.state().clone();
        let (time, steps) = (self.sim.time(), self.sim.steps());
        crate::record::rebase(&mut self.sim, &state, time, steps)?;
        self.budget.restart_controller();
        self.recorder = Some(rec);
        Ok(format!(
            "recording to {path} from tick {} (a full state every {} ticks)",
            self.tick + 1,
            self.record_every
        ))
    }

    pub fn stop_recording(&mut self) -> Result<String, String> {
        match self.recorder.take() {
            Some(r) => r.stop(RECORD_STOP_WAIT),
            None => Err("not recording (record start FILE first)".into()),
        }
    }

    /// Starts building a load or `set` on the loader thread ([`loader`]); the request is
    /// answered when [`Runtime::finish_load`] swaps it in.
    fn start_load(&mut self, job: Job) -> Result<Outcome, String> {
        if self.loading.is_some() {
            return Err(
                "a load or set is already in progress (one at a time); send this \
                        one again when it is answered"
                    .into(),
            );
        }
        let drag = DragDefaults {
            stiffness: self.drags.default_stiffness(),
            max_force: self.drags.default_max_force(),
        };
        self.loading = Some(Loading {
            result: self.loader.spawn(job, drag),
            request: None,
        });
        Ok(Outcome::Loading)
    }

    /// Swaps a finished load or `set` in (between two ticks) and answers its request; an error
    /// changes nothing. Returns true when it answered.
    fn finish_load(&mut self, ports: &Ports) -> bool {
        let Some(loading) = &self.loading else {
            return false;
        };
        let result = match loading.result.try_recv() {
            Ok(r) => r,
            Err(TryRecvError::Empty) => return false,
            Err(TryRecvError::Disconnected) => Err("the loader thread ended without a result \
                                                    (out of memory?)"
                .to_string()),
        };
        let request = self.loading.take().and_then(|l| l.request);
        // A load or `set` whose client left (ended by a signal, timed out, or died: its
        // pending answer dropped) is not swapped in, as a `step` whose client left is cut
        // short: nobody waits for it, and it came in long after (a 4M-particle load swapped
        // in 80 s after its `keel` was interrupted: found from outside).
        if request.as_ref().is_some_and(|r| !r.is_connected()) {
            if let Ok(Built {
                sim: Some((sim, _)),
                ..
            }) = result
            {
                self.loader.drop_later(sim);
            }
            eprintln!(
                "keel-server: a load or set whose client left before it was built is not \
                 swapped in; the running scene is kept"
            );
            return false;
        }
        let answer = match result.and_then(|built| self.swap_in(built)) {
            Ok(msg) => {
                // The new scene's state before the answer, as for every other request.
                self.publish_changes(ports);
                self.status(true, &msg)
            }
            Err(msg) => {
                self.rejected_controls += 1;
                self.status(false, &msg)
            }
        };
        match request {
            Some(req) => {
                let _ = req.send_copy(answer);
                true
            }
            None => false,
        }
    }

    /// Carries out a built load or `set`; the answer's message.
    fn swap_in(&mut self, built: Built) -> Result<String, String> {
        let set = built.set.clone();
        let msg = self.swap(built)?;
        if let Some(r) = &mut self.recorder {
            // The scene first, then the drags it kept (a replay gives them to the new one).
            r.scene(self.tick + 1, set, Arc::clone(&self.scene));
            r.drags(self.tick + 1, self.drags.forces(), self.drags.springs());
        }
        Ok(msg)
    }

    /// Carries out a load or a `set`; the answer's message, with the new simulation's
    /// stability warning when it has one (also on the server's stderr, as at its start).
    fn swap(&mut self, built: Built) -> Result<String, String> {
        let msg = self.swap_scene(built)?;
        Ok(match self.sim.stability_warning() {
            Some(warning) => {
                eprintln!("keel-server: warning: {warning}");
                // First: the answer's message holds 1024 bytes, and a set echoes its value.
                format!("warning: {warning}; {msg}")
            }
            None => msg,
        })
    }

    fn swap_scene(&mut self, built: Built) -> Result<String, String> {
        let probe = built.probe;
        let swapped = self.swap_built(built);
        // Offered only for a scene that was swapped in: a stale offer would serve the next.
        if swapped.is_ok() {
            self.budget.offer(probe);
        }
        swapped
    }

    fn swap_built(&mut self, built: Built) -> Result<String, String> {
        match (built.sim, built.set) {
            (None, Some((path, value))) => {
                self.set_dt(built.scene)?;
                Ok(format!("set {path}={value}"))
            }
            (Some((sim, topo)), set) => {
                let keep_motion = set.is_some();
                if set.is_none() {
                    // Another scene: its cost and its controller are its own.
                    self.budget.restart();
                }
                self.load(built.scene, sim, topo, keep_motion)?;
                Ok(match set {
                    Some((path, value)) => format!("set {path}={value}"),
                    None => format!(
                        "loaded `{}`: {} particles, generation {}",
                        self.scene.spec.name,
                        self.sim.state().len(),
                        self.generation
                    ),
                })
            }
            (None, None) => Err("the loader built nothing".into()),
        }
    }

    /// Replaces the simulation by one built off the tick thread. A new scene starts from its
    /// initial state with no drags; a set value keeps the motion (when the particle count is
    /// the same) and the drags in range.
    fn load(
        &mut self,
        scene: Scene,
        mut sim: Simulation,
        topo: Topology,
        keep_motion: bool,
    ) -> Result<(), String> {
        let n = sim.state().len();
        if keep_motion && n == self.sim.state().len() {
            if let Err(e) = sim.set_motion(self.sim.state()) {
                self.loader.drop_later(sim);
                return Err(e);
            }
            sim.set_time(self.sim.time(), self.sim.steps());
            self.drags.retain_in_range(n);
        } else {
            self.drags.clear();
        }
        let old = std::mem::replace(&mut self.sim, sim);
        self.loader.drop_later(old);
        self.scene = Arc::new(scene);
        // The core's drag list belongs to the old simulation: hand the kept drags over.
        self.drags_to_core(true);
        self.new_generation(Some(topo));
        Ok(())
    }

    /// A new h (`scene` is the current one with only `integrator.dt` changed, validated): the
    /// running simulation takes it as it is, motion, drags and helper thread kept.
    fn set_dt(&mut self, scene: Scene) -> Result<(), String> {
        self.sim.set_dt(scene.spec.integrator.dt)?;
        self.scene = Arc::new(scene);
        // A new generation as for any `set`: the topology's tick_seconds changed.
        self.new_generation(None);
        Ok(())
    }

    /// After a load or a `set`: the topology (`topo`, built with the new simulation, or
    /// rebuilt here) and the state are published anew.
    fn new_generation(&mut self, topo: Option<Topology>) {
        self.interrupt_step("a new scene");
        self.generation += 1;
        self.topology = match topo {
            Some(mut t) => {
                t.header.generation = self.generation;
                t
            }
            None => topology(&self.sim, self.announce()),
        };
        self.scene_stale = true;
        self.budget.clear();
        self.publisher.state_stale = true;
    }

    fn announce(&self) -> Announce<'_> {
        Announce {
            name: &self.scene.spec.name,
            generation: self.generation,
            drag_stiffness: self.drags.default_stiffness(),
            drag_max_force: self.drags.default_max_force(),
        }
    }

    /// Hands the drags to the core when they changed (or `force`d after a reload, which
    /// `swap_in` records).
    fn drags_to_core(&mut self, force: bool) {
        if self.drags.take_changed() || force {
            self.sim
                .set_drags(self.drags.forces(), self.drags.springs());
            if let (Some(r), false) = (&mut self.recorder, force) {
                r.drags(self.tick, self.drags.forces(), self.drags.springs());
            }
        }
    }

    fn status(&self, ok: bool, message: &str) -> ControlResponse {
        let mut r = ControlResponse {
            ok: ok as u32,
            paused: self.paused as u32,
            tick: self.tick,
            steps: self.sim.steps(),
            generation: self.generation,
            particle_count: self.sim.state().len() as u64,
            rate_hz: self.ticker.rate_hz(),
            server_node: self.server_node,
            ..Default::default()
        };
        r.set_message(message);
        r
    }

    /// One tick: drags in, one simulation tick (unless paused), state and stats out.
    fn tick(&mut self, ports: &Ports, now: Instant) {
        self.tick += 1;
        self.publisher.update_connections(ports);

        // Drags: the latest command of each client wins; then leases and dead clients.
        let n = self.sim.state().len();
        while let Ok(Some(sample)) = ports.drag.receive() {
            let origin = sample.origin();
            let listed = ports.drag_publisher_node(origin);
            let sender_node = self.senders.node(origin.value(), listed);
            self.drags
                .apply(origin.value(), sender_node, sample.payload(), n, now);
        }
        let (expired, held) = (self.drags.expired, self.drags.len());
        self.drags.expire(now);
        let expired = self.drags.expired - expired;
        self.liveness.take_dead(&mut self.dead);
        if !self.dead.is_empty() {
            self.drags.remove_nodes(&self.dead);
        }
        if let Some(r) = &mut self.recorder {
            let dead = (held - expired as usize).saturating_sub(self.drags.len()) as u64;
            r.ended(expired, dead);
        }
        // Dead clients are looked for while a drag or a step request may be theirs (a killed
        // `keel step` leaves its pending answer connected until its node is cleaned up).
        self.liveness
            .set_wanted(!self.drags.is_empty() || self.has_pending_step());
        self.drags_to_core(false);

        let (stepping, sim_seconds) = self.advance(now, None);
        if let Some(r) = &mut self.recorder {
            let limit = self.budget.last.substep_limit;
            r.tick(self.tick, stepping, self.paused, limit, &self.sim);
        }

        self.publish_changes(ports);
        let stats = self.stats();
        self.publisher.stats(ports, &stats);

        let end = Instant::now();
        self.last_tick_seconds = end.duration_since(now).as_secs_f64();
        self.ticker.finish(now, end, stepping, sim_seconds);
    }

    /// The core's part of a tick, the drags already handed over: one simulation tick unless
    /// paused (or a `step` request's tick while paused). The replay runs ticks through this
    /// too, with the recorded substep limit of a budgeted tick as `forced` (`budget.rs`).
    /// Returns whether it stepped and the simulated seconds it advanced.
    fn advance(&mut self, now: Instant, forced: Option<u32>) -> (bool, f64) {
        let mut sim_seconds = 0.0;
        let stepping = !self.paused || self.steps_left > 0;
        if stepping {
            let t0 = Instant::now();
            let time_before = self.sim.time();
            // After the drags went to the core: a changed drag has already cleared a stall.
            let was_stalled = self.stalled();
            let period = self.ticker.period();
            self.last_report =
                self.budget
                    .tick(&mut self.sim, self.generation, period, now, forced);
            self.last_step_seconds = t0.elapsed().as_secs_f64();
            if !was_stalled {
                if let Some(stall) = self.sim.stall() {
                    // A new stall event (a refused step always stalls): counted and logged
                    // once; the ticks it lasts take no step and count nothing.
                    self.stalls += 1;
                    eprintln!(
                        "keel-server: tick {}: stalled: {stall}; the last good state is kept \
                         until a drag, set, load or reset changes the scene",
                        self.tick
                    );
                }
            }
            sim_seconds = self.sim.time() - time_before;
            if self.steps_left > 0 && self.stalled() {
                // A `step` request's tick that stalled: the ticks after it would take none.
                self.interrupt_step("a stall (no step can be taken until the scene changes)");
            }
            self.steps_left = self.steps_left.saturating_sub(1);
            self.publisher.state_stale = true;
        } else {
            self.last_report = StepReport::default();
            self.budget.idle(now);
            self.last_step_seconds = 0.0;
        }
        (stepping, sim_seconds)
    }

    /// Publishes the topology if it changed, then the state if it changed: the topology
    /// first, so a viewer knows the new scene before its state. Called by each tick, and by
    /// the control requests before their answer, so that a client answered `pause`, `reset`,
    /// `load` or `set` finds the state they made already published (`paused` set while
    /// paused, during a `step` request too).
    fn publish_changes(&mut self, ports: &Ports) {
        if self.scene_stale {
            self.publisher.scene(ports, &self.topology);
            self.scene_stale = false;
        }
        let counters = Counters {
            tick: self.tick,
            generation: self.generation,
            paused: self.paused,
            accuracy: self.budget.state,
        };
        self.publisher.state(ports, &self.sim, counters);
    }

    fn stats(&self) -> Stats {
        let r = &self.last_report;
        Stats {
            tick: self.tick,
            steps: self.sim.steps(),
            sim_time: self.sim.time(),
            generation: self.generation,
            particle_count: self.sim.state().len() as u64,
            step_seconds: self.last_step_seconds,
            assemble_seconds: r.assemble_seconds,
            solve_seconds: r.solve_seconds,
            tick_seconds: self.last_tick_seconds,
            iterations: r.iterations,
            newton_iterations: r.newton_iterations,
            residual: r.residual,
            energy: self.sim.energy(),
            converged: r.converged as u32,
            paused: self.paused as u32,
            overruns: self.ticker.overruns,
            real_time_factor: self.ticker.real_time_factor,
            rate_hz: self.ticker.rate_hz(),
            active_drags: self.drags.len() as u32,
            stalled: self.stalled() as u32,
            rejected_drags: self.drags.rejected,
            rejected_controls: self.rejected_controls,
            expired_drags: self.drags.expired,
            rejected_steps: self.stalls + self.publisher.refused_states,
            stalls: self.stalls,
            missed_ticks: self.ticker.missed_ticks,
            max_tick_gap_seconds: self.ticker.max_tick_gap.as_secs_f64(),
            rejected_drags_by: self.drags.rejected_by_code(),
            error_estimate: self.budget.last.error_estimate,
            max_error_estimate: self.budget.max_error_estimate(),
            substeps: self.budget.last.substeps,
            budget_limited: self.budget.last.budget_limited as u32,
            budget_limited_ticks: self.budget.limited_ticks,
            substep_limit: self.budget.last.substep_limit,
            error_rejections: self.budget.last.error_rejections,
            step_budget: self.budget.share(),
            substep_seconds: self.budget.cost(),
            held_drags: self.drags.held(),
        }
    }

    /// Answers every waiting control request; returns true when asked to shut down.
    fn controls(&mut self, ports: &Ports, pending: &mut Option<Request>, now: Instant) -> bool {
        let mut answered = self.finish_load(ports);
        let mut shutdown = false;
        while let Ok(Some(req)) = ports.control.receive() {
            let answer = match Control::parse(req.payload()).and_then(|c| self.apply(c, now)) {
                Ok(Outcome::Done(msg)) => {
                    self.publish_changes(ports);
                    Some(self.status(true, &msg))
                }
                Ok(Outcome::Loading) => {
                    if let Some(l) = &mut self.loading {
                        l.request = Some(req);
                    }
                    continue;
                }
                Ok(Outcome::Stepping) => {
                    self.step_total = self.steps_left;
                    self.step_interrupted = None;
                    *pending = Some(req);
                    continue;
                }
                Ok(Outcome::Shutdown) => {
                    shutdown = true;
                    Some(self.status(true, "shutting down"))
                }
                Err(msg) => {
                    self.rejected_controls += 1;
                    Some(self.status(false, &msg))
                }
            };
            if let Some(a) = answer {
                let _ = req.send_copy(a);
                answered = true;
            }
        }
        // A `step` whose client went away (ended by a signal, or died: its pending answer
        // dropped) is cut short: nobody waits for the ticks it asked for.
        if pending.as_ref().is_some_and(|r| !r.is_connected()) {
            self.interrupt_step("its client leaving");
            pending.take();
            // A change of the core as a request's: the replay cuts the step there too.
            if let Some(r) = &mut self.recorder {
                r.command(self.tick + 1, Logged::StepCut);
            }
        }
        if self.steps_left == 0 {
            if let Some(req) = pending.take() {
                let done = self.step_total;
                let a = match self.step_interrupted.take() {
                    None => self.status(true, &format!("stepped {done} tick(s)")),
                    Some(why) => self.status(false, &format!("step interrupted by {why}")),
                };
                let _ = req.send_copy(a);
                answered = true;
            }
        }
        if answered {
            let _ = ports.control_reply.notify();
        }
        shutdown
    }
}

/// Whether SIGINT or SIGTERM arrived (iceoryx2 records them), without blocking.
fn termination_requested(ports: &Ports) -> bool {
    matches!(
        ports.node.wait(Duration::ZERO),
        Err(NodeWaitFailure::TerminationRequest)
    )
}

impl Runtime {
    /// A runtime for `sim` at generation 1, tick 0 (the serve loop's and a replay's).
    pub(crate) fn new(
        sim: Simulation,
        topo: Topology,
        drags: Drags,
        rate: f64,
        paused: bool,
        liveness: Liveness,
        server_node: [u64; 2],
    ) -> Result<Runtime, String> {
        // A replay's rate comes from its file, not from `--rate`'s check.
        let rate = super::check_rate(rate)?;
        Ok(Runtime {
            ticker: Ticker::new(rate, Instant::now()),
            drags,
            senders: Senders::new(),
            scene: Arc::new(sim.scene().clone()),
            loading: None,
            loader: Loader::start()?,
            publisher: Publisher::new(),
            topology: topo,
            scene_stale: true,
            paused,
            steps_left: 0,
            step_total: 0,
            step_interrupted: None,
            generation: 1,
            tick: 0,
            rejected_controls: 0,
            stalls: 0,
            last_report: StepReport::default(),
            budget: Budget::new(),
            last_step_seconds: 0.0,
            last_tick_seconds: 0.0,
            dead: Vec::with_capacity(64),
            liveness,
            server_node,
            recorder: None,
            record_every: crate::record::DEFAULT_EVERY,
            sim,
        })
    }

    /// The topology of `sim` at generation 1 with the drags' defaults.
    pub(crate) fn first_topology(sim: &Simulation, drags: &Drags) -> Topology {
        topology(
            sim,
            Announce {
                name: &sim.scene().spec.name,
                generation: 1,
                drag_stiffness: drags.default_stiffness(),
                drag_max_force: drags.default_max_force(),
            },
        )
    }
}

/// The replay's way in (`record::replay`): the same `apply`, load swap and `advance` as
/// the serve loop, with the recorded drags handed to the core as the tick hands them.
impl Runtime {
    /// Starts from a recording's first state (`record::rebase`, as the recording server did).
    #[allow(clippy::too_many_arguments)]
    pub(crate) fn replay_begin(
        &mut self,
        tick_before: u64,
        paused: bool,
        steps_left: u64,
        forces: &[crate::record::format::ForceRec],
        springs: &[crate::record::format::SpringRec],
        state: &keel_sim::State,
        time: f64,
        steps: u64,
    ) -> Result<(), String> {
        crate::record::check_drags(forces, springs, self.sim.state().len())
            .map_err(|e| format!("the session's drags: {e}"))?;
        self.tick = tick_before;
        self.paused = paused;
        self.steps_left = steps_left;
        self.sim.set_drags(
            crate::record::forces(forces),
            crate::record::springs(springs),
        );
        crate::record::rebase(&mut self.sim, state, time, steps)
    }

    /// Carries out one recorded change, as the server did; a load or `set` is built on the
    /// loader thread and swapped in as soon as it is done.
    pub(crate) fn replay_command(&mut self, c: &Logged) -> Result<(), String> {
        let control = match c {
            Logged::Drags {
                forces, springs, ..
            } => {
                // The core indexes the particles unchecked: a recording is a file anyone
                // can edit, so its drags are judged as the server judges a client's.
                crate::record::check_drags(forces, springs, self.sim.state().len())?;
                self.sim.set_drags(
                    crate::record::forces(forces),
                    crate::record::springs(springs),
                );
                return Ok(());
            }
            Logged::Pause => Control::Pause,
            Logged::Resume => Control::Resume,
            Logged::Step { ticks } => {
                // As the server judges a client's request (commands.rs).
                if *ticks == 0 || *ticks > super::commands::MAX_STEP {
                    return Err(format!(
                        "step count must be between 1 and {}, got {ticks}",
                        super::commands::MAX_STEP
                    ));
                }
                Control::Step { ticks: *ticks }
            }
            Logged::StepCut => {
                self.interrupt_step("its client leaving");
                return Ok(());
            }
            Logged::Reset => Control::Reset,
            Logged::Rate { hz } => Control::SetRate { hz: *hz },
            Logged::Load { scene } => Control::LoadText(scene.clone()),
            Logged::Set { path, value, .. } => Control::SetValue {
                path: path.clone(),
                value: value.clone(),
            },
        };
        if let Outcome::Loading = self.apply(control, Instant::now())? {
            let loading = self.loading.take().ok_or("no load was started")?;
            let built = loading
                .result
                .recv()
                .map_err(|_| "the loader thread ended without a result".to_string())??;
            self.swap_in(built)?;
        }
        Ok(())
    }

    /// One tick of the core: the counter, then `advance` with the substep limit the
    /// recording server's budget allowed that tick. Whether it stepped.
    pub(crate) fn replay_tick(&mut self, substep_limit: u32) -> bool {
        self.tick += 1;
        self.advance(Instant::now(), Some(substep_limit)).0
    }

    /// `replay --publish`, after a replayed command: the scene and the state it changed, as
    /// the server publishes them before its answer (a pause's state, a reset's, a load's),
    /// between the ticks.
    pub(crate) fn replay_publish_changes(&mut self, ports: &Ports) {
        self.publisher.update_connections(ports);
        self.publish_changes(ports);
    }

    /// `replay --publish`: the scene (when it changed), the state and the stats of the tick
    /// just replayed, as the serve loop publishes them.
    /// Control requests are answered (a ping, so that clients connect; anything else is
    /// refused): a replay follows its recording only.
    pub(crate) fn replay_publish(&mut self, ports: &Ports) {
        self.publisher.update_connections(ports);
        self.publish_changes(ports);
        // A replay applies the recorded drags only: its clients' are refused and counted,
        // so that `keel drag` reports the refusal instead of a drag that does nothing.
        while let Ok(Some(sample)) = ports.drag.receive() {
            self.drags
                .refuse(sample.origin().value(), sample.payload(), Refusal::Replay);
        }
        let stats = self.stats();
        self.publisher.stats(ports, &stats);
        let mut answered = false;
        while let Ok(Some(req)) = ports.control.receive() {
            let a = match Control::parse(req.payload()) {
                Ok(Control::Ping) => self.status(true, "pong (a replay)"),
                Ok(c) => {
                    self.rejected_controls += 1;
                    self.status(
                        false,
                        &format!("{}: a replay takes no control requests", c.name()),
                    )
                }
                Err(m) => {
                    self.rejected_controls += 1;
                    self.status(false, &m)
                }
            };
            let _ = req.send_copy(a);
            answered = true;
        }
        if answered {
            let _ = ports.control_reply.notify();
        }
    }

    /// The replayed tick rate (the recorded one, changed by recorded `rate` commands).
    pub(crate) fn rate_hz(&self) -> f64 {
        self.ticker.rate_hz()
    }

    pub(crate) fn topology_items(&self) -> usize {
        self.topology.items.len()
    }

    pub(crate) fn bye(&self, ports: &Ports) {
        self.publisher.bye(ports);
    }

    pub(crate) fn sim(&self) -> &Simulation {
        &self.sim
    }

    pub(crate) fn scene(&self) -> &Scene {
        &self.scene
    }

    pub(crate) fn is_paused(&self) -> bool {
        self.paused
    }
}

/// What `serve` records (`run --record FILE --record-every K`).
pub struct RecordOptions {
    pub file: Option<String>,
    pub every: u64,
}

pub fn serve(
    ns: &Namespace,
    sim: Simulation,
    rate: f64,
    paused: bool,
    limits: DragLimits,
    sched: super::realtime::Options,
    record: RecordOptions,
) -> Result<(), String> {
    // What can be judged before any iceoryx2 resource exists, judged first: an error after
    // the ports were made left a file of the namespace in /dev/shm (found from outside).
    if record.every == 0 {
        return Err("--record-every must be at least 1".into());
    }
    if let Some(file) = &record.file {
        crate::record::check_path(file)?;
    }
    let drags = Drags::new(limits);
    let topo = Runtime::first_topology(&sim, &drags);
    let ports = Ports::create(ns, sim.state().len(), topo.items.len())?;
    let waitset = WaitSetBuilder::new()
        .signal_handling_mode(SignalHandlingMode::HandleTerminationRequests)
        .create::<S>()
        .map_err(|e| format!("cannot create the WaitSet: {e:?}"))?;
    // A SIGCONT after a SIGTERM (`timeout`, systemd) no longer erases it.
    let stop_at_once = keel_proto::services::keep_termination_requests(&ports.node);
    let control_guard = waitset
        .attach_notification(&ports.control_request)
        .map_err(|e| format!("cannot attach to the WaitSet: {e:?}"))?;

    let liveness = Liveness::start(ports.config.clone());
    let server_node = split_id(ports.node.id().value());
    let mut rt = Runtime::new(sim, topo, drags, rate, paused, liveness, server_node)?;
    rt.record_every = record.every;
    if let Some(file) = &record.file {
        let msg = rt.start_recording(file)?;
        eprintln!("keel-server: {msg}");
    }
    eprintln!(
        "keel-server: `{}` ({} particles) at {rate} Hz in namespace `{ns}`{}",
        rt.scene.spec.name,
        rt.sim.state().len(),
        if paused { ", paused" } else { "" }
    );

    if let Some(warning) = rt.sim.stability_warning() {
        eprintln!("keel-server: warning: {warning}");
    }

    // Last, on the loop's own thread: every thread started so far keeps normal scheduling.
    for line in super::realtime::apply(&sched)? {
        eprintln!("keel-server: {line}");
    }

    let mut pending: Option<Request> = None;
    loop {
        if stop_at_once {
            break;
        }
        let now = Instant::now();
        match rt.ticker.next(now) {
            Wait::Tick => {
                rt.tick(&ports, now);
                // A tick that overran is followed by the next at once, without the WaitSet,
                // which is where SIGINT and SIGTERM are noticed: look for them here too, or
                // an overloaded server could not be stopped (node.wait checks the flag before
                // it sleeps; zero sleeps nothing).
                if matches!(rt.ticker.next(Instant::now()), Wait::Tick)
                    && termination_requested(&ports)
                {
                    break;
                }
            }
            Wait::WaitSet(timeout) => {
                let timeout = if rt.loading.is_some() {
                    timeout.min(LOAD_POLL)
                } else {
                    timeout
                };
                // The callback only has to notice; the requests are answered below.
                let r = waitset
                    .wait_and_process_once_with_timeout(
                        |id| {
                            if id.has_event_from(&control_guard) {
                                let _ = ports.control_request.try_wait(|_| {});
                            }
                            CallbackProgression::Continue
                        },
                        timeout,
                    )
                    .map_err(|e| format!("waiting: {e:?}"))?;
                // Another signal (the SIGCONT after a SIGSTOP cuts epoll short) is no reason
                // to stop: only a termination request is.
                let stop = match r {
                    WaitSetRunResult::TerminationRequest => true,
                    WaitSetRunResult::Interrupt => termination_requested(&ports),
                    _ => false,
                };
                if stop {
                    break;
                }
            }
            // Below the WaitSet's millisecond resolution; node.wait is a precise nanosleep
            // that also reports SIGINT / SIGTERM.
            Wait::Sleep(d) => match ports.node.wait(d) {
                Ok(()) => {}
                Err(NodeWaitFailure::TerminationRequest) => break,
                Err(NodeWaitFailure::Interrupt) => {
                    if termination_requested(&ports) {
                        break;
                    }
                }
            },
        }
        if rt.controls(&ports, &mut pending, Instant::now()) {
            break;
        }
    }
    if let Some(req) = rt.loading.take().and_then(|l| l.request) {
        let a = rt.status(false, "the server shut down before the load was done");
        let _ = req.send_copy(a);
    }
    if rt.recorder.is_some() {
        match rt.stop_recording() {
            Ok(msg) => eprintln!("keel-server: {msg}"),
            Err(msg) => eprintln!("keel-server: {msg}"),
        }
    }
    rt.publisher.bye(&ports);
    if let Some(summary) = rt.drags.refusal_summary() {
        eprintln!("keel-server: {summary}");
    }
    eprintln!("keel-server: shut down after {} ticks", rt.tick);
    drop(pending);
    drop(rt);
    drop(control_guard);
    drop(waitset);
    drop(ports);
    super::ports::remove_leftovers(ns);
    Ok(())
}
