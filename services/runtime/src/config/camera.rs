//! The `[camera]` and `[ingest]` sections: which camera (simulated or replay) and how often the ingest captures.

use super::*;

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

/// `[ingest]`.
#[derive(Debug, Clone, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct IngestSection {
    /// Free-running frame rate in stream mode, Hz (0 = order mode: one frame per trigger).
    #[serde(default)]
    pub stream_hz: f64,
}
