//! The supervisor: owns the cell's stage processes and drives its cycles.
//!
//! - [`Stages`] starts each stage as its own OS process, reaps it when it exits (an unreaped
//!   child keeps its iceoryx2 resources alive), restarts a stage that dies or stops sending
//!   heartbeats (hangs), up to a limit, and on shutdown forwards SIGTERM, waits a grace period,
//!   then SIGKILLs whatever is left and removes the dead nodes' shared memory.
//! - [`run_cell`] is the daemon's loop: in order mode it triggers one capture per cycle and waits
//!   for the frame within the cycle deadline; in stream mode it observes the free-running frames.
//!   Later stages (matcher, gate, planner, arm) plug into the same loop.

pub mod cycle;
pub mod drive;
pub mod examples;
pub mod intervention;
pub mod journal;
pub mod order;
pub mod pump;
pub mod swap;
pub mod truth;

use core::time::Duration;
use runtime::{Cell, CellOpenError, monotonic_ns};
use shared_types::{
    CaptureTrigger, ControlResponse, CycleReport, Heartbeat, Release, catalogue, control, decision,
    stage, verdict,
};
use std::collections::HashMap;
use std::path::PathBuf;
use std::process::{Child, Command, ExitStatus};

/// Errors of the supervisor.
#[derive(Debug, thiserror::Error)]
pub enum SupervisorRunError {
    /// A stage process could not be started.
    #[error("cannot start stage '{stage}' ({program}): {source}")]
    Spawn {
        /// Stage name.
        stage: String,
        /// Program.
        program: String,
        /// Cause.
        source: std::io::Error,
    },
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
    /// A port could not be used.
    #[error("shared memory: {0}")]
    Port(String),
}

/// How to start one stage process.
#[derive(Debug, Clone)]
pub struct StageSpec {
    /// Name in logs (e.g. "ingest").
    pub name: String,
    /// Stage kind (`shared_types::stage`).
    pub kind: u32,
    /// Program.
    pub program: PathBuf,
    /// Arguments.
    pub args: Vec<String>,
}

struct Running {
    spec: StageSpec,
    child: Option<Child>,
    started_ns: u64,
    last_heartbeat_ns: u64,
    restarts: u32,
    /// When each restart within the window happened.
    recent_restarts_ns: std::collections::VecDeque<u64>,
    /// Dead, to be started again at this time (the backoff).
    restart_at_ns: Option<u64>,
    /// Deaths in a row, each after the first within [`STABLE_NS`] of its start (the backoff's
    /// exponent).
    quick_deaths: u32,
    /// Restarted when it dies; a trial (a planner in shadow) or a retiring process is not.
    restart: bool,
}

/// A process told to exit (SIGTERM), SIGKILLed at `kill_at_ns` if it has not.
struct Retiring {
    name: String,
    child: Child,
    kill_at_ns: u64,
}

/// A stage that ran this long before it died is restarted at once again: the backoff grows only
/// for a crash loop, not for separate faults.
const STABLE_NS: u64 = 10_000_000_000;

/// Something that happened to a stage.
#[derive(Debug, Clone, PartialEq)]
pub enum StageEvent {
    /// The stage died (exited, or hung and was killed); it starts again after a backoff.
    Restarted {
        /// Stage.
        stage: String,
        /// Why.
        cause: String,
    },
    /// The stage died once more than the restart budget allows: it is not restarted and the
    /// cell holds (no new cycle; a person must look).
    Held {
        /// Stage.
        stage: String,
        /// Why, with the budget and how to change it.
        why: String,
    },
    /// A process that is not restarted (a trial) died or hung and was killed.
    Exited {
        /// Its name.
        stage: String,
        /// Why.
        cause: String,
    },
    /// A retired process is gone (reaped).
    Retired {
        /// Its name.
        stage: String,
        /// How it ended (its exit status; "killed after the grace" if it ignored SIGTERM).
        how: String,
    },
}

/// Liveness thresholds.
#[derive(Debug, Clone, Copy)]
pub struct Liveness {
    /// A stage with no heartbeat for this long is hung.
    pub heartbeat_timeout: Duration,
    /// Restarts allowed per stage within `restart_window`.
    pub max_restarts: u32,
    /// Restarts older than this no longer count against the budget.
    pub restart_window: Duration,
    /// First restart's wait, doubled per further death within the window (at most 32×).
    pub restart_backoff: Duration,
    /// SIGTERM → SIGKILL grace on shutdown.
    pub shutdown_grace: Duration,
}

/// The stage processes of a cell.
pub struct Stages {
    running: Vec<Running>,
    retiring: Vec<Retiring>,
    liveness: Liveness,
    held: Option<String>,
}

fn spawn(spec: &StageSpec) -> Result<Child, SupervisorRunError> {
    let mut cmd = Command::new(&spec.program);
    cmd.args(&spec.args);
    // If the supervisor itself dies (even by SIGKILL), the kernel sends the stage SIGTERM, so no
    // orphan keeps the cell's shared memory alive.
    // SAFETY: prctl and getppid are async-signal-safe; the closure touches no shared state.
    unsafe {
        use std::os::unix::process::CommandExt;
        let parent = libc::getpid();
        cmd.pre_exec(move || {
            if libc::prctl(libc::PR_SET_PDEATHSIG, libc::SIGTERM) != 0 {
                return Err(std::io::Error::last_os_error());
            }
            // The parent may have died between fork and prctl.
            if libc::getppid() != parent {
                libc::_exit(1);
            }
            Ok(())
        });
    }
    cmd.spawn().map_err(|source| SupervisorRunError::Spawn {
        stage: spec.name.clone(),
        program: spec.program.display().to_string(),
        source,
    })
}

fn describe(status: ExitStatus) -> String {
    use std::os::unix::process::ExitStatusExt;
    match (status.code(), status.signal()) {
        (Some(c), _) => format!("exit code {c}"),
        (_, Some(s)) => format!("killed by signal {s}"),
        _ => "unknown exit".into(),
    }
}

fn signal(child: &Child, sig: i32) {
    // SAFETY: kill(2) on a pid we own and have not reaped yet, so it cannot name another process.
    unsafe {
        libc::kill(child.id() as i32, sig);
    }
}

impl Stages {
    /// Starts every stage.
    pub fn start(specs: Vec<StageSpec>, liveness: Liveness) -> Result<Stages, SupervisorRunError> {
        let mut stages = Stages {
            running: Vec::new(),
            retiring: Vec::new(),
            liveness,
            held: None,
        };
        for spec in specs {
            stages.add(spec, true)?;
        }
        Ok(stages)
    }

    fn add(&mut self, spec: StageSpec, restart: bool) -> Result<u32, SupervisorRunError> {
        let child = spawn(&spec)?;
        let pid = child.id();
        tracing::info!(stage = %spec.name, pid, restart, "stage started");
        let now = monotonic_ns();
        self.running.push(Running {
            spec,
            child: Some(child),
            started_ns: now,
            last_heartbeat_ns: now,
            restarts: 0,
            recent_restarts_ns: Default::default(),
            restart_at_ns: None,
            quick_deaths: 0,
            restart,
        });
        Ok(pid)
    }

    /// Starts a trial process (e.g. a planner in shadow): watched for exits and hangs like a
    /// stage, but not restarted; its death is reported as [`StageEvent::Exited`]. Returns its pid.
    pub fn start_trial(&mut self, spec: StageSpec) -> Result<u32, SupervisorRunError> {
        self.add(spec, false)
    }

    /// How stage `name` is started, if there is one.
    pub fn spec_of(&self, name: &str) -> Option<&StageSpec> {
        self.running
            .iter()
            .find(|r| r.spec.name == name)
            .map(|r| &r.spec)
    }

    /// The pid of stage `name`, if it runs now.
    pub fn pid_of(&self, name: &str) -> Option<u32> {
        self.running
            .iter()
            .find(|r| r.spec.name == name)
            .and_then(|r| r.child.as_ref().map(|c| c.id()))
    }

    /// Renames stage `name` and sets whether it is restarted when it dies (a trial becomes
    /// the stage; the stage it replaces becomes a process that only finishes its work).
    /// Returns false if there is no such stage.
    pub fn rename(&mut self, name: &str, new_name: &str, restart: bool) -> bool {
        match self.running.iter_mut().find(|r| r.spec.name == name) {
            Some(r) => {
                r.spec.name = new_name.to_string();
                r.restart = restart;
                true
            }
            None => false,
        }
    }

    /// Tells stage `name` to exit (SIGTERM) and stops watching it as a stage: it is SIGKILLed
    /// if still there after the shutdown grace, and reaped by [`Stages::poll`], which reports
    /// [`StageEvent::Retired`]. Returns false if there is no such stage.
    pub fn retire(&mut self, name: &str) -> bool {
        let Some(i) = self.running.iter().position(|r| r.spec.name == name) else {
            return false;
        };
        let r = self.running.remove(i);
        if let Some(child) = r.child {
            signal(&child, libc::SIGTERM);
            tracing::info!(stage = name, pid = child.id(), "stage told to exit");
            self.retiring.push(Retiring {
                name: r.spec.name,
                child,
                kill_at_ns: monotonic_ns() + self.liveness.shutdown_grace.as_nanos() as u64,
            });
        }
        true
    }

    fn reap_retiring(&mut self, events: &mut Vec<StageEvent>) {
        let now = monotonic_ns();
        let mut i = 0;
        while i < self.retiring.len() {
            let r = &mut self.retiring[i];
            let how = match r.child.try_wait() {
                Ok(Some(status)) => Some(describe(status)),
                Ok(None) if now >= r.kill_at_ns => {
                    tracing::warn!(stage = %r.name, pid = r.child.id(), "retired stage ignored SIGTERM; killing it");
                    let _ = r.child.kill();
                    let _ = r.child.wait();
                    Some("killed after the grace (it ignored SIGTERM)".to_string())
                }
                Ok(None) => None,
                Err(e) => Some(format!("wait failed: {e}")),
            };
            match how {
                Some(how) => {
                    let r = self.retiring.swap_remove(i);
                    tracing::info!(stage = %r.name, %how, "retired stage gone");
                    events.push(StageEvent::Retired { stage: r.name, how });
                }
                None => i += 1,
            }
        }
    }

    /// OS process ids of the running stages (trials and retiring processes included).
    pub fn pids(&self) -> Vec<u32> {
        self.running
            .iter()
            .filter_map(|r| r.child.as_ref().map(|c| c.id()))
            .chain(self.retiring.iter().map(|r| r.child.id()))
            .collect()
    }

    /// Records a heartbeat.
    pub fn heartbeat(&mut self, hb: &Heartbeat) {
        if let Some(r) = self
            .running
            .iter_mut()
            .find(|r| r.child.as_ref().is_some_and(|c| c.id() == hb.pid))
        {
            r.last_heartbeat_ns = r.last_heartbeat_ns.max(hb.t_ns);
        }
    }

    /// Why the cell holds (a stage over its restart budget), if it does.
    pub fn held(&self) -> Option<&str> {
        self.held.as_deref()
    }

    /// Reaps exited stages and kills hung ones, restarting both (at once, or after a backoff
    /// that doubles while a stage keeps dying soon after its start); a stage over its budget
    /// is left dead and the cell holds. `cell` cleans the dead nodes' shared memory before a
    /// restart.
    pub fn poll(&mut self, cell: &Cell) -> Result<Vec<StageEvent>, SupervisorRunError> {
        let mut events = Vec::new();
        self.reap_retiring(&mut events);
        let now = monotonic_ns();
        let timeout_ns = self.liveness.heartbeat_timeout.as_nanos() as u64;
        let window_ns = self.liveness.restart_window.as_nanos() as u64;
        for r in &mut self.running {
            if let Some(at) = r.restart_at_ns
                && now >= at
            {
                r.restart_at_ns = None;
                let child = spawn(&r.spec)?;
                tracing::info!(stage = %r.spec.name, pid = child.id(), restart = r.restarts, "stage restarted");
                r.started_ns = monotonic_ns();
                r.last_heartbeat_ns = r.started_ns;
                r.child = Some(child);
                continue;
            }
            let Some(child) = r.child.as_mut() else {
                continue;
            };
            let cause = match child.try_wait() {
                Ok(Some(status)) => Some(describe(status)),
                Ok(None)
                    if now.saturating_sub(r.last_heartbeat_ns.max(r.started_ns)) > timeout_ns =>
                {
                    tracing::warn!(stage = %r.spec.name, pid = child.id(), timeout_ms = timeout_ns / 1_000_000, "stage hung (no heartbeat); killing it");
                    let _ = child.kill();
                    let _ = child.wait();
                    Some(format!("no heartbeat for {} ms", timeout_ns / 1_000_000))
                }
                Ok(None) => None,
                Err(e) => Some(format!("wait failed: {e}")),
            };
            let Some(cause) = cause else { continue };
            r.child = None;
            let cleaned = cell.cleanup_dead_nodes();
            if !r.restart {
                tracing::warn!(stage = %r.spec.name, %cause, cleaned_nodes = cleaned, "process died (not restarted)");
                events.push(StageEvent::Exited {
                    stage: r.spec.name.clone(),
                    cause,
                });
                continue;
            }
            while r
                .recent_restarts_ns
                .front()
                .is_some_and(|t| now.saturating_sub(*t) > window_ns)
            {
                r.recent_restarts_ns.pop_front();
            }
            let recent = r.recent_restarts_ns.len() as u32;
            if recent >= self.liveness.max_restarts {
                let why = format!(
                    "stage '{}' failed {} times within {:.0} s (last: {cause}); it is not restarted and the cell holds. See the stage's log above, fix the cause and start the cell again; cell.max-restarts and cell.restart-window-s set the budget",
                    r.spec.name,
                    recent + 1,
                    self.liveness.restart_window.as_secs_f64(),
                );
                tracing::error!(stage = %r.spec.name, %cause, "{why}");
                if self.held.is_none() {
                    self.held = Some(why.clone());
                }
                events.push(StageEvent::Held {
                    stage: r.spec.name.clone(),
                    why,
                });
                continue;
            }
            r.recent_restarts_ns.push_back(now);
            r.restarts += 1;
            if now.saturating_sub(r.started_ns) >= STABLE_NS {
                r.quick_deaths = 0;
            }
            // A stage that had been running is restarted at once (its outage is the cell's
            // outage); only deaths in a row soon after a start wait, base × 2^(n-1).
            let backoff = match r.quick_deaths {
                0 => 0,
                n => self.liveness.restart_backoff.as_nanos() as u64 * (1u64 << (n - 1).min(5)),
            };
            r.quick_deaths += 1;
            r.restart_at_ns = Some(now + backoff);
            tracing::warn!(stage = %r.spec.name, %cause, restart = r.restarts, backoff_ms = backoff / 1_000_000, cleaned_nodes = cleaned, "stage died; restarting");
            events.push(StageEvent::Restarted {
                stage: r.spec.name.clone(),
                cause,
            });
        }
        self.running
            .retain(|r| r.restart || r.child.is_some() || r.restart_at_ns.is_some());
        Ok(events)
    }

    /// SIGTERM to every stage, wait up to the grace period, SIGKILL the rest, reap all.
    pub fn shutdown(&mut self) {
        for r in self.retiring.drain(..) {
            // Already told to exit: they count as stages for the grace below.
            self.running.push(Running {
                spec: StageSpec {
                    name: r.name,
                    kind: 0,
                    program: PathBuf::new(),
                    args: Vec::new(),
                },
                child: Some(r.child),
                started_ns: 0,
                last_heartbeat_ns: 0,
                restarts: 0,
                recent_restarts_ns: Default::default(),
                restart_at_ns: None,
                quick_deaths: 0,
                restart: false,
            });
        }
        for r in &self.running {
            if let Some(c) = &r.child {
                signal(c, libc::SIGTERM);
            }
        }
        let deadline = monotonic_ns() + self.liveness.shutdown_grace.as_nanos() as u64;
        loop {
            let mut alive = false;
            for r in &mut self.running {
                if let Some(c) = r.child.as_mut() {
                    match c.try_wait() {
                        Ok(Some(status)) => {
                            tracing::info!(stage = %r.spec.name, status = %describe(status), "stage stopped");
                            r.child = None;
                        }
                        _ => alive = true,
                    }
                }
            }
            if !alive {
                return;
            }
            if monotonic_ns() > deadline {
                break;
            }
            std::thread::sleep(Duration::from_millis(5));
        }
        for r in &mut self.running {
            if let Some(mut c) = r.child.take() {
                tracing::warn!(stage = %r.spec.name, pid = c.id(), "stage ignored SIGTERM; killing it");
                let _ = c.kill();
                let _ = c.wait();
            }
        }
    }

    /// Total restarts so far.
    pub fn restarts(&self) -> u32 {
        self.running.iter().map(|r| r.restarts).sum()
    }
}

impl Drop for Stages {
    fn drop(&mut self) {
        if self.running.iter().any(|r| r.child.is_some()) || !self.retiring.is_empty() {
            self.shutdown();
        }
    }
}

/// Options of [`run_cell`].
#[derive(Debug, Clone)]
pub struct RunOptions {
    /// Stream mode (ingest free-runs); otherwise order mode (supervisor triggers).
    pub stream: bool,
    /// Stop after this many frames (once the cycles they opened have ended).
    pub frames: Option<u64>,
    /// Capture → release deadline.
    pub cycle_deadline: Duration,
    /// First cycle id.
    pub first_cycle_id: u64,
    /// Part type the cycles look for.
    pub part: shared_types::Name32,
    /// A matcher stage runs: a cycle ends with its detections, not with its frame.
    pub await_detections: bool,
    /// A gate stage runs too: a cycle ends with its verdict.
    pub await_verdicts: bool,
    /// A planner stage runs too: a cycle with an accepted verdict ends with its plan.
    pub await_plans: bool,
    /// The planner generation whose plans may be released.
    pub active_generation: u64,
    /// "No plan" with position σ at or below this → randomize the bin, above → a person, m.
    pub low_sigma_m: f64,
    /// A verdict is accepted when the gate accepted it and its probability is at least this.
    pub accept_probability: f64,
    /// How planner swaps are carried out.
    pub swap: swap::SwapSetup,
    /// The journal that records swaps (opened at the first swap).
    pub journal_path: Option<PathBuf>,
}

/// What a run did.
#[derive(Debug, Clone, Default)]
pub struct RunSummary {
    /// Frames seen by the supervisor.
    pub frames: u64,
    /// Cycles that missed their deadline.
    pub deadline_misses: u64,
    /// Stage restarts.
    pub restarts: u32,
    /// Capture → supervisor-receipt latency of the frames, ns.
    pub capture_to_receipt_ns: Latencies,
    /// Cycles completed (frames, or detection sets when a matcher runs).
    pub cycles: u64,
    /// Cycles with at least one detection.
    pub detected: u64,
    /// Capture → detections-received latency of the cycles, ns.
    pub capture_to_detection_ns: Latencies,
    /// Cycles whose verdict accepted a detection.
    pub accepted: u64,
    /// Cycles whose verdict trusted no detection, by reason code.
    pub low_confidence: HashMap<u32, u64>,
    /// Capture → verdict-received latency of the cycles, ns.
    pub capture_to_verdict_ns: Latencies,
    /// Plans released to the arm.
    pub released: u64,
    /// Cycles ending in "no plan, low σ: randomize the bin".
    pub randomize: u64,
    /// Cycles ending in "ask a person" (no plan with high σ).
    pub no_plan_intervention: u64,
    /// Plans not released because they came from an inactive generation.
    pub stale_generation: u64,
    /// Capture → release latency of the released plans, ns.
    pub capture_to_release_ns: Latencies,
    /// Cycles a stage skipped for a newer one (stream mode sheds by design), by stage kind.
    pub shed: HashMap<u32, u64>,
    /// Cycles lost because a stage died with them in flight.
    pub lost: u64,
    /// Why the cell held (a stage over its restart budget), if it did.
    pub held: Option<String>,
    /// Ended by SIGTERM/SIGINT or a shutdown request (rather than by reaching `frames`).
    pub interrupted: bool,
    /// Planner swaps that ended (became active or aborted).
    pub swaps: Vec<swap::SwapRecord>,
}

fn port_err(e: impl core::fmt::Debug) -> SupervisorRunError {
    SupervisorRunError::Port(format!("{e:?}"))
}

/// The daemon loop. Stages must already be started; on return they are stopped and the cell's
/// shared memory is released.
pub fn run_cell(
    cell: &Cell,
    mut stages: Stages,
    opts: &RunOptions,
) -> Result<RunSummary, SupervisorRunError> {
    let result = drive(cell, &mut stages, opts);
    stages.shutdown();
    cell.cleanup_dead_nodes();
    result.map(|mut s| {
        s.restarts = stages.restarts();
        s
    })
}

fn drive(
    cell: &Cell,
    stages: &mut Stages,
    opts: &RunOptions,
) -> Result<RunSummary, SupervisorRunError> {
    let node = cell.node("supervisor")?;
    let mut mode = StreamMode {
        opts,
        cloud_sub: cell.cloud_subscriber(&node)?,
        trig_pub: cell.publisher::<CaptureTrigger>(&node, &catalogue::CAPTURE_TRIGGER)?,
        release_pub: cell.publisher::<Release>(&node, &catalogue::RELEASES)?,
        report_pub: cell.publisher::<CycleReport>(&node, &catalogue::CYCLE_REPORTS)?,
        journal: None,
        summary: RunSummary::default(),
        next_cycle: opts.first_cycle_id,
        pending: None,
    };
    let mut l = drive::Loop {
        cell,
        node: &node,
        bus: pump::Bus::open(cell, &node)?,
        swapper: swap::Swapper::new(&opts.swap, stages.spec_of("planner").cloned()),
        stages,
        cycles: cycle::Cycles::new(
            cycle::Rules {
                deadline_ns: opts.cycle_deadline.as_nanos() as u64,
                accept_probability: opts.accept_probability,
                active_generation: opts.active_generation,
                await_detections: opts.await_detections,
                await_verdict: opts.await_verdicts,
                await_plan: opts.await_plans,
                triggered: !opts.stream,
            },
            opts.first_cycle_id,
        ),
    };
    tracing::info!(
        cell = cell.name(),
        mode = drive::Mode::name(&mode),
        part = opts.part.as_str(),
        "cell running"
    );
    drive::run(&mut l, &mut mode)?;
    Ok(mode.summary)
}

type Pub<T> = iceoryx2::port::publisher::Publisher<runtime::Ipc, T, ()>;

/// The dry run (a capture at a time, `opts.part`) and stream mode (every frame the ingest
/// streams is a cycle): frames, detections, verdicts and plans counted, plans released, no arm.
struct StreamMode<'a> {
    opts: &'a RunOptions,
    cloud_sub: runtime::CloudSubscriber,
    trig_pub: Pub<CaptureTrigger>,
    release_pub: Pub<Release>,
    report_pub: Pub<CycleReport>,
    journal: Option<journal::Journal>,
    summary: RunSummary,
    next_cycle: u64,
    /// The dry run's cycle in flight.
    pending: Option<u64>,
}

impl StreamMode<'_> {
    /// `frames` frames taken.
    fn enough(&self) -> bool {
        self.opts.frames.is_some_and(|n| self.summary.frames >= n)
    }
}

impl drive::Mode for StreamMode<'_> {
    fn name(&self) -> &'static str {
        if self.opts.stream { "stream" } else { "order" }
    }

    fn finished(&self, cycles: &cycle::Cycles) -> bool {
        // Every cycle the frames opened ended too.
        self.enough() && cycles.open_count() == 0
    }

    fn stage_down(
        &mut self,
        stage: &str,
        cycles: &mut cycle::Cycles,
        ended: &mut Vec<cycle::Ended>,
    ) {
        ended.extend(cycles.on(
            cycle::Event::StageRestarted {
                stage: order::stage_kind(stage),
            },
            monotonic_ns(),
        ));
    }

    fn news(&mut self, news: pump::StageNews) -> Result<(), SupervisorRunError> {
        if let Some(why) = news.held {
            self.summary.held = Some(why);
        }
        Ok(())
    }

    fn response(&self, cycles: &cycle::Cycles) -> ControlResponse {
        ControlResponse {
            mode: if self.opts.stream { 2 } else { 1 },
            last_cycle_id: self
                .next_cycle
                .saturating_sub(1)
                .max(cycles.last_released()),
            ..Default::default()
        }
    }

    fn control(
        &mut self,
        r: &shared_types::ControlRequest,
        _resp: &mut ControlResponse,
        swapper: &swap::Swapper,
    ) -> Option<String> {
        let s = &self.summary;
        (r.kind == control::STATUS).then(|| {
            format!(
                "{}{} mode: {} frames, {} cycles, {} released, {} deadline misses; {}",
                s.held
                    .as_deref()
                    .map_or(String::new(), |h| format!("HOLD: {h}; ")),
                drive::Mode::name(self),
                s.frames,
                s.cycles,
                s.released,
                s.deadline_misses,
                swapper.status_line()
            )
        })
    }

    fn frames(&mut self, cycles: &mut cycle::Cycles, ended: &mut Vec<cycle::Ended>) {
        while let Ok(Some(s)) = self.cloud_sub.receive() {
            let h = *s.user_header();
            drop(s);
            let now = monotonic_ns();
            let span = tracing::info_span!("cycle", cycle_id = h.cycle_id);
            let _g = span.enter();
            if self.pending.is_some_and(|id| id != h.cycle_id) {
                tracing::debug!(got = h.cycle_id, "stale frame ignored");
                continue;
            }
            if self.enough() {
                continue;
            }
            self.summary.frames += 1;
            self.summary
                .capture_to_receipt_ns
                .record(now.saturating_sub(h.capture_ns));
            tracing::info!(
                valid_points = h.valid_points,
                width = h.width,
                height = h.height,
                capture_to_receipt_us = (now.saturating_sub(h.capture_ns)) / 1000,
                "frame"
            );
            ended.extend(cycles.on(
                cycle::Event::Frame {
                    cycle_id: h.cycle_id,
                    capture_ns: h.capture_ns,
                    publish_ns: h.publish_ns,
                },
                now,
            ));
        }
    }

    fn output(&mut self, o: pump::Output<'_>) -> bool {
        // Counted and logged here; those of an unknown or finished cycle are left out of the
        // state machine.
        observe(o, &mut self.summary)
    }

    fn swapped(&mut self, r: swap::SwapRecord) {
        if self.journal.is_none()
            && let Some(path) = &self.opts.journal_path
        {
            match journal::Journal::open(path) {
                Ok((j, _, _)) => self.journal = Some(j),
                Err(e) => {
                    tracing::warn!(error = %e, "journal unavailable; planner swap not recorded")
                }
            }
        }
        if let Some(j) = &self.journal {
            j.swap(&r);
        }
        self.summary.swaps.push(r);
    }

    fn ended(&mut self, e: cycle::Ended) -> Result<(), SupervisorRunError> {
        let (opts, summary) = (self.opts, &mut self.summary);
        let mut r = e.report;
        let span = tracing::info_span!("cycle", cycle_id = e.cycle_id);
        let _g = span.enter();
        match e.end {
            cycle::End::Released(p, _) => {
                let rel = Release {
                    cycle_id: e.cycle_id,
                    capture_ns: p.capture_ns,
                    release_ns: r.release_ns,
                    generation: p.generation,
                    planner_id: p.planner_id,
                    reserved: 0,
                };
                self.release_pub.send_copy(rel).map_err(port_err)?;
                summary.released += 1;
                summary
                    .capture_to_release_ns
                    .record(rel.release_ns.saturating_sub(p.capture_ns));
            }
            cycle::End::NoPlan(p, _) => {
                if p.sigma_position_m <= opts.low_sigma_m {
                    r.decision = decision::RANDOMIZE;
                    summary.randomize += 1;
                } else {
                    r.decision = decision::INTERVENTION;
                    summary.no_plan_intervention += 1;
                }
            }
            cycle::End::Missed {
                late_stage,
                over_ns,
            } => {
                summary.deadline_misses += 1;
                tracing::warn!(
                    late_stage,
                    late_by_ms = over_ns as f64 / 1e6,
                    "cycle missed its deadline"
                );
            }
            cycle::End::Shed { stage } => {
                *summary.shed.entry(stage).or_default() += 1;
                tracing::debug!(stage, "cycle shed by a stage that moved on");
            }
            cycle::End::Lost { stage } => {
                summary.lost += 1;
                tracing::warn!(stage, "cycle lost with a stage that died");
            }
            _ => {}
        }
        summary.cycles += 1;
        if self.pending == Some(e.cycle_id) {
            self.pending = None;
        }
        if let Err(err) = self.report_pub.send_copy(r) {
            tracing::warn!(error = ?err, "cycle report not sent");
        }
        Ok(())
    }

    fn turn(
        &mut self,
        bus: &pump::Bus,
        cycles: &mut cycle::Cycles,
        ended: &mut Vec<cycle::Ended>,
    ) -> Result<drive::Flow, SupervisorRunError> {
        let opts = self.opts;
        // Holding: nothing starts (the cycles that ended got their report); the daemon waits
        // to be stopped, a run with an end (`frames`) ends.
        let holding = self.summary.held.is_some();
        let ready = !holding
            && bus.beats(stage::INGEST)
            && (!opts.await_detections || bus.beats(stage::MATCHER))
            && (!opts.await_verdicts || bus.beats(stage::GATE))
            && (!opts.await_plans || bus.beats(stage::PLANNER));
        if !opts.stream && self.pending.is_none() && ready && !self.enough() {
            let t = CaptureTrigger {
                cycle_id: self.next_cycle,
                trigger_ns: monotonic_ns(),
                part: opts.part,
            };
            self.trig_pub.send_copy(t).map_err(port_err)?;
            ended.extend(cycles.on(
                cycle::Event::Triggered {
                    cycle_id: self.next_cycle,
                    hinted: false,
                },
                t.trigger_ns,
            ));
            self.pending = Some(self.next_cycle);
            self.next_cycle += 1;
        }
        if holding {
            if opts.frames.is_some() {
                return Ok(drive::Flow::Stop);
            }
            std::thread::sleep(Duration::from_millis(50));
        }
        Ok(drive::Flow::Go)
    }

    fn interrupted(&mut self) {
        self.summary.interrupted = true;
    }
}

/// The dry run's and stream mode's view of a stage output: counted and logged; true if the
/// state machine gets it (outputs of an unknown or finished cycle do not).
fn observe(o: pump::Output<'_>, summary: &mut RunSummary) -> bool {
    let now = monotonic_ns();
    match o {
        pump::Output::Detections(set, open) => {
            if !open {
                tracing::debug!("detections of an unknown or finished cycle ignored");
                return false;
            }
            let latency = now.saturating_sub(set.stamp.capture_ns);
            summary.capture_to_detection_ns.record(latency);
            if set.count > 0 {
                summary.detected += 1;
            }
            let best = set.detections[0];
            tracing::info!(
                part = set.part.as_str(),
                found = set.count,
                reason = set.reason,
                best_rho_mm = if set.count > 0 {
                    best.rho_m * 1e3
                } else {
                    f64::NAN
                },
                x_mm = best.base_from_part[3] * 1e3,
                y_mm = best.base_from_part[7] * 1e3,
                z_mm = best.base_from_part[11] * 1e3,
                match_ms = (set.stamp.end_ns.saturating_sub(set.stamp.start_ns)) as f64 / 1e6,
                capture_to_detection_ms = latency as f64 / 1e6,
                "detections"
            );
            true
        }
        pump::Output::Verdict(v, open, trusted) => {
            if !open {
                tracing::debug!("verdict of an unknown or finished cycle ignored");
                return false;
            }
            let latency = now.saturating_sub(v.stamp.capture_ns);
            summary.capture_to_verdict_ns.record(latency);
            if trusted {
                summary.accepted += 1;
            } else {
                *summary.low_confidence.entry(v.reason).or_default() += 1;
            }
            tracing::info!(
                verdict = if v.verdict == verdict::ACCEPT {
                    "accept"
                } else {
                    "low-confidence"
                },
                reason = v.reason,
                dissimilarity = v.dissimilarity,
                judged = v.judged,
                accepted = v.accepted,
                gate_ms = (v.stamp.end_ns.saturating_sub(v.stamp.start_ns)) as f64 / 1e6,
                capture_to_verdict_ms = latency as f64 / 1e6,
                "verdict"
            );
            true
        }
        pump::Output::Plan(plan, p) => {
            tracing::info!(
                reason = plan.reason,
                p_fail = p.p_fail,
                trials = p.trials,
                generation = plan.generation,
                sigma_mm = plan.sigma_position_m * 1e3,
                plan_ms = plan.end_ns.saturating_sub(p.stamp.start_ns) as f64 / 1e6,
                capture_to_plan_ms = now.saturating_sub(plan.capture_ns) as f64 / 1e6,
                "plan"
            );
            true
        }
        pump::Output::StalePlan(..) => {
            // Never released: a planner of another generation made it.
            summary.stale_generation += 1;
            true
        }
    }
}

/// Latencies of a run in fixed memory, ns: an HDR histogram (three significant digits, 1 µs to
/// one hour; longer ones count as an hour), so a cell that streams for months keeps its
/// percentiles without keeping every sample (a `Vec` per cycle grew the daemon by 8 bytes per
/// cycle and latency, ≈ 0.4 MB in a 30-minute soak at 10 Hz).
#[derive(Debug, Clone)]
pub struct Latencies {
    /// `None` only if the histogram could not be made (its bounds are constants that can).
    hist: Option<hdrhistogram::Histogram<u64>>,
}

impl Default for Latencies {
    fn default() -> Self {
        Self {
            hist: hdrhistogram::Histogram::new_with_bounds(1_000, 3_600_000_000_000, 3).ok(),
        }
    }
}

impl Latencies {
    /// Records one latency, ns.
    pub fn record(&mut self, ns: u64) {
        if let Some(h) = &mut self.hist {
            h.saturating_record(ns.max(1));
        }
    }

    /// Latencies recorded.
    pub fn len(&self) -> u64 {
        self.hist.as_ref().map_or(0, |h| h.len())
    }

    /// True when none was recorded.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// The p-quantile (0..1), ns (within the histogram's three digits), or 0 when empty.
    pub fn quantile(&self, p: f64) -> u64 {
        match &self.hist {
            Some(h) if !h.is_empty() => h.value_at_quantile(p.clamp(0.0, 1.0)),
            _ => 0,
        }
    }

    /// The largest latency recorded, ns, or 0.
    pub fn max(&self) -> u64 {
        self.hist.as_ref().map_or(0, |h| h.max())
    }
}

/// p-quantile (0..1) of `v` (sorted copy), or 0 for an empty slice.
pub fn quantile(v: &[u64], p: f64) -> u64 {
    if v.is_empty() {
        return 0;
    }
    let mut s = v.to_vec();
    s.sort_unstable();
    s[((s.len() - 1) as f64 * p).round() as usize]
}

#[cfg(test)]
mod tests {
    use super::*;

    /// The histogram's percentiles agree with the exact ones of the samples to its three digits,
    /// and an empty one reads 0.
    #[test]
    fn latencies_keep_percentiles_without_the_samples() {
        let mut l = Latencies::default();
        assert!(l.is_empty());
        assert_eq!((l.quantile(0.5), l.max()), (0, 0));
        // 1 ms … 1000 ms, shuffled by a stride coprime with the count.
        let samples: Vec<u64> = (0..1000u64)
            .map(|i| (i * 389 % 1000 + 1) * 1_000_000)
            .collect();
        for &s in &samples {
            l.record(s);
        }
        assert_eq!(l.len(), 1000);
        for p in [0.5, 0.99] {
            let exact = quantile(&samples, p) as f64;
            let got = l.quantile(p) as f64;
            assert!(
                (got - exact).abs() <= 0.002 * exact,
                "p{p}: {got} vs {exact}"
            );
        }
        assert!((l.max() as f64 - 1e9).abs() <= 1e6, "{}", l.max());
        // Longer than the histogram's hour: kept, as an hour.
        l.record(u64::MAX);
        assert_eq!(l.len(), 1001);
    }
}
