//! `cellbench plan-truth`: is the planner's predicted success calibrated? For generated bins, the
//! topmost part's true pose is disturbed by N(0, σ) (a detection with that uncertainty), the
//! planner plans for the disturbed estimate with that σ, and the best plan is executed against
//! the true scene; predicted success (1 − P_f) is compared with the outcome, by bucket.

use anyhow::{Result, bail};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::SimCamera;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use shared_types::PointXyz;
use std::sync::Arc;

/// Runs `cases` cases for every part set × camera pose × sensor model. Part sets: `shipped`
/// (the six types of `config/parts/`) or `generated` (six types `hw::partgen` builds from
/// `seed`, written to a scratch folder: nobody tuned the planner on them).
pub fn plan_truth(
    cases: usize,
    poses: &[crate::match_bench::Pose],
    models: &[hw::sim_camera::NoiseModel],
    sets: &[String],
    seed: u64,
    opts: &TruthOptions,
) -> Result<()> {
    let cfg = crate::base_config()?;
    let runtime::config::CameraSection::Sim(base_cam) = cfg.camera.clone() else {
        bail!("needs the simulated camera")
    };
    let scratch = std::env::temp_dir().join(format!("cellbench-plan-truth-{}", std::process::id()));
    let mut pooled = Calibration::default();
    // The same, per σ level: pooled buckets mix levels whose errors may differ in sign.
    let mut pooled_sigma: [Calibration; 4] = Default::default();
    let mut pooled_mc: [McTally; 4] = Default::default();
    let mut pooled_releases = Releases::default();
    let mut setups = 0;
    for set in sets {
        let (dir, names) = match set.as_str() {
            "shipped" => (cfg.parts_dir(), cfg.all_part_names()?),
            "generated" => {
                let dir = scratch.join("parts");
                std::fs::create_dir_all(&dir)?;
                let names = hw::partgen::write_set(&dir, seed, 6)?;
                (dir, names)
            }
            other => bail!("unknown part set '{other}': shipped or generated"),
        };
        for pose in poses {
            for &model in models {
                let cam = hw::sim_camera::SimCameraConfig {
                    position_mm: pose.position_mm,
                    noise_model: model,
                    ..base_cam.clone()
                };
                println!(
                    "## parts {set}, camera {}, sensor {}",
                    pose.name,
                    model.name()
                );
                let (all, by_sigma, mc, releases) =
                    one_setup(&cfg, &cam, cases, &dir, &names, opts)?;
                pooled.add(&all);
                pooled_releases.add(&releases);
                for (p, c) in pooled_sigma.iter_mut().zip(&by_sigma) {
                    p.add(c);
                }
                for (p, c) in pooled_mc.iter_mut().zip(&mc) {
                    p.add(c);
                }
                setups += 1;
                println!();
            }
        }
    }
    let _ = std::fs::remove_dir_all(&scratch);
    if setups > 1 {
        println!(
            "## all {setups} setups pooled ({} cases): predicted success vs truly singulated",
            setups * cases
        );
        pooled.print();
        pooled_releases.print();
        for (c, (sp, sd)) in pooled_sigma.iter().zip(SIGMAS) {
            println!("  σ {:.0} mm / {sd:.0}° alone:", sp * 1e3);
            c.print();
        }
        if opts.truth_mc > 0 {
            McTally::print_all(&pooled_mc, opts.truth_mc);
        }
    }
    Ok(())
}

/// A setup's release counts, summed over setups for the pooled line.
#[derive(Debug, Clone, Copy, Default)]
struct Releases {
    released: usize,
    released_ok: usize,
    no_plan: usize,
    admitted: usize,
    admitted_released: usize,
    /// Per σ level: (cases admitting a plan, released for them, released, released that
    /// failed in the true scene).
    per_sigma: [(usize, usize, usize, usize); 4],
}

impl Releases {
    fn add(&mut self, o: &Releases) {
        self.released += o.released;
        self.released_ok += o.released_ok;
        self.no_plan += o.no_plan;
        self.admitted += o.admitted;
        self.admitted_released += o.admitted_released;
        for (a, b) in self.per_sigma.iter_mut().zip(&o.per_sigma) {
            a.0 += b.0;
            a.1 += b.1;
            a.2 += b.2;
            a.3 += b.3;
        }
    }

    /// The lines `plan-truth` prints per setup and pooled.
    fn print(&self) {
        let pct = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
        println!(
            "  released plans: {}, truly singulated {} = {}; no plan at all: {}",
            self.released,
            self.released_ok,
            if self.released > 0 {
                format!("{:.1} %", pct(self.released_ok, self.released))
            } else {
                "–".into()
            },
            self.no_plan
        );
        println!(
            "  cases whose true scene admits a singulating plan (oracle planner at the true pose, checked in the true scene): {}; released for {} of them = {:.1} %",
            self.admitted,
            self.admitted_released,
            pct(self.admitted_released, self.admitted)
        );
        for ((adm, adm_rel, rel, rel_bad), (sp, sd)) in self.per_sigma.iter().zip(SIGMAS) {
            println!(
                "  σ {:.0} mm / {sd:.0}°: released for {adm_rel} of {adm} cases admitting a plan ({:.1} %); {rel} released, {rel_bad} failed in the true scene",
                sp * 1e3,
                pct(*adm_rel, *adm)
            );
        }
    }
}

/// What `plan-truth` does besides the calibration.
#[derive(Debug, Clone, Copy, Default)]
pub struct TruthOptions {
    /// Trial poses per case judged both by the planner and in the true world with the part
    /// moved there (0: none): do the planner's rules of success agree with the world's?
    pub truth_mc: usize,
    /// The estimate's error only across the floor (x, y and the turn about the vertical),
    /// none in height or tilt — the planner still samples every axis. Isolates the error
    /// components whose effect the true pose (lying on something) and the trials do not share.
    pub lateral_error: bool,
    /// Seed of the cases: the bins and the estimates' errors (0: the original set).
    pub case_seed: u64,
}

/// Per σ level, for `--truth-mc`: the case's best plan judged on `n` trial poses by the planner
/// (the exact pose in its pile) and by the true world (the part moved to that pose).
#[derive(Default, Clone)]
struct McTally {
    cases: usize,
    predicted: f64,
    truly: usize,
    planner_ok: usize,
    world_ok: usize,
    planner_ok_world_fails: usize,
    planner_fails_world_ok: usize,
    trials: usize,
    /// Cases where the planner's verdict at the true pose is the true scene's outcome.
    agree_at_truth: usize,
}

impl McTally {
    fn add(&mut self, o: &McTally) {
        self.cases += o.cases;
        self.predicted += o.predicted;
        self.truly += o.truly;
        self.planner_ok += o.planner_ok;
        self.world_ok += o.world_ok;
        self.planner_ok_world_fails += o.planner_ok_world_fails;
        self.planner_fails_world_ok += o.planner_fails_world_ok;
        self.trials += o.trials;
        self.agree_at_truth += o.agree_at_truth;
    }

    fn print_all(t: &[McTally; 4], n: usize) {
        println!(
            "  the best plans on {n} trial poses each, judged by the planner and by the true world with the part moved there:"
        );
        println!(
            "  σ          cases   predicted   at the true pose   trials: planner ok   world ok   planner ok, world not   world ok, planner not   planner right at the true pose"
        );
        for (m, (sp, sd)) in t.iter().zip(SIGMAS) {
            if m.cases == 0 {
                continue;
            }
            let pc = |a: usize, b: usize| 100.0 * a as f64 / b.max(1) as f64;
            println!(
                "  {:2.0} mm/{sd:.0}°  {:5}   {:7.1} %   {:12.1} %   {:14.1} %   {:6.1} %   {:19.1} %   {:19.1} %   {} of {}",
                sp * 1e3,
                m.cases,
                100.0 * m.predicted / m.cases as f64,
                pc(m.truly, m.cases),
                pc(m.planner_ok, m.trials),
                pc(m.world_ok, m.trials),
                pc(m.planner_ok_world_fails, m.trials),
                pc(m.planner_fails_world_ok, m.trials),
                m.agree_at_truth,
                m.cases
            );
        }
    }
}

/// The σ levels the cases cycle over: (position m, rotation °).
const SIGMAS: [(f64, f64); 4] = [(0.001, 1.0), (0.003, 2.0), (0.006, 3.0), (0.010, 4.0)];

/// Upper edges of the buckets of predicted success (the first starts at 0).
const EDGES: [f64; 6] = [0.0, 0.5, 0.8, 0.95, 0.99, 1.0 + 1e-9];

/// Predicted success against the truth, by bucket: cases, true successes and the sum of the
/// predictions of each bucket of `EDGES`.
#[derive(Default, Clone)]
struct Calibration {
    buckets: [(usize, usize, f64); 5],
}

impl Calibration {
    fn record(&mut self, pred: f64, ok: bool) {
        if let Some(k) = (0..self.buckets.len()).find(|&k| pred >= EDGES[k] && pred < EDGES[k + 1])
        {
            let b = &mut self.buckets[k];
            b.0 += 1;
            b.1 += usize::from(ok);
            b.2 += pred;
        }
    }

    fn add(&mut self, other: &Calibration) {
        for (a, b) in self.buckets.iter_mut().zip(&other.buckets) {
            a.0 += b.0;
            a.1 += b.1;
            a.2 += b.2;
        }
    }

    /// The table, with each bucket's gap (truly singulated − mean predicted) and the binomial
    /// standard error of its true rate, so a gap can be read against the noise of its count.
    fn print(&self) {
        println!(
            "  predicted success   cases   mean predicted   truly singulated   gap     ± 1 s.e."
        );
        for (k, (n, ok, sum)) in self.buckets.iter().enumerate() {
            if *n == 0 {
                println!(
                    "  [{:.2}, {:.2})        {n:5}                –                  –",
                    EDGES[k],
                    EDGES[k + 1].min(1.0)
                );
                continue;
            }
            let (mean, rate) = (sum / *n as f64, *ok as f64 / *n as f64);
            let se = (rate * (1.0 - rate) / *n as f64)
                .sqrt()
                .max(0.5 / *n as f64);
            println!(
                "  [{:.2}, {:.2})        {n:5}   {:>12.1} %   {ok:5} = {:>5.1} %   {:+5.1}   {:4.1}",
                EDGES[k],
                EDGES[k + 1].min(1.0),
                100.0 * mean,
                100.0 * rate,
                100.0 * (rate - mean),
                100.0 * se
            );
        }
    }
}

/// `cases` cases seen by the camera `cam_cfg`.
fn one_setup(
    cfg: &runtime::CellConfig,
    cam_cfg: &hw::sim_camera::SimCameraConfig,
    cases: usize,
    parts_dir: &std::path::Path,
    names: &[String],
    opts: &TruthOptions,
) -> Result<(Calibration, [Calibration; 4], [McTally; 4], Releases)> {
    let gripper = cfg.gripper.gripper();
    let prm = planner::stage::params_for(cfg);
    let parts: Vec<Arc<PartModel>> = names
        .iter()
        .map(|n| PartModel::load(parts_dir, n).map(Arc::new))
        .collect::<Result<_, _>>()?;
    let models: Vec<domain::model::Model> = parts
        .iter()
        .map(|p| domain::model::Model::new(p, 0.002))
        .collect::<Result<_, _>>()?;
    let grasps: Vec<Vec<planner::Grasp>> = models
        .iter()
        .map(|m| planner::synthesize(m, &gripper, &planner::SynthesisParams::default()))
        .collect();
    let sigmas = SIGMAS;
    let mut calibration = Calibration::default();
    let mut by_sigma: [Calibration; 4] = Default::default();
    let mut mc: [McTally; 4] = Default::default();
    let (mut released, mut released_ok, mut no_plan) = (0usize, 0usize, 0usize);
    let (mut admitted, mut admitted_released) = (0usize, 0usize);
    let mut plan_s: Vec<f64> = Vec::new();
    // Per σ level: (cases admitting a plan, released for them, released, released that failed).
    let mut per_sigma = [(0usize, 0usize, 0usize, 0usize); 4];
    // Per part type at the smallest σ: (cases, admitting a plan, released for those).
    let mut by_type = vec![(0usize, 0usize, 0usize); parts.len()];
    // Released plans that failed in the true scene, by (failed phase, extraction).
    let mut failed: std::collections::BTreeMap<String, usize> = Default::default();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(77 ^ opts.case_seed);
    let small = (cam_cfg.width / 2, cam_cfg.height / 2);
    let mut cam_small = cam_cfg.clone();
    cam_small.width = small.0;
    cam_small.height = small.1;
    cam_small.focal_length_px /= 2.0;
    // The oracle sees the scene as it is: no noise, no dropout (whether the true scene admits a
    // plan must not depend on the sensor).
    let cam_clean = hw::sim_camera::SimCameraConfig {
        noise_model: hw::sim_camera::NoiseModel::StructuredLight,
        depth_noise_mm: 0.0,
        dropout_base: 0.0,
        dropout_edge: 0.0,
        ..cam_small.clone()
    };
    for c in 0..cases {
        // σ changes every case, the type every σ cycle, the layout every type cycle: every σ
        // level sees every type in both layouts (with c % 6 and c % 2 they paired up with the
        // levels: σ 1 mm saw three of the six types, all separated).
        let t = (c / sigmas.len()) % parts.len();
        let layout = if (c / (sigmas.len() * parts.len())).is_multiple_of(2) {
            Layout::Separated
        } else {
            Layout::Piled
        };
        let scene = SimScene::generate(
            &cfg.bin,
            vec![parts[t].clone()],
            &[4],
            layout,
            5000 + opts.case_seed.wrapping_mul(1_000_003) + c as u64,
        )?;
        let Some((ti, top)) = scene.parts.iter().enumerate().max_by(|a, b| {
            a.1.base_from_part
                .translation
                .z
                .total_cmp(&b.1.base_from_part.translation.z)
        }) else {
            continue;
        };
        let (sp, sd) = sigmas[c % sigmas.len()];
        let sr = f64::to_radians(sd);
        let n = |s: f64, rng: &mut rand_xoshiro::Xoshiro256PlusPlus| {
            Normal::new(0.0, s).map_or(0.0, |d| d.sample(rng))
        };
        let dt = Vector3::new(n(sp, &mut rng), n(sp, &mut rng), n(sp, &mut rng));
        let dr = Vector3::new(n(sr, &mut rng), n(sr, &mut rng), n(sr, &mut rng));
        let (dt, dr) = if opts.lateral_error {
            (Vector3::new(dt.x, dt.y, 0.0), Vector3::new(0.0, 0.0, dr.z))
        } else {
            (dt, dr)
        };
        let truth = top.base_from_part;
        let estimate = Isometry3::from_parts(
            Translation3::from(truth.translation.vector + dt),
            UnitQuaternion::from_scaled_axis(dr) * truth.rotation,
        );
        // The planner sees the cloud (half resolution is plenty for 2 mm voxels).
        let mut camera = SimCamera::new(cam_small.clone(), scene.clone());
        let mut buf = vec![PointXyz::NAN; (small.0 * small.1) as usize];
        let info = camera.capture(&mut buf)?;
        // The pile as the planner stage sees it: without the frame's mixed pixels.
        let voxels = planner::FrameVoxels::without_mixed_pixels(
            &buf,
            planner::FrameGeometry::of_info(&info).as_ref(),
            cfg.planner.mixed_pixel_deg_for(Some(cam_cfg.noise_model)),
            0.002,
        )
        .with_sight(&prm, || planner::FrameSight::of_info(&info, &buf));
        // For the verbose lines: how much of the true and the estimated pose the frame rules out.
        let shares = || {
            planner::FrameSight::of_info(&info, &buf).map(|s| {
                let all: Vec<usize> = (0..models[t].points.len()).step_by(3).collect();
                let f = |p: &Isometry3<f64>| {
                    s.seen_through_share(&models[t], p, &all)
                        .map_or("–".to_string(), |x| format!("{:.1} %", 100.0 * x))
                };
                format!(
                    "seen through: truth {}, estimate {}",
                    f(&truth),
                    f(&estimate)
                )
            })
        };
        let est = planner::Estimate {
            base_from_part: estimate,
            sigma_position_m: sp,
            sigma_rotation_rad: sr,
        };
        let ps = planner::PlanScene::around(&voxels, &models[t], &est).with_bin(&cfg.bin);
        // Does the true scene admit a singulating plan? The planner at the true pose with a
        // tiny σ (an oracle's estimate), its best plan executed in the true scene.
        let oracle_est = planner::Estimate {
            base_from_part: truth,
            sigma_position_m: 0.0005,
            sigma_rotation_rad: 0.5f64.to_radians(),
        };
        let mut clean = vec![PointXyz::NAN; (small.0 * small.1) as usize];
        SimCamera::new(cam_clean.clone(), scene.clone()).capture(&mut clean)?;
        let oracle_ps =
            planner::PlanScene::new(&clean, &models[t], &truth, planner::PART_REMOVAL_M, 0.002)
                .with_bin(&cfg.bin);
        let oracle = planner::plan_pick(
            &models[t],
            &grasps[t],
            &gripper,
            &oracle_ps,
            &oracle_est,
            &prm,
            None,
        );
        let admits = oracle.best.as_ref().is_some_and(|(p, _)| {
            planner::truth::execute_in_truth(&scene, ti, p, &gripper, prm.clearance_m).success
        });
        let t0 = std::time::Instant::now();
        let out = planner::plan_pick(&models[t], &grasps[t], &gripper, &ps, &est, &prm, None);
        if c.is_multiple_of(sigmas.len()) {
            let e = &mut by_type[t];
            e.0 += 1;
            e.1 += usize::from(admits);
            e.2 += usize::from(admits && out.released);
        }
        plan_s.push(t0.elapsed().as_secs_f64());
        let level = c % sigmas.len();
        if admits {
            admitted += 1;
            admitted_released += usize::from(out.released);
            per_sigma[level].0 += 1;
            per_sigma[level].1 += usize::from(out.released);
            if !out.released && std::env::var_os("CELLBENCH_VERBOSE").is_some() {
                eprintln!(
                    "case {c} ({}, σ {:.0} mm): the true scene admits a plan, none released: {}",
                    names[t],
                    sp * 1e3,
                    out.explanation
                );
            }
        }
        let Some((plan, e)) = &out.best else {
            no_plan += 1;
            continue;
        };
        let outcome = planner::truth::execute_in_truth(&scene, ti, plan, &gripper, prm.clearance_m);
        let ok = outcome.success;
        // The prediction the planner reports: a released plan's confirmation, else the best
        // plan's fresh full trials (`plan_pick`); a plan cut short by a deadline would have
        // only a few behind it (none here: the bench gives none) and is judged again.
        let full = planner::PlannerParams {
            sequential: false,
            ..prm
        };
        let pred = if e.trials >= prm.trials {
            1.0 - e.p_fail
        } else {
            1.0 - planner::evaluate(plan, &ps, &models[t], &gripper, &est, &full, 0).p_fail
        };
        calibration.record(pred, ok);
        if opts.truth_mc > 0 {
            let m = &mut mc[level];
            m.cases += 1;
            m.predicted += pred;
            m.truly += usize::from(ok);
            // One trial each, on trial poses drawn as the planner draws them (floor lift, and the
            // sight check where configured).
            let one = planner::PlannerParams {
                trials: 1,
                sequential: false,
                ..prm
            };
            let at = |pose: Isometry3<f64>| planner::Estimate {
                base_from_part: pose,
                sigma_position_m: 0.0,
                sigma_rotation_rad: 0.0,
            };
            let planner_ok = |pose: Isometry3<f64>| {
                planner::evaluate(plan, &ps, &models[t], &gripper, &at(pose), &one, 0).p_fail < 0.5
            };
            m.agree_at_truth += usize::from(planner_ok(truth) == ok);
            let subset = if prm.checks_sight() {
                planner::evaluate::sight_subset(&models[t])
            } else {
                Vec::new()
            };
            let mut mrng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(0x4d43 ^ c as u64);
            let mut moved = scene.clone();
            for _ in 0..opts.truth_mc {
                let pose = planner::evaluate::draw_trial(
                    &ps,
                    &models[t],
                    &est,
                    &subset,
                    prm.max_seen_through,
                    &mut mrng,
                );
                let p_ok = planner_ok(pose);
                moved.parts[ti].base_from_part = pose;
                let w_ok =
                    planner::truth::execute_in_truth(&moved, ti, plan, &gripper, prm.clearance_m)
                        .success;
                m.trials += 1;
                m.planner_ok += usize::from(p_ok);
                m.world_ok += usize::from(w_ok);
                m.planner_ok_world_fails += usize::from(p_ok && !w_ok);
                m.planner_fails_world_ok += usize::from(!p_ok && w_ok);
            }
        }
        by_sigma[c % sigmas.len()].record(pred, ok);
        if std::env::var_os("CELLBENCH_VERBOSE").is_some() {
            eprintln!(
                "case {c} ({}, σ {:.0} mm): predicted {pred:.3} over {} trials (failures approach / grasp / extraction {:?}), true scene {} (phase {:?}, met {})",
                names[t],
                sp * 1e3,
                e.trials,
                e.failures,
                if ok { "singulated" } else { "failed" },
                outcome.failed_phase,
                match outcome.met {
                    Some(domain::world::Met::Part(i)) if i == ti => "the part".to_string(),
                    Some(domain::world::Met::Part(_)) => "a neighbour".to_string(),
                    Some(m) => format!("{m:?}"),
                    None => "-".to_string(),
                }
            );
        }
        if out.released {
            released += 1;
            released_ok += usize::from(ok);
            per_sigma[level].2 += 1;
            if !ok {
                per_sigma[level].3 += 1;
                let phase = match outcome.failed_phase {
                    Some(shared_types::phase::APPROACH) => "approach",
                    Some(shared_types::phase::GRASP) => "grasp",
                    Some(_) => "extraction",
                    None => "unknown",
                };
                *failed
                    .entry(format!("{phase} / {:?}", plan.extraction))
                    .or_default() += 1;
                if std::env::var_os("CELLBENCH_VERBOSE").is_some() {
                    // The same plan in the frame's pile without the part where it truly is (no
                    // band): does it fail there too, or did the pile lack what it met?
                    let known = planner::PlanScene::new(
                        &buf,
                        &models[t],
                        &truth,
                        planner::PART_REMOVAL_M,
                        0.002,
                    )
                    .with_bin(&cfg.bin);
                    let exact = planner::Estimate {
                        base_from_part: truth,
                        sigma_position_m: 0.0,
                        sigma_rotation_rad: 0.0,
                    };
                    let e_known =
                        planner::evaluate(plan, &known, &models[t], &gripper, &exact, &full, 0);
                    eprintln!(
                        "case {c}: in the frame's pile without the part at its true pose the plan fails {:.0} % (failures {:?})",
                        100.0 * e_known.p_fail,
                        e_known.failures
                    );
                    eprintln!(
                        "case {c} ({}, σ {:.0} mm): released at {:.3}, failed in {phase}, extraction {:?}, min clearance {:.2} mm to {}; {}",
                        names[t],
                        sp * 1e3,
                        1.0 - e.p_fail,
                        plan.extraction,
                        outcome.min_clearance_m * 1e3,
                        match outcome.met {
                            Some(domain::world::Met::Bin) => "the bin".to_string(),
                            Some(domain::world::Met::Part(i)) if i == ti =>
                                "the target".to_string(),
                            Some(domain::world::Met::Part(i)) => format!("part {i}"),
                            None => "–".to_string(),
                        },
                        shares().as_deref().unwrap_or("no sight"),
                    );
                }
            }
        }
    }
    println!(
        "planner calibration over {cases} cases (σ cycled over 1 mm/1°, 3 mm/2°, 6 mm/3°, 10 mm/4°; the estimate disturbed by that σ):"
    );
    calibration.print();
    let releases = Releases {
        released,
        released_ok,
        no_plan,
        admitted,
        admitted_released,
        per_sigma,
    };
    releases.print();
    println!(
        "  σ 1 mm by part type (cases / admitting a plan / released for those): {}",
        names
            .iter()
            .zip(&by_type)
            .map(|(n, (c, a, r))| format!("{n} {c}/{a}/{r}"))
            .collect::<Vec<_>>()
            .join(", ")
    );
    if !failed.is_empty() {
        println!("  released plans that failed, by phase / extraction: {failed:?}");
    }
    plan_s.sort_by(f64::total_cmp);
    if !plan_s.is_empty() {
        let q = |p: f64| plan_s[((plan_s.len() - 1) as f64 * p).round() as usize] * 1e3;
        println!(
            "  planning time per case (plan_pick, {} threads, no deadline): median {:.0} ms, p95 {:.0} ms",
            prm.threads,
            q(0.5),
            q(0.95)
        );
    }
    if opts.truth_mc > 0 {
        McTally::print_all(&mc, opts.truth_mc);
    }
    Ok((calibration, by_sigma, mc, releases))
}
