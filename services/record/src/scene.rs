//! Foxglove-native messages derived from the samples, so that Foxglove's 3D panel shows the
//! fleet with no setup: a `world → <robot>` transform and a pose per robot state, and a
//! scene of bodies (the fleet leader in orange, followers in blue), each follower's
//! waypoint and a trail of every robot's recent positions.

use std::collections::{BTreeMap, BTreeSet, VecDeque};

use flotilla_proto::v1;
use foxglove::messages::{
    ArrowPrimitive, Color, CubePrimitive, FrameTransform, FrameTransforms, LinePrimitive, Point3, Pose,
    PoseInFrame, Quaternion, SceneEntity, SceneUpdate, SpherePrimitive, TextPrimitive, Timestamp, Vector3,
    line_primitive,
};

use crate::channels::WORLD_FRAME;

/// Body size of a drawn robot, metres (length, width, height): small differential-drive
/// robots, so formations of a few decimetres stay readable.
const BODY: (f64, f64, f64) = (0.10, 0.07, 0.04);
const LEADER: Color = Color { r: 1.0, g: 0.55, b: 0.0, a: 1.0 };
const FOLLOWER: Color = Color { r: 0.15, g: 0.45, b: 1.0, a: 1.0 };
const UNKNOWN: Color = Color { r: 0.6, g: 0.6, b: 0.6, a: 1.0 };
const WAYPOINT: Color = Color { r: 0.1, g: 0.8, b: 0.3, a: 0.9 };

/// A Foxglove timestamp for `ns` nanoseconds since the Unix epoch (seconds saturate in 2106).
pub(crate) fn timestamp(ns: u64) -> Timestamp {
    let sec = u32::try_from(ns / 1_000_000_000).unwrap_or(u32::MAX);
    // Always below 10^9, so it fits.
    let nsec = u32::try_from(ns % 1_000_000_000).unwrap_or(0);
    Timestamp::new(sec, nsec)
}

/// `/log` for one fleet event: Foxglove's Log panel shows what happened to the fleet.
pub(crate) fn log_entry(event: &v1::FleetEvent, time_ns: u64) -> foxglove::messages::Log {
    use foxglove::messages::log::Level;
    foxglove::messages::Log {
        timestamp: Some(timestamp(time_ns)),
        level: if event.is_warning() { Level::Warning } else { Level::Info } as i32,
        message: format!("tick {}: {}", event.tick, event.describe()),
        name: "plant".to_owned(),
        file: String::new(),
        line: 0,
    }
}

/// The rotation of heading `theta` about the z axis.
fn yaw(theta: f64) -> Quaternion {
    let half = theta / 2.0;
    Quaternion { x: 0.0, y: 0.0, z: half.sin(), w: half.cos() }
}

fn planar_pose(pose: &v1::Pose2D, z: f64) -> Pose {
    Pose { position: Some(Vector3 { x: pose.x, y: pose.y, z }), orientation: Some(yaw(pose.theta)) }
}

fn identity(z: f64) -> Pose {
    Pose { position: Some(Vector3 { x: 0.0, y: 0.0, z }), orientation: Some(yaw(0.0)) }
}

/// `/tf` for one robot state: the robot's frame in the world frame.
pub(crate) fn transforms(state: &v1::RobotState, time_ns: u64) -> FrameTransforms {
    let pose = state.pose.unwrap_or_default();
    FrameTransforms {
        transforms: vec![FrameTransform {
            timestamp: Some(timestamp(time_ns)),
            parent_frame_id: WORLD_FRAME.to_owned(),
            child_frame_id: state.robot_id.clone(),
            translation: Some(Vector3 { x: pose.x, y: pose.y, z: 0.0 }),
            rotation: Some(yaw(pose.theta)),
        }],
    }
}

/// `/robot/<id>/pose` for one robot state.
pub(crate) fn pose_in_frame(state: &v1::RobotState, time_ns: u64) -> PoseInFrame {
    PoseInFrame {
        timestamp: Some(timestamp(time_ns)),
        frame_id: WORLD_FRAME.to_owned(),
        pose: Some(planar_pose(&state.pose.unwrap_or_default(), 0.0)),
    }
}

#[derive(Debug, Default)]
struct RobotView {
    pose: Option<v1::Pose2D>,
    trail: VecDeque<Point3>,
    waypoint: Option<v1::Pose2D>,
}

/// What the scene needs to remember between samples.
#[derive(Debug)]
pub(crate) struct FleetScene {
    robots: BTreeMap<String, RobotView>,
    /// Robots that send error samples: followers.
    followers: BTreeSet<String>,
    /// Robots some follower follows.
    leaders: BTreeSet<String>,
    trail_points: usize,
}

impl FleetScene {
    /// An empty scene keeping `trail_points` positions per robot.
    pub(crate) fn new(trail_points: usize) -> Self {
        Self { robots: BTreeMap::new(), followers: BTreeSet::new(), leaders: BTreeSet::new(), trail_points }
    }

    /// Remembers a robot's latest pose.
    pub(crate) fn observe_state(&mut self, state: &v1::RobotState) {
        self.robots.entry(state.robot_id.clone()).or_default().pose = state.pose;
    }

    /// Remembers a follower's latest waypoint and whom it follows.
    pub(crate) fn observe_error(&mut self, error: &v1::TrackingErrorSample) {
        self.followers.insert(error.robot_id.clone());
        if !error.leader_id.is_empty() {
            self.leaders.insert(error.leader_id.clone());
        }
        self.robots.entry(error.robot_id.clone()).or_default().waypoint = error.waypoint;
    }

    fn colour(&self, robot: &str) -> Color {
        if self.followers.contains(robot) {
            FOLLOWER
        } else if self.leaders.contains(robot) {
            LEADER
        } else {
            UNKNOWN
        }
    }

    /// The scene now: extends each trail by the robot's current position, then draws
    /// every robot, waypoint and trail.
    pub(crate) fn update(&mut self, time_ns: u64) -> SceneUpdate {
        let stamp = Some(timestamp(time_ns));
        let mut entities = Vec::new();
        let colours: BTreeMap<String, Color> =
            self.robots.keys().map(|id| (id.clone(), self.colour(id))).collect();
        for (id, robot) in &mut self.robots {
            let colour = colours.get(id).copied().unwrap_or(UNKNOWN);
            if let Some(pose) = robot.pose {
                robot.trail.push_back(Point3 { x: pose.x, y: pose.y, z: 0.005 });
                while robot.trail.len() > self.trail_points {
                    robot.trail.pop_front();
                }
                let (length, width, height) = BODY;
                entities.push(SceneEntity {
                    timestamp: stamp,
                    frame_id: id.clone(),
                    id: format!("body/{id}"),
                    frame_locked: true,
                    cubes: vec![CubePrimitive {
                        pose: Some(identity(height / 2.0)),
                        size: Some(Vector3 { x: length, y: width, z: height }),
                        color: Some(colour),
                    }],
                    arrows: vec![ArrowPrimitive {
                        pose: Some(identity(height + 0.005)),
                        shaft_length: length * 0.6,
                        shaft_diameter: 0.01,
                        head_length: length * 0.3,
                        head_diameter: 0.025,
                        color: Some(Color { a: 1.0, ..colour }),
                    }],
                    texts: vec![TextPrimitive {
                        pose: Some(identity(height + 0.06)),
                        billboard: true,
                        font_size: 14.0,
                        scale_invariant: true,
                        color: Some(Color { r: 1.0, g: 1.0, b: 1.0, a: 1.0 }),
                        text: id.clone(),
                    }],
                    ..SceneEntity::default()
                });
            }
            if robot.trail.len() >= 2 {
                entities.push(SceneEntity {
                    timestamp: stamp,
                    frame_id: WORLD_FRAME.to_owned(),
                    id: format!("trail/{id}"),
                    lines: vec![LinePrimitive {
                        r#type: line_primitive::Type::LineStrip as i32,
                        pose: Some(identity(0.0)),
                        thickness: 0.008,
                        scale_invariant: false,
                        points: robot.trail.iter().copied().collect(),
                        color: Some(Color { a: 0.6, ..colour }),
                        ..LinePrimitive::default()
                    }],
                    ..SceneEntity::default()
                });
            }
            if let Some(waypoint) = robot.waypoint {
                entities.push(SceneEntity {
                    timestamp: stamp,
                    frame_id: WORLD_FRAME.to_owned(),
                    id: format!("waypoint/{id}"),
                    spheres: vec![SpherePrimitive {
                        pose: Some(planar_pose(&waypoint, 0.01)),
                        size: Some(Vector3 { x: 0.03, y: 0.03, z: 0.03 }),
                        color: Some(WAYPOINT),
                    }],
                    arrows: vec![ArrowPrimitive {
                        pose: Some(planar_pose(&waypoint, 0.01)),
                        shaft_length: 0.04,
                        shaft_diameter: 0.006,
                        head_length: 0.02,
                        head_diameter: 0.015,
                        color: Some(WAYPOINT),
                    }],
                    ..SceneEntity::default()
                });
            }
        }
        SceneUpdate { deletions: Vec::new(), entities }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn state(id: &str, x: f64, y: f64, theta: f64) -> v1::RobotState {
        v1::RobotState {
            robot_id: id.into(),
            pose: Some(v1::Pose2D { x, y, theta }),
            ..v1::RobotState::default()
        }
    }

    #[test]
    fn timestamps_split_seconds_and_nanoseconds() {
        let t = timestamp(1_700_000_000_123_456_789);
        assert_eq!((t.sec(), t.nsec()), (1_700_000_000, 123_456_789));
    }

    #[test]
    fn transform_puts_the_robot_in_the_world() {
        let tf = transforms(&state("f1", 1.0, 2.0, std::f64::consts::FRAC_PI_2), 5);
        let t = &tf.transforms[0];
        assert_eq!((t.parent_frame_id.as_str(), t.child_frame_id.as_str()), ("world", "f1"));
        let q = t.rotation.unwrap();
        assert!((q.z - (0.5f64).sqrt()).abs() < 1e-12 && (q.w - (0.5f64).sqrt()).abs() < 1e-12);
        let p = pose_in_frame(&state("f1", 1.0, 2.0, 0.0), 5);
        assert_eq!(p.frame_id, "world");
        assert_eq!(p.pose.unwrap().position.unwrap().x, 1.0);
    }

    #[test]
    fn scene_colours_roles_draws_waypoints_and_bounds_trails() {
        let mut scene = FleetScene::new(3);
        let error = v1::TrackingErrorSample {
            robot_id: "f1".into(),
            leader_id: "leader".into(),
            waypoint: Some(v1::Pose2D { x: 0.5, y: 0.0, theta: 0.0 }),
            ..v1::TrackingErrorSample::default()
        };
        scene.observe_error(&error);
        let mut update = SceneUpdate::default();
        for k in 0u32..5 {
            scene.observe_state(&state("leader", f64::from(k), 0.0, 0.0));
            scene.observe_state(&state("f1", f64::from(k) - 0.2, 0.0, 0.0));
            update = scene.update(u64::from(k));
        }
        let entity = |id: &str| update.entities.iter().find(|e| e.id == id).unwrap();
        assert_eq!(entity("body/leader").cubes[0].color, Some(LEADER));
        assert_eq!(entity("body/f1").cubes[0].color, Some(FOLLOWER));
        assert_eq!(entity("body/f1").frame_id, "f1");
        assert_eq!(entity("trail/leader").lines[0].points.len(), 3);
        assert_eq!(entity("trail/leader").lines[0].points[2].x, 4.0);
        assert_eq!(entity("waypoint/f1").frame_id, "world");
        assert!(update.entities.iter().all(|e| e.id != "waypoint/leader"));
    }
}
