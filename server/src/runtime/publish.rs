//! Writing the state, the scene and the stats into shared memory, and waking the subscribers.
//!
//! The state is written straight into the loaned sample (one pass over the particles, no
//! intermediate buffer), never with a non-finite value, and not at all while nobody
//! subscribes: it is then marked stale and written as soon as someone does.

use std::time::{SystemTime, UNIX_EPOCH};

use iceoryx2::port::update_connections::UpdateConnections;
use iceoryx2::prelude::*;
use keel_proto::services::update;
use keel_proto::{Particle, StateHeader, Stats};

use super::budget::Accuracy;
use super::ports::Ports;
use super::topology::Topology;
use keel_sim::Simulation;

/// What the header of the next state sample says besides the simulation's own counters.
#[derive(Clone, Copy, Debug)]
pub struct Counters {
    pub tick: u64,
    pub generation: u64,
    pub paused: bool,
    /// What the step that made the state achieved.
    pub accuracy: Accuracy,
}

pub struct Publisher {
    /// The simulation changed since the state was last published.
    pub state_stale: bool,
    /// States not published because they were not finite (should stay 0: the core refuses
    /// such steps).
    pub refused_states: u64,
}

impl Publisher {
    pub fn new() -> Self {
        Publisher {
            state_stale: true,
            refused_states: 0,
        }
    }

    /// Lets new subscribers connect (and get the history) even while nothing is published.
    pub fn update_connections(&self, ports: &Ports) {
        let _ = ports.state.update_connections();
        let _ = ports.scene.update_connections();
        let _ = ports.stats.update_connections();
    }

    /// Publishes the state if it is stale, whether or not anybody subscribes yet: the service
    /// keeps the last sample as history, and a subscriber that joins late must get the
    /// current state first, not the one from when the previous subscriber left. Returns true
    /// if sent.
    pub fn state(&mut self, ports: &Ports, sim: &Simulation, c: Counters) -> bool {
        if !self.state_stale {
            return false;
        }
        let s = sim.state();
        let n = s.len();
        let Ok(mut sample) = ports.state.loan_slice_uninit(n) else {
            return false;
        };
        *sample.user_header_mut() = StateHeader {
            tick: c.tick,
            steps: sim.steps(),
            sim_time: sim.time(),
            generation: c.generation,
            particle_count: n as u64,
            sent_unix_ns: unix_ns(),
            paused: c.paused as u32,
            substeps: c.accuracy.substeps,
            error_estimate: c.accuracy.error_estimate,
            budget_limited: c.accuracy.budget_limited as u32,
            _reserved: 0,
        };
        // The core already refuses non-finite steps; this is the last line before the wire,
        // checked in the same pass as the copy: c * 0 is 0 for a finite c and NaN otherwise,
        // so the sum is NaN exactly when some value is not finite (no branch in the loop).
        let mut bad = 0.0;
        for (dst, (x, v)) in sample.payload_mut().iter_mut().zip(s.x.iter().zip(&s.v)) {
            bad += (x.x * 0.0 + x.y * 0.0 + x.z * 0.0) + (v.x * 0.0 + v.y * 0.0 + v.z * 0.0);
            dst.write(Particle {
                position: [x.x, x.y, x.z],
                velocity: [v.x, v.y, v.z],
            });
        }
        // SAFETY: the loop wrote every element: the slice has n = x.len() = v.len() elements.
        let sample = unsafe { sample.assume_init() };
        if bad != 0.0 {
            // Dropping the loan returns it unsent (bad is NaN here, and NaN != 0).
            self.refused_states += 1;
            return false;
        }
        if sample.send().is_err() {
            return false;
        }
        self.state_stale = false;
        let _ = ports
            .updates
            .notify_with_custom_event_id(EventId::new(update::STATE));
        true
    }

    /// Publishes the topology (at start and after each load), whoever listens: it is kept as
    /// history for late joiners.
    pub fn scene(&self, ports: &Ports, t: &Topology) {
        let Ok(mut sample) = ports.scene.loan_slice_uninit(t.items.len()) else {
            eprintln!("keel-server: cannot loan a scene sample");
            return;
        };
        *sample.user_header_mut() = t.header;
        let sample = sample.write_from_slice(&t.items);
        if sample.send().is_ok() {
            let _ = ports
                .updates
                .notify_with_custom_event_id(EventId::new(update::SCENE));
        }
    }

    pub fn stats(&self, ports: &Ports, stats: &Stats) {
        if ports.stats.send_copy(*stats).is_ok() {
            let _ = ports
                .updates
                .notify_with_custom_event_id(EventId::new(update::STATS));
        }
    }

    /// Tells the clients the server is going away (they would notice anyway, later).
    pub fn bye(&self, ports: &Ports) {
        let _ = ports
            .updates
            .notify_with_custom_event_id(EventId::new(update::BYE));
    }
}

impl Default for Publisher {
    fn default() -> Self {
        Self::new()
    }
}

pub fn unix_ns() -> u64 {
    SystemTime::now()
        .duration_since(UNIX_EPOCH)
        .map_or(0, |d| d.as_nanos() as u64)
}
