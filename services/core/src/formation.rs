//! The formation graph: every follower names its leader (the fleet leader or another
//! follower) and the distance `d` and bearing `β` it keeps from it. Chains and trees are
//! allowed; cycles, unknown leaders and non-physical values are rejected by
//! [`FormationSpec::validate`], which is the only way to obtain a [`Formation`].

use std::collections::{BTreeMap, BTreeSet};
use std::fmt;

use serde::{Deserialize, Serialize};
use thiserror::Error;

/// A robot's name, unique within a fleet (e.g. `leader`, `f1`).
#[derive(Debug, Clone, PartialEq, Eq, PartialOrd, Ord, Hash, Serialize, Deserialize)]
#[serde(transparent)]
pub struct RobotId(pub String);

impl RobotId {
    /// A robot id from a string.
    pub fn new(id: impl Into<String>) -> Self {
        Self(id.into())
    }

    /// The id as a string slice.
    #[must_use]
    pub fn as_str(&self) -> &str {
        &self.0
    }
}

impl fmt::Display for RobotId {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        f.write_str(&self.0)
    }
}

impl From<&str> for RobotId {
    fn from(s: &str) -> Self {
        Self(s.to_owned())
    }
}

/// One follower's place in the formation.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerSlot {
    /// The follower.
    pub id: RobotId,
    /// The robot it follows: the fleet leader or another follower.
    pub leader: RobotId,
    /// Desired distance from the leader, metres (`d > 0`).
    pub distance: f64,
    /// Desired bearing, radians: the waypoint is `d` behind the leader, rotated by `β`
    /// (eq. 2; `β > 0` puts it behind and to the right).
    pub bearing: f64,
}

/// An unvalidated formation, as written in a scenario or sent over the wire.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FormationSpec {
    /// The fleet leader, which follows no one.
    pub leader: RobotId,
    /// Every follower, in any order.
    pub followers: Vec<FollowerSlot>,
}

/// Bounds a formation's distances must respect, beyond `d > 0`.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FormationLimits {
    /// Smallest allowed desired distance, metres (exclusive of zero).
    pub min_distance: f64,
    /// Largest allowed desired distance, metres.
    pub max_distance: f64,
}

impl Default for FormationLimits {
    fn default() -> Self {
        Self { min_distance: 0.0, max_distance: f64::INFINITY }
    }
}

/// Why a formation was rejected. Each variant names the robot at fault.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum FormationError {
    /// A distance or bearing is NaN or infinite.
    #[error("follower `{robot}`: {field} must be finite, got {value}")]
    NonFinite {
        /// The follower.
        robot: RobotId,
        /// `distance` or `bearing`.
        field: &'static str,
        /// The offending value.
        value: f64,
    },
    /// `d ≤ 0`, or outside the configured limits.
    #[error("follower `{robot}`: distance {distance} m is outside ({min}, {max}] m")]
    DistanceOutOfRange {
        /// The follower.
        robot: RobotId,
        /// The requested distance.
        distance: f64,
        /// The exclusive lower bound.
        min: f64,
        /// The inclusive upper bound.
        max: f64,
    },
    /// A follower names a leader that is neither the fleet leader nor a follower.
    #[error("follower `{robot}` follows unknown robot `{leader}`")]
    UnknownLeader {
        /// The follower.
        robot: RobotId,
        /// The name it gave as leader.
        leader: RobotId,
    },
    /// A follower follows itself.
    #[error("follower `{robot}` follows itself")]
    FollowsItself {
        /// The follower.
        robot: RobotId,
    },
    /// Two slots have the same follower, or a follower has the fleet leader's name.
    #[error("robot `{robot}` appears more than once in the formation")]
    Duplicate {
        /// The repeated name.
        robot: RobotId,
    },
    /// Following leaders from these robots never reaches the fleet leader.
    #[error("formation has a cycle: {}", cycle.iter().map(RobotId::as_str).collect::<Vec<_>>().join(" -> "))]
    Cycle {
        /// The robots on the cycle, in follow order, the first repeated at the end.
        cycle: Vec<RobotId>,
    },
    /// A robot id is empty or has characters that cannot appear in a key expression.
    #[error("robot id `{robot}` is invalid: use 1–64 characters from [A-Za-z0-9_-]")]
    InvalidId {
        /// The offending id.
        robot: RobotId,
    },
}

/// A formation that passed validation: every follower reaches the fleet leader through a
/// chain of known robots with finite, positive distances.
#[derive(Debug, Clone, PartialEq)]
pub struct Formation {
    spec: FormationSpec,
    /// Follower indices (into `spec.followers`) ordered so each comes after its leader.
    topological: Vec<usize>,
}

/// True when `id` is usable as one chunk of a Zenoh key expression and a file name.
#[must_use]
pub fn is_valid_robot_id(id: &str) -> bool {
    !id.is_empty()
        && id.len() <= 64
        && id.bytes().all(|b| b.is_ascii_alphanumeric() || b == b'_' || b == b'-')
}

impl FormationSpec {
    /// Validates against default limits (`d > 0`, finite).
    pub fn validate(self) -> Result<Formation, FormationError> {
        self.validate_with(&FormationLimits::default())
    }

    /// Validates, checking distances against `limits`.
    pub fn validate_with(self, limits: &FormationLimits) -> Result<Formation, FormationError> {
        if !is_valid_robot_id(self.leader.as_str()) {
            return Err(FormationError::InvalidId { robot: self.leader.clone() });
        }
        let mut names = BTreeSet::from([self.leader.clone()]);
        for slot in &self.followers {
            if !is_valid_robot_id(slot.id.as_str()) {
                return Err(FormationError::InvalidId { robot: slot.id.clone() });
            }
            if !names.insert(slot.id.clone()) {
                return Err(FormationError::Duplicate { robot: slot.id.clone() });
            }
        }
        for slot in &self.followers {
            for (field, value) in [("distance", slot.distance), ("bearing", slot.bearing)] {
                if !value.is_finite() {
                    return Err(FormationError::NonFinite { robot: slot.id.clone(), field, value });
                }
            }
            if slot.distance <= limits.min_distance.max(0.0) || slot.distance > limits.max_distance {
                return Err(FormationError::DistanceOutOfRange {
                    robot: slot.id.clone(),
                    distance: slot.distance,
                    min: limits.min_distance.max(0.0),
                    max: limits.max_distance,
                });
            }
            if slot.leader == slot.id {
                return Err(FormationError::FollowsItself { robot: slot.id.clone() });
            }
            if !names.contains(&slot.leader) {
                return Err(FormationError::UnknownLeader {
                    robot: slot.id.clone(),
                    leader: slot.leader.clone(),
                });
            }
        }
        let topological = topological_order(&self)?;
        Ok(Formation { spec: self, topological })
    }
}

/// Orders followers so each comes after its leader, or reports the first cycle found
/// (searching followers in name order, so the report is deterministic).
fn topological_order(spec: &FormationSpec) -> Result<Vec<usize>, FormationError> {
    let index: BTreeMap<&RobotId, usize> =
        spec.followers.iter().enumerate().map(|(i, s)| (&s.id, i)).collect();
    #[derive(Clone, Copy, PartialEq)]
    enum Mark {
        New,
        OnPath,
        Done,
    }
    let mut marks = vec![Mark::New; spec.followers.len()];
    let mut order = Vec::with_capacity(spec.followers.len());
    for &start in index.values() {
        let mut path = Vec::new();
        let mut current = Some(start);
        // Walk up the leader chain until the fleet leader or an already ordered follower.
        while let Some(i) = current {
            match marks[i] {
                Mark::Done => break,
                Mark::OnPath => {
                    let from = path.iter().position(|&p| p == i).unwrap_or(0);
                    let mut cycle: Vec<RobotId> =
                        path[from..].iter().map(|&p: &usize| spec.followers[p].id.clone()).collect();
                    cycle.push(spec.followers[i].id.clone());
                    return Err(FormationError::Cycle { cycle });
                }
                Mark::New => {
                    marks[i] = Mark::OnPath;
                    path.push(i);
                    current = index.get(&spec.followers[i].leader).copied();
                }
            }
        }
        for &i in path.iter().rev() {
            marks[i] = Mark::Done;
            order.push(i);
        }
    }
    Ok(order)
}

impl Formation {
    /// The validated specification.
    #[must_use]
    pub fn spec(&self) -> &FormationSpec {
        &self.spec
    }

    /// The fleet leader.
    #[must_use]
    pub fn leader(&self) -> &RobotId {
        &self.spec.leader
    }

    /// The followers, in the order they were given.
    #[must_use]
    pub fn followers(&self) -> &[FollowerSlot] {
        &self.spec.followers
    }

    /// Follower indices such that every follower comes after the follower it follows.
    #[must_use]
    pub fn topological_order(&self) -> &[usize] {
        &self.topological
    }

    /// The slot of one follower.
    #[must_use]
    pub fn slot(&self, id: &RobotId) -> Option<&FollowerSlot> {
        self.spec.followers.iter().find(|s| &s.id == id)
    }

    /// Every robot, the fleet leader first, then followers in the order given.
    pub fn robots(&self) -> impl Iterator<Item = &RobotId> {
        std::iter::once(&self.spec.leader).chain(self.spec.followers.iter().map(|s| &s.id))
    }

    /// Consumes the formation, returning its specification.
    #[must_use]
    pub fn into_spec(self) -> FormationSpec {
        self.spec
    }
}

impl FormationSpec {
    /// The paper's square: the leader at the front corner, side 0.2 m.
    /// `f1: d = 0.2, β = +π/4`; `f2: d = 0.2, β = −π/4`; `f3: d = √0.08, β = 0`.
    #[must_use]
    pub fn paper_square() -> Self {
        use std::f64::consts::FRAC_PI_4;
        let slot = |id: &str, distance: f64, bearing: f64| FollowerSlot {
            id: id.into(),
            leader: "leader".into(),
            distance,
            bearing,
        };
        Self {
            leader: "leader".into(),
            followers: vec![
                slot("f1", 0.2, FRAC_PI_4),
                slot("f2", 0.2, -FRAC_PI_4),
                slot("f3", 0.08f64.sqrt(), 0.0),
            ],
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn slot(id: &str, leader: &str, d: f64) -> FollowerSlot {
        FollowerSlot { id: id.into(), leader: leader.into(), distance: d, bearing: 0.0 }
    }

    fn spec(followers: Vec<FollowerSlot>) -> FormationSpec {
        FormationSpec { leader: "leader".into(), followers }
    }

    #[test]
    fn paper_square_is_valid() {
        let f = FormationSpec::paper_square().validate().unwrap();
        assert_eq!(f.followers().len(), 3);
        assert_eq!(f.robots().map(RobotId::as_str).collect::<Vec<_>>(), ["leader", "f1", "f2", "f3"]);
    }

    #[test]
    fn chain_is_ordered_leaders_first() {
        let f = spec(vec![slot("c", "b", 0.2), slot("b", "a", 0.2), slot("a", "leader", 0.2)])
            .validate()
            .unwrap();
        let names: Vec<_> = f.topological_order().iter().map(|&i| f.followers()[i].id.as_str()).collect();
        assert_eq!(names, ["a", "b", "c"]);
    }

    #[test]
    fn rejects_bad_values() {
        let err = spec(vec![slot("f1", "leader", f64::NAN)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::NonFinite { field: "distance", .. }), "{err}");
        let err = spec(vec![slot("f1", "leader", 0.0)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::DistanceOutOfRange { .. }), "{err}");
        let err = spec(vec![slot("f1", "leader", -0.1)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::DistanceOutOfRange { .. }));
        let mut s = slot("f1", "leader", 0.2);
        s.bearing = f64::INFINITY;
        assert!(matches!(
            spec(vec![s]).validate().unwrap_err(),
            FormationError::NonFinite { field: "bearing", .. }
        ));
        let limits = FormationLimits { min_distance: 0.05, max_distance: 5.0 };
        assert!(spec(vec![slot("f1", "leader", 6.0)]).validate_with(&limits).is_err());
        assert!(spec(vec![slot("f1", "leader", 0.04)]).validate_with(&limits).is_err());
        assert!(spec(vec![slot("f1", "leader", 5.0)]).validate_with(&limits).is_ok());
    }

    #[test]
    fn rejects_bad_graphs() {
        let err = spec(vec![slot("f1", "ghost", 0.2)]).validate().unwrap_err();
        assert_eq!(err.to_string(), "follower `f1` follows unknown robot `ghost`");
        let err = spec(vec![slot("f1", "f1", 0.2)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::FollowsItself { .. }));
        let err = spec(vec![slot("f1", "leader", 0.2), slot("f1", "leader", 0.3)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::Duplicate { .. }));
        let err = spec(vec![slot("leader", "f1", 0.2), slot("f1", "leader", 0.3)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::Duplicate { .. }));
        let err = spec(vec![
            slot("a", "b", 0.2),
            slot("b", "c", 0.2),
            slot("c", "a", 0.2),
            slot("d", "leader", 0.2),
        ])
        .validate()
        .unwrap_err();
        assert_eq!(err.to_string(), "formation has a cycle: a -> b -> c -> a");
        let err = spec(vec![slot("f 1", "leader", 0.2)]).validate().unwrap_err();
        assert!(matches!(err, FormationError::InvalidId { .. }));
    }
}
