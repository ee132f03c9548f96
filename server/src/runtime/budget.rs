//! The accuracy-budgeted tick (`runtime.step_budget`, docs/scenes.md): each tick covers its
//! span with adaptive substeps at the scene's target (`integrator.rtol`/`atol`), but never
//! more of them than fit the budget, a share of the tick period.
//!
//! The core's [`Simulation::tick_budgeted`] takes the substeps (sharing the PI controller of
//! `keel_sim::adapt` with `simulate --adaptive`) within a count of attempts and reads no
//! clock; this file turns the wall-time budget into that count. It keeps a running estimate
//! of the wall seconds one attempt costs, measured on the previous ticks: it rises at once to
//! a tick's measured cost and falls slowly (an exponential average, weight
//! [`COST_DECAY`] on the old value), so one cheap tick does not invite an overrun. A tick
//! may take floor(budget / cost) attempts (at least 1, at most [`MAX_ATTEMPTS`]); the first
//! tick of a new scene (a load, or a `set` of the integrator or the span) starts from the
//! cost of a probe, a few attempts on a copy built from the scene ([`probe_cost`]); a reset
//! or a `set` that keeps the particles, the integrator and the span keeps the estimate and
//! the controller. A machine on which one step already
//! exceeds the period takes one step a tick, and the overrun is the machine's (the stats
//! show `substep_limit` 1 and the overruns). Without a budget the tick is today's: the
//! scene's substeps of `dt`.
//!
//! The accuracy shown per tick (header and stats): the tick's error estimate (a budgeted
//! tick's: the largest of its substeps'), its substeps and the budget-limited flag; the
//! stats add the largest estimate of the last 0.5 to 1 s (two half-second windows, as the
//! real-time factor's) and the count of budget-limited ticks. Nothing here allocates in the
//! steady-state tick (the probe of a new scene builds a copy of it, once).

use std::time::{Duration, Instant};

use keel_sim::adapt::Controller;
use keel_sim::{Simulation, StepReport};

/// The most attempts a budgeted tick takes, whatever the cost estimate says.
pub const MAX_ATTEMPTS: u32 = 10_000;
/// Weight of the old cost estimate when a tick measured less.
pub const COST_DECAY: f64 = 0.9;
/// The length of each of the two windows of `max_error_estimate`.
const WINDOW: Duration = Duration::from_millis(500);

/// What the last tick (or the step that made the current state) achieved.
#[derive(Clone, Copy, Debug, Default, PartialEq)]
pub struct Accuracy {
    pub error_estimate: f64,
    pub substeps: u32,
    pub budget_limited: bool,
    /// Attempts the budget allowed (0 without a budget).
    pub substep_limit: u32,
    pub error_rejections: u32,
}

pub struct Budget {
    /// The share of the period (0: no budget).
    share: f64,
    /// The generation the settings were read for.
    generation: u64,
    controller: Option<Controller>,
    /// Wall seconds per attempt (0: nothing measured yet).
    cost: f64,
    /// The last tick's (all zero for a tick that took no step).
    pub last: Accuracy,
    /// The step's that made the current state (kept while paused; zero after a reset, load or
    /// `set`): what the state header says.
    pub state: Accuracy,
    pub limited_ticks: u64,
    window_max: f64,
    previous_max: f64,
    window_start: Option<Instant>,
    /// What the controller and the cost were set up for ([`Budget::sync`]).
    kept: Option<Kept>,
    /// The probe's cost of the scene about to be swapped in, measured on the loader thread
    /// ([`Budget::offer`]); taken by the next [`Budget::sync`] of a new generation.
    offered: Option<f64>,
    /// Keep `cost` at the next new generation ([`Budget::restart_controller`]).
    keep_cost: bool,
}

/// What a budget's controller and measured cost depend on.
#[derive(Clone, Copy, Debug, PartialEq)]
struct Kept {
    particles: usize,
    integrator: keel_sim::IntegratorKind,
    estimate: keel_sim::Estimate,
    span: u64,
}

impl Budget {
    pub fn new() -> Self {
        Budget {
            share: 0.0,
            generation: 0,
            controller: None,
            cost: 0.0,
            last: Accuracy::default(),
            state: Accuracy::default(),
            limited_ticks: 0,
            window_max: 0.0,
            previous_max: 0.0,
            window_start: None,
            kept: None,
            offered: None,
            keep_cost: false,
        }
    }

    /// The share in force (0: none).
    pub fn share(&self) -> f64 {
        self.share
    }

    /// The cost estimate, s per attempt (0 without a budget or before the first tick).
    pub fn cost(&self) -> f64 {
        self.cost
    }

    /// The largest error estimate of the last 0.5 to 1 s.
    pub fn max_error_estimate(&self) -> f64 {
        self.window_max.max(self.previous_max)
    }

    /// Reads the scene's budget after a load, reset or `set` (a new `generation`). The
    /// controller and the measured cost are kept when what they depend on is the same (the
    /// particle count, the integrator, its estimate and the tick's span, a budget on), so a
    /// reset or a `set` of another value (a no-op one too) costs no tick: with nothing
    /// measured a tick takes one attempt, one step over the whole span, which on a stiff
    /// scene under rk4 stalled the run after every reset or `set`, and elsewhere made that
    /// tick's error 1e3 times the target (found from outside). Otherwise (another scene,
    /// integrator or span; after [`Budget::restart`]) a new controller, nothing measured.
    fn sync(&mut self, sim: &Simulation, generation: u64, forced: bool) {
        if generation == self.generation {
            return;
        }
        let offered = self.offered.take();
        let keep_cost = std::mem::take(&mut self.keep_cost);
        let fresh = self.generation == 0;
        self.generation = generation;
        self.share = sim.scene().spec.runtime.step_budget;
        let span = sim.dt() * f64::from(sim.substeps());
        let kind = Kept {
            particles: sim.state().len(),
            integrator: sim.integrator(),
            estimate: sim.estimate(),
            span: span.to_bits(),
        };
        let same =
            !fresh && self.share > 0.0 && self.controller.is_some() && self.kept == Some(kind);
        self.kept = Some(kind);
        if same {
            return;
        }
        self.controller = (self.share > 0.0).then(|| sim.controller(span));
        // A replay gives each tick its recorded count: nothing to measure.
        self.cost = if self.share > 0.0 && !forced {
            match offered {
                Some(cost) => cost,
                None if keep_cost => self.cost,
                None => probe_cost(sim.scene()),
            }
        } else {
            0.0
        };
    }

    /// The probe's cost of the scene the next new generation swaps in ([`probe_cost`], run on
    /// the loader thread with the build, so that the tick thread does not stop for it); None
    /// when the loader measured nothing (no budget), which leaves the probe to the tick
    /// thread should one be needed.
    pub fn offer(&mut self, cost: Option<f64>) {
        self.offered = cost;
    }

    /// Forgets the controller's history and the measured cost, as a new scene does: at a
    /// load (even of a scene of the same size and integrator), and where a recording starts
    /// (`record start`), so that its replay, which begins with a new controller, takes the
    /// same substeps.
    pub fn restart(&mut self) {
        self.generation = 0;
        self.keep_cost = false;
    }

    /// [`Budget::restart`] for a recording's start: a new controller, as its replay begins
    /// with, but the measured cost kept (the replay takes each tick's recorded attempts, so
    /// the cost is not part of it), so that `record start` runs no probe on the tick thread.
    pub fn restart_controller(&mut self) {
        self.generation = 0;
        self.keep_cost = self.cost > 0.0;
    }

    /// The state was replaced (reset, load, `set`): no step made it.
    pub fn clear(&mut self) {
        self.state = Accuracy::default();
    }

    /// One tick of the simulation: the scene's substeps without a budget, else a budgeted
    /// tick within the attempts that fit `share` x `period`, or within `forced` attempts
    /// when given (a replay gives the recorded count: the measured cost is the wall clock's,
    /// the one input of a tick a replay cannot re-measure). `generation` is the running
    /// scene's (a new one re-reads the settings).
    pub fn tick(
        &mut self,
        sim: &mut Simulation,
        generation: u64,
        period: Duration,
        now: Instant,
        forced: Option<u32>,
    ) -> StepReport {
        self.sync(sim, generation, forced.is_some());
        let steps_before = sim.steps();
        let was_stalled = sim.stall().is_some();
        let (report, limit) = match self.controller.as_mut() {
            None => (sim.tick(), 0),
            Some(controller) => {
                let limit = match forced {
                    Some(n) => n.max(1),
                    None => attempts_within(self.share * period.as_secs_f64(), self.cost),
                };
                let t0 = Instant::now();
                let report = sim.tick_budgeted(controller, limit);
                let spent = t0.elapsed().as_secs_f64();
                // Every attempt costs: the accepted ones, those rejected for accuracy and
                // those the guards would have refused (not on the wire, see Accuracy).
                // The tick that stalled took its attempt and the guards' retries: it counts.
                // A tick of a stall already under way tries nothing (and took no time): it
                // would wear the estimate down to nothing, and the tick after the stall
                // would be allowed 10000 attempts (found in review).
                let attempts = ((sim.steps() - steps_before) as u32
                    + report.error_rejections
                    + report.refusal_rejections)
                    .max(u32::from(report.rejected && !was_stalled));
                if attempts > 0 {
                    self.cost = next_cost(self.cost, spent / f64::from(attempts));
                }
                (report, limit)
            }
        };
        self.last = Accuracy {
            // Never NaN on the wire: an estimate that overflowed is the largest number.
            error_estimate: if report.error_estimate.is_nan() {
                f64::MAX
            } else {
                report.error_estimate.min(f64::MAX)
            },
            substeps: (sim.steps() - steps_before) as u32,
            budget_limited: report.budget_limited,
            substep_limit: limit,
            error_rejections: report.error_rejections,
        };
        self.state = self.last;
        if report.budget_limited {
            self.limited_ticks += 1;
        }
        self.window(now);
        report
    }

    /// A tick that took no step (paused): nothing achieved this tick.
    pub fn idle(&mut self, now: Instant) {
        self.last = Accuracy::default();
        self.window(now);
    }

    fn window(&mut self, now: Instant) {
        let start = *self.window_start.get_or_insert(now);
        self.window_max = self.window_max.max(self.last.error_estimate);
        if now.duration_since(start) >= WINDOW {
            self.previous_max = self.window_max;
            self.window_max = 0.0;
            self.window_start = Some(now);
        }
    }
}

impl Default for Budget {
    fn default() -> Self {
        Self::new()
    }
}

/// Attempts of the probe that measures a new scene's cost ([`probe_cost`]).
const PROBE_ATTEMPTS: u32 = 4;

/// Wall seconds one attempt of the scene costs, measured on a copy built from it: a tick
/// within PROBE_ATTEMPTS attempts, from the copy's start. With nothing measured, the first
/// tick of a scene took one attempt, one step over the whole span: on a stiff scene under rk4
/// that stalled the run at its first tick, where adaptive steps run fine (found from
/// outside). The copy allocates and takes its time once per new scene, integrator or span:
/// about a build of the scene and four of its attempts. A load or `set` runs it on the
/// loader thread with the build (`loader.rs`, [`Budget::offer`]); only the server's first
/// scene, before the first tick, runs it on the tick thread. 0 (one attempt, as before) when
/// it cannot be built.
pub fn probe_cost(scene: &keel_sim::Scene) -> f64 {
    let Ok(mut copy) = scene.build() else {
        return 0.0;
    };
    copy.set_timing(false);
    let span = copy.dt() * f64::from(copy.substeps());
    let mut controller = copy.controller(span);
    let t0 = Instant::now();
    let r = copy.tick_budgeted(&mut controller, PROBE_ATTEMPTS);
    let spent = t0.elapsed().as_secs_f64();
    let attempts = copy.steps() + u64::from(r.error_rejections + r.refusal_rejections);
    spent / attempts.max(1) as f64
}

/// The attempts that fit `budget` seconds at `cost` seconds each: at least 1 (also before
/// anything is measured), at most [`MAX_ATTEMPTS`].
pub fn attempts_within(budget: f64, cost: f64) -> u32 {
    if cost.is_nan() || cost <= 0.0 {
        return 1;
    }
    let n = (budget / cost).floor();
    if n >= f64::from(MAX_ATTEMPTS) {
        MAX_ATTEMPTS
    } else {
        (n as u32).max(1)
    }
}

/// The cost estimate after a tick that measured `measured` seconds per attempt: up at once,
/// down slowly.
pub fn next_cost(cost: f64, measured: f64) -> f64 {
    if !(measured.is_finite() && measured >= 0.0) {
        return cost;
    }
    if measured >= cost {
        measured
    } else {
        COST_DECAY * cost + (1.0 - COST_DECAY) * measured
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn the_attempts_fit_the_budget_and_there_is_always_one() {
        assert_eq!(attempts_within(0.01, 0.0), 1);
        assert_eq!(attempts_within(0.01, 0.001), 10);
        assert_eq!(attempts_within(0.01, 0.0034), 2);
        // One step dearer than the whole budget: still one (the machine's overrun).
        assert_eq!(attempts_within(0.01, 0.05), 1);
        assert_eq!(attempts_within(1.0, 1e-12), MAX_ATTEMPTS);
        assert_eq!(attempts_within(0.01, f64::NAN), 1);
    }

    #[test]
    fn the_cost_rises_at_once_and_falls_slowly() {
        assert_eq!(next_cost(0.0, 2e-3), 2e-3);
        assert_eq!(next_cost(1e-3, 2e-3), 2e-3);
        let down = next_cost(2e-3, 1e-3);
        assert!((down - 1.9e-3).abs() < 1e-12, "{down}");
        assert_eq!(next_cost(1e-3, f64::NAN), 1e-3);
    }
}
