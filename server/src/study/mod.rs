//! `keel-server study accuracy`: what accuracy costs in time, as a reproducible
//! work-precision study (built with the `study` feature only).
//!
//! [`problems`] (scenes, end times, references) -> [`references`] (closed forms, or the scene at
//! a tiny step) -> [`sweep`] (every integrator over h, the implicit ones over the solver
//! tolerance, the explicit ones probed for their stable step) and [`peer`] (diffsol's BDF and
//! ESDIRK34) -> [`report`] (orders, limits, cheapest methods; results.csv, report.md) and
//! [`plot`] (work-precision.svg).

pub mod peer;
pub mod plot;
pub mod problems;
pub mod references;
pub mod report;
pub mod sweep;

use std::path::PathBuf;
use std::time::Instant;

use indicatif::{ProgressBar, ProgressStyle};

use crate::sim::IntegratorKind;
use peer::{PeerMethod, PeerModel};
use problems::{Problem, Reference};
use references::{relative_error, RefState};
use sweep::{Probe, Row, Sweep, TIGHT};

#[derive(Debug, clap::Args)]
pub struct StudyArgs {
    #[command(subcommand)]
    pub study: StudyCommand,
}

#[derive(Debug, clap::Subcommand)]
pub enum StudyCommand {
    /// Work-precision study: error at a fixed time against CPU time, for every integrator,
    /// with diffsol as a peer; writes results.csv, report.md and work-precision.svg.
    Accuracy(AccuracyArgs),
}

#[derive(Debug, clap::Args)]
pub struct AccuracyArgs {
    /// Output directory.
    #[arg(long, default_value = "docs/accuracy")]
    pub out: PathBuf,
    /// A reduced sweep (seconds, not minutes).
    #[arg(long)]
    pub quick: bool,
}

/// Entry point of `keel-server study`.
pub fn study(args: &StudyArgs) -> Result<(), String> {
    match &args.study {
        StudyCommand::Accuracy(a) => {
            let s = accuracy(&Options {
                out: a.out.clone(),
                quick: a.quick,
                progress: true,
            })?;
            eprintln!(
                "keel-server: {} runs in {:.1} s; wrote {}",
                s.rows.len(),
                s.seconds,
                a.out.display()
            );
            Ok(())
        }
    }
}

pub struct Options {
    pub out: PathBuf,
    pub quick: bool,
    /// Draw a progress bar on standard error.
    pub progress: bool,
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
    pub horizon: f64,
    pub probe: Probe,
}

/// Everything one study measured.
pub struct Summary {
    pub rows: Vec<Row>,
    pub probes: Vec<ProbeInfo>,
    pub references: Vec<ReferenceInfo>,
    pub analysis: report::Analysis,
    pub quick: bool,
    pub guards_off: bool,
    pub seconds: f64,
}

struct Plan {
    tolerances: Vec<f64>,
    peer_tolerances: Vec<f64>,
    min_time: f64,
    probe_max_steps: u64,
}

impl Plan {
    fn new(quick: bool) -> Plan {
        if quick {
            Plan {
                tolerances: vec![1e-2, 1e-5, 1e-8],
                peer_tolerances: vec![1e-3, 1e-6, 1e-9],
                min_time: 0.0,
                probe_max_steps: 1 << 14,
            }
        } else {
            Plan {
                tolerances: vec![1e-1, 1e-2, 1e-3, 1e-4, 1e-6, 1e-8, 1e-10],
                peer_tolerances: (2..=10).map(|e| 10f64.powi(-e)).collect(),
                min_time: 0.05,
                probe_max_steps: 1 << 16,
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
    let problems = problems::problems(opts.quick)?;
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
                    plan.min_time,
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
                    plan.min_time,
                )?);
                bar.inc(1);
            }
        }
        let probe_ref = if p.probe_time == p.end_time {
            None
        } else {
            Some(references::reference(p, p.probe_time)?)
        };
        for method in IntegratorKind::ALL.into_iter().filter(|k| k.is_explicit()) {
            bar.set_message(format!("{}: {} stability", p.name, method.name()));
            let probe = sweep::probe(
                p,
                method,
                probe_ref.as_ref().unwrap_or(&reference),
                plan.probe_max_steps,
            )?;
            probes.push(ProbeInfo {
                problem: p.name,
                method,
                horizon: p.probe_time,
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
                    let row = peer_row(p, &model, method, tol, &reference, plan.min_time);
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
    bar.finish_and_clear();
    let analysis = report::analyse(&problems, &rows, &refs);
    let summary = Summary {
        rows,
        probes,
        references: refs,
        analysis,
        quick: opts.quick,
        guards_off,
        seconds: start.elapsed().as_secs_f64(),
    };
    std::fs::create_dir_all(&opts.out)
        .map_err(|e| format!("{}: cannot create: {e}", opts.out.display()))?;
    report::write_csv(&opts.out.join("results.csv"), &summary.rows)?;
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
    min_time: f64,
) -> Row {
    let initial = p.scene.initial_state();
    let mut total = 0.0;
    let mut reps = 0u32;
    let result = loop {
        match peer::solve(model, method, tol, p.end_time) {
            Ok(run) => {
                total += run.seconds;
                reps += 1;
                if total >= min_time || reps >= 1000 {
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
                relative_error(&run.state, &reference.state, &initial),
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
            total / f64::from(reps) / p.end_time
        } else {
            f64::NAN
        },
        newton_per_step: 0.0,
        linear_per_step: 0.0,
        unconverged_steps: 0,
        over_core_limit: false,
    }
}
