//! A pick executed against the true scene (simulation): the arm follows the plan's waypoints;
//! the world decides whether the fingers hit something on the way in, whether they close on a
//! part of the ordered type, and whether that part comes out without hitting anything. The
//! plan's own failure estimate plays no part.

use crate::gripper::Gripper;
use crate::world::{TrueWorld, gap};
use hw::geom::iso_from_row_major;
use hw::scene::SimScene;
use nalgebra::{Isometry3, Translation3, Vector3};
use parry3d::shape::{Cuboid, Shape};
use shared_types::{Plan, outcome, phase};

/// Contact distance: closer than this counts as touching, m.
pub const CONTACT_M: f64 = 0.0005;

/// One waypoint of a plan as the arm executes it.
#[derive(Debug, Clone, Copy)]
pub struct Step {
    /// Tool pose.
    pub base_from_tool: Isometry3<f64>,
    /// Finger opening, m.
    pub width_m: f64,
    /// `shared_types::phase`.
    pub phase: u32,
}

/// What the world did with the pick.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PickTruth {
    /// `shared_types::outcome` (SUCCESS means singulated; placement comes after).
    pub outcome: u32,
    /// Phase that failed, 0 if none.
    pub failed_phase: u32,
    /// Waypoints executed (the index of the failing one, or all).
    pub steps_done: usize,
    /// The part held, as an index into the scene's parts.
    pub held: Option<usize>,
    /// Its pose in the tool frame once held.
    pub tool_from_part: Isometry3<f64>,
    /// Why, for the log.
    pub why: &'static str,
    /// What the gripper or the carried part touched when the pick failed by a collision.
    pub met: Option<crate::world::Met>,
}

/// The steps of `plan` the arm would execute (widths within `gripper`'s opening) and the index
/// of its grasp; `Err` says why the plan cannot be executed at all.
pub fn plan_steps(plan: &Plan, gripper: &Gripper) -> Result<(Vec<Step>, usize), String> {
    let n = (plan.waypoint_count as usize).min(plan.waypoints.len());
    let mut steps = Vec::with_capacity(n);
    for (k, w) in plan.waypoints[..n].iter().enumerate() {
        match iso_from_row_major(&w.base_from_tool, 1e-4) {
            Ok(iso) if w.gripper_width_m.is_finite() => steps.push(Step {
                base_from_tool: iso,
                width_m: w.gripper_width_m.clamp(0.0, gripper.max_opening_m),
                phase: w.phase,
            }),
            _ => return Err(format!("waypoint {k} of the plan is not a valid pose")),
        }
    }
    let grasp = steps
        .iter()
        .position(|s| s.phase == phase::GRASP)
        .ok_or("the plan has no grasp waypoint")?;
    Ok((steps, grasp))
}

/// Executes `steps` in `scene` for a part of type `part`.
pub fn simulate_pick(scene: &SimScene, gripper: &Gripper, steps: &[Step], part: &str) -> PickTruth {
    let true_world = TrueWorld::new(scene);
    let world = |pose: &Isometry3<f64>, shape: &dyn Shape, skip: Option<usize>| {
        true_world.nearest(pose, shape, skip)
    };
    let fail = |o: u32, ph: u32, k: usize, why: &'static str| PickTruth {
        outcome: o,
        failed_phase: ph,
        steps_done: k,
        held: None,
        tool_from_part: Isometry3::identity(),
        why,
        met: None,
    };
    let hit = |o: u32, ph: u32, k: usize, why: &'static str, met: crate::world::Met| PickTruth {
        met: Some(met),
        ..fail(o, ph, k, why)
    };
    let mut held: Option<(usize, Isometry3<f64>, f64)> = None;
    let mut open_m = gripper.max_opening_m;
    for (k, s) in steps.iter().enumerate() {
        if s.phase == phase::GRASP && held.is_none() {
            // The closing pads meet a part when it reaches into the space between them on both
            // sides of the tool's centre plane, within the pads' width and length.
            let w = (open_m / 2.0 - 0.001).max(0.0005);
            let half = |sign: f64| {
                let iso = s.base_from_tool
                    * Isometry3::from_parts(
                        Translation3::new(sign * (0.001 + w / 2.0), 0.0, 0.0),
                        Default::default(),
                    );
                let b = Cuboid::new(
                    Vector3::new(
                        w / 2.0,
                        gripper.finger_width_m / 2.0,
                        gripper.pad_length_m / 2.0,
                    )
                    .cast::<f32>(),
                );
                (iso, b)
            };
            let (lp, lb) = half(-1.0);
            let (rp, rb) = half(1.0);
            let dist = |p: &hw::scene::PlacedPart| {
                (p.base_from_part.translation.vector - s.base_from_tool.translation.vector).norm()
            };
            let candidate = scene
                .parts
                .iter()
                .enumerate()
                .filter(|(_, p)| {
                    let sh = scene.shape(p.model);
                    gap(&lp, &lb, &p.base_from_part, sh.as_ref()) <= 0.0
                        && gap(&rp, &rb, &p.base_from_part, sh.as_ref()) <= 0.0
                })
                .min_by(|a, b| dist(a.1).total_cmp(&dist(b.1)));
            let Some((i, p)) = candidate else {
                return fail(
                    outcome::FAIL_GRASP,
                    phase::GRASP,
                    k,
                    "the fingers closed on nothing",
                );
            };
            if scene.models[p.model].name != part {
                return fail(
                    outcome::FAIL_GRASP,
                    phase::GRASP,
                    k,
                    "the fingers closed on a part of another type",
                );
            }
            held = Some((
                i,
                s.base_from_tool.inverse() * p.base_from_part,
                s.base_from_tool.translation.vector.z,
            ));
        }
        let skip = held.map(|h| h.0);
        for b in gripper.boxes(s.width_m) {
            let pose = s.base_from_tool * b.tool_from_box;
            let (d, met) = world(&pose, &b.cuboid(), skip);
            if d < CONTACT_M {
                return match held {
                    None => hit(
                        outcome::FAIL_APPROACH,
                        phase::APPROACH,
                        k,
                        "the gripper hit the bin or a part on the way in",
                        met,
                    ),
                    Some(_) => hit(
                        outcome::FAIL_EXTRACTION,
                        phase::EXTRACTION,
                        k,
                        "the gripper hit something while grasping or extracting",
                        met,
                    ),
                };
            }
        }
        match held {
            None => open_m = s.width_m,
            Some((i, tool_from_part, z0)) => {
                // The part rests on others at the grasp: judge it once it has been lifted.
                if s.base_from_tool.translation.vector.z - z0 < 0.005 {
                    continue;
                }
                let carried = s.base_from_tool * tool_from_part;
                let model = scene.parts[i].model;
                let (d, met) = world(&carried, scene.shape(model).as_ref(), Some(i));
                if d < CONTACT_M {
                    return hit(
                        outcome::FAIL_EXTRACTION,
                        phase::EXTRACTION,
                        k,
                        "the part caught on the pile while extracting (tangle or collision)",
                        met,
                    );
                }
            }
        }
    }
    match held {
        Some((i, tool_from_part, _)) => PickTruth {
            outcome: outcome::SUCCESS,
            failed_phase: 0,
            steps_done: steps.len(),
            held: Some(i),
            tool_from_part,
            why: "singulated",
            met: None,
        },
        None => fail(
            outcome::FAIL_GRASP,
            phase::GRASP,
            steps.len(),
            "the plan never closed the fingers",
        ),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use hw::part::PartModel;
    use nalgebra::UnitQuaternion;
    use std::sync::Arc;

    /// One calibration block (80 × 60 × 40 mm) lying flat at the bin centre, its 60 mm side
    /// along x.
    fn scene() -> SimScene {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
        let m = Arc::new(PartModel::load(&dir, "calibration-block").unwrap());
        SimScene::lone(m, std::f64::consts::FRAC_PI_2).unwrap()
    }

    /// Straight down over (x, 0) to a pad centre at height z, close to 60 mm, lift.
    fn steps(x: f64, z: f64) -> Vec<Step> {
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let at = |zz: f64| Isometry3::from_parts(Translation3::new(x, 0.0, zz), down);
        let mut v: Vec<Step> = (0..=8)
            .map(|k| Step {
                base_from_tool: at(0.2 + (z - 0.2) * k as f64 / 8.0),
                width_m: 0.08,
                phase: phase::APPROACH,
            })
            .collect();
        v.push(Step {
            base_from_tool: at(z),
            width_m: 0.06,
            phase: phase::GRASP,
        });
        v.extend((1..=6).map(|k| Step {
            base_from_tool: at(z + 0.18 * k as f64 / 6.0),
            width_m: 0.06,
            phase: phase::EXTRACTION,
        }));
        v
    }

    #[test]
    fn the_world_decides_the_pick() {
        let s = scene();
        let g = Gripper::default();
        let ok = simulate_pick(&s, &g, &steps(0.0, 0.02), "calibration-block");
        assert_eq!(ok.outcome, outcome::SUCCESS, "{ok:?}");
        assert_eq!(ok.held, Some(0));
        // The part hangs below the pad centre, where it was.
        assert!(
            (ok.tool_from_part.translation.vector.norm() - 0.0).abs() < 0.005,
            "{ok:?}"
        );
        let beside = simulate_pick(&s, &g, &steps(0.12, 0.02), "calibration-block");
        assert_eq!(
            (beside.outcome, beside.failed_phase),
            (outcome::FAIL_GRASP, phase::GRASP),
            "{beside:?}"
        );
        let deep = simulate_pick(&s, &g, &steps(0.0, 0.005), "calibration-block");
        assert_eq!(
            (deep.outcome, deep.met),
            (outcome::FAIL_APPROACH, Some(crate::world::Met::Bin)),
            "fingers into the floor: {deep:?}"
        );
        let onto = simulate_pick(&s, &g, &steps(0.045, 0.02), "calibration-block");
        assert_eq!(
            (onto.outcome, onto.met),
            (outcome::FAIL_APPROACH, Some(crate::world::Met::Part(0))),
            "a finger onto the block: {onto:?}"
        );
        assert_eq!(ok.met, None);
        let other = simulate_pick(&s, &g, &steps(0.0, 0.02), "shaft");
        assert_eq!(other.outcome, outcome::FAIL_GRASP, "{other:?}");
        assert_eq!(other.why, "the fingers closed on a part of another type");
    }
}
