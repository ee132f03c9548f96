//! Validation: what the types cannot say, checked on the typed spec. The third of the scene's
//! stages (spec, overrides, validate, build: see `mod.rs`).
//!
//! Why a stage of its own, before anything is built: a scene that passes builds (short of
//! memory), so every refusal can name its field (`particles.3.mass`, `effects.springs.2.k`)
//! and nothing half-built is left behind. The checks run in a fixed order, the first refusal
//! wins: sizes first, with checked arithmetic, so that no later product (ids, counts, buffer
//! sizes) can overflow; then the integrator, the guards, the solver, the particles, the
//! cloth (`cloth.rs`), the effects (each in its own file, in registry order), the
//! constraints.
//!
//! Limit cases: nx x ny over the cap but each under it is refused as `cloth`, listed plus
//! cloth particles as `particles`, springs as `effects.springs`; a scene with no particle is
//! refused; indices are checked against the scene's particle count, listed and generated.
//! What depends on more than the spec (the explicit step limit from the effects' rates, the
//! memory the machine has) is checked when the scene is built.

use super::spec::{ConstraintKind, SceneSpec};
use crate::effects::{Check, Refusal};
use crate::sizes::{self, MAX_PARTICLES, MAX_SPRINGS};
use crate::Vec3;

/// The sizes against the caps, with checked arithmetic.
fn validate_sizes(s: &SceneSpec) -> Result<(), Refusal> {
    let listed = s.particles.len();
    let mut cloth_n = 0;
    if let Some(c) = &s.cloth {
        for (f, v) in [("cloth.nx", c.nx), ("cloth.ny", c.ny)] {
            if v > MAX_PARTICLES {
                return Err((
                    f.into(),
                    format!("{v} exceeds the cap of {MAX_PARTICLES} particles"),
                ));
            }
        }
        cloth_n = match c.nx.checked_mul(c.ny) {
            Some(n) if n <= MAX_PARTICLES => n,
            _ => {
                return Err((
                    "cloth".into(),
                    format!(
                        "cloth.nx x cloth.ny = {} x {} exceeds the cap of {MAX_PARTICLES} \
                         particles",
                        c.nx, c.ny
                    ),
                ))
            }
        };
    }
    match listed.checked_add(cloth_n) {
        Some(n) if n <= MAX_PARTICLES => {}
        _ => {
            return Err((
                "particles".into(),
                format!(
                    "{listed} listed particles and {cloth_n} cloth particles exceed the cap \
                     of {MAX_PARTICLES} particles"
                ),
            ))
        }
    }
    let cloth_springs = match &s.cloth {
        Some(c) if c.nx >= 2 && c.ny >= 2 => sizes::cloth_spring_count(c.nx, c.ny),
        _ => Some(0),
    };
    let listed_springs = s.effects.springs.len();
    match cloth_springs.and_then(|c| c.checked_add(listed_springs)) {
        Some(n) if n <= MAX_SPRINGS => Ok(()),
        _ => Err((
            "effects.springs".into(),
            format!(
                "{listed_springs} listed springs and the cloth's {} exceed the cap of \
                 {MAX_SPRINGS} springs",
                cloth_springs.map_or("too many".to_string(), |c| c.to_string())
            ),
        )),
    }
}

/// Every check of the spec, in order; the first refusal names its field.
pub fn validate(s: &SceneSpec) -> Result<(), Refusal> {
    validate_sizes(s)?;
    let n = s.particle_count();
    let bad = |f: &str, m: &str| Err((f.to_string(), m.to_string()));
    if n == 0 {
        return bad(
            "particles",
            "the scene has no particles (list some, or a [cloth])",
        );
    }
    if s.integrator.dt <= 0.0 {
        return bad("integrator.dt", "the step h must be > 0");
    }
    if s.integrator.dt < crate::integrate::MIN_STEP {
        return bad(
            "integrator.dt",
            &format!(
                "the step h = {:e} s is below the smallest, {:e} s: an implicit step scales by h^2, \
                 which f64 cannot hold below about 1e-154 (the guards' substeps and the adaptive \
                 controller take h down by up to 1e-8 more)",
                s.integrator.dt,
                crate::integrate::MIN_STEP
            ),
        );
    }
    if s.integrator.substeps == 0 {
        return bad("integrator.substeps", "must be >= 1");
    }
    if s.integrator.newton_tolerance <= 0.0 {
        return bad("integrator.newton_tolerance", "must be > 0");
    }
    if s.integrator.newton_max_iterations == 0 {
        return bad("integrator.newton_max_iterations", "must be >= 1");
    }
    if s.integrator.atol <= 0.0 {
        return bad(
            "integrator.atol",
            "the absolute tolerance (m, m/s) must be > 0",
        );
    }
    if s.integrator.rtol < 0.0 {
        return bad("integrator.rtol", "the relative tolerance must be >= 0");
    }
    if !(0.0..=1.0).contains(&s.runtime.step_budget) {
        return bad(
            "runtime.step_budget",
            "the share of the tick period the stepping may use must be in (0, 1], or 0 for \
             no budget",
        );
    }
    if s.guard.max_speed <= 0.0 {
        return bad("guard.max_speed", "must be > 0");
    }
    if s.guard.max_energy_gain <= 0.0 {
        return bad("guard.max_energy_gain", "must be > 0");
    }
    if s.guard.retry_substeps == 0 {
        return bad("guard.retry_substeps", "must be >= 1");
    }
    if s.guard.max_substeps == 0 {
        return bad(
            "guard.max_substeps",
            "must be >= 1 (the most substeps a retry takes; below retry_substeps: no substep retry)",
        );
    }
    if s.solver.tolerance <= 0.0 {
        return bad("solver.tolerance", "must be > 0");
    }
    if s.solver.max_iterations == 0 {
        return bad("solver.max_iterations", "must be >= 1");
    }
    if !matches!(s.solver.threads, 1 | 2) {
        return bad("solver.threads", "must be 1 or 2");
    }
    for (i, p) in s.particles.iter().enumerate() {
        if p.mass <= 0.0 {
            return Err((format!("particles.{i}.mass"), "mass must be > 0".into()));
        }
    }
    if let Some(c) = &s.cloth {
        c.validate()?;
    }
    let cx = Check { particles: n };
    s.effects.validate(&cx)?;
    for (k, c) in s.constraints.iter().enumerate() {
        for (m, &i) in c.particles.iter().enumerate() {
            cx.index(|| format!("constraints.{k}.particles.{m}"), i)?;
        }
        let need = match c.kind {
            ConstraintKind::Line => Some(("direction", c.direction)),
            ConstraintKind::Plane => Some(("normal", c.normal)),
            ConstraintKind::Pin => None,
        };
        if let Some((f, v)) = need {
            match v {
                None => {
                    return Err((
                        format!("constraints.{k}.{f}"),
                        format!("a {:?} constraint needs a {f}", c.kind).to_lowercase(),
                    ))
                }
                Some(v) if crate::unit(Vec3::from(v)).is_none() => {
                    return Err((format!("constraints.{k}.{f}"), "must not be zero".into()))
                }
                _ => {}
            }
        }
    }
    Ok(())
}
