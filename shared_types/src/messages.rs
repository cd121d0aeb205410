use core::mem::{align_of, size_of};
use iceoryx2::prelude::ZeroCopySend;

/// Compile-time layout check: another language attaches by size and alignment, so a change here
/// is a wire-format change and must be deliberate (update `docs/services.md` too).
macro_rules! layout {
    ($t:ty, $size:expr, $align:expr) => {
        const _: () = assert!(
            size_of::<$t>() == $size,
            concat!("size of ", stringify!($t))
        );
        const _: () = assert!(
            align_of::<$t>() == $align,
            concat!("align of ", stringify!($t))
        );
    };
}

/// A NUL-padded UTF-8 name of at most 32 bytes (part names, stage names).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("pickcell::Name32")]
pub struct Name32 {
    /// UTF-8 bytes, NUL-padded.
    pub bytes: [u8; 32],
}
layout!(Name32, 32, 1);

/// A NUL-padded UTF-8 text of at most 256 bytes (paths, messages for people).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, ZeroCopySend)]
#[type_name("pickcell::Text256")]
pub struct Text256 {
    /// UTF-8 bytes, NUL-padded.
    pub bytes: [u8; 256],
}
layout!(Text256, 256, 1);

impl Default for Text256 {
    fn default() -> Self {
        Self { bytes: [0; 256] }
    }
}

macro_rules! fixed_text {
    ($t:ident, $n:expr) => {
        impl $t {
            /// Builds the value from `s`, cut at a character boundary if longer than the field.
            pub fn new(s: &str) -> Self {
                let mut bytes = [0u8; $n];
                let mut end = s.len().min($n);
                while !s.is_char_boundary(end) {
                    end -= 1;
                }
                bytes[..end].copy_from_slice(&s.as_bytes()[..end]);
                Self { bytes }
            }
            /// The text up to the first NUL; invalid UTF-8 (from a foreign writer) reads as `"?"`.
            pub fn as_str(&self) -> &str {
                let end = self.bytes.iter().position(|&b| b == 0).unwrap_or($n);
                core::str::from_utf8(&self.bytes[..end]).unwrap_or("?")
            }
        }
    };
}
fixed_text!(Name32, 32);
fixed_text!(Text256, 256);

/// One point of a cloud, in the base frame, metres. A pixel with no return is all-NaN.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::PointXyz")]
pub struct PointXyz {
    /// x in metres.
    pub x: f32,
    /// y in metres.
    pub y: f32,
    /// z in metres.
    pub z: f32,
}
layout!(PointXyz, 12, 4);

impl PointXyz {
    /// The "no return" point.
    pub const NAN: PointXyz = PointXyz {
        x: f32::NAN,
        y: f32::NAN,
        z: f32::NAN,
    };
    /// True if all three coordinates are finite.
    pub fn is_valid(&self) -> bool {
        self.x.is_finite() && self.y.is_finite() && self.z.is_finite()
    }
}

impl Default for PointXyz {
    fn default() -> Self {
        Self::NAN
    }
}

/// Pinhole intrinsics of an organised cloud, pixels.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("pickcell::Intrinsics")]
pub struct Intrinsics {
    /// Focal length along the image x axis, pixels.
    pub fx: f64,
    /// Focal length along the image y axis, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}
layout!(Intrinsics, 32, 8);

/// Where a cloud came from.
pub mod cloud_source {
    /// The simulated depth camera.
    pub const SIMULATED: u32 = 1;
    /// Recorded clouds replayed from files.
    pub const REPLAY: u32 = 2;
}

/// User header of the cloud service; the payload is `[PointXyz]` of `width × height` points,
/// row-major (index `v * width + u`), in the base frame.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::CloudHeader")]
pub struct CloudHeader {
    /// Cycle this frame starts.
    pub cycle_id: u64,
    /// CLOCK_MONOTONIC time of exposure, ns.
    pub capture_ns: u64,
    /// CLOCK_MONOTONIC time the ingest stage published the frame, ns.
    pub publish_ns: u64,
    /// Image width, pixels (the point count for an unorganised cloud).
    pub width: u32,
    /// Image height, pixels (1 for an unorganised cloud).
    pub height: u32,
    /// Number of points with a return (finite coordinates).
    pub valid_points: u32,
    /// One of [`cloud_source`].
    pub source: u32,
    /// Pinhole intrinsics (zero for an unorganised cloud).
    pub intrinsics: Intrinsics,
    /// Camera pose: maps camera coordinates (x right, y down, z forward) into the base frame.
    pub base_from_camera: [f64; 16],
    /// The part type this cycle looks for (from the capture trigger; empty if none).
    pub part: Name32,
}
layout!(CloudHeader, 232, 8);

impl Default for CloudHeader {
    fn default() -> Self {
        Self {
            cycle_id: 0,
            capture_ns: 0,
            publish_ns: 0,
            width: 0,
            height: 0,
            valid_points: 0,
            source: 0,
            intrinsics: Intrinsics::default(),
            base_from_camera: crate::IDENTITY_4X4,
            part: Name32::default(),
        }
    }
}

/// Provenance of every derived message.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("pickcell::StageStamp")]
pub struct StageStamp {
    /// Cycle the input frame started.
    pub cycle_id: u64,
    /// Capture time of that frame, ns.
    pub capture_ns: u64,
    /// When this stage started work on it, ns.
    pub start_ns: u64,
    /// When this stage finished, ns.
    pub end_ns: u64,
}
layout!(StageStamp, 32, 8);

/// One detected instance of a part.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::Detection")]
pub struct Detection {
    /// Part pose in the base frame.
    pub base_from_part: [f64; 16],
    /// Mean nearest-neighbour distance from the filtered model to the scene, metres (§4.1, ρ).
    pub rho_m: f64,
    /// Fraction of model points removed by the visibility filter, 0..1.
    pub filtered_fraction: f64,
    /// 1-σ position uncertainty, metres.
    pub sigma_position_m: f64,
    /// 1-σ orientation uncertainty, radians.
    pub sigma_rotation_rad: f64,
    /// Docking candidates evaluated for this instance.
    pub candidates_tried: u32,
    /// Bits of [`detection_flags`].
    pub flags: u32,
}
layout!(Detection, 168, 8);

/// Bits of `Detection::flags`.
pub mod detection_flags {
    /// Refined from a person's pose (an answered intervention) and still within
    /// 10 mm / 10° of it: the person's answer is evidence the gate weighs as a prior.
    pub const OPERATOR_CONFIRMED: u32 = 1;
}

impl Default for Detection {
    fn default() -> Self {
        Self {
            base_from_part: crate::IDENTITY_4X4,
            rho_m: 0.0,
            filtered_fraction: 0.0,
            sigma_position_m: 0.0,
            sigma_rotation_rad: 0.0,
            candidates_tried: 0,
            flags: 0,
        }
    }
}

/// Maximum instances in one [`DetectionSet`].
pub const MAX_DETECTIONS: usize = 8;

/// Why a stage produced no result (shared by detections, verdicts and plans).
pub mod reason {
    /// A result was produced.
    pub const NONE: u32 = 0;
    /// The cloud had no valid points.
    pub const EMPTY_CLOUD: u32 = 1;
    /// The geometry gave no usable features (planes/edges).
    pub const NO_FEATURES: u32 = 2;
    /// No candidate matched well enough.
    pub const NO_MATCH: u32 = 3;
    /// The input was older than the stage budget allows and was shed.
    pub const SHED_STALE: u32 = 4;
    /// The part type is unknown to this stage.
    pub const UNKNOWN_PART: u32 = 5;
    /// Signature dissimilarity outside μ ± kσ.
    pub const DISSIMILARITY: u32 = 6;
    /// Too much of the model was filtered out (occlusion).
    pub const OCCLUDED: u32 = 7;
    /// No plan reached the required success probability.
    pub const NO_PLAN: u32 = 8;
    /// The part has no calibration file.
    pub const NOT_CALIBRATED: u32 = 9;
    /// The gate's probability that the match is right is below the accept level.
    pub const LOW_PROBABILITY: u32 = 10;

    /// The code's name as the journal and the logs write it ("" for [`NONE`]).
    pub fn name(r: u32) -> &'static str {
        match r {
            NONE => "",
            EMPTY_CLOUD => "empty-cloud",
            NO_FEATURES => "no-features",
            NO_MATCH => "no-match",
            SHED_STALE => "shed-stale",
            UNKNOWN_PART => "unknown-part",
            DISSIMILARITY => "dissimilarity",
            OCCLUDED => "occluded",
            NO_PLAN => "no-plan",
            NOT_CALIBRATED => "not-calibrated",
            LOW_PROBABILITY => "low-probability",
            _ => "other",
        }
    }
}

/// The matcher's output for one cycle.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::DetectionSet")]
pub struct DetectionSet {
    /// Provenance.
    pub stamp: StageStamp,
    /// Part type searched for.
    pub part: Name32,
    /// Valid entries in `detections`, best first.
    pub count: u32,
    /// One of [`reason`] when `count == 0`.
    pub reason: u32,
    /// Instances, best (lowest ρ) first.
    pub detections: [Detection; MAX_DETECTIONS],
}
layout!(DetectionSet, 32 + 32 + 8 + 168 * 8, 8);

impl Default for DetectionSet {
    fn default() -> Self {
        Self {
            stamp: StageStamp::default(),
            part: Name32::default(),
            count: 0,
            reason: reason::NONE,
            detections: [Detection::default(); MAX_DETECTIONS],
        }
    }
}

/// Gate verdict codes.
pub mod verdict {
    /// The match is trusted; the planner may use it.
    pub const ACCEPT: u32 = 1;
    /// The match is not trusted (see `reason`).
    pub const LOW_CONFIDENCE: u32 = 2;
}

/// The gate's output for one detection.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::Verdict")]
pub struct Verdict {
    /// Provenance.
    pub stamp: StageStamp,
    /// Part type.
    pub part: Name32,
    /// One of [`verdict`].
    pub verdict: u32,
    /// One of [`reason`].
    pub reason: u32,
    /// The detection being judged: the best accepted one of the cycle, else the best one
    /// (zeroed when the matcher found nothing).
    pub detection: Detection,
    /// Signature dissimilarity to the ideal (§4.2).
    pub dissimilarity: f64,
    /// 1-σ position uncertainty for the planner (calibrated σ_p, or the detection's own if
    /// larger), metres.
    pub sigma_position_m: f64,
    /// 1-σ orientation uncertainty for the planner, radians.
    pub sigma_rotation_rad: f64,
    /// Detections judged this cycle.
    pub judged: u32,
    /// Of those, accepted.
    pub accepted: u32,
    /// The gate's probability that the detection is right, 0..1 (the supervisor accepts at
    /// `gate.accept-probability` and above).
    pub probability: f64,
    /// Bit i set: detection i of the cycle's `DetectionSet` was accepted (the planner may plan
    /// for any of them).
    pub accepted_mask: u32,
    /// Reserved, zero.
    pub reserved: u32,
}
layout!(Verdict, 32 + 32 + 8 + 168 + 8 + 16 + 8 + 8 + 8, 8);

/// Maximum waypoints in a [`Plan`].
pub const MAX_WAYPOINTS: usize = 64;

/// Singulation phases of a waypoint (§5).
pub mod phase {
    /// Approach from the safe height to pre-grasp.
    pub const APPROACH: u32 = 1;
    /// Closing the fingers.
    pub const GRASP: u32 = 2;
    /// Lifting the part out of the bin.
    pub const EXTRACTION: u32 = 3;
    /// Moving to the destination and placing.
    pub const TRANSFER: u32 = 4;
}

/// One timed Cartesian waypoint of the tool.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::Waypoint")]
pub struct Waypoint {
    /// Tool pose in the base frame.
    pub base_from_tool: [f64; 16],
    /// Time from trajectory start, seconds.
    pub t_s: f64,
    /// Commanded finger opening, metres.
    pub gripper_width_m: f64,
    /// One of [`phase`].
    pub phase: u32,
    /// Reserved, zero.
    pub reserved: u32,
}
layout!(Waypoint, 128 + 8 + 8 + 8, 8);

impl Default for Waypoint {
    fn default() -> Self {
        Self {
            base_from_tool: crate::IDENTITY_4X4,
            t_s: 0.0,
            gripper_width_m: 0.0,
            phase: 0,
            reserved: 0,
        }
    }
}

/// A singulation plan from a planner process.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::Plan")]
pub struct Plan {
    /// Provenance.
    pub stamp: StageStamp,
    /// Part type.
    pub part: Name32,
    /// Which planner process made it.
    pub planner_id: u32,
    /// `reason::NONE` for a usable plan, else e.g. `reason::NO_PLAN`.
    pub reason: u32,
    /// Planner generation (hot-swap); the supervisor releases only the active generation.
    pub generation: u64,
    /// Estimated failure probability P_f = m / n.
    pub p_fail: f64,
    /// Monte-Carlo trials run.
    pub trials: u32,
    /// Candidate plans evaluated.
    pub plans_evaluated: u32,
    /// Position σ used, metres.
    pub sigma_position_m: f64,
    /// Orientation σ used, radians.
    pub sigma_rotation_rad: f64,
    /// Valid entries in `waypoints`.
    pub waypoint_count: u32,
    /// Index of the detection (in the cycle's `DetectionSet`) the plan picks.
    pub detection: u32,
    /// Waypoints in time order.
    pub waypoints: [Waypoint; MAX_WAYPOINTS],
    /// The part's estimated pose the plan was made for (the detection's), base frame,
    /// row-major 4 × 4, metres.
    pub base_from_part: [f64; 16],
}
layout!(
    Plan,
    32 + 32 + 8 + 8 + 8 + 8 + 16 + 8 + 152 * MAX_WAYPOINTS + 128,
    8
);

/// The supervisor's permission for the arm to execute one plan.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("pickcell::Release")]
pub struct Release {
    /// Cycle of the released plan.
    pub cycle_id: u64,
    /// Capture time of that cycle's frame, ns.
    pub capture_ns: u64,
    /// When the supervisor released it, ns.
    pub release_ns: u64,
    /// Planner generation of the plan.
    pub generation: u64,
    /// Planner id of the plan.
    pub planner_id: u32,
    /// Reserved, zero.
    pub reserved: u32,
}
layout!(Release, 40, 8);

/// Arm command kinds.
pub mod arm_command {
    /// Execute the plan named by the release.
    pub const EXECUTE: u32 = 1;
    /// Re-pile the bin (randomize-bin action).
    pub const RANDOMIZE: u32 = 2;
    /// Stop now and hold position.
    pub const HALT: u32 = 3;
    /// Go to the home posture.
    pub const HOME: u32 = 4;
}

/// A command to the arm stage (the supervisor is its only publisher).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("pickcell::ArmCommand")]
pub struct ArmCommand {
    /// One of [`arm_command`].
    pub kind: u32,
    /// Fine-positioning strategy index (0 = coarse only).
    pub strategy: u32,
    /// Cycle the command belongs to.
    pub cycle_id: u64,
    /// The release being executed (for `EXECUTE`).
    pub release: Release,
    /// Destination pose of the part in the base frame (for `EXECUTE`): where the part's frame
    /// should end up, resting on the destination surface.
    pub base_from_destination: [f64; 16],
    /// The cell's estimate of the part's pose in the bin, the one the plan was made for (the arm
    /// computes the drop-off pose of the tool from it).
    pub base_from_part_estimate: [f64; 16],
    /// Position uncertainty (1 σ) of the grasped part, metres: sizes the drop-off offset and the
    /// release clearance of fine positioning.
    pub sigma_position_m: f64,
    /// Orientation uncertainty (1 σ) of the grasped part, radians.
    pub sigma_rotation_rad: f64,
}
layout!(ArmCommand, 8 + 8 + 40 + 128 + 128 + 16, 8);

/// Arm states.
pub mod arm_state {
    /// Not moving, ready for a command.
    pub const IDLE: u32 = 1;
    /// Following a trajectory.
    pub const MOVING: u32 = 2;
    /// Stopped by a halt or a fault.
    pub const HALTED: u32 = 3;
    /// Faulted; needs a person.
    pub const FAULT: u32 = 4;
}

/// Periodic arm status, published by the arm stage's control loop.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::ArmStatus")]
pub struct ArmStatus {
    /// When the state was read, ns.
    pub t_ns: u64,
    /// Cycle being executed (0 when idle).
    pub cycle_id: u64,
    /// Tool pose in the base frame.
    pub base_from_tool: [f64; 16],
    /// Finger opening, metres.
    pub gripper_width_m: f64,
    /// Fraction of the current trajectory done, 0..1.
    pub progress: f64,
    /// Control-loop period p99 since the arm stage started, ns.
    pub period_p99_ns: u64,
    /// Control-loop jitter (|period − nominal|) p99 since the arm stage started, ns.
    pub jitter_p99_ns: u64,
    /// Overruns since the arm stage started.
    pub overruns: u64,
    /// One of [`arm_state`].
    pub state: u32,
    /// Reserved, zero.
    pub reserved: u32,
}
layout!(ArmStatus, 16 + 128 + 16 + 24 + 8, 8);

/// Pick outcome codes, decided by the simulator (or the real cell's sensors).
pub mod outcome {
    /// The part was singulated and placed.
    pub const SUCCESS: u32 = 1;
    /// Collision during approach.
    pub const FAIL_APPROACH: u32 = 2;
    /// The grasp did not hold the part.
    pub const FAIL_GRASP: u32 = 3;
    /// Collision or tangle during extraction.
    pub const FAIL_EXTRACTION: u32 = 4;
    /// The bin was re-piled.
    pub const RANDOMIZED: u32 = 5;
    /// The command was refused or aborted.
    pub const ABORTED: u32 = 6;
}

/// The result of one arm command.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("pickcell::PickOutcome")]
pub struct PickOutcome {
    /// Provenance (start/end of execution).
    pub stamp: StageStamp,
    /// One of [`outcome`].
    pub outcome: u32,
    /// Fine-positioning strategy used.
    pub strategy: u32,
    /// Placement position error, metres.
    pub placement_error_m: f64,
    /// Placement orientation error, radians.
    pub placement_error_rad: f64,
    /// Version of the simulated world after the command (0 on real hardware); the capture that
    /// follows sees this world.
    pub world_version: u64,
    /// Phase of the plan where a failed pick failed (`phase`), 0 otherwise.
    pub failed_phase: u32,
    /// Waypoint index where it failed, or the number of waypoints executed.
    pub waypoint: u32,
}
layout!(PickOutcome, 32 + 8 + 16 + 16, 8);

/// Hint sources of a [`PoseHint`].
pub mod hint_source {
    /// A person (or the simulated operator) answered an intervention request.
    pub const OPERATOR: u32 = 1;
}

/// A pose for the matcher to refine instead of searching (§7: the operator's answer, refined by
/// the matcher and re-checked by the gate). Supervisor → matcher, sent before the capture
/// trigger of the cycle it is for.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::PoseHint")]
pub struct PoseHint {
    /// Cycle whose frame the hint is for.
    pub cycle_id: u64,
    /// Part type.
    pub part: Name32,
    /// One of [`hint_source`].
    pub source: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// The pose to start from, base frame.
    pub base_from_part: [f64; 16],
}
layout!(PoseHint, 8 + 32 + 8 + 128, 8);

/// Stage kinds, for heartbeats and reports.
pub mod stage {
    /// Camera ingest.
    pub const INGEST: u32 = 1;
    /// Part matcher.
    pub const MATCHER: u32 = 2;
    /// Confidence gate.
    pub const GATE: u32 = 3;
    /// Singulation planner.
    pub const PLANNER: u32 = 4;
    /// Arm control.
    pub const ARM: u32 = 5;
    /// The supervisor itself.
    pub const SUPERVISOR: u32 = 6;
    /// The (simulated) operator answering interventions; not a pipeline stage, so it has no
    /// slot in per-stage tables.
    pub const OPERATOR: u32 = 7;
    /// Number of stage kinds + 1 (array size for per-stage tables indexed by kind).
    pub const COUNT: usize = 7;
}

/// Liveness signal every stage publishes periodically.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("pickcell::Heartbeat")]
pub struct Heartbeat {
    /// When sent, ns.
    pub t_ns: u64,
    /// Sequence number, from 0 per process.
    pub seq: u64,
    /// Last cycle this stage worked on.
    pub last_cycle_id: u64,
    /// One of [`stage`].
    pub stage: u32,
    /// OS process id.
    pub pid: u32,
    /// Stage name (e.g. "planner-b" for a swapped-in planner).
    pub name: Name32,
}
layout!(Heartbeat, 24 + 8 + 32, 8);

/// A request to the ingest stage to capture one frame (order mode).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("pickcell::CaptureTrigger")]
pub struct CaptureTrigger {
    /// Cycle id the frame must carry.
    pub cycle_id: u64,
    /// When the trigger was sent, ns.
    pub trigger_ns: u64,
    /// The part type the cycle looks for.
    pub part: Name32,
}
layout!(CaptureTrigger, 48, 8);

/// Cycle decisions recorded in a [`CycleReport`].
pub mod decision {
    /// Frame captured, nothing decided yet (stream mode ends here when only ingest runs).
    pub const CAPTURED: u32 = 1;
    /// A plan was released to the arm.
    pub const RELEASED: u32 = 2;
    /// Low confidence: human intervention requested.
    pub const INTERVENTION: u32 = 3;
    /// No plan, low σ: randomize the bin.
    pub const RANDOMIZE: u32 = 4;
    /// The cycle missed its deadline.
    pub const DEADLINE_MISSED: u32 = 5;
    /// The gate trusted a detection (the cycle ends here while no planner runs).
    pub const ACCEPTED: u32 = 6;
    /// The gate trusted no detection (the cycle ends here while no intervention path runs).
    pub const LOW_CONFIDENCE: u32 = 7;
    /// A stage answered a newer cycle without answering this one (`late_stage` names it).
    pub const SHED: u32 = 8;
    /// A stage died with the cycle in flight (`late_stage` names it; 0: another process).
    pub const STAGE_LOST: u32 = 9;
}

/// The supervisor's summary of one cycle.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Eq, Default, ZeroCopySend)]
#[type_name("pickcell::CycleReport")]
pub struct CycleReport {
    /// Cycle id.
    pub cycle_id: u64,
    /// Capture time, ns.
    pub capture_ns: u64,
    /// Stage end times indexed by [`stage`] kind (0 = not reached), ns.
    pub stage_end_ns: [u64; stage::COUNT],
    /// When each stage took the cycle's input, by [`stage`] kind (0 = not reached), ns: the
    /// time from the previous stage's end to this is hand-off and waiting, from this to the
    /// stage's end its work (the ingest's start is the exposure).
    pub stage_start_ns: [u64; stage::COUNT],
    /// Release time (0 = not released), ns.
    pub release_ns: u64,
    /// One of [`decision`].
    pub decision: u32,
    /// Stage kind that caused a missed deadline (0 = none).
    pub late_stage: u32,
    /// The planner generation whose plan this cycle could release (the active one when it
    /// opened).
    pub planner_generation: u64,
}
layout!(CycleReport, 16 + 16 * stage::COUNT + 8 + 8 + 8, 8);

/// A request for a person (or the simulated operator) to locate a part (§7).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::InterventionRequest")]
pub struct InterventionRequest {
    /// Cycle that needs help.
    pub cycle_id: u64,
    /// Capture time of its frame, ns.
    pub capture_ns: u64,
    /// Part to locate.
    pub part: Name32,
    /// One of [`reason`]: why the cell asks.
    pub reason: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Path of the rendered scene image (PNG).
    pub image_path: Text256,
    /// Path of the saved cloud (PLY) the answer refers to.
    pub cloud_path: Text256,
    /// Path of the part's mesh.
    pub model_path: Text256,
    /// The cell's best guess, for the operator to correct.
    pub base_from_part_guess: [f64; 16],
    /// When the supervisor sent the request, CLOCK_MONOTONIC ns (an operator station on the
    /// same host measures request → page from it).
    pub request_ns: u64,
}
layout!(InterventionRequest, 16 + 32 + 8 + 256 * 3 + 128 + 8, 8);

/// The operator's answer.
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, ZeroCopySend)]
#[type_name("pickcell::InterventionAnswer")]
pub struct InterventionAnswer {
    /// Cycle answered.
    pub cycle_id: u64,
    /// 1 if the operator located the part, 0 if not.
    pub found: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Operator's pose of the part (to be refined by the matcher and re-gated).
    pub base_from_part: [f64; 16],
    /// Who answered.
    pub operator: Name32,
}
layout!(InterventionAnswer, 16 + 128 + 32, 8);

/// Control request kinds.
pub mod control {
    /// Report the cell's status.
    pub const STATUS: u32 = 1;
    /// Submit the order file named in `argument`.
    pub const SUBMIT_ORDER: u32 = 2;
    /// Start a planner swap; `argument` holds lines `exe=PATH`, `config=FILE`, `set=KEY=VALUE`
    /// (each optional, `set` repeatable), or the single line `rollback`. The response's
    /// `swap_generation` is the generation it will become.
    pub const SWAP_PLANNER: u32 = 3;
    /// Stop the cell cleanly.
    pub const SHUTDOWN: u32 = 4;
    /// The state of the swap to the generation in `argument` (decimal) as `swap_state`, with
    /// its reasons in `message`.
    pub const SWAP_STATUS: u32 = 5;
}

/// The state of a planner swap ([`ControlResponse::swap_state`]).
pub mod swap_state {
    /// No swap asked for (or an unknown generation).
    pub const NONE: u32 = 0;
    /// The new planner runs in shadow: its plans are checked, not released.
    pub const SHADOW: u32 = 1;
    /// The new planner is active; the old one finishes the cycles opened before the swap.
    pub const DRAINING: u32 = 2;
    /// The new planner is active and the old one was told to exit.
    pub const DONE: u32 = 3;
    /// The swap was aborted; the old planner stays active (`message` says why).
    pub const ABORTED: u32 = 4;
}

/// A request to the running daemon (request-response).
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("pickcell::ControlRequest")]
pub struct ControlRequest {
    /// One of [`control`].
    pub kind: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Kind-specific argument (e.g. a path).
    pub argument: Text256,
}
layout!(ControlRequest, 8 + 256, 4);

/// The daemon's answer to a [`ControlRequest`].
#[repr(C)]
#[derive(Debug, Clone, Copy, PartialEq, Default, ZeroCopySend)]
#[type_name("pickcell::ControlResponse")]
pub struct ControlResponse {
    /// 0 = done, otherwise an error (see `message`).
    pub code: u32,
    /// Cell mode: 1 = order, 2 = stream.
    pub mode: u32,
    /// Last completed cycle.
    pub last_cycle_id: u64,
    /// Active planner generation.
    pub planner_generation: u64,
    /// Parts delivered in the current order.
    pub parts_done: u32,
    /// Parts in the current order.
    pub parts_total: u32,
    /// Generation of the latest planner swap (0: none).
    pub swap_generation: u64,
    /// Its state ([`swap_state`]).
    pub swap_state: u32,
    /// Reserved, zero.
    pub reserved: u32,
    /// Human-readable status or error.
    pub message: Text256,
}
layout!(ControlResponse, 8 + 16 + 8 + 16 + 256, 8);

macro_rules! zeroed_default {
    ($($t:ty),*) => {$(
        impl Default for $t {
            fn default() -> Self {
                // SAFETY: every field is an integer, a float or an array of them; all-zero bytes
                // are a valid value of each.
                unsafe { core::mem::zeroed() }
            }
        }
    )*};
}
zeroed_default!(
    PoseHint,
    Plan,
    ArmStatus,
    InterventionRequest,
    InterventionAnswer,
    Verdict
);
