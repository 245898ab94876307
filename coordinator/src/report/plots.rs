//! The report's SVG plots (drawn by `swab_host::charts` into strings, inlined into the HTML).

use super::ReportError;
use swab_host::charts::{render_svg, span, Chart, Layer, LegendAt, RGBColor, BLACK, BLUE, RED};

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
    let max = dose.iter().flatten().copied().fold(0.0, f64::max);
    let covered = dose.iter().flatten().filter(|v| **v > 0.0).count();
    let cell = 100.0 / 16.0;
    let boxes = dose
        .iter()
        .enumerate()
        .flat_map(|(r, row)| {
            row.iter().enumerate().map(move |(c, v)| {
                let colour = if max > 0.0 { ramp(v / max) } else { ramp(0.0) };
                ([(c as f64 * cell, r as f64 * cell), ((c + 1) as f64 * cell, (r + 1) as f64 * cell)], colour)
            })
        })
        .collect();
    let mut chart =
        Chart::new(format!("{title} ({covered}/256 cells touched)"), (460, 440), 0.0..100.0, 0.0..100.0)
            .frame(16, 10, (35, 40))
            .axes("site x (mm)", "site y (mm)")
            .layer(Layer::Boxes(boxes));
    chart.grid = false;
    Ok(render_svg(&chart)?)
}

/// Measured force and reference over the swab, with the tracking phase shaded.
pub(super) fn force_tracking(
    title: &str,
    samples: &[(f64, f64, f64)],
    track: &Option<(f64, f64)>,
) -> Result<String, ReportError> {
    let t_max = samples.last().map(|s| s.0).unwrap_or(0.0).max(0.1);
    let (lo, hi) = span(samples.iter().flat_map(|s| [s.1, s.2]));
    let mut chart = Chart::new(title, (720, 400), 0.0..t_max, lo..hi)
        .frame(18, 10, (40, 50))
        .axes("time since swab start (s)", "FSR force (N)")
        .legend(LegendAt::UpperRight);
    if let Some((a, b)) = track {
        chart = chart.layer(Layer::Boxes(vec![([(*a, lo), (*b, hi)], RGBColor(230, 240, 255))]));
    }
    let chart = chart
        .layer(Layer::line(samples.iter().map(|s| (s.0, s.2)), BLACK).width(2).labelled("reference"))
        .layer(Layer::line(samples.iter().map(|s| (s.0, s.1)), RED).labelled("measured"));
    Ok(render_svg(&chart)?)
}

/// Centroid error D (mm) over time.
pub(super) fn centroid_error(title: &str, samples: &[(f64, f64)]) -> Result<String, ReportError> {
    let (t0, t1) = match (samples.first(), samples.last()) {
        (Some(a), Some(b)) if b.0 > a.0 => (a.0, b.0),
        (Some(a), _) => (a.0, a.0 + 1.0),
        _ => (0.0, 1.0),
    };
    let (_, hi) = span(samples.iter().map(|s| s.1));
    let caption =
        if samples.is_empty() { format!("{title}: no pad contact recorded") } else { title.to_string() };
    let chart = Chart::new(caption, (720, 300), t0..t1, 0.0..hi.max(0.1))
        .frame(18, 10, (40, 50))
        .axes("time since swab start (s)", "D (mm)")
        .layer(Layer::line(samples.iter().copied(), BLUE));
    Ok(render_svg(&chart)?)
}

/// The heat map's colour scale: the ramp from 0 to `max` (in `unit`), as an inline SVG beside the map.
pub(super) fn colour_scale(max: f64, unit: &str) -> String {
    const STEPS: usize = 32;
    let (top, height) = (40.0, 360.0);
    let mut svg = format!(
        "<svg class=\"scale\" xmlns=\"http://www.w3.org/2000/svg\" width=\"120\" height=\"440\" role=\"img\">\
         <title>colour scale 0 to {max:.1} {unit}</title>"
    );
    for i in 0..STEPS {
        let c = ramp(1.0 - i as f64 / (STEPS - 1) as f64);
        let y = top + height * i as f64 / STEPS as f64;
        svg.push_str(&format!(
            "<rect x=\"10\" y=\"{y:.1}\" width=\"24\" height=\"{:.1}\" fill=\"rgb({},{},{})\"/>",
            height / STEPS as f64 + 0.5,
            c.0,
            c.1,
            c.2
        ));
    }
    let label = |y: f64, text: String| {
        format!("<text x=\"40\" y=\"{y:.1}\" font-size=\"12\" font-family=\"sans-serif\">{text}</text>")
    };
    svg.push_str(&label(top + 10.0, format!("{max:.1}")));
    svg.push_str(&label(top + height / 2.0, format!("{:.1}", max / 2.0)));
    svg.push_str(&label(top + height, "0".into()));
    svg.push_str(&label(top + height + 25.0, super::esc(unit)));
    svg.push_str("</svg>");
    svg
}
