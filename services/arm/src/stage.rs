//! The arm stage process: a fixed-rate control loop that follows the current job's path through
//! `hw::Arm`, takes commands from the supervisor (the only publisher of arm commands), keeps the
//! recent plans so an `EXECUTE` can name one, and reports status and outcomes. In simulation it
//! owns the changes to the shared world: a delivered part leaves the bin, a randomize re-piles it.

use crate::control::ControlLoop;
use crate::job::{Job, JobContext, JobResult, Slip, execute, go_home, randomize};
use crossbeam::channel::{Receiver, Sender, unbounded};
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

/// Work the control loop hands to the job thread, so that nothing heavy (the pick simulated in
/// the true scene, path planning, writing the world file) runs inside a control tick.
enum Work {
    /// Plan a job for a command (with the plan its release names, if it is an execution).
    Plan {
        cmd: ArmCommand,
        plan: Option<Box<Plan>>,
        start: (nalgebra::Isometry3<f64>, f64),
    },
    /// The job's path has run: change the world accordingly.
    Apply { cmd: ArmCommand, result: JobResult },
}

enum Done {
    Planned {
        cmd: ArmCommand,
        job: Job,
    },
    Applied {
        cmd: ArmCommand,
        code: u32,
        world_version: u64,
        result: JobResult,
        parts_left: usize,
    },
}

/// Where the current command is.
enum Stage {
    Idle,
    /// The job thread is planning it.
    Planning {
        cmd: ArmCommand,
        start_ns: u64,
    },
    /// The arm follows its path.
    Moving {
        cmd: ArmCommand,
        result: JobResult,
        start_ns: u64,
    },
    /// The job thread is writing the world.
    Applying {
        start_ns: u64,
    },
}

/// The job thread: owns the simulated world.
fn job_thread(
    cfg: CellConfig,
    world: SharedWorld,
    mut state: WorldState,
    mut scene: SimScene,
    work: Receiver<Work>,
    done: Sender<Done>,
) {
    let ArmSection::Sim(arm_cfg) = &cfg.arm;
    let gripper = cfg.gripper.gripper();
    let ctx = JobContext {
        motion: crate::motion_for(&cfg),
        gripper: &gripper,
        home: arm_cfg.home(),
        slip: Slip {
            z_m: arm_cfg.grasp_slip_mm * 1e-3,
            tilt_rad: arm_cfg.grasp_slip_deg.to_radians(),
        },
        drop: DropModel::default(),
    };
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(arm_cfg.seed ^ state.version.rotate_left(17));
    while let Ok(w) = work.recv() {
        let reply = match w {
            Work::Plan { cmd, plan, start } => {
                let job = match (cmd.kind, plan) {
                    (arm_command::EXECUTE, Some(p)) => {
                        execute(&cmd, &p, &scene, start, &ctx, &mut rng)
                    }
                    (arm_command::EXECUTE, None) => {
                        let mut j = go_home(start, &ctx);
                        j.result.outcome = outcome::ABORTED;
                        j.result.why = "no plan matches the release; not executed".into();
                        j
                    }
                    (arm_command::RANDOMIZE, _) => randomize(&scene, start, &ctx),
                    _ => go_home(start, &ctx),
                };
                Done::Planned { cmd, job }
            }
            Work::Apply { cmd, result } => {
                let mut code = result.outcome;
                if let Some(i) = result.delivered {
                    let picked = scene.remove_part(i);
                    state.set_parts(&scene);
                    state.version += 1;
                    state.deliveries.push(Delivery {
                        cycle_id: cmd.cycle_id,
                        part: picked
                            .map(|p| scene.models[p.model].name.clone())
                            .unwrap_or_default(),
                        placement_error_m: result.placement.position_m(),
                        placement_error_rad: result.placement.yaw_rad.abs(),
                    });
                    if let Err(e) = world.write(&state) {
                        tracing::error!(error = %e, "simulated world not saved");
                        code = outcome::ABORTED;
                    }
                } else if result.outcome == outcome::RANDOMIZED {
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
                Done::Applied {
                    cmd,
                    code,
                    world_version: state.version,
                    result,
                    parts_left: scene.parts.len(),
                }
            }
        };
        if done.send(reply).is_err() {
            return;
        }
    }
}

/// The stage loop; runs until SIGTERM/SIGINT.
pub fn run(cfg: &CellConfig, cell: &Cell) -> Result<ArmSummary, ArmStartError> {
    let ArmSection::Sim(arm_cfg) = &cfg.arm;
    let (world, state, scene) = load_world(cfg, cell.name())?;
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
    tracing::info!(
        world_version = state.version,
        parts_in_bin = scene.parts.len(),
        control_hz = cfg.motion.control_hz,
        "arm ready"
    );
    let mut version = state.version;
    let (work_tx, work_rx) = unbounded::<Work>();
    let (done_tx, done_rx) = unbounded::<Done>();
    let thread_cfg = cfg.clone();
    let jobs = std::thread::Builder::new()
        .name("arm-jobs".into())
        .spawn(move || job_thread(thread_cfg, world, state, scene, work_rx, done_tx))
        .map_err(|e| ArmStartError::Scene(format!("cannot start the job thread: {e}")))?;
    // The job thread keeps normal priority; only this (the control) thread asks for SCHED_FIFO.
    match crate::control::set_realtime(cfg.motion.realtime_priority) {
        Ok(()) if cfg.motion.realtime_priority > 0 => tracing::info!(
            priority = cfg.motion.realtime_priority,
            "control loop runs with SCHED_FIFO"
        ),
        Ok(()) => {}
        Err(e) => tracing::warn!(
            error = %e,
            "real-time priority refused; the control loop runs at normal priority (more jitter and overruns)"
        ),
    }
    let mut arm = SimArm::new(arm_cfg.clone(), None);
    let mut recent: VecDeque<Plan> = VecDeque::new();
    let mut lp = ControlLoop::new(cfg.motion.control_hz);
    let status_every = ((cfg.motion.control_hz / cfg.motion.status_hz).round() as u64).max(1);
    let mut now_doing = Stage::Idle;
    let mut summary = ArmSummary::default();
    let mut tick = 0u64;
    let refuse = |cmd: &ArmCommand, start_ns: u64, why: &str, version: u64| {
        tracing::warn!(cycle_id = cmd.cycle_id, kind = cmd.kind, %why, "arm command refused");
        send_outcome(&outcome_pub, cmd, start_ns, outcome::ABORTED, version, None);
    };
    while keep_running(&node, Duration::ZERO) {
        let dt = lp.wait();
        tick += 1;
        let current = match &now_doing {
            Stage::Planning { cmd, .. } | Stage::Moving { cmd, .. } => cmd.cycle_id,
            _ => 0,
        };
        heartbeat.tick(current);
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
                if let Stage::Moving {
                    cmd: m, start_ns, ..
                } = &now_doing
                {
                    tracing::warn!(cycle_id = m.cycle_id, "halted by the supervisor");
                    send_outcome(&outcome_pub, m, *start_ns, outcome::ABORTED, version, None);
                    now_doing = Stage::Idle;
                }
                continue;
            }
            if !matches!(now_doing, Stage::Idle) {
                refuse(&cmd, monotonic_ns(), "the arm is busy", version);
                continue;
            }
            let plan = (cmd.kind == arm_command::EXECUTE)
                .then(|| {
                    recent.iter().rev().find(|p| {
                        p.stamp.cycle_id == cmd.release.cycle_id
                            && p.generation == cmd.release.generation
                            && p.planner_id == cmd.release.planner_id
                    })
                })
                .flatten()
                .map(|p| Box::new(*p));
            let st = arm.state();
            if work_tx
                .send(Work::Plan {
                    cmd,
                    plan,
                    start: (st.base_from_tool, st.gripper_width_m),
                })
                .is_err()
            {
                refuse(&cmd, monotonic_ns(), "the job thread is gone", version);
                continue;
            }
            now_doing = Stage::Planning {
                cmd,
                start_ns: monotonic_ns(),
            };
        }
        while let Ok(d) = done_rx.try_recv() {
            match d {
                Done::Planned { cmd, job } => {
                    let Stage::Planning { start_ns, .. } = now_doing else {
                        continue; // halted meanwhile
                    };
                    let span = tracing::info_span!("cycle", cycle_id = cmd.cycle_id, stage = "arm");
                    let _g = span.enter();
                    if job.result.outcome == outcome::ABORTED {
                        refuse(&cmd, start_ns, &job.result.why, version);
                        now_doing = Stage::Idle;
                        continue;
                    }
                    tracing::info!(
                        kind = cmd.kind,
                        strategy = cmd.strategy,
                        duration_s = job.path.duration_s(),
                        expected = %job.result.why,
                        "arm job started"
                    );
                    match arm.load_trajectory(&job.path.poses()[1..]) {
                        Ok(()) => {
                            now_doing = Stage::Moving {
                                cmd,
                                result: job.result,
                                start_ns,
                            }
                        }
                        Err(e) => {
                            refuse(
                                &cmd,
                                start_ns,
                                &format!("trajectory refused by the arm: {e}"),
                                version,
                            );
                            now_doing = Stage::Idle;
                        }
                    }
                }
                Done::Applied {
                    cmd,
                    code,
                    world_version,
                    result,
                    parts_left,
                } => {
                    let Stage::Applying { start_ns } = now_doing else {
                        continue;
                    };
                    version = world_version;
                    tracing::info!(
                        cycle_id = cmd.cycle_id,
                        outcome = code,
                        why = %result.why,
                        placement_error_mm = result.placement.position_m() * 1e3,
                        placement_error_deg = result.placement.yaw_rad.abs().to_degrees(),
                        took_s = (monotonic_ns() - start_ns) as f64 * 1e-9,
                        parts_in_bin = parts_left,
                        "arm job done"
                    );
                    send_outcome(&outcome_pub, &cmd, start_ns, code, version, Some(&result));
                    summary.jobs += 1;
                    now_doing = Stage::Idle;
                }
            }
        }
        let st = arm.advance(dt * cfg.motion.time_scale);
        if !st.moving
            && matches!(now_doing, Stage::Moving { .. })
            && let Stage::Moving {
                cmd,
                result,
                start_ns,
            } = std::mem::replace(&mut now_doing, Stage::Idle)
        {
            if work_tx
                .send(Work::Apply {
                    cmd,
                    result: result.clone(),
                })
                .is_ok()
            {
                now_doing = Stage::Applying { start_ns };
            } else {
                refuse(&cmd, start_ns, "the job thread is gone", version);
            }
        }
        if tick.is_multiple_of(status_every) {
            let t = &lp.total;
            let s = ArmStatus {
                t_ns: monotonic_ns(),
                cycle_id: current,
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
    drop(work_tx);
    let _ = jobs.join();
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
    cmd: &ArmCommand,
    start_ns: u64,
    code: u32,
    world_version: u64,
    res: Option<&JobResult>,
) {
    let o = PickOutcome {
        stamp: StageStamp {
            cycle_id: cmd.cycle_id,
            capture_ns: cmd.release.capture_ns,
            start_ns,
            end_ns: monotonic_ns(),
        },
        outcome: code,
        strategy: cmd.strategy,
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
