//! The live operations measured on a streaming cell (default config, release build):
//! `cellbench swap` (planner hot-swaps: command → active, cycles lost or missed, releases of an
//! inactive generation, checked from the bench's own subscription to the releases) and
//! `cellbench probe` (capture → release p99 with and without a probe attached, alternating
//! windows in one run, and repeated attach/detach).

use crate::faults::quantile;
use anyhow::{Context, Result, bail};
use shared_types::{CycleReport, Release, catalogue};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Child, Command, Stdio};
use std::time::{Duration, Instant};

/// A streaming cell started by the bench; SIGINT and reaped on drop.
pub(crate) struct StreamCell {
    child: Option<Child>,
    pub(crate) name: String,
}

impl StreamCell {
    pub(crate) fn start(pickcell: &Path, hz: f64, tag: &str) -> Result<StreamCell> {
        let name = format!("{tag}{}", std::process::id());
        let mut child = Command::new(pickcell)
            .args(["run", "--stream", &hz.to_string(), "--cell", &name])
            .current_dir(Path::new(env!("CARGO_MANIFEST_DIR")).join("../.."))
            .stdin(Stdio::null())
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()
            .with_context(|| format!("starting {}", pickcell.display()))?;
        // The log goes to a file (a full pipe would stall the cell).
        let log_path = std::env::temp_dir().join(format!("{name}.log"));
        let mut log = std::fs::File::create(&log_path)?;
        let stderr = child.stderr.take().context("no stderr")?;
        std::thread::spawn(move || {
            use std::io::Write;
            for line in BufReader::new(stderr).lines().map_while(Result::ok) {
                let _ = writeln!(log, "{line}");
            }
        });
        println!("(the cell's log: {})", log_path.display());
        Ok(StreamCell {
            child: Some(child),
            name,
        })
    }

    /// `pickcell status` until it answers with a released plan, or `limit`.
    pub(crate) fn wait_released(&self, pickcell: &Path, limit: Duration) -> Result<()> {
        let t0 = Instant::now();
        while t0.elapsed() < limit {
            let out = Command::new(pickcell)
                .args(["status", "--cell", &self.name])
                .output()?;
            let s = String::from_utf8_lossy(&out.stdout);
            if s.contains(" released") && !s.contains(" 0 released") {
                return Ok(());
            }
            std::thread::sleep(Duration::from_millis(500));
        }
        bail!("the cell released no plan within {limit:?}")
    }

    /// The daemon's process id (0 once stopped).
    pub(crate) fn pid(&self) -> u32 {
        self.child.as_ref().map_or(0, Child::id)
    }

    /// Stops the cell; its summary.
    pub(crate) fn stop(mut self) -> Result<String> {
        let child = self.child.take().context("stopped twice")?;
        // SAFETY: SIGINT to the daemon this bench started and has not reaped.
        unsafe {
            libc::kill(child.id() as i32, libc::SIGINT);
        }
        let out = child.wait_with_output()?;
        Ok(String::from_utf8_lossy(&out.stdout).into_owned())
    }
}

impl Drop for StreamCell {
    fn drop(&mut self) {
        if let Some(mut c) = self.child.take() {
            // SAFETY: as in stop.
            unsafe {
                libc::kill(c.id() as i32, libc::SIGINT);
            }
            let _ = c.wait();
        }
    }
}

/// `cellbench swap`: `n` swaps alternating two planner settings on a cell streaming at `hz`.
pub fn swaps(pickcell: &Path, n: usize, hz: f64) -> Result<()> {
    let cell = StreamCell::start(pickcell, hz, "swapbench")?;
    cell.wait_released(pickcell, Duration::from_secs(120))?;
    // The bench's own view of what was released (a passive subscriber, like a probe).
    let c = runtime::Cell::new(&cell.name)?;
    // An observer's node name, so the cell tells it from its own processes.
    let node = c.node(&format!("probe-swapbench-{}", std::process::id()))?;
    let releases = c.subscriber::<Release>(&node, &catalogue::RELEASES)?;
    let mut seen: Vec<Release> = Vec::new();
    let drain = |seen: &mut Vec<Release>| {
        while let Ok(Some(r)) = releases.receive() {
            seen.push(*r);
        }
    };
    println!(
        "swap: {n} swaps of the planner (planner.trials 100 ↔ 80) on the default cell streaming at {hz} Hz"
    );
    // (generation, first cycle) of each promotion.
    let mut boundaries: Vec<(u64, u64)> = vec![(1, 0)];
    let mut active_ms = Vec::new();
    let mut aborted = Vec::new();
    let mut truth = (0u32, 0u32);
    for i in 0..n {
        let trials = if i % 2 == 0 { 80 } else { 100 };
        let mut child = Command::new(pickcell)
            .args([
                "swap",
                "planner",
                "--cell",
                &cell.name,
                "--json",
                "--set",
                &format!("planner.trials={trials}"),
            ])
            .stdout(Stdio::piped())
            .stderr(Stdio::piped())
            .spawn()?;
        // Read releases while the swap runs.
        let out = loop {
            drain(&mut seen);
            if child.try_wait()?.is_some() {
                break child.wait_with_output()?;
            }
            std::thread::sleep(Duration::from_millis(10));
        };
        let text = String::from_utf8_lossy(&out.stdout);
        let Some(v) = text
            .lines()
            .find_map(|l| serde_json::from_str::<serde_json::Value>(l).ok())
        else {
            aborted.push(format!(
                "swap {i}: {}",
                String::from_utf8_lossy(&out.stderr).trim()
            ));
            continue;
        };
        if v["outcome"] == "active" {
            active_ms.push(v["command_to_active_ms"].as_f64().unwrap_or(f64::NAN));
            let g = v["generation"].as_u64().unwrap_or(0);
            let msg = v["message"].as_str().unwrap_or_default();
            let b = msg
                .split("active from cycle ")
                .nth(1)
                .and_then(|r| r.split(' ').next())
                .and_then(|n| n.parse::<u64>().ok())
                .unwrap_or(u64::MAX);
            boundaries.push((g, b));
            // "…, 5 of 5 of its picks singulate in the simulated world": the shadow's truth.
            if let Some((a, b)) = msg
                .split(", ")
                .find(|p| p.contains("of its picks singulate"))
                .and_then(|p| {
                    let w: Vec<&str> = p.split(' ').collect();
                    Some((
                        w.first()?.parse::<u32>().ok()?,
                        w.get(2)?.parse::<u32>().ok()?,
                    ))
                })
            {
                truth.0 += a;
                truth.1 += b;
            }
        } else {
            aborted.push(format!("swap {i}: {}", v["message"]));
        }
        // Some cycles between swaps.
        let until = Instant::now() + Duration::from_millis(500);
        while Instant::now() < until {
            drain(&mut seen);
            std::thread::sleep(Duration::from_millis(10));
        }
    }
    drain(&mut seen);
    let summary = cell.stop()?;
    drop(releases);
    drop(node);
    // The last one out removes what iceoryx2 keeps for the cell.
    c.cleanup_dead_nodes();
    c.remove_leftovers();
    // A release is right if its generation was active for its cycle.
    let expected = |id: u64| {
        boundaries
            .iter()
            .rev()
            .find(|(_, b)| *b <= id)
            .map_or(1, |(g, _)| *g)
    };
    let wrong = seen
        .iter()
        .filter(|r| r.generation != expected(r.cycle_id))
        .count();
    let line = |key: &str| {
        summary
            .lines()
            .find(|l| l.trim_start().starts_with(key))
            .unwrap_or("")
            .trim()
            .to_string()
    };
    println!(
        "\n| swaps | active | aborted | command → active p50 / p99 / max ms | releases seen | of an inactive generation |"
    );
    println!("|---|---|---|---|---|---|");
    println!(
        "| {n} | {} | {} | {:.0} / {:.0} / {:.0} | {} | {wrong} |",
        active_ms.len(),
        aborted.len(),
        quantile(&active_ms, 0.5),
        quantile(&active_ms, 0.99),
        active_ms.iter().copied().fold(f64::NAN, f64::max),
        seen.len()
    );
    for a in &aborted {
        println!("  ABORTED {a}");
    }
    println!(
        "picks of the planners in shadow tried on the true scene: {} of {} singulate",
        truth.0, truth.1
    );
    println!(
        "the cell's accounting: {}; {}; {}",
        line("deadline misses"),
        if line("shed").is_empty() {
            "0 shed, 0 lost".to_string()
        } else {
            line("shed")
        },
        line("plans")
    );
    println!("\nthe cell's summary:\n{summary}");
    Ok(())
}

/// Capture → release of every released cycle reported while `f` runs.
fn releases_during(
    reports: &iceoryx2::port::subscriber::Subscriber<runtime::Ipc, CycleReport, ()>,
    dur: Duration,
    mut f: impl FnMut(),
) -> Vec<f64> {
    let mut v = Vec::new();
    let t0 = Instant::now();
    // Reports of cycles that ended before the window are not its.
    while let Ok(Some(_)) = reports.receive() {}
    while t0.elapsed() < dur {
        f();
        while let Ok(Some(r)) = reports.receive() {
            if r.release_ns > 0 {
                v.push(r.release_ns.saturating_sub(r.capture_ns) as f64 / 1e6);
            }
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    v
}

/// `cellbench probe`: windows of `window_s` without and with `pickcell probe` attached,
/// alternating (`rounds` of each), then `attaches` short attach/detach cycles.
pub fn probe_overhead(
    pickcell: &Path,
    hz: f64,
    window_s: f64,
    rounds: usize,
    attaches: usize,
) -> Result<()> {
    let cell = StreamCell::start(pickcell, hz, "probebench")?;
    cell.wait_released(pickcell, Duration::from_secs(120))?;
    let c = runtime::Cell::new(&cell.name)?;
    let node = c.node(&format!("probe-bench-{}", std::process::id()))?;
    let reports = c.subscriber::<CycleReport>(&node, &catalogue::CYCLE_REPORTS)?;
    let window = Duration::from_secs_f64(window_s);
    println!(
        "probe: default cell streaming at {hz} Hz; {rounds} × ({window_s} s without, {window_s} s with `pickcell probe` attached), then {attaches} attach/detach cycles"
    );
    let (mut without, mut with) = (Vec::new(), Vec::new());
    for _ in 0..rounds {
        without.extend(releases_during(&reports, window, || {}));
        let mut probe = Command::new(pickcell)
            .args([
                "probe",
                "--cell",
                &cell.name,
                "--json",
                "--duration",
                &format!("{}", window_s + 2.0),
            ])
            .stdout(Stdio::null())
            .stderr(Stdio::null())
            .spawn()?;
        // Let it attach before the window opens.
        std::thread::sleep(Duration::from_millis(500));
        with.extend(releases_during(&reports, window, || {}));
        let _ = probe.wait();
    }
    // Attach and detach over and over; the cycles go on.
    let mut churn_ok = 0;
    let mut probes: Vec<Child> = Vec::new();
    let churn = releases_during(
        &reports,
        Duration::from_secs_f64(attaches as f64 * 1.5),
        || {
            probes.retain_mut(|p| match p.try_wait() {
                Ok(Some(s)) => {
                    if s.success() {
                        churn_ok += 1;
                    }
                    false
                }
                _ => true,
            });
            if probes.is_empty()
                && churn_ok < attaches
                && let Ok(p) = Command::new(pickcell)
                    .args(["probe", "--cell", &cell.name, "--json", "--duration", "1"])
                    .stdout(Stdio::null())
                    .stderr(Stdio::null())
                    .spawn()
            {
                probes.push(p);
            }
        },
    );
    for mut p in probes {
        let _ = p.wait();
    }
    let summary = cell.stop()?;
    drop(reports);
    drop(node);
    c.cleanup_dead_nodes();
    c.remove_leftovers();
    let p99 = |v: &[f64]| quantile(v, 0.99);
    println!("\n| probe | releases | capture → release p50 ms | p99 ms |");
    println!("|---|---|---|---|");
    for (name, v) in [
        ("not attached", &without),
        ("attached", &with),
        ("attaching/detaching", &churn),
    ] {
        println!(
            "| {name} | {} | {:.1} | {:.1} |",
            v.len(),
            quantile(v, 0.5),
            p99(v)
        );
    }
    println!(
        "p99 ratio attached / not attached: {:.3}; {churn_ok} of {attaches} attach/detach cycles ended cleanly",
        p99(&with) / p99(&without)
    );
    println!("\nthe cell's summary:\n{summary}");
    Ok(())
}
