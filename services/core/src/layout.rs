//! Formations of any size, generated from a shape, a count and a spacing instead of listed
//! follower by follower (a scenario's `[formation.generate]`).
//!
//! Every shape is laid out in the fleet leader's frame (`ahead`, `left`, metres; the
//! leader at the origin facing `+ahead`) and no two robots are closer than `spacing`. Each
//! follower follows a *nearby* robot rather than the fleet leader: a follower 30 m from the
//! leader would see every degree of the leader's heading error as half a metre of its
//! waypoint, so shapes are chained, each robot `spacing` (or `spacing·√2` on a wedge's
//! diagonal) from the robot it follows, and the farthest robot is a chain of many short
//! links from the leader rather than one long one.
//!
//! | shape | where follower `k` (1-based) stands | whom it follows |
//! |---|---|---|
//! | `line` | abreast of the leader, alternately right (odd `k`) and left, `⌈k/2⌉·spacing` out | the robot `spacing` inward on its side (the leader for `k ≤ 2`) |
//! | `column` | `k·spacing` behind | the one in front (`k − 1`) |
//! | `wedge` | `⌈k/2⌉·spacing` behind and to its side (right for odd `k`) | the one diagonally in front on its side |
//! | `grid` | rows of `columns` (default `⌈√count⌉`) behind the leader, centred, row by row from the front | the one in front in its column; in the first row the inward neighbour (the centre one: the leader) |
//! | `circle` | on a circle through the leader whose circumference is `(count + 1)·spacing`, evenly | its neighbour towards the leader, round both sides |
//! | `tree` | a grid as above, filled in breadth-first order of the tree | its parent in a tree of the given `branching`: `f1…fb` follow the leader, `f(b·i + 1)…f(b·i + b)` follow `fi` |
//!
//! A tree's links cannot all be short (a tree's levels grow exponentially, the plane only
//! quadratically): laid out compactly, as here, its longest links are about `√count` rows.
//! Follower ids are `<prefix>1` … `<prefix><count>`.

use std::f64::consts::PI;

use thiserror::Error;

use crate::angle::wrap_angle;
use crate::formation::{FollowerSlot, FormationSpec, RobotId, is_valid_robot_id};

/// The most followers a generated formation has: with the leader, 1024 robots, the most a
/// recording holds.
pub const MAX_GENERATED_FOLLOWERS: usize = 1023;

/// The shapes a formation can be generated in.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum GeneratedShape {
    /// Line abreast.
    Line,
    /// One behind the other.
    Column,
    /// A V behind the leader.
    Wedge,
    /// Rows behind the leader; `columns` per row (0: `⌈√count⌉`).
    Grid {
        /// Robots per row (0 for the default).
        columns: usize,
    },
    /// A circle through the leader.
    Circle,
    /// Followers of followers: a tree of `branching` children per robot.
    Tree {
        /// Children per robot (≥ 1).
        branching: usize,
    },
}

impl GeneratedShape {
    /// The shape's name, as a scenario writes it.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Self::Line => "line",
            Self::Column => "column",
            Self::Wedge => "wedge",
            Self::Grid { .. } => "grid",
            Self::Circle => "circle",
            Self::Tree { .. } => "tree",
        }
    }
}

/// Why a formation cannot be generated.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum LayoutError {
    /// No followers, or more than [`MAX_GENERATED_FOLLOWERS`].
    #[error("count {0} is outside 1..={MAX_GENERATED_FOLLOWERS}")]
    Count(usize),
    /// The spacing is not a finite number greater than 0.
    #[error("spacing {0} m is not a finite number greater than 0")]
    Spacing(f64),
    /// A tree with no children per robot.
    #[error("branching must be at least 1, got {0}")]
    Branching(usize),
    /// The ids would not be valid robot ids.
    #[error("prefix `{0}` does not make valid robot ids (1-64 characters from [A-Za-z0-9_-])")]
    Prefix(String),
    /// A follower id equals the leader's.
    #[error("follower id `{0}` is the leader's")]
    LeaderId(String),
}

/// Where each robot stands and whom it follows: index 0 is the fleet leader, `k` follower
/// `k`.
struct Layout {
    /// (ahead, left) of each robot in the leader's frame; `[0]` is the leader's (0, 0).
    at: Vec<(f64, f64)>,
    /// The robot each follower follows (`parent[0]` is unused).
    parent: Vec<usize>,
}

/// The formation of `count` followers named `<prefix>1…`, led by `leader`, in `shape`, no
/// two robots closer than `spacing` metres.
pub fn generate(
    leader: &RobotId,
    shape: GeneratedShape,
    count: usize,
    spacing: f64,
    prefix: &str,
) -> Result<FormationSpec, LayoutError> {
    if count == 0 || count > MAX_GENERATED_FOLLOWERS {
        return Err(LayoutError::Count(count));
    }
    if !(spacing.is_finite() && spacing > 0.0) {
        return Err(LayoutError::Spacing(spacing));
    }
    if !is_valid_robot_id(&format!("{prefix}{count}")) {
        return Err(LayoutError::Prefix(prefix.to_owned()));
    }
    let layout = match shape {
        GeneratedShape::Line => line(count, spacing),
        GeneratedShape::Column => column(count, spacing),
        GeneratedShape::Wedge => wedge(count, spacing),
        GeneratedShape::Grid { columns } => {
            // A first row wider than the fleet would leave its inward chain unfinished.
            let columns = if columns == 0 { default_columns(count) } else { columns.min(count) };
            grid(count, spacing, columns, |k| grid_parent(k, columns))
        }
        GeneratedShape::Circle => circle(count, spacing),
        GeneratedShape::Tree { branching } => {
            if branching == 0 {
                return Err(LayoutError::Branching(branching));
            }
            grid(count, spacing, default_columns(count), |k| (k - 1) / branching)
        }
    };
    let id = |k: usize| if k == 0 { leader.clone() } else { RobotId::new(format!("{prefix}{k}")) };
    let mut followers = Vec::with_capacity(count);
    for k in 1..=count {
        let follower = id(k);
        if follower == *leader {
            return Err(LayoutError::LeaderId(follower.0));
        }
        let p = layout.parent[k];
        let (ahead, left) = (layout.at[k].0 - layout.at[p].0, layout.at[k].1 - layout.at[p].1);
        // Eq. 2: the waypoint is `d (cos β, sin β)` behind the leader in its frame.
        followers.push(FollowerSlot {
            id: follower,
            leader: id(p),
            distance: ahead.hypot(left),
            bearing: wrap_angle((-left).atan2(-ahead)),
        });
    }
    Ok(FormationSpec { leader: leader.clone(), followers })
}

fn default_columns(count: usize) -> usize {
    // ⌈√count⌉ without floating point.
    let mut c = 1;
    while c * c < count {
        c += 1;
    }
    c
}

/// Right for odd `k`, left for even.
fn side(k: usize) -> f64 {
    if k % 2 == 1 { -1.0 } else { 1.0 }
}

fn with_leader(n: usize) -> Layout {
    let mut at = Vec::with_capacity(n + 1);
    at.push((0.0, 0.0));
    Layout { at, parent: vec![0; n + 1] }
}

fn line(n: usize, s: f64) -> Layout {
    let mut l = with_leader(n);
    for k in 1..=n {
        l.at.push((0.0, side(k) * s * k.div_ceil(2) as f64));
        l.parent[k] = k.saturating_sub(2);
    }
    l
}

fn column(n: usize, s: f64) -> Layout {
    let mut l = with_leader(n);
    for k in 1..=n {
        l.at.push((-s * k as f64, 0.0));
        l.parent[k] = k - 1;
    }
    l
}

fn wedge(n: usize, s: f64) -> Layout {
    let mut l = with_leader(n);
    for k in 1..=n {
        let r = s * k.div_ceil(2) as f64;
        l.at.push((-r, side(k) * r));
        l.parent[k] = k.saturating_sub(2);
    }
    l
}

/// Rows of `columns` behind the leader, centred on it, filled from the front row by row;
/// `parent(k)` chooses whom follower `k` follows.
fn grid(n: usize, s: f64, columns: usize, parent: impl Fn(usize) -> usize) -> Layout {
    let columns = columns.max(1);
    let mut l = with_leader(n);
    let centre = (columns - 1) as f64 / 2.0;
    for k in 1..=n {
        let (row, col) = ((k - 1) / columns + 1, (k - 1) % columns);
        l.at.push((-s * row as f64, (centre - col as f64) * s));
        l.parent[k] = parent(k);
    }
    l
}

/// In a grid of `columns`: the robot in front in the same column; in the first row, the
/// inward neighbour (the robot one column nearer the centre), the centre column's being
/// the leader.
fn grid_parent(k: usize, columns: usize) -> usize {
    let columns = columns.max(1);
    if k > columns {
        return k - columns;
    }
    let col = k - 1;
    // The centre column (left of centre when even) follows the leader.
    let mid = (columns - 1) / 2;
    match col.cmp(&mid) {
        std::cmp::Ordering::Equal => 0,
        std::cmp::Ordering::Less => k + 1,
        std::cmp::Ordering::Greater => k - 1,
    }
}

fn circle(n: usize, s: f64) -> Layout {
    let mut l = with_leader(n);
    // n + 1 robots evenly on the circle: neighbours are a chord of (almost) `s` apart; the
    // radius is chosen so that the chord, not the arc, is `s`.
    let step = 2.0 * PI / (n + 1) as f64;
    let radius = s / (2.0 * (step / 2.0).sin());
    let half = n.div_ceil(2);
    for k in 1..=n {
        let phi = step * k as f64;
        // Centre `radius` behind the leader; robot k at angle φ from the front.
        l.at.push((-radius + radius * phi.cos(), -radius * phi.sin()));
        // Round both sides from the leader: the first half one way, the rest the other.
        l.parent[k] = if k <= half {
            k - 1
        } else if k == n {
            0
        } else {
            k + 1
        };
    }
    l
}

#[cfg(test)]
mod tests {
    use super::*;

    const SHAPES: [GeneratedShape; 8] = [
        GeneratedShape::Line,
        GeneratedShape::Column,
        GeneratedShape::Wedge,
        GeneratedShape::Grid { columns: 0 },
        GeneratedShape::Grid { columns: 7 },
        GeneratedShape::Circle,
        GeneratedShape::Tree { branching: 2 },
        GeneratedShape::Tree { branching: 10 },
    ];

    /// Positions of every robot from the slots, walking each chain from the leader
    /// (assuming every robot faces the leader's heading, as in formation).
    fn positions(spec: &FormationSpec) -> Vec<(f64, f64)> {
        let mut at = std::collections::BTreeMap::new();
        at.insert(spec.leader.clone(), (0.0, 0.0));
        let mut left = spec.followers.clone();
        while !left.is_empty() {
            let before = left.len();
            left.retain(|slot| {
                let Some(&(x, y)) = at.get(&slot.leader) else { return true };
                let p = (x - slot.distance * slot.bearing.cos(), y - slot.distance * slot.bearing.sin());
                at.insert(slot.id.clone(), p);
                false
            });
            assert!(left.len() < before, "a follower's leader is never placed");
        }
        at.into_values().collect()
    }

    fn closest_pair(points: &[(f64, f64)]) -> f64 {
        let mut best = f64::INFINITY;
        for (i, a) in points.iter().enumerate() {
            for b in &points[i + 1..] {
                best = best.min((a.0 - b.0).hypot(a.1 - b.1));
            }
        }
        best
    }

    #[test]
    fn every_shape_is_a_valid_formation_with_no_two_robots_closer_than_the_spacing() {
        let leader = RobotId::new("leader");
        for shape in SHAPES {
            for n in [1, 2, 3, 4, 5, 10, 17, 100, 250] {
                let spec = generate(&leader, shape, n, 0.3, "f").unwrap();
                assert_eq!(spec.followers.len(), n);
                assert_eq!(spec.followers[n - 1].id.as_str(), format!("f{n}"));
                let closest = closest_pair(&positions(&spec));
                assert!(closest >= 0.3 * (1.0 - 1e-9), "{shape:?} n={n}: two robots {closest} m apart");
                spec.validate().unwrap_or_else(|e| panic!("{shape:?} n={n}: {e}"));
            }
        }
    }

    #[test]
    fn chained_shapes_keep_every_link_short() {
        let leader = RobotId::new("leader");
        for shape in [
            GeneratedShape::Line,
            GeneratedShape::Column,
            GeneratedShape::Wedge,
            GeneratedShape::Grid { columns: 0 },
            GeneratedShape::Circle,
        ] {
            let spec = generate(&leader, shape, MAX_GENERATED_FOLLOWERS, 0.3, "f").unwrap();
            let longest = spec.followers.iter().map(|s| s.distance).fold(0.0, f64::max);
            // A wedge's diagonal is the longest link; a grid's first row reaches the
            // leader from half a column off-centre at most.
            assert!(longest <= 0.3 * 2f64.sqrt() + 1e-9, "{shape:?}: a link of {longest} m");
        }
        // A tree of 1023 in a compact block: its longest link stays within the block.
        let spec = generate(&leader, GeneratedShape::Tree { branching: 2 }, 1023, 0.3, "f").unwrap();
        let longest = spec.followers.iter().map(|s| s.distance).fold(0.0, f64::max);
        assert!(longest < 0.3 * 32.0 * 2f64.sqrt(), "a tree link of {longest} m");
    }

    #[test]
    fn a_tree_follows_breadth_first_parents() {
        let spec = generate(&RobotId::new("L"), GeneratedShape::Tree { branching: 3 }, 13, 0.5, "r").unwrap();
        let leader_of = |id: &str| {
            spec.followers.iter().find(|s| s.id.as_str() == id).map(|s| s.leader.as_str().to_owned()).unwrap()
        };
        for k in 1..=3 {
            assert_eq!(leader_of(&format!("r{k}")), "L");
        }
        assert_eq!(leader_of("r4"), "r1");
        assert_eq!(leader_of("r6"), "r1");
        assert_eq!(leader_of("r7"), "r2");
        assert_eq!(leader_of("r13"), "r4");
    }

    #[test]
    fn bad_requests_are_refused_precisely() {
        let leader = RobotId::new("leader");
        let e = |shape, n, s, p: &str| generate(&leader, shape, n, s, p).unwrap_err().to_string();
        assert_eq!(e(GeneratedShape::Line, 0, 0.3, "f"), "count 0 is outside 1..=1023");
        assert_eq!(e(GeneratedShape::Line, 5000, 0.3, "f"), "count 5000 is outside 1..=1023");
        assert!(e(GeneratedShape::Line, 3, f64::NAN, "f").contains("spacing NaN m"));
        assert!(e(GeneratedShape::Line, 3, -1.0, "f").contains("spacing -1 m"));
        assert!(e(GeneratedShape::Tree { branching: 0 }, 3, 0.3, "f").contains("branching"));
        assert!(e(GeneratedShape::Line, 3, 0.3, "f.").contains("prefix `f.`"));
        let e = generate(&RobotId::new("f2"), GeneratedShape::Line, 3, 0.3, "f").unwrap_err();
        assert_eq!(e.to_string(), "follower id `f2` is the leader's");
    }

    #[test]
    fn the_same_inputs_give_the_same_formation() {
        let leader = RobotId::new("leader");
        for shape in SHAPES {
            assert_eq!(generate(&leader, shape, 100, 0.25, "f"), generate(&leader, shape, 100, 0.25, "f"));
        }
    }
}
