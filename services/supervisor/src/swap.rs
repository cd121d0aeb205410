//! Planner hot-swap: a new planner process runs in **shadow** beside the active one (same
//! verdicts and frames; its plans are checked, never released), becomes active **at a cycle
//! boundary** after enough consecutive in-budget cycles, and the old one finishes the cycles
//! opened before the boundary and is told to exit. A shadow that dies, hangs, misses a plan or
//! its budget, or does not qualify in time is aborted and the active planner stays.
//!
//! [`Swap`] is the rule, pure (no I/O, times passed in) so every abort and the promotion are
//! unit-tested; [`Swapper`] carries it out with the [`Stages`] and the [`Cycles`] of a loop.
//!
//! Where the camera is simulated, every pick the shadow plans is also judged on the true scene
//! ([`crate::truth`]): a shadow whose picks would not have singulated often enough
//! (`planner.swap-truth-min`) is aborted at the point it would have become active.

use crate::cycle::{Cycles, PlanIn};
use crate::truth::{Judged, PlanTruth};
use crate::{StageEvent, StageSpec, Stages, SupervisorRunError};
use shared_types::{ControlRequest, ControlResponse, Plan, Verdict, control, reason, swap_state};
use std::collections::BTreeMap;
use std::path::PathBuf;

/// The limits a planner in shadow is held to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct SwapRules {
    /// Consecutive cycles it must plan within budget and deadline before it becomes active.
    pub shadow_cycles: u32,
    /// A shadow that has not qualified this long after the request is aborted, ns.
    pub timeout_ns: u64,
    /// Capture → plan, the cycle's deadline, ns.
    pub deadline_ns: u64,
    /// Verdict taken → plan published, the planner's budget, ns.
    pub budget_ns: u64,
    /// Of the shadow's picks judged on the true scene, the share that must singulate.
    pub truth_min: f64,
}

/// How the shadow's picks fared on the true scene.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct TruthTally {
    /// Picks judged.
    pub judged: u32,
    /// Of those, picks that singulate.
    pub singulate: u32,
    /// Why the last failing one failed.
    pub last_failure: Option<String>,
}

impl TruthTally {
    fn add(&mut self, j: Judged) {
        self.judged += 1;
        match j {
            Judged::Singulates => self.singulate += 1,
            Judged::Fails(why) => self.last_failure = Some(why),
        }
    }

    /// "4 of 5 of its picks singulate in the simulated world", or "" when none was judged.
    pub fn text(&self) -> String {
        if self.judged == 0 {
            return String::new();
        }
        format!(
            "{} of {} of its picks singulate in the simulated world",
            self.singulate, self.judged
        )
    }
}

/// Where a swap is.
#[derive(Debug, Clone, PartialEq)]
pub enum Phase {
    /// The new planner runs beside the active one; `passed` cycles in a row so far.
    Shadow {
        /// Consecutive in-budget cycles.
        passed: u32,
    },
    /// The new planner is active from cycle `boundary`; the old one finishes the cycles before.
    Draining {
        /// First cycle of the new generation.
        boundary: u64,
    },
    /// The new planner is active; the old one was told to exit.
    Done {
        /// First cycle of the new generation.
        boundary: u64,
    },
    /// Aborted (why); the old planner stays active.
    Aborted(String),
}

/// What the loop must do next.
#[derive(Debug, Clone, PartialEq)]
pub enum Step {
    /// Make the new generation active from the next cycle.
    Promote,
    /// The old generation's cycles are over: tell it to exit.
    Retire,
    /// Stop the shadow; the old planner stays (why).
    Abort(String),
}

/// One swap, from request to its end.
#[derive(Debug, Clone)]
pub struct Swap {
    rules: SwapRules,
    /// Generation it replaces.
    pub from: u64,
    /// Generation it starts.
    pub to: u64,
    requested_ns: u64,
    /// The shadow's first heartbeat: verdicts from frames before it are not its to answer.
    ready_ns: Option<u64>,
    phase: Phase,
    /// Cycles whose trusted verdict the shadow owes a plan for → when it is due (deadline).
    owed: BTreeMap<u64, u64>,
    /// When the new generation became active.
    pub promoted_ns: Option<u64>,
    /// The shadow's picks judged on the true scene.
    pub truth: TruthTally,
}

impl Swap {
    /// A swap from generation `from` to `to`, asked for at `now_ns`.
    pub fn new(rules: SwapRules, from: u64, to: u64, now_ns: u64) -> Swap {
        Swap {
            rules,
            from,
            to,
            requested_ns: now_ns,
            ready_ns: None,
            phase: Phase::Shadow { passed: 0 },
            owed: BTreeMap::new(),
            promoted_ns: None,
            truth: TruthTally::default(),
        }
    }

    /// Where it is.
    pub fn phase(&self) -> &Phase {
        &self.phase
    }

    /// Its state as the control service reports it.
    pub fn state(&self) -> u32 {
        match self.phase {
            Phase::Shadow { .. } => swap_state::SHADOW,
            Phase::Draining { .. } => swap_state::DRAINING,
            Phase::Done { .. } => swap_state::DONE,
            Phase::Aborted(_) => swap_state::ABORTED,
        }
    }

    /// Still under way (shadow or draining).
    pub fn in_progress(&self) -> bool {
        matches!(self.phase, Phase::Shadow { .. } | Phase::Draining { .. })
    }

    /// The shadow sent its first heartbeat.
    pub fn on_ready(&mut self, now_ns: u64) {
        self.ready_ns.get_or_insert(now_ns);
    }

    /// A verdict: if trusted and from a frame the shadow was up for, it owes a plan (true).
    pub fn on_verdict(&mut self, v: &Verdict, trusted: bool) -> bool {
        if !matches!(self.phase, Phase::Shadow { .. }) || !trusted {
            return false;
        }
        if self.ready_ns.is_some_and(|r| v.stamp.capture_ns >= r) {
            let due = v.stamp.capture_ns + self.rules.deadline_ns;
            self.owed.entry(v.stamp.cycle_id).or_insert(due);
            return true;
        }
        false
    }

    /// A plan of the shadow, seen at `now_ns`; `truth`: how its pick fared on the true scene,
    /// where there is one.
    pub fn on_plan(&mut self, p: &PlanIn, now_ns: u64, truth: Option<Judged>) -> Option<Step> {
        let Phase::Shadow { passed } = &mut self.phase else {
            return None;
        };
        // A plan for a verdict it was not owed (before it was up) says nothing.
        self.owed.remove(&p.cycle_id)?;
        if p.reason == reason::SHED_STALE {
            // It skipped the cycle for a newer one, as the active planner may: neither a pass
            // nor a failure, but the run of passes starts again.
            *passed = 0;
            return None;
        }
        let ms = |ns: u64| ns as f64 / 1e6;
        let took = p.end_ns.saturating_sub(p.start_ns);
        let age = now_ns.saturating_sub(p.capture_ns);
        // An anytime planner stops at its budget between trial batches, so it may overrun it
        // a little; a quarter over is a planner that does not keep to it.
        let why = if took > self.rules.budget_ns + self.rules.budget_ns / 4 {
            Some(format!(
                "its plan for cycle {} took {:.0} ms, more than a quarter over the planner budget of {:.0} ms",
                p.cycle_id,
                ms(took),
                ms(self.rules.budget_ns)
            ))
        } else if age > self.rules.deadline_ns {
            Some(format!(
                "its plan for cycle {} came {:.0} ms after capture, past the cycle deadline of {:.0} ms",
                p.cycle_id,
                ms(age),
                ms(self.rules.deadline_ns)
            ))
        } else {
            None
        };
        if let Some(why) = why {
            return Some(self.abort(why));
        }
        *passed += 1;
        let qualified = *passed >= self.rules.shadow_cycles;
        if let Some(j) = truth.filter(|_| p.reason == reason::NONE) {
            self.truth.add(j);
        }
        if !qualified {
            return None;
        }
        let t = &self.truth;
        if t.judged > 0 && (t.singulate as f64) < self.rules.truth_min * t.judged as f64 {
            let why = format!(
                "only {} (planner.swap-truth-min = {}); the last failure: {}",
                t.text(),
                self.rules.truth_min,
                t.last_failure.as_deref().unwrap_or("-")
            );
            return Some(self.abort(why));
        }
        Some(Step::Promote)
    }

    /// The shadow process died (or hung and was killed).
    pub fn on_shadow_died(&mut self, cause: &str) -> Option<Step> {
        matches!(self.phase, Phase::Shadow { .. })
            .then(|| self.abort(format!("the new planner died in shadow ({cause})")))
    }

    /// The loop made the new generation active from cycle `boundary`.
    pub fn promoted(&mut self, boundary: u64, now_ns: u64) {
        self.phase = Phase::Draining { boundary };
        self.promoted_ns = Some(now_ns);
        self.owed.clear();
    }

    /// Time passed; `open_before(b)`: a cycle before `b` is still open.
    pub fn tick(&mut self, now_ns: u64, open_before: impl Fn(u64) -> bool) -> Option<Step> {
        match self.phase {
            Phase::Shadow { passed } => {
                if let Some((id, _)) = self.owed.iter().find(|(_, due)| now_ns > **due) {
                    let why = format!(
                        "it sent no plan for cycle {id} within the cycle deadline of {:.0} ms",
                        self.rules.deadline_ns as f64 / 1e6
                    );
                    return Some(self.abort(why));
                }
                if now_ns.saturating_sub(self.requested_ns) > self.rules.timeout_ns {
                    let why = match self.ready_ns {
                        None => "it never sent a heartbeat".to_string(),
                        Some(_) => format!(
                            "it planned {passed} of the {} cycles in a row it must",
                            self.rules.shadow_cycles
                        ),
                    };
                    let why = format!(
                        "{why} within planner.swap-timeout-s ({:.0} s)",
                        self.rules.timeout_ns as f64 / 1e9
                    );
                    return Some(self.abort(why));
                }
                None
            }
            Phase::Draining { boundary } if !open_before(boundary) => {
                self.phase = Phase::Done { boundary };
                Some(Step::Retire)
            }
            _ => None,
        }
    }

    fn abort(&mut self, why: String) -> Step {
        self.phase = Phase::Aborted(why.clone());
        self.owed.clear();
        Step::Abort(why)
    }
}

/// A planner generation and how it was started.
#[derive(Debug, Clone)]
pub struct Generation {
    /// Its number.
    pub number: u64,
    /// How its process starts.
    pub spec: StageSpec,
    /// What was asked for, for status and journal ("pickcell's planner, planner.trials=50").
    pub what: String,
}

/// A finished swap, for the journal.
#[derive(Debug, Clone, PartialEq)]
pub struct SwapRecord {
    /// Generation it replaced.
    pub from: u64,
    /// Generation it started.
    pub to: u64,
    /// What was asked for.
    pub what: String,
    /// "active" or "aborted".
    pub outcome: &'static str,
    /// How its picks fared on the true scene in shadow ("" with no simulator, or none judged).
    pub truth: String,
    /// Why it was aborted (empty when it became active).
    pub why: String,
    /// Request → active (or aborted), ms.
    pub after_ms: f64,
}

/// The run summary's lines about swaps (empty if none ended).
pub fn report_lines(records: &[SwapRecord]) -> String {
    if records.is_empty() {
        return String::new();
    }
    let active: Vec<u64> = records
        .iter()
        .filter(|r| r.outcome == "active")
        .map(|r| (r.after_ms * 1e3) as u64)
        .collect();
    let mut s = format!(
        "  planner swaps          {} active (request → active p50 {:.0} ms, max {:.0} ms), {} aborted\n",
        active.len(),
        crate::quantile(&active, 0.5) as f64 / 1e3,
        crate::quantile(&active, 1.0) as f64 / 1e3,
        records.len() - active.len()
    );
    for r in records.iter().filter(|r| r.outcome != "active") {
        s += &format!(
            "  SWAP ABORTED           generation {} ({}): {}\n",
            r.to, r.what, r.why
        );
    }
    s
}

/// ", 4 of 5 of its picks singulate in the simulated world", or "" when none was judged.
fn with_truth(t: &TruthTally) -> String {
    match t.text() {
        x if x.is_empty() => x,
        x => format!(", {x}"),
    }
}

/// The name a planner in shadow runs under.
fn shadow_name(generation: u64) -> String {
    format!("planner-g{generation}")
}

/// The planner stage's name.
const PLANNER: &str = "planner";

/// Carries swaps out for one supervisor loop.
pub struct Swapper {
    rules: SwapRules,
    /// pickcell's own executable (the default planner is `pickcell stage planner`).
    pickcell: PathBuf,
    /// Arguments every stage gets (`--cell`, `--config`, `--set`, log format).
    cell_args: Vec<String>,
    /// Generations that were active, oldest first; the last is active.
    active: Vec<Generation>,
    /// The one in shadow, if any.
    trial: Option<Generation>,
    /// The newest swap (in progress or finished).
    swap: Option<Swap>,
    /// Finished swaps by generation: state and message, for `SWAP_STATUS`.
    outcomes: BTreeMap<u64, (u32, String)>,
    next_generation: u64,
    /// Finished swaps not yet journaled.
    records: Vec<SwapRecord>,
    /// The simulator's judge of the shadow's picks (none with a real camera).
    truth: Option<PlanTruth>,
}

/// What a supervisor loop needs to carry out swaps.
#[derive(Debug, Clone)]
pub struct SwapSetup {
    /// The shadow's limits.
    pub rules: SwapRules,
    /// pickcell's own executable.
    pub pickcell: PathBuf,
    /// Arguments every stage gets after its command.
    pub cell_args: Vec<String>,
    /// Where the camera is simulated: the true scene the shadow's picks are judged on.
    pub truth: Option<PlanTruth>,
}

impl Swapper {
    /// `first`: the active planner stage's spec, generation 1. `cell_args`: what every stage
    /// gets after its command (`--cell NAME --config FILE …`).
    pub fn new(setup: &SwapSetup, first: Option<StageSpec>) -> Swapper {
        let active = first
            .map(|spec| Generation {
                number: 1,
                what: describe_spec(&spec),
                spec,
            })
            .into_iter()
            .collect();
        Swapper {
            rules: setup.rules,
            pickcell: setup.pickcell.clone(),
            cell_args: setup.cell_args.clone(),
            active,
            trial: None,
            swap: None,
            outcomes: BTreeMap::new(),
            next_generation: 2,
            records: Vec::new(),
            truth: setup.truth.clone(),
        }
    }

    /// Finished swaps since the last call (for the journal).
    pub fn take_records(&mut self) -> Vec<SwapRecord> {
        std::mem::take(&mut self.records)
    }

    /// Fills the planner and swap fields of a control response.
    pub fn fill(&self, resp: &mut ControlResponse) {
        resp.planner_generation = self.active_generation();
        (resp.swap_generation, resp.swap_state) = self.latest();
    }

    /// Answers the swap requests of the control service (`SWAP_PLANNER`, `SWAP_STATUS`);
    /// `None` for other kinds.
    pub fn control(
        &mut self,
        req: &ControlRequest,
        stages: &mut Stages,
        resp: &mut ControlResponse,
        now_ns: u64,
    ) -> Option<String> {
        let text = match req.kind {
            control::SWAP_PLANNER => match self.request(req.argument.as_str(), stages, now_ns) {
                Ok(g) => format!(
                    "swap to planner generation {g} started: in shadow until it plans {} cycles in a row within budget",
                    self.rules.shadow_cycles
                ),
                Err(e) => {
                    resp.code = 1;
                    e
                }
            },
            control::SWAP_STATUS => match req.argument.as_str().trim().parse::<u64>() {
                Ok(g) => {
                    let (state, text) = self.status_of(g);
                    self.fill(resp);
                    (resp.swap_generation, resp.swap_state) = (g, state);
                    return Some(text);
                }
                Err(_) => {
                    resp.code = 1;
                    format!(
                        "swap status needs a generation number, got '{}'",
                        req.argument.as_str()
                    )
                }
            },
            _ => return None,
        };
        self.fill(resp);
        Some(text)
    }

    /// A stage event that concerns swaps only (a trial died, a retired process is gone):
    /// handled here, and true; false for the events the loop handles (restarts, hold).
    pub fn on_stage_event(
        &mut self,
        ev: &StageEvent,
        stages: &mut Stages,
        cycles: &mut Cycles,
        now_ns: u64,
    ) -> bool {
        match ev {
            StageEvent::Exited { stage, cause } => {
                if let Some(step) = self.on_exited(stage, cause) {
                    self.apply(step, stages, cycles, now_ns);
                }
                true
            }
            StageEvent::Retired { .. } => true,
            _ => false,
        }
    }

    /// A plan (`p` read from `plan`): the shadow's is checked here (and true: never to the
    /// cycles); others false.
    pub fn take_plan(
        &mut self,
        p: &PlanIn,
        plan: &Plan,
        stages: &mut Stages,
        cycles: &mut Cycles,
        now_ns: u64,
    ) -> bool {
        if !self.is_shadow_plan(p) {
            return false;
        }
        let judged = self.truth.as_mut().and_then(|t| t.judge(plan));
        if let Some(Judged::Fails(why)) = &judged {
            tracing::info!(cycle_id = p.cycle_id, generation = p.generation, why = %why, "a pick of the planner in shadow would not singulate");
        }
        if let Some(step) = self.on_plan(p, now_ns, judged) {
            self.apply(step, stages, cycles, now_ns);
        }
        true
    }

    /// The active generation's number (1 before any swap).
    pub fn active_generation(&self) -> u64 {
        self.active.last().map_or(1, |g| g.number)
    }

    /// One line for `pickcell status`: the active planner and any swap under way.
    pub fn status_line(&self) -> String {
        let mut s = match self.active.last() {
            Some(g) => format!("planner generation {} ({})", g.number, g.what),
            None => "no planner".into(),
        };
        if let (Some(sw), Some(t)) = (&self.swap, &self.trial) {
            if let Phase::Shadow { passed } = sw.phase() {
                s += &format!(
                    "; swap to generation {} ({}) in shadow, {passed}/{} cycles",
                    sw.to, t.what, self.rules.shadow_cycles
                );
                s += &with_truth(&sw.truth);
            }
        } else if let Some(Swap {
            phase: Phase::Draining { boundary },
            from,
            ..
        }) = &self.swap
        {
            s += &format!("; generation {from} finishing the cycles before {boundary}");
        }
        s
    }

    /// Whether plans of `generation` are expected (the active, the one draining or in shadow):
    /// the others deserve a warning.
    pub fn knows(&self, generation: u64) -> bool {
        generation == self.active_generation()
            || self
                .swap
                .as_ref()
                .is_some_and(|s| s.in_progress() && (s.from == generation || s.to == generation))
    }

    /// A swap request (the control message's text): starts the new planner in shadow and
    /// returns its generation, or says why not.
    pub fn request(&mut self, text: &str, stages: &mut Stages, now_ns: u64) -> Result<u64, String> {
        if let Some(s) = self.swap.as_ref().filter(|s| s.in_progress()) {
            return Err(format!(
                "a swap to generation {} is under way ({}); wait for it to finish",
                s.to,
                self.status_line()
            ));
        }
        let Some(active) = self.active.last().cloned() else {
            return Err("this cell runs no planner stage".into());
        };
        if stages.pid_of(PLANNER).is_none() {
            return Err(
                "the active planner is not running (restarting or held); swap once it runs".into(),
            );
        }
        let number = self.next_generation;
        let (spec, what) = match parse_request(text)? {
            Request::Rollback => {
                let Some(prev) = self.active.iter().rev().nth(1) else {
                    return Err("there is no earlier planner generation to roll back to".into());
                };
                (
                    with_generation(&prev.spec, number),
                    format!("rollback to generation {}: {}", prev.number, prev.what),
                )
            }
            Request::Launch {
                exe,
                config,
                settings,
            } => self.launch(exe, config, &settings, number),
        };
        let mut spec = spec;
        spec.name = shadow_name(number);
        stages
            .start_trial(spec.clone())
            .map_err(|e: SupervisorRunError| e.to_string())?;
        self.next_generation += 1;
        tracing::info!(from = active.number, to = number, what = %what, "planner swap started: new planner in shadow");
        self.trial = Some(Generation { number, spec, what });
        self.swap = Some(Swap::new(self.rules, active.number, number, now_ns));
        Ok(number)
    }

    fn launch(
        &self,
        exe: Option<PathBuf>,
        config: Option<PathBuf>,
        settings: &[String],
        number: u64,
    ) -> (StageSpec, String) {
        let mut what = match &exe {
            Some(e) => e.display().to_string(),
            None => "pickcell's planner".into(),
        };
        let mut args = match exe {
            Some(_) => Vec::new(),
            None => vec!["stage".to_string(), PLANNER.to_string()],
        };
        let mut cell_args = self.cell_args.clone();
        if let Some(c) = &config {
            what += &format!(", config {}", c.display());
            match cell_args.iter().position(|a| a == "--config") {
                Some(i) if i + 1 < cell_args.len() => cell_args[i + 1] = c.display().to_string(),
                _ => cell_args.extend(["--config".into(), c.display().to_string()]),
            }
        }
        args.extend(cell_args);
        for s in settings {
            args.extend(["--set".to_string(), s.clone()]);
        }
        if !settings.is_empty() {
            what += &format!(", {}", settings.join(" "));
        }
        let spec = StageSpec {
            name: shadow_name(number),
            kind: shared_types::stage::PLANNER,
            program: exe.unwrap_or_else(|| self.pickcell.clone()),
            args,
        };
        (with_generation(&spec, number), what)
    }

    /// The state of the swap to `generation` and what to say about it.
    pub fn status_of(&self, generation: u64) -> (u32, String) {
        if let Some(s) = self.swap.as_ref().filter(|s| s.to == generation) {
            let text = match s.phase() {
                Phase::Shadow { passed } => format!(
                    "generation {generation} in shadow: {passed}/{} cycles planned in budget{}",
                    self.rules.shadow_cycles,
                    with_truth(&s.truth)
                ),
                Phase::Draining { boundary } => format!(
                    "generation {generation} active from cycle {boundary}; generation {} finishing its cycles",
                    s.from
                ),
                Phase::Done { boundary } => format!(
                    "generation {generation} active from cycle {boundary} ({:.0} ms after the request{}); generation {} told to exit",
                    s.promoted_ns
                        .map_or(0.0, |p| p.saturating_sub(s.requested_ns) as f64 / 1e6),
                    with_truth(&s.truth),
                    s.from
                ),
                Phase::Aborted(why) => format!(
                    "swap to generation {generation} aborted: {why}; generation {} stays active",
                    s.from
                ),
            };
            return (s.state(), text);
        }
        self.outcomes.get(&generation).cloned().unwrap_or((
            swap_state::NONE,
            format!("no swap to generation {generation}"),
        ))
    }

    /// The newest swap's generation and state (for status replies).
    pub fn latest(&self) -> (u64, u32) {
        self.swap
            .as_ref()
            .map_or((0, swap_state::NONE), |s| (s.to, s.state()))
    }

    /// A heartbeat from process `pid`.
    pub fn on_heartbeat(&mut self, pid: u32, stages: &Stages, now_ns: u64) {
        if let (Some(s), Some(t)) = (self.swap.as_mut(), &self.trial)
            && stages.pid_of(&t.spec.name) == Some(pid)
        {
            s.on_ready(now_ns);
        }
    }

    /// A verdict. A trusted one the shadow owes a plan for has its true scene kept, to judge
    /// that plan on.
    pub fn on_verdict(&mut self, v: &Verdict, trusted: bool) {
        let Some(s) = self.swap.as_mut() else {
            return;
        };
        if s.on_verdict(v, trusted)
            && let Some(t) = self.truth.as_mut()
            && let Err(e) = t.keep(v.stamp.cycle_id)
        {
            tracing::warn!(cycle_id = v.stamp.cycle_id, error = %e, "no true scene: the shadow's plan for this cycle is not judged");
        }
    }

    /// A plan of the shadow.
    fn on_plan(&mut self, p: &PlanIn, now_ns: u64, truth: Option<Judged>) -> Option<Step> {
        let s = self.swap.as_mut()?;
        if p.generation != s.to || !matches!(s.phase(), Phase::Shadow { .. }) {
            return None;
        }
        s.on_plan(p, now_ns, truth)
    }

    /// Whether `p` is a plan of the planner in shadow (the loop passes it here, not to the cycles).
    pub fn is_shadow_plan(&self, p: &PlanIn) -> bool {
        self.swap
            .as_ref()
            .is_some_and(|s| p.generation == s.to && matches!(s.phase(), Phase::Shadow { .. }))
    }

    /// A process that is not restarted died: the shadow's death aborts the swap.
    fn on_exited(&mut self, stage: &str, cause: &str) -> Option<Step> {
        let t = self.trial.as_ref()?;
        if t.spec.name != stage {
            return None;
        }
        self.swap.as_mut()?.on_shadow_died(cause)
    }

    /// Carries out `step` (from [`Swapper::on_plan`], [`Swapper::on_exited`] or the tick);
    /// a swap it ends goes to [`Swapper::take_records`].
    pub fn apply(&mut self, step: Step, stages: &mut Stages, cycles: &mut Cycles, now_ns: u64) {
        if let Some(r) = self.carry_out(step, stages, cycles, now_ns) {
            self.records.push(r);
        }
    }

    fn carry_out(
        &mut self,
        step: Step,
        stages: &mut Stages,
        cycles: &mut Cycles,
        now_ns: u64,
    ) -> Option<SwapRecord> {
        let s = self.swap.as_mut()?;
        match step {
            Step::Promote => {
                let t = self.trial.take()?;
                let old = shadow_name(s.from);
                stages.rename(PLANNER, &old, false);
                stages.rename(&t.spec.name, PLANNER, true);
                let boundary = cycles.promote(t.number);
                s.promoted(boundary, now_ns);
                let after_ms = now_ns.saturating_sub(s.requested_ns) as f64 / 1e6;
                tracing::info!(
                    generation = t.number,
                    boundary,
                    after_ms,
                    "planner swap: new generation active"
                );
                let mut active = t.clone();
                active.spec.name = PLANNER.into();
                self.active.push(active);
                Some(SwapRecord {
                    from: s.from,
                    to: t.number,
                    what: t.what,
                    outcome: "active",
                    truth: s.truth.text(),
                    why: String::new(),
                    after_ms,
                })
            }
            Step::Retire => {
                let (from, to) = (s.from, s.to);
                stages.retire(&shadow_name(from));
                let st = self.status_of(to);
                self.outcomes.insert(to, st);
                None
            }
            Step::Abort(why) => {
                let t = self.trial.take()?;
                // A shadow that still runs is told to exit; one that died is gone already.
                stages.retire(&t.spec.name);
                tracing::warn!(generation = t.number, why = %why, "planner swap aborted; the active planner stays");
                let rec = SwapRecord {
                    from: s.from,
                    to: t.number,
                    what: t.what,
                    outcome: "aborted",
                    truth: s.truth.text(),
                    why,
                    after_ms: now_ns.saturating_sub(s.requested_ns) as f64 / 1e6,
                };
                let st = self.status_of(rec.to);
                self.outcomes.insert(rec.to, st);
                Some(rec)
            }
        }
    }

    /// Time passed: aborts on a missed plan or the timeout, retires a drained planner.
    pub fn tick(&mut self, stages: &mut Stages, cycles: &mut Cycles, now_ns: u64) {
        let Some(step) = self
            .swap
            .as_mut()
            .and_then(|s| s.tick(now_ns, |b| cycles.open_before(b)))
        else {
            return;
        };
        self.apply(step, stages, cycles, now_ns);
    }
}

fn with_generation(spec: &StageSpec, number: u64) -> StageSpec {
    let mut spec = spec.clone();
    match spec.args.iter().position(|a| a == "--generation") {
        Some(i) if i + 1 < spec.args.len() => spec.args[i + 1] = number.to_string(),
        _ => spec
            .args
            .extend(["--generation".to_string(), number.to_string()]),
    }
    spec
}

fn describe_spec(spec: &StageSpec) -> String {
    let sets: Vec<&str> = spec
        .args
        .windows(2)
        .filter(|w| w[0] == "--set")
        .map(|w| w[1].as_str())
        .collect();
    let exe = if spec.args.first().is_some_and(|a| a == "stage") {
        "pickcell's planner".to_string()
    } else {
        spec.program.display().to_string()
    };
    if sets.is_empty() {
        exe
    } else {
        format!("{exe}, {}", sets.join(" "))
    }
}

/// A parsed swap request.
#[derive(Debug, Clone, PartialEq)]
pub enum Request {
    /// Back to the generation active before the current one.
    Rollback,
    /// A new planner process.
    Launch {
        /// Another executable (default: pickcell's planner).
        exe: Option<PathBuf>,
        /// Another config file (default: the cell's).
        config: Option<PathBuf>,
        /// `--set` settings over it.
        settings: Vec<String>,
    },
}

/// Parses the control message's text (see `shared_types::control::SWAP_PLANNER`).
pub fn parse_request(text: &str) -> Result<Request, String> {
    let lines: Vec<&str> = text
        .lines()
        .map(str::trim)
        .filter(|l| !l.is_empty())
        .collect();
    if lines == ["rollback"] {
        return Ok(Request::Rollback);
    }
    let (mut exe, mut config, mut settings) = (None, None, Vec::new());
    for l in lines {
        match l.split_once('=') {
            Some(("exe", v)) if !v.is_empty() => exe = Some(PathBuf::from(v)),
            Some(("config", v)) if !v.is_empty() => config = Some(PathBuf::from(v)),
            Some(("set", v)) if v.contains('=') => settings.push(v.to_string()),
            _ => {
                return Err(format!(
                    "swap request line '{l}' is not exe=PATH, config=FILE, set=KEY=VALUE or rollback"
                ));
            }
        }
    }
    Ok(Request::Launch {
        exe,
        config,
        settings,
    })
}

/// The request text for [`parse_request`].
pub fn request_text(
    exe: Option<&std::path::Path>,
    config: Option<&std::path::Path>,
    settings: &[String],
) -> String {
    let mut t = String::new();
    if let Some(e) = exe {
        t += &format!("exe={}\n", e.display());
    }
    if let Some(c) = config {
        t += &format!("config={}\n", c.display());
    }
    for s in settings {
        t += &format!("set={s}\n");
    }
    t
}

#[cfg(test)]
mod tests {
    use super::*;

    const MS: u64 = 1_000_000;

    fn rules() -> SwapRules {
        SwapRules {
            shadow_cycles: 3,
            timeout_ns: 10_000 * MS,
            deadline_ns: 1000 * MS,
            budget_ns: 300 * MS,
            truth_min: 0.6,
        }
    }

    fn verdict(id: u64, capture_ns: u64) -> Verdict {
        let mut v = Verdict::default();
        v.stamp.cycle_id = id;
        v.stamp.capture_ns = capture_ns;
        v
    }

    fn plan(id: u64, capture_ns: u64, took_ms: u64) -> PlanIn {
        PlanIn {
            cycle_id: id,
            generation: 2,
            planner_id: 7,
            reason: reason::NONE,
            capture_ns,
            start_ns: capture_ns + 50 * MS,
            end_ns: capture_ns + (50 + took_ms) * MS,
            sigma_position_m: 0.001,
            sigma_rotation_rad: 0.01,
            base_from_part: [0.0; 16],
        }
    }

    /// Cycle `id` captured at `id` s, its plan `took_ms` after the verdict.
    fn cycle(s: &mut Swap, id: u64, took_ms: u64) -> Option<Step> {
        let cap = id * 1000 * MS;
        s.on_verdict(&verdict(id, cap), true);
        s.on_plan(&plan(id, cap, took_ms), cap + (60 + took_ms) * MS, None)
    }

    /// Cycle `id` in budget, its pick judged `truth` on the true scene.
    fn judged(s: &mut Swap, id: u64, found: bool, truth: Judged) -> Option<Step> {
        let cap = id * 1000 * MS;
        assert!(s.on_verdict(&verdict(id, cap), true));
        let mut p = plan(id, cap, 10);
        if !found {
            p.reason = reason::NO_PLAN;
        }
        s.on_plan(&p, cap + 100 * MS, Some(truth))
    }

    #[test]
    fn a_shadow_whose_picks_would_not_singulate_is_not_made_active() {
        let fails = || Judged::Fails("the fingers closed on nothing".into());
        // 2 of 3 singulate (≥ 0.6): promoted, and the tally says so.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        assert_eq!(judged(&mut s, 1, true, Judged::Singulates), None);
        assert_eq!(judged(&mut s, 2, true, fails()), None);
        assert_eq!(
            judged(&mut s, 3, true, Judged::Singulates),
            Some(Step::Promote)
        );
        assert_eq!(
            s.truth.text(),
            "2 of 3 of its picks singulate in the simulated world"
        );
        // 1 of 3: in budget every time, but aborted where it would have been promoted, with
        // the last failure named.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        assert_eq!(judged(&mut s, 1, true, fails()), None);
        assert_eq!(judged(&mut s, 2, true, Judged::Singulates), None);
        let step = judged(&mut s, 3, true, fails());
        assert!(
            matches!(&step, Some(Step::Abort(w)) if w.contains("only 1 of 3") && w.contains("closed on nothing")),
            "{step:?}"
        );
        // "No plan" claims no pick: its judgement is not counted.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        assert_eq!(judged(&mut s, 1, false, fails()), None);
        assert_eq!(judged(&mut s, 2, false, fails()), None);
        assert_eq!(
            judged(&mut s, 3, true, Judged::Singulates),
            Some(Step::Promote)
        );
        assert_eq!(s.truth.judged, 1);
        // Without a simulator nothing is judged and nothing is said about it.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        for id in 1..3 {
            assert_eq!(cycle(&mut s, id, 10), None);
        }
        assert_eq!(cycle(&mut s, 3, 10), Some(Step::Promote));
        assert_eq!(s.truth.text(), "");
    }

    #[test]
    fn a_shadow_becomes_active_after_enough_cycles_in_budget_then_the_old_one_drains() {
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(500 * MS);
        // Not owed before it was up: a plan for cycle 0 counts for nothing.
        assert_eq!(s.on_plan(&plan(0, 0, 10), 100 * MS, None), None);
        assert_eq!(cycle(&mut s, 1, 100), None);
        // A refused verdict is owed nothing.
        s.on_verdict(&verdict(2, 2000 * MS), false);
        assert_eq!(s.on_plan(&plan(2, 2000 * MS, 10), 2100 * MS, None), None);
        assert_eq!(s.phase(), &Phase::Shadow { passed: 1 });
        // A little over the budget (an anytime planner stopping between batches) passes.
        assert_eq!(cycle(&mut s, 3, 350), None);
        assert_eq!(cycle(&mut s, 4, 100), Some(Step::Promote));
        s.promoted(5, 4200 * MS);
        assert_eq!(s.state(), swap_state::DRAINING);
        // The old generation still has cycle 4 open: it keeps it.
        assert_eq!(s.tick(4300 * MS, |b| b > 4), None);
        assert_eq!(s.tick(4400 * MS, |_| false), Some(Step::Retire));
        assert_eq!(s.state(), swap_state::DONE);
        assert!(!s.in_progress());
    }

    #[test]
    fn a_shadow_over_budget_late_silent_dead_or_slow_to_qualify_is_aborted() {
        let aborted = |s: &Swap| matches!(s.phase(), Phase::Aborted(_));
        // Over the planner budget.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        assert!(matches!(cycle(&mut s, 1, 400), Some(Step::Abort(w)) if w.contains("budget")));
        assert!(aborted(&s));
        // Past the deadline (in budget, but the frame was old).
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        s.on_verdict(&verdict(1, 1000 * MS), true);
        let step = s.on_plan(&plan(1, 1000 * MS, 100), 2500 * MS, None);
        assert!(matches!(step, Some(Step::Abort(w)) if w.contains("deadline")));
        // No plan at all by the deadline.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        s.on_verdict(&verdict(1, 1000 * MS), true);
        assert_eq!(s.tick(1900 * MS, |_| false), None);
        assert!(
            matches!(s.tick(2001 * MS, |_| false), Some(Step::Abort(w)) if w.contains("no plan for cycle 1"))
        );
        // Died in shadow.
        let mut s = Swap::new(rules(), 1, 2, 0);
        assert!(
            matches!(s.on_shadow_died("exit code 3"), Some(Step::Abort(w)) if w.contains("exit code 3"))
        );
        // Never up.
        let mut s = Swap::new(rules(), 1, 2, 0);
        assert!(
            matches!(s.tick(10_001 * MS, |_| false), Some(Step::Abort(w)) if w.contains("never sent a heartbeat"))
        );
        // Up, but too few cycles came to qualify.
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        cycle(&mut s, 1, 10);
        assert!(
            matches!(s.tick(10_001 * MS, |_| false), Some(Step::Abort(w)) if w.contains("1 of the 3"))
        );
        // Once aborted, nothing more happens.
        assert_eq!(s.on_shadow_died("late"), None);
        assert_eq!(s.tick(20_000 * MS, |_| false), None);
    }

    #[test]
    fn a_shed_cycle_restarts_the_run_of_passes() {
        let mut s = Swap::new(rules(), 1, 2, 0);
        s.on_ready(0);
        cycle(&mut s, 1, 10);
        cycle(&mut s, 2, 10);
        s.on_verdict(&verdict(3, 3000 * MS), true);
        let mut p = plan(3, 3000 * MS, 10);
        p.reason = reason::SHED_STALE;
        assert_eq!(s.on_plan(&p, 3100 * MS, None), None);
        assert_eq!(s.phase(), &Phase::Shadow { passed: 0 });
    }

    #[test]
    fn requests_parse_and_malformed_lines_say_what_is_allowed() {
        let t = request_text(
            Some(std::path::Path::new("/bin/p")),
            None,
            &["planner.trials=50".into()],
        );
        assert_eq!(
            parse_request(&t).unwrap(),
            Request::Launch {
                exe: Some("/bin/p".into()),
                config: None,
                settings: vec!["planner.trials=50".into()]
            }
        );
        assert_eq!(parse_request("rollback\n").unwrap(), Request::Rollback);
        let e = parse_request("set=trials").unwrap_err();
        assert!(e.contains("set=KEY=VALUE"), "{e}");
    }

    #[test]
    fn a_spec_gets_its_generation() {
        let spec = StageSpec {
            name: "planner".into(),
            kind: shared_types::stage::PLANNER,
            program: "/x/pickcell".into(),
            args: vec![
                "stage".into(),
                "planner".into(),
                "--generation".into(),
                "1".into(),
            ],
        };
        let g = with_generation(&spec, 4);
        assert_eq!(g.args[3], "4");
        assert_eq!(describe_spec(&g), "pickcell's planner");
    }
}
