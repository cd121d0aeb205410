//! The supervisor with real processes: clean shutdown on SIGTERM, stages that crash, hang or
//! ignore SIGTERM, and a daemon killed with SIGKILL.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::time::Duration;
use tests::*;

/// A small cell whose ingest stage is `fault_stage FAULT_ARGS…`.
fn fault_config(
    dir: &std::path::Path,
    fault_args: &[&str],
    replace: &[(&str, &str)],
) -> std::path::PathBuf {
    let args: Vec<String> = fault_args.iter().map(|a| format!("\"{a}\"")).collect();
    let extra = format!(
        "\n[stages]\ningest = {{ command = [\"{}\", {}] }}\n",
        env!("CARGO_BIN_EXE_fault_stage"),
        args.join(", ")
    );
    small_config(dir, replace, &extra)
}

/// Starts `cell` in stream mode at 20 Hz and waits until its frames flow (its shared memory exists).
fn streaming_cell(cell: &str, cfg: &std::path::Path) -> std::process::Child {
    start_cell(
        cell,
        &["--config", cfg.to_str().unwrap(), "--stream", "20"],
        4,
    )
}

fn sigterm(pid: u32) {
    signal(pid, libc::SIGTERM);
}

#[test]
fn sigterm_stops_every_child_and_leaves_no_shared_memory() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("term");
    let child = streaming_cell(&cell, &cfg);
    let pid = child.id();
    std::thread::sleep(Duration::from_millis(300));
    let kids = children_of(pid);
    assert_eq!(
        kids.len(),
        2,
        "two stage processes (ingest, matcher) expected: {kids:?}"
    );
    sigterm(pid);
    let (status, out, err) = wait_output(child, Duration::from_secs(20));
    assert!(status.success(), "exit {status:?}\n{err}");
    assert!(out.contains("stopped by signal"), "{out}");
    let frames: u64 = out
        .lines()
        .find(|l| l.trim_start().starts_with("frames"))
        .and_then(|l| l.split_whitespace().last())
        .unwrap()
        .parse()
        .unwrap();
    assert!(frames >= 1, "{out}");
    for k in kids {
        assert!(!alive(k), "stage {k} still alive");
    }
    assert!(
        leftovers(&cell).is_empty(),
        "left behind: {:?}",
        leftovers(&cell)
    );
}

/// A stopped cell removes every file of its prefix, not only what the dead-node cleanup finds: a
/// stage that crashed as the cell stopped once left its node's files (under load in CI), which
/// iceoryx2 did not list as a dead node. The stray file stands for those.
#[test]
fn a_stopped_cell_removes_files_no_dead_node_accounts_for() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("stray");
    let child = streaming_cell(&cell, &cfg);
    let pid = child.id();
    let stray = format!(
        "/dev/shm/{}0123456789abcdef.node_monitor",
        runtime::cell_prefix(&cell)
    );
    std::fs::write(&stray, b"").unwrap();
    std::thread::sleep(Duration::from_millis(200));
    sigterm(pid);
    let (status, _out, err) = wait_output(child, Duration::from_secs(20));
    assert!(status.success(), "exit {status:?}\n{err}");
    assert!(
        !std::path::Path::new(&stray).exists(),
        "{stray} left behind"
    );
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn order_mode_runs_the_requested_frames_and_exits_clean() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("order");
    let child = spawn_pickcell(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--cell",
        &cell,
        "--frames",
        "4",
    ]);
    let (status, out, err) = wait_output(child, Duration::from_secs(30));
    assert!(status.success(), "{err}");
    assert!(out.contains("frames                 4"), "{out}");
    assert!(out.contains("deadline misses        0"), "{out}");
    // Every cycle id from 1 to 4 reached the supervisor, in order.
    for id in 1..=4 {
        assert!(
            err.contains(&format!("cycle{{cycle_id={id}}}")),
            "cycle {id} missing:\n{err}"
        );
    }
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn a_crashing_stage_is_restarted_with_backoff_then_the_cell_holds() {
    let d = tempfile::tempdir().unwrap();
    let cfg = fault_config(
        d.path(),
        &["--crash-after-ms", "200"],
        &[("max-restarts = 3", "max-restarts = 2")],
    );
    let cell = unique_cell("crash");
    let child = spawn_pickcell(&["run", "--config", cfg.to_str().unwrap(), "--cell", &cell]);
    let pid = child.id();
    // Three deaths (200 ms of life each, restarts at once then after 200 ms) take about 1 s;
    // the hold is checked well after.
    std::thread::sleep(Duration::from_secs(6));
    assert!(
        !alive_child_stage(pid),
        "the crashing stage was not left dead"
    );
    assert!(alive(pid), "the daemon holds instead of exiting");
    sigterm(pid);
    let (status, out, err) = wait_output(child, Duration::from_secs(30));
    assert!(!status.success(), "a held cell ends with an error");
    assert_eq!(
        err.matches("fault_stage crashing on purpose").count(),
        3,
        "{err}"
    );
    assert!(
        err.contains("stage 'ingest' failed 3 times within 600 s (last: exit code 3); it is not restarted and the cell holds"),
        "{err}"
    );
    let backoffs: Vec<&str> = err
        .lines()
        .filter(|l| l.contains("stage died; restarting"))
        .filter_map(|l| l.split("backoff_ms=").nth(1)?.split_whitespace().next())
        .collect();
    assert_eq!(
        backoffs,
        ["0", "200"],
        "the first death is restarted at once, the next one soon after its start waits\n{err}"
    );
    // The summary is printed, with the hold.
    assert!(out.contains("frames") && out.contains("HOLD"), "{out}");
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

/// Whether a child process of `pid` runs the fault stage.
fn alive_child_stage(pid: u32) -> bool {
    std::fs::read_dir("/proc")
        .into_iter()
        .flatten()
        .flatten()
        .any(|e| {
            let p = e.path();
            let stat = std::fs::read_to_string(p.join("stat")).unwrap_or_default();
            let ppid = stat
                .rsplit(')')
                .next()
                .and_then(|r| r.split_whitespace().nth(1))
                .and_then(|x| x.parse::<u32>().ok());
            ppid == Some(pid)
                && std::fs::read_to_string(p.join("cmdline"))
                    .unwrap_or_default()
                    .contains("fault_stage")
        })
}

#[test]
fn restarts_older_than_the_window_no_longer_count() {
    let d = tempfile::tempdir().unwrap();
    // A crash every 1.5 s of a stage's life, a budget of one restart per second: however slow
    // the machine, no two restarts fall in one window, so the cell never gives up.
    let cfg = fault_config(
        d.path(),
        &["--crash-after-ms", "1500"],
        &[
            ("max-restarts = 3", "max-restarts = 1"),
            ("restart-window-s = 600", "restart-window-s = 1"),
        ],
    );
    let cell = unique_cell("window");
    let child = spawn_pickcell(&["run", "--config", cfg.to_str().unwrap(), "--cell", &cell]);
    let pid = child.id();
    // Wait for a few crashes (each ≥ 1.5 s apart), then stop the cell.
    std::thread::sleep(Duration::from_millis(5200));
    assert!(
        alive(pid),
        "the cell gave up although every restart was outside the window"
    );
    sigterm(pid);
    let (_status, _out, err) = wait_output(child, Duration::from_secs(20));
    assert!(
        err.matches("fault_stage crashing on purpose").count() >= 2,
        "{err}"
    );
    assert!(!err.contains("the cell stopped"), "{err}");
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn a_hung_stage_is_killed_and_restarted() {
    let d = tempfile::tempdir().unwrap();
    let cfg = fault_config(
        d.path(),
        &["--hang-after-ms", "150"],
        &[
            ("max-restarts = 3", "max-restarts = 1"),
            ("heartbeat-timeout-ms = 3000", "heartbeat-timeout-ms = 400"),
            // A matcher may search up to its budget between heartbeats: below the timeout.
            ("budget-ms = 1000", "budget-ms = 300"),
        ],
    );
    let cell = unique_cell("hang");
    let child = spawn_pickcell(&["run", "--config", cfg.to_str().unwrap(), "--cell", &cell]);
    let pid = child.id();
    // Two hangs (killed 400 ms after the last heartbeat each) take about 1.5 s; then it holds.
    std::thread::sleep(Duration::from_secs(5));
    assert!(alive(pid), "the daemon holds instead of exiting");
    sigterm(pid);
    let (status, _out, err) = wait_output(child, Duration::from_secs(30));
    assert!(!status.success());
    assert!(err.contains("the cell holds"), "{err}");
    assert_eq!(
        err.matches("fault_stage hanging on purpose").count(),
        2,
        "{err}"
    );
    assert!(err.contains("no heartbeat for 400 ms"), "{err}");
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn a_stage_ignoring_sigterm_is_killed_after_the_grace_period() {
    let d = tempfile::tempdir().unwrap();
    let cfg = fault_config(
        d.path(),
        &["--ignore-sigterm"],
        &[("shutdown-grace-ms = 3000", "shutdown-grace-ms = 300")],
    );
    let cell = unique_cell("ignore");
    let child = start_cell(&cell, &["--config", cfg.to_str().unwrap()], 1);
    let pid = child.id();
    std::thread::sleep(Duration::from_millis(300));
    let kids = children_of(pid);
    sigterm(pid);
    let (status, _out, err) = wait_output(child, Duration::from_secs(20));
    assert!(status.success(), "{err}");
    assert!(err.contains("stage ignored SIGTERM; killing it"), "{err}");
    for k in kids {
        assert!(!alive(k), "stage {k} still alive");
    }
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn after_a_sigkilled_daemon_the_next_run_starts_and_cleans_up() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("kill");
    let child = streaming_cell(&cell, &cfg);
    let pid = child.id();
    let kids = children_of(pid);
    signal(pid, libc::SIGKILL);
    let _ = wait_output(child, Duration::from_secs(10));
    // The stage gets SIGTERM from the kernel when its parent dies, and stops.
    assert!(
        wait_until(Duration::from_secs(10), || kids.iter().all(|k| !alive(*k))),
        "orphaned stage still running"
    );
    // The daemon's node died without cleanup; the next run of the same cell must still work.
    let again = spawn_pickcell(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--cell",
        &cell,
        "--frames",
        "2",
    ]);
    let (status, out, err) = wait_output(again, Duration::from_secs(30));
    assert!(status.success(), "{err}");
    assert!(out.contains("frames                 2"), "{out}");
    assert!(leftovers(&cell).is_empty(), "{:?}\n{err}", leftovers(&cell));
}

#[test]
fn a_missing_config_is_reported_once_with_its_cause() {
    let (status, _out, err) = wait_output(
        spawn_pickcell(&["run", "--config", "/nonexistent/cell.toml"]),
        Duration::from_secs(30),
    );
    assert!(!status.success());
    assert!(
        err.contains("cannot read config /nonexistent/cell.toml"),
        "{err}"
    );
    assert_eq!(err.matches("os error 2").count(), 1, "{err}");
}

/// The number after `label` on a line of a run summary.
fn summary_number(out: &str, label: &str) -> u64 {
    out.lines()
        .find(|l| l.trim_start().starts_with(label))
        .and_then(|l| l.trim_start()[label.len()..].split_whitespace().next())
        .and_then(|n| n.parse().ok())
        .unwrap_or_else(|| panic!("no '{label}' in\n{out}"))
}

#[test]
fn the_probe_attaches_to_a_running_cell_and_agrees_with_its_reports() {
    // No such cell: said clearly.
    let (status, _, err) = wait_output(
        spawn_pickcell(&[
            "probe",
            "--cell",
            &unique_cell("noprobe"),
            "--duration",
            "1",
        ]),
        Duration::from_secs(30),
    );
    assert!(!status.success());
    assert!(err.contains("no cell named"), "{err}");
    // A bounded stream run (ingest and matcher at 20 Hz, 40 frames); the probe attaches once
    // the cell is up (the service keeps the last 32 reports for it) and stays until it stops.
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("probe");
    let daemon = start_cell(
        &cell,
        &[
            "--config",
            cfg.to_str().unwrap(),
            "--stream",
            "20",
            "--frames",
            "40",
        ],
        4,
    );
    let hist = d.path().join("latency.png");
    let probe = spawn_pickcell(&[
        "probe",
        "--cell",
        &cell,
        "--json",
        "--histogram",
        hist.to_str().unwrap(),
    ]);
    let (status, out, err) = wait_output(daemon, Duration::from_secs(60));
    assert!(status.success(), "{err}");
    let (pstatus, pout, perr) = wait_output(probe, Duration::from_secs(30));
    assert!(pstatus.success(), "{perr}");
    // The latency histograms were written when it detached.
    let png = std::fs::read(&hist).unwrap();
    assert_eq!(&png[1..4], b"PNG");
    let last: serde_json::Value =
        serde_json::from_str(pout.lines().last().unwrap_or_default()).unwrap();
    assert_eq!(last["cell-stopped"], true, "{pout}");
    let s = &last["summary"];
    // The same cycles the supervisor counted, each once.
    let cycles = summary_number(&out, "cycles");
    assert_eq!(s["cycles"].as_u64(), Some(cycles), "{s}\n{out}");
    assert_eq!(
        s["last-cycle-id"].as_u64().unwrap() - s["first-cycle-id"].as_u64().unwrap() + 1,
        cycles,
        "{s}"
    );
    let total = |by: &serde_json::Value| -> u64 {
        by.as_object()
            .unwrap()
            .values()
            .filter_map(|v| v.as_u64())
            .sum()
    };
    let misses = summary_number(&out, "deadline misses");
    assert_eq!(total(&s["missed-by-stage"]), misses, "{s}\n{out}");
    let shed = total(&s["shed-by-stage"]);
    let said_shed = if out.contains("  shed ") {
        summary_number(&out, "shed")
    } else {
        0
    };
    assert_eq!(shed, said_shed, "{s}\n{out}");
    assert!(
        s["stage-end-ms"]["matcher"]["n"].as_u64().unwrap() > 0,
        "{s}"
    );
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn after_an_ingest_restart_in_stream_mode_cycle_ids_keep_increasing() {
    let d = tempfile::tempdir().unwrap();
    let cfg = small_config(d.path(), &[], "");
    let cell = unique_cell("ids");
    let daemon = streaming_cell(&cell, &cfg);
    let pid = daemon.id();
    let probe = spawn_pickcell(&["probe", "--cell", &cell, "--json"]);
    std::thread::sleep(Duration::from_millis(1500));
    let ingest = children_of(pid)
        .into_iter()
        .find(|k| {
            std::fs::read_to_string(format!("/proc/{k}/cmdline"))
                .unwrap_or_default()
                .contains("ingest")
        })
        .expect("an ingest process");
    signal(ingest, libc::SIGKILL);
    // The restarted ingest streams again (restarted at once), for a while.
    std::thread::sleep(Duration::from_millis(2500));
    sigterm(pid);
    let (status, out, err) = wait_output(daemon, Duration::from_secs(30));
    assert!(status.success(), "{err}");
    assert!(err.contains("stage died; restarting"), "{err}");
    let (_, pout, perr) = wait_output(probe, Duration::from_secs(30));
    let last: serde_json::Value = serde_json::from_str(pout.lines().last().unwrap_or_default())
        .unwrap_or_else(|e| panic!("{e}: {pout}\n{perr}"));
    let s = &last["summary"];
    assert!(s["restarts"].as_u64().unwrap() >= 1, "{s}");
    assert_eq!(
        s["ids-not-increasing"], 0,
        "a cycle id came again: {s}\n{out}"
    );
    assert!(s["cycles"].as_u64().unwrap() > 10, "{s}");
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}
