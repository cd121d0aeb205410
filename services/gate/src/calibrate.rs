//! Calibration of the gate (§4.2): the ideal signature from a cuboid, and the per-part normal
//! model of dissimilarity from synthetic reference clouds.
//!
//! Reference clouds are made the way the paper makes them: the part alone in a simulated scene,
//! resting in a random stable posture at the working distance, seen by the cell's simulated
//! camera with its depth noise and its dropout that prefers depth discontinuities. The matcher
//! runs on each; the correct matches (within 2 mm and 2° of the truth, symmetry-aware) give the
//! dissimilarities whose mean and standard deviation are μ and σ, and the pose errors whose RMS
//! per axis are σ_p and σ_o. Everything derives from one seed, so a calibration is reproducible.

use crate::{Grid, observe, signature};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::{SimCamera, SimCameraConfig};
use matcher::features::CloudView;
use matcher::{Matcher, camera_centre, pose_error};
use nalgebra::Point3;
use parry3d::query::PointQuery;
use runtime::config::{CameraSection, CellConfig};
use serde::{Deserialize, Serialize};
use shared_types::PointXyz;
use std::path::{Path, PathBuf};
use std::sync::Arc;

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
    /// Depth noise (1 σ), mm.
    pub depth_noise_mm: f64,
    /// Camera centre, mm (base frame).
    pub position_mm: [f64; 3],
}

/// A part's gate calibration (`<calibration-dir>/<part>.toml`).
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct Calibration {
    /// Part type.
    pub part: String,
    /// Seed the reference clouds derive from.
    pub seed: u64,
    /// Reference clouds generated.
    pub samples: usize,
    /// Of those, correct matches (the dissimilarities below).
    pub matched: usize,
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
    /// Every dissimilarity, for histograms.
    pub dissimilarities: Vec<f64>,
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

/// Errors calibrating.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The part (or the cuboid) could not be loaded.
    #[error(transparent)]
    Part(#[from] hw::part::PartLoadError),
    /// The matcher model could not be prepared.
    #[error(transparent)]
    Model(#[from] matcher::model::ModelPrepareError),
    /// A reference scene could not be generated.
    #[error(transparent)]
    Scene(#[from] hw::scene::SceneGenerateError),
    /// A reference frame could not be rendered.
    #[error(transparent)]
    Capture(#[from] hw::CameraCaptureError),
    /// Calibration needs the simulated camera's model of the sensor.
    #[error(
        "calibration renders synthetic reference clouds with the simulated camera: set [camera] kind = \"sim\" (with the real camera's resolution, pose and noise) in {0}"
    )]
    NotSimulated(String),
    /// Too few reference clouds were matched correctly to fit the model.
    #[error(
        "only {matched} of {samples} reference clouds of '{part}' were matched within 2 mm / 2° (need at least {needed}): the matcher cannot find this part reliably with this camera"
    )]
    TooFewMatches {
        /// Part.
        part: String,
        /// Correct matches.
        matched: usize,
        /// Clouds generated.
        samples: usize,
        /// Minimum needed.
        needed: usize,
    },
    /// The cuboid was never matched, so there is no ideal signature.
    #[error(
        "the calibration cuboid '{0}' was not matched in any of its frames: no ideal signature"
    )]
    NoIdeal(String),
    /// Writing the file failed.
    #[error("cannot write {path}: {source}")]
    Write {
        /// The file.
        path: String,
        /// Cause.
        source: std::io::Error,
    },
}

/// How to calibrate.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    /// Reference clouds.
    pub samples: usize,
    /// Seed.
    pub seed: u64,
    /// Signature grid.
    pub grid: Grid,
    /// Frames of the cuboid for the ideal signature.
    pub ideal_frames: usize,
    /// The cuboid part type (three orthogonal planes exposed, like the paper's object).
    pub cuboid: String,
    /// Override the camera resolution (width; height keeps the aspect), for quick runs.
    pub width: Option<u32>,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            samples: 100,
            seed: 1,
            grid: Grid::DEFAULT,
            ideal_frames: 6,
            cuboid: "calibration-block".into(),
            width: None,
        }
    }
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
        if c.ideal.iter().any(|v| !(0.0..=1.0).contains(v)) {
            return Err(bad("ideal values must lie in [0, 1]".into()));
        }
        Ok(c)
    }

    /// Writes the calibration to `dir` (created) and returns the file.
    pub fn save(&self, dir: &Path) -> Result<PathBuf, CalibrateError> {
        let path = Self::path(dir, &self.part);
        let write_err = |source| CalibrateError::Write {
            path: path.display().to_string(),
            source,
        };
        std::fs::create_dir_all(dir).map_err(write_err)?;
        let body = toml::to_string(self).map_err(|e| CalibrateError::Write {
            path: path.display().to_string(),
            source: std::io::Error::other(e.to_string()),
        })?;
        let text = format!(
            "# Gate calibration of '{}' (Kaipa et al. §4.2), written by `pickcell calibrate --part {} --samples {} --seed {}`.\n# Reproducible from the seed with the same camera settings; re-run rather than edit.\n{body}",
            self.part, self.part, self.samples, self.seed
        );
        std::fs::write(&path, text).map_err(write_err)?;
        Ok(path)
    }
}

/// The simulated camera of the cell, possibly at another width.
fn camera_of(cfg: &CellConfig, width: Option<u32>) -> Result<SimCameraConfig, CalibrateError> {
    let CameraSection::Sim(c) = &cfg.camera else {
        return Err(CalibrateError::NotSimulated(cfg.path.display().to_string()));
    };
    let mut c = c.clone();
    if let Some(w) = width {
        c.focal_length_px *= w as f64 / c.width as f64;
        c.height = (c.height as u64 * w as u64 / c.width as u64) as u32;
        c.width = w;
    }
    Ok(c)
}

/// One synthetic reference frame: `part` alone, resting in the posture `seed` gives.
fn reference_frame(
    cfg: &CellConfig,
    cam: &SimCameraConfig,
    part: &Arc<PartModel>,
    seed: u64,
) -> Result<(SimScene, Vec<PointXyz>, hw::FrameInfo), CalibrateError> {
    let scene = SimScene::generate(&cfg.bin, vec![part.clone()], &[1], Layout::Separated, seed)?;
    let mut c = cam.clone();
    c.seed = seed;
    let mut camera = SimCamera::new(c, scene.clone());
    let mut buf = vec![PointXyz::NAN; (cam.width * cam.height) as usize];
    let info = camera.capture(&mut buf)?;
    Ok((scene, buf, info))
}

fn view_of<'a>(buf: &'a [PointXyz], cam: &SimCameraConfig, info: &hw::FrameInfo) -> CloudView<'a> {
    CloudView {
        points: buf,
        width: cam.width as usize,
        height: cam.height as usize,
        camera: camera_centre(&info.base_from_camera),
        pixel_m: 1.0 / info.intrinsics.fx,
    }
}

/// The ideal signature (§4.2, Fig. 12): the cuboid matched in `frames` reference frames, and the
/// point-to-plane distances of the scene points on its faces to the matched model's planes (the
/// model is the mesh itself: a cuboid's faces are exact planes), pooled. Points within 3 mm of
/// the floor are left out (they belong to the floor as much as to the block).
pub fn ideal_signature(
    cfg: &CellConfig,
    opts: &CalibrateOptions,
) -> Result<Vec<f64>, CalibrateError> {
    let cam = camera_of(cfg, opts.width)?;
    let cuboid = Arc::new(PartModel::load(&cfg.parts_dir(), &opts.cuboid)?);
    let m = Matcher::new(&cuboid, matcher::stage::params_for(cfg))?;
    let mut dist = Vec::new();
    for f in 0..opts.ideal_frames {
        let (scene, buf, info) =
            reference_frame(cfg, &cam, &cuboid, opts.seed.wrapping_mul(7919) + f as u64)?;
        let out = m.find(
            view_of(&buf, &cam, &info),
            &info.base_from_camera,
            info.intrinsics,
        );
        let Some(best) = out.found.first() else {
            continue;
        };
        let Some(truth) = scene.parts.first() else {
            continue;
        };
        let (ep, er) = pose_error(
            &best.base_from_part,
            &truth.base_from_part,
            &m.model.symmetry,
        );
        if ep > 0.002 || er > 2f64.to_radians() {
            continue;
        }
        let part_from_base = best.base_from_part.inverse();
        for p in buf.iter().filter(|p| p.is_valid() && p.z > 0.003) {
            let q = part_from_base * Point3::new(p.x as f64, p.y as f64, p.z as f64);
            let proj = m
                .model
                .mesh
                .project_local_point(&q.cast::<f32>(), false)
                .point;
            let d = (proj.cast::<f64>() - q).norm();
            if d <= 0.003 {
                dist.push(d);
            }
        }
    }
    if dist.is_empty() {
        return Err(CalibrateError::NoIdeal(opts.cuboid.clone()));
    }
    Ok(signature(&dist, &opts.grid))
}

/// Calibrates `part`: `progress(done, total)` is called after every reference cloud.
pub fn calibrate(
    cfg: &CellConfig,
    part: &str,
    opts: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Calibration, CalibrateError> {
    let cam = camera_of(cfg, opts.width)?;
    let ideal = ideal_signature(cfg, opts)?;
    let model = Arc::new(PartModel::load(&cfg.parts_dir(), part)?);
    let m = Matcher::new(&model, matcher::stage::params_for(cfg))?;
    let all: Vec<usize> = (0..m.model.points.len()).collect();
    let score = matcher::MatcherParams::default().score;
    let (mut ds, mut ep2, mut er2, mut filt) = (Vec::new(), 0.0, 0.0, 0.0);
    for s in 0..opts.samples {
        let seed = opts.seed.wrapping_mul(1_000_003).wrapping_add(s as u64);
        let (scene, buf, info) = reference_frame(cfg, &cam, &model, seed)?;
        let view = view_of(&buf, &cam, &info);
        let out = m.find(view, &info.base_from_camera, info.intrinsics);
        progress(s + 1, opts.samples);
        let (Some(best), Some(truth)) = (out.found.first(), scene.parts.first()) else {
            continue;
        };
        let (ep, er) = pose_error(
            &best.base_from_part,
            &truth.base_from_part,
            &m.model.symmetry,
        );
        if ep > 0.002 || er > 2f64.to_radians() {
            continue;
        }
        let obs = observe(
            &m.model,
            &all,
            view,
            &info.base_from_camera,
            info.intrinsics,
            &best.base_from_part,
            &opts.grid,
            &ideal,
            &score,
        );
        ds.push(obs.dissimilarity);
        filt += obs.filtered_fraction;
        ep2 += ep * ep;
        er2 += er * er;
    }
    let needed = 5.min(opts.samples).max(3);
    if ds.len() < needed {
        return Err(CalibrateError::TooFewMatches {
            part: part.into(),
            matched: ds.len(),
            samples: opts.samples,
            needed,
        });
    }
    let n = ds.len() as f64;
    let mean = ds.iter().sum::<f64>() / n;
    let std_dev = (ds.iter().map(|d| (d - mean) * (d - mean)).sum::<f64>() / (n - 1.0)).sqrt();
    let median = |v: &mut Vec<f64>| {
        v.sort_by(f64::total_cmp);
        let m = v.len() / 2;
        if v.len().is_multiple_of(2) {
            (v[m - 1] + v[m]) / 2.0
        } else {
            v[m]
        }
    };
    let mu = median(&mut ds.clone());
    let sigma = 1.4826 * median(&mut ds.iter().map(|d| (d - mu).abs()).collect());
    Ok(Calibration {
        part: part.into(),
        seed: opts.seed,
        samples: opts.samples,
        matched: ds.len(),
        camera: CalibratedCamera {
            width: cam.width,
            height: cam.height,
            focal_length_px: cam.focal_length_px,
            depth_noise_mm: cam.depth_noise_mm,
            position_mm: cam.position_mm,
        },
        grid_max_mm: opts.grid.max_m * 1e3,
        grid_steps: opts.grid.steps,
        ideal,
        mu,
        // A σ of exactly 0 (identical samples) would make the band empty.
        sigma: sigma.max(1e-4),
        mean,
        std_dev,
        sigma_position_mm: (ep2 / (3.0 * n)).sqrt() * 1e3,
        sigma_rotation_deg: (er2 / (3.0 * n)).sqrt().to_degrees(),
        mean_filtered_fraction: filt / n,
        dissimilarities: ds,
    })
}
