//! A part's gate calibration as a file (`<calibration-dir>/<part>.toml`): the ideal signature,
//! the paper's per-part model of dissimilarity, the classifier over all the evidence, and the
//! camera and data it was made from. The `calibrate` crate makes these files by running the
//! matcher on frames whose truth is known; the gate only reads them.

use crate::classifier::Logistic;
use crate::{FEATURES, Grid};
use hw::sim_camera::SimCameraConfig;
use serde::{Deserialize, Serialize};
use std::path::{Path, PathBuf};

/// The camera a calibration was made for.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct CalibratedCamera {
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length, pixels.
    pub focal_length_px: f64,
    /// Depth noise (1 σ), mm (structured-light model).
    pub depth_noise_mm: f64,
    /// Camera centre, mm (base frame).
    pub position_mm: [f64; 3],
    /// Point the camera looks at, mm (base frame).
    pub look_at_mm: [f64; 3],
    /// Sensor model (`camera.noise-model`), or "recorded" for a real camera's recordings.
    pub noise_model: String,
    /// The camera's mixed-pixel filter (`camera.mixed-pixel-filter-deg`, 0 = off).
    #[serde(default)]
    pub mixed_pixel_filter_deg: f64,
}

impl CalibratedCamera {
    /// The description of a simulated camera.
    pub fn of(c: &SimCameraConfig) -> CalibratedCamera {
        CalibratedCamera {
            width: c.width,
            height: c.height,
            focal_length_px: c.focal_length_px,
            depth_noise_mm: c.depth_noise_mm,
            position_mm: c.position_mm,
            look_at_mm: c.look_at_mm,
            noise_model: c.noise_model.name().into(),
            mixed_pixel_filter_deg: c.mixed_pixel_filter_deg,
        }
    }

    /// How `cam` differs from this one, if it does in a way that matters to the gate (pose,
    /// resolution, focal length, sensor model); `None` if it is the same camera.
    pub fn mismatch(&self, cam: &SimCameraConfig) -> Option<String> {
        let mut d = Vec::new();
        if self.noise_model != "recorded" && self.noise_model != cam.noise_model.name() {
            d.push(format!(
                "sensor model {} (calibrated: {})",
                cam.noise_model.name(),
                self.noise_model
            ));
        }
        if self.noise_model != "recorded"
            && (self.mixed_pixel_filter_deg - cam.mixed_pixel_filter_deg).abs() > 0.5
        {
            d.push(format!(
                "mixed-pixel filter {}° (calibrated: {}°)",
                cam.mixed_pixel_filter_deg, self.mixed_pixel_filter_deg
            ));
        }
        if (self.width, self.height) != (cam.width, cam.height) {
            d.push(format!(
                "{} × {} (calibrated: {} × {})",
                cam.width, cam.height, self.width, self.height
            ));
        }
        if (self.focal_length_px - cam.focal_length_px).abs() > 1.0 {
            d.push(format!(
                "focal length {} px (calibrated: {})",
                cam.focal_length_px, self.focal_length_px
            ));
        }
        let far = |a: [f64; 3], b: [f64; 3]| {
            a.iter()
                .zip(&b)
                .map(|(x, y)| (x - y).powi(2))
                .sum::<f64>()
                .sqrt()
                > 20.0
        };
        if far(self.position_mm, cam.position_mm) || far(self.look_at_mm, cam.look_at_mm) {
            d.push(format!(
                "camera at {:?} looking at {:?} mm (calibrated: {:?} → {:?})",
                cam.position_mm, cam.look_at_mm, self.position_mm, self.look_at_mm
            ));
        }
        (!d.is_empty()).then(|| d.join(", "))
    }
}

/// Version of the calibration file format (2: classifier over the evidence).
pub const FORMAT_VERSION: u32 = 2;

/// The reference surface noise of new calibrations, mm: the default structured-light
/// camera's depth noise, so its distances read as measured where it sees a surface straight on
/// (seen obliquely, only the cosine of the noise along the ray is off the surface: the measured
/// noise is lower and the distances are stretched to match).
pub const NOISE_REFERENCE_MM: f64 = 0.3;

/// A part's gate calibration (`<calibration-dir>/<part>.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Calibration {
    /// [`FORMAT_VERSION`].
    pub format_version: u32,
    /// Part type.
    pub part: String,
    /// What data it was made from, one line per source.
    pub made_from: Vec<String>,
    /// Right and wrong matches the classifier was fitted on.
    pub examples_right: usize,
    /// Wrong matches.
    pub examples_wrong: usize,
    /// Seed the reference clouds derive from.
    pub seed: u64,
    /// Reference clouds generated.
    pub samples: usize,
    /// Of those, correct matches (the dissimilarities below).
    pub matched: usize,
    /// The surface noise (1 σ, mm) the distances of the calibration and of every judged frame
    /// are expressed in: each frame's are divided by its measured noise over this
    /// ([`crate::noise_scale`]). Absent in calibrations made before (distances as measured).
    #[serde(default, skip_serializing_if = "Option::is_none")]
    pub noise_reference_mm: Option<f64>,
    /// The camera of the reference clouds.
    pub camera: CalibratedCamera,
    /// Largest d_t of the signatures, mm.
    pub grid_max_mm: f64,
    /// Number of d_t.
    pub grid_steps: usize,
    /// The ideal signature (sensor noise only), one value per d_t.
    pub ideal: Vec<f64>,
    /// Centre of the dissimilarity of correct matches: the median (robust to the tail of
    /// matches that are correct but imperfect, which a mean would follow).
    pub mu: f64,
    /// Its spread: 1.4826 × the median absolute deviation (the standard deviation for normal
    /// data, robust to that tail).
    pub sigma: f64,
    /// The plain mean of the dissimilarities (the paper's μ), for comparison.
    pub mean: f64,
    /// The plain sample standard deviation (the paper's σ), for comparison.
    pub std_dev: f64,
    /// Position error of the matches, RMS per axis, mm.
    pub sigma_position_mm: f64,
    /// Orientation error of the matches, RMS per axis, degrees.
    pub sigma_rotation_deg: f64,
    /// Mean filtered fraction of the matches.
    pub mean_filtered_fraction: f64,
    /// Every dissimilarity of right matches, for histograms.
    pub dissimilarities: Vec<f64>,
    /// The classifier: P(right | evidence), with each feature's weight.
    pub classifier: Logistic,
}

/// Errors reading a calibration file.
#[derive(Debug, thiserror::Error)]
pub enum CalibrationLoadError {
    /// There is no calibration for the part.
    #[error(
        "part '{part}' has no gate calibration ({path} does not exist); make one with `pickcell calibrate --part {part}`"
    )]
    NotCalibrated {
        /// Part.
        part: String,
        /// Where it was looked for.
        path: String,
    },
    /// The file could not be read.
    #[error("cannot read {path}: {source}")]
    Read {
        /// The file.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not a calibration.
    #[error("{path} is not a valid calibration: {message}; re-run `pickcell calibrate`")]
    Invalid {
        /// The file.
        path: String,
        /// What is wrong.
        message: String,
    },
}

/// Errors writing a calibration file.
#[derive(Debug, thiserror::Error)]
#[error("cannot write {path}: {source}")]
pub struct CalibrationSaveError {
    /// The file.
    pub path: String,
    /// Cause.
    pub source: std::io::Error,
}

impl Calibration {
    /// Where the calibration of `part` lives.
    pub fn path(dir: &Path, part: &str) -> PathBuf {
        dir.join(format!("{part}.toml"))
    }

    /// The signature grid.
    pub fn grid(&self) -> Grid {
        Grid {
            max_m: self.grid_max_mm * 1e-3,
            steps: self.grid_steps,
        }
    }

    /// Reads and checks the calibration of `part`.
    pub fn load(dir: &Path, part: &str) -> Result<Calibration, CalibrationLoadError> {
        let path = Self::path(dir, part);
        let shown = path.display().to_string();
        if !path.exists() {
            return Err(CalibrationLoadError::NotCalibrated {
                part: part.into(),
                path: shown,
            });
        }
        let text = std::fs::read_to_string(&path).map_err(|source| CalibrationLoadError::Read {
            path: shown.clone(),
            source,
        })?;
        let c: Calibration = toml::from_str(&text).map_err(|e| CalibrationLoadError::Invalid {
            path: shown.clone(),
            message: e.to_string(),
        })?;
        let bad = |message: String| CalibrationLoadError::Invalid {
            path: shown.clone(),
            message,
        };
        if c.grid_steps == 0 || c.ideal.len() != c.grid_steps {
            return Err(bad(format!(
                "ideal has {} values for grid-steps = {}",
                c.ideal.len(),
                c.grid_steps
            )));
        }
        if !(c.grid_max_mm > 0.0 && c.grid_max_mm.is_finite()) {
            return Err(bad(format!(
                "grid-max-mm = {} must be positive",
                c.grid_max_mm
            )));
        }
        if !(c.mu.is_finite() && c.sigma.is_finite() && c.sigma > 0.0) {
            return Err(bad(format!(
                "mu = {}, sigma = {}: need finite values and sigma > 0",
                c.mu, c.sigma
            )));
        }
        if let Some(r) = c.noise_reference_mm
            && !(r.is_finite() && r > 0.0)
        {
            return Err(bad(format!(
                "noise-reference-mm = {r} must be positive (or absent)"
            )));
        }
        if c.ideal.iter().any(|v| !(0.0..=1.0).contains(v)) {
            return Err(bad("ideal values must lie in [0, 1]".into()));
        }
        if c.format_version != FORMAT_VERSION {
            return Err(bad(format!(
                "format-version {} (this pickcell reads {FORMAT_VERSION})",
                c.format_version
            )));
        }
        c.classifier.check().map_err(bad)?;
        if c.classifier.features != FEATURES {
            return Err(bad(format!(
                "the classifier's features {:?} are not this gate's {:?}",
                c.classifier.features, FEATURES
            )));
        }
        Ok(c)
    }

    /// Writes the calibration to `dir` (created) and returns the file.
    pub fn save(&self, dir: &Path) -> Result<PathBuf, CalibrationSaveError> {
        let path = Self::path(dir, &self.part);
        let write_err = |source| CalibrationSaveError {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(write_err)?;
        let body = toml::to_string(self).map_err(|e| CalibrationSaveError {
            path: path.display().to_string(),
            source: std::io::Error::other(e.to_string()),
        })?;
        let weights: Vec<String> = self
            .classifier
            .features
            .iter()
            .zip(&self.classifier.weights)
            .map(|(f, w)| format!("#   {f:24} {w:+.3}"))
            .collect();
        let text = format!(
            "# Gate calibration of '{}' (Kaipa et al. §4.2 and a classifier over all the evidence), written by `pickcell calibrate`.\n# Made from: {}.\n# Classifier weights (log-odds per standard deviation of each feature):\n{}\n# Reproducible from its inputs; re-run rather than edit.\n{body}",
            self.part,
            self.made_from.join("; "),
            weights.join("\n")
        );
        std::fs::write(&path, text).map_err(write_err)?;
        Ok(path)
    }
}
