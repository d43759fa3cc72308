//! Topics, channels and schemas of a Flotilla recording.
//!
//! One channel per topic, and per robot for the robot topics: `/robot/<id>/state`, `cmd`,
//! `error`, `estimate`, `measurement` and `pose`, each with `robot_id` in its channel
//! metadata; `/clock`, `/events`, [`SEPARATION_TOPIC`], `/log`, `/tf` and `/scene` for the fleet. Every
//! channel is `protobuf`, its schema named by the message's full name with a self-contained
//! `FileDescriptorSet`.

use std::borrow::Cow;

use flotilla_proto::{WireMessage, descriptor_set_for, v1};
use foxglove::Encode;

use crate::error::RecordError;

/// Message and schema encoding of every channel.
pub(crate) const PROTOBUF: &str = "protobuf";

/// The frame every pose is expressed in, parent of each robot's frame.
pub const WORLD_FRAME: &str = "world";

/// The topic of the plant's per-tick `flotilla.v1.Separation` (closest pair, close pairs):
/// a fleet topic, so Foxglove plots `/fleet/separation.min_distance` as it is.
pub const SEPARATION_TOPIC: &str = "/fleet/separation";

/// The kinds of channel a recording has.
#[derive(Debug, Clone, Copy, PartialEq, Eq, Hash, PartialOrd, Ord)]
pub(crate) enum Kind {
    State,
    Command,
    Error,
    Estimate,
    Measurement,
    Clock,
    Event,
    Separation,
    Log,
    Tf,
    Pose,
    Scene,
}

impl Kind {
    /// The last segment of a robot topic, or the whole topic of a fleet one.
    pub(crate) fn leaf(self) -> &'static str {
        match self {
            Self::State => "state",
            Self::Command => "cmd",
            Self::Error => "error",
            Self::Estimate => "estimate",
            Self::Measurement => "measurement",
            Self::Pose => "pose",
            Self::Clock => "/clock",
            Self::Event => "/events",
            Self::Separation => SEPARATION_TOPIC,
            Self::Log => "/log",
            Self::Tf => "/tf",
            Self::Scene => "/scene",
        }
    }

    /// Whether the topic is per robot (`/robot/<id>/…`).
    pub(crate) fn per_robot(self) -> bool {
        !matches!(self, Self::Clock | Self::Event | Self::Separation | Self::Log | Self::Tf | Self::Scene)
    }

    /// Whether messages carry a flotilla sequence number to check.
    pub(crate) fn sequenced(self) -> bool {
        !matches!(self, Self::Log | Self::Tf | Self::Pose | Self::Scene)
    }

    /// The topic, given the robot for per-robot kinds.
    pub(crate) fn topic(self, robot: &str) -> String {
        if self.per_robot() { format!("/robot/{robot}/{}", self.leaf()) } else { self.leaf().to_owned() }
    }

    /// Schema name and data (an encoded `FileDescriptorSet` with every import).
    pub(crate) fn schema(self) -> Result<(&'static str, Cow<'static, [u8]>), RecordError> {
        fn ours<M: WireMessage>() -> Result<(&'static str, Cow<'static, [u8]>), RecordError> {
            descriptor_set_for(M::FULL_NAME)
                .map(|data| (M::FULL_NAME, Cow::Borrowed(data)))
                .ok_or_else(|| RecordError::MissingSchema(M::FULL_NAME.to_owned()))
        }
        fn foxglove<M: Encode>(
            name: &'static str,
        ) -> Result<(&'static str, Cow<'static, [u8]>), RecordError> {
            match M::get_schema() {
                Some(schema) if schema.name == name && schema.encoding == PROTOBUF => Ok((name, schema.data)),
                _ => Err(RecordError::MissingSchema(name.to_owned())),
            }
        }
        match self {
            Self::State => ours::<v1::RobotState>(),
            Self::Command => ours::<v1::VelocityCommand>(),
            Self::Error => ours::<v1::TrackingErrorSample>(),
            Self::Estimate => ours::<v1::Estimate>(),
            Self::Measurement => ours::<v1::Measurement>(),
            Self::Clock => ours::<v1::Clock>(),
            Self::Event => ours::<v1::FleetEvent>(),
            Self::Separation => ours::<v1::Separation>(),
            Self::Log => foxglove::<foxglove::messages::Log>("foxglove.Log"),
            Self::Tf => foxglove::<foxglove::messages::FrameTransforms>("foxglove.FrameTransforms"),
            Self::Pose => foxglove::<foxglove::messages::PoseInFrame>("foxglove.PoseInFrame"),
            Self::Scene => foxglove::<foxglove::messages::SceneUpdate>("foxglove.SceneUpdate"),
        }
    }
}

/// Checks a robot id the way the wire contract does (1-64 characters from
/// `[A-Za-z0-9_-]`), and that it cannot be confused with the world frame: it becomes a
/// topic segment and a frame id.
pub(crate) fn check_robot_id(id: &str) -> Result<(), String> {
    if id.is_empty() {
        return Err("empty robot_id".into());
    }
    if id.len() > 64 {
        return Err(format!("robot_id `{id}` is longer than 64 characters"));
    }
    if let Some(bad) = id.chars().find(|c| !(c.is_ascii_alphanumeric() || *c == '_' || *c == '-')) {
        return Err(format!("robot_id `{id}` contains {bad:?}; only [A-Za-z0-9_-] are allowed"));
    }
    if id == WORLD_FRAME {
        return Err(format!("robot_id `{id}` is the name of the world frame"));
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn topics() {
        assert_eq!(Kind::State.topic("f1"), "/robot/f1/state");
        assert_eq!(Kind::Command.topic("leader"), "/robot/leader/cmd");
        assert_eq!(Kind::Pose.topic("f2"), "/robot/f2/pose");
        assert_eq!(Kind::Clock.topic("ignored"), "/clock");
        assert_eq!(Kind::Tf.topic(""), "/tf");
        assert_eq!(Kind::Event.topic(""), "/events");
        assert_eq!(Kind::Separation.topic("ignored"), "/fleet/separation");
        assert!(Kind::Separation.sequenced() && !Kind::Separation.per_robot());
        assert_eq!(Kind::Log.topic(""), "/log");
        assert_eq!(Kind::Scene.topic(""), "/scene");
    }

    #[test]
    fn every_kind_has_a_schema() {
        for kind in [
            Kind::State,
            Kind::Command,
            Kind::Error,
            Kind::Estimate,
            Kind::Measurement,
            Kind::Clock,
            Kind::Event,
            Kind::Separation,
            Kind::Log,
            Kind::Tf,
            Kind::Pose,
            Kind::Scene,
        ] {
            let (name, data) = kind.schema().unwrap();
            assert!(name.starts_with("flotilla.v1.") || name.starts_with("foxglove."), "{name}");
            assert!(!data.is_empty(), "{name}");
        }
    }

    #[test]
    fn robot_ids() {
        assert!(check_robot_id("f1").is_ok());
        assert!(check_robot_id("leader_2-b").is_ok());
        assert!(check_robot_id("").is_err());
        assert!(check_robot_id("a/b").is_err());
        assert!(check_robot_id("world").is_err());
        assert!(check_robot_id(&"x".repeat(65)).is_err());
    }
}
