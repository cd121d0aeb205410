//! What the camera saw, for the Monte-Carlo trials: the frame's depth along the camera's axis
//! per pixel, so a trial pose can be checked against the observation that produced the estimate.
//!
//! The trials draw the part's true pose from N(estimate, σ). That is the posterior of the true
//! pose only if nothing else is known about it, and the frame says more: a trial that puts the
//! part's surface where the camera looked past it (free space where the trial claims surface) is
//! ruled out by the observation. Such trials are mostly the ones that slide the part out from
//! under its own seen top face or tilt it up into the air, and the plan's failures in them are
//! failures that cannot happen; with σ of a few millimetres they are most of the trials. The
//! test is the matcher's free-space test (`MatcherParams::max_seen_through`, the same tolerance
//! and share), applied to every trial pose; hidden points (behind something nearer) say nothing
//! and count neither way.
//!
//! It is off unless `planner.max-seen-through` is set below 1: measured (`cellbench plan-truth`,
//! 1 600 cases), it raises the plans released at σ 3 mm from about a tenth to about three
//! quarters of the cases whose true scene admits one, but 98.0 % of the released plans
//! singulate against 99.3 % without it. The released failures were plans that fail at the
//! true pose, a pose the check allows: a pose slid under a neighbour is hidden, not seen
//! through, so the trials drift there, and what would rule such poses out (the part inside
//! what hides it) cannot be told from the thickness of what hides it without more.

use domain::model::Model;
use nalgebra::{Isometry3, Point3};
use shared_types::{Intrinsics, PointXyz};

/// A model point is seen through when the camera saw this much farther along its ray, metres
/// (the matcher's occlusion tolerance: sensor noise and the 2 × 2 pixel blocks stay below it).
pub const SEEN_THROUGH_TOLERANCE_M: f64 = 0.004;

/// Fewer testable points than this (a part almost entirely hidden) decide nothing.
const MIN_TESTED: usize = 12;

/// The frame's depth along the camera axis in 2 × 2 pixel blocks (the nearest return of each
/// block: a block straddling an edge is not taken for free space behind it).
#[derive(Debug, Clone)]
pub struct FrameSight {
    camera_from_base: Isometry3<f64>,
    intrinsics: Intrinsics,
    /// Blocks per row and rows (half the image's width and height, rounded up).
    width: usize,
    height: usize,
    /// Depth per block, metres; NaN where no pixel of the block returned.
    depth: Vec<f32>,
}

impl FrameSight {
    /// The sight of an organised frame of `width` × `height` points (base frame) seen from
    /// `base_from_camera` with `intrinsics`; `None` if the frame is not organised or has no
    /// intrinsics (the trials then go unchecked).
    pub fn new(
        cloud: &[PointXyz],
        width: usize,
        height: usize,
        base_from_camera: &Isometry3<f64>,
        intrinsics: &Intrinsics,
    ) -> Option<FrameSight> {
        let k = *intrinsics;
        let usable = width > 1
            && height > 1
            && width.checked_mul(height) == Some(cloud.len())
            && [k.fx, k.fy, k.cx, k.cy].iter().all(|v| v.is_finite())
            && k.fx > 0.0
            && k.fy > 0.0;
        if !usable {
            return None;
        }
        let camera_from_base = base_from_camera.inverse();
        // Only the depth (camera z) of each point is needed: the third row of the transform.
        let m = camera_from_base.to_homogeneous();
        let row = [m[(2, 0)], m[(2, 1)], m[(2, 2)], m[(2, 3)]];
        let (bw, bh) = (width.div_ceil(2), height.div_ceil(2));
        let mut depth = vec![f32::NAN; bw * bh];
        for (v, line) in cloud.chunks_exact(width).enumerate() {
            let out = &mut depth[(v / 2) * bw..(v / 2 + 1) * bw];
            for (u, p) in line.iter().enumerate() {
                if !p.is_valid() {
                    continue;
                }
                let z = (row[0] * p.x as f64 + row[1] * p.y as f64 + row[2] * p.z as f64 + row[3])
                    as f32;
                let d = &mut out[u / 2];
                if d.is_nan() || z < *d {
                    *d = z;
                }
            }
        }
        Some(FrameSight {
            camera_from_base,
            intrinsics: k,
            width: bw,
            height: bh,
            depth,
        })
    }

    /// The sight of a frame as the cloud service carries it (`None` as for [`FrameSight::new`]).
    pub fn of_frame(h: &shared_types::CloudHeader, cloud: &[PointXyz]) -> Option<FrameSight> {
        let base_from_camera = hw::geom::iso_from_row_major(&h.base_from_camera, 1e-4).ok()?;
        Self::new(
            cloud,
            h.width as usize,
            h.height as usize,
            &base_from_camera,
            &h.intrinsics,
        )
    }

    /// The sight of a frame a [`hw::Camera`] captured (`None` as for [`FrameSight::new`]).
    pub fn of_info(info: &hw::camera::FrameInfo, cloud: &[PointXyz]) -> Option<FrameSight> {
        Self::new(
            cloud,
            info.width as usize,
            info.height as usize,
            &info.base_from_camera,
            &info.intrinsics,
        )
    }

    /// Of the model points `subset` of `model` in `pose` that face the camera and are not hidden
    /// by something nearer, the share the camera saw through (a block without a return counts
    /// as not seen through); `None` if fewer than a handful
    /// could be tested (nothing to judge by).
    pub fn seen_through_share(
        &self,
        model: &Model,
        pose: &Isometry3<f64>,
        subset: &[usize],
    ) -> Option<f64> {
        let camera_from_part = self.camera_from_base * pose;
        let cam_in_part = camera_from_part.inverse() * Point3::origin();
        let k = &self.intrinsics;
        let (mut through, mut tested) = (0usize, 0usize);
        for &i in subset {
            let (Some(q), Some(n)) = (model.points.get(i), model.normals.get(i)) else {
                continue;
            };
            let to_cam = cam_in_part - q;
            // Facing the camera and not edge-on (the matcher's incidence limit, cos 0.1).
            if n.dot(&to_cam) <= 0.1 * to_cam.norm() {
                continue;
            }
            let pc = camera_from_part * q;
            if pc.z <= 0.0 {
                continue;
            }
            let u = (k.fx * pc.x / pc.z + k.cx).round();
            let v = (k.fy * pc.y / pc.z + k.cy).round();
            if u < 0.0 || v < 0.0 {
                continue;
            }
            let (bu, bv) = (u as usize / 2, v as usize / 2);
            if bu >= self.width || bv >= self.height {
                continue;
            }
            let d = self.depth[bv * self.width + bu] as f64;
            if d < pc.z - SEEN_THROUGH_TOLERANCE_M {
                continue; // hidden by something nearer: no evidence
            }
            // No return counts as not seen through, as in the matcher's census (whose share
            // the limit comes from).
            tested += 1;
            through += usize::from(d > pc.z + SEEN_THROUGH_TOLERANCE_M);
        }
        (tested >= MIN_TESTED).then(|| through as f64 / tested as f64)
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used, clippy::expect_used)]
    use super::*;
    use crate::Estimate;
    use crate::evaluate::{FrameVoxels, PlanScene, draw_trial};
    use nalgebra::{Matrix3, Rotation3, Translation3, UnitQuaternion, Vector3};
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn block() -> Model {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        Model::new(
            &hw::part::PartModel::load(&dir, "calibration-block").unwrap(),
            0.002,
        )
        .unwrap()
    }

    /// The block's pose lying on the floor (z = 0) at the origin, and its half extents.
    fn resting(m: &Model) -> (Isometry3<f64>, Vector3<f64>) {
        let lo = m
            .vertices
            .iter()
            .fold(Vector3::repeat(f64::INFINITY), |a, v| a.inf(&v.coords));
        let hi = m
            .vertices
            .iter()
            .fold(Vector3::repeat(f64::NEG_INFINITY), |a, v| a.sup(&v.coords));
        (Isometry3::translation(0.0, 0.0, -lo.z), (hi - lo) / 2.0)
    }

    /// A 200 × 160 frame from 1 m straight above the block lying at the origin: its top face
    /// where it lies, the floor elsewhere (the side walls are seen edge-on and left out).
    fn overhead(half: &Vector3<f64>) -> (Vec<PointXyz>, Isometry3<f64>, Intrinsics) {
        let (w, h) = (200usize, 160usize);
        let k = Intrinsics {
            fx: 400.0,
            fy: 400.0,
            cx: 100.0,
            cy: 80.0,
        };
        // Camera x along base x, y along −y, z (forward) along −z.
        let r = Rotation3::from_matrix_unchecked(Matrix3::new(
            1.0, 0.0, 0.0, 0.0, -1.0, 0.0, 0.0, 0.0, -1.0,
        ));
        let base_from_camera = Isometry3::from_parts(
            Translation3::new(0.0, 0.0, 1.0),
            UnitQuaternion::from_rotation_matrix(&r),
        );
        let mut cloud = Vec::with_capacity(w * h);
        for v in 0..h {
            for u in 0..w {
                let ray = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let top = 2.0 * half.z;
                let at = |depth: f64| base_from_camera * Point3::from(ray * depth);
                let on_top = at(1.0 - top);
                let p = if on_top.x.abs() <= half.x && on_top.y.abs() <= half.y {
                    on_top
                } else {
                    at(1.0)
                };
                cloud.push(PointXyz {
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                });
            }
        }
        (cloud, base_from_camera, k)
    }

    fn sight(m: &Model) -> (FrameSight, Vec<PointXyz>, Isometry3<f64>) {
        let (pose, half) = resting(m);
        let (cloud, base_from_camera, k) = overhead(&half);
        let s = FrameSight::new(&cloud, 200, 160, &base_from_camera, &k).unwrap();
        (s, cloud, pose)
    }

    #[test]
    fn the_true_pose_is_not_seen_through_and_poses_beside_or_above_it_are() {
        let m = block();
        let (s, _, pose) = sight(&m);
        let all: Vec<usize> = (0..m.points.len()).step_by(6).collect();
        let share = |t: Isometry3<f64>| s.seen_through_share(&m, &t, &all);
        let truth = share(pose).unwrap();
        assert!(truth <= 0.02, "the true pose: {truth}");
        // 10 mm aside: a strip of the top face hangs over the floor the camera saw.
        let aside = share(Isometry3::translation(0.01, 0.0, 0.0) * pose).unwrap();
        assert!(aside > 0.08, "10 mm aside: {aside}");
        // 10 mm up: the whole top face is in the air above the seen one.
        let up = share(Isometry3::translation(0.0, 0.0, 0.01) * pose).unwrap();
        assert!(up > 0.5, "10 mm up: {up}");
        // 10 mm down: hidden under the seen face, which says nothing against it.
        let down = share(Isometry3::translation(0.0, 0.0, -0.01) * pose);
        assert!(down.is_none_or(|d| d <= 0.08), "10 mm down: {down:?}");
    }

    #[test]
    fn frames_without_intrinsics_or_not_organised_give_no_sight() {
        let m = block();
        let (_, half) = resting(&m);
        let (cloud, base_from_camera, k) = overhead(&half);
        let none = Intrinsics::default();
        assert!(FrameSight::new(&cloud, 200, 160, &base_from_camera, &none).is_none());
        assert!(FrameSight::new(&cloud, cloud.len(), 1, &base_from_camera, &k).is_none());
        assert!(FrameSight::new(&cloud[1..], 200, 160, &base_from_camera, &k).is_none());
        let nan = Intrinsics { fx: f64::NAN, ..k };
        assert!(FrameSight::new(&cloud, 200, 160, &base_from_camera, &nan).is_none());
    }

    #[test]
    fn an_estimate_the_frame_contradicts_is_not_planned_for() {
        // The block seen from straight above; an estimate 10 mm above it puts its whole top
        // face in the air over the one the camera saw. With the check that estimate gets no
        // plan and says why; at the true pose (and with the check off) the planner plans.
        let m = block();
        let (s, cloud, truth) = sight(&m);
        let g = crate::Gripper::default();
        let grasps = crate::synthesize(&m, &g, &crate::SynthesisParams::default());
        let bin = hw::scene::BinConfig::default();
        let plan = |pose: Isometry3<f64>, limit: f64| {
            let prm = crate::PlannerParams {
                trials: 40,
                max_estimate_seen_through: limit,
                ..Default::default()
            };
            let est = Estimate {
                base_from_part: pose,
                sigma_position_m: 0.001,
                sigma_rotation_rad: 1f64.to_radians(),
            };
            let voxels = FrameVoxels::new(&cloud, 0.002).with_sight(&prm, || Some(s.clone()));
            let scene = PlanScene::around(&voxels, &m, &est).with_bin(&bin);
            crate::plan_pick(&m, &grasps, &g, &scene, &est, &prm, None)
        };
        let up = Isometry3::translation(0.0, 0.0, 0.01) * truth;
        let refused = plan(up, 0.3);
        assert!(refused.best.is_none() && !refused.released);
        assert!(
            refused.explanation.contains("contradicts the estimate"),
            "{}",
            refused.explanation
        );
        let unchecked = plan(up, 1.0);
        assert!(unchecked.plans_evaluated > 0, "{}", unchecked.explanation);
        let at_truth = plan(truth, 0.3);
        assert!(at_truth.plans_evaluated > 0, "{}", at_truth.explanation);
        assert!(!at_truth.explanation.contains("contradicts"));
    }

    #[test]
    fn trials_are_drawn_where_the_frame_allows_the_part() {
        // An estimate 5 mm off the truth with σ 5 mm: most raw draws put the block partly over
        // the floor the camera saw; with the sight they are drawn again, so the trials sit
        // nearer the truth and (nearly) all pass the test.
        let m = block();
        let (s, cloud, truth) = sight(&m);
        let est = Estimate {
            base_from_part: Isometry3::translation(0.005, 0.0, 0.0) * truth,
            sigma_position_m: 0.005,
            sigma_rotation_rad: 2f64.to_radians(),
        };
        let bin = hw::scene::BinConfig::default();
        let checking = crate::PlannerParams {
            max_seen_through: 0.08,
            ..Default::default()
        };
        let voxels = FrameVoxels::new(&cloud, 0.002);
        let blind = PlanScene::around(&voxels, &m, &est).with_bin(&bin);
        let seeing = PlanScene::around(&voxels.with_sight(&checking, || Some(s.clone())), &m, &est)
            .with_bin(&bin);
        let subset: Vec<usize> = (0..m.points.len()).step_by(6).collect();
        let run = |scene: &PlanScene| {
            let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
            let (mut allowed, mut err) = (0usize, 0.0);
            for _ in 0..300 {
                let t = draw_trial(scene, &m, &est, &subset, 0.08, &mut rng);
                allowed += usize::from(
                    s.seen_through_share(&m, &t, &subset)
                        .is_none_or(|x| x <= 0.08),
                );
                err += (t.translation.vector - truth.translation.vector)
                    .xy()
                    .norm();
            }
            (allowed, err / 300.0)
        };
        let (a_blind, e_blind) = run(&blind);
        let (a_seeing, e_seeing) = run(&seeing);
        assert!(a_seeing >= 270, "allowed with the sight: {a_seeing} of 300");
        assert!(
            a_blind < a_seeing,
            "allowed blind {a_blind}, seeing {a_seeing}"
        );
        assert!(
            e_seeing < e_blind,
            "mean lateral error to the truth: seeing {e_seeing:.4} m, blind {e_blind:.4} m"
        );
    }
}
