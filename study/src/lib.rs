//! `keel-study accuracy`: what accuracy costs in time, as a reproducible work-precision study.
//!
//! [`problems`] (scenes, end times, references) -> [`references`] (closed forms, or the scene at
//! a tiny step) -> [`sweep`] (every integrator over h, the implicit ones over the solver
//! tolerance, the explicit ones probed for their stable step) and [`peer`] (diffsol's BDF and
//! ESDIRK34) -> [`report`] (orders, limits, cheapest methods; results.csv, report.md) and
//! [`plot`] (work-precision.svg).

pub mod estimator;
pub mod peer;
pub mod plot;
pub mod problems;
pub mod references;
pub mod report;
pub mod stiff_cloth;
pub mod sweep;

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use keel_sim::IntegratorKind;
use peer::{PeerMethod, PeerModel};
use problems::{Problem, Reference};
use references::{relative_error, RefState};
use sweep::{Probe, Row, Sweep, Timing, TIGHT};

#[derive(Debug, clap::Subcommand)]
pub enum StudyCommand {
    /// Work-precision study: error at a fixed time against CPU time, for every integrator,
    /// with diffsol as a peer; writes results.csv, report.md and work-precision.svg.
    Accuracy(AccuracyArgs),
    /// The stiff cloth (32 x 32, stretch 1e4 N/m): a reduced set of implicit and explicit
    /// runs against an rk4 reference far inside its stability limit, the cheapest of each
    /// kind at error 1e-2 and 1e-4 (see `stiff_cloth`); prints its findings, writes the runs
    /// as CSV.
    StiffCloth {
        #[arg(long, default_value = "stiff-cloth.csv")]
        out: PathBuf,
    },
    /// The estimator check alone (the `accuracy` study's section of that name, seconds):
    /// every method's estimate against its true local error on the problems with a closed
    /// form, embedded and, for rk4 and the Rosenbrock methods, with step doubling; prints
    /// the table.
    Estimator,
}

#[derive(Debug, clap::Args)]
pub struct AccuracyArgs {
    /// Output directory (default: docs/accuracy, for the full study only: a `--quick` or
    /// `--problem` run must name its own, so as not to overwrite the full report).
    #[arg(long)]
    pub out: Option<PathBuf>,
    /// A reduced sweep (seconds, not minutes).
    #[arg(long)]
    pub quick: bool,
    /// Only these problems (by name, e.g. `--problem oscillator`; repeatable): a subset of
    /// the study in its own output directory, e.g. to compare two builds on one problem
    /// under the same machine conditions. Default: all.
    #[arg(long = "problem", value_name = "NAME")]
    pub problems: Vec<String>,
}

/// Entry point of `keel-study`.
pub fn study(command: &StudyCommand) -> Result<(), String> {
    match command {
        StudyCommand::Accuracy(a) => {
            let out = match (&a.out, a.quick || !a.problems.is_empty()) {
                (Some(out), _) => out.clone(),
                (None, false) => PathBuf::from("docs/accuracy"),
                (None, true) => {
                    return Err(
                        "a partial study (--quick or --problem) needs --out DIR: the default, \
                         docs/accuracy, holds the full study's report"
                            .into(),
                    )
                }
            };
            // Before the sweep, not after it: a mistyped --out wasted the whole run.
            writable_dir(&out)?;
            let s = accuracy(&Options {
                out: out.clone(),
                quick: a.quick,
                progress: true,
                problems: a.problems.clone(),
            })?;
            eprintln!(
                "keel-study: {} runs in {:.1} s; wrote {}",
                s.rows.len(),
                s.seconds,
                out.display()
            );
            Ok(())
        }
        StudyCommand::StiffCloth { out } => {
            writable_file(out)?;
            stiff_cloth::study(out)
        }
        StudyCommand::Estimator => {
            let checks = estimator::check(&problems::problems(false)?)?;
            print!("{}", estimator::table(&checks));
            Ok(())
        }
    }
}

/// Whether the study can write its files into `dir` (made if missing), found before any run:
/// a file written there and removed.
fn writable_dir(dir: &std::path::Path) -> Result<(), String> {
    let say = |e: std::io::Error| format!("--out {}: cannot write there: {e}", dir.display());
    std::fs::create_dir_all(dir).map_err(say)?;
    let probe = dir.join(format!(".keel-study-probe-{}", std::process::id()));
    std::fs::write(&probe, b"").map_err(say)?;
    std::fs::remove_file(&probe).map_err(say)
}

/// Whether the study can write the file `path` (its directory made if missing), found
/// before any run; the file is left as it was (one made for the check is removed).
fn writable_file(path: &std::path::Path) -> Result<(), String> {
    let say = |e: std::io::Error| format!("--out {}: cannot write it: {e}", path.display());
    if path.is_dir() {
        return Err(format!(
            "--out {}: is a directory (give the CSV file's path)",
            path.display()
        ));
    }
    if let Some(parent) = path.parent().filter(|p| !p.as_os_str().is_empty()) {
        std::fs::create_dir_all(parent).map_err(say)?;
    }
    let existed = path.exists();
    if existed && !path.is_file() {
        return Err(format!(
            "--out {}: not a regular file (the runs are written as a CSV file)",
            path.display()
        ));
    }
    std::fs::OpenOptions::new()
        .append(true)
        .create(true)
        .open(path)
        .map_err(say)?;
    if !existed {
        std::fs::remove_file(path).map_err(say)?;
    }
    Ok(())
}

pub struct Options {
    pub out: PathBuf,
    pub quick: bool,
    /// Draw a progress bar on standard error.
    pub progress: bool,
    /// Only the problems of these names (empty: all).
    pub problems: Vec<String>,
}

/// What a problem's reference turned out to be.
pub struct ReferenceInfo {
    pub problem: &'static str,
    pub kind: String,
    pub self_check: Option<f64>,
    /// The best diffsol run against this reference (the two were computed independently).
    pub peer_agreement: Option<f64>,
}

pub struct ProbeInfo {
    pub problem: &'static str,
    pub method: IntegratorKind,
    pub probe: Probe,
}

/// The size of the reference motion over the longest horizon a probe can need: the closed
/// form, or the scene with RK4 at 16 times the reference's step (it only has to be stable
/// and resolve the motion's extremes).
fn probe_profile(p: &Problem) -> Result<references::Profile, String> {
    let mut longest: f64 = 0.0;
    for method in IntegratorKind::ALL.into_iter().filter(|k| k.is_explicit()) {
        if let Some(e) = sweep::core_estimate(p, method)? {
            longest = longest.max(e);
        }
    }
    let horizon = 1.01 * longest * sweep::PROBE_ABOVE * sweep::PROBE_STEPS as f64;
    match p.reference {
        Reference::Exact(f) => Ok(references::exact_profile(
            f,
            horizon,
            &p.scene.initial_state(),
        )),
        Reference::Computed { method, steps } => {
            // 16 reference steps, but within h w <= 1 of the stiffest rate (a stiff problem's
            // reference step is only 16x inside RK4's limit).
            let h = match p.rate {
                problems::Rate::Oscillation { omega, .. } if omega > 0.0 => {
                    (16.0 * p.end_time / steps as f64).min(1.0 / omega)
                }
                _ => 16.0 * p.end_time / steps as f64,
            };
            references::run_profile(&p.scene, method, h, horizon)
        }
    }
}

/// Everything one study measured.
pub struct Summary {
    pub rows: Vec<Row>,
    pub probes: Vec<ProbeInfo>,
    pub references: Vec<ReferenceInfo>,
    pub analysis: report::Analysis,
    /// The estimator check, per method (see [`estimator`]).
    pub estimator: Vec<estimator::Check>,
    /// The stiff cloth's runs (see [`stiff_cloth`]), in the whole study (not `--quick`, and
    /// in a `--problem` subset only when named).
    pub stiff_cloth: Option<stiff_cloth::Findings>,
    pub quick: bool,
    /// The problems asked for by name (empty: the whole study).
    pub subset: Vec<String>,
    pub guards_off: bool,
    pub seconds: f64,
}

struct Plan {
    tolerances: Vec<f64>,
    /// rtol = atol of the adaptive runs.
    adaptive: Vec<f64>,
    peer_tolerances: Vec<f64>,
    timing: Timing,
}

impl Plan {
    fn new(quick: bool) -> Plan {
        if quick {
            Plan {
                tolerances: vec![1e-2, 1e-5, 1e-8],
                adaptive: vec![1e-3, 1e-6],
                peer_tolerances: vec![1e-3, 1e-6, 1e-9],
                timing: Timing::ONCE,
            }
        } else {
            Plan {
                tolerances: vec![1e-1, 1e-2, 1e-3, 1e-4, 1e-6, 1e-8, 1e-10],
                adaptive: vec![1e-2, 1e-3, 1e-4, 1e-5, 1e-6, 1e-7, 1e-8],
                peer_tolerances: (2..=10).map(|e| 10f64.powi(-e)).collect(),
                timing: Timing {
                    min_time: 0.05,
                    min_reps: 3,
                },
            }
        }
    }

    fn jobs(&self, problems: &[Problem]) -> u64 {
        let implicit = IntegratorKind::ALL
            .iter()
            .filter(|k| !k.is_explicit())
            .count();
        let explicit = IntegratorKind::ALL.len() - implicit;
        problems
            .iter()
            .map(|p| {
                let peer = if p.peer {
                    PeerMethod::ALL.len() * self.peer_tolerances.len()
                } else {
                    0
                };
                1 + IntegratorKind::ALL.len() * p.steps.len()
                    + IntegratorKind::ALL.len() * self.adaptive.len()
                    + implicit * self.tolerances.len()
                    + explicit
                    + peer
            })
            .sum::<usize>() as u64
    }
}

/// Runs the whole study and writes its files into `opts.out`.
pub fn accuracy(opts: &Options) -> Result<Summary, String> {
    let start = Instant::now();
    let plan = Plan::new(opts.quick);
    let mut problems = problems::problems(opts.quick)?;
    if !opts.problems.is_empty() {
        if let Some(unknown) = opts
            .problems
            .iter()
            .find(|n| !problems.iter().any(|p| p.name == n.as_str()))
        {
            let names: Vec<&str> = problems.iter().map(|p| p.name).collect();
            return Err(format!(
                "no problem named {unknown:?}; the problems: {}",
                names.join(", ")
            ));
        }
        problems.retain(|p| opts.problems.iter().any(|n| n == p.name));
    }
    let guards_off = problems.iter().all(problems::guards_quieted);
    let bar = if opts.progress {
        ProgressBar::new(plan.jobs(&problems))
    } else {
        ProgressBar::hidden()
    };
    if let Ok(style) =
        ProgressStyle::with_template("{elapsed_precise} [{bar:40}] {pos}/{len} {msg}")
    {
        bar.set_style(style.progress_chars("=> "));
    }
    let mut rows = Vec::new();
    let mut probes = Vec::new();
    let mut refs = Vec::new();
    for p in &problems {
        bar.set_message(format!("{}: reference", p.name));
        let reference = references::reference(p, p.end_time)?;
        bar.inc(1);
        for method in IntegratorKind::ALL {
            bar.set_message(format!("{}: {} over h", p.name, method.name()));
            for &n in &p.steps {
                rows.push(sweep::row(
                    p,
                    method,
                    n,
                    TIGHT,
                    Sweep::Step,
                    &reference,
                    plan.timing,
                )?);
                bar.inc(1);
            }
        }
        for method in IntegratorKind::ALL.into_iter().filter(|k| !k.is_explicit()) {
            bar.set_message(format!("{}: {} over tolerance", p.name, method.name()));
            for &tol in &plan.tolerances {
                rows.push(sweep::row(
                    p,
                    method,
                    p.tolerance_steps,
                    tol,
                    Sweep::Tolerance,
                    &reference,
                    plan.timing,
                )?);
                bar.inc(1);
            }
        }
        for method in IntegratorKind::ALL {
            bar.set_message(format!("{}: {} adaptive", p.name, method.name()));
            for &tol in &plan.adaptive {
                rows.push(sweep::adaptive_row(
                    p,
                    method,
                    tol,
                    &reference,
                    plan.timing,
                )?);
                bar.inc(1);
            }
        }
        bar.set_message(format!("{}: stability probe reference", p.name));
        let profile = probe_profile(p)?;
        for method in IntegratorKind::ALL.into_iter().filter(|k| k.is_explicit()) {
            bar.set_message(format!("{}: {} stability", p.name, method.name()));
            let probe = sweep::probe(p, method, &profile)?;
            // Past the measured limit a run is unstable even when too few steps were taken
            // for the growth to show by T (one step of h = T cannot grow).
            let limit = probe.largest_stable_h.unwrap_or(0.0);
            for r in rows
                .iter_mut()
                .filter(|r| r.problem == p.name && r.method == method.name())
            {
                if r.h > limit {
                    r.stable = false;
                }
            }
            probes.push(ProbeInfo {
                problem: p.name,
                method,
                probe,
            });
            bar.inc(1);
        }
        let mut agreement = None;
        if p.peer {
            let model = PeerModel::from_scene(&p.scene)?;
            for method in PeerMethod::ALL {
                bar.set_message(format!("{}: {}", p.name, method.name()));
                for &tol in &plan.peer_tolerances {
                    let row = peer_row(p, &model, method, tol, &reference, plan.timing);
                    if row.stable {
                        agreement = Some(agreement.map_or(row.error, |a: f64| a.min(row.error)));
                    }
                    rows.push(row);
                    bar.inc(1);
                }
            }
        }
        refs.push(ReferenceInfo {
            problem: p.name,
            kind: match p.reference {
                Reference::Exact(_) => "closed form".to_string(),
                Reference::Computed { method, steps } => format!(
                    "{} at h = {:.3e} ({} steps)",
                    method.name(),
                    p.end_time / steps as f64,
                    steps
                ),
            },
            self_check: reference.self_check,
            peer_agreement: agreement,
        });
    }
    bar.set_message("the estimator check");
    let estimator = estimator::check(&problems)?;
    let cloth = stiff_cloth::problem()?.name;
    let stiff_cloth =
        if !opts.quick && (opts.problems.is_empty() || opts.problems.iter().any(|n| n == cloth)) {
            bar.set_message(format!("{cloth} (minutes)"));
            Some(stiff_cloth::measure()?)
        } else {
            None
        };
    bar.finish_and_clear();
    let analysis = report::analyse(&problems, &rows, &refs);
    let summary = Summary {
        rows,
        probes,
        references: refs,
        analysis,
        estimator,
        stiff_cloth,
        quick: opts.quick,
        subset: opts.problems.clone(),
        guards_off,
        seconds: start.elapsed().as_secs_f64(),
    };
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| format!("{}: cannot create: {e}", opts.out.display()))?;
    report::write_csv(&opts.out.join("results.csv"), &summary.rows)?;
    if let Some(f) = &summary.stiff_cloth {
        report::write_csv(&opts.out.join("stiff-cloth.csv"), &f.rows)?;
    }
    plot::work_precision(
        &opts.out.join("work-precision.svg"),
        &problems,
        &summary.rows,
    )?;
    report::write_markdown(&opts.out.join("report.md"), &problems, &summary)?;
    Ok(summary)
}

/// A diffsol run as a row; a failed run is a row marked unstable with its error infinite.
fn peer_row(
    p: &Problem,
    model: &PeerModel,
    method: PeerMethod,
    tol: f64,
    reference: &RefState,
    timing: Timing,
) -> Row {
    // As Keel's runs: repeated, the fastest repetition counts.
    let mut total = 0.0;
    let mut fastest = f64::INFINITY;
    let mut reps = 0u32;
    let result = loop {
        match peer::solve(model, method, tol, p.end_time) {
            Ok(run) => {
                total += run.seconds;
                fastest = fastest.min(run.seconds);
                reps += 1;
                if (total >= timing.min_time && reps >= timing.min_reps) || reps >= 1000 {
                    break Ok(run);
                }
            }
            Err(e) => break Err(e),
        }
    };
    let (stable, error, energy_error, steps) = match &result {
        Ok(run) => {
            let energy = references::energy_of(&p.scene, &run.state).unwrap_or(f64::NAN);
            (
                true,
                relative_error(&run.state, &reference.state, reference.bound.scale),
                ((energy - reference.energy) / reference.energy_scale).abs(),
                run.steps as u64,
            )
        }
        Err(_) => (false, f64::INFINITY, f64::INFINITY, 0),
    };
    Row {
        problem: p.name,
        method: method.name().to_string(),
        sweep: Sweep::Peer,
        h: if steps > 0 {
            p.end_time / steps as f64
        } else {
            f64::NAN
        },
        steps,
        tolerance: tol,
        stable,
        error,
        energy_error,
        cpu_per_sim_second: if reps > 0 {
            fastest / p.end_time
        } else {
            f64::NAN
        },
        newton_per_step: 0.0,
        linear_per_step: 0.0,
        unconverged_steps: 0,
        over_core_limit: false,
    }
}
