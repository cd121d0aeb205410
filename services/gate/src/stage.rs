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
use domain::cloud::CloudView;
use hw::geom::iso_from_row_major;
use runtime::config::CellConfig;
use runtime::{Cell, CellOpenError, monotonic_ns};
use shared_types::{
    CloudHeader, Detection, DetectionSet, PointXyz, StageStamp, Verdict, catalogue,
    detection_flags, reason, stage, verdict,
};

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
    let view = CloudView::of_frame(h, points, &base_from_camera);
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
            let j = if d.flags & detection_flags::OPERATOR_CONFIRMED != 0 {
                gate.confirmed_by_operator(j)
            } else {
                j
            };
            Some((*d, j))
        })
        .collect()
}

/// The gate as a cycle stage: detections in, a verdict out, one [`Gate`] per part type.
pub struct GateStage<'a> {
    cfg: &'a CellConfig,
}

impl runtime::stage::CycleStage for GateStage<'_> {
    type In = DetectionSet;
    type Out = Verdict;
    type Part = Gate;
    type Side = DetectionSet;
    type Kept = ();
    const KIND: u32 = stage::GATE;
    const NAME: &'static str = "gate";

    fn input(&self) -> &'static shared_types::catalogue::ServiceSpec {
        &catalogue::DETECTIONS
    }

    fn output(&self) -> &'static shared_types::catalogue::ServiceSpec {
        &catalogue::VERDICTS
    }

    fn budget_ns(&self) -> u64 {
        (self.cfg.gate.budget_ms * 1e6) as u64
    }

    /// The ordered parts' calibrations, loaded before the first heartbeat: a gate restarted
    /// mid-run loaded them on its first detection instead, which then took 41–167 ms against
    /// 44 ms p50 (BENCHMARKS.md, Fault injection, 2026-12-24).
    fn prewarm(&self) -> Vec<String> {
        self.cfg.order.part_types()
    }

    fn prepare(&mut self, part: &str) -> Result<Gate, String> {
        let g = Gate::for_part(self.cfg, part).map_err(|e: GatePrepareError| e.to_string())?;
        if let runtime::config::CameraSection::Sim(cam) = &self.cfg.camera
            && let Some(d) = g.calibration.camera.mismatch(cam)
        {
            tracing::warn!(
                part = %part,
                difference = %d,
                fix = %format!("pickcell calibrate --part {part}"),
                "gate calibration made for another camera"
            );
        }
        Ok(g)
    }

    fn answer(
        &mut self,
        set: &DetectionSet,
        _side: Option<&DetectionSet>,
        frame: Option<runtime::stage::Frame<'_, ()>>,
        gate: &mut Gate,
        start_ns: u64,
    ) -> Verdict {
        if set.count == 0 {
            return no_verdict(set, start_ns, set.reason);
        }
        let Some(runtime::stage::Frame::Live(s)) = frame else {
            tracing::warn!("the cloud of this cycle is no longer available; verdict withheld");
            return no_verdict(set, start_ns, reason::SHED_STALE);
        };
        let judged = judge_set(gate, set, s.user_header(), s.payload());
        let v = cycle_verdict(set, start_ns, &judged);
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

    fn refuse(&mut self, set: &DetectionSet, why: Option<&str>, start_ns: u64) -> Verdict {
        let code = match why {
            None => reason::SHED_STALE,
            Some(e) if e.contains("no gate calibration") => reason::NOT_CALIBRATED,
            Some(_) => reason::UNKNOWN_PART,
        };
        no_verdict(set, start_ns, code)
    }
}

/// The stage loop (the cycle-stage skeleton of `runtime::stage`); runs until SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell) -> Result<u64, GateStartError> {
    let mut st = GateStage { cfg };
    Ok(runtime::stage::run(
        &mut st,
        cell,
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?)
}
