//! Order mode (Fig. 7): the supervisor works through sequenced part orders.
//!
//! For the current item: capture → match → gate. Accepted → plan → release → the arm executes,
//! transports and fine-positions the part → next part. Low confidence (or no detection) → a
//! human intervention; the answer's pose is sent to the matcher for the next frame, refined
//! there and re-checked by the gate. No plan with a small σ → randomize the bin and retry; no
//! plan with a large σ → a person. A cycle that started from an operator's pose and still fails
//! → randomize. Every capture is an attempt; an item that used up its attempts is given up, so an
//! order always ends, with a report that says what was delivered and what was not.
//!
//! Every order, cycle, pick, intervention and randomize goes to the [`Journal`]; a pick is
//! journaled as started (and committed) before the arm gets the command, and its outcome
//! (committed) before the next capture, so a daemon killed at any point resumes the order
//! without losing or repeating a part (an interrupted pick is settled from the simulated world's
//! record of deliveries on restart).

use crate::drive::Flow;
use crate::intervention;
use crate::journal::{CycleRecord, ItemRow, Journal, OpenPick, OrderRow};
use crate::{Stages, SupervisorRunError, quantile};
use core::time::Duration;
use domain::finepos::FinePositioningTable;
use hw::geom::{iso_from_row_major, row_major_from_iso};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use runtime::{Cell, HeldCloud, monotonic_ns};
use shared_types::{
    ArmCommand, ArmStatus, CaptureTrigger, ControlResponse, CycleReport, InterventionAnswer,
    InterventionRequest, Name32, PickOutcome, PoseHint, Release, Text256, Verdict, arm_command,
    catalogue, control, decision, hint_source, outcome, reason, stage,
};
use std::collections::{HashMap, VecDeque};
use std::path::PathBuf;

/// Settings of order mode.
#[derive(Debug, Clone)]
pub struct OrderOptions {
    /// Capture → release deadline.
    pub cycle_deadline: Duration,
    /// "No plan" with position σ at or below this → randomize, above → a person, m.
    pub low_sigma_m: f64,
    /// A verdict is accepted when the gate accepted it and its probability is at least this.
    pub accept_probability: f64,
    /// Captures per part (since the item's previous delivery) before the item is given up.
    pub max_attempts: u32,
    /// A match the gate refuses re-piles the bin this many times (per part, since its item's
    /// last delivery or person asked) before a person is asked.
    pub repile_before_asking: u32,
    /// A match the gate refuses is captured again this many times (per pile) before the bin
    /// is re-piled or a person asked.
    pub retakes_before_repile: u32,
    /// Planner generation whose plans may be released.
    pub active_generation: u64,
    /// How planner swaps are carried out.
    pub swap: crate::swap::SwapSetup,
    /// Stop when no order is left (else wait for `pickcell order submit`).
    pub exit_when_idle: bool,
    /// Destinations: first slot, step between slots (m) and yaw (rad).
    pub destination: ([f64; 3], [f64; 3], f64),
    /// Fine-positioning characterisations by part.
    pub fine_tables: HashMap<String, FinePositioningTable>,
    /// The simulated arm's in-hand slip (1 σ): mm, degrees.
    pub slip: (f64, f64),
    /// An operator process answers (else requests wait for an external client).
    pub operator: bool,
    /// Wait this long for an operator's answer before randomizing instead.
    pub operator_timeout: Duration,
    /// Wait this long for the arm before the command counts as lost.
    pub arm_timeout: Duration,
    /// Folder for intervention files (scene image, cloud).
    pub intervention_dir: PathBuf,
    /// Parts folder (the model an intervention request names).
    pub parts_dir: PathBuf,
    /// Calibration folder, to refuse orders for parts the gate cannot judge.
    pub calibration_dir: PathBuf,
    /// The simulated world file (settles interrupted picks on restart).
    pub world_path: Option<PathBuf>,
    /// Stage kinds that must be alive before a capture.
    pub needed: Vec<u32>,
    /// Where labelled frames are kept for `pickcell calibrate --from-journal`, and how many
    /// bytes they may take (0: none kept).
    pub examples: (PathBuf, u64),
}

/// What order mode did.
#[derive(Debug, Clone, Default)]
pub struct OrderSummary {
    /// Why the cell held (a stage over its restart budget), if it did.
    pub held: Option<String>,
    /// Orders finished.
    pub orders_done: u64,
    /// Parts asked for by the orders worked on.
    pub parts_wanted: u64,
    /// Parts delivered.
    pub parts_delivered: u64,
    /// Picks started (arm executions).
    pub picks: u64,
    /// Picks that failed, by outcome code.
    pub pick_failures: HashMap<u32, u64>,
    /// Picks under way when the daemon stopped: their outcome is unknown here and is settled
    /// from the world's record on the next start.
    pub picks_interrupted: u64,
    /// Deliveries within the required accuracy.
    pub within_accuracy: u64,
    /// Placement errors of deliveries, mm and degrees.
    pub placement_errors: Vec<(f64, f64)>,
    /// Strategy used per delivery.
    pub strategies: HashMap<u32, u64>,
    /// Seconds from an item's first capture (or the previous delivery) to each delivery.
    pub time_per_part_s: Vec<f64>,
    /// Interventions asked, and answered with a pose.
    pub interventions: (u64, u64),
    /// Randomize-bin actions.
    pub randomizations: u64,
    /// Captures of the same bin again after a refused match (before a re-pile).
    pub retakes: u64,
    /// Cycles run, deadline misses.
    pub cycles: u64,
    /// Cycles that missed their deadline.
    pub deadline_misses: u64,
    /// Capture → release of released plans, ns.
    pub capture_to_release_ns: crate::Latencies,
    /// Items given up: (order, part, delivered, wanted).
    pub gave_up: Vec<(i64, String, u32, u32)>,
    /// Picks settled on restart from the world's record.
    pub recovered: u64,
    /// The arm's control loop: period p99, jitter p99 (ns), overruns (last status).
    pub arm_loop: (u64, u64, u64),
    /// Stage restarts.
    pub restarts: u32,
    /// Ended by a signal or a shutdown request.
    pub interrupted: bool,
    /// Orders not finished when the run ended.
    pub orders_left: usize,
    /// Last cycle id used.
    pub last_cycle_id: u64,
    /// Planner swaps that ended (became active or aborted).
    pub swaps: Vec<crate::swap::SwapRecord>,
}

impl OrderSummary {
    /// The report printed at the end of a run.
    pub fn report(&self) -> String {
        let mut s = String::new();
        let ms = |ns: u64| ns as f64 / 1e6;
        let fails: u64 = self.pick_failures.values().sum();
        if let Some(why) = &self.held {
            s += &format!("  HOLD                   {why}\n");
        }
        s += &format!(
            "  parts delivered        {} of {} ordered ({} orders finished)\n",
            self.parts_delivered, self.parts_wanted, self.orders_done
        );
        let finished = self.picks.saturating_sub(self.picks_interrupted);
        s += &format!(
            "  picks                  {} executed, {} singulated ({:.1} % of finished), {} failed{}{}\n",
            self.picks,
            finished.saturating_sub(fails),
            if finished > 0 {
                100.0 * finished.saturating_sub(fails) as f64 / finished as f64
            } else {
                0.0
            },
            fails,
            if self.picks_interrupted > 0 {
                format!(
                    ", {} interrupted by the stop (settled from the world's record at the next start)",
                    self.picks_interrupted
                )
            } else {
                String::new()
            },
            if fails > 0 {
                let mut v: Vec<String> = self
                    .pick_failures
                    .iter()
                    .map(|(k, n)| format!("{n} {}", outcome_name(*k)))
                    .collect();
                v.sort();
                format!(" ({})", v.join(", "))
            } else {
                String::new()
            }
        );
        s += &format!(
            "  placements in accuracy {} of {} delivered\n",
            self.within_accuracy, self.parts_delivered
        );
        if !self.placement_errors.is_empty() {
            let mm: Vec<u64> = self
                .placement_errors
                .iter()
                .map(|e| (e.0 * 1000.0) as u64)
                .collect();
            let deg: Vec<u64> = self
                .placement_errors
                .iter()
                .map(|e| (e.1 * 1000.0) as u64)
                .collect();
            s += &format!(
                "  placement error        p50 {:.2} mm / {:.2}°   max {:.2} mm / {:.2}°\n",
                quantile(&mm, 0.5) as f64 / 1e3,
                quantile(&deg, 0.5) as f64 / 1e3,
                quantile(&mm, 1.0) as f64 / 1e3,
                quantile(&deg, 1.0) as f64 / 1e3
            );
            let mut st: Vec<String> = self
                .strategies
                .iter()
                .map(|(k, n)| format!("{n}× strategy {k}"))
                .collect();
            st.sort();
            s += &format!("  fine positioning       {}\n", st.join(", "));
        }
        s += &format!(
            "  interventions          {} asked, {} answered with a pose\n",
            self.interventions.0, self.interventions.1
        );
        s += &format!("  randomize-bin          {}\n", self.randomizations);
        s += &format!("  retakes after refusal  {}\n", self.retakes);
        let tp: Vec<u64> = self
            .time_per_part_s
            .iter()
            .map(|t| (t * 1e3) as u64)
            .collect();
        s += &format!(
            "  time per part          p50 {:.2} s   p95 {:.2} s\n",
            quantile(&tp, 0.5) as f64 / 1e3,
            quantile(&tp, 0.95) as f64 / 1e3
        );
        s += &format!(
            "  cycles                 {} ({} deadline misses)\n",
            self.cycles, self.deadline_misses
        );
        s += &format!(
            "  capture → release      p50 {:.2} ms   p99 {:.2} ms\n",
            ms(self.capture_to_release_ns.quantile(0.5)),
            ms(self.capture_to_release_ns.quantile(0.99))
        );
        s += &format!(
            "  arm control loop       period p99 {:.3} ms, jitter p99 {:.3} ms, {} overruns\n",
            ms(self.arm_loop.0),
            ms(self.arm_loop.1),
            self.arm_loop.2
        );
        if self.recovered > 0 {
            s += &format!(
                "  recovered on restart   {} interrupted picks settled from the world's record\n",
                self.recovered
            );
        }
        for (o, part, d, n) in &self.gave_up {
            s += &format!(
                "  GAVE UP                order {o}: '{part}' {d} of {n} delivered (attempt limit reached)\n"
            );
        }
        s += &format!("  stage restarts         {}\n", self.restarts);
        s += &crate::swap::report_lines(&self.swaps);
        if self.interrupted && self.orders_left > 0 {
            s += &format!(
                "  stopped with {} unfinished orders (signal or shutdown request); `pickcell run` resumes them\n",
                self.orders_left
            );
        } else if self.interrupted {
            s += "  stopped by signal or shutdown request while idle\n";
        }
        s
    }
}

/// Name of an outcome code.
pub fn outcome_name(k: u32) -> &'static str {
    match k {
        outcome::SUCCESS => "success",
        outcome::FAIL_APPROACH => "approach collision",
        outcome::FAIL_GRASP => "grasp failure",
        outcome::FAIL_EXTRACTION => "extraction collision",
        outcome::RANDOMIZED => "randomized",
        _ => "aborted",
    }
}

/// Name of a cycle decision code.
pub fn decision_name(d: u32) -> &'static str {
    match d {
        decision::CAPTURED => "captured",
        decision::RELEASED => "released",
        decision::INTERVENTION => "intervention",
        decision::RANDOMIZE => "randomize",
        decision::DEADLINE_MISSED => "deadline missed",
        decision::ACCEPTED => "accepted",
        decision::LOW_CONFIDENCE => "low confidence",
        decision::SHED => "shed",
        decision::STAGE_LOST => "lost with a stage",
        _ => "other",
    }
}

struct Active {
    row: OrderRow,
    cur: usize,
    slot: u32,
}

impl Active {
    fn item(&self) -> Option<&ItemRow> {
        self.row.items.get(self.cur)
    }
    fn advance(&mut self) {
        while self
            .row
            .items
            .get(self.cur)
            .is_some_and(|i| i.state != "pending" || i.delivered >= i.count)
        {
            self.cur += 1;
        }
    }
}

struct Track {
    id: u64,
    hinted: bool,
    /// The operator's pose this cycle refines, and who gave it.
    hint: Option<([f64; 16], String)>,
    /// Its frame reached the cycle tracker.
    framed: bool,
}

enum Phase {
    Idle,
    Cycle(Box<Track>),
    Executing {
        cycle_id: u64,
        sent_ns: u64,
    },
    Randomizing {
        cycle_id: u64,
        sent_ns: u64,
    },
    /// A person will be asked once the request's files are written (off the loop).
    Asking(Box<Asking>),
    Operator {
        cycle_id: u64,
        asked_ns: u64,
    },
}

/// An intervention request waiting for its files.
struct Asking {
    request: InterventionRequest,
    order_id: i64,
    part: String,
    reason: u32,
}

/// The stage kind of a stage process's name (0: not a pipeline stage).
pub fn stage_kind(name: &str) -> u32 {
    match name {
        "ingest" => stage::INGEST,
        "matcher" => stage::MATCHER,
        "gate" => stage::GATE,
        "planner" => stage::PLANNER,
        "arm" => stage::ARM,
        "operator" => stage::OPERATOR,
        _ => 0,
    }
}

/// Translation of a row-major 4 × 4 pose.
fn position_of(m: &[f64; 16]) -> [f64; 3] {
    [m[3], m[7], m[11]]
}

/// Within this of a failed pick's estimate, a detection is taken to be the same one.
const REPEAT_RADIUS_M: f64 = 0.01;

fn repeats(failed: &[(String, [f64; 3])], part: &str, pose: &[f64; 16]) -> bool {
    let p = position_of(pose);
    failed.iter().any(|(n, q)| {
        n == part
            && ((p[0] - q[0]).powi(2) + (p[1] - q[1]).powi(2) + (p[2] - q[2]).powi(2)).sqrt()
                < REPEAT_RADIUS_M
    })
}

fn ms_since(capture_ns: u64, t_ns: u64) -> f64 {
    if t_ns == 0 || capture_ns == 0 {
        f64::NAN
    } else {
        t_ns.saturating_sub(capture_ns) as f64 / 1e6
    }
}

/// The order file of `pickcell order submit` (the `[order]` items of a cell config).
#[derive(Debug, serde::Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
struct OrderFile {
    items: Vec<runtime::config::OrderItem>,
}

/// Reads and checks an order file: known parts (calibrated for the gate), counts ≥ 1.
pub fn read_order_file(
    path: &std::path::Path,
    parts_dir: &std::path::Path,
    calibration_dir: &std::path::Path,
) -> Result<Vec<ItemRow>, String> {
    let text = std::fs::read_to_string(path)
        .map_err(|e| format!("cannot read {}: {e}", path.display()))?;
    let f: OrderFile = toml::from_str(&text).map_err(|e| format!("{}: {e}", path.display()))?;
    if f.items.is_empty() {
        return Err(format!(
            "{}: the order has no items; write items = [{{ part = \"shaft\", count = 1 }}]",
            path.display()
        ));
    }
    let mut out = Vec::new();
    for (i, it) in f.items.iter().enumerate() {
        hw::part::PartModel::load(parts_dir, &it.part)
            .map_err(|e| format!("{}: items[{i}]: {e}", path.display()))?;
        if !(1..=1000).contains(&it.count) {
            return Err(format!(
                "{}: items[{i}].count = {} is out of range; allowed: 1 to 1000",
                path.display(),
                it.count
            ));
        }
        // The same ranges as the config's order (a NaN fails both comparisons and is refused).
        for (key, v, hi) in [
            ("accuracy-mm", it.accuracy_mm, 100.0),
            ("accuracy-deg", it.accuracy_deg, 180.0),
        ] {
            if !(0.01..=hi).contains(&v) {
                return Err(format!(
                    "{}: items[{i}].{key} = {v} is out of range; allowed: 0.01 to {hi}",
                    path.display()
                ));
            }
        }
        if !calibration_dir.join(format!("{}.toml", it.part)).exists() {
            return Err(format!(
                "{}: items[{i}]: part '{}' has no gate calibration in {}; run `pickcell calibrate --part {}`",
                path.display(),
                it.part,
                calibration_dir.display(),
                it.part
            ));
        }
        out.push(item_row(i as u32, it));
    }
    Ok(out)
}

/// The journal row of a config order item.
pub fn item_row(idx: u32, it: &runtime::config::OrderItem) -> ItemRow {
    ItemRow {
        idx,
        part: it.part.clone(),
        count: it.count,
        accuracy_mm: it.accuracy_mm,
        accuracy_deg: it.accuracy_deg,
        delivered: 0,
        attempts: 0,
        state: "pending".into(),
    }
}

/// Settles picks a crash interrupted: a pick the simulated world records as delivered counts as
/// done, any other as interrupted. Returns how many were delivered.
/// `interrupted_by`: what stopped the pick, for the log ("a daemon stop", "the arm stage's
/// death").
pub fn settle_open_picks(
    journal: &Journal,
    orders: &mut [OrderRow],
    open: &[OpenPick],
    world_path: Option<&std::path::Path>,
    interrupted_by: &str,
) -> u64 {
    let delivered: Vec<u64> = world_path
        .and_then(|p| hw::world::SharedWorld::new(p).read().ok().flatten())
        .map(|w| w.deliveries.iter().map(|d| d.cycle_id).collect())
        .unwrap_or_default();
    let mut n = 0;
    for p in open {
        let Some(it) = orders
            .iter_mut()
            .find(|o| o.id == p.order_id)
            .and_then(|o| o.items.iter_mut().find(|i| i.idx == p.item))
        else {
            continue;
        };
        let done = delivered.contains(&p.cycle_id);
        if done {
            it.delivered += 1;
            if it.delivered >= it.count {
                it.state = "done".into();
            }
            n += 1;
        }
        tracing::warn!(
            cycle_id = p.cycle_id,
            delivered = done,
            "pick interrupted by {interrupted_by}; settled from the world's record"
        );
        journal.pick_finished(
            p.cycle_id,
            if done { "success" } else { "interrupted" },
            f64::NAN,
            f64::NAN,
            false,
            f64::NAN,
            true,
            (p.order_id, it),
        );
    }
    n
}

fn destination_pose(opts: &OrderOptions, slot: u32) -> [f64; 16] {
    let (p0, step, yaw) = opts.destination;
    let p = Vector3::new(
        p0[0] + step[0] * slot as f64,
        p0[1] + step[1] * slot as f64,
        p0[2] + step[2] * slot as f64,
    );
    row_major_from_iso(&Isometry3::from_parts(
        Translation3::from(p),
        UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw),
    ))
}

/// The strategy for a pick: the part's table, the grasp uncertainty (perception σ combined with
/// the gripper's slip), the item's accuracy.
fn pick_strategy(opts: &OrderOptions, part: &str, v: &Verdict, it: &ItemRow) -> (u32, String) {
    let s_mm = (v.sigma_position_m * 1e3).hypot(opts.slip.0);
    let s_deg = v.sigma_rotation_rad.to_degrees().hypot(opts.slip.1);
    let sigma = s_mm.max(s_deg);
    match opts.fine_tables.get(part) {
        None => (
            5,
            format!(
                "no fine-positioning characterisation for '{part}': using the most accurate strategy"
            ),
        ),
        Some(t) => match t.select(sigma, it.accuracy_mm, it.accuracy_deg) {
            Some(r) => (
                r.strategy,
                format!(
                    "σ {sigma:.2} → strategy {} (p95 {:.2} mm / {:.2}°, {:.1} s) meets {:.2} mm / {:.2}°",
                    r.strategy, r.p95_mm, r.p95_deg, r.time_s, it.accuracy_mm, it.accuracy_deg
                ),
            ),
            None => (
                5,
                format!(
                    "no characterised strategy meets {:.2} mm / {:.2}° at σ {sigma:.2}: using the most accurate one",
                    it.accuracy_mm, it.accuracy_deg
                ),
            ),
        },
    }
}

/// Runs order mode until no order is left (with `exit_when_idle`), a signal or a shutdown
/// request. `orders` are the unfinished orders (resumed first). The supervisor's one loop
/// ([`crate::drive`]) with order mode's turn ([`OrderMode`]).
pub fn run_orders(
    cell: &Cell,
    stages: &mut Stages,
    opts: &OrderOptions,
    journal: &Journal,
    orders: Vec<OrderRow>,
    first_cycle_id: u64,
) -> Result<OrderSummary, SupervisorRunError> {
    let perr = |e: runtime::CellOpenError| SupervisorRunError::Cell(e);
    let node = cell.node("supervisor")?;
    let ports = Ports {
        cloud_sub: cell.cloud_subscriber(&node).map_err(perr)?,
        trig_pub: cell.publisher::<CaptureTrigger>(&node, &catalogue::CAPTURE_TRIGGER)?,
        release_pub: cell.publisher::<Release>(&node, &catalogue::RELEASES)?,
        cmd_pub: cell.publisher::<ArmCommand>(&node, &catalogue::ARM_COMMANDS)?,
        status_sub: cell.subscriber::<ArmStatus>(&node, &catalogue::ARM_STATUS)?,
        outcome_sub: cell.subscriber::<PickOutcome>(&node, &catalogue::PICK_OUTCOMES)?,
        report_pub: cell.publisher::<CycleReport>(&node, &catalogue::CYCLE_REPORTS)?,
        ask_pub: cell.publisher::<InterventionRequest>(&node, &catalogue::INTERVENTION_REQUESTS)?,
        answer_sub: cell
            .subscriber::<InterventionAnswer>(&node, &catalogue::INTERVENTION_ANSWERS)?,
        hint_pub: cell.publisher::<PoseHint>(&node, &catalogue::POSE_HINTS)?,
    };
    let mut summary = OrderSummary {
        last_cycle_id: first_cycle_id.saturating_sub(1),
        ..Default::default()
    };
    let mut queue: VecDeque<Active> = VecDeque::new();
    for row in orders {
        let slot = journal.delivered_in_order(row.id).unwrap_or(0);
        summary.parts_wanted += row
            .items
            .iter()
            .map(|i| i.count.saturating_sub(i.delivered) as u64)
            .sum::<u64>();
        let mut a = Active { row, cur: 0, slot };
        a.advance();
        tracing::info!(order = a.row.id, source = %a.row.source, slot, "order queued");
        queue.push_back(a);
    }
    // Intervention files are written off the loop (crate::intervention).
    let renderer = intervention::Renderer::start();
    if let Err(e) = &renderer {
        tracing::warn!(error = %e, "no intervention file worker: requests go out without image and cloud files");
    }
    let mut mode = OrderMode {
        opts,
        journal,
        ports,
        summary,
        queue,
        next_cycle: first_cycle_id,
        phase: Phase::Idle,
        held: HeldCloud::default(),
        hint: None,
        kept: crate::examples::ExampleStore::new(opts.examples.0.clone(), opts.examples.1),
        pick_frame: None,
        item_clock_ns: monotonic_ns(),
        failed_picks: Vec::new(),
        refusals: Refusals::default(),
        picking: None,
        renderer,
    };
    let mut l = crate::drive::Loop {
        cell,
        node: &node,
        bus: crate::pump::Bus::open(cell, &node)?,
        swapper: crate::swap::Swapper::new(&opts.swap, stages.spec_of("planner").cloned()),
        stages,
        // Every cycle's progress and end: the state machine of crate::cycle.
        cycles: crate::cycle::Cycles::new(
            crate::cycle::Rules {
                deadline_ns: opts.cycle_deadline.as_nanos() as u64,
                accept_probability: opts.accept_probability,
                active_generation: opts.active_generation,
                await_detections: true,
                await_verdict: true,
                await_plan: true,
                triggered: true,
            },
            first_cycle_id,
        ),
    };
    tracing::info!(
        cell = cell.name(),
        orders = mode.queue.len(),
        "cell running (order mode)"
    );
    crate::drive::run(&mut l, &mut mode)?;
    let OrderMode {
        mut summary,
        phase,
        queue,
        ..
    } = mode;
    let _ = journal.sync();
    if matches!(phase, Phase::Executing { .. }) {
        summary.picks_interrupted += 1;
    }
    if let Phase::Asking(a) = &phase {
        tracing::info!(
            cycle_id = a.request.cycle_id,
            "stopped before the intervention request went out"
        );
    }
    summary.restarts = l.stages.restarts();
    summary.orders_left = queue.len();
    Ok(summary)
}

type Pub<T> = iceoryx2::port::publisher::Publisher<runtime::Ipc, T, ()>;
type Sub<T> = iceoryx2::port::subscriber::Subscriber<runtime::Ipc, T, ()>;

/// Order mode's own ports (the pump has the stage outputs, heartbeats and control).
struct Ports {
    cloud_sub: runtime::CloudSubscriber,
    trig_pub: Pub<CaptureTrigger>,
    release_pub: Pub<Release>,
    cmd_pub: Pub<ArmCommand>,
    status_sub: Sub<ArmStatus>,
    outcome_sub: Sub<PickOutcome>,
    report_pub: Pub<CycleReport>,
    ask_pub: Pub<InterventionRequest>,
    answer_sub: Sub<InterventionAnswer>,
    hint_pub: Pub<PoseHint>,
}

impl Ports {
    fn send(&self, r: &CycleReport) {
        if let Err(e) = self.report_pub.send_copy(*r) {
            tracing::debug!(error = ?e, "cycle report not sent");
        }
    }

    /// The randomize-bin action (Fig. 7), recorded.
    fn randomize(
        &self,
        journal: &Journal,
        id: u64,
        order_id: i64,
        why: &str,
        summary: &mut OrderSummary,
    ) -> Result<Phase, SupervisorRunError> {
        self.cmd_pub
            .send_copy(ArmCommand {
                kind: arm_command::RANDOMIZE,
                cycle_id: id,
                ..Default::default()
            })
            .map_err(|e| SupervisorRunError::Port(format!("{e:?}")))?;
        journal.randomized(id, order_id, why);
        summary.randomizations += 1;
        tracing::info!(cycle_id = id, %why, "randomizing the bin");
        Ok(Phase::Randomizing {
            cycle_id: id,
            sent_ns: monotonic_ns(),
        })
    }

    /// Asks a person (Fig. 7), recorded: the request with its files.
    fn ask_now(
        &self,
        journal: &Journal,
        a: Asking,
        (image, cloud): (String, String),
        summary: &mut OrderSummary,
    ) -> Result<Phase, SupervisorRunError> {
        let mut req = a.request;
        req.image_path = Text256::new(&image);
        req.cloud_path = Text256::new(&cloud);
        req.request_ns = monotonic_ns();
        self.ask_pub
            .send_copy(req)
            .map_err(|e| SupervisorRunError::Port(format!("{e:?}")))?;
        journal.intervention(
            req.cycle_id,
            a.order_id,
            &a.part,
            reason::name(a.reason),
            &image,
            &cloud,
        );
        summary.interventions.0 += 1;
        tracing::info!(cycle_id = req.cycle_id, image = %image, cloud = %cloud, "human intervention requested");
        Ok(Phase::Operator {
            cycle_id: req.cycle_id,
            asked_ns: monotonic_ns(),
        })
    }
}

/// Order mode: the orders' items one capture at a time, what each cycle's end leads to (Fig. 7:
/// pick, re-pile, ask a person), the arm's outcomes and the operator's answers.
struct OrderMode<'a> {
    opts: &'a OrderOptions,
    journal: &'a Journal,
    ports: Ports,
    summary: OrderSummary,
    queue: VecDeque<Active>,
    next_cycle: u64,
    phase: Phase,
    held: HeldCloud,
    /// The operator's pose for the next capture, and who gave it.
    hint: Option<([f64; 16], String)>,
    kept: crate::examples::ExampleStore,
    /// The frame of the pick under way, kept as a labelled example if the pick singulates.
    pick_frame: Option<crate::examples::Kept>,
    item_clock_ns: u64,
    /// Picks that failed since the last re-pile (part, estimated position).
    failed_picks: Vec<(String, [f64; 3])>,
    /// What refused matches of the item in hand have cost so far.
    refusals: Refusals,
    /// The pick under way (part, estimated position).
    picking: Option<(String, [f64; 3])>,
    renderer: std::io::Result<intervention::Renderer>,
}

/// What refused matches of one order item have cost since its last delivery or person asked.
#[derive(Debug, Default, Clone, Copy)]
struct Refusals {
    /// The item (order, index).
    item: (i64, u32),
    /// Re-piles for refused matches.
    repiles: u32,
    /// Captures of the same pile again after a refusal, since the last re-pile.
    retakes: u32,
}

impl crate::drive::Mode for OrderMode<'_> {
    fn name(&self) -> &'static str {
        "order"
    }

    fn stage_down(
        &mut self,
        s: &str,
        cycles: &mut crate::cycle::Cycles,
        ended: &mut Vec<crate::cycle::Ended>,
    ) {
        // A stage that died with the cycle in flight ends it (through the state machine); the
        // arm dying during a command is this mode's own (`news`).
        if matches!(self.phase, Phase::Cycle(_)) {
            ended.extend(cycles.on(
                crate::cycle::Event::StageRestarted {
                    stage: stage_kind(s),
                },
                monotonic_ns(),
            ));
        }
    }

    fn news(&mut self, news: crate::pump::StageNews) -> Result<(), SupervisorRunError> {
        let OrderMode {
            opts,
            journal,
            ports,
            summary,
            queue,
            phase,
            ..
        } = self;
        if let Some(why) = news.held {
            summary.held = Some(why);
        }
        for s in news.down {
            match &*phase {
                // The arm died during a command: its outcome will never come. The world's
                // record says whether the part was delivered before it died.
                Phase::Executing { cycle_id, .. } if s == "arm" => {
                    let id = *cycle_id;
                    if let Some(order) = queue.front_mut() {
                        let open = [OpenPick {
                            cycle_id: id,
                            order_id: order.row.id,
                            item: order.row.items.get(order.cur).map_or(0, |i| i.idx),
                        }];
                        let n = settle_open_picks(
                            journal,
                            std::slice::from_mut(&mut order.row),
                            &open,
                            opts.world_path.as_deref(),
                            "the arm stage's death",
                        );
                        if let Err(e) = journal.sync() {
                            tracing::error!(error = %e, "journal unavailable");
                        }
                        if n > 0 {
                            order.slot += 1;
                            summary.parts_delivered += 1;
                            if let Some(it) = order.row.items.get_mut(order.cur) {
                                it.attempts = 0;
                            }
                        } else {
                            *summary.pick_failures.entry(outcome::ABORTED).or_default() += 1;
                        }
                        summary.recovered += n;
                    }
                    *phase = Phase::Idle;
                }
                Phase::Randomizing { .. } if s == "arm" => *phase = Phase::Idle,
                _ => {}
            }
        }
        while let Ok(Some(s)) = ports.status_sub.receive() {
            summary.arm_loop = (s.period_p99_ns, s.jitter_p99_ns, s.overruns);
        }
        // A subscriber that attached since (a probe, an operator station) gets the kept history
        // now, not at the next send: an open request may wait a long time for one.
        {
            use iceoryx2::port::update_connections::UpdateConnections;
            let _ = ports.ask_pub.update_connections();
            let _ = ports.report_pub.update_connections();
        }
        Ok(())
    }

    fn response(&self, _cycles: &crate::cycle::Cycles) -> ControlResponse {
        let (done, total) = self.queue.front().map_or((0, 0), |a| {
            (
                a.row.items.iter().map(|i| i.delivered).sum::<u32>(),
                a.row.items.iter().map(|i| i.count).sum::<u32>(),
            )
        });
        ControlResponse {
            mode: 1,
            last_cycle_id: self.summary.last_cycle_id,
            parts_done: done,
            parts_total: total,
            ..Default::default()
        }
    }

    fn control(
        &mut self,
        r: &shared_types::ControlRequest,
        resp: &mut ControlResponse,
        swapper: &crate::swap::Swapper,
    ) -> Option<String> {
        let OrderMode {
            opts,
            journal,
            summary,
            queue,
            phase,
            ..
        } = self;
        let phase = &*phase;
        match r.kind {
            control::STATUS if summary.held.is_some() => Some(format!(
                "HOLD: {}; {} parts delivered this run",
                summary.held.as_deref().unwrap_or_default(),
                summary.parts_delivered
            )),
            control::STATUS => {
                let now = match phase {
                    Phase::Idle => "idle",
                    Phase::Cycle(_) => "perceiving",
                    Phase::Executing { .. } => "picking",
                    Phase::Randomizing { .. } => "randomizing the bin",
                    Phase::Asking(_) => "writing an intervention request",
                    Phase::Operator { .. } => "waiting for an operator",
                };
                let order = match queue.front().and_then(|a| a.item().map(|i| (a.row.id, i))) {
                    Some((id, i)) => format!(
                        "order {id}: '{}' {}/{} delivered, attempt {}; {now}; {} orders queued; {} parts delivered this run",
                        i.part,
                        i.delivered,
                        i.count,
                        i.attempts,
                        queue.len(),
                        summary.parts_delivered
                    ),
                    None => format!(
                        "no order; {now}; {} parts delivered this run",
                        summary.parts_delivered
                    ),
                };
                Some(format!("{order}; {}", swapper.status_line()))
            }
            control::SUBMIT_ORDER => Some(
                match read_order_file(
                    std::path::Path::new(r.argument.as_str()),
                    &opts.parts_dir,
                    &opts.calibration_dir,
                )
                .map_err(|e| e.to_string())
                .and_then(|items| {
                    journal
                        .submit_order(r.argument.as_str(), items.clone())
                        .map(|id| (id, items))
                        .map_err(|e| e.to_string())
                }) {
                    Ok((id, items)) => {
                        let n: u32 = items.iter().map(|i| i.count).sum();
                        summary.parts_wanted += n as u64;
                        queue.push_back(Active {
                            row: OrderRow {
                                id,
                                source: r.argument.as_str().into(),
                                items,
                            },
                            cur: 0,
                            slot: 0,
                        });
                        tracing::info!(order = id, parts = n, "order submitted");
                        format!(
                            "order {id} accepted: {n} parts, position {} in the queue",
                            queue.len()
                        )
                    }
                    Err(e) => {
                        resp.code = 1;
                        e
                    }
                },
            ),
            _ => None,
        }
    }

    fn frames(&mut self, cycles: &mut crate::cycle::Cycles, ended: &mut Vec<crate::cycle::Ended>) {
        use crate::cycle::Event;
        let OrderMode {
            ports, phase, held, ..
        } = self;
        let now = monotonic_ns();
        if let Phase::Cycle(t) = phase
            && !t.framed
            && let Some(s) = held.for_cycle(&ports.cloud_sub, t.id)
        {
            let h = s.user_header();
            t.framed = true;
            ended.extend(cycles.on(
                Event::Frame {
                    cycle_id: h.cycle_id,
                    capture_ns: h.capture_ns,
                    publish_ns: h.publish_ns,
                },
                now,
            ));
        }
    }

    fn swapped(&mut self, r: crate::swap::SwapRecord) {
        self.journal.swap(&r);
        self.summary.swaps.push(r);
    }

    fn ended(&mut self, e: crate::cycle::Ended) -> Result<(), SupervisorRunError> {
        use crate::cycle::{Action, End};
        let OrderMode {
            opts,
            journal,
            ports,
            summary,
            queue,
            phase,
            held,
            kept,
            pick_frame,
            failed_picks,
            refusals,
            picking,
            renderer,
            ..
        } = self;
        // Only the cycle in flight has an order item to decide for.
        // Only the cycle in flight has an order item to decide for.
        let Phase::Cycle(t) = &*phase else {
            return Ok(());
        };
        if t.id != e.cycle_id {
            return Ok(());
        }
        let Phase::Cycle(t) = std::mem::replace(phase, Phase::Idle) else {
            return Ok(());
        };
        let t = *t;
        let mut report = e.report;
        summary.cycles += 1;
        let Some(order) = queue.front_mut() else {
            return Ok(());
        };
        let order_id = order.row.id;
        let Some(idx) = order.row.items.get(order.cur).map(|i| i.idx) else {
            return Ok(());
        };
        let item = order.row.items[order.cur].clone();
        let capture_ns = report.capture_ns;
        let mut rec = CycleRecord {
            cycle_id: t.id,
            order_id,
            item: idx,
            part: item.part.clone(),
            hinted: t.hinted,
            match_ms: ms_since(capture_ns, report.stage_end_ns[stage::MATCHER as usize]),
            gate_ms: ms_since(capture_ns, report.stage_end_ns[stage::GATE as usize]),
            plan_ms: ms_since(capture_ns, report.stage_end_ns[stage::PLANNER as usize]),
            release_ms: f64::NAN,
            ..Default::default()
        };
        let span = tracing::info_span!("cycle", cycle_id = t.id, part = %item.part);
        let _g = span.enter();
        // The verdict the arm gets: a plan may pick another accepted detection than the
        // verdict's, and the arm must get the estimate the plan was made for.
        let verdict_of = |end: &End| match *end {
            End::Released(p, mut v) => {
                if hw::geom::iso_from_row_major(&p.base_from_part, 1e-4).is_ok() {
                    v.detection.base_from_part = p.base_from_part;
                    v.sigma_position_m = p.sigma_position_m;
                    v.sigma_rotation_rad = p.sigma_rotation_rad;
                }
                Some(v)
            }
            End::Refused(v) | End::Accepted(v) | End::NoPlan(_, v) => Some(v),
            _ => None,
        };
        let v_end = verdict_of(&e.end);
        // Labelled frames for the journal refit: the matcher's refinement of an operator's
        // pose (when it stayed near what the person gave, whatever the gate said), and the
        // frame of a released pick (copied once the arm has its command, kept if it
        // singulates).
        let mut frame_copy = |label: [f64; 16], source: String| {
            let pose = hw::geom::iso_from_row_major(&label, 1e-4).ok()?;
            let s = held.for_cycle(&ports.cloud_sub, t.id)?;
            Some(crate::examples::Kept {
                cycle_id: t.id,
                header: *s.user_header(),
                points: s.payload().to_vec(),
                part: item.part.clone(),
                base_from_part: pose,
                source,
            })
        };
        let mut operator_kept = false;
        if kept.enabled()
                && let (Some((_, who)), Some(v)) = (&t.hint, &v_end)
                && v.judged > 0
                // The matcher's refinement stayed near the person's pose (its flag): it
                // confirms it, rather than having slid onto something else.
                && v.detection.flags & shared_types::detection_flags::OPERATOR_CONFIRMED != 0
                && let Some(k) = frame_copy(
                    v.detection.base_from_part,
                    format!("operator {who}: the pose given, refined by the matcher"),
                )
        {
            kept.keep(k);
            operator_kept = true;
        }
        *pick_frame = None;
        // What to do next (Fig. 7, crate::cycle::decide). A failed pick leaves the bin as
        // it was, so the same match and plan come back; a second try of the same thing
        // would fail the same way (e.g. a wrong match the gate trusted): re-pile instead.
        if refusals.item != (order_id, idx) {
            *refusals = Refusals {
                item: (order_id, idx),
                ..Refusals::default()
            };
        }
        let ctx = crate::cycle::Context {
            operator: opts.operator || !opts.operator_timeout.is_zero(),
            low_sigma_m: opts.low_sigma_m,
            repile_first: refusals.repiles < opts.repile_before_asking,
            retake_first: refusals.retakes < opts.retakes_before_repile,
            repeats_failed_pick: matches!(e.end, End::Released(..))
                && v_end.is_some_and(|v| {
                    repeats(failed_picks, &item.part, &v.detection.base_from_part)
                }),
        };
        let action = crate::cycle::decide(&e, &ctx);
        rec.decision = match e.end {
            End::Released(..) => "released",
            End::Refused(_) => "low-confidence",
            End::NoPlan(..) => "no-plan",
            End::Missed { .. } => "deadline-missed",
            End::Shed { .. } => "shed",
            End::Lost { .. } => "stage-lost",
            End::Captured | End::Detected { .. } | End::Accepted(_) => "perceived",
        }
        .into();
        match e.end {
            End::Refused(v) => {
                rec.reason = reason::name(v.reason).into();
                tracing::info!(
                    reason = reason::name(v.reason),
                    hinted = t.hinted,
                    "low confidence"
                );
            }
            End::NoPlan(p, _) => {
                rec.reason = "no-plan".into();
                tracing::info!(sigma_mm = p.sigma_position_m * 1e3, "no plan");
            }
            End::Missed {
                late_stage,
                over_ns,
            } => {
                rec.late_stage = late_stage;
                summary.deadline_misses += 1;
                tracing::warn!(
                    late_stage,
                    late_by_ms = over_ns as f64 / 1e6,
                    "cycle missed its deadline; retrying"
                );
            }
            End::Lost { stage } => {
                rec.late_stage = stage;
                tracing::warn!(stage, "a stage died with the cycle in flight; retrying");
            }
            End::Shed { stage } => {
                rec.late_stage = stage;
                tracing::warn!(stage, "a stage skipped the cycle in flight; retrying");
            }
            _ => {}
        }
        let mut want_operator: Option<(u32, [f64; 16])> = None;
        let mut want_randomize: Option<&'static str> = None;
        match action {
            Action::Pick => {
                let (End::Released(p, _), Some(v)) = (e.end, v_end) else {
                    return Ok(());
                };
                let rel = Release {
                    cycle_id: t.id,
                    capture_ns: p.capture_ns,
                    release_ns: report.release_ns,
                    generation: p.generation,
                    planner_id: p.planner_id,
                    reserved: 0,
                };
                ports
                    .release_pub
                    .send_copy(rel)
                    .map_err(|e| SupervisorRunError::Port(format!("{e:?}")))?;
                let lat = rel.release_ns.saturating_sub(rel.capture_ns);
                summary.capture_to_release_ns.record(lat);
                rec.release_ms = lat as f64 / 1e6;
                let (strategy, why) = pick_strategy(opts, &item.part, &v, &item);
                tracing::info!(capture_to_release_ms = lat as f64 / 1e6, strategy, %why, slot = order.slot, "plan released; picking");
                journal.cycle(rec.clone());
                journal.pick_started(t.id, order_id, idx, &item.part, order.slot, strategy);
                // The pick must be on record before the arm moves.
                if let Err(e) = journal.sync() {
                    tracing::error!(error = %e, "journal unavailable; the pick is not executed");
                    ports.send(&report);
                    return Ok(());
                }
                let cmd = ArmCommand {
                    kind: arm_command::EXECUTE,
                    strategy,
                    cycle_id: t.id,
                    release: rel,
                    base_from_destination: destination_pose(opts, order.slot),
                    base_from_part_estimate: v.detection.base_from_part,
                    sigma_position_m: v.sigma_position_m,
                    sigma_rotation_rad: v.sigma_rotation_rad,
                };
                ports
                    .cmd_pub
                    .send_copy(cmd)
                    .map_err(|e| SupervisorRunError::Port(format!("{e:?}")))?;
                summary.picks += 1;
                // Copied after the command is out: the copy is not on the release path.
                if kept.enabled() && !operator_kept {
                    *pick_frame = frame_copy(
                        v.detection.base_from_part,
                        "a pick at this pose singulated".into(),
                    );
                }
                *picking = Some((item.part.clone(), position_of(&v.detection.base_from_part)));
                *phase = Phase::Executing {
                    cycle_id: t.id,
                    sent_ns: monotonic_ns(),
                };
                ports.send(&report);
                return Ok(());
            }
            Action::AskOperator { reason: r } => {
                let guess = match v_end {
                    Some(v) if v.judged > 0 => v.detection.base_from_part,
                    _ => shared_types::IDENTITY_4X4,
                };
                want_operator = Some((r, guess));
                refusals.repiles = 0;
                refusals.retakes = 0;
            }
            Action::Randomize(why) => {
                if why == crate::cycle::Why::RefusedRepileFirst {
                    refusals.repiles += 1;
                }
                // A new pile: a new look's worth of retakes.
                refusals.retakes = 0;
                if why == crate::cycle::Why::RepeatOfFailedPick {
                    rec.decision = "randomize".into();
                    rec.reason = "repeat-of-failed-pick".into();
                    tracing::warn!("a pick of this part at this pose failed already");
                }
                want_randomize = Some(why.text());
            }
            Action::Retry => {}
            Action::Retake => {
                refusals.retakes += 1;
                summary.retakes += 1;
                rec.decision = "retake".into();
                tracing::info!(
                    retake = refusals.retakes,
                    "match refused; capturing the same bin again before re-piling"
                );
            }
        }
        if let Some((r, guess)) = want_operator {
            report.decision = decision::INTERVENTION;
            rec.decision = "intervention".into();
            // The part model: its mesh (the settings file if the mesh cannot be named).
            let model = hw::part::PartModel::load(&opts.parts_dir, &item.part)
                .map(|m| m.mesh_path.display().to_string())
                .unwrap_or_else(|_| {
                    opts.parts_dir
                        .join(format!("{}.toml", item.part))
                        .display()
                        .to_string()
                });
            let request = InterventionRequest {
                cycle_id: t.id,
                capture_ns,
                part: Name32::new(&item.part),
                reason: r,
                reserved: 0,
                image_path: Text256::new(""),
                cloud_path: Text256::new(""),
                model_path: Text256::new(&model),
                base_from_part_guess: guess,
                request_ns: 0,
            };
            let asking = Box::new(Asking {
                request,
                order_id,
                part: item.part.clone(),
                reason: r,
            });
            // The files are written by the worker; the request goes out when they are.
            let job = held.for_cycle(&ports.cloud_sub, t.id).map(|s| {
                let h = *s.user_header();
                intervention::Job {
                    dir: opts.intervention_dir.clone(),
                    cycle: t.id,
                    points: s.payload().to_vec(),
                    width: h.width,
                    part: item.part.clone(),
                    why: reason::name(r).to_string(),
                    guess: (guess != shared_types::IDENTITY_4X4).then(|| position_of(&guess)),
                }
            });
            let queued = match (job, &renderer) {
                (Some(job), Ok(w)) => w.submit(job).is_ok(),
                _ => false,
            };
            *phase = if queued {
                Phase::Asking(asking)
            } else {
                tracing::warn!(
                    cycle_id = t.id,
                    "intervention files not written: the frame is gone or the file worker is not running"
                );
                ports.ask_now(journal, *asking, (String::new(), String::new()), summary)?
            };
        } else if let Some(why) = want_randomize {
            report.decision = decision::RANDOMIZE;
            rec.decision = "randomize".into();
            *phase = ports.randomize(journal, t.id, order_id, why, summary)?;
        }
        journal.cycle(rec);
        ports.send(&report);
        Ok(())
    }

    fn turn(
        &mut self,
        bus: &crate::pump::Bus,
        cycles: &mut crate::cycle::Cycles,
        ended: &mut Vec<crate::cycle::Ended>,
    ) -> Result<Flow, SupervisorRunError> {
        let OrderMode {
            opts,
            journal,
            ports,
            summary,
            queue,
            next_cycle,
            phase,
            hint,
            kept,
            pick_frame,
            item_clock_ns,
            failed_picks,
            refusals,
            picking,
            renderer,
            ..
        } = self;
        // The arm.
        while let Ok(Some(o)) = ports.outcome_sub.receive() {
            let o = *o;
            match &*phase {
                Phase::Executing { cycle_id, .. } if *cycle_id == o.stamp.cycle_id => {
                    let Some(order) = queue.front_mut() else {
                        break;
                    };
                    let order_id = order.row.id;
                    let cur = order.cur;
                    let it = &mut order.row.items[cur];
                    let took = o.stamp.end_ns.saturating_sub(o.stamp.start_ns) as f64 * 1e-9;
                    let (emm, edeg) = (
                        o.placement_error_m * 1e3,
                        o.placement_error_rad.to_degrees(),
                    );
                    let within = o.outcome == outcome::SUCCESS
                        && emm <= it.accuracy_mm
                        && edeg <= it.accuracy_deg;
                    if o.outcome == outcome::SUCCESS {
                        it.delivered += 1;
                        // The attempt limit is per part: the next part starts afresh.
                        it.attempts = 0;
                        refusals.repiles = 0;
                        refusals.retakes = 0;
                        if it.delivered >= it.count {
                            it.state = "done".into();
                        }
                        order.slot += 1;
                        summary.parts_delivered += 1;
                        summary.placement_errors.push((emm, edeg));
                        *summary.strategies.entry(o.strategy).or_default() += 1;
                        if within {
                            summary.within_accuracy += 1;
                        }
                        let now = monotonic_ns();
                        summary
                            .time_per_part_s
                            .push(now.saturating_sub(*item_clock_ns) as f64 * 1e-9);
                        *item_clock_ns = now;
                        if let Some(k) = pick_frame.take()
                            && k.cycle_id == o.stamp.cycle_id
                        {
                            kept.keep(k);
                        }
                    } else {
                        *summary.pick_failures.entry(o.outcome).or_default() += 1;
                        if let Some(p) = picking.take() {
                            failed_picks.push(p);
                        }
                    }
                    *pick_frame = None;
                    *picking = None;
                    tracing::info!(
                        outcome = outcome_name(o.outcome),
                        placement_error_mm = emm,
                        placement_error_deg = edeg,
                        within_accuracy = within,
                        took_s = took,
                        delivered = it.delivered,
                        of = it.count,
                        "pick done"
                    );
                    let row = it.clone();
                    journal.pick_finished(
                        o.stamp.cycle_id,
                        outcome_name(o.outcome),
                        emm,
                        edeg,
                        within,
                        took,
                        false,
                        (order_id, &row),
                    );
                    if let Err(e) = journal.sync() {
                        tracing::error!(error = %e, "journal unavailable");
                    }
                    *phase = Phase::Idle;
                }
                Phase::Randomizing { cycle_id, .. } if *cycle_id == o.stamp.cycle_id => {
                    tracing::info!(world_version = o.world_version, "bin re-piled");
                    failed_picks.clear();
                    *phase = Phase::Idle;
                }
                _ => tracing::debug!(
                    cycle_id = o.stamp.cycle_id,
                    "outcome of no pending command ignored"
                ),
            }
        }
        match &*phase {
            Phase::Executing { cycle_id, sent_ns } | Phase::Randomizing { cycle_id, sent_ns }
                if monotonic_ns().saturating_sub(*sent_ns) > opts.arm_timeout.as_nanos() as u64 =>
            {
                tracing::error!(
                    cycle_id,
                    "no outcome from the arm in time; the command counts as lost"
                );
                *summary.pick_failures.entry(outcome::ABORTED).or_default() += 1;
                *phase = Phase::Idle;
            }
            _ => {}
        }
        // The request waiting for its files goes out when they are written.
        if let Phase::Asking(a) = &*phase {
            let cycle_id = a.request.cycle_id;
            let files = match renderer.as_ref().map(|w| w.poll()) {
                Ok(intervention::Poll::Pending) => None,
                Ok(intervention::Poll::Ready(r)) if r.cycle != cycle_id => {
                    tracing::debug!(
                        cycle_id = r.cycle,
                        "intervention files of another cycle ignored"
                    );
                    None
                }
                Ok(intervention::Poll::Ready(r)) => Some({
                    tracing::info!(
                        cycle_id,
                        took_ms = r.took_s * 1e3,
                        "intervention files written (off the loop)"
                    );
                    r.files.unwrap_or_else(|e| {
                        tracing::warn!(cycle_id, error = %e, "intervention files not written");
                        (String::new(), String::new())
                    })
                }),
                Ok(intervention::Poll::Gone) | Err(_) => {
                    tracing::warn!(
                        cycle_id,
                        "intervention file worker gone; asking without files"
                    );
                    Some((String::new(), String::new()))
                }
            };
            if let Some(files) = files
                && let Phase::Asking(a) = std::mem::replace(phase, Phase::Idle)
            {
                *phase = ports.ask_now(journal, *a, files, summary)?;
            }
        }
        // The operator.
        while let Ok(Some(a)) = ports.answer_sub.receive() {
            let a = *a;
            if let Phase::Operator { cycle_id, asked_ns } = &*phase
                && *cycle_id == a.cycle_id
            {
                let after = monotonic_ns().saturating_sub(*asked_ns) as f64 * 1e-9;
                journal.intervention_answered(a.cycle_id, a.found == 1, a.operator.as_str(), after);
                let valid = a.found == 1 && iso_from_row_major(&a.base_from_part, 1e-3).is_ok();
                tracing::info!(
                    found = valid,
                    operator = a.operator.as_str(),
                    after_s = after,
                    "operator answered"
                );
                if valid {
                    summary.interventions.1 += 1;
                    *hint = Some((a.base_from_part, a.operator.as_str().to_string()));
                    *phase = Phase::Idle;
                } else {
                    let order_id = queue.front().map_or(0, |o| o.row.id);
                    *phase = ports.randomize(
                        journal,
                        a.cycle_id,
                        order_id,
                        "the operator did not find the part",
                        summary,
                    )?;
                }
            }
        }
        if let Phase::Operator { cycle_id, asked_ns } = &*phase
            && monotonic_ns().saturating_sub(*asked_ns) > opts.operator_timeout.as_nanos() as u64
        {
            let id = *cycle_id;
            tracing::warn!(
                cycle_id = id,
                "no operator answer in time; randomizing the bin instead"
            );
            let order_id = queue.front().map_or(0, |o| o.row.id);
            *phase =
                ports.randomize(journal, id, order_id, "no operator answer in time", summary)?;
        }
        // Holding: the pick or re-pile under way finishes, nothing new starts.
        if summary.held.is_some() && matches!(phase, Phase::Idle) {
            if opts.exit_when_idle {
                return Ok(Flow::Stop);
            }
            return Ok(Flow::Go);
        }
        // Next capture, next item, next order.
        if matches!(phase, Phase::Idle) {
            let Some(order) = queue.front_mut() else {
                if opts.exit_when_idle {
                    return Ok(Flow::Stop);
                }
                return Ok(Flow::Go);
            };
            order.advance();
            let Some(cur) = order.row.items.get(order.cur).map(|_| order.cur) else {
                // Finished either way; "incomplete" says an item was given up.
                let gave_up = order.row.items.iter().any(|i| i.state == "gave-up");
                journal.order_state(order.row.id, if gave_up { "incomplete" } else { "done" });
                let _ = journal.sync();
                tracing::info!(order = order.row.id, "order finished");
                summary.orders_done += 1;
                queue.pop_front();
                *hint = None;
                return Ok(Flow::Go);
            };
            let order_id = order.row.id;
            let it = &mut order.row.items[cur];
            if it.attempts >= opts.max_attempts {
                it.state = "gave-up".into();
                tracing::error!(order = order_id, part = %it.part, delivered = it.delivered, of = it.count, attempts = it.attempts, "attempt limit reached; item given up");
                summary
                    .gave_up
                    .push((order_id, it.part.clone(), it.delivered, it.count));
                journal.item(order_id, it);
                *hint = None;
                return Ok(Flow::Go);
            }
            let ready = opts.needed.iter().all(|k| bus.beats(*k));
            if !ready {
                return Ok(Flow::Go);
            }
            it.attempts += 1;
            journal.item(order_id, it);
            let id = *next_cycle;
            *next_cycle += 1;
            summary.last_cycle_id = id;
            let part = Name32::new(&it.part);
            let hinted = hint.is_some();
            let hint_kept = hint.clone();
            if let Some((pose, _)) = hint.take() {
                ports
                    .hint_pub
                    .send_copy(PoseHint {
                        cycle_id: id,
                        part,
                        source: hint_source::OPERATOR,
                        reserved: 0,
                        base_from_part: pose,
                    })
                    .map_err(|e| SupervisorRunError::Port(format!("{e:?}")))?;
            }
            let t = CaptureTrigger {
                cycle_id: id,
                trigger_ns: monotonic_ns(),
                part,
            };
            ports
                .trig_pub
                .send_copy(t)
                .map_err(|e| SupervisorRunError::Port(format!("{e:?}")))?;
            tracing::debug!(cycle_id = id, part = %it.part, attempt = it.attempts, hinted, "capture");
            ended.extend(cycles.on(
                crate::cycle::Event::Triggered {
                    cycle_id: id,
                    hinted,
                },
                t.trigger_ns,
            ));
            *phase = Phase::Cycle(Box::new(Track {
                id,
                hinted,
                hint: hint_kept,
                framed: false,
            }));
        }
        Ok(Flow::Go)
    }

    fn interrupted(&mut self) {
        self.summary.interrupted = true;
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_detection_where_a_pick_failed_is_recognised() {
        let mut pose = shared_types::IDENTITY_4X4;
        pose[3] = 0.1;
        pose[7] = 0.02;
        pose[11] = 0.03;
        let failed = vec![("shaft".to_string(), [0.105, 0.02, 0.03])];
        assert!(repeats(&failed, "shaft", &pose));
        assert!(!repeats(&failed, "wedge", &pose));
        pose[3] = 0.12;
        assert!(!repeats(&failed, "shaft", &pose));
    }

    #[test]
    fn a_pick_interrupted_by_the_stop_is_not_counted_as_singulated() {
        let s = OrderSummary {
            picks: 3,
            picks_interrupted: 1,
            ..Default::default()
        };
        let r = s.report();
        assert!(
            r.contains("3 executed, 2 singulated (100.0 % of finished), 0 failed, 1 interrupted"),
            "{r}"
        );
    }

    #[test]
    fn order_files_are_checked_and_every_refusal_says_what_and_where() {
        let d = tempfile::tempdir().unwrap();
        let parts = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let calib =
            std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/calibration");
        let check = |text: &str| {
            let p = d.path().join("o.toml");
            std::fs::write(&p, text).unwrap();
            read_order_file(&p, &parts, &calib)
        };
        let ok = check("items = [{ part = \"shaft\", count = 2, accuracy-mm = 1.5 }]").unwrap();
        assert_eq!(
            (
                ok[0].part.as_str(),
                ok[0].count,
                ok[0].accuracy_mm,
                ok[0].accuracy_deg
            ),
            ("shaft", 2, 1.5, 2.0)
        );
        for (text, says) in [
            ("items = [", "o.toml"),
            ("items = []", "no items"),
            (
                "items = [{ part = \"shaft\", count = 0 }]",
                "count = 0 is out of range",
            ),
            (
                "items = [{ part = \"shaft\", count = 1, colour = 3 }]",
                "colour",
            ),
            (
                "items = [{ part = \"sprocket\", count = 1 }]",
                "unknown part 'sprocket'",
            ),
            (
                "items = [{ part = \"shaft\", count = 1, accuracy-mm = -3 }]",
                "items[0].accuracy-mm = -3 is out of range",
            ),
            (
                "items = [{ part = \"shaft\", count = 1, accuracy-mm = nan }]",
                "items[0].accuracy-mm = NaN is out of range",
            ),
            (
                "items = [{ part = \"shaft\", count = 1, accuracy-deg = inf }]",
                "items[0].accuracy-deg = inf is out of range",
            ),
        ] {
            let e = check(text).unwrap_err();
            assert!(e.contains(says), "{text}: {e}");
        }
        let e = read_order_file(&d.path().join("missing.toml"), &parts, &calib).unwrap_err();
        assert!(
            e.contains("cannot read") && e.contains("missing.toml"),
            "{e}"
        );
        let empty = tempfile::tempdir().unwrap();
        let p = d.path().join("o.toml");
        std::fs::write(&p, "items = [{ part = \"shaft\", count = 1 }]").unwrap();
        let e = read_order_file(&p, &parts, empty.path()).unwrap_err();
        assert!(e.contains("pickcell calibrate --part shaft"), "{e}");
    }
}
