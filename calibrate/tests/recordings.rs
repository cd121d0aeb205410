//! Gate calibration from what a user has: recordings of their camera (scene exports), a parts
//! folder of their own (no `calibration-block` in it), and clear errors for bad recordings.
#![allow(clippy::unwrap_used, clippy::expect_used, missing_docs)]

use calibrate::{CalibrateError, CalibrateOptions, calibrate, calibrate_from_recordings};
use hw::Camera;
use hw::camera::CameraInfo;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::{SimCamera, SimCameraConfig};
use runtime::config::CameraSection;
use shared_types::PointXyz;
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("..")
}

/// A user's parts folder: two shipped part types copied, nothing else.
fn user_parts(dir: &Path) -> PathBuf {
    let parts = dir.join("my-parts");
    std::fs::create_dir_all(&parts).unwrap();
    for f in ["wedge.toml", "wedge.obj", "l-bracket.toml", "l-bracket.obj"] {
        std::fs::copy(repo().join("config/parts").join(f), parts.join(f)).unwrap();
    }
    parts
}

/// The default cell at 640 × 512 with `parts` as its parts folder.
fn config(parts: &Path) -> runtime::CellConfig {
    let mut cfg = runtime::CellConfig::embedded().unwrap();
    let CameraSection::Sim(c) = &mut cfg.camera else {
        panic!("simulated camera")
    };
    c.width = 640;
    c.height = 512;
    c.focal_length_px = 700.0;
    cfg.cell.parts_dir = parts.to_path_buf();
    cfg
}

/// Records `n` frames of wedges (and an L-bracket) as scene exports.
fn record(cfg: &runtime::CellConfig, dir: &Path, n: u64) -> Vec<PathBuf> {
    let CameraSection::Sim(cam) = &cfg.camera else {
        panic!()
    };
    let models: Vec<Arc<PartModel>> = ["wedge", "l-bracket"]
        .iter()
        .map(|p| Arc::new(PartModel::load(&cfg.parts_dir(), p).unwrap()))
        .collect();
    (0..n)
        .map(|k| {
            let scene = SimScene::generate(
                &cfg.bin,
                models.clone(),
                &[2, 1],
                Layout::Separated,
                900 + k,
            )
            .unwrap();
            let mut c = SimCamera::new(
                SimCameraConfig {
                    seed: 900 + k,
                    ..cam.clone()
                },
                scene.clone(),
            );
            let mut buf = vec![PointXyz::NAN; (cam.width * cam.height) as usize];
            let info = c.capture(&mut buf).unwrap();
            let parts: Vec<_> = scene
                .parts
                .iter()
                .map(|p| (scene.models[p.model].name.clone(), p.base_from_part))
                .collect();
            let d = dir.join(format!("rec-{k}"));
            hw::recording::write(
                &d,
                &buf,
                cam.width,
                cam.height,
                &CameraInfo::from_frame(&info),
                &parts,
                &[],
            )
            .unwrap();
            d
        })
        .collect()
}

fn opts() -> CalibrateOptions {
    CalibrateOptions {
        samples: 6,
        ideal_frames: 2,
        ..Default::default()
    }
}

#[test]
fn a_users_parts_folder_without_a_calibration_block_calibrates() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(&user_parts(d.path()));
    assert!(cfg.all_part_names().unwrap().len() == 2);
    let c = calibrate(&cfg, "wedge", &opts(), &mut |_, _| {}).unwrap();
    assert_eq!(c.part, "wedge");
    assert!(c.made_from[0].contains("ideal signature from the part itself"));
    assert!(c.examples_right >= 5 && c.examples_wrong >= 5, "{c:?}");
    // The file round-trips and shows the weights.
    let path = c.save(&d.path().join("cal")).unwrap();
    let text = std::fs::read_to_string(path).unwrap();
    assert!(text.contains("# Classifier weights") && text.contains("continuation"));
    assert_eq!(
        gate::Calibration::load(&d.path().join("cal"), "wedge").unwrap(),
        c
    );
}

#[test]
fn calibration_from_recordings_is_reproducible_from_its_inputs() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(&user_parts(d.path()));
    let recs = record(&cfg, d.path(), 5);
    let a = calibrate_from_recordings(&cfg, "wedge", &recs, &opts(), &mut |_, _| {}).unwrap();
    let b = calibrate_from_recordings(&cfg, "wedge", &recs, &opts(), &mut |_, _| {}).unwrap();
    assert_eq!(a, b);
    assert!(
        a.made_from[0].starts_with("recordings (5)"),
        "{:?}",
        a.made_from
    );
    assert_eq!(a.camera.noise_model, "recorded");
    assert!(a.examples_right >= 5, "{a:?}");
}

#[test]
fn bad_recordings_get_a_clear_error() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(&user_parts(d.path()));
    let recs = record(&cfg, d.path(), 1);
    let e = |dirs: &[PathBuf], part: &str| {
        calibrate_from_recordings(&cfg, part, dirs, &opts(), &mut |_, _| {})
            .unwrap_err()
            .to_string()
    };
    // No truth.
    let no_truth = d.path().join("no-truth");
    std::fs::create_dir_all(&no_truth).unwrap();
    std::fs::copy(recs[0].join("cloud.ply"), no_truth.join("cloud.ply")).unwrap();
    let m = e(std::slice::from_ref(&no_truth), "wedge");
    assert!(
        m.contains("truth.toml is missing") && m.contains("no-truth"),
        "{m}"
    );
    // The wrong part: no recording shows it.
    let m = e(&recs, "l-bracket-xl");
    assert!(m.contains("unknown part 'l-bracket-xl'"), "{m}");
    let only_brackets = d.path().join("brackets");
    std::fs::create_dir_all(&only_brackets).unwrap();
    std::fs::copy(recs[0].join("cloud.ply"), only_brackets.join("cloud.ply")).unwrap();
    let truth = std::fs::read_to_string(recs[0].join("truth.toml")).unwrap();
    std::fs::write(
        only_brackets.join("truth.toml"),
        truth.replace("name = \"wedge\"", "name = \"l-bracket\""),
    )
    .unwrap();
    let m = e(std::slice::from_ref(&only_brackets), "wedge");
    assert!(
        m.contains("none of the 1 recordings contains part 'wedge'") && m.contains("l-bracket"),
        "{m}"
    );
    // A point that is part NaN.
    let nan = d.path().join("nan");
    std::fs::create_dir_all(&nan).unwrap();
    std::fs::copy(recs[0].join("truth.toml"), nan.join("truth.toml")).unwrap();
    let cam = CameraInfo::read(&nan.join("truth.toml")).unwrap();
    let mut pts = vec![
        PointXyz {
            x: 0.0,
            y: 0.0,
            z: 0.1
        };
        (cam.width * cam.height) as usize
    ];
    pts[7].y = f32::NAN;
    hw::ply::write_cloud(&nan.join("cloud.ply"), &pts, cam.width, cam.height).unwrap();
    let m = e(std::slice::from_ref(&nan), "wedge");
    assert!(m.contains("nan") && m.contains("cloud.ply"), "{m}");
    // No folder at all.
    assert!(matches!(
        calibrate_from_recordings(&cfg, "wedge", &[], &opts(), &mut |_, _| {}),
        Err(CalibrateError::NoRecordings)
    ));
}

#[test]
fn the_gate_is_evaluated_on_held_out_recordings() {
    let d = tempfile::tempdir().unwrap();
    let mut cfg = config(&user_parts(d.path()));
    let recs = record(&cfg, d.path(), 7);
    let cal = d.path().join("cal");
    calibrate_from_recordings(&cfg, "wedge", &recs[..5], &opts(), &mut |_, _| {})
        .unwrap()
        .save(&cal)
        .unwrap();
    cfg.gate.calibration_dir = cal.display().to_string();
    // The two frames the calibration never saw, given as a folder of recordings.
    let held_out = d.path().join("held-out");
    std::fs::create_dir_all(&held_out).unwrap();
    for r in &recs[5..] {
        std::fs::rename(r, held_out.join(r.file_name().unwrap())).unwrap();
    }
    let dirs = calibrate::dataset::recording_dirs(std::slice::from_ref(&held_out)).unwrap();
    assert_eq!(dirs.len(), 2);
    let judged =
        calibrate::dataset::evaluate(&cfg, &dirs, &["wedge".to_string()], &mut |_, _| {}).unwrap();
    assert!(!judged.is_empty());
    assert!(
        judged
            .iter()
            .all(|j| (0.0..=1.0).contains(&j.probability) && j.part == "wedge")
    );
    let c = calibrate::dataset::Confusion::of(&judged, |j| j.accepted);
    assert_eq!(
        c.right_accepted + c.right_refused + c.wrong_accepted + c.wrong_refused,
        judged.len()
    );
    // Two wedges lie apart in each frame: the matcher finds some, and the gate trusts the best
    // right one more than any wrong one. (Not "accepted at 0.7": a calibration of five frames
    // moves by a few hundredths with any change to the matcher, and the level is the cell's.)
    let best = |right: bool| {
        judged
            .iter()
            .filter(|j| j.right == right)
            .map(|j| j.probability)
            .fold(f64::NEG_INFINITY, f64::max)
    };
    assert!(c.right_accepted + c.right_refused >= 1, "{c:?}");
    assert!(best(true) > best(false), "{c:?}: {judged:?}");
    // Each detection says why it was labelled so: its error to the nearest true wedge agrees
    // with the label, and the features the gate weighed are all there.
    for j in &judged {
        let (e_m, e_rad) = j.error.expect("every frame holds wedges");
        assert_eq!(j.right, e_m <= 0.002 && e_rad <= 2f64.to_radians(), "{j:?}");
        assert_eq!(j.features.len(), gate::FEATURES.len());
        assert!(j.features.iter().all(|v| v.is_finite()), "{j:?}");
    }
    // A part without a calibration is a clear error, not a silent skip.
    let e = calibrate::dataset::evaluate(&cfg, &dirs, &["l-bracket".to_string()], &mut |_, _| {})
        .unwrap_err()
        .to_string();
    assert!(e.contains("l-bracket"), "{e}");
}

#[test]
fn partial_labels_judge_only_the_listed_instance() {
    use calibrate::{detections_of, frame_examples, recording_frame};
    use rand::SeedableRng;
    let d = tempfile::tempdir().unwrap();
    let cfg = config(&user_parts(d.path()));
    let model = Arc::new(PartModel::load(&cfg.parts_dir(), "wedge").unwrap());
    let m = matcher::Matcher::new(&model, matcher::stage::params_for(&cfg)).unwrap();
    let o = opts();
    let ideal = vec![0.5; o.grid.steps];
    let label =
        |frame: &calibrate::FrameRef, partial: bool, truths: &[nalgebra::Isometry3<f64>]| {
            let found = detections_of(&m, frame, truths, partial);
            let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(1);
            let ex = frame_examples(
                &m.model, frame, &found, truths, partial, &o, &ideal, &mut rng,
            );
            (
                ex.iter().filter(|e| e.right).count(),
                ex.iter().filter(|e| !e.right).count(),
            )
        };
    // A frame where the search finds both wedges at their poses.
    let recs = record(&cfg, d.path(), 4);
    let (rec, r) = recs
        .iter()
        .map(|p| (p, hw::recording::Recording::read(p, 1 << 22).unwrap()))
        .find(|(_, r)| label(&recording_frame(r).unwrap(), false, &r.truths("wedge")).0 == 2)
        .expect("a frame with both wedges found");
    assert!(!r.partial);
    let frame = recording_frame(&r).unwrap();
    let wedges = r.truths("wedge");
    let (_, wrong_all) = label(&frame, false, &wedges);
    // Only the first wedge listed: with complete labels the second wedge's right match would
    // count as wrong; with partial labels nothing is said about it.
    let first = &wedges[..1];
    let (right_c, wrong_c) = label(&frame, false, first);
    let (right_p, wrong_p) = label(&frame, true, first);
    assert_eq!((right_c, right_p), (1, 1));
    assert_eq!(
        wrong_c,
        wrong_p + 1,
        "complete {wrong_c}, partial {wrong_p}"
    );
    assert!(wrong_p < wrong_all, "{wrong_p} {wrong_all}");
    // The truth file says which it is, and a bad value is a clear error.
    let t = rec.join("truth.toml");
    let text = std::fs::read_to_string(&t).unwrap();
    std::fs::write(&t, format!("labels = \"partial\"\n{text}")).unwrap();
    assert!(
        hw::recording::Recording::read(rec, 1 << 22)
            .unwrap()
            .partial
    );
    std::fs::write(&t, format!("labels = \"some\"\n{text}")).unwrap();
    let e = hw::recording::Recording::read(rec, 1 << 22)
        .unwrap_err()
        .to_string();
    assert!(e.contains("labels") && e.contains("partial"), "{e}");
}
