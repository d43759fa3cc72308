//! Why a PKI operation failed.

use std::io;
use std::path::PathBuf;

use thiserror::Error;

use crate::{Identity, Role};

/// Why a PKI operation failed. Every message is complete on its own: an OS or rcgen cause
/// is told in the message and is therefore not also a `source()` (a caller printing the
/// chain names it once).
#[derive(Debug, Error)]
#[non_exhaustive]
pub enum PkiError {
    /// The fleet name is not 1–64 characters from `[A-Za-z0-9_-]`.
    #[error("fleet name `{0}` is invalid: use 1-64 characters from [A-Za-z0-9_-]")]
    BadFleet(String),
    /// No such role.
    #[error(
        "unknown role `{0}`: the roles are plant, leader, follower, followers, recorder, analysis, operator"
    )]
    UnknownRole(String),
    /// An identity not written `ROLE/ID`.
    #[error("identity `{0}` is not ROLE/ID (e.g. follower/f1, plant/plant)")]
    BadIdentity(String),
    /// An id that is not 1–64 characters from `[A-Za-z0-9_-]`.
    #[error("{role} id `{id}` is invalid: use 1-64 characters from [A-Za-z0-9_-]")]
    BadId {
        /// The role.
        role: Role,
        /// The id given.
        id: String,
    },
    /// A role with a fixed id given another one.
    #[error("the {role} identity is {role}/{expected}, not {role}/{id}")]
    FixedId {
        /// The role.
        role: Role,
        /// Its one id.
        expected: &'static str,
        /// The id given.
        id: String,
    },
    /// An identity given twice.
    #[error("identity {0} is given twice")]
    Duplicate(Identity),
    /// Nothing to issue.
    #[error("no identities to issue")]
    NoIdentities,
    /// The scenario's formation does not validate.
    #[error("the scenario's formation is invalid: {0}")]
    Scenario(String),
    /// A validity out of range.
    #[error("a validity of {days} days is out of range: give 1 to {max} days")]
    BadValidity {
        /// The days given.
        days: u32,
        /// The most allowed.
        max: u32,
    },
    /// `not_before` is before 1970 or too far ahead to encode.
    #[error("the certificates' start time is out of range")]
    BadStart,
    /// The folder already holds a fleet CA, and `force` was not given.
    #[error(
        "{} already holds a fleet PKI ({file} is there): not replaced; give --force to replace the CA and every \
         certificate of the fleet",
        .dir.display()
    )]
    CaExists {
        /// The folder.
        dir: PathBuf,
        /// The file found.
        file: &'static str,
    },
    /// The folder holds no fleet CA.
    #[error("no fleet PKI in {}: {file} is missing (make one with `flotilla pki init`)", .dir.display())]
    MissingCa {
        /// The folder.
        dir: PathBuf,
        /// The file missing.
        file: &'static str,
    },
    /// An identity the manifest does not hold, and `add` was not given.
    #[error(
        "identity {identity} is not in {} (it holds {known}); to issue a new identity, such as a new robot, \
         give --add",
        .manifest.display()
    )]
    UnknownIdentity {
        /// The identity asked for.
        identity: Identity,
        /// The manifest.
        manifest: PathBuf,
        /// The identities it holds, comma-separated.
        known: String,
    },
    /// The CA is no longer valid at `not_before`.
    #[error("the fleet CA expired on {0}: make a new PKI with `flotilla pki init --force`")]
    CaExpired(String),
    /// A file of the PKI is not what it should be.
    #[error("{}: {reason}", .path.display())]
    BadFile {
        /// The file.
        path: PathBuf,
        /// What is wrong.
        reason: String,
    },
    /// A file or folder could not be read, created or written.
    #[error("cannot {action} {}: {cause}", .path.display())]
    Io {
        /// What was tried: `create the folder`, `write`, `read`, …
        action: &'static str,
        /// The file or folder.
        path: PathBuf,
        /// The OS's reason (in the message, not a `source()`).
        cause: io::Error,
    },
    /// rcgen could not make a key or certificate.
    #[error("cannot make {what}: {cause}")]
    Certificate {
        /// Which key or certificate.
        what: String,
        /// rcgen's reason (in the message, not a `source()`).
        cause: rcgen::Error,
    },
}
