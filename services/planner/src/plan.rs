//! Candidate plans (§5.1, §5.1.2): four key postures with linearly interpolated waypoints; the
//! orientation is the grasp's throughout (fixed within every phase).

use crate::PlannerParams;
use crate::grasp::Grasp;
use crate::gripper::Gripper;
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

/// A candidate plan.
#[derive(Debug, Clone)]
pub struct CandidatePlan {
    /// The grasp it executes.
    pub grasp: Grasp,
    /// Tool pose at grasp for the estimated part pose.
    pub base_from_grasp: Isometry3<f64>,
    /// Opening during approach.
    pub open_m: f64,
    /// Waypoints in order.
    pub waypoints: Vec<PlanWaypoint>,
}

fn lerp(a: &Isometry3<f64>, b: &Isometry3<f64>, t: f64) -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::from(a.translation.vector.lerp(&b.translation.vector, t)),
        a.rotation,
    )
}

/// Candidate plans for the part at `base_from_part`: grasps in quality order whose approach is
/// within `max_tilt` of straight down, each with its key postures sampled (grasp depth 0–0.3
/// pad lengths back from the contacts, pre-grasp distance 0.6–1.4 × nominal, initial approach
/// within 30 mm sideways of above the pre-grasp, extraction end within 10 mm sideways of
/// straight up) from the seed, until `candidates` plans.
pub fn candidate_plans(
    grasps: &[Grasp],
    gripper: &Gripper,
    base_from_part: &Isometry3<f64>,
    prm: &PlannerParams,
) -> Vec<CandidatePlan> {
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(prm.seed ^ 0x5eed_91a7);
    let reachable: Vec<&Grasp> = grasps
        .iter()
        .filter(|g| {
            let z = (base_from_part * g.part_from_tool).rotation * Vector3::z();
            z.z <= -prm.max_tilt_rad.cos() && g.width_m < gripper.max_opening_m
        })
        .collect();
    let mut out = Vec::new();
    if reachable.is_empty() {
        return out;
    }
    let mut k = 0usize;
    while out.len() < prm.candidates.max(1) {
        let g = reachable[k % reachable.len()];
        k += 1;
        let nominal = base_from_part * g.part_from_tool;
        let z = nominal.rotation * Vector3::z();
        // Grasp depth: the pads may hold the part anywhere along their length, and holding it
        // nearer the tips keeps them off what the part rests on; drawn in [0, 0.3] pad, which
        // keeps the contacts at least a fifth of the pad from its edge.
        let depth = gripper.pad_length_m * rng.random_range(0.0..0.3);
        let grasp_pose = Isometry3::from_parts(
            Translation3::from(nominal.translation.vector - z * depth),
            nominal.rotation,
        );
        let open = (g.width_m + 2.0 * prm.open_margin_m).min(gripper.max_opening_m);
        let d = prm.pre_grasp_m * rng.random_range(0.6..1.4);
        let pre = Isometry3::from_parts(
            Translation3::from(grasp_pose.translation.vector - z * d),
            grasp_pose.rotation,
        );
        let (r, a): (f64, f64) = (
            0.03 * rng.random::<f64>().sqrt(),
            rng.random_range(0.0..std::f64::consts::TAU),
        );
        let mut initial = pre;
        initial.translation.vector += Vector3::new(r * a.cos(), r * a.sin(), 0.0);
        initial.translation.vector.z = prm.safe_height_m.max(pre.translation.vector.z);
        let (r, a): (f64, f64) = (
            0.01 * rng.random::<f64>().sqrt(),
            rng.random_range(0.0..std::f64::consts::TAU),
        );
        let mut lift = grasp_pose;
        lift.translation.vector += Vector3::new(r * a.cos(), r * a.sin(), 0.0);
        lift.translation.vector.z = prm
            .safe_height_m
            .max(grasp_pose.translation.vector.z + 0.05);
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
                base_from_tool: lerp(&pre, &grasp_pose, i as f64 / s2 as f64),
                phase: phase::APPROACH,
                opening_m: open,
            });
        }
        w.push(PlanWaypoint {
            base_from_tool: grasp_pose,
            phase: phase::GRASP,
            opening_m: g.width_m,
        });
        for i in 1..=s3 {
            w.push(PlanWaypoint {
                base_from_tool: lerp(&grasp_pose, &lift, i as f64 / s3 as f64),
                phase: phase::EXTRACTION,
                opening_m: g.width_m,
            });
        }
        out.push(CandidatePlan {
            grasp: *g,
            base_from_grasp: grasp_pose,
            open_m: open,
            waypoints: w,
        });
    }
    out
}
