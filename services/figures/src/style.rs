//! Shared look: colours, text styles, the legend strip and the axis mesh.

use plotters::coord::Shift;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::font::FAMILY;
use crate::prep::{Bounds, tick_label};

/// Chart coordinates used by every panel.
pub(crate) type Chart<'a, DB> = ChartContext<'a, DB, Cartesian2d<RangedCoordf64, RangedCoordf64>>;

/// Result of a drawing step; the message becomes [`crate::FigureError::Plot`].
pub(crate) type Drawn<T = ()> = Result<T, String>;

/// Turns any displayable plotters error into the drawing-step error.
pub(crate) trait OrMessage<T> {
    fn or_msg(self) -> Drawn<T>;
}

impl<T, E: std::fmt::Display> OrMessage<T> for Result<T, E> {
    fn or_msg(self) -> Drawn<T> {
        self.map_err(|e| e.to_string())
    }
}

/// Leader colour.
pub(crate) const LEADER: RGBColor = RGBColor(0, 0, 0);

/// Okabe–Ito colours (distinguishable with colour-vision deficiency), for followers.
pub(crate) const FOLLOWERS: [RGBColor; 6] = [
    RGBColor(213, 94, 0),    // vermillion
    RGBColor(0, 114, 178),   // blue
    RGBColor(0, 158, 115),   // bluish green
    RGBColor(230, 159, 0),   // orange
    RGBColor(204, 121, 167), // reddish purple
    RGBColor(86, 180, 233),  // sky blue
];

/// Colours of error series, in order; the first two (the paper's two methods) contrast most.
pub(crate) const SERIES: [RGBColor; 7] = [
    RGBColor(0, 114, 178),   // blue
    RGBColor(213, 94, 0),    // vermillion
    RGBColor(0, 158, 115),   // bluish green
    RGBColor(204, 121, 167), // reddish purple
    RGBColor(230, 159, 0),   // orange
    RGBColor(86, 180, 233),  // sky blue
    RGBColor(0, 0, 0),
];

/// Grid and frame greys.
pub(crate) const GRID_LIGHT: RGBColor = RGBColor(238, 238, 238);
pub(crate) const GRID_BOLD: RGBColor = RGBColor(212, 212, 212);
pub(crate) const GUIDE: RGBColor = RGBColor(150, 150, 150);

/// Figure text in the registered family, `px` nominal size.
pub(crate) fn text(px: u32) -> TextStyle<'static> {
    TextStyle::from((FAMILY, f64::from(px)).into_font()).color(&RGBColor(30, 30, 30))
}

pub(crate) const TITLE_PX: u32 = 28;
pub(crate) const CAPTION_PX: u32 = 21;
pub(crate) const LABEL_PX: u32 = 17;
pub(crate) const DESC_PX: u32 = 19;
pub(crate) const LEGEND_PX: u32 = 19;

/// What a legend entry shows next to its line sample.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub(crate) enum Marker {
    None,
    Circle,
    Triangle,
}

/// One legend entry.
#[derive(Debug, Clone)]
pub(crate) struct LegendItem {
    pub label: String,
    pub color: RGBColor,
    pub stroke: u32,
    pub marker: Marker,
}

const SAMPLE_W: i32 = 34;
const SAMPLE_GAP: i32 = 8;
const ITEM_GAP: i32 = 30;
const ROW_H: i32 = 28;

/// Legend rows (indices into `items`) and item widths, packed left to right within `width`.
fn legend_layout<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    items: &[LegendItem],
    width: i32,
) -> Drawn<Vec<Vec<(usize, i32)>>> {
    let style = text(LEGEND_PX);
    let mut rows: Vec<Vec<(usize, i32)>> = Vec::new();
    let mut row_w = 0;
    for (i, item) in items.iter().enumerate() {
        let (tw, _) = area.estimate_text_size(&item.label, &style).or_msg()?;
        let w = SAMPLE_W + SAMPLE_GAP + i32::try_from(tw).unwrap_or(i32::MAX / 4);
        match rows.last_mut() {
            Some(row) if row_w + ITEM_GAP + w <= width => {
                row.push((i, w));
                row_w += ITEM_GAP + w;
            }
            _ => {
                rows.push(vec![(i, w)]);
                row_w = w;
            }
        }
    }
    Ok(rows)
}

/// Height in pixels the legend strip needs in an area of the given width.
pub(crate) fn legend_height<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    items: &[LegendItem],
) -> Drawn<u32> {
    let width = area.dim_in_pixel().0 as i32 - 40;
    let rows = legend_layout(area, items, width)?.len() as i32;
    Ok(u32::try_from(rows * ROW_H + 14).unwrap_or(0))
}

/// Draws the legend as centred rows of "line sample + label" above the charts, where it
/// never hides data.
pub(crate) fn draw_legend<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, items: &[LegendItem]) -> Drawn {
    let (w, _) = area.dim_in_pixel();
    let w = w as i32;
    let rows = legend_layout(area, items, w - 40)?;
    let style = text(LEGEND_PX).pos(Pos::new(HPos::Left, VPos::Center));
    for (r, row) in rows.iter().enumerate() {
        let total: i32 = row.iter().map(|(_, iw)| iw).sum::<i32>() + ITEM_GAP * (row.len() as i32 - 1);
        let mut x = (w - total) / 2;
        let y = 4 + r as i32 * ROW_H + ROW_H / 2;
        for &(i, iw) in row {
            let item = &items[i];
            let line = item.color.stroke_width(item.stroke + 1);
            area.draw(&PathElement::new(vec![(x, y), (x + SAMPLE_W, y)], line)).or_msg()?;
            let mid = (x + SAMPLE_W / 2, y);
            match item.marker {
                Marker::None => {}
                Marker::Circle => area.draw(&Circle::new(mid, 5, item.color.filled())).or_msg()?,
                Marker::Triangle => area.draw(&TriangleMarker::new(mid, 7, item.color.filled())).or_msg()?,
            }
            area.draw(&Text::new(item.label.clone(), (x + SAMPLE_W + SAMPLE_GAP, y), style.clone()))
                .or_msg()?;
            x += iw + ITEM_GAP;
        }
    }
    Ok(())
}

/// Margins and label-area sizes of every chart panel.
const MARGIN: u32 = 12;
const X_LABEL_AREA: u32 = 52;
const Y_LABEL_AREA: u32 = 84;

/// Builds a chart on `area` whose ranges are chosen from the plotting area's pixel size by
/// `ranges`, so equal-aspect panels can fit their data exactly.
pub(crate) fn build_chart<'a, DB: DrawingBackend>(
    area: &'a DrawingArea<DB, Shift>,
    ranges: impl FnOnce((u32, u32)) -> Bounds,
) -> Drawn<(Chart<'a, DB>, Bounds)> {
    let builder = || {
        let mut b = ChartBuilder::on(area);
        b.margin(MARGIN)
            .margin_right(MARGIN * 2)
            .x_label_area_size(X_LABEL_AREA)
            .y_label_area_size(Y_LABEL_AREA);
        b
    };
    // Building a chart without a caption draws nothing, so a probe chart measures the
    // plotting area for free.
    let probe = builder().build_cartesian_2d(0.0..1.0, 0.0..1.0).or_msg()?;
    let dim = probe.plotting_area().dim_in_pixel();
    drop(probe);
    let b = ranges(dim);
    let chart = builder().build_cartesian_2d(b.x0..b.x1, b.y0..b.y1).or_msg()?;
    Ok((chart, b))
}

/// Grid, axes, tick labels and axis descriptions for a chart with ranges `b`.
pub(crate) fn draw_mesh<DB: DrawingBackend>(
    chart: &mut Chart<'_, DB>,
    b: &Bounds,
    x_desc: &str,
    y_desc: &str,
    (x_labels, y_labels): (usize, usize),
) -> Drawn {
    let (xs, ys) = (b.width(), b.height());
    let fx = move |v: &f64| tick_label(*v, xs, x_labels);
    let fy = move |v: &f64| tick_label(*v, ys, y_labels);
    chart
        .configure_mesh()
        .x_labels(x_labels)
        .y_labels(y_labels)
        .x_label_formatter(&fx)
        .y_label_formatter(&fy)
        .x_desc(x_desc)
        .y_desc(y_desc)
        .label_style(text(LABEL_PX))
        .axis_desc_style(text(DESC_PX))
        .max_light_lines(1)
        .light_line_style(GRID_LIGHT)
        .bold_line_style(GRID_BOLD)
        .axis_style(RGBColor(90, 90, 90))
        .draw()
        .or_msg()?;
    // Close the frame on the top and right, which the mesh leaves open.
    chart
        .plotting_area()
        .draw(&Rectangle::new([(b.x0, b.y0), (b.x1, b.y1)], RGBColor(90, 90, 90).stroke_width(1)))
        .or_msg()
}

/// The figure's drawable area: `root` less a white outer margin.
pub(crate) fn page<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>) -> Drawn<DrawingArea<DB, Shift>> {
    root.fill(&WHITE).or_msg()?;
    Ok(root.margin(10, 6, 6, 10))
}

/// Draws `title` centred at the top of `area` and returns the rest of the area.
pub(crate) fn titled<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    title: &str,
    px: u32,
) -> Drawn<DrawingArea<DB, Shift>> {
    area.titled(title, text(px)).or_msg()
}
