//! Fault injection with real processes (`cellbench faults`): a cell streams (default config,
//! the default camera); every few seconds one stage process (ingest, matcher, gate, planner in
//! turn) is SIGKILLed at a random moment. For each kill: the recovery time, from the kill to the
//! supervisor's first output of that stage from its new process (a frame, detections, a verdict,
//! a plan). At the end the cell's own summary (SIGINT): deadline misses, shed and lost cycles,
//! releases and the latest capture → release.
//!
//! The supervisor's log (`--json-logs`) is the record: the kill is this bench's clock, the
//! recovery is the first matching line after the supervisor logged the stage's restart (an
//! output the old process published before it died can still be read after its death, never
//! after its replacement started).

use anyhow::{Context, Result, bail};
use rand::{Rng, SeedableRng};
use std::io::{BufRead, BufReader};
use std::path::Path;
use std::process::{Command, Stdio};
use std::sync::mpsc;
use std::time::{Duration, Instant};

/// The message the supervisor logs when it receives a stage's output.
fn output_message(stage: &str) -> &'static str {
    match stage {
        "ingest" => "frame",
        "matcher" => "detections",
        "gate" => "verdict",
        _ => "plan",
    }
}

/// Pid of the daemon's child that runs `stage <name>`.
fn stage_pid(parent: u32, name: &str) -> Option<u32> {
    std::fs::read_dir("/proc").ok()?.flatten().find_map(|e| {
        let pid: u32 = e.file_name().to_str()?.parse().ok()?;
        let ppid = parent_of(&std::fs::read_to_string(e.path().join("stat")).ok()?)?;
        let cmd = std::fs::read_to_string(e.path().join("cmdline")).ok()?;
        let words: Vec<&str> = cmd.split('\0').collect();
        (ppid == parent && words.windows(2).any(|w| w[0] == "stage" && w[1] == name)).then_some(pid)
    })
}

/// The parent pid in a `/proc/PID/stat` line (after the command name, which may hold spaces
/// and parentheses).
pub(crate) fn parent_of(stat: &str) -> Option<u32> {
    stat.rsplit(')')
        .next()?
        .split_whitespace()
        .nth(1)?
        .parse()
        .ok()
}

/// p-quantile (0..1) of `v`, NaN for none.
pub(crate) fn quantile(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    s[((s.len() - 1) as f64 * p).round() as usize]
}

/// Runs the bench: `kills` kills per stage, `hz` stream rate.
pub fn faults(pickcell: &Path, kills: usize, hz: f64, seed: u64) -> Result<()> {
    let cell = format!("faults{}", std::process::id());
    // The default cell with a restart budget for this many kills (in config/: its relative
    // paths resolve there).
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let base = std::fs::read_to_string(repo.join("config/cell.toml"))?;
    if !base.contains("max-restarts = 3") {
        bail!("config/cell.toml has no 'max-restarts = 3' line to raise");
    }
    let cfg = repo.join(format!("config/zz-{cell}.toml"));
    std::fs::write(
        &cfg,
        base.replace(
            "max-restarts = 3",
            &format!("max-restarts = {}", (kills + 2).min(100)),
        ),
    )?;
    struct Remove(std::path::PathBuf);
    impl Drop for Remove {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
    let _cfg_guard = Remove(cfg.clone());
    let mut child = Command::new(pickcell)
        .args([
            "--json-logs",
            "run",
            "--config",
            cfg.to_str().context("config path")?,
            "--stream",
            &hz.to_string(),
            "--cell",
            &cell,
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::piped())
        .spawn()
        .with_context(|| format!("starting {}", pickcell.display()))?;
    let daemon = child.id();
    let stderr = child.stderr.take().context("no stderr")?;
    let (tx, rx) = mpsc::channel::<(Instant, serde_json::Value)>();
    let log_path = std::env::temp_dir().join(format!("{cell}.log"));
    let mut log = std::fs::File::create(&log_path)?;
    println!("(the cell's log: {})", log_path.display());
    std::thread::spawn(move || {
        use std::io::Write;
        for line in BufReader::new(stderr).lines().map_while(Result::ok) {
            let _ = writeln!(log, "{line}");
            if let Ok(v) = serde_json::from_str::<serde_json::Value>(&line)
                && tx.send((Instant::now(), v)).is_err()
            {
                break;
            }
        }
    });
    let message = |v: &serde_json::Value| {
        v["fields"]["message"]
            .as_str()
            .unwrap_or_default()
            .to_string()
    };
    // Wait for the first plan: every stage runs.
    let t0 = Instant::now();
    loop {
        let Ok((_, v)) = rx.recv_timeout(Duration::from_secs(120)) else {
            bail!("the cell produced no plan within 120 s");
        };
        if message(&v) == "plan" {
            break;
        }
        if t0.elapsed() > Duration::from_secs(120) {
            bail!("the cell produced no plan within 120 s");
        }
    }
    println!(
        "faults: stream at {hz} Hz, default camera; SIGKILL of each stage {kills}× at random moments (2–4 s apart)"
    );
    let stages = ["ingest", "matcher", "gate", "planner"];
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut recovery: std::collections::BTreeMap<&str, Vec<f64>> = Default::default();
    let mut failed = 0usize;
    for k in 0..kills * stages.len() {
        let name = stages[k % stages.len()];
        let wait = Duration::from_millis(rng.random_range(2000..4000));
        // Drain the log while waiting.
        let until = Instant::now() + wait;
        while Instant::now() < until {
            let _ = rx.recv_timeout(Duration::from_millis(20));
        }
        let Some(pid) = stage_pid(daemon, name) else {
            println!("  {name}: no process found; skipped");
            failed += 1;
            continue;
        };
        let killed = Instant::now();
        // SAFETY: a signal to a process id just read from /proc.
        unsafe {
            libc::kill(pid as i32, libc::SIGKILL);
        }
        let (mut restarted, mut back) = (false, None);
        while killed.elapsed() < Duration::from_secs(30) {
            let Ok((t, v)) = rx.recv_timeout(Duration::from_millis(100)) else {
                continue;
            };
            let m = message(&v);
            if std::env::var_os("FAULTS_DEBUG").is_some() {
                eprintln!(
                    "{:.0} ms {m} {}",
                    killed.elapsed().as_secs_f64() * 1e3,
                    v["fields"]["stage"]
                );
            }
            if m == "stage restarted" && v["fields"]["stage"].as_str() == Some(name) {
                restarted = true;
            } else if restarted && m == output_message(name) {
                back = Some(t.duration_since(killed).as_secs_f64() * 1e3);
                break;
            }
        }
        match back {
            Some(ms) => recovery.entry(name).or_default().push(ms),
            None => {
                println!("  {name}: no output within 30 s of the kill");
                failed += 1;
            }
        }
    }
    // SAFETY: SIGINT to the daemon this bench started.
    unsafe {
        libc::kill(daemon as i32, libc::SIGINT);
    }
    let out = child.wait_with_output()?;
    let summary = String::from_utf8_lossy(&out.stdout);
    println!("\n| stage killed | kills | recovered | kill → its next output p50 / p99 / max ms |");
    println!("|---|---|---|---|");
    let mut all = Vec::new();
    for s in stages {
        let v = recovery.get(s).cloned().unwrap_or_default();
        all.extend(v.iter().copied());
        println!(
            "| {s} | {kills} | {} | {:.0} / {:.0} / {:.0} |",
            v.len(),
            quantile(&v, 0.5),
            quantile(&v, 0.99),
            v.iter().copied().fold(f64::NAN, f64::max)
        );
    }
    println!(
        "| all | {} | {} | {:.0} / {:.0} / {:.0} |",
        kills * stages.len(),
        all.len(),
        quantile(&all, 0.5),
        quantile(&all, 0.99),
        all.iter().copied().fold(f64::NAN, f64::max)
    );
    println!("not recovered: {failed}\n\nthe cell's summary:\n{summary}");
    Ok(())
}

/// Order mode under faults (`cellbench faults --order`): the default cell (fast simulated arm)
/// delivers an order of `parts` parts while one stage process (ingest, matcher, gate, planner,
/// arm, at random) is SIGKILLed every 2–5 s; then the world's record of deliveries is compared
/// with the journal: parts lost (delivered by the world, not journaled, or the reverse) and parts
/// picked twice (a cycle delivering twice, a destination slot used twice).
pub fn faults_order(pickcell: &Path, seed: u64, rounds: usize) -> Result<()> {
    println!(
        "faults --order: {rounds} rounds of an 8-part order (default cell: oblique, structured light, fast arm; bin seeds 7..), a random stage SIGKILLed every 1–3 s"
    );
    let mut totals = [0usize; 5];
    let mut kills_all: std::collections::BTreeMap<&str, u32> = Default::default();
    for r in 0..rounds {
        let (t, k) = order_round(pickcell, seed + r as u64, 7 + r as u64)?;
        for (a, b) in totals.iter_mut().zip(t) {
            *a += b;
        }
        for (n, c) in k {
            *kills_all.entry(n).or_default() += c;
        }
    }
    println!(
        "\nall rounds: {} kills ({}); {} of {} parts delivered by the world, {} journaled; lost {}, picked twice {}",
        kills_all.values().sum::<u32>(),
        kills_all
            .iter()
            .map(|(k, n)| format!("{k} {n}"))
            .collect::<Vec<_>>()
            .join(", "),
        totals[0],
        8 * rounds,
        totals[1],
        totals[2],
        totals[3]
    );
    Ok(())
}

/// One order under faults: (delivered by the world, journaled, lost, twice, kills), kills by stage.
fn order_round(
    pickcell: &Path,
    seed: u64,
    bin_seed: u64,
) -> Result<([usize; 5], std::collections::BTreeMap<&'static str, u32>)> {
    let cell = format!("forder{}x{bin_seed}", std::process::id());
    let repo = Path::new(env!("CARGO_MANIFEST_DIR")).join("../..");
    let state = std::env::temp_dir().join(format!("{cell}-state"));
    let _ = std::fs::remove_dir_all(&state);
    let base = std::fs::read_to_string(repo.join("config/cell.toml"))?;
    let items = "items = [\n    { part = \"shaft\", count = 2, accuracy-mm = 2.0 },\n    { part = \"l-bracket\", count = 2, accuracy-mm = 2.0 },\n    { part = \"hex-prism\", count = 2, accuracy-mm = 2.0 },\n    { part = \"u-channel\", count = 1, accuracy-mm = 2.0 },\n    { part = \"calibration-block\", count = 1, accuracy-mm = 2.0 },\n]";
    let mut text = base.clone();
    for (from, to) in [
        ("max-restarts = 3", "max-restarts = 100".to_string()),
        (
            "state-dir = \"../state\"",
            format!("state-dir = \"{}\"", state.display()),
        ),
        (
            "items = [\n    { part = \"shaft\", count = 2, accuracy-mm = 2.0 },\n    { part = \"l-bracket\", count = 1, accuracy-mm = 2.0 },\n]",
            items.to_string(),
        ),
        ("time-scale = 1\n", "time-scale = 20\n".to_string()),
        ("seed = 7\n", format!("seed = {bin_seed}\n")),
    ] {
        if !text.contains(from) {
            bail!("config/cell.toml has no {from:?} to replace");
        }
        text = text.replace(from, &to);
    }
    let cfg = repo.join(format!("config/zz-{cell}.toml"));
    std::fs::write(&cfg, text)?;
    struct Remove(std::path::PathBuf);
    impl Drop for Remove {
        fn drop(&mut self) {
            let _ = std::fs::remove_file(&self.0);
        }
    }
    let _guard = Remove(cfg.clone());
    let mut child = Command::new(pickcell)
        .args([
            "run",
            "--config",
            cfg.to_str().context("config path")?,
            "--cell",
            &cell,
            "--exit-when-idle",
        ])
        .stdin(Stdio::null())
        .stdout(Stdio::piped())
        .stderr(Stdio::null())
        .spawn()
        .with_context(|| format!("starting {}", pickcell.display()))?;
    let daemon = child.id();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let stages = ["ingest", "matcher", "gate", "planner", "arm"];
    let mut kills: std::collections::BTreeMap<&'static str, u32> = Default::default();
    let t0 = Instant::now();
    loop {
        let wait = Duration::from_millis(rng.random_range(1000..3000));
        let until = Instant::now() + wait;
        let mut done = false;
        while Instant::now() < until {
            if child.try_wait()?.is_some() {
                done = true;
                break;
            }
            std::thread::sleep(Duration::from_millis(20));
        }
        if done || t0.elapsed() > Duration::from_secs(900) {
            break;
        }
        let name = stages[rng.random_range(0..stages.len())];
        if let Some(pid) = stage_pid(daemon, name) {
            // SAFETY: a signal to a process id just read from /proc.
            unsafe {
                libc::kill(pid as i32, libc::SIGKILL);
            }
            *kills.entry(name).or_default() += 1;
        }
    }
    if child.try_wait()?.is_none() {
        // SAFETY: SIGINT to the daemon this bench started.
        unsafe {
            libc::kill(daemon as i32, libc::SIGINT);
        }
    }
    let out = child.wait_with_output()?;
    let summary = String::from_utf8_lossy(&out.stdout);
    let world = hw::world::SharedWorld::new(state.join(format!("{cell}-world.json")))
        .read()
        .ok()
        .flatten()
        .context("no world file")?;
    let c = rusqlite::Connection::open_with_flags(
        state.join(format!("{cell}-journal.sqlite")),
        rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY,
    )?;
    let mut st = c.prepare("SELECT cycle_id, slot FROM picks WHERE outcome = 'success'")?;
    let journaled: Vec<(u64, i64)> = st
        .query_map([], |r| {
            Ok((r.get::<_, i64>(0)? as u64, r.get::<_, i64>(1)?))
        })?
        .collect::<Result<_, _>>()?;
    let delivered: Vec<u64> = world.deliveries.iter().map(|d| d.cycle_id).collect();
    let j: std::collections::BTreeSet<u64> = journaled.iter().map(|x| x.0).collect();
    let w: std::collections::BTreeSet<u64> = delivered.iter().copied().collect();
    let slots: std::collections::BTreeSet<i64> = journaled.iter().map(|x| x.1).collect();
    let lost = w.symmetric_difference(&j).count();
    let twice = (delivered.len() - w.len()) + (journaled.len() - slots.len());
    println!(
        "  bin {bin_seed}: {} kills, {} delivered by the world, {} journaled, lost {lost}, twice {twice}, {:.0} s{}",
        kills.values().sum::<u32>(),
        delivered.len(),
        journaled.len(),
        t0.elapsed().as_secs_f64(),
        summary
            .lines()
            .find(|l| l.contains("parts delivered"))
            .map(|l| format!(" ({})", l.trim()))
            .unwrap_or_default()
    );
    let _ = std::fs::remove_dir_all(&state);
    Ok((
        [
            delivered.len(),
            journaled.len(),
            lost,
            twice,
            kills.values().sum::<u32>() as usize,
        ],
        kills,
    ))
}
