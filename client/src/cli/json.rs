//! The JSON lines the CLI prints; state lines use the field names of `keel-server simulate`.

use keel_client::{StateSample, Status};
use keel_proto::Stats;
use serde_json::{json, Value};

pub fn state(s: &StateSample) -> Value {
    let h = &s.header;
    json!({
        "tick": h.tick,
        "step": h.steps,
        "t": h.sim_time,
        "generation": h.generation,
        "paused": h.paused != 0,
        "substeps": h.substeps,
        "error_estimate": h.error_estimate,
        "budget_limited": h.budget_limited != 0,
        "positions": s.particles.iter().map(|p| p.position).collect::<Vec<_>>(),
        "velocities": s.particles.iter().map(|p| p.velocity).collect::<Vec<_>>(),
    })
}

pub fn stats(s: &Stats) -> Value {
    json!({
        "tick": s.tick,
        "step": s.steps,
        "t": s.sim_time,
        "generation": s.generation,
        "particle_count": s.particle_count,
        "paused": s.paused != 0,
        "step_ms": s.step_seconds * 1e3,
        "assemble_ms": s.assemble_seconds * 1e3,
        "solve_ms": s.solve_seconds * 1e3,
        "tick_ms": s.tick_seconds * 1e3,
        "iterations": s.iterations,
        "newton_iterations": s.newton_iterations,
        "residual": s.residual,
        "converged": s.converged != 0,
        "energy": s.energy,
        "overruns": s.overruns,
        "missed_ticks": s.missed_ticks,
        "max_tick_gap_ms": s.max_tick_gap_seconds * 1e3,
        "real_time_factor": s.real_time_factor,
        "rate_hz": s.rate_hz,
        "active_drags": s.active_drags,
        "rejected_drags": s.rejected_drags,
        "rejected_controls": s.rejected_controls,
        "expired_drags": s.expired_drags,
        "rejected_steps": s.rejected_steps,
        "stalled": s.stalled != 0,
        "stalls": s.stalls,
        "rejected_drags_by": rejected_drags_by(s),
        "error_estimate": s.error_estimate,
        "max_error_estimate": s.max_error_estimate,
        "substeps": s.substeps,
        "budget_limited": s.budget_limited != 0,
        "budget_limited_ticks": s.budget_limited_ticks,
        "substep_limit": s.substep_limit,
        "error_rejections": s.error_rejections,
        "step_budget": s.step_budget,
        "substep_ms": s.substep_seconds * 1e3,
    })
}

/// The refusals by reason, each reason that has any by its name (`keel_proto::refusal`).
fn rejected_drags_by(s: &Stats) -> Value {
    let mut m = serde_json::Map::new();
    for (code, n) in s.rejected_drags_by.iter().enumerate() {
        if *n > 0 {
            let name = keel_proto::refusal::name(code as u32)
                .map_or_else(|| format!("code_{code}"), str::to_string);
            m.insert(name, json!(n));
        }
    }
    Value::Object(m)
}

pub fn status(s: &Status) -> Value {
    json!({
        "ok": true,
        "message": s.message,
        "tick": s.tick,
        "step": s.steps,
        "generation": s.generation,
        "particle_count": s.particle_count,
        "rate_hz": s.rate_hz,
        "paused": s.paused,
    })
}
