//! Figure 2: the robots' paths.
//!
//! The formation (a 0.2 m square) is tiny next to the ~72 m path, so one equal-aspect plot
//! cannot show both. The figure has a panel with the whole path and two zoomed panels on
//! the initial and the final positions (below it for a long flat path, beside it for a
//! compact one), where the robots appear as markers joined by the outline of the
//! formation. Grey boxes in the whole-path panel mark the zoomed windows.

use plotters::coord::Shift;
use plotters::element::DashedPathElement;
use plotters::prelude::*;

use crate::FigureError;
use crate::data::Trajectory;
use crate::prep::{Bounds, MAX_POINTS, clip_polyline, convex_hull, finite_xy, stride_downsample};
use crate::style::{
    CAPTION_PX, Chart, Drawn, FOLLOWERS, GUIDE, LEADER, LegendItem, Marker, OrMessage, TITLE_PX, build_chart,
    draw_legend, draw_mesh, legend_height, page, titled,
};

/// File stem of Figure 2.
pub(crate) const STEM: &str = "fig2_trajectories";

/// One robot's path, ready to draw.
#[derive(Debug, Clone)]
struct Line {
    label: String,
    color: RGBColor,
    stroke: u32,
    leader: bool,
    /// Every finite point, for clipping into zoom windows.
    full: Vec<(f64, f64)>,
    /// Downsampled for the whole-path panel.
    drawn: Vec<(f64, f64)>,
}

/// Figure 2's data after validation.
#[derive(Debug, Clone)]
pub(crate) struct Prepared {
    title: String,
    lines: Vec<Line>,
}

/// Drops non-finite points and paths left empty; fails if nothing remains.
pub(crate) fn prepare(title: &str, trajectories: &[Trajectory]) -> Result<Prepared, FigureError> {
    let lines: Vec<Line> = trajectories
        .iter()
        .enumerate()
        .filter_map(|(i, t)| {
            let full = finite_xy(t.points.iter().copied());
            if full.is_empty() {
                return None;
            }
            let drawn = stride_downsample(&full, MAX_POINTS);
            let leader = i == 0;
            Some(Line {
                label: t.label.clone(),
                color: if leader { LEADER } else { FOLLOWERS[(i - 1) % FOLLOWERS.len()] },
                stroke: if leader { 2 } else { 1 },
                leader,
                full,
                drawn,
            })
        })
        .collect();
    if lines.is_empty() {
        return Err(FigureError::EmptyData { figure: STEM });
    }
    Ok(Prepared { title: crate::figure_title(title, "Fig. 2: trajectories"), lines })
}

impl Prepared {
    fn legend(&self) -> Vec<LegendItem> {
        self.lines
            .iter()
            .map(|l| LegendItem {
                label: l.label.clone(),
                color: l.color,
                stroke: l.stroke,
                marker: if l.leader { Marker::Triangle } else { Marker::Circle },
            })
            .collect()
    }

    fn firsts(&self) -> Vec<(f64, f64)> {
        self.lines.iter().filter_map(|l| l.full.first().copied()).collect()
    }

    fn lasts(&self) -> Vec<(f64, f64)> {
        self.lines.iter().filter_map(|l| l.full.last().copied()).collect()
    }
}

/// A square window around a group of positions, with room for the paths leading in.
fn zoom_window(points: &[(f64, f64)]) -> Bounds {
    let b = Bounds::of(points.iter().copied()).unwrap_or(Bounds::square((0.0, 0.0), 0.5));
    let half = 0.5 * b.width().max(b.height());
    Bounds::square(b.centre(), 1.7 * half + 0.03)
}

/// Draws Figure 2 on `root`.
pub(crate) fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &Prepared) -> Drawn {
    let body = titled(&page(root)?, &p.title, TITLE_PX)?;
    let legend = p.legend();
    let (legend_area, body) = body.split_vertically(legend_height(&body, &legend)?);
    draw_legend(&legend_area, &legend)?;

    // Whole-path bounds with a margin of 4 % of the longer side on every side.
    let all = Bounds::of(p.lines.iter().flat_map(|l| l.drawn.iter().copied())).ok_or("no points")?;
    let path_bounds = all.padded(0.04 * all.width().max(all.height()), 0.5);

    // A long, flat path gets a full-width panel on top with the zooms side by side below,
    // its height what the aspect ratio asks for (within limits). A compact path (a loop,
    // a turn) gets a panel on the left with the zooms stacked on the right.
    let (w, h) = body.dim_in_pixel();
    let chrome = 130.0; // caption, tick labels, axis description, margins
    let wanted = (f64::from(w) - 120.0) * path_bounds.height() / path_bounds.width() + chrome;
    let (main_area, start_area, end_area) = if wanted <= 0.5 * f64::from(h) {
        let top_h = wanted.max(0.3 * f64::from(h)) as u32;
        let (top, bottom) = body.split_vertically(top_h);
        let (left, right) = bottom.split_horizontally(w / 2);
        (top, left, right)
    } else {
        let (left, right) = body.split_horizontally(w * 3 / 5);
        let (upper, lower) = right.split_vertically(h / 2);
        (left, upper, lower)
    };

    let start_area = titled(&start_area, "Initial positions", CAPTION_PX)?;
    let end_area = titled(&end_area, "Final positions", CAPTION_PX)?;
    let (firsts, lasts) = (p.firsts(), p.lasts());
    let (start_chart, start_b) =
        build_chart(&start_area, |(pw, ph)| zoom_window(&firsts).equal_aspect(pw, ph))?;
    let (end_chart, end_b) = build_chart(&end_area, |(pw, ph)| zoom_window(&lasts).equal_aspect(pw, ph))?;

    let main_area = titled(&main_area, "Whole path", CAPTION_PX)?;
    let (mut chart, b) = build_chart(&main_area, |(pw, ph)| path_bounds.equal_aspect(pw, ph))?;
    draw_mesh(&mut chart, &b, "x [m]", "y [m]", (12, 6))?;
    for window in [start_b, end_b] {
        chart
            .draw_series(std::iter::once(Rectangle::new(
                [(window.x0, window.y0), (window.x1, window.y1)],
                GUIDE.stroke_width(1),
            )))
            .or_msg()?;
    }
    // Leader first, so the followers stay visible on top of it.
    for l in &p.lines {
        chart
            .draw_series(LineSeries::new(l.drawn.iter().copied(), l.color.stroke_width(l.stroke)))
            .or_msg()?;
    }
    for l in &p.lines {
        draw_marker(&chart, l, l.full.first().copied(), 4, false)?;
        draw_marker(&chart, l, l.full.last().copied(), 4, true)?;
    }

    for (mut chart, b, at_end) in [(start_chart, start_b, false), (end_chart, end_b, true)] {
        draw_mesh(&mut chart, &b, "x [m]", "y [m]", (6, 6))?;
        for l in &p.lines {
            for piece in clip_polyline(&l.full, &b) {
                let piece = stride_downsample(&piece, MAX_POINTS);
                chart.draw_series(LineSeries::new(piece, l.color.stroke_width(l.stroke + 1))).or_msg()?;
            }
        }
        let positions = if at_end { p.lasts() } else { p.firsts() };
        let mut hull = convex_hull(&positions);
        if hull.len() >= 3 {
            hull.extend(hull.first().copied());
            chart
                .plotting_area()
                .draw(&DashedPathElement::new(hull, 6, 5, GUIDE.stroke_width(1)))
                .or_msg()?;
        }
        for l in &p.lines {
            let at = if at_end { l.full.last() } else { l.full.first() };
            draw_marker(&chart, l, at.copied(), 8, true)?;
        }
    }
    Ok(())
}

/// A robot's position: triangle for the leader, circle for followers; filled or hollow.
fn draw_marker<DB: DrawingBackend>(
    chart: &Chart<'_, DB>,
    l: &Line,
    at: Option<(f64, f64)>,
    size: i32,
    filled: bool,
) -> Drawn {
    let Some(at) = at else { return Ok(()) };
    let area = chart.plotting_area();
    let style = if filled { l.color.filled() } else { l.color.stroke_width(2) };
    if l.leader {
        area.draw(&TriangleMarker::new(at, size + 2, style)).or_msg()?;
    } else {
        area.draw(&Circle::new(at, size, style)).or_msg()?;
        if filled {
            area.draw(&Circle::new(at, size, WHITE.stroke_width(1))).or_msg()?;
        }
    }
    Ok(())
}
