//! The support test and the mixed-pixel rule of the free-space test, on rendered frames.

#![allow(clippy::unwrap_used)]
use crate::face::tests::scene_of;
use crate::tests::frame;
use crate::{MatcherParams, claims_free_space};
use domain::model::Model;
use domain::support::{SupportParams, support};
use domain::visibility::{ScoreParams, score};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{BinConfig, Layout, PlacedPart, SimScene};
use hw::sim_camera::{NoiseModel, SimCamera, SimCameraConfig};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use shared_types::PointXyz;
use std::sync::Arc;

fn parts_dir() -> std::path::PathBuf {
    std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts")
}

/// `parts` at `poses`, seen straight down from 1 m with `noise`, 640 × 512.
fn from_above(
    names: &[&str],
    poses: &[Isometry3<f64>],
    noise: NoiseModel,
) -> (Vec<Model>, Vec<PointXyz>, hw::FrameInfo) {
    let models: Vec<Arc<PartModel>> = names
        .iter()
        .map(|n| Arc::new(PartModel::load(&parts_dir(), n).unwrap()))
        .collect();
    let placed = poses
        .iter()
        .enumerate()
        .map(|(i, p)| PlacedPart {
            model: i,
            base_from_part: *p,
        })
        .collect();
    let scene = SimScene::from_parts(&BinConfig::default(), models.clone(), placed).unwrap();
    let cfg = SimCameraConfig {
        width: 640,
        height: 512,
        focal_length_px: 700.0,
        position_mm: [0.0, 0.0, 1000.0],
        look_at_mm: [0.0, 0.0, 0.0],
        noise_model: noise,
        seed: 5,
        ..Default::default()
    };
    let mut cam = SimCamera::new(cfg, scene);
    let mut pts = vec![PointXyz::NAN; 640 * 512];
    let info = cam.capture(&mut pts).unwrap();
    let models = models
        .iter()
        .map(|p| Model::new(p, domain::model::DEFAULT_SPACING_M).unwrap())
        .collect();
    (models, pts, info)
}

/// `rot` with its lowest vertex on the floor at (x, y).
fn resting(model: &Model, rot: UnitQuaternion<f64>, x: f64, y: f64) -> Isometry3<f64> {
    let lo = model
        .vertices
        .iter()
        .map(|v| (rot * v.coords).z)
        .fold(f64::INFINITY, f64::min);
    Isometry3::from_parts(Translation3::new(x, y, -lo + 1e-4), rot)
}

/// A part on the floor rests; the same part lifted over its own spot, with the floor seen all
/// around it, hangs; and the matcher's default refuses the second, with either sensor.
#[test]
fn a_part_on_the_floor_rests_and_the_same_part_lifted_into_the_air_hangs() {
    for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
        for name in ["calibration-block", "u-channel", "wedge"] {
            let part = PartModel::load(&parts_dir(), name).unwrap();
            let model = Model::new(&part, domain::model::DEFAULT_SPACING_M).unwrap();
            let pose = resting(&model, UnitQuaternion::identity(), 0.03, -0.02);
            let (_, pts, info) = from_above(&[name], &[pose], noise);
            let scene = scene_of(&pts, &info);
            let prm = SupportParams::default();
            let on = support(&scene, &model, &pose, Some(0.0), &prm).unwrap();
            assert!(
                on.on_floor && on.float_m() == 0.0,
                "{noise:?} {name}: {on:?}"
            );
            let lifted = Translation3::new(0.0, 0.0, 0.025) * pose;
            let up = support(&scene, &model, &lifted, Some(0.0), &prm).unwrap();
            assert!(
                !up.on_floor && up.ring_points > 100,
                "{noise:?} {name}: {up:?}"
            );
            assert!(
                up.float_m() > 0.02 && up.float_m() > MatcherParams::default().max_float_m,
                "{noise:?} {name}: lifted 25 mm but floats {:.1} mm",
                up.float_m() * 1e3
            );
        }
    }
}

/// A part resting on another part is held up by what the camera sees around it: a plate on a
/// block's top, seen straight down, with the block's top wider than the plate on one side.
#[test]
fn a_part_lying_on_another_is_held_up_by_it() {
    let block = Model::new(
        &PartModel::load(&parts_dir(), "calibration-block").unwrap(),
        domain::model::DEFAULT_SPACING_M,
    )
    .unwrap();
    let hex = Model::new(
        &PartModel::load(&parts_dir(), "hex-prism").unwrap(),
        domain::model::DEFAULT_SPACING_M,
    )
    .unwrap();
    let b = resting(&block, UnitQuaternion::identity(), 0.0, 0.0);
    // The hex prism lies flat on the block's top (40 mm up), off its centre.
    let h = Translation3::new(0.015, 0.005, 0.040 + 0.0002)
        * resting(&hex, UnitQuaternion::identity(), 0.0, 0.0);
    for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
        let (_, pts, info) = from_above(&["calibration-block", "hex-prism"], &[b, h], noise);
        let scene = scene_of(&pts, &info);
        let s = support(&scene, &hex, &h, Some(0.0), &SupportParams::default()).unwrap();
        assert!(
            !s.on_floor && s.float_m() < 0.004,
            "{noise:?}: the prism on the block floats {:.1} mm ({s:?})",
            s.float_m() * 1e3
        );
    }
}

/// Every part of piled bins, at its true pose, is held up by the floor or by what the camera
/// saw around it (the oblique camera of the default cell).
#[test]
fn true_poses_in_piles_are_held_up() {
    let names = ["calibration-block", "wedge", "u-channel"];
    let limit = MatcherParams::default().max_float_m;
    for seed in 1..=3 {
        let (scene, pts, info) = frame(&names, &[2, 2, 2], Layout::Piled, seed, 640, 512);
        let score_scene = scene_of(&pts, &info);
        for p in &scene.parts {
            let model =
                Model::new(&scene.models[p.model], domain::model::DEFAULT_SPACING_M).unwrap();
            if let Some(s) = support(
                &score_scene,
                &model,
                &p.base_from_part,
                Some(0.0),
                &SupportParams::default(),
            ) {
                assert!(
                    s.float_m() <= limit,
                    "seed {seed}: a {} at its true pose floats {:.1} mm ({s:?})",
                    model.name,
                    s.float_m() * 1e3
                );
            }
        }
    }
}

/// A hexagonal prism standing on a side face under an overhead stereo camera: a fifth of its
/// seen points lie on the rims of narrow faces, where the correlation window mixes the part's
/// depth with the floor's. Those mixed pixels are what the camera does at a real outline, so
/// the true pose does not claim free space; moved 6 mm sideways, half a face hangs over the
/// floor, whose pixels are clean, and it does.
#[test]
fn mixed_pixels_on_a_real_outline_are_not_free_space() {
    let hex = Model::new(
        &PartModel::load(&parts_dir(), "hex-prism").unwrap(),
        domain::model::DEFAULT_SPACING_M,
    )
    .unwrap();
    let rot = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::FRAC_PI_2);
    let truth = resting(&hex, rot, 0.02, 0.01);
    let (_, pts, info) = from_above(&["hex-prism"], &[truth], NoiseModel::ActiveStereo);
    let scene = scene_of(&pts, &info);
    let all: Vec<usize> = (0..hex.points.len()).collect();
    let limit = MatcherParams::default().max_seen_through;
    let at_truth = score(&scene, &hex, &truth, &all, &ScoreParams::default()).census;
    assert!(at_truth.mixed_rim > 0, "{at_truth:?}");
    assert!(!claims_free_space(&at_truth, limit), "{at_truth:?}");
    // Counting the mixed rims as free space would have refused it.
    let counted = domain::visibility::Census {
        mixed_rim: 0,
        ..at_truth
    };
    assert!(claims_free_space(&counted, limit), "{at_truth:?}");
    // The prism's faces run along x (its axis): moved across them, it hangs over the floor.
    let off = Translation3::new(0.0, 0.006, 0.0) * truth;
    let moved = score(&scene, &hex, &off, &all, &ScoreParams::default()).census;
    assert!(claims_free_space(&moved, limit), "{moved:?}");
}

/// The camera cannot see into a part: a hexagonal prism posture sunk 10 mm into a block's top
/// has the block's top surface inside its solid, far beyond what right detections show
/// (`MatcherParams::max_inside`); the same prism lying on that top has none inside.
#[test]
fn a_posture_sunk_into_what_the_camera_saw_has_the_scene_inside_it() {
    let block = PartModel::load(&parts_dir(), "calibration-block").unwrap();
    let hex = PartModel::load(&parts_dir(), "hex-prism").unwrap();
    let m = crate::Matcher::new(&hex, MatcherParams::default()).unwrap();
    let b = resting(
        &Model::new(&block, domain::model::DEFAULT_SPACING_M).unwrap(),
        UnitQuaternion::identity(),
        0.0,
        0.0,
    );
    let on_top = Translation3::new(0.01, 0.0, 0.0402)
        * resting(&m.model, UnitQuaternion::identity(), 0.0, 0.0);
    let sunk = Translation3::new(0.0, 0.0, -0.010) * on_top;
    let limit = MatcherParams::default().max_inside;
    for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
        let (_, pts, info) = from_above(&["calibration-block"], &[b], noise);
        let scene = scene_of(&pts, &info);
        let all: Vec<usize> = (0..m.model.points.len()).collect();
        let share = |pose: &Isometry3<f64>| {
            let c = score(&scene, &m.model, pose, &all, &ScoreParams::default()).census;
            m.inside(pose, &scene, c.consistent + c.seen_through)
        };
        let (top, deep) = (share(&on_top), share(&sunk));
        assert!(
            top <= 0.01,
            "{noise:?}: on the block's top, {top:.3} inside"
        );
        assert!(deep > limit, "{noise:?}: sunk 10 mm, only {deep:.3} inside");
    }
}
