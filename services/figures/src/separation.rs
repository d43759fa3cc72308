//! The separation figure: the closest distance between any two robots against time during
//! formation switches, one line per series (e.g. with and without the safety filter),
//! against the safety distance `2r` (a dashed line) with the switch times marked (dotted).
//!
//! The y axis starts at zero, so how close the robots came reads against the floor as well
//! as against `2r`. Long series are min/max downsampled, which keeps every dip.

use std::path::Path;

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::prep::{Bounds, MAX_POINTS, minmax_downsample};
use crate::style::{
    Drawn, GUIDE, LABEL_PX, LegendItem, Marker, OrMessage, SERIES, TITLE_PX, build_chart, draw_legend,
    draw_mesh, legend_height, page, text, titled,
};
use crate::{FigureError, Format};

/// Width and height of the separation figure, pixels (also the SVG canvas).
pub const SEPARATION_FIGURE_SIZE: (u32, u32) = (1000, 500);

/// File stem named in this figure's errors.
const STEM: &str = "separation";

/// Drawn at the top when the figure's title is blank.
const DEFAULT_TITLE: &str = "Closest pair distance";

/// The dashed `2r` line.
const LIMIT_COLOR: RGBColor = RGBColor(60, 60, 60);

/// Most rows of switch labels stacked at the top before labels may overlap.
const LABEL_ROWS: usize = 3;

/// The closest distance between any two robots over time, against the safety distance.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SeparationFigure {
    /// Drawn at the top (`"Closest pair distance"` when blank).
    pub title: String,
    /// One line each (e.g. "filter off", "filter on"); points (t seconds, distance metres).
    pub series: Vec<SeparationSeries>,
    /// The safety distance 2r, metres.
    pub limit: f64,
    /// (time s, label) of each formation switch.
    pub switches: Vec<(f64, String)>,
}

/// One line of the separation figure.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct SeparationSeries {
    /// Legend text.
    pub label: String,
    /// `(t seconds, closest pair distance metres)`; points with a non-finite coordinate
    /// are skipped, the rest are drawn in time order.
    pub points: Vec<(f64, f64)>,
}

/// Draws `figure` into `path` in `format`. Nothing is written unless it can be drawn.
///
/// # Errors
/// [`FigureError::EmptyData`] when no series has a finite point, [`FigureError::InvalidLimit`]
/// when the safety distance is not a positive finite number, font and drawing errors as
/// [`render_separation_figure`], and [`FigureError::Io`] when the file cannot be written.
pub fn draw_separation_figure(
    figure: &SeparationFigure,
    path: &Path,
    format: Format,
) -> Result<(), FigureError> {
    let bytes = render_separation_figure(figure, format)?;
    std::fs::write(path, bytes).map_err(|cause| FigureError::Io { path: path.to_path_buf(), cause })
}

/// Renders `figure` in memory, [`SEPARATION_FIGURE_SIZE`] pixels, and returns the file's
/// bytes (the same input, the same bytes).
///
/// # Errors
/// [`FigureError::EmptyData`] when no series has a finite point, [`FigureError::InvalidLimit`]
/// when the safety distance is not a positive finite number, [`FigureError::NoFont`] or
/// [`FigureError::BadFont`] without a usable font, [`FigureError::Plot`] when drawing fails.
pub fn render_separation_figure(figure: &SeparationFigure, format: Format) -> Result<Vec<u8>, FigureError> {
    let prepared = prepare(figure)?;
    crate::ensure_font()?;
    let result = match format {
        Format::Png => crate::render::png(SEPARATION_FIGURE_SIZE, |root| draw(root, &prepared)),
        Format::Svg => crate::render::svg(SEPARATION_FIGURE_SIZE, |root| draw(root, &prepared)),
    };
    result.map_err(|message| FigureError::Plot { figure: STEM, message })
}

#[derive(Debug, Clone, PartialEq)]
struct Line {
    label: String,
    color: RGBColor,
    /// Finite points in time order, downsampled.
    drawn: Vec<(f64, f64)>,
}

#[derive(Debug, Clone, PartialEq)]
struct Prepared {
    title: String,
    lines: Vec<Line>,
    limit: f64,
    /// `"2r = 0.10 m"`.
    limit_label: String,
    /// Finite switch times in time order, with their labels.
    switches: Vec<(f64, String)>,
    bounds: Bounds,
}

/// Skips non-finite points and switches, refuses a figure with nothing to draw (checked
/// before the limit) or a limit that is not a positive finite number, sorts by time, downsamples and fixes the
/// ranges: time over the data and the switches, distance from zero (or below, for a
/// negative value) to a little above the largest value and at least `1.2 × limit`.
fn prepare(figure: &SeparationFigure) -> Result<Prepared, FigureError> {
    let lines: Vec<Line> = figure
        .series
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let mut pts: Vec<(f64, f64)> =
                s.points.iter().copied().filter(|(t, d)| t.is_finite() && d.is_finite()).collect();
            if pts.is_empty() {
                return None;
            }
            // Stable, so samples at the same time keep their order.
            pts.sort_by(|a, b| a.0.total_cmp(&b.0));
            Some(Line {
                label: s.label.clone(),
                // Colour by position in the input, so "filter off" and "filter on" keep
                // their colours even when one of them has no data.
                color: SERIES[i % SERIES.len()],
                drawn: minmax_downsample(&pts, MAX_POINTS),
            })
        })
        .collect();
    let data = Bounds::of(lines.iter().flat_map(|l| l.drawn.iter().copied()))
        .ok_or(FigureError::EmptyData { figure: STEM })?;
    let limit = figure.limit;
    if !(limit.is_finite() && limit > 0.0) {
        return Err(FigureError::InvalidLimit { figure: STEM, limit });
    }
    let mut switches: Vec<(f64, String)> =
        figure.switches.iter().filter(|(t, _)| t.is_finite()).cloned().collect();
    switches.sort_by(|a, b| a.0.total_cmp(&b.0));
    let (t0, t1) = switches.iter().fold((data.x0, data.x1), |(lo, hi), (t, _)| (lo.min(*t), hi.max(*t)));
    let (t0, t1) = if t1 > t0 { (t0, t1) } else { (t0 - 0.5, t0 + 0.5) };
    let y0 = if data.y0 < 0.0 { 1.15 * data.y0 } else { 0.0 };
    let y1 = (1.15 * data.y1).max(1.2 * limit);
    let title = if figure.title.trim().is_empty() { DEFAULT_TITLE.to_owned() } else { figure.title.clone() };
    Ok(Prepared {
        title,
        lines,
        limit,
        limit_label: format!("2r = {} m", metres(limit)),
        switches,
        bounds: Bounds { x0: t0, x1: t1, y0, y1 },
    })
}

/// A distance in metres with at least two decimals and about four significant digits,
/// trailing zeros trimmed: `0.10`, `0.05`, `0.1235`, `2.00`.
fn metres(v: f64) -> String {
    let decimals = (3.0 - v.abs().log10().floor()).clamp(4.0, 12.0) as usize;
    let mut s = format!("{v:.decimals$}");
    if let Some(dot) = s.find('.') {
        while s.len() > dot + 3 && s.ends_with('0') {
            s.pop();
        }
    }
    s
}

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &Prepared) -> Drawn {
    let body = titled(&page(root)?, &p.title, TITLE_PX)?;
    let legend: Vec<LegendItem> = p
        .lines
        .iter()
        .map(|l| LegendItem { label: l.label.clone(), color: l.color, stroke: 2, marker: Marker::None })
        .collect();
    let (legend_area, body) = body.split_vertically(legend_height(&body, &legend)?);
    draw_legend(&legend_area, &legend)?;
    let body = body.margin(0, 8, 0, 0);

    let (mut chart, b) = build_chart(&body, |_| p.bounds)?;
    draw_mesh(&mut chart, &b, "time (s)", "closest pair distance (m)", (10, 8))?;
    let plot = chart.plotting_area();
    for &(t, _) in &p.switches {
        plot.draw(&DashedPathElement::new(vec![(t, b.y0), (t, b.y1)], 2, 4, GUIDE.stroke_width(1)))
            .or_msg()?;
    }
    plot.draw(&DashedPathElement::new(
        vec![(b.x0, p.limit), (b.x1, p.limit)],
        10,
        6,
        LIMIT_COLOR.stroke_width(2),
    ))
    .or_msg()?;
    // Last series first, so the first stays on top where lines overlap.
    for l in p.lines.iter().rev() {
        plot.draw(&PathElement::new(l.drawn.clone(), l.color.stroke_width(2))).or_msg()?;
    }
    let above_right = text(LABEL_PX).pos(Pos::new(HPos::Right, VPos::Bottom));
    plot.draw(&(EmptyElement::at((b.x1, p.limit)) + Text::new(p.limit_label.clone(), (-8, -4), above_right)))
        .or_msg()?;
    draw_switch_labels(&chart, &b, &p.switches)
}

/// Each switch's label at the top of the plot beside its line (right of it, or left of it
/// near the right edge), stacked into rows so neighbouring labels do not overlap.
fn draw_switch_labels<DB: DrawingBackend>(
    chart: &crate::style::Chart<'_, DB>,
    b: &Bounds,
    switches: &[(f64, String)],
) -> Drawn {
    const GAP: i32 = 4;
    const PAD: i32 = 8;
    let plot = chart.plotting_area();
    let right_edge = chart.backend_coord(&(b.x1, b.y1)).0;
    let row_h = i32::try_from(LABEL_PX).unwrap_or(17) + 4;
    // Right end of the last label in each row, pixels.
    let mut rows: Vec<i32> = Vec::new();
    for (t, label) in switches.iter().filter(|(_, l)| !l.trim().is_empty()) {
        let x = chart.backend_coord(&(*t, b.y1)).0;
        let (w, _) = plot.estimate_text_size(label, &text(LABEL_PX)).or_msg()?;
        let w = i32::try_from(w).unwrap_or(i32::MAX / 4);
        let left_of_line = x + GAP + w > right_edge;
        let start = if left_of_line { x - GAP - w } else { x + GAP };
        let row = match rows.iter().position(|&end| end + PAD <= start) {
            Some(r) => r,
            None if rows.len() < LABEL_ROWS => {
                rows.push(i32::MIN);
                rows.len() - 1
            }
            // Every row is taken: the one whose last label ends first.
            None => rows.iter().enumerate().min_by_key(|&(_, end)| *end).map_or(0, |(r, _)| r),
        };
        rows[row] = start + w;
        let y = GAP + row_h * i32::try_from(row).unwrap_or(0);
        let (dx, hpos) = if left_of_line { (-GAP, HPos::Right) } else { (GAP, HPos::Left) };
        let style = text(LABEL_PX).pos(Pos::new(hpos, VPos::Top));
        plot.draw(&(EmptyElement::at((*t, b.y1)) + Text::new(label.clone(), (dx, y), style))).or_msg()?;
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure(points: Vec<(f64, f64)>) -> SeparationFigure {
        SeparationFigure {
            title: "t".into(),
            series: vec![SeparationSeries { label: "a".into(), points }],
            limit: 0.1,
            switches: vec![],
        }
    }

    #[test]
    fn metres_read_as_a_person_writes_them() {
        assert_eq!(metres(0.1), "0.10");
        assert_eq!(metres(0.05), "0.05");
        assert_eq!(metres(0.30000000000000004), "0.30");
        assert_eq!(metres(0.123456), "0.1235");
        assert_eq!(metres(2.0), "2.00");
        assert_eq!(metres(1e-5), "0.00001");
    }

    #[test]
    fn the_y_axis_starts_at_zero_and_clears_the_limit_and_the_data() {
        let low = prepare(&figure(vec![(0.0, 0.02), (1.0, 0.05)])).unwrap();
        assert_eq!(low.bounds.y0, 0.0);
        assert!((low.bounds.y1 - 0.12).abs() < 1e-12, "{:?}", low.bounds);
        assert_eq!(low.limit_label, "2r = 0.10 m");
        let high = prepare(&figure(vec![(0.0, 0.4), (1.0, 0.05)])).unwrap();
        assert!(high.bounds.y1 > 0.4 && high.bounds.y1 < 0.5, "{:?}", high.bounds);
    }

    #[test]
    fn non_finite_points_are_skipped_and_time_is_sorted() {
        let p =
            prepare(&figure(vec![(2.0, 0.3), (f64::NAN, 0.1), (0.0, 0.2), (1.0, f64::INFINITY)])).unwrap();
        assert_eq!(p.lines[0].drawn, vec![(0.0, 0.2), (2.0, 0.3)]);
        assert_eq!((p.bounds.x0, p.bounds.x1), (0.0, 2.0));
    }

    #[test]
    fn switches_widen_the_time_axis_and_non_finite_ones_are_dropped() {
        let mut f = figure(vec![(1.0, 0.3), (2.0, 0.3)]);
        f.switches = vec![(5.0, "line".into()), (f64::NAN, "bad".into()), (0.5, "wedge".into())];
        let p = prepare(&f).unwrap();
        assert_eq!(p.switches, vec![(0.5, "wedge".into()), (5.0, "line".into())]);
        assert_eq!((p.bounds.x0, p.bounds.x1), (0.5, 5.0));
        // One instant: a second around it.
        let p = prepare(&figure(vec![(3.0, 0.3)])).unwrap();
        assert_eq!((p.bounds.x0, p.bounds.x1), (2.5, 3.5));
    }

    #[test]
    fn downsampling_keeps_the_closest_approach() {
        let mut pts: Vec<(f64, f64)> = (0..50_000).map(|i| (f64::from(i) * 0.02, 0.3)).collect();
        pts[31_415].1 = 0.07;
        let p = prepare(&figure(pts)).unwrap();
        assert!(p.lines[0].drawn.len() <= MAX_POINTS);
        assert!(p.lines[0].drawn.iter().any(|&(_, d)| d == 0.07));
    }

    #[test]
    fn nothing_finite_or_a_bad_limit_is_an_error() {
        let none = figure(vec![(f64::NAN, 0.1), (0.0, f64::NEG_INFINITY)]);
        assert!(matches!(prepare(&none), Err(FigureError::EmptyData { figure: STEM })));
        assert!(matches!(prepare(&SeparationFigure::default()), Err(FigureError::EmptyData { .. })));
        for limit in [0.0, -0.1, f64::NAN, f64::INFINITY] {
            let f = SeparationFigure { limit, ..figure(vec![(0.0, 0.2)]) };
            assert!(matches!(prepare(&f), Err(FigureError::InvalidLimit { figure: STEM, .. })), "{limit}");
        }
    }
}
