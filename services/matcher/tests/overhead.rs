//! The matcher under a camera looking straight down, on both sensor models: parts lying flat show
//! one face, so only the one-plane boundary edges (a face ending at a drop) can dock them.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use domain::cloud::CloudView;
use domain::cloud::camera_centre;
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{BinConfig, PlacedPart, SimScene, stable_orientations};
use hw::sim_camera::{NoiseModel, SimCamera, SimCameraConfig};
use matcher::{Matcher, MatcherParams, pose_error};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use shared_types::PointXyz;
use std::path::Path;
use std::sync::Arc;

fn parts_dir() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts")
}

/// `part` resting on its likeliest face at (x, y) mm with yaw `yaw_deg`.
fn lying_flat(part: &PartModel, x_mm: f64, y_mm: f64, yaw_deg: f64) -> Isometry3<f64> {
    let (q, _) = stable_orientations(part)
        .into_iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw_deg.to_radians()) * q;
    let low = part
        .mesh
        .vertices
        .iter()
        .map(|v| (rot * v).z)
        .fold(f64::MAX, f64::min);
    Isometry3::from_parts(Translation3::new(x_mm * 1e-3, y_mm * 1e-3, -low), rot)
}

/// Renders `parts` at their poses with an overhead camera and matches `parts[target]`'s type;
/// returns the error of the first detection against the target's true pose.
fn first_detection_error(
    models: Vec<Arc<PartModel>>,
    placed: Vec<PlacedPart>,
    target: usize,
    noise: NoiseModel,
) -> Option<(f64, f64)> {
    let scene = SimScene::from_parts(&BinConfig::default(), models.clone(), placed).unwrap();
    let cfg = SimCameraConfig {
        width: 1280,
        height: 1024,
        focal_length_px: 1400.0,
        position_mm: [0.0, 0.0, 1000.0],
        noise_model: noise,
        ..Default::default()
    };
    cfg.validate().unwrap();
    let mut cam = SimCamera::new(cfg, scene.clone());
    let mut buf = vec![PointXyz::NAN; 1280 * 1024];
    let info = cam.capture(&mut buf).unwrap();
    let truth = scene.parts[target].base_from_part;
    let m = Matcher::new(&models[scene.parts[target].model], MatcherParams::default()).unwrap();
    let view = CloudView {
        points: &buf,
        width: 1280,
        height: 1024,
        camera: camera_centre(&info.base_from_camera),
        pixel_m: 1.0 / info.intrinsics.fx,
    };
    let out = m.find(view, &info.base_from_camera, info.intrinsics);
    assert!(
        out.boundary_edges > 0,
        "{noise:?}: no boundary edge at all ({})",
        out.explanation
    );
    out.found
        .first()
        .map(|f| pose_error(&f.base_from_part, &truth, &m.model.symmetry))
}

#[test]
fn a_lone_plate_seen_straight_down_is_found_with_either_sensor() {
    let dir = tempfile::tempdir().unwrap();
    // A holed plate 80 × 50 × 8 mm, as a user's part file: one big face up, nothing else seen.
    let plate = hw::partgen::GeneratedPart {
        name: "test-plate".into(),
        family: hw::partgen::Family::HolePlate,
        mesh: hw::partgen::hole_plate(80.0, 50.0, 8.0, [24.0, 14.0], [12.0, -8.0]),
        description: "test plate".into(),
    };
    hw::partgen::write(dir.path(), &plate).unwrap();
    let part = Arc::new(PartModel::load(dir.path(), "test-plate").unwrap());
    for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
        let pose = lying_flat(&part, 60.0, -40.0, 25.0);
        let err = first_detection_error(
            vec![part.clone()],
            vec![PlacedPart {
                model: 0,
                base_from_part: pose,
            }],
            0,
            noise,
        );
        let (ep, er) = err.unwrap_or_else(|| panic!("{noise:?}: the plate was not found"));
        assert!(
            ep < 0.002 && er < 2f64.to_radians(),
            "{noise:?}: {:.2} mm {:.2}°",
            ep * 1e3,
            er.to_degrees()
        );
    }
}

#[test]
fn parts_lying_flat_beside_others_are_found_from_above_with_either_sensor() {
    let names = ["u-channel", "l-bracket", "wedge"];
    let models: Vec<Arc<PartModel>> = names
        .iter()
        .map(|n| Arc::new(PartModel::load(&parts_dir(), n).unwrap()))
        .collect();
    let spots = [
        (-120.0, 60.0, 10.0),
        (20.0, -50.0, 70.0),
        (130.0, 80.0, 140.0),
    ];
    for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
        for (target, name) in names.iter().enumerate() {
            let placed = models
                .iter()
                .zip(spots)
                .enumerate()
                .map(|(k, (m, (x, y, yaw)))| PlacedPart {
                    model: k,
                    base_from_part: lying_flat(m, x, y, yaw),
                })
                .collect();
            let (ep, er) = first_detection_error(models.clone(), placed, target, noise)
                .unwrap_or_else(|| panic!("{noise:?}: {name} lying flat not found"));
            assert!(
                ep < 0.002 && er < 2f64.to_radians(),
                "{noise:?} {name}: {:.2} mm {:.2}°",
                ep * 1e3,
                er.to_degrees()
            );
        }
    }
}
