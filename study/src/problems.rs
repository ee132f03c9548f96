//! The problems of the accuracy study: a Keel scene, an end time, and how its reference is
//! obtained (a closed form, or the same scene at a much smaller step).

use keel_sim::{IntegratorKind, Scene, State, Vec3};

const DECAY: &str = include_str!("../../scenes/decay-1d.toml");
const PARTICLE_ON_LINE: &str = include_str!("../../scenes/particle-on-line.toml");
const SPRING_CHAIN: &str = include_str!("../../scenes/spring-chain.toml");
pub const CLOTH: &str = include_str!("../../scenes/cloth.toml");

/// Oscillator parameters: one 1 kg particle on an anchor spring, held on the x axis.
pub const OSC_K: f64 = 100.0;
pub const OSC_C: f64 = 2.0;
/// The penalty stiffness of the particle-on-line problem: moderate, so that the off-line
/// oscillation (w = 10 rad/s) is resolved by the sweep and the reference means something.
pub const LINE_K: f64 = 100.0;

/// The closed form of a problem: the state at time t.
pub type ExactFn = fn(f64) -> (Vec<Vec3>, Vec<Vec3>);

#[derive(Clone)]
pub enum Reference {
    Exact(ExactFn),
    /// The same scene with `method` at `steps` steps over the end time (and at half as many,
    /// to check the reference itself).
    Computed {
        method: IntegratorKind,
        steps: u64,
    },
}

/// What sets an explicit method's step limit on this problem, for the report.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Rate {
    /// Decay x' = -k x, k in 1/s.
    Decay(f64),
    /// Oscillation at w rad/s (with decay rate c/m).
    Oscillation { omega: f64, decay: f64 },
}

#[derive(Clone)]
pub struct Problem {
    pub name: &'static str,
    pub description: &'static str,
    pub scene: Scene,
    pub end_time: f64,
    pub reference: Reference,
    pub rate: Rate,
    /// The h sweep, as numbers of steps over the end time: h = end_time / n.
    pub steps: Vec<u64>,
    /// Step count of the solver-tolerance sweep (h = end_time / n, about one frame).
    pub tolerance_steps: u64,
    /// Smooth problems with a closed form: where the orders are checked.
    pub smooth: bool,
    /// diffsol solves this problem too.
    pub peer: bool,
}

fn powers_of_two(lo: u32, hi: u32) -> Vec<u64> {
    (lo..=hi).map(|j| 1u64 << j).collect()
}

/// Runtime guards (where the core has them) would retry a bad step with substeps and so
/// measure another method: the study turns them off and counts any retry as unstable.
const QUIET_GUARDS: [&str; 3] = [
    "guard.retry_unconverged=false",
    "guard.max_energy_gain=1e300",
    "guard.max_speed=1e300",
];

pub fn scene(text: &str, origin: &str, sets: &[String]) -> Result<Scene, String> {
    let s = Scene::from_text(text, origin)
        .and_then(|s| s.with_overrides(sets))
        .map_err(|e| e.to_string())?;
    let quiet: Vec<String> = QUIET_GUARDS.iter().map(|q| q.to_string()).collect();
    // A core without guards refuses the `guard` table: then there is nothing to turn off.
    Ok(s.with_overrides(&quiet).unwrap_or(s))
}

/// True when the problem's scene has the guards turned off (`QUIET_GUARDS` applied; false:
/// the core has none).
pub fn guards_quieted(p: &Problem) -> bool {
    let g = &p.scene.spec.guard;
    !g.retry_unconverged && g.max_energy_gain == 1e300 && g.max_speed == 1e300
}

fn oscillator_text(damped: bool) -> String {
    let drag = if damped {
        format!("[effects.air_drag]\nc = {OSC_C:?}\n")
    } else {
        String::new()
    };
    format!(
        "name = \"oscillator\"\n\
         [integrator]\nmethod = \"implicit-euler\"\ndt = 0.01\n\
         [[particles]]\nposition = [1.0, 0.0, 0.0]\nmass = 1.0\n\
         [[effects.anchors]]\nparticle = 0\npoint = [0.0, 0.0, 0.0]\nk = {OSC_K:?}\n\
         {drag}\
         [[constraints]]\nkind = \"line\"\nparticles = [0]\ndirection = [1.0, 0.0, 0.0]\n"
    )
}

fn one(x: Vec3, v: Vec3) -> (Vec<Vec3>, Vec<Vec3>) {
    (vec![x], vec![v])
}

/// decay-1d: v' = -k v, x' = v from x = 0, v = 1 (k = c/m = 10).
fn decay_exact(t: f64) -> (Vec<Vec3>, Vec<Vec3>) {
    let k = 10.0;
    let e = (-k * t).exp();
    one(Vec3::new((1.0 - e) / k, 0.0, 0.0), Vec3::new(e, 0.0, 0.0))
}

fn oscillator_exact(t: f64) -> (Vec<Vec3>, Vec<Vec3>) {
    let w = OSC_K.sqrt();
    one(
        Vec3::new((w * t).cos(), 0.0, 0.0),
        Vec3::new(-w * (w * t).sin(), 0.0, 0.0),
    )
}

/// x'' = -w^2 x - 2 g x' from x = 1, v = 0, with g = c/2m < w.
fn damped_exact(t: f64) -> (Vec<Vec3>, Vec<Vec3>) {
    let w2 = OSC_K;
    let g = OSC_C / 2.0;
    let wd = (w2 - g * g).sqrt();
    let e = (-g * t).exp();
    let (s, c) = (wd * t).sin_cos();
    one(
        Vec3::new(e * (c + g / wd * s), 0.0, 0.0),
        Vec3::new(-e * w2 / wd * s, 0.0, 0.0),
    )
}

/// The seed's force [8000, 6000] on 1 kg, penalty k on y: x = f_x t^2 / 2,
/// y = f_y / k (1 - cos w t), w = sqrt(k).
fn line_exact(t: f64) -> (Vec<Vec3>, Vec<Vec3>) {
    let (fx, fy) = (8000.0, 6000.0);
    let w = LINE_K.sqrt();
    let a = fy / LINE_K;
    one(
        Vec3::new(0.5 * fx * t * t, a * (1.0 - (w * t).cos()), 0.0),
        Vec3::new(fx * t, a * w * (w * t).sin(), 0.0),
    )
}

/// The seed's own penalty, k = 1e9 N/m: stiff (w = 31623 rad/s), the explicit methods are
/// held to h < 2.8 / w by stability, not accuracy.
pub const STIFF_LINE_K: f64 = 1e9;

fn stiff_line_exact(t: f64) -> (Vec<Vec3>, Vec<Vec3>) {
    let (fx, fy) = (8000.0, 6000.0);
    let w = STIFF_LINE_K.sqrt();
    let a = fy / STIFF_LINE_K;
    one(
        Vec3::new(0.5 * fx * t * t, a * (1.0 - (w * t).cos()), 0.0),
        Vec3::new(fx * t, a * w * (w * t).sin(), 0.0),
    )
}

/// The state of a closed form, with the scene's masses.
pub fn exact_state(f: ExactFn, t: f64, template: &State) -> State {
    let (x, v) = f(t);
    State {
        x,
        v,
        mass: template.mass.clone(),
    }
}

/// The spring chain with its stiff spring at `k` (N/m): the soft chain's motion, with the
/// explicit methods held to h < 2.8 / sqrt(2 k) by the stiff spring alone.
fn stiff_chain(k: f64, quick: bool) -> Result<Problem, String> {
    let name: &'static str = if k >= 1e9 {
        "spring-chain-k1e9"
    } else {
        "spring-chain-k1e6"
    };
    Ok(Problem {
        name,
        description: if k >= 1e9 {
            "stiff: the spring chain with its stiff spring at k = 1e9 N/m"
        } else {
            "stiff: the spring chain with its stiff spring at k = 1e6 N/m"
        },
        scene: scene(
            SPRING_CHAIN,
            "scenes/spring-chain.toml",
            &[format!("effects.springs.2.k={k:?}")],
        )?,
        end_time: 0.5,
        // RK4 far inside its stability limit (h w <= 0.1); the stiff mode's amplitude (about
        // m g / k) is far below the error levels.
        reference: Reference::Computed {
            method: IntegratorKind::Rk4,
            steps: if quick { 1 << 15 } else { 1 << 18 },
        },
        rate: Rate::Oscillation {
            omega: (2.0 * k).sqrt(),
            decay: 0.0,
        },
        steps: if quick {
            powers_of_two(3, 12)
        } else {
            powers_of_two(0, 16)
        },
        tolerance_steps: 32,
        smooth: false,
        peer: false,
    })
}

/// All problems; `quick` shrinks the sweeps (and the cloth) to run in seconds.
pub fn problems(quick: bool) -> Result<Vec<Problem>, String> {
    let exact_steps = if quick {
        powers_of_two(2, 11)
    } else {
        powers_of_two(0, 15)
    };
    let (cloth_n, cloth_steps, cloth_ref) = if quick {
        (6, powers_of_two(3, 8), 1 << 13)
    } else {
        (12, powers_of_two(0, 12), 1 << 16)
    };
    let chain_steps = if quick {
        powers_of_two(3, 10)
    } else {
        powers_of_two(0, 15)
    };
    let chain_ref = if quick { 1 << 15 } else { 1 << 18 };
    Ok(vec![
        Problem {
            name: "decay-1d",
            description: "the seed's x' = -k x (a particle's velocity under air drag, k = c/m = 10 1/s)",
            scene: scene(DECAY, "scenes/decay-1d.toml", &[])?,
            // Short enough that e^{-kT} is not yet rounding-sized: the order shows at
            // moderate h.
            end_time: 0.5,
            reference: Reference::Exact(decay_exact),
            rate: Rate::Decay(10.0),
            steps: exact_steps.clone(),
            tolerance_steps: 64,
            smooth: true,
            peer: false,
        },
        Problem {
            name: "oscillator",
            description: "undamped: 1 kg on an anchor spring k = 100 N/m on a line (w = 10 rad/s)",
            scene: scene(&oscillator_text(false), "<oscillator>", &[])?,
            end_time: 1.0,
            reference: Reference::Exact(oscillator_exact),
            rate: Rate::Oscillation {
                omega: OSC_K.sqrt(),
                decay: 0.0,
            },
            steps: exact_steps.clone(),
            tolerance_steps: 64,
            smooth: true,
            peer: true,
        },
        Problem {
            name: "damped-oscillator",
            description: "the oscillator with air drag c = 2 N s/m (damping ratio 0.1)",
            scene: scene(&oscillator_text(true), "<damped oscillator>", &[])?,
            end_time: 1.0,
            reference: Reference::Exact(damped_exact),
            rate: Rate::Oscillation {
                omega: OSC_K.sqrt(),
                decay: OSC_C,
            },
            steps: exact_steps.clone(),
            tolerance_steps: 64,
            smooth: true,
            peer: true,
        },
        Problem {
            name: "particle-on-line",
            description: "the seed's particle-on-line, constant drag [8000, 6000] N, penalty k = 100 N/m",
            scene: scene(
                PARTICLE_ON_LINE,
                "scenes/particle-on-line.toml",
                &[format!("effects.penalty.k={LINE_K:?}")],
            )?,
            end_time: 1.0,
            reference: Reference::Exact(line_exact),
            rate: Rate::Oscillation {
                omega: LINE_K.sqrt(),
                decay: 0.0,
            },
            steps: exact_steps,
            tolerance_steps: 64,
            smooth: true,
            peer: false,
        },
        Problem {
            name: "spring-chain",
            description: "six particles, soft springs k = 10 N/m and one stiff k = 1e4 N/m, pinned, under gravity",
            scene: scene(SPRING_CHAIN, "scenes/spring-chain.toml", &[])?,
            end_time: 1.0,
            reference: Reference::Computed {
                method: IntegratorKind::Rk4,
                steps: chain_ref,
            },
            // The stiff spring: reduced mass 1/2, w = sqrt(2e4).
            rate: Rate::Oscillation {
                omega: (2.0e4f64).sqrt(),
                decay: 0.0,
            },
            steps: chain_steps,
            tolerance_steps: 64,
            smooth: false,
            peer: true,
        },
        Problem {
            name: "particle-on-line-k1e9",
            description: "stiff: the seed's particle-on-line as shipped, penalty k = 1e9 N/m, constant drag [8000, 6000] N",
            scene: scene(PARTICLE_ON_LINE, "scenes/particle-on-line.toml", &[])?,
            end_time: 0.25,
            reference: Reference::Exact(stiff_line_exact),
            rate: Rate::Oscillation {
                omega: STIFF_LINE_K.sqrt(),
                decay: 0.0,
            },
            steps: if quick {
                powers_of_two(2, 14)
            } else {
                powers_of_two(0, 16)
            },
            tolerance_steps: 16,
            smooth: false,
            peer: false,
        },
        stiff_chain(1e6, quick)?,
        stiff_chain(1e9, quick)?,
        Problem {
            name: "cloth",
            description: if quick {
                "the cloth scene at 6 x 6, pinned at two corners, falling"
            } else {
                "the cloth scene at 12 x 12, pinned at two corners, falling"
            },
            scene: scene(
                CLOTH,
                "scenes/cloth.toml",
                &[format!("cloth.nx={cloth_n}"), format!("cloth.ny={cloth_n}")],
            )?,
            end_time: 0.5,
            reference: Reference::Computed {
                method: IntegratorKind::Rk4,
                steps: cloth_ref,
            },
            // Structural springs, k = 100 N/m, between particles of m = 1/n^2 kg.
            rate: Rate::Oscillation {
                omega: (100.0 * 2.0 * (cloth_n * cloth_n) as f64).sqrt(),
                decay: 0.01 * 2.0 * (cloth_n * cloth_n) as f64,
            },
            steps: cloth_steps,
            tolerance_steps: 32,
            smooth: false,
            peer: false,
        },
    ])
}
