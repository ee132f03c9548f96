//! References: the exact state at a time (closed form), or the scene stepped at a much smaller
//! h (and checked against half as many steps), plus the error measures against them.

use super::problems::{exact_state, Problem, Reference};
use crate::sim::{IntegratorKind, Scene, Simulation, State};

/// A reference end state, with Keel's energy of it.
pub struct RefState {
    pub state: State,
    pub energy: f64,
    /// Relative difference between the computed reference and the same run at half the steps
    /// (None for closed forms): an upper estimate of the reference's own error.
    pub self_check: Option<f64>,
    /// Scale of the energy error: max(|E(0)|, |E_ref|, kinetic energy of the reference).
    pub energy_scale: f64,
}

/// Keel's energy (kinetic plus the effects' potentials) of a state on this scene.
pub fn energy_of(scene: &Scene, s: &State) -> Result<f64, String> {
    let mut sim = Simulation::new(scene.clone()).map_err(|e| e.to_string())?;
    sim.set_motion(s)?;
    Ok(sim.energy())
}

/// Runs the scene with `method` at `steps` steps over `t`, with no guard or timing.
pub fn fine_run(
    scene: &Scene,
    method: IntegratorKind,
    steps: u64,
    t: f64,
) -> Result<State, String> {
    let scene = scene
        .with_overrides(&[
            format!("integrator.method={}", method.name()),
            format!("integrator.dt={:?}", t / steps as f64),
        ])
        .map_err(|e| e.to_string())?;
    let mut sim = Simulation::new(scene).map_err(|e| e.to_string())?;
    for _ in 0..steps {
        let r = sim.step();
        if r.rejected || r.retries > 0 {
            return Err(format!(
                "the reference run ({} at h = {:e}) was refused or retried a step",
                method.name(),
                t / steps as f64
            ));
        }
    }
    Ok(sim.state().clone())
}

/// The reference at time t (closed forms: any t; computed: the problem's end time).
pub fn reference(p: &Problem, t: f64) -> Result<RefState, String> {
    let initial = p.scene.initial_state();
    let (state, self_check) = match p.reference {
        Reference::Exact(f) => (exact_state(f, t, &initial), None),
        Reference::Computed { method, steps } => {
            let fine = fine_run(&p.scene, method, steps, t)?;
            let half = fine_run(&p.scene, method, steps / 2, t)?;
            let check = relative_error(&half, &fine, &initial);
            (fine, Some(check))
        }
    };
    let energy = energy_of(&p.scene, &state)?;
    let e0 = energy_of(&p.scene, &initial)?;
    let energy_scale = e0
        .abs()
        .max(energy.abs())
        .max(state.kinetic_energy())
        .max(f64::MIN_POSITIVE);
    Ok(RefState {
        state,
        energy,
        self_check,
        energy_scale,
    })
}

/// ||y - y_ref|| / max(||y0||, ||y_ref||), y stacking every position (m) and velocity (m/s):
/// relative to the size of the motion, so a solution that decays to 0 is not divided by 0.
pub fn relative_error(s: &State, r: &State, y0: &State) -> f64 {
    let diff: f64 =
        s.x.iter()
            .zip(&r.x)
            .chain(s.v.iter().zip(&r.v))
            .map(|(a, b)| (a - b).norm_squared())
            .sum();
    let size = |st: &State| -> f64 {
        st.x.iter()
            .chain(&st.v)
            .map(|a| a.norm_squared())
            .sum::<f64>()
    };
    let scale = size(y0).max(size(r)).sqrt().max(f64::MIN_POSITIVE);
    let e = diff.sqrt() / scale;
    // A non-finite state is infinitely wrong (NaN would compare false everywhere).
    if e.is_finite() {
        e
    } else {
        f64::INFINITY
    }
}
