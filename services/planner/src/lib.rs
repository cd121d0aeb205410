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
pub mod plan;
pub mod sight;
pub mod stage;
pub mod truth;

pub use domain::gripper::Gripper;
pub use evaluate::{Evaluation, FrameVoxels, PART_REMOVAL_M, PlanScene, evaluate, part_removal_m};
pub use grasp::{Grasp, SynthesisParams, force_closure, synthesize};
pub use hw::cloud_filter::FrameGeometry;
pub use plan::{CandidatePlan, PlanWaypoint, candidate_plans};
pub use sight::FrameSight;

use domain::model::Model;
use nalgebra::Isometry3;
use rand::SeedableRng;
use std::time::Instant;

/// Which slot of [`PlanOutcome::why`] an evaluation counts in.
fn why_slot(e: &Evaluation) -> usize {
    if e.blocked_at.is_some() {
        0
    } else if e.failures.iter().sum::<usize>() == 0 {
        4
    } else {
        // The phase that failed most.
        1 + (0..3).max_by_key(|&k| e.failures[k]).unwrap_or(0)
    }
}

fn why_text(w: &[usize; 5]) -> String {
    let names = [
        "gripper meets the pile whatever the pose",
        "approach (gripper against the part)",
        "grasp (part off the pads)",
        "extraction (carried part against the pile)",
        "none",
    ];
    let v: Vec<String> = w
        .iter()
        .zip(names)
        .filter(|(n, _)| **n > 0)
        .map(|(n, s)| format!("{n} × {s}"))
        .collect();
    v.join(", ")
}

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
    /// Approach with the fingers fully open (the paper's choice: a position error then does not
    /// put a finger on the part), else the grasp width plus `open_margin_m` on each side.
    pub wide_approach: bool,
    /// Drop a plan as soon as its failures make τ_s unreachable (trials run in batches of
    /// [`evaluate::BATCH`], so the result does not depend on the thread split).
    pub sequential: bool,
    /// Grasps screened for clearance before any Monte Carlo (in quality order).
    pub screened: usize,
    /// A trial pose is ruled out by the frame (and drawn again) when more than this share of
    /// the model's surface facing the camera lies where the camera saw farther ([`sight`]);
    /// 1 (the default) turns the check off. 0.08 is the matcher's limit for a posture
    /// (`MatcherParams::max_seen_through`), for the same question. Off by default: with it,
    /// plans at σ 3 mm are released several times as often, but fewer of them singulate
    /// (BENCHMARKS.md, plan-truth 2026-12-21).
    pub max_seen_through: f64,
    /// Nothing is planned for an estimate when more than this share of the model's surface
    /// facing the camera at the estimated pose lies where the camera saw farther ([`sight`]):
    /// the frame contradicts the estimate beyond what its σ explains, and trials drawn around
    /// it describe where the part is not. 1 (the default) turns the check off: at 0.3 it stopped
    /// 6 of 9 released failures of one bench sample but half the σ 3 mm releases with them, and
    /// on cases nothing was chosen on the planner was at 99.7 % without it (BENCHMARKS.md,
    /// plan-truth 2026-12-24).
    pub max_estimate_seen_through: f64,
}

impl PlannerParams {
    /// True if the trials are checked against the frame ([`sight`]).
    pub fn checks_sight(&self) -> bool {
        self.max_seen_through < 1.0
    }

    /// True if the frame's sight is used at all (the trials or the estimate are checked against
    /// it): only then is it worth its pass over every pixel.
    pub fn needs_sight(&self) -> bool {
        self.checks_sight() || self.max_estimate_seen_through < 1.0
    }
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
            wide_approach: false,
            sequential: true,
            screened: 400,
            max_seen_through: 1.0,
            max_estimate_seen_through: 1.0,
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
    /// Plans by what ended them: gripper blocked by the pile whatever the pose, approach,
    /// grasp (the part off the pads), extraction, or none (reached τ_s).
    pub why: [usize; 5],
    /// The deadline cut the search short.
    pub truncated: bool,
    /// Seconds spent.
    pub time_s: f64,
}

/// Offset of the trial streams of confirmation runs (no plan index comes near it).
const CONFIRM_STREAM: u64 = 1 << 32;

/// The trial stream of the report of a best plan not released (beyond every confirmation).
const REPORT_STREAM: u64 = 1 << 33;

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
        why: [0; 5],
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
    if let Some(share) = scene.estimate_seen_through(model, estimate, prm) {
        out.explanation = format!(
            "the frame contradicts the estimate: {:.0} % of the part's surface facing the camera lies where the camera saw past it (limit {:.0} %, planner.max-estimate-seen-through), so trials around it would describe where the part is not; a better pose is needed",
            share * 1e2,
            prm.max_estimate_seen_through * 1e2
        );
        out.time_s = t0.elapsed().as_secs_f64();
        return out;
    }
    // Cheap geometric screens before any Monte Carlo: of the reachable grasps (approach within
    // the tilt cone), those whose finger tips at the grasp pose, or whose gripper at the
    // pre-grasp pose, come closer to the pile than the clearance cannot work whatever the part's
    // pose. The rest are ranked by how much room they leave to the pile (capped), then by
    // quality, so the candidates do not all share one blocked approach. The bin's floor and
    // walls are only a screen, not a rank: they are where the configuration says, so a finger
    // 4 mm over the floor is as sure of its clearance as one 12 mm over it, while the pile's
    // points are a noisy, partial picture.
    let room_cap = 0.012;
    // Each grasp at the first screened depth that clears: the pad centred on the contacts
    // where it can be, nearer the finger tips only where it must be (a part lying low). Ranking
    // by the room the tips gain there instead cost shipped parts released plans (plan-truth,
    // σ 1 mm: 23 → 20 of 23 admitting cases): a hold near the tips tolerates less error.
    let room_at = |g: &Grasp, depth: f64| -> Option<f64> {
        let grasp = plan::grasp_pose(g, gripper, &estimate.base_from_part, depth);
        let open = plan::approach_opening(g, gripper, prm);
        // The finger tips (the pads), the part of the gripper that reaches deepest.
        let [_, f1, f2] = gripper.boxes(open);
        let (tips, tips_bin) = [f1, f2]
            .iter()
            .map(|f| {
                let mut tip = *f;
                tip.half.z = gripper.pad_length_m / 2.0;
                tip.tool_from_box.translation.z = 0.0;
                (
                    scene.pile_box_clearance(&tip, &grasp, room_cap),
                    scene.bin_box_clearance(&tip, &grasp, room_cap),
                )
            })
            .fold((f64::INFINITY, f64::INFINITY), |a, b| {
                (a.0.min(b.0), a.1.min(b.1))
            });
        if tips.min(tips_bin) < prm.clearance_m {
            return None;
        }
        let z = grasp.rotation * nalgebra::Vector3::z();
        let pre = Isometry3::from_parts(
            nalgebra::Translation3::from(grasp.translation.vector - z * prm.pre_grasp_m),
            grasp.rotation,
        );
        let whole = gripper
            .boxes(open)
            .iter()
            .map(|b| scene.pile_box_clearance(b, &pre, room_cap))
            .fold(f64::INFINITY, f64::min);
        let whole_bin = gripper
            .boxes(open)
            .iter()
            .map(|b| scene.bin_box_clearance(b, &pre, room_cap))
            .fold(f64::INFINITY, f64::min);
        (whole.min(whole_bin) >= prm.clearance_m).then_some(tips.min(whole).min(room_cap))
    };
    let reachable: Vec<&Grasp> = grasps
        .iter()
        .filter(|g| plan::reachable(g, gripper, &estimate.base_from_part, prm))
        .take(prm.screened.max(1))
        .collect();
    let at_default: Vec<(f64, f64, Grasp)> = reachable
        .iter()
        .filter_map(|g| room_at(g, plan::GRASP_DEPTHS[0]).map(|r| (r, plan::GRASP_DEPTHS[0], **g)))
        .collect();
    // The deeper holds only when no grasp clears at the default depth: screening every grasp
    // at every depth made planning 30–80 % slower (plan-truth) and, on a loaded machine, ran
    // the 300 ms budget out before the Monte Carlo.
    let mut ranked: Vec<(f64, f64, Grasp)> = if at_default.is_empty() {
        reachable
            .iter()
            .filter_map(|g| {
                plan::GRASP_DEPTHS[1..]
                    .iter()
                    .find_map(|&depth| room_at(g, depth).map(|room| (room, depth, **g)))
            })
            .collect()
    } else {
        at_default
    };
    // Grasps held at the default depth first, then most room (in 2 mm steps, so quality
    // still orders grasps of about equal room).
    ranked.sort_by(|a, b| {
        let (ra, rb) = ((a.0 / 0.002).floor(), (b.0 / 0.002).floor());
        a.1.total_cmp(&b.1)
            .then(rb.total_cmp(&ra))
            .then(b.2.quality.total_cmp(&a.2.quality))
    });
    // Distinct grasps: not the same contacts approached from nearly the same direction.
    let mut chosen: Vec<(Grasp, f64)> = Vec::new();
    for (_, depth, g) in &ranked {
        if chosen.len() >= prm.candidates.max(1) {
            break;
        }
        let same = chosen.iter().any(|(c, _)| {
            let dc = (c.contacts[0] - g.contacts[0])
                .norm()
                .min((c.contacts[0] - g.contacts[1]).norm());
            let za = c.part_from_tool.rotation * nalgebra::Vector3::z();
            let zb = g.part_from_tool.rotation * nalgebra::Vector3::z();
            dc < 0.006 && za.angle(&zb) < 20f64.to_radians()
        });
        if !same {
            chosen.push((*g, *depth));
        }
    }
    tracing::debug!(
        screened = ranked.len(),
        chosen = chosen.len(),
        ms = t0.elapsed().as_secs_f64() * 1e3,
        "grasps screened"
    );
    if chosen.is_empty() {
        let any = grasps
            .iter()
            .any(|g| plan::reachable(g, gripper, &estimate.base_from_part, prm));
        out.explanation = if any {
            format!(
                "every grasp of '{}' within {:.0}° of straight down meets the pile at the grasp or pre-grasp (clearance < {:.0} mm) whatever the part's pose",
                model.name,
                prm.max_tilt_rad.to_degrees(),
                prm.clearance_m * 1e3
            )
        } else {
            format!(
                "no reachable grasp: none of the {} grasps of '{}' can be approached within {:.0}° of straight down at this pose",
                grasps.len(),
                model.name,
                prm.max_tilt_rad.to_degrees()
            )
        };
        out.time_s = t0.elapsed().as_secs_f64();
        return out;
    }
    // Each grasp leaves straight up, back along its approach, and away from its neighbours.
    let away = scene.away_from_neighbours(&estimate.base_from_part, model.radius + 0.03);
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(prm.seed ^ 0x5eed_91a7);
    let mut k = 0u64;
    'search: for (g, depth) in &chosen {
        let mut ways = vec![plan::Extraction::Up, plan::Extraction::Back];
        if let Some(a) = away {
            ways.push(plan::Extraction::Away(a));
        }
        for way in ways {
            if deadline.is_some_and(|d| Instant::now() > d) {
                out.truncated = true;
                break 'search;
            }
            let c = plan::build_plan(
                g,
                gripper,
                &estimate.base_from_part,
                *depth,
                way,
                prm,
                &mut rng,
            );
            let e = evaluate(&c, scene, model, gripper, estimate, prm, k);
            k += 1;
            out.plans_evaluated += 1;
            out.trials_run += e.trials;
            out.why[why_slot(&e)] += 1;
            let mut e = e;
            // Anytime: release the first plan that reaches τ_s, after a confirmation on fresh
            // trials: the best of many plans judged on one sample each is over-rated by that
            // sample (the winner's curse), the confirmation is not.
            let mut confirmed = false;
            if e.trials >= prm.trials && 1.0 - e.p_fail >= prm.success_threshold {
                let again = evaluate(&c, scene, model, gripper, estimate, prm, k + CONFIRM_STREAM);
                out.trials_run += again.trials;
                confirmed =
                    again.trials >= prm.trials && 1.0 - again.p_fail >= prm.success_threshold;
                e = again;
            }
            let better = out.best.as_ref().is_none_or(|(_, b)| e.p_fail < b.p_fail);
            if better || confirmed {
                out.best = Some((c, e));
            }
            if confirmed {
                break 'search;
            }
        }
    }
    // Only a confirmed plan (full trials on the confirmation stream) gets here above τ_s.
    let released = out
        .best
        .as_ref()
        .is_some_and(|(_, e)| e.trials >= prm.trials && 1.0 - e.p_fail >= prm.success_threshold);
    // A best plan not released is reported by fresh full trials, within the budget: judged on
    // the sample it was chosen by (the winner's curse), or on the few trials the sequential
    // stop left it, its chances read higher or coarser than they are, and the explanation and
    // `cellbench plan-truth`'s calibration read them. It stays unreleased whatever they say: a
    // second chance at τ_s would be a selection on noise again.
    if !released
        && deadline.is_none_or(|d| Instant::now() <= d)
        && let Some((c, e)) = out.best.as_mut().filter(|(_, e)| e.blocked_at.is_none())
    {
        let full = PlannerParams {
            sequential: false,
            ..*prm
        };
        let again = evaluate(c, scene, model, gripper, estimate, &full, REPORT_STREAM);
        out.trials_run += again.trials;
        *e = again;
    }
    if let Some((p, e)) = &out.best {
        out.released = released;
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
                "best of {} plans succeeds in {:.1} % of {} trials (needs {:.1} %); failures: approach {}, grasp {}, extraction {}{blocked}; what killed the {} plans: {}",
                out.plans_evaluated,
                100.0 * (1.0 - e.p_fail),
                e.trials,
                100.0 * prm.success_threshold,
                e.failures[0],
                e.failures[1],
                e.failures[2],
                out.plans_evaluated,
                why_text(&out.why)
            );
        }
    } else {
        out.explanation = "the budget ran out before any plan was evaluated".into();
    }
    out.time_s = t0.elapsed().as_secs_f64();
    out
}
