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

pub mod calibrate;
pub mod stage;

pub use calibrate::{Calibration, CalibrationLoadError};

use kiddo::ImmutableKdTree;
use matcher::dock::{PointFate, ScoreParams, ScoreScene, camera_in_part, point_fate};
use matcher::features::CloudView;
use matcher::model::Model;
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
#[derive(Debug, Clone)]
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
}

/// Settings of the gate.
#[derive(Debug, Clone, Copy)]
pub struct GateParams {
    /// Accept D within μ ± this many σ.
    pub band_sigmas: f64,
    /// Refuse more than this fraction filtered out.
    pub max_filtered: f64,
}

impl Default for GateParams {
    fn default() -> Self {
        Self {
            band_sigmas: 3.0,
            max_filtered: 0.7,
        }
    }
}

impl GateParams {
    /// The cell's `[gate]` settings.
    pub fn from_config(cfg: &runtime::config::CellConfig) -> GateParams {
        GateParams {
            band_sigmas: cfg.gate.band_sigmas,
            max_filtered: cfg.gate.max_filtered,
        }
    }
}

/// The gate's judgement of one detection.
#[derive(Debug, Clone)]
pub struct Judgement {
    /// Signature, dissimilarity, filtered fraction.
    pub observation: Observation,
    /// Trusted.
    pub accept: bool,
    /// `reason::NONE`, `reason::DISSIMILARITY` or `reason::OCCLUDED`.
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
    Model(#[from] matcher::model::ModelPrepareError),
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
        let mp = matcher::MatcherParams::default();
        let model = Model::new(part, mp.model_spacing_m)?;
        Ok(Gate {
            calibration,
            all: (0..model.points.len()).collect(),
            model,
            params,
            score: mp.score,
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
        let k = self.params.band_sigmas;
        let (lo, hi) = (c.mu - k * c.sigma, c.mu + k * c.sigma);
        let (accept, reason, explanation) = if obs.filtered_fraction > self.params.max_filtered {
            (
                false,
                reason::OCCLUDED,
                format!(
                    "{:.0} % of the model is filtered out (limit {:.0} %): too little of the part is seen to trust the match",
                    obs.filtered_fraction * 100.0,
                    self.params.max_filtered * 100.0
                ),
            )
        } else if !(lo..=hi).contains(&obs.dissimilarity) {
            (
                false,
                reason::DISSIMILARITY,
                format!(
                    "signature dissimilarity {:.4} is outside μ ± {k}σ = [{lo:.4}, {hi:.4}] of the calibration",
                    obs.dissimilarity
                ),
            )
        } else {
            (
                true,
                reason::NONE,
                format!(
                    "dissimilarity {:.4} within [{lo:.4}, {hi:.4}]",
                    obs.dissimilarity
                ),
            )
        };
        let finite_max = |a: f64, b: f64| if b.is_finite() { a.max(b) } else { a };
        Judgement {
            observation: obs,
            accept,
            reason,
            explanation,
            sigma_position_m: finite_max(c.sigma_position_mm * 1e-3, sigma_p),
            sigma_rotation_rad: finite_max(c.sigma_rotation_deg.to_radians(), sigma_r),
        }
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
    let empty = |filtered: f64| Observation {
        signature: vec![0.0; grid.steps],
        dissimilarity: 0.0,
        filtered_fraction: filtered,
        visible: 0,
    };
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&near) else {
        return empty(1.0);
    };
    if near.is_empty() {
        return empty(1.0);
    }
    let scene = ScoreScene {
        view,
        tree,
        tree_normals: vec![Vector3::zeros(); near.len()],
        tree_feature: vec![0; near.len()],
        tree_points: near,
        camera_from_base: base_from_camera.inverse(),
        intrinsics: (intrinsics.fx > 0.0 && view.organised()).then_some(intrinsics),
    };
    let cam = camera_in_part(&scene, pose);
    let mut dist = Vec::with_capacity(subset.len());
    for &i in subset {
        match point_fate(&scene, model, pose, &cam, i, prm) {
            PointFate::BackFacing
            | PointFate::Grazing { .. }
            | PointFate::SelfHidden
            | PointFate::Hidden(_) => {}
            PointFate::SeenThrough => dist.push(f64::INFINITY),
            PointFate::Seen(d, k) => {
                // Along the model's normal when the nearest scene point is within a pixel
                // footprint sideways: the lateral part of a point-to-point distance is the
                // scene's sampling (it varies with the viewing angle), not a fit error, and
                // the ideal signature has none (point-to-plane, §4.2).
                let t = scene.tree_points[k];
                let off = Vector3::new(t[0] as f64, t[1] as f64, t[2] as f64)
                    - (pose * model.points[i]).coords;
                let n = pose.rotation * model.normals[i];
                let along = off.dot(&n);
                let lateral = (off - n * along).norm();
                dist.push(if lateral <= LATERAL_M { along.abs() } else { d });
            }
        }
    }
    let filtered = 1.0 - dist.len() as f64 / subset.len().max(1) as f64;
    if dist.is_empty() {
        return empty(filtered);
    }
    let sig = signature(&dist, grid);
    Observation {
        dissimilarity: dissimilarity(&sig, ideal, grid),
        signature: sig,
        filtered_fraction: filtered,
        visible: dist.len(),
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
