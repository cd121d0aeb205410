//! `pickcell probe`: a passive latency probe on a running cell. It subscribes to the cycle
//! reports (a spare subscriber slot of the catalogue; the service keeps the last 32 reports for
//! a late subscriber, overflows safely, and the probe copies each report out at once, so it
//! never holds a sample or blocks the supervisor) and to the heartbeats (restarts: a stage kind
//! whose process id changes), and shows over a sliding window: per-stage and capture → release
//! latency p50 / p90 / p99 / max, cycle rate, shed cycles, deadline misses by stage, lost cycles,
//! restarts.

use anyhow::{Result, bail};
use runtime::Cell;
use shared_types::{CycleReport, Heartbeat, catalogue, decision, stage};
use std::collections::{HashMap, VecDeque};
use std::io::{IsTerminal, Write};
use std::time::{Duration, Instant};

const STAGES: [(u32, &str); 4] = [
    (stage::INGEST, "ingest"),
    (stage::MATCHER, "matcher"),
    (stage::GATE, "gate"),
    (stage::PLANNER, "planner"),
];

fn stage_name(k: u32) -> &'static str {
    match k {
        stage::INGEST => "ingest",
        stage::MATCHER => "matcher",
        stage::GATE => "gate",
        stage::PLANNER => "planner",
        stage::ARM => "arm",
        _ => "other",
    }
}

/// Percentiles of a set of latencies, ms.
fn pct(v: &[f64]) -> serde_json::Value {
    if v.is_empty() {
        return serde_json::Value::Null;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let q = |p: f64| s[((s.len() - 1) as f64 * p).round() as usize];
    serde_json::json!({"n": s.len(), "p50": q(0.5), "p90": q(0.9), "p99": q(0.99), "max": s[s.len() - 1]})
}

/// What the probe has seen.
#[derive(Default)]
pub struct Window {
    /// The last reports (at most `size`).
    reports: VecDeque<CycleReport>,
    size: usize,
    /// Totals since the probe attached.
    total: u64,
    first_cycle: Option<u64>,
    last_cycle: u64,
    restarts: u64,
    /// The process of each (stage kind, heartbeat name): a new pid under the same name is a
    /// restart; a planner swapped in beats under another name (its generation).
    pids: HashMap<(u32, String), u32>,
    /// Every process's last heartbeat time, by pid: (stage kind, t_ns).
    beats: HashMap<u32, (u32, u64)>,
    /// The newest heartbeat time seen.
    now_ns: u64,
    /// Reports whose cycle id was not above every id before it (cycles end in id order, so
    /// this counts ids reused after a restart).
    not_increasing: u64,
}

impl Window {
    /// A window of the last `size` cycles.
    pub fn new(size: usize) -> Window {
        Window {
            size: size.max(1),
            ..Default::default()
        }
    }

    /// Adds a report (a report already seen, from the service's history, is ignored).
    pub fn add(&mut self, r: CycleReport) {
        if self.reports.iter().any(|x| x.cycle_id == r.cycle_id) {
            return;
        }
        self.total += 1;
        if self.first_cycle.is_some() && r.cycle_id <= self.last_cycle {
            self.not_increasing += 1;
        }
        self.first_cycle = Some(self.first_cycle.map_or(r.cycle_id, |f| f.min(r.cycle_id)));
        self.last_cycle = self.last_cycle.max(r.cycle_id);
        self.reports.push_back(r);
        while self.reports.len() > self.size {
            self.reports.pop_front();
        }
    }

    /// A heartbeat: a stage with a new process id under the same name was restarted (a planner
    /// swapped in beats under its own generation's name beside the active one).
    pub fn heartbeat(&mut self, h: &Heartbeat) {
        self.now_ns = self.now_ns.max(h.t_ns);
        self.beats.insert(h.pid, (h.stage, h.t_ns));
        let key = (h.stage, h.name.as_str().to_string());
        if let Some(old) = self.pids.insert(key, h.pid)
            && old != h.pid
        {
            self.restarts += 1;
        }
    }

    /// Whether process `pid` sent a heartbeat within the last second (of heartbeat time).
    fn beating(&self, pid: u32) -> bool {
        self.beats
            .get(&pid)
            .is_some_and(|(_, t)| self.now_ns.saturating_sub(*t) < 1_000_000_000)
    }

    /// Planner processes beating now (two during a swap).
    fn planners(&self) -> usize {
        self.beats
            .iter()
            .filter(|(pid, (k, _))| *k == stage::PLANNER && self.beating(**pid))
            .count()
    }

    /// Capture → end of stage `k` of every cycle of the window that reached it, ms.
    fn stage_ms(&self, k: u32) -> Vec<f64> {
        self.reports
            .iter()
            .map(|r| (r.capture_ns, r.stage_end_ns[k as usize]))
            .filter(|(c, e)| *c > 0 && *e > 0)
            .map(|(c, e)| e.saturating_sub(c) as f64 / 1e6)
            .collect()
    }

    /// Capture → release of every released cycle of the window, ms.
    fn release_ms(&self) -> Vec<f64> {
        self.reports
            .iter()
            .filter(|r| r.decision == decision::RELEASED && r.release_ns > 0)
            .map(|r| r.release_ns.saturating_sub(r.capture_ns) as f64 / 1e6)
            .collect()
    }

    /// The window's latencies as labelled histograms (`--histogram`).
    pub fn histograms(&self, path: &std::path::Path, cell: &str) -> Result<(), String> {
        let mut panels: Vec<(String, Vec<f64>)> = STAGES
            .iter()
            .map(|(k, name)| (format!("capture → {name} done"), self.stage_ms(*k)))
            .collect();
        panels.push(("capture → release".into(), self.release_ms()));
        runtime::figure::histograms(
            path,
            &format!(
                "pickcell probe: cell '{cell}', last {} cycles",
                self.reports.len()
            ),
            &panels,
        )
    }

    /// The window's figures.
    pub fn figures(&self) -> serde_json::Value {
        let mut per_stage = serde_json::Map::new();
        for (k, name) in STAGES {
            per_stage.insert(name.into(), pct(&self.stage_ms(k)));
        }
        let release = self.release_ms();
        let count = |d: u32| {
            let mut by: serde_json::Map<String, serde_json::Value> = Default::default();
            for r in self.reports.iter().filter(|r| r.decision == d) {
                let e = by
                    .entry(stage_name(r.late_stage).to_string())
                    .or_insert(0.into());
                *e = (e.as_u64().unwrap_or(0) + 1).into();
            }
            by
        };
        // From the capture times: reports of the service's history arrive all at once.
        let caps: Vec<u64> = self
            .reports
            .iter()
            .map(|r| r.capture_ns)
            .filter(|c| *c > 0)
            .collect();
        let span_s = match (caps.iter().min(), caps.iter().max()) {
            (Some(a), Some(b)) if b > a => (b - a) as f64 * 1e-9,
            _ => 0.0,
        };
        serde_json::json!({
            "window-cycles": self.reports.len(),
            "cycles": self.total,
            "first-cycle-id": self.first_cycle,
            "last-cycle-id": self.last_cycle,
            "cycles-per-s": if span_s > 0.0 { (caps.len() - 1) as f64 / span_s } else { 0.0 },
            "stage-end-ms": per_stage,
            "capture-to-release-ms": pct(&release),
            "released": release.len(),
            "shed-by-stage": count(decision::SHED),
            "missed-by-stage": count(decision::DEADLINE_MISSED),
            "lost": self.reports.iter().filter(|r| r.decision == decision::STAGE_LOST).count(),
            "restarts": self.restarts,
            "ids-not-increasing": self.not_increasing,
            "planner-generation": self.reports.back().map(|r| r.planner_generation),
            "planner-processes": self.planners(),
        })
    }
}

fn show(f: &serde_json::Value, cell: &str) -> String {
    let line = |name: &str, v: &serde_json::Value| {
        if v.is_null() {
            format!("  {name:<22} –\n")
        } else {
            format!(
                "  {name:<22} p50 {:7.1}  p90 {:7.1}  p99 {:7.1}  max {:7.1} ms  (n {})\n",
                v["p50"].as_f64().unwrap_or(0.0),
                v["p90"].as_f64().unwrap_or(0.0),
                v["p99"].as_f64().unwrap_or(0.0),
                v["max"].as_f64().unwrap_or(0.0),
                v["n"]
            )
        }
    };
    let mut s = format!(
        "pickcell probe: cell '{cell}', last {} cycles ({:.1} per s), {} since attach (ids {}–{})\n",
        f["window-cycles"],
        f["cycles-per-s"].as_f64().unwrap_or(0.0),
        f["cycles"],
        f["first-cycle-id"],
        f["last-cycle-id"]
    );
    s += "  capture → stage end:\n";
    for (_, name) in STAGES {
        s += &line(&format!("  {name}"), &f["stage-end-ms"][name]);
    }
    s += &line("capture → release", &f["capture-to-release-ms"]);
    s += &format!(
        "  shed {}  missed {}  lost {}  restarts {}\n",
        f["shed-by-stage"], f["missed-by-stage"], f["lost"], f["restarts"]
    );
    s += &format!(
        "  planner generation {}{}\n",
        f["planner-generation"],
        if f["planner-processes"].as_u64().unwrap_or(0) > 1 {
            format!(
                ", {} planner processes (a swap is under way)",
                f["planner-processes"]
            )
        } else {
            String::new()
        }
    );
    s
}

/// Attaches to `cell` and reports until `duration` passes or the cell stops.
pub fn probe(
    cell_name: &str,
    duration: Option<f64>,
    json: bool,
    window: usize,
    histogram: Option<&std::path::Path>,
) -> Result<()> {
    let cell = Cell::new(cell_name)?;
    if cell.alive_nodes() == 0 {
        bail!(
            "no cell named '{cell_name}' runs on this host: start it with `pickcell run --cell {cell_name}` or name a running one with --cell"
        );
    }
    let node = cell.node(&format!("probe-{}", std::process::id()))?;
    let reports = cell
        .subscriber::<CycleReport>(&node, &catalogue::CYCLE_REPORTS)
        .map_err(|e| anyhow::anyhow!("{e} (every probe slot of the cell may be taken)"))?;
    let beats = cell
        .subscriber::<Heartbeat>(&node, &catalogue::HEARTBEAT)
        .ok();
    let mut w = Window::new(window);
    let t0 = Instant::now();
    let mut next_show = t0 + Duration::from_secs(1);
    let tty = std::io::stdout().is_terminal() && !json;
    let mut stopped = false;
    loop {
        if !runtime::keep_running(&node, Duration::from_millis(10)) {
            break;
        }
        while let Ok(Some(r)) = reports.receive() {
            let r = *r.payload();
            w.add(r);
        }
        if let Some(b) = &beats {
            while let Ok(Some(h)) = b.receive() {
                w.heartbeat(h.payload());
            }
        }
        let now = Instant::now();
        if now >= next_show {
            next_show = now + Duration::from_secs(1);
            let f = w.figures();
            if json {
                println!("{f}");
            } else if tty {
                print!("\x1b[2J\x1b[H{}", show(&f, cell_name));
                let _ = std::io::stdout().flush();
            }
            // The cell's own nodes (not this probe's or another observer's).
            if cell.cell_nodes_alive() == 0 {
                stopped = true;
                break;
            }
        }
        if duration.is_some_and(|d| t0.elapsed().as_secs_f64() >= d) {
            break;
        }
    }
    drop(beats);
    drop(reports);
    drop(node);
    // The last one out of a stopped cell removes what iceoryx2 keeps per cell (the node
    // counter); nothing is touched while any node of the cell is listed.
    if stopped {
        cell.cleanup_dead_nodes();
        cell.remove_leftovers();
    }
    if let Some(path) = histogram {
        w.histograms(path, cell_name)
            .map_err(|e| anyhow::anyhow!("writing {}: {e}", path.display()))?;
        if !json {
            println!("latency histograms → {}", path.display());
        }
    }
    let f = w.figures();
    if json {
        println!(
            "{}",
            serde_json::json!({"summary": f, "cell-stopped": stopped})
        );
    } else {
        print!("{}", show(&f, cell_name));
        if stopped {
            println!("  the cell stopped");
        }
    }
    Ok(())
}

#[cfg(test)]
mod tests {
    use super::*;

    fn report(id: u64, decision: u32, late: u32) -> CycleReport {
        let mut r = CycleReport {
            cycle_id: id,
            capture_ns: 1_000_000_000,
            decision,
            late_stage: late,
            ..Default::default()
        };
        r.stage_end_ns[stage::MATCHER as usize] = 1_000_000_000 + id * 10_000_000;
        if decision == decision::RELEASED {
            r.release_ns = 1_000_000_000 + 300_000_000;
        }
        r
    }

    #[test]
    fn a_planner_beside_the_active_one_is_a_swap_not_a_restart() {
        let beat = |pid: u32, k: u32, name: &str, t_ms: u64| Heartbeat {
            pid,
            stage: k,
            t_ns: t_ms * 1_000_000,
            name: shared_types::Name32::new(name),
            ..Default::default()
        };
        let mut w = Window::new(10);
        w.heartbeat(&beat(10, stage::PLANNER, "planner-g1", 0));
        w.heartbeat(&beat(20, stage::INGEST, "ingest", 0));
        // A second planner, of the next generation, while the first still beats: a swap.
        w.heartbeat(&beat(11, stage::PLANNER, "planner-g2", 100));
        w.heartbeat(&beat(10, stage::PLANNER, "planner-g1", 150));
        w.heartbeat(&beat(11, stage::PLANNER, "planner-g2", 200));
        let f = w.figures();
        assert_eq!(f["restarts"], 0, "{f}");
        assert_eq!(f["planner-processes"], 2, "{f}");
        // The ingest's process replaced: a restart, however soon after its last beat.
        w.heartbeat(&beat(21, stage::INGEST, "ingest", 300));
        w.heartbeat(&beat(11, stage::PLANNER, "planner-g2", 1500));
        let f = w.figures();
        assert_eq!(f["restarts"], 1, "{f}");
        assert_eq!(f["planner-processes"], 1, "{f}");
    }

    #[test]
    fn the_window_counts_what_the_reports_say() {
        let mut w = Window::new(3);
        w.add(report(1, decision::RELEASED, 0));
        w.add(report(2, decision::SHED, stage::MATCHER));
        w.add(report(2, decision::SHED, stage::MATCHER));
        w.add(report(3, decision::DEADLINE_MISSED, stage::GATE));
        w.add(report(4, decision::RELEASED, 0));
        let f = w.figures();
        assert_eq!(f["ids-not-increasing"], 0);
        assert_eq!(f["cycles"], 4, "a report seen twice counts once: {f}");
        assert_eq!(f["window-cycles"], 3);
        assert_eq!(f["released"], 1, "cycle 1 left the window: {f}");
        assert_eq!(f["shed-by-stage"]["matcher"], 1);
        assert_eq!(f["missed-by-stage"]["gate"], 1);
        assert_eq!(f["capture-to-release-ms"]["p50"], 300.0);
        assert_eq!(f["stage-end-ms"]["matcher"]["max"], 40.0);
        let mut h = Heartbeat {
            stage: stage::GATE,
            pid: 10,
            ..Default::default()
        };
        w.heartbeat(&h);
        w.heartbeat(&h);
        h.pid = 11;
        w.heartbeat(&h);
        assert_eq!(w.figures()["restarts"], 1);
        // An id reused (a counter that started again) is counted.
        w.add(report(1, decision::SHED, stage::MATCHER));
        assert_eq!(w.figures()["ids-not-increasing"], 1);
    }
}
