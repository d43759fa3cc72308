//! The mathematics of Flotilla, with no I/O: no clock, no network, no files.
//!
//! Everything a formation-control experiment computes lives here, so that the in-process
//! Monte Carlo, the distributed services and the analysis tools all run the same code:
//!
//! - [`plant`]: the unicycle model (eq. 1 of Dai et al.), its integrators and input noise;
//! - [`actuator`]: the motors' limits (saturation, acceleration, refusal of non-finite
//!   commands) that the simulated plant applies to every command;
//! - [`formation`] and [`waypoint`]: the leader–waypoint–follower geometry (eq. 2) for a
//!   validated formation graph;
//! - [`control`]: the error posture (eq. 3) and the stable tracking law (eq. 5) in the
//!   paper's and Kanayama's forms, with curvature-preserving velocity limits;
//! - [`ekf`] and [`sensor`]: the EKF baseline and the measurements it corrects from;
//! - [`rng`]: seeded, splittable randomness, one stream per run, robot and purpose;
//! - [`stats`]: streaming RMS statistics and the two aggregations of Table 1;
//! - [`assignment`]: optimal robot-to-slot assignment (Hungarian method, CAPT costs);
//! - [`safety`]: separation queries and the unicycle barrier-certificate safety filter;
//! - [`shape`] and [`transition`]: the named shapes a formation switches to, and switches
//!   planned (followers matched to the new slots, each slot moved there smoothly);
//! - [`sim`]: one deterministic run of a whole fleet, tick by tick, and [`batch`]: several
//!   runs stepped together, four to a vector ([`lanes`]), each equal to its `sim` run bit
//!   for bit;
//! - [`trig`]: sine and cosine of our own, the same bits on every machine.
//!
//! Time is always passed in as a tick count and a step `dt`; randomness is always passed
//! in as a seeded stream. The same inputs give the same bits.

pub mod actuator;
pub mod angle;
pub mod assignment;
pub mod batch;
pub mod control;
pub mod ekf;
pub mod formation;
pub mod lanes;
pub mod layout;
pub mod path;
pub mod plant;
pub mod pose;
pub mod rng;
pub mod safety;
pub mod sensor;
pub mod shape;
pub mod sim;
pub mod stats;
pub mod transition;
pub mod trig;
pub mod waypoint;

pub use actuator::{ActuatorCounts, ActuatorLimits, ActuatorOutcome, Saturation};
pub use angle::wrap_angle;
pub use control::{ErrorPosture, Gains, StableTracking, TrackingLaw, VelocityLimits};
pub use formation::{FollowerSlot, Formation, FormationError, FormationSpec, RobotId};
pub use plant::{InputNoise, Integrator, NoiseScaling};
pub use pose::{Pose, Velocity};
pub use waypoint::ReferenceVelocity;
