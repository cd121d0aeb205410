//! Candidate plans (§5.1, §5.1.2): four key postures with linearly interpolated waypoints; the
//! orientation is the grasp's throughout (fixed within every phase).

use crate::PlannerParams;
use crate::grasp::Grasp;
use domain::gripper::Gripper;
use nalgebra::{Isometry3, Translation3, Vector3};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use shared_types::phase;

/// One waypoint of a candidate plan.
#[derive(Debug, Clone, Copy)]
pub struct PlanWaypoint {
    /// Tool pose, base frame.
    pub base_from_tool: Isometry3<f64>,
    /// One of `shared_types::phase`.
    pub phase: u32,
    /// Finger opening, metres.
    pub opening_m: f64,
}

/// Where the extraction goes after the grasp (§5.1: the extraction posture).
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Extraction {
    /// Straight up (within 10 mm sideways) to the safe height.
    Up,
    /// Back out along the approach axis until the safe height.
    Back,
    /// Up and away (45°) along this horizontal unit direction, then to the safe height: away
    /// from the neighbours the part lies under or against.
    Away([f64; 2]),
}

/// A candidate plan.
#[derive(Debug, Clone)]
pub struct CandidatePlan {
    /// The grasp it executes.
    pub grasp: Grasp,
    /// Tool pose at grasp for the estimated part pose.
    pub base_from_grasp: Isometry3<f64>,
    /// Opening during approach.
    pub open_m: f64,
    /// How it leaves the bin.
    pub extraction: Extraction,
    /// Waypoints in order.
    pub waypoints: Vec<PlanWaypoint>,
}

fn lerp(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(a.translation.vector.lerp(&b.translation.vector, t)),
        a.rotation,
    )
}

/// The finger opening while approaching `g`: the gripper's full opening (as the paper does, so
/// a position error does not put a finger on the part), or the grasp width plus a margin.
pub fn approach_opening(g: &Grasp, gripper: &Gripper, prm: &PlannerParams) -> f64 {
    if prm.wide_approach {
        gripper.max_opening_m
    } else {
        (g.width_m + 2.0 * prm.open_margin_m).min(gripper.max_opening_m)
    }
}

/// The tool pose at grasp for `g` on the part at `base_from_part`, held `depth_frac` pad lengths
/// back from the contacts (nearer the finger tips keeps them off what the part rests on).
pub fn grasp_pose(
    g: &Grasp,
    gripper: &Gripper,
    base_from_part: &Isometry3<f64>,
    depth_frac: f64,
) -> Isometry3<f64> {
    let nominal = base_from_part * g.part_from_tool;
    let z = nominal.rotation * Vector3::z();
    Isometry3::from_parts(
        Translation3::from(nominal.translation.vector - z * gripper.pad_length_m * depth_frac),
        nominal.rotation,
    )
}

/// The grasp depths the planner screens, in pad lengths back from the contacts: the pad centred
/// on them (within ± 0.15), then nearer the finger tips, which keeps the tips off what a low,
/// thin part rests on (a plate lying on the floor is pinched by its upper edge). The deepest
/// leaves the contacts 0.1 pad lengths inside the pad's end.
pub const GRASP_DEPTHS: [f64; 3] = [0.15, 0.28, 0.4];

/// The range a plan's grasp depth is drawn from, for the screened depth `depth`: ± 0.15 about
/// the first (the default), else from it to 0.12 nearer the tips, never past the deepest.
pub fn depth_range(depth: f64) -> (f64, f64) {
    let deepest = GRASP_DEPTHS[GRASP_DEPTHS.len() - 1];
    if depth <= GRASP_DEPTHS[0] {
        ((depth - 0.15).max(0.0), depth + 0.15)
    } else {
        (depth.min(deepest), (depth + 0.12).min(deepest))
    }
}

/// One candidate plan for grasp `g` held at about `depth` pad lengths back from the contacts
/// (drawn from [`depth_range`]) and leaving by `extraction`, its other free key postures drawn
/// from `rng` (pre-grasp 0.6–1.4 × nominal, initial approach within 30 mm sideways above the
/// pre-grasp).
pub fn build_plan(
    g: &Grasp,
    gripper: &Gripper,
    base_from_part: &Isometry3<f64>,
    depth: f64,
    extraction: Extraction,
    prm: &PlannerParams,
    rng: &mut Xoshiro256PlusPlus,
) -> CandidatePlan {
    let (lo, hi) = depth_range(depth);
    let depth = if hi > lo {
        rng.random_range(lo..hi)
    } else {
        lo
    };
    let grasp = grasp_pose(g, gripper, base_from_part, depth);
    let z = grasp.rotation * Vector3::z();
    let open = approach_opening(g, gripper, prm);
    let d = prm.pre_grasp_m * rng.random_range(0.6..1.4);
    let pre = Isometry3::from_parts(
        Translation3::from(grasp.translation.vector - z * d),
        grasp.rotation,
    );
    let (r, a): (f64, f64) = (
        0.03 * rng.random::<f64>().sqrt(),
        rng.random_range(0.0..std::f64::consts::TAU),
    );
    let mut initial = pre;
    initial.translation.vector += Vector3::new(r * a.cos(), r * a.sin(), 0.0);
    initial.translation.vector.z = prm.safe_height_m.max(pre.translation.vector.z);
    let g0 = grasp.translation.vector;
    let rise = (prm.safe_height_m.max(g0.z + 0.05) - g0.z).max(0.01);
    let lift_t = match extraction {
        Extraction::Up => {
            let (r, a): (f64, f64) = (
                0.01 * rng.random::<f64>().sqrt(),
                rng.random_range(0.0..std::f64::consts::TAU),
            );
            g0 + Vector3::new(r * a.cos(), r * a.sin(), rise)
        }
        Extraction::Back => {
            // −z points back up the approach; follow it until the safe height.
            let up = -z;
            if up.z > 0.2 {
                g0 + up * (rise / up.z)
            } else {
                g0 + Vector3::new(0.0, 0.0, rise)
            }
        }
        Extraction::Away([x, y]) => g0 + Vector3::new(x * rise, y * rise, rise),
    };
    let lift = Isometry3::from_parts(Translation3::from(lift_t), grasp.rotation);
    let [s1, s2, s3] = prm.steps.map(|s| s.max(1));
    let mut w = Vec::with_capacity(s1 + s2 + s3 + 2);
    for i in 0..s1 {
        w.push(PlanWaypoint {
            base_from_tool: lerp(&initial, &pre, i as f64 / s1 as f64),
            phase: phase::APPROACH,
            opening_m: open,
        });
    }
    for i in 0..=s2 {
        w.push(PlanWaypoint {
            base_from_tool: lerp(&pre, &grasp, i as f64 / s2 as f64),
            phase: phase::APPROACH,
            opening_m: open,
        });
    }
    w.push(PlanWaypoint {
        base_from_tool: grasp,
        phase: phase::GRASP,
        opening_m: g.width_m,
    });
    for i in 1..=s3 {
        w.push(PlanWaypoint {
            base_from_tool: lerp(&grasp, &lift, i as f64 / s3 as f64),
            phase: phase::EXTRACTION,
            opening_m: g.width_m,
        });
    }
    CandidatePlan {
        grasp: *g,
        base_from_grasp: grasp,
        open_m: open,
        extraction,
        waypoints: w,
    }
}

/// True if grasp `g` can be approached within `prm.max_tilt_rad` of straight down at
/// `base_from_part` and fits the gripper.
pub fn reachable(
    g: &Grasp,
    gripper: &Gripper,
    base_from_part: &Isometry3<f64>,
    prm: &PlannerParams,
) -> bool {
    let z = (base_from_part * g.part_from_tool).rotation * Vector3::z();
    z.z <= -prm.max_tilt_rad.cos() && g.width_m < gripper.max_opening_m
}

/// Candidate plans for the part at `base_from_part`: grasps in the given order that are
/// reachable, each leaving straight up, with their key postures drawn from the seed, until
/// `candidates` plans (grasps are reused round-robin if there are fewer).
pub fn candidate_plans(
    grasps: &[Grasp],
    gripper: &Gripper,
    base_from_part: &Isometry3<f64>,
    prm: &PlannerParams,
) -> Vec<CandidatePlan> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(prm.seed ^ 0x5eed_91a7);
    let ok: Vec<&Grasp> = grasps
        .iter()
        .filter(|g| reachable(g, gripper, base_from_part, prm))
        .collect();
    if ok.is_empty() {
        return Vec::new();
    }
    (0..prm.candidates.max(1))
        .map(|k| {
            build_plan(
                ok[k % ok.len()],
                gripper,
                base_from_part,
                GRASP_DEPTHS[0],
                Extraction::Up,
                prm,
                &mut rng,
            )
        })
        .collect()
}
