//! The `[operator]` section: who answers human-intervention requests (§7).

use super::*;

/// `[operator]`: who answers human-intervention requests (§7).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OperatorSection {
    /// "sim" (the simulated operator: true pose plus noise, after a delay) or "none" (requests
    /// wait for an external operator client).
    #[serde(default = "d_op_kind")]
    pub kind: String,
    /// How long the simulated operator takes to answer, ms.
    #[serde(default = "d_op_delay")]
    pub delay_ms: f64,
    /// Position noise (1 σ per axis) of the simulated operator's answer, mm.
    #[serde(default = "d_op_noise")]
    pub noise_mm: f64,
    /// Orientation noise (1 σ per axis), degrees.
    #[serde(default = "d_op_noise")]
    pub noise_deg: f64,
    /// Seed of the simulated operator's noise.
    #[serde(default = "d_op_seed")]
    pub seed: u64,
    /// How long the supervisor waits for an answer before it randomizes the bin instead, ms.
    #[serde(default = "d_op_timeout")]
    pub timeout_ms: f64,
}
fn d_op_kind() -> String {
    "sim".into()
}
fn d_op_delay() -> f64 {
    500.0
}
fn d_op_noise() -> f64 {
    1.0
}
fn d_op_seed() -> u64 {
    1
}
fn d_op_timeout() -> f64 {
    120_000.0
}
impl Default for OperatorSection {
    fn default() -> Self {
        Self {
            kind: d_op_kind(),
            delay_ms: d_op_delay(),
            noise_mm: d_op_noise(),
            noise_deg: d_op_noise(),
            seed: d_op_seed(),
            timeout_ms: d_op_timeout(),
        }
    }
}
