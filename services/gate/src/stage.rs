//! The gate stage process: for each cycle's `DetectionSet`, judges the detections against the
//! cloud they came from (the same shared-memory sample the matcher read: no copy) and publishes
//! one `Verdict` for the cycle.
//!
//! The cloud subscription queues one frame and the gate holds at most one: it keeps the frame
//! it last took and takes the next only when detections for a newer cycle arrive. In order mode
//! (one frame per cycle) that is always the matched frame; in stream mode a frame the matcher
//! skipped may have replaced it, and the verdict then says the frame is gone (`SHED_STALE`).

use crate::{Gate, GatePrepareError, Judgement};
use core::time::Duration;
use hw::geom::iso_from_row_major;
use matcher::features::CloudView;
use runtime::config::CellConfig;
use runtime::{Cell, CellOpenError, Heartbeater, keep_running, monotonic_ns};
use shared_types::{
    CloudHeader, Detection, DetectionSet, PointXyz, StageStamp, Verdict, catalogue, reason, stage,
    verdict,
};
use std::collections::HashMap;

/// Errors starting the gate stage.
#[derive(Debug, thiserror::Error)]
pub enum GateStartError {
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
}

/// A low-confidence verdict for a cycle without a usable detection.
pub fn no_verdict(set: &DetectionSet, start_ns: u64, reason: u32) -> Verdict {
    Verdict {
        stamp: StageStamp {
            cycle_id: set.stamp.cycle_id,
            capture_ns: set.stamp.capture_ns,
            start_ns,
            end_ns: monotonic_ns(),
        },
        part: set.part,
        verdict: verdict::LOW_CONFIDENCE,
        reason,
        ..Default::default()
    }
}

/// The cycle's verdict from the judgements of its detections: the one most likely right (the
/// matcher's order breaks ties), accepted or not.
pub fn cycle_verdict(
    set: &DetectionSet,
    start_ns: u64,
    judged: &[(Detection, Judgement)],
) -> Verdict {
    let accepted = judged.iter().filter(|(_, j)| j.accept).count() as u32;
    // Detections are judged in the set's order; bit i is the set's detection i.
    let accepted_mask = set
        .detections
        .iter()
        .take(set.count as usize)
        .enumerate()
        .filter(|(_, d)| judged.iter().any(|(jd, j)| j.accept && jd == *d))
        .fold(0u32, |m, (i, _)| m | (1 << i));
    let pick = judged.iter().rev().max_by(|a, b| {
        (a.1.accept, a.1.probability)
            .partial_cmp(&(b.1.accept, b.1.probability))
            .unwrap_or(std::cmp::Ordering::Equal)
    });
    let Some((d, j)) = pick else {
        return no_verdict(set, start_ns, set.reason);
    };
    Verdict {
        verdict: if j.accept {
            verdict::ACCEPT
        } else {
            verdict::LOW_CONFIDENCE
        },
        reason: j.reason,
        detection: *d,
        dissimilarity: j.observation.dissimilarity,
        probability: j.probability,
        sigma_position_m: j.sigma_position_m,
        sigma_rotation_rad: j.sigma_rotation_rad,
        judged: judged.len() as u32,
        accepted,
        accepted_mask,
        ..no_verdict(set, start_ns, j.reason)
    }
}

/// Judges every detection of `set` in the cloud (`h`, `points`), in the set's order (a
/// detection whose pose is not a rigid transform is judged refused).
pub fn judge_set(
    gate: &Gate,
    set: &DetectionSet,
    h: &CloudHeader,
    points: &[PointXyz],
) -> Vec<(Detection, Judgement)> {
    let Ok(base_from_camera) = iso_from_row_major(&h.base_from_camera, 1e-4) else {
        return Vec::new();
    };
    let (w, hh) = (h.width as usize, h.height as usize);
    let organised = hh > 1 && w * hh == points.len();
    let view = CloudView {
        points,
        width: if organised { w } else { points.len() },
        height: if organised { hh } else { 1 },
        camera: matcher::camera_centre(&base_from_camera),
        pixel_m: if h.intrinsics.fx > 0.0 {
            1.0 / h.intrinsics.fx
        } else {
            0.0
        },
    };
    set.detections
        .iter()
        .take(set.count as usize)
        .filter_map(|d| {
            let pose = iso_from_row_major(&d.base_from_part, 1e-4).ok()?;
            let j = gate.judge(
                view,
                &base_from_camera,
                h.intrinsics,
                &pose,
                d.sigma_position_m,
                d.sigma_rotation_rad,
            );
            Some((*d, j))
        })
        .collect()
}

/// The stage loop; runs until SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell) -> Result<u64, GateStartError> {
    let node = cell.node("gate")?;
    let clouds = cell.cloud_subscriber(&node)?;
    let dets = cell.subscriber::<DetectionSet>(&node, &catalogue::DETECTIONS)?;
    let publisher = cell.publisher::<Verdict>(&node, &catalogue::VERDICTS)?;
    let mut heartbeat = Heartbeater::new(
        cell,
        &node,
        stage::GATE,
        "gate",
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?;
    let budget_ns = (cfg.gate.budget_ms * 1e6) as u64;
    let mut gates: HashMap<String, Result<Gate, String>> = HashMap::new();
    let mut held = runtime::HeldCloud::default();
    let (mut last_cycle, mut done) = (0u64, 0u64);
    tracing::info!("gate ready");
    while keep_running(&node, Duration::from_millis(1)) {
        heartbeat.tick(last_cycle);
        let set = match dets.receive() {
            Ok(Some(s)) => *s.payload(),
            Ok(None) => continue,
            Err(e) => {
                tracing::warn!(error = ?e, "detections not received");
                continue;
            }
        };
        let start_ns = monotonic_ns();
        let c = set.stamp.cycle_id;
        last_cycle = c;
        let span = tracing::info_span!("cycle", cycle_id = c, stage = "gate");
        let _g = span.enter();
        let frame = held.for_cycle(&clouds, c);
        let part = set.part.as_str().to_string();
        let v = if start_ns.saturating_sub(set.stamp.capture_ns) > budget_ns {
            tracing::warn!(
                age_ms = (start_ns - set.stamp.capture_ns) / 1_000_000,
                "detections older than the gate budget; shed"
            );
            no_verdict(&set, start_ns, reason::SHED_STALE)
        } else if set.count == 0 {
            no_verdict(&set, start_ns, set.reason)
        } else {
            let g = gates.entry(part.clone()).or_insert_with(|| {
                let g = Gate::for_part(cfg, &part).map_err(|e: GatePrepareError| e.to_string());
                if let (Ok(g), runtime::config::CameraSection::Sim(cam)) = (&g, &cfg.camera)
                    && let Some(d) = g.calibration.camera.mismatch(cam)
                {
                    tracing::warn!(
                        part = %part,
                        difference = %d,
                        fix = %format!("pickcell calibrate --part {part}"),
                        "gate calibration made for another camera"
                    );
                }
                g
            });
            match (g, frame) {
                (Err(e), _) => {
                    tracing::error!(part = %part, error = %e, "cannot gate this part");
                    let why = if e.contains("no gate calibration") {
                        reason::NOT_CALIBRATED
                    } else {
                        reason::UNKNOWN_PART
                    };
                    no_verdict(&set, start_ns, why)
                }
                (Ok(gate), Some(s)) => {
                    let judged = judge_set(gate, &set, s.user_header(), s.payload());
                    let v = cycle_verdict(&set, start_ns, &judged);
                    tracing::info!(
                        judged = judged.len(),
                        accepted = v.accepted,
                        probability = v.probability,
                        dissimilarity = v.dissimilarity,
                        why = %judged
                            .iter()
                            .find(|(d, _)| *d == v.detection)
                            .map_or("", |(_, j)| j.explanation.as_str()),
                        "verdict"
                    );
                    v
                }
                (Ok(_), _) => {
                    tracing::warn!(
                        "the cloud of this cycle is no longer available; verdict withheld"
                    );
                    no_verdict(&set, start_ns, reason::SHED_STALE)
                }
            }
        };
        if let Err(e) = publisher.send_copy(v) {
            tracing::warn!(error = ?e, "verdict not sent");
        }
        done += 1;
    }
    tracing::info!(cycles = done, "gate stopped");
    Ok(done)
}
