//! References: the exact state at a time (closed form), or the scene stepped at a much smaller
//! h (and checked against half as many steps), plus the error measures against them.

use super::problems::{exact_state, ExactFn, Problem, Reference};
use keel_sim::{IntegratorKind, Scene, Simulation, State};

/// A reference end state, with Keel's energy of it.
pub struct RefState {
    pub state: State,
    pub energy: f64,
    /// Relative difference between the computed reference and the same run at half the steps
    /// (None for closed forms): an upper estimate of the reference's own error.
    pub self_check: Option<f64>,
    /// Scale of the energy error: max(|E(0)|, |E_ref|, kinetic energy of the reference).
    pub energy_scale: f64,
    /// The size of the reference motion over [0, t].
    pub bound: Bound,
}

/// The size of a motion: the largest |y_i| of every coordinate (positions, then velocities)
/// and the largest ||y||, over a time interval.
#[derive(Clone, Debug)]
pub struct Bound {
    pub coordinate: Vec<f64>,
    pub scale: f64,
}

impl Bound {
    fn new(n: usize) -> Bound {
        Bound {
            coordinate: vec![0.0; 6 * n],
            scale: 0.0,
        }
    }

    fn include(&mut self, s: &State) {
        let mut norm2 = 0.0;
        for (slot, c) in self.coordinate.iter_mut().zip(coordinates(s)) {
            *slot = slot.max(c.abs());
            norm2 += c * c;
        }
        self.scale = self.scale.max(norm2.sqrt());
    }

    /// A state has grown out of the motion: some coordinate is past twice its largest
    /// reference magnitude (plus 1% of the motion's size, for coordinates that stay near 0).
    /// A stable but inaccurate run (wrong phase, too much damping) stays inside; growth does not.
    pub fn exceeded_by(&self, s: &State) -> bool {
        !s.is_finite()
            || coordinates(s)
                .zip(&self.coordinate)
                .any(|(c, b)| c.abs() > 2.0 * b + 0.01 * self.scale)
    }
}

fn coordinates(s: &State) -> impl Iterator<Item = f64> + '_ {
    s.x.iter().chain(&s.v).flat_map(|p| p.iter().copied())
}

/// The running size of a reference motion at checkpoints, for the stability probe.
pub struct Profile {
    times: Vec<f64>,
    bounds: Vec<Bound>,
}

impl Profile {
    /// The size of the motion over [0, t] (at least: the first checkpoint at or after t).
    pub fn at(&self, t: f64) -> Option<&Bound> {
        self.times
            .iter()
            .position(|&c| c >= t)
            .map(|k| &self.bounds[k])
    }

    pub fn horizon(&self) -> f64 {
        self.times.last().copied().unwrap_or(0.0)
    }
}

const CHECKPOINTS: usize = 200;

/// The profile of a closed form over [0, horizon], sampled finely.
pub fn exact_profile(f: ExactFn, horizon: f64, template: &State) -> Profile {
    let samples = 50 * CHECKPOINTS;
    let mut b = Bound::new(template.len());
    let mut p = Profile {
        times: Vec::new(),
        bounds: Vec::new(),
    };
    for k in 0..=samples {
        let t = horizon * k as f64 / samples as f64;
        b.include(&exact_state(f, t, template));
        if k > 0 && k % 50 == 0 {
            p.times.push(t);
            p.bounds.push(b.clone());
        }
    }
    p
}

/// The profile of a scene run with `method` at step h over [0, horizon].
pub fn run_profile(
    scene: &Scene,
    method: IntegratorKind,
    h: f64,
    horizon: f64,
) -> Result<Profile, String> {
    let steps = (horizon / h).ceil().max(1.0) as u64;
    let every = (steps / CHECKPOINTS as u64).max(1);
    let mut p = Profile {
        times: Vec::new(),
        bounds: Vec::new(),
    };
    fine_run_with(scene, method, steps, steps as f64 * h, |k, _, b| {
        if k % every == 0 || k == steps {
            p.times.push(k as f64 * h);
            p.bounds.push(b.clone());
        }
    })?;
    Ok(p)
}

/// Keel's energy (kinetic plus the effects' potentials) of a state on this scene.
pub fn energy_of(scene: &Scene, s: &State) -> Result<f64, String> {
    let mut sim = Simulation::new(scene.clone()).map_err(|e| e.to_string())?;
    sim.set_motion(s)?;
    Ok(sim.energy())
}

/// Runs the scene with `method` at `steps` steps over `t`, with no timing; returns the end
/// state and the size of the motion.
pub fn fine_run(
    scene: &Scene,
    method: IntegratorKind,
    steps: u64,
    t: f64,
) -> Result<(State, Bound), String> {
    fine_run_with(scene, method, steps, t, |_, _, _| {})
}

fn fine_run_with(
    scene: &Scene,
    method: IntegratorKind,
    steps: u64,
    t: f64,
    mut each: impl FnMut(u64, &State, &Bound),
) -> Result<(State, Bound), String> {
    let scene = scene
        .with_overrides(&[
            format!("integrator.method={}", method.name()),
            format!("integrator.dt={:?}", t / steps as f64),
        ])
        .map_err(|e| e.to_string())?;
    let mut sim = Simulation::new(scene).map_err(|e| e.to_string())?;
    sim.set_timing(false);
    let mut bound = Bound::new(sim.state().len());
    bound.include(sim.state());
    for k in 1..=steps {
        let r = sim.step();
        if r.rejected || r.retries > 0 {
            return Err(format!(
                "the reference run ({} at h = {:e}) was refused or retried a step",
                method.name(),
                t / steps as f64
            ));
        }
        bound.include(sim.state());
        each(k, sim.state(), &bound);
    }
    Ok((sim.state().clone(), bound))
}

/// The reference at time t (closed forms: any t; computed: the problem's end time).
pub fn reference(p: &Problem, t: f64) -> Result<RefState, String> {
    let initial = p.scene.initial_state();
    let (state, self_check, bound) = match p.reference {
        Reference::Exact(f) => {
            let profile = exact_profile(f, t, &initial);
            let bound = profile.at(t).cloned().ok_or("an empty profile")?;
            (exact_state(f, t, &initial), None, bound)
        }
        Reference::Computed { method, steps } => {
            let (fine, bound) = fine_run(&p.scene, method, steps, t)?;
            let (half, _) = fine_run(&p.scene, method, steps / 2, t)?;
            let check = relative_error(&half, &fine, bound.scale);
            (fine, Some(check), bound)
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
        bound,
    })
}

/// ||y - y_ref|| / S, y stacking every position (m) and velocity (m/s), S the largest ||y||
/// of the reference motion: relative to the size of the motion, so that a solution decaying
/// to 0 is not divided by 0.
pub fn relative_error(s: &State, r: &State, scale: f64) -> f64 {
    let diff: f64 =
        s.x.iter()
            .zip(&r.x)
            .chain(s.v.iter().zip(&r.v))
            .map(|(a, b)| (a - b).norm_squared())
            .sum();
    let e = diff.sqrt() / scale.max(f64::MIN_POSITIVE);
    // A non-finite state is infinitely wrong (NaN would compare false everywhere).
    if e.is_finite() {
        e
    } else {
        f64::INFINITY
    }
}
