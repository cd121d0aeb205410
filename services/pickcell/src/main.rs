//! `pickcell`: the cell daemon, its control CLI, and the entry point of every stage process
//! (`pickcell stage ingest …` is spawned by the daemon as a separate OS process).

mod daemon;
mod gate_calibration;
mod offline;
mod orders;
mod probe;
mod station;
mod swap;
mod sweep;

use daemon::{run, stage_gate, stage_ingest, stage_matcher, stage_planner};
use gate_calibration::{calibrate_cmd, evaluate_gate};
use offline::{export, gate_cmd, match_cmd, plan_cmd};
use sweep::sweep_uncertainty;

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
    /// Also print one JSON object per detection: probability, verdict, label, the error to the
    /// nearest true instance (`error-mm`, `error-deg`), the pose and every feature the gate weighed.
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

#[global_allocator]
static ALLOCATOR: runtime::CellAllocator = runtime::CellAllocator;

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
