//! One skeleton for the stages that answer each cycle's input with a message of their own (the
//! matcher, the gate, pickcell's planner, any other planner): it owns the ports, the heartbeat,
//! shutdown, the cycle span, the cycle's frame and a typed per-part cache; a stage is its
//! algorithm plus a [`CycleStage`] impl.
//!
//! ```text
//! input ──► wanted? ──► shed if older than the budget ──► part cache ──► answer ──► output
//!             the cycle's frame (held, or kept) and side input ──┘
//! ```
//!
//! The input is a message of the stage before, or the frame itself ([`CycleStage::FRAME_INPUT`]:
//! the matcher, which takes the newest frame and never back-pressures the camera).
//!
//! The cycle's frame: by default the held one, taken from the cloud service up to the input's
//! cycle when the input comes ([`HeldCloud`]); a stage that answers late in the cycle (a planner:
//! after the matcher and the gate) sets [`CycleStage::KEPT_FRAMES`], and the skeleton then takes
//! every frame as it arrives, turning the one a newer frame replaces into what
//! [`CycleStage::keep`] makes of it (the cloud service queues one frame per subscriber). With
//! [`CycleStage::KEEP_ON_ARRIVAL`] it keeps the newest frame too, as soon as no input waits:
//! the stage's per-frame work is then done while the stages before it work on that frame, not
//! after its input comes.

use crate::{Cell, CellOpenError, CloudSample, Heartbeater, HeldCloud, keep_running, monotonic_ns};
use core::fmt::Debug;
use core::time::Duration;
use iceoryx2::prelude::ZeroCopySend;
use shared_types::catalogue::ServiceSpec;
use shared_types::{CloudHeader, DetectionSet, Name32, PoseHint, Verdict};
use std::collections::{HashMap, VecDeque};

/// A message that belongs to one cycle.
pub trait CycleMessage {
    /// Its cycle.
    fn cycle_id(&self) -> u64;
    /// Capture time of the cycle's frame, ns.
    fn capture_ns(&self) -> u64;
    /// The part type the cycle looks for.
    fn part(&self) -> &Name32;
}

impl CycleMessage for DetectionSet {
    fn cycle_id(&self) -> u64 {
        self.stamp.cycle_id
    }
    fn capture_ns(&self) -> u64 {
        self.stamp.capture_ns
    }
    fn part(&self) -> &Name32 {
        &self.part
    }
}

impl CycleMessage for Verdict {
    fn cycle_id(&self) -> u64 {
        self.stamp.cycle_id
    }
    fn capture_ns(&self) -> u64 {
        self.stamp.capture_ns
    }
    fn part(&self) -> &Name32 {
        &self.part
    }
}

impl CycleMessage for CloudHeader {
    fn cycle_id(&self) -> u64 {
        self.cycle_id
    }
    fn capture_ns(&self) -> u64 {
        self.capture_ns
    }
    fn part(&self) -> &Name32 {
        &self.part
    }
}

/// A hint comes before its cycle's capture: it has no capture time of its own (0).
impl CycleMessage for PoseHint {
    fn cycle_id(&self) -> u64 {
        self.cycle_id
    }
    fn capture_ns(&self) -> u64 {
        0
    }
    fn part(&self) -> &Name32 {
        &self.part
    }
}

/// The frame of an input's cycle.
pub enum Frame<'a, K> {
    /// The frame itself, in shared memory.
    Live(&'a CloudSample),
    /// What [`CycleStage::keep`] made of it when a newer frame replaced it.
    Kept(&'a K),
}

/// Side inputs kept for the cycles still to come.
const SIDE_KEPT: usize = 8;

/// What one stage does with one cycle.
pub trait CycleStage {
    /// The message it answers (one per cycle).
    type In: CycleMessage + Debug + Copy + ZeroCopySend + 'static;
    /// Its answer.
    type Out: Debug + Copy + ZeroCopySend + 'static;
    /// What it prepares once per part type (a calibration, a grasp set).
    type Part;
    /// A second input it reads beside its own (see [`CycleStage::side`]); the one of the
    /// input's cycle comes with it.
    type Side: CycleMessage + Debug + Copy + ZeroCopySend + 'static;
    /// What it keeps of a frame a newer one replaced (see [`CycleStage::KEPT_FRAMES`]).
    type Kept;

    /// Its stage kind (`shared_types::stage`).
    const KIND: u32;
    /// Its name in logs, and its node's.
    const NAME: &'static str;
    /// Frames kept through [`CycleStage::keep`] for inputs still to come; 0: only the held
    /// frame, taken when the input comes.
    const KEPT_FRAMES: usize = 0;
    /// With [`CycleStage::KEPT_FRAMES`]: keep the newest frame too, once no input waits, so the
    /// input finds it kept (the per-frame work off the cycle's path); false: the newest frame
    /// is answered as it came, and only a replaced one is kept.
    const KEEP_ON_ARRIVAL: bool = false;
    /// The input is the frame itself: every frame the cloud service delivers (the newest; one
    /// is queued) is an input, made into [`CycleStage::In`] by [`CycleStage::of_frame`], and
    /// [`CycleStage::input`] is not read.
    const FRAME_INPUT: bool = false;

    /// The service it reads.
    fn input(&self) -> &'static ServiceSpec;
    /// The service it publishes on.
    fn output(&self) -> &'static ServiceSpec;
    /// The service of its side input, if it has one.
    fn side(&self) -> Option<&'static ServiceSpec> {
        None
    }
    /// The input of a frame's cycle (with [`CycleStage::FRAME_INPUT`]); `None` skips the frame.
    fn of_frame(&self, _header: &CloudHeader) -> Option<Self::In> {
        None
    }
    /// An input older than this from capture is shed, ns.
    fn budget_ns(&self) -> u64;
    /// Whether it answers `input` at all (an input it does not want gets no answer).
    fn wants(&self, _input: &Self::In) -> bool {
        true
    }
    /// Its name in heartbeats (a probe tells processes apart by it).
    fn heartbeat_name(&self) -> String {
        Self::NAME.to_string()
    }
    /// Part types to prepare before the first heartbeat (a stage that says it is up then
    /// answers them within its budget from the first cycle).
    fn prewarm(&self) -> Vec<String> {
        Vec::new()
    }
    /// What to keep of `frame` now that a newer one replaces it (with
    /// [`CycleStage::KEPT_FRAMES`] > 0).
    fn keep(&mut self, _frame: &CloudSample) -> Option<Self::Kept> {
        None
    }
    /// Prepares part type `part` (called once per part type per process); the error is said to
    /// a person once and then answered with [`CycleStage::refuse`] for every cycle of that part.
    fn prepare(&mut self, part: &str) -> Result<Self::Part, String>;
    /// The answer to `input` with its cycle's side input and frame (`None`: gone, a newer frame
    /// replaced it).
    fn answer(
        &mut self,
        input: &Self::In,
        side: Option<&Self::Side>,
        frame: Option<Frame<'_, Self::Kept>>,
        part: &mut Self::Part,
        start_ns: u64,
    ) -> Self::Out;
    /// The answer when the input is too old (shed) or its part cannot be prepared (`why` is the
    /// preparation error, `None` for shedding).
    fn refuse(&mut self, input: &Self::In, why: Option<&str>, start_ns: u64) -> Self::Out;
}

/// Per-part state, prepared once: the part's result or why it could not be prepared.
pub struct PartCache<P> {
    parts: HashMap<String, Result<P, String>>,
}

impl<P> Default for PartCache<P> {
    fn default() -> Self {
        PartCache {
            parts: HashMap::new(),
        }
    }
}

impl<P> PartCache<P> {
    /// The part's state, prepared by `prepare` on first use; an error is logged once.
    pub fn get(
        &mut self,
        part: &str,
        prepare: impl FnOnce(&str) -> Result<P, String>,
    ) -> Result<&mut P, &str> {
        let e = self.parts.entry(part.to_string()).or_insert_with(|| {
            let r = prepare(part);
            if let Err(why) = &r {
                tracing::error!(part, error = %why, "cannot prepare this part type");
            }
            r
        });
        match e {
            Ok(p) => Ok(p),
            Err(why) => Err(why.as_str()),
        }
    }
}

/// Adds what was kept of cycle `id`'s frame, dropping the oldest beyond `most`.
fn push_kept<K>(kept: &mut VecDeque<(u64, K)>, id: u64, k: K, most: usize) {
    kept.push_back((id, k));
    if kept.len() > most {
        kept.pop_front();
    }
}

/// Runs `stage` until SIGTERM/SIGINT; returns the cycles answered.
pub fn run<S: CycleStage>(
    stage: &mut S,
    cell: &Cell,
    heartbeat_period: Duration,
) -> Result<u64, CellOpenError> {
    let node = cell.node(S::NAME)?;
    let clouds = cell.cloud_subscriber(&node)?;
    let input = if S::FRAME_INPUT {
        None
    } else {
        Some(cell.subscriber::<S::In>(&node, stage.input())?)
    };
    let side = match stage.side() {
        Some(spec) => Some(cell.subscriber::<S::Side>(&node, spec)?),
        None => None,
    };
    let output = cell.publisher::<S::Out>(&node, stage.output())?;
    let mut parts: PartCache<S::Part> = PartCache::default();
    for p in stage.prewarm() {
        let _ = parts.get(&p, |p| stage.prepare(p));
    }
    let mut heartbeat = Heartbeater::new(
        cell,
        &node,
        S::KIND,
        &stage.heartbeat_name(),
        heartbeat_period,
    )?;
    let mut held = HeldCloud::default();
    // With kept frames: the newest frame as it came, and what was kept of the ones before.
    let mut newest: Option<CloudSample> = None;
    let mut kept: VecDeque<(u64, S::Kept)> = VecDeque::new();
    let mut sides: VecDeque<S::Side> = VecDeque::new();
    let (mut last_cycle, mut done) = (0u64, 0u64);
    tracing::info!(stage = S::NAME, "stage ready");
    while keep_running(&node, Duration::from_millis(1)) {
        heartbeat.tick(last_cycle);
        if let Some(sub) = &side {
            while let Ok(Some(m)) = sub.receive() {
                sides.push_back(*m.payload());
                if sides.len() > SIDE_KEPT {
                    sides.pop_front();
                }
            }
        }
        if S::KEPT_FRAMES > 0 {
            while clouds.has_samples().unwrap_or(false) {
                // A frame of a cycle already answered (or passed) gets no input any more.
                if let Some(old) = newest.take()
                    && old.user_header().cycle_id > last_cycle
                    && let Some(k) = stage.keep(&old)
                {
                    push_kept(&mut kept, old.user_header().cycle_id, k, S::KEPT_FRAMES);
                }
                match clouds.receive() {
                    Ok(Some(f)) => newest = Some(f),
                    _ => break,
                }
            }
        }
        // With frame input, the frame is the input and this cycle's frame.
        let mut live: Option<CloudSample> = None;
        let msg = match &input {
            Some(sub) => match sub.receive() {
                Ok(Some(s)) => *s.payload(),
                Ok(None) => {
                    // Idle: the newest frame's per-frame work now, before its input comes.
                    if S::KEEP_ON_ARRIVAL
                        && let Some(f) = newest.take_if(|f| f.user_header().cycle_id > last_cycle)
                        && let Some(k) = stage.keep(&f)
                    {
                        push_kept(&mut kept, f.user_header().cycle_id, k, S::KEPT_FRAMES);
                    }
                    continue;
                }
                Err(e) => {
                    tracing::warn!(error = ?e, "input not received");
                    continue;
                }
            },
            None => match clouds.receive() {
                Ok(Some(f)) => {
                    let Some(m) = stage.of_frame(f.user_header()) else {
                        continue;
                    };
                    live = Some(f);
                    m
                }
                Ok(None) => continue,
                Err(e) => {
                    tracing::warn!(error = ?e, "cloud not received");
                    continue;
                }
            },
        };
        if !stage.wants(&msg) {
            continue;
        }
        let start_ns = monotonic_ns();
        let c = msg.cycle_id();
        last_cycle = c;
        let span = tracing::info_span!("cycle", cycle_id = c, stage = S::NAME);
        let _g = span.enter();
        let frame = if let Some(f) = &live {
            Some(Frame::Live(f))
        } else if S::KEPT_FRAMES > 0 {
            match &newest {
                Some(f) if f.user_header().cycle_id == c => Some(Frame::Live(f)),
                _ => kept
                    .iter()
                    .find(|(id, _)| *id == c)
                    .map(|(_, k)| Frame::Kept(k)),
            }
        } else {
            held.for_cycle(&clouds, c).map(Frame::Live)
        };
        let side_msg = sides.iter().find(|m| m.cycle_id() == c).copied();
        let out = if start_ns.saturating_sub(msg.capture_ns()) > stage.budget_ns() {
            tracing::warn!(
                age_ms = (start_ns - msg.capture_ns()) / 1_000_000,
                "input older than the stage's budget; shed"
            );
            stage.refuse(&msg, None, start_ns)
        } else {
            let part = msg.part().as_str().to_string();
            match parts.get(&part, |p| stage.prepare(p)) {
                Ok(p) => stage.answer(&msg, side_msg.as_ref(), frame, p, start_ns),
                Err(why) => {
                    let why = why.to_string();
                    stage.refuse(&msg, Some(&why), start_ns)
                }
            }
        };
        if let Err(e) = output.send_copy(out) {
            tracing::warn!(error = ?e, "output not sent");
        }
        done += 1;
    }
    tracing::info!(stage = S::NAME, cycles = done, "stage stopped");
    Ok(done)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    #[test]
    fn a_part_is_prepared_once_and_its_error_kept() {
        let mut c: PartCache<u32> = PartCache::default();
        let mut calls = 0;
        for _ in 0..3 {
            let v = c
                .get("wedge", |_| {
                    calls += 1;
                    Ok(7)
                })
                .map(|v| *v);
            assert_eq!(v, Ok(7));
        }
        assert_eq!(calls, 1);
        for _ in 0..2 {
            let e = c.get("sprocket", |p| Err(format!("unknown part '{p}'")));
            assert_eq!(e.err(), Some("unknown part 'sprocket'"));
        }
        *c.get("wedge", |_| Ok(0)).unwrap() += 1;
        assert_eq!(c.get("wedge", |_| Ok(0)).map(|v| *v), Ok(8));
    }
}
