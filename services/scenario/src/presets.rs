//! The scenarios shipped with Flotilla, embedded so `--preset NAME` works from any
//! directory. Their files live in `scenarios/` at the repository root.

use crate::{Scenario, ScenarioError, parse};

/// `(name, TOML text)` of every preset, sorted by name.
pub const PRESETS: &[(&str, &str)] = &[
    ("fleet-100", include_str!("../../../scenarios/fleet-100.toml")),
    ("fleet-1000", include_str!("../../../scenarios/fleet-1000.toml")),
    ("paper-fit", include_str!("../../../scenarios/paper-fit.toml")),
    ("paper-printed", include_str!("../../../scenarios/paper-printed.toml")),
    ("switches", include_str!("../../../scenarios/switches.toml")),
];

/// Names of the presets, sorted.
#[must_use]
pub fn names() -> Vec<&'static str> {
    PRESETS.iter().map(|(n, _)| *n).collect()
}

/// The TOML text of a preset.
#[must_use]
pub fn text(name: &str) -> Option<&'static str> {
    PRESETS.iter().find(|(n, _)| *n == name).map(|(_, t)| *t)
}

/// A preset, parsed. `None` for an unknown name.
pub fn load(name: &str) -> Option<Result<Scenario, ScenarioError>> {
    text(name).map(|t| parse(t, &format!("preset:{name}")))
}
