//! Why bytes or a message could not become a core value. Every variant names the fully
//! qualified message (`flotilla.v1.RobotState`) and, where there is one, the field.

use flotilla_core::FormationError;
use flotilla_core::control::ControlConfigError;
use thiserror::Error;

/// A message that could not be decoded or converted to core types.
#[derive(Debug, Clone, PartialEq, Error)]
pub enum WireError {
    /// The bytes are not a valid encoding of the message.
    #[error("cannot decode {message}: {source}")]
    Decode {
        /// The message that was expected.
        message: &'static str,
        /// What prost found wrong.
        #[source]
        source: prost::DecodeError,
    },
    /// A message-typed field is absent.
    #[error("{message}.{field} is missing")]
    MissingField {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
    },
    /// A number is NaN or infinite where only finite values make sense.
    #[error("{message}.{field} must be finite, got {value}")]
    NonFinite {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// The offending value.
        value: f64,
    },
    /// An enum field holds a number the schema does not define.
    #[error("{message}.{field} has unknown enum value {value}")]
    UnknownEnum {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// The raw value.
        value: i32,
    },
    /// An enum field was left at its `UNSPECIFIED` (zero) value.
    #[error("{message}.{field} is unspecified")]
    UnspecifiedEnum {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
    },
    /// A repeated field has the wrong number of elements.
    #[error("{message}.{field} must have {expected} elements, got {actual}")]
    WrongLength {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// The required length.
        expected: usize,
        /// The length received.
        actual: usize,
    },
    /// A robot id is empty or has characters that cannot appear in a key expression.
    #[error("{message}.{field} `{id}` is not a valid robot id: use 1–64 characters from [A-Za-z0-9_-]")]
    InvalidRobotId {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// The offending id.
        id: String,
    },
    /// A value is present and well-formed but outside what the field allows.
    #[error("{message}.{field} is invalid: {reason}")]
    InvalidValue {
        /// The message holding the field.
        message: &'static str,
        /// The field.
        field: &'static str,
        /// What is wrong.
        reason: String,
    },
    /// Tracking gains or velocity limits the controller rejects.
    #[error("{message} has an invalid controller configuration: {source}")]
    Control {
        /// The message holding the configuration.
        message: &'static str,
        /// The core's reason.
        #[source]
        source: ControlConfigError,
    },
    /// The formation graph is invalid (a cycle, an unknown leader, a duplicate, …).
    #[error("{message} is not a valid formation: {source}")]
    Formation {
        /// The message holding the formation.
        message: &'static str,
        /// The core's reason.
        #[source]
        source: FormationError,
    },
}
