//! The planner stage process: for each accepted verdict, plans a pick of the detection against
//! the cycle's cloud (the same shared-memory sample, no copy) and publishes a `Plan` tagged with
//! this process's planner id and generation. Low-confidence verdicts are the supervisor's to
//! handle (Fig. 7); the planner ignores them.

use crate::{Estimate, Gripper, PlanOutcome, PlanScene, PlannerParams, SynthesisParams};
use core::time::Duration;
use domain::model::Model;
use hw::geom::{iso_from_row_major, row_major_from_iso};
use runtime::config::CellConfig;
use runtime::{Cell, CellOpenError, monotonic_ns};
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
        max_seen_through: p.max_seen_through,
        max_estimate_seen_through: p.max_estimate_seen_through,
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

/// The planner as a cycle stage (`runtime::stage`): a trusted verdict in, a plan out.
struct PlannerStage<'a> {
    cfg: &'a CellConfig,
    gripper: Gripper,
    synth: SynthesisParams,
    prm: PlannerParams,
    planner_id: u32,
    generation: u64,
    budget: Duration,
}

impl PlannerStage<'_> {
    /// "No plan" for `v` (nothing found, or nothing to plan with).
    fn no_plan(&self, v: &Verdict, start_ns: u64) -> Plan {
        plan_message(
            v,
            start_ns,
            &empty_outcome(),
            self.planner_id,
            self.generation,
            0,
            None,
        )
    }
}

/// The accepted detections of the verdict's cycle (least occluded first), else the verdict's
/// own: (index in the set, filtered fraction, estimate with the gate's σ, or for the others the
/// larger of it and their own).
fn estimates_of(v: &Verdict, set: Option<&DetectionSet>) -> Vec<(u32, f64, Estimate)> {
    let mut estimates: Vec<(u32, f64, Estimate)> = set
        .map(|d| {
            d.detections
                .iter()
                .take(d.count as usize)
                .enumerate()
                .filter(|(i, _)| v.accepted_mask & (1 << i) != 0)
                .filter_map(|(i, det)| {
                    let pose = iso_from_row_major(&det.base_from_part, 1e-4).ok()?;
                    let own = *det == v.detection;
                    let larger = |a: f64, b: f64| if own { a } else { a.max(b) };
                    Some((
                        i as u32,
                        det.filtered_fraction,
                        Estimate {
                            base_from_part: pose,
                            sigma_position_m: larger(v.sigma_position_m, det.sigma_position_m),
                            sigma_rotation_rad: larger(
                                v.sigma_rotation_rad,
                                det.sigma_rotation_rad,
                            ),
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
    estimates
}

impl runtime::stage::CycleStage for PlannerStage<'_> {
    type In = Verdict;
    type Out = Plan;
    type Part = Prepared;
    type Side = DetectionSet;
    type Kept = crate::FrameVoxels;
    const KIND: u32 = stage::PLANNER;
    const NAME: &'static str = "planner";
    // The cloud service keeps only the newest frame, and by the time a cycle's verdict comes
    // (after the matcher and the gate) the camera may have sent the next ones (stream mode).
    const KEPT_FRAMES: usize = FRAMES_KEPT;
    // The frame's voxels and their index (≈ 20 ms per 1280 × 1024 frame) are made while the
    // matcher and the gate work on it; the verdict then costs only its part's removal.
    const KEEP_ON_ARRIVAL: bool = true;

    fn input(&self) -> &'static shared_types::catalogue::ServiceSpec {
        &catalogue::VERDICTS
    }

    fn output(&self) -> &'static shared_types::catalogue::ServiceSpec {
        &catalogue::PLANS
    }

    /// A verdict names the accepted detections of its cycle's set by index.
    fn side(&self) -> Option<&'static shared_types::catalogue::ServiceSpec> {
        Some(&catalogue::DETECTIONS)
    }

    /// The planner's budget runs from when it starts (`planner.budget-ms`), not from capture:
    /// it sheds nothing by age.
    fn budget_ns(&self) -> u64 {
        u64::MAX
    }

    /// Low-confidence verdicts are the supervisor's to handle (Fig. 7).
    fn wants(&self, v: &Verdict) -> bool {
        v.verdict == verdict::ACCEPT && v.probability >= self.cfg.gate.accept_probability
    }

    /// The generation in the name: a probe tells a planner swapped in from a restarted one.
    fn heartbeat_name(&self) -> String {
        format!("planner-g{}", self.generation)
    }

    /// The ordered parts, so a planner that says it is up (a swapped-in one in shadow above
    /// all) plans them within its budget from the start.
    fn prewarm(&self) -> Vec<String> {
        self.cfg.order.part_types()
    }

    /// A frame as it arrives (or is replaced before its verdict came): thinned to voxels
    /// without its mixed pixels, indexed.
    fn keep(&mut self, frame: &runtime::CloudSample) -> Option<crate::FrameVoxels> {
        Some(voxels_of(
            frame,
            self.cfg.planner_mixed_pixel_deg(),
            &self.prm,
        ))
    }

    fn prepare(&mut self, part: &str) -> Result<Prepared, String> {
        prepare(self.cfg, part, &self.gripper, &self.synth)
    }

    fn answer(
        &mut self,
        v: &Verdict,
        set: Option<&DetectionSet>,
        frame: Option<runtime::stage::Frame<'_, crate::FrameVoxels>>,
        pr: &mut Prepared,
        start_ns: u64,
    ) -> Plan {
        let deadline = Instant::now() + self.budget;
        let estimates = estimates_of(v, set);
        let none = |why: &str| {
            tracing::warn!("{why}; no plan");
            self.no_plan(v, start_ns)
        };
        let live;
        let voxels = match frame {
            Some(runtime::stage::Frame::Kept(k)) => k,
            Some(runtime::stage::Frame::Live(s)) => {
                live = voxels_of(s, self.cfg.planner_mixed_pixel_deg(), &self.prm);
                &live
            }
            // The frame was replaced before its verdict came (the camera streams faster than
            // matcher and gate answer) or this planner started after it: the cycle is shed by
            // the planner, as the gate sheds one whose frame is gone. "No plan" would tell the
            // supervisor that the part cannot be picked there and have the bin randomized.
            None => {
                tracing::warn!("the cloud of this cycle is no longer available; cycle shed");
                let mut p = self.no_plan(v, start_ns);
                p.reason = reason::SHED_STALE;
                return p;
            }
        };
        if estimates.is_empty() {
            return none("the verdict's pose is not a rigid transform");
        }
        // One voxel pass over the frame for every detection.
        let mut best: Option<(u32, Estimate, PlanOutcome)> = None;
        // The screens before Monte Carlo do not look at the clock, so a detection is started
        // only if one as long as the last still ends within the budget.
        let mut last = Duration::ZERO;
        for (i, _, est) in &estimates {
            let t_det = Instant::now();
            if t_det + last > deadline {
                break;
            }
            let scene = PlanScene::around(voxels, &pr.model, est).with_bin(&self.cfg.bin);
            let out = crate::plan_pick(
                &pr.model,
                &pr.grasps,
                &self.gripper,
                &scene,
                est,
                &self.prm,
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
            Some((i, est, out)) => plan_message(
                v,
                start_ns,
                out,
                self.planner_id,
                self.generation,
                *i,
                Some(est),
            ),
            None => none("the budget ran out before any detection was planned"),
        }
    }

    /// A part that cannot be prepared has no plan (said once at error level).
    fn refuse(&mut self, v: &Verdict, _why: Option<&str>, start_ns: u64) -> Plan {
        self.no_plan(v, start_ns)
    }
}

/// The stage loop (the cycle-stage skeleton of `runtime::stage`); runs until SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell, generation: u64) -> Result<u64, PlannerStartError> {
    let mut st = PlannerStage {
        cfg,
        gripper: cfg.gripper.gripper(),
        synth: SynthesisParams {
            friction: cfg.gripper.friction,
            ..Default::default()
        },
        prm: params_for(cfg),
        planner_id: std::process::id(),
        generation,
        budget: Duration::from_secs_f64(cfg.planner.budget_ms * 1e-3),
    };
    tracing::info!(generation, planner_id = st.planner_id, "planner ready");
    let done = runtime::stage::run(
        &mut st,
        cell,
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?;
    tracing::info!(cycles = done, "planner stopped");
    Ok(done)
}

/// Frames (as voxels) kept for cycles whose verdict is still to come.
const FRAMES_KEPT: usize = 8;

/// `sample` thinned to 2 mm voxels without its mixed pixels.
/// With what the camera saw too if `prm` checks the trials against it.
fn voxels_of(
    sample: &runtime::CloudSample,
    mixed_deg: f64,
    prm: &PlannerParams,
) -> crate::FrameVoxels {
    let h = sample.user_header();
    let cloud = sample.payload();
    let geometry =
        crate::FrameGeometry::of_frame(cloud.len(), h.width, h.height, &h.base_from_camera);
    crate::FrameVoxels::without_mixed_pixels(cloud, geometry.as_ref(), mixed_deg, 0.002)
        .with_sight(prm, || crate::FrameSight::of_frame(h, cloud))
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

#[cfg(test)]
mod tests {
    use super::*;
    use runtime::stage::CycleStage;
    use shared_types::{Detection, Name32};

    /// A verdict whose frame the planner no longer has is shed, not "no plan": the supervisor
    /// randomizes the bin on "no plan" for a well-located part, and there was nothing wrong
    /// with the part — the camera had streamed on (seen in the soak: 74 randomizes in 4 minutes,
    /// every one of them this).
    #[test]
    fn a_verdict_whose_frame_is_gone_sheds_the_cycle_instead_of_asking_for_a_randomize() {
        let cfg = CellConfig::embedded().unwrap();
        let mut st = PlannerStage {
            cfg: &cfg,
            gripper: cfg.gripper.gripper(),
            synth: SynthesisParams::default(),
            prm: params_for(&cfg),
            planner_id: 1,
            generation: 1,
            budget: Duration::from_millis(300),
        };
        let part = hw::part::PartModel::load(&cfg.parts_dir(), "shaft").unwrap();
        let mut pr = Prepared {
            model: Model::new(&part, 0.002).unwrap(),
            grasps: Vec::new(),
        };
        let v = Verdict {
            stamp: StageStamp {
                cycle_id: 7,
                capture_ns: 1,
                start_ns: 2,
                end_ns: 3,
            },
            part: Name32::new("shaft"),
            verdict: verdict::ACCEPT,
            reason: reason::NONE,
            detection: Detection::default(),
            dissimilarity: 0.0,
            sigma_position_m: 0.001,
            sigma_rotation_rad: 0.01,
            judged: 1,
            accepted: 1,
            probability: 0.99,
            accepted_mask: 1,
            reserved: 0,
        };
        let p = st.answer(&v, None, None, &mut pr, 4);
        assert_eq!(p.reason, reason::SHED_STALE, "{}", reason::name(p.reason));
        assert_eq!(p.stamp.cycle_id, 7);
        assert_eq!(p.waypoint_count, 0);
    }
}
