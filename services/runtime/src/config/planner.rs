//! The `[planner]` section: the singulation planner (§5).

use super::*;

/// `[planner]`: the singulation planner (§5).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct PlannerSection {
    /// Run the planner stage (needs the gate).
    #[serde(default = "d_true")]
    pub enabled: bool,
    /// Monte-Carlo trials per candidate plan.
    #[serde(default = "d_trials")]
    pub trials: u32,
    /// Release a plan only if its success probability is at least this (τ_s).
    #[serde(default = "d_tau")]
    pub success_threshold: f64,
    /// A clearance below this is a collision, mm.
    #[serde(default = "d_clearance")]
    pub clearance_mm: f64,
    /// Height of the initial approach and the extraction's end, mm above the bin floor.
    #[serde(default = "d_safe")]
    pub safe_height_mm: f64,
    /// Candidate plans per cycle (fewer if the budget runs out).
    #[serde(default = "d_cands")]
    pub candidates: u32,
    /// Seed of plan sampling and trials.
    #[serde(default = "d_plan_seed")]
    pub seed: u64,
    /// Worker threads for the trials.
    #[serde(default = "d_threads")]
    pub threads: u32,
    /// The planner stops at this much time after the verdict arrives, ms (anytime).
    #[serde(default = "d_plan_budget")]
    pub budget_ms: f64,
    /// A "no plan" with position σ at or below this asks to randomize the bin; above it, a
    /// person (Fig. 7), mm.
    #[serde(default = "d_sigma_split")]
    pub low_sigma_mm: f64,
    /// Folder of the grasp cache (relative to this file's folder); empty: `pickcell-grasps` in
    /// the system's temporary folder.
    #[serde(default)]
    pub grasp_cache_dir: String,
    /// Steepest approach, degrees off straight down (the cone candidate grasps come from).
    #[serde(default = "d_tilt")]
    pub max_tilt_deg: f64,
    /// Points of an organised frame treated as mixed ("flying") pixels and left out of the pile
    /// the plans are checked against: points inside a depth jump (a neighbour clearly nearer on
    /// one side, one clearly farther on the other) that runs within this angle of the point's
    /// viewing ray (0 = keep every point; `hw::cloud_filter`). Unset: as the camera's sensor
    /// needs ([`crate::CellConfig::planner_mixed_pixel_deg`]).
    #[serde(default)]
    pub mixed_pixel_deg: Option<f64>,
    /// Grasps screened for room to the pile before any Monte Carlo (in quality order).
    #[serde(default = "d_screened")]
    pub screened_grasps: u32,
    /// Drop a plan as soon as its failures make the success threshold unreachable.
    #[serde(default = "d_true")]
    pub sequential_stop: bool,
    /// A Monte-Carlo trial pose is ruled out by the frame, and drawn again, when more than this
    /// share of the part's surface facing the camera lies where the camera saw past it (free
    /// space where the trial puts the part; 0.08 is the matcher's limit for a posture). 1 (the
    /// default) = off.
    #[serde(default = "d_max_seen_through")]
    pub max_seen_through: f64,
    /// Nothing is planned for an estimate that puts more than this share of the part's
    /// camera-facing surface where the camera saw past it: the frame contradicts it. 1 = off.
    #[serde(default = "d_max_estimate_seen_through")]
    pub max_estimate_seen_through: f64,
    /// A planner swapped in (`pickcell swap planner`) becomes active after planning this many
    /// cycles in a row in shadow within the budget and the cycle deadline.
    #[serde(default = "d_shadow_cycles")]
    pub swap_shadow_cycles: u32,
    /// A swap whose new planner has not qualified this long after the request is aborted, s.
    #[serde(default = "d_swap_timeout")]
    pub swap_timeout_s: f64,
    /// With a simulated camera, the share of the shadow's picks that must singulate in the true
    /// scene before it is made active (0 = not checked).
    #[serde(default = "d_swap_truth_min")]
    pub swap_truth_min: f64,
}
fn d_swap_truth_min() -> f64 {
    0.8
}
fn d_shadow_cycles() -> u32 {
    5
}
fn d_swap_timeout() -> f64 {
    60.0
}
fn d_tilt() -> f64 {
    50.0
}
fn d_max_seen_through() -> f64 {
    1.0
}
fn d_max_estimate_seen_through() -> f64 {
    1.0
}
fn d_screened() -> u32 {
    400
}
fn d_trials() -> u32 {
    100
}
fn d_tau() -> f64 {
    0.99
}
fn d_clearance() -> f64 {
    3.0
}
fn d_safe() -> f64 {
    150.0
}
fn d_cands() -> u32 {
    12
}
fn d_plan_seed() -> u64 {
    1
}
fn d_plan_budget() -> f64 {
    300.0
}
fn d_sigma_split() -> f64 {
    2.0
}
impl PlannerSection {
    /// The angle of the mixed-pixel filter, degrees, for frames of a camera with sensor model
    /// `model`: as configured, else as that sensor needs. A stereo camera (and a camera of
    /// unknown kind, `None`) returns mixed pixels in the air beside every edge: 10°. A
    /// structured-light camera decodes each pixel on its own and returns none, so the filter
    /// would only take away real walls seen at grazing incidence, the walls fingers go beside:
    /// 0 (off).
    pub fn mixed_pixel_deg_for(&self, model: Option<hw::sim_camera::NoiseModel>) -> f64 {
        match (self.mixed_pixel_deg, model) {
            (Some(d), _) => d,
            (None, Some(hw::sim_camera::NoiseModel::StructuredLight)) => 0.0,
            (None, _) => 10.0,
        }
    }
}

impl Default for PlannerSection {
    fn default() -> Self {
        Self {
            enabled: true,
            trials: d_trials(),
            success_threshold: d_tau(),
            clearance_mm: d_clearance(),
            safe_height_mm: d_safe(),
            candidates: d_cands(),
            seed: d_plan_seed(),
            threads: d_threads(),
            budget_ms: d_plan_budget(),
            low_sigma_mm: d_sigma_split(),
            grasp_cache_dir: String::new(),
            max_tilt_deg: d_tilt(),
            mixed_pixel_deg: None,
            screened_grasps: d_screened(),
            sequential_stop: true,
            max_seen_through: d_max_seen_through(),
            max_estimate_seen_through: d_max_estimate_seen_through(),
            swap_shadow_cycles: d_shadow_cycles(),
            swap_timeout_s: d_swap_timeout(),
            swap_truth_min: d_swap_truth_min(),
        }
    }
}
