//! The wire layout of every message, as a document for clients in other languages
//! (`docs/services.md` is this module's output; a test keeps the two equal).

use shared_types::catalogue::{self, Pattern};
use shared_types::*;
use std::fmt::Write;

/// One field of a message.
pub struct Field {
    /// Field name.
    pub name: &'static str,
    /// Byte offset.
    pub offset: usize,
    /// Size in bytes.
    pub size: usize,
    /// Type, C-like (`u64`, `f64[16]`, `pickcell::Detection[8]`).
    pub ty: &'static str,
    /// Unit or meaning.
    pub unit: &'static str,
}

/// One message type.
pub struct Message {
    /// iceoryx2 type name.
    pub type_name: &'static str,
    /// Size in bytes.
    pub size: usize,
    /// Alignment in bytes.
    pub align: usize,
    /// Fields in memory order.
    pub fields: Vec<Field>,
}

macro_rules! message {
    ($t:ty, $tn:expr, [$($f:ident : $ty:expr, $unit:expr);* $(;)?]) => {{
        let v = <$t>::default();
        Message {
            type_name: $tn,
            size: core::mem::size_of::<$t>(),
            align: core::mem::align_of::<$t>(),
            fields: vec![$(Field {
                name: stringify!($f),
                offset: core::mem::offset_of!($t, $f),
                size: core::mem::size_of_val(&v.$f),
                ty: $ty,
                unit: $unit,
            }),*],
        }
    }};
}

/// Every message type, with its fields.
pub fn messages() -> Vec<Message> {
    vec![
        message!(PointXyz, "pickcell::PointXyz", [x: "f32", "m, base frame; NaN = no return"; y: "f32", "m"; z: "f32", "m"]),
        message!(Intrinsics, "pickcell::Intrinsics", [fx: "f64", "px"; fy: "f64", "px"; cx: "f64", "px"; cy: "f64", "px"]),
        message!(CloudHeader, "pickcell::CloudHeader", [
            cycle_id: "u64", "cycle this frame starts"; capture_ns: "u64", "CLOCK_MONOTONIC ns, exposure";
            publish_ns: "u64", "CLOCK_MONOTONIC ns, just before send"; width: "u32", "px (point count if unorganised)";
            height: "u32", "px (1 if unorganised)"; valid_points: "u32", "finite points"; source: "u32", "1 = simulated, 2 = replay";
            intrinsics: "pickcell::Intrinsics", "pinhole, px"; base_from_camera: "f64[16]", "row-major 4x4, m";
            part: "u8[32]", "part type sought, UTF-8, NUL-padded"]),
        message!(StageStamp, "pickcell::StageStamp", [cycle_id: "u64", ""; capture_ns: "u64", "ns"; start_ns: "u64", "ns"; end_ns: "u64", "ns"]),
        message!(Detection, "pickcell::Detection", [base_from_part: "f64[16]", "row-major 4x4, m"; rho_m: "f64", "m";
            filtered_fraction: "f64", "0..1"; sigma_position_m: "f64", "m"; sigma_rotation_rad: "f64", "rad";
            candidates_tried: "u32", ""; flags: "u32", "bit 0: refined from a person's pose and within 10 mm / 10° of it"]),
        message!(DetectionSet, "pickcell::DetectionSet", [stamp: "pickcell::StageStamp", ""; part: "u8[32]", "UTF-8, NUL-padded";
            count: "u32", "valid detections"; reason: "u32", "reason code when count = 0"; detections: "pickcell::Detection[8]", "best first"]),
        message!(Verdict, "pickcell::Verdict", [stamp: "pickcell::StageStamp", ""; part: "u8[32]", "UTF-8"; verdict: "u32", "1 accept, 2 low confidence";
            reason: "u32", "reason code"; detection: "pickcell::Detection", "the most likely right"; dissimilarity: "f64", "signature dissimilarity";
            sigma_position_m: "f64", "m, for the planner"; sigma_rotation_rad: "f64", "rad, for the planner"; judged: "u32", "detections judged"; accepted: "u32", "of those accepted";
            probability: "f64", "P(match right), 0..1"; accepted_mask: "u32", "bit i: detection i accepted"; reserved: "u32", "0"]),
        message!(Waypoint, "pickcell::Waypoint", [base_from_tool: "f64[16]", "row-major 4x4, m"; t_s: "f64", "s from start";
            gripper_width_m: "f64", "m"; phase: "u32", "1 approach, 2 grasp, 3 extraction, 4 transfer"; reserved: "u32", "0"]),
        message!(Plan, "pickcell::Plan", [stamp: "pickcell::StageStamp", ""; part: "u8[32]", "UTF-8"; planner_id: "u32", "";
            reason: "u32", "0 = plan, 8 = no plan"; generation: "u64", "planner generation"; p_fail: "f64", "P_f = m / n";
            trials: "u32", "Monte-Carlo trials"; plans_evaluated: "u32", ""; sigma_position_m: "f64", "m"; sigma_rotation_rad: "f64", "rad";
            waypoint_count: "u32", ""; detection: "u32", "index in the cycle's DetectionSet"; waypoints: "pickcell::Waypoint[64]", "";
            base_from_part: "f64[16]", "the estimate planned for, row-major 4x4, m"]),
        message!(Release, "pickcell::Release", [cycle_id: "u64", ""; capture_ns: "u64", "ns"; release_ns: "u64", "ns";
            generation: "u64", ""; planner_id: "u32", ""; reserved: "u32", "0"]),
        message!(ArmCommand, "pickcell::ArmCommand", [kind: "u32", "1 execute, 2 randomize, 3 halt, 4 home"; strategy: "u32", "fine-positioning strategy";
            cycle_id: "u64", ""; release: "pickcell::Release", ""; base_from_destination: "f64[16]", "row-major 4x4, m";
            base_from_part_estimate: "f64[16]", "row-major 4x4, m"; sigma_position_m: "f64", "m"; sigma_rotation_rad: "f64", "rad"]),
        message!(ArmStatus, "pickcell::ArmStatus", [t_ns: "u64", "ns"; cycle_id: "u64", ""; base_from_tool: "f64[16]", "row-major 4x4, m";
            gripper_width_m: "f64", "m"; progress: "f64", "0..1"; period_p99_ns: "u64", "ns"; jitter_p99_ns: "u64", "ns";
            overruns: "u64", ""; state: "u32", "1 idle, 2 moving, 3 halted, 4 fault"; reserved: "u32", "0"]),
        message!(PickOutcome, "pickcell::PickOutcome", [stamp: "pickcell::StageStamp", ""; outcome: "u32", "outcome code"; strategy: "u32", "";
            placement_error_m: "f64", "m"; placement_error_rad: "f64", "rad"; world_version: "u64", "simulated world after the command";
            failed_phase: "u32", "phase code, 0 = none"; waypoint: "u32", "index reached"]),
        message!(PoseHint, "pickcell::PoseHint", [cycle_id: "u64", ""; part: "u8[32]", "UTF-8"; source: "u32", "1 operator";
            reserved: "u32", "0"; base_from_part: "f64[16]", "row-major 4x4, m"]),
        message!(Heartbeat, "pickcell::Heartbeat", [t_ns: "u64", "ns"; seq: "u64", ""; last_cycle_id: "u64", ""; stage: "u32", "stage kind";
            pid: "u32", "OS pid"; name: "u8[32]", "UTF-8"]),
        message!(CaptureTrigger, "pickcell::CaptureTrigger", [cycle_id: "u64", "id the frame must carry"; trigger_ns: "u64", "ns";
            part: "u8[32]", "part type sought, UTF-8"]),
        message!(CycleReport, "pickcell::CycleReport", [cycle_id: "u64", ""; capture_ns: "u64", "ns"; stage_end_ns: "u64[7]", "ns, by stage kind";
            stage_start_ns: "u64[7]", "ns, by stage kind: input taken";
            release_ns: "u64", "ns"; decision: "u32", "decision code"; late_stage: "u32", "stage kind, 0 = none";
            planner_generation: "u64", "generation whose plan it could release"]),
        message!(InterventionRequest, "pickcell::InterventionRequest", [cycle_id: "u64", ""; capture_ns: "u64", "ns"; part: "u8[32]", "UTF-8";
            reason: "u32", ""; reserved: "u32", "0"; image_path: "u8[256]", "PNG path"; cloud_path: "u8[256]", "PLY path";
            model_path: "u8[256]", "mesh path"; base_from_part_guess: "f64[16]", "row-major 4x4, m";
            request_ns: "u64", "CLOCK_MONOTONIC ns, when sent"]),
        message!(InterventionAnswer, "pickcell::InterventionAnswer", [cycle_id: "u64", ""; found: "u32", "1 found"; reserved: "u32", "0";
            base_from_part: "f64[16]", "row-major 4x4, m"; operator: "u8[32]", "UTF-8"]),
        message!(ControlRequest, "pickcell::ControlRequest", [kind: "u32", "1 status, 2 submit order, 3 swap planner, 4 shutdown";
            reserved: "u32", "0"; argument: "u8[256]", "UTF-8"]),
        message!(ControlResponse, "pickcell::ControlResponse", [code: "u32", "0 = ok"; mode: "u32", "1 order, 2 stream";
            last_cycle_id: "u64", ""; planner_generation: "u64", ""; parts_done: "u32", ""; parts_total: "u32", "";
            swap_generation: "u64", "latest planner swap"; swap_state: "u32", "0 none, 1 shadow, 2 draining, 3 done, 4 aborted"; reserved: "u32", "0"; message: "u8[256]", "UTF-8"]),
    ]
}

/// `docs/services.md`.
pub fn services_markdown() -> String {
    let mut s = String::new();
    let _ = writeln!(s, "# pickcell services and message layouts\n");
    let _ = writeln!(
        s,
        "Generated by `pickcell services` from `shared_types` (a test keeps this file equal to it).\n"
    );
    let _ = writeln!(
        s,
        "Every service of cell `<cell>` is named `pickcell/<cell>/<name>`; its shared-memory files use the iceoryx2 prefix"
    );
    let _ = writeln!(
        s,
        "`iox2_pc_<cell>_`. A client in another language attaches by declaring the same type name, size and alignment"
    );
    let _ = writeln!(
        s,
        "(see `tools/py_client/cloud_listener.py`). All numbers are little-endian; times are CLOCK_MONOTONIC ns; lengths metres.\n"
    );
    let _ = writeln!(s, "## Services\n");
    let _ = writeln!(
        s,
        "| service | pattern | payload | user header / response | pubs | subs | queue | held | history | preallocated samples |"
    );
    let _ = writeln!(s, "|---|---|---|---|---|---|---|---|---|---|");
    for sp in catalogue::ALL {
        let pat = match sp.pattern {
            Pattern::PublishSubscribe => "publish-subscribe",
            Pattern::RequestResponse => "request-response",
        };
        let payload = if sp.name == "cloud" {
            format!("[{}]", sp.payload)
        } else {
            sp.payload.to_string()
        };
        let _ = writeln!(
            s,
            "| `{}` | {} | `{}` | `{}` | {} | {} | {} | {} | {} | {} |",
            sp.name,
            pat,
            payload,
            sp.header_or_response,
            sp.max_publishers,
            sp.max_subscribers,
            sp.subscriber_buffer,
            sp.subscriber_borrowed,
            sp.history,
            if sp.pattern == Pattern::PublishSubscribe {
                sp.preallocated_samples().to_string()
            } else {
                "-".into()
            }
        );
    }
    let cloud = &catalogue::CLOUD;
    let frame = 1280 * 1024 * core::mem::size_of::<PointXyz>();
    let _ = writeln!(
        s,
        "\nPreallocated samples = subscribers × (queue + held) + history + publisher loans (iceoryx2's formula)."
    );
    let _ = writeln!(
        s,
        "For the cloud service at the default 1280 × 1024 that is {} samples × {:.1} MiB = {:.0} MiB of `/dev/shm`, mapped up front and",
        cloud.preallocated_samples(),
        frame as f64 / 1048576.0,
        (cloud.preallocated_samples() * frame) as f64 / 1048576.0
    );
    let _ = writeln!(
        s,
        "touched only as samples are used. Of its subscriber slots, four are the stages' (matcher, gate, planner, supervisor), two a"
    );
    let _ = writeln!(
        s,
        "planner swap's (the new planner in shadow, the old one finishing), two spare for a probe and an external client. Every"
    );
    let _ = writeln!(
        s,
        "other service is a fixed-size message of a few KiB at most.\n"
    );
    let _ = writeln!(
        s,
        "## A planner process (what `pickcell swap planner --exe` needs)\n"
    );
    for line in [
        "Any executable can be the planner stage (`[stages] planner = { command = [...] }`, or swapped in while the cell runs",
        "with `pickcell swap planner --exe PATH`). It is started with the arguments `--cell NAME --config FILE [--set KEY=VALUE …]",
        "--generation G` appended, and it must:",
        "",
        "- open the cell's services with the iceoryx2 prefix `iox2_pc_<cell>_` (the cell's `config/iceoryx2.toml` if present);",
        "- publish a `Heartbeat` (`stage` = 4, planner) on `heartbeat` at least every `cell.heartbeat-ms`; it counts as up",
        "  from its first heartbeat, and one silent for `cell.heartbeat-timeout-ms` is killed;",
        "- subscribe `verdicts` (and `cloud`, `detections` if it needs them) and publish one `Plan` on `plans` per verdict it",
        "  takes: `stamp` copied from the verdict with `start_ns` / `end_ns` its own, `generation` = G, `planner_id` = its",
        "  pid, `reason` 0 with waypoints for a plan, 8 for no plan, 4 for a verdict it skipped as stale;",
        "- exit on SIGTERM (it is SIGKILLed after `cell.shutdown-grace-ms`).",
        "",
        "Swapped in, it runs in shadow: its plans are checked, never released, until it has planned",
        "`planner.swap-shadow-cycles` trusted verdicts in a row within `planner.budget-ms` (a quarter over at most) and the",
        "cycle deadline; then it is active from the next cycle. With the simulated camera each pick it plans (`reason` 0)",
        "is also tried on the true scene by the simulated arm's rule; if fewer than `planner.swap-truth-min` of them would",
        "have singulated, the swap is aborted instead. `tests/src/bin/straight_down_planner.rs` (Rust, on the",
        "cycle-stage skeleton) is a minimal example.",
        "",
    ] {
        let _ = writeln!(s, "{line}");
    }
    let _ = writeln!(s, "## Messages\n");
    for m in messages() {
        let _ = writeln!(
            s,
            "### `{}` — {} bytes, align {}\n",
            m.type_name, m.size, m.align
        );
        let _ = writeln!(s, "| offset | size | field | type | unit / meaning |");
        let _ = writeln!(s, "|---|---|---|---|---|");
        for f in &m.fields {
            let _ = writeln!(
                s,
                "| {} | {} | `{}` | `{}` | {} |",
                f.offset, f.size, f.name, f.ty, f.unit
            );
        }
        let _ = writeln!(s);
    }
    s
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn fields_tile_each_message_without_overlap() {
        for m in messages() {
            let mut end = 0;
            for f in &m.fields {
                assert!(f.offset >= end, "{}: {} overlaps", m.type_name, f.name);
                end = f.offset + f.size;
            }
            assert!(
                end <= m.size && m.size - end < m.align,
                "{}: fields end at {end} of {}",
                m.type_name,
                m.size
            );
        }
    }

    #[test]
    fn docs_services_md_is_current() {
        let path = concat!(env!("CARGO_MANIFEST_DIR"), "/../../docs/services.md");
        let on_disk = std::fs::read_to_string(path).unwrap_or_default();
        assert!(
            on_disk == services_markdown(),
            "docs/services.md is stale: run `cargo run -p pickcell -- services > docs/services.md`"
        );
    }
}
