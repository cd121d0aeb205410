//! The `[arm]` and `[motion]` sections: which arm, and the arm stage's control loop and motion parameters (§6).

use super::*;

/// `[arm]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(tag = "kind", rename_all = "kebab-case")]
pub enum ArmSection {
    /// The simulated arm.
    Sim(SimArmConfig),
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
