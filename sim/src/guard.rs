//! Runtime guards: judge each step, and say what to do when it went wrong.
//!
//! A step is bad when it produced a non-finite value, a speed above `max_speed`, an energy
//! that rose above the energy budget by more than `max_energy_gain` times the run's energy
//! scale (a blow-up seen before it reaches NaN), or a solve that did not converge. The budget
//! is the initial energy plus the work the run-time drags put in: conservative motion keeps
//! the total at the budget and damping and backward Euler take energy out, while a blow-up
//! adds about as much energy as it has kinetic energy. A drag's work is counted as its
//! potential's change when it is set; since it acts through discrete steps, a change (a
//! release) can leave the state above the budget by more than the allowance, and then the
//! state's energy becomes the budget ([`super::Simulation::set_drags`]), so that no step is
//! refused for energy it did not add. Drags on pinned particles are left out altogether. And a
//! step that did not raise the energy it started from is never a blow-up, whatever the
//! budget: the allowance counts the work the linear potentials can have done since the
//! start, which shrinks as a particle moves back, so a state accepted near the limit could
//! otherwise be refused every step after.
//!
//! The scale must not grow with the motion it judges (else a blow-up widens its own
//! allowance and is never seen: explicit Euler at h > 2/k once reached |v| = 4e153 with no
//! blow-up counted). It is fixed at the start of the run (its kinetic energy plus the
//! magnitude of every potential term, [`super::effects::Effect::potential_magnitude`]) and
//! grows only by |budget| and by the work the scene's linear potentials (gravity, constant
//! forces) can have done since ([`super::effects::Effect::work_scale`]): a particle falling
//! under explicit Euler, whose energy error is its kinetic energy over n, passes; a spring
//! or a damper blowing up, whose energy grows geometrically, is caught within a few steps. A
//! floor from the rounding of positions (k (eps |x|)^2) keeps an exact equilibrium far from
//! the origin from counting its rounding as a blow-up.
//!
//! A second check judges each step of a non-minimising integrator (explicit, or the seed's
//! linearised implicit-euler) alone: it may not raise the energy it started with by
//! more than max_energy_gain times that energy (plus its kinetic energy, the start's scale
//! and the work of the linear potentials over the step), since a run's budget can stand far
//! above its current energy once drags have worked on it.
//!
//! [`super::Simulation::step`] then retries: a refused `implicit-euler`, `ros34pw2` or
//! `rodas4` step first with the globalised Newton (`implicit-newton`) at the same h, then
//! (PCG) with the direct solver (skipped above `DIRECT_RETRY_SKIP_ABOVE` particles after a
//! Newton that solved every linear system: its factors would cost seconds for the same
//! iterations), then with substeps (`retry_substeps`, growing fourfold up to `max_substeps`). A step that
//! fails all of them is refused, the last good state kept, and the simulation stalls with a
//! [`Stall`] saying why until the scene changes. Every action is counted in the report.

use serde::{Deserialize, Serialize};

use super::State;

/// `[guard]`: how each step is judged, and what is done with a bad one.
#[derive(Clone, Debug, Deserialize, Serialize, PartialEq)]
#[serde(deny_unknown_fields, default)]
pub struct GuardSpec {
    /// Off: steps are taken as the integrator gives them (non-finite ones are still refused;
    /// default true).
    pub enabled: bool,
    /// A speed (m/s) above which a step counts as a blow-up (> 0). Off (f64::MAX) unless a
    /// scene sets it: what speed is absurd depends on the scene (the particle-on-line's drag
    /// legitimately reaches 1e6 m/s after two simulated minutes).
    pub max_speed: f64,
    /// Allowed energy rise above the budget, as a multiple of the run's energy scale
    /// (default 1, > 0).
    pub max_energy_gain: f64,
    /// Retry steps whose solve did not converge, not only blow-ups (default true).
    pub retry_unconverged: bool,
    /// Substeps of the first substep retry (default 4, >= 1; 1 acts as 2, one substep being
    /// the full step already tried); each further retry takes four times as many.
    pub retry_substeps: u32,
    /// The most substeps a retry takes (default 64, >= 1): the substep retries take
    /// retry_substeps x 4^k substeps up to it, so the smallest retried h is dt over the
    /// largest such count (dt / 64 with the defaults).
    pub max_substeps: u32,
    /// Refuse to run an explicit integrator with h above its estimated stable step, instead
    /// of warning (default false).
    pub refuse_unstable_explicit: bool,
}

impl Default for GuardSpec {
    fn default() -> Self {
        GuardSpec {
            enabled: true,
            max_speed: f64::MAX,
            max_energy_gain: 1.0,
            retry_unconverged: true,
            retry_substeps: 4,
            max_substeps: 64,
            refuse_unstable_explicit: false,
        }
    }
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
    /// The energy scale at the start: kinetic energy plus the magnitude of every potential
    /// term, plus the rounding floor of the energy at the start's positions.
    pub start_scale: f64,
}

impl EnergyWatch {
    pub fn start(energy: f64, start_scale: f64) -> Self {
        EnergyWatch {
            budget: energy,
            start_scale,
        }
    }

    /// The scale energy errors are judged against, given the work the linear potentials can
    /// have done since the start.
    pub fn scale(&self, work: f64) -> f64 {
        self.start_scale + self.budget.abs() + work
    }
}

pub fn max_speed(s: &State) -> f64 {
    s.v.iter().map(|v| v.norm()).fold(0.0, f64::max)
}

/// What one step started from, for the per-step energy check: its energy, its kinetic energy
/// and the work the linear potentials did over the step.
#[derive(Clone, Copy, Debug, Default)]
pub struct StepStart {
    /// Whether the step is judged alone at all: not for the minimising integrators
    /// (implicit-newton, bdf2), whose every iterate lowers the incremental potential, and
    /// whose energy may legitimately rise within a step on a non-convex potential.
    pub judged: bool,
    pub energy: f64,
    pub kinetic: f64,
    pub work: f64,
}

#[allow(clippy::too_many_arguments)]
pub fn judge(
    g: &GuardSpec,
    s: &State,
    energy: f64,
    watch: &EnergyWatch,
    work: f64,
    start: &StepStart,
    converged: bool,
    at_rounding_floor: bool,
) -> Verdict {
    if !s.is_finite() || !energy.is_finite() {
        return Verdict::NonFinite;
    }
    if !g.enabled {
        return Verdict::Good;
    }
    // A step that did not raise the energy is no blow-up, whatever the budget: a state the
    // guards accepted above its budget (bug 7 of docs/stability.md) can still be stepped.
    if energy - watch.budget > g.max_energy_gain * watch.scale(work) && energy > start.energy {
        return Verdict::BlowUp;
    }
    // Within one step (the drags held fixed), the energy may rise by what the step's linear
    // potentials converted, and not by more than the energy there was: a step that more than
    // doubles the energy it started with is a blow-up even when earlier drags raised the
    // budget far above it.
    let step_scale = start.energy.abs() + start.kinetic + start.work + watch.start_scale;
    if start.judged && energy - start.energy > g.max_energy_gain * step_scale {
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

/// Why a simulation cannot advance: the step that every fallback failed, and the check that
/// refused its last attempt with the largest offending value.
#[derive(Clone, Debug, PartialEq)]
pub struct Stall {
    /// The number of the step that could not be taken (the steps taken so far, plus one).
    pub step: u64,
    /// Simulated time at the start of that step (s).
    pub time: f64,
    /// The failing check: "non-finite state", "non-finite energy" (a finite state whose
    /// energy overflows), "non-finite system" (a step whose linear system f64 cannot hold,
    /// its norms overflowing), "energy rise", "speed", "unconverged" or "time" (h below the
    /// resolution of t).
    pub check: &'static str,
    /// The largest offending value: the number of non-finite components, the largest force
    /// (N) for a non-finite energy or system, the energy rise above the budget (J), the
    /// largest speed (m/s), or the Newton/linear residual.
    pub value: f64,
    /// The particle with the largest offending value, where the check has one (for a
    /// non-finite state, the first particle with a non-finite component).
    pub particle: Option<usize>,
}

impl std::fmt::Display for Stall {
    fn fmt(&self, f: &mut std::fmt::Formatter<'_>) -> std::fmt::Result {
        write!(
            f,
            "step {} (t = {} s) cannot be taken after every fallback: {} check failed, \
             largest offending value {:e}",
            self.step, self.time, self.check, self.value
        )?;
        if let Some(i) = self.particle {
            write!(f, " (particle {i})")?;
        }
        match self.check {
            "non-finite state" => write!(
                f,
                ": the value is how many position and velocity components are not finite, \
                 the particle the first of them"
            )?,
            "non-finite system" | "non-finite energy" => write!(
                f,
                ": the step's numbers leave f64's range (a force, mass, stiffness or step \
                 far too large or small; the value is the largest force component, N)"
            )?,
            "time" => write!(
                f,
                ": the step h (the value, s) is below the resolution of t, so the time cannot \
                 advance (a larger h, or a scene that starts its clock nearer 0)"
            )?,
            "unconverged" => write!(
                f,
                ": no solve or retry got nearer the step's solution than where it started \
                 (the value is the last relative residual)"
            )?,
            _ => {}
        }
        Ok(())
    }
}
