//! `pickcell calibrate` (synthetic frames, recordings, the journal) and `pickcell evaluate gate`.

use super::*;

pub(crate) fn evaluate_gate(a: EvaluateGateArgs) -> Result<()> {
    use calibrate::dataset::Confusion;
    use std::io::Write;
    let cfg = load_config(&a.config)?;
    let parts = if a.part.is_empty() {
        cfg.all_part_names()?
    } else {
        a.part.clone()
    };
    let dirs = calibrate::dataset::recording_dirs(&a.dataset)?;
    let mut progress = |done: usize, total: usize| {
        eprint!("\revaluate gate: recording {done}/{total}");
        let _ = std::io::stderr().flush();
    };
    let judged = calibrate::dataset::evaluate(&cfg, &dirs, &parts, &mut progress)?;
    eprintln!();
    if a.json {
        for j in &judged {
            println!(
                "{}",
                serde_json::json!({
                    "recording": j.recording.display().to_string(),
                    "part": j.part,
                    "probability": j.probability,
                    "accepted": j.accepted,
                    "occluded": j.occluded,
                    "right": j.right,
                    "error-mm": j.error.map(|e| e.0 * 1e3),
                    "error-deg": j.error.map(|e| e.1.to_degrees()),
                    "base-from-part": j.base_from_part.to_homogeneous().transpose().as_slice(),
                    "features": gate::FEATURES
                        .iter()
                        .zip(&j.features)
                        .map(|(k, v)| (k.to_string(), serde_json::json!(v)))
                        .collect::<serde_json::Map<_, _>>(),
                })
            );
        }
    }
    let c = Confusion::of(&judged, |j| j.accepted);
    println!(
        "gate on {} recordings, {} part types, {} detections (accept level {:.2}, filtered limit {:.2}):",
        dirs.len(),
        parts.len(),
        judged.len(),
        cfg.gate.accept_probability,
        cfg.gate.max_filtered
    );
    println!("               accepted   refused");
    println!("  right       {:9} {:9}", c.right_accepted, c.right_refused);
    println!("  wrong       {:9} {:9}", c.wrong_accepted, c.wrong_refused);
    println!(
        "  false accepts {:.1} % of detections, false rejects {:.1} % of right detections",
        100.0 * c.false_accept_rate(),
        100.0 * c.false_reject_rate()
    );
    println!("  accept-level sweep (the filtered limit kept):");
    for level in [0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99] {
        let s = Confusion::of(&judged, |j| !j.occluded && j.probability >= level);
        println!(
            "    {level:.2}: false accepts {:5.1} %, false rejects {:5.1} %",
            100.0 * s.false_accept_rate(),
            100.0 * s.false_reject_rate()
        );
    }
    Ok(())
}

pub(crate) fn calibrate_cmd(a: CalibrateArgs) -> Result<()> {
    use std::io::Write;
    let cfg = load_config(&a.config)?;
    let parts = match &a.part {
        Some(p) => vec![p.clone()],
        None => cfg.all_part_names()?,
    };
    if a.samples < 3 {
        bail!("--samples {}: need at least 3 reference clouds", a.samples);
    }
    let dir = a.out.clone().unwrap_or_else(|| cfg.calibration_dir());
    let opts = calibrate::CalibrateOptions {
        samples: a.samples,
        seed: a.seed,
        width: a.width,
        calibration_object: (!cfg.gate.calibration_object.is_empty())
            .then(|| cfg.gate.calibration_object.clone()),
        journal_weight: a.journal_weight,
        ..Default::default()
    };
    for part in parts {
        let t = std::time::Instant::now();
        let mut progress = |done: usize, total: usize| {
            if done == total || done.is_multiple_of((total / 20).max(1)) {
                eprint!("\rcalibrate {part}: frame {done}/{total}");
                let _ = std::io::stderr().flush();
            }
        };
        let c = if a.from_journal {
            let cell = a.cell.clone().unwrap_or_else(|| cfg.cell.name.clone());
            let dir = cfg.examples_dir(&cell);
            let frames: Vec<PathBuf> = supervisor::examples::kept_frames(&dir)
                .into_iter()
                .map(|f| f.1)
                .filter(|d| {
                    hw::recording::read_truth(&d.join("truth.toml"))
                        .is_ok_and(|t| t.iter().any(|(n, _)| *n == part))
                })
                .collect();
            if frames.is_empty() {
                if a.part.is_none() {
                    eprintln!(
                        "calibrate {part}: no kept frame of it in {}; calibration unchanged",
                        dir.display()
                    );
                    continue;
                }
                bail!(
                    "no kept frame of '{part}' in {} (cell '{cell}'): the cell keeps the frames of singulated picks and of operator poses it confirmed while gate.keep-examples-mb > 0; run orders with this part first, or name the cell with --cell",
                    dir.display()
                );
            }
            calibrate::calibrate_from_journal(&cfg, &part, &frames, &opts, &mut progress)?
        } else if a.recordings.is_empty() {
            calibrate::calibrate(&cfg, &part, &opts, &mut progress)?
        } else {
            calibrate::calibrate_from_recordings(&cfg, &part, &a.recordings, &opts, &mut progress)?
        };
        eprintln!();
        let path = c.save(&dir)?;
        let weights: Vec<String> = c
            .classifier
            .features
            .iter()
            .zip(&c.classifier.weights)
            .map(|(f, w)| format!("{f} {w:+.2}"))
            .collect();
        println!(
            "{part}: classifier of {} right and {} wrong matches (weights: {}); D of right matches μ = {:.4}, σ = {:.4} (median, 1.4826 MAD; mean {:.4}, std dev {:.4}), σ_p = {:.3} mm, σ_o = {:.3}°, {:.0} s → {}",
            c.examples_right,
            c.examples_wrong,
            weights.join(", "),
            c.mu,
            c.sigma,
            c.mean,
            c.std_dev,
            c.sigma_position_mm,
            c.sigma_rotation_deg,
            t.elapsed().as_secs_f64(),
            path.display()
        );
    }
    Ok(())
}
