//! From the rows to the statements: observed orders, stability limits, the cheapest method
//! per error level; and the two text files, results.csv and report.md.

use std::fmt::Write as _;
use std::path::Path;

use super::problems::{Problem, Rate};
use super::sweep::{Row, Sweep};
use super::{ReferenceInfo, Summary};
use keel_sim::IntegratorKind;

/// Error levels the "cheapest method" table answers for.
pub const LEVELS: [f64; 3] = [1e-2, 1e-4, 1e-6];
/// Errors above this are not yet asymptotic (h too large for the order to show).
const ORDER_CEILING: f64 = 1e-1;
/// Below this the solver tolerance and rounding, not the step, set the error.
const ORDER_FLOOR: f64 = 1e-11;
/// Points of the fit: the smallest h above the floor.
const ORDER_POINTS: usize = 5;

pub struct Order {
    pub problem: &'static str,
    pub method: &'static str,
    /// Slope of log10(error) against log10(h); None with fewer than 3 usable points.
    pub order: Option<f64>,
    pub points: usize,
    pub h_range: (f64, f64),
}

pub struct Cheapest {
    pub problem: &'static str,
    pub level: f64,
    /// Index into the rows.
    pub row: Option<usize>,
}

pub struct Analysis {
    pub orders: Vec<Order>,
    pub cheapest: Vec<Cheapest>,
}

impl Analysis {
    pub fn order(&self, problem: &str, method: &str) -> Option<f64> {
        self.orders
            .iter()
            .find(|o| o.problem == problem && o.method == method)
            .and_then(|o| o.order)
    }
}

/// Least-squares slope of y against x.
fn slope(points: &[(f64, f64)]) -> f64 {
    let n = points.len() as f64;
    let mx = points.iter().map(|p| p.0).sum::<f64>() / n;
    let my = points.iter().map(|p| p.1).sum::<f64>() / n;
    let sxy: f64 = points.iter().map(|p| (p.0 - mx) * (p.1 - my)).sum();
    let sxx: f64 = points.iter().map(|p| (p.0 - mx).powi(2)).sum();
    sxy / sxx
}

pub fn analyse(problems: &[Problem], rows: &[Row], refs: &[ReferenceInfo]) -> Analysis {
    let mut orders = Vec::new();
    let mut cheapest = Vec::new();
    for p in problems {
        // A computed reference is only good to its own error: fit well above it.
        let floor = refs
            .iter()
            .find(|r| r.problem == p.name)
            .and_then(|r| r.self_check)
            .map_or(ORDER_FLOOR, |c| ORDER_FLOOR.max(100.0 * c));
        for m in IntegratorKind::ALL {
            let mut pts: Vec<&Row> = rows
                .iter()
                .filter(|r| {
                    r.problem == p.name
                        && r.method == m.name()
                        && r.sweep == Sweep::Step
                        && r.stable
                        && r.error <= ORDER_CEILING
                        && r.error >= floor
                })
                .collect();
            pts.sort_by(|a, b| a.h.total_cmp(&b.h));
            pts.truncate(ORDER_POINTS);
            let logs: Vec<(f64, f64)> =
                pts.iter().map(|r| (r.h.log10(), r.error.log10())).collect();
            orders.push(Order {
                problem: p.name,
                method: m.name(),
                order: (logs.len() >= 3).then(|| slope(&logs)),
                points: logs.len(),
                h_range: (
                    pts.first().map_or(f64::NAN, |r| r.h),
                    pts.last().map_or(f64::NAN, |r| r.h),
                ),
            });
        }
        for level in LEVELS {
            let best = rows
                .iter()
                .enumerate()
                .filter(|(_, r)| r.problem == p.name && r.stable && r.error <= level)
                .min_by(|a, b| a.1.cpu_per_sim_second.total_cmp(&b.1.cpu_per_sim_second))
                .map(|(i, _)| i);
            cheapest.push(Cheapest {
                problem: p.name,
                level,
                row: best,
            });
        }
    }
    Analysis { orders, cheapest }
}

pub fn write_csv(path: &Path, rows: &[Row]) -> Result<(), String> {
    let mut s = String::from(
        "problem,method,sweep,h,steps,tolerance,stable,error,energy_error,\
         cpu_s_per_sim_s,newton_per_step,linear_per_step,unconverged_steps,over_core_limit\n",
    );
    for r in rows {
        let _ = writeln!(
            s,
            "{},{},{},{:e},{},{:e},{},{:e},{:e},{:e},{:.3},{:.3},{},{}",
            r.problem,
            r.method,
            r.sweep.name(),
            r.h,
            r.steps,
            r.tolerance,
            r.stable,
            r.error,
            r.energy_error,
            r.cpu_per_sim_second,
            r.newton_per_step,
            r.linear_per_step,
            r.unconverged_steps,
            r.over_core_limit
        );
    }
    std::fs::write(path, s).map_err(|e| format!("{}: {e}", path.display()))
}

fn sci(x: f64) -> String {
    if x.is_finite() {
        format!("{x:.2e}")
    } else {
        "-".into()
    }
}

fn setting(r: &Row) -> String {
    match r.sweep {
        Sweep::Step => format!("h = {}", sci(r.h)),
        Sweep::Tolerance => format!("h = {}, tol = {:.0e}", sci(r.h), r.tolerance),
        Sweep::Peer => format!("tol = {:.0e} ({} steps)", r.tolerance, r.steps),
        Sweep::Adaptive => format!("adaptive, tol = {:.0e} ({} steps)", r.tolerance, r.steps),
    }
}

/// The rate h is measured against, and the theory bound of a method on it.
fn rate_text(rate: Rate) -> String {
    match rate {
        Rate::Decay(k) => format!("k = {k}"),
        Rate::Oscillation { omega, decay } if decay > 0.0 => {
            format!("w = {omega:.4}, c/m = {decay}")
        }
        Rate::Oscillation { omega, .. } => format!("w = {omega:.4}"),
    }
}

fn scaled(rate: Rate, h: f64) -> String {
    match rate {
        Rate::Decay(k) => format!("h k = {:.4}", h * k),
        Rate::Oscillation { omega, .. } => format!("h w = {:.4}", h * omega),
    }
}

/// The headline statements, each computed from the tables below.
fn findings(o: &mut String, problems: &[Problem], s: &Summary) {
    let a = &s.analysis;
    let _ = writeln!(o, "## Findings\n");
    let smooth: Vec<&Problem> = problems.iter().filter(|p| p.smooth).collect();
    let mut parts = Vec::new();
    for m in IntegratorKind::ALL {
        let orders: Vec<f64> = smooth
            .iter()
            .filter_map(|p| a.order(p.name, m.name()))
            .collect();
        if orders.is_empty() {
            continue;
        }
        let lo = orders.iter().cloned().fold(f64::INFINITY, f64::min);
        let hi = orders.iter().cloned().fold(f64::NEG_INFINITY, f64::max);
        parts.push(format!("{} {lo:.2}..{hi:.2}", m.name()));
    }
    let _ = writeln!(
        o,
        "- Observed orders on the {} problems with a closed form: {}.",
        smooth.len(),
        parts.join(", ")
    );
    let mut wins: Vec<(String, usize)> = Vec::new();
    for c in &a.cheapest {
        if let Some(i) = c.row {
            let m = s.rows[i].method.clone();
            match wins.iter_mut().find(|w| w.0 == m) {
                Some(w) => w.1 += 1,
                None => wins.push((m, 1)),
            }
        }
    }
    wins.sort_by_key(|w| std::cmp::Reverse(w.1));
    let _ = writeln!(
        o,
        "- Cheapest run per problem and error level (1e-2, 1e-4, 1e-6; {} cases): {}.",
        a.cheapest.len(),
        wins.iter()
            .map(|(m, n)| format!("{m} {n}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    for p in problems.iter().filter(|p| p.peer) {
        let mut ratios = Vec::new();
        for l in LEVELS {
            let best = |peer: bool| {
                s.rows
                    .iter()
                    .filter(|r| r.problem == p.name && r.stable && r.error <= l)
                    .filter(|r| {
                        if peer {
                            r.sweep == Sweep::Peer
                        } else {
                            r.sweep != Sweep::Peer
                                && IntegratorKind::parse(&r.method)
                                    .is_some_and(|k| !k.is_explicit())
                        }
                    })
                    .map(|r| r.cpu_per_sim_second)
                    .fold(f64::INFINITY, f64::min)
            };
            let (keel, peer) = (best(false), best(true));
            if keel.is_finite() && peer.is_finite() {
                ratios.push(format!("{:.1}x at {l:.0e}", keel / peer));
            }
        }
        if !ratios.is_empty() {
            let _ = writeln!(
                o,
                "- {}: Keel's best implicit run over diffsol's best, in time per simulated second: {}.",
                p.name,
                ratios.join(", ")
            );
        }
    }
    let _ = writeln!(o);
}

pub fn write_markdown(path: &Path, problems: &[Problem], s: &Summary) -> Result<(), String> {
    let a = &s.analysis;
    let mut o = String::new();
    let _ = writeln!(
        o,
        "# What accuracy costs in time: Keel's work-precision study\n"
    );
    let _ = writeln!(
        o,
        "Generated by `cargo run --release -p keel-study -- accuracy{}{}` \
         ({} runs, {:.0} s on the machine that ran it). Every number below is computed from \
         `results.csv` in this directory; the plot is `work-precision.svg`.\n",
        if s.quick { " --quick" } else { "" },
        s.subset
            .iter()
            .map(|n| format!(" --problem {n}"))
            .chain((s.quick || !s.subset.is_empty()).then(|| " --out DIR".to_string()))
            .collect::<String>(),
        s.rows.len(),
        s.seconds
    );
    let _ = writeln!(o, "![work-precision](work-precision.svg)\n");
    findings(&mut o, problems, s);
    targets(&mut o, problems, s);
    let _ = writeln!(o, "## Method\n");
    let _ = writeln!(
        o,
        "- Error: the state at the end time T against the reference, \
         `||y(T) - y_ref(T)|| / max_t ||y_ref(t)||` (t in [0, T]), y stacking every position \
         (m) and velocity (m/s).\n\
         - Energy error: `|E(T) - E_ref(T)|` over max(|E(0)|, |E_ref|, kinetic energy of the reference), \
         E being Keel's kinetic plus potential energy.\n\
         - Cost: time of the stepping loop on one thread (monotonic clock; {}), per simulated \
         second. Keel's excludes building the Simulation, and its steps run without their \
         stopwatch (`Simulation::set_timing(false)`: no clock read inside a step); diffsol's \
         includes building its problem and solver.\n\
         - h sweep: h = T/n for n = powers of 2; solver and Newton tolerance {:.0e}. \
         Tolerance sweep: the implicit methods at one frame-sized h, with `solver.tolerance` and \
         `integrator.newton_tolerance` both set to the tolerance. Adaptive sweep: every method \
         with `Simulation::step_adaptive` (the PI controller of sim/src/adapt.rs on its embedded \
         estimate) from h = T / (the tolerance sweep's n) to T, `integrator.rtol` = `atol` = the \
         tolerance, `solver.tolerance` and `integrator.newton_tolerance` at {:.0e} times it (tied to the \
         target, as adaptive codes tie theirs; at the h sweep's {:.0e} the stiff cloth's rodas4 run \
         at tol 1e-3 took the same 97 steps to the same error at 13.8 s per simulated second, against \
         3.0 s at 1e-2 times tol and 2.1 s at 1e-1 in other runs: docs/accuracy/update.md); such a run also counts as \
         unstable when a step was accepted at the controller's smallest h.\n\
         - Unstable: a step refused or retried, or an end state grown out of \
         the reference motion: a coordinate past twice its largest reference magnitude plus 1% \
         of the motion's size (wrong phase or too much damping stay inside; growth does not); \
         or an explicit run whose h is above the largest stable h its stability probe measured \
         (below). Unstable runs are in the CSV, not on the plot.{}\n",
        if s.quick {
            "one run each, quick"
        } else {
            "the fastest of at least 3 repetitions and 0.05 s"
        },
        super::sweep::TIGHT,
        super::sweep::ADAPTIVE_SOLVE,
        super::sweep::TIGHT,
        if s.guards_off {
            " The core's runtime guards are turned off for the study (a retry with substeps would measure another method)."
        } else {
            ""
        }
    );
    let _ = writeln!(o, "## Problems and references\n");
    let _ = writeln!(
        o,
        "| problem | what | T (s) | reference | reference check |\n|---|---|---|---|---|"
    );
    for p in problems {
        let r = s.references.iter().find(|r| r.problem == p.name);
        let kind = r.map_or("-".to_string(), |r| r.kind.clone());
        let check = r.map_or("-".to_string(), |r| {
            let mut c = Vec::new();
            if let Some(x) = r.self_check {
                c.push(format!("vs half the steps: {}", sci(x)));
            }
            if let Some(x) = r.peer_agreement {
                c.push(format!("best diffsol run: {}", sci(x)));
            }
            if c.is_empty() {
                "exact".to_string()
            } else {
                c.join("; ")
            }
        });
        let _ = writeln!(
            o,
            "| {} | {} | {} | {} | {} |",
            p.name, p.description, p.end_time, kind, check
        );
    }
    let _ = writeln!(o, "\n## Observed order of convergence\n");
    let _ = writeln!(
        o,
        "Slope of log10(error) against log10(h), least squares over the (up to {ORDER_POINTS}) \
         smallest stable h whose error lies between {ORDER_FLOOR:.0e} (or 100 times a computed \
         reference's own error) and {ORDER_CEILING:.0e}. `-`: fewer than 3 such points.\n"
    );
    let _ = write!(o, "| method |");
    for p in problems {
        let _ = write!(o, " {} |", p.name);
    }
    let _ = write!(o, "\n|---|");
    for _ in problems {
        let _ = write!(o, "---|");
    }
    let _ = writeln!(o);
    for m in IntegratorKind::ALL {
        let _ = write!(o, "| {} |", m.name());
        for p in problems {
            let ord = a
                .orders
                .iter()
                .find(|x| x.problem == p.name && x.method == m.name());
            let _ = match ord.and_then(|x| x.order.map(|v| (v, x.points))) {
                Some((v, n)) => write!(o, " {v:.2} ({n} pts) |"),
                None => write!(o, " - |"),
            };
        }
        let _ = writeln!(o);
    }
    let _ = writeln!(o, "\n## Stability of the explicit methods\n");
    let _ = writeln!(
        o,
        "Largest stable and smallest unstable h found by bisection on log h (to 1e-4), a run \
         of {} steps being stable when it stays inside the reference motion (criterion above); \
         scaled by the problem's rate; the smallest h of the h sweep that was unstable; and \
         the core's own estimate (`explicit_step_limit`). The seed's limit for explicit Euler \
         on x' = -k x is h < 2/k. Explicit Euler amplifies an undamped oscillation by \
         sqrt(1 + h^2 w^2) > 1 per step at every h: its \"stable\" h there is only where {} \
         steps stay under a doubling.\n",
        super::sweep::PROBE_STEPS,
        super::sweep::PROBE_STEPS
    );
    let _ = writeln!(
        o,
        "| problem | rate (1/s) | method | largest stable h | smallest unstable h | scaled | smallest unstable h of the sweep | core estimate |\n|---|---|---|---|---|---|---|---|"
    );
    for pi in &s.probes {
        let Some(p) = problems.iter().find(|p| p.name == pi.problem) else {
            continue;
        };
        let largest = pi
            .probe
            .largest_stable_h
            .map_or("none".to_string(), |h| format!("{h:.4e}"));

        let scaledh = pi
            .probe
            .largest_stable_h
            .map_or("-".to_string(), |h| scaled(p.rate, h));
        let first_unstable = s
            .rows
            .iter()
            .filter(|r| r.problem == p.name && r.method == pi.method.name())
            .filter(|r| r.sweep == Sweep::Step && !r.stable)
            .map(|r| r.h)
            .fold(None, |m: Option<f64>, h| Some(m.map_or(h, |m| m.min(h))));
        let _ = writeln!(
            o,
            "| {} | {} | {} | {} | {} | {} | {} | {} |",
            p.name,
            rate_text(p.rate),
            pi.method.name(),
            largest,
            pi.probe
                .smallest_unstable_h
                .map_or("none".to_string(), |h| format!("{h:.4e}")),
            scaledh,
            first_unstable.map_or("none".to_string(), sci),
            pi.probe.core_estimate.map_or("-".to_string(), sci)
        );
    }
    if let Some(pi) = s
        .probes
        .iter()
        .find(|pi| pi.problem == "decay-1d" && pi.method == IntegratorKind::ExplicitEuler)
    {
        if let Some(h) = pi.probe.largest_stable_h {
            let _ = writeln!(
                o,
                "\nThe seed's speed limit, measured: explicit Euler on decay-1d (k = 10) stays \
                 stable up to h = {h:.5} (first unstable: {}), against 2/k = 0.2.",
                pi.probe
                    .smallest_unstable_h
                    .map_or("none".to_string(), |u| format!("{u:.5}"))
            );
        }
    }
    let _ = writeln!(o, "\n## Cheapest method per error level\n");
    let _ = writeln!(
        o,
        "Among every stable run (both sweeps and diffsol), the one with the least time per \
         simulated second whose error is at most the level.\n"
    );
    let _ = write!(o, "| problem |");
    for l in LEVELS {
        let _ = write!(o, " error <= {l:.0e} |");
    }
    let _ = write!(o, "\n|---|");
    for _ in LEVELS {
        let _ = write!(o, "---|");
    }
    let _ = writeln!(o);
    for p in problems {
        let _ = write!(o, "| {} |", p.name);
        for l in LEVELS {
            let c = a
                .cheapest
                .iter()
                .find(|c| c.problem == p.name && c.level == l)
                .and_then(|c| c.row);
            let _ = match c.map(|i| &s.rows[i]) {
                Some(r) => write!(
                    o,
                    " {} ({}): {} s/s, error {} |",
                    r.method,
                    setting(r),
                    sci(r.cpu_per_sim_second),
                    sci(r.error)
                ),
                None => write!(o, " not reached |"),
            };
        }
        let _ = writeln!(o);
    }
    let _ = writeln!(o, "\n## Solver tolerance\n");
    let _ = writeln!(
        o,
        "The implicit methods at one frame-sized h: error / time per simulated second / linear \
         iterations per step, as the tolerance loosens.\n"
    );
    for p in problems {
        let tol_rows: Vec<&Row> = s
            .rows
            .iter()
            .filter(|r| r.problem == p.name && r.sweep == Sweep::Tolerance)
            .collect();
        let Some(first) = tol_rows.first() else {
            continue;
        };
        let _ = writeln!(o, "**{}** (h = {}):\n", p.name, sci(first.h));
        let mut tols: Vec<f64> = tol_rows.iter().map(|r| r.tolerance).collect();
        tols.sort_by(|a, b| b.total_cmp(a));
        tols.dedup();
        let methods: Vec<&str> = IntegratorKind::ALL
            .iter()
            .filter(|k| !k.is_explicit())
            .map(|k| k.name())
            .collect();
        let _ = write!(o, "| tolerance |");
        for m in &methods {
            let _ = write!(o, " {m} |");
        }
        let _ = write!(o, "\n|---|");
        for _ in &methods {
            let _ = write!(o, "---|");
        }
        let _ = writeln!(o);
        for t in tols {
            let _ = write!(o, "| {t:.0e} |");
            for m in &methods {
                let cell = tol_rows
                    .iter()
                    .find(|r| r.method == *m && r.tolerance == t)
                    .map_or("-".to_string(), |r| {
                        format!(
                            "{} / {} / {:.1}",
                            sci(r.error),
                            sci(r.cpu_per_sim_second),
                            r.linear_per_step
                        )
                    });
                let _ = write!(o, " {cell} |");
            }
            let _ = writeln!(o);
        }
        let _ = writeln!(o);
    }
    let _ = writeln!(o, "## Peer: diffsol\n");
    let _ = writeln!(
        o,
        "diffsol (adaptive BDF, and ESDIRK34) on the same first-order system, its forces written \
         from the scene values independently of Keel's effects, at relative = absolute tolerance: \
         error / time per simulated second / steps taken.\n"
    );
    for p in problems.iter().filter(|p| p.peer) {
        let _ = writeln!(o, "**{}**:\n", p.name);
        let _ = writeln!(
            o,
            "| tolerance | diffsol-bdf | diffsol-esdirk34 |\n|---|---|---|"
        );
        let mut tols: Vec<f64> = s
            .rows
            .iter()
            .filter(|r| r.problem == p.name && r.sweep == Sweep::Peer)
            .map(|r| r.tolerance)
            .collect();
        tols.sort_by(|a, b| b.total_cmp(a));
        tols.dedup();
        for t in tols {
            let _ = write!(o, "| {t:.0e} |");
            for m in ["diffsol-bdf", "diffsol-esdirk34"] {
                let cell = s
                    .rows
                    .iter()
                    .find(|r| {
                        r.problem == p.name
                            && r.sweep == Sweep::Peer
                            && r.method == m
                            && r.tolerance == t
                    })
                    .map_or("-".to_string(), |r| {
                        if r.stable {
                            format!(
                                "{} / {} / {}",
                                sci(r.error),
                                sci(r.cpu_per_sim_second),
                                r.steps
                            )
                        } else {
                            "failed".to_string()
                        }
                    });
                let _ = write!(o, " {cell} |");
            }
            let _ = writeln!(o);
        }
        let _ = writeln!(o);
    }
    let _ = writeln!(
        o,
        "**Keel against diffsol**: the cheapest run reaching each error level, among Keel's \
         fixed-step runs (any method; the implicit ones alone) and diffsol's; time per \
         simulated second.\n"
    );
    let _ = writeln!(
        o,
        "| problem | error <= | Keel, any | Keel, implicit | diffsol | fastest |\n|---|---|---|---|---|---|"
    );
    for p in problems.iter().filter(|p| p.peer) {
        for l in LEVELS {
            let best = |keep: &dyn Fn(&Row) -> bool| {
                s.rows
                    .iter()
                    .filter(|r| r.problem == p.name && r.stable && r.error <= l && keep(r))
                    .min_by(|a, b| a.cpu_per_sim_second.total_cmp(&b.cpu_per_sim_second))
            };
            let any = best(&|r| r.sweep != Sweep::Peer);
            let implicit = best(&|r| {
                r.sweep != Sweep::Peer
                    && IntegratorKind::parse(&r.method).is_some_and(|k| !k.is_explicit())
            });
            let peer = best(&|r| r.sweep == Sweep::Peer);
            let cell = |r: Option<&Row>| {
                r.map_or("not reached".to_string(), |r| {
                    format!(
                        "{} ({}): {}",
                        r.method,
                        setting(r),
                        sci(r.cpu_per_sim_second)
                    )
                })
            };
            let fastest = [any, peer]
                .into_iter()
                .flatten()
                .min_by(|a, b| a.cpu_per_sim_second.total_cmp(&b.cpu_per_sim_second))
                .map_or("-".to_string(), |r| {
                    if r.sweep == Sweep::Peer {
                        "diffsol".to_string()
                    } else {
                        "Keel".to_string()
                    }
                });
            let _ = writeln!(
                o,
                "| {} | {l:.0e} | {} | {} | {} | {fastest} |",
                p.name,
                cell(any),
                cell(implicit),
                cell(peer)
            );
        }
    }
    let _ = writeln!(o);
    let _ = writeln!(o, "## Unstable runs\n");
    let _ = writeln!(
        o,
        "Runs of the h sweep counted unstable (not plotted): the range of h per method.\n"
    );
    let _ = writeln!(
        o,
        "| problem | method | unstable runs | h range |\n|---|---|---|---|"
    );
    let mut any = false;
    for p in problems {
        for m in IntegratorKind::ALL {
            let hs: Vec<f64> = s
                .rows
                .iter()
                .filter(|r| r.problem == p.name && r.method == m.name() && r.sweep != Sweep::Peer)
                .filter(|r| !r.stable)
                .map(|r| r.h)
                .collect();
            if hs.is_empty() {
                continue;
            }
            any = true;
            let lo = hs.iter().cloned().fold(f64::INFINITY, f64::min);
            let hi = hs.iter().cloned().fold(0.0, f64::max);
            let _ = writeln!(
                o,
                "| {} | {} | {} | {} .. {} |",
                p.name,
                m.name(),
                hs.len(),
                sci(lo),
                sci(hi)
            );
        }
    }
    if !any {
        let _ = writeln!(o, "| - | - | 0 | - |");
    }
    adaptive_section(&mut o, problems, s);
    stiff_section(&mut o, problems, s);
    estimator_section(&mut o, s);
    let _ = writeln!(o, "\n## Regenerate\n");
    let _ = writeln!(
        o,
        "`cargo run --release -p keel-study -- accuracy` (`--out DIR` to write elsewhere; \
         `--quick`, a reduced sweep, and `--problem NAME`, a subset, need it)."
    );
    std::fs::write(path, o).map_err(|e| format!("{}: {e}", path.display()))
}

/// The cheapest stable run of `problem` reaching `level` among the rows `keep` lets through.
fn cheapest<'a>(
    s: &'a Summary,
    problem: &str,
    level: f64,
    keep: &dyn Fn(&Row) -> bool,
) -> Option<&'a Row> {
    s.rows
        .iter()
        .filter(|r| r.problem == problem && r.stable && r.error <= level && keep(r))
        .min_by(|a, b| a.cpu_per_sim_second.total_cmp(&b.cpu_per_sim_second))
}

fn is_implicit(r: &Row) -> bool {
    r.sweep != Sweep::Peer && IntegratorKind::parse(&r.method).is_some_and(|k| !k.is_explicit())
}

fn is_explicit(r: &Row) -> bool {
    r.sweep != Sweep::Peer && IntegratorKind::parse(&r.method).is_some_and(|k| k.is_explicit())
}

/// The stiff problems: names that say so.
fn stiff(p: &Problem) -> bool {
    p.description.starts_with("stiff")
}

/// The targets, each stated as met or not, by how much, from the tables below.
fn targets(o: &mut String, problems: &[Problem], s: &Summary) {
    let _ = writeln!(o, "## Targets (issue 13), from this run\n");
    // Against diffsol: <= 1x at 1e-2, <= 2x at 1e-4, <= 3x at 1e-6.
    let goals = [(1e-2, 1.0), (1e-4, 2.0), (1e-6, 3.0)];
    for p in problems.iter().filter(|p| p.peer) {
        let mut parts = Vec::new();
        for (l, goal) in goals {
            let keel = cheapest(s, p.name, l, &is_implicit);
            let peer = cheapest(s, p.name, l, &|r| r.sweep == Sweep::Peer);
            parts.push(match (keel, peer) {
                (Some(k), Some(d)) => {
                    let x = k.cpu_per_sim_second / d.cpu_per_sim_second;
                    format!(
                        "{x:.1}x at {l:.0e} (goal <= {goal}x: {}; {} {})",
                        if x <= goal { "met" } else { "not met" },
                        k.method,
                        setting(k)
                    )
                }
                (None, _) => format!("at {l:.0e} Keel's implicit runs do not reach it (not met)"),
                (_, None) => format!("at {l:.0e} diffsol does not reach it"),
            });
        }
        let _ = writeln!(
            o,
            "- {}: Keel's best implicit run (fixed h or adaptive) over diffsol's best: {}.",
            p.name,
            parts.join("; ")
        );
    }
    for p in problems.iter().filter(|p| stiff(p)) {
        let mut parts = Vec::new();
        for l in [1e-2, 1e-4] {
            let imp = cheapest(s, p.name, l, &is_implicit);
            let exp = cheapest(s, p.name, l, &is_explicit);
            parts.push(match (imp, exp) {
                (Some(i), Some(e)) => {
                    let x = e.cpu_per_sim_second / i.cpu_per_sim_second;
                    format!(
                        "at {l:.0e} the best explicit run costs {x:.1}x the best implicit one ({}: {} {} against {} {}; {})",
                        if x > 1.0 { "met" } else { "not met" },
                        i.method,
                        setting(i),
                        e.method,
                        setting(e),
                        if x > 1.0 { "implicit cheaper" } else { "explicit cheaper" }
                    )
                }
                (Some(i), None) => format!(
                    "at {l:.0e} no explicit run reaches it, the best implicit does ({} {}: met)",
                    i.method,
                    setting(i)
                ),
                (None, Some(e)) => format!(
                    "at {l:.0e} no implicit run reaches it, {} {} does (not met)",
                    e.method,
                    setting(e)
                ),
                (None, None) => format!("at {l:.0e} no run reaches it"),
            });
        }
        let _ = writeln!(o, "- {} (stiff): {}.", p.name, parts.join("; "));
    }
    // Orders of the new methods within 10% of theory on the closed-form problems.
    for (m, theory) in [
        (IntegratorKind::Ros34pw2, 3.0),
        (IntegratorKind::Rodas4, 4.0),
    ] {
        let orders: Vec<(String, f64)> = problems
            .iter()
            .filter(|p| p.smooth)
            .filter_map(|p| {
                s.analysis
                    .order(p.name, m.name())
                    .map(|q| (p.name.to_string(), q))
            })
            .collect();
        if orders.is_empty() {
            let _ = writeln!(
                o,
                "- {} observed order: no problem had 3 usable points.",
                m.name()
            );
            continue;
        }
        let off: Vec<String> = orders
            .iter()
            .filter(|(_, q)| (q - theory).abs() > 0.1 * theory)
            .map(|(p, q)| format!("{p} {q:.2}"))
            .collect();
        let _ = writeln!(
            o,
            "- {} observed order (theory {theory}): {} ({}).",
            m.name(),
            orders
                .iter()
                .map(|(p, q)| format!("{p} {q:.2}"))
                .collect::<Vec<_>>()
                .join(", "),
            if off.is_empty() {
                "within 10% everywhere: met".to_string()
            } else {
                format!("not within 10% on {}: not met", off.join(", "))
            }
        );
    }
    let within: Vec<String> = s
        .estimator
        .iter()
        .map(|c| {
            let ok = c.median.is_finite() && c.median <= 3.0 && c.median >= 1.0 / 3.0;
            format!(
                "{}{} {:.2} ({})",
                c.method.name(),
                if c.estimate == keel_sim::Estimate::Doubling {
                    " with doubling"
                } else {
                    ""
                },
                c.median,
                if ok { "met" } else { "not met" }
            )
        })
        .collect();
    let _ = writeln!(
        o,
        "- The estimate within 3x of the true local error for the median sample (estimated / true): {}.",
        within.join(", ")
    );
    let _ = writeln!(
        o,
        "- Measured apart, with the real server: the budgeted tick, achieved estimate against step budget on scenes/cloth.toml and cloth-100 at 60 Hz, and its 60 s run with a drag ([budget.md](budget.md): `sh docs/accuracy/budget.sh`, `sh docs/accuracy/budget60.sh`)."
    );
    match &s.stiff_cloth {
        Some(f) => {
            let _ = writeln!(
                o,
                "- The stiff cloth, {} (`keel-study stiff-cloth`; {}; {} runs in {:.0} s, stiff-cloth.csv): {}. Why the implicit runs lose here: the problem is stiff by a small factor only. rk4's stable step (h w < 2.8) takes about 570 steps to T, while the implicit methods need about 100 for error 1e-2 (rodas4: 62 adaptive steps end at 2.6e-2, 97 at 2.7e-3; below, the Rosenbrock methods at fixed h >= T/64 end far off and implicit Euler, first order, at 3.8e-2 with 256 steps), and an implicit step on 1024 particles costs 20 to 30 rk4 steps (one assembly, one multigrid setup, four or six solves). At 1e-4 the error at T counts the stretch springs' vibration, which the fall excites (m g / k = 1e-6 m a spring, a few 1e-3 m/s a particle: over 1024 particles an estimated 1e-3 of the error's scale) and which is still there at T: a method that damps it is out at 1e-4, so every method has to resolve it, at h w of about 1, where rk4 already steps for stability (study/src/stiff_cloth.rs, docs/accuracy/update.md).\n",
                f.description,
                f.reference,
                f.rows.len(),
                f.seconds,
                f.lines().join("; ")
            );
        }
        None => {
            let _ = writeln!(
                o,
                "- The stiff cloth (32 x 32, stretch 1e4 N/m): not in this run (`--quick` or a subset); `keel-study stiff-cloth`.\n"
            );
        }
    }
}

/// Keel's adaptive runs: for each problem and method, the error and the steps at each
/// tolerance.
fn adaptive_section(o: &mut String, problems: &[Problem], s: &Summary) {
    let tols: Vec<f64> = {
        let mut t: Vec<f64> = s
            .rows
            .iter()
            .filter(|r| r.sweep == Sweep::Adaptive)
            .map(|r| r.tolerance)
            .collect();
        t.sort_by(|a, b| b.total_cmp(a));
        t.dedup();
        t
    };
    if tols.is_empty() {
        return;
    }
    let _ = writeln!(o, "## Adaptive runs\n");
    let _ = writeln!(
        o,
        "Every method with `simulate --adaptive`'s controller at rtol = atol = tol: the error at T (relative, as above) and the accepted steps; `unstable` as defined under Method.\n"
    );
    let head: Vec<String> = tols.iter().map(|t| format!("tol {t:.0e}")).collect();
    let _ = writeln!(
        o,
        "| problem | method | {} |\n|---|---|{}",
        head.join(" | "),
        "---|".repeat(tols.len())
    );
    for p in problems {
        for m in IntegratorKind::ALL {
            let cells: Vec<String> = tols
                .iter()
                .map(|t| {
                    s.rows
                        .iter()
                        .find(|r| {
                            r.problem == p.name
                                && r.method == m.name()
                                && r.sweep == Sweep::Adaptive
                                && r.tolerance == *t
                        })
                        .map_or("-".to_string(), |r| {
                            if r.stable {
                                format!("{} ({})", sci(r.error), r.steps)
                            } else {
                                format!("unstable ({})", r.steps)
                            }
                        })
                })
                .collect();
            let _ = writeln!(o, "| {} | {} | {} |", p.name, m.name(), cells.join(" | "));
        }
    }
    let _ = writeln!(o);
}

/// The stiff problems: the cheapest implicit and explicit runs at each level.
fn stiff_section(o: &mut String, problems: &[Problem], s: &Summary) {
    let _ = writeln!(o, "## Stiff problems\n");
    let _ = writeln!(
        o,
        "The cheapest stable run (fixed h or adaptive) reaching each error level, implicit and explicit, in time per simulated second; the explicit methods pay for stability there, not for accuracy.\n"
    );
    let _ = writeln!(
        o,
        "| problem | error <= | best implicit | best explicit | explicit / implicit |\n|---|---|---|---|---|"
    );
    for p in problems.iter().filter(|p| stiff(p)) {
        for l in LEVELS {
            let imp = cheapest(s, p.name, l, &is_implicit);
            let exp = cheapest(s, p.name, l, &is_explicit);
            let cell = |r: Option<&Row>| {
                r.map_or("not reached".to_string(), |r| {
                    format!(
                        "{} ({}): {}",
                        r.method,
                        setting(r),
                        sci(r.cpu_per_sim_second)
                    )
                })
            };
            let ratio = match (imp, exp) {
                (Some(i), Some(e)) => {
                    format!("{:.1}x", e.cpu_per_sim_second / i.cpu_per_sim_second)
                }
                _ => "-".to_string(),
            };
            let _ = writeln!(
                o,
                "| {} | {l:.0e} | {} | {} | {ratio} |",
                p.name,
                cell(imp),
                cell(exp)
            );
        }
    }
    let _ = writeln!(o);
}

/// The estimator check's table.
fn estimator_section(o: &mut String, s: &Summary) {
    let _ = writeln!(o, "## The estimator check\n");
    let _ = writeln!(
        o,
        "One step of h = T/n (n = {:?}) from the exact state at {} times t0 in [h, T - h] on each problem with a closed form (decay-1d, the two oscillators, particle-on-line; bdf2 given the exact state at t0 - h as its history): the step's `error_estimate` over the weighted RMS norm of its true local error y1 - y(t0 + h), both with atol = 1e-6, rtol = 1e-3 (study/src/estimator.rs); samples whose true error norm is under {:.0e} (rounding) left out. Target: the median within 3x.\n",
        super::estimator::STEPS,
        super::estimator::STARTS,
        super::estimator::FLOOR
    );
    let _ = write!(o, "{}", super::estimator::table(&s.estimator));
    let _ = writeln!(
        o,
        "\nWhy rk4, ros34pw2 and rodas4 miss it with the embedded estimate: their estimate is the error of the embedded lower-order solution, while the step keeps the higher-order one, so estimated / true grows as h shrinks (like h^(q - p)); the spread of the 5-95% range is that growth over the three h. On these smooth problems the estimate stays an upper bound (the controller takes smaller steps than it needs, never larger); that holds as h -> 0, not at every state: on the spring chain's first step from rest rk4's estimate fell 1160x below its true local error (`cargo test -p keel-sim --test accuracy rk4s_embedded -- --nocapture`). With `integrator.estimate = \"doubling\"` (the rows `doubling`) the step of h is two kept steps of h/2 and one whole step, and Richardson's formula estimates the kept solution's own error, at 1.5x the work of the half steps. The ratio by h on the oscillator: `cargo test -p keel-sim --test accuracy estimate_over_true -- --nocapture`."
    );
}
