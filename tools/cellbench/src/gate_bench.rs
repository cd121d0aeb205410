//! `cellbench gate`: the confidence gate's confusion table over generated bins and adversarial
//! cases (§4.2, Fig. 13).

use crate::class_bin;
use anyhow::{Result, bail};
use hw::Camera;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::SimCamera;
use shared_types::PointXyz;
use std::sync::Arc;

/// One judged detection.
struct Case {
    correct: bool,
    accept: bool,
    /// Refused because of the filtered-fraction limit (not the dissimilarity).
    occlusion_refusal: bool,
}

#[derive(Default)]
struct Tally {
    /// [correct, incorrect] × [accepted, refused]
    m: [[usize; 2]; 2],
    refused_for_occlusion_correct: usize,
    bins: usize,
}

impl Tally {
    fn add(&mut self, c: &Case) {
        self.m[usize::from(!c.correct)][usize::from(!c.accept)] += 1;
        if c.correct && !c.accept && c.occlusion_refusal {
            self.refused_for_occlusion_correct += 1;
        }
    }
}

fn scaled(p: &PartModel, s: f64) -> PartModel {
    let mut q = p.clone();
    for v in &mut q.mesh.vertices {
        v.coords *= s;
    }
    q
}

/// Runs the benchmark: `bins` bins per category.
pub fn gate_bench(bins: usize) -> Result<()> {
    let cfg = runtime::CellConfig::embedded()?;
    let runtime::config::CameraSection::Sim(cam_cfg) = cfg.camera.clone() else {
        bail!("needs the simulated camera")
    };
    let names = cfg.all_part_names()?;
    let parts: Vec<Arc<PartModel>> = names
        .iter()
        .map(|n| PartModel::load(&cfg.parts_dir(), n).map(Arc::new))
        .collect::<Result<_, _>>()?;
    let mut matchers = Vec::new();
    let mut gates = Vec::new();
    for p in &parts {
        matchers.push(matcher::Matcher::new(p, matcher::stage::params_for(&cfg))?);
        gates.push(gate::Gate::for_part(&cfg, &p.name)?);
    }
    println!(
        "gate on generated bins, {} x {}: every detection the matcher returns is judged; correct = right part within 2 mm / 2° of a true instance",
        cam_cfg.width, cam_cfg.height
    );
    let categories = [
        ("class 1 (one type, apart)", 1u32, 1.0),
        ("class 2 (one type, piled)", 2, 1.0),
        ("class 3 (mixed, piled)", 3, 1.0),
        ("wrong part (target absent)", 4, 1.0),
        ("target scaled to 80 %", 1, 0.8),
        ("target scaled to 120 %", 1, 1.2),
        ("heavy occlusion (12 of one type piled)", 5, 1.0),
    ];
    let mut total = Tally::default();
    let mut gate_ns: Vec<u64> = Vec::new();
    // (correct, |D − μ| / σ, filtered fraction) of every judged detection, for the band sweep.
    let mut sweep: Vec<(bool, f64, f64)> = Vec::new();
    for (label, class, scale) in categories {
        let mut t = Tally::default();
        for b in 0..bins {
            let target = b % parts.len();
            let (mut models, counts, layout) = if class == 5 {
                (vec![parts[target].clone()], vec![12], Layout::Piled)
            } else {
                class_bin(&parts, class, b)
            };
            if scale != 1.0 {
                models = models.iter().map(|m| Arc::new(scaled(m, scale))).collect();
            }
            let seed = 7000 + 1000 * class as u64 + b as u64 + (scale * 100.0) as u64 * 100_000;
            let Ok(scene) = SimScene::generate(&cfg.bin, models, &counts, layout, seed) else {
                continue;
            };
            t.bins += 1;
            let mut cam = SimCamera::new(cam_cfg.clone(), scene.clone());
            let mut buf = vec![PointXyz::NAN; (cam_cfg.width * cam_cfg.height) as usize];
            let info = cam.capture(&mut buf)?;
            let view = matcher::features::CloudView {
                points: &buf,
                width: cam_cfg.width as usize,
                height: cam_cfg.height as usize,
                camera: matcher::camera_centre(&info.base_from_camera),
                pixel_m: 1.0 / info.intrinsics.fx,
            };
            let m = &matchers[target];
            let out = m.find(view, &info.base_from_camera, info.intrinsics);
            for f in &out.found {
                let t0 = std::time::Instant::now();
                let j = gates[target].judge(
                    view,
                    &info.base_from_camera,
                    info.intrinsics,
                    &f.base_from_part,
                    f.sigma_position_m,
                    f.sigma_rotation_rad,
                );
                gate_ns.push(t0.elapsed().as_nanos() as u64);
                let err = matcher::nearest_pose_error(
                    &f.base_from_part,
                    scene
                        .parts
                        .iter()
                        .filter(|p| scene.models[p.model].name == parts[target].name)
                        .map(|p| &p.base_from_part),
                    &m.model.symmetry,
                )
                .unwrap_or((f64::INFINITY, f64::INFINITY));
                let correct = scale == 1.0 && err.0 <= 0.002 && err.1 <= 2f64.to_radians();
                if !correct && j.accept && std::env::var_os("CELLBENCH_VERBOSE").is_some() {
                    eprintln!(
                        "false accept: {label}, bin {b}, {}: error {:.2} mm / {:.2}°, D {:.3}, filtered {:.2}, overhang {:.2}, rho {:.2} mm",
                        parts[target].name,
                        err.0 * 1e3,
                        err.1.to_degrees(),
                        j.observation.dissimilarity,
                        j.observation.filtered_fraction,
                        f.overhang,
                        f.rho_m * 1e3
                    );
                }
                let cal = &gates[target].calibration;
                sweep.push((
                    correct,
                    (j.observation.dissimilarity - cal.mu).abs() / cal.sigma,
                    j.observation.filtered_fraction,
                ));
                let c = Case {
                    correct,
                    accept: j.accept,
                    occlusion_refusal: j.reason == shared_types::reason::OCCLUDED,
                };
                t.add(&c);
                total.add(&c);
            }
        }
        print_row(label, &t);
        total.bins += t.bins;
    }
    print_row("all", &total);
    let [[ca, cr], [ia, _]] = total.m;
    let judged: usize = total.m.iter().flatten().sum();
    println!(
        "false accepts {ia} of {judged} detections = {:.1} % (accepted but not correct); false rejects {cr} of {} correct = {:.1} % ({} of them for occlusion); accepted and correct {ca}",
        100.0 * ia as f64 / judged.max(1) as f64,
        ca + cr,
        100.0 * cr as f64 / (ca + cr).max(1) as f64,
        total.refused_for_occlusion_correct
    );
    let max_filtered = gates.first().map_or(0.7, |g| g.params.max_filtered);
    println!("band sweep (accept when |D − μ| ≤ kσ and filtered ≤ {max_filtered}):");
    for k in [2.0, 3.0, 4.0, 5.0, 6.0, 8.0, 10.0] {
        let acc = |s: &&(bool, f64, f64)| s.1 <= k && s.2 <= max_filtered;
        let fa = sweep.iter().filter(|s| !s.0).filter(acc).count();
        let correct = sweep.iter().filter(|s| s.0).count();
        let fr = correct - sweep.iter().filter(|s| s.0).filter(acc).count();
        println!(
            "  k = {k:4.1}: false accepts {fa:3} / {} = {:5.1} %   false rejects {fr:3} / {correct} = {:5.1} %",
            sweep.len(),
            100.0 * fa as f64 / sweep.len().max(1) as f64,
            100.0 * fr as f64 / correct.max(1) as f64
        );
    }
    gate_ns.sort_unstable();
    if !gate_ns.is_empty() {
        let q = |p: f64| gate_ns[((gate_ns.len() - 1) as f64 * p).round() as usize] as f64 / 1e6;
        println!(
            "gate time per detection at {} x {}: median {:.2} ms, p95 {:.2} ms ({} detections)",
            cam_cfg.width,
            cam_cfg.height,
            q(0.5),
            q(0.95),
            gate_ns.len()
        );
    }
    Ok(())
}

fn print_row(label: &str, t: &Tally) {
    let [[ca, cr], [ia, ir]] = t.m;
    println!(
        "{label:42} bins {:3}  correct: {ca:3} accepted {cr:3} refused ({} for occlusion)   incorrect: {ia:3} accepted {ir:3} refused",
        t.bins, t.refused_for_occlusion_correct
    );
}
