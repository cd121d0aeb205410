//! The pickcell command line: help, errors on bad input, scene export, replay through the cell.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::Path;
use std::process::{Command, Output};

fn pickcell(args: &[&str]) -> Output {
    Command::new(env!("CARGO_BIN_EXE_pickcell"))
        .args(args)
        .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("../.."))
        .output()
        .unwrap()
}

/// `pickcell scene export --config CFG --seed SEED --out OUT EXTRA…`.
fn export(cfg: &Path, seed: &str, out: &Path, extra: &[&str]) -> Output {
    let mut args = vec![
        "scene",
        "export",
        "--config",
        cfg.to_str().unwrap(),
        "--seed",
        seed,
        "--out",
        out.to_str().unwrap(),
    ];
    args.extend_from_slice(extra);
    pickcell(&args)
}

fn text(o: &Output) -> (String, String) {
    (
        String::from_utf8_lossy(&o.stdout).into_owned(),
        String::from_utf8_lossy(&o.stderr).into_owned(),
    )
}

fn repo() -> std::path::PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR"))
        .join("../..")
        .canonicalize()
        .unwrap()
}

fn small_config(dir: &Path, extra_replace: &[(&str, &str)]) -> std::path::PathBuf {
    let mut t = std::fs::read_to_string(repo().join("config/cell.toml"))
        .unwrap()
        .replace("width = 1280", "width = 160")
        .replace("height = 1024", "height = 128")
        .replace("focal-length-px = 1400", "focal-length-px = 175")
        .replace(
            "parts-dir = \"parts\"",
            &format!("parts-dir = \"{}\"", repo().join("config/parts").display()),
        )
        // The shipped gate calibrations are for the full-size camera, not these small frames.
        .replace(
            "enabled = true\naccept-probability",
            "enabled = false\naccept-probability",
        );
    for (a, b) in extra_replace {
        assert!(t.contains(a), "{a}");
        t = t.replacen(a, b, 1);
    }
    let p = dir.join("cell.toml");
    std::fs::write(&p, t).unwrap();
    p
}

#[test]
fn every_subcommand_has_help() {
    for args in [
        vec!["--help"],
        vec!["run", "--help"],
        vec!["scene", "--help"],
        vec!["scene", "export", "--help"],
        vec!["stage", "--help"],
        vec!["stage", "ingest", "--help"],
        vec!["parts", "--help"],
    ] {
        let o = pickcell(&args);
        let (out, _) = text(&o);
        assert!(o.status.success(), "{args:?}");
        assert!(out.contains("Usage:"), "{args:?}: {out}");
    }
    let (out, _) = text(&pickcell(&["--help"]));
    for sub in ["run", "scene", "stage", "parts"] {
        assert!(out.contains(sub), "{out}");
    }
}

#[test]
fn bad_config_is_a_clear_error_not_a_panic() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(
        d.path(),
        &[(
            "wall-height-mm = 150",
            "wall-height-mm = 150\nwall-colour = 3",
        )],
    );
    let o = pickcell(&["run", "--config", cfg.to_str().unwrap(), "--frames", "1"]);
    let (_, err) = text(&o);
    assert!(!o.status.success());
    assert!(
        err.contains("cell.toml") && err.contains("wall-colour"),
        "{err}"
    );
    assert!(!err.contains("panicked"), "{err}");

    let cfg = small_config(
        d.path(),
        &[("depth-noise-mm = 0.3", "depth-noise-mm = 500")],
    );
    let (_, err) = text(&pickcell(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--frames",
        "1",
    ]));
    assert!(
        err.contains("camera.depth-noise-mm = 500") && err.contains("0 to 50"),
        "{err}"
    );

    let (_, err) = text(&pickcell(&["run", "--config", "/nonexistent/cell.toml"]));
    assert!(
        err.contains("cannot read config /nonexistent/cell.toml"),
        "{err}"
    );

    let (_, err) = text(&pickcell(&["run", "--stream=-3", "--frames", "1"]));
    assert!(
        err.contains("--stream -3: the rate must be between 0"),
        "{err}"
    );
}

#[test]
fn scene_export_writes_cloud_truth_and_meshes() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[]);
    let out = d.path().join("scene");
    let o = export(&cfg, "5", &out, &["--parts", "shaft,wedge", "--count", "3"]);
    let (so, se) = text(&o);
    assert!(o.status.success(), "{se}");
    assert!(so.contains("exported 6 parts"), "{so}");
    let truth: toml::Table =
        toml::from_str(&std::fs::read_to_string(out.join("truth.toml")).unwrap()).unwrap();
    let cam = truth["camera"].as_table().unwrap();
    assert_eq!(cam["width"].as_integer(), Some(160));
    assert_eq!(cam["base-from-camera"].as_array().unwrap().len(), 16);
    let parts = truth["part"].as_array().unwrap();
    assert_eq!(parts.len(), 6);
    assert_eq!(
        parts
            .iter()
            .filter(|p| p["name"].as_str() == Some("shaft"))
            .count(),
        3
    );
    for f in ["shaft.obj", "shaft.toml", "wedge.obj", "wedge.toml"] {
        assert!(out.join("parts").join(f).exists(), "{f}");
    }
    let ply = std::fs::read(out.join("cloud.ply")).unwrap();
    let header = String::from_utf8_lossy(&ply[..300]);
    assert!(
        header.contains("obj_info width 160") && header.contains("element vertex 20480"),
        "{header}"
    );
    // The same seed gives the same scene.
    let out2 = d.path().join("scene2");
    export(
        &cfg,
        "5",
        &out2,
        &["--parts", "shaft,wedge", "--count", "3"],
    );
    assert_eq!(
        std::fs::read(out.join("truth.toml")).unwrap(),
        std::fs::read(out2.join("truth.toml")).unwrap()
    );

    let o = export(&cfg, "1", &out, &["--parts", "sprocket"]);
    let (_, err) = text(&o);
    assert!(
        !o.status.success() && err.contains("unknown part 'sprocket'") && err.contains("l-bracket"),
        "{err}"
    );
}

#[test]
fn recorded_clouds_replay_through_the_cell_and_bad_files_are_reported() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[]);
    let scene = d.path().join("scene");
    assert!(export(&cfg, "2", &scene, &[]).status.success());
    let rec = d.path().join("rec");
    std::fs::create_dir(&rec).unwrap();
    std::fs::copy(scene.join("cloud.ply"), rec.join("a.ply")).unwrap();
    // A truncated recording next to the good one.
    let bytes = std::fs::read(scene.join("cloud.ply")).unwrap();
    std::fs::write(rec.join("b.ply"), &bytes[..bytes.len() / 2]).unwrap();
    let text_cfg = std::fs::read_to_string(&cfg).unwrap();
    let start = text_cfg.find("[camera]").unwrap();
    let end = text_cfg.find("[bin]").unwrap();
    let replay = format!(
        "[camera]\nkind = \"replay\"\ndir = \"{}\"\ncamera-file = \"{}\"\nloop = true\nmax-points = 20480\n\n",
        rec.display(),
        scene.join("truth.toml").display()
    );
    let cfg2 = d.path().join("replay.toml");
    std::fs::write(
        &cfg2,
        format!("{}{}{}", &text_cfg[..start], replay, &text_cfg[end..]),
    )
    .unwrap();
    let cell = format!("cli-replay-{}", std::process::id());
    let o = pickcell(&[
        "run",
        "--config",
        cfg2.to_str().unwrap(),
        "--cell",
        &cell,
        "--frames",
        "2",
    ]);
    let (so, se) = text(&o);
    assert!(o.status.success(), "{se}");
    assert!(so.contains("frames                 2"), "{so}");
    assert!(
        se.contains("malformed PLY cloud") && se.contains("b.ply"),
        "{se}"
    );
    assert!(!se.contains("panicked"), "{se}");
}

#[test]
fn match_on_a_scene_export_prints_detections_with_their_error_as_json() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[]);
    // 640 × 512 so the matcher has enough pixels; two separated blocks (seed 3 is known to work).
    let mut t = std::fs::read_to_string(&cfg).unwrap();
    t = t
        .replace("width = 160", "width = 640")
        .replace("height = 128", "height = 512")
        .replace("focal-length-px = 175", "focal-length-px = 700");
    std::fs::write(&cfg, t).unwrap();
    let scene = d.path().join("scene");
    let o = export(
        &cfg,
        "3",
        &scene,
        &[
            "--parts",
            "calibration-block",
            "--count",
            "2",
            "--layout",
            "separated",
        ],
    );
    assert!(o.status.success());
    let o = pickcell(&[
        "match",
        "--config",
        cfg.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--part",
        "calibration-block",
        "--json",
    ]);
    let (out, err) = text(&o);
    assert!(o.status.success(), "{err}");
    let v: serde_json::Value = serde_json::from_str(&out).unwrap();
    let arr = v.as_array().unwrap();
    assert!(!arr.is_empty(), "{out}");
    for key in [
        "part",
        "base-from-part",
        "rho-m",
        "filtered-fraction",
        "sigma-position-m",
        "sigma-rotation-rad",
        "time-s",
        "error-position-m",
    ] {
        assert!(arr[0].get(key).is_some(), "missing {key}: {out}");
    }
    assert_eq!(arr[0]["base-from-part"].as_array().unwrap().len(), 16);
    assert!(
        arr[0]["error-position-m"].as_f64().unwrap() < 0.002,
        "{out}"
    );
    // --cloud/--camera gives the same detections (the camera table of truth.toml is a camera file).
    let o = pickcell(&[
        "match",
        "--config",
        cfg.to_str().unwrap(),
        "--cloud",
        scene.join("cloud.ply").to_str().unwrap(),
        "--camera",
        scene.join("truth.toml").to_str().unwrap(),
        "--part",
        "calibration-block",
    ]);
    let (out, _) = text(&o);
    assert!(o.status.success() && out.contains("detection(s)"), "{out}");
    // A part that is not defined is a clear error.
    let (_, err) = text(&pickcell(&[
        "match",
        "--config",
        cfg.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--part",
        "sprocket",
    ]));
    assert!(err.contains("unknown part 'sprocket'"), "{err}");
}

#[test]
fn plan_on_a_scene_export_prints_the_plan_and_the_true_outcome_as_json() {
    let d = tempfile::tempdir().unwrap();
    let cfg = repo().join("config/cell.toml");
    let scene = d.path().join("scene");
    let o = pickcell(&[
        "scene",
        "export",
        "--config",
        cfg.to_str().unwrap(),
        "--seed",
        "4",
        "--parts",
        "calibration-block",
        "--count",
        "3",
        "--layout",
        "separated",
        "--out",
        scene.to_str().unwrap(),
    ]);
    assert!(o.status.success(), "{}", text(&o).1);
    let o = pickcell(&[
        "plan",
        "--config",
        cfg.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--part",
        "calibration-block",
        "--json",
    ]);
    let (so, se) = text(&o);
    assert!(o.status.success(), "{se}");
    let v: serde_json::Value = serde_json::from_str(&so).unwrap();
    for key in [
        "released",
        "p-fail",
        "trials",
        "plans-evaluated",
        "time-s",
        "waypoints",
        "truth-success",
    ] {
        assert!(v.get(key).is_some(), "no {key} in {so}");
    }
    assert_eq!(v["released"], true, "{so}");
    assert_eq!(v["truth-success"], true, "{so}");
    assert!(v["waypoints"].as_array().unwrap().len() >= 4);
    // A σ outside the allowed range is refused with the flag's name.
    let o = pickcell(&[
        "plan",
        "--config",
        cfg.to_str().unwrap(),
        "--scene",
        scene.to_str().unwrap(),
        "--part",
        "calibration-block",
        "--sigma-mm=-1",
    ]);
    assert!(!o.status.success());
    assert!(text(&o).1.contains("--sigma-mm"), "{}", text(&o).1);
}
