//! The heatmap: a value over a grid of two swept parameters (or one, as a single row), a
//! cell per combination coloured on a perceptually uniform scale (viridis, readable with
//! colour-vision deficiency and in greyscale) with a colour bar; each cell's value is
//! printed when the cells are large enough to hold it.
//!
//! A cell without a value (no case, or a value that is not finite, e.g. a run that
//! diverged) is grey with a cross, never a colour of the scale, so a failure is seen.
//! Columns and rows are categories in the order given (a sweep's values need not be evenly
//! spaced); rows run bottom to top, as a y axis does.

use std::path::Path;

use plotters::coord::Shift;
use plotters::prelude::*;
use plotters::style::FontTransform;
use plotters::style::text_anchor::{HPos, Pos, VPos};

use crate::style::{DESC_PX, Drawn, LABEL_PX, OrMessage, TITLE_PX, page, text, titled};
use crate::{FigureError, Format};

/// Width and height of a heatmap of two or more rows, pixels (also the SVG canvas).
pub const HEATMAP_FIGURE_SIZE: (u32, u32) = (1200, 850);

/// Width and height of a single-row heatmap (one swept parameter), pixels.
pub const HEATMAP_ROW_FIGURE_SIZE: (u32, u32) = (1200, 420);

/// Most columns or rows a heatmap draws: beyond it a cell is narrower than two pixels.
pub const MAX_HEATMAP_SIDE: usize = 400;

/// File stem named in this figure's errors.
const STEM: &str = "heatmap";

/// A cell without a value, and the cross drawn over it.
const MISSING_FILL: RGBColor = RGBColor(222, 222, 222);
const MISSING_MARK: RGBColor = RGBColor(140, 140, 140);

/// Steps of the colour bar's gradient: smooth to the eye, small in SVG.
const BAR_STEPS: i32 = 128;

/// Viridis at nine evenly spaced stops (matplotlib's table), interpolated linearly.
const VIRIDIS: [(u8, u8, u8); 9] = [
    (68, 1, 84),
    (71, 44, 122),
    (59, 81, 139),
    (44, 113, 142),
    (33, 144, 141),
    (39, 173, 129),
    (92, 200, 99),
    (170, 220, 50),
    (253, 231, 37),
];

/// How values map to colours.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default)]
pub enum ColourScale {
    /// Evenly in value.
    #[default]
    Linear,
    /// Evenly in log10 of the value; every value must then be above zero.
    Log,
}

/// A value over a grid of two parameters (columns by rows).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct HeatmapFigure {
    /// Drawn at the top.
    pub title: String,
    /// Description of the columns' parameter, e.g. `"controller.kx"`.
    pub x_label: String,
    /// One label per column, left to right.
    pub x_values: Vec<String>,
    /// Description of the rows' parameter (blank for a single row).
    pub y_label: String,
    /// One label per row, bottom to top (one blank entry for a single row).
    pub y_values: Vec<String>,
    /// `values[row][column]`; `None` or a non-finite value is a cell without a value.
    pub values: Vec<Vec<Option<f64>>>,
    /// Description of the colour bar, with its unit.
    pub value_label: String,
    /// Linear or logarithmic colours.
    pub scale: ColourScale,
}

/// The size a heatmap is drawn at: [`HEATMAP_ROW_FIGURE_SIZE`] for one row, else
/// [`HEATMAP_FIGURE_SIZE`].
#[must_use]
pub fn heatmap_size(figure: &HeatmapFigure) -> (u32, u32) {
    if figure.y_values.len() == 1 { HEATMAP_ROW_FIGURE_SIZE } else { HEATMAP_FIGURE_SIZE }
}

/// Draws `figure` into `path` in `format`. Nothing is written unless it can be drawn.
///
/// # Errors
/// As [`render_heatmap`], and [`FigureError::Io`] when the file cannot be written.
pub fn draw_heatmap(figure: &HeatmapFigure, path: &Path, format: Format) -> Result<(), FigureError> {
    let bytes = render_heatmap(figure, format)?;
    std::fs::write(path, bytes).map_err(|cause| FigureError::Io { path: path.to_path_buf(), cause })
}

/// Renders `figure` in memory at [`heatmap_size`] and returns the file's bytes (the same
/// input, the same bytes).
///
/// # Errors
/// [`FigureError::EmptyData`] for a grid without columns or rows; [`FigureError::Plot`]
/// when the labels do not match the values' shape, a side exceeds [`MAX_HEATMAP_SIDE`], or
/// a log scale is given a value not above zero; [`FigureError::NoFont`] or
/// [`FigureError::BadFont`] without a usable font.
pub fn render_heatmap(figure: &HeatmapFigure, format: Format) -> Result<Vec<u8>, FigureError> {
    let prepared = prepare(figure)?;
    crate::ensure_font()?;
    let size = heatmap_size(figure);
    let result = match format {
        Format::Png => crate::render::png(size, |root| draw(root, &prepared)),
        Format::Svg => crate::render::svg(size, |root| draw(root, &prepared)),
    };
    result.map_err(|message| FigureError::Plot { figure: STEM, message })
}

/// The colour range: the finite values' extent, mapped in value or log10 of it.
#[derive(Debug, Clone, Copy, PartialEq)]
struct Range {
    lo: f64,
    hi: f64,
    scale: ColourScale,
}

impl Range {
    fn map(self, v: f64) -> f64 {
        match self.scale {
            ColourScale::Linear => v,
            ColourScale::Log => v.log10(),
        }
    }

    /// Where `v` falls on the bar, 0 to 1 (the middle when every value is the same).
    fn fraction(self, v: f64) -> f64 {
        let (lo, hi) = (self.map(self.lo), self.map(self.hi));
        if hi > lo { ((self.map(v) - lo) / (hi - lo)).clamp(0.0, 1.0) } else { 0.5 }
    }

    /// The value at fraction `f` of the bar.
    fn value_at(self, f: f64) -> f64 {
        let (lo, hi) = (self.map(self.lo), self.map(self.hi));
        let m = lo + f * (hi - lo);
        match self.scale {
            ColourScale::Linear => m,
            ColourScale::Log => 10f64.powf(m),
        }
    }
}

#[derive(Debug, Clone, PartialEq)]
struct Prepared {
    title: String,
    x_label: String,
    x_values: Vec<String>,
    y_label: String,
    y_values: Vec<String>,
    /// `cells[row][column]`: the finite value, or the text of a missing one.
    cells: Vec<Vec<Result<f64, &'static str>>>,
    value_label: String,
    /// `None` when no cell has a value.
    range: Option<Range>,
}

fn invalid(message: String) -> FigureError {
    FigureError::Plot { figure: STEM, message }
}

/// Checks the shape and the scale, and finds the colour range.
fn prepare(figure: &HeatmapFigure) -> Result<Prepared, FigureError> {
    let (columns, rows) = (figure.x_values.len(), figure.y_values.len());
    if columns == 0 || rows == 0 {
        return Err(FigureError::EmptyData { figure: STEM });
    }
    if columns > MAX_HEATMAP_SIDE || rows > MAX_HEATMAP_SIDE {
        return Err(invalid(format!(
            "{columns} columns by {rows} rows: at most {MAX_HEATMAP_SIDE} of either are drawn"
        )));
    }
    if figure.values.len() != rows {
        return Err(invalid(format!("{rows} row labels but {} rows of values", figure.values.len())));
    }
    if let Some((r, row)) = figure.values.iter().enumerate().find(|(_, row)| row.len() != columns) {
        return Err(invalid(format!("row {r} has {} values for {columns} column labels", row.len())));
    }
    let cells: Vec<Vec<Result<f64, &'static str>>> = figure
        .values
        .iter()
        .map(|row| {
            row.iter()
                .map(|v| match v {
                    None => Err("missing"),
                    Some(v) if v.is_nan() => Err("NaN"),
                    Some(v) if v.is_infinite() => Err(if *v > 0.0 { "inf" } else { "-inf" }),
                    Some(v) => Ok(*v),
                })
                .collect()
        })
        .collect();
    let finite = cells.iter().flatten().filter_map(|c| c.ok());
    let (lo, hi) =
        finite.clone().fold((f64::INFINITY, f64::NEG_INFINITY), |(lo, hi), v| (lo.min(v), hi.max(v)));
    if figure.scale == ColourScale::Log
        && let Some(v) = finite.clone().find(|v| *v <= 0.0)
    {
        return Err(invalid(format!("a log colour scale needs values above zero, and one is {v}")));
    }
    let range = (lo <= hi).then_some(Range { lo, hi, scale: figure.scale });
    Ok(Prepared {
        title: figure.title.clone(),
        x_label: figure.x_label.clone(),
        x_values: figure.x_values.clone(),
        y_label: figure.y_label.clone(),
        y_values: figure.y_values.clone(),
        cells,
        value_label: figure.value_label.clone(),
        range,
    })
}

/// Viridis at `f` (0 to 1).
fn colour(f: f64) -> RGBColor {
    let f = if f.is_finite() { f.clamp(0.0, 1.0) } else { 0.0 };
    let x = f * (VIRIDIS.len() - 1) as f64;
    let i = (x.floor() as usize).min(VIRIDIS.len() - 2);
    let t = x - i as f64;
    let mix = |a: u8, b: u8| (f64::from(a) + t * (f64::from(b) - f64::from(a))).round() as u8;
    let (a, b) = (VIRIDIS[i], VIRIDIS[i + 1]);
    RGBColor(mix(a.0, b.0), mix(a.1, b.1), mix(a.2, b.2))
}

/// Dark text on light cells, white on dark ones.
fn text_colour(c: RGBColor) -> RGBColor {
    let luminance = 0.2126 * f64::from(c.0) + 0.7152 * f64::from(c.1) + 0.0722 * f64::from(c.2);
    if luminance > 140.0 { RGBColor(20, 20, 20) } else { WHITE }
}

/// A value in `digits` significant digits: `0.28`, `12.3`, `2.02e-4`, `1.50e5` (three).
fn format_value(v: f64, digits: usize) -> String {
    let digits = digits.max(1);
    let a = v.abs();
    if a == 0.0 {
        return "0".to_owned();
    }
    if (0.01..10_000.0).contains(&a) {
        let decimals = (digits as f64 - 1.0 - a.log10().floor()).max(0.0) as usize;
        let s = format!("{v:.decimals$}");
        // `0.280` reads as more precise than it is; trailing zeros go.
        if s.contains('.') { s.trim_end_matches('0').trim_end_matches('.').to_owned() } else { s }
    } else {
        format!("{v:.prec$e}", prec = digits - 1)
    }
}

/// Significant digits that tell the range's ends apart: three, more for a narrow range
/// (`1.128e-3` and `1.167e-3`, not `1.13e-3` twice), at most six.
fn digits_for(range: Option<Range>) -> usize {
    let Some(Range { lo, hi, .. }) = range else { return 3 };
    let magnitude = lo.abs().max(hi.abs());
    if hi <= lo || magnitude == 0.0 {
        return 3;
    }
    ((magnitude / (hi - lo)).log10().ceil() as i64 + 2).clamp(3, 6) as usize
}

fn width<DB: DrawingBackend>(area: &DrawingArea<DB, Shift>, s: &str, style: &TextStyle<'_>) -> Drawn<i32> {
    let (w, _) = area.estimate_text_size(s, style).or_msg()?;
    Ok(i32::try_from(w).unwrap_or(i32::MAX / 4))
}

/// Every `stride`-th label is drawn, `stride` chosen so neighbours do not overlap.
fn stride(label_extent: i32, cell_extent: f64) -> usize {
    let needed = f64::from(label_extent + 10);
    (needed / cell_extent.max(1e-9)).ceil().max(1.0) as usize
}

const BAR_AREA: i32 = 190;
const BAR_W: i32 = 28;
const X_AREA: i32 = 78;

fn draw<DB: DrawingBackend>(root: &DrawingArea<DB, Shift>, p: &Prepared) -> Drawn {
    let body = titled(&page(root)?, &p.title, TITLE_PX)?;
    let (w, h) = body.dim_in_pixel();
    let (w, h) = (i32::try_from(w).unwrap_or(0), i32::try_from(h).unwrap_or(0));
    let label = text(LABEL_PX);
    let y_label_w =
        p.y_values.iter().map(|s| width(&body, s, &label)).try_fold(0, |m, w| w.map(|w| m.max(w)))?;
    let y_desc = if p.y_label.trim().is_empty() { 0 } else { DESC_PX as i32 + 16 };
    let left = y_label_w + y_desc + 20;
    let (x0, x1, y0, y1) = (left, w - BAR_AREA, 16, h - X_AREA);
    if x1 - x0 < 40 || y1 - y0 < 20 {
        return Err(format!("the labels leave no room for the cells ({w}x{h} px)"));
    }
    let (columns, rows) = (p.x_values.len(), p.y_values.len());
    let cell_w = f64::from(x1 - x0) / columns as f64;
    let cell_h = f64::from(y1 - y0) / rows as f64;
    let column_x = |c: usize| x0 + (cell_w * c as f64).round() as i32;
    // Row 0 at the bottom.
    let row_y = |r: usize| y1 - (cell_h * r as f64).round() as i32;

    // Values are printed only if the widest fits its cell with a margin.
    let digits = digits_for(p.range);
    let texts: Vec<Vec<String>> = p
        .cells
        .iter()
        .map(|row| row.iter().map(|c| c.map_or_else(str::to_owned, |v| format_value(v, digits))).collect())
        .collect();
    let widest =
        texts.iter().flatten().map(|s| width(&body, s, &label)).try_fold(0, |m, w| w.map(|w| m.max(w)))?;
    let print_values = f64::from(widest + 8) <= cell_w && f64::from(LABEL_PX as i32 + 6) <= cell_h;

    for (r, row) in p.cells.iter().enumerate() {
        for (c, cell) in row.iter().enumerate() {
            let (left, right, top, bottom) = (column_x(c), column_x(c + 1), row_y(r + 1), row_y(r));
            let fill = match (cell, p.range) {
                (Ok(v), Some(range)) => colour(range.fraction(*v)),
                _ => MISSING_FILL,
            };
            body.draw(&Rectangle::new([(left, top), (right, bottom)], fill.filled())).or_msg()?;
            if cell.is_err() {
                let mark = MISSING_MARK.stroke_width(1);
                body.draw(&PathElement::new(vec![(left, top), (right, bottom)], mark)).or_msg()?;
                body.draw(&PathElement::new(vec![(left, bottom), (right, top)], mark)).or_msg()?;
            }
            if print_values {
                let colour = if cell.is_ok() { text_colour(fill) } else { RGBColor(60, 60, 60) };
                let style = label.clone().color(&colour).pos(Pos::new(HPos::Center, VPos::Center));
                let centre = ((left + right) / 2, (top + bottom) / 2);
                let s = &texts[r][c];
                if cell.is_err() {
                    // On a white plate, so the cross does not run through the word.
                    let half = width(&body, s, &label)? / 2 + 3;
                    let plate = [(centre.0 - half, centre.1 - 10), (centre.0 + half, centre.1 + 10)];
                    body.draw(&Rectangle::new(plate, MISSING_FILL.filled())).or_msg()?;
                }
                body.draw(&Text::new(s.clone(), centre, style)).or_msg()?;
            }
        }
    }
    let frame = RGBColor(90, 90, 90).stroke_width(1);
    body.draw(&Rectangle::new([(x0, y0), (x1, y1)], frame)).or_msg()?;

    // Column labels under the cells, every n-th when they would overlap.
    let x_widest =
        p.x_values.iter().map(|s| width(&body, s, &label)).try_fold(0, |m, w| w.map(|w| m.max(w)))?;
    let top_centre = label.clone().pos(Pos::new(HPos::Center, VPos::Top));
    for c in (0..columns).step_by(stride(x_widest, cell_w)) {
        let x = (column_x(c) + column_x(c + 1)) / 2;
        body.draw(&PathElement::new(vec![(x, y1), (x, y1 + 5)], frame)).or_msg()?;
        body.draw(&Text::new(p.x_values[c].clone(), (x, y1 + 9), top_centre.clone())).or_msg()?;
    }
    let desc_top = text(DESC_PX).pos(Pos::new(HPos::Center, VPos::Top));
    body.draw(&Text::new(p.x_label.clone(), ((x0 + x1) / 2, y1 + 40), desc_top)).or_msg()?;

    // Row labels left of the cells.
    let right_centre = label.clone().pos(Pos::new(HPos::Right, VPos::Center));
    for r in (0..rows).step_by(stride(LABEL_PX as i32, cell_h)) {
        if p.y_values[r].is_empty() {
            continue;
        }
        let y = (row_y(r) + row_y(r + 1)) / 2;
        body.draw(&PathElement::new(vec![(x0 - 5, y), (x0, y)], frame)).or_msg()?;
        body.draw(&Text::new(p.y_values[r].clone(), (x0 - 9, y), right_centre.clone())).or_msg()?;
    }
    if y_desc > 0 {
        let rotated =
            text(DESC_PX).transform(FontTransform::Rotate270).pos(Pos::new(HPos::Center, VPos::Center));
        body.draw(&Text::new(p.y_label.clone(), (y_desc / 2, (y0 + y1) / 2), rotated)).or_msg()?;
    }
    draw_colour_bar(&body, p, (x1 + 24, y0, y1))
}

/// The bar right of the cells: the gradient with five ticks, a grey swatch for cells
/// without a value when there are any, and the bar's description.
fn draw_colour_bar<DB: DrawingBackend>(
    area: &DrawingArea<DB, Shift>,
    p: &Prepared,
    (bx, y0, y1): (i32, i32, i32),
) -> Drawn {
    let frame = RGBColor(90, 90, 90).stroke_width(1);
    let label = text(LABEL_PX);
    let any_missing = p.cells.iter().flatten().any(Result::is_err);
    // Room under the bar for the "no value" swatch.
    let bar_bottom = if any_missing { y1 - 44 } else { y1 };
    let bar_h = bar_bottom - y0;
    let left_centre = label.clone().pos(Pos::new(HPos::Left, VPos::Center));
    match p.range {
        Some(range) => {
            for k in 0..BAR_STEPS {
                let top = bar_bottom - bar_h * (k + 1) / BAR_STEPS;
                let bottom = bar_bottom - bar_h * k / BAR_STEPS;
                let f = (f64::from(k) + 0.5) / f64::from(BAR_STEPS);
                area.draw(&Rectangle::new([(bx, top), (bx + BAR_W, bottom)], colour(f).filled())).or_msg()?;
            }
            let ticks: Vec<f64> =
                if range.hi > range.lo { vec![0.0, 0.25, 0.5, 0.75, 1.0] } else { vec![0.5] };
            for f in ticks {
                let y = bar_bottom - (f * f64::from(bar_h)).round() as i32;
                let value = if range.hi > range.lo { range.value_at(f) } else { range.lo };
                area.draw(&PathElement::new(vec![(bx + BAR_W, y), (bx + BAR_W + 5, y)], frame)).or_msg()?;
                area.draw(&Text::new(
                    format_value(value, digits_for(p.range)),
                    (bx + BAR_W + 8, y),
                    left_centre.clone(),
                ))
                .or_msg()?;
            }
        }
        None => {
            area.draw(&Rectangle::new([(bx, y0), (bx + BAR_W, bar_bottom)], MISSING_FILL.filled()))
                .or_msg()?;
            let rotated =
                label.clone().transform(FontTransform::Rotate270).pos(Pos::new(HPos::Center, VPos::Center));
            area.draw(&Text::new("no finite value", (bx + BAR_W + 14, (y0 + bar_bottom) / 2), rotated))
                .or_msg()?;
        }
    }
    area.draw(&Rectangle::new([(bx, y0), (bx + BAR_W, bar_bottom)], frame)).or_msg()?;
    if any_missing {
        let (top, bottom) = (y1 - 22, y1);
        area.draw(&Rectangle::new([(bx, top), (bx + BAR_W, bottom)], MISSING_FILL.filled())).or_msg()?;
        let mark = MISSING_MARK.stroke_width(1);
        area.draw(&PathElement::new(vec![(bx, top), (bx + BAR_W, bottom)], mark)).or_msg()?;
        area.draw(&PathElement::new(vec![(bx, bottom), (bx + BAR_W, top)], mark)).or_msg()?;
        area.draw(&Rectangle::new([(bx, top), (bx + BAR_W, bottom)], frame)).or_msg()?;
        area.draw(&Text::new("no value", (bx + BAR_W + 8, (top + bottom) / 2), left_centre)).or_msg()?;
    }
    let (w, _) = area.dim_in_pixel();
    let desc_x = i32::try_from(w).unwrap_or(0) - DESC_PX as i32;
    let rotated = text(DESC_PX).transform(FontTransform::Rotate270).pos(Pos::new(HPos::Center, VPos::Center));
    area.draw(&Text::new(p.value_label.clone(), (desc_x, (y0 + bar_bottom) / 2), rotated)).or_msg()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn figure(rows: usize, columns: usize) -> HeatmapFigure {
        HeatmapFigure {
            title: "Sweep — ensemble RMS y error (m)".into(),
            x_label: "controller.kx".into(),
            x_values: (0..columns).map(|c| format!("{}", 0.1 * (c + 1) as f64)).collect(),
            y_label: if rows == 1 { String::new() } else { "controller.ktheta".into() },
            y_values: (0..rows)
                .map(|r| if rows == 1 { String::new() } else { format!("{}", r + 1) })
                .collect(),
            values: (0..rows)
                .map(|r| (0..columns).map(|c| Some(1e-4 * (1 + r * columns + c) as f64)).collect())
                .collect(),
            value_label: "ensemble RMS y error (m)".into(),
            scale: ColourScale::Linear,
        }
    }

    fn png_size(bytes: &[u8]) -> (u32, u32) {
        assert_eq!(&bytes[..8], b"\x89PNG\r\n\x1a\n", "PNG signature");
        let be = |b: &[u8]| u32::from_be_bytes([b[0], b[1], b[2], b[3]]);
        (be(&bytes[16..20]), be(&bytes[20..24]))
    }

    #[test]
    fn renders_png_and_svg_at_the_grid_or_row_size() {
        for (rows, size) in [(3, HEATMAP_FIGURE_SIZE), (1, HEATMAP_ROW_FIGURE_SIZE)] {
            let f = figure(rows, 4);
            assert_eq!(heatmap_size(&f), size);
            let png = render_heatmap(&f, Format::Png).unwrap();
            assert!(png.len() > 5_000, "{} bytes", png.len());
            assert_eq!(png_size(&png), size);
            let svg = String::from_utf8(render_heatmap(&f, Format::Svg).unwrap()).unwrap();
            assert!(svg.starts_with("<svg") && svg.trim_end().ends_with("</svg>"));
            assert!(svg.contains(&format!(r#"width="{}" height="{}""#, size.0, size.1)));
            for label in ["controller.kx", "ensemble RMS y error (m)", "0.3"] {
                assert!(svg.contains(label), "{rows} rows: no {label:?}");
            }
            assert_eq!(svg.contains("controller.ktheta"), rows > 1);
            // A small grid prints each cell's value.
            assert!(svg.contains(">1.00e-4<") || svg.contains("1.00e-4"), "values printed");
            assert_eq!(render_heatmap(&f, Format::Png).unwrap(), png, "same input, same bytes");
        }
    }

    #[test]
    fn missing_and_non_finite_cells_are_drawn_apart_from_the_scale() {
        let mut f = figure(2, 3);
        f.values[0][1] = None;
        f.values[1][2] = Some(f64::NAN);
        f.values[1][0] = Some(f64::INFINITY);
        let p = prepare(&f).unwrap();
        assert_eq!(p.cells[0][1], Err("missing"));
        assert_eq!(p.cells[1][2], Err("NaN"));
        assert_eq!(p.cells[1][0], Err("inf"));
        let range = p.range.unwrap();
        assert_eq!((range.lo, range.hi), (1e-4, 5e-4));
        let svg = String::from_utf8(render_heatmap(&f, Format::Svg).unwrap()).unwrap();
        for word in ["missing", "NaN", "inf", "no value"] {
            assert!(svg.contains(word), "no {word:?}");
        }
        // Every cell without a value: still drawn, with no finite range at all.
        f.values = vec![vec![None; 3]; 2];
        assert_eq!(prepare(&f).unwrap().range, None);
        assert!(
            String::from_utf8(render_heatmap(&f, Format::Svg).unwrap()).unwrap().contains("no finite value")
        );
    }

    #[test]
    fn large_grids_skip_cell_text_and_thin_out_labels() {
        let f = figure(60, 150);
        let svg = String::from_utf8(render_heatmap(&f, Format::Svg).unwrap()).unwrap();
        assert!(!svg.contains("e-4<"), "no cell text on a 150 x 60 grid");
        assert!(svg.matches("<text").count() < 150, "labels thinned: {}", svg.matches("<text").count());
        assert_eq!(png_size(&render_heatmap(&f, Format::Png).unwrap()), HEATMAP_FIGURE_SIZE);
    }

    #[test]
    fn the_colour_scale_maps_linearly_or_by_decade() {
        let linear = Range { lo: 1.0, hi: 3.0, scale: ColourScale::Linear };
        assert_eq!(linear.fraction(2.0), 0.5);
        assert_eq!(linear.value_at(0.25), 1.5);
        let log = Range { lo: 1e-4, hi: 1e-2, scale: ColourScale::Log };
        assert!((log.fraction(1e-3) - 0.5).abs() < 1e-12);
        assert!((log.value_at(0.5) - 1e-3).abs() < 1e-15);
        assert_eq!(Range { lo: 2.0, hi: 2.0, scale: ColourScale::Log }.fraction(2.0), 0.5);
        assert_eq!(colour(0.0), RGBColor(68, 1, 84));
        assert_eq!(colour(1.0), RGBColor(253, 231, 37));
        assert_eq!(colour(f64::NAN), colour(0.0));
        assert_eq!(text_colour(colour(0.0)), WHITE);
        assert_ne!(text_colour(colour(1.0)), WHITE);
    }

    #[test]
    fn values_print_in_enough_significant_digits_to_differ() {
        assert_eq!(format_value(0.28, 3), "0.28");
        assert_eq!(format_value(12.345, 3), "12.3");
        assert_eq!(format_value(0.000_202_24, 3), "2.02e-4");
        assert_eq!(format_value(150_000.0, 3), "1.50e5");
        assert_eq!(format_value(0.0, 3), "0");
        assert_eq!(format_value(-1.5, 3), "-1.5");
        assert_eq!(format_value(100.0, 3), "100");
        assert_eq!(format_value(0.001_128_4, 4), "1.128e-3");
        let range = |lo, hi| Some(Range { lo, hi, scale: ColourScale::Linear });
        assert_eq!(digits_for(range(1e-4, 5e-4)), 3);
        assert_eq!(digits_for(range(1.128e-3, 1.167e-3)), 4);
        assert_eq!(digits_for(range(1.0, 1.0 + 1e-12)), 6);
        assert_eq!(digits_for(range(2.0, 2.0)), 3);
        assert_eq!(digits_for(None), 3);
    }

    #[test]
    fn bad_input_is_refused_with_an_error() {
        let mut f = figure(2, 3);
        f.values[1].pop();
        let e = render_heatmap(&f, Format::Png).unwrap_err().to_string();
        assert_eq!(e, "cannot draw heatmap: row 1 has 2 values for 3 column labels");
        let mut f = figure(2, 3);
        f.y_values.push("3".into());
        assert!(render_heatmap(&f, Format::Svg).unwrap_err().to_string().contains("3 row labels but 2 rows"));
        let empty = HeatmapFigure { x_values: vec![], ..figure(2, 3) };
        assert!(matches!(prepare(&empty), Err(FigureError::EmptyData { figure: STEM })));
        assert!(matches!(prepare(&HeatmapFigure::default()), Err(FigureError::EmptyData { .. })));
        let huge = figure(1, MAX_HEATMAP_SIDE + 1);
        assert!(render_heatmap(&huge, Format::Png).unwrap_err().to_string().contains("at most 400"));
        let mut log = figure(2, 2);
        log.scale = ColourScale::Log;
        assert!(render_heatmap(&log, Format::Png).is_ok());
        log.values[0][0] = Some(0.0);
        let e = render_heatmap(&log, Format::Png).unwrap_err().to_string();
        assert!(e.contains("a log colour scale needs values above zero, and one is 0"), "{e}");
    }

    #[test]
    fn draw_writes_the_file_and_names_a_bad_path() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("h.svg");
        draw_heatmap(&figure(2, 2), &path, Format::Svg).unwrap();
        assert!(std::fs::metadata(&path).unwrap().len() > 1000);
        let bad = dir.path().join("missing-dir").join("h.png");
        let e = draw_heatmap(&figure(2, 2), &bad, Format::Png).unwrap_err();
        assert!(matches!(&e, FigureError::Io { path, .. } if *path == bad), "{e}");
    }
}
