//! `pickcell run` (the daemon: stages, supervisor, order mode) and `pickcell stage …`, the entry
//! of every stage process.

use super::*;

pub(crate) fn run(a: RunArgs, json_logs: bool) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let cell_name = a.cell.clone().unwrap_or_else(|| cfg.cell.name.clone());
    let hz = check_hz(a.stream.unwrap_or(cfg.ingest.stream_hz))?;
    let cell = Cell::new(&cell_name)?;
    // Observers (a probe, an operator station) of an earlier run detach once they see it gone.
    let t0 = std::time::Instant::now();
    while cell.cell_nodes_alive() == 0
        && cell.alive_nodes() > 0
        && t0.elapsed() < Duration::from_secs(3)
    {
        std::thread::sleep(Duration::from_millis(50));
    }
    // A crashed earlier run of this cell may have left shared memory behind.
    match cell.reset_stale() {
        Ok(0) => {}
        Ok(n) => tracing::warn!(
            files = n,
            "removed shared memory left by an earlier run of this cell"
        ),
        Err(live) => bail!(
            "cell '{cell_name}' is already running ({live} live processes); stop it first or pick another name with --cell"
        ),
    }
    let mut child_args = vec!["--cell".to_string(), cell_name.clone()];
    if cfg.path.is_file() {
        let abs = std::fs::canonicalize(&cfg.path)
            .with_context(|| format!("resolving {}", cfg.path.display()))?;
        child_args.extend(["--config".to_string(), abs.display().to_string()]);
    }
    for s in &a.config.set {
        child_args.extend(["--set".to_string(), s.clone()]);
    }
    if json_logs {
        child_args.push("--json-logs".into());
    }
    let exe = std::env::current_exe().context("locating the pickcell executable")?;
    let stage_spec = |name: &str,
                      kind: u32,
                      custom: &Option<runtime::config::StageCommand>,
                      extra: &[String]| {
        let (program, mut args) = match custom {
            Some(c) if !c.command.is_empty() => {
                (PathBuf::from(&c.command[0]), c.command[1..].to_vec())
            }
            _ => (exe.clone(), vec!["stage".to_string(), name.to_string()]),
        };
        args.extend(child_args.iter().cloned());
        args.extend(extra.iter().cloned());
        supervisor::StageSpec {
            name: name.into(),
            kind,
            program,
            args,
        }
    };
    // Orders need the whole pipeline; with a stage switched off the daemon only runs capture
    // cycles (useful to test a camera or a stage alone).
    let pipeline = cfg.matcher.enabled && cfg.gate.enabled && cfg.planner.enabled;
    let order_mode = hz == 0.0 && a.frames.is_none() && pipeline;
    if hz == 0.0 && a.frames.is_none() && !pipeline {
        if a.exit_when_idle {
            bail!(
                "order mode needs the matcher, gate and planner stages ([matcher] / [gate] / [planner] enabled = true); use --frames N for a dry run or --stream HZ"
            );
        }
        tracing::warn!(
            "matcher, gate or planner disabled: no orders are worked on; capture cycles run until SIGTERM"
        );
    }
    let mut ingest_args = vec!["--stream".to_string(), hz.to_string()];
    if order_mode {
        ingest_args.push("--shared-world".into());
    }
    let swap = supervisor::swap::SwapSetup {
        rules: supervisor::swap::SwapRules {
            shadow_cycles: cfg.planner.swap_shadow_cycles,
            timeout_ns: (cfg.planner.swap_timeout_s * 1e9) as u64,
            deadline_ns: (cfg.cell.cycle_deadline_ms * 1e6) as u64,
            budget_ns: (cfg.planner.budget_ms * 1e6) as u64,
            truth_min: cfg.planner.swap_truth_min,
        },
        pickcell: exe.clone(),
        cell_args: child_args.clone(),
        truth: swap_truth(&cfg, &cell_name, order_mode)?,
    };
    let mut specs = vec![stage_spec(
        "ingest",
        shared_types::stage::INGEST,
        &cfg.stages.ingest,
        &ingest_args,
    )];
    if cfg.matcher.enabled {
        specs.push(stage_spec(
            "matcher",
            shared_types::stage::MATCHER,
            &cfg.stages.matcher,
            &[],
        ));
    }
    let gate_on = cfg.matcher.enabled && cfg.gate.enabled;
    if gate_on {
        // Refuse to start a cell whose order asks for a part the gate cannot judge.
        for item in &cfg.order.items {
            let c = gate::Calibration::load(&cfg.calibration_dir(), &item.part)?;
            // A calibration for another camera judges with the wrong idea of a right match.
            if let CameraSection::Sim(cam) = &cfg.camera
                && let Some(d) = c.camera.mismatch(cam)
            {
                tracing::warn!(
                    part = %item.part,
                    difference = %d,
                    fix = %format!("pickcell calibrate --part {} --config {}", item.part, cfg.path.display()),
                    "the gate calibration was made for another camera; the gate will misjudge until it is recalibrated"
                );
            }
        }
        specs.push(stage_spec(
            "gate",
            shared_types::stage::GATE,
            &cfg.stages.gate,
            &[],
        ));
    }
    let planner_on = gate_on && cfg.planner.enabled;
    if planner_on {
        specs.push(stage_spec(
            "planner",
            shared_types::stage::PLANNER,
            &cfg.stages.planner,
            &["--generation".into(), "1".into()],
        ));
    }
    if order_mode {
        specs.push(stage_spec(
            "arm",
            shared_types::stage::ARM,
            &cfg.stages.arm,
            &[],
        ));
        if cfg.operator.kind == "sim" {
            specs.push(stage_spec(
                "operator",
                shared_types::stage::OPERATOR,
                &None,
                &[],
            ));
        }
        let liveness = liveness_of(&cfg);
        return orders::run_orders(
            &cfg,
            &cell,
            &cell_name,
            specs,
            liveness,
            a.exit_when_idle,
            swap,
        );
    }
    let liveness = liveness_of(&cfg);
    let stages = supervisor::Stages::start(specs, liveness)?;
    let opts = supervisor::RunOptions {
        stream: hz > 0.0,
        frames: a.frames,
        cycle_deadline: Duration::from_secs_f64(cfg.cell.cycle_deadline_ms * 1e-3),
        first_cycle_id: 1,
        part: shared_types::Name32::new(cfg.order.first_part()),
        await_detections: cfg.matcher.enabled,
        await_verdicts: gate_on,
        await_plans: planner_on,
        active_generation: 1,
        low_sigma_m: cfg.planner.low_sigma_mm * 1e-3,
        accept_probability: cfg.gate.accept_probability,
        swap,
        journal_path: Some(cfg.journal_path(&cell_name)),
    };
    let result = supervisor::run_cell(&cell, stages, &opts);
    // Every process of the cell has ended: remove all it left, as the next start of the cell
    // would. The dead-node cleanup alone left a crashed stage's node files once (a stage that
    // crashed as the cell stopped, under load: a node iceoryx2 did not list as dead).
    let _ = cell.reset_stale();
    let s = result?;
    let ms = |ns: u64| ns as f64 / 1e6;
    println!(
        "pickcell run: cell '{}' ({} mode)",
        cell_name,
        if hz > 0.0 { "stream" } else { "order" }
    );
    println!("  frames                 {}", s.frames);
    if cfg.matcher.enabled {
        println!("  cycles                 {}", s.cycles);
        println!(
            "  with detections        {} (part '{}')",
            s.detected,
            cfg.order.first_part()
        );
        println!(
            "  capture → detections   p50 {:.2} ms   p99 {:.2} ms",
            ms(s.capture_to_detection_ns.quantile(0.5)),
            ms(s.capture_to_detection_ns.quantile(0.99)),
        );
    }
    if gate_on {
        let mut why: Vec<String> = s
            .low_confidence
            .iter()
            .map(|(r, n)| format!("{n} {}", shared_types::reason::name(*r)))
            .collect();
        why.sort();
        println!(
            "  verdicts               {} accepted, {} low confidence{}",
            s.accepted,
            s.low_confidence.values().sum::<u64>(),
            if why.is_empty() {
                String::new()
            } else {
                format!(" ({})", why.join(", "))
            }
        );
        println!(
            "  capture → verdict      p50 {:.2} ms   p99 {:.2} ms",
            ms(s.capture_to_verdict_ns.quantile(0.5)),
            ms(s.capture_to_verdict_ns.quantile(0.99)),
        );
    }
    if planner_on {
        println!(
            "  plans                  {} released, {} no plan → randomize, {} no plan → person{}",
            s.released,
            s.randomize,
            s.no_plan_intervention,
            if s.stale_generation > 0 {
                format!(", {} from an inactive generation", s.stale_generation)
            } else {
                String::new()
            }
        );
        println!(
            "  capture → release      p50 {:.2} ms   p99 {:.2} ms",
            ms(s.capture_to_release_ns.quantile(0.5)),
            ms(s.capture_to_release_ns.quantile(0.99)),
        );
    }
    println!("  deadline misses        {}", s.deadline_misses);
    if !s.shed.is_empty() || s.lost > 0 {
        let mut by: Vec<(u32, u64)> = s.shed.iter().map(|(k, n)| (*k, *n)).collect();
        by.sort();
        let names = [
            "",
            "ingest",
            "matcher",
            "gate",
            "planner",
            "arm",
            "supervisor",
        ];
        println!(
            "  shed                   {} (a stage took a newer cycle: {}), {} lost with a stage that died",
            s.shed.values().sum::<u64>(),
            by.iter()
                .map(|(k, n)| format!("{} {n}", names.get(*k as usize).unwrap_or(&"?")))
                .collect::<Vec<_>>()
                .join(", "),
            s.lost
        );
    }
    println!("  stage restarts         {}", s.restarts);
    print!("{}", supervisor::swap::report_lines(&s.swaps));
    println!(
        "  capture → supervisor   p50 {:.2} ms   p99 {:.2} ms   max {:.2} ms",
        ms(s.capture_to_receipt_ns.quantile(0.5)),
        ms(s.capture_to_receipt_ns.quantile(0.99)),
        ms(s.capture_to_receipt_ns.max()),
    );
    if s.interrupted {
        println!("  stopped by signal");
    }
    if let Some(why) = &s.held {
        println!("  HOLD                   {why}");
        bail!("the cell held: {why}");
    }
    Ok(())
}

impl StageArgs {
    /// The stage's config and cell.
    pub(crate) fn open(&self) -> Result<(CellConfig, Cell)> {
        let cfg = load_config(&self.config)?;
        let cell = Cell::new(self.cell.as_deref().unwrap_or(&cfg.cell.name))?;
        Ok((cfg, cell))
    }
}

/// The true scene a planner in shadow has its picks judged on: with the simulated camera, the
/// world file the simulated arm keeps (order mode) or the config's bin (the stream-mode camera
/// renders it unchanged); none with recorded clouds or with the check switched off.
pub(crate) fn swap_truth(
    cfg: &CellConfig,
    cell: &str,
    order_mode: bool,
) -> Result<Option<supervisor::truth::PlanTruth>> {
    use supervisor::truth::{PlanTruth, TruthScene};
    if !matches!(cfg.camera, CameraSection::Sim(_)) || cfg.planner.swap_truth_min <= 0.0 {
        return Ok(None);
    }
    let source = if order_mode {
        TruthScene::World {
            world: hw::world::SharedWorld::new(cfg.world_path(cell)),
            bin: cfg.bin.clone(),
            models: cfg.scene_models()?.0,
        }
    } else {
        TruthScene::Fixed(std::sync::Arc::new(ingest::fresh_scene(cfg)?))
    };
    Ok(Some(PlanTruth::new(source, cfg.gripper.gripper())))
}

pub(crate) fn stage_ingest(a: IngestArgs) -> Result<()> {
    let (cfg, cell) = a.stage.open()?;
    let hz = check_hz(a.stream.unwrap_or(cfg.ingest.stream_hz))?;
    let opts = ingest::IngestOptions {
        mode: if hz > 0.0 {
            ingest::Mode::Stream(hz)
        } else {
            ingest::Mode::Order
        },
        first_cycle_id: a.first_cycle_id,
        stream_part: shared_types::Name32::new(cfg.order.first_part()),
        frames: a.frames,
        shared_world: a.shared_world,
    };
    ingest::run(&cfg, &cell, &opts)?;
    Ok(())
}

pub(crate) fn stage_matcher(a: StageArgs) -> Result<()> {
    let (cfg, cell) = a.open()?;
    matcher::stage::run(&cfg, &cell)?;
    Ok(())
}

pub(crate) fn stage_planner(a: PlannerStageArgs) -> Result<()> {
    let (cfg, cell) = a.stage.open()?;
    planner::stage::run(&cfg, &cell, a.generation)?;
    Ok(())
}

pub(crate) fn stage_gate(a: StageArgs) -> Result<()> {
    let (cfg, cell) = a.open()?;
    gate::stage::run(&cfg, &cell)?;
    Ok(())
}

/// The restart and shutdown rules of the cell's `[cell]` section.
fn liveness_of(cfg: &CellConfig) -> supervisor::Liveness {
    supervisor::Liveness {
        heartbeat_timeout: Duration::from_secs_f64(cfg.cell.heartbeat_timeout_ms * 1e-3),
        max_restarts: cfg.cell.max_restarts,
        restart_window: Duration::from_secs_f64(cfg.cell.restart_window_s),
        restart_backoff: Duration::from_secs_f64(cfg.cell.restart_backoff_ms * 1e-3),
        shutdown_grace: Duration::from_secs_f64(cfg.cell.shutdown_grace_ms * 1e-3),
    }
}
