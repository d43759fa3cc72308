//! Flotilla's figures: the paper's Figure 2 (trajectories of the leader and followers) and
//! Figures 3-5 (x, y and θ tracking error over time, one line per method), as PNG and SVG;
//! the fleet-scaling figure ([`ScaleFigure`]: measurements against fleet size, log-log); and
//! the separation figure ([`SeparationFigure`]: the closest pair distance against time and
//! the safety distance `2r`, with the formation switches marked); and the heatmap
//! ([`HeatmapFigure`]: a value over a grid of two swept parameters, with a colour bar).
//!
//! Plain data in, files out: the inputs are [`FigureSet`]s of `f64`s, and the crate
//! depends on no other Flotilla crate, so the Table-1 reproduction and offline log
//! analysis tools can both use it.
//!
//! ```no_run
//! use flotilla_figures::{ErrorPoint, ErrorSeries, FigureSet, Format, Trajectory, draw_figures};
//!
//! # fn main() -> Result<(), flotilla_figures::FigureError> {
//! let set = FigureSet {
//!     title: "example".into(),
//!     trajectories: vec![Trajectory {
//!         label: "leader".into(),
//!         points: vec![(0.0, 0.0), (0.3, 0.0), (0.6, 0.01)],
//!     }],
//!     errors: vec![ErrorSeries {
//!         label: "stable tracking".into(),
//!         points: vec![ErrorPoint { t: 0.0, x: 1e-3, y: -2e-3, theta_deg: 0.5 }],
//!     }],
//! };
//! let written = draw_figures(&set, std::path::Path::new("out"), &[Format::Png, Format::Svg])?;
//! assert_eq!(written.len(), 8); // out/fig2_trajectories.png, out/fig2_trajectories.svg, ...
//! # Ok(()) }
//! ```
//!
//! Text needs a TrueType font at run time: `$FLOTILLA_FONT`, or DejaVu Sans from a standard
//! location (Debian: `apt-get install fonts-dejavu-core`); see [`font_search_paths`].
//! Output is deterministic: the same input gives the same bytes.

mod data;
mod error;
mod font;
mod heatmap;
mod prep;
mod render;
mod scaling;
mod separation;
mod style;
mod tracking;
mod trajectories;

use std::path::{Path, PathBuf};

pub use data::{ErrorPoint, ErrorSeries, FigureSet, Trajectory};
pub use error::FigureError;
pub use font::{FONT_ENV, ensure_font, font_search_paths};
pub use heatmap::{
    ColourScale, HEATMAP_FIGURE_SIZE, HEATMAP_ROW_FIGURE_SIZE, HeatmapFigure, MAX_HEATMAP_SIDE, draw_heatmap,
    heatmap_size, render_heatmap,
};
pub use prep::MAX_POINTS;
pub use scaling::{
    SCALE_FIGURE_SIZE, ScaleFigure, ScaleGuide, ScalePanel, ScaleSeries, draw_scale_figure,
    render_scale_figure,
};
pub use separation::{
    SEPARATION_FIGURE_SIZE, SeparationFigure, SeparationSeries, draw_separation_figure,
    render_separation_figure,
};

use tracking::Component;

/// Output file format.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Format {
    /// Raster image, 8-bit RGB.
    Png,
    /// Vector image; text uses the generic `sans-serif` family.
    Svg,
}

impl Format {
    /// File extension without the dot.
    pub fn extension(self) -> &'static str {
        match self {
            Self::Png => "png",
            Self::Svg => "svg",
        }
    }
}

/// One of the paper's figures.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Figure {
    /// Figure 2: trajectories of the leader and the followers.
    Trajectories,
    /// Figure 3: x tracking error over time.
    XError,
    /// Figure 4: y tracking error over time.
    YError,
    /// Figure 5: θ tracking error over time.
    ThetaError,
}

impl Figure {
    /// All four figures, in the paper's order.
    pub const ALL: [Self; 4] = [Self::Trajectories, Self::XError, Self::YError, Self::ThetaError];

    /// File name without extension, e.g. `"fig3_x_error"`.
    pub fn file_stem(self) -> &'static str {
        match self {
            Self::Trajectories => trajectories::STEM,
            Self::XError => Component::X.stem(),
            Self::YError => Component::Y.stem(),
            Self::ThetaError => Component::Theta.stem(),
        }
    }

    fn component(self) -> Option<Component> {
        match self {
            Self::Trajectories => None,
            Self::XError => Some(Component::X),
            Self::YError => Some(Component::Y),
            Self::ThetaError => Some(Component::Theta),
        }
    }
}

/// Image sizes in pixels (also the SVG canvas size).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub struct FigureOptions {
    /// Width and height of Figure 2.
    pub trajectory_size: (u32, u32),
    /// Width and height of Figures 3-5.
    pub error_size: (u32, u32),
}

impl Default for FigureOptions {
    fn default() -> Self {
        Self { trajectory_size: (1400, 1000), error_size: (1400, 650) }
    }
}

/// Smallest accepted figure size; below it the panels cannot be laid out.
pub const MIN_SIZE: (u32, u32) = (480, 360);

/// Draws figure 2 (trajectories) and figures 3, 4, 5 (x, y, θ error vs time, every
/// [`ErrorSeries`] as its own coloured line with a legend) into `dir`, in each requested
/// format, at the default sizes; returns the paths written, sorted.
///
/// `dir` is created if missing. Nothing is written unless every figure can be drawn.
pub fn draw_figures(set: &FigureSet, dir: &Path, formats: &[Format]) -> Result<Vec<PathBuf>, FigureError> {
    draw_figures_with(set, dir, formats, &FigureOptions::default())
}

/// [`draw_figures`] with explicit image sizes.
pub fn draw_figures_with(
    set: &FigureSet,
    dir: &Path,
    formats: &[Format],
    options: &FigureOptions,
) -> Result<Vec<PathBuf>, FigureError> {
    let mut formats = formats.to_vec();
    formats.sort_unstable();
    formats.dedup();
    let prepared = Figure::ALL.iter().map(|&f| prepare(set, f)).collect::<Result<Vec<_>, _>>()?;
    let mut outputs = Vec::new();
    for p in &prepared {
        for &format in &formats {
            let name = format!("{}.{}", p.figure().file_stem(), format.extension());
            outputs.push((dir.join(name), render(p, format, options)?));
        }
    }
    std::fs::create_dir_all(dir).map_err(|cause| FigureError::Io { path: dir.to_path_buf(), cause })?;
    let mut written = Vec::with_capacity(outputs.len());
    for (path, bytes) in outputs {
        std::fs::write(&path, bytes).map_err(|cause| FigureError::Io { path: path.clone(), cause })?;
        written.push(path);
    }
    written.sort();
    Ok(written)
}

/// Renders one figure in memory and returns the file's bytes.
pub fn render_figure(
    set: &FigureSet,
    figure: Figure,
    format: Format,
    options: &FigureOptions,
) -> Result<Vec<u8>, FigureError> {
    render(&prepare(set, figure)?, format, options)
}

/// A figure's data, validated and downsampled.
enum Prepared {
    Trajectories(trajectories::Prepared),
    Error(Figure, tracking::Prepared),
}

impl Prepared {
    fn figure(&self) -> Figure {
        match self {
            Self::Trajectories(_) => Figure::Trajectories,
            Self::Error(f, _) => *f,
        }
    }
}

fn prepare(set: &FigureSet, figure: Figure) -> Result<Prepared, FigureError> {
    Ok(match figure.component() {
        None => Prepared::Trajectories(trajectories::prepare(&set.title, &set.trajectories)?),
        Some(c) => Prepared::Error(figure, tracking::prepare(&set.title, &set.errors, c)?),
    })
}

fn render(p: &Prepared, format: Format, options: &FigureOptions) -> Result<Vec<u8>, FigureError> {
    let figure = p.figure();
    let size = match p {
        Prepared::Trajectories(_) => options.trajectory_size,
        Prepared::Error(..) => options.error_size,
    };
    if size.0 < MIN_SIZE.0 || size.1 < MIN_SIZE.1 {
        return Err(FigureError::InvalidSize {
            width: size.0,
            height: size.1,
            min_width: MIN_SIZE.0,
            min_height: MIN_SIZE.1,
        });
    }
    ensure_font()?;
    let result = match (format, p) {
        (Format::Png, Prepared::Trajectories(d)) => render::png(size, |r| trajectories::draw(r, d)),
        (Format::Png, Prepared::Error(_, d)) => render::png(size, |r| tracking::draw(r, d)),
        (Format::Svg, Prepared::Trajectories(d)) => render::svg(size, |r| trajectories::draw(r, d)),
        (Format::Svg, Prepared::Error(_, d)) => render::svg(size, |r| tracking::draw(r, d)),
    };
    result.map_err(|message| FigureError::Plot { figure: figure.file_stem(), message })
}

/// `"<set title> — <caption>"`, or just the caption for an untitled set.
fn figure_title(set_title: &str, caption: &str) -> String {
    if set_title.trim().is_empty() {
        caption.to_string()
    } else {
        format!("{} — {caption}", set_title.trim())
    }
}
