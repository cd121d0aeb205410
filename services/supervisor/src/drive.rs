//! The supervisor's one loop: every mode (dry run, stream, order) turns it; a mode is what it
//! adds through [`Mode`].
//!
//! ```text
//! stop? ─► stage events (heartbeats, deaths, restarts, holds) ─► control requests ─►
//! frames ─► stage outputs into the cycle state machine ─► each cycle's end ─► the mode's turn
//! (arm, operator, the next capture) ─► again
//! ```
//!
//! What every mode shares — the pump ([`crate::pump`]), the state machine
//! ([`crate::cycle`]), planner swaps — is here once; what a cycle's end leads to, which frames
//! count and when to capture are the mode's.

use crate::cycle::{Cycles, Ended};
use crate::pump::{Bus, Output, StageNews};
use crate::swap::{SwapRecord, Swapper};
use crate::{Stages, SupervisorRunError};
use core::time::Duration;
use runtime::{Cell, CellNode, keep_running};
use shared_types::{ControlRequest, ControlResponse};

/// What the mode's turn says about the loop.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Flow {
    /// Turn again.
    Go,
    /// The run is over.
    Stop,
}

/// What one mode adds to the loop.
pub trait Mode {
    /// Its name in status lines and control errors.
    fn name(&self) -> &'static str;
    /// True when nothing is left to do (checked before each turn).
    fn finished(&self, _cycles: &Cycles) -> bool {
        false
    }
    /// A stage process went down (died, restarted or retired); `cycles` may end what its cycles
    /// owed it (into `ended`).
    fn stage_down(&mut self, stage: &str, cycles: &mut Cycles, ended: &mut Vec<Ended>);
    /// What the turn's stage events left (a hold, the stages that went down).
    fn news(&mut self, news: StageNews) -> Result<(), SupervisorRunError>;
    /// The control response every answer of this turn starts from.
    fn response(&self, cycles: &Cycles) -> ControlResponse;
    /// A control request of this mode (status, order submission); `None`: not supported.
    fn control(
        &mut self,
        request: &ControlRequest,
        response: &mut ControlResponse,
        swapper: &Swapper,
    ) -> Option<String>;
    /// The turn's frames into the state machine.
    fn frames(&mut self, cycles: &mut Cycles, ended: &mut Vec<Ended>);
    /// A stage output as the pump saw it (counted, logged); true if the state machine gets it.
    fn output(&mut self, _output: Output<'_>) -> bool {
        true
    }
    /// A planner swap that finished.
    fn swapped(&mut self, record: SwapRecord);
    /// What a cycle's end leads to (Fig. 7).
    fn ended(&mut self, end: Ended) -> Result<(), SupervisorRunError>;
    /// The rest of the turn: the mode's own inputs (the arm, an operator) and the next capture
    /// (into `cycles`, its events into `ended`).
    fn turn(
        &mut self,
        bus: &Bus,
        cycles: &mut Cycles,
        ended: &mut Vec<Ended>,
    ) -> Result<Flow, SupervisorRunError>;
    /// The run was stopped (a signal or a control request).
    fn interrupted(&mut self);
}

/// The cell's services and state the loop turns over.
pub struct Loop<'a> {
    /// The cell.
    pub cell: &'a Cell,
    /// The supervisor's node.
    pub node: &'a CellNode,
    /// The stage processes.
    pub stages: &'a mut Stages,
    /// The ports every mode reads.
    pub bus: Bus,
    /// Planner swaps.
    pub swapper: Swapper,
    /// Every cycle's progress and end (its rules hold the accept level).
    pub cycles: Cycles,
}

/// Turns the loop for `mode` until it stops, is stopped, or a port fails.
pub fn run(l: &mut Loop, mode: &mut impl Mode) -> Result<(), SupervisorRunError> {
    let mut ended: Vec<Ended> = Vec::new();
    loop {
        if mode.finished(&l.cycles) {
            return Ok(());
        }
        if !keep_running(l.node, Duration::from_millis(1)) {
            mode.interrupted();
            return Ok(());
        }
        let news = l.bus.stage_events(
            l.cell,
            l.stages,
            &mut l.swapper,
            &mut l.cycles,
            |stage, cycles| mode.stage_down(stage, cycles, &mut ended),
        )?;
        mode.news(news)?;
        let base = mode.response(&l.cycles);
        let name = mode.name();
        let shutdown = l.bus.serve(
            &mut l.swapper,
            l.stages,
            name,
            || base,
            |r, resp, swapper| mode.control(r, resp, swapper),
        );
        if shutdown {
            mode.interrupted();
            return Ok(());
        }
        mode.frames(&mut l.cycles, &mut ended);
        for r in l.bus.outputs(
            &mut l.cycles,
            &mut l.swapper,
            l.stages,
            |o| mode.output(o),
            &mut ended,
        ) {
            mode.swapped(r);
        }
        for e in std::mem::take(&mut ended) {
            mode.ended(e)?;
        }
        if mode.turn(&l.bus, &mut l.cycles, &mut ended)? == Flow::Stop {
            return Ok(());
        }
    }
}
