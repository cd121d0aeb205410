//! `pickcell`: the cell daemon, its control CLI, and the entry point of every stage process
//! (`pickcell stage ingest …` is spawned by the daemon as a separate OS process).

mod orders;
mod probe;
mod station;
mod swap;

use anyhow::{Context, Result, bail};
use clap::{Args, Parser, Subcommand};
use core::time::Duration;
use hw::Camera;
use hw::camera::CameraInfo;
use hw::geom::row_major_from_iso;
use hw::part::PartModel;
use hw::scene::{Layout, SimScene};
use hw::sim_camera::SimCamera;
use runtime::Cell;
use runtime::config::{CameraSection, CellConfig};
use shared_types::PointXyz;
use std::path::{Path, PathBuf};
use std::sync::Arc;

/// pickcell: a cell controller for robotic bin-picking from mixed bins (Kaipa et al. 2016).
///
/// The daemon (`pickcell run`) starts each stage as its own process; stages exchange point clouds
/// through iceoryx2 shared memory. Without --config, ./config/cell.toml is used if present, else
/// the default compiled into the binary (simulated camera and arm).
#[derive(Parser)]
#[command(name = "pickcell", version, propagate_version = true)]
struct Cli {
    /// Log as JSON lines instead of human-readable text (stderr).
    #[arg(long, global = true)]
    json_logs: bool,
    #[command(subcommand)]
    command: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Run the cell daemon: start the stage processes and work through the configured order and
    /// those sent with `pickcell order submit` (Fig. 7: pick, fine-position, ask a person,
    /// randomize the bin), resuming an unfinished order from the journal; stop cleanly on
    /// SIGTERM/SIGINT. --frames N: a dry run without the arm; --stream HZ: stream mode.
    Run(RunArgs),
    /// Simulated scenes: export a frame and its ground truth.
    Scene {
        #[command(subcommand)]
        command: SceneCmd,
    },
    /// Run one stage process (the daemon starts these; useful for debugging a stage alone).
    Stage {
        #[command(subcommand)]
        stage: StageCmd,
    },
    /// Find a part in a recorded cloud (offline matcher, §4.1) and print the detections.
    Match(MatchArgs),
    /// Match, then judge each detection with the confidence gate (§4.2): signature,
    /// dissimilarity, verdict.
    Gate(MatchArgs),
    /// Calibrate the gate for a part (§4.2): synthetic reference clouds → μ, σ, σ_p, σ_o, written
    /// to the calibration folder.
    Calibrate(CalibrateArgs),
    /// Match, gate and plan a pick (§5) in a recorded cloud; on a scene export, also execute the
    /// plan against the true scene.
    Plan(PlanArgs),
    /// Parameter sweeps that reproduce figures of the paper.
    Sweep {
        #[command(subcommand)]
        what: SweepCmd,
    },
    /// Orders of a running daemon.
    Order {
        #[command(subcommand)]
        command: orders::OrderCmd,
    },
    /// Ask a running daemon what it is doing (order, item, progress, planner generation).
    Status(orders::ClientArgs),
    /// The web operator station (§7): answers the intervention requests of every cell on this
    /// host from a browser (loopback, behind a token printed at start).
    OperatorStation(StationArgs),
    /// Swap a running cell's planner process (shadow, then active at a cycle boundary).
    Swap {
        #[command(subcommand)]
        what: swap::SwapCmd,
    },
    /// Attach a passive latency probe to a running cell: per-stage and capture → release
    /// latency, cycle rate, shed cycles, deadline misses by stage, restarts, refreshed live.
    Probe(ProbeArgs),
    /// Print a cell's journal: orders, items, and the last cycles with their outcomes.
    Journal(orders::JournalArgs),
    /// Characterisations of the cell that feed its decisions.
    Characterize {
        #[command(subcommand)]
        what: orders::CharacterizeCmd,
    },
    /// List the part types of the parts folder.
    Parts(ConfigArgs),
    /// Print the service catalogue and every message's field layout (Markdown), for clients in other languages.
    Services,
    /// How a stage does on labelled data of any origin.
    Evaluate {
        #[command(subcommand)]
        what: EvaluateCmd,
    },
}

#[derive(Args)]
struct StationArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Address to listen on (loopback by default: put a proxy with TLS in front to serve
    /// another machine).
    #[arg(long, default_value = "127.0.0.1:8470")]
    bind: String,
    /// The token every page and API call must carry (default: a random one, printed).
    #[arg(long)]
    token: Option<String>,
    /// Serve only the cells whose name starts with this (default: every cell of the host).
    #[arg(long, value_name = "PREFIX", default_value = "")]
    cells: String,
}

#[derive(Args)]
struct ProbeArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// The cell (default: cell.name of the config).
    #[arg(long, value_name = "NAME")]
    cell: Option<String>,
    /// Exit with a summary after this many seconds (else: when the cell stops, or on Ctrl-C).
    #[arg(long, value_name = "S")]
    duration: Option<f64>,
    /// One JSON object per second, and the summary as JSON.
    #[arg(long)]
    json: bool,
    /// The sliding window, cycles.
    #[arg(long, default_value_t = 300)]
    window: usize,
    /// On exit, write the window's latency histograms (per stage and capture → release) to
    /// this PNG, labelled.
    #[arg(long, value_name = "FILE.png")]
    histogram: Option<PathBuf>,
}

#[derive(Subcommand)]
enum EvaluateCmd {
    /// The gate on recorded frames with known poses: every detection of every part judged with
    /// the configured calibrations and labelled by the truth; prints the confusion table and the
    /// accept-level sweep (false accepts vs false rejects).
    Gate(EvaluateGateArgs),
}

#[derive(Args)]
struct EvaluateGateArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Scene-export folders (cloud.ply + truth.toml), or folders of them.
    #[arg(long, value_name = "DIR", num_args = 1.., required = true)]
    dataset: Vec<PathBuf>,
    /// Part types to search for in every frame (default: every part type of the parts folder;
    /// a part absent from a frame makes each of its detections wrong).
    #[arg(long, value_delimiter = ',')]
    part: Vec<String>,
    /// Also print one JSON object per detection.
    #[arg(long)]
    json: bool,
}

#[derive(Args, Clone)]
struct ConfigArgs {
    /// Cell configuration file (default: ./config/cell.toml, else the embedded default).
    #[arg(long, value_name = "FILE")]
    config: Option<PathBuf>,
    /// Set one config key over the file, `section.key=VALUE` (repeatable; the result is
    /// checked like the file), e.g. `--set planner.trials=50`.
    #[arg(long = "set", value_name = "KEY=VALUE")]
    set: Vec<String>,
}

#[derive(Args)]
struct RunArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Cell name (prefix of its services and shared memory); overrides cell.name.
    #[arg(long, value_name = "NAME")]
    cell: Option<String>,
    /// Stream mode: the camera free-runs at HZ and every frame is processed (overrides ingest.stream-hz).
    #[arg(long, value_name = "HZ")]
    stream: Option<f64>,
    /// Dry run: N perception-and-planning cycles of the first order part; the arm does not move
    /// and no order is worked on.
    #[arg(long, value_name = "N", conflicts_with = "exit_when_idle")]
    frames: Option<u64>,
    /// Order mode: finish the configured order (or resume an unfinished one), then exit with a
    /// summary instead of waiting for `pickcell order submit`.
    #[arg(long)]
    exit_when_idle: bool,
}

#[derive(Args)]
struct MatchArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// A `scene export` folder (cloud.ply + truth.toml); also prints the error against the truth.
    #[arg(long, value_name = "DIR", conflicts_with_all = ["cloud", "camera"])]
    scene: Option<PathBuf>,
    /// A cloud (PLY, base frame, organised or not).
    #[arg(long, value_name = "FILE.ply", requires = "camera")]
    cloud: Option<PathBuf>,
    /// Camera file with a [camera] table (pose, intrinsics) for --cloud.
    #[arg(long, value_name = "FILE.toml")]
    camera: Option<PathBuf>,
    /// Part type to find (a settings file in the parts folder).
    #[arg(long)]
    part: String,
    /// Print a JSON array, one object per detection.
    #[arg(long)]
    json: bool,
}

#[derive(Subcommand)]
enum SweepCmd {
    /// Fig. 22: success probability of a fixed good plan vs positional σ (0–20 mm, orientation
    /// σ 4°) in four bins; writes CSV.
    Uncertainty(SweepArgs),
}

#[derive(Args)]
struct SweepArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Part type of the four bins.
    #[arg(long, default_value = "calibration-block")]
    part: String,
    /// Monte-Carlo trials per point.
    #[arg(long, default_value_t = 500)]
    trials: usize,
    /// Output CSV file.
    #[arg(long, value_name = "FILE.csv", default_value = "fig22-uncertainty.csv")]
    out: PathBuf,
}

#[derive(Args)]
struct PlanArgs {
    #[command(flatten)]
    target: MatchArgs,
    /// Position σ to plan with, mm (default: the gate's).
    #[arg(long)]
    sigma_mm: Option<f64>,
    /// Orientation σ to plan with, degrees (default: the gate's).
    #[arg(long)]
    sigma_deg: Option<f64>,
}

#[derive(Args)]
struct CalibrateArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Part type to calibrate.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    part: Option<String>,
    /// Calibrate every part type of the parts folder (with --from-journal: every one the cell
    /// kept frames of).
    #[arg(long)]
    all: bool,
    /// Synthetic reference clouds per part.
    #[arg(long, default_value_t = 100)]
    samples: usize,
    /// Seed of the reference clouds (same seed, same camera → same file).
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Image width of the reference clouds (default: the configured camera's).
    #[arg(long)]
    width: Option<u32>,
    /// Write into this folder instead of the configured calibration folder.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
    /// Calibrate from recorded frames with known poses (scene-export folders: cloud.ply,
    /// truth.toml) instead of synthetic clouds.
    #[arg(long, value_name = "DIR", num_args = 1.., conflicts_with = "all")]
    recordings: Vec<PathBuf>,
    /// Refit from what the cell saw: the synthetic cold start plus the frames the cell kept
    /// (singulated picks, operator poses the matcher confirmed; gate.keep-examples-mb).
    #[arg(long, conflicts_with = "recordings")]
    from_journal: bool,
    /// The cell whose kept frames --from-journal reads (default: cell.name).
    #[arg(long, value_name = "NAME", requires = "from_journal")]
    cell: Option<String>,
    /// --from-journal: how much the kept frames' right matches weigh against the synthetic
    /// ones (1: as much as all of them together).
    #[arg(long, default_value_t = 1.0, requires = "from_journal")]
    journal_weight: f64,
}

#[derive(Subcommand)]
enum SceneCmd {
    /// Render one simulated frame: DIR/cloud.ply (organised, base frame), DIR/truth.toml (camera and
    /// true part poses) and DIR/parts/ (the meshes and settings used).
    Export(ExportArgs),
}

#[derive(Args)]
struct ExportArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Seed of the bin.
    #[arg(long)]
    seed: u64,
    /// Output folder (created).
    #[arg(long, value_name = "DIR")]
    out: PathBuf,
    /// Part types, comma separated (default: the [scene] parts of the config).
    #[arg(long, value_delimiter = ',', value_name = "A,B,…")]
    parts: Option<Vec<String>>,
    /// Instances of each part type (default: 2 with --parts, else the config's counts).
    #[arg(long, value_name = "N")]
    count: Option<u32>,
    /// "piled" or "separated" (default: the config's).
    #[arg(long)]
    layout: Option<String>,
}

#[derive(Subcommand)]
enum StageCmd {
    /// Camera ingest: frames from the configured camera into the cloud service.
    Ingest(IngestArgs),
    /// Matcher: finds the cycle's part in each cloud and publishes detections.
    Matcher(StageArgs),
    /// Gate: judges each cycle's detections against its cloud and publishes a verdict.
    Gate(StageArgs),
    /// Planner: plans a pick for each accepted verdict and publishes it.
    Planner(PlannerStageArgs),
    /// Arm: executes released plans at the control rate, fine-positions, randomizes the bin.
    Arm(StageArgs),
    /// The simulated operator: answers intervention requests (true pose + noise, after a delay).
    Operator(StageArgs),
}

#[derive(Args)]
struct PlannerStageArgs {
    #[command(flatten)]
    stage: StageArgs,
    /// Planner generation this process publishes under (the supervisor releases only the
    /// active one).
    #[arg(long, default_value_t = 1)]
    generation: u64,
}

#[derive(Args)]
struct StageArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Cell name (default: cell.name of the config).
    #[arg(long, value_name = "NAME")]
    cell: Option<String>,
}

#[derive(Args)]
struct IngestArgs {
    #[command(flatten)]
    stage: StageArgs,
    /// Free-run at HZ (0 = order mode, one frame per capture trigger).
    #[arg(long, value_name = "HZ")]
    stream: Option<f64>,
    /// First cycle id in stream mode.
    #[arg(long, default_value_t = 1)]
    first_cycle_id: u64,
    /// Stop after N frames.
    #[arg(long)]
    frames: Option<u64>,
    /// A simulated camera follows the shared world file the simulated arm changes.
    #[arg(long)]
    shared_world: bool,
}

fn load_config(a: &ConfigArgs) -> Result<CellConfig> {
    Ok(CellConfig::load_with(a.config.as_deref(), &a.set)?)
}

fn main() -> std::process::ExitCode {
    let cli = Cli::parse();
    runtime::init_tracing(cli.json_logs);
    let r = match cli.command {
        Cmd::Run(a) => run(a, cli.json_logs),
        Cmd::Scene {
            command: SceneCmd::Export(a),
        } => export(a),
        Cmd::Stage {
            stage: StageCmd::Ingest(a),
        } => stage_ingest(a),
        Cmd::Stage {
            stage: StageCmd::Matcher(a),
        } => stage_matcher(a),
        Cmd::Stage {
            stage: StageCmd::Gate(a),
        } => stage_gate(a),
        Cmd::Stage {
            stage: StageCmd::Planner(a),
        } => stage_planner(a),
        Cmd::Stage {
            stage: StageCmd::Arm(a),
        } => a
            .open()
            .and_then(|(cfg, cell)| Ok(arm::stage::run(&cfg, &cell).map(|_| ())?)),
        Cmd::Stage {
            stage: StageCmd::Operator(a),
        } => a
            .open()
            .and_then(|(cfg, cell)| Ok(operator::run(&cfg, &cell).map(|_| ())?)),
        Cmd::Order { command } => orders::order_cmd(command),
        Cmd::Status(a) => orders::status_cmd(a),
        Cmd::Swap { what } => swap::swap_cmd(what),
        Cmd::OperatorStation(a) => {
            load_config(&a.config).and_then(|cfg| station::run(&a.bind, a.token, &a.cells, &cfg))
        }
        Cmd::Journal(a) => orders::journal_cmd(a),
        Cmd::Characterize { what } => orders::characterize_cmd(what),
        Cmd::Match(a) => match_cmd(a),
        Cmd::Gate(a) => gate_cmd(a),
        Cmd::Calibrate(a) => calibrate_cmd(a),
        Cmd::Plan(a) => plan_cmd(a),
        Cmd::Sweep {
            what: SweepCmd::Uncertainty(a),
        } => sweep_uncertainty(a),
        Cmd::Parts(a) => parts(a),
        Cmd::Probe(a) => probe_cmd(a),
        Cmd::Services => {
            print!("{}", runtime::layout::services_markdown());
            Ok(())
        }
        Cmd::Evaluate {
            what: EvaluateCmd::Gate(a),
        } => evaluate_gate(a),
    };
    match r {
        Ok(()) => std::process::ExitCode::SUCCESS,
        Err(e) => {
            eprintln!("error: {}", error_text(&e));
            std::process::ExitCode::FAILURE
        }
    }
}

/// An error with its causes, each said once: the library errors already name their cause in
/// their own text, so a cause that the text before it contains is not repeated.
fn error_text(e: &anyhow::Error) -> String {
    let mut out = String::new();
    for cause in e.chain() {
        let s = cause.to_string();
        if out.contains(&s) {
            continue;
        }
        if !out.is_empty() {
            out.push_str(": ");
        }
        out.push_str(&s);
    }
    out
}

fn probe_cmd(a: ProbeArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let cell = a.cell.clone().unwrap_or_else(|| cfg.cell.name.clone());
    if a.duration.is_some_and(|d| !(d > 0.0 && d.is_finite())) {
        bail!(
            "--duration {:?}: give a positive number of seconds",
            a.duration
        );
    }
    probe::probe(&cell, a.duration, a.json, a.window, a.histogram.as_deref())
}

fn check_hz(hz: f64) -> Result<f64> {
    if !(0.0..=1000.0).contains(&hz) {
        bail!("--stream {hz}: the rate must be between 0 (order mode) and 1000 Hz");
    }
    Ok(hz)
}

fn run(a: RunArgs, json_logs: bool) -> Result<()> {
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
        let liveness = supervisor::Liveness {
            heartbeat_timeout: Duration::from_secs_f64(cfg.cell.heartbeat_timeout_ms * 1e-3),
            max_restarts: cfg.cell.max_restarts,
            restart_window: Duration::from_secs_f64(cfg.cell.restart_window_s),
            restart_backoff: Duration::from_secs_f64(cfg.cell.restart_backoff_ms * 1e-3),
            shutdown_grace: Duration::from_secs_f64(cfg.cell.shutdown_grace_ms * 1e-3),
        };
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
    let liveness = supervisor::Liveness {
        heartbeat_timeout: Duration::from_secs_f64(cfg.cell.heartbeat_timeout_ms * 1e-3),
        max_restarts: cfg.cell.max_restarts,
        restart_window: Duration::from_secs_f64(cfg.cell.restart_window_s),
        restart_backoff: Duration::from_secs_f64(cfg.cell.restart_backoff_ms * 1e-3),
        shutdown_grace: Duration::from_secs_f64(cfg.cell.shutdown_grace_ms * 1e-3),
    };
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
    cell.remove_leftovers();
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
            ms(supervisor::quantile(&s.capture_to_detection_ns, 0.5)),
            ms(supervisor::quantile(&s.capture_to_detection_ns, 0.99)),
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
            ms(supervisor::quantile(&s.capture_to_verdict_ns, 0.5)),
            ms(supervisor::quantile(&s.capture_to_verdict_ns, 0.99)),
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
            ms(supervisor::quantile(&s.capture_to_release_ns, 0.5)),
            ms(supervisor::quantile(&s.capture_to_release_ns, 0.99)),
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
        ms(supervisor::quantile(&s.capture_to_receipt_ns, 0.5)),
        ms(supervisor::quantile(&s.capture_to_receipt_ns, 0.99)),
        ms(s.capture_to_receipt_ns.iter().copied().max().unwrap_or(0)),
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
    fn open(&self) -> Result<(CellConfig, Cell)> {
        let cfg = load_config(&self.config)?;
        let cell = Cell::new(self.cell.as_deref().unwrap_or(&cfg.cell.name))?;
        Ok((cfg, cell))
    }
}

/// The true scene a planner in shadow has its picks judged on: with the simulated camera, the
/// world file the simulated arm keeps (order mode) or the config's bin (the stream-mode camera
/// renders it unchanged); none with recorded clouds or with the check switched off.
fn swap_truth(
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
    Ok(Some(PlanTruth::new(
        source,
        planner::stage::gripper_for(cfg),
    )))
}

fn stage_ingest(a: IngestArgs) -> Result<()> {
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

fn stage_matcher(a: StageArgs) -> Result<()> {
    let (cfg, cell) = a.open()?;
    matcher::stage::run(&cfg, &cell)?;
    Ok(())
}

fn stage_planner(a: PlannerStageArgs) -> Result<()> {
    let (cfg, cell) = a.stage.open()?;
    planner::stage::run(&cfg, &cell, a.generation)?;
    Ok(())
}

fn stage_gate(a: StageArgs) -> Result<()> {
    let (cfg, cell) = a.open()?;
    gate::stage::run(&cfg, &cell)?;
    Ok(())
}

fn evaluate_gate(a: EvaluateGateArgs) -> Result<()> {
    use gate::dataset::Confusion;
    use std::io::Write;
    let cfg = load_config(&a.config)?;
    let parts = if a.part.is_empty() {
        cfg.all_part_names()?
    } else {
        a.part.clone()
    };
    let dirs = gate::dataset::recording_dirs(&a.dataset)?;
    let mut progress = |done: usize, total: usize| {
        eprint!("\revaluate gate: recording {done}/{total}");
        let _ = std::io::stderr().flush();
    };
    let judged = gate::dataset::evaluate(&cfg, &dirs, &parts, &mut progress)?;
    eprintln!();
    if a.json {
        for j in &judged {
            println!(
                "{}",
                serde_json::json!({
                    "recording": j.recording.display().to_string(),
                    "part": j.part,
                    "probability": j.probability,
                    "accepted": j.accepted,
                    "occluded": j.occluded,
                    "right": j.right,
                })
            );
        }
    }
    let c = Confusion::of(&judged, |j| j.accepted);
    println!(
        "gate on {} recordings, {} part types, {} detections (accept level {:.2}, filtered limit {:.2}):",
        dirs.len(),
        parts.len(),
        judged.len(),
        cfg.gate.accept_probability,
        cfg.gate.max_filtered
    );
    println!("               accepted   refused");
    println!("  right       {:9} {:9}", c.right_accepted, c.right_refused);
    println!("  wrong       {:9} {:9}", c.wrong_accepted, c.wrong_refused);
    println!(
        "  false accepts {:.1} % of detections, false rejects {:.1} % of right detections",
        100.0 * c.false_accept_rate(),
        100.0 * c.false_reject_rate()
    );
    println!("  accept-level sweep (the filtered limit kept):");
    for level in [0.3, 0.5, 0.6, 0.7, 0.8, 0.9, 0.95, 0.99] {
        let s = Confusion::of(&judged, |j| !j.occluded && j.probability >= level);
        println!(
            "    {level:.2}: false accepts {:5.1} %, false rejects {:5.1} %",
            100.0 * s.false_accept_rate(),
            100.0 * s.false_reject_rate()
        );
    }
    Ok(())
}

fn calibrate_cmd(a: CalibrateArgs) -> Result<()> {
    use std::io::Write;
    let cfg = load_config(&a.config)?;
    let parts = match &a.part {
        Some(p) => vec![p.clone()],
        None => cfg.all_part_names()?,
    };
    if a.samples < 3 {
        bail!("--samples {}: need at least 3 reference clouds", a.samples);
    }
    let dir = a.out.clone().unwrap_or_else(|| cfg.calibration_dir());
    let opts = gate::calibrate::CalibrateOptions {
        samples: a.samples,
        seed: a.seed,
        width: a.width,
        calibration_object: (!cfg.gate.calibration_object.is_empty())
            .then(|| cfg.gate.calibration_object.clone()),
        journal_weight: a.journal_weight,
        ..Default::default()
    };
    for part in parts {
        let t = std::time::Instant::now();
        let mut progress = |done: usize, total: usize| {
            if done == total || done.is_multiple_of((total / 20).max(1)) {
                eprint!("\rcalibrate {part}: frame {done}/{total}");
                let _ = std::io::stderr().flush();
            }
        };
        let c = if a.from_journal {
            let cell = a.cell.clone().unwrap_or_else(|| cfg.cell.name.clone());
            let dir = cfg.examples_dir(&cell);
            let frames: Vec<PathBuf> = supervisor::examples::kept_frames(&dir)
                .into_iter()
                .map(|f| f.1)
                .filter(|d| {
                    hw::recording::read_truth(&d.join("truth.toml"))
                        .is_ok_and(|t| t.iter().any(|(n, _)| *n == part))
                })
                .collect();
            if frames.is_empty() {
                if a.part.is_none() {
                    eprintln!(
                        "calibrate {part}: no kept frame of it in {}; calibration unchanged",
                        dir.display()
                    );
                    continue;
                }
                bail!(
                    "no kept frame of '{part}' in {} (cell '{cell}'): the cell keeps the frames of singulated picks and of operator poses it confirmed while gate.keep-examples-mb > 0; run orders with this part first, or name the cell with --cell",
                    dir.display()
                );
            }
            gate::calibrate::calibrate_from_journal(&cfg, &part, &frames, &opts, &mut progress)?
        } else if a.recordings.is_empty() {
            gate::calibrate::calibrate(&cfg, &part, &opts, &mut progress)?
        } else {
            gate::calibrate::calibrate_from_recordings(
                &cfg,
                &part,
                &a.recordings,
                &opts,
                &mut progress,
            )?
        };
        eprintln!();
        let path = c.save(&dir)?;
        let weights: Vec<String> = c
            .classifier
            .features
            .iter()
            .zip(&c.classifier.weights)
            .map(|(f, w)| format!("{f} {w:+.2}"))
            .collect();
        println!(
            "{part}: classifier of {} right and {} wrong matches (weights: {}); D of right matches μ = {:.4}, σ = {:.4} (median, 1.4826 MAD; mean {:.4}, std dev {:.4}), σ_p = {:.3} mm, σ_o = {:.3}°, {:.0} s → {}",
            c.examples_right,
            c.examples_wrong,
            weights.join(", "),
            c.mu,
            c.sigma,
            c.mean,
            c.std_dev,
            c.sigma_position_mm,
            c.sigma_rotation_deg,
            t.elapsed().as_secs_f64(),
            path.display()
        );
    }
    Ok(())
}

fn parts(a: ConfigArgs) -> Result<()> {
    let cfg = load_config(&a)?;
    for name in cfg.all_part_names()? {
        let p = PartModel::load(&cfg.parts_dir(), &name)?;
        println!(
            "{name:20} {:3} triangles  {:8.1} cm³  {}",
            p.mesh.triangles.len(),
            p.mesh.volume() * 1e6,
            p.settings.description
        );
    }
    Ok(())
}

fn export(a: ExportArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let CameraSection::Sim(cam_cfg) = &cfg.camera else {
        bail!(
            "scene export needs the simulated camera: set [camera] kind = \"sim\" in {}",
            cfg.path.display()
        );
    };
    let (names, counts): (Vec<String>, Vec<u32>) = match &a.parts {
        Some(p) => (p.clone(), vec![a.count.unwrap_or(2); p.len()]),
        None => cfg
            .scene
            .parts
            .iter()
            .map(|p| (p.name.clone(), a.count.unwrap_or(p.count)))
            .unzip(),
    };
    if names.is_empty() {
        bail!("no parts: pass --parts A,B or list [scene] parts in the config");
    }
    if counts.iter().any(|&c| c == 0 || c > 200) {
        bail!("--count must be 1 to 200");
    }
    let layout = match a.layout.as_deref() {
        None => cfg.scene.layout,
        Some("piled") => Layout::Piled,
        Some("separated") => Layout::Separated,
        Some(other) => bail!("--layout {other}: use \"piled\" or \"separated\""),
    };
    let models: Vec<Arc<PartModel>> = names
        .iter()
        .map(|n| PartModel::load(&cfg.parts_dir(), n).map(Arc::new))
        .collect::<Result<_, _>>()?;
    let scene = SimScene::generate(&cfg.bin, models.clone(), &counts, layout, a.seed)?;
    let mut camera = SimCamera::new(cam_cfg.clone(), scene.clone());
    let (w, h) = camera.next_frame_dims()?;
    let mut cloud = vec![PointXyz::NAN; w as usize * h as usize];
    let info = camera.capture(&mut cloud)?;
    std::fs::create_dir_all(a.out.join("parts"))
        .with_context(|| format!("creating {}", a.out.display()))?;
    let parts: Vec<(String, nalgebra::Isometry3<f64>)> = scene
        .parts
        .iter()
        .map(|p| (scene.models[p.model].name.clone(), p.base_from_part))
        .collect();
    let layout_name = if layout == Layout::Piled {
        "piled"
    } else {
        "separated"
    };
    hw::recording::write(
        &a.out,
        &cloud,
        w,
        h,
        &CameraInfo::from_frame(&info),
        &parts,
        &[
            format!("seed = {}", a.seed),
            format!("layout = \"{layout_name}\""),
        ],
    )
    .with_context(|| format!("writing the recording to {}", a.out.display()))?;
    for m in &models {
        let settings = cfg.parts_dir().join(format!("{}.toml", m.name));
        copy_into(&settings, &a.out.join("parts"))?;
        copy_into(&m.mesh_path, &a.out.join("parts"))?;
    }
    println!(
        "exported {} parts, {} × {} frame ({} valid points) to {}",
        scene.parts.len(),
        w,
        h,
        info.valid_points,
        a.out.display()
    );
    Ok(())
}

fn copy_into(file: &Path, dir: &Path) -> Result<()> {
    let name = file.file_name().context("file without a name")?;
    std::fs::copy(file, dir.join(name)).with_context(|| format!("copying {}", file.display()))?;
    Ok(())
}

/// A recorded cloud, matched: what `pickcell match` and `pickcell gate` share.
struct Offline {
    cloud: hw::ply::Cloud,
    pose: nalgebra::Isometry3<f64>,
    intrinsics: shared_types::Intrinsics,
    pixel_m: f64,
    matcher: matcher::Matcher,
    out: matcher::MatchOutput,
    /// Error of each detection against the nearest true instance (scene exports only).
    errors: Vec<Option<(f64, f64)>>,
}

impl Offline {
    fn view(&self) -> matcher::features::CloudView<'_> {
        matcher::features::CloudView {
            points: &self.cloud.points,
            width: self.cloud.width as usize,
            height: self.cloud.height as usize,
            camera: matcher::camera_centre(&self.pose),
            pixel_m: self.pixel_m,
        }
    }
}

fn offline_match(a: &MatchArgs, cfg: &CellConfig) -> Result<Offline> {
    let (cloud_path, camera_path) = match (&a.scene, &a.cloud, &a.camera) {
        (Some(d), _, _) => (d.join("cloud.ply"), d.join("truth.toml")),
        (None, Some(c), Some(k)) => (c.clone(), k.clone()),
        _ => bail!("give --scene DIR, or --cloud FILE.ply with --camera FILE.toml"),
    };
    let part = PartModel::load(&cfg.parts_dir(), &a.part)?;
    let cam = CameraInfo::read(&camera_path)?;
    let pose = cam.pose().map_err(anyhow::Error::msg)?;
    let cloud = hw::ply::read_cloud(&cloud_path, 64 << 20)?;
    let m = matcher::Matcher::new(&part, matcher::stage::params_for(cfg))?;
    let intrinsics = if cloud.organised {
        cam.intrinsics()
    } else {
        shared_types::Intrinsics::default()
    };
    let pixel_m = if cloud.organised && cam.fx > 0.0 {
        1.0 / cam.fx
    } else {
        0.0
    };
    let mut off = Offline {
        cloud,
        pose,
        intrinsics,
        pixel_m,
        matcher: m,
        out: matcher::MatchOutput::default(),
        errors: Vec::new(),
    };
    off.out = off.matcher.find(off.view(), &off.pose, off.intrinsics);
    // Ground truth of a scene export: the true poses of this part type.
    let truth: Vec<nalgebra::Isometry3<f64>> = match &a.scene {
        Some(d) => read_truth(&d.join("truth.toml"), &a.part)?,
        None => Vec::new(),
    };
    off.errors = off
        .out
        .found
        .iter()
        .map(|f| {
            matcher::nearest_pose_error(&f.base_from_part, &truth, &off.matcher.model.symmetry)
        })
        .collect();
    Ok(off)
}

fn gate_cmd(a: MatchArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let gate = gate::Gate::for_part(&cfg, &a.part)?;
    let off = offline_match(&a, &cfg)?;
    let t = std::time::Instant::now();
    let judged: Vec<gate::Judgement> = off
        .out
        .found
        .iter()
        .map(|f| {
            gate.judge(
                off.view(),
                &off.pose,
                off.intrinsics,
                &f.base_from_part,
                f.sigma_position_m,
                f.sigma_rotation_rad,
            )
        })
        .collect();
    let gate_s = t.elapsed().as_secs_f64();
    let c = &gate.calibration;
    let grid = c.grid();
    let verdict = |j: &gate::Judgement| if j.accept { "accept" } else { "low-confidence" };
    if a.json {
        let arr: Vec<serde_json::Value> = off
            .out
            .found
            .iter()
            .zip(&judged)
            .zip(&off.errors)
            .map(|((f, j), e)| {
                let mut o = serde_json::json!({
                    "part": a.part,
                    "base-from-part": row_major_from_iso(&f.base_from_part),
                    "verdict": verdict(j),
                    "reason": if j.accept { String::new() } else { j.explanation.clone() },
                    "probability": j.probability,
                    "accept-probability": gate.params.accept_probability,
                    "features": gate::FEATURES
                        .iter()
                        .zip(j.evidence.features())
                        .zip(&j.contributions)
                        .map(|((n, v), c)| (n.to_string(), serde_json::json!({"value": v, "log-odds": c})))
                        .collect::<serde_json::Map<String, serde_json::Value>>(),
                    "dissimilarity": j.observation.dissimilarity,
                    "filtered-fraction": j.observation.filtered_fraction,
                    "signature": j.observation.signature,
                    "signature-d-t-m": (0..grid.steps).map(|k| grid.threshold(k)).collect::<Vec<_>>(),
                    "rho-m": f.rho_m,
                    "sigma-position-m": j.sigma_position_m,
                    "sigma-rotation-rad": j.sigma_rotation_rad,
                    "match-time-s": off.out.timings.total_s,
                    "gate-time-s": gate_s / judged.len().max(1) as f64,
                });
                if let Some((p, r)) = e {
                    o["error-position-m"] = serde_json::json!(p);
                    o["error-rotation-rad"] = serde_json::json!(r);
                }
                o
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&arr)?);
        return Ok(());
    }
    println!(
        "{}: {} detection(s); accepted at probability ≥ {} (classifier of {} right and {} wrong matches; made from {}); D of right matches μ = {:.4}, σ = {:.4}; gate {:.1} ms per detection",
        a.part,
        off.out.found.len(),
        gate.params.accept_probability,
        c.examples_right,
        c.examples_wrong,
        c.made_from.join("; "),
        c.mu,
        c.sigma,
        gate_s * 1e3 / judged.len().max(1) as f64
    );
    if let CameraSection::Sim(cam) = &cfg.camera
        && let Some(d) = c.camera.mismatch(cam)
    {
        println!(
            "warning: the calibration of '{}' was made for another camera: {d}; recalibrate with `pickcell calibrate --part {}`",
            a.part, a.part
        );
    }
    if off.out.found.is_empty() {
        println!("no detection: {}", off.out.explanation);
    }
    for (i, ((f, j), e)) in off
        .out
        .found
        .iter()
        .zip(&judged)
        .zip(&off.errors)
        .enumerate()
    {
        let p = f.base_from_part.translation.vector * 1e3;
        println!(
            "  #{i}: {} — {}  (position ({:.1}, {:.1}, {:.1}) mm, filtered {:.0} %{})",
            verdict(j),
            j.explanation,
            p.x,
            p.y,
            p.z,
            j.observation.filtered_fraction * 100.0,
            e.map_or(String::new(), |(ep, er)| format!(
                ", error vs truth {:.2} mm / {:.2}°",
                ep * 1e3,
                er.to_degrees()
            ))
        );
        let ev: Vec<String> = gate::FEATURES
            .iter()
            .zip(j.evidence.features())
            .zip(&j.contributions)
            .map(|((n, v), c)| format!("{n} {v:.3} ({c:+.2})"))
            .collect();
        println!("       evidence (value, log-odds): {}", ev.join(", "));
        let pick = [0.1e-3, 0.25e-3, 0.5e-3, 1e-3, 2e-3, 3e-3];
        let sig: Vec<String> = pick
            .iter()
            .filter_map(|&d| {
                let k = (0..grid.steps).find(|&k| grid.threshold(k) >= d - 1e-9)?;
                Some(format!(
                    "ξ({:.2} mm) = {:.2} (ideal {:.2})",
                    grid.threshold(k) * 1e3,
                    j.observation.signature[k],
                    c.ideal[k]
                ))
            })
            .collect();
        println!("       {}", sig.join(", "));
    }
    Ok(())
}

fn sweep_uncertainty(a: SweepArgs) -> Result<()> {
    use std::fmt::Write;
    let cfg = load_config(&a.config)?;
    let CameraSection::Sim(cam) = &cfg.camera else {
        bail!(
            "the sweep renders simulated bins: set [camera] kind = \"sim\" in {}",
            cfg.path.display()
        );
    };
    if a.trials == 0 || a.trials > 1_000_000 {
        bail!("--trials {}: give 1 to 1000000", a.trials);
    }
    let part = Arc::new(PartModel::load(&cfg.parts_dir(), &a.part)?);
    let model = matcher::model::Model::new(&part, 0.002)?;
    let gripper = planner::stage::gripper_for(&cfg);
    let grasps = planner::synthesize(&model, &gripper, &planner::SynthesisParams::default());
    let base = planner::stage::params_for(&cfg);
    let sigmas: Vec<f64> = (0..=20).map(|k| k as f64 * 1e-3).collect();
    let mut columns: Vec<Vec<f64>> = Vec::new();
    let mut bins_used = Vec::new();
    let mut seed = 1u64;
    while columns.len() < 4 && seed < 200 {
        // A piled bin of five; the topmost part; the plan that fares best at σ = 5 mm / 4°, which
        // must also never fail when the pose is nearly known.
        let scene = SimScene::generate(&cfg.bin, vec![part.clone()], &[5], Layout::Piled, seed)?;
        seed += 1;
        let Some(top) = scene.parts.iter().max_by(|x, y| {
            x.base_from_part
                .translation
                .z
                .total_cmp(&y.base_from_part.translation.z)
        }) else {
            continue;
        };
        let mut c = SimCamera::new(cam.clone(), scene.clone());
        let (w, h) = c.next_frame_dims()?;
        let mut buf = vec![PointXyz::NAN; w as usize * h as usize];
        c.capture(&mut buf)?;
        let pose = top.base_from_part;
        let ps = planner::PlanScene::new(&buf, &model, &pose, 0.004, 0.002);
        let est = |sp: f64| planner::Estimate {
            base_from_part: pose,
            sigma_position_m: sp,
            sigma_rotation_rad: 4f64.to_radians(),
        };
        let out = planner::plan_pick(&model, &grasps, &gripper, &ps, &est(0.005), &base, None);
        let Some((plan, _)) = out.best else { continue };
        // Every trial of every point: the curve is the plan's success, not the sequential
        // stop's early verdict on its first batches.
        let prm = planner::PlannerParams {
            trials: a.trials,
            sequential: false,
            ..base
        };
        if planner::evaluate(&plan, &ps, &model, &gripper, &est(0.0), &prm, 0).p_fail > 0.0 {
            continue; // not a good plan even when the position is known
        }
        let evals: Vec<planner::Evaluation> = sigmas
            .iter()
            .map(|&sp| planner::evaluate(&plan, &ps, &model, &gripper, &est(sp), &prm, 0))
            .collect();
        let col: Vec<f64> = evals.iter().map(|e| 1.0 - e.p_fail).collect();
        // Which rule the failures break, where the curve bends: the reason for the knee.
        let phases: Vec<String> = sigmas
            .iter()
            .zip(&evals)
            .filter(|(sp, _)| [0.003, 0.005, 0.009].iter().any(|k| (*sp - k).abs() < 1e-9))
            .map(|(sp, e)| {
                format!(
                    "σ {:.0} mm: approach {} / grasp {} / extraction {}",
                    sp * 1e3,
                    e.failures[0],
                    e.failures[1],
                    e.failures[2]
                )
            })
            .collect();
        println!(
            "bin seed {}: failed trials by phase (of {}): {}",
            seed - 1,
            a.trials,
            phases.join("; ")
        );
        bins_used.push(seed - 1);
        columns.push(col);
    }
    if columns.is_empty() {
        bail!(
            "no bin of '{}' gave a plan that never fails at low uncertainty",
            a.part
        );
    }
    let mut csv = String::from(
        "# Fig. 22: success probability of a fixed good plan vs positional sigma (orientation sigma 4 deg)\nsigma_position_mm",
    );
    for b in &bins_used {
        write!(csv, ",bin_seed_{b}")?;
    }
    csv.push('\n');
    for (k, sp) in sigmas.iter().enumerate() {
        write!(csv, "{:.0}", sp * 1e3)?;
        for c in &columns {
            write!(csv, ",{:.4}", c[k])?;
        }
        csv.push('\n');
    }
    std::fs::write(&a.out, &csv).with_context(|| format!("writing {}", a.out.display()))?;
    print!("{csv}");
    let png = a.out.with_extension("png");
    plot_sweep(&png, &sigmas, &columns, &bins_used, base.success_threshold)
        .map_err(|e| anyhow::anyhow!("drawing {}: {e}", png.display()))?;
    for (b, c) in bins_used.iter().zip(&columns) {
        let drop = sigmas
            .iter()
            .zip(c)
            .find(|(_, s)| **s < base.success_threshold);
        println!(
            "bin seed {b}: success drops below {:.2} at σ = {}",
            base.success_threshold,
            drop.map_or("> 20 mm".to_string(), |(sp, _)| format!(
                "{:.0} mm",
                sp * 1e3
            ))
        );
    }
    println!("wrote {}", a.out.display());
    Ok(())
}

/// The Fig. 22 plot: success rate of a fixed plan vs positional σ, one line per bin, the
/// release threshold τ_s in red.
fn plot_sweep(
    path: &Path,
    sigmas: &[f64],
    columns: &[Vec<f64>],
    bins: &[u64],
    tau: f64,
) -> Result<(), String> {
    runtime::figure::line_plot(
        path,
        (800, 500),
        &runtime::figure::LinePlot {
            title: "Fig. 22: success of a fixed plan vs pose uncertainty",
            x_label: "position σ of the estimate (mm)",
            y_label: "singulation success rate",
            x: 0.0..20.0,
            y: 0.0..1.02,
            lines: columns
                .iter()
                .zip(bins)
                .map(|(c, b)| {
                    (
                        format!("bin seed {b}"),
                        sigmas.iter().zip(c).map(|(s, p)| (s * 1e3, *p)).collect(),
                    )
                })
                .collect(),
            levels: vec![(format!("release threshold τ = {tau}"), tau)],
        },
    )
}

fn plan_cmd(a: PlanArgs) -> Result<()> {
    let t0 = std::time::Instant::now();
    let m = &a.target;
    let cfg = load_config(&m.config)?;
    for (name, v) in [("--sigma-mm", a.sigma_mm), ("--sigma-deg", a.sigma_deg)] {
        if let Some(x) = v
            && !(x.is_finite() && (0.0..=1000.0).contains(&x))
        {
            bail!("{name} {x}: give a value from 0 to 1000");
        }
    }
    let gate = gate::Gate::for_part(&cfg, &m.part)?;
    let off = offline_match(m, &cfg)?;
    let Some(best) = off.out.found.first() else {
        bail!("no detection of '{}': {}", m.part, off.out.explanation);
    };
    let j = gate.judge(
        off.view(),
        &off.pose,
        off.intrinsics,
        &best.base_from_part,
        best.sigma_position_m,
        best.sigma_rotation_rad,
    );
    let est = planner::Estimate {
        base_from_part: best.base_from_part,
        sigma_position_m: a.sigma_mm.map_or(j.sigma_position_m, |v| v * 1e-3),
        sigma_rotation_rad: a.sigma_deg.map_or(j.sigma_rotation_rad, f64::to_radians),
    };
    let gripper = planner::stage::gripper_for(&cfg);
    let prm = planner::stage::params_for(&cfg);
    let part = PartModel::load(&cfg.parts_dir(), &m.part)?;
    let model = matcher::model::Model::new(&part, 0.002)?;
    let (grasps, _) = planner::cache::grasps_for(
        &part,
        &model,
        0.002,
        &gripper,
        &planner::SynthesisParams {
            friction: cfg.gripper.friction,
            ..Default::default()
        },
        &cfg.grasp_cache_dir(),
    );
    // The pile as the planner stage sees it: without the frame's mixed pixels.
    let geometry = off.cloud.organised.then(|| planner::FrameGeometry {
        width: off.cloud.width as usize,
        height: off.cloud.height as usize,
        camera_m: off.pose.translation.vector.into(),
    });
    let voxels = planner::FrameVoxels::without_mixed_pixels(
        &off.cloud.points,
        geometry.as_ref(),
        cfg.planner.mixed_pixel_deg,
        0.002,
    );
    let scene = planner::PlanScene::from_voxels(&voxels, &model, &best.base_from_part, 0.004);
    let out = planner::plan_pick(&model, &grasps, &gripper, &scene, &est, &prm, None);
    // On a scene export: execute the best plan in the true scene.
    let truth = match (&m.scene, &out.best) {
        (Some(d), Some((plan, _))) => {
            let all = read_truth_all(&d.join("truth.toml"))?;
            let mut names: Vec<String> = all.iter().map(|(n, _)| n.clone()).collect();
            names.sort();
            names.dedup();
            let parts_dir = if d.join("parts").is_dir() {
                d.join("parts")
            } else {
                cfg.parts_dir()
            };
            let models: Vec<Arc<PartModel>> = names
                .iter()
                .map(|n| PartModel::load(&parts_dir, n).map(Arc::new))
                .collect::<Result<_, _>>()?;
            let placed: Vec<hw::scene::PlacedPart> = all
                .iter()
                .filter_map(|(n, p)| {
                    Some(hw::scene::PlacedPart {
                        model: names.iter().position(|x| x == n)?,
                        base_from_part: *p,
                    })
                })
                .collect();
            let world = SimScene::from_parts(&cfg.bin, models, placed)?;
            // The instance the plan is for: the nearest true one of that type.
            let target = world
                .parts
                .iter()
                .enumerate()
                .filter(|(_, p)| names[p.model] == m.part)
                .min_by(|x, y| {
                    let d = |p: &hw::scene::PlacedPart| {
                        (p.base_from_part.translation.vector
                            - best.base_from_part.translation.vector)
                            .norm()
                    };
                    d(x.1).total_cmp(&d(y.1))
                })
                .map(|(i, _)| i);
            target.map(|t| {
                planner::truth::execute_in_truth(&world, t, plan, &gripper, prm.clearance_m)
            })
        }
        _ => None,
    };
    let time_s = t0.elapsed().as_secs_f64();
    if m.json {
        let waypoints: Vec<serde_json::Value> = out
            .best
            .iter()
            .flat_map(|(p, _)| p.waypoints.iter())
            .map(|w| {
                serde_json::json!({
                    "base-from-tool": row_major_from_iso(&w.base_from_tool),
                    "phase": match w.phase {
                        shared_types::phase::APPROACH => "approach",
                        shared_types::phase::GRASP => "grasp",
                        _ => "extraction",
                    },
                    "opening-m": w.opening_m,
                })
            })
            .collect();
        let mut o = serde_json::json!({
            "part": m.part,
            "released": out.released,
            "p-fail": out.best.as_ref().map(|(_, e)| e.p_fail),
            "trials": out.trials_run,
            "plans-evaluated": out.plans_evaluated,
            "time-s": time_s,
            "plan-time-s": out.time_s,
            "sigma-position-m": est.sigma_position_m,
            "sigma-rotation-rad": est.sigma_rotation_rad,
            "verdict": if j.accept { "accept" } else { "low-confidence" },
            "explanation": out.explanation,
            "waypoints": waypoints,
        });
        if let Some(t) = &truth {
            o["truth-success"] = serde_json::json!(t.success);
            o["truth-min-clearance-m"] = serde_json::json!(t.min_clearance_m);
        }
        println!("{}", serde_json::to_string_pretty(&o)?);
        return Ok(());
    }
    println!(
        "{}: gate {} ({}); planned with σ {:.2} mm / {:.2}°: {} plans, {} trials in {:.1} ms",
        m.part,
        if j.accept { "accept" } else { "LOW CONFIDENCE" },
        j.explanation,
        est.sigma_position_m * 1e3,
        est.sigma_rotation_rad.to_degrees(),
        out.plans_evaluated,
        out.trials_run,
        out.time_s * 1e3
    );
    match &out.best {
        Some((p, e)) => println!(
            "  best plan: P_f = {:.3} ({} waypoints, grasp width {:.1} mm, quality {:.2}) → {}",
            e.p_fail,
            p.waypoints.len(),
            p.grasp.width_m * 1e3,
            p.grasp.quality,
            if out.released {
                "released"
            } else {
                "not released"
            }
        ),
        None => println!("  no plan"),
    }
    if !out.explanation.is_empty() {
        println!("  {}", out.explanation);
    }
    if let Some(t) = truth {
        println!(
            "  in the true scene: {} (smallest clearance {:.1} mm{})",
            if t.success { "singulated" } else { "FAILED" },
            t.min_clearance_m * 1e3,
            t.failed_phase
                .map_or(String::new(), |p| format!(", failed in phase {p}"))
        );
    }
    Ok(())
}

fn match_cmd(a: MatchArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let Offline { out, errors, .. } = offline_match(&a, &cfg)?;
    if a.json {
        let arr: Vec<serde_json::Value> = out
            .found
            .iter()
            .zip(&errors)
            .map(|(f, e)| {
                let mut o = serde_json::json!({
                    "part": a.part,
                    "base-from-part": row_major_from_iso(&f.base_from_part),
                    "rho-m": f.rho_m,
                    "filtered-fraction": f.filtered_fraction,
                    "sigma-position-m": f.sigma_position_m,
                    "sigma-rotation-rad": f.sigma_rotation_rad,
                    "time-s": out.timings.total_s,
                    "candidates": out.candidates,
                });
                if let Some((p, r)) = e {
                    o["error-position-m"] = serde_json::json!(p);
                    o["error-rotation-rad"] = serde_json::json!(r);
                }
                o
            })
            .collect();
        println!("{}", serde_json::to_string_pretty(&arr)?);
        return Ok(());
    }
    let t = &out.timings;
    println!(
        "{}: {} detection(s) in {:.1} ms ({} segments, {} edges, {} candidates; normals {:.1}, segments {:.1}, edges {:.1}, tree {:.1}, docking {:.1}, refinement {:.1} ms)",
        a.part,
        out.found.len(),
        t.total_s * 1e3,
        out.segments,
        out.edges,
        out.candidates,
        t.normals_s * 1e3,
        t.segments_s * 1e3,
        t.edges_s * 1e3,
        t.tree_s * 1e3,
        t.docking_s * 1e3,
        t.refine_s * 1e3
    );
    if out.found.is_empty() {
        println!("no detection: {}", out.explanation);
    }
    for (i, (f, e)) in out.found.iter().zip(&errors).enumerate() {
        let p = f.base_from_part.translation.vector * 1e3;
        let (r, pi, y) = f.base_from_part.rotation.euler_angles();
        print!(
            "  #{i}: position ({:.1}, {:.1}, {:.1}) mm  rpy ({:.1}, {:.1}, {:.1})°  ρ {:.2} mm  filtered {:.0} %  σ {:.2} mm / {:.2}°",
            p.x,
            p.y,
            p.z,
            r.to_degrees(),
            pi.to_degrees(),
            y.to_degrees(),
            f.rho_m * 1e3,
            f.filtered_fraction * 100.0,
            f.sigma_position_m * 1e3,
            f.sigma_rotation_rad.to_degrees()
        );
        match e {
            Some((ep, er)) => println!(
                "  error vs truth {:.2} mm / {:.2}°",
                ep * 1e3,
                er.to_degrees()
            ),
            None => println!(),
        }
    }
    Ok(())
}

fn read_truth(path: &Path, part: &str) -> Result<Vec<nalgebra::Isometry3<f64>>> {
    Ok(read_truth_all(path)?
        .into_iter()
        .filter(|(n, _)| n == part)
        .map(|(_, p)| p)
        .collect())
}

/// Every part instance of a `truth.toml`: (part type, pose).
fn read_truth_all(path: &Path) -> Result<Vec<(String, nalgebra::Isometry3<f64>)>> {
    Ok(hw::recording::read_truth(path)?)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn an_error_says_each_cause_once() {
        let io = std::io::Error::new(std::io::ErrorKind::NotFound, "No such file (os error 2)");
        let e = runtime::config::ConfigLoadError::Read {
            path: "/x.toml".into(),
            source: io,
        };
        let text = error_text(&anyhow::Error::new(e).context("loading the cell"));
        assert_eq!(text.matches("os error 2").count(), 1, "{text}");
        assert!(
            text.starts_with("loading the cell: cannot read config /x.toml"),
            "{text}"
        );
        // A cause its error does not name is still said.
        let plain = anyhow::anyhow!("inner").context("outer");
        assert_eq!(error_text(&plain), "outer: inner");
    }
}
