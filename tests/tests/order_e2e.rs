//! Order mode (Fig. 7) through every stage process: ingest → matcher → gate → planner →
//! supervisor → arm, with the simulated operator. The outcome of each pick is decided by the
//! simulated world (the shared world file the arm changes), and the journal is read back.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use std::path::{Path, PathBuf};
use std::sync::OnceLock;
use std::time::Duration;
use supervisor::journal::{count_rows, read_picks};
use tests::*;

/// The gate calibration of the calibration block for this test's frame size, made once per
/// test binary with `pickcell calibrate` (a few samples).
fn calibration() -> &'static Path {
    static DIR: OnceLock<tempfile::TempDir> = OnceLock::new();
    DIR.get_or_init(|| {
        let d = tempfile::tempdir().unwrap();
        let cfg = config(d.path(), d.path(), 3, 2, 8, &[]);
        let (status, out, err) = wait_output(
            spawn_pickcell(&[
                "calibrate",
                "--config",
                cfg.to_str().unwrap(),
                "--part",
                "calibration-block",
                "--samples",
                "8",
                "--out",
                d.path().join("calibration").to_str().unwrap(),
            ]),
            Duration::from_secs(300),
        );
        assert!(status.success(), "{out}\n{err}");
        d
    })
    .path()
}

/// A 640 × 512 cell of `blocks` separated calibration blocks ordering `wanted` of them, with a
/// fast arm (so a pick takes about a second) and `extra` replacements.
fn config(
    dir: &Path,
    calib_root: &Path,
    blocks: u32,
    wanted: u32,
    attempts: u32,
    extra: &[(&str, &str)],
) -> PathBuf {
    let mut rep: Vec<(String, String)> = vec![
        ("width = 160".into(), "width = 640".into()),
        ("height = 128".into(), "height = 512".into()),
        ("focal-length-px = 175".into(), "focal-length-px = 700".into()),
        ("seed = 7".into(), "seed = 3".into()),
        ("layout = \"piled\"".into(), "layout = \"separated\"".into()),
        (
            "parts = [\n    { name = \"shaft\", count = 3 },\n    { name = \"l-bracket\", count = 3 },\n    { name = \"calibration-block\", count = 1 },\n    { name = \"hex-prism\", count = 2 },\n    { name = \"u-channel\", count = 2 },\n]".into(),
            format!("parts = [{{ name = \"calibration-block\", count = {blocks} }}]"),
        ),
        (
            "{ part = \"shaft\", count = 2, accuracy-mm = 2.0 },\n    { part = \"l-bracket\", count = 1, accuracy-mm = 2.0 },".into(),
            format!("{{ part = \"calibration-block\", count = {wanted}, accuracy-mm = 2.0 }},"),
        ),
        ("enabled = false\naccept-probability".into(), "enabled = true\naccept-probability".into()),
        (
            format!("calibration-dir = \"{}\"", repo().join("config/calibration").display()),
            format!("calibration-dir = \"{}\"", calib_root.join("calibration").display()),
        ),
        ("max-speed-mm-s = 1000".into(), "max-speed-mm-s = 5000".into()),
        ("max-angular-speed-deg-s = 180".into(), "max-angular-speed-deg-s = 720".into()),
        ("coarse-speed-mm-s = 800".into(), "coarse-speed-mm-s = 4000".into()),
        ("fine-speed-mm-s = 60".into(), "fine-speed-mm-s = 400".into()),
        ("gripper-speed-mm-s = 150".into(), "gripper-speed-mm-s = 1000".into()),
        ("delay-ms = 500".into(), "delay-ms = 100".into()),
        ("max-attempts = 16".into(), format!("max-attempts = {attempts}")),
    ];
    rep.extend(extra.iter().map(|(a, b)| (a.to_string(), b.to_string())));
    let refs: Vec<(&str, &str)> = rep.iter().map(|(a, b)| (a.as_str(), b.as_str())).collect();
    small_config(dir, &refs, "")
}

/// `pickcell run --exit-when-idle` on `cfg` in cell `cell`.
fn spawn_order(cfg: &Path, cell: &str) -> std::process::Child {
    spawn_pickcell(&[
        "run",
        "--config",
        cfg.to_str().unwrap(),
        "--cell",
        cell,
        "--exit-when-idle",
    ])
}

fn run_order(cfg: &Path, cell: &str) -> (bool, String) {
    let (status, out, err) = wait_output(spawn_order(cfg, cell), Duration::from_secs(300));
    assert!(leftovers(cell).is_empty(), "{:?}", leftovers(cell));
    assert!(!err.contains("journal write failed"), "{err}");
    (status.success(), format!("{out}\n--- stderr ---\n{err}"))
}

fn world(dir: &Path, cell: &str) -> hw::world::WorldState {
    hw::world::SharedWorld::new(dir.join("state").join(format!("{cell}-world.json")))
        .read()
        .unwrap()
        .expect("the arm wrote the simulated world")
}

fn journal(dir: &Path, cell: &str) -> PathBuf {
    dir.join("state").join(format!("{cell}-journal.sqlite"))
}

/// Successful picks agree with the world's deliveries: each delivered part is one journaled
/// success, destination slots 0..n once each.
fn check_deliveries(dir: &Path, cell: &str, n: usize, out: &str) {
    let picks = read_picks(&journal(dir, cell)).unwrap();
    let ok: Vec<_> = picks
        .iter()
        .filter(|p| p.4.as_deref() == Some("success"))
        .collect();
    assert_eq!(ok.len(), n, "{picks:?}\n{out}");
    let mut slots: Vec<u32> = ok.iter().map(|p| p.3).collect();
    slots.sort();
    assert_eq!(slots, (0..n as u32).collect::<Vec<_>>(), "{picks:?}");
    let w = world(dir, cell);
    let mut delivered: Vec<u64> = w.deliveries.iter().map(|d| d.cycle_id).collect();
    let mut journaled: Vec<u64> = ok.iter().map(|p| p.0).collect();
    delivered.sort();
    journaled.sort();
    assert_eq!(delivered, journaled, "world and journal disagree\n{out}");
}

#[test]
fn a_small_order_is_delivered_through_every_stage_judged_by_the_simulated_world() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path(), calibration(), 3, 2, 20, &[]);
    let cell = unique_cell("order");
    let (ok, out) = run_order(&cfg, &cell);
    assert!(ok, "{out}");
    assert!(
        out.contains("parts delivered        2 of 2 ordered (1 orders finished)"),
        "{out}"
    );
    check_deliveries(d.path(), &cell, 2, &out);
    // Two parts left the simulated bin; the camera's next frames saw the bin without them.
    let w = world(d.path(), &cell);
    assert_eq!(w.parts.len(), 1, "{out}");
    assert!(
        w.deliveries.iter().all(|x| x.placement_error_m < 0.05),
        "{w:?}"
    );
    assert_eq!(count_rows(&journal(d.path(), &cell), "orders").unwrap(), 1);
    // The journal as a person reads it.
    let (status, text, err) = wait_output(
        spawn_pickcell(&[
            "journal",
            "--config",
            cfg.to_str().unwrap(),
            "--cell",
            &cell,
        ]),
        Duration::from_secs(30),
    );
    assert!(status.success(), "{err}");
    assert!(
        text.contains("order 1 (done)") && text.contains("2/2 delivered"),
        "{text}"
    );
    assert_eq!(text.matches(" success ").count(), 2, "{text}");
}

#[test]
fn a_part_the_matcher_cannot_find_goes_through_the_simulated_operator() {
    let d = tempfile::tempdir().unwrap();
    // With the automatic search off every first look is "no match": a person must locate it.
    let cfg = config(
        d.path(),
        calibration(),
        2,
        1,
        8,
        &[("automatic = true", "automatic = false")],
    );
    let cell = unique_cell("operator");
    let (ok, out) = run_order(&cfg, &cell);
    assert!(ok, "{out}");
    assert!(out.contains("parts delivered        1 of 1"), "{out}");
    assert!(
        out.contains("interventions          1 asked, 1 answered with a pose"),
        "{out}"
    );
    assert!(
        out.contains("hinted=true"),
        "the matcher refined the operator's pose\n{out}"
    );
    // Each pile is looked at twice (a retake) before it is re-piled, twice, then a person.
    assert!(out.contains("retakes after refusal  3"), "{out}");
    assert!(out.contains("randomize-bin          2"), "{out}");
    let j = journal(d.path(), &cell);
    assert_eq!(count_rows(&j, "interventions").unwrap(), 1);
    let decisions: Vec<String> = rusqlite::Connection::open(&j)
        .unwrap()
        .prepare("SELECT decision FROM cycles ORDER BY id")
        .unwrap()
        .query_map([], |r| r.get(0))
        .unwrap()
        .map(|r| r.unwrap())
        .collect();
    assert_eq!(
        decisions[..6],
        [
            "retake",
            "randomize",
            "retake",
            "randomize",
            "retake",
            "intervention"
        ],
        "{decisions:?}"
    );
    check_deliveries(d.path(), &cell, 1, &out);
    // The request carried the scene image and the cloud.
    let shots: Vec<_> =
        std::fs::read_dir(d.path().join("state").join(format!("{cell}-interventions")))
            .unwrap()
            .flatten()
            .map(|e| e.file_name().to_string_lossy().into_owned())
            .collect();
    assert!(
        shots.iter().any(|f| f.ends_with(".png")) && shots.iter().any(|f| f.ends_with(".ply")),
        "{shots:?}"
    );
}

/// `pickcell evaluate gate --json` on `dataset`: (probability, accepted, right) per detection.
fn evaluate(cfg: &Path, dataset: &Path) -> Vec<(f64, bool, bool)> {
    let (status, out, err) = wait_output(
        spawn_pickcell(&[
            "evaluate",
            "gate",
            "--config",
            cfg.to_str().unwrap(),
            "--dataset",
            dataset.to_str().unwrap(),
            "--part",
            "calibration-block",
            "--json",
        ]),
        Duration::from_secs(300),
    );
    assert!(status.success(), "{out}\n{err}");
    out.lines()
        .filter(|l| l.starts_with('{'))
        .map(|l| {
            let v: serde_json::Value = serde_json::from_str(l).unwrap();
            (
                v["probability"].as_f64().unwrap(),
                v["accepted"].as_bool().unwrap(),
                v["right"].as_bool().unwrap(),
            )
        })
        .collect()
}

#[test]
fn a_refit_from_the_journal_learns_the_frames_an_operator_answered() {
    let d = tempfile::tempdir().unwrap();
    let calib = d.path().join("calibration");
    std::fs::create_dir_all(&calib).unwrap();
    std::fs::copy(
        calibration().join("calibration/calibration-block.toml"),
        calib.join("calibration-block.toml"),
    )
    .unwrap();
    // Calibrated on the structured-light model, run on an active-stereo camera with large
    // specular holes on every face within 40° of facing it (what the calibration never saw; the
    // gate's noise units make plain stereo noise no longer a reason to doubt), at a strict
    // accept level, with every part located by a person first (no automatic search) whose
    // answers the gate gives no prior weight: it doubts the pose the operator gave (refined by
    // the matcher) until it learns from that frame. (The level: on 2026-12-24 the answered
    // frame is judged 0.81 before the refit and 0.93 after it.)
    let cfg = config(
        d.path(),
        d.path(),
        2,
        1,
        6,
        &[
            ("automatic = true", "automatic = false"),
            (
                "noise-model = \"structured-light\"",
                "noise-model = \"active-stereo\"\nstereo = { specular-angle-deg = 40.0, specular-hole-rate = 0.02, specular-hole-radius-px = 10.0 }",
            ),
            ("accept-probability = 0.7", "accept-probability = 0.9"),
            ("operator-prior = 0.9", "operator-prior = 0"),
            // The bins this test's assertions were made on: one re-pile before each ask, no
            // retake.
            ("repile-before-asking = 2", "repile-before-asking = 1"),
            ("retakes-before-repile = 1", "retakes-before-repile = 0"),
        ],
    );
    let cell = unique_cell("refit");
    let (_ok, out) = run_order(&cfg, &cell);
    assert!(out.contains("answered with a pose"), "{out}");
    let kept = d.path().join("state").join(format!("{cell}-examples"));
    let frames = supervisor::examples::kept_frames(&kept);
    assert!(
        !frames.is_empty(),
        "the cell kept the answered frames\n{out}"
    );
    // Among them the frame of an answer the matcher's refinement confirmed.
    assert!(
        frames.iter().any(|(_, dir, _)| {
            std::fs::read_to_string(dir.join("truth.toml"))
                .is_ok_and(|t| t.contains("the pose given, refined by the matcher"))
        }),
        "no operator-confirmed frame kept: {frames:?}"
    );
    let before = evaluate(&cfg, &kept);
    assert!(
        !before.is_empty() && before.iter().all(|j| j.2 && !j.1),
        "the gate refused every pose the operator gave: {before:?}\n{out}"
    );
    // `pickcell calibrate --from-journal` of this cell, into `out` (default: its calibrations).
    let refit = |out: Option<&Path>| {
        let mut args = vec![
            "calibrate",
            "--config",
            cfg.to_str().unwrap(),
            "--part",
            "calibration-block",
            "--samples",
            "8",
            "--from-journal",
            "--cell",
            &cell,
        ];
        if let Some(o) = out {
            args.extend(["--out", o.to_str().unwrap()]);
        }
        let (status, text, err) = wait_output(spawn_pickcell(&args), Duration::from_secs(600));
        assert!(status.success(), "{text}\n{err}");
    };
    refit(None);
    let file = std::fs::read_to_string(calib.join("calibration-block.toml")).unwrap();
    assert!(file.contains("the cell's kept frames"), "{file}");
    let after = evaluate(&cfg, &kept);
    assert_eq!(before.len(), after.len(), "{before:?} {after:?}");
    // Every kept frame looks likelier right than before, and a frame refused before is now
    // accepted at the same level.
    assert!(
        before.iter().zip(&after).all(|(b, a)| a.2 && a.0 > b.0),
        "{before:?} → {after:?}"
    );
    assert!(after.iter().any(|a| a.1), "{before:?} → {after:?}");
    // Refitting is reproducible from its inputs.
    let again = d.path().join("again");
    refit(Some(&again));
    assert_eq!(
        file,
        std::fs::read_to_string(again.join("calibration-block.toml")).unwrap()
    );
}

#[test]
fn a_part_no_plan_can_reach_ends_in_randomize_and_the_order_gives_up_cleanly() {
    let d = tempfile::tempdir().unwrap();
    // Fingers that open 20 mm cannot hold a 40 mm block in any grasp: no plan, with a small σ.
    let cfg = config(
        d.path(),
        calibration(),
        2,
        1,
        2,
        &[("max-opening-mm = 85", "max-opening-mm = 20")],
    );
    let cell = unique_cell("randomize");
    let (ok, out) = run_order(&cfg, &cell);
    assert!(
        !ok,
        "an order that could not be delivered is not a success\n{out}"
    );
    assert!(out.contains("randomize-bin          2"), "{out}");
    assert!(out.contains("GAVE UP"), "{out}");
    assert!(out.contains("parts delivered        0 of 1"), "{out}");
    let j = journal(d.path(), &cell);
    assert_eq!(count_rows(&j, "randomizations").unwrap(), 2);
    assert_eq!(
        world(d.path(), &cell).randomizations,
        2,
        "the arm re-piled the bin"
    );
    // Finished, but the journal says it is incomplete; it is not resumed as unfinished.
    let text = supervisor::journal::describe(&j, 5).unwrap();
    assert!(
        text.contains("order 1 (incomplete)") && text.contains("gave-up"),
        "{text}"
    );
    let (_j, unfinished, _) = supervisor::journal::Journal::open(&j).unwrap();
    assert!(unfinished.is_empty());
}

#[test]
fn a_daemon_killed_mid_order_resumes_without_losing_or_repeating_a_part() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path(), calibration(), 4, 3, 20, &[]);
    let cell = unique_cell("resume");
    let j = journal(d.path(), &cell);
    let daemon = spawn_order(&cfg, &cell);
    let pid = daemon.id();
    // Kill it once the first part is delivered and the next pick is under way (or, failing
    // that, right after the first delivery): any point must be safe.
    let started = wait_until(Duration::from_secs(240), || {
        read_picks(&j)
            .map(|p| {
                p.iter()
                    .filter(|x| x.4.as_deref() == Some("success"))
                    .count()
                    >= 1
                    && p.iter().any(|x| x.4.is_none())
            })
            .unwrap_or(false)
    });
    let kids = children_of(pid);
    signal(pid, libc::SIGKILL);
    let (_, _, err1) = wait_output(daemon, Duration::from_secs(30));
    assert!(started, "the first run never got to a second pick\n{err1}");
    // The stages follow their supervisor (SIGTERM on parent death).
    assert!(wait_until(Duration::from_secs(20), || kids
        .iter()
        .all(|k| !alive(*k))));
    let before = read_picks(&j).unwrap();
    let (ok, out) = run_order(&cfg, &cell);
    assert!(ok, "{out}");
    assert!(out.contains("order mode, resumed"), "{out}");
    check_deliveries(d.path(), &cell, 3, &out);
    assert_eq!(world(d.path(), &cell).parts.len(), 1, "{out}");
    // Cycle ids are unique over both runs: the second run's picks come after the first's.
    let after = read_picks(&j).unwrap();
    let max_before = before.iter().map(|p| p.0).max().unwrap();
    assert!(
        after
            .iter()
            .filter(|p| !before.iter().any(|b| b.0 == p.0))
            .all(|p| p.0 > max_before),
        "{before:?}\n{after:?}"
    );
}

#[test]
fn orders_are_submitted_to_and_reported_by_the_running_daemon() {
    let d = tempfile::tempdir().unwrap();
    // No configured order: the daemon starts idle and waits for submissions.
    let cfg = config(
        d.path(),
        calibration(),
        3,
        1,
        20,
        &[(
            "items = [\n    { part = \"calibration-block\", count = 1, accuracy-mm = 2.0 },\n]",
            "items = []",
        )],
    );
    let cell = unique_cell("control");
    let c = cfg.to_str().unwrap();
    let daemon = start_cell(&cell, &["--config", c], 4);
    let client = |args: &[&str]| {
        let mut all = args.to_vec();
        all.extend_from_slice(&["--config", c, "--cell", &cell]);
        wait_output(spawn_pickcell(&all), Duration::from_secs(30))
    };
    let ready = wait_until(Duration::from_secs(30), || {
        let (ok, out, _) = client(&["status"]);
        ok.success() && out.contains("no order")
    });
    assert!(ready, "the daemon never answered status");
    // A bad order file is refused with the reason, and nothing is queued.
    let bad = d.path().join("bad.toml");
    std::fs::write(&bad, "items = [{ part = \"sprocket\", count = 1 }]\n").unwrap();
    let (ok, _, err) = client(&["order", "submit", bad.to_str().unwrap()]);
    assert!(
        !ok.success() && err.contains("unknown part 'sprocket'"),
        "{err}"
    );
    let good = d.path().join("order.toml");
    std::fs::write(
        &good,
        "items = [{ part = \"calibration-block\", count = 1, accuracy-mm = 3.0 }]\n",
    )
    .unwrap();
    let (ok, out, err) = client(&["order", "submit", good.to_str().unwrap()]);
    assert!(ok.success(), "{out}\n{err}");
    assert!(out.contains("order 1 accepted: 1 parts"), "{out}");
    let j = journal(d.path(), &cell);
    let delivered = wait_until(Duration::from_secs(120), || {
        read_picks(&j)
            .map(|p| p.iter().any(|x| x.4.as_deref() == Some("success")))
            .unwrap_or(false)
    });
    assert!(delivered, "the submitted order was not worked on");
    let idle = wait_until(Duration::from_secs(30), || {
        let (_, out, _) = client(&["status"]);
        out.contains("no order; idle; 1 parts delivered this run")
    });
    assert!(idle, "{:?}", client(&["status"]));
    signal(daemon.id(), libc::SIGTERM);
    let (status, out, err) = wait_output(daemon, Duration::from_secs(30));
    assert!(status.success(), "{out}\n{err}");
    assert!(
        out.contains("parts delivered        1 of 1 ordered (1 orders finished)"),
        "{out}"
    );
    // A part of an order submitted later still gets its characterised strategy.
    assert!(
        !err.contains("no fine-positioning characterisation"),
        "{err}"
    );
    assert!(err.contains("meets 3.00 mm / 2.00°"), "{err}");
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
    // Without a daemon the client says so instead of waiting.
    let (ok, _, err) = client(&["status"]);
    assert!(
        !ok.success() && err.contains("no daemon is running"),
        "{err}"
    );
}

/// The child of `pid` running `pickcell stage NAME`.
fn stage_pid(pid: u32, name: &str) -> Option<u32> {
    children_of(pid).into_iter().find(|c| {
        std::fs::read(format!("/proc/{c}/cmdline"))
            .map(|b| {
                let args: Vec<&[u8]> = b.split(|x| *x == 0).collect();
                args.windows(2)
                    .any(|w| w[0] == b"stage" && w[1] == name.as_bytes())
            })
            .unwrap_or(false)
    })
}

#[test]
fn an_arm_stage_killed_mid_pick_is_restarted_and_the_pick_settled_from_the_world() {
    let d = tempfile::tempdir().unwrap();
    let cfg = config(d.path(), calibration(), 3, 2, 20, &[]);
    let cell = unique_cell("armkill");
    let j = journal(d.path(), &cell);
    let daemon = spawn_order(&cfg, &cell);
    let pid = daemon.id();
    let picking = wait_until(Duration::from_secs(240), || {
        read_picks(&j)
            .map(|p| p.iter().any(|x| x.4.is_none()))
            .unwrap_or(false)
    });
    let arm = stage_pid(pid, "arm");
    if let Some(a) = arm {
        signal(a, libc::SIGKILL);
    }
    let (status, out, err) = wait_output(daemon, Duration::from_secs(300));
    assert!(
        picking && arm.is_some(),
        "no pick under way to interrupt\n{err}"
    );
    assert!(status.success(), "{out}\n{err}");
    assert!(err.contains("stage restarted stage=arm"), "{err}");
    assert!(
        err.contains("pick interrupted by the arm stage's death; settled from the world's record"),
        "{err}"
    );
    assert!(out.contains("parts delivered        2 of 2"), "{out}");
    check_deliveries(d.path(), &cell, 2, &out);
    assert_eq!(world(d.path(), &cell).parts.len(), 1);
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

#[test]
fn a_stage_over_its_restart_budget_holds_the_cell_and_status_says_why() {
    let d = tempfile::tempdir().unwrap();
    // The arm process crashes 200 ms after each start: after three deaths the cell holds.
    let fault = format!(
        "[stages]\narm = {{ command = [\"{}\", \"--crash-after-ms\", \"200\"] }}\n# [stages]",
        env!("CARGO_BIN_EXE_fault_stage")
    );
    let cfg = config(
        d.path(),
        calibration(),
        3,
        1,
        20,
        &[
            (
                "items = [\n    { part = \"calibration-block\", count = 1, accuracy-mm = 2.0 },\n]",
                "items = []",
            ),
            ("max-restarts = 3", "max-restarts = 2"),
            ("# [stages]", fault.as_str()),
        ],
    );
    let cell = unique_cell("hold");
    let c = cfg.to_str().unwrap();
    let daemon = start_cell(&cell, &["--config", c], 4);
    let pid = daemon.id();
    let status = || {
        wait_output(
            spawn_pickcell(&["status", "--config", c, "--cell", &cell]),
            Duration::from_secs(30),
        )
        .1
    };
    let held = wait_until(Duration::from_secs(60), || status().contains("HOLD"));
    let text = status();
    assert!(held, "{text}");
    assert!(
        text.contains("stage 'arm' failed 3 times") && text.contains("the cell holds"),
        "{text}"
    );
    assert!(alive(pid), "the daemon holds instead of exiting");
    signal(pid, libc::SIGTERM);
    let (code, out, err) = wait_output(daemon, Duration::from_secs(60));
    assert!(!code.success(), "{out}\n{err}");
    assert!(
        out.contains("HOLD") && out.contains("parts delivered"),
        "{out}"
    );
    assert!(leftovers(&cell).is_empty(), "{:?}", leftovers(&cell));
}

/// A cell whose first look asks a person (no automatic search) and that no simulated operator
/// answers: only a station can. Deadlines and budgets (matcher, gate, planner) are generous: on a
/// loaded machine the planner's anytime search for the answered pose was cut short at its
/// 300 ms ("no plan" → re-pile → a second request nobody answers); the test is about the page.
fn station_config(dir: &Path) -> PathBuf {
    config(
        dir,
        calibration(),
        2,
        1,
        8,
        &[
            ("automatic = true", "automatic = false"),
            ("kind = \"sim\"\ndelay-ms", "kind = \"none\"\ndelay-ms"),
            ("cycle-deadline-ms = 2000", "cycle-deadline-ms = 20000"),
            (
                "heartbeat-timeout-ms = 3000",
                "heartbeat-timeout-ms = 15000",
            ),
            ("budget-ms = 1000", "budget-ms = 8000"),
            ("budget-ms = 300", "budget-ms = 5000"),
        ],
    )
}

/// `pickcell operator-station` for cell `cell` only, with its address.
fn start_station(cfg: &Path, cell: &str) -> (std::process::Child, String) {
    let mut station = spawn_pickcell(&[
        "operator-station",
        "--config",
        cfg.to_str().unwrap(),
        "--bind",
        "127.0.0.1:0",
        "--cells",
        cell,
    ]);
    let url = station_url(&mut station);
    (station, url)
}

/// The station's address from its first line of output ("operator station: URL").
fn station_url(child: &mut std::process::Child) -> String {
    use std::io::BufRead;
    let out = child.stdout.take().unwrap();
    let mut line = String::new();
    std::io::BufReader::new(out).read_line(&mut line).unwrap();
    line.trim()
        .strip_prefix("operator station: ")
        .unwrap_or_else(|| panic!("no address in {line:?}"))
        .to_string()
}

/// The answer a person gives for the instance of `part` nearest `near` (or the first): its
/// position, resting face and yaw, as the page's controls hold them.
fn true_answer(w: &hw::world::WorldState, part: &str, parts_dir: &Path) -> serde_json::Value {
    let p = w.parts.iter().find(|p| p.part == part).unwrap();
    let iso = hw::geom::iso_from_row_major(&p.base_from_part, 1e-6).unwrap();
    let model = hw::part::PartModel::load(parts_dir, part).unwrap();
    let mut faces = hw::scene::stable_orientations(&model);
    faces.sort_by(|a, b| b.1.total_cmp(&a.1));
    let faces: Vec<_> = faces.into_iter().map(|f| f.0).collect();
    let (face, yaw, _) = operator::desk::face_and_yaw(&iso.rotation, &faces).unwrap();
    let t = iso.translation.vector * 1e3;
    serde_json::json!({"found": true, "x_mm": t.x, "y_mm": t.y, "z_mm": t.z, "yaw_deg": yaw, "face": face})
}

#[test]
fn a_person_answers_through_the_operator_station_and_the_order_completes() {
    let d = tempfile::tempdir().unwrap();
    // No simulated operator and no automatic search: the first look asks a person, and only
    // the station can answer.
    let cfg = station_config(d.path());
    let cell = unique_cell("station");
    let (station, url) = start_station(&cfg, &cell);
    let base = url.split("/?").next().unwrap().to_string();
    let token = url.split("token=").nth(1).unwrap().to_string();
    // Without the token the page and its API refuse.
    assert_eq!(http("GET", &format!("{base}/"), "").0, 401);
    assert_eq!(http("GET", &format!("{base}/api/state"), "").0, 401);
    assert_eq!(
        http("GET", &format!("{base}/api/state?token=wrong{token}"), "").0,
        401
    );
    let (code, page) = http("GET", &url, "");
    assert_eq!(code, 200);
    assert!(page.contains("pickcell operator station"));

    let run = spawn_order(&cfg, &cell);
    let state = |t: &str| {
        let (c, b) = http("GET", &format!("{base}/api/state?token={t}"), "");
        assert_eq!(c, 200, "{b}");
        serde_json::from_str::<serde_json::Value>(&b).unwrap()
    };
    let mut req = serde_json::Value::Null;
    let seen = wait_until(Duration::from_secs(120), || {
        let s = state(&token);
        match s["requests"]
            .as_array()
            .and_then(|r| r.iter().find(|q| q["cell"] == cell.as_str()))
        {
            Some(q) => {
                req = q.clone();
                true
            }
            None => {
                std::thread::sleep(Duration::from_millis(200));
                false
            }
        }
    });
    assert!(seen, "no request reached the station");
    assert_eq!(req["part"], "calibration-block");
    // Request → page: measured from the supervisor's send stamp to the first page served.
    let lat = &state(&token)["request_to_page_ms"];
    assert!(lat["requests"].as_u64() >= Some(1), "{lat}");
    assert!(lat["p50"].as_f64().is_some_and(|ms| ms >= 0.0), "{lat}");
    // A page that has the current state waits for a change (at most a second), then gets the
    // state again, never an older one.
    let v = state(&token)["version"].as_u64().unwrap();
    let (c, b) = http(
        "GET",
        &format!("{base}/api/state?token={token}&after={v}"),
        "",
    );
    assert_eq!(c, 200, "{b}");
    let later: serde_json::Value = serde_json::from_str(&b).unwrap();
    assert!(later["version"].as_u64().unwrap() >= v, "{later}");
    assert!(req["faces"].as_u64().unwrap() >= 1, "{req}");
    let cycle = req["cycle"].as_u64().unwrap();
    // The image is served.
    let (c, _) = http(
        "GET",
        &format!("{base}/api/image?cell={cell}&cycle={cycle}&token={token}"),
        "",
    );
    assert_eq!(c, 200);
    // A bad answer is refused and the request stays open.
    let post = |v: &serde_json::Value| {
        http(
            "POST",
            &format!("{base}/api/answer?token={token}"),
            &v.to_string(),
        )
    };
    let mut bad = true_answer(
        &world(d.path(), &cell),
        "calibration-block",
        &repo().join("config/parts"),
    );
    bad["cell"] = cell.as_str().into();
    bad["cycle"] = cycle.into();
    let mut far = bad.clone();
    far["x_mm"] = 5000.0.into();
    let (c, b) = post(&far);
    assert_eq!(c, 409, "{b}");
    assert!(b.contains("outside the arm's workspace"), "{b}");
    // The person's answer: the part where it lies, face and yaw as a person sets them.
    let (c, b) = post(&bad);
    assert_eq!(c, 200, "{b}");
    // The same answer again: the request is closed.
    let (c, b) = post(&bad);
    assert_eq!(c, 409, "{b}");
    assert!(b.contains("closed (answered by web:127.0.0.1)"), "{b}");

    let (status, out, err) = wait_output(run, Duration::from_secs(300));
    assert!(status.success(), "{out}\n{err}");
    assert!(out.contains("parts delivered        1 of 1"), "{out}");
    assert!(
        out.contains("interventions          1 asked, 1 answered with a pose"),
        "{out}"
    );
    // The journal says who answered.
    let who = supervisor::journal::intervention_operators(&journal(d.path(), &cell)).unwrap();
    assert_eq!(who, ["web:127.0.0.1"]);
    // The station notices the cell stopped, detaches and cleans up after it.
    let c = runtime::Cell::new(&cell).unwrap();
    assert!(
        wait_until(Duration::from_secs(10), || leftovers(&cell).is_empty()),
        "alive {:?} {:?}",
        c.alive_node_names(),
        leftovers(&cell),
    );
    signal(station.id(), libc::SIGTERM);
    let (st, _, serr) = wait_output(station, Duration::from_secs(30));
    assert!(st.success(), "{serr}");
    assert!(
        leftovers(&cell).is_empty(),
        "{:?}\n{serr}",
        leftovers(&cell)
    );
}

/// A WebDriver session of a headless Chromium (Debian's chromium and chromium-driver, installed by
/// `tools/setup.sh`), spoken to over plain HTTP.
struct Browser {
    driver: std::process::Child,
    base: String,
}

impl Browser {
    fn start() -> Browser {
        let port = std::net::TcpListener::bind("127.0.0.1:0")
            .unwrap()
            .local_addr()
            .unwrap()
            .port();
        let driver = std::process::Command::new("chromedriver")
            .arg(format!("--port={port}"))
            .stdout(std::process::Stdio::null())
            .stderr(std::process::Stdio::null())
            .spawn()
            .expect("chromedriver (run tools/setup.sh: it installs chromium and chromium-driver)");
        let url = format!("http://127.0.0.1:{port}");
        assert!(
            wait_until(Duration::from_secs(20), || std::net::TcpStream::connect(
                format!("127.0.0.1:{port}")
            )
            .is_ok()),
            "chromedriver did not start"
        );
        let caps = serde_json::json!({"capabilities": {"alwaysMatch": {"goog:chromeOptions": {
            "args": ["--headless=new", "--no-sandbox", "--disable-gpu", "--window-size=1400,1100"]}}}});
        let (c, b) = http("POST", &format!("{url}/session"), &caps.to_string());
        assert_eq!(c, 200, "{b}");
        let v: serde_json::Value = serde_json::from_str(&b).unwrap();
        let id = v["value"]["sessionId"].as_str().unwrap().to_string();
        Browser {
            driver,
            base: format!("{url}/session/{id}"),
        }
    }

    fn call(&self, method: &str, path: &str, body: serde_json::Value) -> serde_json::Value {
        let body = if body.is_null() {
            String::new()
        } else {
            body.to_string()
        };
        let (c, b) = http(method, &format!("{}{path}", self.base), &body);
        assert_eq!(c, 200, "{method} {path}: {b}");
        serde_json::from_str::<serde_json::Value>(&b).unwrap()["value"].clone()
    }

    fn go(&self, url: &str) {
        self.call("POST", "/url", serde_json::json!({ "url": url }));
    }

    /// The element matching CSS `sel`, once there.
    fn find(&self, sel: &str) -> String {
        let mut id = None;
        wait_until(Duration::from_secs(60), || {
            let (c, b) = http(
                "POST",
                &format!("{}/element", self.base),
                &serde_json::json!({"using": "css selector", "value": sel}).to_string(),
            );
            if c == 200 {
                let v: serde_json::Value = serde_json::from_str(&b).unwrap();
                id = v["value"]
                    .as_object()
                    .and_then(|o| o.values().next())
                    .and_then(|e| e.as_str())
                    .map(str::to_string);
            }
            id.is_some()
        });
        id.unwrap_or_else(|| panic!("no element {sel}"))
    }

    fn click(&self, el: &str) {
        self.call(
            "POST",
            &format!("/element/{el}/click"),
            serde_json::json!({}),
        );
    }

    /// Clicks what matches CSS `sel` (found again if the page re-drew it in between).
    fn click_css(&self, sel: &str) {
        let mut last = String::new();
        let ok = wait_until(Duration::from_secs(30), || {
            let el = self.find(sel);
            let (c, b) = http("POST", &format!("{}/element/{el}/click", self.base), "{}");
            last = b;
            c == 200
        });
        assert!(ok, "could not click {sel}: {last}");
    }

    fn text(&self, el: &str) -> String {
        self.call(
            "GET",
            &format!("/element/{el}/text"),
            serde_json::Value::Null,
        )
        .as_str()
        .unwrap_or_default()
        .to_string()
    }

    fn script(&self, js: &str) -> serde_json::Value {
        self.call(
            "POST",
            "/execute/sync",
            serde_json::json!({"script": js, "args": []}),
        )
    }

    /// A real pointer click at (x, y) CSS pixels from the top-left corner of element `el`.
    fn click_at(&self, el: &str, x: f64, y: f64) {
        let r = self.call(
            "GET",
            &format!("/element/{el}/rect"),
            serde_json::Value::Null,
        );
        let (w, h) = (r["width"].as_f64().unwrap(), r["height"].as_f64().unwrap());
        // W3C actions: offsets from the element's centre.
        let (dx, dy) = ((x - w / 2.0).round() as i64, (y - h / 2.0).round() as i64);
        let origin = serde_json::json!({"element-6066-11e4-a52e-4f735466cecf": el});
        self.call(
            "POST",
            "/actions",
            serde_json::json!({"actions": [{"type": "pointer", "id": "mouse", "parameters": {"pointerType": "mouse"},
                "actions": [
                    {"type": "pointerMove", "origin": origin, "x": dx, "y": dy},
                    {"type": "pointerDown", "button": 0},
                    {"type": "pointerUp", "button": 0}]}]}),
        );
    }

    fn screenshot(&self, path: &Path) {
        let v = self.call("GET", "/screenshot", serde_json::Value::Null);
        let b64 = v.as_str().unwrap();
        if let Some(dir) = path.parent() {
            std::fs::create_dir_all(dir).unwrap();
        }
        std::fs::write(path, base64_decode(b64)).unwrap();
    }
}

impl Drop for Browser {
    fn drop(&mut self) {
        let _ = http("DELETE", &self.base, "");
        let _ = self.driver.kill();
        let _ = self.driver.wait();
    }
}

fn base64_decode(s: &str) -> Vec<u8> {
    let val = |c: u8| match c {
        b'A'..=b'Z' => c - b'A',
        b'a'..=b'z' => c - b'a' + 26,
        b'0'..=b'9' => c - b'0' + 52,
        b'+' => 62,
        _ => 63,
    };
    let bytes: Vec<u8> = s
        .bytes()
        .filter(|c| *c != b'=' && !c.is_ascii_whitespace())
        .collect();
    let mut out = Vec::new();
    for chunk in bytes.chunks(4) {
        let mut n = 0u32;
        for (i, c) in chunk.iter().enumerate() {
            n |= (val(*c) as u32) << (18 - 6 * i);
        }
        for i in 0..chunk.len().saturating_sub(1) {
            out.push((n >> (16 - 8 * i)) as u8);
        }
    }
    out
}

/// The pixel (u, v) of the organised cloud `ply` whose point is horizontally nearest `at` (m).
fn pixel_of(ply: &Path, at: [f64; 3]) -> (u32, u32) {
    let c = hw::ply::read_cloud(ply, 1 << 26).unwrap();
    let (i, _) = c
        .points
        .iter()
        .enumerate()
        .filter(|(_, p)| p.is_valid())
        .map(|(i, p)| {
            (
                i,
                (p.x as f64 - at[0]).powi(2) + (p.y as f64 - at[1]).powi(2),
            )
        })
        .min_by(|a, b| a.1.total_cmp(&b.1))
        .unwrap();
    (i as u32 % c.width, i as u32 / c.width)
}

#[test]
fn in_a_real_browser_a_person_places_the_part_and_the_order_completes() {
    let d = tempfile::tempdir().unwrap();
    let cfg = station_config(d.path());
    let cell = unique_cell("browser");
    let (station, url) = start_station(&cfg, &cell);
    let base = url.split("/?").next().unwrap().to_string();
    // A figure in the state folder (as `pickcell sweep uncertainty --out` can put one there):
    // the page offers it.
    std::fs::create_dir_all(d.path().join("state")).unwrap();
    std::fs::copy(
        repo().join("config/fine-positioning/calibration-block-fig26.png"),
        d.path().join("state/calibration-block-fig26.png"),
    )
    .unwrap();
    let browser = Browser::start();
    // Without the token the page refuses.
    browser.go(&format!("{base}/"));
    let body = browser.script("return document.body.innerText;");
    assert!(
        body.as_str()
            .unwrap_or_default()
            .contains("missing or wrong token"),
        "{body}"
    );
    browser.go(&url);
    let run = spawn_order(&cfg, &cell);
    let t_run = std::time::Instant::now();
    // The request appears in the queue; the person opens it.
    let row = format!("tr.req[data-cell='{cell}']");
    browser.find(&row);
    let shown_s = t_run.elapsed().as_secs_f64();
    browser.click_css(&row);
    let img = browser.find("#img");
    assert!(wait_until(Duration::from_secs(30), || {
        browser
        .script("return document.getElementById('img').complete && document.getElementById('img').naturalWidth > 0;")
        .as_bool()
        .unwrap_or(false)
    }));
    // Where the part is: the person sees it in the image; the test knows it from the truth.
    let w = world(d.path(), &cell);
    let truth = true_answer(&w, "calibration-block", &repo().join("config/parts"));
    let at = [
        truth["x_mm"].as_f64().unwrap() * 1e-3,
        truth["y_mm"].as_f64().unwrap() * 1e-3,
        truth["z_mm"].as_f64().unwrap() * 1e-3,
    ];
    let cycle: u64 = browser
        .script(&format!(
            "return document.querySelector(\"tr.req[data-cell='{cell}']\").dataset.cycle;"
        ))
        .as_str()
        .unwrap()
        .parse()
        .unwrap();
    let ply = d
        .path()
        .join("state")
        .join(format!("{cell}-interventions"))
        .join(format!("cycle-{cycle}.ply"));
    let (u, v) = pixel_of(&ply, at);
    let scale = browser
        .script("const i = document.getElementById('img'); return i.clientWidth / i.naturalWidth;")
        .as_f64()
        .unwrap();
    let title = supervisor::intervention::INTERVENTION_TITLE_PX as f64;
    browser.click_at(
        &img,
        (u as f64 + 0.5) * scale,
        (v as f64 + title + 0.5) * scale,
    );
    let msg = browser.find("#msg");
    assert!(
        wait_until(Duration::from_secs(10), || browser
            .text(&msg)
            .contains("placed at pixel")),
        "{}",
        browser.text(&msg)
    );
    // The page now holds the point under the click; the person sets face and yaw.
    let x: f64 = browser
        .script("return Number(document.getElementById('x').value);")
        .as_f64()
        .unwrap();
    assert!(
        (x - truth["x_mm"].as_f64().unwrap()).abs() < 30.0,
        "{x} vs {truth}"
    );
    // The 3D view holds the request's cloud.
    let drawn = |what: &str, more_than: f64| {
        wait_until(Duration::from_secs(30), || {
            browser
                .script(&format!(
                    "return Number(document.getElementById('view3d').dataset.{what});"
                ))
                .as_f64()
                .is_some_and(|n| n > more_than)
        })
    };
    assert!(drawn("cloudPoints", 1000.0), "the 3D view drew no cloud");
    browser.script(&format!(
        "document.getElementById('face').value = '{}'; document.getElementById('yaw').value = '{:.0}'; document.getElementById('yaw').dispatchEvent(new Event('input'));",
        truth["face"], truth["yaw_deg"].as_f64().unwrap()
    ));
    // ...and the part where this answer puts it: around the clicked point, below the top.
    assert!(drawn("modelPoints", 10.0), "the 3D view drew no part");
    let centre = || -> Vec<f64> {
        let v = browser.script("return v3.centre;");
        v.as_array()
            .map(|a| a.iter().filter_map(|x| x.as_f64()).collect())
            .unwrap_or_default()
    };
    let near_truth = |c: &[f64]| {
        c.len() == 3
            && ["x_mm", "y_mm", "z_mm"]
                .iter()
                .enumerate()
                .all(|(k, key)| (c[k] - truth[key].as_f64().unwrap()).abs() < 30.0)
    };
    assert!(
        wait_until(Duration::from_secs(10), || near_truth(&centre())),
        "the part drawn at {:?}, the truth at {truth}",
        centre()
    );
    // The cell view: the daemon's order progress and every stage's heartbeat.
    let cells = browser.find("#cells");
    assert!(
        wait_until(Duration::from_secs(10), || {
            let t = browser.text(&cells);
            t.contains("0 of 1 parts of the current order delivered")
                && ["ingest", "matcher", "gate", "arm"]
                    .iter()
                    .all(|s| t.contains(&format!("{s} (pid")))
                && t.contains("alive")
        }),
        "{}",
        browser.text(&cells)
    );
    // The figure is listed and its picture served.
    assert!(
        wait_until(Duration::from_secs(10), || {
            browser
            .script("const i = document.getElementById('figimg'); return document.getElementById('figure').value === 'calibration-block-fig26.png' && i.complete && i.naturalWidth > 0;")
            .as_bool()
            .unwrap_or(false)
        }),
        "the figure was not shown"
    );
    if let Ok(dir) = std::env::var("PICKCELL_SCREENSHOTS") {
        browser.screenshot(&Path::new(&dir).join("operator-station-request.png"));
    }
    browser.click(&browser.find("#send"));
    assert!(
        wait_until(Duration::from_secs(10), || browser
            .text(&msg)
            .contains("sent to cell")),
        "{}",
        browser.text(&msg)
    );
    let (status, out, err) = wait_output(run, Duration::from_secs(300));
    assert!(status.success(), "{out}\n{err}");
    assert!(out.contains("parts delivered        1 of 1"), "{out}");
    assert!(
        out.contains("interventions          1 asked, 1 answered with a pose"),
        "{out}"
    );
    if let Ok(dir) = std::env::var("PICKCELL_SCREENSHOTS") {
        browser.screenshot(&Path::new(&dir).join("operator-station-cell.png"));
    }
    eprintln!("request shown in the page {shown_s:.2} s after the cell started");
    drop(browser);
    signal(station.id(), libc::SIGTERM);
    let (st, _, serr) = wait_output(station, Duration::from_secs(30));
    assert!(st.success(), "{serr}");
    assert!(
        wait_until(Duration::from_secs(10), || leftovers(&cell).is_empty()),
        "{:?}",
        leftovers(&cell)
    );
}
