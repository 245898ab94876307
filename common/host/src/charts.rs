//! Every SVG chart Swabfleet draws (the experiments' figures, the FSR characterisation, the coordinator's
//! round reports): a [`Chart`] says what to draw, [`render_svg`] and [`write_svg`] are the one place that
//! drives plotters.

use plotters::coord::Shift;
use plotters::prelude::*;
use std::ops::Range;
use std::path::Path;

pub use plotters::style::colors::{BLACK, BLUE, GREEN, MAGENTA, RED, WHITE};
pub use plotters::style::RGBColor;

/// A chart that could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum ChartError {
    #[error("drawing the chart {title:?}: {message}")]
    Draw { title: String, message: String },
    #[error("writing the chart to {path}: {source}")]
    Write { path: String, source: std::io::Error },
}

/// An axis range over the finite values with 5 % padding; a single value gets +-1, none gets 0..1.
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

/// Where the legend goes.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum LegendAt {
    UpperRight,
    LowerRight,
}

/// One thing drawn on the chart, in drawing order.
#[derive(Debug, Clone, PartialEq)]
pub enum Layer {
    /// A polyline; `label` puts it in the legend.
    Line { points: Vec<(f64, f64)>, colour: RGBColor, width: u32, label: Option<String> },
    /// Filled circles of `radius` pixels.
    Dots { points: Vec<(f64, f64)>, radius: u32, colour: RGBColor },
    /// Filled rectangles, corners in data coordinates.
    Boxes(Vec<([(f64, f64); 2], RGBColor)>),
}

impl Layer {
    /// A 1-pixel line without a legend entry.
    pub fn line(points: impl IntoIterator<Item = (f64, f64)>, colour: RGBColor) -> Self {
        Layer::Line { points: points.into_iter().collect(), colour, width: 1, label: None }
    }

    /// The same line with a legend entry.
    pub fn labelled(self, text: impl Into<String>) -> Self {
        match self {
            Layer::Line { points, colour, width, .. } => {
                Layer::Line { points, colour, width, label: Some(text.into()) }
            }
            other => other,
        }
    }

    /// The same line `width` pixels wide.
    pub fn width(self, px: u32) -> Self {
        match self {
            Layer::Line { points, colour, label, .. } => Layer::Line { points, colour, width: px, label },
            other => other,
        }
    }
}

/// What to draw: the frame (size, title, axes) and the layers.
#[derive(Debug, Clone, PartialEq)]
pub struct Chart {
    pub title: String,
    pub size: (u32, u32),
    pub title_px: u32,
    pub margin: u32,
    /// Height of the x label area and width of the y label area, pixels.
    pub label_areas: (u32, u32),
    pub x: Range<f64>,
    pub y: Range<f64>,
    pub x_desc: Option<String>,
    pub y_desc: Option<String>,
    /// Grid lines drawn (false: axes and ticks only).
    pub grid: bool,
    /// Category names for the integer x positions 0, 1, ... (None: numeric ticks).
    pub x_categories: Option<Vec<String>>,
    pub layers: Vec<Layer>,
    pub legend: Option<LegendAt>,
}

impl Chart {
    /// A chart with a grid, no layers and no legend.
    pub fn new(title: impl Into<String>, size: (u32, u32), x: Range<f64>, y: Range<f64>) -> Self {
        Chart {
            title: title.into(),
            size,
            title_px: 22,
            margin: 12,
            label_areas: (45, 55),
            x,
            y,
            x_desc: None,
            y_desc: None,
            grid: true,
            x_categories: None,
            layers: Vec::new(),
            legend: None,
        }
    }

    /// Title font size, margin and label areas (x height, y width), pixels.
    pub fn frame(mut self, title_px: u32, margin: u32, label_areas: (u32, u32)) -> Self {
        self.title_px = title_px;
        self.margin = margin;
        self.label_areas = label_areas;
        self
    }

    pub fn axes(mut self, x_desc: impl Into<String>, y_desc: impl Into<String>) -> Self {
        self.x_desc = Some(x_desc.into());
        self.y_desc = Some(y_desc.into());
        self
    }

    pub fn layer(mut self, layer: Layer) -> Self {
        self.layers.push(layer);
        self
    }

    pub fn legend(mut self, at: LegendAt) -> Self {
        self.legend = Some(at);
        self
    }
}

/// The chart as an SVG document.
pub fn render_svg(chart: &Chart) -> Result<String, ChartError> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, chart.size).into_drawing_area();
        draw(&root, chart)?;
    }
    Ok(svg)
}

/// Draws the chart into the SVG file at `path` (replaced if present).
pub fn write_svg(chart: &Chart, path: &Path) -> Result<(), ChartError> {
    let svg = render_svg(chart)?;
    std::fs::write(path, svg).map_err(|source| ChartError::Write { path: path.display().to_string(), source })
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, spec: &Chart) -> Result<(), ChartError> {
    let err =
        |e: &dyn std::fmt::Display| ChartError::Draw { title: spec.title.clone(), message: e.to_string() };
    root.fill(&WHITE).map_err(|e| err(&e))?;
    let mut chart = ChartBuilder::on(root)
        .caption(&spec.title, ("sans-serif", spec.title_px))
        .margin(spec.margin)
        .x_label_area_size(spec.label_areas.0)
        .y_label_area_size(spec.label_areas.1)
        .build_cartesian_2d(spec.x.clone(), spec.y.clone())
        .map_err(|e| err(&e))?;
    let category = |x: &f64| {
        let i = x.round();
        match &spec.x_categories {
            Some(names) if (x - i).abs() < 1e-6 && i >= 0.0 => {
                names.get(i as usize).cloned().unwrap_or_default()
            }
            _ => String::new(),
        }
    };
    let mut mesh = chart.configure_mesh();
    if !spec.grid {
        mesh.disable_mesh();
    }
    if let Some(names) = &spec.x_categories {
        mesh.x_labels(names.len().max(1)).x_label_formatter(&category);
    }
    if let Some(d) = &spec.x_desc {
        mesh.x_desc(d);
    }
    if let Some(d) = &spec.y_desc {
        mesh.y_desc(d);
    }
    mesh.draw().map_err(|e| err(&e))?;
    for layer in &spec.layers {
        match layer {
            Layer::Line { points, colour, width, label } => {
                let series = chart
                    .draw_series(LineSeries::new(points.iter().copied(), colour.stroke_width(*width)))
                    .map_err(|e| err(&e))?;
                if let Some(text) = label {
                    let colour = *colour;
                    series.label(text).legend(move |(x, y)| PathElement::new([(x, y), (x + 20, y)], colour));
                }
            }
            Layer::Dots { points, radius, colour } => {
                chart
                    .draw_series(points.iter().map(|p| Circle::new(*p, *radius, colour.filled())))
                    .map_err(|e| err(&e))?;
            }
            Layer::Boxes(boxes) => {
                chart
                    .draw_series(
                        boxes.iter().map(|(corners, colour)| Rectangle::new(*corners, colour.filled())),
                    )
                    .map_err(|e| err(&e))?;
            }
        }
    }
    if let Some(at) = spec.legend {
        let position = match at {
            LegendAt::UpperRight => SeriesLabelPosition::UpperRight,
            LegendAt::LowerRight => SeriesLabelPosition::LowerRight,
        };
        chart
            .configure_series_labels()
            .background_style(WHITE.mix(0.8))
            .border_style(BLACK)
            .position(position)
            .draw()
            .map_err(|e| err(&e))?;
    }
    root.present().map_err(|e| err(&e))?;
    Ok(())
}
