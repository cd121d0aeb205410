//! One arm command as a job: the path the arm will follow and the world after it.

use crate::finepos::{PlaceSetup, place};
use crate::trajectory::{MotionParams, Path, Speed};
use domain::gripper::Gripper;
use domain::pick::{PickTruth, plan_steps, simulate_pick};
use hw::geom::iso_from_row_major;
use hw::placement::{DropModel, InHand, PlanarError, gauss};
use hw::scene::SimScene;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::Rng;
use shared_types::{ArmCommand, Plan, outcome, phase};

/// What the job will have done once its path has run.
#[derive(Debug, Clone)]
pub struct JobResult {
    /// `shared_types::outcome`.
    pub outcome: u32,
    /// Phase of a failed pick.
    pub failed_phase: u32,
    /// Plan waypoints executed.
    pub waypoint: u32,
    /// The part to remove from the bin (index into the scene's parts), on success.
    pub delivered: Option<usize>,
    /// Placement error, on success.
    pub placement: PlanarError,
    /// Why, for the log.
    pub why: String,
}

impl JobResult {
    /// A result that delivers nothing and has no phase or placement (abort, randomize, home).
    pub fn plain(outcome: u32, why: impl Into<String>) -> JobResult {
        JobResult {
            outcome,
            failed_phase: 0,
            waypoint: 0,
            delivered: None,
            placement: PlanarError::default(),
            why: why.into(),
        }
    }
}

/// A job: the path and its result.
#[derive(Debug, Clone)]
pub struct Job {
    /// Tool path (first pose = the arm's pose at the start).
    pub path: Path,
    /// Result once the path has run.
    pub result: JobResult,
}

/// Simulated slip of a grasped part in the hand (1 σ): along the approach axis (m), about the
/// pinch axis (rad).
#[derive(Debug, Clone, Copy, Default)]
pub struct Slip {
    /// m.
    pub z_m: f64,
    /// rad.
    pub tilt_rad: f64,
}

/// The context every job needs.
pub struct JobContext<'a> {
    /// Motion parameters.
    pub motion: MotionParams,
    /// Gripper geometry.
    pub gripper: &'a Gripper,
    /// Home pose of the tool.
    pub home: Isometry3<f64>,
    /// Simulated slip.
    pub slip: Slip,
    /// Simulated destination.
    pub drop: DropModel,
}

fn aborted(path: Path, why: String) -> Job {
    Job {
        path,
        result: JobResult::plain(outcome::ABORTED, why),
    }
}

fn home_from(path: &mut Path, ctx: &JobContext) {
    let end = path.end();
    let mut up = end.base_from_tool;
    up.translation.vector.z += 0.03;
    path.to(up, end.gripper_width_m, Speed::Fine);
    path.to(ctx.home, ctx.gripper.max_opening_m, Speed::Coarse);
}

/// Plans executing `plan` for `cmd` in the true `scene`, from the arm at `start`.
pub fn execute(
    cmd: &ArmCommand,
    plan: &Plan,
    scene: &SimScene,
    start: (Isometry3<f64>, f64),
    ctx: &JobContext,
    rng: &mut impl Rng,
) -> Job {
    let mut path = Path::start(start.0, start.1, ctx.motion);
    let (steps, grasp_idx) = match plan_steps(plan, ctx.gripper) {
        Ok(s) => s,
        Err(why) => return aborted(path, why),
    };
    let estimate = match iso_from_row_major(&cmd.base_from_part_estimate, 1e-4) {
        Ok(e) => e,
        Err(e) => return aborted(path, format!("the part estimate is not a pose: {e}")),
    };
    let destination = match iso_from_row_major(&cmd.base_from_destination, 1e-4) {
        Ok(d) => d,
        Err(e) => return aborted(path, format!("the destination is not a pose: {e}")),
    };
    let truth: PickTruth = simulate_pick(scene, ctx.gripper, &steps, plan.part.as_str());
    // Follow the plan as far as the world lets it: coarse far from the part, fine near it.
    let grasp_z = steps[grasp_idx].base_from_tool.translation.vector.z;
    for s in &steps[..truth.steps_done.min(steps.len())] {
        let near =
            s.base_from_tool.translation.vector.z - grasp_z < ctx.motion.fine_distance_m + 0.01;
        let speed = if near || s.phase != phase::APPROACH {
            Speed::Fine
        } else {
            Speed::Coarse
        };
        path.to(s.base_from_tool, s.width_m, speed);
    }
    let Some(held_idx) = truth.held.filter(|_| truth.outcome == outcome::SUCCESS) else {
        // A collision stops the arm where it happened; it then backs off and goes home.
        home_from(&mut path, ctx);
        return Job {
            path,
            result: JobResult {
                outcome: truth.outcome,
                failed_phase: truth.failed_phase,
                waypoint: truth.steps_done as u32,
                delivered: None,
                placement: PlanarError::default(),
                why: format!(
                    "{}{}",
                    truth.why,
                    failure_detail(scene, &truth, plan.part.as_str(), &estimate)
                ),
            },
        };
    };
    let grasp = steps[grasp_idx];
    let model = &scene.models[scene.parts[held_idx].model];
    // The estimate's symmetric twin nearest the truth: a symmetric part's "error" is up to its
    // symmetry.
    let true_pose = grasp.base_from_tool * truth.tool_from_part;
    let est = model
        .symmetry_rotations()
        .into_iter()
        .map(|g| estimate * Isometry3::from_parts(Default::default(), g))
        .min_by(|a, b| {
            a.rotation
                .angle_to(&true_pose.rotation)
                .total_cmp(&b.rotation.angle_to(&true_pose.rotation))
        })
        .unwrap_or(estimate);
    let tool_from_est = grasp.base_from_tool.inverse() * est;
    // Turn the tool about the vertical so its pinch axis lies along the destination's X.
    let xg = grasp.base_from_tool.rotation * Vector3::x();
    let xd = destination.rotation * Vector3::x();
    let turn =
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), xd.y.atan2(xd.x) - xg.y.atan2(xg.x));
    let tool_rot = turn * grasp.base_from_tool.rotation;
    let part_rot = tool_rot * tool_from_est.rotation;
    let in_dest: Vec<Vector3<f64>> = model
        .mesh
        .vertices
        .iter()
        .map(|v| destination.rotation.inverse() * (part_rot * v.coords))
        .collect();
    let span = |f: fn(&Vector3<f64>) -> f64| {
        let lo = in_dest.iter().map(f).fold(f64::INFINITY, f64::min);
        let hi = in_dest.iter().map(f).fold(f64::NEG_INFINITY, f64::max);
        (lo, hi)
    };
    let (zlo, zhi) = span(|v| v.z);
    let (xlo, xhi) = span(|v| v.x);
    let (ylo, yhi) = span(|v| v.y);
    let centre = destination.translation.vector - Vector3::new(0.0, 0.0, zlo);
    let tool_at_destination = Isometry3::from_parts(
        Translation3::from(centre - tool_rot * tool_from_est.translation.vector),
        tool_rot,
    );
    // How the part really sits in the hand, relative to the belief, plus the simulated slip.
    let believed = tool_at_destination * tool_from_est;
    let actual = tool_at_destination * truth.tool_from_part;
    let err_rot = (actual.rotation * believed.rotation.inverse()).scaled_axis();
    let dt = actual.translation.vector - believed.translation.vector;
    let dx = destination.rotation * Vector3::x();
    let dy = destination.rotation * Vector3::y();
    let held = InHand {
        tilt_rad: err_rot.dot(&dx) + gauss(rng, ctx.slip.tilt_rad),
        drop_z_m: -dt.z + gauss(rng, ctx.slip.z_m),
        yaw_rad: err_rot.z,
        x_m: dt.dot(&dx),
        y_m: dt.dot(&dy),
    };
    let open_m = steps
        .first()
        .map_or(ctx.gripper.max_opening_m, |s| s.width_m);
    let safe_z = steps
        .last()
        .map_or(0.2, |s| s.base_from_tool.translation.vector.z)
        .max(0.2);
    let setup = PlaceSetup {
        tool_at_destination,
        base_from_destination: destination,
        part_height_m: zhi - zlo,
        half_x_m: (xhi - xlo) / 2.0,
        half_y_m: (yhi - ylo) / 2.0,
        grip_m: grasp.width_m,
        open_m: open_m.max(grasp.width_m),
        sigma_z_m: cmd.sigma_position_m.hypot(ctx.slip.z_m),
        sigma_tilt_rad: cmd.sigma_rotation_rad.hypot(ctx.slip.tilt_rad),
        sigma_yaw_rad: cmd.sigma_rotation_rad,
        safe_z_m: safe_z,
    };
    let end = path.end();
    let placed = place(
        cmd.strategy,
        &setup,
        (end.base_from_tool, end.gripper_width_m),
        &held,
        &ctx.drop,
        ctx.motion,
        rng,
    );
    path.extend(&placed.path);
    home_from(&mut path, ctx);
    Job {
        path,
        result: JobResult {
            outcome: outcome::SUCCESS,
            failed_phase: 0,
            waypoint: steps.len() as u32,
            delivered: Some(held_idx),
            placement: placed.error,
            why: "singulated and placed".into(),
        },
    }
}

/// What the simulator knows of a failed pick and the cell cannot: what was touched, and how far
/// the cell's estimate lay from the nearest true part of the planned type (up to the part's
/// symmetry). Traces a released plan that failed to its cause: a wrong pose, or a pile the
/// planner did not see.
fn failure_detail(
    scene: &SimScene,
    truth: &PickTruth,
    part: &str,
    estimate: &Isometry3<f64>,
) -> String {
    let nearest = scene
        .parts
        .iter()
        .enumerate()
        .filter(|(_, p)| scene.models[p.model].name == part)
        .map(|(i, p)| {
            let model = &scene.models[p.model];
            let turn = model
                .symmetry_rotations()
                .into_iter()
                .map(|g| (estimate.rotation * g).angle_to(&p.base_from_part.rotation))
                .fold(f64::INFINITY, f64::min);
            let shift = (estimate.translation.vector - p.base_from_part.translation.vector).norm();
            (i, shift, turn)
        })
        .min_by(|a, b| a.1.total_cmp(&b.1));
    let met = match truth.met {
        Some(domain::world::Met::Bin) => "; met the bin".to_string(),
        Some(domain::world::Met::Part(i)) if nearest.is_some_and(|n| n.0 == i) => {
            format!("; met the part it went for (instance {i})")
        }
        Some(domain::world::Met::Part(i)) => format!(
            "; met instance {i} ({})",
            scene
                .parts
                .get(i)
                .and_then(|p| scene.models.get(p.model))
                .map_or("?", |m| m.name.as_str())
        ),
        None => String::new(),
    };
    let off = match nearest {
        Some((i, shift, turn)) => format!(
            "; the estimate lay {:.1} mm / {:.1}° from instance {i}",
            shift * 1e3,
            turn.to_degrees()
        ),
        None => format!("; no '{part}' is in the bin"),
    };
    format!("{met}{off}")
}

/// The randomize-bin action: the closed gripper sweeps through the pile twice and goes home
/// (the simulator then re-piles the remaining parts).
pub fn randomize(scene: &SimScene, start: (Isometry3<f64>, f64), ctx: &JobContext) -> Job {
    let mut path = Path::start(start.0, start.1, ctx.motion);
    let rot = ctx.home.rotation;
    let hx = scene.bin.inner_length_mm * 0.5e-3 * 0.6;
    let at = |x: f64, z: f64| Isometry3::from_parts(Translation3::new(x, 0.0, z), rot);
    let top = scene.bin.wall_height_mm * 1e-3 + 0.1;
    path.to(at(-hx, top), 0.0, Speed::Coarse)
        .to(at(-hx, 0.08), 0.0, Speed::Fine)
        .to(at(hx, 0.08), 0.0, Speed::Coarse)
        .to(at(-hx, 0.08), 0.0, Speed::Coarse)
        .to(at(-hx, top), 0.0, Speed::Coarse);
    path.to(ctx.home, ctx.gripper.max_opening_m, Speed::Coarse);
    Job {
        path,
        result: JobResult::plain(outcome::RANDOMIZED, "bin re-piled"),
    }
}

/// Back to the home pose.
pub fn go_home(start: (Isometry3<f64>, f64), ctx: &JobContext) -> Job {
    let mut path = Path::start(start.0, start.1, ctx.motion);
    home_from(&mut path, ctx);
    Job {
        path,
        result: JobResult::plain(outcome::SUCCESS, "home"),
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use domain::world::Met;
    use hw::part::PartModel;
    use std::sync::Arc;

    #[test]
    fn a_failed_pick_says_what_it_met_and_how_far_the_estimate_was_off() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let m = Arc::new(PartModel::load(&dir, "calibration-block").unwrap());
        let scene = SimScene::lone(m, 0.3).unwrap();
        let truth_pose = scene.parts[0].base_from_part;
        let estimate = Isometry3::from_parts(
            Translation3::from(truth_pose.translation.vector + Vector3::new(0.002, 0.0, 0.0)),
            truth_pose.rotation,
        );
        let failed = |met| PickTruth {
            outcome: outcome::FAIL_APPROACH,
            failed_phase: phase::APPROACH,
            steps_done: 3,
            held: None,
            tool_from_part: Isometry3::identity(),
            why: "the gripper hit the bin or a part on the way in",
            met,
        };
        let own = failure_detail(
            &scene,
            &failed(Some(Met::Part(0))),
            "calibration-block",
            &estimate,
        );
        assert_eq!(
            own,
            "; met the part it went for (instance 0); the estimate lay 2.0 mm / 0.0° from instance 0"
        );
        let bin = failure_detail(
            &scene,
            &failed(Some(Met::Bin)),
            "calibration-block",
            &estimate,
        );
        assert!(bin.starts_with("; met the bin;"), "{bin}");
        let absent = failure_detail(&scene, &failed(None), "shaft", &estimate);
        assert_eq!(absent, "; no 'shaft' is in the bin");
    }
}
