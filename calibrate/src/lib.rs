//! Calibrating the gate (§4.2 and beyond), offline: the ideal signature, the paper's per-part model
//! of dissimilarity, and the classifier that turns all the evidence of a match into the
//! probability that it is right.
//!
//! Labelled matches come from the matcher itself, run on frames whose truth is known:
//! - **synthetic** (the cold start): the part alone in a random stable posture (the paper's
//!   reference clouds), piled with other part types, other part types without it (every
//!   detection is wrong), and the part made 20 % smaller and larger (every detection of the
//!   nominal model is wrong), all rendered with the cell's simulated camera;
//! - **recordings** of the cell's own camera (scene exports: cloud + camera + truth);
//! - the cell's **journal** (answered interventions and singulated picks, with their frames).
//!
//! Every correct detection also gives a wrong one nearby (its pose moved 3–8 mm or turned 3–8°),
//! so the classifier learns what a near miss looks like. The ideal signature comes from the
//! part itself (point-to-mesh distances of the scene around its correct matches), or from the
//! calibration object the config names. Everything derives from one seed, so a calibration is
//! reproducible from its inputs; the file records what data it came from.

pub mod dataset;

use domain::cloud::{CloudView, camera_centre};
use gate::calibration::{
    CalibratedCamera, Calibration, CalibrationSaveError, FORMAT_VERSION, NOISE_REFERENCE_MM,
};
use gate::classifier::Logistic;
use gate::{FEATURES, Grid, observe, signature};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::{SimCamera, SimCameraConfig};
use matcher::Matcher;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::query::PointQuery;
use rand::SeedableRng;
use runtime::config::{CameraSection, CellConfig};

use shared_types::PointXyz;
use std::path::PathBuf;
use std::sync::Arc;

/// Errors calibrating.
#[derive(Debug, thiserror::Error)]
pub enum CalibrateError {
    /// The part (or the cuboid) could not be loaded.
    #[error(transparent)]
    Part(#[from] hw::part::PartLoadError),
    /// The matcher model could not be prepared.
    #[error(transparent)]
    Model(#[from] domain::model::ModelPrepareError),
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
    /// The ideal signature's object was never matched correctly, so there is no ideal.
    #[error(
        "'{0}' was not matched correctly in any of its frames: no ideal signature (is the camera able to see it?)"
    )]
    NoIdeal(String),
    /// The classifier could not be fitted.
    #[error(transparent)]
    Fit(#[from] gate::classifier::ClassifierFitError),
    /// A recording could not be read.
    #[error(transparent)]
    Recording(#[from] hw::recording::RecordingReadError),
    /// A recording's contents are unusable.
    #[error("recording {dir}: {message}")]
    BadRecording {
        /// The recording.
        dir: String,
        /// What is wrong.
        message: String,
    },
    /// `--recordings` without a folder.
    #[error("no recordings given: pass one or more scene-export folders after --recordings")]
    NoRecordings,
    /// None of the recordings shows the part.
    #[error(
        "none of the {recordings} recordings contains part '{part}' (their truth has: {seen}); record frames with the part in the bin"
    )]
    PartNotRecorded {
        /// Part.
        part: String,
        /// Recordings given.
        recordings: usize,
        /// Part types they contain.
        seen: String,
    },
    /// Writing the file failed.
    #[error(transparent)]
    Save(#[from] CalibrationSaveError),
}

/// How to calibrate.
#[derive(Debug, Clone)]
pub struct CalibrateOptions {
    /// Lone-part reference clouds; the piled, absent and rescaled frames scale with it
    /// (`piled_per_lone`, ¼ and ¼ per scale).
    pub samples: usize,
    /// Seed.
    pub seed: u64,
    /// Signature grid.
    pub grid: Grid,
    /// Frames of the calibration object for the ideal signature.
    pub ideal_frames: usize,
    /// The calibration object of the ideal signature (`gate.calibration-object`); `None`: the
    /// part itself.
    pub calibration_object: Option<String>,
    /// Override the camera resolution (width; height keeps the aspect), for quick runs.
    pub width: Option<u32>,
    /// L2 penalty of the classifier fit.
    pub l2: f64,
    /// `--from-journal`: the kept frames' right matches weigh this many times the synthetic
    /// right matches together (each kept example repeated, at most 10 × this).
    pub journal_weight: f64,
    /// The near misses made beside each right match (wrong examples): moved this far (m) or
    /// turned this far (the same numbers in degrees ÷ 1000), lower and upper end; `None`: none.
    pub near_miss_m: Option<(f64, f64)>,
    /// Piled frames (the part among other types) per lone frame.
    pub piled_per_lone: f64,
    /// Heaped frames (eight of the part piled, nothing else: a bin of one part type, where
    /// neighbours of the same shape touch and cover each other) per lone frame.
    pub heaped_per_lone: f64,
}

impl Default for CalibrateOptions {
    fn default() -> Self {
        Self {
            samples: 100,
            seed: 1,
            grid: Grid::DEFAULT,
            ideal_frames: 6,
            calibration_object: None,
            width: None,
            l2: 1.0,
            journal_weight: 1.0,
            near_miss_m: Some((0.003, 0.008)),
            piled_per_lone: 1.5,
            heaped_per_lone: 0.5,
        }
    }
}

/// Part type `part` from the cell's parts folder and the cell's matcher for it.
fn cell_matcher(cfg: &CellConfig, part: &str) -> Result<(Arc<PartModel>, Matcher), CalibrateError> {
    let model = Arc::new(PartModel::load(&cfg.parts_dir(), part)?);
    let m = Matcher::new(&model, matcher::stage::params_for(cfg))?;
    Ok((model, m))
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

/// A labelled match: the evidence of one posture and whether it is right.
#[derive(Debug, Clone)]
pub struct Example {
    /// The feature vector ([`FEATURES`]).
    pub features: Vec<f64>,
    /// Right part within 2 mm and 2° of a true instance.
    pub right: bool,
    /// Its signature dissimilarity.
    pub dissimilarity: f64,
    /// Its filtered fraction.
    pub filtered: f64,
    /// Position and rotation error against the nearest true instance (right matches only).
    pub error: Option<(f64, f64)>,
}

/// What the evidence needs of a frame.
pub struct FrameRef<'a> {
    /// The cloud.
    pub view: CloudView<'a>,
    /// Camera pose.
    pub base_from_camera: Isometry3<f64>,
    /// Intrinsics (fx = 0 for an unorganised cloud).
    pub intrinsics: shared_types::Intrinsics,
}

/// Whether `pose` lies within `radius` of a listed instance's origin: a wrong pose of a known
/// part rather than a match somewhere a partial label says nothing about.
pub fn near_a_label(pose: &Isometry3<f64>, truths: &[Isometry3<f64>], radius: f64) -> bool {
    truths
        .iter()
        .any(|t| (t.translation.vector - pose.translation.vector).norm() <= radius)
}

/// What a matcher gives for one recorded frame: its detections, and where a partial label has
/// none of them right, the refinement of the label (the pose a person gave, refined, is a
/// detection the search alone may not return).
pub fn detections_of(
    m: &Matcher,
    frame: &FrameRef,
    truths: &[Isometry3<f64>],
    partial: bool,
) -> Vec<matcher::Found> {
    let mut found = m
        .find(frame.view, &frame.base_from_camera, frame.intrinsics)
        .found;
    if partial {
        for t in truths {
            let have = found.iter().any(|f| {
                is_right(
                    &f.base_from_part,
                    std::slice::from_ref(t),
                    &m.model.symmetry,
                )
                .is_some()
            });
            if have {
                continue;
            }
            let r = m.refine_from(
                frame.view,
                &frame.base_from_camera,
                frame.intrinsics,
                t,
                None,
            );
            found.extend(r.found.into_iter().take(1));
        }
    }
    found
}

/// Within 2 mm and 2° of a true instance (up to the part's symmetry).
pub fn is_right(
    pose: &Isometry3<f64>,
    truths: &[Isometry3<f64>],
    sym: &[nalgebra::UnitQuaternion<f64>],
) -> Option<(f64, f64)> {
    matcher::nearest_pose_error(pose, truths, sym).filter(|e| right_error(*e))
}

/// True if a (position m, rotation rad) error makes a detection right: within 2 mm and 2°.
pub fn right_error(e: (f64, f64)) -> bool {
    e.0 <= 0.002 && e.1 <= 2f64.to_radians()
}

/// The evidence of `pose` in `frame` for `model` (every model point), against `ideal`.
pub fn evidence_at(
    model: &domain::model::Model,
    frame: &FrameRef,
    pose: &Isometry3<f64>,
    sigma_p_m: f64,
    grid: &Grid,
    ideal: &[f64],
) -> (gate::Evidence, gate::Observation) {
    let all: Vec<usize> = (0..model.points.len()).collect();
    let score = matcher::MatcherParams::default().score;
    let obs = observe(
        model,
        &all,
        frame.view,
        &frame.base_from_camera,
        frame.intrinsics,
        pose,
        grid,
        ideal,
        &score,
        Some(NOISE_REFERENCE_MM * 1e-3),
    );
    (obs.evidence(sigma_p_m), obs)
}

/// What the distances around `pose` in `frame` are divided by ([`gate::noise_scale`] against
/// [`NOISE_REFERENCE_MM`]): the ideal signature's distances are scaled as the judged ones are.
pub fn frame_noise_scale(
    model: &domain::model::Model,
    frame: &FrameRef,
    pose: &Isometry3<f64>,
) -> f64 {
    let noise = gate::evidence::surface_noise_m(
        &frame.view,
        &frame.intrinsics,
        &frame.base_from_camera.inverse(),
        &(pose * Point3::origin()),
        model.radius,
    );
    gate::noise_scale(noise, Some(NOISE_REFERENCE_MM * 1e-3))
}

/// Labels every detection in one frame against `truths`, and adds a near miss (the pose moved
/// 3–8 mm or turned 3–8° by default: `opts.near_miss_m`) for every right one.
/// With `partial` labels a detection that is not right and lies beyond the part's radius of
/// every listed instance is skipped (nothing is known about that part of the frame).
#[allow(clippy::too_many_arguments)]
pub fn frame_examples(
    model: &domain::model::Model,
    frame: &FrameRef,
    found: &[matcher::Found],
    truths: &[Isometry3<f64>],
    partial: bool,
    opts: &CalibrateOptions,
    ideal: &[f64],
    rng: &mut impl rand::Rng,
) -> Vec<Example> {
    let grid = &opts.grid;
    let mut out = Vec::new();
    for f in found {
        let err = is_right(&f.base_from_part, truths, &model.symmetry);
        if err.is_none() && partial && !near_a_label(&f.base_from_part, truths, model.radius) {
            continue;
        }
        let (e, obs) = evidence_at(
            model,
            frame,
            &f.base_from_part,
            f.sigma_position_m,
            grid,
            ideal,
        );
        out.push(Example {
            features: e.features(),
            right: err.is_some(),
            dissimilarity: obs.dissimilarity,
            filtered: obs.filtered_fraction,
            error: err,
        });
        let Some((lo, hi)) = opts.near_miss_m.filter(|_| err.is_some()) else {
            continue;
        };
        let unit = |rng: &mut dyn rand::RngCore| {
            let v = Vector3::new(
                rand::Rng::random_range(rng, -1.0..1.0f64),
                rand::Rng::random_range(rng, -1.0..1.0f64),
                rand::Rng::random_range(rng, -1.0..1.0f64),
            );
            v.try_normalize(1e-9).unwrap_or_else(Vector3::x)
        };
        let near = if rng.random_bool(0.5) {
            let t = unit(rng) * rng.random_range(lo..hi);
            Isometry3::from_parts(nalgebra::Translation3::from(t), Default::default())
                * f.base_from_part
        } else {
            let axis = nalgebra::Unit::new_normalize(unit(rng));
            let r = nalgebra::UnitQuaternion::from_axis_angle(
                &axis,
                rng.random_range(lo * 1e3..hi * 1e3).to_radians(),
            );
            let c = f.base_from_part.translation.vector;
            Isometry3::from_parts(
                nalgebra::Translation3::from(c),
                r * f.base_from_part.rotation,
            )
        };
        // A near miss is wrong only if it is beyond 2 mm / 2° of every instance.
        if is_right(&near, truths, &model.symmetry).is_none() {
            let (e, obs) = evidence_at(model, frame, &near, f.sigma_position_m, grid, ideal);
            out.push(Example {
                features: e.features(),
                right: false,
                dissimilarity: obs.dissimilarity,
                filtered: obs.filtered_fraction,
                error: None,
            });
        }
    }
    out
}

/// Point-to-mesh distances (≤ 3 mm) of the scene points around a right match, more than 3 mm
/// above the floor: sensor noise only, the ideal signature's data (§4.2, Fig. 12).
pub fn ideal_distances(
    model: &domain::model::Model,
    pose: &Isometry3<f64>,
    points: &[PointXyz],
    floor_z_m: f64,
) -> Vec<f64> {
    let part_from_base = pose.inverse();
    let c = pose.translation.vector;
    let r2 = (model.radius + 0.005).powi(2);
    points
        .iter()
        .filter(|p| p.is_valid() && (p.z as f64) > floor_z_m + 0.003)
        .filter(|p| {
            let d = Vector3::new(p.x as f64, p.y as f64, p.z as f64) - c;
            d.norm_squared() <= r2
        })
        .filter_map(|p| {
            let q = part_from_base * Point3::new(p.x as f64, p.y as f64, p.z as f64);
            let proj = model
                .mesh
                .project_local_point(&q.cast::<f32>(), false)
                .point;
            let d = (proj.cast::<f64>() - q).norm();
            (d <= 0.003).then_some(d)
        })
        .collect()
}

/// The ideal signature from the calibration object `object` (the cuboid method): matched in
/// `opts.ideal_frames` reference frames.
fn object_ideal(
    cfg: &CellConfig,
    cam: &SimCameraConfig,
    object: &str,
    opts: &CalibrateOptions,
) -> Result<Vec<f64>, CalibrateError> {
    let (part, m) = cell_matcher(cfg, object)?;
    lone_ideal(cfg, cam, &part, &m, opts.ideal_frames, opts)
}

/// The ideal signature from `frames` lone-part reference frames of `part`: the point-to-mesh
/// distances around each frame's first detection when it is right (sensor noise only).
fn lone_ideal(
    cfg: &CellConfig,
    cam: &SimCameraConfig,
    part: &Arc<PartModel>,
    m: &Matcher,
    frames: usize,
    opts: &CalibrateOptions,
) -> Result<Vec<f64>, CalibrateError> {
    let mut dist = Vec::new();
    for f in 0..frames {
        let (scene, buf, info) =
            reference_frame(cfg, cam, part, opts.seed.wrapping_mul(7919) + f as u64)?;
        let out = m.find(
            view_of(&buf, cam, &info),
            &info.base_from_camera,
            info.intrinsics,
        );
        let truths: Vec<_> = scene.parts.iter().map(|p| p.base_from_part).collect();
        if let Some(best) = out.found.first()
            && is_right(&best.base_from_part, &truths, &m.model.symmetry).is_some()
        {
            let frame = FrameRef {
                view: view_of(&buf, cam, &info),
                base_from_camera: info.base_from_camera,
                intrinsics: info.intrinsics,
            };
            let s = frame_noise_scale(&m.model, &frame, &best.base_from_part);
            dist.extend(
                ideal_distances(&m.model, &best.base_from_part, &buf, 0.0)
                    .into_iter()
                    .map(|d| d / s),
            );
        }
    }
    if dist.is_empty() {
        return Err(CalibrateError::NoIdeal(part.name.clone()));
    }
    Ok(signature(&dist, &opts.grid))
}

/// Fits the calibration of `part` from labelled examples.
#[allow(clippy::too_many_arguments)]
pub fn fit(
    part: &str,
    examples: &[Example],
    ideal: Vec<f64>,
    camera: CalibratedCamera,
    made_from: Vec<String>,
    samples: usize,
    opts: &CalibrateOptions,
) -> Result<Calibration, CalibrateError> {
    let right: Vec<&Example> = examples.iter().filter(|e| e.right).collect();
    let needed = 5;
    if right.len() < needed {
        return Err(CalibrateError::TooFewMatches {
            part: part.into(),
            matched: right.len(),
            samples,
            needed,
        });
    }
    let x: Vec<Vec<f64>> = examples.iter().map(|e| e.features.clone()).collect();
    let y: Vec<bool> = examples.iter().map(|e| e.right).collect();
    let classifier = Logistic::fit(&FEATURES, &x, &y, opts.l2)?;
    let ds: Vec<f64> = right.iter().map(|e| e.dissimilarity).collect();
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
    let (ep2, er2) = right
        .iter()
        .filter_map(|e| e.error)
        .fold((0.0, 0.0), |a, (p, r)| (a.0 + p * p, a.1 + r * r));
    Ok(Calibration {
        format_version: FORMAT_VERSION,
        part: part.into(),
        made_from,
        examples_right: right.len(),
        examples_wrong: examples.len() - right.len(),
        seed: opts.seed,
        samples,
        matched: right.len(),
        camera,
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
        mean_filtered_fraction: right.iter().map(|e| e.filtered).sum::<f64>() / n,
        dissimilarities: ds,
        classifier,
        noise_reference_mm: Some(NOISE_REFERENCE_MM),
    })
}

/// The synthetic frames of a calibration: (kind, part types with their counts, layout, the
/// model instances that count as the target).
enum Kind {
    Lone,
    Piled,
    Heaped,
    Absent,
    Scaled(f64),
}

/// Calibrates `part` from synthetic frames of the cell's simulated camera (the cold start):
/// `progress(done, total)` is called after every frame.
pub fn calibrate(
    cfg: &CellConfig,
    part: &str,
    opts: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Calibration, CalibrateError> {
    let s = synthetic_examples(cfg, part, opts, None, progress)?;
    fit(
        part,
        &s.examples,
        s.ideal,
        s.camera,
        vec![s.made_from],
        s.samples,
        opts,
    )
}

/// The labelled matches of the synthetic frames, with the ideal signature they were judged by.
struct Synthetic {
    examples: Vec<Example>,
    ideal: Vec<f64>,
    camera: CalibratedCamera,
    made_from: String,
    samples: usize,
}

/// `ideal`: the ideal signature to judge by (else the calibration object's, or the part's own
/// on the simulated camera).
fn synthetic_examples(
    cfg: &CellConfig,
    part: &str,
    opts: &CalibrateOptions,
    ideal: Option<(Vec<f64>, &str)>,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Synthetic, CalibrateError> {
    let cam = camera_of(cfg, opts.width)?;
    let (model, m) = cell_matcher(cfg, part)?;
    let others: Vec<Arc<PartModel>> = cfg
        .all_part_names()?
        .into_iter()
        .filter(|n| n != part)
        .filter_map(|n| PartModel::load(&cfg.parts_dir(), &n).ok())
        .map(Arc::new)
        .collect();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(opts.seed ^ 0xCA11_B8A7E);
    // The ideal signature first: the named calibration object, or the part's own right matches.
    let (ideal, ideal_from) = match (ideal, &opts.calibration_object) {
        (Some((v, from)), _) => (v, from.to_string()),
        (None, Some(obj)) => (object_ideal(cfg, &cam, obj, opts)?, obj.clone()),
        (None, None) => (
            lone_ideal(cfg, &cam, &model, &m, opts.ideal_frames.max(1) * 2, opts)?,
            "the part itself".to_string(),
        ),
    };
    let n = opts.samples;
    let mut plan: Vec<Kind> = Vec::new();
    plan.extend((0..n).map(|_| Kind::Lone));
    let piled = (n as f64 * opts.piled_per_lone.clamp(0.0, 10.0)).round() as usize;
    plan.extend((0..piled).map(|_| Kind::Piled));
    let heaped = (n as f64 * opts.heaped_per_lone.clamp(0.0, 10.0)).round() as usize;
    plan.extend((0..heaped).map(|_| Kind::Heaped));
    if !others.is_empty() {
        plan.extend((0..n / 4).map(|_| Kind::Absent));
    }
    plan.extend((0..n / 4).map(|_| Kind::Scaled(0.8)));
    plan.extend((0..n / 4).map(|_| Kind::Scaled(1.2)));
    let total = plan.len();
    let mut examples = Vec::new();
    let mut counts = [0usize; 5];
    for (k, kind) in plan.iter().enumerate() {
        let seed = opts.seed.wrapping_mul(1_000_003).wrapping_add(k as u64);
        let other = |i: usize| others[(seed as usize + i) % others.len().max(1)].clone();
        let (models, counts_k, layout, target_is_right) = match kind {
            Kind::Lone => (vec![model.clone()], vec![1], Layout::Separated, true),
            Kind::Piled if others.is_empty() => (vec![model.clone()], vec![4], Layout::Piled, true),
            Kind::Piled => (
                vec![model.clone(), other(0), other(1)],
                vec![2, 2, 1],
                Layout::Piled,
                true,
            ),
            Kind::Heaped => (vec![model.clone()], vec![8], Layout::Piled, true),
            Kind::Absent => (vec![other(0), other(2)], vec![2, 2], Layout::Piled, false),
            Kind::Scaled(s) => {
                let mut v = vec![Arc::new(model.scaled(*s))];
                let mut c = vec![2];
                if !others.is_empty() {
                    v.push(other(0));
                    c.push(2);
                }
                (v, c, Layout::Piled, false)
            }
        };
        counts[match kind {
            Kind::Lone => 0,
            Kind::Piled => 1,
            Kind::Absent => 2,
            Kind::Scaled(_) => 3,
            Kind::Heaped => 4,
        }] += 1;
        // A bin that cannot be generated (too full) is skipped, not an error.
        let Ok(scene) = SimScene::generate(&cfg.bin, models, &counts_k, layout, seed) else {
            progress(k + 1, total);
            continue;
        };
        let mut c = cam.clone();
        c.seed = seed;
        let mut camera = SimCamera::new(c, scene.clone());
        let mut buf = vec![PointXyz::NAN; (cam.width * cam.height) as usize];
        let info = camera.capture(&mut buf)?;
        let view = view_of(&buf, &cam, &info);
        let out = m.find(view, &info.base_from_camera, info.intrinsics);
        let truths: Vec<Isometry3<f64>> = if target_is_right {
            scene
                .parts
                .iter()
                .filter(|p| scene.models[p.model].name == part && p.model == 0)
                .map(|p| p.base_from_part)
                .collect()
        } else {
            Vec::new()
        };
        let frame = FrameRef {
            view,
            base_from_camera: info.base_from_camera,
            intrinsics: info.intrinsics,
        };
        examples.extend(frame_examples(
            &m.model, &frame, &out.found, &truths, false, opts, &ideal, &mut rng,
        ));
        progress(k + 1, total);
    }
    let made_from = format!(
        "synthetic: {} lone, {} piled, {} heaped (one type), {} absent-part and {} rescaled (80 %, 120 %) frames of the simulated camera ({} model, {} × {}, at {:?} mm), seed {}; ideal signature from {}",
        counts[0],
        counts[1],
        counts[4],
        counts[2],
        counts[3],
        cam.noise_model.name(),
        cam.width,
        cam.height,
        cam.position_mm,
        opts.seed,
        ideal_from
    );
    Ok(Synthetic {
        examples,
        ideal,
        camera: CalibratedCamera::of(&cam),
        made_from,
        samples: n,
    })
}

/// The frame of a recording as the evidence needs it.
pub fn recording_frame(r: &hw::recording::Recording) -> Result<FrameRef<'_>, CalibrateError> {
    let pose = r
        .camera
        .pose()
        .map_err(|message| CalibrateError::BadRecording {
            dir: r.dir.display().to_string(),
            message,
        })?;
    let organised = r.cloud.organised && r.cloud.height > 1;
    let intrinsics = if organised {
        r.camera.intrinsics()
    } else {
        shared_types::Intrinsics::default()
    };
    let view = CloudView {
        points: &r.cloud.points,
        width: if organised {
            r.cloud.width as usize
        } else {
            r.cloud.points.len()
        },
        height: if organised {
            r.cloud.height as usize
        } else {
            1
        },
        camera: camera_centre(&pose),
        pixel_m: if organised { 1.0 / r.camera.fx } else { 0.0 },
    };
    Ok(FrameRef {
        view,
        base_from_camera: pose,
        intrinsics,
    })
}

/// Reads the recordings of `dirs` and checks that at least one shows `part`.
fn read_recordings(
    cfg: &CellConfig,
    part: &str,
    dirs: &[PathBuf],
) -> Result<Vec<hw::recording::Recording>, CalibrateError> {
    if dirs.is_empty() {
        return Err(CalibrateError::NoRecordings);
    }
    let max_points = cfg.max_frame_points().max(1 << 22);
    let mut recs = Vec::new();
    for d in dirs {
        recs.push(hw::recording::Recording::read(d, max_points)?);
    }
    if recs.iter().all(|r| r.truths(part).is_empty()) {
        let seen: std::collections::BTreeSet<&str> = recs
            .iter()
            .flat_map(|r| r.parts.iter().map(|p| p.0.as_str()))
            .collect();
        return Err(CalibrateError::PartNotRecorded {
            part: part.into(),
            recordings: recs.len(),
            seen: seen.into_iter().collect::<Vec<_>>().join(", "),
        });
    }
    Ok(recs)
}

/// The labelled matches of recorded frames against `ideal` (`progress` counts frames from
/// `done0`).
fn recording_examples(
    m: &Matcher,
    part: &str,
    recs: &[hw::recording::Recording],
    found: &[Vec<matcher::Found>],
    ideal: &[f64],
    opts: &CalibrateOptions,
    progress: &mut dyn FnMut(usize),
) -> Result<Vec<Example>, CalibrateError> {
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(opts.seed ^ 0x005E_C04D);
    let mut examples = Vec::new();
    for (k, (r, f)) in recs.iter().zip(found).enumerate() {
        let frame = recording_frame(r)?;
        examples.extend(frame_examples(
            &m.model,
            &frame,
            f,
            &r.truths(part),
            r.partial,
            opts,
            ideal,
            &mut rng,
        ));
        progress(k + 1);
    }
    Ok(examples)
}

/// The detections of every recording, and the point-to-mesh distances around its right ones
/// (the data of an ideal signature); `progress(k)` after the k-th recording.
#[allow(clippy::type_complexity)]
fn recorded_detections(
    m: &Matcher,
    part: &str,
    recs: &[hw::recording::Recording],
    progress: &mut dyn FnMut(usize),
) -> Result<(Vec<Vec<matcher::Found>>, Vec<f64>), CalibrateError> {
    let mut found = Vec::new();
    let mut dist = Vec::new();
    for (k, r) in recs.iter().enumerate() {
        let frame = recording_frame(r)?;
        let truths = r.truths(part);
        let f = detections_of(m, &frame, &truths, r.partial);
        for d in f
            .iter()
            .filter(|d| is_right(&d.base_from_part, &truths, &m.model.symmetry).is_some())
        {
            let s = frame_noise_scale(&m.model, &frame, &d.base_from_part);
            dist.extend(
                ideal_distances(&m.model, &d.base_from_part, &r.cloud.points, 0.0)
                    .into_iter()
                    .map(|d| d / s),
            );
        }
        found.push(f);
        progress(k + 1);
    }
    Ok((found, dist))
}

/// The camera of the first recording, as a calibration records it.
fn recorded_camera(first: &hw::recording::Recording) -> CalibratedCamera {
    let pose = first.camera.pose().unwrap_or_default();
    let centre = camera_centre(&pose);
    let ahead = pose * Point3::new(0.0, 0.0, 1.0);
    CalibratedCamera {
        width: first.camera.width,
        height: first.camera.height,
        focal_length_px: first.camera.fx,
        depth_noise_mm: 0.0,
        position_mm: (centre.coords * 1e3).into(),
        look_at_mm: (ahead.coords * 1e3).into(),
        noise_model: "recorded".into(),
        mixed_pixel_filter_deg: 0.0,
    }
}

fn listing(dirs: &[PathBuf]) -> String {
    dirs.iter()
        .map(|d| d.display().to_string())
        .collect::<Vec<_>>()
        .join(", ")
}

/// Calibrates `part` from recorded frames with known poses (scene exports of the cell's own
/// camera: `cloud.ply`, `truth.toml`): every detection labelled by the truth, with a near miss
/// for each right one. Recordings without the part give wrong matches only.
pub fn calibrate_from_recordings(
    cfg: &CellConfig,
    part: &str,
    dirs: &[PathBuf],
    opts: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Calibration, CalibrateError> {
    let (_, m) = cell_matcher(cfg, part)?;
    let recs = read_recordings(cfg, part, dirs)?;
    // The ideal: the calibration object's, or the part's own right matches in the recordings.
    let n2 = recs.len() * 2;
    let (found, dist) = recorded_detections(&m, part, &recs, &mut |k| progress(k, n2))?;
    let ideal = match &opts.calibration_object {
        Some(obj) => {
            let cam = camera_of(cfg, opts.width)?;
            object_ideal(cfg, &cam, obj, opts)?
        }
        None if dist.is_empty() => return Err(CalibrateError::NoIdeal(part.to_string())),
        None => signature(&dist, &opts.grid),
    };
    let n = recs.len();
    let examples = recording_examples(&m, part, &recs, &found, &ideal, opts, &mut |k| {
        progress(n + k, n * 2)
    })?;
    let made_from = vec![format!("recordings ({}): {}", recs.len(), listing(dirs))];
    fit(
        part,
        &examples,
        ideal,
        recorded_camera(&recs[0]),
        made_from,
        recs.len(),
        opts,
    )
}

/// Refits `part` from what the cell saw (`pickcell calibrate --from-journal`): the synthetic
/// cold start of the configured camera (it holds the wrong matches: other part types, rescaled
/// parts) plus the frames the cell kept with a confirmed pose (partial labels: a singulated pick,
/// an operator's pose the matcher refined). The kept frames weigh as much together as the
/// synthetic right matches (each repeated up to 10 times), so a handful of frames of the real
/// camera moves the classifier.
pub fn calibrate_from_journal(
    cfg: &CellConfig,
    part: &str,
    dirs: &[PathBuf],
    opts: &CalibrateOptions,
    progress: &mut dyn FnMut(usize, usize),
) -> Result<Calibration, CalibrateError> {
    let (_, m) = cell_matcher(cfg, part)?;
    let recs = read_recordings(cfg, part, dirs)?;
    let recs: Vec<_> = recs
        .into_iter()
        .filter(|r| !r.truths(part).is_empty())
        .collect();
    let n = recs.len();
    let total = opts.samples * 2 + n * 2;
    // The ideal signature from the confirmed matches of the real camera (its own sensor
    // noise), unless a calibration object is named.
    let (found, dist) = recorded_detections(&m, part, &recs, &mut |k| progress(k, total))?;
    let ideal = (opts.calibration_object.is_none() && !dist.is_empty()).then(|| {
        (
            signature(&dist, &opts.grid),
            "the kept frames' confirmed matches",
        )
    });
    let mut p = |k: usize, t: usize| progress(n + k * opts.samples * 2 / t.max(1), total);
    let base = synthetic_examples(cfg, part, opts, ideal, &mut p)?;
    let kept = recording_examples(&m, part, &recs, &found, &base.ideal, opts, &mut |k| {
        progress(n + opts.samples * 2 + k, total)
    })?;
    let synth_right = base.examples.iter().filter(|e| e.right).count();
    let kept_right = kept.iter().filter(|e| e.right).count();
    let w = opts.journal_weight.max(0.0);
    let repeat = ((w * synth_right as f64 / kept_right.max(1) as f64).round() as usize)
        .clamp(1, (10.0 * w.max(1.0)) as usize);
    let mut examples = base.examples;
    for _ in 0..repeat {
        examples.extend(kept.iter().cloned());
    }
    let made_from = vec![
        base.made_from,
        format!(
            "the cell's kept frames ({n}; {kept_right} confirmed matches and {} wrong or near-miss poses, each counted {repeat} times): {}",
            kept.len() - kept_right,
            listing(&recs.iter().map(|r| r.dir.clone()).collect::<Vec<_>>())
        ),
    ];
    fit(
        part,
        &examples,
        base.ideal,
        base.camera,
        made_from,
        base.samples + n,
        opts,
    )
}
