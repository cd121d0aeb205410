//! Planner hot-swap with real processes: `pickcell swap planner` against a running cell, in
//! stream mode (20 swaps in a row alternating two settings; swaps to a planner that crashes, one
//! that is too slow, one that does not exist, then a good one, a rollback, the Python client's
//! minimal planner and a rollback again) and in order mode
//! (a swap mid-order delivers every part exactly once). Every swap is journaled and no planner
//! process is left behind.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::time::Duration;
use tests::*;

/// Separated calibration blocks, the gate on (accepting whatever it judges, so most cycles need a
/// plan and the shadow has work), a shadow of `shadow` cycles.
fn config(dir: &Path, shadow: u32, blocks: u32) -> PathBuf {
    small_config(
        dir,
        &[
            ("width = 160", "width = 640"),
            ("height = 128", "height = 512"),
            ("focal-length-px = 175", "focal-length-px = 700"),
            ("seed = 7", "seed = 3"),
            ("layout = \"piled\"", "layout = \"separated\""),
            (
                "parts = [\n    { name = \"shaft\", count = 3 },\n    { name = \"l-bracket\", count = 3 },\n    { name = \"calibration-block\", count = 1 },\n    { name = \"hex-prism\", count = 2 },\n    { name = \"u-channel\", count = 2 },\n]",
                &format!("parts = [{{ name = \"calibration-block\", count = {blocks} }}]"),
            ),
            (
                "{ part = \"shaft\", count = 2, accuracy-mm = 2.0 },\n    { part = \"l-bracket\", count = 1, accuracy-mm = 2.0 },",
                &format!(
                    "{{ part = \"calibration-block\", count = {blocks}, accuracy-mm = 5.0 }},"
                ),
            ),
            (
                "enabled = false\naccept-probability = 0.7",
                "enabled = true\naccept-probability = 0.0",
            ),
            (
                "swap-shadow-cycles = 5",
                &format!("swap-shadow-cycles = {shadow}"),
            ),
            ("trials = 100", "trials = 30"),
            // Debug builds on a loaded 2-core machine: room for a plan to take its time.
            ("budget-ms = 300", "budget-ms = 800"),
        ],
        "",
    )
}

fn swap(cell: &str, args: &[&str]) -> (bool, String) {
    let mut all = vec!["swap", "planner", "--cell", cell];
    all.extend_from_slice(args);
    let (status, out, err) = wait_output(spawn_pickcell(&all), Duration::from_secs(180));
    (status.success(), format!("{out}\n{err}"))
}

/// `pickcell status`, or its error (the daemon may still be starting).
fn status(cell: &str) -> String {
    let (_, out, err) = wait_output(
        spawn_pickcell(&["status", "--cell", cell]),
        Duration::from_secs(30),
    );
    format!("{out}{err}")
}

/// Processes whose command line names cell `cell`.
fn processes_of(cell: &str) -> Vec<String> {
    let mut v = Vec::new();
    for e in std::fs::read_dir("/proc").unwrap().flatten() {
        let Ok(pid) = e.file_name().to_string_lossy().parse::<u32>() else {
            continue;
        };
        if let Ok(c) = std::fs::read(format!("/proc/{pid}/cmdline")) {
            let args: Vec<String> = c
                .split(|b| *b == 0)
                .map(|a| String::from_utf8_lossy(a).into_owned())
                .collect();
            if args.windows(2).any(|w| w[0] == "--cell" && w[1] == cell) && alive(pid) {
                v.push(args.join(" "));
            }
        }
    }
    v
}

fn script(dir: &Path, name: &str, body: &str) -> PathBuf {
    use std::os::unix::fs::PermissionsExt;
    let p = dir.join(name);
    std::fs::write(&p, format!("#!/bin/sh\nexec {body} \"$@\"\n")).unwrap();
    std::fs::set_permissions(&p, std::fs::Permissions::from_mode(0o755)).unwrap();
    p
}

/// Starts the cell with its log read as it comes (a cell that logs for minutes would otherwise
/// block on a full pipe).
fn start(cell: &str, args: &[&str]) -> (std::process::Child, std::thread::JoinHandle<String>) {
    let mut child = start_cell(cell, args, 10);
    let log = drain_stderr(&mut child);
    (child, log)
}

fn stop(run: (std::process::Child, std::thread::JoinHandle<String>)) -> String {
    signal(run.0.id(), libc::SIGTERM);
    finish(run)
}

fn finish(run: (std::process::Child, std::thread::JoinHandle<String>)) -> String {
    let (st, out, _) = wait_output(run.0, Duration::from_secs(600));
    let err = run.1.join().unwrap();
    assert!(
        st.success() || out.contains("stopped by signal"),
        "{out}\n{err}"
    );
    format!("{out}\n{err}")
}

#[test]
fn twenty_swaps_in_a_row_alternating_two_settings_during_a_stream_run() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path(), 2, 3);
    let cell = unique_cell("swap20");
    let run = start(&cell, &["--config", cfg.to_str().unwrap(), "--stream", "4"]);
    assert!(
        wait_until(Duration::from_secs(60), || status(&cell)
            .contains("planner generation 1")),
        "the cell did not answer"
    );
    let mut times = Vec::new();
    for i in 0..20u64 {
        let trials = if i % 2 == 0 { "20" } else { "30" };
        let (ok, out) = swap(
            &cell,
            &["--set", &format!("planner.trials={trials}"), "--json"],
        );
        assert!(ok, "swap {i}: {out}");
        let line = out.lines().find(|l| l.starts_with('{')).unwrap();
        let v: serde_json::Value = serde_json::from_str(line).unwrap();
        assert_eq!(v["generation"], i + 2, "{out}");
        assert_eq!(v["outcome"], "active", "{out}");
        times.push(v["command_to_active_ms"].as_f64().unwrap());
    }
    let s = status(&cell);
    assert!(
        s.contains("planner generation 21 (pickcell's planner") && s.contains("planner.trials=30"),
        "{s}"
    );
    let out = stop(run);
    assert!(
        out.contains("planner swaps          20 active") && out.contains(", 0 aborted"),
        "{out}"
    );
    // No cycle lost to a swap: none ended without its final report (a lost cycle is a stage
    // that died with it in flight), and nothing of an inactive generation was released.
    assert!(
        !out.contains("lost with a stage") || out.contains(", 0 lost with a stage"),
        "{out}"
    );
    let journal = d
        .path()
        .join("state")
        .join(format!("{cell}-journal.sqlite"));
    let rows = supervisor::journal::read_swaps(&journal).unwrap();
    assert_eq!(rows.len(), 20);
    assert!(rows.iter().all(|r| r.outcome == "active"), "{rows:?}");
    assert!(
        rows.windows(2).all(|w| w[1].from == w[0].to),
        "each swap replaces the one before: {rows:?}"
    );
    assert!(processes_of(&cell).is_empty(), "{:?}", processes_of(&cell));
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
    eprintln!("command → active, ms: {times:?}");
}

#[test]
fn swaps_to_a_crashing_a_slow_or_a_missing_planner_are_aborted_and_the_old_one_stays() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path(), 2, 3);
    let cell = unique_cell("swapbad");
    let crash = script(
        d.path(),
        "crashing-planner",
        &format!("{} --crash-after-ms 300", env!("CARGO_BIN_EXE_fault_stage")),
    );
    let slow = script(
        d.path(),
        "slow-planner",
        &format!(
            "{} --delay-ms 1500",
            env!("CARGO_BIN_EXE_straight_down_planner")
        ),
    );
    let beside = script(
        d.path(),
        "beside-planner",
        &format!(
            "{} --beside-mm 80",
            env!("CARGO_BIN_EXE_straight_down_planner")
        ),
    );
    let run = start(&cell, &["--config", cfg.to_str().unwrap(), "--stream", "4"]);
    assert!(wait_until(Duration::from_secs(60), || status(&cell)
        .contains("planner generation 1")));

    let (ok, out) = swap(&cell, &["--exe", crash.to_str().unwrap()]);
    assert!(!ok, "{out}");
    assert!(
        out.contains("aborted: the new planner died in shadow (exit code"),
        "{out}"
    );
    let (ok, out) = swap(&cell, &["--exe", slow.to_str().unwrap()]);
    assert!(!ok, "{out}");
    // Over its budget, or (with verdicts queueing behind its slow plans) past the deadline.
    assert!(
        out.contains("aborted")
            && (out.contains("over the planner budget of 800 ms")
                || out.contains("within the cycle deadline of 2000 ms")),
        "{out}"
    );
    // In budget every cycle, but its picks close on nothing: the simulated world refuses it.
    let (ok, out) = swap(&cell, &["--exe", beside.to_str().unwrap()]);
    assert!(!ok, "{out}");
    assert!(
        out.contains("aborted: only 0 of ")
            && out.contains("picks singulate in the simulated world"),
        "{out}"
    );
    // Refused before anything starts: a file that is not there, a key the planner has not.
    let (ok, out) = swap(&cell, &["--exe", "/nonexistent/planner"]);
    assert!(
        !ok && out.contains("planner executable /nonexistent/planner"),
        "{out}"
    );
    let (ok, out) = swap(&cell, &["--set", "planner.trialz=5"]);
    assert!(!ok && out.contains("trialz"), "{out}");
    let s = status(&cell);
    assert!(s.contains("planner generation 1 "), "{s}");

    // A good one, then back.
    let (ok, out) = swap(
        &cell,
        &["--exe", env!("CARGO_BIN_EXE_straight_down_planner")],
    );
    assert!(ok, "{out}");
    assert!(out.contains("planner generation 5 active"), "{out}");
    assert!(status(&cell).contains("straight_down_planner"));
    let (ok, out) = swap(&cell, &["--rollback"]);
    assert!(ok, "{out}");
    let s = status(&cell);
    assert!(
        s.contains("planner generation 6 (rollback to generation 1: pickcell's planner"),
        "{s}"
    );
    // The Python client's minimal planner, in and out.
    let py = repo().join("tools/py_client/minimal_planner.py");
    let (ok, out) = swap(&cell, &["--exe", py.to_str().unwrap()]);
    assert!(ok, "{out}");
    assert!(status(&cell).contains("planner generation 7 ("), "{out}");
    assert!(status(&cell).contains("minimal_planner.py"));
    let (ok, out) = swap(&cell, &["--rollback"]);
    assert!(ok, "{out}");
    assert!(status(&cell).contains("planner generation 8 (rollback to generation 6"));
    let out = stop(run);
    assert!(
        out.contains("planner swaps          4 active") && out.contains("3 aborted"),
        "{out}"
    );
    let journal = d
        .path()
        .join("state")
        .join(format!("{cell}-journal.sqlite"));
    let rows = supervisor::journal::read_swaps(&journal).unwrap();
    let outcomes: Vec<(u64, &str)> = rows.iter().map(|r| (r.to, r.outcome.as_str())).collect();
    assert_eq!(
        outcomes,
        [
            (2, "aborted"),
            (3, "aborted"),
            (4, "aborted"),
            (5, "active"),
            (6, "active"),
            (7, "active"),
            (8, "active")
        ]
    );
    // The journal keeps how the shadow's picks fared: none of the beside planner's singulated,
    // enough of the straight-down planner's did.
    assert!(rows[2].truth.starts_with("0 of "), "{:?}", rows[2]);
    assert!(
        rows[3].truth.contains("of its picks singulate"),
        "{:?}",
        rows[3]
    );
    assert!(processes_of(&cell).is_empty(), "{:?}", processes_of(&cell));
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn a_swap_mid_order_delivers_every_part_exactly_once() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path(), 1, 4);
    let cell = unique_cell("swaporder");
    let run = start(
        &cell,
        &["--config", cfg.to_str().unwrap(), "--exit-when-idle"],
    );
    // Once the first part is delivered, swap the planner.
    assert!(
        wait_until(Duration::from_secs(300), || {
            let s = status(&cell);
            s.contains("1/4 delivered") || s.contains("2/4 delivered")
        }),
        "no delivery"
    );
    let (ok, out) = swap(&cell, &["--set", "planner.trials=40"]);
    assert!(ok, "{out}");
    let out = finish(run);
    assert!(
        out.contains("parts delivered        4 of 4 ordered"),
        "{out}"
    );
    assert!(out.contains("planner swaps          1 active"), "{out}");
    // Each part once: the world's record of deliveries has four, of four different cycles.
    let world: serde_json::Value = serde_json::from_str(
        &std::fs::read_to_string(d.path().join("state").join(format!("{cell}-world.json")))
            .unwrap(),
    )
    .unwrap();
    let deliveries = world["deliveries"].as_array().unwrap();
    assert_eq!(deliveries.len(), 4, "{world}");
    let mut cycles: Vec<u64> = deliveries
        .iter()
        .map(|d| d["cycle_id"].as_u64().unwrap())
        .collect();
    cycles.dedup();
    assert_eq!(cycles.len(), 4);
    assert!(processes_of(&cell).is_empty(), "{:?}", processes_of(&cell));
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}
