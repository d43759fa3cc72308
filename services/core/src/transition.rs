//! Formation switches planned rather than jumped: which follower takes which new slot, and
//! how each slot moves from where it was to where it is going.
//!
//! A formation is rigid in the fleet leader's frame: every waypoint takes the heading of the
//! robot it is measured from (eq. 2, `θ_w = θ_L`), so with every robot on its waypoint all
//! headings are the fleet leader's and each follower sits at the sum of the link offsets
//! down its chain. A switch is planned on that rigid picture, from the formation alone (no
//! pose enters it), so the plant, the in-process simulation and a replay plan the same
//! switch bit for bit:
//!
//! 1. **Assignment.** With [`Assignment::Optimal`] the followers are matched to the new
//!    slots minimising the sum of squared travel (CAPT, [`crate::assignment::capt_cost`]);
//!    a slot that follows another slot then follows whichever robot took that slot. With
//!    [`Assignment::AsNamed`] each follower takes the slot given under its name.
//! 2. **Transition.** Each follower whose place changes gets a [`SlotTransition`]: its slot
//!    moves on a straight line (in its new leader's frame) from where the old formation put
//!    it relative to that leader to the new slot, over the same ticks for every follower
//!    (all start on the switch's tick: the change stays atomic), with a smooth start and
//!    stop (`s = 3u² − 2u³`). A switch during a transition starts from where the slots are
//!    on its tick.

use std::collections::BTreeMap;

use serde::{Deserialize, Serialize};
use thiserror::Error;

use crate::assignment::{AssignmentError, capt_cost, min_cost_assignment};
use crate::formation::{FollowerSlot, FormationError, FormationSpec, RobotId};

/// A follower's offset from the robot it follows, in that robot's frame: `(ahead, left)`,
/// metres. Eq. 2 puts the waypoint at `−d (cos β, sin β)`.
#[must_use]
pub fn offset_of(distance: f64, bearing: f64) -> (f64, f64) {
    let (s, c) = crate::trig::sin_cos(bearing);
    (-distance * c, -distance * s)
}

/// The `(d, β)` of an offset `(ahead, left)`: the inverse of [`offset_of`] (`β` in
/// `(−π, π]`; an offset of zero is `(0, π)`: the waypoint on the leader).
#[must_use]
pub fn slot_of(offset: (f64, f64)) -> (f64, f64) {
    (offset.0.hypot(offset.1), (-offset.1).atan2(-offset.0))
}

/// A slot moving from `(from_distance, from_bearing)` to its follower's new `(d, β)` over
/// `ticks` ticks from `start_tick`.
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct SlotTransition {
    /// Distance from the follower's leader where the slot starts, metres.
    pub from_distance: f64,
    /// Bearing from the follower's leader where the slot starts, radians.
    pub from_bearing: f64,
    /// The switch's tick: the slot is at its start there.
    pub start_tick: u64,
    /// Ticks the move takes (≥ 1): from `start_tick + ticks` on the slot is the new one.
    pub ticks: u64,
}

impl SlotTransition {
    /// The slot's `(d, β)` at `tick`, on its way to `to`: exactly the start before and on
    /// `start_tick`, exactly `to` from `start_tick + ticks` on.
    #[must_use]
    pub fn geometry_at(&self, tick: u64, to: (f64, f64)) -> (f64, f64) {
        if tick <= self.start_tick {
            return (self.from_distance, self.from_bearing);
        }
        let done = tick - self.start_tick;
        if done >= self.ticks {
            return to;
        }
        let u = done as f64 / self.ticks as f64;
        let s = u * u * (3.0 - 2.0 * u);
        let (a, b) = (offset_of(self.from_distance, self.from_bearing), offset_of(to.0, to.1));
        slot_of((a.0 + s * (b.0 - a.0), a.1 + s * (b.1 - a.1)))
    }

    /// The first tick at which the slot is the new one.
    #[must_use]
    pub fn end_tick(&self) -> u64 {
        self.start_tick.saturating_add(self.ticks)
    }

    /// Whether every value is finite and the move takes at least one tick.
    #[must_use]
    pub fn is_valid(&self) -> bool {
        self.from_distance.is_finite() && self.from_bearing.is_finite() && self.ticks >= 1
    }
}

/// How a switch to a named shape gives followers their new slots.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum Assignment {
    /// Each follower takes the slot given under its name (the shape's order).
    AsNamed,
    /// Followers matched to slots minimising the total squared travel.
    #[default]
    Optimal,
}

/// A follower's slot, and how it is moving there if it is.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct PlannedSlot {
    /// The slot the follower is going to (or is at).
    pub slot: FollowerSlot,
    /// Its move there, if one is planned.
    pub transition: Option<SlotTransition>,
}

impl PlannedSlot {
    /// A slot with no move planned.
    #[must_use]
    pub fn fixed(slot: FollowerSlot) -> Self {
        Self { slot, transition: None }
    }

    /// The slot's `(d, β)` at `tick`.
    #[must_use]
    pub fn geometry_at(&self, tick: u64) -> (f64, f64) {
        let to = (self.slot.distance, self.slot.bearing);
        self.transition.map_or(to, |t| t.geometry_at(tick, to))
    }
}

/// Why a switch cannot be planned.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum SwitchError {
    /// The new slots are not one for each follower of the formation.
    #[error("the new formation must place each follower exactly once: {0}")]
    Followers(String),
    /// A follower's chain of leaders never reaches the fleet leader.
    #[error("follower `{0}`: its chain of leaders does not reach the fleet leader")]
    Unreachable(RobotId),
    /// The matching failed (a non-finite slot).
    #[error("assignment: {0}")]
    Assignment(#[from] AssignmentError),
    /// The planned formation is not valid.
    #[error("planned formation: {0}")]
    Formation(#[from] FormationError),
}

/// Every follower's place in the fleet leader's frame, `(ahead, left)`, when each robot is
/// on its slot at `geometry` (rigid: see the module documentation).
fn rigid_offsets<'a>(
    leader: &RobotId,
    slots: impl Iterator<Item = (&'a FollowerSlot, (f64, f64))>,
) -> Result<BTreeMap<RobotId, (f64, f64)>, SwitchError> {
    let links: Vec<(&FollowerSlot, (f64, f64))> = slots.map(|(s, (d, b))| (s, offset_of(d, b))).collect();
    let mut placed = BTreeMap::from([(leader.clone(), (0.0, 0.0))]);
    // Each pass places every follower whose leader is placed; a valid formation needs at
    // most one pass per follower.
    for _ in 0..=links.len() {
        let mut progressed = false;
        for (slot, (ahead, left)) in &links {
            if placed.contains_key(&slot.id) {
                continue;
            }
            if let Some(&(la, ll)) = placed.get(&slot.leader) {
                placed.insert(slot.id.clone(), (la + ahead, ll + left));
                progressed = true;
            }
        }
        if !progressed {
            break;
        }
    }
    match links.iter().find(|(s, _)| !placed.contains_key(&s.id)) {
        Some((s, _)) => Err(SwitchError::Unreachable(s.id.clone())),
        None => Ok(placed),
    }
}

/// Plans the switch of a formation led by `leader` from `current` (every follower's slot
/// and move, in the fleet's follower order) to `target` on tick `tick`, each move taking
/// `ticks` ticks (0: every slot jumps). `target` names each follower once; with
/// [`Assignment::Optimal`] its names only label the slots. Returns the new slots in the
/// order of `current`; a follower whose place is unchanged gets no move.
pub fn plan_switch(
    leader: &RobotId,
    current: &[PlannedSlot],
    target: &[FollowerSlot],
    assignment: Assignment,
    tick: u64,
    ticks: u64,
) -> Result<Vec<PlannedSlot>, SwitchError> {
    let names: Vec<&RobotId> = current.iter().map(|p| &p.slot.id).collect();
    let mut given: Vec<&RobotId> = target.iter().map(|s| &s.id).collect();
    given.sort();
    let mut sorted = names.clone();
    sorted.sort();
    if given != sorted {
        let shown = |v: &[&RobotId]| v.iter().map(|r| r.as_str()).collect::<Vec<_>>().join(", ");
        return Err(SwitchError::Followers(format!(
            "given [{}] for the followers [{}]",
            shown(&given),
            shown(&sorted)
        )));
    }
    let now = rigid_offsets(leader, current.iter().map(|p| (&p.slot, p.geometry_at(tick))))?;
    // `owner[m]`: the follower (index into `current`) that takes target slot `m`.
    let owner: Vec<usize> = match assignment {
        Assignment::AsNamed => {
            target.iter().map(|s| names.iter().position(|n| **n == s.id).unwrap_or_default()).collect()
        }
        Assignment::Optimal => {
            let goal = rigid_offsets(leader, target.iter().map(|s| (s, (s.distance, s.bearing))))?;
            let from: Vec<(f64, f64)> = names.iter().map(|n| now[*n]).collect();
            let to: Vec<(f64, f64)> = target.iter().map(|s| goal[&s.id]).collect();
            let assign = min_cost_assignment(&capt_cost(&from, &to), from.len())?;
            let mut owner = vec![0; assign.len()];
            for (robot, &slot) in assign.iter().enumerate() {
                owner[slot] = robot;
            }
            owner
        }
    };
    // A target slot's label, as a leader, stands for the robot that takes that slot.
    let robot_of_label: BTreeMap<&RobotId, &RobotId> =
        target.iter().zip(&owner).map(|(s, &r)| (&s.id, names[r])).collect();
    let mut next: Vec<Option<FollowerSlot>> = vec![None; current.len()];
    for (s, &r) in target.iter().zip(&owner) {
        let leader_robot = if s.leader == *leader {
            leader.clone()
        } else {
            (*robot_of_label.get(&s.leader).ok_or_else(|| {
                SwitchError::Followers(format!("slot `{}` follows unknown `{}`", s.id, s.leader))
            })?)
            .clone()
        };
        next[r] = Some(FollowerSlot {
            id: names[r].clone(),
            leader: leader_robot,
            distance: s.distance,
            bearing: s.bearing,
        });
    }
    let next: Vec<FollowerSlot> = next.into_iter().flatten().collect();
    FormationSpec { leader: leader.clone(), followers: next.clone() }.validate()?;
    Ok(next
        .into_iter()
        .zip(current)
        .map(|(slot, was)| {
            let to = (slot.distance, slot.bearing);
            // Where the old formation puts this follower relative to its new leader.
            let (fa, fl) = now[&slot.id];
            let (la, ll) = now[&slot.leader];
            let from = slot_of((fa - la, fl - ll));
            let unchanged = slot.leader == was.slot.leader && was.geometry_at(tick) == to;
            let transition = (ticks > 0 && !unchanged && from != to).then_some(SlotTransition {
                from_distance: from.0,
                from_bearing: from.1,
                start_tick: tick,
                ticks,
            });
            PlannedSlot { slot, transition }
        })
        .collect())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::FRAC_PI_4;

    fn slot(id: &str, leader: &str, d: f64, b: f64) -> FollowerSlot {
        FollowerSlot { id: RobotId::new(id), leader: RobotId::new(leader), distance: d, bearing: b }
    }

    fn square() -> Vec<PlannedSlot> {
        let h = 0.2 * FRAC_PI_4.cos();
        let f3 = slot_of((-2.0 * h, 0.0));
        [
            slot("f1", "leader", 0.2, FRAC_PI_4),
            slot("f2", "leader", 0.2, -FRAC_PI_4),
            slot("f3", "leader", f3.0, f3.1),
        ]
        .into_iter()
        .map(PlannedSlot::fixed)
        .collect()
    }

    #[test]
    fn offsets_and_slots_are_inverse() {
        for (d, b) in [(0.2, 0.3), (1.5, -2.0), (0.3, 3.0)] {
            let (d2, b2) = slot_of(offset_of(d, b));
            assert!((d - d2).abs() < 1e-12 && (b - b2).abs() < 1e-12, "{d} {b} -> {d2} {b2}");
        }
    }

    #[test]
    fn a_transition_starts_and_ends_exactly_and_moves_smoothly() {
        let t = SlotTransition { from_distance: 0.2, from_bearing: 0.5, start_tick: 100, ticks: 200 };
        let to = (0.4, -1.0);
        assert_eq!(t.geometry_at(90, to), (0.2, 0.5));
        assert_eq!(t.geometry_at(100, to), (0.2, 0.5));
        assert_eq!(t.geometry_at(300, to), to);
        assert_eq!(t.geometry_at(10_000, to), to);
        // Halfway along the straight line between the two offsets.
        let (a, b) = (offset_of(0.2, 0.5), offset_of(0.4, -1.0));
        let mid = t.geometry_at(200, to);
        let m = offset_of(mid.0, mid.1);
        assert!((m.0 - (a.0 + b.0) / 2.0).abs() < 1e-12 && (m.1 - (a.1 + b.1) / 2.0).abs() < 1e-12);
        // Smooth start: the first step moves far less than a linear one would.
        let first = offset_of(t.geometry_at(101, to).0, t.geometry_at(101, to).1);
        let moved = (first.0 - a.0).hypot(first.1 - a.1);
        assert!(moved < (b.0 - a.0).hypot(b.1 - a.1) / 200.0 / 10.0, "{moved}");
    }

    #[test]
    fn a_switch_to_a_line_assigns_followers_to_the_nearest_slots_and_starts_where_they_are() {
        let current = square();
        // A line abreast named in an order that would make f1 and f2 cross: f1 (behind
        // right) given the left slot, f2 (behind left) the right one.
        let target = [
            slot("f1", "leader", 0.2, -std::f64::consts::FRAC_PI_2),
            slot("f2", "leader", 0.2, std::f64::consts::FRAC_PI_2),
            slot("f3", "leader", 0.4, std::f64::consts::FRAC_PI_2),
        ];
        let named =
            plan_switch(&RobotId::new("leader"), &current, &target, Assignment::AsNamed, 50, 100).unwrap();
        assert_eq!(named[0].slot.bearing, -std::f64::consts::FRAC_PI_2);
        let optimal =
            plan_switch(&RobotId::new("leader"), &current, &target, Assignment::Optimal, 50, 100).unwrap();
        // f1 (right) takes the right slot (β = +π/2 is right: eq. 2's minus sign).
        assert_eq!(optimal[0].slot.id.as_str(), "f1");
        assert_eq!(optimal[0].slot.bearing, std::f64::consts::FRAC_PI_2);
        let travel = |plan: &[PlannedSlot]| -> f64 {
            plan.iter()
                .map(|p| {
                    let t = p.transition.unwrap();
                    let (a, b) = (
                        offset_of(t.from_distance, t.from_bearing),
                        offset_of(p.slot.distance, p.slot.bearing),
                    );
                    (a.0 - b.0).powi(2) + (a.1 - b.1).powi(2)
                })
                .sum()
        };
        assert!(travel(&optimal) < travel(&named), "{} vs {}", travel(&optimal), travel(&named));
        // Every move starts on the switch's tick at the follower's old place.
        for (p, was) in optimal.iter().zip(&current) {
            let t = p.transition.unwrap();
            assert_eq!((t.start_tick, t.ticks), (50, 100));
            let (d, b) = p.geometry_at(50);
            assert!((d - was.slot.distance).abs() < 1e-12, "{p:?}");
            let _ = b;
        }
    }

    #[test]
    fn a_column_remaps_leaders_to_the_robots_that_took_their_slots() {
        let current = square();
        // Column: c1 behind the leader, c2 behind c1, c3 behind c2 (labels, not robots).
        let target = [slot("f1", "leader", 0.2, 0.0), slot("f2", "f1", 0.2, 0.0), slot("f3", "f2", 0.2, 0.0)];
        let plan =
            plan_switch(&RobotId::new("leader"), &current, &target, Assignment::Optimal, 0, 10).unwrap();
        // A chain: one follows the leader, one follows it, one follows that. The least
        // squared travel sends f3 (straight behind) to the back, f1 and f2 in front of it.
        let head = plan.iter().find(|p| p.slot.leader.as_str() == "leader").unwrap();
        let second = plan.iter().find(|p| p.slot.leader == head.slot.id).unwrap();
        let third = plan.iter().find(|p| p.slot.leader == second.slot.id).unwrap();
        assert_eq!(third.slot.id.as_str(), "f3");
        assert_eq!(head.slot.id.as_str(), "f1", "a tie between f1 and f2 goes the same way every time");
        // A follower whose new leader is another follower starts where the old formation
        // put it relative to that robot.
        let (d, b) = third.geometry_at(0);
        let was = |id: &RobotId| current.iter().find(|p| p.slot.id == *id).unwrap();
        let (a, l) = (
            offset_of(was(&third.slot.id).slot.distance, was(&third.slot.id).slot.bearing),
            offset_of(was(&second.slot.id).slot.distance, was(&second.slot.id).slot.bearing),
        );
        let rel = offset_of(d, b);
        assert!((rel.0 - (a.0 - l.0)).abs() < 1e-12 && (rel.1 - (a.1 - l.1)).abs() < 1e-12);
    }

    #[test]
    fn no_move_without_a_change_or_with_zero_ticks_and_bad_targets_are_refused() {
        let current = square();
        let same: Vec<FollowerSlot> = current.iter().map(|p| p.slot.clone()).collect();
        let plan =
            plan_switch(&RobotId::new("leader"), &current, &same, Assignment::Optimal, 5, 100).unwrap();
        assert!(plan.iter().all(|p| p.transition.is_none()));
        assert_eq!(plan.iter().map(|p| p.slot.clone()).collect::<Vec<_>>(), same);
        let line =
            [slot("f1", "leader", 0.2, 1.5), slot("f2", "leader", 0.2, -1.5), slot("f3", "leader", 0.4, 1.5)];
        let jump = plan_switch(&RobotId::new("leader"), &current, &line, Assignment::Optimal, 5, 0).unwrap();
        assert!(jump.iter().all(|p| p.transition.is_none()));
        let missing = &line[..2];
        assert!(matches!(
            plan_switch(&RobotId::new("leader"), &current, missing, Assignment::Optimal, 5, 10),
            Err(SwitchError::Followers(_))
        ));
        let cycle = [slot("f1", "f2", 0.2, 0.0), slot("f2", "f1", 0.2, 0.0), slot("f3", "leader", 0.2, 0.0)];
        assert!(matches!(
            plan_switch(&RobotId::new("leader"), &current, &cycle, Assignment::Optimal, 5, 10),
            Err(SwitchError::Unreachable(_))
        ));
    }

    #[test]
    fn a_switch_during_a_transition_starts_from_where_the_slots_are() {
        let current = square();
        let line =
            [slot("f1", "leader", 0.2, 1.5), slot("f2", "leader", 0.2, -1.5), slot("f3", "leader", 0.4, 1.5)];
        let first =
            plan_switch(&RobotId::new("leader"), &current, &line, Assignment::AsNamed, 0, 100).unwrap();
        let back: Vec<FollowerSlot> = current.iter().map(|p| p.slot.clone()).collect();
        let second =
            plan_switch(&RobotId::new("leader"), &first, &back, Assignment::AsNamed, 50, 100).unwrap();
        for (a, b) in first.iter().zip(&second) {
            let (d0, b0) = a.geometry_at(50);
            let t = b.transition.unwrap();
            assert!(
                (t.from_distance - d0).abs() < 1e-12 && (t.from_bearing - b0).abs() < 1e-9,
                "{a:?} {b:?}"
            );
        }
    }
}
