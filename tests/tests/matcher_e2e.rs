//! Ingest → matcher → supervisor as real processes: the detection of the cycle's part arrives
//! with a pose within tolerance of the simulator's ground truth.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::sync::Arc;
use std::time::Duration;
use tests::*;

/// The value of `key=` in a log line.
fn field(line: &str, key: &str) -> Option<f64> {
    line.split_whitespace()
        .find_map(|w| w.strip_prefix(&format!("{key}=")))
        .and_then(|v| v.trim_matches('"').parse().ok())
}

#[test]
fn the_matcher_stage_finds_the_ordered_part_at_its_true_pose() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(
        d.path(),
        &[
            ("width = 160", "width = 640"),
            ("height = 128", "height = 512"),
            ("focal-length-px = 175", "focal-length-px = 700"),
            ("seed = 7", "seed = 3"),
            ("layout = \"piled\"", "layout = \"separated\""),
            (
                "parts = [\n    { name = \"shaft\", count = 3 },\n    { name = \"l-bracket\", count = 3 },\n    { name = \"calibration-block\", count = 1 },\n    { name = \"hex-prism\", count = 2 },\n    { name = \"u-channel\", count = 2 },\n]",
                "parts = [{ name = \"calibration-block\", count = 2 }]",
            ),
            (
                "{ part = \"shaft\", count = 2, accuracy-mm = 2.0 },",
                "{ part = \"calibration-block\", count = 2, accuracy-mm = 2.0 },",
            ),
        ],
        "",
    );
    let cell = unique_cell("match");
    let child = spawn_pickcell(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--cell",
        &cell,
        "--frames",
        "2",
    ]);
    let (status, out, err) = wait_output(child, Duration::from_secs(120));
    assert!(status.success(), "{err}");
    assert!(
        out.contains("with detections        2 (part 'calibration-block')"),
        "{out}\n{err}"
    );
    // The truth: the same bin the simulated camera rendered.
    let c = runtime::CellConfig::load(&cfg).unwrap();
    let (models, counts) = c.scene_models().unwrap();
    let scene = hw::scene::SimScene::generate(
        &c.bin,
        models.iter().map(Arc::clone).collect(),
        &counts,
        c.scene.layout,
        c.scene.seed,
    )
    .unwrap();
    let lines: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("supervisor: detections"))
        .collect();
    assert_eq!(lines.len(), 2, "{err}");
    for l in lines {
        assert!(l.contains("part=\"calibration-block\""), "{l}");
        assert!(field(l, "found").unwrap() >= 1.0, "{l}");
        let p = nalgebra::Vector3::new(
            field(l, "x_mm").unwrap(),
            field(l, "y_mm").unwrap(),
            field(l, "z_mm").unwrap(),
        ) * 1e-3;
        let nearest = scene
            .parts
            .iter()
            .map(|t| (t.base_from_part.translation.vector - p).norm())
            .fold(f64::INFINITY, f64::min);
        assert!(
            nearest < 0.002,
            "best detection {:.1} mm from the nearest true block: {l}",
            nearest * 1e3
        );
    }
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}
