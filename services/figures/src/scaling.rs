//! The fleet-scaling figure: how measurements grow with the fleet's size, one log-log
//! panel per quantity (ticks per second, latency, CPU, memory …), two panels a row.
//!
//! A size whose measurement failed has no value: its line breaks there and a cross on the
//! panel's floor marks it, so a failure is seen, not hidden by a line drawn across it.

use std::path::Path;

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::style::{
    CAPTION_PX, DESC_PX, Drawn, GRID_BOLD, GRID_LIGHT, GUIDE, LABEL_PX, LegendItem, Marker, OrMessage,
    SERIES, TITLE_PX, draw_legend, legend_height, page, text, titled,
};
use crate::{FigureError, Format};

/// Width and height of the scaling figure, pixels (also the SVG canvas).
pub const SCALE_FIGURE_SIZE: (u32, u32) = (1600, 1500);

/// File stem named in this figure's errors.
const STEM: &str = "scale";

/// A figure of quantities against fleet size.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScaleFigure {
    /// Drawn at the top.
    pub title: String,
    /// Description of the x axis every panel shares, e.g. `"followers"`.
    pub x_label: String,
    /// The panels, left to right and top to bottom, two a row.
    pub panels: Vec<ScalePanel>,
}

/// One log-log panel: one quantity (one unit), one or more series.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScalePanel {
    /// The panel's caption.
    pub title: String,
    /// Description of the y axis, with its unit.
    pub y_label: String,
    /// Lines, each coloured by its position in this list.
    pub series: Vec<ScaleSeries>,
    /// Horizontal reference lines (targets, limits), dashed.
    pub guides: Vec<ScaleGuide>,
}

/// One line of a panel.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScaleSeries {
    /// Legend text.
    pub label: String,
    /// `(fleet size, value)`; `None` — or a value a log axis cannot show (not finite, or
    /// not above zero) — is a size whose measurement failed.
    pub points: Vec<(f64, Option<f64>)>,
}

/// A horizontal reference line.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ScaleGuide {
    /// Legend text, e.g. `"target 5 ms"`.
    pub label: String,
    /// Where it is drawn, in the panel's unit.
    pub value: f64,
}

/// Draws `figure` into `path` in `format`. Nothing is written unless it can be drawn.
pub fn draw_scale_figure(figure: &ScaleFigure, path: &Path, format: Format) -> Result<(), FigureError> {
    let bytes = render_scale_figure(figure, format)?;
    std::fs::write(path, bytes).map_err(|cause| FigureError::Io { path: path.to_path_buf(), cause })
}

/// Renders `figure` in memory and returns the file's bytes (the same input, the same bytes).
pub fn render_scale_figure(figure: &ScaleFigure, format: Format) -> Result<Vec<u8>, FigureError> {
    let prepared = prepare(figure)?;
    crate::ensure_font()?;
    let result = match format {
        Format::Png => crate::render::png(SCALE_FIGURE_SIZE, |root| draw(root, &prepared)),
        Format::Svg => crate::render::svg(SCALE_FIGURE_SIZE, |root| draw(root, &prepared)),
    };
    result.map_err(|message| FigureError::Plot { figure: STEM, message })
}

/// A series split into what is drawn.
#[derive(Debug, Clone)]
struct Line {
    label: String,
    color: RGBColor,
    /// Runs of consecutive valid points (a failed size ends a run).
    runs: Vec<Vec<(f64, f64)>>,
    /// Sizes with no valid value.
    failed: Vec<f64>,
}

#[derive(Debug, Clone)]
struct Panel {
    title: String,
    y_label: String,
    lines: Vec<Line>,
    guides: Vec<ScaleGuide>,
    /// y range; `None` when the panel has no valid value at all.
    y: Option<(f64, f64)>,
}

#[derive(Debug, Clone)]
struct Prepared {
    title: String,
    x_label: String,
    x: (f64, f64),
    panels: Vec<Panel>,
}

fn valid(v: f64) -> bool {
    v.is_finite() && v > 0.0
}

fn prepare(figure: &ScaleFigure) -> Result<Prepared, FigureError> {
    let sizes: Vec<f64> = figure
        .panels
        .iter()
        .flat_map(|p| p.series.iter().flat_map(|s| s.points.iter().map(|p| p.0)))
        .filter(|x| valid(*x))
        .collect();
    let any_value =
        figure.panels.iter().flat_map(|p| &p.series).flat_map(|s| &s.points).any(|p| p.1.is_some_and(valid));
    let (Some(x0), Some(x1)) = (min(&sizes), max(&sizes)) else {
        return Err(FigureError::EmptyData { figure: STEM });
    };
    if !any_value {
        return Err(FigureError::EmptyData { figure: STEM });
    }
    let panels = figure
        .panels
        .iter()
        .map(|p| {
            let lines: Vec<Line> =
                p.series.iter().enumerate().map(|(i, s)| line(s, SERIES[i % SERIES.len()])).collect();
            let values: Vec<f64> = lines
                .iter()
                .flat_map(|l| l.runs.iter().flatten().map(|pt| pt.1))
                .chain(p.guides.iter().map(|g| g.value).filter(|v| valid(*v)))
                .collect();
            let has_data = lines.iter().any(|l| !l.runs.is_empty());
            let y = match (has_data, min(&values), max(&values)) {
                (true, Some(lo), Some(hi)) => Some(log_range(lo, hi, 1.6)),
                _ => None,
            };
            Panel { title: p.title.clone(), y_label: p.y_label.clone(), lines, guides: p.guides.clone(), y }
        })
        .collect();
    Ok(Prepared {
        title: figure.title.clone(),
        x_label: figure.x_label.clone(),
        x: log_range(x0, x1, 1.3),
        panels,
    })
}

fn line(series: &ScaleSeries, color: RGBColor) -> Line {
    let mut points: Vec<(f64, Option<f64>)> =
        series.points.iter().copied().filter(|(x, _)| valid(*x)).collect();
    points.sort_by(|a, b| a.0.total_cmp(&b.0));
    let mut runs: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut failed = Vec::new();
    let mut broken = true;
    for (x, value) in points {
        match value.filter(|v| valid(*v)) {
            Some(v) => {
                if broken {
                    runs.push(Vec::new());
                }
                if let Some(run) = runs.last_mut() {
                    run.push((x, v));
                }
                broken = false;
            }
            None => {
                failed.push(x);
                broken = true;
            }
        }
    }
    Line { label: series.label.clone(), color, runs, failed }
}

fn min(values: &[f64]) -> Option<f64> {
    values.iter().copied().reduce(f64::min)
}

fn max(values: &[f64]) -> Option<f64> {
    values.iter().copied().reduce(f64::max)
}

/// A log axis range around `[lo, hi]`, `pad` times wider on each side, widened to whole
/// decades when it would hold fewer than two powers of ten (a log axis labels only those).
pub(crate) fn log_range(lo: f64, hi: f64, pad: f64) -> (f64, f64) {
    // Rounding: log10 of an exact power of ten may come out a hair off.
    const SLACK: f64 = 1e-9;
    let (lo, hi) = (lo.min(hi) / pad, hi.max(lo) * pad);
    let decades = (hi.log10() + SLACK).floor() - (lo.log10() - SLACK).ceil() + 1.0;
    if decades >= 2.0 {
        return (lo, hi);
    }
    let lo = 10f64.powf((lo.log10() + SLACK).floor());
    let mut hi = 10f64.powf((hi.log10() - SLACK).ceil());
    if hi <= lo * 1.5 {
        hi = lo * 10.0;
    }
    // A hair wider than the decades, so the axis still labels them after its own rounding
    // (it finds them through `ln`, which can put 0.1 just outside a range starting at 0.1).
    (lo * (1.0 - SLACK), hi * (1.0 + SLACK))
}

/// A log axis label: `1000`, `1`, `0.01`; `1e6` and `1e-5` beyond.
pub(crate) fn log_tick(v: f64) -> String {
    if !valid(v) {
        return String::new();
    }
    let exponent = v.log10().round();
    let power = (v.log10() - exponent).abs() < 1e-9;
    if power && !(-4.0..=5.0).contains(&exponent) {
        return format!("1e{exponent}");
    }
    let decimals = if v >= 1.0 { 0 } else { (-v.log10().floor()) as usize };
    let mut s = format!("{v:.decimals$}");
    if s.contains('.') {
        s = s.trim_end_matches('0').trim_end_matches('.').to_owned();
    }
    s
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &Prepared) -> Drawn {
    let body = titled(&page(root)?, &p.title, TITLE_PX)?;
    let rows = p.panels.len().div_ceil(2).max(1);
    let areas = body.split_evenly((rows, 2));
    for (panel, area) in p.panels.iter().zip(areas.iter()) {
        draw_panel(&area.margin(6, 6, 6, 6), panel, p.x, &p.x_label)?;
    }
    Ok(())
}

fn draw_panel<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &Panel,
    (x0, x1): (f64, f64),
    x_label: &str,
) -> Drawn {
    let area = titled(area, &p.title, CAPTION_PX)?;
    let mut legend: Vec<LegendItem> = p
        .lines
        .iter()
        .map(|l| LegendItem { label: l.label.clone(), color: l.color, stroke: 2, marker: Marker::Circle })
        .collect();
    legend.extend(p.guides.iter().map(|g| LegendItem {
        label: g.label.clone(),
        color: GUIDE,
        stroke: 1,
        marker: Marker::None,
    }));
    let (legend_area, body) = area.split_vertically(legend_height(&area, &legend)?);
    draw_legend(&legend_area, &legend)?;

    let (y0, y1) = p.y.unwrap_or((1.0, 10.0));
    let mut chart = ChartBuilder::on(&body)
        .margin(12)
        .margin_right(24)
        .x_label_area_size(52)
        .y_label_area_size(84)
        .build_cartesian_2d((x0..x1).log_scale(), (y0..y1).log_scale())
        .or_msg()?;
    let label = |v: &f64| log_tick(*v);
    chart
        .configure_mesh()
        .x_labels(8)
        .y_labels(8)
        .x_label_formatter(&label)
        .y_label_formatter(&label)
        .x_desc(x_label)
        .y_desc(p.y_label.as_str())
        .label_style(text(LABEL_PX))
        .axis_desc_style(text(DESC_PX))
        .light_line_style(GRID_LIGHT)
        .bold_line_style(GRID_BOLD)
        .axis_style(RGBColor(90, 90, 90))
        .draw()
        .or_msg()?;
    let plot = chart.plotting_area();
    plot.draw(&Rectangle::new([(x0, y0), (x1, y1)], RGBColor(90, 90, 90).stroke_width(1))).or_msg()?;
    if p.y.is_none() {
        let centre = ((x0 * x1).sqrt(), (y0 * y1).sqrt());
        let style = text(DESC_PX).pos(Pos::new(HPos::Center, VPos::Center));
        plot.draw(&Text::new("no measurement succeeded", centre, style)).or_msg()?;
    }
    for g in p.guides.iter().filter(|g| valid(g.value)) {
        plot.draw(&DashedPathElement::new(vec![(x0, g.value), (x1, g.value)], 8, 6, GUIDE.stroke_width(2)))
            .or_msg()?;
    }
    // A failed size's cross sits just above the floor, where no value can hide it.
    let floor = y0 * (y1 / y0).powf(0.04);
    let mut failed_sizes: Vec<f64> = Vec::new();
    for l in p.lines.iter().rev() {
        for run in &l.runs {
            plot.draw(&PathElement::new(run.clone(), l.color.stroke_width(2))).or_msg()?;
            for &point in run {
                plot.draw(&Circle::new(point, 5, l.color.filled())).or_msg()?;
            }
        }
        for &x in &l.failed {
            plot.draw(&Cross::new((x, floor), 8, l.color.stroke_width(3))).or_msg()?;
        }
        failed_sizes.extend(&l.failed);
    }
    if !failed_sizes.is_empty() {
        failed_sizes.sort_by(f64::total_cmp);
        failed_sizes.dedup();
        let listed: Vec<String> = failed_sizes.iter().map(|x| log_tick_exact(*x)).collect();
        let note = format!("× failed at {}", listed.join(", "));
        let style = text(LABEL_PX).pos(Pos::new(HPos::Left, VPos::Top));
        let corner = (x0 * (x1 / x0).powf(0.02), y1 / (y1 / y0).powf(0.02));
        plot.draw(&Text::new(note, corner, style)).or_msg()?;
    }
    Ok(())
}

/// A size as a person writes it: `1000`, `2.5`.
fn log_tick_exact(v: f64) -> String {
    let s = format!("{v:.3}");
    s.trim_end_matches('0').trim_end_matches('.').to_owned()
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn log_ranges_hold_at_least_two_labelled_decades() {
        // Three decades of data: padded only.
        let (lo, hi) = log_range(3.0, 1000.0, 1.3);
        assert!((lo - 3.0 / 1.3).abs() < 1e-12 && (hi - 1300.0).abs() < 1e-9);
        // Within one decade: widened to the decades around it (and a hair more).
        let near = |(lo, hi): (f64, f64), (a, b): (f64, f64)| {
            assert!(lo <= a && (a - lo) / a < 1e-8, "{lo} for {a}");
            assert!(hi >= b && (hi - b) / b < 1e-8, "{hi} for {b}");
        };
        near(log_range(2.0, 8.0, 1.1), (1.0, 10.0));
        near(log_range(0.3, 0.5, 1.1), (0.1, 1.0));
        // One value exactly on a power of ten.
        near(log_range(10.0, 10.0, 1.0), (10.0, 100.0));
    }

    #[test]
    fn log_ticks_read_as_numbers() {
        assert_eq!(log_tick(1000.0), "1000");
        assert_eq!(log_tick(1.0), "1");
        assert_eq!(log_tick(0.010000000000000002), "0.01");
        assert_eq!(log_tick(1e6), "1e6");
        assert_eq!(log_tick(0.0), "");
        assert_eq!(log_tick_exact(2.5), "2.5");
        assert_eq!(log_tick_exact(1000.0), "1000");
    }

    #[test]
    fn a_failed_size_breaks_the_line() {
        let s = ScaleSeries {
            label: "x".into(),
            points: vec![
                (100.0, None),
                (3.0, Some(1.0)),
                (10.0, Some(2.0)),
                (1000.0, Some(f64::NAN)),
                (30.0, Some(3.0)),
            ],
        };
        let l = line(&s, SERIES[0]);
        assert_eq!(l.runs, vec![vec![(3.0, 1.0), (10.0, 2.0), (30.0, 3.0)]]);
        assert_eq!(l.failed, vec![100.0, 1000.0]);
        let s = ScaleSeries {
            label: "y".into(),
            points: vec![(3.0, Some(1.0)), (10.0, None), (30.0, Some(3.0))],
        };
        assert_eq!(line(&s, SERIES[0]).runs.len(), 2);
    }

    #[test]
    fn a_figure_without_any_value_is_an_error() {
        let figure = ScaleFigure {
            title: "t".into(),
            x_label: "followers".into(),
            panels: vec![ScalePanel {
                series: vec![ScaleSeries { label: "a".into(), points: vec![(3.0, None)] }],
                ..ScalePanel::default()
            }],
        };
        assert!(matches!(prepare(&figure), Err(FigureError::EmptyData { figure: "scale" })));
    }
}
