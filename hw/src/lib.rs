//! Hardware of a pickcell cell: the [`Camera`] and [`Arm`] traits and their implementations.
//!
//! - [`partgen`]: part types nobody tuned for (random extrusions, holed plates, stepped blocks),
//!   written as a parts folder, for benchmarks and tests.
//! - [`scene`]: the simulated mixed bin (parts at resting poses with ground truth).
//! - [`sim_camera`]: a pinhole depth camera that renders the simulated bin with a z-buffer,
//!   Gaussian depth noise and dropout near depth discontinuities.
//! - [`cloud_filter`]: mixed ("flying") pixels of an organised frame found and dropped.
//! - [`recording`]: a recorded frame with known poses (the scene-export format) read back.
//! - [`replay`]: a camera that replays recorded clouds from PLY files.
//! - [`arm`]: the arm trait and a kinematic Cartesian simulated arm holding the simulated scene.
//! - [`world`]: the simulated world file the simulated camera and arm share (the bin's state).
//! - [`placement`]: the simulated destination: drop-off error and the corrective pushes of §6.
//! - [`conformance`]: the one test suite every camera and arm implementation must pass.
//!
//! Everything here works in-process with no shared memory; the ingest and arm stages wire it to
//! iceoryx2.

pub mod arm;
pub mod camera;
pub mod clock;
pub mod cloud_filter;
pub mod conformance;
pub mod geom;
pub mod part;
pub mod partgen;
pub mod placement;
pub mod ply;
pub mod recording;
pub mod replay;
pub mod scene;
pub mod sim_camera;
pub mod world;

pub use arm::{Arm, ArmCommandError, ArmState, SimArm, TimedPose};
pub use camera::{Camera, CameraCaptureError, CameraInfo, Frame, FrameInfo, FrameWriter};

/// A configuration value outside its allowed range.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
#[error("{key} = {value} is out of range; allowed: {allowed}")]
pub struct ParamError {
    /// Dotted key, as written in the file (e.g. `camera.width`).
    pub key: String,
    /// The value found.
    pub value: String,
    /// The allowed range.
    pub allowed: String,
}

/// Checks `lo ≤ v ≤ hi` (and that `v` is finite).
pub fn check_range(key: &str, v: f64, lo: f64, hi: f64) -> Result<(), ParamError> {
    if v.is_finite() && v >= lo && v <= hi {
        Ok(())
    } else {
        Err(ParamError {
            key: key.to_string(),
            value: v.to_string(),
            allowed: format!("{lo} to {hi}"),
        })
    }
}
