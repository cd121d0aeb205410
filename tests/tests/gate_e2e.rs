//! Ingest → matcher → gate → planner → supervisor as real processes: an easy bin gets accepts
//! and released plans, a bin without the ordered part gets low-confidence verdicts. The gate is
//! calibrated first for this test's frame size with `pickcell calibrate` (a few samples).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;
use tests::*;

fn config(
    dir: &std::path::Path,
    scene_part: &str,
    calibration: &std::path::Path,
) -> std::path::PathBuf {
    small_config(
        dir,
        &[
            ("width = 160", "width = 640"),
            ("height = 128", "height = 512"),
            ("focal-length-px = 175", "focal-length-px = 700"),
            ("seed = 7", "seed = 3"),
            ("layout = \"piled\"", "layout = \"separated\""),
            (
                "parts = [\n    { name = \"shaft\", count = 3 },\n    { name = \"l-bracket\", count = 3 },\n    { name = \"calibration-block\", count = 1 },\n    { name = \"hex-prism\", count = 2 },\n    { name = \"u-channel\", count = 2 },\n]",
                &format!("parts = [{{ name = \"{scene_part}\", count = 2 }}]"),
            ),
            (
                "{ part = \"shaft\", count = 2, accuracy-mm = 2.0 },\n    { part = \"l-bracket\", count = 1, accuracy-mm = 2.0 },",
                "{ part = \"calibration-block\", count = 2, accuracy-mm = 2.0 },",
            ),
            (
                "enabled = false\naccept-probability",
                "enabled = true\naccept-probability",
            ),
            (
                &format!(
                    "calibration-dir = \"{}\"",
                    repo().join("config/calibration").display()
                ),
                &format!("calibration-dir = \"{}\"", calibration.display()),
            ),
        ],
        "",
    )
}

#[test]
fn the_gate_accepts_and_the_planner_plans_an_easy_bin_and_a_bin_without_the_part_is_doubted() {
    let d = tempfile::tempdir().unwrap();
    let calib = d.path().join("calibration");
    let easy_dir = d.path().join("easy");
    let wrong_dir = d.path().join("wrong");
    std::fs::create_dir_all(&easy_dir).unwrap();
    std::fs::create_dir_all(&wrong_dir).unwrap();
    let easy = config(&easy_dir, "calibration-block", &calib);
    let wrong = config(&wrong_dir, "hex-prism", &calib);

    // No calibration yet: the daemon refuses to start and says how to make one.
    let (status, _, err) = wait_output(
        spawn_pickcell(&[
            "run",
            "--config",
            easy.to_str().unwrap(),
            "--cell",
            &unique_cell("gatenocal"),
            "--frames",
            "1",
        ]),
        Duration::from_secs(60),
    );
    assert!(!status.success());
    assert!(
        err.contains("pickcell calibrate --part calibration-block"),
        "{err}"
    );

    let (status, out, err) = wait_output(
        spawn_pickcell(&[
            "calibrate",
            "--config",
            easy.to_str().unwrap(),
            "--part",
            "calibration-block",
            "--samples",
            "8",
        ]),
        Duration::from_secs(300),
    );
    assert!(status.success(), "{out}\n{err}");
    assert!(calib.join("calibration-block.toml").exists(), "{out}");

    let out = run_two_frames(&easy, "gateok");
    assert!(
        out.contains("verdicts               2 accepted, 0 low confidence"),
        "{out}"
    );
    // The planner stage plans both accepted blocks, and the supervisor releases the plans.
    assert!(out.contains("plans                  2 released"), "{out}");

    // Another planner process in its place (the cycle-stage skeleton, a trivially simple
    // straight-down planner): the same cycles, its plans released.
    let other_dir = d.path().join("other-planner");
    std::fs::create_dir_all(&other_dir).unwrap();
    let other = other_dir.join("cell.toml");
    std::fs::write(
        &other,
        format!(
            "{}\n[stages]\nplanner = {{ command = [\"{}\"] }}\n",
            std::fs::read_to_string(&easy).unwrap(),
            env!("CARGO_BIN_EXE_straight_down_planner")
        ),
    )
    .unwrap();
    let out = run_two_frames(&other, "otherplanner");
    assert!(out.contains("plans                  2 released"), "{out}");
    assert_eq!(out.matches("straight-down plan").count(), 2, "{out}");

    let out = run_two_frames(&wrong, "gatewrong");
    assert!(
        out.contains("verdicts               0 accepted, 2 low confidence"),
        "{out}"
    );
}

/// `pickcell run --frames 2` on `cfg` in a cell of its own; checks it succeeded and left no
/// shared memory, and returns its summary (stdout, with stderr appended for failure messages).
fn run_two_frames(cfg: &std::path::Path, tag: &str) -> String {
    let cell = unique_cell(tag);
    let (status, out, err) = wait_output(
        spawn_pickcell(&[
            "run",
            "--config",
            cfg.to_str().unwrap(),
            "--cell",
            &cell,
            "--frames",
            "2",
        ]),
        Duration::from_secs(180),
    );
    assert!(status.success(), "{err}");
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
    format!("{out}\n{err}")
}
