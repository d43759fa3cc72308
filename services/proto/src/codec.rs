//! The one encode/decode entry point, and what each message is called on the wire.
//!
//! Services encode with [`encode`], decode with [`decode`] and label Zenoh samples with
//! [`WireMessage::ENCODING`] (`application/protobuf;flotilla.v1.RobotState`), which is
//! what `zenoh::bytes::Encoding::APPLICATION_PROTOBUF.with_schema(FULL_NAME)` produces.

use crate::error::WireError;
use crate::v1;

/// A `flotilla.v1` message that can travel on its own.
pub trait WireMessage: prost::Message + Default {
    /// Fully qualified protobuf name, e.g. `flotilla.v1.RobotState`: the MCAP schema name.
    const FULL_NAME: &'static str;
    /// The Zenoh encoding string: `application/protobuf;` followed by [`Self::FULL_NAME`].
    const ENCODING: &'static str;

    /// The Zenoh encoding string, owned (for APIs that take a `String`).
    #[must_use]
    fn encoding() -> String {
        Self::ENCODING.to_owned()
    }

    /// A `FileDescriptorSet` holding this message's file and every transitive import: the
    /// data of an MCAP schema record whose name is [`Self::FULL_NAME`].
    #[must_use]
    fn descriptor_set() -> &'static [u8] {
        // Every message of `MESSAGE_NAMES` has its own set (tested); the full set is a
        // valid, merely larger, fallback.
        crate::descriptor::descriptor_set_for(Self::FULL_NAME).unwrap_or(crate::FILE_DESCRIPTOR_SET)
    }
}

macro_rules! wire_messages {
    ($($ty:ident),* $(,)?) => {
        $(
            impl WireMessage for v1::$ty {
                const FULL_NAME: &'static str = concat!("flotilla.v1.", stringify!($ty));
                const ENCODING: &'static str =
                    concat!("application/protobuf;flotilla.v1.", stringify!($ty));
            }
        )*

        /// Full names of every `flotilla.v1` message, sorted.
        pub const MESSAGE_NAMES: &[&str] = &[$(concat!("flotilla.v1.", stringify!($ty))),*];
    };
}

// Sorted by name (a test checks it, and that the list matches the descriptor set).
wire_messages!(
    Clock,
    ClosePair,
    ErrorPosture,
    Estimate,
    FleetEvent,
    FleetState,
    FollowerSpec,
    Formation,
    Measurement,
    Pose2D,
    RangeBearing,
    RecorderAck,
    RobotState,
    ScenarioSummary,
    Separation,
    SlotTransition,
    Table1Row,
    TrackingErrorSample,
    TrackingGains,
    Velocity2D,
    VelocityCommand,
    VelocityLimits,
    WorldError,
);

/// The protobuf encoding of `message`.
#[must_use]
pub fn encode<M: WireMessage>(message: &M) -> Vec<u8> {
    message.encode_to_vec()
}

/// Decodes a `M` from `bytes`. Only the protobuf framing is checked here; convert the
/// result with `TryFrom` to check its contents.
pub fn decode<M: WireMessage>(bytes: &[u8]) -> Result<M, WireError> {
    M::decode(bytes).map_err(|source| WireError::Decode { message: M::FULL_NAME, source })
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn names_and_encodings() {
        assert_eq!(v1::RobotState::FULL_NAME, "flotilla.v1.RobotState");
        assert_eq!(v1::RobotState::ENCODING, "application/protobuf;flotilla.v1.RobotState");
        assert_eq!(v1::Table1Row::encoding(), "application/protobuf;flotilla.v1.Table1Row");
        // prost's own idea of the name agrees with ours.
        assert_eq!(<v1::Estimate as prost::Name>::full_name(), v1::Estimate::FULL_NAME);
        assert_eq!(<v1::Measurement as prost::Name>::full_name(), v1::Measurement::FULL_NAME);
        assert_eq!(<v1::Clock as prost::Name>::full_name(), v1::Clock::FULL_NAME);
        assert_eq!(v1::Clock::ENCODING, "application/protobuf;flotilla.v1.Clock");
        assert_eq!(v1::Measurement::ENCODING, "application/protobuf;flotilla.v1.Measurement");
        assert!(MESSAGE_NAMES.windows(2).all(|w| w[0] < w[1]), "{MESSAGE_NAMES:?}");
    }

    #[test]
    fn decode_errors_name_the_message() {
        // Field 5 (pose) announced as length-delimited with 10 bytes, none present.
        let err = decode::<v1::RobotState>(&[0x2a, 0x0a]).unwrap_err();
        assert!(matches!(err, WireError::Decode { message: "flotilla.v1.RobotState", .. }), "{err}");
        assert!(err.to_string().starts_with("cannot decode flotilla.v1.RobotState"), "{err}");
    }

    #[test]
    fn empty_bytes_decode_to_defaults() {
        assert_eq!(decode::<v1::Pose2D>(&[]).unwrap(), v1::Pose2D::default());
    }
}
