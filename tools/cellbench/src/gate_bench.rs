//! `cellbench gate`: the confidence gate's confusion table over generated bins and adversarial
//! cases (§4.2, Fig. 13), per camera pose, sensor model and part set, with the gate calibrated
//! for that camera (`--calibrate-on same`) or for the *other* sensor model (`--calibrate-on
//! other`: calibrate on one, judge on the other, without refitting).
//!
//! Calibration frames derive from `--calibration-seed`; the judged bins from `--seed-base`, so
//! the classifier never sees a judged frame. The generated part types come from
//! `seed_base + 1` (the same set `cellbench match` uses with that base).

use crate::class_bin;
use anyhow::{Context, Result, bail};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::{NoiseModel, SimCamera, SimCameraConfig};
use runtime::config::CameraSection;
use shared_types::PointXyz;
use std::io::Write;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// Settings of one run.
pub struct GateBench {
    /// Bins per category.
    pub bins: usize,
    /// Camera poses.
    pub poses: Vec<String>,
    /// Sensor models the frames are judged with.
    pub models: Vec<NoiseModel>,
    /// Part sets.
    pub sets: Vec<String>,
    /// "same" (calibrated for the judged sensor) or "other" (for the other one).
    pub calibrate_on: Vec<String>,
    /// Calibration lone-part samples per part type.
    pub samples: usize,
    /// Calibration seed.
    pub calibration_seed: u64,
    /// Judged bins' seed base.
    pub seed_base: u64,
    /// Generated part types.
    pub generated: usize,
    /// Keep calibrations here (reused when present: delete to recalibrate).
    pub keep: Option<PathBuf>,
    /// Near misses of the calibration (`CalibrateOptions::near_miss_m`).
    pub near_miss_m: Option<(f64, f64)>,
    /// Piled calibration frames per lone one (`CalibrateOptions::piled_per_lone`).
    pub piled_per_lone: f64,
    /// Heaped (one type) calibration frames per lone one (`CalibrateOptions::heaped_per_lone`).
    pub heaped_per_lone: f64,
    /// Every judged detection with its features goes here (CSV), for analysis.
    pub cases_csv: Option<PathBuf>,
}

/// One judged detection.
#[derive(Clone, Copy)]
struct Case {
    right: bool,
    /// Wrong by the 2 mm / 2° rule but the right part within 5 mm / 5° of an instance: inside
    /// the spread of the matcher's own error for noisy cameras.
    near_right: bool,
    probability: f64,
    occluded: bool,
}

const LEVELS: [f64; 9] = [0.2, 0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.98];

fn other(m: NoiseModel) -> NoiseModel {
    match m {
        NoiseModel::StructuredLight => NoiseModel::ActiveStereo,
        NoiseModel::ActiveStereo => NoiseModel::StructuredLight,
    }
}

impl GateBench {
    /// Runs every setup and prints the tables.
    pub fn run(&self) -> Result<()> {
        let base = crate::base_config()?;
        let CameraSection::Sim(base_cam) = base.camera.clone() else {
            bail!("needs the simulated camera")
        };
        let root = match &self.keep {
            Some(p) => p.clone(),
            None => std::env::temp_dir().join(format!("cellbench-gate-{}", std::process::id())),
        };
        // Parts folders: shipped, and shipped + generated (the generated set's bins mix only
        // generated types, but the calibration's absent and piled frames may draw on all).
        let gen_dir = root.join("parts-generated");
        let shipped_dir = base.parts_dir();
        std::fs::create_dir_all(&gen_dir)?;
        for e in std::fs::read_dir(&shipped_dir)? {
            let p = e?.path();
            if let Some(n) = p.file_name() {
                std::fs::copy(&p, gen_dir.join(n))?;
            }
        }
        let gen_names = hw::partgen::write_set(&gen_dir, self.seed_base + 1, self.generated)?;
        let level = base.gate.accept_probability;
        println!(
            "gate on generated bins: every detection the matcher returns is judged; right = right part within 2 mm / 2° of a true instance; accept level {level}; calibration: {} lone samples per part type, seed {}; judged bins from seed {}",
            self.samples, self.calibration_seed, self.seed_base
        );
        println!();
        println!(
            "| camera | judged on | calibrated on | parts | detections | right accepted | right refused | wrong accepted | of which within 5 mm / 5° | wrong refused | false accepts | false rejects | of which 120 % accepted |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        let mut sweeps = Vec::new();
        let mut cats = Vec::new();
        for pose in &self.poses {
            let position_mm = crate::match_bench::pose(pose)?.position_mm;
            for set in &self.sets {
                let (parts_dir, names): (PathBuf, Vec<String>) = match set.as_str() {
                    "shipped" => (shipped_dir.clone(), base.all_part_names()?),
                    "generated" => (gen_dir.clone(), gen_names.clone()),
                    o => bail!("unknown part set '{o}'"),
                };
                let parts: Vec<Arc<PartModel>> = names
                    .iter()
                    .map(|n| PartModel::load(&parts_dir, n).map(Arc::new))
                    .collect::<Result<_, _>>()?;
                for &judged_on in &self.models {
                    for cal in &self.calibrate_on {
                        let cal_model = match cal.as_str() {
                            "same" => judged_on,
                            "other" => other(judged_on),
                            o => bail!("--calibrate-on {o}: same or other"),
                        };
                        let cam = SimCameraConfig {
                            noise_model: judged_on,
                            position_mm,
                            ..base_cam.clone()
                        };
                        let cal_dir = root.join(format!("cal-{pose}-{}-{set}", cal_model.name()));
                        let cfg = self.calibrated(
                            &base,
                            &SimCameraConfig {
                                noise_model: cal_model,
                                ..cam.clone()
                            },
                            &parts_dir,
                            &cal_dir,
                            &names,
                        )?;
                        let tag = format!(
                            "{pose} / {} / calibrated {} / {set}",
                            judged_on.name(),
                            cal_model.name()
                        );
                        let (cases, by_cat) = self.judge_all(&cfg, &cam, &parts, &tag)?;
                        let n = cases.len();
                        let (ra, rr, wa, wr) = cases.iter().fold((0, 0, 0, 0), |t, c| {
                            let acc = c.probability >= level && !c.occluded;
                            match (c.right, acc) {
                                (true, true) => (t.0 + 1, t.1, t.2, t.3),
                                (true, false) => (t.0, t.1 + 1, t.2, t.3),
                                (false, true) => (t.0, t.1, t.2 + 1, t.3),
                                (false, false) => (t.0, t.1, t.2, t.3 + 1),
                            }
                        });
                        let near = cases
                            .iter()
                            .filter(|c| c.near_right && c.probability >= level && !c.occluded)
                            .count();
                        let big = by_cat
                            .iter()
                            .find(|(l, _)| l.contains("120"))
                            .map(|(_, c)| {
                                c.iter()
                                    .filter(|c| c.probability >= level && !c.occluded)
                                    .count()
                            })
                            .unwrap_or(0);
                        println!(
                            "| {pose} | {} | {} | {set} | {n} | {ra} | {rr} | {wa} | {near} | {wr} | **{:.1} %** | **{:.1} %** | {big} |",
                            judged_on.name(),
                            cal_model.name(),
                            100.0 * wa as f64 / n.max(1) as f64,
                            100.0 * rr as f64 / (ra + rr).max(1) as f64,
                        );
                        sweeps.push((tag.clone(), cases));
                        cats.push((tag, by_cat));
                    }
                }
            }
        }
        println!();
        println!("accept-level sweep (false accepts / false rejects, %):");
        println!();
        let head: Vec<String> = LEVELS.iter().map(|l| format!("{l}")).collect();
        println!("| setup | {} |", head.join(" | "));
        println!("|---|{}", "---|".repeat(LEVELS.len()));
        for (tag, cases) in &sweeps {
            let cells: Vec<String> = LEVELS
                .iter()
                .map(|&l| {
                    let acc = |c: &&Case| c.probability >= l && !c.occluded;
                    let wa = cases.iter().filter(|c| !c.right).filter(acc).count();
                    let right = cases.iter().filter(|c| c.right).count();
                    let rr = right - cases.iter().filter(|c| c.right).filter(acc).count();
                    format!(
                        "{:.1} / {:.1}",
                        100.0 * wa as f64 / cases.len().max(1) as f64,
                        100.0 * rr as f64 / right.max(1) as f64
                    )
                })
                .collect();
            println!("| {tag} | {} |", cells.join(" | "));
        }
        println!();
        println!("by category (right accepted / right refused / wrong accepted / wrong refused):");
        for (tag, by_cat) in &cats {
            let cells: Vec<String> = by_cat
                .iter()
                .map(|(l, cs)| {
                    let acc = |c: &&Case| c.probability >= level && !c.occluded;
                    let ra = cs.iter().filter(|c| c.right).filter(acc).count();
                    let r = cs.iter().filter(|c| c.right).count();
                    let wa = cs.iter().filter(|c| !c.right).filter(acc).count();
                    let w = cs.len() - r;
                    format!("{l} {ra}/{}/{wa}/{}", r - ra, w - wa)
                })
                .collect();
            println!("  {tag}: {}", cells.join("; "));
        }
        if self.keep.is_none() {
            let _ = std::fs::remove_dir_all(&root);
        }
        Ok(())
    }

    /// The cell config for `cam`, with every part of `names` calibrated for it in `dir`
    /// (reused if the files are there and were made for this camera).
    fn calibrated(
        &self,
        base: &runtime::CellConfig,
        cam: &SimCameraConfig,
        parts_dir: &Path,
        dir: &Path,
        names: &[String],
    ) -> Result<runtime::CellConfig> {
        let mut cfg = base.clone();
        cfg.camera = CameraSection::Sim(cam.clone());
        cfg.cell.parts_dir = parts_dir.to_path_buf();
        cfg.gate.calibration_dir = dir.display().to_string();
        let opts = calibrate::CalibrateOptions {
            samples: self.samples,
            seed: self.calibration_seed,
            near_miss_m: self.near_miss_m,
            piled_per_lone: self.piled_per_lone,
            heaped_per_lone: self.heaped_per_lone,
            ..Default::default()
        };
        for n in names {
            if gate::Calibration::load(dir, n).is_ok_and(|c| c.camera.mismatch(cam).is_none()) {
                continue;
            }
            let t = std::time::Instant::now();
            let c = calibrate::calibrate(&cfg, n, &opts, &mut |_, _| {})?;
            c.save(dir)?;
            eprintln!(
                "calibrated {n} for {} at {:?} in {:.0} s ({} right, {} wrong examples)",
                cam.noise_model.name(),
                cam.position_mm,
                t.elapsed().as_secs_f64(),
                c.examples_right,
                c.examples_wrong
            );
        }
        Ok(cfg)
    }

    /// Judges every detection of every category's bins.
    #[allow(clippy::type_complexity)]
    fn judge_all(
        &self,
        cfg: &runtime::CellConfig,
        cam: &SimCameraConfig,
        parts: &[Arc<PartModel>],
        tag: &str,
    ) -> Result<(Vec<Case>, Vec<(String, Vec<Case>)>)> {
        let mut csv = match &self.cases_csv {
            Some(path) => {
                let new = !path.exists();
                let mut f = std::io::BufWriter::new(
                    std::fs::OpenOptions::new()
                        .create(true)
                        .append(true)
                        .open(path)
                        .with_context(|| format!("opening {}", path.display()))?,
                );
                if new {
                    writeln!(
                        f,
                        "setup,part,category,right,probability,error-mm,error-deg,{}",
                        gate::FEATURES.join(",")
                    )?;
                }
                Some(f)
            }
            None => None,
        };
        let mut matchers = Vec::new();
        let mut gates = Vec::new();
        for p in parts {
            matchers.push(matcher::Matcher::new(p, matcher::stage::params_for(cfg))?);
            gates.push(gate::Gate::for_part(cfg, &p.name)?);
        }
        let categories = [
            ("class 1", 1u32, 1.0),
            ("class 2", 2, 1.0),
            ("class 3", 3, 1.0),
            ("absent", 4, 1.0),
            ("80 %", 1, 0.8),
            ("120 %", 1, 1.2),
            ("occluded", 5, 1.0),
            ("four types", 6, 1.0),
        ];
        let mut all = Vec::new();
        let mut by_cat = Vec::new();
        for (label, class, scale) in categories {
            let mut cs = Vec::new();
            for b in 0..self.bins {
                let target = b % parts.len();
                let (mut models, counts, layout) = if class == 5 {
                    (vec![parts[target].clone()], vec![12], Layout::Piled)
                } else {
                    class_bin(parts, class, b)
                };
                if scale != 1.0 {
                    models = models.iter().map(|m| Arc::new(m.scaled(scale))).collect();
                }
                let seed = self.seed_base
                    + 1000 * class as u64
                    + b as u64
                    + (scale * 100.0) as u64 * 100_000;
                let Ok(scene) = SimScene::generate(&cfg.bin, models, &counts, layout, seed) else {
                    continue;
                };
                let mut camera = SimCamera::new(
                    SimCameraConfig {
                        seed,
                        ..cam.clone()
                    },
                    scene.clone(),
                );
                let mut buf = vec![PointXyz::NAN; (cam.width * cam.height) as usize];
                let info = camera.capture(&mut buf)?;
                let view = domain::cloud::CloudView {
                    points: &buf,
                    width: cam.width as usize,
                    height: cam.height as usize,
                    camera: domain::cloud::camera_centre(&info.base_from_camera),
                    pixel_m: 1.0 / info.intrinsics.fx,
                };
                let m = &matchers[target];
                let out = m.find(view, &info.base_from_camera, info.intrinsics);
                let truths: Vec<_> = scene
                    .parts
                    .iter()
                    .filter(|p| scene.models[p.model].name == parts[target].name)
                    .map(|p| p.base_from_part)
                    .collect();
                for f in &out.found {
                    let j = gates[target].judge(
                        view,
                        &info.base_from_camera,
                        info.intrinsics,
                        &f.base_from_part,
                        f.sigma_position_m,
                        f.sigma_rotation_rad,
                    );
                    let err =
                        matcher::nearest_pose_error(&f.base_from_part, &truths, &m.model.symmetry)
                            .filter(|_| scale == 1.0);
                    let within =
                        |mm: f64| err.is_some_and(|e| e.0 <= mm * 1e-3 && e.1 <= mm.to_radians());
                    let right = within(2.0);
                    if let Some(f) = csv.as_mut() {
                        let (e_mm, e_deg) =
                            err.map_or((f64::NAN, f64::NAN), |e| (e.0 * 1e3, e.1.to_degrees()));
                        let v: Vec<String> = j
                            .evidence
                            .features()
                            .iter()
                            .map(|v| format!("{v}"))
                            .collect();
                        writeln!(
                            f,
                            "{tag},{},{label},{},{:.4},{e_mm:.3},{e_deg:.3},{}",
                            parts[target].name,
                            right as u8,
                            j.probability,
                            v.join(",")
                        )?;
                    }
                    if std::env::var_os("CELLBENCH_VERBOSE").is_some()
                        && right != (j.probability >= cfg.gate.accept_probability)
                    {
                        eprintln!(
                            "{} {label} bin {b} {}: p = {:.3}; {}{}{}",
                            if right {
                                "false reject"
                            } else {
                                "false accept"
                            },
                            parts[target].name,
                            j.probability,
                            j.explanation,
                            error_detail(&f.base_from_part, &truths, &m.model.symmetry),
                            if right {
                                String::new()
                            } else {
                                nearest_part(&scene, &f.base_from_part, seed)
                            }
                        );
                    }
                    cs.push(Case {
                        right,
                        near_right: !right && within(5.0),
                        probability: j.probability,
                        occluded: j.reason == shared_types::reason::OCCLUDED,
                    });
                }
            }
            all.extend(cs.iter().copied());
            by_cat.push((label.to_string(), cs));
        }
        Ok((all, by_cat))
    }
}

/// How a detection is off the nearest true instance (by position), modulo the symmetry: the
/// position error in the base frame and the rotation error's angle and axis in the part's frame
/// (a flat part turned about its own axis, a bar slid along its length), for the verbose output.
/// Where a wrong detection lies among the bin's parts of every type, for a person reading the
/// verbose lines: the part whose origin is nearest and how far, and the bin's seed (to render
/// the frame again: `SimScene::generate` with this bench's layout and that seed).
fn nearest_part(scene: &SimScene, est: &nalgebra::Isometry3<f64>, seed: u64) -> String {
    let near = scene
        .parts
        .iter()
        .map(|p| {
            let d = (p.base_from_part.translation.vector - est.translation.vector).norm();
            (d, &scene.models[p.model].name)
        })
        .min_by(|a, b| a.0.total_cmp(&b.0));
    match near {
        Some((d, name)) => format!(
            " [nearest part of any type: {name}, {:.0} mm from the estimate's origin; bin seed {seed}]",
            d * 1e3
        ),
        None => format!(" [bin seed {seed}]"),
    }
}

fn error_detail(
    est: &nalgebra::Isometry3<f64>,
    truths: &[nalgebra::Isometry3<f64>],
    symmetry: &[nalgebra::UnitQuaternion<f64>],
) -> String {
    let Some(t) = matcher::nearest_equivalent(est, truths, symmetry) else {
        return String::new();
    };
    let d = t.rotation.inverse() * est.rotation;
    let axis = d.axis().map(|a| a.into_inner()).unwrap_or_default();
    let dp = (est.translation.vector - t.translation.vector) * 1e3;
    format!(
        " [off by ({:.2}, {:.2}, {:.2}) mm and {:.2}° about ({:.2}, {:.2}, {:.2}) of the part]",
        dp.x,
        dp.y,
        dp.z,
        d.angle().to_degrees(),
        axis.x,
        axis.y,
        axis.z
    )
}
