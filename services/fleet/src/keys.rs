//! Key expressions. Everything of a fleet lives under `flotilla/<fleet>/`:
//!
//! | key | payload | who puts / answers |
//! |---|---|---|
//! | `robot/<id>/state` | `RobotState` | plant, every tick (while anyone subscribes to it) |
//! | `states` | `FleetState`: every robot's `RobotState` of a tick in one message | plant, every tick |
//! | `robot/<id>/measurement` | `Measurement` | plant, for EKF followers, when due |
//! | `robot/<id>/cmd` | `VelocityCommand` | the robot's controller, every tick |
//! | `robot/<id>/error` | `TrackingErrorSample` | follower, every tick |
//! | `robot/<id>/estimate` | `Estimate` | EKF follower, every tick |
//! | `clock` | `Clock` | plant, after every robot's state of a tick |
//! | `formation` | queryable: `Formation` (get, set) | plant |
//! | `formation/current` | queryable: the same, read only (what followers ask) | plant |
//! | `robot/<id>/formation` | queryable: one follower's `FollowerSpec` (get, set) | plant |
//! | `control/{status,stop,resume}` | queryable: JSON | plant |
//! | `run` | queryable: JSON, the run the plant plays (fleet, scenario name, source, TOML text and its SHA-256, method, noise level, run index, clock mode, total ticks, dt, seed; see [`crate::run_info`]) | plant |
//! | `events` | `FleetEvent` | plant, when a peer joins or leaves, a robot stops or moves again, the formation changes, the clock pauses or resumes |
//! | `recorder/ack` | `RecorderAck` | recorder, once it holds every sample of a tick |
//! | `recorder/<id>/failed` | `FleetEvent` (`recorder-failed`) | recorder `id`, when its recording fails; the plant says it on `events` |
//! | `analysis/rms`, `analysis/summary` | queryable / JSON | live analysis |
//! | `alive/<role>/<id>` | liveliness token | every peer |

use zenoh::key_expr::KeyExpr;

use flotilla_core::formation::is_valid_robot_id;

/// The key expressions of one fleet.
#[derive(Debug, Clone, PartialEq, Eq)]
pub struct FleetKeys {
    root: String,
}

/// Roles that declare liveliness tokens.
#[derive(Debug, Clone, Copy, PartialEq, Eq, PartialOrd, Ord, Hash)]
pub enum Role {
    /// The simulator.
    Plant,
    /// The fleet leader's controller.
    Leader,
    /// A follower's controller.
    Follower,
    /// An operator tool.
    Operator,
    /// An MCAP recorder.
    Recorder,
    /// The live analysis service.
    Analysis,
    /// The live view (`flotilla-live`: Foxglove over WebSocket).
    Live,
    /// A Zenoh router linking one host's peers to the other hosts (`flotilla router`).
    Router,
}

impl Role {
    /// The role's chunk in `alive/<role>/<id>`.
    #[must_use]
    pub fn as_str(self) -> &'static str {
        match self {
            Role::Plant => "plant",
            Role::Leader => "leader",
            Role::Follower => "follower",
            Role::Operator => "operator",
            Role::Recorder => "recorder",
            Role::Analysis => "analysis",
            Role::Live => "live",
            Role::Router => "router",
        }
    }

    /// The role named by a key chunk.
    #[must_use]
    pub fn parse(s: &str) -> Option<Role> {
        match s {
            "plant" => Some(Role::Plant),
            "leader" => Some(Role::Leader),
            "follower" => Some(Role::Follower),
            "operator" => Some(Role::Operator),
            "recorder" => Some(Role::Recorder),
            "analysis" => Some(Role::Analysis),
            "live" => Some(Role::Live),
            "router" => Some(Role::Router),
            _ => None,
        }
    }
}

impl FleetKeys {
    /// The keys of fleet `fleet` (a name from `[A-Za-z0-9_-]`, 1–64 characters).
    pub fn new(fleet: &str) -> Result<Self, String> {
        if !is_valid_robot_id(fleet) {
            return Err(format!("fleet name `{fleet}` is invalid: use 1-64 characters from [A-Za-z0-9_-]"));
        }
        Ok(Self { root: format!("flotilla/{fleet}") })
    }

    /// `flotilla/<fleet>`.
    #[must_use]
    pub fn root(&self) -> &str {
        &self.root
    }

    /// The fleet's name.
    #[must_use]
    pub fn fleet(&self) -> &str {
        self.root.strip_prefix("flotilla/").unwrap_or(&self.root)
    }

    /// `run`: the plant's description of the run it plays.
    #[must_use]
    pub fn run(&self) -> String {
        format!("{}/run", self.root)
    }

    fn robot(&self, id: &str, leaf: &str) -> String {
        format!("{}/robot/{id}/{leaf}", self.root)
    }

    /// `robot/<id>/state`.
    #[must_use]
    pub fn state(&self, id: &str) -> String {
        self.robot(id, "state")
    }

    /// `robot/<id>/measurement`.
    #[must_use]
    pub fn measurement(&self, id: &str) -> String {
        self.robot(id, "measurement")
    }

    /// `robot/<id>/cmd`.
    #[must_use]
    pub fn cmd(&self, id: &str) -> String {
        self.robot(id, "cmd")
    }

    /// `robot/<id>/error`.
    #[must_use]
    pub fn error(&self, id: &str) -> String {
        self.robot(id, "error")
    }

    /// `robot/<id>/estimate`.
    #[must_use]
    pub fn estimate(&self, id: &str) -> String {
        self.robot(id, "estimate")
    }

    /// `robot/<id>/formation`.
    #[must_use]
    pub fn robot_formation(&self, id: &str) -> String {
        self.robot(id, "formation")
    }

    /// `robot/*/<leaf>`: one leaf of every robot.
    #[must_use]
    pub fn every_robot(&self, leaf: &str) -> String {
        self.robot("*", leaf)
    }

    /// `states`: every robot's state of a tick in one message.
    #[must_use]
    pub fn states(&self) -> String {
        format!("{}/states", self.root)
    }

    /// `separation`: the plant's closest pair and close pairs of every tick.
    #[must_use]
    pub fn separation(&self) -> String {
        format!("{}/separation", self.root)
    }

    /// `clock`.
    #[must_use]
    pub fn clock(&self) -> String {
        format!("{}/clock", self.root)
    }

    /// `formation`.
    #[must_use]
    pub fn formation(&self) -> String {
        format!("{}/formation", self.root)
    }

    /// `formation/current`: the formation, read only (what followers ask for).
    #[must_use]
    pub fn formation_current(&self) -> String {
        format!("{}/formation/current", self.root)
    }

    /// `control`.
    #[must_use]
    pub fn control(&self) -> String {
        format!("{}/control", self.root)
    }

    /// `events`: what happened to the fleet, as the plant saw it.
    #[must_use]
    pub fn events(&self) -> String {
        format!("{}/events", self.root)
    }

    /// `recorder/ack`: recorders acknowledge each tick they hold completely.
    #[must_use]
    pub fn recorder_ack(&self) -> String {
        format!("{}/recorder/ack", self.root)
    }

    /// `recorder/<id>/failed`: recorder `id` says why its recording failed; the plant tells
    /// the fleet on `events`. A key per recorder, so the access-control policy lets each
    /// recorder speak for itself only.
    #[must_use]
    pub fn recorder_failed(&self, id: &str) -> String {
        format!("{}/recorder/{id}/failed", self.root)
    }

    /// `recorder/*/failed`: every recorder's.
    #[must_use]
    pub fn recorder_failures(&self) -> String {
        format!("{}/recorder/*/failed", self.root)
    }

    /// The recorder id in a `recorder/<id>/failed` key of this fleet (`None` for an id not
    /// of 1–64 characters from `[A-Za-z0-9_-]`).
    #[must_use]
    pub fn recorder_of_failure<'k>(&self, key: &'k str) -> Option<&'k str> {
        let rest = key.strip_prefix(self.root.as_str())?.strip_prefix("/recorder/")?;
        let id = rest.strip_suffix("/failed")?;
        is_valid_robot_id(id).then_some(id)
    }

    /// `alive/<role>/<id>`.
    #[must_use]
    pub fn alive(&self, role: Role, id: &str) -> String {
        format!("{}/alive/{}/{id}", self.root, role.as_str())
    }

    /// `alive/**`.
    #[must_use]
    pub fn alive_all(&self) -> String {
        format!("{}/alive/**", self.root)
    }

    /// The robot id in a `robot/<id>/…` key of this fleet.
    #[must_use]
    pub fn robot_of<'k>(&self, key: &'k KeyExpr<'_>) -> Option<&'k str> {
        let rest = key.as_str().strip_prefix(self.root.as_str())?.strip_prefix("/robot/")?;
        rest.split('/').next()
    }

    /// The role and id in an `alive/<role>/<id>` key of this fleet (`None` for an id not
    /// of 1–64 characters from `[A-Za-z0-9_-]`).
    #[must_use]
    pub fn alive_of(&self, key: &KeyExpr<'_>) -> Option<(Role, String)> {
        self.alive_of_str(key.as_str())
    }

    /// [`Self::alive_of`] of a key given as text.
    #[must_use]
    pub fn alive_of_str(&self, key: &str) -> Option<(Role, String)> {
        let rest = key.strip_prefix(self.root.as_str())?.strip_prefix("/alive/")?;
        let (role, id) = rest.split_once('/')?;
        // Only well-formed ids: a token on `alive/recorder/a/b/…` or a megabyte-long id is
        // nobody.
        is_valid_robot_id(id).then_some(())?;
        Some((Role::parse(role)?, id.to_owned()))
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn keys_and_parsing() {
        let k = FleetKeys::new("demo").unwrap();
        assert_eq!(k.state("f1"), "flotilla/demo/robot/f1/state");
        assert_eq!(k.every_robot("cmd"), "flotilla/demo/robot/*/cmd");
        assert_eq!(k.run(), "flotilla/demo/run");
        assert_eq!(k.fleet(), "demo");
        assert_eq!(k.alive(Role::Follower, "f2"), "flotilla/demo/alive/follower/f2");
        let key = KeyExpr::try_from("flotilla/demo/robot/f3/state").unwrap();
        assert_eq!(k.robot_of(&key), Some("f3"));
        let key = KeyExpr::try_from("flotilla/other/robot/f3/state").unwrap();
        assert_eq!(k.robot_of(&key), None);
        assert_eq!(k.recorder_failed("r1"), "flotilla/demo/recorder/r1/failed");
        assert_eq!(k.recorder_of_failure(&k.recorder_failed("r1")), Some("r1"));
        assert_eq!(k.recorder_of_failure("flotilla/demo/recorder/a/b/failed"), None);
        assert_eq!(k.recorder_of_failure("flotilla/demo/recorder/ack"), None);
        assert_eq!(k.recorder_of_failure("flotilla/other/recorder/r1/failed"), None);
        let key = KeyExpr::try_from("flotilla/demo/alive/leader/leader").unwrap();
        assert_eq!(k.alive_of(&key), Some((Role::Leader, "leader".into())));
        assert!(FleetKeys::new("a/b").is_err());
        assert!(FleetKeys::new("").is_err());
    }
}
