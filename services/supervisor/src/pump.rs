//! What every mode's loop does with the cell's services each turn, in one place: heartbeats,
//! stage deaths and restarts, the control server, the stage outputs (detections, verdicts,
//! plans) into the cycle state machine ([`crate::cycle`]), and planner swaps. The one loop
//! ([`crate::drive`]) turns it for every mode; a mode adds only what is its own — triggers and
//! frames, what a cycle's end leads to, its control requests.

use crate::cycle::{Cycles, Ended, Event, PlanIn};
use crate::swap::{SwapRecord, Swapper};
use crate::{StageEvent, Stages, SupervisorRunError};
use runtime::{Cell, ControlServer, monotonic_ns};
use shared_types::{
    ControlRequest, ControlResponse, DetectionSet, Heartbeat, Plan, Text256, Verdict, catalogue,
    control,
};
use std::collections::HashMap;

type Sub<T> = iceoryx2::port::subscriber::Subscriber<runtime::Ipc, T, ()>;

/// A stage output as the pump saw it, for the mode to log and count.
pub enum Output<'a> {
    /// A detection set; `open`: its cycle is open. The mode says whether the state machine
    /// gets it.
    Detections(&'a DetectionSet, bool),
    /// A verdict; `open` as above, `trusted`: accepted at the cell's accept level.
    Verdict(&'a Verdict, bool, bool),
    /// A plan of the active planner(s) (a shadow's plans go to the swap, not here).
    Plan(&'a PlanIn, &'a Plan),
    /// That plan came from an inactive generation and was not released; `known`: a
    /// generation this run started (retired or in shadow), not a stranger's.
    StalePlan(&'a PlanIn, bool),
}

/// What a turn of stage events left for the mode.
#[derive(Default)]
pub struct StageNews {
    /// Stages that died, were restarted or retired (their names), in order.
    pub down: Vec<String>,
    /// Why the cell holds, if a stage went over its restart budget in this turn.
    pub held: Option<String>,
}

/// The ports every mode reads, and which processes beat.
pub struct Bus {
    heartbeats: Sub<Heartbeat>,
    detections: Sub<DetectionSet>,
    verdicts: Sub<Verdict>,
    plans: Sub<Plan>,
    server: ControlServer,
    /// Stage kind by pid, of the heartbeats seen since the last stage event.
    pub alive: HashMap<u32, u32>,
}

impl Bus {
    /// The ports on the supervisor's `node`.
    pub fn open(cell: &Cell, node: &runtime::CellNode) -> Result<Bus, SupervisorRunError> {
        Ok(Bus {
            heartbeats: cell.subscriber::<Heartbeat>(node, &catalogue::HEARTBEAT)?,
            detections: cell.subscriber::<DetectionSet>(node, &catalogue::DETECTIONS)?,
            verdicts: cell.subscriber::<Verdict>(node, &catalogue::VERDICTS)?,
            plans: cell.subscriber::<Plan>(node, &catalogue::PLANS)?,
            server: cell
                .control(node)?
                .server_builder()
                .create()
                .map_err(|e| SupervisorRunError::Port(format!("control server: {e:?}")))?,
            alive: HashMap::new(),
        })
    }

    /// True if a process of stage kind `kind` has beaten since the last stage event.
    pub fn beats(&self, kind: u32) -> bool {
        self.alive.values().any(|k| *k == kind)
    }

    /// Heartbeats, then the stages' exits, hangs and restarts: a swap's own processes are the
    /// swap's; for any other, a cycle in flight that owed it an output ends as lost (through
    /// `down`, which the mode may extend), and who beats is forgotten.
    pub fn stage_events(
        &mut self,
        cell: &Cell,
        stages: &mut Stages,
        swapper: &mut Swapper,
        cycles: &mut Cycles,
        mut down: impl FnMut(&str, &mut Cycles),
    ) -> Result<StageNews, SupervisorRunError> {
        while let Ok(Some(h)) = self.heartbeats.receive() {
            self.alive.insert(h.pid, h.stage);
            stages.heartbeat(&h);
            swapper.on_heartbeat(h.pid, stages, monotonic_ns());
        }
        let mut news = StageNews::default();
        for ev in stages.poll(cell)? {
            if swapper.on_stage_event(&ev, stages, cycles, monotonic_ns()) {
                continue;
            }
            let stage = match ev {
                StageEvent::Restarted { stage, .. } => stage,
                StageEvent::Held { stage, why } => {
                    news.held = Some(why);
                    stage
                }
                StageEvent::Exited { stage, .. } | StageEvent::Retired { stage, .. } => stage,
            };
            self.alive.clear();
            down(&stage, cycles);
            news.down.push(stage);
        }
        Ok(news)
    }

    /// Answers every control request: the swap's own requests first, then `answer` (the mode's
    /// status and requests; `None`: not supported in `mode`), `SHUTDOWN` for every mode. The
    /// response starts from `base` with the swap's fields. Returns true if a shutdown was asked.
    pub fn serve(
        &self,
        swapper: &mut Swapper,
        stages: &mut Stages,
        mode: &str,
        base: impl Fn() -> ControlResponse,
        mut answer: impl FnMut(&ControlRequest, &mut ControlResponse, &Swapper) -> Option<String>,
    ) -> bool {
        let mut shutdown = false;
        while let Ok(Some(req)) = self.server.receive() {
            let r: ControlRequest = *req.payload();
            let mut resp = base();
            swapper.fill(&mut resp);
            let text = match swapper.control(&r, stages, &mut resp, monotonic_ns()) {
                Some(t) => t,
                None if r.kind == control::SHUTDOWN => {
                    shutdown = true;
                    "shutting down".into()
                }
                None => answer(&r, &mut resp, swapper).unwrap_or_else(|| {
                    resp.code = 2;
                    format!("request kind {} is not supported in {mode} mode", r.kind)
                }),
            };
            resp.message = Text256::new(&text);
            if let Err(e) = req.send_copy(resp) {
                tracing::warn!(error = ?e, "control response not sent");
            }
        }
        shutdown
    }

    /// The stage outputs into the cycle state machine (what the mode lets through `seen`), the
    /// swap's step, then the clock: every cycle that ended goes to `ended`. A verdict is
    /// trusted at the state machine's accept level.
    pub fn outputs(
        &self,
        cycles: &mut Cycles,
        swapper: &mut Swapper,
        stages: &mut Stages,
        mut seen: impl FnMut(Output<'_>) -> bool,
        ended: &mut Vec<Ended>,
    ) -> Vec<SwapRecord> {
        while let Ok(Some(d)) = self.detections.receive() {
            let set = *d;
            drop(d);
            let id = set.stamp.cycle_id;
            let span = tracing::info_span!("cycle", cycle_id = id);
            let _g = span.enter();
            if seen(Output::Detections(&set, cycles.is_open(id))) {
                ended.extend(cycles.on(
                    Event::Detections {
                        cycle_id: id,
                        start_ns: set.stamp.start_ns,
                        end_ns: set.stamp.end_ns,
                        found: set.count,
                        reason: set.reason,
                    },
                    monotonic_ns(),
                ));
            }
        }
        while let Ok(Some(v)) = self.verdicts.receive() {
            let v = *v;
            let id = v.stamp.cycle_id;
            let span = tracing::info_span!("cycle", cycle_id = id);
            let _g = span.enter();
            let trusted = crate::cycle::trusted(&v, cycles.rules().accept_probability);
            if seen(Output::Verdict(&v, cycles.is_open(id), trusted)) {
                swapper.on_verdict(&v, trusted);
                ended.extend(cycles.on(Event::Verdict(v), monotonic_ns()));
            }
        }
        while let Ok(Some(p)) = self.plans.receive() {
            let now = monotonic_ns();
            let plan = PlanIn::from(&*p);
            let msg = *p;
            let shadow = swapper.take_plan(&plan, &p, stages, cycles, now);
            drop(p);
            if shadow {
                tracing::debug!(
                    cycle_id = plan.cycle_id,
                    generation = plan.generation,
                    "plan of the planner in shadow checked"
                );
                continue;
            }
            let span = tracing::info_span!("cycle", cycle_id = plan.cycle_id);
            let _g = span.enter();
            seen(Output::Plan(&plan, &msg));
            let stale = cycles.stale_generation;
            ended.extend(cycles.on(Event::Plan(plan), now));
            if cycles.stale_generation > stale {
                let known = swapper.knows(plan.generation);
                if !known {
                    tracing::warn!(
                        generation = plan.generation,
                        active = swapper.active_generation(),
                        "plan of an inactive planner generation not released"
                    );
                }
                seen(Output::StalePlan(&plan, known));
            }
        }
        swapper.tick(stages, cycles, monotonic_ns());
        let records = swapper.take_records();
        ended.extend(cycles.on(Event::Tick, monotonic_ns()));
        records
    }
}
