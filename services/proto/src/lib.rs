//! Flotilla's wire contract: the `flotilla.v1` protobuf messages and everything needed to
//! put core values on the wire and take them off again.
//!
//! - [`v1`]: the generated message types, compiled from `proto/flotilla/v1/*.proto` at
//!   build time with protox and prost (no system `protoc`). They stay at the edge: services
//!   convert to core types as soon as a message arrives.
//! - [`convert`]: `From<core> for proto` and `TryFrom<proto> for core` for every message,
//!   the only place where the two meet. A missing field, an `UNSPECIFIED` or unknown enum,
//!   a non-finite number, a bad robot id or an invalid formation is a [`WireError`] naming
//!   the message and field.
//! - [`model`]: the few domain types the wire needs and the core has not: stamps
//!   ([`Stamp`], [`Stamped`]), the plant's clock ([`ClockTick`]), follower settings,
//!   tracking error samples and Table 1 rows.
//! - [`codec`]: the one encode/decode entry point ([`encode`], [`decode`]) and, per message,
//!   its full name and the Zenoh encoding string ([`WireMessage`]).
//! - [`event`]: fleet events ([`v1::FleetEvent`]) in plain words.
//! - [`descriptor`]: the embedded `FileDescriptorSet` ([`FILE_DESCRIPTOR_SET`]) and the
//!   self-contained set for each message ([`descriptor_set_for`]), ready for MCAP schemas.
//!
//! Messages by direction of travel: the plant publishes [`v1::RobotState`], a
//! [`v1::Measurement`] for each EKF follower and, once every state of the tick is out,
//! [`v1::Clock`]; controllers publish [`v1::VelocityCommand`], [`v1::Estimate`] and
//! [`v1::TrackingErrorSample`]; the configuration side sends [`v1::Formation`]; analysis
//! produces [`v1::ScenarioSummary`].
//!
//! ```
//! use flotilla_core::{Pose, Velocity, sim::RobotState};
//! use flotilla_proto::{Stamp, Stamped, WireMessage, decode, encode, v1};
//!
//! let state = Stamped::new(
//!     Stamp::new("f1".into(), 7, 7, std::time::Duration::from_millis(70)),
//!     RobotState { pose: Pose::new(1.0, 2.0, 0.5), velocity: Velocity::new(0.3, 0.0) },
//! );
//! let bytes = encode(&v1::RobotState::from(state.clone()));
//! assert_eq!(v1::RobotState::ENCODING, "application/protobuf;flotilla.v1.RobotState");
//! let back: Stamped<RobotState> = decode::<v1::RobotState>(&bytes)?.try_into()?;
//! assert_eq!(back, state);
//! # Ok::<(), flotilla_proto::WireError>(())
//! ```

pub mod codec;
pub mod convert;
pub mod descriptor;
pub mod error;
pub mod event;
pub mod model;

/// The generated `flotilla.v1` messages. Field comments carry the units; see
/// `proto/flotilla/v1/` for the source.
#[allow(missing_docs, clippy::all, clippy::pedantic, rustdoc::all)]
pub mod v1 {
    include!(concat!(env!("OUT_DIR"), "/flotilla.v1.rs"));
}

pub use codec::{WireMessage, decode, encode};
pub use descriptor::{FILE_DESCRIPTOR_SET, descriptor_set_for};
pub use error::WireError;
pub use model::{
    Aggregation, ClockMode, ClockTick, FollowerSettings, FormationSettings, Method, ScenarioResults, Stamp,
    Stamped, Table1Entry, TrackingError, WorldError,
};
