//! The planner stage process: for each accepted verdict, plans a pick of the detection against
//! the cycle's cloud (the same shared-memory sample, no copy) and publishes a `Plan` tagged with
//! this process's planner id and generation. Low-confidence verdicts are the supervisor's to
//! handle (Fig. 7); the planner ignores them.

use crate::{Estimate, Gripper, PlanOutcome, PlanScene, PlannerParams, SynthesisParams};
use core::time::Duration;
use hw::geom::{iso_from_row_major, row_major_from_iso};
use matcher::model::Model;
use runtime::config::CellConfig;
use runtime::{Cell, CellOpenError, Heartbeater, keep_running, monotonic_ns};
use shared_types::{
    DetectionSet, MAX_WAYPOINTS, Plan, StageStamp, Verdict, Waypoint, catalogue, reason, stage,
    verdict,
};
use std::time::Instant;

/// Errors starting the planner stage.
#[derive(Debug, thiserror::Error)]
pub enum PlannerStartError {
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
}

/// The gripper of the cell's `[gripper]` section.
pub fn gripper_for(cfg: &CellConfig) -> Gripper {
    let g = &cfg.gripper;
    Gripper {
        max_opening_m: g.max_opening_mm * 1e-3,
        finger_length_m: g.finger_length_mm * 1e-3,
        finger_width_m: g.finger_width_mm * 1e-3,
        finger_thickness_m: g.finger_thickness_mm * 1e-3,
        pad_length_m: g.pad_length_mm * 1e-3,
        palm_m: g.palm_mm.map(|v| v * 1e-3),
    }
}

/// Planner settings of the cell's `[planner]` section.
pub fn params_for(cfg: &CellConfig) -> PlannerParams {
    let p = &cfg.planner;
    PlannerParams {
        trials: p.trials as usize,
        success_threshold: p.success_threshold,
        clearance_m: p.clearance_mm * 1e-3,
        safe_height_m: p.safe_height_mm * 1e-3,
        candidates: p.candidates as usize,
        seed: p.seed,
        threads: p.threads as usize,
        max_tilt_rad: p.max_tilt_deg.to_radians(),
        screened: p.screened_grasps as usize,
        sequential: p.sequential_stop,
        wide_approach: cfg.gripper.approach == "wide",
        ..Default::default()
    }
}

/// Seconds the arm takes between waypoints at this speed, plus the closing time at the grasp.
const TOOL_SPEED_M_S: f64 = 0.25;
const CLOSE_S: f64 = 0.5;

/// The `Plan` message of an outcome for detection `detection` (its pose and σ in `est`).
pub fn plan_message(
    v: &Verdict,
    start_ns: u64,
    out: &PlanOutcome,
    planner_id: u32,
    generation: u64,
    detection: u32,
    est: Option<&Estimate>,
) -> Plan {
    let mut m = Plan {
        stamp: StageStamp {
            cycle_id: v.stamp.cycle_id,
            capture_ns: v.stamp.capture_ns,
            start_ns,
            end_ns: monotonic_ns(),
        },
        part: v.part,
        planner_id,
        reason: if out.released {
            reason::NONE
        } else {
            reason::NO_PLAN
        },
        generation,
        p_fail: out.best.as_ref().map_or(1.0, |(_, e)| e.p_fail),
        trials: out.trials_run as u32,
        plans_evaluated: out.plans_evaluated as u32,
        sigma_position_m: est.map_or(v.sigma_position_m, |e| e.sigma_position_m),
        sigma_rotation_rad: est.map_or(v.sigma_rotation_rad, |e| e.sigma_rotation_rad),
        detection,
        base_from_part: est.map_or(v.detection.base_from_part, |e| {
            row_major_from_iso(&e.base_from_part)
        }),
        ..Default::default()
    };
    if let Some((p, _)) = &out.best {
        let mut t = 0.0;
        let mut prev: Option<nalgebra::Vector3<f64>> = None;
        for (slot, w) in m
            .waypoints
            .iter_mut()
            .zip(p.waypoints.iter().take(MAX_WAYPOINTS))
        {
            let pos = w.base_from_tool.translation.vector;
            t += prev.map_or(0.0, |q| (pos - q).norm() / TOOL_SPEED_M_S);
            if w.phase == shared_types::phase::GRASP {
                t += CLOSE_S;
            }
            prev = Some(pos);
            *slot = Waypoint {
                base_from_tool: row_major_from_iso(&w.base_from_tool),
                t_s: t,
                gripper_width_m: w.opening_m,
                phase: w.phase,
                reserved: 0,
            };
        }
        m.waypoint_count = p.waypoints.len().min(MAX_WAYPOINTS) as u32;
    }
    m
}

/// A part's model and grasps, prepared once.
struct Prepared {
    model: Model,
    grasps: Vec<crate::Grasp>,
}

/// A part's model and grasps (from the grasp cache when it has them).
fn prepare(
    cfg: &CellConfig,
    part: &str,
    gripper: &Gripper,
    synth: &SynthesisParams,
) -> Result<Prepared, String> {
    let p = hw::part::PartModel::load(&cfg.parts_dir(), part).map_err(|e| e.to_string())?;
    let model = Model::new(&p, 0.002).map_err(|e| e.to_string())?;
    let t = Instant::now();
    let (grasps, source) =
        crate::cache::grasps_for(&p, &model, 0.002, gripper, synth, &cfg.grasp_cache_dir());
    tracing::info!(
        part = %part,
        grasps = grasps.len(),
        from = ?source,
        ms = t.elapsed().as_secs_f64() * 1e3,
        "grasps ready"
    );
    Ok(Prepared { model, grasps })
}

/// The stage loop; runs until SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell, generation: u64) -> Result<u64, PlannerStartError> {
    let node = cell.node("planner")?;
    let clouds = cell.cloud_subscriber(&node)?;
    let verdicts = cell.subscriber::<Verdict>(&node, &catalogue::VERDICTS)?;
    let detections = cell.subscriber::<DetectionSet>(&node, &catalogue::DETECTIONS)?;
    // The last few cycles' detection sets: a verdict names the accepted ones by index.
    let mut sets: std::collections::VecDeque<DetectionSet> = std::collections::VecDeque::new();
    let publisher = cell.publisher::<Plan>(&node, &catalogue::PLANS)?;
    let gripper = gripper_for(cfg);
    let synth = SynthesisParams {
        friction: cfg.gripper.friction,
        ..Default::default()
    };
    // The ordered parts are prepared before the first heartbeat, so a planner that says it is
    // up (a swapped-in one in shadow above all) plans them within its budget from the start.
    let mut parts: runtime::stage::PartCache<Prepared> = Default::default();
    for item in &cfg.order.items {
        let _ = parts.get(&item.part, |part| prepare(cfg, part, &gripper, &synth));
    }
    // The generation in the name: a probe tells a planner swapped in from a restarted one.
    let mut heartbeat = Heartbeater::new(
        cell,
        &node,
        stage::PLANNER,
        &format!("planner-g{generation}"),
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?;
    let prm = params_for(cfg);
    let planner_id = std::process::id();
    let budget = Duration::from_secs_f64(cfg.planner.budget_ms * 1e-3);
    // Each frame thinned to voxels when it arrives, for the last few cycles: the cloud service
    // keeps only the newest frame, and by the time a cycle's verdict comes (after the matcher and
    // the gate) the camera may have sent the next ones (stream mode).
    let mut frames: std::collections::VecDeque<(u64, crate::FrameVoxels)> = Default::default();
    let mut pending: Option<runtime::CloudSample> = None;
    let (mut last_cycle, mut done) = (0u64, 0u64);
    tracing::info!(generation, planner_id, "planner ready");
    while keep_running(&node, Duration::from_millis(1)) {
        heartbeat.tick(last_cycle);
        while let Ok(Some(d)) = detections.receive() {
            sets.push_back(*d.payload());
            if sets.len() > 8 {
                sets.pop_front();
            }
        }
        // The newest frame is held as it came; only when a newer one arrives (stream mode) is
        // it thinned and kept, so in order mode the voxel pass stays off the matcher's time.
        while clouds.has_samples().unwrap_or(false) {
            if let Some(old) = pending.take() {
                keep_frame(&mut frames, &old, cfg.planner.mixed_pixel_deg);
            }
            match clouds.receive() {
                Ok(Some(f)) => pending = Some(f),
                _ => break,
            }
        }
        let v = match verdicts.receive() {
            Ok(Some(s)) => *s.payload(),
            Ok(None) => continue,
            Err(e) => {
                tracing::warn!(error = ?e, "verdict not received");
                continue;
            }
        };
        if v.verdict != verdict::ACCEPT || v.probability < cfg.gate.accept_probability {
            continue;
        }
        let start_ns = monotonic_ns();
        let deadline = Instant::now() + budget;
        let c = v.stamp.cycle_id;
        last_cycle = c;
        let span = tracing::info_span!("cycle", cycle_id = c, stage = "planner");
        let _g = span.enter();
        let part = v.part.as_str().to_string();
        let prepared = parts.get(&part, |part| prepare(cfg, part, &gripper, &synth));
        // The accepted detections of the cycle (least occluded first), else the verdict's own.
        let set = sets.iter().find(|d| d.stamp.cycle_id == c);
        let mut estimates: Vec<(u32, f64, Estimate)> = set
            .map(|d| {
                d.detections
                    .iter()
                    .take(d.count as usize)
                    .enumerate()
                    .filter(|(i, _)| v.accepted_mask & (1 << i) != 0)
                    .filter_map(|(i, det)| {
                        let pose = iso_from_row_major(&det.base_from_part, 1e-4).ok()?;
                        // The gate's σ for the verdict's detection; for the others the larger
                        // of it and their own estimate.
                        let own = *det == v.detection;
                        Some((
                            i as u32,
                            det.filtered_fraction,
                            Estimate {
                                base_from_part: pose,
                                sigma_position_m: if own {
                                    v.sigma_position_m
                                } else {
                                    v.sigma_position_m.max(det.sigma_position_m)
                                },
                                sigma_rotation_rad: if own {
                                    v.sigma_rotation_rad
                                } else {
                                    v.sigma_rotation_rad.max(det.sigma_rotation_rad)
                                },
                            },
                        ))
                    })
                    .collect()
            })
            .unwrap_or_default();
        if estimates.is_empty()
            && let Ok(pose) = iso_from_row_major(&v.detection.base_from_part, 1e-4)
        {
            estimates.push((
                0,
                v.detection.filtered_fraction,
                Estimate {
                    base_from_part: pose,
                    sigma_position_m: v.sigma_position_m,
                    sigma_rotation_rad: v.sigma_rotation_rad,
                },
            ));
        }
        estimates.sort_by(|a, b| a.1.total_cmp(&b.1));
        let no_plan = || {
            plan_message(
                &v,
                start_ns,
                &empty_outcome(),
                planner_id,
                generation,
                0,
                None,
            )
        };
        let none = |why: &str| {
            tracing::warn!("{why}; no plan");
            no_plan()
        };
        if pending
            .as_ref()
            .is_some_and(|p| p.user_header().cycle_id == c)
            && let Some(p) = pending.take()
        {
            keep_frame(&mut frames, &p, cfg.planner.mixed_pixel_deg);
        }
        let frame = frames.iter().find(|(id, _)| *id == c).map(|(_, v)| v);
        let msg = match (prepared, frame) {
            (Err(e), _) => {
                // Said once at error level when the part failed to prepare.
                tracing::debug!(part = %part, error = %e, "cannot plan for this part");
                no_plan()
            }
            (_, None) => none("the cloud of this cycle is no longer available"),
            (_, _) if estimates.is_empty() => none("the verdict's pose is not a rigid transform"),
            (Ok(pr), Some(voxels)) => {
                // One voxel pass over the frame (made when it arrived) for every detection.
                let mut best: Option<(u32, Estimate, PlanOutcome)> = None;
                // The screens before Monte Carlo do not look at the clock, so a detection is
                // started only if one as long as the last still ends within the budget.
                let mut last = Duration::ZERO;
                for (i, _, est) in &estimates {
                    let t_det = Instant::now();
                    if t_det + last > deadline {
                        break;
                    }
                    let scene =
                        PlanScene::from_voxels(voxels, &pr.model, &est.base_from_part, 0.004);
                    let out = crate::plan_pick(
                        &pr.model,
                        &pr.grasps,
                        &gripper,
                        &scene,
                        est,
                        &prm,
                        Some(deadline),
                    );
                    tracing::info!(
                        detection = i,
                        released = out.released,
                        p_fail = out.best.as_ref().map(|(_, e)| e.p_fail),
                        plans = out.plans_evaluated,
                        trials = out.trials_run,
                        truncated = out.truncated,
                        why = %out.explanation,
                        ms = out.time_s * 1e3,
                        "plan"
                    );
                    let released = out.released;
                    let better = best.as_ref().is_none_or(|(_, _, b)| {
                        let pf = |o: &PlanOutcome| o.best.as_ref().map_or(1.0, |(_, e)| e.p_fail);
                        released || pf(&out) < pf(b)
                    });
                    if better {
                        best = Some((*i, *est, out));
                    }
                    if released {
                        break;
                    }
                    last = t_det.elapsed();
                }
                match &best {
                    Some((i, est, out)) => {
                        plan_message(&v, start_ns, out, planner_id, generation, *i, Some(est))
                    }
                    None => none("the budget ran out before any detection was planned"),
                }
            }
        };
        if let Err(e) = publisher.send_copy(msg) {
            tracing::warn!(error = ?e, "plan not sent");
        }
        done += 1;
    }
    tracing::info!(cycles = done, "planner stopped");
    Ok(done)
}

/// Frames (as voxels) kept for cycles whose verdict is still to come.
const FRAMES_KEPT: usize = 8;

/// Thins `sample` to 2 mm voxels without its mixed pixels and keeps it among the last
/// [`FRAMES_KEPT`] frames.
fn keep_frame(
    frames: &mut std::collections::VecDeque<(u64, crate::FrameVoxels)>,
    sample: &runtime::CloudSample,
    mixed_deg: f64,
) {
    let h = sample.user_header();
    let cloud = sample.payload();
    let geometry =
        crate::FrameGeometry::of_frame(cloud.len(), h.width, h.height, &h.base_from_camera);
    let voxels =
        crate::FrameVoxels::without_mixed_pixels(cloud, geometry.as_ref(), mixed_deg, 0.002);
    frames.push_back((h.cycle_id, voxels));
    if frames.len() > FRAMES_KEPT {
        frames.pop_front();
    }
}

fn empty_outcome() -> PlanOutcome {
    PlanOutcome {
        best: None,
        released: false,
        plans_evaluated: 0,
        trials_run: 0,
        explanation: String::new(),
        why: [0; 5],
        truncated: false,
        time_s: 0.0,
    }
}
