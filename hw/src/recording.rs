//! A recorded frame with known poses, read back: the scene-export format (`docs/scene-export.md`:
//! `cloud.ply`, `truth.toml` with the `[camera]` table and one `[[part]]` per instance). Gate
//! calibration and evaluation read labelled frames from any camera this way.

use crate::camera::{CameraInfo, CameraInfoReadError};
use crate::geom::{iso_from_row_major, row_major_from_iso};
use crate::ply::{Cloud, CloudReadError, read_cloud, write_cloud};
use nalgebra::Isometry3;
use shared_types::PointXyz;
use std::path::{Path, PathBuf};

/// Errors reading a recording.
#[derive(Debug, thiserror::Error)]
pub enum RecordingReadError {
    /// A file of the recording is missing.
    #[error(
        "recording {dir}: {file} is missing; a recording is a scene export (cloud.ply and truth.toml, see docs/scene-export.md)"
    )]
    Missing {
        /// The recording's folder.
        dir: PathBuf,
        /// The missing file.
        file: &'static str,
    },
    /// The cloud could not be read.
    #[error("recording {dir}: {source}")]
    Cloud {
        /// The recording's folder.
        dir: PathBuf,
        /// Cause.
        source: CloudReadError,
    },
    /// The camera table is invalid.
    #[error("recording {dir}: {source}")]
    Camera {
        /// The recording's folder.
        dir: PathBuf,
        /// Cause.
        source: CameraInfoReadError,
    },
    /// The ground truth is invalid.
    #[error("recording {dir}: truth.toml: {message}")]
    Truth {
        /// The recording's folder.
        dir: PathBuf,
        /// What is wrong.
        message: String,
    },
}

/// One recorded frame with its ground truth.
#[derive(Debug, Clone)]
pub struct Recording {
    /// The folder it was read from.
    pub dir: PathBuf,
    /// The cloud (base frame, organised if the file says so).
    pub cloud: Cloud,
    /// The camera.
    pub camera: CameraInfo,
    /// Every part instance: (part type, true pose).
    pub parts: Vec<(String, Isometry3<f64>)>,
    /// Only the listed instances are known (`labels = "partial"`: a frame the cell kept, where
    /// a pick or a person confirmed one part); a match elsewhere in the frame is not known to be
    /// wrong.
    pub partial: bool,
}

impl Recording {
    /// Reads `dir/cloud.ply` and `dir/truth.toml`; `max_points` bounds the cloud.
    pub fn read(dir: &Path, max_points: usize) -> Result<Recording, RecordingReadError> {
        let (cloud_path, truth_path) = (dir.join("cloud.ply"), dir.join("truth.toml"));
        for (p, file) in [(&cloud_path, "cloud.ply"), (&truth_path, "truth.toml")] {
            if !p.exists() {
                return Err(RecordingReadError::Missing {
                    dir: dir.to_path_buf(),
                    file,
                });
            }
        }
        let truth_err = |message: String| RecordingReadError::Truth {
            dir: dir.to_path_buf(),
            message,
        };
        let camera =
            CameraInfo::read(&truth_path).map_err(|source| RecordingReadError::Camera {
                dir: dir.to_path_buf(),
                source,
            })?;
        let cloud =
            read_cloud(&cloud_path, max_points).map_err(|source| RecordingReadError::Cloud {
                dir: dir.to_path_buf(),
                source,
            })?;
        if cloud.organised && (cloud.width != camera.width || cloud.height != camera.height) {
            return Err(truth_err(format!(
                "the cloud is {} × {} but the camera {} × {}",
                cloud.width, cloud.height, camera.width, camera.height
            )));
        }
        let parts = read_truth(&truth_path)?;
        let partial = labels_of(&truth_path)? == Labels::Partial;
        Ok(Recording {
            dir: dir.to_path_buf(),
            cloud,
            camera,
            parts,
            partial,
        })
    }

    /// The true poses of part type `part`.
    pub fn truths(&self, part: &str) -> Vec<Isometry3<f64>> {
        self.parts
            .iter()
            .filter(|(n, _)| n == part)
            .map(|(_, p)| *p)
            .collect()
    }
}

/// How complete a recording's truth is.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Labels {
    /// Every part instance in the frame is listed (a scene export).
    Complete,
    /// Only the listed instances are known.
    Partial,
}

/// A `truth.toml` parsed, and the error maker naming its recording.
fn truth_table(
    truth_path: &Path,
) -> Result<(toml::Table, impl Fn(String) -> RecordingReadError), RecordingReadError> {
    let dir = truth_path.parent().unwrap_or(Path::new(".")).to_path_buf();
    let truth_err = move |message: String| RecordingReadError::Truth {
        dir: dir.clone(),
        message,
    };
    let text = std::fs::read_to_string(truth_path).map_err(|e| truth_err(e.to_string()))?;
    let t: toml::Table = toml::from_str(&text).map_err(|e| truth_err(e.to_string()))?;
    Ok((t, truth_err))
}

/// The `labels` key of a `truth.toml` ("complete" when absent).
pub fn labels_of(truth_path: &Path) -> Result<Labels, RecordingReadError> {
    let (t, truth_err) = truth_table(truth_path)?;
    match t.get("labels").map(|v| v.as_str()) {
        None | Some(Some("complete")) => Ok(Labels::Complete),
        Some(Some("partial")) => Ok(Labels::Partial),
        Some(v) => Err(truth_err(format!(
            "labels = {v:?}: use \"complete\" (every instance listed) or \"partial\""
        ))),
    }
}

/// Every part instance of a `truth.toml` (a scene export's ground truth): (part type, pose).
pub fn read_truth(truth_path: &Path) -> Result<Vec<(String, Isometry3<f64>)>, RecordingReadError> {
    let (t, truth_err) = truth_table(truth_path)?;
    let mut parts = Vec::new();
    for (i, p) in t
        .get("part")
        .and_then(|v| v.as_array())
        .into_iter()
        .flatten()
        .enumerate()
    {
        let name = p
            .get("name")
            .and_then(|v| v.as_str())
            .ok_or_else(|| truth_err(format!("part[{i}] has no name")))?;
        let m: Vec<f64> = p
            .get("base-from-part")
            .and_then(|v| v.as_array())
            .map(|a| a.iter().filter_map(|x| x.as_float()).collect())
            .unwrap_or_default();
        let arr: [f64; 16] = m
            .try_into()
            .map_err(|_| truth_err(format!("part[{i}].base-from-part must have 16 numbers")))?;
        let pose = iso_from_row_major(&arr, 1e-6)
            .map_err(|e| truth_err(format!("part[{i}].base-from-part: {e}")))?;
        parts.push((name.to_string(), pose));
    }
    Ok(parts)
}

/// Writes a recording into `dir` (created): `cloud.ply` (organised `width × height`, base
/// frame) and `truth.toml` (format-version 1, `header` lines first, then the `[camera]` table
/// and one `[[part]]` per instance).
pub fn write(
    dir: &Path,
    points: &[PointXyz],
    width: u32,
    height: u32,
    camera: &CameraInfo,
    parts: &[(String, Isometry3<f64>)],
    header: &[String],
) -> std::io::Result<()> {
    use std::fmt::Write;
    std::fs::create_dir_all(dir)?;
    write_cloud(&dir.join("cloud.ply"), points, width, height)?;
    let mat = |m: &[f64; 16]| {
        m.iter()
            .map(|v| format!("{v:.9}"))
            .collect::<Vec<_>>()
            .join(", ")
    };
    let mut s = String::new();
    let _ = writeln!(
        s,
        "# pickcell scene export: ground truth of cloud.ply. Format: docs/scene-export.md"
    );
    let _ = writeln!(s, "format-version = 1");
    for h in header {
        let _ = writeln!(s, "{h}");
    }
    let _ = writeln!(s, "\n[camera]");
    let _ = writeln!(s, "base-from-camera = [{}]", mat(&camera.base_from_camera));
    let _ = writeln!(s, "width = {}\nheight = {}", camera.width, camera.height);
    let _ = writeln!(
        s,
        "fx = {:?}\nfy = {:?}\ncx = {:?}\ncy = {:?}",
        camera.fx, camera.fy, camera.cx, camera.cy
    );
    for (name, pose) in parts {
        let _ = writeln!(s, "\n[[part]]");
        let _ = writeln!(s, "name = \"{name}\"");
        let _ = writeln!(s, "base-from-part = [{}]", mat(&row_major_from_iso(pose)));
    }
    std::fs::write(dir.join("truth.toml"), s)
}
