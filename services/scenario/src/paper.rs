//! Table 1 of Dai et al. (2010): RMS tracking error, θ in degrees.

use crate::Method;

/// One row of the paper's Table 1.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PaperRow {
    /// The method.
    pub method: Method,
    /// Noise σ (the same on `v` in m/s and on `ω` in rad/s).
    pub sigma: f64,
    /// RMS x error, metres.
    pub x: f64,
    /// RMS y error, metres.
    pub y: f64,
    /// RMS θ error, degrees.
    pub theta_deg: f64,
}

/// The four rows, as printed.
pub const TABLE1: [PaperRow; 4] = [
    PaperRow { method: Method::StableTracking, sigma: 0.01, x: 2.0224e-4, y: 4.9353e-4, theta_deg: 0.0609 },
    PaperRow { method: Method::StableTracking, sigma: 0.1, x: 8.6353e-4, y: 0.0014, theta_deg: 0.0999 },
    PaperRow { method: Method::Ekf, sigma: 0.01, x: 5.2112e-4, y: 0.0011, theta_deg: 0.3223 },
    PaperRow { method: Method::Ekf, sigma: 0.1, x: 0.0039, y: 0.0041, theta_deg: 1.2222 },
];

/// The paper's row for a method at noise `(σ_v, σ_ω)`, if the paper has one (both σ equal
/// to 0.01 or 0.1, to 1e-9).
#[must_use]
pub fn row(method: Method, sigma_v: f64, sigma_omega: f64) -> Option<PaperRow> {
    TABLE1.iter().copied().find(|r| {
        r.method == method && (r.sigma - sigma_v).abs() < 1e-9 && (r.sigma - sigma_omega).abs() < 1e-9
    })
}
