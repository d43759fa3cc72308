//! The fleet's formation: the book the plant keeps, the named shapes, and formation
//! requests as a stock Zenoh client sends them.
//!
//! A request is a `get` on `flotilla/<fleet>/formation` or `…/robot/<id>/formation`:
//!
//! - no parameters and no payload: read; `epoch=N` reads the formation of epoch `N`;
//! - selector parameters: `?shape=line;spacing=0.3`, or on a robot's key
//!   `?d=0.25;beta=0.7` (also `beta_deg`, `leader`, `kx`, `ky`, `ktheta`);
//! - a payload, decoded by the zenoh encoding it declares and nothing else:
//!   `application/json` or `text/json` with the same fields (`{"shape": "wedge",
//!   "spacing": 0.4}`, or `{"followers": [{"id": "f1", "leader": "leader", "distance": 0.2,
//!   "bearing": 0.7}]}`, or on a robot's key `{"d": 0.25}`);
//!   `application/protobuf;flotilla.v1.Formation` on the fleet key and
//!   `application/protobuf;flotilla.v1.FollowerSpec` on a robot's key. Any other encoding
//!   (none, `zenoh/bytes`, a bare `application/protobuf`, the other message's schema) is
//!   refused. An empty payload is no payload; one over [`PAYLOAD_MAX`] bytes is refused.
//!
//! Parameters starting with `_` are Zenoh's own and ignored; `format=json|protobuf`
//! chooses the reply's encoding (JSON by default). Every other parameter must be one this
//! key knows, given once (`d=1;d=2`, or `d` beside its alias `distance`, is refused), with a
//! name (`?=;=` is refused, not read as a plain read). `epoch` must be a whole number and
//! cannot go with a change.
//!
//! Each value is checked on its own against these bounds, then the change as a whole:
//!
//! | value | accepted |
//! |---|---|
//! | `d` / `distance` | finite, in `(min_distance, max_distance]` of [`FormationLimits`] (plant defaults `(0.05, 10]` m) |
//! | `spacing` | finite, in the same `(min_distance, max_distance]`; every slot of the shape is then checked as a `d` |
//! | `beta` / `bearing` | finite, in `[−4π, 4π]` rad ([`BEARING_MAX`]: two turns), stored normalised into `(−π, π]` |
//! | `beta_deg` / `bearing_deg` | finite, in `[−720, 720]`°, stored as radians in `(−π, π]`; not together with `beta` |
//! | `kx`, `ky`, `ktheta` | finite, in `(0, 100]` ([`GAIN_MAX`]) s⁻¹ |
//! | `leader`, follower ids | a robot id (1–64 characters from `[A-Za-z0-9_-]`) naming a robot of the fleet |
//!
//! Why these: the core's [`StableTracking::new`] only asks gains to be finite and
//! non-negative; a zero gain switches a loop off and the paper's gains are 0.1 and 0.28 s⁻¹,
//! so a change asks for a positive gain no larger than 100 s⁻¹, where at the paper's step
//! `dt = 0.01` s an explicit step still takes at most the whole error (`K·dt ≤ 1`). A bearing
//! is an angle, so any turn is the same slot, but a value beyond two turns either way is a
//! unit mistake (`beta=30` meant as degrees, `beta=1e9`), not an angle, and is refused.
//!
//! A protobuf payload is a whole description, checked by `flotilla-proto`'s conversion
//! (robot and leader ids, `distance > 0`, gains present, controller, law and reference
//! specified); on a robot's key its `robot_id` may be empty. A `Formation` must name the
//! fleet leader and at least one follower. The controller, tracking law, reference velocity
//! and velocity limits cannot change at run time: a message that asks for other values than
//! the current ones is refused. The change as a whole must be a valid formation (known
//! robots, no cycles, each follower named once) and must change something: a request whose
//! result equals the current settings is refused ("changes nothing") and the epoch stays.
//! A change is applied atomically, or refused with a message naming the parameter or
//! field, the value and the bound, and the book left exactly as it was.

use flotilla_core::control::{Gains, StableTracking};
use flotilla_core::formation::{FollowerSlot, FormationLimits, FormationSpec, RobotId, is_valid_robot_id};
use flotilla_core::shape::ShapeError;
use flotilla_core::sim::{Localisation, Method, SimConfig, Switching};
use flotilla_core::transition::{Assignment, PlannedSlot, SlotTransition, plan_switch};
use flotilla_core::{ReferenceVelocity, TrackingLaw, VelocityLimits, wrap_angle};
use flotilla_proto::{FollowerSettings, FormationSettings, WireError, WireMessage, decode, v1};
use serde::{Deserialize, Serialize};
use thiserror::Error;

/// The largest gain a change may set, s⁻¹ (gains must also be positive).
pub const GAIN_MAX: f64 = 100.0;
/// The largest `|β|` a change may give, radians (two turns); it is stored normalised.
pub const BEARING_MAX: f64 = 4.0 * std::f64::consts::PI;
/// The largest `|β|` in degrees (two turns).
pub const BEARING_DEG_MAX: f64 = 720.0;
/// The largest payload decoded, bytes.
pub const PAYLOAD_MAX: usize = 64 * 1024;
/// How many characters of a value an error message quotes.
const SHOWN_MAX: usize = 64;
/// The JSON encodings accepted.
const JSON_ENCODINGS: [&str; 2] = ["application/json", "text/json"];

/// Why a formation request was refused.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum RequestError {
    /// A parameter or field is not known here.
    #[error("unknown parameter `{name}`; known: {known}")]
    UnknownParameter {
        /// The parameter (quoted, shortened).
        name: String,
        /// The parameters this key accepts.
        known: &'static str,
    },
    /// A parameter without a name (`?=x`).
    #[error("parameter with an empty name (`={value}`); known: {known}")]
    EmptyParameterName {
        /// Its value (quoted, shortened).
        value: String,
        /// The parameters this key accepts.
        known: &'static str,
    },
    /// A parameter given twice, perhaps under an alias.
    #[error("parameter `{again}` given twice{}: give each parameter once", alias_note(first, again))]
    DuplicateParameter {
        /// The name it was first given under.
        first: String,
        /// The name it came again under.
        again: String,
    },
    /// A value does not parse, or a combination is not allowed.
    #[error("{what}: {reason}")]
    BadValue {
        /// `parameter `d``, `follower `f2` leader`, …
        what: String,
        /// What is wrong.
        reason: String,
    },
    /// A number outside its documented bound.
    #[error("{what}: {value:?}{unit} is outside {bound}{unit}")]
    OutOfRange {
        /// `parameter `kx`` or `follower `f2` kx`.
        what: String,
        /// The value given.
        value: f64,
        /// The bound, as an interval.
        bound: String,
        /// ` m`, ` rad`, …
        unit: &'static str,
    },
    /// The shape is not one of the named shapes.
    #[error("unknown shape `{0}`; shapes: square, line, column, wedge, diamond, circle")]
    UnknownShape(String),
    /// The robot is not a follower of this fleet.
    #[error("unknown robot `{0}`: not a follower of this fleet")]
    UnknownRobot(String),
    /// The payload's declared encoding is not one this key decodes.
    #[error("payload encoding `{given}` is not accepted here; send {accepted}")]
    BadEncoding {
        /// The encoding given (`none` if none).
        given: String,
        /// The encodings this key accepts.
        accepted: String,
    },
    /// The payload does not decode.
    #[error("payload: {0}")]
    BadPayload(String),
    /// A protobuf payload decodes but does not convert (a missing or invalid field).
    #[error("payload: {0}")]
    Wire(#[from] WireError),
    /// A setting that cannot change at run time was asked to.
    #[error(
        "follower `{robot}`: {field} cannot change at run time (it is {current}, the request says {requested})"
    )]
    Fixed {
        /// The follower.
        robot: String,
        /// `controller`, `law`, `reference` or `limits`.
        field: &'static str,
        /// The current value.
        current: String,
        /// The value asked for.
        requested: String,
    },
    /// The request's result equals the current settings.
    #[error("changes nothing: the formation already has these settings (epoch {epoch})")]
    NoChange {
        /// The current (and unchanged) epoch.
        epoch: u64,
    },
    /// The resulting formation is invalid.
    #[error("formation rejected: {0}")]
    Invalid(String),
    /// The request asks for something that cannot change at run time.
    #[error("{0}")]
    Unsupported(String),
}

fn alias_note(first: &str, again: &str) -> String {
    if first == again { String::new() } else { format!(" (as `{first}` and `{again}`)") }
}

/// `s` quoted in an error: control characters escaped, at most [`SHOWN_MAX`] characters.
fn shown(s: &str) -> String {
    let mut out: String = s.chars().take(SHOWN_MAX).flat_map(char::escape_debug).collect();
    if s.chars().nth(SHOWN_MAX).is_some() {
        out.push_str(&format!("… ({} bytes)", s.len()));
    }
    out
}

/// The named shapes (the core's): see [`Shape::slots`].
pub use flotilla_core::shape::Shape;

/// The shape a request names, or why not.
pub fn parse_shape(name: &str) -> Result<Shape, RequestError> {
    Shape::from_name(name).ok_or_else(|| RequestError::UnknownShape(shown(name)))
}

/// `(leader, d, β)` for each of `followers` in `shape` at `spacing` metres, or the
/// request's error.
pub fn shape_slots(
    shape: Shape,
    leader: &RobotId,
    followers: &[RobotId],
    spacing: f64,
) -> Result<Vec<FollowerSlot>, RequestError> {
    shape.slots(leader, followers, spacing).map_err(|e| match e {
        ShapeError::Spacing(value) => {
            RequestError::OutOfRange { what: "spacing".into(), value, bound: "(0, ∞)".into(), unit: " m" }
        }
        ShapeError::SquareOfThree(_) => RequestError::Unsupported(e.to_string()),
    })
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
    /// A protobuf `Formation`: the followers it lists, and the fleet leader it names (which
    /// must be this fleet's: the leader cannot change).
    Formation {
        /// `leader_id` of the message.
        leader: String,
        /// One complete patch per follower listed.
        followers: Vec<FollowerPatch>,
    },
}

/// New values for one follower; `None` keeps the current one.
#[derive(Debug, Clone, PartialEq, Default, Serialize, Deserialize)]
#[serde(deny_unknown_fields)]
pub struct FollowerPatch {
    /// The follower (in a robot key's JSON payload it may be left out).
    #[serde(default)]
    pub id: String,
    /// The robot it follows.
    #[serde(default)]
    pub leader: Option<String>,
    /// Desired distance, metres.
    #[serde(default, alias = "d")]
    pub distance: Option<f64>,
    /// Desired bearing, radians (stored normalised into `(−π, π]`).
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
    /// The controller a protobuf payload names: it must be the current one.
    #[serde(skip)]
    pub controller: Option<Method>,
    /// The tracking law a protobuf payload names: it must be the current one.
    #[serde(skip)]
    pub law: Option<TrackingLaw>,
    /// The reference velocity a protobuf payload names: it must be the current one.
    #[serde(skip)]
    pub reference: Option<ReferenceVelocity>,
    /// The velocity limits a protobuf payload names: they must be the current ones.
    #[serde(skip)]
    pub limits: Option<VelocityLimits>,
}

/// What a formation request asks for.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Return the formation (or one follower's part); see [`ParsedRequest::epoch`].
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

/// Everything a formation query asks, parsed in one place.
#[derive(Debug, Clone, PartialEq)]
pub struct ParsedRequest {
    /// Read or change.
    pub request: Request,
    /// The reply's encoding.
    pub format: ReplyFormat,
    /// `epoch=N`: read the formation of that epoch. Only ever set with [`Request::Read`].
    pub epoch: Option<u64>,
}

const FLEET_PARAMS: &str = "shape, spacing, format, epoch";
const ROBOT_PARAMS: &str =
    "d (distance), beta (bearing), beta_deg (bearing_deg), leader, kx, ky, ktheta, format, epoch";

/// The one name of a parameter and its aliases, or `None` if this key does not know it.
fn canonical_parameter(robot_key: bool, name: &str) -> Option<&'static str> {
    Some(match (robot_key, name) {
        (_, "format") => "format",
        (_, "epoch") => "epoch",
        (false, "shape") => "shape",
        (false, "spacing") => "spacing",
        (true, "d" | "distance") => "distance",
        (true, "beta" | "bearing") => "bearing",
        (true, "beta_deg" | "bearing_deg") => "bearing_deg",
        (true, "leader") => "leader",
        (true, "kx") => "kx",
        (true, "ky") => "ky",
        (true, "ktheta") => "ktheta",
        _ => return None,
    })
}

/// What a number is, for its bound.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Quantity {
    /// `d`, metres.
    Distance,
    /// A shape's spacing, metres.
    Spacing,
    /// `β`, radians.
    Bearing,
    /// `β`, degrees.
    BearingDeg,
    /// `K_x`, `K_y`, `K_θ`.
    Gain,
}

/// Checks `value` against the bound of `quantity`; distances against `limits` when known
/// (at parse time only `> 0` is known).
fn check_number(
    what: &str,
    quantity: Quantity,
    value: f64,
    limits: Option<&FormationLimits>,
) -> Result<(), RequestError> {
    if !value.is_finite() {
        return Err(RequestError::BadValue {
            what: what.to_owned(),
            reason: format!("must be finite, got {value}"),
        });
    }
    let (ok, bound, unit) = match quantity {
        Quantity::Distance | Quantity::Spacing => {
            let (min, max) = limits.map_or((0.0, f64::INFINITY), |l| (l.min_distance, l.max_distance));
            let bound =
                if max == f64::INFINITY { format!("({min}, ∞)") } else { format!("({min}, {max}]") };
            (value > min && value <= max, bound, " m")
        }
        Quantity::Bearing => (value.abs() <= BEARING_MAX, "[-4π, 4π]".to_owned(), " rad"),
        Quantity::BearingDeg => {
            (value.abs() <= BEARING_DEG_MAX, format!("[-{BEARING_DEG_MAX}, {BEARING_DEG_MAX}]"), "°")
        }
        Quantity::Gain => (value > 0.0 && value <= GAIN_MAX, format!("(0, {GAIN_MAX}]"), " s⁻¹"),
    };
    if ok { Ok(()) } else { Err(RequestError::OutOfRange { what: what.to_owned(), value, bound, unit }) }
}

/// A selector value as a finite number.
fn number(what: &str, value: &str) -> Result<f64, RequestError> {
    if value.is_empty() {
        return Err(RequestError::BadValue {
            what: what.to_owned(),
            reason: "empty value: give a number".into(),
        });
    }
    let v: f64 = value.parse().map_err(|_| RequestError::BadValue {
        what: what.to_owned(),
        reason: format!("`{}` is not a number", shown(value)),
    })?;
    if v.is_finite() {
        Ok(v)
    } else {
        Err(RequestError::BadValue {
            what: what.to_owned(),
            reason: format!("must be finite, got {}", shown(value)),
        })
    }
}

/// A selector or payload value as a robot id.
fn robot_id(what: &str, value: &str) -> Result<String, RequestError> {
    if is_valid_robot_id(value) {
        Ok(value.to_owned())
    } else {
        Err(RequestError::BadValue {
            what: what.to_owned(),
            reason: format!("`{}` is not a robot id: use 1–64 characters from [A-Za-z0-9_-]", shown(value)),
        })
    }
}

/// Every value of `p` against its bound (distances against `limits` when known), and
/// `bearing` beside `bearing_deg`.
fn check_patch(p: &FollowerPatch, limits: Option<&FormationLimits>) -> Result<(), RequestError> {
    let robot = shown(&p.id);
    let what = |field: &str| format!("follower `{robot}` {field}");
    if p.bearing.is_some() && p.bearing_deg.is_some() {
        return Err(RequestError::BadValue {
            what: what("bearing"),
            reason: "give bearing (beta) or bearing_deg (beta_deg), not both".into(),
        });
    }
    if let Some(leader) = &p.leader {
        robot_id(&what("leader"), leader)?;
    }
    for (field, quantity, value) in [
        ("distance", Quantity::Distance, p.distance),
        ("bearing", Quantity::Bearing, p.bearing),
        ("bearing_deg", Quantity::BearingDeg, p.bearing_deg),
        ("kx", Quantity::Gain, p.kx),
        ("ky", Quantity::Gain, p.ky),
        ("ktheta", Quantity::Gain, p.ktheta),
    ] {
        if let Some(value) = value {
            check_number(&what(field), quantity, value, limits)?;
        }
    }
    Ok(())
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

/// The selector's parameters as written, `name=value` pairs split on `;`, in order. Unlike
/// Zenoh's own parameter iterator, nothing is dropped: `?=;=;=` gives three empty names
/// (which [`parse_query`] refuses) rather than none (a plain read). An empty segment (a
/// trailing `;`) is nothing; a name without `=` has an empty value.
#[must_use]
pub fn selector_parameters(raw: &str) -> Vec<(String, String)> {
    raw.split(';')
        .filter(|segment| !segment.is_empty())
        .map(|segment| match segment.split_once('=') {
            Some((name, value)) => (name.to_owned(), value.to_owned()),
            None => (segment.to_owned(), String::new()),
        })
        .collect()
}

/// Parses a request on the fleet key (`robot = None`) or on a follower's key: its
/// selector parameters as `(key, value)` pairs, and its payload with its encoding's string
/// form, if any (an empty payload is none).
pub fn parse_query<'a>(
    robot: Option<&str>,
    params: impl Iterator<Item = (&'a str, &'a str)>,
    payload: Option<(&[u8], Option<&str>)>,
) -> Result<ParsedRequest, RequestError> {
    let known = if robot.is_some() { ROBOT_PARAMS } else { FLEET_PARAMS };
    let mut format = ReplyFormat::Json;
    let mut epoch = None;
    let mut shape = None;
    let mut spacing = None;
    let mut patch = FollowerPatch { id: robot.unwrap_or_default().to_owned(), ..FollowerPatch::default() };
    let mut given: Vec<(&'static str, &str)> = Vec::new();
    let mut changes = false;
    for (name, value) in params {
        if name.starts_with('_') {
            continue;
        }
        if name.is_empty() {
            return Err(RequestError::EmptyParameterName { value: shown(value), known });
        }
        let canonical = canonical_parameter(robot.is_some(), name)
            .ok_or_else(|| RequestError::UnknownParameter { name: shown(name), known })?;
        if let Some((_, first)) = given.iter().find(|(c, _)| *c == canonical) {
            return Err(RequestError::DuplicateParameter {
                first: (*first).to_owned(),
                again: name.to_owned(),
            });
        }
        given.push((canonical, name));
        let what = format!("parameter `{name}`");
        let gain = |value: &str| -> Result<Option<f64>, RequestError> {
            let v = number(&what, value)?;
            check_number(&what, Quantity::Gain, v, None)?;
            Ok(Some(v))
        };
        match canonical {
            "format" => {
                format = match value {
                    "json" => ReplyFormat::Json,
                    "protobuf" | "proto" => ReplyFormat::Protobuf,
                    other => {
                        return Err(RequestError::BadValue {
                            what,
                            reason: format!("`{}`: use json or protobuf", shown(other)),
                        });
                    }
                };
                continue;
            }
            "epoch" => {
                let e = value.parse::<u64>().map_err(|_| RequestError::BadValue {
                    what: what.clone(),
                    reason: format!("`{}` is not an epoch (a whole number ≥ 0)", shown(value)),
                })?;
                epoch = Some(e);
                continue;
            }
            "shape" => shape = Some(parse_shape(value)?),
            "spacing" => {
                let v = number(&what, value)?;
                check_number(&what, Quantity::Spacing, v, None)?;
                spacing = Some(v);
            }
            "distance" => {
                let v = number(&what, value)?;
                check_number(&what, Quantity::Distance, v, None)?;
                patch.distance = Some(v);
            }
            "bearing" => {
                let v = number(&what, value)?;
                check_number(&what, Quantity::Bearing, v, None)?;
                patch.bearing = Some(v);
            }
            "bearing_deg" => {
                let v = number(&what, value)?;
                check_number(&what, Quantity::BearingDeg, v, None)?;
                patch.bearing_deg = Some(v);
            }
            "leader" => patch.leader = Some(robot_id(&what, value)?),
            "kx" => patch.kx = gain(value)?,
            "ky" => patch.ky = gain(value)?,
            _ => patch.ktheta = gain(value)?,
        }
        changes = true;
    }
    let request = match payload.filter(|(bytes, _)| !bytes.is_empty()) {
        Some(_) if changes => {
            return Err(RequestError::BadPayload("give parameters or a payload, not both".into()));
        }
        Some((bytes, encoding)) => Request::Change(parse_payload(robot, bytes, encoding)?),
        None if !changes => Request::Read,
        None if robot.is_some() => {
            if patch.bearing.is_some() && patch.bearing_deg.is_some() {
                return Err(RequestError::BadValue {
                    what: "parameter `beta_deg`".into(),
                    reason: "give beta or beta_deg, not both".into(),
                });
            }
            Request::Change(Change::Followers(vec![patch]))
        }
        None => match (shape, spacing) {
            (Some(shape), Some(spacing)) => Request::Change(Change::Shape { shape, spacing }),
            (Some(_), None) => {
                return Err(RequestError::BadValue {
                    what: "parameter `spacing`".into(),
                    reason: "required with shape".into(),
                });
            }
            (None, _) => {
                return Err(RequestError::BadValue {
                    what: "parameter `shape`".into(),
                    reason: "required with spacing".into(),
                });
            }
        },
    };
    if epoch.is_some() && request != Request::Read {
        return Err(RequestError::BadValue {
            what: "parameter `epoch`".into(),
            reason: "reads a past formation; it cannot be combined with a change".into(),
        });
    }
    Ok(ParsedRequest { request, format, epoch })
}

/// [`parse_query`] for a caller that handles `epoch` itself (and removes it beforehand):
/// an `epoch` parameter left in is refused.
pub fn parse_request<'a>(
    robot: Option<&str>,
    params: impl Iterator<Item = (&'a str, &'a str)>,
    payload: Option<(&[u8], Option<&str>)>,
) -> Result<(Request, ReplyFormat), RequestError> {
    let parsed = parse_query(robot, params, payload)?;
    if parsed.epoch.is_some() {
        return Err(RequestError::Unsupported("parameter `epoch` is not handled here".into()));
    }
    Ok((parsed.request, parsed.format))
}

fn parse_payload(robot: Option<&str>, bytes: &[u8], encoding: Option<&str>) -> Result<Change, RequestError> {
    if bytes.len() > PAYLOAD_MAX {
        return Err(RequestError::BadPayload(format!(
            "{} bytes is more than the {PAYLOAD_MAX} accepted",
            bytes.len()
        )));
    }
    let schema = if robot.is_some() { v1::FollowerSpec::FULL_NAME } else { v1::Formation::FULL_NAME };
    let protobuf = format!("application/protobuf;{schema}");
    match encoding {
        Some(e) if JSON_ENCODINGS.contains(&e) => parse_json(robot, bytes),
        Some(e) if e == protobuf => parse_protobuf(robot, bytes),
        other => Err(RequestError::BadEncoding {
            given: other.map_or_else(|| "none".to_owned(), shown),
            accepted: format!("{} or {protobuf}", JSON_ENCODINGS.join(", ")),
        }),
    }
}

fn json_error(e: &serde_json::Error) -> RequestError {
    RequestError::BadPayload(format!("JSON: {e}"))
}

fn parse_json(robot: Option<&str>, bytes: &[u8]) -> Result<Change, RequestError> {
    let text = std::str::from_utf8(bytes)
        .map_err(|_| RequestError::BadPayload("JSON payload is not UTF-8".into()))?;
    if let Some(id) = robot {
        let mut patch: FollowerPatch = serde_json::from_str(text).map_err(|e| json_error(&e))?;
        if patch.id.is_empty() {
            id.clone_into(&mut patch.id);
        } else if patch.id != id {
            return Err(RequestError::BadPayload(format!(
                "JSON `id` `{}` is not this key's robot `{}`",
                shown(&patch.id),
                shown(id)
            )));
        }
        check_patch(&patch, None)?;
        return Ok(Change::Followers(vec![patch]));
    }
    // Which form, by its keys; the typed parse below still refuses duplicate and unknown
    // fields (the untyped value keeps only the last of a duplicate).
    let value: serde_json::Value = serde_json::from_str(text).map_err(|e| json_error(&e))?;
    if value.get("followers").is_some() {
        let f: FollowersJson = serde_json::from_str(text).map_err(|e| json_error(&e))?;
        for (i, p) in f.followers.iter().enumerate() {
            if p.id.is_empty() {
                return Err(RequestError::BadPayload(format!("JSON followers[{i}].id is missing")));
            }
            check_patch(p, None)?;
        }
        return Ok(Change::Followers(f.followers));
    }
    if !value.is_object() {
        return Err(RequestError::BadPayload(
            "JSON payload must be an object: {\"shape\", \"spacing\"} or {\"followers\": [...]}".into(),
        ));
    }
    let s: ShapeJson = serde_json::from_str(text).map_err(|e| {
        RequestError::BadPayload(format!(
            "JSON: {e} (expected {{\"shape\", \"spacing\"}} or {{\"followers\": [...]}})"
        ))
    })?;
    let shape = parse_shape(&s.shape)?;
    check_number("JSON `spacing`", Quantity::Spacing, s.spacing, None)?;
    Ok(Change::Shape { shape, spacing: s.spacing })
}

/// A complete follower description as a patch that sets everything it carries.
fn patch_of(f: FollowerSettings) -> FollowerPatch {
    let Gains { kx, ky, ktheta } = f.tracking.gains;
    FollowerPatch {
        id: f.slot.id.0,
        leader: Some(f.slot.leader.0),
        distance: Some(f.slot.distance),
        bearing: Some(f.slot.bearing),
        bearing_deg: None,
        kx: Some(kx),
        ky: Some(ky),
        ktheta: Some(ktheta),
        controller: Some(f.controller),
        law: Some(f.tracking.law),
        reference: Some(f.reference),
        limits: Some(f.tracking.limits),
    }
}

fn parse_protobuf(robot: Option<&str>, bytes: &[u8]) -> Result<Change, RequestError> {
    if let Some(id) = robot {
        let mut spec = decode::<v1::FollowerSpec>(bytes)?;
        if spec.robot_id.is_empty() {
            id.clone_into(&mut spec.robot_id);
        } else if spec.robot_id != id {
            return Err(RequestError::BadPayload(format!(
                "{}.robot_id `{}` is not this key's robot `{}`",
                v1::FollowerSpec::FULL_NAME,
                shown(&spec.robot_id),
                shown(id)
            )));
        }
        let patch = patch_of(FollowerSettings::try_from(spec)?);
        check_patch(&patch, None)?;
        return Ok(Change::Followers(vec![patch]));
    }
    const M: &str = v1::Formation::FULL_NAME;
    let formation = decode::<v1::Formation>(bytes)?;
    if !is_valid_robot_id(&formation.leader_id) {
        return Err(WireError::InvalidRobotId {
            message: M,
            field: "leader_id",
            id: shown(&formation.leader_id),
        }
        .into());
    }
    if formation.followers.is_empty() {
        return Err(WireError::MissingField { message: M, field: "followers" }.into());
    }
    if !formation.transitions.is_empty() {
        return Err(RequestError::Unsupported(format!(
            "{M}.transitions: slot moves are planned by the plant, not asked for"
        )));
    }
    let followers = formation
        .followers
        .into_iter()
        .map(|spec| {
            let patch = patch_of(FollowerSettings::try_from(spec)?);
            check_patch(&patch, None)?;
            Ok(patch)
        })
        .collect::<Result<Vec<_>, RequestError>>()?;
    Ok(Change::Formation { leader: formation.leader_id, followers })
}

/// The formation the plant keeps: every follower's slot, method and gains, with an epoch
/// that increases by one on every change.
#[derive(Debug, Clone)]
pub struct FormationBook {
    settings: FormationSettings,
    /// Per follower (in the settings' order): its slot's move after the last switch.
    transitions: Vec<Option<SlotTransition>>,
    switching: Switching,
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
    /// The slot's move to `distance` and `bearing` after a planned switch, if it moves.
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub transition: Option<SlotTransition>,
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
        let transitions = vec![None; settings.followers().len()];
        Ok(Self { settings, transitions, switching: config.switching, limits, epoch: 0, effective_tick: 0 })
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

    /// The distance limits changes are checked against.
    #[must_use]
    pub fn limits(&self) -> &FormationLimits {
        &self.limits
    }

    /// Applies `change` from tick `effective_tick`, atomically: on error nothing changes.
    /// Every value is checked against its bound (see the module documentation), the
    /// result must be a valid formation, and it must differ from the current one. The
    /// switch is planned as the scenario's `[transition]` says ([`plan_switch`]): a named
    /// shape's slots matched to the followers, every slot moving there from this tick.
    pub fn apply(&mut self, change: &Change, effective_tick: u64) -> Result<(), RequestError> {
        let current = self.settings.followers();
        let mut next: Vec<FollowerSettings> = current.to_vec();
        let assignment = match change {
            Change::Shape { .. } => self.switching.assignment,
            _ => Assignment::AsNamed,
        };
        match change {
            Change::Shape { shape, spacing } => {
                check_number("spacing", Quantity::Spacing, *spacing, Some(&self.limits))?;
                let ids: Vec<RobotId> = current.iter().map(|f| f.slot.id.clone()).collect();
                for (f, slot) in
                    next.iter_mut().zip(shape_slots(*shape, self.settings.leader(), &ids, *spacing)?)
                {
                    f.slot = slot;
                }
            }
            Change::Followers(patches) => patch_all(&mut next, patches, &self.limits)?,
            Change::Formation { leader, followers } => {
                if leader.as_str() != self.settings.leader().as_str() {
                    return Err(RequestError::Unsupported(format!(
                        "{}.leader_id `{}` is not the fleet leader `{}`: the fleet leader cannot change at run time",
                        v1::Formation::FULL_NAME,
                        shown(leader),
                        self.settings.leader()
                    )));
                }
                patch_all(&mut next, followers, &self.limits)?;
            }
        }
        let target: Vec<FollowerSlot> = next.iter().map(|f| f.slot.clone()).collect();
        self.commit(next, &target, assignment, effective_tick)
    }

    /// Switches to `target` (one slot per follower; with [`Assignment::Optimal`] its names
    /// only label the slots) from tick `effective_tick`, as a scenario's `[[schedule]]`
    /// does: planned exactly as the in-process simulation plans it
    /// ([`flotilla_core::sim::FleetSim::switch_formation`]), gains unchanged.
    pub fn apply_slots(
        &mut self,
        target: &[FollowerSlot],
        assignment: Assignment,
        effective_tick: u64,
    ) -> Result<(), RequestError> {
        let next = self.settings.followers().to_vec();
        self.commit(next, target, assignment, effective_tick)
    }

    /// Plans the switch to `target` and makes `next` (the followers' settings, slots
    /// replaced by the plan's) the formation from `effective_tick`, or changes nothing.
    fn commit(
        &mut self,
        mut next: Vec<FollowerSettings>,
        target: &[FollowerSlot],
        assignment: Assignment,
        effective_tick: u64,
    ) -> Result<(), RequestError> {
        let current = self.settings.followers();
        let spec = FormationSpec { leader: self.settings.leader().clone(), followers: target.to_vec() };
        spec.clone().validate_with(&self.limits).map_err(|e| RequestError::Invalid(e.to_string()))?;
        let planned = plan_switch(
            &spec.leader,
            &self.planned_slots(),
            target,
            assignment,
            effective_tick,
            self.switching.transition_ticks,
        )
        .map_err(|e| RequestError::Invalid(e.to_string()))?;
        for (f, p) in next.iter_mut().zip(&planned) {
            f.slot = p.slot.clone();
        }
        if next == current {
            return Err(RequestError::NoChange { epoch: self.epoch });
        }
        let settings = FormationSettings::new(self.settings.leader().clone(), next)
            .map_err(|e| RequestError::Invalid(e.to_string()))?;
        self.settings = settings;
        self.transitions = planned.into_iter().map(|p| p.transition).collect();
        self.epoch += 1;
        self.effective_tick = effective_tick;
        Ok(())
    }

    /// Every follower's slot and its move, in the settings' order.
    #[must_use]
    pub fn planned_slots(&self) -> Vec<PlannedSlot> {
        self.settings
            .followers()
            .iter()
            .zip(&self.transitions)
            .map(|(f, t)| PlannedSlot { slot: f.slot.clone(), transition: *t })
            .collect()
    }

    /// Follower `id`'s slot move, if it has one.
    #[must_use]
    pub fn transition_of(&self, id: &RobotId) -> Option<SlotTransition> {
        let i = self.settings.followers().iter().position(|f| f.slot.id == *id)?;
        self.transitions[i]
    }

    /// The JSON view of the whole formation.
    #[must_use]
    pub fn view(&self) -> FormationView {
        FormationView {
            epoch: self.epoch,
            effective_tick: self.effective_tick,
            leader: self.settings.leader().to_string(),
            followers: self
                .settings
                .followers()
                .iter()
                .zip(&self.transitions)
                .map(|(f, t)| FollowerView { transition: *t, ..view_of(f) })
                .collect(),
        }
    }

    /// The protobuf form of the whole formation, with its slots' moves.
    #[must_use]
    pub fn to_proto(&self) -> v1::Formation {
        let mut proto = v1::Formation::from(&self.settings);
        proto.transitions = self
            .settings
            .followers()
            .iter()
            .zip(&self.transitions)
            .filter_map(|(f, t)| t.as_ref().map(|t| v1::SlotTransition::from((&f.slot.id, t))))
            .collect();
        proto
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
        transition: None,
    }
}

/// Applies each of `patches` to its follower in `next`, each follower at most once.
fn patch_all(
    next: &mut [FollowerSettings],
    patches: &[FollowerPatch],
    limits: &FormationLimits,
) -> Result<(), RequestError> {
    if patches.is_empty() {
        return Err(RequestError::BadValue { what: "followers".into(), reason: "none given".into() });
    }
    for (i, p) in patches.iter().enumerate() {
        if patches[..i].iter().any(|q| q.id == p.id) {
            return Err(RequestError::BadValue {
                what: format!("follower `{}`", shown(&p.id)),
                reason: "given twice: give each follower once".into(),
            });
        }
        let f = next
            .iter_mut()
            .find(|f| f.slot.id.as_str() == p.id)
            .ok_or_else(|| RequestError::UnknownRobot(shown(&p.id)))?;
        check_patch(p, Some(limits))?;
        apply_patch(f, p)?;
    }
    Ok(())
}

/// `requested` if it is set and differs from `current`, as a refusal.
fn fixed<T: PartialEq + std::fmt::Debug>(
    robot: &RobotId,
    field: &'static str,
    current: &T,
    requested: Option<&T>,
) -> Result<(), RequestError> {
    match requested {
        Some(r) if r != current => Err(RequestError::Fixed {
            robot: robot.to_string(),
            field,
            current: format!("{current:?}"),
            requested: format!("{r:?}"),
        }),
        _ => Ok(()),
    }
}

/// Applies a checked patch to one follower (bearings normalised into `(−π, π]`).
fn apply_patch(f: &mut FollowerSettings, p: &FollowerPatch) -> Result<(), RequestError> {
    let id = &f.slot.id;
    fixed(id, "controller", &f.controller, p.controller.as_ref())?;
    fixed(id, "law", &f.tracking.law, p.law.as_ref())?;
    fixed(id, "reference", &f.reference, p.reference.as_ref())?;
    fixed(id, "limits", &f.tracking.limits, p.limits.as_ref())?;
    if let Some(leader) = &p.leader {
        f.slot.leader = RobotId::new(leader.clone());
    }
    if let Some(d) = p.distance {
        f.slot.distance = d;
    }
    if let Some(b) = p.bearing {
        f.slot.bearing = wrap_angle(b);
    }
    if let Some(b) = p.bearing_deg {
        f.slot.bearing = wrap_angle(b.to_radians());
    }
    let mut gains = f.tracking.gains;
    gains.kx = p.kx.unwrap_or(gains.kx);
    gains.ky = p.ky.unwrap_or(gains.ky);
    gains.ktheta = p.ktheta.unwrap_or(gains.ktheta);
    f.tracking = StableTracking::new(f.tracking.law, gains, f.tracking.limits).map_err(|e| {
        RequestError::BadValue { what: format!("follower `{}` gains", f.slot.id), reason: e.to_string() }
    })?;
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::f64::consts::PI;

    const FORMATION_PB: &str = "application/protobuf;flotilla.v1.Formation";
    const SPEC_PB: &str = "application/protobuf;flotilla.v1.FollowerSpec";

    fn book() -> FormationBook {
        let scenario = flotilla_scenario::presets::load("paper-fit").unwrap().unwrap();
        let config = scenario.sim_config(Method::StableTracking, 0).unwrap();
        FormationBook::new(&config, FormationLimits { min_distance: 0.05, max_distance: 10.0 }).unwrap()
    }

    fn parse(robot: Option<&str>, params: &[(&str, &str)]) -> Result<ParsedRequest, RequestError> {
        parse_query(robot, params.iter().copied(), None)
    }

    fn err(robot: Option<&str>, params: &[(&str, &str)]) -> String {
        parse(robot, params).unwrap_err().to_string()
    }

    fn with_payload(
        robot: Option<&str>,
        bytes: &[u8],
        encoding: Option<&str>,
    ) -> Result<Change, RequestError> {
        let parsed = parse_query(robot, std::iter::empty(), Some((bytes, encoding)))?;
        match parsed.request {
            Request::Change(c) => Ok(c),
            Request::Read => panic!("a payload read as a read"),
        }
    }

    /// Parses on `robot`'s key and applies to `b`: the message of the refusal, and `b`
    /// checked unchanged.
    fn refused(b: &mut FormationBook, robot: Option<&str>, params: &[(&str, &str)]) -> String {
        let before = b.view();
        let result = parse(robot, params).and_then(|p| match p.request {
            Request::Change(c) => b.apply(&c, 7),
            Request::Read => panic!("{params:?} read as a read"),
        });
        assert_eq!(b.view(), before, "{params:?}");
        result.unwrap_err().to_string()
    }

    fn spec(b: &FormationBook, id: &str) -> v1::FollowerSpec {
        b.to_proto().followers.into_iter().find(|f| f.robot_id == id).unwrap()
    }

    #[test]
    fn selector_parameters_keep_empty_names() {
        assert_eq!(selector_parameters(""), vec![]);
        assert_eq!(selector_parameters("=;=;="), vec![(String::new(), String::new()); 3]);
        assert_eq!(
            selector_parameters("d=0.3;beta;_time=x;"),
            vec![("d".into(), "0.3".into()), ("beta".into(), String::new()), ("_time".into(), "x".into())]
        );
        let (all, _) = (selector_parameters("=;=;="), ());
        let err = parse_query(None, all.iter().map(|(k, v)| (k.as_str(), v.as_str())), None).unwrap_err();
        assert!(err.to_string().contains("empty"), "{err}");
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
            assert!(slots.iter().all(|s| s.bearing > -PI && s.bearing <= PI), "{shape:?}");
            FormationSpec { leader: "leader".into(), followers: slots }.validate().unwrap();
        }
        assert!(matches!(
            shape_slots(Shape::Square, &"leader".into(), &ids, 0.3),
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
        assert_eq!(parse(None, &[]).unwrap().request, Request::Read);
        let p = parse(None, &[("_time", "x"), ("format", "protobuf")]).unwrap();
        assert_eq!(p, ParsedRequest { request: Request::Read, format: ReplyFormat::Protobuf, epoch: None });
        let p = parse(None, &[("shape", "line"), ("spacing", "0.3")]).unwrap();
        assert_eq!(p.request, Request::Change(Change::Shape { shape: Shape::Line, spacing: 0.3 }));
        let p = parse(Some("f2"), &[("d", "0.25"), ("beta", "0.7"), ("kx", "0.5")]).unwrap();
        let Request::Change(Change::Followers(p)) = p.request else { panic!("{p:?}") };
        assert_eq!(
            (p[0].id.as_str(), p[0].distance, p[0].bearing, p[0].kx),
            ("f2", Some(0.25), Some(0.7), Some(0.5))
        );
    }

    #[test]
    fn bad_numbers_are_refused_with_the_parameter_named() {
        assert!(err(None, &[("shape", "blob"), ("spacing", "0.3")]).starts_with("unknown shape `blob`"));
        assert_eq!(err(Some("f2"), &[("d", "NaN")]), "parameter `d`: must be finite, got NaN");
        assert_eq!(err(Some("f2"), &[("kx", "inf")]), "parameter `kx`: must be finite, got inf");
        assert_eq!(err(Some("f2"), &[("ky", "1e400")]), "parameter `ky`: must be finite, got 1e400");
        assert_eq!(err(Some("f2"), &[("d", "abc")]), "parameter `d`: `abc` is not a number");
        assert_eq!(err(Some("f2"), &[("d", "")]), "parameter `d`: empty value: give a number");
        assert!(err(None, &[("shape", "line")]).contains("spacing"));
        assert!(err(None, &[("spacing", "0.3")]).contains("shape"));
    }

    #[test]
    fn gains_outside_zero_to_one_hundred_are_refused() {
        assert_eq!(err(Some("f2"), &[("kx", "1e300")]), "parameter `kx`: 1e300 s⁻¹ is outside (0, 100] s⁻¹");
        for (name, value) in [("kx", "0"), ("ky", "-1"), ("ktheta", "100.5"), ("ktheta", "-0")] {
            let e = err(Some("f2"), &[(name, value)]);
            assert!(e.starts_with(&format!("parameter `{name}`: ")) && e.contains("(0, 100]"), "{e}");
        }
        assert!(parse(Some("f2"), &[("kx", "100"), ("ky", "1e-3"), ("ktheta", "0.28")]).is_ok());
        // A change built by hand is checked by the book too.
        let mut b = book();
        let before = b.view();
        let e = b
            .apply(
                &Change::Followers(vec![FollowerPatch {
                    id: "f2".into(),
                    kx: Some(1e300),
                    ..Default::default()
                }]),
                3,
            )
            .unwrap_err();
        assert_eq!(e.to_string(), "follower `f2` kx: 1e300 s⁻¹ is outside (0, 100] s⁻¹");
        assert_eq!(b.view(), before);
    }

    #[test]
    fn bearings_beyond_two_turns_are_refused_and_others_normalised() {
        assert_eq!(
            err(Some("f2"), &[("beta", "1e9")]),
            "parameter `beta`: 1000000000.0 rad is outside [-4π, 4π] rad"
        );
        assert!(err(Some("f2"), &[("beta_deg", "721")]).contains("outside [-720, 720]°"));
        assert!(err(Some("f2"), &[("beta", "0.1"), ("beta_deg", "10")]).contains("not both"));
        let mut b = book();
        let Request::Change(c) =
            parse(Some("f2"), &[("beta", &(0.5 + TAU_TEST).to_string())]).unwrap().request
        else {
            panic!()
        };
        b.apply(&c, 1).unwrap();
        let f2 = &b.view().followers[1];
        assert!((f2.bearing - 0.5).abs() < 1e-12, "{f2:?}");
        // −π is stored as π, so every stored bearing is in (−π, π].
        let Request::Change(c) = parse(Some("f2"), &[("beta_deg", "-180")]).unwrap().request else {
            panic!()
        };
        b.apply(&c, 2).unwrap();
        assert_eq!(b.view().followers[1].bearing, PI);
        let Request::Change(c) = parse(Some("f2"), &[("beta_deg", "-540")]).unwrap().request else {
            panic!()
        };
        assert!(matches!(b.apply(&c, 3), Err(RequestError::NoChange { epoch: 2 })));
    }

    const TAU_TEST: f64 = 2.0 * PI;

    #[test]
    fn distances_and_spacings_outside_the_limits_are_refused() {
        let mut b = book();
        assert_eq!(
            refused(&mut b, Some("f2"), &[("d", "50")]),
            "follower `f2` distance: 50.0 m is outside (0.05, 10] m"
        );
        assert_eq!(
            refused(&mut b, Some("f2"), &[("d", "0.05")]),
            "follower `f2` distance: 0.05 m is outside (0.05, 10] m"
        );
        assert_eq!(err(Some("f2"), &[("d", "-1")]), "parameter `d`: -1.0 m is outside (0, ∞) m");
        assert_eq!(
            refused(&mut b, None, &[("shape", "line"), ("spacing", "20")]),
            "spacing: 20.0 m is outside (0.05, 10] m"
        );
        assert_eq!(
            err(None, &[("shape", "line"), ("spacing", "0")]),
            "parameter `spacing`: 0.0 m is outside (0, ∞) m"
        );
        // Every slot of a shape is checked: a wedge at 9 m puts f3 at 18 m.
        assert!(
            refused(&mut b, None, &[("shape", "wedge"), ("spacing", "9")]).contains("outside (0.05, 10] m")
        );
    }

    #[test]
    fn leaders_must_be_robot_ids_of_this_fleet() {
        let mut b = book();
        assert!(refused(&mut b, Some("f1"), &[("leader", "nobody")]).contains("unknown robot `nobody`"));
        assert!(refused(&mut b, Some("f1"), &[("leader", "f1")]).contains("follows itself"));
        let long = "x".repeat(100_000);
        let e = err(Some("f1"), &[("leader", &long)]);
        assert!(
            e.starts_with("parameter `leader`: `xxx") && e.contains("(100000 bytes)") && e.len() < 300,
            "{e}"
        );
        assert!(err(Some("f1"), &[("leader", "a b")]).contains("is not a robot id"));
        assert!(refused(&mut b, Some("ghost"), &[("d", "0.3")]).contains("unknown robot `ghost`"));
    }

    #[test]
    fn unknown_and_empty_parameter_names_are_refused() {
        assert!(err(None, &[("d", "0.2")]).starts_with("unknown parameter `d`; known: shape"));
        assert!(err(Some("f1"), &[("colour", "red")]).starts_with("unknown parameter `colour`"));
        let e = err(None, &[("", ""), ("", ""), ("", "")]);
        assert_eq!(e, format!("parameter with an empty name (`=`); known: {FLEET_PARAMS}"));
        assert!(err(Some("f1"), &[("", "0.3")]).starts_with("parameter with an empty name (`=0.3`)"));
        // Zenoh's own parameters are still ignored.
        assert_eq!(parse(None, &[("_anyke", ""), ("_time", "[..]")]).unwrap().request, Request::Read);
    }

    #[test]
    fn a_parameter_given_twice_is_refused() {
        assert_eq!(
            err(Some("f2"), &[("d", "1"), ("d", "2")]),
            "parameter `d` given twice: give each parameter once"
        );
        assert_eq!(
            err(Some("f2"), &[("d", "1"), ("distance", "1")]),
            "parameter `distance` given twice (as `d` and `distance`): give each parameter once"
        );
        assert!(err(None, &[("format", "json"), ("format", "json")]).contains("given twice"));
        assert!(err(None, &[("epoch", "1"), ("epoch", "2")]).contains("given twice"));
    }

    #[test]
    fn epoch_is_a_read_of_a_number_and_never_a_change() {
        let p = parse(Some("f2"), &[("epoch", "3"), ("format", "protobuf")]).unwrap();
        assert_eq!(
            p,
            ParsedRequest { request: Request::Read, format: ReplyFormat::Protobuf, epoch: Some(3) }
        );
        assert_eq!(
            err(None, &[("epoch", "abc")]),
            "parameter `epoch`: `abc` is not an epoch (a whole number ≥ 0)"
        );
        assert!(err(None, &[("epoch", "-1")]).contains("not an epoch"));
        assert!(
            err(Some("f2"), &[("epoch", "1"), ("d", "0.3")]).contains("cannot be combined with a change")
        );
        // The older entry point refuses what it cannot return.
        assert!(parse_request(None, [("epoch", "1")].into_iter(), None).is_err());
    }

    #[test]
    fn payloads_are_decoded_by_their_declared_encoding_only() {
        let json = br#"{"shape": "wedge", "spacing": 0.4}"#;
        for encoding in ["application/json", "text/json"] {
            let c = with_payload(None, json, Some(encoding)).unwrap();
            assert_eq!(c, Change::Shape { shape: Shape::Wedge, spacing: 0.4 });
        }
        let b = book();
        let formation = flotilla_proto::encode(&b.to_proto());
        assert!(matches!(with_payload(None, &formation, Some(FORMATION_PB)), Ok(Change::Formation { .. })));
        let f2 = flotilla_proto::encode(&spec(&b, "f2"));
        assert!(with_payload(Some("f2"), &f2, Some(SPEC_PB)).is_ok());
        let accepted = format!("send application/json, text/json or {FORMATION_PB}");
        for encoding in
            [None, Some("zenoh/bytes"), Some("application/protobuf"), Some(SPEC_PB), Some("text/plain")]
        {
            let e = with_payload(None, json, encoding).unwrap_err().to_string();
            assert!(e.starts_with("payload encoding `") && e.ends_with(&accepted), "{encoding:?}: {e}");
            let e = with_payload(None, &formation, encoding).unwrap_err().to_string();
            assert!(e.ends_with(&accepted), "{e}");
        }
        let e = with_payload(Some("f2"), &f2, Some(FORMATION_PB)).unwrap_err().to_string();
        assert_eq!(
            e,
            format!(
                "payload encoding `{FORMATION_PB}` is not accepted here; send application/json, text/json or {SPEC_PB}"
            )
        );
        assert!(with_payload(None, &vec![b' '; PAYLOAD_MAX + 1], Some("application/json")).is_err());
        // An empty payload is no payload.
        assert_eq!(parse_query(None, std::iter::empty(), Some((b"", None))).unwrap().request, Request::Read);
        let e = parse_query(
            Some("f2"),
            [("d", "0.3")].into_iter(),
            Some((br#"{"d": 0.3}"#, Some("application/json"))),
        );
        assert!(e.unwrap_err().to_string().contains("not both"));
    }

    #[test]
    fn random_bytes_as_a_protobuf_formation_are_refused() {
        // Bytes that prost reads as a Formation of unknown fields: nothing it needs.
        let e = with_payload(None, &[0x20, 0x01, 0x28, 0x05], Some(FORMATION_PB)).unwrap_err();
        assert_eq!(
            e.to_string(),
            "payload: flotilla.v1.Formation.leader_id `` is not a valid robot id: use 1–64 characters from [A-Za-z0-9_-]"
        );
        let e = with_payload(None, &[0xff, 0xff], Some(FORMATION_PB)).unwrap_err();
        assert!(e.to_string().starts_with("payload: cannot decode flotilla.v1.Formation"), "{e}");
    }

    #[test]
    fn json_payloads_are_checked_field_by_field() {
        let c = with_payload(Some("f1"), br#"{"d": 0.3, "beta_deg": 30}"#, Some("application/json")).unwrap();
        let Change::Followers(p) = c else { panic!() };
        assert_eq!((p[0].id.as_str(), p[0].distance, p[0].bearing_deg), ("f1", Some(0.3), Some(30.0)));
        let e = |robot, text: &str| {
            with_payload(robot, text.as_bytes(), Some("application/json")).unwrap_err().to_string()
        };
        assert!(e(Some("f1"), r#"{"dd": 1}"#).contains("unknown field `dd`"));
        assert!(e(Some("f1"), r#"{"d": 1, "d": 2}"#).contains("duplicate field"));
        assert!(e(Some("f1"), r#"{"d": 1, "distance": 2}"#).contains("duplicate field"));
        assert!(e(Some("f1"), r#"{"id": "f2", "d": 1}"#).contains("is not this key's robot `f1`"));
        assert_eq!(e(Some("f1"), r#"{"kx": 1e300}"#), "follower `f1` kx: 1e300 s⁻¹ is outside (0, 100] s⁻¹");
        assert!(e(Some("f1"), r#"{"d": 1e400}"#).starts_with("payload: JSON:"));
        assert!(e(Some("f1"), r#"{"controller": "ekf"}"#).contains("unknown field `controller`"));
        assert_eq!(e(None, r#"{"followers": [{"d": 0.3}]}"#), "payload: JSON followers[0].id is missing");
        assert!(
            e(None, r#"{"shape": "line", "spacing": 0.3, "shape": "wedge"}"#).contains("duplicate field")
        );
        assert!(e(None, r#"{"shape": "line", "spacing": -2}"#).contains("outside (0, ∞)"));
        assert!(e(None, "[1, 2]").contains("must be an object"));
        assert!(e(None, "{not json").starts_with("payload: JSON"));
        assert!(e(None, r#"{"spacing": 0.3}"#).contains("missing field `shape`"));
        let mut b = book();
        let Change::Followers(p) =
            with_payload(None, br#"{"followers": []}"#, Some("application/json")).unwrap()
        else {
            panic!()
        };
        assert_eq!(b.apply(&Change::Followers(p), 1).unwrap_err().to_string(), "followers: none given");
    }

    #[test]
    fn protobuf_messages_missing_a_field_are_refused_naming_it() {
        let b = book();
        let good = spec(&b, "f2");
        let e = |robot: Option<&str>, bytes: Vec<u8>| {
            let encoding = if robot.is_some() { SPEC_PB } else { FORMATION_PB };
            with_payload(robot, &bytes, Some(encoding)).unwrap_err().to_string()
        };
        let on_robot = |s: v1::FollowerSpec| e(Some("f2"), flotilla_proto::encode(&s));
        assert!(
            on_robot(v1::FollowerSpec { gains: None, ..good.clone() })
                .contains("FollowerSpec.gains is missing")
        );
        assert!(
            on_robot(v1::FollowerSpec { distance: 0.0, ..good.clone() })
                .contains("FollowerSpec.distance is invalid")
        );
        assert!(
            on_robot(v1::FollowerSpec { leader_id: String::new(), ..good.clone() })
                .contains("FollowerSpec.leader_id")
        );
        assert!(
            on_robot(v1::FollowerSpec { controller: 0, ..good.clone() })
                .contains("FollowerSpec.controller is unspecified")
        );
        assert!(
            on_robot(v1::FollowerSpec { robot_id: "f1".into(), ..good.clone() })
                .contains("is not this key's robot `f2`")
        );
        // On a robot's key the id may be left out; on the fleet key it is required.
        let anonymous = v1::FollowerSpec { robot_id: String::new(), ..good.clone() };
        assert!(with_payload(Some("f2"), &flotilla_proto::encode(&anonymous), Some(SPEC_PB)).is_ok());
        let formation =
            |followers| v1::Formation { leader_id: "leader".into(), followers, transitions: Vec::new() };
        assert!(
            e(None, flotilla_proto::encode(&formation(vec![anonymous])))
                .contains("FollowerSpec.robot_id `` is not a valid robot id")
        );
        assert_eq!(
            e(None, flotilla_proto::encode(&formation(vec![]))),
            "payload: flotilla.v1.Formation.followers is missing"
        );
        let mut gains = good.gains.unwrap();
        gains.kx = 0.0;
        assert_eq!(
            on_robot(v1::FollowerSpec { gains: Some(gains), ..good.clone() }),
            "follower `f2` kx: 0.0 s⁻¹ is outside (0, 100] s⁻¹"
        );
    }

    #[test]
    fn protobuf_cannot_change_the_leader_controller_law_or_limits() {
        let mut b = book();
        let before = b.view();
        let mut wire = b.to_proto();
        wire.followers[0].distance = 0.3;
        let apply = |b: &mut FormationBook, wire: &v1::Formation| {
            let c = with_payload(None, &flotilla_proto::encode(wire), Some(FORMATION_PB))?;
            b.apply(&c, 5)
        };
        let other_leader = v1::Formation { leader_id: "f3".into(), ..wire.clone() };
        assert!(
            apply(&mut b, &other_leader)
                .unwrap_err()
                .to_string()
                .contains("is not the fleet leader `leader`")
        );
        let mut ekf = wire.clone();
        ekf.followers[0].controller = v1::Controller::Ekf.into();
        let e = apply(&mut b, &ekf).unwrap_err().to_string();
        assert_eq!(
            e,
            "follower `f1`: controller cannot change at run time (it is StableTracking, the request says Ekf)"
        );
        let mut limited = wire.clone();
        limited.followers[0].limits = Some(v1::VelocityLimits { v_max: Some(1.0), omega_max: None });
        assert!(apply(&mut b, &limited).unwrap_err().to_string().contains("limits cannot change"));
        assert_eq!(b.view(), before);
        apply(&mut b, &wire).unwrap();
        assert_eq!((b.view().epoch, b.view().followers[0].distance), (1, 0.3));
    }

    #[test]
    fn a_change_that_changes_nothing_is_refused_and_the_epoch_stays() {
        let mut b = book();
        let current = b.view();
        let same = Change::Followers(vec![FollowerPatch {
            id: "f2".into(),
            distance: Some(current.followers[1].distance),
            kx: Some(current.followers[1].kx),
            ..Default::default()
        }]);
        let e = b.apply(&same, 9).unwrap_err();
        assert_eq!(e.to_string(), "changes nothing: the formation already has these settings (epoch 0)");
        let wire = with_payload(None, &flotilla_proto::encode(&b.to_proto()), Some(FORMATION_PB)).unwrap();
        assert!(matches!(b.apply(&wire, 9), Err(RequestError::NoChange { epoch: 0 })));
        b.apply(&Change::Shape { shape: Shape::Line, spacing: 0.3 }, 10).unwrap();
        let e = b.apply(&Change::Shape { shape: Shape::Line, spacing: 0.3 }, 11).unwrap_err();
        assert!(matches!(e, RequestError::NoChange { epoch: 1 }), "{e}");
        let empty = Change::Followers(vec![FollowerPatch { id: "f1".into(), ..Default::default() }]);
        assert!(matches!(b.apply(&empty, 12), Err(RequestError::NoChange { epoch: 1 })));
        assert_eq!((b.view().epoch, b.view().effective_tick), (1, 10));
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
            FollowerPatch { id: "f1".into(), distance: Some(f64::NAN), ..Default::default() },
            FollowerPatch { id: "f1".into(), leader: Some("nobody".into()), ..Default::default() },
            FollowerPatch { id: "f1".into(), kx: Some(-1.0), ..Default::default() },
        ] {
            assert!(b.apply(&Change::Followers(vec![bad.clone()]), 10).is_err(), "{bad:?}");
            assert_eq!(b.view(), before);
        }
        let twice = Change::Followers(vec![
            FollowerPatch { id: "f1".into(), distance: Some(0.3), ..Default::default() },
            FollowerPatch { id: "f1".into(), distance: Some(0.4), ..Default::default() },
        ]);
        assert_eq!(
            b.apply(&twice, 10).unwrap_err().to_string(),
            "follower `f1`: given twice: give each follower once"
        );
        b.apply(&Change::Shape { shape: Shape::Column, spacing: 0.3 }, 42).unwrap();
        let v = b.view();
        assert_eq!((v.epoch, v.effective_tick), (1, 42));
        assert_eq!(v.followers[2].leader, "f2");
    }
}
