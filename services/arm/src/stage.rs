//! The arm stage process: a fixed-rate control loop that follows the current job's path through
//! `hw::Arm`, takes commands from the supervisor (the only publisher of arm commands), keeps the
//! recent plans so an `EXECUTE` can name one, and reports status and outcomes. In simulation it
//! owns the changes to the shared world: a delivered part leaves the bin, a randomize re-piles it.

use crate::control::ControlLoop;
use crate::job::{Job, JobContext, Slip, execute, go_home, randomize};
use hw::Arm;
use hw::arm::SimArm;
use hw::geom::row_major_from_iso;
use hw::placement::DropModel;
use hw::scene::SimScene;
use hw::world::{Delivery, SharedWorld, WorldFileError, WorldState};
use rand::SeedableRng;
use rand_xoshiro::Xoshiro256PlusPlus;
use runtime::config::{ArmSection, CellConfig};
use runtime::{Cell, CellOpenError, Heartbeater, keep_running, monotonic_ns};
use shared_types::{
    ArmCommand, ArmStatus, PickOutcome, Plan, StageStamp, arm_command, arm_state, catalogue,
    outcome, stage,
};
use std::collections::VecDeque;
use std::time::Duration;

/// Errors starting the arm stage.
#[derive(Debug, thiserror::Error)]
pub enum ArmStartError {
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
    /// The simulated world could not be loaded or made.
    #[error(transparent)]
    World(#[from] WorldFileError),
    /// The scene's part types could not be loaded.
    #[error("simulated scene: {0}")]
    Scene(String),
}

/// What the stage did.
#[derive(Debug, Clone, Default)]
pub struct ArmSummary {
    /// Commands finished.
    pub jobs: u64,
    /// Control-loop overruns.
    pub overruns: u64,
}

/// The simulated world of `cfg`'s cell: the shared file if there is one, else a fresh bin from
/// the config (written as version 1).
pub fn load_world(
    cfg: &CellConfig,
    cell: &str,
) -> Result<(SharedWorld, WorldState, SimScene), ArmStartError> {
    let (models, counts) = cfg
        .scene_models()
        .map_err(|e| ArmStartError::Scene(e.to_string()))?;
    let world = SharedWorld::new(cfg.world_path(cell));
    let fresh_models = models.clone();
    let (state, scene) = world.load_or_create(
        || {
            SimScene::generate(
                &cfg.bin,
                fresh_models,
                &counts,
                cfg.scene.layout,
                cfg.scene.seed,
            )
            .map_err(|e| WorldFileError::Parse {
                path: cfg.world_path(cell),
                message: e.to_string(),
            })
        },
        &cfg.bin,
        models,
    )?;
    Ok((world, state, scene))
}

struct Running {
    cmd: ArmCommand,
    job: Job,
    start_ns: u64,
}

/// The stage loop; runs until SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell) -> Result<ArmSummary, ArmStartError> {
    let ArmSection::Sim(arm_cfg) = &cfg.arm;
    let (world, mut state, mut scene) = load_world(cfg, cell.name())?;
    let node = cell.node("arm")?;
    let commands = cell.subscriber::<ArmCommand>(&node, &catalogue::ARM_COMMANDS)?;
    let plans = cell.subscriber::<Plan>(&node, &catalogue::PLANS)?;
    let status_pub = cell.publisher::<ArmStatus>(&node, &catalogue::ARM_STATUS)?;
    let outcome_pub = cell.publisher::<PickOutcome>(&node, &catalogue::PICK_OUTCOMES)?;
    let mut heartbeat = Heartbeater::new(
        cell,
        &node,
        stage::ARM,
        "arm",
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?;
    let gripper = planner::stage::gripper_for(cfg);
    let ctx = JobContext {
        motion: crate::motion_for(cfg),
        gripper: &gripper,
        home: arm_cfg.home(),
        slip: Slip {
            z_m: arm_cfg.grasp_slip_mm * 1e-3,
            tilt_rad: arm_cfg.grasp_slip_deg.to_radians(),
        },
        drop: DropModel::default(),
    };
    let mut arm = SimArm::new(arm_cfg.clone(), None);
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(arm_cfg.seed ^ state.version.rotate_left(17));
    let mut recent: VecDeque<Plan> = VecDeque::new();
    let mut lp = ControlLoop::new(cfg.motion.control_hz);
    let status_every = ((cfg.motion.control_hz / cfg.motion.status_hz).round() as u64).max(1);
    let mut running: Option<Running> = None;
    let mut summary = ArmSummary::default();
    let mut tick = 0u64;
    tracing::info!(
        world_version = state.version,
        parts_in_bin = scene.parts.len(),
        control_hz = cfg.motion.control_hz,
        "arm ready"
    );
    while keep_running(&node, Duration::ZERO) {
        let dt = lp.wait();
        tick += 1;
        heartbeat.tick(running.as_ref().map_or(0, |r| r.cmd.cycle_id));
        while let Ok(Some(p)) = plans.receive() {
            if recent.len() >= 8 {
                recent.pop_front();
            }
            recent.push_back(*p);
        }
        while let Ok(Some(c)) = commands.receive() {
            let cmd = *c;
            drop(c);
            if cmd.kind == arm_command::HALT {
                arm.halt();
                if let Some(r) = running.take() {
                    tracing::warn!(cycle_id = r.cmd.cycle_id, "halted by the supervisor");
                    send_outcome(&outcome_pub, &r, outcome::ABORTED, state.version, None);
                }
                continue;
            }
            if running.is_some() {
                tracing::warn!(
                    cycle_id = cmd.cycle_id,
                    kind = cmd.kind,
                    "arm busy; command refused"
                );
                let r = Running {
                    cmd,
                    job: go_home(
                        (arm.state().base_from_tool, arm.state().gripper_width_m),
                        &ctx,
                    ),
                    start_ns: monotonic_ns(),
                };
                send_outcome(&outcome_pub, &r, outcome::ABORTED, state.version, None);
                continue;
            }
            let span = tracing::info_span!("cycle", cycle_id = cmd.cycle_id, stage = "arm");
            let _g = span.enter();
            let st = arm.state();
            let start = (st.base_from_tool, st.gripper_width_m);
            let job = match cmd.kind {
                arm_command::EXECUTE => {
                    let plan = recent.iter().rev().find(|p| {
                        p.stamp.cycle_id == cmd.release.cycle_id
                            && p.generation == cmd.release.generation
                            && p.planner_id == cmd.release.planner_id
                    });
                    match plan {
                        Some(p) => execute(&cmd, p, &scene, start, &ctx, &mut rng),
                        None => {
                            tracing::error!(
                                cycle_id = cmd.cycle_id,
                                "no plan matches the release; not executed"
                            );
                            let r = Running {
                                cmd,
                                job: go_home(start, &ctx),
                                start_ns: monotonic_ns(),
                            };
                            send_outcome(&outcome_pub, &r, outcome::ABORTED, state.version, None);
                            continue;
                        }
                    }
                }
                arm_command::RANDOMIZE => randomize(&scene, start, &ctx),
                _ => go_home(start, &ctx),
            };
            tracing::info!(
                kind = cmd.kind,
                strategy = cmd.strategy,
                duration_s = job.path.duration_s(),
                expected = %job.result.why,
                "arm job started"
            );
            if let Err(e) = arm.load_trajectory(&job.path.poses()[1..]) {
                tracing::error!(error = %e, "trajectory refused by the arm");
                let r = Running {
                    cmd,
                    job,
                    start_ns: monotonic_ns(),
                };
                send_outcome(&outcome_pub, &r, outcome::ABORTED, state.version, None);
                continue;
            }
            running = Some(Running {
                cmd,
                job,
                start_ns: monotonic_ns(),
            });
        }
        let st = arm.advance(dt);
        if let Some(r) = running.as_ref().filter(|_| !st.moving) {
            let res = &r.job.result;
            let mut code = res.outcome;
            if let Some(i) = res.delivered {
                let picked = scene.remove_part(i);
                state.set_parts(&scene);
                state.version += 1;
                state.deliveries.push(Delivery {
                    cycle_id: r.cmd.cycle_id,
                    part: picked
                        .map(|p| scene.models[p.model].name.clone())
                        .unwrap_or_default(),
                    placement_error_m: res.placement.position_m(),
                    placement_error_rad: res.placement.yaw_rad.abs(),
                });
                if let Err(e) = world.write(&state) {
                    tracing::error!(error = %e, "simulated world not saved");
                    code = outcome::ABORTED;
                }
            } else if res.outcome == outcome::RANDOMIZED {
                let seed = arm_cfg.seed ^ state.version.wrapping_mul(0x9e37_79b9_7f4a_7c15);
                match scene.randomize(seed) {
                    Ok(()) => {
                        state.set_parts(&scene);
                        state.version += 1;
                        state.randomizations += 1;
                        if let Err(e) = world.write(&state) {
                            tracing::error!(error = %e, "simulated world not saved");
                        }
                    }
                    Err(e) => tracing::error!(error = %e, "bin not re-piled"),
                }
            }
            tracing::info!(
                cycle_id = r.cmd.cycle_id,
                outcome = code,
                why = %res.why,
                placement_error_mm = res.placement.position_m() * 1e3,
                placement_error_deg = res.placement.yaw_rad.abs().to_degrees(),
                took_s = (monotonic_ns() - r.start_ns) as f64 * 1e-9,
                parts_in_bin = scene.parts.len(),
                "arm job done"
            );
            send_outcome(&outcome_pub, r, code, state.version, Some(res));
            summary.jobs += 1;
            running = None;
        }
        if tick.is_multiple_of(status_every) {
            let t = &lp.total;
            let s = ArmStatus {
                t_ns: monotonic_ns(),
                cycle_id: running.as_ref().map_or(0, |r| r.cmd.cycle_id),
                base_from_tool: row_major_from_iso(&st.base_from_tool),
                gripper_width_m: st.gripper_width_m,
                progress: st.progress,
                period_p99_ns: t.period.value_at_quantile(0.99),
                jitter_p99_ns: t.jitter.value_at_quantile(0.99),
                overruns: t.overruns,
                state: if st.moving {
                    arm_state::MOVING
                } else if st.halted {
                    arm_state::HALTED
                } else {
                    arm_state::IDLE
                },
                reserved: 0,
            };
            if let Err(e) = status_pub.send_copy(s) {
                tracing::debug!(error = ?e, "arm status not sent");
            }
        }
    }
    summary.overruns = lp.total.overruns;
    tracing::info!(
        jobs = summary.jobs,
        ticks = lp.total.ticks,
        period_p50_us = lp.total.period.value_at_quantile(0.5) as f64 / 1e3,
        jitter_p99_us = lp.total.jitter.value_at_quantile(0.99) as f64 / 1e3,
        overruns = lp.total.overruns,
        "arm stopped"
    );
    Ok(summary)
}

fn send_outcome(
    publisher: &iceoryx2::port::publisher::Publisher<
        iceoryx2::service::ipc::Service,
        PickOutcome,
        (),
    >,
    r: &Running,
    code: u32,
    world_version: u64,
    res: Option<&crate::job::JobResult>,
) {
    let o = PickOutcome {
        stamp: StageStamp {
            cycle_id: r.cmd.cycle_id,
            capture_ns: r.cmd.release.capture_ns,
            start_ns: r.start_ns,
            end_ns: monotonic_ns(),
        },
        outcome: code,
        strategy: r.cmd.strategy,
        placement_error_m: res.map_or(0.0, |x| x.placement.position_m()),
        placement_error_rad: res.map_or(0.0, |x| x.placement.yaw_rad.abs()),
        world_version,
        failed_phase: res.map_or(0, |x| x.failed_phase),
        waypoint: res.map_or(0, |x| x.waypoint),
    };
    if let Err(e) = publisher.send_copy(o) {
        tracing::warn!(error = ?e, "pick outcome not sent");
    }
}
