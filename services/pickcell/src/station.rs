//! `pickcell operator-station`: the web page where a person answers the cells of this host
//! (§7). One process, one thread: it serves HTTP (tiny_http, loopback by default, every request
//! behind a token printed at start) and between requests reads the intervention requests, cycle
//! reports and verdicts of every cell it finds running; answers go out on the cell's
//! `intervention-answers` service like the simulated operator's. The queue and the checks are
//! `operator::desk`.

use anyhow::{Context, Result, bail};
use operator::desk::{Answer, Desk};
use runtime::{Cell, CellNode, Ipc, monotonic_ns};
use shared_types::{
    ControlRequest, ControlResponse, CycleReport, DetectionSet, Heartbeat, InterventionAnswer,
    InterventionRequest, Verdict, catalogue, control,
};
use std::collections::{BTreeMap, VecDeque};
use std::path::{Path, PathBuf};
use std::time::{Duration, Instant};

type Sub<T> = iceoryx2::port::subscriber::Subscriber<Ipc, T, ()>;
type Pub<T> = iceoryx2::port::publisher::Publisher<Ipc, T, ()>;
type PendingStatus =
    iceoryx2::pending_response::PendingResponse<Ipc, ControlRequest, (), ControlResponse, ()>;

/// How often the station looks for cells that started (a new cell's first request waits up to
/// this long to be attached; a scan reads a directory and lists the nodes of unattached cells).
const HOST_SCAN_EVERY: Duration = Duration::from_millis(250);

/// How often the station asks each cell's daemon for its status (order progress).
const STATUS_EVERY: Duration = Duration::from_secs(1);

/// One cell the station is attached to.
struct Attached {
    cell: Cell,
    requests: Sub<InterventionRequest>,
    reports: Sub<CycleReport>,
    verdicts: Sub<Verdict>,
    detections: Sub<DetectionSet>,
    heartbeats: Sub<Heartbeat>,
    answers: Pub<InterventionAnswer>,
    control: runtime::ControlClient,
    /// The status request under way, and when it was sent.
    status_pending: Option<(PendingStatus, Instant)>,
    /// The daemon's last status answer, and when it came.
    status: Option<(ControlResponse, Instant)>,
    /// The last cycles (newest last).
    cycles: VecDeque<CycleReport>,
    /// The last verdicts (newest last).
    last_verdicts: VecDeque<Verdict>,
    /// The last detection sets (newest last): a request's candidates are its cycle's.
    last_sets: VecDeque<DetectionSet>,
    /// Each stage process's last heartbeat: name → (pid, when seen).
    stages: BTreeMap<String, (u32, Instant)>,
    // Ports are dropped before the node they were made on.
    _node: CellNode,
}

impl Attached {
    /// Drops the station's ports and node; the last one out of a stopped cell removes what
    /// iceoryx2 keeps for it (as the probe does), so nothing of the cell is left in /dev/shm.
    fn detach(self) {
        let Attached {
            cell,
            requests,
            reports,
            verdicts,
            detections,
            heartbeats,
            answers,
            control,
            status_pending,
            _node,
            ..
        } = self;
        drop(status_pending);
        drop((
            requests, reports, verdicts, detections, heartbeats, answers, control,
        ));
        drop(_node);
        cell.cleanup_dead_nodes();
        // No process of the cell left: remove what it and the station left behind, as a new
        // `pickcell run` of the cell would.
        let _ = cell.reset_stale();
    }

    fn open(name: &str) -> Result<Attached> {
        let cell = Cell::new(name)?;
        let node = cell.node(&format!("station-{}", std::process::id()))?;
        let control = cell
            .control(&node)?
            .client_builder()
            .create()
            .map_err(|e| anyhow::anyhow!("control client on cell '{name}': {e:?}"))?;
        Ok(Attached {
            requests: cell.subscriber(&node, &catalogue::INTERVENTION_REQUESTS)?,
            reports: cell.subscriber(&node, &catalogue::CYCLE_REPORTS)?,
            verdicts: cell.subscriber(&node, &catalogue::VERDICTS)?,
            detections: cell.subscriber(&node, &catalogue::DETECTIONS)?,
            heartbeats: cell.subscriber(&node, &catalogue::HEARTBEAT)?,
            answers: cell.publisher(&node, &catalogue::INTERVENTION_ANSWERS)?,
            control,
            status_pending: None,
            status: None,
            cycles: VecDeque::new(),
            last_verdicts: VecDeque::new(),
            last_sets: VecDeque::new(),
            stages: BTreeMap::new(),
            _node: node,
            cell,
        })
    }

    /// Asks the daemon for its status every [`STATUS_EVERY`] without waiting for the answer
    /// (the station has one thread); takes the answer when it has come. True if it changed.
    fn poll_status(&mut self) -> bool {
        let mut changed = false;
        if let Some((p, sent)) = &self.status_pending {
            match p.receive() {
                Ok(Some(r)) => {
                    self.status = Some((*r.payload(), Instant::now()));
                    self.status_pending = None;
                    changed = true;
                }
                // A daemon that does not answer in time (busy starting, or gone) is asked again.
                Ok(None) if sent.elapsed() < 5 * STATUS_EVERY => {}
                _ => self.status_pending = None,
            }
        }
        let due = self
            .status
            .as_ref()
            .is_none_or(|(_, t)| t.elapsed() >= STATUS_EVERY);
        if self.status_pending.is_none() && due {
            let req = ControlRequest {
                kind: control::STATUS,
                ..Default::default()
            };
            if let Ok(p) = self.control.send_copy(req) {
                self.status_pending = Some((p, Instant::now()));
            }
        }
        changed
    }
}

/// The detections of `set` as the page's controls hold a pose: origin (mm), the resting face
/// nearest each one's orientation, its yaw, and the tilt that remains off that face.
fn candidates_of(
    set: &DetectionSet,
    faces: &[nalgebra::UnitQuaternion<f64>],
) -> Vec<serde_json::Value> {
    set.detections
        .iter()
        .take(set.count as usize)
        .filter_map(|d| {
            let iso = hw::geom::iso_from_row_major(&d.base_from_part, 1e-3).ok()?;
            let (face, yaw, tilt) = operator::desk::face_and_yaw(&iso.rotation, faces)?;
            let t = iso.translation.vector * 1e3;
            Some(serde_json::json!({
                "x_mm": t.x, "y_mm": t.y, "z_mm": t.z,
                "face": face, "yaw_deg": yaw, "tilt_deg": tilt,
                "rho_mm": d.rho_m * 1e3,
                "filtered": d.filtered_fraction,
            }))
        })
        .collect()
}

/// The names of the cells with shared memory on this host.
fn cells_on_host() -> Vec<String> {
    let mut v: Vec<String> = std::fs::read_dir("/dev/shm")
        .map(|rd| {
            rd.flatten()
                .filter_map(|e| {
                    let f = e.file_name().to_string_lossy().into_owned();
                    let rest = f.strip_prefix("iox2_pc_")?;
                    Some(rest.split('_').next()?.to_string())
                })
                .collect()
        })
        .unwrap_or_default();
    v.sort();
    v.dedup();
    v.retain(|n| runtime::cell_name_problem(n).is_none());
    v
}

/// The station's state: the desk and the cells.
struct Station {
    desk: Desk,
    cells: BTreeMap<String, Attached>,
    /// When the host was last scanned for cells.
    scanned: Option<Instant>,
    /// First time each request was served to a page.
    shown_ns: BTreeMap<(String, u64), u64>,
    /// Request sent by the cell → first served to a page, ms, per request (same host, same
    /// CLOCK_MONOTONIC).
    shown_after_ms: Vec<f64>,
    /// Bumped whenever what a page shows changes (a request, a cycle report, a verdict): a
    /// page waiting on an older version is answered at once.
    version: u64,
    /// Resting orientations by part type, most likely first (the page's "face" choice).
    faces: BTreeMap<String, Vec<nalgebra::UnitQuaternion<f64>>>,
    /// Surface samples by part type (part frame, m), for the page's 3D view.
    samples: BTreeMap<String, Vec<nalgebra::Point3<f64>>>,
    parts_dir: PathBuf,
    /// Folders whose figure PNGs the page offers.
    figure_dirs: Vec<PathBuf>,
    /// Only cells whose name starts with this.
    only: String,
}

impl Station {
    /// How far the part's highest point is above its origin when it lies in orientation `q`, m.
    fn top_above_origin(&self, part: &str, q: &nalgebra::UnitQuaternion<f64>) -> Option<f64> {
        let m = hw::part::PartModel::load(&self.parts_dir, part).ok()?;
        m.mesh
            .vertices
            .iter()
            .map(|p| (q * p.coords).z)
            .max_by(f64::total_cmp)
    }

    /// The resting orientations of `part` (none if its model cannot be loaded).
    fn faces_of(&mut self, part: &str) -> &[nalgebra::UnitQuaternion<f64>] {
        let dir = self.parts_dir.clone();
        self.faces.entry(part.to_string()).or_insert_with(|| {
            match hw::part::PartModel::load(&dir, part) {
                Ok(m) => {
                    let mut f = hw::scene::stable_orientations(&m);
                    f.sort_by(|a, b| b.1.total_cmp(&a.1));
                    f.into_iter().map(|(q, _)| q).collect()
                }
                Err(e) => {
                    tracing::warn!(part, error = %e, "part model not loaded: no resting faces to offer");
                    Vec::new()
                }
            }
        })
    }

    /// Surface samples of `part` about 4 mm apart (none if its model cannot be loaded).
    fn samples_of(&mut self, part: &str) -> &[nalgebra::Point3<f64>] {
        let dir = self.parts_dir.clone();
        self.samples.entry(part.to_string()).or_insert_with(|| {
            match hw::part::PartModel::load(&dir, part)
                .map_err(|e| e.to_string())
                .and_then(|m| domain::model::Model::new(&m, 0.004).map_err(|e| e.to_string()))
            {
                Ok(m) => m.points,
                Err(e) => {
                    tracing::warn!(part, error = %e, "part model not loaded: nothing to draw in 3D");
                    Vec::new()
                }
            }
        })
    }

    /// The answer a page's body describes: (cell, cycle, answer). A click on the part lands on
    /// its top, so for a chosen face the origin is put that far below the clicked point.
    fn answer_of(&mut self, v: &serde_json::Value) -> (String, u64, Answer) {
        let f = |k: &str| v[k].as_f64().unwrap_or(f64::NAN);
        let cell = v["cell"].as_str().unwrap_or_default().to_string();
        let cycle = v["cycle"].as_u64().unwrap_or(0);
        let mut a = Answer {
            found: v["found"].as_bool().unwrap_or(true),
            position_mm: [f("x_mm"), f("y_mm"), f("z_mm")],
            yaw_deg: f("yaw_deg"),
            face: v["face"].as_u64().map(|k| k as usize),
        };
        let part = self.part_of(&cell, cycle);
        let faces = self.faces_of(&part).to_vec();
        if v["z_is_top"].as_bool().unwrap_or(false)
            && let Some(q) = a.face.and_then(|k| faces.get(k))
            && let Some(top) = self.top_above_origin(&part, q)
        {
            a.position_mm[2] -= top * 1e3;
        }
        (cell, cycle, a)
    }

    fn part_of(&self, cell: &str, cycle: u64) -> String {
        self.desk
            .get(cell, cycle)
            .map(|o| o.request.part.as_str().to_string())
            .unwrap_or_default()
    }

    /// The part's surface samples (base frame, mm, flat x, y, z) placed where the answer in `v`
    /// would put it: [`Desk::check`], the same check and pose [`Desk::answer`] sends, shown
    /// before it is sent.
    fn preview(&mut self, v: &serde_json::Value) -> Result<Vec<f64>, String> {
        let (cell, cycle, mut a) = self.answer_of(v);
        a.found = true;
        let part = self.part_of(&cell, cycle);
        let faces = self.faces_of(&part).to_vec();
        let checked = self.desk.check(&cell, cycle, &a, &faces);
        let pose = checked
            .map_err(|e| e.to_string())?
            .and_then(|p| hw::geom::iso_from_row_major(&p, 1e-3).ok())
            .ok_or("the answer gives no pose")?;
        Ok(self
            .samples_of(&part)
            .iter()
            .flat_map(|p| {
                let q = pose * p;
                [q.x * 1e3, q.y * 1e3, q.z * 1e3]
            })
            .collect())
    }

    /// The cloud a request of `cell` for `cycle` was raised with.
    fn request_cloud(&self, cell: &str, cycle: u64) -> Result<hw::ply::Cloud, String> {
        let o = self
            .desk
            .get(cell, cycle)
            .ok_or_else(|| format!("no request of cell '{cell}' for cycle {cycle}"))?;
        let path = o.request.cloud_path.as_str();
        hw::ply::read_cloud(Path::new(path), 1 << 26).map_err(|e| e.to_string())
    }

    /// A request's cloud for the 3D view: base frame, mm (0.1 mm steps), flat x, y, z, every
    /// k-th valid point so that at most `max` remain.
    fn cloud(&self, cell: &str, cycle: u64, max: usize) -> Result<Vec<f64>, String> {
        let c = self.request_cloud(cell, cycle)?;
        let valid: Vec<_> = c.points.iter().filter(|p| p.is_valid()).collect();
        let step = valid.len().div_ceil(max.max(1)).max(1);
        let r = |x: f32| (x as f64 * 1e4).round() / 10.0;
        Ok(valid
            .iter()
            .step_by(step)
            .flat_map(|p| [r(p.x), r(p.y), r(p.z)])
            .collect())
    }

    /// Attaches to new cells, detaches from stopped ones (so a restarted cell is never blocked
    /// by the station's node), reads every cell's services.
    fn poll(&mut self) {
        if self.scanned.is_none_or(|t| t.elapsed() > HOST_SCAN_EVERY) {
            self.scanned = Some(Instant::now());
            // Only observers' nodes left (this station's, other stations', probes'): the cell
            // stopped.
            let stopped: Vec<String> = self
                .cells
                .iter()
                .filter(|(_, a)| a.cell.cell_nodes_alive() == 0)
                .map(|(n, _)| n.clone())
                .collect();
            for name in stopped {
                if let Some(a) = self.cells.remove(&name) {
                    a.detach();
                    tracing::info!(cell = %name, "cell stopped; detached");
                }
            }
            for name in cells_on_host() {
                if self.cells.contains_key(&name) || !name.starts_with(&self.only) {
                    continue;
                }
                let Ok(c) = Cell::new(&name) else { continue };
                if c.cell_nodes_alive() == 0 {
                    continue;
                }
                match Attached::open(&name) {
                    Ok(a) => {
                        tracing::info!(cell = %name, "attached");
                        self.cells.insert(name, a);
                    }
                    Err(e) => tracing::debug!(cell = %name, error = %e, "not attached (yet)"),
                }
            }
        }
        let now = monotonic_ns();
        for (name, a) in &mut self.cells {
            while let Ok(Some(r)) = a.requests.receive() {
                tracing::info!(cell = %name, cycle = r.cycle_id, part = r.part.as_str(), "intervention request");
                self.desk.on_request(name, *r, now);
                self.version += 1;
            }
            while let Ok(Some(r)) = a.reports.receive() {
                self.version += 1;
                self.desk.on_cycle(name, r.cycle_id);
                a.cycles.push_back(*r);
                if a.cycles.len() > 20 {
                    a.cycles.pop_front();
                }
            }
            while let Ok(Some(v)) = a.verdicts.receive() {
                self.version += 1;
                a.last_verdicts.push_back(*v);
                if a.last_verdicts.len() > 20 {
                    a.last_verdicts.pop_front();
                }
            }
            while let Ok(Some(d)) = a.detections.receive() {
                self.version += 1;
                a.last_sets.push_back(*d);
                if a.last_sets.len() > 20 {
                    a.last_sets.pop_front();
                }
            }
            // Heartbeats come ten times a second per stage: they change what a page shows only
            // by ages, which the page's once-a-second refresh keeps current.
            while let Ok(Some(h)) = a.heartbeats.receive() {
                a.stages
                    .insert(h.name.as_str().to_string(), (h.pid, Instant::now()));
            }
            if a.poll_status() {
                self.version += 1;
            }
        }
    }

    /// A request's candidates: the matcher's detections of its cycle, as the page's controls
    /// hold a pose (origin in mm, resting face, yaw), best first.
    fn candidates(&mut self, cell: &str, cycle: u64, part: &str) -> Vec<serde_json::Value> {
        let Some(set) = self
            .cells
            .get(cell)
            .and_then(|a| a.last_sets.iter().find(|d| d.stamp.cycle_id == cycle))
            .copied()
        else {
            return Vec::new();
        };
        let faces = self.faces_of(part).to_vec();
        candidates_of(&set, &faces)
    }

    /// The pictures the page shows (Fig. 22, Figs. 26–27): PNG files with "fig" in their name in
    /// the figure folders, by name.
    fn figures(&self) -> BTreeMap<String, PathBuf> {
        let mut out = BTreeMap::new();
        for dir in &self.figure_dirs {
            let Ok(rd) = std::fs::read_dir(dir) else {
                continue;
            };
            for e in rd.flatten() {
                let p = e.path();
                let Some(name) = p.file_name().and_then(|n| n.to_str()).map(str::to_string) else {
                    continue;
                };
                if name.ends_with(".png") && name.contains("fig") {
                    out.entry(name).or_insert(p);
                }
            }
        }
        out
    }

    fn state_json(&mut self) -> serde_json::Value {
        let now = monotonic_ns();
        let mut requests = Vec::new();
        let parts: Vec<String> = self
            .desk
            .all()
            .map(|o| o.request.part.as_str().to_string())
            .collect();
        let faces: BTreeMap<String, usize> = parts
            .iter()
            .map(|p| (p.clone(), self.faces_of(p).len()))
            .collect();
        let open: Vec<(String, u64, String)> = self
            .desk
            .all()
            .filter(|o| o.closed.is_none())
            .map(|o| {
                (
                    o.cell.clone(),
                    o.request.cycle_id,
                    o.request.part.as_str().to_string(),
                )
            })
            .collect();
        let candidates: BTreeMap<(String, u64), Vec<serde_json::Value>> = open
            .into_iter()
            .map(|(cell, cycle, part)| {
                let c = self.candidates(&cell, cycle, &part);
                ((cell, cycle), c)
            })
            .collect();
        for o in self.desk.all() {
            let r = &o.request;
            let g = &r.base_from_part_guess;
            let key = (o.cell.clone(), r.cycle_id);
            if let std::collections::btree_map::Entry::Vacant(e) = self.shown_ns.entry(key) {
                e.insert(now);
                if r.request_ns > 0 && r.request_ns <= now {
                    let ms = (now - r.request_ns) as f64 / 1e6;
                    tracing::debug!(cell = %o.cell, cycle = r.cycle_id, ms, "request shown on a page");
                    self.shown_after_ms.push(ms);
                }
            }
            // After an answer: the cell's next verdict (its gate on the refined pose).
            let verdict = self.cells.get(&o.cell).and_then(|a| {
                a.last_verdicts
                    .iter()
                    .find(|v| o.answer.is_some() && v.stamp.cycle_id > r.cycle_id)
            });
            let candidates = candidates
                .get(&(o.cell.clone(), r.cycle_id))
                .cloned()
                .unwrap_or_default();
            requests.push(serde_json::json!({
                "candidates": candidates,
                "cell": o.cell,
                "cycle": r.cycle_id,
                "part": r.part.as_str(),
                "reason": r.reason,
                "age_s": now.saturating_sub(o.seen_ns) as f64 / 1e9,
                "guess_mm": [g[3] * 1e3, g[7] * 1e3, g[11] * 1e3],
                "has_image": !r.image_path.as_str().is_empty(),
                "faces": faces.get(r.part.as_str()).copied().unwrap_or(0),
                "closed": o.closed,
                "verdict": verdict.map(|v| serde_json::json!({
                    "cycle": v.stamp.cycle_id,
                    "accepted": v.verdict == shared_types::verdict::ACCEPT,
                    "probability": v.probability,
                    "refined_mm": [
                        v.detection.base_from_part[3] * 1e3,
                        v.detection.base_from_part[7] * 1e3,
                        v.detection.base_from_part[11] * 1e3
                    ],
                })),
            }));
        }
        let cells: Vec<serde_json::Value> = self
            .cells
            .iter()
            .map(|(name, a)| {
                serde_json::json!({
                    "cell": name,
                    "status": a.status.as_ref().map(|(r, t)| serde_json::json!({
                        "message": r.message.as_str(),
                        "mode": r.mode,
                        "parts_done": r.parts_done,
                        "parts_total": r.parts_total,
                        "age_s": t.elapsed().as_secs_f64(),
                    })),
                    "stages": a.stages.iter().map(|(n, (pid, t))| serde_json::json!({
                        "name": n, "pid": pid, "age_s": t.elapsed().as_secs_f64(),
                    })).collect::<Vec<_>>(),
                    "cycles": a.cycles.iter().rev().map(|c| serde_json::json!({
                        "cycle": c.cycle_id,
                        "decision": supervisor::order::decision_name(c.decision),
                        "release_ms": if c.release_ns > 0 {
                            Some(c.release_ns.saturating_sub(c.capture_ns) as f64 / 1e6)
                        } else { None },
                    })).collect::<Vec<_>>(),
                })
            })
            .collect();
        let mut after = self.shown_after_ms.clone();
        after.sort_by(f64::total_cmp);
        let q = |p: f64| {
            (!after.is_empty()).then(|| after[((after.len() - 1) as f64 * p).round() as usize])
        };
        serde_json::json!({
            "version": self.version,
            "requests": requests,
            "cells": cells,
            "figures": self.figures().into_keys().collect::<Vec<_>>(),
            "request_to_page_ms": {"requests": after.len(), "p50": q(0.5), "p99": q(0.99), "max": q(1.0)},
        })
    }

    /// The base-frame point (mm) at pixel (u, v) of a request's cloud, or the nearest valid
    /// one within 10 px.
    fn point(&self, cell: &str, cycle: u64, u: i64, v: i64) -> Result<[f64; 3], String> {
        let c = self.request_cloud(cell, cycle)?;
        let (w, h) = (c.width as i64, c.height as i64);
        let mut best: Option<(i64, [f64; 3])> = None;
        for dv in -10..=10i64 {
            for du in -10..=10i64 {
                let (x, y) = (u + du, v + dv);
                if x < 0 || y < 0 || x >= w || y >= h {
                    continue;
                }
                let p = c.points[(y * w + x) as usize];
                let d = du * du + dv * dv;
                if p.is_valid() && best.is_none_or(|b| d < b.0) {
                    best = Some((d, [p.x as f64 * 1e3, p.y as f64 * 1e3, p.z as f64 * 1e3]));
                }
            }
        }
        best.map(|b| b.1)
            .ok_or_else(|| format!("no point of the cloud near pixel ({u}, {v})"))
    }
}

fn query(url: &str) -> BTreeMap<String, String> {
    url.split_once('?')
        .map(|(_, q)| {
            q.split('&')
                .filter_map(|kv| kv.split_once('='))
                .map(|(k, v)| (k.to_string(), v.replace("%20", " ")))
                .collect()
        })
        .unwrap_or_default()
}

fn respond(req: tiny_http::Request, code: u16, kind: &str, body: Vec<u8>) {
    let header = tiny_http::Header::from_bytes(&b"Content-Type"[..], kind.as_bytes());
    let mut r = tiny_http::Response::from_data(body).with_status_code(code);
    if let Ok(h) = header {
        r = r.with_header(h);
    }
    if let Err(e) = req.respond(r) {
        tracing::debug!(error = %e, "response not sent");
    }
}

fn json(req: tiny_http::Request, code: u16, v: serde_json::Value) {
    respond(req, code, "application/json", v.to_string().into_bytes());
}

fn random_token() -> String {
    let mut b = [0u8; 16];
    if let Ok(mut f) = std::fs::File::open("/dev/urandom") {
        let _ = std::io::Read::read_exact(&mut f, &mut b);
    }
    b.iter().map(|x| format!("{x:02x}")).collect()
}

const PAGE: &str = include_str!("station.html");

/// Serves the station on `bind` for the cells whose name starts with `only` (all: "") until
/// SIGTERM/SIGINT; `url_file` gets the page's address with the token (for `pickcell status`).
pub fn run(bind: &str, token: Option<String>, only: &str, cfg: &runtime::CellConfig) -> Result<()> {
    let server = tiny_http::Server::http(bind).map_err(|e| {
        anyhow::anyhow!(
            "cannot listen on {bind}: {e} (another station running? pick another --bind)"
        )
    })?;
    let token = token.unwrap_or_else(random_token);
    if token.len() < 8 {
        bail!("--token must have at least 8 characters");
    }
    let addr = server
        .server_addr()
        .to_ip()
        .map_or(bind.to_string(), |a| a.to_string());
    let url = format!("http://{addr}/?token={token}");
    let url_file = url_file(cfg);
    std::fs::create_dir_all(cfg.state_dir()).ok();
    std::fs::write(&url_file, &url).with_context(|| format!("writing {}", url_file.display()))?;
    println!("operator station: {url}");
    let runtime::config::ArmSection::Sim(arm) = &cfg.arm;
    let mut st = Station {
        desk: Desk::new(arm.workspace_min_mm, arm.workspace_max_mm),
        cells: BTreeMap::new(),
        scanned: None,
        shown_ns: BTreeMap::new(),
        shown_after_ms: Vec::new(),
        version: 0,
        faces: BTreeMap::new(),
        samples: BTreeMap::new(),
        parts_dir: cfg.parts_dir(),
        figure_dirs: vec![
            cfg.fine_positioning_dir(),
            cfg.state_dir(),
            PathBuf::from("."),
        ],
        only: only.to_string(),
    };
    for sig in [libc::SIGTERM, libc::SIGINT] {
        // SAFETY: the handler only stores to an atomic flag (async-signal-safe).
        unsafe {
            libc::signal(sig, on_signal as *const () as libc::sighandler_t);
        }
    }
    // Pages waiting for the state to change (`/api/state?after=VERSION`), with their deadline:
    // a new request reaches them as soon as the station sees it, not at their next poll.
    let mut waiting: Vec<(tiny_http::Request, Instant)> = Vec::new();
    while !STOP.load(std::sync::atomic::Ordering::Relaxed) {
        let seen = st.version;
        st.poll();
        if !waiting.is_empty() {
            let changed = st.version != seen;
            let now = Instant::now();
            let (due, rest): (Vec<_>, Vec<_>) = std::mem::take(&mut waiting)
                .into_iter()
                .partition(|(_, by)| changed || now >= *by);
            waiting = rest;
            if !due.is_empty() {
                let s = st.state_json();
                for (req, _) in due {
                    json(req, 200, s.clone());
                }
            }
        }
        let Ok(Some(mut req)) = server.recv_timeout(Duration::from_millis(10)) else {
            continue;
        };
        let url_s = req.url().to_string();
        let q = query(&url_s);
        let path = url_s.split('?').next().unwrap_or("").to_string();
        if q.get("token") != Some(&token) {
            json(
                req,
                401,
                serde_json::json!({"error": "missing or wrong token: open the address the station printed at start (also in `pickcell status`)"}),
            );
            continue;
        }
        match (req.method(), path.as_str()) {
            (tiny_http::Method::Get, "/") => respond(
                req,
                200,
                "text/html; charset=utf-8",
                PAGE.as_bytes().to_vec(),
            ),
            (tiny_http::Method::Get, "/api/state") => {
                // With `after` = the version the page has: held until something changes, at
                // most a second (the ages shown stay current).
                if q.get("after").and_then(|v| v.parse::<u64>().ok()) == Some(st.version) {
                    waiting.push((req, Instant::now() + Duration::from_secs(1)));
                    continue;
                }
                let s = st.state_json();
                json(req, 200, s)
            }
            (tiny_http::Method::Get, "/api/image") => {
                let key = (
                    q.get("cell").cloned().unwrap_or_default(),
                    q.get("cycle").and_then(|c| c.parse().ok()).unwrap_or(0),
                );
                match st
                    .desk
                    .get(&key.0, key.1)
                    .map(|o| o.request.image_path.as_str().to_string())
                {
                    Some(p) => match std::fs::read(&p) {
                        Ok(b) => respond(req, 200, "image/png", b),
                        Err(e) => json(req, 404, serde_json::json!({"error": format!("{p}: {e}")})),
                    },
                    None => json(req, 404, serde_json::json!({"error": "no such request"})),
                }
            }
            (tiny_http::Method::Get, "/api/figure") => {
                // Only a name the station lists: no path from the page is opened.
                let name = q.get("name").cloned().unwrap_or_default();
                match st.figures().get(&name) {
                    Some(p) => match std::fs::read(p) {
                        Ok(b) => respond(req, 200, "image/png", b),
                        Err(e) => json(
                            req,
                            404,
                            serde_json::json!({"error": format!("{}: {e}", p.display())}),
                        ),
                    },
                    None => json(req, 404, serde_json::json!({"error": "no such figure"})),
                }
            }
            (tiny_http::Method::Get, "/api/point") => {
                let n = |k: &str| q.get(k).and_then(|v| v.parse::<i64>().ok()).unwrap_or(-1);
                let cell = q.get("cell").cloned().unwrap_or_default();
                match st.point(
                    &cell,
                    n("cycle").max(0) as u64,
                    n("u"),
                    n("v") - supervisor::intervention::INTERVENTION_TITLE_PX as i64,
                ) {
                    Ok(p) => json(req, 200, serde_json::json!({"point_mm": p})),
                    Err(e) => json(req, 400, serde_json::json!({"error": e})),
                }
            }
            (tiny_http::Method::Get, "/api/cloud") => {
                let cell = q.get("cell").cloned().unwrap_or_default();
                let cycle = q.get("cycle").and_then(|c| c.parse().ok()).unwrap_or(0);
                match st.cloud(&cell, cycle, 40_000) {
                    Ok(p) => json(req, 200, serde_json::json!({"points_mm": p})),
                    Err(e) => json(req, 404, serde_json::json!({"error": e})),
                }
            }
            (tiny_http::Method::Post, "/api/preview") => {
                let mut body = String::new();
                let _ = std::io::Read::read_to_string(req.as_reader(), &mut body);
                let v: serde_json::Value = serde_json::from_str(&body).unwrap_or_default();
                match st.preview(&v) {
                    Ok(p) => json(req, 200, serde_json::json!({"points_mm": p})),
                    Err(e) => json(req, 400, serde_json::json!({"error": e})),
                }
            }
            (tiny_http::Method::Post, "/api/answer") => {
                let mut body = String::new();
                let _ = std::io::Read::read_to_string(req.as_reader(), &mut body);
                let who = format!(
                    "web:{}",
                    req.remote_addr()
                        .map_or("?".to_string(), |a| a.ip().to_string())
                );
                let v: serde_json::Value = serde_json::from_str(&body).unwrap_or_default();
                let (cell, cycle, a) = st.answer_of(&v);
                let part = st.part_of(&cell, cycle);
                let faces = st.faces_of(&part).to_vec();
                let sent = st
                    .desk
                    .answer(&cell, cycle, &a, &faces, &who)
                    .map_err(|e| e.to_string())
                    .and_then(|m| {
                        let att = st
                            .cells
                            .get(&cell)
                            .ok_or_else(|| format!("cell '{cell}' is not running"))?;
                        att.answers
                            .send_copy(m)
                            .map_err(|e| format!("answer not sent: {e:?}"))?;
                        Ok(m)
                    });
                match sent {
                    Ok(_) => {
                        st.version += 1;
                        tracing::info!(cell = %cell, cycle, who = %who, found = a.found, "answer sent");
                        json(
                            req,
                            200,
                            serde_json::json!({"ok": true, "message": format!("answer for cycle {cycle} sent to cell '{cell}'")}),
                        )
                    }
                    Err(e) => json(req, 409, serde_json::json!({"ok": false, "error": e})),
                }
            }
            _ => json(req, 404, serde_json::json!({"error": "no such page"})),
        }
    }
    let _ = std::fs::remove_file(&url_file);
    for (_, a) in std::mem::take(&mut st.cells) {
        a.detach();
    }
    Ok(())
}

static STOP: std::sync::atomic::AtomicBool = std::sync::atomic::AtomicBool::new(false);

extern "C" fn on_signal(_: libc::c_int) {
    STOP.store(true, std::sync::atomic::Ordering::Relaxed);
}

/// Where a running station's address is, for `pickcell status`.
pub fn url_file(cfg: &runtime::CellConfig) -> PathBuf {
    cfg.state_dir().join("operator-station.url")
}

#[cfg(test)]
mod tests {
    use super::*;
    use shared_types::{InterventionRequest, Name32};

    fn station() -> Station {
        let mut desk = Desk::new([-800.0, -800.0, -20.0], [800.0, 800.0, 900.0]);
        let mut guess = shared_types::IDENTITY_4X4;
        guess[3] = 0.05;
        desk.on_request(
            "c",
            InterventionRequest {
                cycle_id: 7,
                part: Name32::new("calibration-block"),
                base_from_part_guess: guess,
                ..Default::default()
            },
            0,
        );
        Station {
            desk,
            cells: BTreeMap::new(),
            scanned: None,
            shown_ns: BTreeMap::new(),
            shown_after_ms: Vec::new(),
            version: 0,
            faces: BTreeMap::new(),
            samples: BTreeMap::new(),
            parts_dir: Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts"),
            figure_dirs: Vec::new(),
            only: String::new(),
        }
    }

    /// The 3D view shows the part where the answer sends it: the preview's points are the
    /// model's samples at the very pose the desk then sends, for a chosen face, a yaw and a
    /// click on the part's top.
    #[test]
    fn the_preview_is_the_pose_the_answer_sends() {
        let mut st = station();
        let v = serde_json::json!({
            "cell": "c", "cycle": 7, "found": true,
            "x_mm": 40.0, "y_mm": -25.0, "z_mm": 60.0, "yaw_deg": 35.0,
            "face": 1, "z_is_top": true,
        });
        let shown = st.preview(&v).unwrap();
        let samples = st.samples_of("calibration-block").to_vec();
        assert!(samples.len() > 50, "{} samples", samples.len());
        assert_eq!(shown.len(), 3 * samples.len());
        let (cell, cycle, a) = st.answer_of(&v);
        let faces = st.faces_of("calibration-block").to_vec();
        let sent = st.desk.answer(&cell, cycle, &a, &faces, "test").unwrap();
        let pose = hw::geom::iso_from_row_major(&sent.base_from_part, 1e-3).unwrap();
        for (p, s) in samples.iter().zip(shown.chunks(3)) {
            let q = pose * p;
            assert!((q.coords * 1e3 - nalgebra::Vector3::new(s[0], s[1], s[2])).norm() < 1e-6);
        }
        // The click was on the top: every drawn point lies at or below it.
        assert!(shown.chunks(3).all(|s| s[2] <= 60.0 + 1e-6));
        assert!(shown.chunks(3).any(|s| (s[2] - 60.0).abs() < 1.0));
    }

    #[test]
    fn a_candidate_is_the_pose_the_desk_sends_when_the_page_uses_it() {
        let mut st = station();
        let faces = st.faces_of("calibration-block").to_vec();
        // A detection lying on the block's second face, turned 30° about the vertical.
        let rot = nalgebra::UnitQuaternion::from_axis_angle(
            &nalgebra::Vector3::z_axis(),
            30f64.to_radians(),
        ) * faces[1];
        let pose =
            nalgebra::Isometry3::from_parts(nalgebra::Translation3::new(0.12, -0.04, 0.03), rot);
        let mut set = DetectionSet {
            count: 2,
            ..Default::default()
        };
        set.detections[0].base_from_part = hw::geom::row_major_from_iso(&pose);
        set.detections[0].rho_m = 0.0012;
        // Not a rigid transform: left out, not a candidate at the origin.
        set.detections[1].base_from_part = [0.0; 16];
        let c = candidates_of(&set, &faces);
        assert_eq!(c.len(), 1, "{c:?}");
        assert_eq!(c[0]["face"], 1);
        assert!(
            (c[0]["yaw_deg"].as_f64().unwrap() - 30.0).abs() < 1e-6,
            "{c:?}"
        );
        assert!((c[0]["rho_mm"].as_f64().unwrap() - 1.2).abs() < 1e-9);
        // The page sends the candidate's fields; the desk's pose is the detection's.
        let mut body = c[0].clone();
        body["cell"] = "c".into();
        body["cycle"] = 7.into();
        body["found"] = true.into();
        let (cell, cycle, a) = st.answer_of(&body);
        let sent = st.desk.check(&cell, cycle, &a, &faces).unwrap().unwrap();
        let back = hw::geom::iso_from_row_major(&sent, 1e-6).unwrap();
        assert!((back.translation.vector - pose.translation.vector).norm() < 1e-9);
        assert!(back.rotation.angle_to(&pose.rotation) < 1e-6);
    }

    #[test]
    fn a_preview_of_an_unknown_request_or_bad_numbers_is_refused() {
        let mut st = station();
        let unknown = serde_json::json!({"cell": "c", "cycle": 8, "x_mm": 0.0, "y_mm": 0.0, "z_mm": 0.0, "yaw_deg": 0.0});
        assert!(st.preview(&unknown).unwrap_err().contains("no request"));
        let nan = serde_json::json!({"cell": "c", "cycle": 7, "x_mm": "a", "y_mm": 0.0, "z_mm": 0.0, "yaw_deg": 0.0});
        assert!(
            st.preview(&nan)
                .unwrap_err()
                .contains("not a finite number")
        );
        assert!(st.cloud("c", 8, 100).unwrap_err().contains("no request"));
    }
}
