//! The `[gripper]` section: the parallel-jaw gripper (§5).

use super::*;

/// `[gripper]`: the parallel-jaw gripper (§5).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct GripperSection {
    /// Largest opening between the pads, mm.
    #[serde(default = "d_open")]
    pub max_opening_mm: f64,
    /// Finger length along the approach axis, mm.
    #[serde(default = "d_flen")]
    pub finger_length_mm: f64,
    /// Finger (and pad) width, mm.
    #[serde(default = "d_fwid")]
    pub finger_width_mm: f64,
    /// Finger thickness along the closing axis, mm.
    #[serde(default = "d_fthk")]
    pub finger_thickness_mm: f64,
    /// Pad length at the finger tip, mm.
    #[serde(default = "d_pad")]
    pub pad_length_mm: f64,
    /// Palm size (along the closing axis, across, along the approach), mm.
    #[serde(default = "d_palm")]
    pub palm_mm: [f64; 3],
    /// Coulomb friction coefficient between pads and parts.
    #[serde(default = "d_friction")]
    pub friction: f64,
    /// Finger opening while approaching: "wide" (fully open, as the paper does: a position
    /// error then does not put a finger on the part) or "tight" (the grasp width plus 10 mm a
    /// side: fits between close neighbours).
    #[serde(default = "d_approach")]
    pub approach: String,
}
impl GripperSection {
    /// The gripper this section describes, in metres (the planner plans with it and the
    /// simulated arm picks with it: one geometry for both).
    pub fn gripper(&self) -> domain::gripper::Gripper {
        domain::gripper::Gripper {
            max_opening_m: self.max_opening_mm * 1e-3,
            finger_length_m: self.finger_length_mm * 1e-3,
            finger_width_m: self.finger_width_mm * 1e-3,
            finger_thickness_m: self.finger_thickness_mm * 1e-3,
            pad_length_m: self.pad_length_mm * 1e-3,
            palm_m: self.palm_mm.map(|v| v * 1e-3),
        }
    }
}
fn d_approach() -> String {
    "tight".into()
}
fn d_open() -> f64 {
    85.0
}
fn d_flen() -> f64 {
    50.0
}
fn d_fwid() -> f64 {
    20.0
}
fn d_fthk() -> f64 {
    8.0
}
fn d_pad() -> f64 {
    20.0
}
fn d_palm() -> [f64; 3] {
    [120.0, 40.0, 40.0]
}
fn d_friction() -> f64 {
    0.5
}
impl Default for GripperSection {
    fn default() -> Self {
        Self {
            max_opening_mm: d_open(),
            finger_length_mm: d_flen(),
            finger_width_mm: d_fwid(),
            finger_thickness_mm: d_fthk(),
            pad_length_mm: d_pad(),
            palm_mm: d_palm(),
            friction: d_friction(),
            approach: d_approach(),
        }
    }
}
