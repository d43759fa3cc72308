//! What a sample becomes on Foxglove's channels: the sample itself on its flotilla topic,
//! and the Foxglove-native messages derived from it (`/tf` and `/robot/<id>/pose` for a
//! state, `/scene` on every few clocks, `/log` for an event; nothing for a separation, which
//! Foxglove plots as it is).
//!
//! The same [`Feed`] drives the MCAP [`crate::Recorder`] and a live view (a Foxglove
//! WebSocket server), so a file and a live fleet show the same channels, schemas and
//! messages, and the shipped Foxglove layout works for both.

use std::borrow::Cow;
use std::collections::BTreeMap;

use foxglove::Encode;

use crate::channels::{Kind, PROTOBUF, check_robot_id};
use crate::error::RecordError;
use crate::recorder::Sample;
use crate::scene::{self, FleetScene};

/// One message on its channel, borrowed for the length of a [`Feed::messages`] callback.
#[derive(Debug, Clone, Copy)]
pub struct FeedMessage<'a> {
    kind: Kind,
    robot: &'a str,
    /// The flotilla sequence number of a sample (checked for gaps by a recorder); `None`
    /// for a derived message, numbered by its channel.
    pub sequence: Option<u64>,
    /// Log time, Unix-epoch nanoseconds.
    pub log_time: u64,
    /// The message, protobuf-encoded.
    pub data: &'a [u8],
}

impl FeedMessage<'_> {
    /// Its topic: `/robot/<id>/state`, …, `/tf`, `/scene`.
    #[must_use]
    pub fn topic(&self) -> String {
        self.kind.topic(self.robot)
    }

    /// Whether its channel numbers messages with flotilla sequence numbers (to count gaps).
    #[must_use]
    pub fn sequenced(&self) -> bool {
        self.sequence.is_some() && self.kind.sequenced()
    }

    /// Its channel's schema: name and data (an encoded, self-contained
    /// `FileDescriptorSet`), encoding [`MESSAGE_ENCODING`].
    pub fn schema(&self) -> Result<(&'static str, Cow<'static, [u8]>), RecordError> {
        self.kind.schema()
    }

    /// Its channel's metadata: `robot_id` on the per-robot topics.
    #[must_use]
    pub fn channel_metadata(&self) -> BTreeMap<String, String> {
        let mut metadata = BTreeMap::new();
        if self.kind.per_robot() {
            metadata.insert("robot_id".to_owned(), self.robot.to_owned());
        }
        metadata
    }
}

/// The message and schema encoding of every channel.
pub const MESSAGE_ENCODING: &str = PROTOBUF;

/// Checks what a channel needs of a sample before anything of it is written: a robot id
/// that can be a topic segment and a frame, and a valid simulated time, returned in
/// nanoseconds.
pub fn check_sample(sample: &Sample<'_>) -> Result<u64, RecordError> {
    let invalid = |reason: String| RecordError::InvalidSample { topic: sample.topic(), reason };
    if sample.kind().per_robot() {
        check_robot_id(sample.robot_id()).map_err(invalid)?;
    }
    sample.sim_time_ns().map_err(invalid)
}

/// Turns samples into channel messages, keeping what the derived ones need (the scene's
/// robots, waypoints and trails).
#[derive(Debug)]
pub struct Feed {
    scene: FleetScene,
    scene_every_ticks: u64,
    sample: Vec<u8>,
    derived: Vec<u8>,
}

impl Feed {
    /// A feed that writes a `/scene` update on every clock whose tick is a multiple of
    /// `scene_every_ticks` (and on the last; 0: no scene), with `trail_points` positions in
    /// each robot's trail.
    #[must_use]
    pub fn new(scene_every_ticks: u64, trail_points: usize) -> Self {
        Self {
            scene: FleetScene::new(trail_points),
            scene_every_ticks,
            sample: Vec::new(),
            derived: Vec::new(),
        }
    }

    /// Passes `out` every message `sample` becomes at log time `time`, in order: the
    /// sample, then what is derived from it. The sample must have passed
    /// [`check_sample`]. The first error of `out` stops it and is returned.
    pub fn messages(
        &mut self,
        sample: Sample<'_>,
        time: u64,
        mut out: impl FnMut(FeedMessage<'_>) -> Result<(), RecordError>,
    ) -> Result<(), RecordError> {
        let robot = sample.robot_id();
        self.sample.clear();
        sample.encode_into(&mut self.sample);
        out(FeedMessage {
            kind: sample.kind(),
            robot,
            sequence: Some(sample.sequence()),
            log_time: time,
            data: &self.sample,
        })?;
        let mut derived = |kind: Kind, robot: &str, message: &dyn Fn(&mut Vec<u8>) -> Result<(), String>| {
            self.derived.clear();
            message(&mut self.derived).map_err(|reason| RecordError::Encode {
                schema: kind.schema().map(|(name, _)| name).unwrap_or("foxglove"),
                topic: kind.topic(robot),
                reason,
            })?;
            out(FeedMessage { kind, robot, sequence: None, log_time: time, data: &self.derived })
        };
        match sample {
            Sample::State(state) => {
                self.scene.observe_state(state);
                derived(Kind::Tf, "", &|buf| encode(&scene::transforms(state, time), buf))?;
                derived(Kind::Pose, robot, &|buf| encode(&scene::pose_in_frame(state, time), buf))?;
            }
            Sample::Error(error) => self.scene.observe_error(error),
            Sample::Clock(clock) => {
                let every = self.scene_every_ticks;
                if every > 0 && (clock.tick % every == 0 || clock.finished) {
                    let update = self.scene.update(time);
                    derived(Kind::Scene, "", &|buf| encode(&update, buf))?;
                }
            }
            // Events also go to Foxglove's Log panel, in plain words.
            Sample::Event(event) => {
                derived(Kind::Log, "", &|buf| encode(&scene::log_entry(event, time), buf))?
            }
            // The separation is plotted as it is (`/fleet/separation.min_distance`).
            Sample::Command(_) | Sample::Estimate(_) | Sample::Measurement(_) | Sample::Separation(_) => {}
        }
        Ok(())
    }
}

fn encode<M: Encode>(message: &M, buf: &mut Vec<u8>) -> Result<(), String> {
    message.encode(buf).map_err(|e| e.to_string())
}

#[cfg(test)]
mod tests {
    use super::*;
    use flotilla_proto::v1;

    fn at(ns: i32) -> Option<prost_types::Duration> {
        Some(prost_types::Duration { seconds: 0, nanos: ns })
    }

    #[test]
    fn a_state_becomes_itself_a_transform_and_a_pose() {
        let mut feed = Feed::new(10, 5);
        let state = v1::RobotState {
            robot_id: "f1".into(),
            sequence: 7,
            sim_time: at(10_000_000),
            pose: Some(v1::Pose2D { x: 1.0, y: 2.0, theta: 0.5 }),
            ..v1::RobotState::default()
        };
        let mut seen = Vec::new();
        feed.messages(Sample::State(&state), 42, |m| {
            seen.push((m.topic(), m.sequence, m.log_time, m.sequenced(), m.channel_metadata()));
            Ok(())
        })
        .unwrap();
        let topics: Vec<_> = seen.iter().map(|s| s.0.as_str()).collect();
        assert_eq!(topics, ["/robot/f1/state", "/tf", "/robot/f1/pose"]);
        assert_eq!(seen[0].1, Some(7));
        assert!(seen[0].3 && !seen[1].3);
        assert!(seen.iter().all(|s| s.2 == 42));
        assert_eq!(seen[2].4.get("robot_id").map(String::as_str), Some("f1"));
        assert!(seen[1].4.is_empty());
    }

    #[test]
    fn a_scene_comes_on_every_tenth_clock_and_the_last() {
        let mut feed = Feed::new(10, 5);
        let mut scenes = Vec::new();
        for tick in [1, 10, 11, 13] {
            let clock = v1::Clock { tick, finished: tick == 13, sim_time: at(0), ..v1::Clock::default() };
            feed.messages(Sample::Clock(&clock), tick, |m| {
                if m.topic() == "/scene" {
                    scenes.push(m.log_time);
                }
                Ok(())
            })
            .unwrap();
        }
        assert_eq!(scenes, [10, 13]);
    }

    #[test]
    fn a_sample_without_time_or_with_a_bad_id_is_refused() {
        let no_time = v1::VelocityCommand { robot_id: "f1".into(), ..v1::VelocityCommand::default() };
        assert!(check_sample(&Sample::Command(&no_time)).unwrap_err().is_sample_error());
        let bad_id =
            v1::VelocityCommand { robot_id: "a/b".into(), sim_time: at(5), ..v1::VelocityCommand::default() };
        assert!(check_sample(&Sample::Command(&bad_id)).unwrap_err().to_string().contains("a/b"));
        let good =
            v1::VelocityCommand { robot_id: "f1".into(), sim_time: at(5), ..v1::VelocityCommand::default() };
        assert_eq!(check_sample(&Sample::Command(&good)).unwrap(), 5);
    }

    #[test]
    fn a_separation_is_itself_and_nothing_more_on_a_fleet_channel() {
        let mut feed = Feed::new(1, 5);
        let separation = v1::Separation {
            tick: 3,
            sequence: 3,
            sim_time: at(30_000_000),
            min_distance: 0.08,
            robot_a: "f1".into(),
            robot_b: "f2".into(),
            pairs_below: 1,
            radius: 0.05,
            close_pairs: vec![v1::ClosePair { robot_a: "f1".into(), robot_b: "f2".into(), distance: 0.08 }],
        };
        let sample = Sample::Separation(&separation);
        assert_eq!(check_sample(&sample).unwrap(), 30_000_000);
        let mut seen = Vec::new();
        feed.messages(sample, 7, |m| {
            seen.push((m.topic(), m.sequence, m.sequenced(), m.channel_metadata(), m.schema().unwrap().0));
            Ok(())
        })
        .unwrap();
        assert_eq!(seen.len(), 1, "no derived messages");
        let (topic, sequence, sequenced, metadata, schema) = &seen[0];
        assert_eq!((topic.as_str(), *sequence, *sequenced), ("/fleet/separation", Some(3), true));
        assert!(metadata.is_empty(), "not a robot's channel");
        assert_eq!(*schema, "flotilla.v1.Separation");
    }

    #[test]
    fn an_error_from_the_output_stops_the_feed() {
        let mut feed = Feed::new(10, 5);
        let state = v1::RobotState { robot_id: "f1".into(), sim_time: at(0), ..v1::RobotState::default() };
        let mut calls = 0;
        let result = feed.messages(Sample::State(&state), 0, |_| {
            calls += 1;
            Err(RecordError::MissingSchema("stop".into()))
        });
        assert!(result.is_err());
        assert_eq!(calls, 1);
    }
}
