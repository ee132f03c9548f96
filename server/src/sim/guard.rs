//! Runtime guards: judge each step, and say what to do when it went wrong.
//!
//! A step is bad when it produced a non-finite value, a speed above `max_speed`, an energy
//! that rose above the energy budget by more than `max_energy_gain` times the run's energy
//! scale (a blow-up seen before it reaches NaN), or a solve that did not converge. The budget
//! is the initial energy plus the work the run-time drags put in: conservative motion keeps
//! the total at the budget and damping and backward Euler take energy out, while a blow-up
//! adds about as much energy as it has kinetic energy. The scale is the largest kinetic
//! energy seen (this step's included) plus |budget|, so a particle accelerating from rest
//! under explicit Euler (whose energy error is exactly its new kinetic energy over n) passes. [`super::Simulation::step`] then
//! retries with substeps, then (implicit, PCG) with the direct solver, and refuses the step,
//! keeping the last good state, when that fails too. Every action is counted in the report.

use serde::Deserialize;

use super::State;

#[derive(Clone, Debug, Deserialize, PartialEq)]
#[serde(deny_unknown_fields)]
pub struct GuardSpec {
    /// Off: steps are taken as the integrator gives them (non-finite ones are still refused).
    #[serde(default = "yes")]
    pub enabled: bool,
    /// A speed (m/s) above which a step counts as a blow-up. Off unless a scene sets it:
    /// what speed is absurd depends on the scene (the particle-on-line's drag legitimately
    /// reaches 1e6 m/s after two simulated minutes).
    #[serde(default = "default_max_speed")]
    pub max_speed: f64,
    /// Allowed energy rise above the budget, as a multiple of the run's energy scale.
    #[serde(default = "default_gain")]
    pub max_energy_gain: f64,
    /// Retry steps whose solve did not converge (not only blow-ups).
    #[serde(default = "yes")]
    pub retry_unconverged: bool,
    /// Substeps of the first retry.
    #[serde(default = "default_substeps")]
    pub retry_substeps: u32,
    /// Refuse to run an explicit integrator with h above its estimated stable step (instead
    /// of warning).
    #[serde(default)]
    pub refuse_unstable_explicit: bool,
}

impl Default for GuardSpec {
    fn default() -> Self {
        GuardSpec {
            enabled: true,
            max_speed: default_max_speed(),
            max_energy_gain: default_gain(),
            retry_unconverged: true,
            retry_substeps: default_substeps(),
            refuse_unstable_explicit: false,
        }
    }
}

fn default_max_speed() -> f64 {
    f64::MAX
}
fn default_gain() -> f64 {
    1.0
}
fn default_substeps() -> u32 {
    4
}
fn yes() -> bool {
    true
}

#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Verdict {
    Good,
    NonFinite,
    BlowUp,
    /// Faster than max_speed, with the energy within its budget: retried, then clamped.
    TooFast,
    Unconverged,
}

/// The energy bookkeeping of a run.
#[derive(Clone, Copy, Debug, Default)]
pub struct EnergyWatch {
    /// Initial energy plus the work put in by drags.
    pub budget: f64,
    /// Largest kinetic energy of the accepted steps.
    pub kinetic_max: f64,
}

impl EnergyWatch {
    pub fn start(energy: f64, kinetic: f64) -> Self {
        EnergyWatch {
            budget: energy,
            kinetic_max: kinetic,
        }
    }

    pub fn accept(&mut self, kinetic: f64) {
        self.kinetic_max = self.kinetic_max.max(kinetic);
    }
}

pub fn max_speed(s: &State) -> f64 {
    s.v.iter().map(|v| v.norm()).fold(0.0, f64::max)
}

pub fn judge(
    g: &GuardSpec,
    s: &State,
    energy: f64,
    watch: &EnergyWatch,
    converged: bool,
    at_rounding_floor: bool,
) -> Verdict {
    if !s.is_finite() || !energy.is_finite() {
        return Verdict::NonFinite;
    }
    if !g.enabled {
        return Verdict::Good;
    }
    let scale = watch.kinetic_max.max(s.kinetic_energy()) + watch.budget.abs();
    if scale > 0.0 && energy - watch.budget > g.max_energy_gain * scale {
        return Verdict::BlowUp;
    }
    if max_speed(s) > g.max_speed {
        return Verdict::TooFast;
    }
    if !converged && !at_rounding_floor && g.retry_unconverged {
        return Verdict::Unconverged;
    }
    Verdict::Good
}
