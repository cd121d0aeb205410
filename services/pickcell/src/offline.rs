//! The offline commands on recorded or exported clouds: `pickcell scene export`, `match`,
//! `gate`, `plan`.

use super::*;

pub(crate) fn export(a: ExportArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let CameraSection::Sim(cam_cfg) = &cfg.camera else {
        bail!(
            "scene export needs the simulated camera: set [camera] kind = \"sim\" in {}",
            cfg.path.display()
        );
    };
    let (names, counts): (Vec<String>, Vec<u32>) = match &a.parts {
        Some(p) => (p.clone(), vec![a.count.unwrap_or(2); p.len()]),
        None => cfg
            .scene
            .parts
            .iter()
            .map(|p| (p.name.clone(), a.count.unwrap_or(p.count)))
            .unzip(),
    };
    if names.is_empty() {
        bail!("no parts: pass --parts A,B or list [scene] parts in the config");
    }
    if counts.iter().any(|&c| c == 0 || c > 200) {
        bail!("--count must be 1 to 200");
    }
    let layout = match a.layout.as_deref() {
        None => cfg.scene.layout,
        Some("piled") => Layout::Piled,
        Some("separated") => Layout::Separated,
        Some(other) => bail!("--layout {other}: use \"piled\" or \"separated\""),
    };
    let models: Vec<Arc<PartModel>> = names
        .iter()
        .map(|n| PartModel::load(&cfg.parts_dir(), n).map(Arc::new))
        .collect::<Result<_, _>>()?;
    let scene = SimScene::generate(&cfg.bin, models.clone(), &counts, layout, a.seed)?;
    let mut camera = SimCamera::new(cam_cfg.clone(), scene.clone());
    let (w, h) = camera.next_frame_dims()?;
    let mut cloud = vec![PointXyz::NAN; w as usize * h as usize];
    let info = camera.capture(&mut cloud)?;
    std::fs::create_dir_all(a.out.join("parts"))
        .with_context(|| format!("creating {}", a.out.display()))?;
    let parts: Vec<(String, nalgebra::Isometry3<f64>)> = scene
        .parts
        .iter()
        .map(|p| (scene.models[p.model].name.clone(), p.base_from_part))
        .collect();
    let layout_name = if layout == Layout::Piled {
        "piled"
    } else {
        "separated"
    };
    hw::recording::write(
        &a.out,
        &cloud,
        w,
        h,
        &CameraInfo::from_frame(&info),
        &parts,
        &[
            format!("seed = {}", a.seed),
            format!("layout = \"{layout_name}\""),
        ],
    )
    .with_context(|| format!("writing the recording to {}", a.out.display()))?;
    for m in &models {
        let settings = cfg.parts_dir().join(format!("{}.toml", m.name));
        copy_into(&settings, &a.out.join("parts"))?;
        copy_into(&m.mesh_path, &a.out.join("parts"))?;
    }
    println!(
        "exported {} parts, {} × {} frame ({} valid points) to {}",
        scene.parts.len(),
        w,
        h,
        info.valid_points,
        a.out.display()
    );
    Ok(())
}

pub(crate) fn copy_into(file: &Path, dir: &Path) -> Result<()> {
    let name = file.file_name().context("file without a name")?;
    std::fs::copy(file, dir.join(name)).with_context(|| format!("copying {}", file.display()))?;
    Ok(())
}

/// A recorded cloud, matched: what `pickcell match` and `pickcell gate` share.
pub(crate) struct Offline {
    cloud: hw::ply::Cloud,
    pose: nalgebra::Isometry3<f64>,
    intrinsics: shared_types::Intrinsics,
    pixel_m: f64,
    matcher: matcher::Matcher,
    out: matcher::MatchOutput,
    /// Error of each detection against the nearest true instance (scene exports only).
    errors: Vec<Option<(f64, f64)>>,
}

impl Offline {
    fn view(&self) -> domain::cloud::CloudView<'_> {
        domain::cloud::CloudView {
            points: &self.cloud.points,
            width: self.cloud.width as usize,
            height: self.cloud.height as usize,
            camera: domain::cloud::camera_centre(&self.pose),
            pixel_m: self.pixel_m,
        }
    }
}

pub(crate) fn offline_match(a: &MatchArgs, cfg: &CellConfig) -> Result<Offline> {
    let (cloud_path, camera_path) = match (&a.scene, &a.cloud, &a.camera) {
        (Some(d), _, _) => (d.join("cloud.ply"), d.join("truth.toml")),
        (None, Some(c), Some(k)) => (c.clone(), k.clone()),
        _ => bail!("give --scene DIR, or --cloud FILE.ply with --camera FILE.toml"),
    };
    let part = PartModel::load(&cfg.parts_dir(), &a.part)?;
    let cam = CameraInfo::read(&camera_path)?;
    let pose = cam.pose().map_err(anyhow::Error::msg)?;
    let cloud = hw::ply::read_cloud(&cloud_path, 64 << 20)?;
    let m = matcher::Matcher::new(&part, matcher::stage::params_for(cfg))?;
    let intrinsics = if cloud.organised {
        cam.intrinsics()
    } else {
        shared_types::Intrinsics::default()
    };
    let pixel_m = if cloud.organised && cam.fx > 0.0 {
        1.0 / cam.fx
    } else {
        0.0
    };
    let mut off = Offline {
        cloud,
        pose,
        intrinsics,
        pixel_m,
        matcher: m,
        out: matcher::MatchOutput::default(),
        errors: Vec::new(),
    };
    off.out = off.matcher.find(off.view(), &off.pose, off.intrinsics);
    // Ground truth of a scene export: the true poses of this part type.
    let truth: Vec<nalgebra::Isometry3<f64>> = match &a.scene {
        Some(d) => read_truth(&d.join("truth.toml"), &a.part)?,
        None => Vec::new(),
    };
    off.errors = off
        .out
        .found
        .iter()
        .map(|f| {
            matcher::nearest_pose_error(&f.base_from_part, &truth, &off.matcher.model.symmetry)
        })
        .collect();
    Ok(off)
}

pub(crate) fn gate_cmd(a: MatchArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let gate = gate::Gate::for_part(&cfg, &a.part)?;
    let off = offline_match(&a, &cfg)?;
    let t = std::time::Instant::now();
    let judged: Vec<gate::Judgement> = off
        .out
        .found
        .iter()
        .map(|f| {
            gate.judge(
                off.view(),
                &off.pose,
                off.intrinsics,
                &f.base_from_part,
                f.sigma_position_m,
                f.sigma_rotation_rad,
            )
        })
        .collect();
    let gate_s = t.elapsed().as_secs_f64();
    let c = &gate.calibration;
    let grid = c.grid();
    let verdict = |j: &gate::Judgement| if j.accept { "accept" } else { "low-confidence" };
    if a.json {
        let arr: Vec<serde_json::Value> = off
            .out
            .found
            .iter()
            .zip(&judged)
            .zip(&off.errors)
            .map(|((f, j), e)| {
                let mut o = serde_json::json!({
                    "part": a.part,
                    "base-from-part": row_major_from_iso(&f.base_from_part),
                    "verdict": verdict(j),
                    "reason": if j.accept { String::new() } else { j.explanation.clone() },
                    "probability": j.probability,
                    "accept-probability": gate.params.accept_probability,
                    "features": gate::FEATURES
                        .iter()
                        .zip(j.evidence.features())
                        .zip(&j.contributions)
                        .map(|((n, v), c)| (n.to_string(), serde_json::json!({"value": v, "log-odds": c})))
                        .collect::<serde_json::Map<String, serde_json::Value>>(),
                    "dissimilarity": j.observation.dissimilarity,
                    "filtered-fraction": j.observation.filtered_fraction,
                    "surface-noise-m": j.observation.noise_m,
                    "noise-scale": j.observation.noise_scale,
                    "signature": j.observation.signature,
                    "signature-d-t-m": (0..grid.steps).map(|k| grid.threshold(k)).collect::<Vec<_>>(),
                    "rho-m": f.rho_m,
                    "sigma-position-m": j.sigma_position_m,
                    "sigma-rotation-rad": j.sigma_rotation_rad,
                    "match-time-s": off.out.timings.total_s,
                    "gate-time-s": gate_s / judged.len().max(1) as f64,
                });
                if let Some((p, r)) = e {
                    o["error-position-m"] = serde_json::json!(p);
                    o["error-rotation-rad"] = serde_json::json!(r);
                }
                o
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&arr)?);
        return Ok(());
    }
    println!(
        "{}: {} detection(s); accepted at probability ≥ {} (classifier of {} right and {} wrong matches; made from {}); D of right matches μ = {:.4}, σ = {:.4}; gate {:.1} ms per detection",
        a.part,
        off.out.found.len(),
        gate.params.accept_probability,
        c.examples_right,
        c.examples_wrong,
        c.made_from.join("; "),
        c.mu,
        c.sigma,
        gate_s * 1e3 / judged.len().max(1) as f64
    );
    if let CameraSection::Sim(cam) = &cfg.camera
        && let Some(d) = c.camera.mismatch(cam)
    {
        println!(
            "warning: the calibration of '{}' was made for another camera: {d}; recalibrate with `pickcell calibrate --part {}`",
            a.part, a.part
        );
    }
    if off.out.found.is_empty() {
        println!("no detection: {}", off.out.explanation);
    }
    for (i, ((f, j), e)) in off
        .out
        .found
        .iter()
        .zip(&judged)
        .zip(&off.errors)
        .enumerate()
    {
        let p = f.base_from_part.translation.vector * 1e3;
        println!(
            "  #{i}: {} — {}  (position ({:.1}, {:.1}, {:.1}) mm, filtered {:.0} %{})",
            verdict(j),
            j.explanation,
            p.x,
            p.y,
            p.z,
            j.observation.filtered_fraction * 100.0,
            e.map_or(String::new(), |(ep, er)| format!(
                ", error vs truth {:.2} mm / {:.2}°",
                ep * 1e3,
                er.to_degrees()
            ))
        );
        let ev: Vec<String> = gate::FEATURES
            .iter()
            .zip(j.evidence.features())
            .zip(&j.contributions)
            .map(|((n, v), c)| format!("{n} {v:.3} ({c:+.2})"))
            .collect();
        println!("       evidence (value, log-odds): {}", ev.join(", "));
        let pick = [0.1e-3, 0.25e-3, 0.5e-3, 1e-3, 2e-3, 3e-3];
        let sig: Vec<String> = pick
            .iter()
            .filter_map(|&d| {
                let k = (0..grid.steps).find(|&k| grid.threshold(k) >= d - 1e-9)?;
                Some(format!(
                    "ξ({:.2} mm) = {:.2} (ideal {:.2})",
                    grid.threshold(k) * 1e3,
                    j.observation.signature[k],
                    c.ideal[k]
                ))
            })
            .collect();
        println!("       {}", sig.join(", "));
    }
    Ok(())
}

pub(crate) fn plan_cmd(a: PlanArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let m = &a.target;
    let cfg = load_config(&m.config)?;
    for (name, v) in [("--sigma-mm", a.sigma_mm), ("--sigma-deg", a.sigma_deg)] {
        if let Some(x) = v
            && !(x.is_finite() && (0.0..=1000.0).contains(&x))
        {
            bail!("{name} {x}: give a value from 0 to 1000");
        }
    }
    let gate = gate::Gate::for_part(&cfg, &m.part)?;
    let off = offline_match(m, &cfg)?;
    let Some(best) = off.out.found.first() else {
        bail!("no detection of '{}': {}", m.part, off.out.explanation);
    };
    let j = gate.judge(
        off.view(),
        &off.pose,
        off.intrinsics,
        &best.base_from_part,
        best.sigma_position_m,
        best.sigma_rotation_rad,
    );
    let est = planner::Estimate {
        base_from_part: best.base_from_part,
        sigma_position_m: a.sigma_mm.map_or(j.sigma_position_m, |v| v * 1e-3),
        sigma_rotation_rad: a.sigma_deg.map_or(j.sigma_rotation_rad, f64::to_radians),
    };
    let gripper = cfg.gripper.gripper();
    let prm = planner::stage::params_for(&cfg);
    let part = PartModel::load(&cfg.parts_dir(), &m.part)?;
    let model = domain::model::Model::new(&part, 0.002)?;
    let (grasps, _) = planner::cache::grasps_for(
        &part,
        &model,
        0.002,
        &gripper,
        &planner::SynthesisParams {
            friction: cfg.gripper.friction,
            ..Default::default()
        },
        &cfg.grasp_cache_dir(),
    );
    // The pile as the planner stage sees it: without the frame's mixed pixels.
    let geometry = off.cloud.organised.then(|| planner::FrameGeometry {
        width: off.cloud.width as usize,
        height: off.cloud.height as usize,
        camera_m: off.pose.translation.vector.into(),
    });
    let voxels = planner::FrameVoxels::without_mixed_pixels(
        &off.cloud.points,
        geometry.as_ref(),
        cfg.planner_mixed_pixel_deg(),
        0.002,
    )
    .with_sight(&prm, || {
        planner::FrameSight::new(
            &off.cloud.points,
            off.cloud.width as usize,
            off.cloud.height as usize,
            &off.pose,
            &off.intrinsics,
        )
    });
    let scene = planner::PlanScene::around(&voxels, &model, &est).with_bin(&cfg.bin);
    let out = planner::plan_pick(&model, &grasps, &gripper, &scene, &est, &prm, None);
    // On a scene export: execute the best plan in the true scene.
    let truth = match (&m.scene, &out.best) {
        (Some(d), Some((plan, _))) => {
            let all = read_truth_all(&d.join("truth.toml"))?;
            let mut names: Vec<String> = all.iter().map(|(n, _)| n.clone()).collect();
            names.sort();
            names.dedup();
            let parts_dir = if d.join("parts").is_dir() {
                d.join("parts")
            } else {
                cfg.parts_dir()
            };
            let models: Vec<Arc<PartModel>> = names
                .iter()
                .map(|n| PartModel::load(&parts_dir, n).map(Arc::new))
                .collect::<Result<_, _>>()?;
            let placed: Vec<hw::scene::PlacedPart> = all
                .iter()
                .filter_map(|(n, p)| {
                    Some(hw::scene::PlacedPart {
                        model: names.iter().position(|x| x == n)?,
                        base_from_part: *p,
                    })
                })
                .collect();
            let world = SimScene::from_parts(&cfg.bin, models, placed)?;
            // The instance the plan is for: the nearest true one of that type.
            let target = world
                .parts
                .iter()
                .enumerate()
                .filter(|(_, p)| names[p.model] == m.part)
                .min_by(|x, y| {
                    let d = |p: &hw::scene::PlacedPart| {
                        (p.base_from_part.translation.vector
                            - best.base_from_part.translation.vector)
                            .norm()
                    };
                    d(x.1).total_cmp(&d(y.1))
                })
                .map(|(i, _)| i);
            target.map(|t| {
                planner::truth::execute_in_truth(&world, t, plan, &gripper, prm.clearance_m)
            })
        }
        _ => None,
    };
    let time_s = t0.elapsed().as_secs_f64();
    if m.json {
        let waypoints: Vec<serde_json::Value> = out
            .best
            .iter()
            .flat_map(|(p, _)| p.waypoints.iter())
            .map(|w| {
                serde_json::json!({
                    "base-from-tool": row_major_from_iso(&w.base_from_tool),
                    "phase": match w.phase {
                        shared_types::phase::APPROACH => "approach",
                        shared_types::phase::GRASP => "grasp",
                        _ => "extraction",
                    },
                    "opening-m": w.opening_m,
                })
            })
            .collect();
        let mut o = serde_json::json!({
            "part": m.part,
            "released": out.released,
            "p-fail": out.best.as_ref().map(|(_, e)| e.p_fail),
            "trials": out.trials_run,
            "plans-evaluated": out.plans_evaluated,
            "time-s": time_s,
            "plan-time-s": out.time_s,
            "sigma-position-m": est.sigma_position_m,
            "sigma-rotation-rad": est.sigma_rotation_rad,
            "verdict": if j.accept { "accept" } else { "low-confidence" },
            "explanation": out.explanation,
            "waypoints": waypoints,
        });
        if let Some(t) = &truth {
            o["truth-success"] = serde_json::json!(t.success);
            o["truth-min-clearance-m"] = serde_json::json!(t.min_clearance_m);
        }
        println!("{}", serde_json::to_string_pretty(&o)?);
        return Ok(());
    }
    println!(
        "{}: gate {} ({}); planned with σ {:.2} mm / {:.2}°: {} plans, {} trials in {:.1} ms",
        m.part,
        if j.accept { "accept" } else { "LOW CONFIDENCE" },
        j.explanation,
        est.sigma_position_m * 1e3,
        est.sigma_rotation_rad.to_degrees(),
        out.plans_evaluated,
        out.trials_run,
        out.time_s * 1e3
    );
    match &out.best {
        Some((p, e)) => println!(
            "  best plan: P_f = {:.3} ({} waypoints, grasp width {:.1} mm, quality {:.2}) → {}",
            e.p_fail,
            p.waypoints.len(),
            p.grasp.width_m * 1e3,
            p.grasp.quality,
            if out.released {
                "released"
            } else {
                "not released"
            }
        ),
        None => println!("  no plan"),
    }
    if !out.explanation.is_empty() {
        println!("  {}", out.explanation);
    }
    if let Some(t) = truth {
        println!(
            "  in the true scene: {} (smallest clearance {:.1} mm{}{})",
            if t.success { "singulated" } else { "FAILED" },
            t.min_clearance_m * 1e3,
            t.failed_phase
                .map_or(String::new(), |p| format!(", failed in phase {p}")),
            match t.met {
                Some(domain::world::Met::Bin) => ", to the bin".to_string(),
                Some(domain::world::Met::Part(i)) => format!(", to true part instance {i}"),
                None => String::new(),
            }
        );
    }
    Ok(())
}

pub(crate) fn match_cmd(a: MatchArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let Offline { out, errors, .. } = offline_match(&a, &cfg)?;
    if a.json {
        let arr: Vec<serde_json::Value> = out
            .found
            .iter()
            .zip(&errors)
            .map(|(f, e)| {
                let mut o = serde_json::json!({
                    "part": a.part,
                    "base-from-part": row_major_from_iso(&f.base_from_part),
                    "rho-m": f.rho_m,
                    "filtered-fraction": f.filtered_fraction,
                    "sigma-position-m": f.sigma_position_m,
                    "sigma-rotation-rad": f.sigma_rotation_rad,
                    "time-s": out.timings.total_s,
                    "candidates": out.candidates,
                });
                if let Some((p, r)) = e {
                    o["error-position-m"] = serde_json::json!(p);
                    o["error-rotation-rad"] = serde_json::json!(r);
                }
                o
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&arr)?);
        return Ok(());
    }
    let t = &out.timings;
    println!(
        "{}: {} detection(s) in {:.1} ms ({} segments, {} edges, {} candidates; normals {:.1}, segments {:.1}, edges {:.1}, index {:.1}, docking {:.1}, refinement {:.1} ms)",
        a.part,
        out.found.len(),
        t.total_s * 1e3,
        out.segments,
        out.edges,
        out.candidates,
        t.normals_s * 1e3,
        t.segments_s * 1e3,
        t.edges_s * 1e3,
        t.index_s * 1e3,
        t.docking_s * 1e3,
        t.refine_s * 1e3
    );
    if out.found.is_empty() {
        println!("no detection: {}", out.explanation);
    }
    for (i, (f, e)) in out.found.iter().zip(&errors).enumerate() {
        let p = f.base_from_part.translation.vector * 1e3;
        let (r, pi, y) = f.base_from_part.rotation.euler_angles();
        print!(
            "  #{i}: position ({:.1}, {:.1}, {:.1}) mm  rpy ({:.1}, {:.1}, {:.1})°  ρ {:.2} mm  filtered {:.0} %  σ {:.2} mm / {:.2}°",
            p.x,
            p.y,
            p.z,
            r.to_degrees(),
            pi.to_degrees(),
            y.to_degrees(),
            f.rho_m * 1e3,
            f.filtered_fraction * 100.0,
            f.sigma_position_m * 1e3,
            f.sigma_rotation_rad.to_degrees()
        );
        match e {
            Some((ep, er)) => println!(
                "  error vs truth {:.2} mm / {:.2}°",
                ep * 1e3,
                er.to_degrees()
            ),
            None => println!(),
        }
    }
    Ok(())
}

pub(crate) fn read_truth(path: &Path, part: &str) -> Result<Vec<nalgebra::Isometry3<f64>>> {
    Ok(read_truth_all(path)?
        .into_iter()
        .filter(|(n, _)| n == part)
        .map(|(_, p)| p)
        .collect())
}

/// Every part instance of a `truth.toml`: (part type, pose).
pub(crate) fn read_truth_all(path: &Path) -> Result<Vec<(String, nalgebra::Isometry3<f64>)>> {
    Ok(hw::recording::read_truth(path)?)
}
