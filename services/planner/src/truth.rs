//! The ground-truth check in simulation: a plan executed against the true scene geometry (the
//! meshes at their true poses, the bin's floor and walls), with the real detection error, so a
//! singulation's success is decided by the world, not by the planner's own estimate.

use crate::plan::CandidatePlan;
use domain::gripper::Gripper;
use domain::world::{Met, TrueWorld};
use hw::scene::SimScene;
use nalgebra::Isometry3;
use parry3d::shape::Shape;
use shared_types::phase;

/// What executing a plan in the true scene did.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TruthOutcome {
    /// The part came out of the bin without a collision.
    pub success: bool,
    /// The phase that failed (`shared_types::phase`), if any.
    pub failed_phase: Option<u32>,
    /// Smallest clearance met on the way, metres.
    pub min_clearance_m: f64,
    /// What the failing clearance was to, if a clearance failed.
    pub met: Option<Met>,
}

/// Executes `plan` for true part instance `target` of `scene`.
pub fn execute_in_truth(
    scene: &SimScene,
    target: usize,
    plan: &CandidatePlan,
    gripper: &Gripper,
    clearance_m: f64,
) -> TruthOutcome {
    let mut min_c = f64::INFINITY;
    let Some(tp) = scene.parts.get(target) else {
        return TruthOutcome {
            success: false,
            failed_phase: Some(phase::GRASP),
            min_clearance_m: 0.0,
            met: None,
        };
    };
    // A symmetric part's true pose is known only up to its symmetry: take the equivalent pose
    // nearest the plan's estimate (the grasp contacts are defined in that frame).
    let estimate = plan.base_from_grasp * plan.grasp.part_from_tool.inverse();
    let truth = scene.models[tp.model]
        .symmetry_rotations()
        .into_iter()
        .map(|g| tp.base_from_part * Isometry3::from_parts(Default::default(), g))
        .min_by(|a, b| {
            a.rotation
                .angle_to(&estimate.rotation)
                .total_cmp(&b.rotation.angle_to(&estimate.rotation))
        })
        .unwrap_or(tp.base_from_part);
    let true_world = TrueWorld::new(scene);
    let world = |pose: &Isometry3<f64>, shape: &dyn Shape, skip: Option<usize>| {
        true_world.nearest(pose, shape, skip)
    };
    let grasp_inv = plan.base_from_grasp.inverse();
    let lift_start = plan.base_from_grasp.translation.vector.z;
    let fail = |phase: u32, c: f64, met: Option<Met>| TruthOutcome {
        success: false,
        failed_phase: Some(phase),
        min_clearance_m: c,
        met,
    };
    for w in &plan.waypoints {
        // The gripper: against everything while approaching, against all but the target after.
        let skip = (w.phase != phase::APPROACH).then_some(target);
        for b in gripper.boxes(w.opening_m) {
            let pose = w.base_from_tool * b.tool_from_box;
            let (c, met) = world(&pose, &b.cuboid(), skip);
            min_c = min_c.min(c);
            if c < clearance_m {
                return fail(w.phase, c, Some(met));
            }
        }
        match w.phase {
            phase::GRASP => {
                let tool_from_part = grasp_inv * truth;
                let on_pads = plan.grasp.contacts.iter().all(|c| {
                    let q = tool_from_part * c;
                    q.y.abs() <= gripper.finger_width_m / 2.0
                        && q.z.abs() <= gripper.pad_length_m / 2.0
                        && q.x.abs() <= plan.open_m / 2.0
                });
                if !on_pads {
                    return fail(phase::GRASP, min_c, None);
                }
            }
            phase::EXTRACTION => {
                if w.base_from_tool.translation.vector.z - lift_start < 2.0 * clearance_m {
                    continue;
                }
                let carried = w.base_from_tool * grasp_inv * truth;
                let (c, met) = world(&carried, scene.shape(tp.model).as_ref(), Some(target));
                min_c = min_c.min(c);
                if c < clearance_m {
                    return fail(phase::EXTRACTION, c, Some(met));
                }
            }
            _ => {}
        }
    }
    TruthOutcome {
        success: true,
        failed_phase: None,
        min_clearance_m: min_c,
        met: None,
    }
}
