//! The report's SVG plots (plotters, SVG backend into a string, inlined into the HTML).

use super::ReportError;
use plotters::prelude::*;
use swab_agent::experiments::plots::span;

fn perr(what: &str) -> impl Fn(&dyn std::fmt::Display) -> ReportError + '_ {
    move |e| ReportError::Plot { what: what.to_string(), message: e.to_string() }
}

/// A perceptually ordered dark-blue to yellow ramp (viridis anchors), v in 0..1.
fn ramp(v: f64) -> RGBColor {
    const A: [(u8, u8, u8); 5] = [(68, 1, 84), (59, 82, 139), (33, 145, 140), (94, 201, 98), (253, 231, 37)];
    let v = if v.is_finite() { v.clamp(0.0, 1.0) } else { 0.0 };
    let x = v * (A.len() - 1) as f64;
    let i = (x.floor() as usize).min(A.len() - 2);
    let f = x - i as f64;
    let mix = |a: u8, b: u8| (a as f64 + (b as f64 - a as f64) * f).round() as u8;
    RGBColor(mix(A[i].0, A[i + 1].0), mix(A[i].1, A[i + 1].1), mix(A[i].2, A[i + 1].2))
}

/// 16x16 heat map of `dose[row][col]` (row = pad y, drawn upwards; col = pad x), normalised to its maximum.
pub(super) fn heat_map(title: &str, dose: &[[f64; 16]; 16]) -> Result<String, ReportError> {
    let err = perr(title);
    let max = dose.iter().flatten().copied().fold(0.0, f64::max);
    let covered = dose.iter().flatten().filter(|v| **v > 0.0).count();
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (460, 440)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(format!("{title} ({covered}/256 cells touched)"), ("sans-serif", 16))
            .margin(10)
            .x_label_area_size(35)
            .y_label_area_size(40)
            .build_cartesian_2d(0.0..100.0, 0.0..100.0)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .disable_mesh()
            .x_desc("site x (mm)")
            .y_desc("site y (mm)")
            .draw()
            .map_err(|e| err(&e))?;
        let cell = 100.0 / 16.0;
        chart
            .draw_series(dose.iter().enumerate().flat_map(|(r, row)| {
                row.iter().enumerate().map(move |(c, v)| {
                    let colour = if max > 0.0 { ramp(v / max) } else { ramp(0.0) };
                    Rectangle::new(
                        [(c as f64 * cell, r as f64 * cell), ((c + 1) as f64 * cell, (r + 1) as f64 * cell)],
                        colour.filled(),
                    )
                })
            }))
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    Ok(svg)
}

/// Measured force and reference over the swab, with the tracking phase shaded.
pub(super) fn force_tracking(
    title: &str,
    samples: &[(f64, f64, f64)],
    track: &Option<(f64, f64)>,
) -> Result<String, ReportError> {
    let err = perr(title);
    let t_max = samples.last().map(|s| s.0).unwrap_or(0.0).max(0.1);
    let (lo, hi) = span(samples.iter().flat_map(|s| [s.1, s.2]));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 400)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(0.0..t_max, lo..hi)
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc("time since swab start (s)")
            .y_desc("FSR force (N)")
            .draw()
            .map_err(|e| err(&e))?;
        if let Some((a, b)) = track {
            chart
                .draw_series(std::iter::once(Rectangle::new(
                    [(*a, lo), (*b, hi)],
                    RGBColor(230, 240, 255).filled(),
                )))
                .map_err(|e| err(&e))?;
        }
        chart
            .draw_series(LineSeries::new(samples.iter().map(|s| (s.0, s.2)), BLACK.stroke_width(2)))
            .map_err(|e| err(&e))?
            .label("reference")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], BLACK));
        chart
            .draw_series(LineSeries::new(samples.iter().map(|s| (s.0, s.1)), RED))
            .map_err(|e| err(&e))?
            .label("measured")
            .legend(|(x, y)| PathElement::new([(x, y), (x + 20, y)], RED));
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(SeriesLabelPosition::UpperRight)
            .draw()
            .map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    Ok(svg)
}

/// Centroid error D (mm) over time.
pub(super) fn centroid_error(title: &str, samples: &[(f64, f64)]) -> Result<String, ReportError> {
    let err = perr(title);
    let (t0, t1) = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) if b.0 > a.0 => (a.0, b.0),
        (Some(a), _) => (a.0, a.0 + 1.0),
        _ => (0.0, 1.0),
    };
    let (_, hi) = span(samples.iter().map(|s| s.1));
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, (720, 300)).into_drawing_area();
        root.fill(&WHITE).map_err(|e| err(&e))?;
        let caption =
            if samples.is_empty() { format!("{title}: no pad contact recorded") } else { title.to_string() };
        let mut chart = ChartBuilder::on(&root)
            .caption(caption, ("sans-serif", 18))
            .margin(10)
            .x_label_area_size(40)
            .y_label_area_size(50)
            .build_cartesian_2d(t0..t1, 0.0..hi.max(0.1))
            .map_err(|e| err(&e))?;
        chart
            .configure_mesh()
            .x_desc("time since swab start (s)")
            .y_desc("D (mm)")
            .draw()
            .map_err(|e| err(&e))?;
        chart.draw_series(LineSeries::new(samples.iter().copied(), BLUE)).map_err(|e| err(&e))?;
        root.present().map_err(|e| err(&e))?;
    }
    Ok(svg)
}
