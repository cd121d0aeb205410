//! `cellbench plan`: how fast the Monte-Carlo plan evaluation is (§5.1.2; the paper: 0.5 s per
//! trial).

use anyhow::{Result, bail};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::SimCamera;
use shared_types::PointXyz;
use std::sync::Arc;
use std::time::Instant;

/// Times grasp synthesis, scene preparation and plan evaluation on generated piled bins.
pub fn plan_bench(bins: usize, trials: usize) -> Result<()> {
    let cfg = crate::base_config()?;
    let runtime::config::CameraSection::Sim(cam_cfg) = cfg.camera.clone() else {
        bail!("needs the simulated camera")
    };
    let gripper = planner::Gripper::default();
    // The trials' check against the frame, as configured (`--set planner.max-seen-through=…`).
    let cell_prm = planner::stage::params_for(&cfg);
    let names = cfg.all_part_names()?;
    println!(
        "planner timing, {} x {} frames, {trials} trials per plan",
        cam_cfg.width, cam_cfg.height
    );
    let (mut one, mut two, mut setup) = (Vec::new(), Vec::new(), Vec::new());
    // The two parts of the preparation: once per frame, and once per detection planned.
    let (mut per_frame, mut per_detection) = (Vec::new(), Vec::new());
    let mut seq = Vec::new();
    let mut released = 0usize;
    for (pi, name) in names.iter().enumerate() {
        let part = Arc::new(PartModel::load(&cfg.parts_dir(), name)?);
        let model = domain::model::Model::new(&part, 0.002)?;
        let t = Instant::now();
        let grasps = planner::synthesize(&model, &gripper, &planner::SynthesisParams::default());
        println!(
            "{name:18} grasp synthesis {:7.1} ms, {} grasps, best quality {:.2}",
            t.elapsed().as_secs_f64() * 1e3,
            grasps.len(),
            grasps.first().map_or(0.0, |g| g.quality)
        );
        for b in 0..bins {
            let scene = SimScene::generate(
                &cfg.bin,
                vec![part.clone()],
                &[5],
                Layout::Piled,
                9000 + 100 * pi as u64 + b as u64,
            )?;
            let mut cam = SimCamera::new(cam_cfg.clone(), scene.clone());
            let mut buf = vec![PointXyz::NAN; (cam_cfg.width * cam_cfg.height) as usize];
            let info = cam.capture(&mut buf)?;
            // The topmost instance, at its true pose.
            let Some(top) = scene.parts.iter().max_by(|a, b| {
                a.base_from_part
                    .translation
                    .z
                    .total_cmp(&b.base_from_part.translation.z)
            }) else {
                continue;
            };
            let pose = top.base_from_part;
            let t = Instant::now();
            // As the planner stage does: 2 mm voxels without the frame's mixed pixels.
            let voxels = planner::FrameVoxels::without_mixed_pixels(
                &buf,
                planner::FrameGeometry::of_info(&info).as_ref(),
                cfg.planner_mixed_pixel_deg(),
                0.002,
            )
            .with_sight(&cell_prm, || planner::FrameSight::of_info(&info, &buf));
            let t_frame = t.elapsed().as_secs_f64();
            let ps =
                planner::PlanScene::from_voxels(&voxels, &model, &pose, planner::PART_REMOVAL_M)
                    .with_bin(&cfg.bin);
            setup.push(t.elapsed().as_secs_f64());
            per_frame.push(t_frame);
            per_detection.push(t.elapsed().as_secs_f64() - t_frame);
            let est = planner::Estimate {
                base_from_part: pose,
                sigma_position_m: 0.001,
                sigma_rotation_rad: 0.5f64.to_radians(),
            };
            for (threads, sequential, acc) in [
                (1usize, false, &mut one),
                (2, false, &mut two),
                (1, true, &mut seq),
            ] {
                // Every trial of every plan: the cost of a full evaluation (the sequential stop
                // ends failing plans after a batch or two; measured apart).
                let prm = planner::PlannerParams {
                    trials,
                    threads,
                    sequential,
                    max_seen_through: cell_prm.max_seen_through,
                    ..Default::default()
                };
                let cands = planner::candidate_plans(&grasps, &gripper, &pose, &prm);
                for (k, c) in cands.iter().enumerate().take(4) {
                    let t = Instant::now();
                    let e = planner::evaluate(c, &ps, &model, &gripper, &est, &prm, k as u64);
                    acc.push(t.elapsed().as_secs_f64());
                    if threads == 1 && !sequential && 1.0 - e.p_fail >= prm.success_threshold {
                        released += 1;
                    }
                }
            }
        }
    }
    let q = |v: &mut Vec<f64>, p: f64| {
        v.sort_by(f64::total_cmp);
        if v.is_empty() {
            f64::NAN
        } else {
            v[((v.len() - 1) as f64 * p).round() as usize] * 1e3
        }
    };
    let n = one.len();
    println!(
        "scene preparation (cloud minus part, 2 mm voxels, point index): median {:.1} ms \
         (per frame: voxels {:.1} ms; per detection: the part removed, point index {:.1} ms)",
        q(&mut setup, 0.5),
        q(&mut per_frame, 0.5),
        q(&mut per_detection, 0.5)
    );
    println!(
        "evaluate one plan × {trials} trials, 1 thread: median {:.2} ms, p95 {:.2} ms ({n} plans; {released} would be released)",
        q(&mut one, 0.5),
        q(&mut one, 0.95)
    );
    println!(
        "evaluate one plan with the sequential stop (as the planner runs), 1 thread: median {:.2} ms, p95 {:.2} ms",
        q(&mut seq, 0.5),
        q(&mut seq, 0.95)
    );
    let m2 = q(&mut two, 0.5);
    println!(
        "evaluate one plan × {trials} trials, 2 threads: median {:.2} ms, p95 {:.2} ms → {:.0} trials/s, {:.1} plans × {trials} trials in 100 ms",
        m2,
        q(&mut two, 0.95),
        trials as f64 / (m2 * 1e-3),
        100.0 / m2
    );
    Ok(())
}
