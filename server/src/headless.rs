//! `keel-server simulate`: run a scene without IPC and write its states as JSON lines or CSV.

use std::io::{self, BufWriter, Write};
use std::path::PathBuf;

use serde_json::json;

use keel_sim::scene::load_scene;
use keel_sim::{Simulation, StepReport};

#[derive(Clone, Copy, Debug, PartialEq, Eq, clap::ValueEnum)]
pub enum Format {
    Jsonl,
    Csv,
}

#[derive(Debug, clap::Args)]
pub struct SimulateArgs {
    /// The scene file (default: the embedded cloth scene).
    #[arg(long)]
    pub scene: Option<PathBuf>,
    /// Integrator: explicit-euler, symplectic-euler, rk4, implicit-euler, implicit-newton, bdf2,
    /// ros34pw2, rodas4.
    #[arg(long)]
    pub integrator: Option<String>,
    /// The step h in seconds (overrides integrator.dt).
    #[arg(long, allow_negative_numbers = true)]
    pub dt: Option<f64>,
    /// Number of steps (default 100 when neither --steps nor --duration is given).
    #[arg(long, conflicts_with = "duration")]
    pub steps: Option<u64>,
    /// Simulated seconds (rounded up to whole steps; any duration > 0 takes at least one).
    /// The output is flushed at least once a second, so a run ended by a signal keeps what it
    /// wrote but its last second.
    #[arg(long, allow_negative_numbers = true)]
    pub duration: Option<f64>,
    /// Write every K-th state (the initial state is always written).
    #[arg(long, default_value_t = 1)]
    pub every: u64,
    /// The error estimate's relative tolerance (overrides integrator.rtol).
    #[arg(long, allow_negative_numbers = true)]
    pub rtol: Option<f64>,
    /// The error estimate's absolute tolerance, m and m/s (overrides integrator.atol).
    #[arg(long, allow_negative_numbers = true)]
    pub atol: Option<f64>,
    /// How each step's error is estimated (overrides integrator.estimate): embedded, or
    /// doubling (rk4, ros34pw2, rodas4: two kept half steps and Richardson's estimate of
    /// their own error, 1.5x the work).
    #[arg(long, value_name = "embedded|doubling")]
    pub estimate: Option<String>,
    /// Adaptive stepping (sets integrator.adaptive = true): a PI controller picks each h to
    /// keep the error estimate at or below 1; --dt is the first h, --steps counts accepted
    /// steps, --duration ends exactly at T.
    #[arg(long)]
    pub adaptive: bool,
    /// The steps do not time their parts (`Simulation::set_timing(false)`): the records'
    /// assemble_ms, solve_ms and setup_ms are 0, and no clock is read inside a step, which
    /// makes a one-particle step about a third faster. The states are the same.
    #[arg(long)]
    pub no_timing: bool,
    /// Override a scene value by its dotted path, e.g. effects.penalty.k=1e9 (repeatable).
    #[arg(long = "set", value_name = "PATH=VALUE")]
    pub sets: Vec<String>,
    #[arg(long, value_enum, default_value_t = Format::Jsonl)]
    pub format: Format,
    /// Output file (default: standard output).
    #[arg(long)]
    pub out: Option<PathBuf>,
}

pub fn simulate(args: &SimulateArgs) -> Result<(), String> {
    if args.every == 0 {
        return Err("--every must be >= 1".into());
    }
    // --rtol, --atol, --estimate and --adaptive are overrides like --set, after the scene's
    // own (a bad --estimate is refused by the scene, naming integrator.estimate).
    // A number clap took that the scene's text cannot carry (NaN, inf) is refused here, by
    // its flag's name; a finite one, negative or 0 included, is the scene's to judge.
    for (flag, v) in [
        ("--dt", args.dt),
        ("--duration", args.duration),
        ("--rtol", args.rtol),
        ("--atol", args.atol),
    ] {
        if let Some(v) = v.filter(|v| !v.is_finite()) {
            return Err(format!(
                "{flag} must be a finite number (NaN and inf are refused), got {v}"
            ));
        }
    }
    let mut sets = args.sets.clone();
    if let Some(r) = args.rtol {
        sets.push(format!("integrator.rtol={r:?}"));
    }
    if let Some(a) = args.atol {
        sets.push(format!("integrator.atol={a:?}"));
    }
    if let Some(e) = &args.estimate {
        sets.push(format!("integrator.estimate={e}"));
    }
    if args.adaptive {
        sets.push("integrator.adaptive=true".into());
    }
    let scene = load_scene(
        args.scene.as_deref(),
        &sets,
        args.integrator.as_deref(),
        args.dt,
    )?;
    let adaptive = scene.spec.integrator.adaptive;
    let mut sim = Simulation::new(scene).map_err(|e| e.to_string())?;
    sim.set_timing(!args.no_timing);
    let duration = match args.duration {
        Some(t) if !(t >= 0.0 && t.is_finite()) => {
            return Err(format!("--duration must be a finite number >= 0, got {t}"))
        }
        d => d,
    };
    let steps = match (args.steps, duration) {
        (Some(n), _) => n,
        (None, Some(t)) => steps_for(t, sim.dt()),
        (None, None) => 100,
    };
    if adaptive {
        return simulate_adaptive(args, sim, duration);
    }
    if let Some(warning) = sim.stability_warning() {
        eprintln!("warning: {warning}");
    }
    let mut out = open_output(args, &sim)?;
    let io_err = |e: io::Error| format!("writing output: {e}");
    for k in 1..=steps {
        let report = sim.step();
        out.now_and_then().map_err(io_err)?;
        if let Some(stall) = sim.stall() {
            // The run cannot advance: the refused step's record (the last good state), then
            // the reason, as the error the process exits with.
            write_record(&mut out, args.format, &sim, &report).map_err(io_err)?;
            out.flush().map_err(io_err)?;
            return Err(stall.to_string());
        }
        if k % args.every == 0 || k == steps {
            write_record(&mut out, args.format, &sim, &report).map_err(io_err)?;
        }
    }
    out.flush().map_err(io_err)
}

/// The output, flushed after the step that follows a second since the last flush (checked
/// after every step, so a run ended by a signal (Ctrl-C, `timeout`) keeps what it wrote but
/// its last second and one step; the initial state always: everything sat in the buffer and
/// was lost, even the initial state, found from outside).
struct Output {
    w: BufWriter<Box<dyn Write>>,
    flushed: std::time::Instant,
}

impl Output {
    /// Flushes when the last flush is a second old.
    fn now_and_then(&mut self) -> io::Result<()> {
        if self.flushed.elapsed() >= std::time::Duration::from_secs(1) {
            self.w.flush()?;
            self.flushed = std::time::Instant::now();
        }
        Ok(())
    }
}

impl Write for Output {
    fn write(&mut self, buf: &[u8]) -> io::Result<usize> {
        self.w.write(buf)
    }
    fn flush(&mut self) -> io::Result<()> {
        self.w.flush()
    }
}

/// The run's output (`--out` or stdout) with what comes before the first step: the CSV
/// header, and the initial state's record.
fn open_output(args: &SimulateArgs, sim: &Simulation) -> Result<Output, String> {
    let sink: Box<dyn Write> = match &args.out {
        Some(p) => Box::new(std::fs::File::create(p).map_err(|e| format!("{}: {e}", p.display()))?),
        None => Box::new(io::stdout().lock()),
    };
    let mut out = BufWriter::new(sink);
    let io_err = |e: io::Error| format!("writing output: {e}");
    let initial = StepReport {
        converged: true,
        energy: sim.energy(),
        ..Default::default()
    };
    if args.format == Format::Csv {
        write_csv_header(&mut out, sim.state().len()).map_err(io_err)?;
    }
    write_record(&mut out, args.format, sim, &initial).map_err(io_err)?;
    out.flush().map_err(io_err)?;
    Ok(Output {
        w: out,
        flushed: std::time::Instant::now(),
    })
}

/// `simulate` with `integrator.adaptive`: accepted steps of the controller's h until the
/// duration is reached exactly (or --steps accepted steps, or 100).
fn simulate_adaptive(
    args: &SimulateArgs,
    mut sim: Simulation,
    duration: Option<f64>,
) -> Result<(), String> {
    let mut controller = sim.controller(sim.dt());
    let mut out = open_output(args, &sim)?;
    let io_err = |e: io::Error| format!("writing output: {e}");
    let max_steps = match (args.steps, duration) {
        (Some(n), _) => n,
        (None, Some(_)) => u64::MAX,
        (None, None) => 100,
    };
    let mut k = 0;
    loop {
        let left = duration.map_or(f64::INFINITY, |t| t - sim.time());
        // Done at the duration (to rounding of the sum of the h's) or at the step count.
        let done_by_time = duration.is_some_and(|t| reached(t, left));
        if k >= max_steps || done_by_time {
            break;
        }
        let t0 = sim.time();
        let report = sim.step_adaptive(&mut controller, left);
        k += 1;
        out.now_and_then().map_err(io_err)?;
        if let Some(stall) = sim.stall() {
            write_record(&mut out, args.format, &sim, &report).map_err(io_err)?;
            out.flush().map_err(io_err)?;
            return Err(stall.to_string());
        }
        // A step the controller took at its smallest h above the tolerance: the tolerances
        // cannot be met there, and the run would go on at that h, every step above them (a
        // run at rtol 0, atol 1e-300 took 1e-10 s steps, on for 1e9 of them, exit 0; found
        // from outside). The live server goes on (docs/scenes.md), a headless run stops, as
        // CVODE and SciPy's solvers do at their smallest step.
        if report.at_min_dt {
            write_record(&mut out, args.format, &sim, &report).map_err(io_err)?;
            out.flush().map_err(io_err)?;
            let tol = sim.tolerances();
            return Err(format!(
                "step {k} (t = {t0} s): the error estimate {:.3e} is above 1 at the \
                 controller's smallest step, h = {:.3e} s ({:e} of the first h): the \
                 tolerances (rtol {:e}, atol {:e}) cannot be met there; loosen them or start \
                 from a smaller --dt",
                report.error_estimate,
                sim.dt(),
                keel_sim::adapt::MIN_DT_RATIO,
                tol.rtol,
                tol.atol
            ));
        }
        let left = duration.map_or(f64::INFINITY, |t| t - sim.time());
        let last = k >= max_steps || duration.is_some_and(|t| reached(t, left));
        if k % args.every == 0 || last {
            write_record(&mut out, args.format, &sim, &report).map_err(io_err)?;
        }
    }
    out.flush().map_err(io_err)
}

fn write_csv_header(out: &mut impl Write, n: usize) -> io::Result<()> {
    write!(
        out,
        "step,t,dt,energy,error_estimate,iterations,residual,converged,rejected"
    )?;
    for i in 0..n {
        write!(out, ",x{i},y{i},z{i}")?;
    }
    for i in 0..n {
        write!(out, ",vx{i},vy{i},vz{i}")?;
    }
    writeln!(out)
}

fn write_record(
    out: &mut impl Write,
    format: Format,
    sim: &Simulation,
    r: &StepReport,
) -> io::Result<()> {
    let s = sim.state();
    // As the server publishes it: never NaN or infinite (an estimate that overflowed is the
    // largest number).
    let error_estimate = if r.error_estimate.is_nan() {
        f64::MAX
    } else {
        r.error_estimate.min(f64::MAX)
    };
    match format {
        Format::Jsonl => {
            let v = json!({
                "step": sim.steps(),
                "t": sim.time(),
                "dt": sim.dt(),
                "positions": s.x.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>(),
                "velocities": s.v.iter().map(|p| [p.x, p.y, p.z]).collect::<Vec<_>>(),
                "energy": r.energy,
                "error_estimate": error_estimate,
                "error_rejections": r.error_rejections,
                "refusal_rejections": r.refusal_rejections,
                "at_min_dt": r.at_min_dt,
                "solver": {
                    "iterations": r.iterations,
                    "newton_iterations": r.newton_iterations,
                    "residual": r.residual,
                    "converged": r.converged,
                    "at_rounding_floor": r.at_rounding_floor,
                    "line_search_cuts": r.line_search_cuts,
                    "projected": r.projected,
                    "assemble_ms": r.assemble_seconds * 1e3,
                    "solve_ms": r.solve_seconds * 1e3,
                    "setup_ms": r.setup_seconds * 1e3,
                },
                "guard": {
                    "rejected": r.rejected,
                    "retries": r.retries,
                    "blow_ups": r.blow_ups,
                    "unconverged": r.unconverged,
                    "speed_clamps": r.speed_clamps,
                    "over_stability_limit": r.over_stability_limit,
                    "stalled": r.stalled,
                },
            });
            writeln!(out, "{v}")
        }
        Format::Csv => {
            write!(
                out,
                "{},{},{},{},{},{},{},{},{}",
                sim.steps(),
                sim.time(),
                sim.dt(),
                r.energy,
                error_estimate,
                r.iterations,
                r.residual,
                r.converged,
                r.rejected
            )?;
            for p in &s.x {
                write!(out, ",{},{},{}", p.x, p.y, p.z)?;
            }
            for p in &s.v {
                write!(out, ",{},{},{}", p.x, p.y, p.z)?;
            }
            writeln!(out)
        }
    }
}

/// Whether an adaptive run to t seconds with `left` seconds to go is done: to rounding of
/// the sum of its h's, relative to t (an absolute 1e-12 s ended a run to 1e-12 s before its
/// first step, at t = 0: found from outside).
fn reached(t: f64, left: f64) -> bool {
    left <= 1e-12 * t
}

/// The whole steps of h that cover t seconds: t / h rounded up, except that a quotient within
/// rounding (1e-12 relative) of a whole number is that number (1 s of 1/60 s steps is 60, not
/// 61), and any t > 0 takes at least one step (1e-17 s is one step, not none).
fn steps_for(t: f64, h: f64) -> u64 {
    let q = t / h;
    let near = q.round();
    let n = if (q - near).abs() <= 1e-12 * near.max(1.0) {
        near
    } else {
        q.ceil()
    };
    if t > 0.0 {
        (n as u64).max(1)
    } else {
        0
    }
}

#[cfg(test)]
mod tests {
    use super::steps_for;

    #[test]
    fn a_duration_takes_the_whole_steps_that_cover_it() {
        let h = 1.0 / 60.0;
        assert_eq!(steps_for(1.0, h), 60);
        assert_eq!(steps_for(1.0 + 0.5 * h, h), 61);
        assert_eq!(steps_for(1e-17, h), 1);
        assert_eq!(steps_for(0.0, h), 0);
        assert_eq!(steps_for(0.1, 0.1), 1);
        assert_eq!(steps_for(0.3, 0.1), 3);
        // A large count still covers t: 1e-9 relative rounded 5e8 + 0.4 steps down.
        assert_eq!(steps_for(5e8 + 0.4, 1.0), 500_000_001);
    }

    #[test]
    fn an_adaptive_run_is_done_at_its_duration_to_rounding_not_before() {
        use super::reached;
        assert!(!reached(1e-12, 1e-12), "a run to 1e-12 s takes a step");
        assert!(reached(1.0, 1e-13));
        assert!(!reached(1.0, 1e-9));
        assert!(reached(0.0, 0.0));
    }
}
