//! Plots as SVG (plotters' SVG backend): line plots with a legend beside the chart (never
//! over the curves), distinct colours and line styles, optional vertical markers; and
//! labelled scatter plots. The output is deterministic text, so plots can be committed to
//! the book.

use plotters::prelude::*;

/// How a line is drawn.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Default)]
pub enum LineStyle {
    /// A solid line.
    #[default]
    Solid,
    /// Dashes.
    Dashed,
    /// Dots.
    Dotted,
}

impl LineStyle {
    /// The `k`-th style (for the `k`-th group of series: numerics, say).
    pub fn nth(k: usize) -> LineStyle {
        [LineStyle::Solid, LineStyle::Dashed, LineStyle::Dotted][k % 3]
    }
}

/// One line of a plot.
pub struct Series {
    /// Legend label.
    pub label: String,
    /// (x, y) points.
    pub points: Vec<(f64, f64)>,
    /// Index into the palette (series that belong together share it).
    pub colour: usize,
    /// How the line is drawn.
    pub style: LineStyle,
}

impl Series {
    /// A solid series in the `colour`-th colour.
    pub fn new(label: impl Into<String>, points: Vec<(f64, f64)>, colour: usize) -> Series {
        Series {
            label: label.into(),
            points,
            colour,
            style: LineStyle::Solid,
        }
    }
}

/// A vertical line across the chart at `x`, labelled (a chosen threshold, say).
pub struct Marker {
    /// Where.
    pub x: f64,
    /// What it marks.
    pub label: String,
}

/// A labelled point of a scatter plot.
pub struct Point {
    /// The point's label (drawn beside it).
    pub label: String,
    /// x.
    pub x: f64,
    /// y.
    pub y: f64,
}

/// Ten distinguishable colours (Tableau's palette).
const COLOURS: [RGBColor; 10] = [
    RGBColor(31, 119, 180),
    RGBColor(214, 39, 40),
    RGBColor(44, 160, 44),
    RGBColor(148, 103, 189),
    RGBColor(255, 127, 14),
    RGBColor(23, 190, 207),
    RGBColor(140, 86, 75),
    RGBColor(227, 119, 194),
    RGBColor(127, 127, 127),
    RGBColor(188, 189, 34),
];

fn colour(i: usize) -> RGBColor {
    COLOURS[i % COLOURS.len()]
}

/// Why a plot could not be drawn.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{0}")]
pub struct PlotError(pub String);

const SIZE: (u32, u32) = (860, 440);
/// Width of the legend column right of the chart.
const LEGEND: u32 = 220;

fn e(x: impl std::fmt::Display) -> String {
    x.to_string()
}

/// Renders `series` (and `markers`) as an SVG document.
pub fn line_plot(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    markers: &[Marker],
) -> Result<String, PlotError> {
    draw_lines(title, x_label, y_label, series, markers).map_err(PlotError)
}

fn extent(xs: impl Iterator<Item = f64>) -> (f64, f64) {
    let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
    for x in xs.filter(|x| x.is_finite()) {
        lo = lo.min(x);
        hi = hi.max(x);
    }
    if !lo.is_finite() {
        return (0.0, 1.0);
    }
    if hi <= lo {
        return (lo, lo + 1.0);
    }
    (lo, hi)
}

fn draw_lines(
    title: &str,
    x_label: &str,
    y_label: &str,
    series: &[Series],
    markers: &[Marker],
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let (plot_area, legend_area) = root.split_horizontally(SIZE.0 - LEGEND);
        let (x0, x1) = extent(
            series
                .iter()
                .flat_map(|s| s.points.iter().map(|p| p.0))
                .chain(markers.iter().map(|m| m.x)),
        );
        let y1 = series
            .iter()
            .flat_map(|s| s.points.iter().map(|p| p.1))
            .filter(|y| y.is_finite())
            .fold(0f64, f64::max);
        let y1 = if y1 > 0.0 { y1 * 1.08 } else { 1.0 };
        let mut chart = ChartBuilder::on(&plot_area)
            .caption(title, ("sans-serif", 18))
            .margin(12)
            .x_label_area_size(40)
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, 0.0..y1)
            .map_err(e)?;
        chart
            .configure_mesh()
            .x_desc(x_label)
            .y_desc(y_label)
            .draw()
            .map_err(e)?;
        for m in markers {
            chart
                .draw_series(DashedLineSeries::new(
                    vec![(m.x, 0.0), (m.x, y1)],
                    6,
                    4,
                    BLACK.stroke_width(1),
                ))
                .map_err(e)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    m.label.clone(),
                    (m.x, y1 * 0.97),
                    ("sans-serif", 12),
                )))
                .map_err(e)?;
        }
        for s in series {
            let c = colour(s.colour);
            let pts = s.points.iter().copied().filter(|p| p.1.is_finite());
            match s.style {
                LineStyle::Solid => {
                    chart
                        .draw_series(LineSeries::new(pts, c.stroke_width(2)))
                        .map_err(e)?;
                }
                LineStyle::Dashed => {
                    chart
                        .draw_series(DashedLineSeries::new(pts, 8, 5, c.stroke_width(2)))
                        .map_err(e)?;
                }
                LineStyle::Dotted => {
                    chart
                        .draw_series(DashedLineSeries::new(pts, 2, 4, c.stroke_width(2)))
                        .map_err(e)?;
                }
            }
        }
        // The legend, beside the chart.
        let row = 18i32;
        for (i, s) in series.iter().enumerate() {
            let y = 40 + i as i32 * row;
            let c = colour(s.colour);
            let sample = match s.style {
                LineStyle::Solid => vec![(8, y), (36, y)],
                LineStyle::Dashed => vec![(8, y), (18, y)],
                LineStyle::Dotted => vec![(8, y), (11, y)],
            };
            legend_area
                .draw(&PathElement::new(sample, c.stroke_width(2)))
                .map_err(e)?;
            if s.style != LineStyle::Solid {
                let rest = match s.style {
                    LineStyle::Dashed => vec![(24, y), (34, y)],
                    _ => vec![(16, y), (19, y)],
                };
                legend_area
                    .draw(&PathElement::new(rest, c.stroke_width(2)))
                    .map_err(e)?;
            }
            legend_area
                .draw(&Text::new(s.label.clone(), (44, y - 7), ("sans-serif", 12)))
                .map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    Ok(svg)
}

/// Renders labelled points as an SVG scatter plot. With `categorical`, the x values are
/// indices and the axis shows the points' labels instead; `reference` draws a labelled
/// horizontal line (FP32's value, say).
pub fn scatter(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[Point],
    categorical: bool,
    reference: Option<(String, f64)>,
) -> Result<String, PlotError> {
    draw_scatter(title, x_label, y_label, points, categorical, reference).map_err(PlotError)
}

fn draw_scatter(
    title: &str,
    x_label: &str,
    y_label: &str,
    points: &[Point],
    categorical: bool,
    reference: Option<(String, f64)>,
) -> Result<String, String> {
    let mut svg = String::new();
    {
        let root = SVGBackend::with_string(&mut svg, SIZE).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let (x0, x1) = if categorical {
            (-0.5, points.len().max(1) as f64 - 0.5)
        } else {
            let (lo, hi) = extent(points.iter().map(|p| p.x));
            (0.0f64.min(lo), hi * 1.1)
        };
        let (ylo, yhi) = extent(
            points
                .iter()
                .map(|p| p.y)
                .chain(reference.iter().map(|r| r.1)),
        );
        let pad = ((yhi - ylo) * 0.15).max(0.01);
        let (y0, y1) = (ylo - pad, yhi + pad);
        let labels: Vec<String> = points.iter().map(|p| p.label.clone()).collect();
        let mut chart = ChartBuilder::on(&root)
            .caption(title, ("sans-serif", 18))
            .margin(16)
            .x_label_area_size(if categorical { 60 } else { 40 })
            .y_label_area_size(60)
            .build_cartesian_2d(x0..x1, y0..y1)
            .map_err(e)?;
        let mut mesh = chart.configure_mesh();
        mesh.x_desc(x_label).y_desc(y_label);
        let format = |x: &f64| {
            let i = x.round();
            if (x - i).abs() < 1e-9 && i >= 0.0 {
                labels.get(i as usize).cloned().unwrap_or_default()
            } else {
                String::new()
            }
        };
        if categorical {
            mesh.x_labels(points.len().max(1))
                .x_label_formatter(&format)
                .disable_x_mesh();
        }
        mesh.draw().map_err(e)?;
        if let Some((label, v)) = &reference {
            chart
                .draw_series(DashedLineSeries::new(
                    vec![(x0, *v), (x1, *v)],
                    6,
                    4,
                    BLACK.stroke_width(1),
                ))
                .map_err(e)?;
            chart
                .draw_series(std::iter::once(Text::new(
                    label.clone(),
                    (x0 + (x1 - x0) * 0.01, *v + pad * 0.15),
                    ("sans-serif", 12),
                )))
                .map_err(e)?;
        }
        for (i, p) in points.iter().enumerate() {
            let c = colour(i);
            chart
                .draw_series(std::iter::once(Circle::new((p.x, p.y), 5, c.filled())))
                .map_err(e)?;
            if !categorical {
                chart
                    .draw_series(std::iter::once(Text::new(
                        p.label.clone(),
                        (p.x, p.y + pad * 0.2),
                        ("sans-serif", 12),
                    )))
                    .map_err(e)?;
            }
        }
        root.present().map_err(e)?;
    }
    Ok(svg)
}
