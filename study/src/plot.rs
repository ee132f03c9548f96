//! work-precision.svg: one log-log panel per problem, error at T against time per simulated
//! second. Lines: Keel's h sweeps; crosses: the implicit methods' tolerance sweep; dashed:
//! diffsol. Unstable runs are left out.

use std::path::Path;

use plotters::backend::SVGBackend;
use plotters::prelude::*;

use super::problems::Problem;
use super::sweep::{Row, Sweep};
use keel_sim::IntegratorKind;

const PEERS: [&str; 2] = ["diffsol-bdf", "diffsol-esdirk34"];

fn colour(method: &str) -> RGBColor {
    match method {
        "explicit-euler" => RGBColor(214, 39, 40),
        "symplectic-euler" => RGBColor(255, 127, 14),
        "rk4" => RGBColor(31, 119, 180),
        "implicit-euler" => RGBColor(44, 160, 44),
        "implicit-newton" => RGBColor(23, 190, 207),
        "bdf2" => RGBColor(0, 0, 0),
        "diffsol-bdf" => RGBColor(148, 103, 189),
        _ => RGBColor(227, 119, 194),
    }
}

fn plottable(r: &Row) -> bool {
    r.stable
        && r.error.is_finite()
        && r.error > 0.0
        && r.cpu_per_sim_second.is_finite()
        && r.cpu_per_sim_second > 0.0
}

/// Round a positive range out to whole decades, for log axes.
fn decades(lo: f64, hi: f64) -> (f64, f64) {
    let lo = 10f64.powf(lo.log10().floor());
    let hi = 10f64.powf(hi.log10().ceil());
    if hi > lo {
        (lo, hi)
    } else {
        (lo, lo * 10.0)
    }
}

pub fn work_precision(path: &Path, problems: &[Problem], rows: &[Row]) -> Result<(), String> {
    draw(path, problems, rows).map_err(|e| format!("{}: {e}", path.display()))
}

fn draw(path: &Path, problems: &[Problem], rows: &[Row]) -> Result<(), Box<dyn std::error::Error>> {
    let cols = 2;
    let nrows = problems.len().div_ceil(cols).max(1);
    let root = SVGBackend::new(path, (1300, 80 + 460 * nrows as u32)).into_drawing_area();
    root.fill(&WHITE)?;
    let (title, body) = root.split_vertically(60);
    title.titled(
        "Work-precision: relative error at T against time per simulated second",
        ("sans-serif", 24),
    )?;
    let panels = body.split_evenly((nrows, cols));
    for (panel, p) in panels.iter().zip(problems) {
        let mine: Vec<&Row> = rows
            .iter()
            .filter(|r| r.problem == p.name && plottable(r))
            .collect();
        if mine.is_empty() {
            panel.titled(&format!("{}: no stable run", p.name), ("sans-serif", 18))?;
            continue;
        }
        let (xlo, xhi) = mine.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), r| {
            (lo.min(r.cpu_per_sim_second), hi.max(r.cpu_per_sim_second))
        });
        let (ylo, yhi) = mine.iter().fold((f64::INFINITY, 0.0f64), |(lo, hi), r| {
            (lo.min(r.error), hi.max(r.error))
        });
        let (xlo, xhi) = decades(xlo, xhi);
        // Errors below 1e-14 are rounding: clamp the axis there.
        let (ylo, yhi) = decades(ylo.max(1e-14), yhi.max(1e-13));
        let mut chart = ChartBuilder::on(panel)
            .caption(
                format!("{} (T = {} s)", p.name, p.end_time),
                ("sans-serif", 18),
            )
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d((xlo..xhi).log_scale(), (ylo..yhi).log_scale())?;
        chart
            .configure_mesh()
            .x_desc("CPU s per simulated s")
            .y_desc("error at T")
            .x_label_formatter(&|v| format!("{v:.0e}"))
            .y_label_formatter(&|v| format!("{v:.0e}"))
            .light_line_style(WHITE.mix(0.0))
            .draw()?;
        let clamp = |r: &Row| (r.cpu_per_sim_second, r.error.max(ylo));
        // Lines follow the sweep (h, or the tolerance, decreasing), not the noisy time axis.
        let in_order = |rs: &mut Vec<&Row>| {
            rs.sort_by(|a, b| {
                b.h.total_cmp(&a.h)
                    .then(b.tolerance.total_cmp(&a.tolerance))
            })
        };
        for m in IntegratorKind::ALL {
            let c = colour(m.name());
            let mut sel: Vec<&Row> = mine
                .iter()
                .copied()
                .filter(|r| r.method == m.name() && r.sweep == Sweep::Step)
                .collect();
            in_order(&mut sel);
            let line: Vec<(f64, f64)> = sel.iter().map(|r| clamp(r)).collect();
            if !line.is_empty() {
                chart
                    .draw_series(LineSeries::new(line.clone(), c.stroke_width(2)))?
                    .label(m.name())
                    .legend(move |(x, y)| {
                        PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                    });
                chart.draw_series(line.iter().map(|&pt| Circle::new(pt, 3, c.filled())))?;
            }
            let tol: Vec<(f64, f64)> = mine
                .iter()
                .filter(|r| r.method == m.name() && r.sweep == Sweep::Tolerance)
                .map(|r| clamp(r))
                .collect();
            chart.draw_series(tol.iter().map(|&pt| Cross::new(pt, 5, c.stroke_width(2))))?;
            // Keel's adaptive runs: a dotted line over the tolerance, square markers.
            let mut ad: Vec<&Row> = mine
                .iter()
                .copied()
                .filter(|r| r.method == m.name() && r.sweep == Sweep::Adaptive)
                .collect();
            ad.sort_by(|a, b| b.tolerance.total_cmp(&a.tolerance));
            let ad: Vec<(f64, f64)> = ad.iter().map(|r| clamp(r)).collect();
            if !ad.is_empty() {
                chart.draw_series(DashedLineSeries::new(ad.clone(), 3, 3, c.stroke_width(1)))?;
                chart.draw_series(
                    ad.iter()
                        .map(|&(x, y)| Rectangle::new([(x, y), (x, y)], c.stroke_width(5))),
                )?;
            }
        }
        for m in PEERS {
            let c = colour(m);
            let mut sel: Vec<&Row> = mine
                .iter()
                .copied()
                .filter(|r| r.method == m && r.sweep == Sweep::Peer)
                .collect();
            sel.sort_by(|a, b| b.tolerance.total_cmp(&a.tolerance));
            let line: Vec<(f64, f64)> = sel.iter().map(|r| clamp(r)).collect();
            if line.is_empty() {
                continue;
            }
            chart
                .draw_series(DashedLineSeries::new(line.clone(), 8, 5, c.stroke_width(2)))?
                .label(m)
                .legend(move |(x, y)| {
                    PathElement::new(vec![(x, y), (x + 20, y)], c.stroke_width(2))
                });
            chart.draw_series(
                line.iter()
                    .map(|&pt| TriangleMarker::new(pt, 4, c.filled())),
            )?;
        }
        chart
            .configure_series_labels()
            .position(SeriesLabelPosition::LowerLeft)
            .border_style(BLACK)
            .background_style(WHITE.mix(0.85))
            .label_font(("sans-serif", 12))
            .draw()?;
    }
    root.present()?;
    Ok(())
}
