//! The experiments' SVG figures, drawn by `swab_host::charts`.

use super::centroid::CentroidStudy;
use super::observables::ObservableRow;
use super::tracking::{TrackingTrace, TRACKED};
use super::ExperimentError;
use std::path::{Path, PathBuf};
pub use swab_host::charts::span;
use swab_host::charts::{write_svg, Chart, ChartError, Layer, LegendAt, BLACK, BLUE, GREEN, MAGENTA, RED};

fn write(chart: &Chart, path: &Path) -> Result<(), ExperimentError> {
    write_svg(chart, path).map_err(|e: ChartError| ExperimentError::Plot {
        path: path.display().to_string(),
        message: e.to_string(),
    })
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
        let mine: Vec<&TrackingTrace> = traces.iter().filter(|t| t.case == case).collect();
        let t_max = mine.iter().flat_map(|t| t.samples.last().map(|s| s.0)).fold(0.1, f64::max);
        let (lo, hi) = span(mine.iter().flat_map(|t| t.samples.iter().flat_map(|s| [s.1, s.2])));
        let mut chart = Chart::new(
            format!("Force tracking, {} {} Hz", case.shape.name(), case.hz),
            (900, 500),
            0.0..t_max,
            lo..hi,
        )
        .axes("time in tracking (s)", "FSR force (N)")
        .legend(LegendAt::UpperRight);
        if let Some(first) = mine.first() {
            chart = chart.layer(
                Layer::line(first.samples.iter().map(|s| (s.0, s.2)), BLACK).width(2).labelled("reference"),
            );
        }
        for (controller, colour) in TRACKED.iter().zip([RED, BLUE, GREEN, MAGENTA]) {
            if let Some(t) = mine.iter().find(|t| t.controller == *controller) {
                chart = chart
                    .layer(Layer::line(t.samples.iter().map(|s| (s.0, s.1)), colour).labelled(*controller));
            }
        }
        write(&chart, &path)?;
        files.push(path);
    }
    Ok(files)
}

/// Held-out R^2 (n-step) per lifting, as points: `observables_r2.svg`.
pub fn observables_plot(rows: &[ObservableRow], dir: &Path) -> Result<Vec<PathBuf>, ExperimentError> {
    let path = dir.join("observables_r2.svg");
    let (lo, _) = span(rows.iter().map(|r| r.r2));
    let lo = lo.clamp(-1.0, 0.99);
    let n = rows.len().max(1);
    let mut chart =
        Chart::new("Observables: held-out n-step force R^2", (900, 450), -0.5..(n as f64 - 0.5), lo..1.0)
            .layer(Layer::Dots {
                points: rows.iter().enumerate().map(|(i, r)| (i as f64, r.r2.max(lo))).collect(),
                radius: 6,
                colour: BLUE,
            })
            .layer(Layer::line([(-0.5, 0.96), (n as f64 - 0.5, 0.96)], RED));
    chart.y_desc = Some("R^2".into());
    chart.x_categories = Some(rows.iter().map(|r| r.method.clone()).collect());
    write(&chart, &path)?;
    Ok(vec![path])
}

/// Centroid error over the zigzag, regulation off and on: `centroid_error.svg`.
pub fn centroid_plot(study: &CentroidStudy, dir: &Path) -> Result<Vec<PathBuf>, ExperimentError> {
    let path = dir.join("centroid_error.svg");
    let t_max = study.series.iter().flat_map(|s| s.last().map(|p| p.0)).fold(0.1, f64::max);
    let (_, hi) = span(study.series.iter().flat_map(|s| s.iter().map(|p| p.1)));
    let mut chart =
        Chart::new("Centroid error D over the zigzag (SA-KLQR)", (900, 450), 0.0..t_max, 0.0..hi.max(1.0))
            .axes("time in tracking (s)", "D (cm)")
            .legend(LegendAt::UpperRight);
    for (series, (name, colour)) in study.series.iter().zip([("standard", BLUE), ("regulated", RED)]) {
        chart = chart.layer(Layer::line(series.iter().copied(), colour).labelled(name));
    }
    write(&chart, &path)?;
    Ok(vec![path])
}
