//! The crate's error type.

use std::path::PathBuf;

/// Why a figure could not be drawn or written.
#[derive(Debug, thiserror::Error)]
pub enum FigureError {
    /// Reading a font or writing an output file failed.
    #[error("I/O error on {}: {cause}", path.display())]
    Io {
        /// The file or directory involved.
        path: PathBuf,
        /// The underlying error. Told in the message, so not a `source()`: a caller
        /// printing the chain (`{e:#}`) names it once.
        cause: std::io::Error,
    },
    /// The plotting library or the PNG encoder reported an error.
    #[error("cannot draw {figure}: {message}")]
    Plot {
        /// File stem of the figure, e.g. `"fig3_x_error"`.
        figure: &'static str,
        /// What went wrong.
        message: String,
    },
    /// No usable font file was found for the figure text.
    #[error(
        "no font found for figure text; searched: {}. Set FLOTILLA_FONT to a .ttf file, or \
         install one with `apt-get install fonts-dejavu-core`",
        searched.iter().map(|p| p.display().to_string()).collect::<Vec<_>>().join(", ")
    )]
    NoFont {
        /// Every path that was tried, in order.
        searched: Vec<PathBuf>,
    },
    /// A font file was found but could not be parsed as TrueType/OpenType.
    #[error("{} is not a usable TrueType/OpenType font", path.display())]
    BadFont {
        /// The font file.
        path: PathBuf,
    },
    /// A figure has no finite points to draw.
    #[error("{figure} has no finite data points to draw")]
    EmptyData {
        /// File stem of the figure, e.g. `"fig2_trajectories"`.
        figure: &'static str,
    },
    /// A reference value of a figure cannot be drawn: the separation figure's safety
    /// distance `2r` is not a positive finite number of metres.
    #[error(
        "cannot draw {figure}: the safety distance 2r must be a positive finite number of metres, not {limit}"
    )]
    InvalidLimit {
        /// File stem of the figure, e.g. `"separation"`.
        figure: &'static str,
        /// The value given.
        limit: f64,
    },
    /// The requested image size is too small to lay out a figure.
    #[error("figure size {width}x{height} px is too small (minimum {min_width}x{min_height})")]
    InvalidSize {
        /// Requested width in pixels.
        width: u32,
        /// Requested height in pixels.
        height: u32,
        /// Smallest accepted width.
        min_width: u32,
        /// Smallest accepted height.
        min_height: u32,
    },
}
