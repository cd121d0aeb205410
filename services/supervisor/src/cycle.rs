//! The cycle as a pure state machine: stage outputs in, exactly one end per cycle out, and the
//! decision of Fig. 7 as one table ([`decide`]). No I/O and no clock of its own: every event
//! carries the time it is handled at, so every rule is testable without processes or shared
//! memory.
//!
//! A cycle opens when the supervisor triggers it (order mode) or when its frame arrives (stream
//! mode); it waits for the outputs the cell runs (detections, verdict, plan) and ends once:
//! released, refused, no plan, missed (the stage that owed its output and by how much), shed (a
//! stage moved on to a newer cycle without answering this one) or lost (a stage died with it in
//! flight). The invariants, property-tested below: nothing is released after its deadline, for a
//! closed cycle, from an inactive planner generation, or for a frame older than the last released.

use shared_types::{CycleReport, Plan, Verdict, decision, reason, stage, verdict};
use std::collections::BTreeMap;

/// What a cycle waits for, and the limits it is held to.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Rules {
    /// Capture (trigger, before the frame comes) → release, ns.
    pub deadline_ns: u64,
    /// A verdict is trusted when the gate accepted and its probability is at least this.
    pub accept_probability: f64,
    /// Planner generation whose plans may be released.
    pub active_generation: u64,
    /// Cycles wait for the matcher's detections.
    pub await_detections: bool,
    /// … the gate's verdict.
    pub await_verdict: bool,
    /// … a plan for a trusted verdict.
    pub await_plan: bool,
    /// Cycles open on the supervisor's trigger (order mode); else on their frame (stream).
    pub triggered: bool,
}

/// The part of a plan the cycle needs.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct PlanIn {
    /// Cycle it is for.
    pub cycle_id: u64,
    /// Planner generation that made it.
    pub generation: u64,
    /// The planner's id.
    pub planner_id: u32,
    /// `reason::NONE` if a plan was found.
    pub reason: u32,
    /// Capture time of the frame it was made from, ns.
    pub capture_ns: u64,
    /// When the planner took the verdict, ns.
    pub start_ns: u64,
    /// When the planner finished, ns.
    pub end_ns: u64,
    /// Position σ of the estimate it was made for, m.
    pub sigma_position_m: f64,
    /// Orientation σ, rad.
    pub sigma_rotation_rad: f64,
    /// The estimate it was made for (may be another accepted detection than the verdict's).
    pub base_from_part: [f64; 16],
}

impl From<&Plan> for PlanIn {
    fn from(p: &Plan) -> PlanIn {
        PlanIn {
            cycle_id: p.stamp.cycle_id,
            generation: p.generation,
            planner_id: p.planner_id,
            reason: p.reason,
            capture_ns: p.stamp.capture_ns,
            start_ns: p.stamp.start_ns,
            end_ns: p.stamp.end_ns,
            sigma_position_m: p.sigma_position_m,
            sigma_rotation_rad: p.sigma_rotation_rad,
            base_from_part: p.base_from_part,
        }
    }
}

/// What happened.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Event {
    /// The supervisor asked for cycle `cycle_id` (order mode); `hinted`: an operator's pose
    /// goes with it.
    Triggered {
        /// Cycle.
        cycle_id: u64,
        /// Whether it refines an operator's pose.
        hinted: bool,
    },
    /// The frame of `cycle_id` arrived.
    Frame {
        /// Cycle.
        cycle_id: u64,
        /// Exposure time, ns.
        capture_ns: u64,
        /// When the ingest published it, ns.
        publish_ns: u64,
    },
    /// The matcher's output for `cycle_id`.
    Detections {
        /// Cycle.
        cycle_id: u64,
        /// When the matcher took the frame, ns.
        start_ns: u64,
        /// When the matcher finished, ns.
        end_ns: u64,
        /// Detections in the set.
        found: u32,
        /// `reason::SHED_STALE`: the matcher skipped the frame as too old.
        reason: u32,
    },
    /// The gate's verdict.
    Verdict(Verdict),
    /// A plan.
    Plan(PlanIn),
    /// Time passed.
    Tick,
    /// Stage kind `stage` (or 0: another process) died and was restarted.
    StageRestarted {
        /// Its kind ([`stage`]).
        stage: u32,
    },
}

/// How a cycle ended.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum End {
    /// Only the frame was awaited.
    Captured,
    /// Only detections were awaited.
    Detected {
        /// Detections in the set.
        found: u32,
    },
    /// The gate trusted a detection and no planner is awaited.
    Accepted(Verdict),
    /// The gate trusted no detection enough.
    Refused(Verdict),
    /// A plan to release for the trusted verdict.
    Released(PlanIn, Verdict),
    /// The planner found no plan for the trusted verdict.
    NoPlan(PlanIn, Verdict),
    /// The deadline passed with `late_stage` still owing its output; `over_ns` past it.
    Missed {
        /// Stage kind that owed its output.
        late_stage: u32,
        /// How far past the deadline, ns.
        over_ns: u64,
    },
    /// `stage` answered a newer cycle without answering this one.
    Shed {
        /// Stage kind that moved on.
        stage: u32,
    },
    /// `stage` died with this cycle in flight.
    Lost {
        /// Stage kind (0: another process).
        stage: u32,
    },
}

/// One ended cycle, with its report.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Ended {
    /// Cycle.
    pub cycle_id: u64,
    /// How.
    pub end: End,
    /// It refined an operator's pose.
    pub hinted: bool,
    /// Trigger time (order mode; 0 otherwise), ns.
    pub trigger_ns: u64,
    /// The report (stage end times, decision, late stage; release time for a release).
    pub report: CycleReport,
}

#[derive(Debug, Clone, Copy)]
struct Open {
    hinted: bool,
    trigger_ns: u64,
    framed: bool,
    detected: bool,
    verdict: Option<Verdict>,
    plan: Option<PlanIn>,
    report: CycleReport,
}

impl Open {
    fn start_ns(&self) -> u64 {
        if self.framed {
            self.report.capture_ns
        } else {
            self.trigger_ns
        }
    }

    /// The stage after the last one that answered (outputs may be seen out of order: the
    /// supervisor reads several services per turn).
    fn owed(&self, r: &Rules) -> u32 {
        let chain = [
            (stage::INGEST, true, self.framed),
            (stage::MATCHER, r.await_detections, self.detected),
            (stage::GATE, r.await_verdict, self.verdict.is_some()),
            (stage::PLANNER, r.await_plan, self.plan.is_some()),
        ];
        let last = chain.iter().rposition(|c| c.1 && c.2);
        chain
            .iter()
            .enumerate()
            .find(|(i, c)| c.1 && last.is_none_or(|l| *i > l))
            .map_or(stage::PLANNER, |(_, c)| c.0)
    }

    fn waits_for(&self, r: &Rules, kind: u32) -> bool {
        self.owed(r) == kind
    }
}

/// Every open cycle, and what has been released.
#[derive(Debug, Clone)]
pub struct Cycles {
    rules: Rules,
    open: BTreeMap<u64, Open>,
    /// Highest cycle id ever opened: an id at or below it that is not open is closed.
    newest: u64,
    /// Highest cycle id released.
    last_released: u64,
    /// Plans of another generation seen (never released).
    pub stale_generation: u64,
    /// The generation before the last promotion and the first cycle of the active one: cycles
    /// before it are still the old planner's to finish.
    previous: Option<(u64, u64)>,
}

/// A verdict the cell trusts.
pub fn trusted(v: &Verdict, accept_probability: f64) -> bool {
    v.verdict == verdict::ACCEPT && v.probability >= accept_probability
}

impl Cycles {
    /// No cycle open yet; ids below `first_cycle_id` count as closed.
    pub fn new(rules: Rules, first_cycle_id: u64) -> Cycles {
        Cycles {
            rules,
            open: BTreeMap::new(),
            newest: first_cycle_id.saturating_sub(1),
            last_released: 0,
            stale_generation: 0,
            previous: None,
        }
    }

    /// The planner generation whose plan may be released for `cycle_id`.
    pub fn generation_for(&self, cycle_id: u64) -> u64 {
        match self.previous {
            Some((old, boundary)) if cycle_id < boundary => old,
            _ => self.rules.active_generation,
        }
    }

    /// Makes `generation` the active planner generation from the next cycle on (a cycle
    /// boundary: the cycles already open stay the old generation's). Returns that first cycle.
    pub fn promote(&mut self, generation: u64) -> u64 {
        let boundary = self.newest + 1;
        self.previous = Some((self.rules.active_generation, boundary));
        self.rules.active_generation = generation;
        boundary
    }

    /// Whether a cycle before `cycle_id` is still open.
    pub fn open_before(&self, cycle_id: u64) -> bool {
        self.open.keys().next().is_some_and(|id| *id < cycle_id)
    }

    /// The rules.
    pub fn rules(&self) -> &Rules {
        &self.rules
    }

    /// Cycles in flight.
    pub fn open_count(&self) -> usize {
        self.open.len()
    }

    /// Whether `cycle_id` is in flight.
    pub fn is_open(&self, cycle_id: u64) -> bool {
        self.open.contains_key(&cycle_id)
    }

    /// Highest cycle id released so far (0: none).
    pub fn last_released(&self) -> u64 {
        self.last_released
    }

    /// Handles `ev` at time `now_ns`; returns the cycles it ended, oldest first.
    pub fn on(&mut self, ev: Event, now_ns: u64) -> Vec<Ended> {
        let mut out = Vec::new();
        let r = self.rules;
        match ev {
            Event::Triggered { cycle_id, hinted } => {
                if r.triggered && cycle_id > self.newest {
                    self.newest = cycle_id;
                    self.open
                        .insert(cycle_id, Open::new(cycle_id, hinted, now_ns));
                }
            }
            Event::Frame {
                cycle_id,
                capture_ns,
                publish_ns,
            } => {
                if !r.triggered && cycle_id > self.newest && cycle_id > self.last_released {
                    self.newest = cycle_id;
                    self.open.insert(cycle_id, Open::new(cycle_id, false, 0));
                }
                if let Some(o) = self.open.get_mut(&cycle_id)
                    && !o.framed
                {
                    o.framed = true;
                    o.report.capture_ns = capture_ns;
                    o.report.stage_start_ns[stage::INGEST as usize] = capture_ns;
                    o.report.stage_end_ns[stage::INGEST as usize] = publish_ns;
                    if !r.await_detections {
                        self.close(cycle_id, End::Captured, now_ns, &mut out);
                    }
                }
                self.shed_before(cycle_id, stage::INGEST, now_ns, &mut out);
            }
            Event::Detections {
                cycle_id,
                start_ns,
                end_ns,
                found,
                reason: why,
            } => {
                self.shed_before(cycle_id, stage::MATCHER, now_ns, &mut out);
                if let Some(o) = self.open.get_mut(&cycle_id)
                    && !o.detected
                    && r.await_detections
                {
                    o.detected = true;
                    o.report.stage_start_ns[stage::MATCHER as usize] = start_ns;
                    o.report.stage_end_ns[stage::MATCHER as usize] = end_ns;
                    if why == reason::SHED_STALE {
                        let stage = stage::MATCHER;
                        self.close(cycle_id, End::Shed { stage }, now_ns, &mut out);
                    } else if !r.await_verdict {
                        self.close(cycle_id, End::Detected { found }, now_ns, &mut out);
                    }
                }
            }
            Event::Verdict(v) => {
                let id = v.stamp.cycle_id;
                self.shed_before(id, stage::GATE, now_ns, &mut out);
                if let Some(o) = self.open.get_mut(&id)
                    && o.verdict.is_none()
                    && r.await_verdict
                {
                    o.verdict = Some(v);
                    o.report.stage_start_ns[stage::GATE as usize] = v.stamp.start_ns;
                    o.report.stage_end_ns[stage::GATE as usize] = v.stamp.end_ns;
                    if v.reason == reason::SHED_STALE {
                        let stage = stage::GATE;
                        self.close(id, End::Shed { stage }, now_ns, &mut out);
                    } else if !trusted(&v, r.accept_probability) {
                        self.close(id, End::Refused(v), now_ns, &mut out);
                    } else if !r.await_plan {
                        self.close(id, End::Accepted(v), now_ns, &mut out);
                    } else if let Some(p) = o.plan {
                        self.on_plan(p, now_ns, &mut out);
                    }
                }
            }
            Event::Plan(p) => {
                if p.generation != self.generation_for(p.cycle_id) {
                    self.stale_generation += 1;
                } else {
                    self.shed_before(p.cycle_id, stage::PLANNER, now_ns, &mut out);
                    if let Some(o) = self.open.get_mut(&p.cycle_id)
                        && r.await_plan
                        && o.plan.is_none()
                    {
                        o.plan = Some(p);
                        o.report.stage_start_ns[stage::PLANNER as usize] = p.start_ns;
                        o.report.stage_end_ns[stage::PLANNER as usize] = p.end_ns;
                        if o.verdict.is_some() {
                            self.on_plan(p, now_ns, &mut out);
                        }
                    }
                }
            }
            Event::Tick => {}
            Event::StageRestarted { stage } => {
                let ids: Vec<u64> = self.open.keys().copied().collect();
                for id in ids {
                    self.close(id, End::Lost { stage }, now_ns, &mut out);
                }
            }
        }
        // Deadlines, on every event.
        let late: Vec<(u64, u32, u64)> = self
            .open
            .iter()
            .filter(|(_, o)| now_ns.saturating_sub(o.start_ns()) > r.deadline_ns)
            .map(|(id, o)| {
                (
                    *id,
                    o.owed(&r),
                    now_ns.saturating_sub(o.start_ns()) - r.deadline_ns,
                )
            })
            .collect();
        for (id, late_stage, over_ns) in late {
            self.close(
                id,
                End::Missed {
                    late_stage,
                    over_ns,
                },
                now_ns,
                &mut out,
            );
        }
        out.sort_by_key(|e| e.cycle_id);
        out
    }

    /// The plan of a cycle whose verdict is trusted.
    fn on_plan(&mut self, p: PlanIn, now_ns: u64, out: &mut Vec<Ended>) {
        let Some(o) = self.open.get(&p.cycle_id) else {
            return;
        };
        let Some(v) = o.verdict else { return };
        let age = now_ns.saturating_sub(o.report.capture_ns.max(p.capture_ns));
        if age > self.rules.deadline_ns {
            let over_ns = age - self.rules.deadline_ns;
            self.close(
                p.cycle_id,
                End::Missed {
                    late_stage: stage::PLANNER,
                    over_ns,
                },
                now_ns,
                out,
            );
        } else if p.reason == reason::SHED_STALE {
            let stage = stage::PLANNER;
            self.close(p.cycle_id, End::Shed { stage }, now_ns, out);
        } else if p.reason == reason::NONE && p.cycle_id > self.last_released {
            self.last_released = p.cycle_id;
            if let Some(o) = self.open.get_mut(&p.cycle_id)
                && o.report.capture_ns == 0
            {
                o.report.capture_ns = p.capture_ns;
            }
            self.close(p.cycle_id, End::Released(p, v), now_ns, out);
        } else if p.reason == reason::NONE {
            // A newer cycle was released already: this frame is older than what the arm has.
            self.close(
                p.cycle_id,
                End::Shed {
                    stage: stage::PLANNER,
                },
                now_ns,
                out,
            );
        } else {
            self.close(p.cycle_id, End::NoPlan(p, v), now_ns, out);
        }
    }

    /// A stage answered `cycle_id`: the older cycles still waiting for that stage were shed.
    fn shed_before(&mut self, cycle_id: u64, kind: u32, now_ns: u64, out: &mut Vec<Ended>) {
        let r = self.rules;
        let shed: Vec<u64> = self
            .open
            .range(..cycle_id)
            .filter(|(_, o)| o.waits_for(&r, kind))
            .map(|(id, _)| *id)
            .collect();
        for id in shed {
            self.close(id, End::Shed { stage: kind }, now_ns, out);
        }
    }

    fn close(&mut self, id: u64, end: End, now_ns: u64, out: &mut Vec<Ended>) {
        let Some(o) = self.open.remove(&id) else {
            return;
        };
        let mut report = o.report;
        report.planner_generation = self.generation_for(id);
        report.decision = match end {
            End::Captured | End::Detected { .. } => decision::CAPTURED,
            End::Accepted(_) => decision::ACCEPTED,
            End::Refused(_) => decision::LOW_CONFIDENCE,
            End::Released(..) => {
                report.release_ns = now_ns;
                decision::RELEASED
            }
            End::NoPlan(..) => decision::RANDOMIZE,
            End::Missed { late_stage, .. } => {
                report.late_stage = late_stage;
                decision::DEADLINE_MISSED
            }
            End::Shed { stage } => {
                report.late_stage = stage;
                decision::SHED
            }
            End::Lost { stage } => {
                report.late_stage = stage;
                decision::STAGE_LOST
            }
        };
        out.push(Ended {
            cycle_id: id,
            end,
            hinted: o.hinted,
            trigger_ns: o.trigger_ns,
            report,
        });
    }
}

impl Open {
    fn new(cycle_id: u64, hinted: bool, trigger_ns: u64) -> Open {
        Open {
            hinted,
            trigger_ns,
            framed: false,
            detected: false,
            verdict: None,
            plan: None,
            report: CycleReport {
                cycle_id,
                decision: decision::CAPTURED,
                ..Default::default()
            },
        }
    }
}

/// What the cell does after a perception cycle ended (Fig. 7).
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Action {
    /// Execute the released plan.
    Pick,
    /// Ask a person to locate the part (`reason` says why).
    AskOperator {
        /// One of [`reason`].
        reason: u32,
    },
    /// Re-pile the bin.
    Randomize(Why),
    /// Capture again (the cycle was late, shed or lost).
    Retry,
    /// Capture the same bin again before re-piling it: the gate refused the match, and a
    /// second look (its own sensor noise, its own match) costs a capture, not a re-pile.
    Retake,
}

/// Why the bin is re-piled.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Why {
    /// The operator's pose did not pass the gate either.
    OperatorPoseRefused,
    /// No plan for a well-located part (a difficult posture).
    DifficultPosture,
    /// No plan even from the operator's pose.
    NoPlanFromOperatorPose,
    /// A pick of this part at this pose failed already.
    RepeatOfFailedPick,
    /// A person would be asked, but no one answers.
    NoOperator,
    /// The gate refused the match: the bin is re-piled for another look before a person is
    /// asked (`order.repile-before-asking`).
    RefusedRepileFirst,
}

impl Why {
    /// For people and the journal.
    pub fn text(self) -> &'static str {
        match self {
            Why::OperatorPoseRefused => "the operator's pose did not pass the gate either",
            Why::DifficultPosture => "no plan for a well-located part (difficult posture)",
            Why::NoPlanFromOperatorPose => "no plan even from the operator's pose",
            Why::RepeatOfFailedPick => {
                "a pick of this part at this pose failed already: re-piling instead of repeating it"
            }
            Why::NoOperator => "no operator",
            Why::RefusedRepileFirst => {
                "the gate refused the match: re-piling for another look before asking a person"
            }
        }
    }
}

/// What the decision needs besides the cycle's end.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Context {
    /// A person (or the simulated operator) can answer.
    pub operator: bool,
    /// "No plan" at or below this position σ → randomize, above → a person, m.
    pub low_sigma_m: f64,
    /// The released plan repeats a pick of the same part that failed since the last re-pile.
    pub repeats_failed_pick: bool,
    /// A refused match re-piles the bin instead of asking a person (the item has re-piles for
    /// refusals left, `order.repile-before-asking`).
    pub repile_first: bool,
    /// A refused match is looked at again before anything else (the bin has retakes left
    /// since it was last re-piled, `order.retakes-before-repile`).
    pub retake_first: bool,
}

/// Fig. 7 as one table: the action after cycle end `e`.
///
/// | end | hinted | other | action |
/// |---|---|---|---|
/// | released | – | repeats a failed pick | randomize |
/// | released | – | – | pick |
/// | refused | no | operator | ask (the gate's reason) |
/// | refused | yes | – | randomize |
/// | refused | no | retakes left | retake |
/// | refused | no | re-piles for refusals left | randomize |
/// | no plan | – | σ ≤ low σ | randomize |
/// | no plan | no | σ > low σ, operator | ask (no plan) |
/// | no plan | yes | σ > low σ | randomize |
/// | ask, but no operator | – | – | randomize |
/// | missed, shed, lost | – | – | retry |
/// | captured, detected, accepted | – | – | retry (nothing to pick from) |
pub fn decide(e: &Ended, c: &Context) -> Action {
    let ask = |reason: u32| {
        if c.operator {
            Action::AskOperator { reason }
        } else {
            Action::Randomize(Why::NoOperator)
        }
    };
    match e.end {
        End::Released(..) if c.repeats_failed_pick => Action::Randomize(Why::RepeatOfFailedPick),
        End::Released(..) => Action::Pick,
        End::Refused(_) if e.hinted => Action::Randomize(Why::OperatorPoseRefused),
        End::Refused(_) if c.retake_first => Action::Retake,
        End::Refused(_) if c.repile_first => Action::Randomize(Why::RefusedRepileFirst),
        End::Refused(v) => ask(v.reason),
        End::NoPlan(p, _) if p.sigma_position_m <= c.low_sigma_m => {
            Action::Randomize(Why::DifficultPosture)
        }
        End::NoPlan(..) if e.hinted => Action::Randomize(Why::NoPlanFromOperatorPose),
        End::NoPlan(..) => ask(reason::NO_PLAN),
        End::Missed { .. }
        | End::Shed { .. }
        | End::Lost { .. }
        | End::Captured
        | End::Detected { .. }
        | End::Accepted(_) => Action::Retry,
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use proptest::prelude::*;

    const MS: u64 = 1_000_000;

    fn rules(triggered: bool) -> Rules {
        Rules {
            deadline_ns: 2000 * MS,
            accept_probability: 0.7,
            active_generation: 1,
            await_detections: true,
            await_verdict: true,
            await_plan: true,
            triggered,
        }
    }

    fn frame(id: u64, at: u64) -> Event {
        Event::Frame {
            cycle_id: id,
            capture_ns: at,
            publish_ns: at + MS,
        }
    }

    fn dets(id: u64, at: u64) -> Event {
        Event::Detections {
            cycle_id: id,
            start_ns: at.saturating_sub(50 * MS),
            end_ns: at,
            found: 1,
            reason: reason::NONE,
        }
    }

    fn verdict_of(id: u64, accept: bool, p: f64) -> Event {
        let mut v = Verdict::default();
        v.stamp.cycle_id = id;
        v.verdict = if accept {
            verdict::ACCEPT
        } else {
            verdict::LOW_CONFIDENCE
        };
        v.reason = if accept {
            reason::NONE
        } else {
            reason::DISSIMILARITY
        };
        v.probability = p;
        Event::Verdict(v)
    }

    fn plan(id: u64, generation: u64, found: bool, capture: u64, sigma: f64) -> Event {
        Event::Plan(PlanIn {
            cycle_id: id,
            generation,
            planner_id: 1,
            start_ns: capture,
            reason: if found { reason::NONE } else { reason::NO_PLAN },
            capture_ns: capture,
            end_ns: capture + 300 * MS,
            sigma_position_m: sigma,
            sigma_rotation_rad: 0.01,
            base_from_part: shared_types::IDENTITY_4X4,
        })
    }

    /// An order-mode cycle triggered at 0, framed at 10 ms, detected, judged.
    fn run(c: &mut Cycles, id: u64, accept: bool, p: f64, hinted: bool) -> Vec<Ended> {
        let t0 = id * 10_000 * MS;
        let mut out = c.on(
            Event::Triggered {
                cycle_id: id,
                hinted,
            },
            t0,
        );
        out.extend(c.on(frame(id, t0 + 10 * MS), t0 + 20 * MS));
        out.extend(c.on(dets(id, t0 + 100 * MS), t0 + 110 * MS));
        out.extend(c.on(verdict_of(id, accept, p), t0 + 120 * MS));
        out
    }

    fn ctx() -> Context {
        Context {
            operator: true,
            low_sigma_m: 0.0005,
            repeats_failed_pick: false,
            repile_first: false,
            retake_first: false,
        }
    }

    #[test]
    fn a_trusted_verdict_and_a_plan_release_once() {
        let mut c = Cycles::new(rules(true), 1);
        assert!(run(&mut c, 1, true, 0.9, false).is_empty());
        let t0 = 10_000 * MS;
        let e = c.on(plan(1, 1, true, t0 + 10 * MS, 0.001), t0 + 400 * MS);
        assert_eq!(e.len(), 1);
        assert!(matches!(e[0].end, End::Released(..)));
        assert_eq!(e[0].report.decision, decision::RELEASED);
        assert_eq!(e[0].report.release_ns, t0 + 400 * MS);
        assert_eq!(
            e[0].report.stage_end_ns[stage::MATCHER as usize],
            t0 + 100 * MS
        );
        assert_eq!(e[0].report.capture_ns, t0 + 10 * MS);
        // Each stage's start too: its hand-off and its work are told apart.
        let start = e[0].report.stage_start_ns;
        assert_eq!(start[stage::INGEST as usize], t0 + 10 * MS);
        assert_eq!(start[stage::MATCHER as usize], t0 + 50 * MS);
        assert_eq!(start[stage::PLANNER as usize], t0 + 10 * MS);
        assert_eq!(decide(&e[0], &ctx()), Action::Pick);
        // The same plan again: the cycle is closed.
        assert!(
            c.on(plan(1, 1, true, t0 + 10 * MS, 0.001), t0 + 500 * MS)
                .is_empty()
        );
        assert_eq!(c.last_released(), 1);
    }

    #[test]
    fn the_decision_table_row_by_row() {
        let mut c = Cycles::new(rules(true), 1);
        // Refused, not hinted → a person with the gate's reason; hinted → randomize.
        let e = run(&mut c, 1, false, 0.2, false);
        assert_eq!(
            decide(&e[0], &ctx()),
            Action::AskOperator {
                reason: reason::DISSIMILARITY
            }
        );
        let e = run(&mut c, 2, false, 0.2, true);
        assert_eq!(
            decide(&e[0], &ctx()),
            Action::Randomize(Why::OperatorPoseRefused)
        );
        // Refused, not hinted, re-piles for refusals left → randomize first; a hinted one is
        // the operator's pose refused whatever is left.
        let first = Context {
            repile_first: true,
            ..ctx()
        };
        let e1 = run(&mut Cycles::new(rules(true), 1), 1, false, 0.2, false);
        assert_eq!(
            decide(&e1[0], &first),
            Action::Randomize(Why::RefusedRepileFirst)
        );
        assert_eq!(
            decide(&e[0], &first),
            Action::Randomize(Why::OperatorPoseRefused)
        );
        // Refused, not hinted, retakes left → the same bin again before a re-pile or a
        // person; the operator's pose refused still re-piles.
        let look = Context {
            retake_first: true,
            ..first
        };
        assert_eq!(decide(&e1[0], &look), Action::Retake);
        assert_eq!(
            decide(&e[0], &look),
            Action::Randomize(Why::OperatorPoseRefused)
        );
        // Accepted but below the accept level → refused.
        let e = run(&mut c, 3, true, 0.5, false);
        assert!(matches!(e[0].end, End::Refused(_)));
        // No operator → randomize instead of asking.
        let none = Context {
            operator: false,
            ..ctx()
        };
        assert_eq!(decide(&e[0], &none), Action::Randomize(Why::NoOperator));
        // No plan: small σ → randomize; large σ → a person; hinted → randomize.
        for (id, hinted, sigma, want) in [
            (4, false, 0.0003, Action::Randomize(Why::DifficultPosture)),
            (
                5,
                false,
                0.002,
                Action::AskOperator {
                    reason: reason::NO_PLAN,
                },
            ),
            (
                6,
                true,
                0.002,
                Action::Randomize(Why::NoPlanFromOperatorPose),
            ),
        ] {
            assert!(run(&mut c, id, true, 0.9, hinted).is_empty());
            let t0 = id * 10_000 * MS;
            let e = c.on(plan(id, 1, false, t0 + 10 * MS, sigma), t0 + 400 * MS);
            assert!(matches!(e[0].end, End::NoPlan(..)), "{e:?}");
            assert_eq!(decide(&e[0], &ctx()), want, "cycle {id}");
        }
        // Released, repeating a failed pick → randomize.
        assert!(run(&mut c, 7, true, 0.9, false).is_empty());
        let t0 = 7 * 10_000 * MS;
        let e = c.on(plan(7, 1, true, t0 + 10 * MS, 0.001), t0 + 400 * MS);
        let rep = Context {
            repeats_failed_pick: true,
            ..ctx()
        };
        assert_eq!(
            decide(&e[0], &rep),
            Action::Randomize(Why::RepeatOfFailedPick)
        );
    }

    #[test]
    fn a_late_stage_is_named_with_how_late() {
        let mut c = Cycles::new(rules(true), 1);
        c.on(
            Event::Triggered {
                cycle_id: 1,
                hinted: false,
            },
            0,
        );
        // No frame at all: the ingest was late, measured from the trigger.
        let e = c.on(Event::Tick, 2500 * MS);
        assert_eq!(
            e[0].end,
            End::Missed {
                late_stage: stage::INGEST,
                over_ns: 500 * MS
            }
        );
        assert_eq!(decide(&e[0], &ctx()), Action::Retry);
        // Framed and detected, no verdict: the gate.
        c.on(
            Event::Triggered {
                cycle_id: 2,
                hinted: false,
            },
            3000 * MS,
        );
        c.on(frame(2, 3010 * MS), 3020 * MS);
        c.on(dets(2, 3100 * MS), 3110 * MS);
        let e = c.on(Event::Tick, 5011 * MS);
        assert_eq!(e[0].report.late_stage, stage::GATE);
        assert_eq!(e[0].report.decision, decision::DEADLINE_MISSED);
        // A plan after the deadline is not released, even if the tick did not come first.
        assert!(run(&mut c, 3, true, 0.9, false).is_empty());
        let t0 = 3 * 10_000 * MS;
        let e = c.on(plan(3, 1, true, t0 + 10 * MS, 0.001), t0 + 2100 * MS);
        assert!(
            matches!(
                e[0].end,
                End::Missed {
                    late_stage: stage::PLANNER,
                    ..
                }
            ),
            "{e:?}"
        );
    }

    #[test]
    fn plans_of_another_generation_are_never_released() {
        let mut c = Cycles::new(rules(true), 1);
        run(&mut c, 1, true, 0.9, false);
        let t0 = 10_000 * MS;
        assert!(
            c.on(plan(1, 2, true, t0 + 10 * MS, 0.001), t0 + 300 * MS)
                .is_empty()
        );
        assert_eq!(c.stale_generation, 1);
        assert!(c.is_open(1));
    }

    #[test]
    fn stream_cycles_a_stage_moves_past_are_shed_and_each_ends_once() {
        let mut c = Cycles::new(rules(false), 1);
        for id in 1..=3 {
            assert!(
                c.on(frame(id, id * 100 * MS), id * 100 * MS + MS)
                    .is_empty()
            );
        }
        // The matcher took frame 3 (newest): 1 and 2 were shed by it.
        let e = c.on(dets(3, 400 * MS), 401 * MS);
        assert_eq!(e.len(), 2);
        assert!(e.iter().all(|x| x.end
            == End::Shed {
                stage: stage::MATCHER
            }));
        assert_eq!(e[0].report.decision, decision::SHED);
        // A stage that says it skipped a cycle as stale sheds it too.
        c.on(frame(4, 450 * MS), 451 * MS);
        let e = c.on(
            Event::Detections {
                cycle_id: 4,
                start_ns: 455 * MS,
                end_ns: 460 * MS,
                found: 0,
                reason: reason::SHED_STALE,
            },
            461 * MS,
        );
        assert_eq!(
            e.iter().map(|x| (x.cycle_id, x.end)).collect::<Vec<_>>(),
            vec![(
                4,
                End::Shed {
                    stage: stage::MATCHER
                }
            )]
        );
        // A frame older than one already open does not open a cycle.
        assert!(c.on(frame(2, 200 * MS), 402 * MS).is_empty());
        assert_eq!(c.open_count(), 1);
    }

    #[test]
    fn a_restart_loses_the_cycles_in_flight() {
        let mut c = Cycles::new(rules(true), 5);
        c.on(
            Event::Triggered {
                cycle_id: 5,
                hinted: false,
            },
            0,
        );
        let e = c.on(
            Event::StageRestarted {
                stage: stage::MATCHER,
            },
            10 * MS,
        );
        assert_eq!(
            e[0].end,
            End::Lost {
                stage: stage::MATCHER
            }
        );
        assert_eq!(c.open_count(), 0);
        // Ids below the first are closed from the start.
        c.on(
            Event::Triggered {
                cycle_id: 4,
                hinted: false,
            },
            20 * MS,
        );
        assert_eq!(c.open_count(), 0);
    }

    #[derive(Debug, Clone)]
    enum Step {
        Trigger,
        Frame(u8),
        Dets(u8),
        Verdict(u8, bool),
        Plan(u8, u8, bool),
        /// Time passes; the supervisor may not look before the next event comes.
        Wait(u16, bool),
        Restart,
        /// A planner swap: the next generation becomes active at the next cycle.
        Promote,
    }

    fn step() -> impl Strategy<Value = Step> {
        prop_oneof![
            2 => Just(Step::Trigger),
            3 => (0u8..8).prop_map(Step::Frame),
            3 => (0u8..8).prop_map(Step::Dets),
            3 => (0u8..8, any::<bool>()).prop_map(|(a, b)| Step::Verdict(a, b)),
            3 => (0u8..8, prop_oneof![3 => Just(1u8), 1 => Just(2u8)], any::<bool>())
                .prop_map(|(a, g, f)| Step::Plan(a, g, f)),
            1 => (0u16..3000, any::<bool>()).prop_map(|(ms, tick)| Step::Wait(ms, tick)),
            1 => Just(Step::Restart),
            1 => Just(Step::Promote),
        ]
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(1000))]
        /// Whatever the order, timing and repetition of stage outputs and planner swaps: every
        /// cycle ends at most once; nothing is released after its deadline, for a closed cycle,
        /// from another generation than the one active when the cycle opened, or for a frame
        /// older than the last released.
        #[test]
        fn invariants_hold_for_any_event_sequence(
            triggered in any::<bool>(),
            steps in proptest::collection::vec(step(), 1..120),
        ) {
            let r = rules(triggered);
            let mut c = Cycles::new(r, 1);
            let mut now: u64 = 0;
            // The newest cycle triggered (order mode) or published (stream mode).
            let mut cur: u64 = 0;
            let mut captures: std::collections::HashMap<u64, u64> = Default::default();
            let mut ended: std::collections::HashSet<u64> = Default::default();
            let mut last_released = 0u64;
            // The generation active now, and when each cycle opened.
            let mut active_gen = r.active_generation;
            let mut opened_gen: std::collections::HashMap<u64, u64> = Default::default();
            // Mostly the newest cycle, sometimes the one before.
            let pick = |cur: u64, k: u8| if k % 3 == 2 { cur.saturating_sub(1) } else { cur };
            for s in steps {
                now += MS;
                let ev = match s {
                    Step::Trigger => {
                        cur += 1;
                        if triggered {
                            opened_gen.insert(cur, active_gen);
                        }
                        Event::Triggered { cycle_id: cur, hinted: false }
                    }
                    Step::Frame(k) => {
                        if !triggered && (k % 2 == 1 || cur == 0) {
                            cur += 1;
                        }
                        let id = if triggered { pick(cur, k) } else { cur };
                        if !triggered {
                            // A stream cycle opens with its frame.
                            opened_gen.entry(id).or_insert(active_gen);
                        }
                        let cap = *captures.entry(id).or_insert(now);
                        frame(id, cap)
                    }
                    Step::Dets(k) => dets(pick(cur, k), now),
                    Step::Verdict(k, a) => verdict_of(pick(cur, k), a, if a { 0.9 } else { 0.1 }),
                    Step::Plan(k, g, f) => {
                        let id = pick(cur, k);
                        // The active generation, mostly; else the one before or after.
                        let g = match g { 1 => active_gen, _ if f => active_gen + 1, _ => active_gen.saturating_sub(1) };
                        plan(id, g, f, captures.get(&id).copied().unwrap_or(now), 0.001)
                    }
                    Step::Wait(ms, tick) => {
                        now += ms as u64 * MS;
                        if !tick {
                            continue;
                        }
                        Event::Tick
                    }
                    Step::Restart => Event::StageRestarted { stage: stage::GATE },
                    Step::Promote => {
                        active_gen += 1;
                        c.promote(active_gen);
                        continue;
                    }
                };
                for e in c.on(ev, now) {
                    prop_assert!(ended.insert(e.cycle_id), "cycle {} ended twice", e.cycle_id);
                    if let End::Released(p, _) = e.end {
                        prop_assert_eq!(Some(&p.generation), opened_gen.get(&e.cycle_id));
                        prop_assert!(e.cycle_id > last_released, "released {} after {}", e.cycle_id, last_released);
                        last_released = e.cycle_id;
                        let cap = e.report.capture_ns;
                        prop_assert!(cap > 0, "released without a frame");
                        prop_assert!(now - cap <= r.deadline_ns, "released {} ms after capture", (now - cap) / MS);
                    }
                }
            }
        }
    }
}
