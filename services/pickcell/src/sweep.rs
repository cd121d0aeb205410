//! `pickcell sweep uncertainty`: Fig. 22, a fixed plan's success against the pose σ.

use super::*;

pub(crate) fn sweep_uncertainty(a: SweepArgs) -> Result<()> {
    use std::fmt::Write;
    let cfg = load_config(&a.config)?;
    let CameraSection::Sim(cam) = &cfg.camera else {
        bail!(
            "the sweep renders simulated bins: set [camera] kind = \"sim\" in {}",
            cfg.path.display()
        );
    };
    if a.trials == 0 || a.trials > 1_000_000 {
        bail!("--trials {}: give 1 to 1000000", a.trials);
    }
    let part = Arc::new(PartModel::load(&cfg.parts_dir(), &a.part)?);
    let model = domain::model::Model::new(&part, 0.002)?;
    let gripper = cfg.gripper.gripper();
    let grasps = planner::synthesize(&model, &gripper, &planner::SynthesisParams::default());
    let base = planner::stage::params_for(&cfg);
    let sigmas: Vec<f64> = (0..=20).map(|k| k as f64 * 1e-3).collect();
    let mut columns: Vec<Vec<f64>> = Vec::new();
    let mut bins_used = Vec::new();
    let mut seed = 1u64;
    while columns.len() < 4 && seed < 200 {
        // A piled bin of five; the topmost part; the plan that fares best at σ = 5 mm / 4°, which
        // must also never fail when the pose is nearly known.
        let scene = SimScene::generate(&cfg.bin, vec![part.clone()], &[5], Layout::Piled, seed)?;
        seed += 1;
        let Some(top) = scene.parts.iter().max_by(|x, y| {
            x.base_from_part
                .translation
                .z
                .total_cmp(&y.base_from_part.translation.z)
        }) else {
            continue;
        };
        let mut c = SimCamera::new(cam.clone(), scene.clone());
        let (w, h) = c.next_frame_dims()?;
        let mut buf = vec![PointXyz::NAN; w as usize * h as usize];
        c.capture(&mut buf)?;
        let pose = top.base_from_part;
        let ps = planner::PlanScene::new(&buf, &model, &pose, planner::PART_REMOVAL_M, 0.002);
        let est = |sp: f64| planner::Estimate {
            base_from_part: pose,
            sigma_position_m: sp,
            sigma_rotation_rad: 4f64.to_radians(),
        };
        let out = planner::plan_pick(&model, &grasps, &gripper, &ps, &est(0.005), &base, None);
        let Some((plan, _)) = out.best else { continue };
        // Every trial of every point: the curve is the plan's success, not the sequential
        // stop's early verdict on its first batches.
        let prm = planner::PlannerParams {
            trials: a.trials,
            sequential: false,
            ..base
        };
        if planner::evaluate(&plan, &ps, &model, &gripper, &est(0.0), &prm, 0).p_fail > 0.0 {
            continue; // not a good plan even when the position is known
        }
        let evals: Vec<planner::Evaluation> = sigmas
            .iter()
            .map(|&sp| planner::evaluate(&plan, &ps, &model, &gripper, &est(sp), &prm, 0))
            .collect();
        let col: Vec<f64> = evals.iter().map(|e| 1.0 - e.p_fail).collect();
        // Which rule the failures break, where the curve bends: the reason for the knee.
        let phases: Vec<String> = sigmas
            .iter()
            .zip(&evals)
            .filter(|(sp, _)| [0.003, 0.005, 0.009].iter().any(|k| (*sp - k).abs() < 1e-9))
            .map(|(sp, e)| {
                format!(
                    "σ {:.0} mm: approach {} / grasp {} / extraction {}",
                    sp * 1e3,
                    e.failures[0],
                    e.failures[1],
                    e.failures[2]
                )
            })
            .collect();
        println!(
            "bin seed {}: failed trials by phase (of {}): {}",
            seed - 1,
            a.trials,
            phases.join("; ")
        );
        bins_used.push(seed - 1);
        columns.push(col);
    }
    if columns.is_empty() {
        bail!(
            "no bin of '{}' gave a plan that never fails at low uncertainty",
            a.part
        );
    }
    let mut csv = String::from(
        "# Fig. 22: success probability of a fixed good plan vs positional sigma (orientation sigma 4 deg)\nsigma_position_mm",
    );
    for b in &bins_used {
        write!(csv, ",bin_seed_{b}")?;
    }
    csv.push('\n');
    for (k, sp) in sigmas.iter().enumerate() {
        write!(csv, "{:.0}", sp * 1e3)?;
        for c in &columns {
            write!(csv, ",{:.4}", c[k])?;
        }
        csv.push('\n');
    }
    std::fs::write(&a.out, &csv).with_context(|| format!("writing {}", a.out.display()))?;
    print!("{csv}");
    let png = a.out.with_extension("png");
    plot_sweep(&png, &sigmas, &columns, &bins_used, base.success_threshold)
        .map_err(|e| anyhow::anyhow!("drawing {}: {e}", png.display()))?;
    for (b, c) in bins_used.iter().zip(&columns) {
        let drop = sigmas
            .iter()
            .zip(c)
            .find(|(_, s)| **s < base.success_threshold);
        println!(
            "bin seed {b}: success drops below {:.2} at σ = {}",
            base.success_threshold,
            drop.map_or("> 20 mm".to_string(), |(sp, _)| format!(
                "{:.0} mm",
                sp * 1e3
            ))
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}

/// The Fig. 22 plot: success rate of a fixed plan vs positional σ, one line per bin, the
/// release threshold τ_s in red.
pub(crate) fn plot_sweep(
    path: &Path,
    sigmas: &[f64],
    columns: &[Vec<f64>],
    bins: &[u64],
    tau: f64,
) -> Result<(), String> {
    runtime::figure::line_plot(
        path,
        (800, 500),
        &runtime::figure::LinePlot {
            title: "Fig. 22: success of a fixed plan vs pose uncertainty",
            x_label: "position σ of the estimate (mm)",
            y_label: "singulation success rate",
            x: 0.0..20.0,
            y: 0.0..1.02,
            lines: columns
                .iter()
                .zip(bins)
                .map(|(c, b)| {
                    (
                        format!("bin seed {b}"),
                        sigmas.iter().zip(c).map(|(s, p)| (s * 1e3, *p)).collect(),
                    )
                })
                .collect(),
            levels: vec![(format!("release threshold τ = {tau}"), tau)],
        },
    )
}
