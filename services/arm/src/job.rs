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
                why: truth.why.into(),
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
