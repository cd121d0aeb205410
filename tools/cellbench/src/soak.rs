//! `cellbench soak`: the default cell streaming for a long time. Memory of every cell process
//! and the cell's shared memory are sampled as it runs, and their trends printed as slopes
//! (least squares after a warm-up), with the cycles' decisions, deadline misses and capture →
//! release and per-stage latency percentiles from the cell's own cycle reports.

use crate::faults::{parent_of, quantile};
use crate::live::StreamCell;
use anyhow::Result;
use shared_types::{CycleReport, catalogue, decision, stage};
use std::path::Path;
use std::time::{Duration, Instant};

/// Resident memory of one process (KiB), split as the kernel counts it: a leak grows `anon`
/// (heap, stacks); `shmem` is the shared payload pages a process has touched, which every
/// stage maps and which stop growing once every slot has been used.
#[derive(Clone, Copy, Default)]
struct Resident {
    total: u64,
    anon: u64,
    file: u64,
    shmem: u64,
}

impl std::ops::AddAssign for Resident {
    fn add_assign(&mut self, o: Resident) {
        self.total += o.total;
        self.anon += o.anon;
        self.file += o.file;
        self.shmem += o.shmem;
    }
}

impl Resident {
    fn from_status(status: &str) -> Self {
        let field = |key: &str| {
            status
                .lines()
                .find(|l| l.starts_with(key))
                .and_then(|l| l.split_whitespace().nth(1)?.parse().ok())
                .unwrap_or(0)
        };
        Self {
            total: field("VmRSS:"),
            anon: field("RssAnon:"),
            file: field("RssFile:"),
            shmem: field("RssShmem:"),
        }
    }
}

/// Resident memory of `root` and every process below it, each named by its command line
/// (the program's file name and its first two arguments: `pickcell stage matcher`), so a stage
/// restarted under a new pid keeps its name.
fn tree_rss_kib(root: u32) -> Vec<(String, Resident)> {
    let Ok(dir) = std::fs::read_dir("/proc") else {
        return Vec::new();
    };
    // (pid, ppid, rss) of every process, then the tree under `root`.
    let procs: Vec<(u32, u32, Resident)> = dir
        .flatten()
        .filter_map(|e| {
            let pid: u32 = e.file_name().to_str()?.parse().ok()?;
            let ppid = parent_of(&std::fs::read_to_string(e.path().join("stat")).ok()?)?;
            let status = std::fs::read_to_string(e.path().join("status")).ok()?;
            Some((pid, ppid, Resident::from_status(&status)))
        })
        .collect();
    let name = |pid: u32| {
        let raw = std::fs::read(format!("/proc/{pid}/cmdline")).unwrap_or_default();
        let mut args = raw
            .split(|b| *b == 0)
            .filter(|a| !a.is_empty())
            .map(|a| String::from_utf8_lossy(a).into_owned());
        let prog = args
            .next()
            .map(|p| p.rsplit('/').next().unwrap_or(&p).to_string())
            .unwrap_or_else(|| format!("pid {pid}"));
        std::iter::once(prog)
            .chain(args.take(2))
            .collect::<Vec<_>>()
            .join(" ")
    };
    let mut inside = vec![root];
    let mut out = Vec::new();
    let mut i = 0;
    while i < inside.len() {
        let p = inside[i];
        for &(pid, ppid, rss) in &procs {
            if pid == p {
                out.push((name(pid), rss));
            }
            if ppid == p && !inside.contains(&pid) {
                inside.push(pid);
            }
        }
        i += 1;
    }
    out
}

/// Bytes and number of the cell's files in /dev/shm.
fn shm_of(cell: &runtime::Cell) -> (u64, usize) {
    cell.shm_files()
        .iter()
        .filter_map(|f| std::fs::metadata(Path::new("/dev/shm").join(f)).ok())
        .fold((0, 0), |(b, n), m| (b + m.len(), n + 1))
}

/// Least-squares slope of `y` over `x`.
fn slope(x: &[f64], y: &[f64]) -> f64 {
    let n = x.len() as f64;
    if x.len() < 2 {
        return f64::NAN;
    }
    let (mx, my) = (x.iter().sum::<f64>() / n, y.iter().sum::<f64>() / n);
    let sxy: f64 = x.iter().zip(y).map(|(a, b)| (a - mx) * (b - my)).sum();
    let sxx: f64 = x.iter().map(|a| (a - mx) * (a - mx)).sum();
    sxy / sxx
}

/// Runs the soak: `minutes` of streaming at `hz`, a sample every `sample_s`; the first
/// `warmup_s` are left out of the slopes.
pub fn soak(pickcell: &Path, minutes: f64, hz: f64, sample_s: f64, warmup_s: f64) -> Result<()> {
    let cell = StreamCell::start(pickcell, hz, "soak")?;
    cell.wait_released(pickcell, Duration::from_secs(120))?;
    let c = runtime::Cell::new(&cell.name)?;
    let node = c.node(&format!("soak-bench-{}", std::process::id()))?;
    let reports = c.subscriber::<CycleReport>(&node, &catalogue::CYCLE_REPORTS)?;
    println!(
        "soak: default cell streaming at {hz} Hz for {minutes} min; memory of every cell process and the cell's /dev/shm files every {sample_s} s (slopes after {warmup_s} s)"
    );
    let t0 = Instant::now();
    let total = Duration::from_secs_f64(minutes * 60.0);
    let every = Duration::from_secs_f64(sample_s.max(0.5));
    let mut next = Instant::now();
    let (mut ts, mut shm, mut files) = (Vec::new(), Vec::new(), Vec::new());
    // The cell's processes summed: total, anonymous, file-backed and shared resident KiB.
    let (mut rss, mut anon, mut file, mut shmem) = (Vec::new(), Vec::new(), Vec::new(), Vec::new());
    // Per process name: (sample index, resident memory).
    let mut per_process = std::collections::BTreeMap::<String, Vec<(usize, Resident)>>::new();
    let mut release_ms = Vec::new();
    // Per stage kind: time from the previous stage's end (the capture for the ingest) to its
    // end, split into hand-off and waiting (to the stage's start) and the stage's work.
    let mut stage_ms: Vec<Vec<f64>> = vec![Vec::new(); stage::COUNT];
    let mut wait_ms: Vec<Vec<f64>> = vec![Vec::new(); stage::COUNT];
    let mut work_ms: Vec<Vec<f64>> = vec![Vec::new(); stage::COUNT];
    // Released cycles: capture → release as waiting in all and work in all.
    let (mut released_wait_ms, mut released_work_ms) = (Vec::new(), Vec::new());
    let mut decisions = std::collections::BTreeMap::<u32, usize>::new();
    let mut late = std::collections::BTreeMap::<u32, usize>::new();
    let mut shed = std::collections::BTreeMap::<u32, usize>::new();
    let mut cycles = 0usize;
    while t0.elapsed() < total {
        while let Ok(Some(r)) = reports.receive() {
            cycles += 1;
            *decisions.entry(r.decision).or_default() += 1;
            // A shed cycle names the stage that took a newer one in `late_stage` too.
            match r.decision {
                decision::DEADLINE_MISSED => *late.entry(r.late_stage).or_default() += 1,
                decision::SHED => *shed.entry(r.late_stage).or_default() += 1,
                _ => {}
            }
            if r.release_ns > 0 {
                release_ms.push(r.release_ns.saturating_sub(r.capture_ns) as f64 / 1e6);
            }
            let mut prev = r.capture_ns;
            let (mut wait, mut work) = (0.0, 0.0);
            for k in [stage::INGEST, stage::MATCHER, stage::GATE, stage::PLANNER] {
                let (start, end) = (r.stage_start_ns[k as usize], r.stage_end_ns[k as usize]);
                if end == 0 {
                    break;
                }
                let ms = |a: u64, b: u64| b.saturating_sub(a) as f64 / 1e6;
                stage_ms[k as usize].push(ms(prev, end));
                // A stage that took its input before the previous one ended (the planner
                // starts on the verdict, not on the matcher's end) waited 0.
                if start > 0 {
                    let s = start.clamp(prev, end);
                    wait_ms[k as usize].push(ms(prev, s));
                    work_ms[k as usize].push(ms(s, end));
                    wait += ms(prev, s);
                    work += ms(s, end);
                }
                prev = end;
            }
            if r.release_ns > 0 {
                // From the last stage's end to the release: the supervisor's hand-off.
                wait += r.release_ns.saturating_sub(prev) as f64 / 1e6;
                released_wait_ms.push(wait);
                released_work_ms.push(work);
            }
        }
        if Instant::now() >= next {
            next += every;
            let (b, n) = shm_of(&c);
            ts.push(t0.elapsed().as_secs_f64());
            let tree = tree_rss_kib(cell.pid());
            let sum = |f: fn(&Resident) -> u64| tree.iter().map(|(_, r)| f(r) as f64).sum::<f64>();
            rss.push(sum(|r| r.total));
            anon.push(sum(|r| r.anon));
            file.push(sum(|r| r.file));
            shmem.push(sum(|r| r.shmem));
            // Same-named processes (none today) are summed.
            let mut by_name = std::collections::BTreeMap::<String, Resident>::new();
            for (n, k) in tree {
                *by_name.entry(n).or_default() += k;
            }
            for (n, k) in by_name {
                per_process.entry(n).or_default().push((ts.len() - 1, k));
            }
            shm.push(b as f64 / 1024.0);
            files.push(n as f64);
        }
        std::thread::sleep(Duration::from_millis(5));
    }
    let summary = cell.stop()?;
    drop(reports);
    drop(node);
    c.cleanup_dead_nodes();
    c.remove_leftovers();
    let after = |v: &[f64]| -> (Vec<f64>, Vec<f64>) {
        ts.iter()
            .zip(v)
            .filter(|(t, _)| **t >= warmup_s)
            .map(|(t, y)| (*t / 60.0, *y))
            .unzip()
    };
    println!("\n| measure | first sample | after warm-up | last sample | slope after warm-up |");
    println!("|---|---|---|---|---|");
    for (name, v, unit) in [
        ("RSS of the cell's processes", &rss, "KiB"),
        (
            "… anonymous (heap, stacks: a leak grows here)",
            &anon,
            "KiB",
        ),
        ("… file-backed (the binaries)", &file, "KiB"),
        ("… shared memory (payload pages touched)", &shmem, "KiB"),
        ("cell's /dev/shm files, size", &shm, "KiB"),
        ("cell's /dev/shm files, count", &files, "files"),
    ] {
        let (x, y) = after(v);
        println!(
            "| {name} | {:.0} {unit} | {:.0} {unit} | {:.0} {unit} | {:+.1} {unit}/min |",
            v.first().copied().unwrap_or(f64::NAN),
            y.first().copied().unwrap_or(f64::NAN),
            v.last().copied().unwrap_or(f64::NAN),
            slope(&x, &y)
        );
    }
    println!(
        "\n| process | RSS after warm-up | last sample | slope after warm-up | anonymous: after warm-up → last, slope | anonymous: slope of the later half | shared: after warm-up → last, slope |"
    );
    println!("|---|---|---|---|---|---|---|");
    for (name, samples) in &per_process {
        let kept: Vec<(f64, Resident)> = samples
            .iter()
            .filter(|(i, _)| ts[*i] >= warmup_s)
            .map(|(i, r)| (ts[*i] / 60.0, *r))
            .collect();
        let trend = |part: &[(f64, Resident)], f: fn(&Resident) -> u64| {
            let x: Vec<f64> = part.iter().map(|(t, _)| *t).collect();
            let y: Vec<f64> = part.iter().map(|(_, r)| f(r) as f64).collect();
            (
                y.first().copied().unwrap_or(f64::NAN),
                y.last().copied().unwrap_or(f64::NAN),
                slope(&x, &y),
            )
        };
        let (t0, t1, ts_) = trend(&kept, |r| r.total);
        let (a0, a1, as_) = trend(&kept, |r| r.anon);
        let (s0, s1, ss) = trend(&kept, |r| r.shmem);
        // Memory an allocator is still settling into grows ever slower; a leak grows at one
        // rate: the later half's slope tells them apart.
        let (_, _, al) = trend(&kept[kept.len() / 2..], |r| r.anon);
        println!(
            "| {name} | {t0:.0} KiB | {t1:.0} KiB | {ts_:+.1} KiB/min | {a0:.0} → {a1:.0} KiB, {as_:+.1} KiB/min | {al:+.1} KiB/min | {s0:.0} → {s1:.0} KiB, {ss:+.1} KiB/min |"
        );
    }
    let name_of = |d: u32| match d {
        decision::RELEASED => "released",
        decision::INTERVENTION => "intervention",
        decision::RANDOMIZE => "randomize",
        decision::DEADLINE_MISSED => "deadline missed",
        decision::LOW_CONFIDENCE => "low confidence",
        decision::SHED => "shed",
        decision::STAGE_LOST => "stage lost",
        decision::ACCEPTED => "accepted",
        decision::CAPTURED => "captured",
        _ => "other",
    };
    println!(
        "\ncycles reported: {cycles} in {:.1} min; by decision: {}",
        t0.elapsed().as_secs_f64() / 60.0,
        decisions
            .iter()
            .map(|(d, n)| format!("{} {n}", name_of(*d)))
            .collect::<Vec<_>>()
            .join(", ")
    );
    let stage_name = |k: u32| match k {
        stage::INGEST => "ingest",
        stage::MATCHER => "matcher",
        stage::GATE => "gate",
        stage::PLANNER => "planner",
        stage::ARM => "arm",
        stage::SUPERVISOR => "supervisor",
        _ => "other",
    };
    let by_stage = |m: &std::collections::BTreeMap<u32, usize>| {
        if m.is_empty() {
            "none".to_string()
        } else {
            m.iter()
                .map(|(k, n)| format!("{} {n}", stage_name(*k)))
                .collect::<Vec<_>>()
                .join(", ")
        }
    };
    println!("deadline misses by late stage: {}", by_stage(&late));
    println!(
        "shed (a stage took a newer frame) by stage: {}",
        by_stage(&shed)
    );
    println!("\n| span | cycles | p50 ms | p99 ms | max ms |");
    println!("|---|---|---|---|---|");
    let row = |name: &str, v: &[f64]| {
        println!(
            "| {name} | {} | {:.1} | {:.1} | {:.1} |",
            v.len(),
            quantile(v, 0.5),
            quantile(v, 0.99),
            quantile(v, 1.0)
        )
    };
    row("capture → release", &release_ms);
    row(
        "… of which waiting and hand-off (released cycles)",
        &released_wait_ms,
    );
    row("… of which stage work (released cycles)", &released_work_ms);
    for k in [stage::INGEST, stage::MATCHER, stage::GATE, stage::PLANNER] {
        let name = stage_name(k);
        row(
            &format!("{name} (from the previous stage's end)"),
            &stage_ms[k as usize],
        );
        row(
            &format!("{name}: waiting and hand-off"),
            &wait_ms[k as usize],
        );
        row(&format!("{name}: work"), &work_ms[k as usize]);
    }
    println!("\nthe cell's summary:\n{summary}");
    Ok(())
}
