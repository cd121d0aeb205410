//! The `[gate]` section: the confidence gate (§4.2).

use super::*;

/// `[gate]`: the confidence gate (§4.2).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct GateSection {
    /// Run the gate stage (needs the matcher).
    #[serde(default = "d_true")]
    pub enabled: bool,
    /// Accept a match whose probability of being right (the part's classifier over all the
    /// evidence) is at least this, 0–1.
    #[serde(default = "d_accept_p")]
    pub accept_probability: f64,
    /// The prior probability that a person's answer to an intervention is right, 0–0.999: a
    /// refinement that stayed near their pose is judged with it instead of the calibration's
    /// base rate.
    #[serde(default = "d_operator_prior")]
    pub operator_prior: f64,
    /// Refuse a match outright with more than this fraction of the model filtered out
    /// (hidden, facing away or seen edge-on), 0–1.
    #[serde(default = "d_gate_filtered")]
    pub max_filtered: f64,
    /// Folder of the per-part calibration files (relative to this file's folder).
    #[serde(default = "d_calibration_dir")]
    pub calibration_dir: String,
    /// Part type whose planar faces give the ideal signature (like the paper's calibration
    /// block); "" = each part's own faces.
    #[serde(default)]
    pub calibration_object: String,
    /// A detection set older than this (from capture) when the gate gets to it is shed, ms.
    #[serde(default = "d_budget")]
    pub budget_ms: f64,
    /// Disk the cell may fill with labelled frames for `pickcell calibrate --from-journal`
    /// (frames of singulated picks and of operator-confirmed poses), MB; the oldest go first.
    /// 0 keeps none.
    #[serde(default = "d_keep_examples")]
    pub keep_examples_mb: f64,
}
fn d_keep_examples() -> f64 {
    1000.0
}
fn d_accept_p() -> f64 {
    0.7
}
fn d_operator_prior() -> f64 {
    0.9
}
fn d_gate_filtered() -> f64 {
    0.97
}
fn d_calibration_dir() -> String {
    "calibration".into()
}
impl Default for GateSection {
    fn default() -> Self {
        Self {
            enabled: true,
            accept_probability: d_accept_p(),
            operator_prior: d_operator_prior(),
            max_filtered: d_gate_filtered(),
            calibration_dir: d_calibration_dir(),
            calibration_object: String::new(),
            budget_ms: d_budget(),
            keep_examples_mb: d_keep_examples(),
        }
    }
}
