//! Criterion benchmark of the simulated camera: one full 1280 × 1024 frame of a piled mixed bin.
#![allow(clippy::unwrap_used, missing_docs)]

use criterion::{Criterion, criterion_group, criterion_main};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{BinConfig, Layout, SimScene};
use hw::sim_camera::{SimCamera, SimCameraConfig};
use shared_types::PointXyz;
use std::sync::Arc;

fn bench(c: &mut Criterion) {
    let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
    let names = [
        "shaft",
        "l-bracket",
        "calibration-block",
        "hex-prism",
        "u-channel",
    ];
    let models = names
        .iter()
        .map(|n| Arc::new(PartModel::load(&dir, n).unwrap()))
        .collect();
    let scene = SimScene::generate(
        &BinConfig::default(),
        models,
        &[3, 3, 1, 2, 2],
        Layout::Piled,
        7,
    )
    .unwrap();
    let mut cam = SimCamera::new(SimCameraConfig::default(), scene);
    let mut buf = vec![PointXyz::NAN; 1280 * 1024];
    c.bench_function("sim_camera_capture_1280x1024", |b| {
        b.iter(|| cam.capture(&mut buf).unwrap())
    });
    c.bench_function("sim_camera_depth_only_1280x1024", |b| {
        b.iter(|| cam.render_depth())
    });
}

criterion_group! {
    name = benches;
    config = Criterion::default().sample_size(20);
    targets = bench
}
criterion_main!(benches);
