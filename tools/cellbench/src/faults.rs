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
        let stat = std::fs::read_to_string(e.path().join("stat")).ok()?;
        let ppid: u32 = stat
            .rsplit(')')
            .next()?
            .split_whitespace()
            .nth(1)?
            .parse()
            .ok()?;
        let cmd = std::fs::read_to_string(e.path().join("cmdline")).ok()?;
        let words: Vec<&str> = cmd.split('\0').collect();
        (ppid == parent && words.windows(2).any(|w| w[0] == "stage" && w[1] == name)).then_some(pid)
    })
}

fn quantile(v: &[f64], p: f64) -> f64 {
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
