//! SVG plots of the experiments (plotters, SVG backend).

use super::centroid::CentroidStudy;
use super::observables::ObservableRow;
use super::tracking::{TrackingTrace, TRACKED};
use super::ExperimentError;
use plotters::prelude::*;
use std::path::{Path, PathBuf};

fn perr(path: &Path) -> impl Fn(&dyn std::fmt::Display) -> ExperimentError {
    let path = path.display().to_string();
    move |e| ExperimentError::Plot { path: path.clone(), message: e.to_string() }
}

/// An axis range over the finite values with 5 % padding; a single value gets +-1, none gets 0..1
/// (shared by the experiments' plots and the coordinator's round reports).
pub fn span(values: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = values
        .filter(|v| v.is_finite())
        .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| (a.min(v), b.max(v)));
    if lo.is_finite() && hi > lo {
        let pad = 0.05 * (hi - lo);
        (lo - pad, hi + pad)
    } else if lo.is_finite() {
        (lo - 1.0, lo + 1.0)
    } else {
        (0.0, 1.0)
    }
}

/// One plot per tracking case: measured force of every controller against the reference.
/// Files: `tracking_<shape>_<hz>hz.svg`.
pub fn tracking_plots(traces: &[TrackingTrace], dir: &Path) -> Result<Vec<PathBuf>, ExperimentError> {
    let mut files = Vec::new();
    let mut cases = Vec::new();
    for t in traces {
        if !cases.contains(&t.case) {
            cases.push(t.case);
        }
    }
    for case in cases {
        let path = dir.join(format!("tracking_{}_{}hz.svg", case.shape.name(), case.hz));
        let err = perr(&path);
        let mine: Vec<&TrackingTrace> = traces.iter().filter(|t| t.case == case).collect();
        let t_max = mine.iter().flat_map(|t| t.samples.last().map(|s| s.0)).fold(0.1, f64::max);
        let (lo, hi) = span(mine.iter().flat_map(|t| t.samples.iter().flat_map(|s| [s.1, s.2])));
        let root = SVGBackend::new(&path, (900, 500)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("Force tracking, {} {} Hz", case.shape.name(), case.hz), ("sans-serif", 22))
            .margin(12)
            .x_label_area_size(45)
            .y_label_area_size(55)
            .build_cartesian_2d(0.0..t_max, lo..hi)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc("time in tracking (s)")
            .y_desc("FSR force (N)")
            .draw()
            .map_err(|e| err(&e))?;
        if let Some(first) = mine.first() {
            chart
                .draw_series(LineSeries::new(first.samples.iter().map(|s| (s.0, s.2)), BLACK.stroke_width(2)))
                .map_err(|e| err(&e))?
                .label("reference")
                .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
        }
        for (controller, colour) in TRACKED.iter().zip([RED, BLUE, GREEN, MAGENTA]) {
            if let Some(t) = mine.iter().find(|t| t.controller == *controller) {
                chart
                    .draw_series(LineSeries::new(t.samples.iter().map(|s| (s.0, s.1)), colour))
                    .map_err(|e| err(&e))?
                    .label(*controller)
                    .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
            }
        }
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
        drop(chart);
        drop(root);
        files.push(path);
    }
    Ok(files)
}

/// Held-out R^2 (n-step) per lifting, as points: `observables_r2.svg`.
pub fn observables_plot(rows: &[ObservableRow], dir: &Path) -> Result<Vec<PathBuf>, ExperimentError> {
    let path = dir.join("observables_r2.svg");
    let err = perr(&path);
    let (lo, _) = span(rows.iter().map(|r| r.r2));
    let lo = lo.clamp(-1.0, 0.99);
    let root = SVGBackend::new(&path, (900, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let n = rows.len().max(1);
    let mut chart = ChartBuilder::on(&root)
        .caption("Observables: held-out n-step force R^2", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(-0.5..(n as f64 - 0.5), lo..1.0)
        .map_err(|e| err(&e))?;
    let names: Vec<String> = rows.iter().map(|r| r.method.clone()).collect();
    chart
        .configure_mesh()
        .x_labels(n)
        .x_label_formatter(&|x| {
            let i = x.round();
            if (x - i).abs() < 1e-6 && i >= 0.0 {
                names.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        })
        .y_desc("R^2")
        .draw()
        .map_err(|e| err(&e))?;
    chart
        .draw_series(
            rows.iter().enumerate().map(|(i, r)| Circle::new((i as f64, r.r2.max(lo)), 6, BLUE.filled())),
        )
        .map_err(|e| err(&e))?;
    chart.draw_series(LineSeries::new([(-0.5, 0.96), (n as f64 - 0.5, 0.96)], RED)).map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    drop(chart);
    drop(root);
    Ok(vec![path])
}

/// Centroid error over the zigzag, regulation off and on: `centroid_error.svg`.
pub fn centroid_plot(study: &CentroidStudy, dir: &Path) -> Result<Vec<PathBuf>, ExperimentError> {
    let path = dir.join("centroid_error.svg");
    let err = perr(&path);
    let t_max = study.series.iter().flat_map(|s| s.last().map(|p| p.0)).fold(0.1, f64::max);
    let (_, hi) = span(study.series.iter().flat_map(|s| s.iter().map(|p| p.1)));
    let root = SVGBackend::new(&path, (900, 450)).into_drawing_area();
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(&root)
        .caption("Centroid error D over the zigzag (SA-KLQR)", ("sans-serif", 22))
        .margin(12)
        .x_label_area_size(45)
        .y_label_area_size(55)
        .build_cartesian_2d(0.0..t_max, 0.0..hi.max(1.0))
        .map_err(|e| err(&e))?;
    chart.configure_mesh().x_desc("time in tracking (s)").y_desc("D (cm)").draw().map_err(|e| err(&e))?;
    for (series, (name, colour)) in study.series.iter().zip([("standard", BLUE), ("regulated", RED)]) {
        chart
            .draw_series(LineSeries::new(series.iter().copied(), colour))
            .map_err(|e| err(&e))?
            .label(name)
            .legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
    }
    chart
        .configure_series_labels()
        .background_style(WHITE.mix(0.8))
        .border_style(BLACK)
        .position(SeriesLabelPosition::UpperRight)
        .draw()
        .map_err(|e| err(&e))?;
    root.present().map_err(|e| err(&e))?;
    drop(chart);
    drop(root);
    Ok(vec![path])
}
