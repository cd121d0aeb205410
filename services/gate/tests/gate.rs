//! The gate against known cases: a perfect match reproduces the ideal signature; the right part
//! at its true pose is accepted; a wrong part, the part scaled to 80 % and to 120 %, and a
//! heavily occluded instance are refused; a part without calibration is refused with advice.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use domain::cloud::CloudView;
use domain::model::Model;
use gate::{Calibration, Gate, GateParams, Grid, observe, signature};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{BinConfig, Layout, SimScene};
use hw::sim_camera::{SimCamera, SimCameraConfig};
use nalgebra::{Isometry3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use shared_types::{Intrinsics, PointXyz, reason};
use std::path::{Path, PathBuf};
use std::sync::Arc;

fn repo() -> PathBuf {
    Path::new(env!("CARGO_MANIFEST_DIR")).join("../..")
}
fn parts_dir() -> PathBuf {
    repo().join("config/parts")
}
fn part(name: &str) -> PartModel {
    PartModel::load(&parts_dir(), name).unwrap()
}
fn gate(name: &str) -> Gate {
    let c = Calibration::load(&repo().join("config/calibration"), name).unwrap();
    Gate::new(&part(name), c, GateParams::default()).unwrap()
}

#[test]
fn a_perfect_match_has_the_ideal_signature() {
    // The scene is the model's own surface, each point pushed along its normal by Gaussian
    // noise: the nearest scene point of every model point is its own noisy copy, so the
    // observed signature is the signature of the noise alone, which is what the ideal is.
    let p = part("calibration-block");
    let model = Model::new(&p, 0.002).unwrap();
    let pose = Isometry3::new(Vector3::new(0.02, -0.01, 0.03), Vector3::new(0.3, 0.2, 0.1));
    let mut rng = rand::rngs::StdRng::seed_from_u64(5);
    let mut noise = Vec::new();
    let scene: Vec<PointXyz> = model
        .points
        .iter()
        .zip(&model.normals)
        .map(|(q, n)| {
            let e: f64 = (rng.random::<f64>() - 0.5) * 0.0008; // |e| ≤ 0.4 mm
            noise.push(e.abs());
            let w = pose * (q + n * e);
            PointXyz {
                x: w.x as f32,
                y: w.y as f32,
                z: w.z as f32,
            }
        })
        .collect();
    let grid = Grid::DEFAULT;
    let all: Vec<usize> = (0..model.points.len()).collect();
    // Seen from a camera above, unorganised (no occlusion test): only back faces are filtered.
    let base_from_camera = Isometry3::translation(0.0, 0.0, 1.0);
    let view = CloudView {
        points: &scene,
        width: scene.len(),
        height: 1,
        camera: Point3::new(0.0, 0.0, 1.0),
        pixel_m: 0.0,
    };
    let score = domain::visibility::ScoreParams::default();
    // The ideal over exactly the points the camera sees.
    let cam_part = pose.inverse() * Point3::new(0.0, 0.0, 1.0);
    let seen: Vec<f64> = model
        .points
        .iter()
        .zip(&model.normals)
        .zip(&noise)
        .filter(|((q, n), _)| n.dot(&(cam_part - *q)) > 0.02 * (cam_part - *q).norm())
        .map(|(_, e)| *e)
        .collect();
    let ideal = signature(&seen, &grid);
    let obs = observe(
        &model,
        &all,
        view,
        &base_from_camera,
        Intrinsics::default(),
        &pose,
        &grid,
        &ideal,
        &score,
        None,
    );
    let worst = obs
        .signature
        .iter()
        .zip(&ideal)
        .map(|(a, b)| (a - b).abs())
        .fold(0.0, f64::max);
    assert!(worst < 0.02, "signature differs from the ideal by {worst}");
    assert!(
        (obs.dissimilarity - 1.0).abs() < 0.01,
        "D = {}",
        obs.dissimilarity
    );
    assert!(obs.filtered_fraction > 0.2 && obs.filtered_fraction < 0.8);
}

/// A full-size frame of one `name` part (its mesh scaled by `scale`) resting on the floor.
fn frame(name: &str, scale: f64, seed: u64) -> (SimScene, Vec<PointXyz>, hw::FrameInfo) {
    frame_with(name, scale, seed, |c| c)
}

/// [`frame`] with the default camera changed by `camera`.
fn frame_with(
    name: &str,
    scale: f64,
    seed: u64,
    camera: impl FnOnce(SimCameraConfig) -> SimCameraConfig,
) -> (SimScene, Vec<PointXyz>, hw::FrameInfo) {
    let mut p = part(name);
    for v in &mut p.mesh.vertices {
        v.coords *= scale;
    }
    let scene = SimScene::generate(
        &BinConfig::default(),
        vec![Arc::new(p)],
        &[1],
        Layout::Separated,
        seed,
    )
    .unwrap();
    let cfg = runtime::CellConfig::embedded().unwrap();
    let runtime::config::CameraSection::Sim(cam) = cfg.camera else {
        panic!("the default camera is simulated")
    };
    let cam = camera(SimCameraConfig { seed, ..cam });
    let mut c = SimCamera::new(cam.clone(), scene.clone());
    let mut buf = vec![PointXyz::NAN; (cam.width * cam.height) as usize];
    let info = c.capture(&mut buf).unwrap();
    (scene, buf, info)
}

fn view<'a>(buf: &'a [PointXyz], info: &hw::FrameInfo) -> CloudView<'a> {
    CloudView {
        points: buf,
        width: info.width as usize,
        height: info.height as usize,
        camera: domain::cloud::camera_centre(&info.base_from_camera),
        pixel_m: 1.0 / info.intrinsics.fx,
    }
}

/// The gate's verdict on `pose`, reported with the σ its calibration's right matches had: what
/// the matcher reports for such a match (a σ of 0 lies far outside every calibration example,
/// where the classifier's log σ term only extrapolates).
fn judge(
    g: &Gate,
    buf: &[PointXyz],
    info: &hw::FrameInfo,
    pose: &Isometry3<f64>,
) -> gate::Judgement {
    let c = &g.calibration;
    g.judge(
        view(buf, info),
        &info.base_from_camera,
        info.intrinsics,
        pose,
        c.sigma_position_mm * 1e-3,
        c.sigma_rotation_deg.to_radians(),
    )
}

#[test]
fn the_right_part_is_accepted_and_wrong_or_rescaled_parts_are_refused() {
    let block = gate("calibration-block");
    for seed in [11, 12] {
        // The right part at its true pose.
        let (scene, buf, info) = frame("calibration-block", 1.0, seed);
        let truth = scene.parts[0].base_from_part;
        let j = judge(&block, &buf, &info, &truth);
        assert!(
            j.accept,
            "seed {seed}: the true pose refused: {}",
            j.explanation
        );
        assert_eq!(j.reason, reason::NONE);
        assert!(j.sigma_position_m > 0.0 && j.sigma_rotation_rad > 0.0);
        // Another part type's model at the block's pose (Fig. 13's "different part").
        let wedge = gate("wedge");
        let j = judge(&wedge, &buf, &info, &truth);
        assert!(
            !j.accept,
            "seed {seed}: a wedge accepted on a block: {}",
            j.explanation
        );
        // The block's model on blocks scaled to 80 % and 120 % (Fig. 13), at their true poses.
        for scale in [0.8, 1.2] {
            let (scene, buf, info) = frame("calibration-block", scale, seed);
            let j = judge(&block, &buf, &info, &scene.parts[0].base_from_part);
            assert!(
                !j.accept,
                "seed {seed}: a block scaled to {scale} accepted: {}",
                j.explanation
            );
            assert!(matches!(
                j.reason,
                reason::LOW_PROBABILITY | reason::OCCLUDED
            ));
        }
    }
}

/// A person's answer is a prior, not a pass: the confirmed judgement multiplies the
/// classifier's odds by exactly the prior odds over the calibration's base-rate odds, a wrong
/// part type on a block stays refused even with the prior, and a prior at the base rate changes
/// nothing.
#[test]
fn a_confirmed_pose_is_judged_with_the_operators_prior() {
    let block = gate("calibration-block");
    let (scene, buf, info) = frame("calibration-block", 1.0, 11);
    let truth = scene.parts[0].base_from_part;
    let c = &block.calibration;
    let base = c.examples_right as f64 / (c.examples_right + c.examples_wrong) as f64;
    let odds = |p: f64| p / (1.0 - p);
    // A near miss (3 mm off): a pose the classifier doubts.
    let off = Isometry3::translation(0.003, 0.0, 0.0) * truth;
    let j = judge(&block, &buf, &info, &off);
    let k = block.confirmed_by_operator(j.clone());
    let ratio = odds(k.probability) / odds(j.probability);
    let want = odds(0.9) / odds(base);
    assert!(
        (ratio / want - 1.0).abs() < 1e-6,
        "odds × {ratio}, the prior's {want}"
    );
    assert!(
        k.explanation.contains("confirmed by a person"),
        "{}",
        k.explanation
    );
    assert_eq!(k.accept, k.probability >= 0.7);
    // A wedge's model on the block: the evidence outweighs the prior.
    let wedge = gate("wedge");
    let w = wedge.confirmed_by_operator(judge(&wedge, &buf, &info, &truth));
    assert!(
        !w.accept,
        "a wedge accepted on a block with the prior: {}",
        w.explanation
    );
    // A prior no better than the base rate: the classifier's own probability.
    let mut plain = gate("calibration-block");
    plain.params.operator_prior = base;
    let same = plain.confirmed_by_operator(j.clone());
    assert!((same.probability - j.probability).abs() < 1e-12);
    assert_eq!(same.accept, j.accept);
}

#[test]
fn a_mostly_hidden_part_is_refused() {
    let block = gate("calibration-block");
    let (scene, mut buf, info) = frame("calibration-block", 1.0, 11);
    let truth = scene.parts[0].base_from_part;
    assert!(judge(&block, &buf, &info, &truth).accept);
    // An occluder 30 mm in front of most of the block: every pixel within the block's
    // bounding sphere moves towards the camera, except a thin slice at one end.
    let cam = domain::cloud::camera_centre(&info.base_from_camera);
    let centre = truth * Point3::origin();
    for p in buf.iter_mut().filter(|p| p.is_valid()) {
        let q = Point3::new(p.x as f64, p.y as f64, p.z as f64);
        if (q - centre).norm() < 0.06 && q.x < centre.x + 0.02 {
            let to_cam = (cam - q).normalize();
            let m = q + to_cam * 0.03;
            *p = PointXyz {
                x: m.x as f32,
                y: m.y as f32,
                z: m.z as f32,
            };
        }
    }
    let j = judge(&block, &buf, &info, &truth);
    assert!(!j.accept, "{}", j.explanation);
    assert!(
        matches!(j.reason, reason::OCCLUDED | reason::LOW_PROBABILITY),
        "{}",
        j.explanation
    );
    assert!(j.observation.filtered_fraction > 0.7);
}

#[test]
fn a_part_without_calibration_is_refused_with_advice() {
    let dir = tempfile_dir();
    let e = Calibration::load(&dir, "wedge").unwrap_err().to_string();
    assert!(e.contains("pickcell calibrate --part wedge"), "{e}");
    // A damaged file names itself and says what to do.
    std::fs::write(dir.join("wedge.toml"), "part = \"wedge\"\nmu = 1.0\n").unwrap();
    let e = Calibration::load(&dir, "wedge").unwrap_err().to_string();
    assert!(e.contains("wedge.toml") && e.contains("re-run"), "{e}");
    std::fs::remove_dir_all(&dir).ok();
}

fn tempfile_dir() -> PathBuf {
    let d = std::env::temp_dir().join(format!("pickcell-gate-test-{}", std::process::id()));
    std::fs::create_dir_all(&d).unwrap();
    d
}

#[test]
fn shipped_calibrations_cover_every_part() {
    let cfg = runtime::CellConfig::embedded().unwrap();
    for name in cfg.all_part_names().unwrap() {
        let c = Calibration::load(&cfg.calibration_dir(), &name).unwrap();
        assert_eq!(c.part, name);
        assert!(c.matched >= 5 && c.mu > 0.5 && c.mu < 1.2, "{name}: {c:?}");
        assert_eq!(c.dissimilarities.len(), c.matched);
    }
}

/// The frame's own surface noise, as the gate measures it around a part, for a camera at
/// `position_mm` with `model` and structured-light depth noise `sl_noise_mm`.
fn measured_noise_mm(
    position_mm: [f64; 3],
    model: hw::sim_camera::NoiseModel,
    sl_noise_mm: f64,
    seed: u64,
) -> f64 {
    let (scene, buf, info) = frame_with("calibration-block", 1.0, seed, |c| SimCameraConfig {
        position_mm,
        noise_model: model,
        depth_noise_mm: sl_noise_mm,
        ..c
    });
    let pose = scene.parts[0].base_from_part;
    gate::evidence::surface_noise_m(
        &view(&buf, &info),
        &info.intrinsics,
        &info.base_from_camera.inverse(),
        &(pose * Point3::origin()),
        0.06,
    )
    .expect("a full frame around a part is measurable")
        * 1e3
}

#[test]
fn the_frame_tells_its_own_surface_noise() {
    use hw::sim_camera::NoiseModel::{ActiveStereo, StructuredLight};
    let (overhead, oblique) = ([0.0, 0.0, 1000.0], [0.0, -450.0, 850.0]);
    for (i, pos) in [overhead, oblique].into_iter().enumerate() {
        // Constant depth noise along the ray: the measured point-to-plane noise follows it,
        // below it on surfaces seen obliquely, where only the cosine reaches the normal (the
        // oblique camera sees the floor and the block's sides at 30–60°).
        let lo = measured_noise_mm(pos, StructuredLight, 0.3, 21 + i as u64);
        let hi = measured_noise_mm(pos, StructuredLight, 0.6, 21 + i as u64);
        assert!(
            (0.15..=0.33).contains(&lo),
            "camera {i}: σ 0.3 mm read as {lo:.3} mm"
        );
        assert!(
            (1.7..=2.2).contains(&(hi / lo)),
            "camera {i}: twice the noise read {:.2}×",
            hi / lo
        );
        // The stereo model adds lateral jitter (off-plane on every tilted surface) to its
        // 0.35 mm-at-1-m depth noise: measured above the structured light's 0.3 mm.
        let st = measured_noise_mm(pos, ActiveStereo, 0.3, 21 + i as u64);
        assert!(
            st > lo && st < 4.0 * lo,
            "camera {i}: stereo {st:.3} mm against {lo:.3} mm"
        );
        eprintln!(
            "camera {i}: structured light 0.3 / 0.6 mm → {lo:.3} / {hi:.3} mm, stereo {st:.3} mm"
        );
    }
}
