//! `cell.toml`: the cell's configuration, validated on load.
//!
//! Every key is kebab-case, documented in `config/cell.toml`, and defaulted; unknown keys and
//! out-of-range values are errors naming the file, the key and the allowed range.

use hw::arm::SimArmConfig;
use hw::part::{PartLoadError, PartModel, list_parts};
use hw::scene::{BinConfig, Layout};
use hw::sim_camera::SimCameraConfig;
use serde::Deserialize;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// The default configuration, compiled into the binary.
pub const EMBEDDED_CELL_TOML: &str = include_str!("../../../config/cell.toml");
/// Where the embedded default's relative paths (parts) resolve: the source tree's `config/`.
pub const EMBEDDED_CONFIG_DIR: &str = concat!(env!("CARGO_MANIFEST_DIR"), "/../../config");

/// Errors loading the cell configuration.
#[derive(Debug, thiserror::Error)]
pub enum ConfigLoadError {
    /// The file could not be read.
    #[error("cannot read config {path}: {source}")]
    Read {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// Not valid TOML, an unknown key, or a value of the wrong type.
    #[error("invalid config {path}: {message}")]
    Parse {
        /// File.
        path: PathBuf,
        /// Parser message (names the key and line).
        message: String,
    },
    /// A value out of its range.
    #[error("invalid config {path}: {source}")]
    Range {
        /// File.
        path: PathBuf,
        /// Key, value and allowed range.
        source: hw::ParamError,
    },
    /// A `--set KEY=VALUE` setting is malformed or names no key of the file's form.
    #[error("setting '{setting}': {message}")]
    Setting {
        /// The setting as given.
        setting: String,
        /// What is wrong and how to write it.
        message: String,
    },
    /// A part named in the config cannot be loaded.
    #[error("config {path}: {source}")]
    Part {
        /// File.
        path: PathBuf,
        /// Cause.
        source: PartLoadError,
    },
}

/// `[cell]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct CellSection {
    /// Cell name: the prefix of every service and shared-memory file of this cell.
    #[serde(default = "d_name")]
    pub name: String,
    /// Folder of part types, relative to the config file.
    #[serde(default = "d_parts")]
    pub parts_dir: PathBuf,
    /// Capture → release deadline of one cycle, ms.
    #[serde(default = "d_deadline")]
    pub cycle_deadline_ms: f64,
    /// Period of every stage's heartbeat, ms.
    #[serde(default = "d_hb")]
    pub heartbeat_ms: f64,
    /// A stage with no heartbeat for this long is considered hung and restarted, ms.
    #[serde(default = "d_hb_timeout")]
    pub heartbeat_timeout_ms: f64,
    /// After SIGTERM, how long a stage gets before SIGKILL, ms.
    #[serde(default = "d_grace")]
    pub shutdown_grace_ms: f64,
    /// Restarts of one stage allowed within `restart-window-s` before the cell gives up.
    #[serde(default = "d_restarts")]
    pub max_restarts: u32,
    /// Restarts older than this many seconds no longer count against `max-restarts`.
    #[serde(default = "d_restart_window")]
    pub restart_window_s: f64,
    /// Wait before restarting a stage that died, doubled for each further death in a row of a
    /// stage that ran less than 10 s (at most 32 times this), ms: a stage that dies at once is
    /// not restarted in a tight loop, one that ran a while comes back after this again.
    #[serde(default = "d_backoff")]
    pub restart_backoff_ms: f64,
    /// Folder of the cell's durable state (journal, simulated world, intervention files),
    /// relative to the config file.
    #[serde(default = "d_state")]
    pub state_dir: PathBuf,
}
fn d_state() -> PathBuf {
    "../state".into()
}
fn d_name() -> String {
    "default".into()
}
fn d_parts() -> PathBuf {
    "parts".into()
}
fn d_deadline() -> f64 {
    2000.0
}
fn d_hb() -> f64 {
    100.0
}
fn d_hb_timeout() -> f64 {
    3000.0
}
fn d_grace() -> f64 {
    3000.0
}
fn d_backoff() -> f64 {
    200.0
}
fn d_restart_window() -> f64 {
    600.0
}
fn d_restarts() -> u32 {
    3
}

/// `[camera]`: which camera, and its settings.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum CameraSection {
    /// The simulated depth camera.
    Sim(SimCameraConfig),
    /// Replay of recorded PLY clouds.
    Replay(ReplaySection),
}

/// `[camera]` with `kind = "replay"`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct ReplaySection {
    /// Folder of `*.ply` clouds (played in name order), relative to the config file.
    pub dir: PathBuf,
    /// Camera file with a `[camera]` table (intrinsics, pose), relative to the config file.
    #[serde(default)]
    pub camera_file: Option<PathBuf>,
    /// Start again after the last file.
    #[serde(default)]
    pub r#loop: bool,
    /// Largest cloud accepted, points.
    #[serde(default = "d_max_points")]
    pub max_points: u32,
}
fn d_max_points() -> u32 {
    1280 * 1024
}

/// One part type and count of the simulated bin.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct PartCount {
    /// Part type (a settings file in the parts folder).
    pub name: String,
    /// Instances.
    pub count: u32,
}

/// `[scene]`: the simulated mixed bin.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct SceneSection {
    /// Seed of the bin.
    #[serde(default = "d_seed")]
    pub seed: u64,
    /// `piled` or `separated`.
    #[serde(default = "d_layout")]
    pub layout: Layout,
    /// Parts in the bin.
    #[serde(default)]
    pub parts: Vec<PartCount>,
}
fn d_seed() -> u64 {
    1
}
fn d_layout() -> Layout {
    Layout::Piled
}

/// `[arm]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ArmSection {
    /// The simulated arm.
    Sim(SimArmConfig),
}

/// `[ingest]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct IngestSection {
    /// Free-running frame rate in stream mode, Hz (0 = order mode: one frame per trigger).
    #[serde(default)]
    pub stream_hz: f64,
}

/// One line of an order.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OrderItem {
    /// Part type.
    pub part: String,
    /// How many.
    pub count: u32,
    /// Required placement accuracy, mm.
    #[serde(default = "d_acc")]
    pub accuracy_mm: f64,
    /// Required placement accuracy about the vertical, degrees.
    #[serde(default = "d_acc")]
    pub accuracy_deg: f64,
}
fn d_acc() -> f64 {
    2.0
}

/// `[order]`: the default order, and where delivered parts go.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct OrderSection {
    /// Items, delivered in this sequence.
    #[serde(default)]
    pub items: Vec<OrderItem>,
    /// Destination of the first part delivered (base frame, on the destination table), mm.
    #[serde(default = "d_dest")]
    pub destination_mm: [f64; 3],
    /// Step from one destination to the next, mm.
    #[serde(default = "d_pitch")]
    pub destination_pitch_mm: [f64; 3],
    /// Direction of the destination's X axis (the pinch axis at release) about the vertical, deg.
    #[serde(default)]
    pub destination_yaw_deg: f64,
    /// Pick attempts (cycles) per part before the item is given up.
    #[serde(default = "d_attempts")]
    pub max_attempts: u32,
    /// A match the gate refuses re-piles the bin this many times (per part) before a person is
    /// asked: a person's time for the cell's.
    #[serde(default = "d_repile_first")]
    pub repile_before_asking: u32,
}
fn d_repile_first() -> u32 {
    1
}
fn d_dest() -> [f64; 3] {
    [450.0, -300.0, 0.0]
}
fn d_pitch() -> [f64; 3] {
    [0.0, 60.0, 0.0]
}
fn d_attempts() -> u32 {
    8
}
impl Default for OrderSection {
    fn default() -> Self {
        Self {
            items: Vec::new(),
            destination_mm: d_dest(),
            destination_pitch_mm: d_pitch(),
            destination_yaw_deg: 0.0,
            max_attempts: d_attempts(),
            repile_before_asking: d_repile_first(),
        }
    }
}

/// `[motion]`: the arm stage's control loop and motion parameters (§6: coarse and fine).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct MotionSection {
    /// Control-loop rate, Hz.
    #[serde(default = "d_control_hz")]
    pub control_hz: f64,
    /// Arm status messages per second.
    #[serde(default = "d_status_hz")]
    pub status_hz: f64,
    /// Coarse motion speed, mm/s (at most the arm's max-speed-mm-s).
    #[serde(default = "d_coarse")]
    pub coarse_speed_mm_s: f64,
    /// Fine motion speed, mm/s (grasp, drop-off, corrective moves).
    #[serde(default = "d_fine")]
    pub fine_speed_mm_s: f64,
    /// Length of the fine move before a grasp or drop-off, mm.
    #[serde(default = "d_fine_dist")]
    pub fine_distance_mm: f64,
    /// Finger speed, mm/s.
    #[serde(default = "d_grip_speed")]
    pub gripper_speed_mm_s: f64,
    /// An arm command with no outcome after this long counts as lost, ms.
    #[serde(default = "d_cmd_timeout")]
    pub command_timeout_ms: f64,
    /// SCHED_FIFO priority of the control loop (1–99; 0 = normal scheduling). If the system
    /// refuses it, the loop runs at normal priority and says so.
    #[serde(default = "d_rt_prio")]
    pub realtime_priority: u32,
    /// Fine-positioning characterisations (`pickcell characterize fine-positioning`), relative
    /// to the config file.
    #[serde(default = "d_fp_dir")]
    pub fine_positioning_dir: String,
    /// Simulated arm only: its motion runs this many times faster than real time (a control
    /// tick advances it by the measured period × this). 1 for anything that stands for a real
    /// cell; benchmarks of many orders use more.
    #[serde(default = "d_time_scale")]
    pub time_scale: f64,
}
fn d_time_scale() -> f64 {
    1.0
}
fn d_control_hz() -> f64 {
    500.0
}
fn d_status_hz() -> f64 {
    50.0
}
fn d_coarse() -> f64 {
    800.0
}
fn d_fine() -> f64 {
    60.0
}
fn d_fine_dist() -> f64 {
    30.0
}
fn d_grip_speed() -> f64 {
    150.0
}
fn d_rt_prio() -> u32 {
    20
}
fn d_cmd_timeout() -> f64 {
    300_000.0
}
fn d_fp_dir() -> String {
    "fine-positioning".into()
}
impl Default for MotionSection {
    fn default() -> Self {
        Self {
            control_hz: d_control_hz(),
            status_hz: d_status_hz(),
            coarse_speed_mm_s: d_coarse(),
            fine_speed_mm_s: d_fine(),
            fine_distance_mm: d_fine_dist(),
            gripper_speed_mm_s: d_grip_speed(),
            command_timeout_ms: d_cmd_timeout(),
            realtime_priority: d_rt_prio(),
            fine_positioning_dir: d_fp_dir(),
            time_scale: d_time_scale(),
        }
    }
}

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

impl OrderSection {
    /// The part of the first item ("" for an empty order); stream mode looks for it.
    pub fn first_part(&self) -> &str {
        self.items.first().map_or("", |i| i.part.as_str())
    }
}

/// `[matcher]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct MatcherSection {
    /// Run the matcher stage.
    #[serde(default = "d_true")]
    pub enabled: bool,
    /// A frame older than this when the matcher gets to it is shed, ms.
    #[serde(default = "d_budget")]
    pub budget_ms: f64,
    /// Worker threads of the docking search.
    #[serde(default = "d_threads")]
    pub threads: u32,
    /// Search automatically. `false`: the matcher only refines poses an operator gives (§7), so
    /// every part is first located by a person — for part types the search cannot find yet.
    #[serde(default = "d_true")]
    pub automatic: bool,
}
fn d_true() -> bool {
    true
}
fn d_budget() -> f64 {
    1000.0
}
fn d_threads() -> u32 {
    2
}
impl Default for MatcherSection {
    fn default() -> Self {
        Self {
            enabled: true,
            budget_ms: d_budget(),
            threads: d_threads(),
            automatic: true,
        }
    }
}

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
    /// viewing ray (0 = keep every point; `hw::cloud_filter`).
    #[serde(default = "d_mixed_deg")]
    pub mixed_pixel_deg: f64,
    /// Grasps screened for room to the pile before any Monte Carlo (in quality order).
    #[serde(default = "d_screened")]
    pub screened_grasps: u32,
    /// Drop a plan as soon as its failures make the success threshold unreachable.
    #[serde(default = "d_true")]
    pub sequential_stop: bool,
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
fn d_mixed_deg() -> f64 {
    10.0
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
            mixed_pixel_deg: d_mixed_deg(),
            screened_grasps: d_screened(),
            sequential_stop: true,
            swap_shadow_cycles: d_shadow_cycles(),
            swap_timeout_s: d_swap_timeout(),
            swap_truth_min: d_swap_truth_min(),
        }
    }
}

/// A stage's executable, to replace the built-in one (e.g. another planner).
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StageCommand {
    /// Program and arguments; the supervisor appends `--config FILE --cell NAME`.
    pub command: Vec<String>,
}

/// `[stages]`: optional replacements of the built-in stage processes.
#[derive(Debug, Clone, Deserialize, Default)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StagesSection {
    /// Ingest stage command.
    #[serde(default)]
    pub ingest: Option<StageCommand>,
    /// Matcher stage command.
    #[serde(default)]
    pub matcher: Option<StageCommand>,
    /// Gate stage command.
    #[serde(default)]
    pub gate: Option<StageCommand>,
    /// Planner stage command.
    #[serde(default)]
    pub planner: Option<StageCommand>,
    /// Arm stage command.
    #[serde(default)]
    pub arm: Option<StageCommand>,
}

/// The whole `cell.toml`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct CellConfig {
    /// `[cell]`.
    pub cell: CellSection,
    /// `[camera]`.
    pub camera: CameraSection,
    /// `[bin]`.
    #[serde(default)]
    pub bin: BinConfig,
    /// `[scene]`.
    pub scene: SceneSection,
    /// `[arm]`.
    pub arm: ArmSection,
    /// `[ingest]`.
    #[serde(default = "d_ingest")]
    pub ingest: IngestSection,
    /// `[order]`.
    #[serde(default)]
    pub order: OrderSection,
    /// `[matcher]`.
    #[serde(default)]
    pub matcher: MatcherSection,
    /// `[gate]`.
    #[serde(default)]
    pub gate: GateSection,
    /// `[gripper]`.
    #[serde(default)]
    pub gripper: GripperSection,
    /// `[planner]`.
    #[serde(default)]
    pub planner: PlannerSection,
    /// `[motion]`.
    #[serde(default)]
    pub motion: MotionSection,
    /// `[operator]`.
    #[serde(default)]
    pub operator: OperatorSection,
    /// `[stages]`.
    #[serde(default)]
    pub stages: StagesSection,
    /// Folder the config file is in (relative paths resolve against it).
    #[serde(skip)]
    pub dir: PathBuf,
    /// The file it was read from (`<embedded>` for the built-in default).
    #[serde(skip)]
    pub path: PathBuf,
}
/// `text` with each `section.key=value` of `settings` set (tables created as needed).
pub fn apply_settings(
    text: &str,
    path: &Path,
    settings: &[String],
) -> Result<String, ConfigLoadError> {
    let mut doc: toml::Table = toml::from_str(text).map_err(|e| ConfigLoadError::Parse {
        path: path.to_path_buf(),
        message: e.to_string(),
    })?;
    for setting in settings {
        let bad = |message: String| ConfigLoadError::Setting {
            setting: setting.clone(),
            message,
        };
        let Some((key, value)) = setting.split_once('=') else {
            return Err(bad(
                "expected KEY=VALUE, e.g. planner.trials=50 or camera.noise-model=active-stereo"
                    .into(),
            ));
        };
        let keys: Vec<&str> = key.trim().split('.').map(str::trim).collect();
        if keys.iter().any(|k| k.is_empty()) {
            return Err(bad(format!(
                "'{key}' is not a key path; write section.key, e.g. planner.trials"
            )));
        }
        let value = value.trim();
        // A TOML value if it parses as one, else the text itself (camera.noise-model=active-stereo).
        let parsed: toml::Value = match toml::from_str::<toml::Table>(&format!("v = {value}")) {
            Ok(mut t) => t.remove("v").unwrap_or(toml::Value::String(value.into())),
            Err(_) => toml::Value::String(value.into()),
        };
        let (last, parents) = keys.split_last().ok_or_else(|| bad("empty key".into()))?;
        let mut table = &mut doc;
        for k in parents {
            let entry = table
                .entry(k.to_string())
                .or_insert_with(|| toml::Value::Table(toml::Table::new()));
            table = entry.as_table_mut().ok_or_else(|| {
                bad(format!(
                    "'{k}' is a value in the config, not a section; it has no key '{last}'"
                ))
            })?;
        }
        table.insert(last.to_string(), parsed);
    }
    toml::to_string(&doc).map_err(|e| ConfigLoadError::Parse {
        path: path.to_path_buf(),
        message: format!("the config with the settings applied cannot be written back: {e}"),
    })
}

fn d_ingest() -> IngestSection {
    IngestSection { stream_hz: 0.0 }
}

impl CellConfig {
    /// Loads and validates `path`.
    pub fn load(path: &Path) -> Result<CellConfig, ConfigLoadError> {
        let text = std::fs::read_to_string(path).map_err(|source| ConfigLoadError::Read {
            path: path.to_path_buf(),
            source,
        })?;
        let dir = path.parent().map(Path::to_path_buf).unwrap_or_default();
        Self::from_str(&text, path, &dir)
    }

    /// Loads `path` (or, for `None`, [`CellConfig::default_location`]) with `settings`
    /// (`section.key=value`, a TOML value; a bare word is a string) applied over the file, then
    /// validates the result as a whole: the settings meet the same checks as the file.
    pub fn load_with(
        path: Option<&Path>,
        settings: &[String],
    ) -> Result<CellConfig, ConfigLoadError> {
        if settings.is_empty() {
            return match path {
                Some(p) => Self::load(p),
                None => Self::default_location(),
            };
        }
        let local = Path::new("config/cell.toml");
        let (text, path, dir) = match path {
            Some(p) => (
                std::fs::read_to_string(p).map_err(|source| ConfigLoadError::Read {
                    path: p.to_path_buf(),
                    source,
                })?,
                p.to_path_buf(),
                p.parent().map(Path::to_path_buf).unwrap_or_default(),
            ),
            None if local.exists() => (
                std::fs::read_to_string(local).map_err(|source| ConfigLoadError::Read {
                    path: local.to_path_buf(),
                    source,
                })?,
                local.to_path_buf(),
                PathBuf::from("config"),
            ),
            None => (
                EMBEDDED_CELL_TOML.to_string(),
                PathBuf::from("<embedded config/cell.toml>"),
                PathBuf::from(EMBEDDED_CONFIG_DIR),
            ),
        };
        let text = apply_settings(&text, &path, settings)?;
        Self::from_str(&text, &path, &dir)
    }

    /// The built-in default (`config/cell.toml` as compiled in).
    pub fn embedded() -> Result<CellConfig, ConfigLoadError> {
        Self::from_str(
            EMBEDDED_CELL_TOML,
            Path::new("<embedded config/cell.toml>"),
            Path::new(EMBEDDED_CONFIG_DIR),
        )
    }

    /// `config/cell.toml` of the working directory if there is one, else the embedded default.
    pub fn default_location() -> Result<CellConfig, ConfigLoadError> {
        let local = Path::new("config/cell.toml");
        if local.exists() {
            Self::load(local)
        } else {
            Self::embedded()
        }
    }

    /// Parses and validates `text`, as if read from `path` in folder `dir`.
    pub fn from_str(text: &str, path: &Path, dir: &Path) -> Result<CellConfig, ConfigLoadError> {
        let mut cfg: CellConfig = toml::from_str(text).map_err(|e| ConfigLoadError::Parse {
            path: path.to_path_buf(),
            message: e.to_string(),
        })?;
        cfg.dir = dir.to_path_buf();
        cfg.path = path.to_path_buf();
        cfg.validate().map_err(|source| ConfigLoadError::Range {
            path: path.to_path_buf(),
            source,
        })?;
        // Every part named must exist and load, so a typo fails now, not mid-order.
        for name in cfg
            .scene
            .parts
            .iter()
            .map(|p| &p.name)
            .chain(cfg.order.items.iter().map(|i| &i.part))
        {
            PartModel::load(&cfg.parts_dir(), name).map_err(|source| ConfigLoadError::Part {
                path: path.to_path_buf(),
                source,
            })?;
        }
        Ok(cfg)
    }

    fn validate(&self) -> Result<(), hw::ParamError> {
        use hw::check_range as r;
        let c = &self.cell;
        if crate::cell_name_problem(&c.name).is_some() {
            return Err(hw::ParamError {
                key: "cell.name".into(),
                value: format!("{:?}", c.name),
                allowed: "1 to 32 characters of a-z, A-Z, 0-9 and '-' (no '_': it separates the cell prefix in /dev/shm)".into(),
            });
        }
        r(
            "cell.cycle-deadline-ms",
            c.cycle_deadline_ms,
            1.0,
            600_000.0,
        )?;
        r("cell.heartbeat-ms", c.heartbeat_ms, 1.0, 10_000.0)?;
        r(
            "cell.heartbeat-timeout-ms",
            c.heartbeat_timeout_ms,
            2.0 * c.heartbeat_ms,
            600_000.0,
        )?;
        r("cell.shutdown-grace-ms", c.shutdown_grace_ms, 0.0, 60_000.0)?;
        r("cell.max-restarts", c.max_restarts as f64, 0.0, 100.0)?;
        r("cell.restart-window-s", c.restart_window_s, 1.0, 86_400.0)?;
        r(
            "cell.restart-backoff-ms",
            c.restart_backoff_ms,
            0.0,
            600_000.0,
        )?;
        match &self.camera {
            CameraSection::Sim(s) => s.validate()?,
            CameraSection::Replay(rp) => r("camera.max-points", rp.max_points as f64, 1.0, 64e6)?,
        }
        self.bin.validate()?;
        match &self.arm {
            ArmSection::Sim(a) => a.validate()?,
        }
        r("ingest.stream-hz", self.ingest.stream_hz, 0.0, 1000.0)?;
        r("matcher.budget-ms", self.matcher.budget_ms, 1.0, 600_000.0)?;
        r("matcher.threads", self.matcher.threads as f64, 1.0, 64.0)?;
        r(
            "gate.accept-probability",
            self.gate.accept_probability,
            0.0,
            1.0,
        )?;
        r("gate.operator-prior", self.gate.operator_prior, 0.0, 0.999)?;
        r("gate.max-filtered", self.gate.max_filtered, 0.0, 1.0)?;
        r("gate.budget-ms", self.gate.budget_ms, 1.0, 600_000.0)?;
        r(
            "gate.keep-examples-mb",
            self.gate.keep_examples_mb,
            0.0,
            10_000_000.0,
        )?;
        let g = &self.gripper;
        let arm_open = match &self.arm {
            ArmSection::Sim(a) => a.max_opening_mm,
        };
        r("gripper.max-opening-mm", g.max_opening_mm, 1.0, arm_open)?;
        r("gripper.finger-length-mm", g.finger_length_mm, 1.0, 500.0)?;
        r("gripper.finger-width-mm", g.finger_width_mm, 1.0, 200.0)?;
        r(
            "gripper.finger-thickness-mm",
            g.finger_thickness_mm,
            0.5,
            100.0,
        )?;
        r(
            "gripper.pad-length-mm",
            g.pad_length_mm,
            1.0,
            g.finger_length_mm,
        )?;
        for (i, v) in g.palm_mm.iter().enumerate() {
            r(&format!("gripper.palm-mm[{i}]"), *v, 1.0, 1000.0)?;
        }
        r("gripper.friction", g.friction, 0.0, 5.0)?;
        if !matches!(g.approach.as_str(), "wide" | "tight") {
            return Err(hw::ParamError {
                key: "gripper.approach".into(),
                value: format!("{:?}", g.approach),
                allowed: "\"wide\" (fully open) or \"tight\" (grasp width + 10 mm a side)".into(),
            });
        }
        let p = &self.planner;
        r("planner.trials", p.trials as f64, 1.0, 1e6)?;
        r("planner.success-threshold", p.success_threshold, 0.0, 1.0)?;
        r("planner.clearance-mm", p.clearance_mm, 0.0, 100.0)?;
        r("planner.safe-height-mm", p.safe_height_mm, 1.0, 2000.0)?;
        r("planner.candidates", p.candidates as f64, 1.0, 10_000.0)?;
        r("planner.max-tilt-deg", p.max_tilt_deg, 0.0, 89.0)?;
        r("planner.mixed-pixel-deg", p.mixed_pixel_deg, 0.0, 30.0)?;
        r(
            "planner.screened-grasps",
            p.screened_grasps as f64,
            1.0,
            100_000.0,
        )?;
        r("planner.threads", p.threads as f64, 1.0, 64.0)?;
        r("planner.budget-ms", p.budget_ms, 1.0, 600_000.0)?;
        r("planner.low-sigma-mm", p.low_sigma_mm, 0.0, 1000.0)?;
        r(
            "planner.swap-shadow-cycles",
            p.swap_shadow_cycles as f64,
            1.0,
            10_000.0,
        )?;
        r("planner.swap-timeout-s", p.swap_timeout_s, 1.0, 86_400.0)?;
        r("planner.swap-truth-min", p.swap_truth_min, 0.0, 1.0)?;
        for (i, p) in self.scene.parts.iter().enumerate() {
            r(
                &format!("scene.parts[{i}].count"),
                p.count as f64,
                1.0,
                200.0,
            )?;
        }
        for (i, it) in self.order.items.iter().enumerate() {
            r(
                &format!("order.items[{i}].count"),
                it.count as f64,
                1.0,
                1000.0,
            )?;
            r(
                &format!("order.items[{i}].accuracy-mm"),
                it.accuracy_mm,
                0.01,
                100.0,
            )?;
            r(
                &format!("order.items[{i}].accuracy-deg"),
                it.accuracy_deg,
                0.01,
                180.0,
            )?;
        }
        let o = &self.order;
        r("order.max-attempts", o.max_attempts as f64, 1.0, 1000.0)?;
        r(
            "order.repile-before-asking",
            o.repile_before_asking as f64,
            0.0,
            100.0,
        )?;
        r(
            "order.destination-yaw-deg",
            o.destination_yaw_deg,
            -360.0,
            360.0,
        )?;
        let ArmSection::Sim(arm) = &self.arm;
        for i in 0..3 {
            r(
                "order.destination-mm",
                o.destination_mm[i],
                arm.workspace_min_mm[i],
                arm.workspace_max_mm[i],
            )?;
            r(
                "order.destination-pitch-mm",
                o.destination_pitch_mm[i],
                -1000.0,
                1000.0,
            )?;
        }
        let m = &self.motion;
        r("motion.control-hz", m.control_hz, 1.0, 10_000.0)?;
        r("motion.status-hz", m.status_hz, 0.1, m.control_hz)?;
        r(
            "motion.coarse-speed-mm-s",
            m.coarse_speed_mm_s,
            1.0,
            arm.max_speed_mm_s,
        )?;
        r(
            "motion.fine-speed-mm-s",
            m.fine_speed_mm_s,
            0.1,
            m.coarse_speed_mm_s,
        )?;
        r("motion.fine-distance-mm", m.fine_distance_mm, 0.0, 500.0)?;
        r("motion.time-scale", m.time_scale, 0.1, 1000.0)?;
        r(
            "motion.gripper-speed-mm-s",
            m.gripper_speed_mm_s,
            1.0,
            10_000.0,
        )?;
        r(
            "motion.command-timeout-ms",
            m.command_timeout_ms,
            100.0,
            86_400_000.0,
        )?;
        r(
            "motion.realtime-priority",
            m.realtime_priority as f64,
            0.0,
            99.0,
        )?;
        let op = &self.operator;
        if op.kind != "sim" && op.kind != "none" {
            return Err(hw::ParamError {
                key: "operator.kind".into(),
                value: format!("{:?}", op.kind),
                allowed:
                    "\"sim\" (simulated operator) or \"none\" (an external operator client answers)"
                        .into(),
            });
        }
        r("operator.delay-ms", op.delay_ms, 0.0, 3_600_000.0)?;
        r("operator.noise-mm", op.noise_mm, 0.0, 100.0)?;
        r("operator.noise-deg", op.noise_deg, 0.0, 90.0)?;
        r("operator.timeout-ms", op.timeout_ms, 1.0, 86_400_000.0)?;
        // Stage budgets against the cycle: a stage allowed more than the whole cycle would only
        // ever answer late, and a matcher searching longer than the heartbeat timeout would be
        // killed as hung mid-search.
        let deadline = c.cycle_deadline_ms;
        for (key, v) in [
            ("matcher.budget-ms", self.matcher.budget_ms),
            ("gate.budget-ms", self.gate.budget_ms),
            ("planner.budget-ms", self.planner.budget_ms),
        ] {
            if v > deadline {
                return Err(hw::ParamError {
                    key: key.into(),
                    value: v.to_string(),
                    allowed: format!(
                        "at most cell.cycle-deadline-ms ({deadline}): lower it or raise the deadline"
                    ),
                });
            }
        }
        if self.matcher.budget_ms >= c.heartbeat_timeout_ms {
            return Err(hw::ParamError {
                key: "matcher.budget-ms".into(),
                value: self.matcher.budget_ms.to_string(),
                allowed: format!(
                    "below cell.heartbeat-timeout-ms ({}): a longer search would be taken for a hang",
                    c.heartbeat_timeout_ms
                ),
            });
        }
        Ok(())
    }

    /// The cell's durable-state folder (journal, simulated world).
    pub fn state_dir(&self) -> PathBuf {
        self.dir.join(&self.cell.state_dir)
    }

    /// The labelled frames cell `cell` kept for `pickcell calibrate --from-journal`.
    pub fn examples_dir(&self, cell: &str) -> PathBuf {
        self.state_dir().join(format!("{cell}-examples"))
    }

    /// The journal of cell `cell` (SQLite).
    pub fn journal_path(&self, cell: &str) -> PathBuf {
        self.state_dir().join(format!("{cell}-journal.sqlite"))
    }

    /// The simulated world file of cell `cell`.
    pub fn world_path(&self, cell: &str) -> PathBuf {
        self.state_dir().join(format!("{cell}-world.json"))
    }

    /// Folder of the per-part fine-positioning characterisations.
    pub fn fine_positioning_dir(&self) -> PathBuf {
        self.dir.join(&self.motion.fine_positioning_dir)
    }

    /// Destination of the `k`-th part delivered (0-based), base frame, metres, with the
    /// destination yaw.
    pub fn destination(&self, k: u32) -> ([f64; 3], f64) {
        let o = &self.order;
        let mut p = [0.0; 3];
        for (i, v) in p.iter_mut().enumerate() {
            *v = (o.destination_mm[i] + o.destination_pitch_mm[i] * k as f64) * 1e-3;
        }
        (p, o.destination_yaw_deg.to_radians())
    }

    /// The parts folder.
    pub fn parts_dir(&self) -> PathBuf {
        self.dir.join(&self.cell.parts_dir)
    }

    /// Folder of the planner's grasp cache.
    pub fn grasp_cache_dir(&self) -> PathBuf {
        if self.planner.grasp_cache_dir.is_empty() {
            std::env::temp_dir().join("pickcell-grasps")
        } else {
            self.dir.join(&self.planner.grasp_cache_dir)
        }
    }

    /// Folder of the per-part gate calibrations.
    pub fn calibration_dir(&self) -> PathBuf {
        self.dir.join(&self.gate.calibration_dir)
    }

    /// Resolves a path of the config against its folder.
    pub fn resolve(&self, p: &Path) -> PathBuf {
        self.dir.join(p)
    }

    /// Largest frame the camera may deliver, points (sizes the cloud service).
    pub fn max_frame_points(&self) -> usize {
        match &self.camera {
            CameraSection::Sim(s) => s.width as usize * s.height as usize,
            CameraSection::Replay(r) => r.max_points as usize,
        }
    }

    /// Loads the part types of the simulated bin, with their counts.
    pub fn scene_models(&self) -> Result<(Vec<Arc<PartModel>>, Vec<u32>), PartLoadError> {
        let mut models = Vec::new();
        let mut counts = Vec::new();
        for p in &self.scene.parts {
            models.push(Arc::new(PartModel::load(&self.parts_dir(), &p.name)?));
            counts.push(p.count);
        }
        Ok((models, counts))
    }

    /// Every part type in the parts folder.
    pub fn all_part_names(&self) -> Result<Vec<String>, PartLoadError> {
        list_parts(&self.parts_dir())
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn load(text: &str) -> Result<CellConfig, ConfigLoadError> {
        CellConfig::from_str(text, Path::new("test.toml"), Path::new(EMBEDDED_CONFIG_DIR))
    }

    #[test]
    fn settings_override_the_file_and_meet_its_checks() {
        let with = |settings: &[&str]| {
            let s: Vec<String> = settings.iter().map(|s| s.to_string()).collect();
            let text = apply_settings(EMBEDDED_CELL_TOML, Path::new("cell.toml"), &s)?;
            load(&text)
        };
        let c = with(&["planner.trials=37", "camera.noise-model=active-stereo"]).unwrap();
        assert_eq!(c.planner.trials, 37);
        let base = with(&[]).unwrap();
        assert_eq!(
            base.planner.trials,
            CellConfig::embedded().unwrap().planner.trials
        );
        // A key the section does not have, a value out of range, a value under a value.
        let e = with(&["planner.trialz=5"]).unwrap_err().to_string();
        assert!(e.contains("trialz"), "{e}");
        let e = with(&["planner.success-threshold=1.5"])
            .unwrap_err()
            .to_string();
        assert!(e.contains("success-threshold"), "{e}");
        let e = with(&["planner.trials.x=1"]).unwrap_err().to_string();
        assert!(e.contains("not a section"), "{e}");
        let e = with(&["planner.trials"]).unwrap_err().to_string();
        assert!(e.contains("KEY=VALUE"), "{e}");
    }

    #[test]
    fn embedded_default_is_valid() {
        let c = CellConfig::embedded().unwrap();
        assert!(matches!(c.camera, CameraSection::Sim(_)));
        assert!(c.scene.parts.len() >= 3);
        assert_eq!(c.max_frame_points(), 1280 * 1024);
    }

    #[test]
    fn unknown_keys_are_named() {
        let text = EMBEDDED_CELL_TOML.replace("[bin]", "[bin]\ncolour = \"red\"");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("test.toml") && e.contains("colour"), "{e}");
        let text = EMBEDDED_CELL_TOML.replace("[camera]", "[camera]\nexposure-ms = 3");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("exposure-ms"), "{e}");
    }

    #[test]
    fn out_of_range_values_name_key_and_range() {
        let text = EMBEDDED_CELL_TOML.replace("width = 1280", "width = 3");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("camera.width = 3") && e.contains("8 to 8192") && e.contains("test.toml"),
            "{e}"
        );
        let text = EMBEDDED_CELL_TOML.replace("cycle-deadline-ms = 2000", "cycle-deadline-ms = -1");
        assert!(
            load(&text)
                .unwrap_err()
                .to_string()
                .contains("cell.cycle-deadline-ms")
        );
        let text = EMBEDDED_CELL_TOML.replace("name = \"default\"", "name = \"bad name!\"");
        assert!(load(&text).unwrap_err().to_string().contains("cell.name"));
    }

    #[test]
    fn stage_budgets_are_checked_against_the_cycle() {
        let text =
            EMBEDDED_CELL_TOML.replace("cycle-deadline-ms = 2000", "cycle-deadline-ms = 500");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("matcher.budget-ms = 1000")
                && e.contains("at most cell.cycle-deadline-ms (500)"),
            "{e}"
        );
        let text =
            EMBEDDED_CELL_TOML.replace("heartbeat-timeout-ms = 3000", "heartbeat-timeout-ms = 900");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("matcher.budget-ms") && e.contains("below cell.heartbeat-timeout-ms (900)"),
            "{e}"
        );
    }

    #[test]
    fn order_mode_settings_are_range_checked() {
        let text =
            EMBEDDED_CELL_TOML.replace("kind = \"sim\"\ndelay-ms", "kind = \"human\"\ndelay-ms");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("operator.kind") && e.contains("\"none\""), "{e}");
        let text =
            EMBEDDED_CELL_TOML.replace("coarse-speed-mm-s = 800", "coarse-speed-mm-s = 5000");
        let e = load(&text).unwrap_err().to_string();
        assert!(
            e.contains("motion.coarse-speed-mm-s") && e.contains("1 to 1000"),
            "{e}"
        );
        let text = EMBEDDED_CELL_TOML.replace(
            "destination-mm = [450, -300, 0]",
            "destination-mm = [2000, 0, 0]",
        );
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("order.destination-mm"), "{e}");
        let text = EMBEDDED_CELL_TOML.replace("max-attempts = 8", "max-attempts = 0");
        assert!(
            load(&text)
                .unwrap_err()
                .to_string()
                .contains("order.max-attempts")
        );
    }

    #[test]
    fn the_stereo_sensor_model_is_chosen_and_checked() {
        let text = EMBEDDED_CELL_TOML
            .replace(
                "noise-model = \"structured-light\"",
                "noise-model = \"active-stereo\"",
            )
            .replace(
                "\n\n[bin]",
                "\n[camera.stereo]\ndepth-noise-mm-at-1m = 0.5\n\n[bin]",
            );
        let c = load(&text).unwrap();
        let CameraSection::Sim(s) = &c.camera else {
            panic!("not sim")
        };
        assert_eq!(s.noise_model, hw::sim_camera::NoiseModel::ActiveStereo);
        assert_eq!(s.stereo.depth_noise_mm_at_1m, 0.5);
        assert_eq!(s.stereo.window_half_px, 1);
        let bad = text.replace("depth-noise-mm-at-1m = 0.5", "depth-noise-mm-at-1m = -1");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("camera.stereo.depth-noise-mm-at-1m"), "{e}");
        let bad = text.replace("depth-noise-mm-at-1m = 0.5", "glare = 1");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("glare"), "{e}");
        let bad = text.replace("mixed-pixel-filter-deg = 0", "mixed-pixel-filter-deg = 45");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("camera.mixed-pixel-filter-deg"), "{e}");
        let bad = text.replace("mixed-pixel-deg = 10", "mixed-pixel-deg = -1");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("planner.mixed-pixel-deg"), "{e}");
        let bad = text.replace("\"active-stereo\"", "\"lidar\"");
        let e = load(&bad).unwrap_err().to_string();
        assert!(e.contains("lidar") && e.contains("active-stereo"), "{e}");
    }

    #[test]
    fn unknown_part_fails_at_load() {
        let text = EMBEDDED_CELL_TOML.replacen("name = \"shaft\"", "name = \"sprocket\"", 1);
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("unknown part 'sprocket'"), "{e}");
    }

    #[test]
    fn wrong_types_are_named() {
        let text = EMBEDDED_CELL_TOML.replace("seed = 7", "seed = \"seven\"");
        let e = load(&text).unwrap_err().to_string();
        assert!(e.contains("seed"), "{e}");
    }
}
