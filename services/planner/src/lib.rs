//! The singulation planner (Kaipa et al. §5): plans to pick a detected part under its pose
//! uncertainty, evaluated by Monte-Carlo simulation.
//!
//! Offline, antipodal grasps are synthesised on the part's mesh with a friction-cone
//! force-closure quality (`grasp`). Online, candidate plans are built from four key postures —
//! initial approach at a safe height, pre-grasp near the estimated part, grasp, extraction to the
//! safe height — with linearly interpolated waypoints (`plan`), and each is evaluated by trials
//! that perturb the part's pose by N(0, σ) and apply the paper's phase rules (`evaluate`). The
//! plan with the lowest failure probability P_f = m / n wins; it is released only if 1 − P_f ≥
//! τ_s. Trials run in parallel with one seeded generator per trial, so a seed fixes the result
//! whatever the number of threads.

pub mod cache;
pub mod evaluate;
pub mod grasp;
pub mod gripper;
pub mod plan;
pub mod stage;
pub mod truth;

pub use evaluate::{Evaluation, PlanScene, evaluate};
pub use grasp::{Grasp, SynthesisParams, force_closure, synthesize};
pub use gripper::Gripper;
pub use plan::{CandidatePlan, PlanWaypoint, candidate_plans};

use matcher::model::Model;
use nalgebra::Isometry3;
use std::time::Instant;

/// Planner settings.
#[derive(Debug, Clone, Copy)]
pub struct PlannerParams {
    /// Monte-Carlo trials per candidate plan.
    pub trials: usize,
    /// A plan is released only if its success probability is at least this (τ_s).
    pub success_threshold: f64,
    /// A clearance below this is a collision, metres.
    pub clearance_m: f64,
    /// Height of the initial approach and of the extraction's end above the bin floor, metres.
    pub safe_height_m: f64,
    /// Nominal pre-grasp distance back along the approach axis, metres.
    pub pre_grasp_m: f64,
    /// Opening before closing: the grasp width plus this on each side (capped), metres.
    pub open_margin_m: f64,
    /// Steepest approach allowed, from straight down, radians.
    pub max_tilt_rad: f64,
    /// Candidate plans generated (anytime: fewer if the budget runs out).
    pub candidates: usize,
    /// Waypoints from the initial approach to the pre-grasp, from the pre-grasp to the grasp,
    /// and of the extraction.
    pub steps: [usize; 3],
    /// Seed of the plan sampling and of the trials.
    pub seed: u64,
    /// Worker threads for the trials.
    pub threads: usize,
}

impl Default for PlannerParams {
    fn default() -> Self {
        Self {
            trials: 100,
            success_threshold: 0.99,
            clearance_m: 0.003,
            safe_height_m: 0.15,
            pre_grasp_m: 0.03,
            open_margin_m: 0.01,
            max_tilt_rad: 50f64.to_radians(),
            candidates: 12,
            steps: [6, 4, 8],
            seed: 1,
            threads: 2,
        }
    }
}

/// The pose estimate to plan for and its uncertainty (1 σ per axis).
#[derive(Debug, Clone, Copy)]
pub struct Estimate {
    /// Estimated pose of the part, base frame.
    pub base_from_part: Isometry3<f64>,
    /// Position σ, metres.
    pub sigma_position_m: f64,
    /// Orientation σ, radians.
    pub sigma_rotation_rad: f64,
}

/// What the planner decided.
#[derive(Debug, Clone)]
pub struct PlanOutcome {
    /// The best plan found and its evaluation.
    pub best: Option<(CandidatePlan, Evaluation)>,
    /// 1 − P_f of the best ≥ τ_s.
    pub released: bool,
    /// Candidate plans evaluated.
    pub plans_evaluated: usize,
    /// Trials run over all plans.
    pub trials_run: usize,
    /// Why nothing was released, for people (empty when released).
    pub explanation: String,
    /// The deadline cut the search short.
    pub truncated: bool,
    /// Seconds spent.
    pub time_s: f64,
}

/// Plans a pick of `model` at `estimate` among the bin points of `scene`, stopping at
/// `deadline` with the best plan so far.
pub fn plan_pick(
    model: &Model,
    grasps: &[Grasp],
    gripper: &Gripper,
    scene: &PlanScene,
    estimate: &Estimate,
    prm: &PlannerParams,
    deadline: Option<Instant>,
) -> PlanOutcome {
    let t0 = Instant::now();
    let mut out = PlanOutcome {
        best: None,
        released: false,
        plans_evaluated: 0,
        trials_run: 0,
        explanation: String::new(),
        truncated: false,
        time_s: 0.0,
    };
    let bad_sigma = !(estimate.sigma_position_m.is_finite()
        && estimate.sigma_rotation_rad.is_finite()
        && estimate.sigma_position_m >= 0.0
        && estimate.sigma_rotation_rad >= 0.0);
    if bad_sigma {
        out.explanation = format!(
            "the pose uncertainty is not usable (σ = {} m, {} rad)",
            estimate.sigma_position_m, estimate.sigma_rotation_rad
        );
        return out;
    }
    // Grasps whose fingers, open at the grasp pose, already meet the bin cannot work whatever the
    // other key postures are: screen them out cheaply (in quality order, until there are enough)
    // so the candidates are not all spent on one blocked family.
    let usable: Vec<Grasp> = grasps
        .iter()
        .filter(|g| {
            let z = (estimate.base_from_part * g.part_from_tool).rotation * nalgebra::Vector3::z();
            z.z <= -prm.max_tilt_rad.cos()
        })
        .take(600)
        .filter(|g| {
            let nominal = estimate.base_from_part * g.part_from_tool;
            let z = nominal.rotation * nalgebra::Vector3::z();
            let pose = nalgebra::Isometry3::from_parts(
                nalgebra::Translation3::from(
                    nominal.translation.vector - z * 0.15 * gripper.pad_length_m,
                ),
                nominal.rotation,
            );
            let open = (g.width_m + 2.0 * prm.open_margin_m).min(gripper.max_opening_m);
            // Only the finger tips (the pads), the part of the gripper that reaches deepest into
            // the pile: a cheap screen; the candidates are then evaluated in full.
            let [_, f1, f2] = gripper.boxes(open);
            [f1, f2].iter().all(|f| {
                let mut tip = *f;
                tip.half.z = gripper.pad_length_m / 2.0;
                tip.tool_from_box.translation.z = 0.0;
                scene.box_clearance(&tip, &pose, prm.clearance_m) >= prm.clearance_m
            })
        })
        .take(2 * prm.candidates.max(1))
        .copied()
        .collect();
    let pool = if usable.is_empty() {
        grasps
    } else {
        &usable[..]
    };
    tracing::debug!(
        usable = usable.len(),
        ms = t0.elapsed().as_secs_f64() * 1e3,
        "grasps screened"
    );
    let cands = candidate_plans(pool, gripper, &estimate.base_from_part, prm);
    if cands.is_empty() {
        out.explanation = format!(
            "no reachable grasp: none of the {} grasps of '{}' can be approached within {:.0}° of straight down at this pose",
            grasps.len(),
            model.name,
            prm.max_tilt_rad.to_degrees()
        );
        out.time_s = t0.elapsed().as_secs_f64();
        return out;
    }
    for (k, c) in cands.into_iter().enumerate() {
        if deadline.is_some_and(|d| Instant::now() > d) {
            out.truncated = true;
            break;
        }
        let e = evaluate(&c, scene, model, gripper, estimate, prm, k as u64);
        out.plans_evaluated += 1;
        out.trials_run += e.trials;
        let better = out.best.as_ref().is_none_or(|(_, b)| e.p_fail < b.p_fail);
        if better {
            out.best = Some((c, e));
        }
        if out.best.as_ref().is_some_and(|(_, b)| b.p_fail == 0.0) {
            break; // nothing beats a plan that never failed
        }
    }
    if let Some((p, e)) = &out.best {
        out.released = 1.0 - e.p_fail >= prm.success_threshold;
        if !out.released {
            let blocked = e.blocked_at.map_or(String::new(), |i| {
                let w = &p.waypoints[i];
                format!(
                    "; the gripper meets the bin at waypoint {} of {} ({} mm above the floor, clearance {:.1} mm) whatever the part's pose",
                    i + 1,
                    p.waypoints.len(),
                    (w.base_from_tool.translation.vector.z * 1e3).round(),
                    e.bin_clearance_m[i] * 1e3
                )
            });
            out.explanation = format!(
                "best of {} plans succeeds in {:.1} % of {} trials (needs {:.1} %); failures: approach {}, grasp {}, extraction {}{blocked}",
                out.plans_evaluated,
                100.0 * (1.0 - e.p_fail),
                e.trials,
                100.0 * prm.success_threshold,
                e.failures[0],
                e.failures[1],
                e.failures[2]
            );
        }
    } else {
        out.explanation = "the budget ran out before any plan was evaluated".into();
    }
    out.time_s = t0.elapsed().as_secs_f64();
    out
}
