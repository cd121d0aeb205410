//! The confidence gate (Kaipa et al. §4.2): does the cell trust a match?
//!
//! A match's *signature* ξ(d_t) is the fraction of the visible (filtered) model points whose
//! nearest scene point is within d_t, over a grid of d_t. The *ideal* signature is what sensor
//! noise alone produces: point-to-plane distances of a cuboid's observed faces to its matched
//! planes (the paper's calibration object). The *dissimilarity* of a signature is the ratio of the
//! areas under the two curves, `D = A(ξ_observed) / A(ξ_ideal)` over [0, d_max] (1 = as good as
//! sensor noise allows; points farther than the sensor explains pull it down; the paper's area
//! comparison, normalised so its calibrated μ = 0.9751 reads the same way). A per-part model
//! (μ, σ) of D over correct matches of synthetic reference clouds is the part's calibration
//! (`calibrate`; μ the median and σ 1.4826 × the median absolute deviation, see there); the gate accepts a match whose D lies in μ ± kσ and whose filtered
//! fraction is at most the limit (70 % in the paper), and says why otherwise.

pub mod calibration;
pub mod classifier;
pub mod evidence;
pub mod stage;

pub use calibration::{Calibration, CalibrationLoadError};
pub use evidence::{Evidence, FEATURES};

use domain::cloud::CloudView;
use domain::model::Model;
use domain::visibility::{PointFate, ScoreParams, ScoreScene, camera_in_part, point_fate};
use nalgebra::{Isometry3, Point3, Vector3};
use serde::{Deserialize, Serialize};
use shared_types::{Intrinsics, reason};

/// The d_t grid of a signature: `steps` thresholds evenly spaced in (0, `max_m`].
#[derive(Debug, Clone, Copy, PartialEq, Serialize, Deserialize)]
pub struct Grid {
    /// Largest threshold, metres.
    pub max_m: f64,
    /// Number of thresholds.
    pub steps: usize,
}

impl Grid {
    /// 0.05 mm steps up to 3 mm: ten times the default depth noise (0.3 mm).
    pub const DEFAULT: Grid = Grid {
        max_m: 0.003,
        steps: 60,
    };

    /// Threshold `k` (0-based), metres.
    pub fn threshold(&self, k: usize) -> f64 {
        self.max_m * (k + 1) as f64 / self.steps.max(1) as f64
    }
}

/// ξ(d_t): the fraction of `distances` at most each threshold of `grid`. Non-finite distances
/// count as beyond every threshold. Non-decreasing by construction (sorted counting).
pub fn signature(distances: &[f64], grid: &Grid) -> Vec<f64> {
    let mut d: Vec<f64> = distances
        .iter()
        .copied()
        .filter(|x| x.is_finite())
        .collect();
    d.sort_by(f64::total_cmp);
    let n = distances.len().max(1) as f64;
    (0..grid.steps)
        .map(|k| {
            let t = grid.threshold(k);
            d.partition_point(|&x| x <= t) as f64 / n
        })
        .collect()
}

/// Area under a signature over [0, d_max] (right Riemann sum), metres.
pub fn area(sig: &[f64], grid: &Grid) -> f64 {
    sig.iter().sum::<f64>() * grid.max_m / grid.steps.max(1) as f64
}

/// D = A(observed) / A(ideal); 0 if the ideal has no area.
pub fn dissimilarity(observed: &[f64], ideal: &[f64], grid: &Grid) -> f64 {
    let a = area(ideal, grid);
    if a > 0.0 {
        area(observed, grid) / a
    } else {
        0.0
    }
}

/// What the gate computed for one posture.
#[derive(Debug, Clone, Default)]
pub struct Observation {
    /// ξ over the grid.
    pub signature: Vec<f64>,
    /// D against the ideal.
    pub dissimilarity: f64,
    /// Fraction of the model points filtered out (facing away, hidden by the part itself or by
    /// other objects).
    pub filtered_fraction: f64,
    /// Visible model points the signature is over.
    pub visible: usize,
    /// Of those, where the camera saw farther than the model (free space where it claims
    /// surface).
    pub seen_through: usize,
    /// Camera-facing model points hidden less than `occluder_min_m` behind an observed surface.
    pub hidden_shallow: usize,
    /// Camera-facing model points (visible or hidden by the scene).
    pub facing: usize,
    /// Of those, within [`SUPPORT_M`] of the scene.
    pub supported: usize,
    /// Mean |cos| between model and scene normals at supported points (1 if none measured).
    pub normal_agreement: f64,
    /// The outline continuation ([`evidence::continuation`]).
    pub continuation: f64,
    /// Observed points inside the solid per visible point ([`evidence::inside`]).
    pub inside: f64,
    /// ρ of the visible points (distances as in the signature, truncated at 10 mm; free space
    /// where the model claims surface counts as 10 mm), metres.
    pub rho_m: f64,
    /// ξ(0.5 mm).
    pub xi_05: f64,
    /// The scene's point-to-plane noise around the part (1 σ, metres;
    /// [`evidence::surface_noise_m`]), `None` where it cannot be measured.
    pub noise_m: Option<f64>,
    /// What the distances were divided by: that noise over the calibration's reference noise
    /// (1 for a calibration without one, or where the noise is not measured).
    pub noise_scale: f64,
}

impl Observation {
    /// The evidence vector of this observation for a detection whose own position uncertainty
    /// is `sigma_p_m`.
    pub fn evidence(&self, sigma_p_m: f64) -> Evidence {
        let v = self.visible.max(1) as f64;
        Evidence {
            dissimilarity: self.dissimilarity,
            rho_mm: self.rho_m * 1e3,
            filtered: self.filtered_fraction,
            hidden_shallow: self.hidden_shallow as f64 / self.facing.max(1) as f64,
            seen_through: self.seen_through as f64 / v,
            supported: self.supported as f64 / v,
            continuation: self.continuation,
            normal_disagreement: 1.0 - self.normal_agreement,
            inside: self.inside,
            xi_05: self.xi_05,
            // In the units of the reference camera, like the distances: a fit's σ grows with
            // the noise of what it fitted.
            sigma_position_mm: if sigma_p_m.is_finite() {
                sigma_p_m * 1e3
                    / if self.noise_scale > 0.0 {
                        self.noise_scale
                    } else {
                        1.0
                    }
            } else {
                100.0
            },
            visible: self.visible,
        }
    }
}

/// A visible model point within this of the scene supports the match, metres.
pub const SUPPORT_M: f64 = 0.001;

/// Settings of the gate.
#[derive(Debug, Clone, Copy)]
pub struct GateParams {
    /// Accept a match whose probability of being right is at least this.
    pub accept_probability: f64,
    /// Prior probability that a person's answer is right (see [`Gate::confirmed_by_operator`]).
    pub operator_prior: f64,
    /// Refuse outright when more than this fraction of the model is filtered out (too little
    /// is seen for any evidence to mean much).
    pub max_filtered: f64,
}

impl Default for GateParams {
    fn default() -> Self {
        Self {
            accept_probability: 0.7,
            operator_prior: 0.9,
            max_filtered: 0.97,
        }
    }
}

impl GateParams {
    /// The cell's `[gate]` settings.
    pub fn from_config(cfg: &runtime::config::CellConfig) -> GateParams {
        GateParams {
            accept_probability: cfg.gate.accept_probability,
            operator_prior: cfg.gate.operator_prior,
            max_filtered: cfg.gate.max_filtered,
        }
    }
}

/// The gate's judgement of one detection.
#[derive(Debug, Clone)]
pub struct Judgement {
    /// Signature, dissimilarity, filtered fraction and the other measurements.
    pub observation: Observation,
    /// The evidence the classifier weighed.
    pub evidence: Evidence,
    /// Probability that the match is right.
    pub probability: f64,
    /// What each feature ([`FEATURES`]) added to the log-odds.
    pub contributions: Vec<f64>,
    /// Trusted: probability at least the accept level (and not hidden beyond the limit).
    pub accept: bool,
    /// `reason::NONE`, `reason::LOW_PROBABILITY` or `reason::OCCLUDED`.
    pub reason: u32,
    /// A sentence for people.
    pub explanation: String,
    /// 1-σ position uncertainty for the planner: the calibrated σ_p, or the detection's own
    /// estimate if larger, metres.
    pub sigma_position_m: f64,
    /// 1-σ orientation uncertainty for the planner, radians (same rule).
    pub sigma_rotation_rad: f64,
}

/// Errors preparing a gate for a part.
#[derive(Debug, thiserror::Error)]
pub enum GatePrepareError {
    /// The part could not be loaded.
    #[error(transparent)]
    Part(#[from] hw::part::PartLoadError),
    /// The part's model could not be prepared.
    #[error(transparent)]
    Model(#[from] domain::model::ModelPrepareError),
    /// The part has no usable calibration.
    #[error(transparent)]
    Calibration(#[from] CalibrationLoadError),
    /// The calibration belongs to another part.
    #[error("calibration file {path} is for part '{found}', not '{part}'")]
    WrongPart {
        /// Part asked for.
        part: String,
        /// Part in the file.
        found: String,
        /// The file.
        path: String,
    },
}

/// The gate for one part type.
pub struct Gate {
    /// The part's calibration.
    pub calibration: Calibration,
    /// The matcher's model of the part (same sampling as the calibration).
    pub model: Model,
    /// Settings.
    pub params: GateParams,
    score: ScoreParams,
    all: Vec<usize>,
}

impl Gate {
    /// A gate for `part` with its calibration.
    pub fn new(
        part: &hw::part::PartModel,
        calibration: Calibration,
        params: GateParams,
    ) -> Result<Gate, GatePrepareError> {
        let model = Model::new(part, domain::model::DEFAULT_SPACING_M)?;
        Ok(Gate {
            calibration,
            all: (0..model.points.len()).collect(),
            model,
            params,
            score: ScoreParams::default(),
        })
    }

    /// The gate for `part` of the cell: its model from the parts folder, its calibration from the
    /// calibration folder (an error that says how to make one if there is none).
    pub fn for_part(
        cfg: &runtime::config::CellConfig,
        part: &str,
    ) -> Result<Gate, GatePrepareError> {
        let p = hw::part::PartModel::load(&cfg.parts_dir(), part)?;
        let calib = Calibration::load(&cfg.calibration_dir(), part)?;
        if calib.part != part {
            return Err(GatePrepareError::WrongPart {
                part: part.into(),
                found: calib.part.clone(),
                path: Calibration::path(&cfg.calibration_dir(), part)
                    .display()
                    .to_string(),
            });
        }
        Gate::new(&p, calib, GateParams::from_config(cfg))
    }

    /// Signature, dissimilarity and filtered fraction of `pose` in the cloud.
    pub fn observe(
        &self,
        view: CloudView,
        base_from_camera: &Isometry3<f64>,
        intrinsics: Intrinsics,
        pose: &Isometry3<f64>,
    ) -> Observation {
        observe(
            &self.model,
            &self.all,
            view,
            base_from_camera,
            intrinsics,
            pose,
            &self.calibration.grid(),
            &self.calibration.ideal,
            &self.score,
            self.calibration.noise_reference_mm.map(|x| x * 1e-3),
        )
    }

    /// Judges a detection at `pose` whose own uncertainty estimate is (`sigma_p`, `sigma_r`).
    pub fn judge(
        &self,
        view: CloudView,
        base_from_camera: &Isometry3<f64>,
        intrinsics: Intrinsics,
        pose: &Isometry3<f64>,
        sigma_p: f64,
        sigma_r: f64,
    ) -> Judgement {
        let obs = self.observe(view, base_from_camera, intrinsics, pose);
        let c = &self.calibration;
        let evidence = obs.evidence(sigma_p);
        let x = evidence.features();
        let probability = c.classifier.probability(&x);
        let contributions = c.classifier.contributions(&x);
        let finite_max = |a: f64, b: f64| if b.is_finite() { a.max(b) } else { a };
        let mut j = Judgement {
            observation: obs,
            evidence,
            probability,
            contributions,
            accept: false,
            reason: reason::NONE,
            explanation: String::new(),
            sigma_position_m: finite_max(c.sigma_position_mm * 1e-3, sigma_p),
            sigma_rotation_rad: finite_max(c.sigma_rotation_deg.to_radians(), sigma_r),
        };
        self.decide(&mut j, &x, "");
        j
    }

    /// The judgement of a detection a person's answer confirmed (refined from their pose and
    /// still near it, `detection_flags::OPERATOR_CONFIRMED`). The classifier learned the base
    /// rate of right matches among its calibration examples; here the person's answer is the
    /// prior instead, so the classifier's odds are multiplied by the prior odds of
    /// `GateParams::operator_prior` over the base rate's odds (Bayes' rule with the same
    /// likelihood ratio). A prior at or below the base rate changes nothing, and a match hidden
    /// beyond the limit stays refused.
    pub fn confirmed_by_operator(&self, mut j: Judgement) -> Judgement {
        let c = &self.calibration;
        let n = (c.examples_right + c.examples_wrong).max(1) as f64;
        let base = (c.examples_right as f64 / n).clamp(0.01, 0.99);
        let prior = self.params.operator_prior.clamp(0.0, 0.999);
        let logit = |p: f64| (p / (1.0 - p)).ln();
        let shift = if prior > base {
            logit(prior) - logit(base)
        } else {
            0.0
        };
        let alone = j.probability;
        let p = alone.clamp(1e-12, 1.0 - 1e-12);
        j.probability = 1.0 / (1.0 + (-(logit(p) + shift)).exp());
        let note = format!(
            "confirmed by a person (prior {prior:.2} for the calibration's base rate {base:.2}; the classifier alone {alone:.3}): "
        );
        let x = j.evidence.features();
        self.decide(&mut j, &x, &note);
        j
    }

    /// Accept or refuse `j` (features `x`) by its probability and filtered fraction, with the
    /// sentence for people (prefixed by `note`).
    fn decide(&self, j: &mut Judgement, x: &[f64], note: &str) {
        let level = self.params.accept_probability;
        let probability = j.probability;
        // The features that spoke loudest, for people.
        let mut loud: Vec<(usize, f64)> = j.contributions.iter().copied().enumerate().collect();
        loud.sort_by(|a, b| b.1.abs().total_cmp(&a.1.abs()));
        let said: Vec<String> = loud
            .iter()
            .take(3)
            .map(|(k, v)| format!("{} {:.3} ({:+.1})", FEATURES[*k], x[*k], v))
            .collect();
        let filtered = j.observation.filtered_fraction;
        (j.accept, j.reason, j.explanation) = if filtered > self.params.max_filtered {
            (
                false,
                reason::OCCLUDED,
                format!(
                    "{note}{:.0} % of the model is filtered out (limit {:.0} %): too little of the part is seen to trust the match",
                    filtered * 100.0,
                    self.params.max_filtered * 100.0
                ),
            )
        } else if probability < level {
            (
                false,
                reason::LOW_PROBABILITY,
                format!(
                    "{note}the match is right with probability {probability:.3}, below the accept level {level}: {}",
                    said.join(", ")
                ),
            )
        } else {
            (
                true,
                reason::NONE,
                format!(
                    "{note}right with probability {probability:.3} (accept level {level}): {}",
                    said.join(", ")
                ),
            )
        };
    }
}

/// A nearest scene point at most this far sideways of a model point is measured along the
/// model's normal, metres (about two pixel footprints at the working distance).
pub const LATERAL_M: f64 = 0.0015;

/// The observation of `model` (points `subset`) at `pose`: visibility as in the matcher (back
/// faces, self-occlusion, occlusion by the scene in an organised cloud), then nearest-neighbour
/// distances from the visible points to every scene point near the part (full resolution). A
/// visible point where the camera saw free space beyond it counts as unmatched at every d_t.
/// A nearest scene point within [`LATERAL_M`] sideways is measured along the model's normal
/// (so a correct match's signature is comparable with the point-to-plane ideal).
/// With `noise_reference_m` every distance is divided by [`noise_scale`] of the frame around the
/// part: the distances are then in the units of a camera whose noise is the reference, so a
/// calibration made on one sensor judges another's frames on the same footing.
#[allow(clippy::too_many_arguments)]
pub fn observe(
    model: &Model,
    subset: &[usize],
    view: CloudView,
    base_from_camera: &Isometry3<f64>,
    intrinsics: Intrinsics,
    pose: &Isometry3<f64>,
    grid: &Grid,
    ideal: &[f64],
    prm: &ScoreParams,
    noise_reference_m: Option<f64>,
) -> Observation {
    let centre = pose * Point3::origin();
    let reach = model.radius + grid.max_m + 0.005;
    let r2 = (reach * reach) as f32;
    let c = [centre.x as f32, centre.y as f32, centre.z as f32];
    let near: Vec<[f32; 3]> = view
        .points
        .iter()
        .filter(|p| p.is_valid())
        .map(|p| [p.x, p.y, p.z])
        .filter(|p| {
            let d = [p[0] - c[0], p[1] - c[1], p[2] - c[2]];
            d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= r2
        })
        .collect();
    let camera_from_base = base_from_camera.inverse();
    let noise_m =
        evidence::surface_noise_m(&view, &intrinsics, &camera_from_base, &centre, model.radius);
    let scale = noise_scale(noise_m, noise_reference_m);
    let empty = |filtered: f64| Observation {
        signature: vec![0.0; grid.steps],
        filtered_fraction: filtered,
        normal_agreement: 1.0,
        noise_m,
        noise_scale: scale,
        ..Default::default()
    };
    if near.is_empty() {
        return empty(1.0);
    }
    let scene = ScoreScene {
        view,
        grid: domain::grid::PointGrid::new(&near, domain::grid::DEFAULT_CELL_M),
        index_normals: vec![Vector3::zeros(); near.len()],
        index_feature: vec![0; near.len()],
        index_points: near,
        camera_from_base,
        intrinsics: (intrinsics.fx > 0.0 && view.organised()).then_some(intrinsics),
    };
    let cam = camera_in_part(&scene, pose);
    let mut dist = Vec::with_capacity(subset.len());
    // The part's image footprint (visible and edge-on model points) and the surface points
    // with their normals (the planes the outline test compares the ring with).
    let mut footprint = Vec::new();
    let mut surface = Vec::new();
    let (mut seen_through, mut supported) = (0usize, 0usize);
    let (mut facing, mut hidden_shallow) = (0usize, 0usize);
    let (mut agree, mut agree_n) = (0.0, 0usize);
    // Normals over a baseline that grows with the noise, so their scatter (noise over
    // baseline) reads the same on every camera.
    let k_normal = view.px(0.002 * scale).max(1);
    for &i in subset {
        let fate = point_fate(&scene, model, pose, &cam, i, prm);
        let p = pose * model.points[i];
        let n = pose.rotation * model.normals[i];
        match fate {
            // Hidden points stay out of the footprint: what hides them may be the larger
            // object whose faces carry on (an occluder in front is rarely on the part's planes).
            PointFate::BackFacing | PointFate::SelfHidden => {}
            PointFate::Hidden(gap) => {
                facing += 1;
                hidden_shallow += usize::from(gap < prm.occluder_min_m);
            }
            PointFate::Grazing { hidden_gap, .. } => {
                facing += 1;
                hidden_shallow += usize::from(hidden_gap.is_some_and(|g| g < prm.occluder_min_m));
                footprint.push(p);
                surface.push((p, n));
            }
            // A mixed pixel on the rim (its depth between the point's and the surface beside
            // it: what a stereo camera makes along every outline, where a structured-light one
            // drops the pixel) is no evidence of free space: scored by its distance to the
            // nearest scene point, as the matcher's ρ scores it.
            PointFate::RimThrough(d, true) => {
                facing += 1;
                footprint.push(p);
                surface.push((p, n));
                let dd = d / scale;
                supported += usize::from(dd <= SUPPORT_M);
                dist.push(dd);
            }
            PointFate::SeenThrough | PointFate::RimThrough(..) => {
                facing += 1;
                footprint.push(p);
                surface.push((p, n));
                seen_through += 1;
                dist.push(f64::INFINITY);
            }
            // The gate was calibrated scoring no-return pixels by distance, as before the
            // matcher left the steep ones out of ρ; it keeps that until it is recalibrated.
            fate @ (PointFate::Seen(..) | PointFate::NoReturn) => {
                let (d, k) = match fate {
                    PointFate::Seen(d, k) => (d, k),
                    _ => scene.nearest(&p),
                };
                facing += 1;
                footprint.push(p);
                surface.push((p, n));
                // Along the model's normal when the nearest scene point is within a pixel
                // footprint sideways: the lateral part of a point-to-point distance is the
                // scene's sampling (it varies with the viewing angle), not a fit error, and
                // the ideal signature has none (point-to-plane, §4.2).
                // An empty scene has no nearest point (k = usize::MAX): off is then infinite.
                let t = scene
                    .index_points
                    .get(k)
                    .copied()
                    .unwrap_or([f32::INFINITY; 3]);
                let off = Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64) - p.coords;
                let along = off.dot(&n);
                let lateral = (off - n * along).norm();
                let dd = if lateral <= LATERAL_M { along.abs() } else { d } / scale;
                if dd <= SUPPORT_M {
                    supported += 1;
                    // Normals on every third supported point: enough for a mean.
                    if supported % 3 == 0
                        && let Some((u, v)) =
                            evidence::pixel(&view, &intrinsics, &scene.camera_from_base, &p)
                        && let Some(ns) = evidence::scene_normal(&view, u, v, k_normal)
                    {
                        agree += ns.dot(&n).abs();
                        agree_n += 1;
                    }
                }
                dist.push(dd);
            }
        }
    }
    let filtered = 1.0 - dist.len() as f64 / subset.len().max(1) as f64;
    if dist.is_empty() {
        return empty(filtered);
    }
    let sig = signature(&dist, grid);
    let continuation = if scene.intrinsics.is_some() {
        evidence::continuation(
            &view,
            &intrinsics,
            &scene.camera_from_base,
            &footprint,
            &surface,
            &evidence::Ring {
                width_m: 0.004,
                behind_m: 0.0015,
                in_front_m: prm.occluder_min_m,
            },
        )
    } else {
        0.0
    };
    let rho_m = dist.iter().map(|d| d.min(0.01)).sum::<f64>() / dist.len() as f64;
    let xi_05 = {
        let mut d: Vec<f64> = dist.clone();
        d.sort_by(f64::total_cmp);
        d.partition_point(|&x| x <= 0.0005) as f64 / d.len() as f64
    };
    Observation {
        rho_m,
        xi_05,
        dissimilarity: dissimilarity(&sig, ideal, grid),
        signature: sig,
        filtered_fraction: filtered,
        visible: dist.len(),
        seen_through,
        hidden_shallow,
        facing,
        supported,
        normal_agreement: if agree_n > 0 {
            agree / agree_n as f64
        } else {
            1.0
        },
        continuation,
        inside: evidence::inside(model, pose, &scene.index_points, dist.len(), 0.003),
        noise_m,
        noise_scale: scale,
    }
}

/// The factor a frame's distances are divided by: its measured surface noise over the
/// calibration's reference, within [0.25, 4] (a frame far outside that is not made comparable
/// by a scale, and a wild measurement must not turn misfits into fits); 1 without a reference
/// (a calibration of format 2) or a measurement.
pub fn noise_scale(noise_m: Option<f64>, reference_m: Option<f64>) -> f64 {
    match (noise_m, reference_m) {
        (Some(n), Some(r)) if n.is_finite() && r.is_finite() && r > 0.0 => (n / r).clamp(0.25, 4.0),
        _ => 1.0,
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    proptest! {
        #[test]
        fn signatures_never_decrease(d in proptest::collection::vec(prop_oneof![0.0f64..0.01, Just(f64::INFINITY), Just(f64::NAN)], 0..300)) {
            let s = signature(&d, &Grid::DEFAULT);
            prop_assert_eq!(s.len(), Grid::DEFAULT.steps);
            for w in s.windows(2) {
                prop_assert!(w[1] >= w[0]);
            }
            prop_assert!(s.iter().all(|&x| (0.0..=1.0).contains(&x)));
        }
    }

    #[test]
    fn signature_counts_fractions_below_each_threshold() {
        let g = Grid {
            max_m: 0.004,
            steps: 4,
        };
        // Thresholds 1, 2, 3, 4 mm.
        let d = [0.0005, 0.0015, 0.0025, 0.0035, f64::INFINITY];
        assert_eq!(signature(&d, &g), vec![0.2, 0.4, 0.6, 0.8]);
        assert!((area(&[1.0; 4], &g) - 0.004).abs() < 1e-12);
        assert!((dissimilarity(&[0.5; 4], &[1.0; 4], &g) - 0.5).abs() < 1e-12);
    }
}
