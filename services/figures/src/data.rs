//! Plain input data for the figures: positions and tracking errors, no simulation types.
//!
//! Everything is owned `Vec`s of `f64` so that any producer (the Table-1 reproduction, an
//! MCAP analysis tool, a test) can fill it without depending on other Flotilla crates.

/// The path of one robot in the plane (Figure 2).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct Trajectory {
    /// Legend label, e.g. `"leader"` or `"follower 1"`.
    pub label: String,
    /// Positions `(x, y)` in metres, in time order. Non-finite points are skipped.
    pub points: Vec<(f64, f64)>,
}

/// The tracking error of one method (and noise level) over time (Figures 3-5).
#[derive(Debug, Clone, PartialEq, Default)]
pub struct ErrorSeries {
    /// Legend label, e.g. `"stable tracking, σ = 0.01"`.
    pub label: String,
    /// Samples in time order.
    pub points: Vec<ErrorPoint>,
}

/// One sample of tracking error.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct ErrorPoint {
    /// Time in seconds.
    pub t: f64,
    /// Error along x in metres.
    pub x: f64,
    /// Error along y in metres.
    pub y: f64,
    /// Heading error in degrees.
    pub theta_deg: f64,
}

/// Everything needed to draw Figures 2-5 of one run or one averaged experiment.
#[derive(Debug, Clone, PartialEq, Default)]
pub struct FigureSet {
    /// Prefix of every figure's title, e.g. `"Dai et al. 2010, σ = 0.01"`. May be empty.
    pub title: String,
    /// Robot paths for Figure 2. The first is drawn as the leader (black, thicker, triangle
    /// marker); the rest get palette colours in order.
    pub trajectories: Vec<Trajectory>,
    /// Error series for Figures 3-5, each drawn as its own coloured line. The legend lists
    /// them in order; they are drawn last to first, so the first stays on top where lines
    /// overlap.
    pub errors: Vec<ErrorSeries>,
}
