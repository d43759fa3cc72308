//! The distributed fleet's shared runtime: every role (plant, leader, follower) is its own
//! Zenoh peer, and this crate holds what they share so each binary stays thin.
//!
//! - [`keys`]: the key expressions, the fleet's public API;
//! - [`args`]: the command-line shape every service shares (config file, `--connect`,
//!   `--listen`, scouting, environment overrides), validated before a session opens;
//! - [`wire`]: publishing and decoding `flotilla.v1` messages with their encoding and
//!   per-publisher sequence numbers;
//! - [`formation`]: the formation book, named shapes, and parsing of formation requests
//!   from selector parameters or JSON / protobuf payloads;
//! - [`plant`], [`leader`], [`follower`]: each role's run loop, called by its binary and
//!   by the tests;
//! - [`run_info`]: the run a fleet plays, as its plant describes it on `run`, checked by
//!   the recorder and the live analysis before they join;
//! - [`reconnect`]: a controller's session replaced when zenoh has left it without a link;
//! - [`memory`]: the allocator's settings that keep a long-running service's memory
//!   bounded through faults.

pub mod args;
pub mod child;
pub mod conductor;
pub mod follower;
pub mod formation;
pub mod keys;
pub mod leader;
pub mod memory;
pub mod plant;
pub mod presence;
pub mod reconnect;
pub mod recorder;
pub mod run_info;
pub mod security;
pub mod separation;
pub mod tick;
pub mod wire;

pub use args::{CommonArgs, RunArgs};
pub use keys::FleetKeys;
