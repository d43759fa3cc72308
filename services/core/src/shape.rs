//! The named shapes a running formation can switch to (`?shape=line;spacing=0.3`, a
//! scenario's `[[schedule]]`): every follower placed relative to the fleet leader, in its
//! frame, at a spacing.

use std::f64::consts::{FRAC_PI_4, PI};

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::angle::wrap_angle;
use crate::formation::{FollowerSlot, RobotId};

/// The named shapes. Positions are relative to the fleet leader, in its frame.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Shape {
    /// The paper's square: the leader at the front corner, side = spacing (3 followers).
    Square,
    /// Line abreast: followers alternately right and left of the leader, `spacing` apart.
    Line,
    /// Column: each follower `spacing` behind the previous one (a chain of leaders).
    Column,
    /// Wedge (V): pairs `k·spacing` behind and `k·spacing` to either side.
    Wedge,
    /// Diamond: the leader at the front vertex, followers at the right, left and rear
    /// vertices, `spacing` = half the width; further followers on larger diamonds.
    Diamond,
    /// Circle of radius `spacing` through the leader, followers evenly spaced on it.
    Circle,
}

/// Why a shape cannot be laid out.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum ShapeError {
    /// The spacing is not a positive finite number.
    #[error("spacing {0} m is not in (0, ∞) m")]
    Spacing(f64),
    /// The shape takes a fixed number of followers.
    #[error("the paper's square takes exactly 3 followers, this fleet has {0}")]
    SquareOfThree(usize),
}

impl Shape {
    /// Every shape, in the order the documentation lists them.
    pub const ALL: [Shape; 6] =
        [Shape::Square, Shape::Line, Shape::Column, Shape::Wedge, Shape::Diamond, Shape::Circle];

    /// The shape of a name (`line-abreast` is `line`).
    #[must_use]
    pub fn from_name(name: &str) -> Option<Shape> {
        match name {
            "square" => Some(Shape::Square),
            "line" | "line-abreast" => Some(Shape::Line),
            "column" => Some(Shape::Column),
            "wedge" => Some(Shape::Wedge),
            "diamond" => Some(Shape::Diamond),
            "circle" => Some(Shape::Circle),
            _ => None,
        }
    }

    /// The shape's name.
    #[must_use]
    pub fn name(self) -> &'static str {
        match self {
            Shape::Square => "square",
            Shape::Line => "line",
            Shape::Column => "column",
            Shape::Wedge => "wedge",
            Shape::Diamond => "diamond",
            Shape::Circle => "circle",
        }
    }

    /// Each follower's place `(ahead, left)` relative to the fleet leader, in order.
    pub fn offsets(self, followers: usize, spacing: f64) -> Result<Vec<(f64, f64)>, ShapeError> {
        if !(spacing.is_finite() && spacing > 0.0) {
            return Err(ShapeError::Spacing(spacing));
        }
        let n = followers;
        Ok(match self {
            Shape::Square => {
                if n != 3 {
                    return Err(ShapeError::SquareOfThree(n));
                }
                let h = spacing * FRAC_PI_4.cos();
                vec![(-h, -h), (-h, h), (-2.0 * h, 0.0)]
            }
            Shape::Line => (1..=n).map(|k| (0.0, side(k) * spacing * k.div_ceil(2) as f64)).collect(),
            Shape::Column => (1..=n).map(|k| (-spacing * k as f64, 0.0)).collect(),
            Shape::Wedge => (1..=n)
                .map(|k| {
                    let r = k.div_ceil(2) as f64 * spacing;
                    (-r, side(k) * r)
                })
                .collect(),
            Shape::Diamond => (0..n)
                .map(|i| {
                    let ring = (i / 3 + 1) as f64 * spacing;
                    match i % 3 {
                        0 => (-ring, -ring),
                        1 => (-ring, ring),
                        _ => (-2.0 * ring, 0.0),
                    }
                })
                .collect(),
            Shape::Circle => (1..=n)
                .map(|k| {
                    let phi = 2.0 * PI * k as f64 / (n + 1) as f64;
                    (-spacing + spacing * phi.cos(), spacing * phi.sin())
                })
                .collect(),
        })
    }

    /// `(leader, d, β)` for each of `followers`, in order, at `spacing` metres: each
    /// follows the fleet leader, except in a column, where each follows the one before.
    pub fn slots(
        self,
        leader: &RobotId,
        followers: &[RobotId],
        spacing: f64,
    ) -> Result<Vec<FollowerSlot>, ShapeError> {
        let offsets = self.offsets(followers.len(), spacing)?;
        Ok(followers
            .iter()
            .zip(offsets)
            .enumerate()
            .map(|(k, (id, (ahead, left)))| {
                if self == Shape::Column {
                    // Each follows the one before it, at `spacing` directly behind.
                    let leader = if k == 0 { leader.clone() } else { followers[k - 1].clone() };
                    return FollowerSlot { id: id.clone(), leader, distance: spacing, bearing: 0.0 };
                }
                // Eq. 2: waypoint = leader − d (cos β, sin β) in the leader's frame.
                FollowerSlot {
                    id: id.clone(),
                    leader: leader.clone(),
                    distance: ahead.hypot(left),
                    bearing: wrap_angle((-left).atan2(-ahead)),
                }
            })
            .collect())
    }
}

/// Right (−1) for odd `k`, left (+1) for even.
fn side(k: usize) -> f64 {
    if k % 2 == 1 { -1.0 } else { 1.0 }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn every_shape_keeps_its_followers_spacing_apart_and_names_round_trip() {
        for shape in Shape::ALL {
            assert_eq!(Shape::from_name(shape.name()), Some(shape));
            let n = if shape == Shape::Square { 3 } else { 7 };
            let p = shape.offsets(n, 0.3).unwrap();
            let with_leader: Vec<(f64, f64)> = std::iter::once((0.0, 0.0)).chain(p).collect();
            for (i, a) in with_leader.iter().enumerate() {
                for b in &with_leader[i + 1..] {
                    assert!((a.0 - b.0).hypot(a.1 - b.1) >= 0.3 * 0.5 - 1e-12, "{shape:?}");
                }
            }
        }
        assert_eq!(Shape::from_name("hexagon"), None);
        assert_eq!(Shape::Line.offsets(3, 0.0), Err(ShapeError::Spacing(0.0)));
        assert_eq!(Shape::Square.offsets(4, 0.2), Err(ShapeError::SquareOfThree(4)));
    }
}
