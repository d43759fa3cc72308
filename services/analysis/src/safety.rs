//! How close the fleet's robots came to each other, against the safety distance `2r` of the
//! scenario's `[safety] radius` `r`: from a recording's states ([`StateSafety`], the
//! report's per-file `safety` section) and from the plant's `separation` messages of a
//! running fleet ([`LiveSeparation`], the live analysis). No I/O: states and messages in,
//! figures out.
//!
//! The words are the plant's (`flotilla_fleet::separation`): a pair is **below** when its
//! centres are closer than `2r` (`dx² + dy² < (2r)²`); a **violation** is a pair coming
//! below, from at least `2r` at the tick before, or below at its first tick; **seconds
//! below** are the ticks with any pair below times `dt`.

use std::collections::{BTreeMap, BTreeSet, HashMap};
use std::time::Duration;

use flotilla_core::formation::is_valid_robot_id;
use flotilla_core::safety::{BarrierConfig, closest_pair, pairs_within};
use flotilla_proto::v1;
use flotilla_record::limits::{MAX_ROBOTS, MAX_TICK};
use serde::Serialize;

/// The safety radius when neither the scenario nor the plant says: the scenario's default,
/// 0.05 m.
#[must_use]
pub fn default_radius() -> f64 {
    BarrierConfig::default().safety_radius
}

/// `ticks × dt` seconds, rounded to the nanosecond as the plant's status rounds it (so
/// three ticks of 0.1 s are 0.3 s, not 0.30000000000000004).
fn seconds(ticks: u64, dt: f64) -> f64 {
    let s = ticks as f64 * dt;
    Duration::try_from_secs_f64(s).map_or(s, |d| d.as_secs_f64())
}

/// The pair `a`, `b` by name, the smaller first.
fn named(a: &str, b: &str) -> [String; 2] {
    if a <= b { [a.to_owned(), b.to_owned()] } else { [b.to_owned(), a.to_owned()] }
}

/// Where the report's radius came from.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Serialize)]
#[serde(rename_all = "kebab-case")]
pub enum RadiusSource {
    /// The scenario attached to the recording (`[safety] radius`).
    Scenario,
    /// The plant's `/fleet/separation` messages (a recording without a scenario).
    Separation,
    /// Neither: [`default_radius`].
    Default,
}

impl RadiusSource {
    /// In words, for the text report.
    #[must_use]
    pub fn words(self) -> &'static str {
        match self {
            Self::Scenario => "the scenario's [safety] radius",
            Self::Separation => "the plant's /fleet/separation messages",
            Self::Default => "the default",
        }
    }
}

/// One pair of robots that came closer than `2r`.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct PairSafety {
    /// The pair, `robot_a < robot_b` by name.
    pub robot_a: String,
    /// See `robot_a`.
    pub robot_b: String,
    /// Its smallest centre distance, metres.
    pub min_distance: f64,
    /// Seconds it spent closer than `2r`.
    pub seconds_below: f64,
    /// Times it came closer than `2r`.
    pub violations: u64,
}

/// The separation of one recording's robots (`safety` in the report's JSON).
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SafetyReport {
    /// The safety radius `r`, metres: pairs closer than `2r` are violations.
    pub radius: f64,
    /// Where `radius` came from (not in the JSON: the text report says it).
    #[serde(skip)]
    pub radius_source: RadiusSource,
    /// The smallest centre distance between two robots at one tick, metres (`None`: no
    /// tick had two robots).
    pub min_distance: Option<f64>,
    /// Its tick (the first, when several ticks share it).
    pub min_tick: Option<u64>,
    /// Its pair, by name, the smaller first.
    pub min_pair: Option<[String; 2]>,
    /// Seconds with at least one pair closer than `2r`.
    pub seconds_below: f64,
    /// Violations over every pair.
    pub violations: u64,
    /// Every pair that came closer than `2r` (at most [`MAX_SAFETY_PAIRS`]), closest
    /// first, then by names.
    pub pairs: Vec<PairSafety>,
    /// Pairs that came below `2r` once the table held [`MAX_SAFETY_PAIRS`]: counted in the
    /// totals, not listed (not in the JSON; a warning says it).
    #[serde(skip)]
    pub pairs_not_listed: u64,
}

/// Pairs listed per file; a file with more (only a pile of robots on one spot has) has
/// the rest counted in the totals and a warning.
pub const MAX_SAFETY_PAIRS: usize = 10_000;

#[derive(Debug, Clone, Copy)]
struct PairAcc {
    min_distance: f64,
    ticks_below: u64,
    violations: u64,
}

/// The separation of one recording, tick by tick, from every robot's state: the closest
/// pair (the core's [`closest_pair`]) and the pairs within `2r` ([`pairs_within`]), both
/// O(n log n) sweeps for a spread-out fleet.
///
/// Memory: the robots' names (at most [`MAX_ROBOTS`], as the reader admits), the pairs
/// below at the last tick, and at most [`MAX_SAFETY_PAIRS`] pairs' figures.
#[derive(Debug, Default)]
pub struct StateSafety {
    names: Vec<String>,
    index: HashMap<String, usize>,
    scenario_radius: Option<f64>,
    separation_radius: Option<f64>,
    /// Fixed when the first tick is closed.
    radius: Option<(f64, RadiusSource)>,
    /// Scratch of one tick: positions and their robots (ascending).
    points: Vec<(f64, f64)>,
    robots: Vec<usize>,
    close: Vec<(usize, usize, f64)>,
    /// Pairs (robot indices, ascending) below `2r` at the last tick that saw both robots.
    below: BTreeSet<(usize, usize)>,
    /// `(distance, tick, robot, robot)`.
    min: Option<(f64, u64, usize, usize)>,
    ticks_below: u64,
    violations: u64,
    pairs: HashMap<(usize, usize), PairAcc>,
    pairs_not_listed: BTreeSet<(usize, usize)>,
}

impl StateSafety {
    /// The index of robot `id` (interned in the order first seen); `None` beyond
    /// [`MAX_ROBOTS`] robots.
    pub fn robot(&mut self, id: &str) -> Option<usize> {
        if let Some(&i) = self.index.get(id) {
            return Some(i);
        }
        if self.names.len() >= MAX_ROBOTS {
            return None;
        }
        self.names.push(id.to_owned());
        self.index.insert(id.to_owned(), self.names.len() - 1);
        Some(self.names.len() - 1)
    }

    /// The radius of the run's scenario (its attachment), which wins over every other.
    pub fn scenario_radius(&mut self, r: f64) {
        if r.is_finite() && r >= 0.0 {
            self.scenario_radius.get_or_insert(r);
        }
    }

    /// A radius a `/fleet/separation` message carries: the first valid one is kept, for a
    /// recording without a scenario.
    pub fn separation_radius(&mut self, r: f64) {
        if r.is_finite() && r >= 0.0 {
            self.separation_radius.get_or_insert(r);
        }
    }

    /// The radius, fixed at its first use: what the scenario says, else the first
    /// separation message read so far, else [`default_radius`]. (The recorder writes the
    /// scenario before any message, and a separation message comes with its tick's states,
    /// well before that tick is closed.)
    fn radius(&mut self) -> (f64, RadiusSource) {
        *self.radius.get_or_insert_with(|| match (self.scenario_radius, self.separation_radius) {
            (Some(r), _) => (r, RadiusSource::Scenario),
            (None, Some(r)) => (r, RadiusSource::Separation),
            (None, None) => (default_radius(), RadiusSource::Default),
        })
    }

    /// Takes one tick's states, `(robot index, (x, y))`, ticks in increasing order. A
    /// robot's first state of the tick counts, a repeat does not; a non-finite position
    /// is no robot there. A pair of which one robot has no state at this tick keeps the
    /// status it had (it is not seen to come below again when the robot reappears).
    pub fn tick(&mut self, tick: u64, states: &mut [(usize, (f64, f64))]) {
        let (radius, _) = self.radius();
        states.sort_by_key(|&(robot, _)| robot); // stable: the first of a robot stays first
        self.points.clear();
        self.robots.clear();
        for &(robot, (x, y)) in states.iter() {
            if self.robots.last() != Some(&robot) && x.is_finite() && y.is_finite() {
                self.robots.push(robot);
                self.points.push((x, y));
            }
        }
        if let Some((i, j, d)) = closest_pair(&self.points) {
            let (a, b) = (self.robots[i], self.robots[j]);
            if self.min.is_none_or(|(m, ..)| d < m) {
                self.min = Some((d, tick, a, b));
            }
        }
        pairs_within(&self.points, 2.0 * radius, &mut self.close);
        let mut below = BTreeSet::new();
        for &(i, j, d) in &self.close {
            // `robots` ascends and `i < j`: the key is (smaller, larger) index.
            let key = (self.robots[i], self.robots[j]);
            let entering = !self.below.contains(&key);
            below.insert(key);
            self.violations += u64::from(entering);
            let room = self.pairs.len() < MAX_SAFETY_PAIRS;
            match self.pairs.get_mut(&key) {
                Some(p) => {
                    p.min_distance = p.min_distance.min(d);
                    p.ticks_below += 1;
                    p.violations += u64::from(entering);
                }
                None if room => {
                    let p = PairAcc { min_distance: d, ticks_below: 1, violations: u64::from(entering) };
                    self.pairs.insert(key, p);
                }
                None => {
                    if self.pairs_not_listed.len() < MAX_SAFETY_PAIRS {
                        self.pairs_not_listed.insert(key);
                    }
                }
            }
        }
        if !self.close.is_empty() {
            self.ticks_below += 1;
        }
        let seen = |r: usize| self.robots.binary_search(&r).is_ok();
        below.extend(self.below.iter().filter(|&&(a, b)| !(seen(a) && seen(b))));
        self.below = below;
    }

    /// The figures, with seconds from the step `dt` (0 if unknown).
    #[must_use]
    pub fn report(&mut self, dt: Option<f64>) -> SafetyReport {
        let (radius, radius_source) = self.radius();
        let dt = dt.filter(|d| d.is_finite() && *d > 0.0).unwrap_or(0.0);
        let name = |i: usize| self.names[i].as_str();
        let mut pairs: Vec<PairSafety> = self
            .pairs
            .iter()
            .map(|(&(a, b), p)| {
                let [robot_a, robot_b] = named(name(a), name(b));
                PairSafety {
                    robot_a,
                    robot_b,
                    min_distance: p.min_distance,
                    seconds_below: seconds(p.ticks_below, dt),
                    violations: p.violations,
                }
            })
            .collect();
        pairs.sort_by(|x, y| {
            x.min_distance
                .total_cmp(&y.min_distance)
                .then_with(|| x.robot_a.cmp(&y.robot_a))
                .then_with(|| x.robot_b.cmp(&y.robot_b))
        });
        SafetyReport {
            radius,
            radius_source,
            min_distance: self.min.map(|m| m.0),
            min_tick: self.min.map(|m| m.1),
            min_pair: self.min.map(|(_, _, a, b)| named(name(a), name(b))),
            seconds_below: seconds(self.ticks_below, dt),
            violations: self.violations,
            pairs,
            pairs_not_listed: self.pairs_not_listed.len() as u64,
        }
    }
}

/// Close pairs one `separation` message may list for [`LiveSeparation`]: the plant lists
/// at most 32, so a message with more is forged and refused whole. This bounds the one
/// pair set kept (the pairs of the last tick): a flood of distinct made-up names replaces
/// it, never grows it.
pub const MAX_TRACKED_PAIRS: usize = 4096;

/// How far from the fleet's clock a message's tick may be, either side, in ticks: the
/// recorder's window (`flotilla_fleet::tick::ClockRules`).
pub fn clock_window() -> u64 {
    flotilla_fleet::tick::ClockRules::default().window
}

/// Why a `separation` message was not taken.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum Refusal {
    /// It does not decode, or its fields do not fit together.
    #[error("malformed: {0}")]
    Malformed(String),
    /// A distance or the radius is NaN, infinite or negative.
    #[error("non-finite or negative {field}: {value}")]
    NonFinite {
        /// The field.
        field: &'static str,
        /// Its value.
        value: f64,
    },
    /// Its tick is far from the fleet's clock.
    #[error("tick {tick} is far from the fleet's clock (tick {clock:?})")]
    FarTick {
        /// The message's tick.
        tick: u64,
        /// The fleet's clock, when one is believed.
        clock: Option<u64>,
    },
    /// Its tick is at or before the last one taken: a duplicate or a late arrival.
    #[error("tick {tick} is not after the last taken, {last}")]
    Late {
        /// The message's tick.
        tick: u64,
        /// The last tick taken.
        last: u64,
    },
    /// Its radius is not the run's.
    #[error("radius {got} m is not the run's {expected} m")]
    WrongRadius {
        /// The message's radius.
        got: f64,
        /// The run's.
        expected: f64,
    },
}

/// Messages not taken, by why.
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq, Serialize)]
pub struct Ignored {
    /// Undecodable, or fields that do not fit together (bad names, more pairs than counted
    /// or than [`MAX_TRACKED_PAIRS`]).
    pub malformed: u64,
    /// A NaN, infinite or negative distance or radius.
    pub non_finite: u64,
    /// A tick far from the fleet's clock.
    pub far_tick: u64,
    /// A tick at or before the last one taken.
    pub late: u64,
    /// Another radius than the run's.
    pub wrong_radius: u64,
}

/// The latest message taken.
#[derive(Debug, Clone, Copy, PartialEq, Serialize)]
pub struct LatestSeparation {
    /// Its tick.
    pub tick: u64,
    /// The closest pair's distance, metres.
    pub min_distance: f64,
    /// Pairs closer than `2r`.
    pub pairs_below: u32,
}

/// `separation` in the live analysis's reply.
#[derive(Debug, Clone, PartialEq, Serialize)]
pub struct SeparationView {
    /// The run's safety radius `r`, metres (`None` until known).
    pub radius: Option<f64>,
    /// The smallest distance of any message, metres.
    pub min_distance: Option<f64>,
    /// Its tick (the first, when several share it).
    pub min_tick: Option<u64>,
    /// Its pair, by name, the smaller first.
    pub min_pair: Option<[String; 2]>,
    /// Ticks with `pairs_below > 0`, times `dt`.
    pub seconds_below: f64,
    /// Pairs listed at a tick that were not listed at the previous tick taken.
    pub violations: u64,
    /// The latest message taken.
    pub latest: Option<LatestSeparation>,
    /// Messages not taken, by why.
    pub ignored: Ignored,
}

/// The plant's `separation` messages of a running fleet, aggregated as they arrive.
///
/// Violations come from the messages' `close_pairs` lists (the closest 32 of each tick):
/// a pair listed at a tick that was not listed at the previous tick taken. With more than
/// 32 pairs below at once, pairs can leave and re-enter the list while staying below, so
/// the count is then an estimate; `seconds_below` counts from `pairs_below`, exact.
///
/// Every message is checked whole before any of it is taken ([`Refusal`]): a tick above
/// [`MAX_TICK`], or farther than [`clock_window`] from the fleet's clock, or not after the
/// last one taken (unless the clock shows the plant restarted); a radius other than the
/// run's; a distance NaN, infinite or negative; a name that is no robot id (or no robot of
/// the fleet, when the fleet is known); more pairs listed than counted or than
/// [`MAX_TRACKED_PAIRS`]. Memory is bounded by the last tick's pairs.
#[derive(Debug, Clone, Default)]
pub struct LiveSeparation {
    radius: Option<f64>,
    dt: Option<f64>,
    robots: Option<BTreeSet<String>>,
    min: Option<(f64, u64, [String; 2])>,
    ticks_below: u64,
    violations: u64,
    latest: Option<LatestSeparation>,
    previous: BTreeSet<[String; 2]>,
    ignored: Ignored,
}

impl LiveSeparation {
    /// Aggregates the messages of a run with radius `radius` and step `dt` (each `None`:
    /// taken from the first message taken), of the robots `robots` (`None`: any valid id).
    #[must_use]
    pub fn new(radius: Option<f64>, dt: Option<f64>, robots: Option<BTreeSet<String>>) -> Self {
        Self {
            radius: radius.filter(|r| r.is_finite() && *r >= 0.0),
            dt: dt.filter(|d| d.is_finite() && *d > 0.0),
            robots,
            ..Self::default()
        }
    }

    /// Counts a message that did not decode.
    pub fn malformed(&mut self) {
        self.ignored.malformed += 1;
    }

    fn robot_ok(&self, id: &str) -> bool {
        is_valid_robot_id(id) && self.robots.as_ref().is_none_or(|r| r.contains(id))
    }

    /// Why `m` cannot be taken, if it cannot; `clock` is the fleet's believed tick.
    fn check(&self, m: &v1::Separation, clock: Option<u64>) -> Result<bool, Refusal> {
        let malformed = |why: &str| Err(Refusal::Malformed(why.to_owned()));
        let near = |a: u64, b: u64| a.abs_diff(b) <= clock_window();
        if m.tick > MAX_TICK || clock.is_some_and(|c| !near(m.tick, c)) {
            return Err(Refusal::FarTick { tick: m.tick, clock });
        }
        // At or before the last tick taken is late, unless that tick is far from the clock
        // now: the plant restarted, counting from 0 again.
        let mut restarted = false;
        if let Some(last) = self.latest.map(|l| l.tick)
            && m.tick <= last
        {
            restarted = clock.is_some_and(|c| !near(last, c));
            if !restarted {
                return Err(Refusal::Late { tick: m.tick, last });
            }
        }
        let finite = |field, value: f64| {
            if value.is_finite() && value >= 0.0 { Ok(()) } else { Err(Refusal::NonFinite { field, value }) }
        };
        finite("radius", m.radius)?;
        finite("min_distance", m.min_distance)?;
        for p in &m.close_pairs {
            finite("close_pairs.distance", p.distance)?;
        }
        if let Some(expected) = self.radius
            && (m.radius - expected).abs() > 1e-12 * expected.max(1.0)
        {
            return Err(Refusal::WrongRadius { got: m.radius, expected });
        }
        if m.close_pairs.len() > MAX_TRACKED_PAIRS {
            return malformed(&format!(
                "{} close pairs listed, more than {MAX_TRACKED_PAIRS}",
                m.close_pairs.len()
            ));
        }
        if m.close_pairs.len() > m.pairs_below as usize {
            return malformed("more close pairs listed than pairs_below counts");
        }
        let pairs = std::iter::once((m.robot_a.as_str(), m.robot_b.as_str()))
            .chain(m.close_pairs.iter().map(|p| (p.robot_a.as_str(), p.robot_b.as_str())));
        for (a, b) in pairs {
            if a == b || !self.robot_ok(a) || !self.robot_ok(b) {
                return malformed("a pair that is not two robots of the fleet");
            }
        }
        Ok(restarted)
    }

    /// Takes one message, or says why not (and counts it); `clock` is the tick of the
    /// fleet's believed clock, if any.
    pub fn observe(&mut self, m: &v1::Separation, clock: Option<u64>) -> Result<(), Refusal> {
        let restarted = match self.check(m, clock) {
            Ok(restarted) => restarted,
            Err(refusal) => {
                let counter = match refusal {
                    Refusal::Malformed(_) => &mut self.ignored.malformed,
                    Refusal::NonFinite { .. } => &mut self.ignored.non_finite,
                    Refusal::FarTick { .. } => &mut self.ignored.far_tick,
                    Refusal::Late { .. } => &mut self.ignored.late,
                    Refusal::WrongRadius { .. } => &mut self.ignored.wrong_radius,
                };
                *counter += 1;
                return Err(refusal);
            }
        };
        if restarted {
            self.previous.clear();
        }
        self.radius.get_or_insert(m.radius);
        if self.dt.is_none()
            && m.tick > 0
            && let Some(t) = m.sim_time
        {
            let dt = (t.seconds as f64 + f64::from(t.nanos) * 1e-9) / m.tick as f64;
            self.dt = Some(dt).filter(|d| d.is_finite() && *d > 0.0);
        }
        if self.min.as_ref().is_none_or(|(d, ..)| m.min_distance < *d) {
            self.min = Some((m.min_distance, m.tick, named(&m.robot_a, &m.robot_b)));
        }
        if m.pairs_below > 0 {
            self.ticks_below += 1;
        }
        let listed: BTreeSet<[String; 2]> =
            m.close_pairs.iter().map(|p| named(&p.robot_a, &p.robot_b)).collect();
        self.violations += listed.difference(&self.previous).count() as u64;
        self.previous = listed;
        self.latest =
            Some(LatestSeparation { tick: m.tick, min_distance: m.min_distance, pairs_below: m.pairs_below });
        Ok(())
    }

    /// The figures so far.
    #[must_use]
    pub fn view(&self) -> SeparationView {
        SeparationView {
            radius: self.radius,
            min_distance: self.min.as_ref().map(|m| m.0),
            min_tick: self.min.as_ref().map(|m| m.1),
            min_pair: self.min.as_ref().map(|m| m.2.clone()),
            seconds_below: seconds(self.ticks_below, self.dt.unwrap_or(0.0)),
            violations: self.violations,
            latest: self.latest,
            ignored: self.ignored,
        }
    }
}

/// One tick's states: `(robot index, (x, y))`.
type TickStates = Vec<(usize, (f64, f64))>;

/// States of a few ticks, closed into a [`StateSafety`] in tick order.
#[derive(Debug, Default)]
pub(crate) struct StateWindow {
    pending: BTreeMap<u64, TickStates>,
    closed: Option<u64>,
}

impl StateWindow {
    /// Ticks kept open: a tick's states arrive together, so one would do.
    const TICKS: u64 = 4;

    /// Adds robot `robot`'s position at `tick`, closing the ticks now old enough. A state of
    /// a tick already closed is dropped (a late arrival), and so is a tick's state beyond
    /// [`MAX_ROBOTS`] (a corrupt file: one state per robot and tick).
    pub(crate) fn push(&mut self, safety: &mut StateSafety, tick: u64, robot: usize, at: (f64, f64)) {
        if self.closed.is_some_and(|c| tick <= c) {
            return;
        }
        let states = self.pending.entry(tick).or_default();
        if states.len() < MAX_ROBOTS {
            states.push((robot, at));
        }
        let newest = self.pending.last_key_value().map_or(tick, |(k, _)| *k);
        while let Some(first) = self.pending.first_key_value().map(|(k, _)| *k)
            && (first.saturating_add(Self::TICKS) < newest || self.pending.len() as u64 > Self::TICKS * 4)
        {
            self.close_first(safety);
        }
    }

    fn close_first(&mut self, safety: &mut StateSafety) {
        if let Some((tick, mut states)) = self.pending.pop_first() {
            safety.tick(tick, &mut states);
            self.closed = Some(tick);
        }
    }

    /// Closes every tick still open.
    pub(crate) fn finish(&mut self, safety: &mut StateSafety) {
        while !self.pending.is_empty() {
            self.close_first(safety);
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn at(points: &[(f64, f64)]) -> Vec<(usize, (f64, f64))> {
        points.iter().copied().enumerate().collect()
    }

    fn safety(names: &[&str]) -> StateSafety {
        let mut s = StateSafety::default();
        for n in names {
            s.robot(n);
        }
        s
    }

    #[test]
    fn a_pair_starting_below_is_a_violation_and_so_is_each_return() {
        let mut s = safety(&["leader", "f2", "f1"]);
        // f2–f1 start 0.05 apart (below 2r = 0.1), part, come back; leader far away.
        for (k, x) in [0.05, 0.08, 0.5, 0.07, 0.3].into_iter().enumerate() {
            s.tick(k as u64, &mut at(&[(5.0, 5.0), (0.0, 0.0), (x, 0.0)]));
        }
        let r = s.report(Some(0.1));
        assert_eq!((r.radius, r.radius_source), (0.05, RadiusSource::Default));
        assert_eq!(r.violations, 2);
        assert_eq!(r.seconds_below, 0.3);
        assert_eq!((r.min_distance, r.min_tick), (Some(0.05), Some(0)));
        assert_eq!(r.min_pair, Some(["f1".to_owned(), "f2".to_owned()]));
        assert_eq!(r.pairs.len(), 1);
        assert_eq!((r.pairs[0].robot_a.as_str(), r.pairs[0].robot_b.as_str()), ("f1", "f2"));
        assert_eq!((r.pairs[0].violations, r.pairs[0].seconds_below), (2, 0.3));
    }

    #[test]
    fn a_robot_missing_at_a_tick_leaves_its_pairs_as_they_were() {
        let mut s = safety(&["a", "b"]);
        s.tick(0, &mut at(&[(0.0, 0.0), (0.01, 0.0)]));
        s.tick(1, &mut [(0, (0.0, 0.0))]); // b's state lost
        s.tick(2, &mut at(&[(0.0, 0.0), (0.02, 0.0)]));
        let r = s.report(Some(0.01));
        assert_eq!(r.violations, 1, "still the same approach");
        assert_eq!(r.seconds_below, 0.02);
        // A repeated state of a robot at a tick is not a second robot on the same spot.
        let mut s = safety(&["a", "b"]);
        s.tick(0, &mut [(0, (0.0, 0.0)), (0, (0.0, 0.0)), (1, (1.0, 0.0))]);
        assert_eq!(s.report(None).min_distance, Some(1.0));
    }

    #[test]
    fn the_scenario_radius_wins_and_is_fixed_at_the_first_tick() {
        let mut s = safety(&["a", "b"]);
        s.separation_radius(f64::NAN);
        s.separation_radius(0.02);
        s.scenario_radius(0.01);
        s.tick(0, &mut at(&[(0.0, 0.0), (0.03, 0.0)]));
        s.scenario_radius(0.5); // too late, and not the first
        let r = s.report(Some(0.1));
        assert_eq!((r.radius, r.radius_source, r.violations), (0.01, RadiusSource::Scenario, 0));
        let mut s = safety(&["a", "b"]);
        s.separation_radius(0.02);
        s.tick(0, &mut at(&[(0.0, 0.0), (0.03, 0.0)]));
        let r = s.report(Some(0.1));
        assert_eq!((r.radius, r.radius_source, r.violations), (0.02, RadiusSource::Separation, 1));
    }

    #[test]
    fn pairs_sort_by_distance_then_names_and_the_window_closes_in_tick_order() {
        let mut s = StateSafety::default();
        s.scenario_radius(0.5);
        let mut w = StateWindow::default();
        let (c, b, a) = (s.robot("c").unwrap(), s.robot("b").unwrap(), s.robot("a").unwrap());
        // Tick 1 arrives before tick 0; a–b and b–c are 0.25 apart, a–c 0.5, all below 2r = 1.
        for (tick, robot, x) in
            [(1, a, 0.0), (1, b, 0.25), (1, c, 0.5), (0, a, 0.0), (0, b, 1.0), (0, c, 2.0)]
        {
            w.push(&mut s, tick, robot, (x, 0.0));
        }
        w.push(&mut s, 9, a, (0.0, 0.0)); // closes 0 and 1
        w.push(&mut s, 1, b, (0.0, 0.0)); // late: dropped
        w.finish(&mut s);
        let r = s.report(Some(1.0));
        let names: Vec<(&str, &str)> =
            r.pairs.iter().map(|p| (p.robot_a.as_str(), p.robot_b.as_str())).collect();
        assert_eq!(names, [("a", "b"), ("b", "c"), ("a", "c")]);
        assert_eq!(r.violations, 3);
        assert_eq!(r.min_tick, Some(1));
        assert_eq!(r.seconds_below, 1.0);
    }

    fn message(tick: u64, min: f64, pairs: &[(&str, &str, f64)]) -> v1::Separation {
        v1::Separation {
            tick,
            sequence: tick,
            sim_time: Some(prost_types::Duration {
                seconds: i64::try_from(tick / 100).unwrap_or(i64::MAX),
                nanos: i32::try_from(tick % 100).unwrap() * 10_000_000,
            }),
            min_distance: min,
            robot_a: pairs.first().map_or("f1", |p| p.0).into(),
            robot_b: pairs.first().map_or("f2", |p| p.1).into(),
            pairs_below: u32::try_from(pairs.len()).unwrap(),
            radius: 0.05,
            close_pairs: pairs
                .iter()
                .map(|&(a, b, distance)| v1::ClosePair { robot_a: a.into(), robot_b: b.into(), distance })
                .collect(),
        }
    }

    #[test]
    fn live_violations_are_pairs_newly_listed_and_seconds_are_ticks_below() {
        let mut s = LiveSeparation::new(Some(0.05), Some(0.01), None);
        let clock = Some(3);
        s.observe(&message(1, 0.3, &[]), clock).unwrap();
        s.observe(&message(2, 0.04, &[("f1", "f2", 0.04)]), clock).unwrap();
        s.observe(&message(3, 0.03, &[("f2", "f1", 0.03), ("f1", "leader", 0.08)]), clock).unwrap();
        s.observe(&message(5, 0.2, &[]), clock).unwrap(); // tick 4 lost
        s.observe(&message(6, 0.05, &[("f1", "f2", 0.05)]), clock).unwrap();
        let v = s.view();
        assert_eq!(v.violations, 3, "f1–f2 twice, f1–leader once: {v:?}");
        assert_eq!(v.seconds_below, 0.03);
        assert_eq!((v.min_distance, v.min_tick), (Some(0.03), Some(3)));
        assert_eq!(v.min_pair, Some(["f1".to_owned(), "f2".to_owned()]));
        assert_eq!(v.latest, Some(LatestSeparation { tick: 6, min_distance: 0.05, pairs_below: 1 }));
        assert_eq!(v.ignored, Ignored::default());
        let json = serde_json::to_value(&v).unwrap();
        assert_eq!(json["min_pair"], serde_json::json!(["f1", "f2"]));
        assert_eq!(json["latest"]["pairs_below"], 1);
        assert_eq!(json["radius"], 0.05);
    }

    #[test]
    fn hostile_messages_are_refused_whole_and_counted() {
        let robots = ["leader", "f1", "f2"].map(str::to_owned).into_iter().collect();
        let mut s = LiveSeparation::new(Some(0.05), Some(0.01), Some(robots));
        s.observe(&message(10, 0.2, &[]), Some(10)).unwrap();
        let refused = |s: &mut LiveSeparation, m: v1::Separation, clock| s.observe(&m, clock).unwrap_err();
        assert!(matches!(refused(&mut s, message(11, f64::NAN, &[]), None), Refusal::NonFinite { .. }));
        let inf = message(11, 0.01, &[("f1", "f2", f64::INFINITY)]);
        assert!(matches!(refused(&mut s, inf, None), Refusal::NonFinite { .. }));
        assert!(matches!(refused(&mut s, message(11, -1.0, &[]), None), Refusal::NonFinite { .. }));
        assert!(matches!(refused(&mut s, message(5_000, 0.2, &[]), Some(11)), Refusal::FarTick { .. }));
        assert!(matches!(refused(&mut s, message(u64::MAX, 0.2, &[]), None), Refusal::FarTick { .. }));
        assert!(matches!(refused(&mut s, message(10, 0.2, &[]), Some(11)), Refusal::Late { .. }));
        let wide = v1::Separation { radius: 0.5, ..message(11, 0.2, &[]) };
        assert!(matches!(refused(&mut s, wide, None), Refusal::WrongRadius { .. }));
        let ghost = message(11, 0.01, &[("f1", "ghost", 0.01)]);
        assert!(matches!(refused(&mut s, ghost, None), Refusal::Malformed(_)));
        let bad_name = message(11, 0.01, &[("f1", "a/b", 0.01)]);
        assert!(matches!(refused(&mut s, bad_name, None), Refusal::Malformed(_)));
        let uncounted = v1::Separation { pairs_below: 0, ..message(11, 0.01, &[("f1", "f2", 0.01)]) };
        assert!(matches!(refused(&mut s, uncounted, None), Refusal::Malformed(_)));
        s.malformed();
        let v = s.view();
        assert_eq!(
            v.ignored,
            Ignored { malformed: 4, non_finite: 3, far_tick: 2, late: 1, wrong_radius: 1 },
            "{v:?}"
        );
        assert_eq!((v.min_distance, v.violations, v.latest.unwrap().tick), (Some(0.2), 0, 10));
    }

    #[test]
    fn a_flood_of_made_up_pairs_is_bounded() {
        let mut s = LiveSeparation::new(Some(0.05), None, None);
        let names: Vec<(String, String)> =
            (0..MAX_TRACKED_PAIRS + 1).map(|i| (format!("a{i}"), format!("b{i}"))).collect();
        let flood = |tick, n: usize| {
            let pairs: Vec<(&str, &str, f64)> =
                names[..n].iter().map(|(a, b)| (a.as_str(), b.as_str(), 0.01)).collect();
            message(tick, 0.01, &pairs)
        };
        assert!(matches!(s.observe(&flood(1, MAX_TRACKED_PAIRS + 1), None), Err(Refusal::Malformed(_))));
        s.observe(&flood(2, MAX_TRACKED_PAIRS), None).unwrap();
        s.observe(&flood(3, 1), None).unwrap();
        assert_eq!(s.previous.len(), 1, "the set holds the last tick's pairs alone");
        assert_eq!(s.view().violations, MAX_TRACKED_PAIRS as u64);
    }

    #[test]
    fn a_restarted_plant_is_followed_once_the_clock_says_so() {
        let mut s = LiveSeparation::new(Some(0.05), Some(0.01), None);
        s.observe(&message(5_000, 0.2, &[("f1", "f2", 0.04)]), Some(5_000)).unwrap();
        assert!(matches!(s.observe(&message(1, 0.2, &[]), None), Err(Refusal::Late { .. })));
        assert!(matches!(s.observe(&message(1, 0.2, &[]), Some(5_000)), Err(Refusal::FarTick { .. })));
        s.observe(&message(1, 0.04, &[("f1", "f2", 0.04)]), Some(1)).unwrap();
        assert_eq!(s.view().violations, 2, "the restarted run's first approach is its own");
    }
}
