//! The drags clients hold: one slot per (publisher, handle), the latest command wins. A drag
//! ends when its client ends it, when it gets no update for the lease, or when the client's
//! iceoryx2 node is dead. Bad commands are refused and counted, never applied: counted by
//! reason ([`Refusal`]), the first refusal of each client logged on stderr with its reason,
//! and the counts by reason logged at shutdown.

use std::time::Instant;

use keel_proto::{action, drag_kind, join_id, refusal, split_id, DragCommand};
use keel_proto::{HeldDrag, DRAG_REFUSAL_SLOTS, HELD_DRAG_SLOTS};

use super::DragLimits;
use keel_sim::effects::{ConstantForce, MouseSpring};
use keel_sim::simulation::MAX_DRAGS;

// Every drag the server holds has its slot in the stats.
const _: () = assert!(MAX_DRAGS == HELD_DRAG_SLOTS);
use keel_sim::Vec3;

/// Why a drag command was refused; each refusal counts once in `Stats::rejected_drags` and
/// in its reason's slot of `Stats::rejected_drags_by` (the codes of `keel_proto::refusal`).
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Refusal {
    Layout,
    UnknownAction,
    UnknownKind,
    ParticleOutOfRange,
    NonFinite,
    ForceOverLimit,
    StiffnessOutOfRange,
    MaxForceOutOfRange,
    TargetTooFar,
    TooManyDrags,
    NotSendersNode,
    UnknownSender,
    Replay,
}

impl Refusal {
    pub const ALL: [Refusal; 13] = [
        Refusal::Layout,
        Refusal::UnknownAction,
        Refusal::UnknownKind,
        Refusal::ParticleOutOfRange,
        Refusal::NonFinite,
        Refusal::ForceOverLimit,
        Refusal::StiffnessOutOfRange,
        Refusal::MaxForceOutOfRange,
        Refusal::TargetTooFar,
        Refusal::TooManyDrags,
        Refusal::NotSendersNode,
        Refusal::UnknownSender,
        Refusal::Replay,
    ];

    /// Its code on the wire (`keel_proto::refusal`).
    pub fn code(self) -> u32 {
        match self {
            Refusal::Layout => refusal::LAYOUT,
            Refusal::UnknownAction => refusal::UNKNOWN_ACTION,
            Refusal::UnknownKind => refusal::UNKNOWN_KIND,
            Refusal::ParticleOutOfRange => refusal::PARTICLE_OUT_OF_RANGE,
            Refusal::NonFinite => refusal::NON_FINITE,
            Refusal::ForceOverLimit => refusal::FORCE_OVER_LIMIT,
            Refusal::StiffnessOutOfRange => refusal::STIFFNESS_OUT_OF_RANGE,
            Refusal::MaxForceOutOfRange => refusal::MAX_FORCE_OUT_OF_RANGE,
            Refusal::TargetTooFar => refusal::TARGET_TOO_FAR,
            Refusal::TooManyDrags => refusal::TOO_MANY_DRAGS,
            Refusal::NotSendersNode => refusal::NOT_SENDERS_NODE,
            Refusal::UnknownSender => refusal::UNKNOWN_SENDER,
            Refusal::Replay => refusal::REPLAY,
        }
    }

    pub fn describe(self) -> &'static str {
        refusal::describe(self.code()).unwrap_or("unknown reason")
    }

    fn index(self) -> usize {
        self.code() as usize
    }
}

/// The node of each drag publisher seen lately, so that the last commands of a client that
/// has just left (its publisher no longer listed by the service, its commands still queued:
/// a refresh then an end, say) still count as its own. Fixed capacity, the oldest entry
/// replaced: no allocation in the tick.
pub struct Senders {
    known: [(u128, u128); SENDERS_KEPT],
    next: usize,
}

const SENDERS_KEPT: usize = 64;

impl Senders {
    pub fn new() -> Self {
        Senders {
            known: [(0, 0); SENDERS_KEPT],
            next: 0,
        }
    }

    /// The sender's node: as the service lists it now (`listed`), else as it was last seen.
    pub fn node(&mut self, publisher: u128, listed: Option<u128>) -> Option<u128> {
        let slot = self
            .known
            .iter()
            .position(|(p, _)| *p == publisher && *p != 0);
        match (listed, slot) {
            (Some(node), Some(i)) => {
                self.known[i].1 = node;
                Some(node)
            }
            (Some(node), None) => {
                self.known[self.next] = (publisher, node);
                self.next = (self.next + 1) % SENDERS_KEPT;
                Some(node)
            }
            (None, Some(i)) => Some(self.known[i].1),
            (None, None) => None,
        }
    }
}

impl Default for Senders {
    fn default() -> Self {
        Self::new()
    }
}

/// Clients whose first refusal is logged; later clients' refusals are only counted.
const LOGGED_CLIENTS: usize = 64;

#[derive(Clone, Copy, Debug, PartialEq)]
pub enum DragEffect {
    Force(Vec3),
    Spring {
        target: Vec3,
        stiffness: f64,
        max_force: f64,
    },
}

#[derive(Clone, Copy, Debug)]
pub struct Drag {
    /// The publisher the commands came from: who owns the drag.
    pub publisher: u128,
    pub handle: u32,
    /// The client's node, to notice its death.
    pub node: u128,
    pub particle: usize,
    pub effect: DragEffect,
    pub last_update: Instant,
}

pub struct Drags {
    /// At most MAX_DRAGS, reserved up front: no allocation in the tick.
    active: Vec<Drag>,
    limits: DragLimits,
    /// Refused commands, all reasons (`Stats::rejected_drags`).
    pub rejected: u64,
    /// Refused commands by reason, indexed by [`Refusal::code`] (`Stats::rejected_drags_by`).
    rejected_by: [u64; DRAG_REFUSAL_SLOTS],
    /// Publishers whose first refusal was logged (capacity reserved: no allocation).
    logged: Vec<u128>,
    pub expired: u64,
    /// Set when the drag list changed and the core must be told.
    changed: bool,
}

impl Drags {
    pub fn new(limits: DragLimits) -> Self {
        Drags {
            active: Vec::with_capacity(MAX_DRAGS),
            limits,
            rejected: 0,
            rejected_by: [0; DRAG_REFUSAL_SLOTS],
            logged: Vec::with_capacity(LOGGED_CLIENTS),
            expired: 0,
            changed: false,
        }
    }

    pub fn len(&self) -> usize {
        self.active.len()
    }

    pub fn is_empty(&self) -> bool {
        self.active.is_empty()
    }

    pub fn iter(&self) -> impl Iterator<Item = &Drag> {
        self.active.iter()
    }

    /// The held drags as `Stats::held_drags` carries them (publisher and handle), in order;
    /// the slots after them zero.
    pub fn held(&self) -> [HeldDrag; HELD_DRAG_SLOTS] {
        let mut out = [HeldDrag::default(); HELD_DRAG_SLOTS];
        for (o, d) in out.iter_mut().zip(&self.active) {
            *o = HeldDrag {
                publisher: split_id(d.publisher),
                handle: d.handle,
                _reserved: 0,
            };
        }
        out
    }

    /// Applies one command from `publisher`, created on the node `sender_node` (None when
    /// the publisher is no longer registered with the service); refuses (and counts) a bad
    /// one, logging the first refusal of each client with its reason.
    pub fn apply(
        &mut self,
        publisher: u128,
        sender_node: Option<u128>,
        c: &DragCommand,
        particles: usize,
        now: Instant,
    ) {
        if let Err(why) = self.try_apply(publisher, sender_node, c, particles, now) {
            self.refuse(publisher, c, why);
        }
    }

    /// Counts a command from `publisher` as refused for `why`, logging the first refusal of
    /// each client (a replay refuses every command this way: `Refusal::Replay`).
    pub fn refuse(&mut self, publisher: u128, c: &DragCommand, why: Refusal) {
        self.rejected += 1;
        self.rejected_by[why.index()] += 1;
        if !self.logged.contains(&publisher) && self.logged.len() < LOGGED_CLIENTS {
            self.logged.push(publisher);
            eprintln!(
                "keel-server: refused a drag command (particle {}, action {}, kind {}) \
                 from client {publisher:032x}: {}; counted in rejected_drags, this \
                 client's further refusals are counted, not logged",
                c.particle,
                c.action,
                c.kind,
                why.describe()
            );
        }
    }

    /// The refusals of one reason so far.
    pub fn rejected_for(&self, why: Refusal) -> u64 {
        self.rejected_by[why.index()]
    }

    /// The refusals by code, `Stats::rejected_drags_by`.
    pub fn rejected_by_code(&self) -> [u64; DRAG_REFUSAL_SLOTS] {
        self.rejected_by
    }

    /// "N refused: a reason, b reason" for the log at shutdown; None when none was refused.
    pub fn refusal_summary(&self) -> Option<String> {
        if self.rejected == 0 {
            return None;
        }
        let parts: Vec<String> = Refusal::ALL
            .iter()
            .filter(|r| self.rejected_for(**r) > 0)
            .map(|r| format!("{} {}", self.rejected_for(*r), r.describe()))
            .collect();
        Some(format!(
            "{} drag command(s) refused: {}",
            self.rejected,
            parts.join(", ")
        ))
    }

    /// What a mouse spring with no stiffness (0) gets, per unit mass (1/s^2).
    pub fn default_stiffness(&self) -> f64 {
        MouseSpring::DEFAULT_STIFFNESS
    }

    /// What a mouse spring with no force limit (0) gets (N): the default, or the server's
    /// limit when lower.
    pub fn default_max_force(&self) -> f64 {
        MouseSpring::DEFAULT_MAX_FORCE.min(self.limits.max_force)
    }

    fn try_apply(
        &mut self,
        publisher: u128,
        sender_node: Option<u128>,
        c: &DragCommand,
        particles: usize,
        now: Instant,
    ) -> Result<(), Refusal> {
        if c._reserved != 0 {
            return Err(Refusal::Layout);
        }
        let slot = self
            .active
            .iter()
            .position(|d| d.publisher == publisher && d.handle == c.handle);
        match c.action {
            action::END => {
                // Ending a drag that already ended (lease, reload) is not an error.
                if let Some(i) = slot {
                    self.active.swap_remove(i);
                    self.changed = true;
                }
                return Ok(());
            }
            action::START | action::UPDATE => {}
            _ => return Err(Refusal::UnknownAction),
        }
        // The drag is tied to the publisher that sent it, and `client_node` must be that
        // publisher's node: the node whose death ends the drag.
        let node = sender_node.ok_or(Refusal::UnknownSender)?;
        if join_id(c.client_node) != node {
            return Err(Refusal::NotSendersNode);
        }
        let particle = usize::try_from(c.particle).map_err(|_| Refusal::ParticleOutOfRange)?;
        if particle >= particles {
            return Err(Refusal::ParticleOutOfRange);
        }
        let effect = self.validate(c)?;
        let drag = Drag {
            publisher,
            handle: c.handle,
            node,
            particle,
            effect,
            last_update: now,
        };
        match slot {
            Some(i) => self.active[i] = drag,
            None if self.active.len() < MAX_DRAGS => self.active.push(drag),
            None => return Err(Refusal::TooManyDrags),
        }
        self.changed = true;
        Ok(())
    }

    fn validate(&self, c: &DragCommand) -> Result<DragEffect, Refusal> {
        let l = &self.limits;
        let v = Vec3::from(c.vector);
        match c.kind {
            drag_kind::FORCE | drag_kind::SPRING => {}
            _ => return Err(Refusal::UnknownKind),
        }
        if !v.iter().all(|x| x.is_finite()) {
            return Err(Refusal::NonFinite);
        }
        match c.kind {
            drag_kind::FORCE => {
                if length(&v) > l.max_force {
                    return Err(Refusal::ForceOverLimit);
                }
                Ok(DragEffect::Force(v))
            }
            _ => {
                let or_default = |x: f64, d: f64| if x == 0.0 { d } else { x };
                let stiffness = or_default(c.stiffness, self.default_stiffness());
                let max_force = or_default(c.max_force, self.default_max_force());
                if !(stiffness.is_finite() && stiffness > 0.0 && stiffness <= l.max_stiffness) {
                    return Err(Refusal::StiffnessOutOfRange);
                }
                if !(max_force.is_finite() && max_force > 0.0 && max_force <= l.max_force) {
                    return Err(Refusal::MaxForceOutOfRange);
                }
                if length(&v) > l.max_distance {
                    return Err(Refusal::TargetTooFar);
                }
                Ok(DragEffect::Spring {
                    target: v,
                    stiffness,
                    max_force,
                })
            }
        }
    }

    /// Ends the drags whose lease ran out.
    pub fn expire(&mut self, now: Instant) {
        let lease = self.limits.lease;
        let before = self.active.len();
        self.active
            .retain(|d| now.duration_since(d.last_update) <= lease);
        self.note_removed(before);
    }

    /// Ends the drags of nodes that died.
    pub fn remove_nodes(&mut self, dead: &[u128]) {
        let before = self.active.len();
        self.active.retain(|d| !dead.contains(&d.node));
        self.note_removed(before);
    }

    /// Ends every drag (a new scene: the indices mean other particles now).
    pub fn clear(&mut self) {
        let before = self.active.len();
        self.active.clear();
        self.note_removed(before);
    }

    /// Ends the drags on particles the scene no longer has.
    pub fn retain_in_range(&mut self, particles: usize) {
        let before = self.active.len();
        self.active.retain(|d| d.particle < particles);
        self.note_removed(before);
    }

    fn note_removed(&mut self, before: usize) {
        let removed = before - self.active.len();
        if removed > 0 {
            self.expired += removed as u64;
            self.changed = true;
        }
    }

    /// True once after the list changed: the core's drags must be replaced.
    pub fn take_changed(&mut self) -> bool {
        std::mem::take(&mut self.changed)
    }

    pub fn forces(&self) -> impl Iterator<Item = ConstantForce> + '_ {
        self.active.iter().filter_map(|d| match d.effect {
            DragEffect::Force(force) => Some(ConstantForce {
                particle: d.particle,
                force,
            }),
            _ => None,
        })
    }

    pub fn springs(&self) -> impl Iterator<Item = MouseSpring> + '_ {
        self.active.iter().filter_map(|d| match d.effect {
            DragEffect::Spring {
                target,
                stiffness,
                max_force,
            } => Some(MouseSpring {
                particle: d.particle,
                target,
                stiffness,
                max_force,
            }),
            _ => None,
        })
    }
}

/// |v| without overflow: `norm` squares the components, so a finite vector of 1e155 or more
/// would have an infinite length and be refused for the wrong reason (over a limit of 1e308).
fn length(v: &Vec3) -> f64 {
    let m = v.amax();
    if m == 0.0 {
        return 0.0;
    }
    m * (v / m).norm()
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::time::Duration;

    fn limits() -> DragLimits {
        DragLimits {
            lease: Duration::from_millis(500),
            max_force: 100.0,
            max_stiffness: 1e3,
            max_distance: 10.0,
        }
    }

    fn force(particle: u64, f: [f64; 3]) -> DragCommand {
        DragCommand {
            action: action::START,
            kind: drag_kind::FORCE,
            particle,
            vector: f,
            ..Default::default()
        }
    }

    /// A force's length is judged without overflow: 1e200 N is not "infinitely" above a
    /// limit of 1e300 N, and a target 1e200 m away is measured as such.
    #[test]
    fn huge_finite_vectors_are_judged_by_their_length() {
        let mut l = limits();
        l.max_force = 1e300;
        l.max_distance = 1e250;
        let mut d = Drags::new(l);
        let now = Instant::now();
        d.apply(1, Some(0), &force(0, [1e200, -1e200, 0.0]), 3, now);
        assert_eq!((d.rejected, d.len()), (0, 1));
        d.apply(1, Some(0), &force(1, [0.0, 2e300, 0.0]), 3, now);
        assert_eq!(d.rejected_for(Refusal::ForceOverLimit), 1);
        let mut s = force(2, [1e200, 0.0, 0.0]);
        s.kind = drag_kind::SPRING;
        s.handle = 9;
        d.apply(1, Some(0), &s, 3, now);
        assert_eq!((d.rejected, d.len()), (1, 2));
        assert!((length(&Vec3::new(3e200, 4e200, 0.0)) / 5e200 - 1.0).abs() < 1e-15);
        assert_eq!(length(&Vec3::zeros()), 0.0);
    }

    #[test]
    fn bad_commands_are_refused_and_counted() {
        let mut d = Drags::new(limits());
        let now = Instant::now();
        d.apply(1, Some(0), &force(5, [1.0, 0.0, 0.0]), 3, now);
        d.apply(1, Some(0), &force(0, [f64::NAN, 0.0, 0.0]), 3, now);
        d.apply(1, Some(0), &force(0, [1e3, 0.0, 0.0]), 3, now);
        let mut c = force(0, [1.0, 0.0, 0.0]);
        c.kind = 99;
        d.apply(1, Some(0), &c, 3, now);
        c.kind = drag_kind::FORCE;
        c.action = 42;
        d.apply(1, Some(0), &c, 3, now);
        let mut s = force(0, [0.0; 3]);
        s.kind = drag_kind::SPRING;
        s.stiffness = f64::INFINITY;
        d.apply(1, Some(0), &s, 3, now);
        assert_eq!(d.rejected, 6);
        assert!(d.is_empty());
        // Each refusal keeps its reason.
        for (why, n) in [
            (Refusal::ParticleOutOfRange, 1),
            (Refusal::NonFinite, 1),
            (Refusal::ForceOverLimit, 1),
            (Refusal::UnknownKind, 1),
            (Refusal::UnknownAction, 1),
            (Refusal::StiffnessOutOfRange, 1),
            (Refusal::TargetTooFar, 0),
        ] {
            assert_eq!(d.rejected_for(why), n, "{why:?}");
        }
        let summary = d.refusal_summary().expect("refusals");
        assert!(
            summary.starts_with("6 drag command(s) refused: 1 unknown action"),
            "{summary}"
        );
        assert!(summary.contains("1 non-finite vector"), "{summary}");
        assert_eq!(Drags::new(limits()).refusal_summary(), None);
    }

    #[test]
    fn a_spring_without_stiffness_or_limit_gets_the_cores_defaults() {
        let mut d = Drags::new(limits());
        let mut s = force(0, [1.0, 0.0, 0.0]);
        s.kind = drag_kind::SPRING;
        d.apply(1, Some(0), &s, 3, Instant::now());
        let m: Vec<_> = d.springs().collect();
        assert_eq!(m.len(), 1);
        // The limits above cap the force at 100 N, below the core's default of 1e4 N.
        assert_eq!(m[0].stiffness, MouseSpring::DEFAULT_STIFFNESS);
        assert_eq!(m[0].max_force, 100.0);
        assert_eq!(d.default_max_force(), 100.0);
    }

    #[test]
    fn latest_command_wins_and_lease_ends_it() {
        let mut d = Drags::new(limits());
        let t0 = Instant::now();
        d.apply(1, Some(0), &force(0, [1.0, 0.0, 0.0]), 3, t0);
        d.apply(1, Some(0), &force(2, [2.0, 0.0, 0.0]), 3, t0);
        d.apply(2, Some(0), &force(1, [3.0, 0.0, 0.0]), 3, t0);
        assert_eq!(d.len(), 2);
        let f: Vec<_> = d.forces().map(|f| (f.particle, f.force.x)).collect();
        assert!(f.contains(&(2, 2.0)) && f.contains(&(1, 3.0)));
        d.expire(t0 + Duration::from_millis(400));
        assert_eq!(d.len(), 2);
        d.expire(t0 + Duration::from_millis(600));
        assert!(d.is_empty());
        assert_eq!(d.expired, 2);
    }

    #[test]
    fn dead_nodes_lose_their_drags() {
        let mut d = Drags::new(limits());
        let now = Instant::now();
        let mut c = force(0, [1.0, 0.0, 0.0]);
        c.client_node = keel_proto::split_id(77);
        d.apply(1, Some(77), &c, 3, now);
        d.apply(2, Some(0), &force(1, [1.0, 0.0, 0.0]), 3, now);
        d.remove_nodes(&[77]);
        assert_eq!(d.len(), 1);
        assert_eq!(d.iter().next().unwrap().particle, 1);
    }

    #[test]
    fn a_drag_must_name_its_senders_node_and_keep_its_layout() {
        let mut d = Drags::new(limits());
        let now = Instant::now();
        let mut c = force(0, [1.0, 0.0, 0.0]);
        c.client_node = keel_proto::split_id(77);
        // Another live node's id, or none at all.
        d.apply(1, Some(78), &c, 3, now);
        c.client_node = [0; 2];
        d.apply(1, Some(78), &c, 3, now);
        // A publisher the service no longer lists.
        c.client_node = keel_proto::split_id(78);
        d.apply(1, None, &c, 3, now);
        // A guessed u64 handle pushes `action` into `handle`'s upper half and so on: the
        // padding gets the kind.
        let mut shifted = c;
        shifted._reserved = drag_kind::FORCE;
        d.apply(1, Some(78), &shifted, 3, now);
        assert!(d.is_empty());
        assert_eq!(d.rejected, 4);
        assert_eq!(d.rejected_for(Refusal::NotSendersNode), 2);
        assert_eq!(d.rejected_for(Refusal::UnknownSender), 1);
        assert_eq!(d.rejected_for(Refusal::Layout), 1);
        let by = d.rejected_by_code();
        assert_eq!(by[keel_proto::refusal::NOT_SENDERS_NODE as usize], 2);
        assert_eq!(by.iter().sum::<u64>(), d.rejected);
        // Its own node: taken, and tied to it.
        d.apply(1, Some(78), &c, 3, now);
        assert_eq!(d.len(), 1);
        assert_eq!(d.iter().next().unwrap().node, 78);
        // An end needs no identity: it only ends the sender's own drags.
        let mut end = c;
        end.action = action::END;
        d.apply(1, None, &end, 3, now);
        assert!(d.is_empty());
    }

    #[test]
    fn a_sender_seen_once_keeps_its_node_after_it_left_the_list() {
        let mut s = Senders::new();
        assert_eq!(s.node(5, None), None, "never seen");
        assert_eq!(s.node(5, Some(50)), Some(50));
        assert_eq!(s.node(5, None), Some(50), "seen, then gone from the list");
        assert_eq!(s.node(6, None), None);
        // The oldest entries make room.
        for p in 100..100 + SENDERS_KEPT as u128 {
            s.node(p, Some(p));
        }
        assert_eq!(s.node(5, None), None);
    }

    #[test]
    fn every_reason_has_its_own_code_and_words() {
        let mut codes: Vec<u32> = Refusal::ALL.iter().map(|r| r.code()).collect();
        codes.sort();
        codes.dedup();
        assert_eq!(codes.len(), Refusal::ALL.len());
        assert!(codes
            .iter()
            .all(|c| (1..=keel_proto::refusal::LAST).contains(c)));
        assert_eq!(codes.len() as u32, keel_proto::refusal::LAST);
        assert!((codes.len()) < DRAG_REFUSAL_SLOTS);
        for r in Refusal::ALL {
            assert_ne!(r.describe(), "unknown reason", "{r:?}");
        }
    }
}
