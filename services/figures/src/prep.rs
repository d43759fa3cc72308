//! Data preparation: dropping non-finite points, deterministic downsampling, axis ranges,
//! equal-aspect fitting and clipping polylines to a zoom window.
//!
//! Pure functions on `f64` pairs; nothing here knows about plotters.

/// Largest number of points drawn per line; longer series are downsampled.
pub const MAX_POINTS: usize = 4000;

/// An axis-aligned rectangle in data coordinates.
#[derive(Debug, Clone, Copy, PartialEq)]
pub(crate) struct Bounds {
    pub x0: f64,
    pub x1: f64,
    pub y0: f64,
    pub y1: f64,
}

impl Bounds {
    /// The smallest rectangle holding every point, or `None` for no points.
    pub fn of(points: impl IntoIterator<Item = (f64, f64)>) -> Option<Self> {
        points.into_iter().fold(None, |b, (x, y)| {
            Some(match b {
                None => Self { x0: x, x1: x, y0: y, y1: y },
                Some(b) => Self { x0: b.x0.min(x), x1: b.x1.max(x), y0: b.y0.min(y), y1: b.y1.max(y) },
            })
        })
    }

    pub fn width(&self) -> f64 {
        self.x1 - self.x0
    }

    pub fn height(&self) -> f64 {
        self.y1 - self.y0
    }

    pub fn centre(&self) -> (f64, f64) {
        (0.5 * (self.x0 + self.x1), 0.5 * (self.y0 + self.y1))
    }

    /// A square of half-side `half` around `centre`.
    pub fn square(centre: (f64, f64), half: f64) -> Self {
        Self { x0: centre.0 - half, x1: centre.0 + half, y0: centre.1 - half, y1: centre.1 + half }
    }

    /// Grows every side by `pad`, then widens a degenerate side to at least `min_span`.
    pub fn padded(&self, pad: f64, min_span: f64) -> Self {
        let (cx, cy) = self.centre();
        let hw = (0.5 * self.width() + pad).max(0.5 * min_span);
        let hh = (0.5 * self.height() + pad).max(0.5 * min_span);
        Self { x0: cx - hw, x1: cx + hw, y0: cy - hh, y1: cy + hh }
    }

    /// Widens one of the two ranges so one metre is the same number of pixels on both axes
    /// of a plotting area of `px_w` × `px_h` pixels.
    pub fn equal_aspect(&self, px_w: u32, px_h: u32) -> Self {
        let pw = f64::from(px_w.max(2) - 1);
        let ph = f64::from(px_h.max(2) - 1);
        let (w, h) = (self.width().max(f64::MIN_POSITIVE), self.height().max(f64::MIN_POSITIVE));
        let scale = (pw / w).min(ph / h); // pixels per metre
        let (cx, cy) = self.centre();
        let (hw, hh) = (0.5 * pw / scale, 0.5 * ph / scale);
        Self { x0: cx - hw, x1: cx + hw, y0: cy - hh, y1: cy + hh }
    }

    pub fn contains(&self, (x, y): (f64, f64)) -> bool {
        x >= self.x0 && x <= self.x1 && y >= self.y0 && y <= self.y1
    }
}

/// Keeps the points whose coordinates are both finite.
pub(crate) fn finite_xy(points: impl IntoIterator<Item = (f64, f64)>) -> Vec<(f64, f64)> {
    points.into_iter().filter(|(x, y)| x.is_finite() && y.is_finite()).collect()
}

/// Keeps every n-th point (n chosen so at most `max` remain) and always the last one, so a
/// path still ends where the robot ended.
pub(crate) fn stride_downsample(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    let max = max.max(2);
    if points.len() <= max {
        return points.to_vec();
    }
    // One slot is reserved for the final point.
    let step = points.len().div_ceil(max - 1);
    let mut out: Vec<(f64, f64)> = points.iter().copied().step_by(step).collect();
    if !(points.len() - 1).is_multiple_of(step) {
        out.extend(points.last().copied());
    }
    out
}

/// Min/max-per-bucket downsampling of a time series: each bucket contributes its lowest and
/// highest sample in time order, so noise envelopes and spikes survive. First and last
/// samples are always kept. At most `max` points remain.
pub(crate) fn minmax_downsample(points: &[(f64, f64)], max: usize) -> Vec<(f64, f64)> {
    let max = max.max(4);
    if points.len() <= max {
        return points.to_vec();
    }
    let n = points.len();
    // Two points per bucket, plus the two end points.
    let buckets = (max - 2) / 2;
    let mut out = Vec::with_capacity(max);
    out.push(points[0]);
    let inner = &points[1..n - 1];
    let size = inner.len().div_ceil(buckets);
    for chunk in inner.chunks(size) {
        let (mut lo, mut hi) = (0, 0);
        for (i, p) in chunk.iter().enumerate() {
            if p.1 < chunk[lo].1 {
                lo = i;
            }
            if p.1 > chunk[hi].1 {
                hi = i;
            }
        }
        let (a, b) = (lo.min(hi), lo.max(hi));
        out.push(chunk[a]);
        if b != a {
            out.push(chunk[b]);
        }
    }
    out.push(points[n - 1]);
    out
}

/// Splits a polyline into the pieces inside `window` (Liang–Barsky per segment), so zoom
/// panels do not draw lines across their axes.
pub(crate) fn clip_polyline(points: &[(f64, f64)], window: &Bounds) -> Vec<Vec<(f64, f64)>> {
    let mut pieces: Vec<Vec<(f64, f64)>> = Vec::new();
    let mut current: Vec<(f64, f64)> = Vec::new();
    if let [only] = points {
        if window.contains(*only) {
            pieces.push(vec![*only]);
        }
        return pieces;
    }
    for seg in points.windows(2) {
        let (a, b) = (seg[0], seg[1]);
        match clip_segment(a, b, window) {
            Some((ca, cb)) => {
                if current.last() != Some(&ca) {
                    if current.len() > 1 {
                        pieces.push(std::mem::take(&mut current));
                    }
                    current.clear();
                    current.push(ca);
                }
                current.push(cb);
                if cb != b {
                    pieces.push(std::mem::take(&mut current));
                }
            }
            None => {
                if current.len() > 1 {
                    pieces.push(std::mem::take(&mut current));
                }
                current.clear();
            }
        }
    }
    if current.len() > 1 {
        pieces.push(current);
    }
    pieces
}

fn clip_segment(a: (f64, f64), b: (f64, f64), w: &Bounds) -> Option<((f64, f64), (f64, f64))> {
    let (dx, dy) = (b.0 - a.0, b.1 - a.1);
    let (mut t0, mut t1) = (0.0_f64, 1.0_f64);
    for (p, q) in [(-dx, a.0 - w.x0), (dx, w.x1 - a.0), (-dy, a.1 - w.y0), (dy, w.y1 - a.1)] {
        if p == 0.0 {
            if q < 0.0 {
                return None;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
            if t0 > t1 {
                return None;
            }
        }
    }
    let at = |t: f64| {
        if t == 0.0 {
            a
        } else if t == 1.0 {
            b
        } else {
            (a.0 + t * dx, a.1 + t * dy)
        }
    };
    Some((at(t0), at(t1)))
}

/// Convex hull (Andrew's monotone chain), counter-clockwise, without repeating the first
/// point. Used to outline the formation shape from the robots' positions.
pub(crate) fn convex_hull(points: &[(f64, f64)]) -> Vec<(f64, f64)> {
    let mut p = points.to_vec();
    p.sort_by(|a, b| a.0.total_cmp(&b.0).then(a.1.total_cmp(&b.1)));
    p.dedup();
    if p.len() < 3 {
        return p;
    }
    let cross =
        |o: (f64, f64), a: (f64, f64), b: (f64, f64)| (a.0 - o.0) * (b.1 - o.1) - (a.1 - o.1) * (b.0 - o.0);
    let mut hull: Vec<(f64, f64)> = Vec::with_capacity(2 * p.len());
    for pass in 0..2 {
        let start = hull.len();
        let iter: Box<dyn Iterator<Item = &(f64, f64)>> =
            if pass == 0 { Box::new(p.iter()) } else { Box::new(p.iter().rev()) };
        for &q in iter {
            while hull.len() >= start + 2 && cross(hull[hull.len() - 2], hull[hull.len() - 1], q) <= 0.0 {
                hull.pop();
            }
            hull.push(q);
        }
        hull.pop();
    }
    hull
}

/// Symmetric range `±m` for error plots: the largest magnitude plus 15 %, or `fallback`
/// when all values are zero.
pub(crate) fn symmetric_limit(values: impl IntoIterator<Item = f64>, fallback: f64) -> f64 {
    let m = values.into_iter().fold(0.0_f64, |m, v| m.max(v.abs()));
    if m > 0.0 { 1.15 * m } else { fallback }
}

/// A tick-label formatter for an axis spanning `span` with about `labels` ticks: enough
/// decimals to tell ticks apart, trailing zeros trimmed, and no `-0`.
pub(crate) fn tick_label(v: f64, span: f64, labels: usize) -> String {
    let step = (span / labels.max(1) as f64).abs();
    let decimals =
        if step > 0.0 && step.is_finite() { (-step.log10().floor()).clamp(0.0, 12.0) as usize } else { 3 };
    let mut s = format!("{v:.decimals$}");
    if s.contains('.') {
        while s.ends_with('0') {
            s.pop();
        }
        if s.ends_with('.') {
            s.pop();
        }
    }
    if s == "-0" {
        s = "0".to_string();
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stride_keeps_ends_and_limit() {
        let pts: Vec<_> = (0..10_001).map(|i| (f64::from(i), 0.0)).collect();
        let d = stride_downsample(&pts, 4000);
        assert!(d.len() <= 4000, "{}", d.len());
        assert_eq!(d[0], pts[0]);
        assert_eq!(d.last(), pts.last());
    }

    #[test]
    fn minmax_keeps_spike() {
        let mut pts: Vec<_> = (0..100_000).map(|i| (f64::from(i), 0.0)).collect();
        pts[54_321].1 = 7.0;
        let d = minmax_downsample(&pts, 4000);
        assert!(d.len() <= 4000, "{}", d.len());
        assert!(d.contains(&(54_321.0, 7.0)));
        assert!(d.windows(2).all(|w| w[0].0 < w[1].0), "time order");
        assert_eq!(d.last(), pts.last());
    }

    #[test]
    fn clip_splits_at_window() {
        let w = Bounds { x0: 0.0, x1: 1.0, y0: 0.0, y1: 1.0 };
        let pts = [(-1.0, 0.5), (0.5, 0.5), (2.0, 0.5), (3.0, 0.5), (0.5, 0.2)];
        let pieces = clip_polyline(&pts, &w);
        assert_eq!(pieces.len(), 2, "{pieces:?}");
        assert_eq!(pieces[0], vec![(0.0, 0.5), (0.5, 0.5), (1.0, 0.5)]);
        // (3, 0.5) -> (0.5, 0.2) enters at x = 1 after 80 % of the way: y = 0.26.
        assert_eq!(pieces[1].len(), 2);
        assert!((pieces[1][0].0 - 1.0).abs() < 1e-12 && (pieces[1][0].1 - 0.26).abs() < 1e-12);
        assert_eq!(pieces[1][1], (0.5, 0.2));
    }

    #[test]
    fn hull_of_square_with_inner_point() {
        let h = convex_hull(&[(0.0, 0.0), (1.0, 0.0), (0.5, 0.5), (1.0, 1.0), (0.0, 1.0)]);
        assert_eq!(h, vec![(0.0, 0.0), (1.0, 0.0), (1.0, 1.0), (0.0, 1.0)]);
    }

    #[test]
    fn equal_aspect_matches_scales() {
        let b = Bounds { x0: 0.0, x1: 72.0, y0: -1.0, y1: 1.0 }.equal_aspect(1001, 201);
        let sx = 1000.0 / b.width();
        let sy = 200.0 / b.height();
        assert!((sx - sy).abs() < 1e-9);
        assert!(b.width() >= 72.0 && b.height() >= 2.0);
    }

    #[test]
    fn tick_labels_are_tidy() {
        assert_eq!(tick_label(0.002, 0.006, 10), "0.002");
        assert_eq!(tick_label(-0.0, 0.006, 10), "0");
        assert_eq!(tick_label(50.0, 240.0, 10), "50");
        assert_eq!(tick_label(-1.5, 3.0, 10), "-1.5");
    }
}
