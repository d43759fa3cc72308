//! Figures 3-5: x, y and θ tracking error against time, one coloured line per series.

use plotters::coord::Shift;
use plotters::prelude::*;

use crate::FigureError;
use crate::data::ErrorSeries;
use crate::prep::{Bounds, MAX_POINTS, minmax_downsample, symmetric_limit};
use crate::style::{
    Drawn, GUIDE, LegendItem, Marker, OrMessage, SERIES, TITLE_PX, build_chart, draw_legend, draw_mesh,
    legend_height, page, titled,
};

/// Which error component a figure shows.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Component {
    X,
    Y,
    Theta,
}

impl Component {
    pub(crate) fn stem(self) -> &'static str {
        match self {
            Self::X => "fig3_x_error",
            Self::Y => "fig4_y_error",
            Self::Theta => "fig5_theta_error",
        }
    }

    fn caption(self) -> &'static str {
        match self {
            Self::X => "Fig. 3: x tracking error",
            Self::Y => "Fig. 4: y tracking error",
            Self::Theta => "Fig. 5: θ tracking error",
        }
    }

    fn y_desc(self) -> &'static str {
        match self {
            Self::X => "x error [m]",
            Self::Y => "y error [m]",
            Self::Theta => "θ error [°]",
        }
    }

    /// Half-range when every value is zero (about the paper's axes).
    fn fallback(self) -> f64 {
        match self {
            Self::X => 3e-3,
            Self::Y => 5e-3,
            Self::Theta => 1.5,
        }
    }

    fn value(self, p: &crate::ErrorPoint) -> f64 {
        match self {
            Self::X => p.x,
            Self::Y => p.y,
            Self::Theta => p.theta_deg,
        }
    }
}

#[derive(Debug, Clone)]
struct Line {
    label: String,
    color: RGBColor,
    drawn: Vec<(f64, f64)>,
}

/// One error figure's data after validation.
#[derive(Debug, Clone)]
pub(crate) struct Prepared {
    component: Component,
    title: String,
    lines: Vec<Line>,
    bounds: Bounds,
}

/// Drops samples whose time or value is not finite, downsamples, and fixes the ranges:
/// time from the data, values symmetric about zero.
pub(crate) fn prepare(
    title: &str,
    series: &[ErrorSeries],
    component: Component,
) -> Result<Prepared, FigureError> {
    let lines: Vec<Line> = series
        .iter()
        .enumerate()
        .filter_map(|(i, s)| {
            let pts: Vec<(f64, f64)> = s
                .points
                .iter()
                .map(|p| (p.t, component.value(p)))
                .filter(|(t, v)| t.is_finite() && v.is_finite())
                .collect();
            if pts.is_empty() {
                return None;
            }
            Some(Line {
                label: s.label.clone(),
                // Colour by position in the input, so a series keeps its colour in all three
                // figures even if another series has no data in one of them.
                color: SERIES[i % SERIES.len()],
                drawn: minmax_downsample(&pts, MAX_POINTS),
            })
        })
        .collect();
    let all = Bounds::of(lines.iter().flat_map(|l| l.drawn.iter().copied()))
        .ok_or(FigureError::EmptyData { figure: component.stem() })?;
    let limit = symmetric_limit(lines.iter().flat_map(|l| l.drawn.iter().map(|p| p.1)), component.fallback());
    let (t0, t1) = if all.width() > 0.0 { (all.x0, all.x1) } else { (all.x0 - 0.5, all.x0 + 0.5) };
    Ok(Prepared {
        component,
        title: crate::figure_title(title, component.caption()),
        lines,
        bounds: Bounds { x0: t0, x1: t1, y0: -limit, y1: limit },
    })
}

/// Draws one error figure on `root`.
pub(crate) fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &Prepared) -> Drawn {
    let body = titled(&page(root)?, &p.title, TITLE_PX)?;
    let legend: Vec<LegendItem> = p
        .lines
        .iter()
        .map(|l| LegendItem { label: l.label.clone(), color: l.color, stroke: 1, marker: Marker::None })
        .collect();
    let (legend_area, body) = body.split_vertically(legend_height(&body, &legend)?);
    draw_legend(&legend_area, &legend)?;
    let body = body.margin(0, 8, 0, 0);

    let (mut chart, b) = build_chart(&body, |_| p.bounds)?;
    draw_mesh(&mut chart, &b, "t [s]", p.component.y_desc(), (12, 10))?;
    chart.draw_series(LineSeries::new([(b.x0, 0.0), (b.x1, 0.0)], GUIDE.stroke_width(1))).or_msg()?;
    // Last series first, so the first (the legend's head, usually the method of interest)
    // stays on top where noisy lines overlap.
    for l in p.lines.iter().rev() {
        chart
            .draw_series(LineSeries::new(l.drawn.iter().copied(), l.color.mix(0.9).stroke_width(1)))
            .or_msg()?;
    }
    Ok(())
}
