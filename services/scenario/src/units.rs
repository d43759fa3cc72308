//! Numbers that carry their constraint, checked while the TOML is read so that an error
//! points at the offending value's line.

use serde::{Deserialize, Serialize};

macro_rules! constrained {
    ($(#[$doc:meta])* $name:ident, $ok:expr, $what:literal) => {
        $(#[$doc])*
        #[derive(Debug, Clone, Copy, PartialEq, PartialOrd, Serialize, Deserialize)]
        #[serde(try_from = "f64", into = "f64")]
        pub struct $name(f64);

        impl $name {
            /// The value, after its check passed.
            #[must_use]
            pub fn get(self) -> f64 {
                self.0
            }

            /// Checks `value`.
            pub fn new(value: f64) -> Result<Self, String> {
                let ok: fn(f64) -> bool = $ok;
                if ok(value) { Ok(Self(value)) } else { Err(format!(concat!("expected ", $what, ", got {}"), value)) }
            }
        }

        impl TryFrom<f64> for $name {
            type Error = String;
            fn try_from(value: f64) -> Result<Self, String> {
                Self::new(value)
            }
        }

        impl From<$name> for f64 {
            fn from(value: $name) -> f64 {
                value.0
            }
        }
    };
}

constrained!(
    /// A finite number.
    Finite, |v| v.is_finite(), "a finite number"
);
constrained!(
    /// A finite number greater than zero.
    Positive, |v| v.is_finite() && v > 0.0, "a finite number greater than 0"
);
constrained!(
    /// A finite number, zero or more.
    NonNegative, |v| v.is_finite() && v >= 0.0, "a finite number, 0 or more"
);
