//! The `[cell]` section: the cell's name, state folder, parts folder, cycle deadline and the supervisor's heartbeat and restart policy.

use super::*;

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
    /// Wait before the second restart of a stage that keeps dying within 10 s of its start,
    /// doubled for each further such death (at most 32 times this), ms. A stage that dies after
    /// running longer (or for the first time) is restarted at once: a crash loop is not
    /// restarted in a tight loop, a separate fault costs no wait.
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
