//! The fleet's formation: the book the plant keeps, the named shapes, and formation
//! requests as a stock Zenoh client sends them.
//!
//! A request is a `get` on `flotilla/<fleet>/formation` or `…/robot/<id>/formation`:
//!
//! - no parameters and no payload: read;
//! - selector parameters: `?shape=line;spacing=0.3`, or on a robot's key
//!   `?d=0.25;beta=0.7` (also `beta_deg`, `leader`, `kx`, `ky`, `ktheta`);
//! - a JSON payload with the same fields (`{"shape": "wedge", "spacing": 0.4}`, or
//!   `{"followers": [{"id": "f1", "leader": "leader", "distance": 0.2, "bearing": 0.7}]}`),
//!   or a protobuf `flotilla.v1.Formation` / `flotilla.v1.FollowerSpec` payload.
//!
//! Parameters starting with `_` are Zenoh's own and ignored; `format=json|protobuf`
//! chooses the reply's encoding (JSON by default). A change is validated as a whole —
//! finite numbers, `d` within limits, known robots, no cycles — and applied atomically,
//! or refused with a message saying what is wrong and the book left exactly as it was.

use std::f64::consts::{FRAC_PI_4, PI};

use flotilla_core::control::{Gains, StableTracking};
use flotilla_core::formation::{FollowerSlot, FormationLimits, FormationSpec, RobotId};
use flotilla_core::sim::{Localisation, Method, SimConfig};
use flotilla_proto::{FollowerSettings, FormationSettings, WireMessage, decode, v1};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// Why a formation request was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RequestError {
    /// A parameter or field is not known here.
    #[error("unknown parameter `{name}`; known: {known}")]
    UnknownParameter {
        /// The parameter.
        name: String,
        /// The parameters this key accepts.
        known: &'static str,
    },
    /// A value does not parse or is out of range.
    #[error("parameter `{name}`: {reason}")]
    BadValue {
        /// The parameter.
        name: String,
        /// What is wrong.
        reason: String,
    },
    /// The shape is not one of the named shapes.
    #[error("unknown shape `{0}`; shapes: square, line, column, wedge, diamond, circle")]
    UnknownShape(String),
    /// The robot is not a follower of this fleet.
    #[error("unknown robot `{0}`: not a follower of this fleet")]
    UnknownRobot(String),
    /// The payload does not decode.
    #[error("payload: {0}")]
    BadPayload(String),
    /// The resulting formation is invalid.
    #[error("formation rejected: {0}")]
    Invalid(String),
    /// The request asks for something that cannot change at run time.
    #[error("{0}")]
    Unsupported(String),
}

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

impl Shape {
    /// Parses a shape name.
    pub fn parse(name: &str) -> Result<Shape, RequestError> {
        match name {
            "square" => Ok(Shape::Square),
            "line" | "line-abreast" => Ok(Shape::Line),
            "column" => Ok(Shape::Column),
            "wedge" => Ok(Shape::Wedge),
            "diamond" => Ok(Shape::Diamond),
            "circle" => Ok(Shape::Circle),
            other => Err(RequestError::UnknownShape(other.to_owned())),
        }
    }

    /// `(leader, d, β)` for each of `followers`, in order, at `spacing` metres.
    pub fn slots(
        self,
        leader: &RobotId,
        followers: &[RobotId],
        spacing: f64,
    ) -> Result<Vec<FollowerSlot>, RequestError> {
        if !(spacing.is_finite() && spacing > 0.0) {
            return Err(RequestError::BadValue {
                name: "spacing".into(),
                reason: format!("must be positive, got {spacing}"),
            });
        }
        let n = followers.len();
        // (ahead, left) of each follower relative to the fleet leader.
        let offsets: Vec<(f64, f64)> = match self {
            Shape::Square => {
                if n != 3 {
                    return Err(RequestError::Unsupported(format!(
                        "the paper's square takes exactly 3 followers, this fleet has {n}"
                    )));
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
        };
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
                    bearing: (-left).atan2(-ahead),
                }
            })
            .collect())
    }
}

/// Right (−1) for odd `k`, left (+1) for even.
fn side(k: usize) -> f64 {
    if k % 2 == 1 { -1.0 } else { 1.0 }
}

/// A parsed change request.
#[derive(Debug, Clone, PartialEq)]
pub enum Change {
    /// A named shape at a spacing, for every follower.
    Shape {
        /// The shape.
        shape: Shape,
        /// Metres.
        spacing: f64,
    },
    /// Explicit slots (and optionally gains) for some or all followers.
    Followers(Vec<FollowerPatch>),
}

/// New values for one follower; `None` keeps the current one.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerPatch {
    /// The follower.
    pub id: String,
    /// The robot it follows.
    #[serde(default)]
    pub leader: Option<String>,
    /// Desired distance, metres.
    #[serde(default, alias = "d")]
    pub distance: Option<f64>,
    /// Desired bearing, radians.
    #[serde(default, alias = "beta")]
    pub bearing: Option<f64>,
    /// Desired bearing, degrees.
    #[serde(default, alias = "beta_deg")]
    pub bearing_deg: Option<f64>,
    /// `K_x`.
    #[serde(default)]
    pub kx: Option<f64>,
    /// `K_y`.
    #[serde(default)]
    pub ky: Option<f64>,
    /// `K_θ`.
    #[serde(default)]
    pub ktheta: Option<f64>,
}

/// What a formation request asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Return the formation (or one follower's part).
    Read,
    /// Change it.
    Change(Change),
}

/// The encoding of a reply.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum ReplyFormat {
    /// `application/json`.
    Json,
    /// `application/protobuf;flotilla.v1.Formation` (or `FollowerSpec`).
    Protobuf,
}

const FLEET_PARAMS: &str = "shape, spacing, format";
const ROBOT_PARAMS: &str = "d, beta, beta_deg, leader, kx, ky, ktheta, format";

fn number(name: &str, value: &str) -> Result<f64, RequestError> {
    let v: f64 = value.trim().parse().map_err(|_| RequestError::BadValue {
        name: name.into(),
        reason: format!("`{value}` is not a number"),
    })?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(RequestError::BadValue { name: name.into(), reason: format!("must be finite, got {value}") })
    }
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct ShapeJson {
    shape: String,
    spacing: f64,
}

#[derive(Deserialize)]
#[serde(deny_unknown_fields)]
struct FollowersJson {
    followers: Vec<FollowerPatch>,
}

/// Parses a request on the fleet key (`robot = None`) or on a follower's key.
///
/// `params` are the selector parameters as `(key, value)` pairs; `payload` the query's
/// payload with its encoding's string form, if any.
pub fn parse_request<'a>(
    robot: Option<&str>,
    params: impl Iterator<Item = (&'a str, &'a str)>,
    payload: Option<(&[u8], Option<&str>)>,
) -> Result<(Request, ReplyFormat), RequestError> {
    let mut format = ReplyFormat::Json;
    let mut shape = None;
    let mut spacing = None;
    let mut patch = FollowerPatch { id: robot.unwrap_or_default().to_owned(), ..FollowerPatch::default() };
    let mut any = false;
    for (name, value) in params {
        if name.starts_with('_') || name.is_empty() {
            continue;
        }
        let known = if robot.is_some() { ROBOT_PARAMS } else { FLEET_PARAMS };
        let unknown = || RequestError::UnknownParameter { name: name.to_owned(), known };
        match (robot.is_some(), name) {
            (_, "format") => {
                format = match value {
                    "json" => ReplyFormat::Json,
                    "protobuf" | "proto" => ReplyFormat::Protobuf,
                    other => {
                        return Err(RequestError::BadValue {
                            name: "format".into(),
                            reason: format!("`{other}`: use json or protobuf"),
                        });
                    }
                };
                continue;
            }
            (false, "shape") => shape = Some(Shape::parse(value)?),
            (false, "spacing") => spacing = Some(number(name, value)?),
            (true, "d" | "distance") => patch.distance = Some(number(name, value)?),
            (true, "beta" | "bearing") => patch.bearing = Some(number(name, value)?),
            (true, "beta_deg" | "bearing_deg") => patch.bearing_deg = Some(number(name, value)?),
            (true, "leader") => patch.leader = Some(value.to_owned()),
            (true, "kx") => patch.kx = Some(number(name, value)?),
            (true, "ky") => patch.ky = Some(number(name, value)?),
            (true, "ktheta") => patch.ktheta = Some(number(name, value)?),
            _ => return Err(unknown()),
        }
        any = true;
    }
    if let Some((bytes, encoding)) = payload.filter(|(b, _)| !b.is_empty()) {
        if any {
            return Err(RequestError::BadPayload("give parameters or a payload, not both".into()));
        }
        return Ok((Request::Change(parse_payload(robot, bytes, encoding)?), format));
    }
    if !any {
        return Ok((Request::Read, format));
    }
    if robot.is_some() {
        return Ok((Request::Change(Change::Followers(vec![patch])), format));
    }
    match (shape, spacing) {
        (Some(shape), Some(spacing)) => Ok((Request::Change(Change::Shape { shape, spacing }), format)),
        (Some(_), None) => {
            Err(RequestError::BadValue { name: "spacing".into(), reason: "required with shape".into() })
        }
        (None, _) => {
            Err(RequestError::BadValue { name: "shape".into(), reason: "required with spacing".into() })
        }
    }
}

fn parse_payload(robot: Option<&str>, bytes: &[u8], encoding: Option<&str>) -> Result<Change, RequestError> {
    let looks_json = encoding.is_some_and(|e| e.contains("json") || e.starts_with("text/"))
        || (encoding.is_none_or(|e| e == "zenoh/bytes")
            && bytes.iter().find(|b| !b.is_ascii_whitespace()) == Some(&b'{'));
    if looks_json {
        let text = std::str::from_utf8(bytes)
            .map_err(|_| RequestError::BadPayload("JSON payload is not UTF-8".into()))?;
        return match robot {
            Some(id) => {
                let mut patch: FollowerPatch = serde_json::from_str(&with_id(text, id)?)
                    .map_err(|e| RequestError::BadPayload(format!("JSON: {e}")))?;
                patch.id = id.to_owned();
                Ok(Change::Followers(vec![patch]))
            }
            None => {
                if let Ok(s) = serde_json::from_str::<ShapeJson>(text) {
                    return Ok(Change::Shape { shape: Shape::parse(&s.shape)?, spacing: s.spacing });
                }
                let f: FollowersJson = serde_json::from_str(text).map_err(|e| {
                    RequestError::BadPayload(format!(
                        "JSON: {e} (expected {{\"shape\", \"spacing\"}} or {{\"followers\": [...]}})"
                    ))
                })?;
                Ok(Change::Followers(f.followers))
            }
        };
    }
    let patch_of = |spec: v1::FollowerSpec| -> Result<FollowerPatch, RequestError> {
        let gains = spec.gains.unwrap_or_default();
        Ok(FollowerPatch {
            id: spec.robot_id,
            leader: Some(spec.leader_id),
            distance: Some(spec.distance),
            bearing: Some(spec.bearing),
            bearing_deg: None,
            kx: Some(gains.kx),
            ky: Some(gains.ky),
            ktheta: Some(gains.ktheta),
        })
    };
    match robot {
        Some(id) => {
            let spec =
                decode::<v1::FollowerSpec>(bytes).map_err(|e| RequestError::BadPayload(e.to_string()))?;
            if !spec.robot_id.is_empty() && spec.robot_id != id {
                return Err(RequestError::BadPayload(format!(
                    "{} names robot `{}` but was sent to `{id}`",
                    v1::FollowerSpec::FULL_NAME,
                    spec.robot_id
                )));
            }
            let mut patch = patch_of(spec)?;
            patch.id = id.to_owned();
            Ok(Change::Followers(vec![patch]))
        }
        None => {
            let formation =
                decode::<v1::Formation>(bytes).map_err(|e| RequestError::BadPayload(e.to_string()))?;
            Ok(Change::Followers(formation.followers.into_iter().map(patch_of).collect::<Result<_, _>>()?))
        }
    }
}

/// A robot-key JSON payload may omit `id`; fill it so `deny_unknown_fields` still applies.
fn with_id(text: &str, id: &str) -> Result<String, RequestError> {
    let mut value: serde_json::Value =
        serde_json::from_str(text).map_err(|e| RequestError::BadPayload(format!("JSON: {e}")))?;
    match value.as_object_mut() {
        Some(map) => {
            map.entry("id").or_insert_with(|| serde_json::Value::String(id.to_owned()));
        }
        None => return Err(RequestError::BadPayload("JSON payload must be an object".into())),
    }
    Ok(value.to_string())
}

/// The formation the plant keeps: every follower's slot, method and gains, with an epoch
/// that increases by one on every change.
#[derive(Debug, Clone)]
pub struct FormationBook {
    settings: FormationSettings,
    limits: FormationLimits,
    epoch: u64,
    effective_tick: u64,
}

/// One follower as the JSON reply shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FollowerView {
    /// The follower.
    pub id: String,
    /// The robot it follows.
    pub leader: String,
    /// Desired distance, metres.
    pub distance: f64,
    /// Desired bearing, radians.
    pub bearing: f64,
    /// Desired bearing, degrees.
    pub bearing_deg: f64,
    /// `stable-tracking` or `ekf`.
    pub controller: Method,
    /// Law form and gains.
    pub law: flotilla_core::TrackingLaw,
    /// `K_x`.
    pub kx: f64,
    /// `K_y`.
    pub ky: f64,
    /// `K_θ`.
    pub ktheta: f64,
    /// Reference velocity.
    pub reference: flotilla_core::ReferenceVelocity,
}

/// The whole formation as the JSON reply shows it.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
pub struct FormationView {
    /// Increases by one on every change.
    pub epoch: u64,
    /// The tick from which this formation applies.
    pub effective_tick: u64,
    /// The fleet leader.
    pub leader: String,
    /// Every follower, in fleet order.
    pub followers: Vec<FollowerView>,
}

impl FormationBook {
    /// The book of a fleet configured by `config`, with distances limited to `limits`.
    pub fn new(config: &SimConfig, limits: FormationLimits) -> Result<Self, RequestError> {
        let followers = config
            .formation
            .followers()
            .iter()
            .zip(&config.followers)
            .map(|(slot, fc)| FollowerSettings {
                slot: slot.clone(),
                controller: match fc.localisation {
                    Localisation::TruePose => Method::StableTracking,
                    Localisation::Ekf(_) => Method::Ekf,
                },
                tracking: fc.tracking,
                reference: fc.reference,
            })
            .collect();
        let settings = FormationSettings::new(config.formation.leader().clone(), followers)
            .map_err(|e| RequestError::Invalid(e.to_string()))?;
        Ok(Self { settings, limits, epoch: 0, effective_tick: 0 })
    }

    /// The current settings.
    #[must_use]
    pub fn settings(&self) -> &FormationSettings {
        &self.settings
    }

    /// Increases by one on every change.
    #[must_use]
    pub fn epoch(&self) -> u64 {
        self.epoch
    }

    /// Applies `change` from tick `effective_tick`, atomically: on error nothing changes.
    pub fn apply(&mut self, change: &Change, effective_tick: u64) -> Result<(), RequestError> {
        let current = self.settings.followers();
        let mut next: Vec<FollowerSettings> = current.to_vec();
        match change {
            Change::Shape { shape, spacing } => {
                let ids: Vec<RobotId> = current.iter().map(|f| f.slot.id.clone()).collect();
                for (f, slot) in next.iter_mut().zip(shape.slots(self.settings.leader(), &ids, *spacing)?) {
                    f.slot = slot;
                }
            }
            Change::Followers(patches) => {
                for p in patches {
                    let f = next
                        .iter_mut()
                        .find(|f| f.slot.id.as_str() == p.id)
                        .ok_or_else(|| RequestError::UnknownRobot(p.id.clone()))?;
                    apply_patch(f, p)?;
                }
            }
        }
        let spec = FormationSpec {
            leader: self.settings.leader().clone(),
            followers: next.iter().map(|f| f.slot.clone()).collect(),
        };
        spec.validate_with(&self.limits).map_err(|e| RequestError::Invalid(e.to_string()))?;
        let settings = FormationSettings::new(self.settings.leader().clone(), next)
            .map_err(|e| RequestError::Invalid(e.to_string()))?;
        self.settings = settings;
        self.epoch += 1;
        self.effective_tick = effective_tick;
        Ok(())
    }

    /// The JSON view of the whole formation.
    #[must_use]
    pub fn view(&self) -> FormationView {
        FormationView {
            epoch: self.epoch,
            effective_tick: self.effective_tick,
            leader: self.settings.leader().to_string(),
            followers: self.settings.followers().iter().map(view_of).collect(),
        }
    }

    /// The protobuf form of the whole formation.
    #[must_use]
    pub fn to_proto(&self) -> v1::Formation {
        v1::Formation::from(&self.settings)
    }
}

/// The JSON view of one follower.
#[must_use]
pub fn view_of(f: &FollowerSettings) -> FollowerView {
    let Gains { kx, ky, ktheta } = f.tracking.gains;
    FollowerView {
        id: f.slot.id.to_string(),
        leader: f.slot.leader.to_string(),
        distance: f.slot.distance,
        bearing: f.slot.bearing,
        bearing_deg: f.slot.bearing.to_degrees(),
        controller: f.controller,
        law: f.tracking.law,
        kx,
        ky,
        ktheta,
        reference: f.reference,
    }
}

fn apply_patch(f: &mut FollowerSettings, p: &FollowerPatch) -> Result<(), RequestError> {
    if p.bearing.is_some() && p.bearing_deg.is_some() {
        return Err(RequestError::BadValue {
            name: "beta".into(),
            reason: "give beta or beta_deg, not both".into(),
        });
    }
    for (name, v) in [("distance", p.distance), ("bearing", p.bearing), ("bearing_deg", p.bearing_deg)] {
        if let Some(v) = v
            && !v.is_finite()
        {
            return Err(RequestError::BadValue {
                name: name.into(),
                reason: format!("must be finite, got {v}"),
            });
        }
    }
    if let Some(leader) = &p.leader {
        f.slot.leader = RobotId::new(leader.clone());
    }
    if let Some(d) = p.distance {
        f.slot.distance = d;
    }
    if let Some(b) = p.bearing {
        f.slot.bearing = b;
    }
    if let Some(b) = p.bearing_deg {
        f.slot.bearing = b.to_radians();
    }
    let mut gains = f.tracking.gains;
    gains.kx = p.kx.unwrap_or(gains.kx);
    gains.ky = p.ky.unwrap_or(gains.ky);
    gains.ktheta = p.ktheta.unwrap_or(gains.ktheta);
    f.tracking = StableTracking::new(f.tracking.law, gains, f.tracking.limits)
        .map_err(|e| RequestError::BadValue { name: "gains".into(), reason: e.to_string() })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn book() -> FormationBook {
        let scenario = flotilla_scenario::presets::load("paper-fit").unwrap().unwrap();
        let config = scenario.sim_config(Method::StableTracking, 0).unwrap();
        FormationBook::new(&config, FormationLimits { min_distance: 0.05, max_distance: 10.0 }).unwrap()
    }

    fn parse(robot: Option<&str>, params: &[(&str, &str)]) -> Result<(Request, ReplyFormat), RequestError> {
        parse_request(robot, params.iter().copied(), None)
    }

    #[test]
    fn paper_square_shape_matches_the_paper() {
        let ids: Vec<RobotId> = ["f1", "f2", "f3"].into_iter().map(RobotId::from).collect();
        let slots = Shape::Square.slots(&"leader".into(), &ids, 0.2).unwrap();
        let paper = FormationSpec::paper_square().followers;
        for (a, b) in slots.iter().zip(&paper) {
            assert!(
                (a.distance - b.distance).abs() < 1e-12 && (a.bearing - b.bearing).abs() < 1e-12,
                "{a:?} vs {b:?}"
            );
        }
    }

    #[test]
    fn every_shape_is_valid_for_many_followers() {
        let ids: Vec<RobotId> = (1..=7).map(|i| RobotId::new(format!("f{i}"))).collect();
        for shape in [Shape::Line, Shape::Column, Shape::Wedge, Shape::Diamond, Shape::Circle] {
            let slots = shape.slots(&"leader".into(), &ids, 0.3).unwrap();
            FormationSpec { leader: "leader".into(), followers: slots }.validate().unwrap();
        }
        assert!(matches!(
            Shape::Square.slots(&"leader".into(), &ids, 0.3),
            Err(RequestError::Unsupported(_))
        ));
    }

    #[test]
    fn line_puts_followers_beside_the_leader() {
        let ids: Vec<RobotId> = ["a", "b"].into_iter().map(RobotId::from).collect();
        let slots = Shape::Line.slots(&"leader".into(), &ids, 0.3).unwrap();
        let leader = flotilla_core::Pose::default();
        let w0 = flotilla_core::waypoint::waypoint(&leader, slots[0].distance, slots[0].bearing);
        let w1 = flotilla_core::waypoint::waypoint(&leader, slots[1].distance, slots[1].bearing);
        assert!(w0.x.abs() < 1e-12 && (w0.y + 0.3).abs() < 1e-12, "{w0:?}");
        assert!(w1.x.abs() < 1e-12 && (w1.y - 0.3).abs() < 1e-12, "{w1:?}");
    }

    #[test]
    fn parameters_parse() {
        assert_eq!(parse(None, &[]).unwrap().0, Request::Read);
        assert_eq!(
            parse(None, &[("_time", "x"), ("format", "json")]).unwrap(),
            (Request::Read, ReplyFormat::Json)
        );
        let (r, _) = parse(None, &[("shape", "line"), ("spacing", "0.3")]).unwrap();
        assert_eq!(r, Request::Change(Change::Shape { shape: Shape::Line, spacing: 0.3 }));
        let (r, _) = parse(Some("f2"), &[("d", "0.25"), ("beta", "0.7")]).unwrap();
        let Request::Change(Change::Followers(p)) = r else { panic!("{r:?}") };
        assert_eq!((p[0].id.as_str(), p[0].distance, p[0].bearing), ("f2", Some(0.25), Some(0.7)));
        let err = parse(None, &[("shape", "blob"), ("spacing", "0.3")]).unwrap_err();
        assert!(err.to_string().starts_with("unknown shape `blob`"), "{err}");
        let err = parse(Some("f2"), &[("d", "NaN")]).unwrap_err();
        assert_eq!(err.to_string(), "parameter `d`: must be finite, got NaN");
        let err = parse(Some("f2"), &[("d", "abc")]).unwrap_err();
        assert_eq!(err.to_string(), "parameter `d`: `abc` is not a number");
        let err = parse(None, &[("d", "0.2")]).unwrap_err();
        assert!(err.to_string().starts_with("unknown parameter `d`; known: shape"), "{err}");
        assert!(parse(None, &[("shape", "line")]).unwrap_err().to_string().contains("spacing"));
    }

    #[test]
    fn payloads_parse() {
        let json = br#"{"shape": "wedge", "spacing": 0.4}"#;
        let (r, _) = parse_request(None, std::iter::empty(), Some((json, Some("application/json")))).unwrap();
        assert_eq!(r, Request::Change(Change::Shape { shape: Shape::Wedge, spacing: 0.4 }));
        let json = br#"{"d": 0.3, "beta_deg": 30}"#;
        let (r, _) = parse_request(Some("f1"), std::iter::empty(), Some((json, None))).unwrap();
        let Request::Change(Change::Followers(p)) = r else { panic!() };
        assert_eq!((p[0].distance, p[0].bearing_deg), (Some(0.3), Some(30.0)));
        let err = parse_request(Some("f1"), std::iter::empty(), Some((br#"{"dd": 1}"#, None))).unwrap_err();
        assert!(err.to_string().contains("unknown field `dd`"), "{err}");
        let b = book();
        let bytes = flotilla_proto::encode(&b.to_proto());
        let (r, _) = parse_request(
            None,
            std::iter::empty(),
            Some((&bytes, Some("application/protobuf;flotilla.v1.Formation"))),
        )
        .unwrap();
        let Request::Change(Change::Followers(p)) = r else { panic!() };
        assert_eq!(p.len(), 3);
        let err =
            parse_request(None, std::iter::empty(), Some((&[0xff, 0xff], Some("application/protobuf"))))
                .unwrap_err();
        assert!(err.to_string().starts_with("payload:"), "{err}");
    }

    #[test]
    fn changes_are_atomic() {
        let mut b = book();
        let before = b.view();
        // A cycle is refused and nothing changes, not even the followers before the fault.
        let cyc = Change::Followers(vec![
            FollowerPatch {
                id: "f1".into(),
                leader: Some("f2".into()),
                distance: Some(0.5),
                ..Default::default()
            },
            FollowerPatch { id: "f2".into(), leader: Some("f1".into()), ..Default::default() },
        ]);
        let err = b.apply(&cyc, 10).unwrap_err();
        assert!(err.to_string().contains("cycle"), "{err}");
        assert_eq!(b.view(), before);
        for bad in [
            FollowerPatch { id: "ghost".into(), distance: Some(0.3), ..Default::default() },
            FollowerPatch { id: "f1".into(), distance: Some(20.0), ..Default::default() },
            FollowerPatch { id: "f1".into(), distance: Some(-1.0), ..Default::default() },
            FollowerPatch { id: "f1".into(), leader: Some("nobody".into()), ..Default::default() },
            FollowerPatch { id: "f1".into(), kx: Some(-1.0), ..Default::default() },
        ] {
            assert!(b.apply(&Change::Followers(vec![bad.clone()]), 10).is_err(), "{bad:?}");
            assert_eq!(b.view(), before);
        }
        b.apply(&Change::Shape { shape: Shape::Column, spacing: 0.3 }, 42).unwrap();
        let v = b.view();
        assert_eq!((v.epoch, v.effective_tick), (1, 42));
        assert_eq!(v.followers[2].leader, "f2");
    }
}
