//! The payloads. All are `#[repr(C)]`, plain old data, with an explicit `type_name` so that
//! other languages (and other crates) can open the services; padding is spelled out as
//! `_reserved` fields so the layout is the same everywhere.

use iceoryx2::prelude::ZeroCopySend;

// ---- state --------------------------------------------------------------------------------

/// One particle of the `state` slice.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::Particle")]
pub struct Particle {
    pub position: [f64; 3],
    pub velocity: [f64; 3],
}

/// The user header of each `state` sample. The slice holds `particle_count` particles (read
/// the count from here, not from the slice: some bindings report the slice length in bytes).
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::StateHeader")]
pub struct StateHeader {
    /// Server ticks since start (every tick, paused or not, counts).
    pub tick: u64,
    /// Simulation steps since the scene was loaded or reset.
    pub steps: u64,
    /// Simulated time in seconds since the scene was loaded or reset.
    pub sim_time: f64,
    /// Bumped on every scene load; matches [`SceneHeader::generation`].
    pub generation: u64,
    pub particle_count: u64,
    /// Wall clock (ns since the Unix epoch) when the sample was sent: for latency figures.
    pub sent_unix_ns: u64,
    /// 1 while paused.
    pub paused: u32,
    /// Simulation substeps this tick took to reach the state (the scene's `substeps`, or the
    /// accepted adaptive substeps of a budgeted tick; 0 for a tick that took no step). The
    /// slot was `_reserved` padding: the fields before it did not move.
    pub substeps: u32,
    /// The step's achieved embedded error estimate, normed with the scene's
    /// `integrator.atol`/`rtol` (<= 1: within tolerance); for a budgeted tick the largest of
    /// its substeps'. 0 for the initial state and a tick that took no step.
    pub error_estimate: f64,
    /// 1 when the step budget, not the target, set the accuracy: a budgeted tick took a
    /// substep above its tolerance because no smaller step fitted the budget.
    pub budget_limited: u32,
    pub _reserved: u32,
}

// ---- scene --------------------------------------------------------------------------------

/// Kinds of [`SceneItem`]: everything a client draws of a scene besides its particles.
pub mod item {
    /// A spring between particles `a` and `b`; `value` its stiffness k (N/m).
    pub const EDGE: u32 = 1;
    /// Particle `a` is pinned at `point`.
    pub const PIN: u32 = 2;
    /// Particle `a` moves on the line through `point` (its initial position) along the unit
    /// `direction`.
    pub const LINE: u32 = 3;
    /// Particle `a` moves in the plane through `point` (its initial position) of unit normal
    /// `direction`.
    pub const PLANE: u32 = 4;
    /// The penalty line (`effects.penalty`): through `point` along the unit `direction`,
    /// pulling `a` particles back with stiffness `value` = k (N/m).
    pub const PENALTY_LINE: u32 = 5;
    /// The ground contact (`effects.ground`): the plane through `point` of unit normal
    /// `direction` (particles are pushed back above it), stiffness `value` = k (N/m).
    pub const GROUND: u32 = 6;
    /// An anchor spring (`effects.anchors`) from particle `a` to the fixed `point`, stiffness
    /// `value` = k (N/m).
    pub const ANCHOR: u32 = 7;
}

/// One element of the scene: an edge, a constraint or a drawn effect (see [`item`] for what
/// each field means per kind; unused fields are 0). 72 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::SceneItem")]
pub struct SceneItem {
    /// One of [`item`].
    pub kind: u32,
    pub a: u32,
    pub b: u32,
    pub _reserved: u32,
    /// A unit direction or normal.
    pub direction: [f64; 3],
    /// A point, in metres.
    pub point: [f64; 3],
    /// A stiffness, in N/m.
    pub value: f64,
}

pub const SCENE_NAME_MAX: usize = 32;

/// The user header of a `scene` sample; the slice holds `edge_count` edges first, then
/// `constraint_count` constraints (pins, lines, planes), then `effect_count` drawn effects
/// (penalty line, ground, anchors). 104 bytes.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::SceneHeader")]
pub struct SceneHeader {
    pub generation: u64,
    pub particle_count: u64,
    pub edge_count: u64,
    pub constraint_count: u64,
    /// Simulated seconds per server tick (h times the substeps).
    pub tick_seconds: f64,
    pub name_len: u32,
    pub _reserved: u32,
    pub name: [u8; SCENE_NAME_MAX],
    pub effect_count: u64,
    /// What this server gives a mouse-spring drag whose `stiffness` is 0 (per unit mass,
    /// 1/s^2): keel-sim's `MouseSpring::DEFAULT_STIFFNESS`.
    pub drag_stiffness: f64,
    /// What this server gives a mouse-spring drag whose `max_force` is 0 (N): keel-sim's
    /// `MouseSpring::DEFAULT_MAX_FORCE`, or the server's `--max-drag-force` when lower.
    pub drag_max_force: f64,
}

impl SceneHeader {
    pub fn name(&self) -> &str {
        text(&self.name, self.name_len)
    }
}

// ---- stats --------------------------------------------------------------------------------

/// One drag the server holds: the publisher that started it (the drag service's unique
/// publisher id, hi then lo, as `split_id`) and its handle, the pair that owns a drag.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, ZeroCopySend)]
#[type_name("keel::HeldDrag")]
pub struct HeldDrag {
    pub publisher: [u64; 2],
    pub handle: u32,
    pub _reserved: u32,
}

/// Slots of [`Stats::held_drags`]: the most drags the server holds at once.
pub const HELD_DRAG_SLOTS: usize = 64;

/// Published every tick, paused or not.
#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("keel::Stats")]
pub struct Stats {
    pub tick: u64,
    pub steps: u64,
    pub sim_time: f64,
    pub generation: u64,
    pub particle_count: u64,
    /// Wall time of this tick's simulation step (0 when paused).
    pub step_seconds: f64,
    pub assemble_seconds: f64,
    pub solve_seconds: f64,
    /// Wall time of the whole tick: commands, step and publish.
    pub tick_seconds: f64,
    pub iterations: u32,
    pub newton_iterations: u32,
    pub residual: f64,
    pub energy: f64,
    /// 1 when every solve of the step converged.
    pub converged: u32,
    pub paused: u32,
    /// Ticks that ended after the next one was due, from long work or a late wake-up (total
    /// since start); their missed slots were dropped, not caught up.
    pub overruns: u64,
    /// Simulated seconds per wall second over the last second (1.0 = real time; 0 when paused).
    pub real_time_factor: f64,
    pub rate_hz: f64,
    pub active_drags: u32,
    /// 1 while the simulation is stalled: a step failed every fallback, the state is the last
    /// good one and no step is taken until a drag, `set`, `load` or `reset` changes the scene
    /// (the slot was `_reserved` padding: the layout is unchanged up to `rejected_steps`).
    pub stalled: u32,
    /// Drag commands refused (bad index, non-finite, over the clamp, unknown, too many drags).
    pub rejected_drags: u64,
    /// Control requests answered with an error.
    pub rejected_controls: u64,
    /// Drags ended by their lease or by the death of their client.
    pub expired_drags: u64,
    /// Steps refused after every fallback (a non-finite state or an energy blow-up; each such
    /// refusal stalls the simulation), plus states the server refused to publish because they
    /// were not finite (should stay 0). The ticks of a stall that take no step do not count.
    pub rejected_steps: u64,
    /// Stall events since start: times the simulation entered the stalled state (not ticks
    /// spent stalled).
    pub stalls: u64,
    /// Periods whose tick never ran (total since start): the slots overruns dropped. An
    /// overrun of k periods counts once in `overruns` and k times here.
    pub missed_ticks: u64,
    /// The longest time between the starts of two consecutive ticks since start (s): the
    /// longest stall of the tick loop, one period while it keeps its schedule.
    pub max_tick_gap_seconds: f64,
    /// Drag commands refused, by reason: slot k counts the refusals of code k of
    /// [`refusal`] (slot 0 and the slots after the last code stay 0, room for new reasons).
    /// They add up to `rejected_drags`.
    pub rejected_drags_by: [u64; DRAG_REFUSAL_SLOTS],
    /// The last tick's achieved error estimate (as [`StateHeader::error_estimate`]).
    pub error_estimate: f64,
    /// The largest error estimate of the ticks of the last 0.5 to 1 s of running (the windows
    /// of `real_time_factor`).
    pub max_error_estimate: f64,
    /// Substeps of the last tick (as [`StateHeader::substeps`]).
    pub substeps: u32,
    /// 1 when the last tick was budget-limited (as [`StateHeader::budget_limited`]).
    pub budget_limited: u32,
    /// Budget-limited ticks since start.
    pub budget_limited_ticks: u64,
    /// The most substep attempts the budget allowed the last tick (0 without a budget).
    pub substep_limit: u32,
    /// Attempts of the last tick rejected for accuracy and retaken with a smaller h.
    pub error_rejections: u32,
    /// The share of the tick period the stepping may use (`runtime.step_budget`; 0: none,
    /// one step of the scene's substeps a tick).
    pub step_budget: f64,
    /// The running estimate of wall seconds per substep attempt the budget is planned with
    /// (0 without a budget).
    pub substep_seconds: f64,
    /// The drags held after this tick: the first `active_drags` slots, the others zero. A
    /// client confirms its drag's start by finding its own publisher and handle here (the
    /// refusal counts are every client's).
    pub held_drags: [HeldDrag; HELD_DRAG_SLOTS],
}

impl Default for Stats {
    fn default() -> Self {
        Stats {
            tick: 0,
            steps: 0,
            sim_time: 0.0,
            generation: 0,
            particle_count: 0,
            step_seconds: 0.0,
            assemble_seconds: 0.0,
            solve_seconds: 0.0,
            tick_seconds: 0.0,
            iterations: 0,
            newton_iterations: 0,
            residual: 0.0,
            energy: 0.0,
            converged: 0,
            paused: 0,
            overruns: 0,
            real_time_factor: 0.0,
            rate_hz: 0.0,
            active_drags: 0,
            stalled: 0,
            rejected_drags: 0,
            rejected_controls: 0,
            expired_drags: 0,
            rejected_steps: 0,
            stalls: 0,
            missed_ticks: 0,
            max_tick_gap_seconds: 0.0,
            rejected_drags_by: [0; DRAG_REFUSAL_SLOTS],
            error_estimate: 0.0,
            max_error_estimate: 0.0,
            substeps: 0,
            budget_limited: 0,
            budget_limited_ticks: 0,
            substep_limit: 0,
            error_rejections: 0,
            step_budget: 0.0,
            substep_seconds: 0.0,
            held_drags: [HeldDrag::default(); HELD_DRAG_SLOTS],
        }
    }
}

/// Slots of [`Stats::rejected_drags_by`].
pub const DRAG_REFUSAL_SLOTS: usize = 16;

/// Why the server refused a drag command: the codes of [`Stats::rejected_drags_by`].
pub mod refusal {
    /// `_reserved` is not 0: the command was laid out wrongly (docs/protocol.md).
    pub const LAYOUT: u32 = 1;
    pub const UNKNOWN_ACTION: u32 = 2;
    pub const UNKNOWN_KIND: u32 = 3;
    pub const PARTICLE_OUT_OF_RANGE: u32 = 4;
    /// A NaN or infinite component of `vector`.
    pub const NON_FINITE: u32 = 5;
    /// A constant force above the server's `--max-drag-force`.
    pub const FORCE_OVER_LIMIT: u32 = 6;
    /// A spring's stiffness not finite, not > 0 or above `--max-drag-stiffness`.
    pub const STIFFNESS_OUT_OF_RANGE: u32 = 7;
    /// A spring's `max_force` not finite, not > 0 or above `--max-drag-force`.
    pub const MAX_FORCE_OUT_OF_RANGE: u32 = 8;
    /// A spring's target farther than `--max-drag-distance` from the origin.
    pub const TARGET_TOO_FAR: u32 = 9;
    /// A drag beyond the most the server holds at once (64).
    pub const TOO_MANY_DRAGS: u32 = 10;
    /// `client_node` is not the node of the publisher that sent the command.
    pub const NOT_SENDERS_NODE: u32 = 11;
    /// The publisher that sent the command is no longer registered with the service (it left
    /// before the command was read), so its node is unknown.
    pub const UNKNOWN_SENDER: u32 = 12;
    /// The server is a replay (`keel-server replay --publish`): it replays the recorded
    /// drags and applies none of its clients'.
    pub const REPLAY: u32 = 13;
    /// The last code in use.
    pub const LAST: u32 = REPLAY;

    /// The reason in words, as the server logs it and `keel drag` reports it; None for a
    /// code not in use.
    pub fn describe(code: u32) -> Option<&'static str> {
        Some(match code {
            LAYOUT => "_reserved is not 0 (a wrongly laid-out command)",
            UNKNOWN_ACTION => "unknown action",
            UNKNOWN_KIND => "unknown kind",
            PARTICLE_OUT_OF_RANGE => "particle index out of range",
            NON_FINITE => "non-finite vector",
            FORCE_OVER_LIMIT => "force above --max-drag-force",
            STIFFNESS_OUT_OF_RANGE => "stiffness not finite, not > 0 or above --max-drag-stiffness",
            MAX_FORCE_OUT_OF_RANGE => "max_force not finite, not > 0 or above --max-drag-force",
            TARGET_TOO_FAR => "target farther than --max-drag-distance from the origin",
            TOO_MANY_DRAGS => "too many drags at once",
            NOT_SENDERS_NODE => "client_node is not the node of the publisher that sent it",
            UNKNOWN_SENDER => "the sending publisher is not registered with the drag service",
            REPLAY => "the server is a replay, which applies no drags",
            _ => return None,
        })
    }

    /// The code's constant name in lower case (`not_senders_node`): the key of the CLI's
    /// JSON.
    pub fn name(code: u32) -> Option<&'static str> {
        Some(match code {
            LAYOUT => "layout",
            UNKNOWN_ACTION => "unknown_action",
            UNKNOWN_KIND => "unknown_kind",
            PARTICLE_OUT_OF_RANGE => "particle_out_of_range",
            NON_FINITE => "non_finite",
            FORCE_OVER_LIMIT => "force_over_limit",
            STIFFNESS_OUT_OF_RANGE => "stiffness_out_of_range",
            MAX_FORCE_OUT_OF_RANGE => "max_force_out_of_range",
            TARGET_TOO_FAR => "target_too_far",
            TOO_MANY_DRAGS => "too_many_drags",
            NOT_SENDERS_NODE => "not_senders_node",
            UNKNOWN_SENDER => "unknown_sender",
            REPLAY => "replay",
            _ => return None,
        })
    }
}

#[cfg(test)]
mod layout {
    use super::{HeldDrag, SceneHeader, SceneItem, StateHeader, Stats};
    use std::mem::{offset_of, size_of};

    /// docs/protocol.md gives these offsets for other languages.
    #[test]
    fn scene_layout() {
        assert_eq!(offset_of!(SceneItem, direction), 16);
        assert_eq!(offset_of!(SceneItem, point), 40);
        assert_eq!(offset_of!(SceneItem, value), 64);
        assert_eq!(size_of::<SceneItem>(), 72);
        assert_eq!(offset_of!(SceneHeader, name_len), 40);
        assert_eq!(offset_of!(SceneHeader, name), 48);
        assert_eq!(offset_of!(SceneHeader, effect_count), 80);
        assert_eq!(offset_of!(SceneHeader, drag_stiffness), 88);
        assert_eq!(offset_of!(SceneHeader, drag_max_force), 96);
        assert_eq!(size_of::<SceneHeader>(), 104);
    }

    /// The error fields sit in the old padding and after it: the first 52 bytes are as before.
    #[test]
    fn state_header_layout() {
        assert_eq!(offset_of!(StateHeader, paused), 48);
        assert_eq!(offset_of!(StateHeader, substeps), 52);
        assert_eq!(offset_of!(StateHeader, error_estimate), 56);
        assert_eq!(offset_of!(StateHeader, budget_limited), 64);
        assert_eq!(size_of::<StateHeader>(), 72);
    }

    /// Other languages map these offsets (docs/protocol.md); they must not move.
    #[test]
    fn stats_layout() {
        assert_eq!(offset_of!(Stats, active_drags), 128);
        assert_eq!(offset_of!(Stats, stalled), 132);
        assert_eq!(offset_of!(Stats, rejected_drags), 136);
        assert_eq!(offset_of!(Stats, rejected_steps), 160);
        assert_eq!(offset_of!(Stats, stalls), 168);
        assert_eq!(offset_of!(Stats, missed_ticks), 176);
        assert_eq!(offset_of!(Stats, max_tick_gap_seconds), 184);
        assert_eq!(offset_of!(Stats, rejected_drags_by), 192);
        assert_eq!(offset_of!(Stats, error_estimate), 320);
        assert_eq!(offset_of!(Stats, substeps), 336);
        assert_eq!(offset_of!(Stats, substep_seconds), 368);
        assert_eq!(offset_of!(Stats, held_drags), 376);
        assert_eq!(size_of::<HeldDrag>(), 24);
        assert_eq!(size_of::<Stats>(), 376 + 64 * 24);
    }
}

// ---- control ------------------------------------------------------------------------------

/// Control operations ([`ControlRequest::op`]).
pub mod op {
    /// Answers with the server's status; changes nothing.
    pub const PING: u32 = 1;
    pub const PAUSE: u32 = 2;
    pub const RESUME: u32 = 3;
    /// `count` steps, only while paused.
    pub const STEP: u32 = 4;
    pub const RESET: u32 = 5;
    /// `text` is a path to a scene file (read by the server).
    pub const LOAD_PATH: u32 = 6;
    /// `text` is the scene itself (TOML).
    pub const LOAD_TEXT: u32 = 7;
    /// `value` is the new tick rate in Hz.
    pub const SET_RATE: u32 = 8;
    /// `text` is `PATH=VALUE`, a scene value by dotted path.
    pub const SET_VALUE: u32 = 9;
    pub const SHUTDOWN: u32 = 10;
    /// `text` is a file the server starts recording the session to (MCAP, docs/record.md).
    pub const RECORD_START: u32 = 11;
    /// Ends the recording the server is writing.
    pub const RECORD_STOP: u32 = 12;
}

/// The tick rates a server runs at (Hz, both ends included): `op::SET_RATE`'s `value` and
/// `keel-server run --rate`; clients check a rate against them before sending it.
pub const MIN_RATE_HZ: f64 = 0.1;
pub const MAX_RATE_HZ: f64 = 10_000.0;

/// Scene text (or a path) in a control request; bigger scenes load by path.
pub const CONTROL_TEXT_MAX: usize = 64 * 1024;
pub const CONTROL_MESSAGE_MAX: usize = 1024;

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("keel::ControlRequest")]
pub struct ControlRequest {
    /// One of [`op`].
    pub op: u32,
    pub text_len: u32,
    pub count: u64,
    pub value: f64,
    pub text: [u8; CONTROL_TEXT_MAX],
}

impl Default for ControlRequest {
    fn default() -> Self {
        ControlRequest {
            op: 0,
            text_len: 0,
            count: 0,
            value: 0.0,
            text: [0; CONTROL_TEXT_MAX],
        }
    }
}

impl ControlRequest {
    pub fn new(op: u32) -> Self {
        ControlRequest {
            op,
            ..Default::default()
        }
    }

    /// A request carrying text; fails when the text does not fit.
    pub fn with_text(op: u32, s: &str) -> Result<Self, String> {
        let mut r = Self::new(op);
        r.text_len = set_text(&mut r.text, s).ok_or_else(|| {
            format!(
                "{} bytes do not fit a control request ({CONTROL_TEXT_MAX} bytes at most)",
                s.len()
            )
        })?;
        Ok(r)
    }

    /// The text, or None when `text_len` is out of range or the bytes are not UTF-8.
    pub fn text(&self) -> Option<&str> {
        let n = self.text_len as usize;
        std::str::from_utf8(self.text.get(..n)?).ok()
    }
}

#[repr(C)]
#[derive(Clone, Copy, Debug, PartialEq, ZeroCopySend)]
#[type_name("keel::ControlResponse")]
pub struct ControlResponse {
    /// 1 when the request was carried out; otherwise `message` names the error.
    pub ok: u32,
    pub paused: u32,
    /// The server's state after the request.
    pub tick: u64,
    pub steps: u64,
    pub generation: u64,
    pub particle_count: u64,
    pub rate_hz: f64,
    /// The server's iceoryx2 node id (high and low 64 bits), to watch its liveness.
    pub server_node: [u64; 2],
    pub message_len: u32,
    pub _reserved: u32,
    pub message: [u8; CONTROL_MESSAGE_MAX],
}

impl Default for ControlResponse {
    fn default() -> Self {
        ControlResponse {
            ok: 0,
            paused: 0,
            tick: 0,
            steps: 0,
            generation: 0,
            particle_count: 0,
            rate_hz: 0.0,
            server_node: [0; 2],
            message_len: 0,
            _reserved: 0,
            message: [0; CONTROL_MESSAGE_MAX],
        }
    }
}

impl ControlResponse {
    /// Sets the message, cut at a character boundary when too long.
    pub fn set_message(&mut self, s: &str) {
        let mut n = s.len().min(CONTROL_MESSAGE_MAX);
        while !s.is_char_boundary(n) {
            n -= 1;
        }
        self.message[..n].copy_from_slice(&s.as_bytes()[..n]);
        self.message_len = n as u32;
    }

    pub fn message(&self) -> &str {
        text(&self.message, self.message_len)
    }
}

// ---- drag ---------------------------------------------------------------------------------

/// Drag actions ([`DragCommand::action`]).
pub mod action {
    /// Start a drag, or replace the one under the same handle.
    pub const START: u32 = 1;
    /// Move the drag on; an update of an unknown drag starts it, so a lost start loses nothing.
    pub const UPDATE: u32 = 2;
    pub const END: u32 = 3;
}

/// Drag kinds ([`DragCommand::kind`]).
pub mod drag_kind {
    /// `vector` is a constant force in newtons.
    pub const FORCE: u32 = 1;
    /// `vector` is a target point; a mouse spring of `stiffness` (per unit mass, 1/s^2)
    /// pulls the particle there, its force clamped to `max_force`.
    pub const SPRING: u32 = 2;
}

/// A drag with no update for this long ends (the server may be started with another lease).
pub const DEFAULT_DRAG_LEASE_MS: u64 = 500;
/// How often clients refresh a held drag, well inside the lease.
pub const DRAG_REFRESH_MS: u64 = 100;

/// One drag command. Each carries the whole drag, so the latest one of a client wins.
#[repr(C)]
#[derive(Clone, Copy, Debug, Default, PartialEq, ZeroCopySend)]
#[type_name("keel::DragCommand")]
pub struct DragCommand {
    /// The sender's own iceoryx2 node id (high, low): the node its drag publisher was
    /// created on; the server refuses any other. Its drags end when that node dies.
    pub client_node: [u64; 2],
    /// Tells apart several drags of one client (e.g. two fingers).
    pub handle: u32,
    /// One of [`action`].
    pub action: u32,
    /// One of [`drag_kind`].
    pub kind: u32,
    /// Must be 0: the server refuses a command with anything else here (a wrong layout).
    pub _reserved: u32,
    pub particle: u64,
    /// The force (FORCE) or the target point (SPRING).
    pub vector: [f64; 3],
    /// SPRING only; 0 means the server's default, [`SceneHeader::drag_stiffness`].
    pub stiffness: f64,
    /// SPRING only; 0 means the server's default, [`SceneHeader::drag_max_force`].
    pub max_force: f64,
    /// Counts up per client; for diagnostics.
    pub seq: u64,
}

// ---- helpers ------------------------------------------------------------------------------

/// Splits a u128 node id into the (high, low) pair the wire carries.
pub fn split_id(id: u128) -> [u64; 2] {
    [(id >> 64) as u64, id as u64]
}

pub fn join_id(id: [u64; 2]) -> u128 {
    ((id[0] as u128) << 64) | id[1] as u128
}

/// Copies `s` into `buf`; returns its length, or None when it does not fit.
pub fn set_text(buf: &mut [u8], s: &str) -> Option<u32> {
    let b = s.as_bytes();
    if b.len() > buf.len() {
        return None;
    }
    buf[..b.len()].copy_from_slice(b);
    Some(b.len() as u32)
}

/// The first `len` bytes of `buf` as text ("" when out of range or not UTF-8).
pub fn text(buf: &[u8], len: u32) -> &str {
    buf.get(..len as usize)
        .and_then(|b| std::str::from_utf8(b).ok())
        .unwrap_or("")
}
