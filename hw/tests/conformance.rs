//! Runs the one conformance suite against every camera and arm implementation.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use hw::Camera;
use hw::arm::{SimArm, SimArmConfig};
use hw::camera::CameraInfo;
use hw::conformance::{arm_suite, camera_suite};
use hw::part::PartModel;
use hw::replay::ReplayCamera;
use hw::scene::{BinConfig, Layout, SimScene};
use hw::sim_camera::{SimCamera, SimCameraConfig};
use shared_types::PointXyz;
use std::path::Path;
use std::sync::Arc;

fn scene() -> SimScene {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
    let m = ["hex-prism", "wedge"]
        .iter()
        .map(|n| Arc::new(PartModel::load(&dir, n).unwrap()))
        .collect();
    SimScene::generate(&BinConfig::default(), m, &[3, 3], Layout::Piled, 11).unwrap()
}

fn small_cam() -> SimCameraConfig {
    SimCameraConfig {
        width: 128,
        height: 96,
        focal_length_px: 140.0,
        ..Default::default()
    }
}

#[test]
fn sim_camera_conforms() {
    camera_suite(SimCamera::new(small_cam(), scene()), 3);
}

#[test]
fn sim_camera_with_the_stereo_model_conforms() {
    let cfg = SimCameraConfig {
        noise_model: hw::sim_camera::NoiseModel::ActiveStereo,
        ..small_cam()
    };
    camera_suite(SimCamera::new(cfg, scene()), 3);
}

#[test]
fn replay_camera_conforms() {
    let d = tempfile::tempdir().unwrap();
    let mut cam = SimCamera::new(small_cam(), scene());
    let mut files = Vec::new();
    let mut info = None;
    for k in 0..2 {
        let mut buf = vec![PointXyz::NAN; 128 * 96];
        let fi = cam.capture(&mut buf).unwrap();
        let f = d.path().join(format!("{k:03}.ply"));
        hw::ply::write_cloud(&f, &buf, 128, 96).unwrap();
        files.push(f);
        info = Some(CameraInfo::from_frame(&fi));
    }
    // An unorganised recording too.
    let f = d.path().join("002.ply");
    std::fs::write(&f, "ply\nformat ascii 1.0\nelement vertex 3\nproperty float x\nproperty float y\nproperty float z\nend_header\n0 0 0\n1 0 0\n0 1 0.5\n").unwrap();
    files.push(f);
    camera_suite(
        ReplayCamera::new(files.clone(), info.clone(), true, 1 << 20),
        5,
    );
    // Without looping, the end of the recording is a clear error.
    let mut once = ReplayCamera::new(files, info, false, 1 << 20);
    for _ in 0..3 {
        let (w, h) = once.next_frame_dims().unwrap();
        once.capture(&mut vec![PointXyz::NAN; (w * h) as usize])
            .unwrap();
    }
    assert!(matches!(
        once.next_frame_dims(),
        Err(hw::CameraCaptureError::Exhausted { files: 3 })
    ));
}

#[test]
fn sim_arm_conforms() {
    arm_suite(SimArm::new(SimArmConfig::default(), Some(scene())));
}
