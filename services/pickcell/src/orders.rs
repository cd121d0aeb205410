//! Order mode of the daemon (`pickcell run`), the control client (`pickcell order submit`,
//! `pickcell status`) and `pickcell characterize fine-positioning`.

use crate::{ConfigArgs, load_config};
use anyhow::{Context, Result, bail};
use arm::finepos::{CharacteriseSpec, characterise, drop_off_error};
use clap::{Args, Subcommand};
use core::time::Duration;
use domain::finepos::{FinePositioningTable, STRATEGY_NAMES};
use hw::part::PartModel;
use runtime::Cell;
use runtime::config::CellConfig;
use shared_types::{ControlRequest, Text256, control};
use std::collections::HashMap;
use std::path::PathBuf;
use supervisor::journal::{Journal, OrderRow};
use supervisor::order::{OrderOptions, item_row, read_order_file, settle_open_picks};

#[derive(Args, Clone)]
pub struct ClientArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Cell name of the running daemon (default: cell.name of the config).
    #[arg(long, value_name = "NAME")]
    cell: Option<String>,
    /// How long to wait for the daemon's answer, seconds.
    #[arg(long, default_value_t = 5.0)]
    timeout_s: f64,
}

#[derive(Args)]
pub struct JournalArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Cell name (default: cell.name of the config).
    #[arg(long, value_name = "NAME")]
    cell: Option<String>,
    /// How many of the last cycles to list.
    #[arg(long, default_value_t = 30)]
    cycles: usize,
}

pub fn journal_cmd(a: JournalArgs) -> Result<()> {
    let cfg = load_config(&a.config)?;
    let name = a.cell.unwrap_or_else(|| cfg.cell.name.clone());
    let path = cfg.journal_path(&name);
    if !path.exists() {
        bail!(
            "cell '{name}' has no journal at {} (it is written by `pickcell run` in order mode)",
            path.display()
        );
    }
    let text = supervisor::journal::describe(&path, a.cycles)
        .with_context(|| format!("reading the journal {}", path.display()))?;
    print!("{text}");
    Ok(())
}

#[derive(Subcommand)]
pub enum OrderCmd {
    /// Send an order file (items = [{ part = "shaft", count = 2, accuracy-mm = 2 }]) to the
    /// running daemon; it is queued behind the current order.
    Submit {
        /// The order file (TOML).
        file: PathBuf,
        #[command(flatten)]
        client: ClientArgs,
    },
}

#[derive(Subcommand)]
pub enum CharacterizeCmd {
    /// Fig. 31 and Figs. 26–27 in simulation: placement error and time of the five
    /// fine-positioning strategies (§6.2) at grasp uncertainties 1–15 mm / degrees, written to
    /// the part's characterisation file, which the supervisor uses to pick a strategy.
    FinePositioning(FineArgs),
}

#[derive(Args)]
pub struct FineArgs {
    #[command(flatten)]
    config: ConfigArgs,
    /// Part type.
    #[arg(long, required_unless_present = "all", conflicts_with = "all")]
    part: Option<String>,
    /// Every part type of the parts folder.
    #[arg(long)]
    all: bool,
    /// Placements per strategy and uncertainty.
    #[arg(long, default_value_t = 200)]
    trials: u32,
    /// Seed of the trials.
    #[arg(long, default_value_t = 1)]
    seed: u64,
    /// Write into this folder instead of the configured fine-positioning folder.
    #[arg(long, value_name = "DIR")]
    out: Option<PathBuf>,
}

/// Grasp uncertainties (mm along the approach axis and degrees about the pinch axis) at which
/// strategies are characterised.
pub const SIGMAS: [f64; 5] = [1.0, 2.0, 5.0, 10.0, 15.0];

/// A control client of a running daemon.
pub struct Control {
    name: String,
    // Dropped before the node it was made on.
    client: runtime::ControlClient,
    _node: runtime::CellNode,
}

impl Control {
    /// Connects to the daemon of cell `name`; says so if none runs.
    pub fn connect(name: &str) -> Result<Control> {
        let cell = Cell::new(name)?;
        if cell.alive_nodes() == 0 {
            bail!(
                "no daemon is running on cell '{name}'; start it with `pickcell run` (or name the cell with --cell)"
            );
        }
        let node = cell.node(&format!("ctl-{}", std::process::id()))?;
        let svc = cell.control(&node)?;
        let client = svc
            .client_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("control client on cell '{name}': {e:?}"))?;
        Ok(Control {
            name: name.to_string(),
            client,
            _node: node,
        })
    }

    /// Sends one request and waits up to `timeout_s` for the answer.
    pub fn ask(
        &self,
        kind: u32,
        argument: &str,
        timeout_s: f64,
    ) -> Result<shared_types::ControlResponse> {
        let name = &self.name;
        let pending = self
            .client
            .send_copy(ControlRequest {
                kind,
                reserved: 0,
                argument: Text256::new(argument),
            })
            .map_err(|e| anyhow::anyhow!("control request to cell '{name}' not sent: {e:?}"))?;
        let t0 = std::time::Instant::now();
        while t0.elapsed() < Duration::from_secs_f64(timeout_s.max(0.1)) {
            match pending.receive() {
                Ok(Some(r)) => return Ok(*r.payload()),
                Ok(None) => std::thread::sleep(Duration::from_millis(2)),
                Err(e) => bail!("control response from cell '{name}': {e:?}"),
            }
        }
        bail!(
            "the daemon of cell '{name}' did not answer within {timeout_s} s (a `--frames` dry run or a stage-only cell may still be starting; is the cell name right?)"
        )
    }
}

fn send(args: &ClientArgs, kind: u32, argument: &str) -> Result<shared_types::ControlResponse> {
    let cfg = load_config(&args.config)?;
    let name = args.cell.clone().unwrap_or_else(|| cfg.cell.name.clone());
    Control::connect(&name)?.ask(kind, argument, args.timeout_s)
}

pub fn order_cmd(c: OrderCmd) -> Result<()> {
    let OrderCmd::Submit { file, client } = c;
    let cfg = load_config(&client.config)?;
    let abs =
        std::fs::canonicalize(&file).with_context(|| format!("order file {}", file.display()))?;
    // Check it here too, so a bad file is reported to the person who wrote it.
    let items = read_order_file(&abs, &cfg.parts_dir(), &cfg.calibration_dir())
        .map_err(anyhow::Error::msg)?;
    let r = send(&client, control::SUBMIT_ORDER, &abs.display().to_string())?;
    if r.code != 0 {
        bail!("the daemon refused the order: {}", r.message.as_str());
    }
    println!("{} ({} items)", r.message.as_str(), items.len());
    Ok(())
}

pub fn status_cmd(a: ClientArgs) -> Result<()> {
    // An operator station of this host, if one runs.
    if let Ok(cfg) = load_config(&a.config)
        && let Ok(url) = std::fs::read_to_string(crate::station::url_file(&cfg))
    {
        println!("operator station: {url}");
    }
    let r = send(&a, control::STATUS, "")?;
    println!("{}", r.message.as_str());
    println!(
        "  mode {}   last cycle {}   planner generation {}   current order {}/{} parts",
        if r.mode == 1 { "order" } else { "stream" },
        r.last_cycle_id,
        r.planner_generation,
        r.parts_done,
        r.parts_total
    );
    Ok(())
}

/// Size of a part resting on its most likely face: (height, half x, half y), metres.
fn resting_size(m: &PartModel) -> (f64, f64, f64) {
    let rot = hw::scene::stable_orientations(m)
        .into_iter()
        .max_by(|a, b| a.1.total_cmp(&b.1))
        .map(|r| r.0)
        .unwrap_or_default();
    let v: Vec<_> = m.mesh.vertices.iter().map(|p| rot * p.coords).collect();
    let span = |k: usize| {
        let lo = v.iter().map(|p| p[k]).fold(f64::INFINITY, f64::min);
        let hi = v.iter().map(|p| p[k]).fold(f64::NEG_INFINITY, f64::max);
        hi - lo
    };
    (span(2), span(0) / 2.0, span(1) / 2.0)
}

pub fn characterize_cmd(c: CharacterizeCmd) -> Result<()> {
    let CharacterizeCmd::FinePositioning(a) = c;
    let cfg = load_config(&a.config)?;
    let parts = match &a.part {
        Some(p) => vec![p.clone()],
        None => cfg.all_part_names()?,
    };
    let dir = a.out.clone().unwrap_or_else(|| cfg.fine_positioning_dir());
    std::fs::create_dir_all(&dir).with_context(|| format!("creating {}", dir.display()))?;
    let motion = arm::motion_for(&cfg);
    let model = hw::placement::DropModel::default();
    let max_open = cfg.gripper.max_opening_mm * 1e-3;
    for part in parts {
        let m = PartModel::load(&cfg.parts_dir(), &part)?;
        let size = resting_size(&m);
        let t0 = std::time::Instant::now();
        let spec = CharacteriseSpec {
            part: &part,
            size,
            sigmas: &SIGMAS,
            trials: a.trials,
            seed: a.seed,
            model: &model,
            motion,
            max_open_m: max_open,
        };
        let table = characterise(&spec, |k, n| {
            eprint!("\r  {part}: {k}/{n} strategy × uncertainty cells");
        });
        eprintln!();
        let path = FinePositioningTable::path(&dir, &part);
        let text = format!(
            "# Fine-positioning characterisation of '{part}' (Fig. 31 in simulation), written by\n# `pickcell characterize fine-positioning --part {part} --trials {} --seed {}`.\n# sigma: grasp uncertainty, mm along the approach axis and degrees about the pinch axis.\n{}",
            a.trials,
            a.seed,
            toml::to_string(&table)?
        );
        std::fs::write(&path, text).with_context(|| format!("writing {}", path.display()))?;
        println!(
            "{part}: resting {:.0} × {:.0} mm, {:.0} mm high; {} trials per cell, {:.1} s → {}",
            size.1 * 2e3,
            size.2 * 2e3,
            size.0 * 1e3,
            a.trials,
            t0.elapsed().as_secs_f64(),
            path.display()
        );
        println!("  Fig. 31 (σ = 10 mm / 10°)   mean mm  p95 mm  mean °  p95 °   time s");
        for r in table.rows.iter().filter(|r| r.sigma == 10.0) {
            println!(
                "  {} {:<44} {:>6.2} {:>7.2} {:>7.2} {:>6.2} {:>7.2}",
                r.strategy,
                STRATEGY_NAMES[r.strategy as usize],
                r.mean_mm,
                r.p95_mm,
                r.mean_deg,
                r.p95_deg,
                r.time_s
            );
        }
        println!(
            "  Figs. 26–27: drop-off (strategy 2) mean error mm / ° by σ_z (rows, mm) and σ_tilt (columns, °)"
        );
        println!("           3°            5°            8°           10°");
        let mut csv = String::from(
            "sigma_z_mm,sigma_tilt_deg,mean_position_error_mm,mean_orientation_error_deg\n",
        );
        const SZ: [f64; 5] = [5.0, 8.0, 10.0, 12.0, 15.0];
        // grid[tilt][z] = (mm, °)
        let mut grid = vec![Vec::new(); SD.len()];
        for sz in SZ {
            let mut cells = Vec::new();
            for (k, sd) in SD.iter().enumerate() {
                let (p, r) = drop_off_error(size, sz, *sd, a.trials.max(30), a.seed, &model);
                csv += &format!("{sz},{sd},{p:.4},{r:.4}\n");
                cells.push(format!("{p:>5.2} / {r:>4.2}"));
                grid[k].push((p, r));
            }
            println!("  {sz:>4} mm  {}", cells.join("  "));
        }
        let curves = dir.join(format!("{part}-fig26-27.csv"));
        std::fs::write(&curves, csv).with_context(|| format!("writing {}", curves.display()))?;
        for (fig, pick) in [(26, 0usize), (27, 1)] {
            let png = dir.join(format!("{part}-fig{fig}.png"));
            let lines: Vec<Vec<(f64, f64)>> = grid
                .iter()
                .map(|row| {
                    SZ.iter()
                        .zip(row)
                        .map(|(z, e)| (*z, if pick == 0 { e.0 } else { e.1 }))
                        .collect()
                })
                .collect();
            plot_curves(&png, &part, fig, &lines)
                .map_err(|e| anyhow::anyhow!("plotting {}: {e}", png.display()))?;
        }
        println!(
            "  curves → {} and {part}-fig26.png / -fig27.png (error vs σ_z, one line per σ_tilt)",
            curves.display()
        );
    }
    Ok(())
}

/// σ_tilt of the Figs. 26–27 lines, degrees.
const SD: [f64; 4] = [3.0, 5.0, 8.0, 10.0];

/// Figs. 26–27: drop-off error vs σ_z, one line per σ_tilt.
fn plot_curves(
    path: &std::path::Path,
    part: &str,
    fig: u32,
    lines: &[Vec<(f64, f64)>],
) -> Result<(), String> {
    let top = lines
        .iter()
        .flatten()
        .map(|p| p.1)
        .fold(1.0f64, f64::max)
        .ceil();
    let (what, unit) = if fig == 26 {
        ("position", "mm")
    } else {
        ("orientation", "°")
    };
    runtime::figure::line_plot(
        path,
        (640, 480),
        &runtime::figure::LinePlot {
            title: &format!("Fig. {fig}: drop-off {what} error, '{part}'"),
            x_label: "σ_z of the release height (mm)",
            y_label: &format!("mean {what} error ({unit})"),
            x: 5.0..15.0,
            y: 0.0..top,
            lines: lines
                .iter()
                .zip(SD)
                .map(|(l, sd)| (format!("σ_tilt {sd}°"), l.clone()))
                .collect(),
            levels: Vec::new(),
        },
    )
}

/// `pickcell run` in order mode.
pub fn run_orders(
    cfg: &CellConfig,
    cell: &Cell,
    cell_name: &str,
    specs: Vec<supervisor::StageSpec>,
    liveness: supervisor::Liveness,
    exit_when_idle: bool,
    swap: supervisor::swap::SwapSetup,
) -> Result<()> {
    let jpath = cfg.journal_path(cell_name);
    let (journal, mut orders, open) = Journal::open(&jpath)?;
    let jpath = std::fs::canonicalize(&jpath).unwrap_or(jpath);
    let world_path = cfg.world_path(cell_name);
    let mut resumed = !orders.is_empty();
    if !resumed {
        // Nothing to resume: the simulated bin is refilled from the config.
        hw::world::SharedWorld::new(&world_path).remove()?;
        if !cfg.order.items.is_empty() {
            let items: Vec<_> = cfg
                .order
                .items
                .iter()
                .enumerate()
                .map(|(i, it)| item_row(i as u32, it))
                .collect();
            let source = cfg.path.display().to_string();
            let id = journal.submit_order(&source, items.clone())?;
            tracing::info!(order = id, "configured order submitted");
            orders.push(OrderRow { id, source, items });
        }
    }
    let recovered = settle_open_picks(
        &journal,
        &mut orders,
        &open,
        Some(&world_path),
        "a daemon stop",
    );
    journal.sync()?;
    if resumed {
        tracing::info!(
            orders = orders.len(),
            recovered,
            "resuming unfinished orders from the journal"
        );
    }
    resumed |= recovered > 0;
    let first = journal.max_cycle_id()? + 1;
    let mut fine_tables = HashMap::new();
    // Every part type, not only those of the orders known now: orders submitted later need
    // their tables too.
    let ordered: Vec<&str> = orders
        .iter()
        .flat_map(|o| o.items.iter().map(|i| i.part.as_str()))
        .collect();
    for p in cfg.all_part_names()? {
        match FinePositioningTable::load(&cfg.fine_positioning_dir(), &p) {
            Ok(t) => {
                fine_tables.insert(p, t);
            }
            Err(e) if ordered.contains(&p.as_str()) => {
                tracing::warn!(error = %e, "placements of this part use the most accurate strategy")
            }
            Err(e) => tracing::debug!(error = %e, "no fine-positioning table"),
        }
    }
    let runtime::config::ArmSection::Sim(arm_cfg) = &cfg.arm;
    let o = &cfg.order;
    let mut needed = vec![
        shared_types::stage::INGEST,
        shared_types::stage::MATCHER,
        shared_types::stage::GATE,
        shared_types::stage::PLANNER,
        shared_types::stage::ARM,
    ];
    if cfg.operator.kind == "sim" {
        needed.push(shared_types::stage::OPERATOR);
    }
    let opts = OrderOptions {
        cycle_deadline: Duration::from_secs_f64(cfg.cell.cycle_deadline_ms * 1e-3),
        low_sigma_m: cfg.planner.low_sigma_mm * 1e-3,
        accept_probability: cfg.gate.accept_probability,
        max_attempts: o.max_attempts,
        repile_before_asking: o.repile_before_asking,
        retakes_before_repile: o.retakes_before_repile,
        active_generation: 1,
        swap,
        exit_when_idle,
        destination: (
            o.destination_mm.map(|v| v * 1e-3),
            o.destination_pitch_mm.map(|v| v * 1e-3),
            o.destination_yaw_deg.to_radians(),
        ),
        fine_tables,
        slip: (arm_cfg.grasp_slip_mm, arm_cfg.grasp_slip_deg),
        operator: cfg.operator.kind == "sim",
        operator_timeout: Duration::from_secs_f64(cfg.operator.timeout_ms * 1e-3),
        arm_timeout: Duration::from_secs_f64(cfg.motion.command_timeout_ms * 1e-3),
        intervention_dir: cfg.state_dir().join(format!("{cell_name}-interventions")),
        parts_dir: cfg.parts_dir(),
        calibration_dir: cfg.calibration_dir(),
        world_path: Some(world_path),
        needed,
        examples: (
            cfg.examples_dir(cell_name),
            (cfg.gate.keep_examples_mb * 1e6) as u64,
        ),
    };
    let mut stages = supervisor::Stages::start(specs, liveness)?;
    let result = supervisor::order::run_orders(cell, &mut stages, &opts, &journal, orders, first);
    stages.shutdown();
    cell.cleanup_dead_nodes();
    // As at the end of stream mode (`daemon::run`): everything of the cell, not only dead nodes.
    let _ = cell.reset_stale();
    let mut s = result?;
    s.recovered += recovered;
    println!(
        "pickcell run: cell '{cell_name}' (order mode{}), journal {}",
        if resumed { ", resumed" } else { "" },
        jpath.display()
    );
    print!("{}", s.report());
    if let Some(why) = &s.held {
        bail!("the cell held: {why}");
    }
    if !s.gave_up.is_empty() {
        bail!(
            "{} order item(s) given up after {} attempts each; see GAVE UP above and the journal",
            s.gave_up.len(),
            cfg.order.max_attempts
        );
    }
    Ok(())
}
