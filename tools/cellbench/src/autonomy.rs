//! `cellbench autonomy`: the whole cell, end to end, as a user runs it — `pickcell run
//! --exit-when-idle` on many bins, with every stage process, the simulated arm (fast: its motion
//! runs `time-scale` × real time) and the simulated operator — and what the cell did, read back
//! from its journal: parts delivered, wrong parts, interventions, randomizes and failed picks per
//! part, time per part, capture → release latency.
//!
//! Each setup (camera pose × sensor model × part set) is calibrated first, as a user would for
//! their camera (`pickcell calibrate`), then runs `orders` orders of `parts` parts, each on a
//! fresh bin of its own seed. This is the yardstick of the perception, gate and planner work.

use anyhow::{Context, Result, bail};
use std::collections::BTreeMap;
use std::path::{Path, PathBuf};
use std::process::Command;
use std::time::{Duration, Instant};

/// Part types with counts: an order's items, or the bin's mix.
type Parts<'a> = &'a [(String, u32)];

/// Settings of one run.
pub struct Autonomy {
    /// Orders per setup.
    pub orders: usize,
    /// Parts per order.
    pub parts: usize,
    /// Camera poses (`match_bench::pose` names).
    pub poses: Vec<String>,
    /// Sensor models.
    pub models: Vec<String>,
    /// Part sets: shipped, generated.
    pub sets: Vec<String>,
    /// Bin seeds start here.
    pub seed_base: u64,
    /// Camera width (height 0.8 ×).
    pub width: u32,
    /// Arm motion speed-up.
    pub time_scale: f64,
    /// Reference clouds per part for the calibration.
    pub calibration_samples: usize,
    /// Extra `section.key=value` settings for every config (TOML values).
    pub set: Vec<String>,
    /// Who answers the cell's requests: `sim` (the simulated operator) or `station` (a person
    /// at `pickcell operator-station`, played by [`crate::person`]: the page's API, the truth).
    pub operator: String,
    /// The pickcell binary.
    pub pickcell: PathBuf,
    /// Keep every run's files here.
    pub keep: Option<PathBuf>,
}

/// What the cell did over one setup.
#[derive(Debug, Default, Clone)]
pub struct Tally {
    /// Parts asked for.
    pub asked: u64,
    /// Parts delivered.
    pub delivered: u64,
    /// Parts delivered with no intervention since the item's previous delivery.
    pub autonomous: u64,
    /// Delivered parts of another type than the item's.
    pub wrong: u64,
    /// Intervention requests.
    pub interventions: u64,
    /// Randomize-bin actions.
    pub randomizes: u64,
    /// Picks executed.
    pub picks: u64,
    /// Picks that did not singulate.
    pub failed_picks: u64,
    /// Items given up.
    pub given_up: u64,
    /// Wall time of the orders, s.
    pub wall_s: f64,
    /// Wall time of the picks (arm motion at `time_scale` × real time), s.
    pub motion_s: f64,
    /// Capture → release of released cycles, ms.
    pub release_ms: Vec<f64>,
    /// Cycles.
    pub cycles: u64,
    /// Cycles by decision.
    pub decisions: BTreeMap<String, u64>,
    /// Intervention requests by part type and reason ("u-channel: low-probability").
    pub asked_why: BTreeMap<String, u64>,
    /// Randomize-bin actions by why.
    pub randomize_why: BTreeMap<String, u64>,
    /// Orders whose run failed to finish (timeout or crash), with why.
    pub broken: Vec<String>,
    /// Cycles started from a person's answer.
    pub hinted: u64,
    /// Of those, the ones whose refined pose the gate accepted.
    pub hinted_accepted: u64,
    /// With the station: requests answered through its page API, and its refusals.
    pub page_answers: (u64, Vec<String>),
    /// With the station: its request → page figure (`request_to_page_ms`).
    pub page_ms: Option<serde_json::Value>,
}

fn q(v: &[f64], p: f64) -> f64 {
    if v.is_empty() {
        return f64::NAN;
    }
    let mut v = v.to_vec();
    v.sort_by(f64::total_cmp);
    v[((v.len() - 1) as f64 * p).round() as usize]
}

impl Autonomy {
    /// Runs every setup and prints the table; returns the tallies by setup name.
    pub fn run(&self) -> Result<Vec<(String, Tally)>> {
        if !self.pickcell.exists() {
            bail!(
                "{} is not built: run `cargo build --release -p pickcell` (or pass --pickcell PATH)",
                self.pickcell.display()
            );
        }
        let root = match &self.keep {
            Some(p) => p.clone(),
            None => std::env::temp_dir().join(format!("cellbench-autonomy-{}", std::process::id())),
        };
        std::fs::create_dir_all(&root)?;
        println!(
            "autonomy: {} orders × {} parts per setup, bins from seed {}, camera {} × {}, arm motion × {}, {}; pickcell = {}",
            self.orders,
            self.parts,
            self.seed_base,
            self.width,
            self.width * 4 / 5,
            self.time_scale,
            if self.operator == "station" {
                "a person at the operator station (its page API, the true pose)"
            } else {
                "simulated operator"
            },
            self.pickcell.display()
        );
        let mut out = Vec::new();
        let mut k = 0;
        for set in &self.sets {
            for pose in &self.poses {
                for model in &self.models {
                    let name = format!("{pose}-{model}-{set}");
                    let dir = root.join(&name);
                    let t = self.setup(&dir, pose, model, set, k)?;
                    k += 1;
                    out.push((name, t));
                }
            }
        }
        println!();
        println!(
            "| camera | sensor | parts | delivered | without a person | wrong parts | interventions / part | randomizes / part | failed picks | given up | wall s / part | arm s / part (simulated) | capture → release p50 / p99 ms |"
        );
        println!("|---|---|---|---|---|---|---|---|---|---|---|---|---|");
        for (name, t) in &out {
            let mut it = name.splitn(3, '-');
            let pose = it.next().unwrap_or_default();
            let rest: Vec<&str> = name[pose.len() + 1..].rsplitn(2, '-').collect();
            let (set, model) = (
                rest.first().copied().unwrap_or(""),
                rest.get(1).copied().unwrap_or(""),
            );
            let per = |x: u64| x as f64 / t.asked.max(1) as f64;
            println!(
                "| {pose} | {model} | {set} | {}/{} ({:.0} %) | {}/{} ({:.0} %) | {} | {:.2} | {:.2} | {} of {} | {} | {:.1} | {:.1} | {:.0} / {:.0} |",
                t.delivered,
                t.asked,
                100.0 * per(t.delivered),
                t.autonomous,
                t.asked,
                100.0 * per(t.autonomous),
                t.wrong,
                per(t.interventions),
                per(t.randomizes),
                t.failed_picks,
                t.picks,
                t.given_up,
                t.wall_s / t.delivered.max(1) as f64,
                t.motion_s * self.time_scale / t.delivered.max(1) as f64,
                q(&t.release_ms, 0.5),
                q(&t.release_ms, 0.99),
            );
        }
        for (name, t) in &out {
            println!(
                "{name}: cycles {} by decision {:?}{}",
                t.cycles,
                t.decisions,
                if t.broken.is_empty() {
                    String::new()
                } else {
                    format!("; runs that did not finish: {}", t.broken.join("; "))
                }
            );
            println!("  interventions by part and reason {:?}", t.asked_why);
            println!("  randomizes by why {:?}", t.randomize_why);
            println!(
                "  answered poses the gate then accepted: {} of {} cycles started from an answer ({})",
                t.hinted_accepted,
                t.hinted,
                if self.operator == "station" {
                    "answers entered through the operator station's page API"
                } else {
                    "the simulated operator's answers"
                }
            );
            if let Some(ms) = &t.page_ms {
                println!(
                    "  operator station: {} requests answered through the page, request → page ms {ms}; refused {:?}",
                    t.page_answers.0, t.page_answers.1
                );
            }
        }
        if self.keep.is_none() {
            let _ = std::fs::remove_dir_all(&root);
        }
        Ok(out)
    }

    /// The cell config of one order (or of the calibration, `order = None`).
    fn config(
        &self,
        dir: &Path,
        pose: &str,
        model: &str,
        parts_dir: &Path,
        cell: &str,
        order: Option<(u64, Parts<'_>, Parts<'_>)>,
    ) -> Result<PathBuf> {
        let mut t: toml::Table = toml::from_str(runtime::config::EMBEDDED_CELL_TOML)?;
        let repo_config = Path::new(runtime::config::EMBEDDED_CONFIG_DIR);
        let pos = crate::match_bench::pose(pose)?.position_mm;
        let set = |t: &mut toml::Table, path: &str, v: toml::Value| {
            let mut cur = t;
            let keys: Vec<&str> = path.split('.').collect();
            for k in &keys[..keys.len() - 1] {
                cur = cur
                    .entry(k.to_string())
                    .or_insert_with(|| toml::Value::Table(Default::default()))
                    .as_table_mut()
                    .unwrap_or_else(|| unreachable!("config sections are tables"));
            }
            cur.insert(keys[keys.len() - 1].to_string(), v);
        };
        let s = |x: &Path| toml::Value::String(x.display().to_string());
        set(&mut t, "cell.name", toml::Value::String(cell.into()));
        // Labelled frames for the journal refit are kept as in a real cell, but within a small
        // budget: the bench runs a new cell per order (at the default 1 GB each, a full run of
        // eight setups filled this machine's disk). `--set gate.keep-examples-mb=…` overrides.
        set(&mut t, "gate.keep-examples-mb", toml::Value::Float(50.0));
        if self.operator == "station" {
            // Only the station (the person) answers.
            set(&mut t, "operator.kind", toml::Value::String("none".into()));
        }
        set(&mut t, "cell.parts-dir", s(parts_dir));
        set(&mut t, "cell.state-dir", s(&dir.join("state")));
        set(
            &mut t,
            "camera.position-mm",
            toml::Value::try_from(pos.to_vec())?,
        );
        set(
            &mut t,
            "camera.noise-model",
            toml::Value::String(model.into()),
        );
        set(
            &mut t,
            "camera.width",
            toml::Value::Integer(self.width as i64),
        );
        set(
            &mut t,
            "camera.height",
            toml::Value::Integer((self.width * 4 / 5) as i64),
        );
        set(
            &mut t,
            "camera.focal-length-px",
            toml::Value::Float(1400.0 * self.width as f64 / 1280.0),
        );
        set(
            &mut t,
            "gate.calibration-dir",
            s(&dir.parent().unwrap_or(dir).join("calibration")),
        );
        set(
            &mut t,
            "motion.fine-positioning-dir",
            s(&repo_config.join("fine-positioning")),
        );
        set(
            &mut t,
            "motion.time-scale",
            toml::Value::Float(self.time_scale),
        );
        if let Some((seed, items, mix)) = order {
            set(&mut t, "scene.seed", toml::Value::Integer(seed as i64));
            // The bin holds the setup's part set (the default config's is the shipped one).
            let parts: Vec<toml::Value> = mix
                .iter()
                .map(|(p, n)| {
                    let mut it = toml::Table::new();
                    it.insert("name".into(), toml::Value::String(p.clone()));
                    it.insert("count".into(), toml::Value::Integer(*n as i64));
                    toml::Value::Table(it)
                })
                .collect();
            set(&mut t, "scene.parts", toml::Value::Array(parts));
            let items: Vec<toml::Value> = items
                .iter()
                .map(|(p, n)| {
                    let mut it = toml::Table::new();
                    it.insert("part".into(), toml::Value::String(p.clone()));
                    it.insert("count".into(), toml::Value::Integer(*n as i64));
                    it.insert("accuracy-mm".into(), toml::Value::Float(2.0));
                    toml::Value::Table(it)
                })
                .collect();
            set(&mut t, "order.items", toml::Value::Array(items));
        }
        for kv in &self.set {
            let (k, v) = kv
                .split_once('=')
                .with_context(|| format!("--set {kv}: expected section.key=value"))?;
            let v: toml::Value = toml::from_str::<toml::Table>(&format!("v = {v}"))
                .with_context(|| format!("--set {kv}: the value is not TOML"))?
                .remove("v")
                .context("no value")?;
            set(&mut t, k.trim(), v);
        }
        std::fs::create_dir_all(dir)?;
        let path = dir.join("cell.toml");
        std::fs::write(&path, toml::to_string(&t)?)?;
        Ok(path)
    }

    fn setup(&self, dir: &Path, pose: &str, model: &str, set: &str, k: usize) -> Result<Tally> {
        // The parts folder: the shipped types, plus generated ones for that set.
        let parts_dir = dir.join("parts");
        std::fs::create_dir_all(&parts_dir)?;
        let shipped = Path::new(runtime::config::EMBEDDED_CONFIG_DIR).join("parts");
        for e in std::fs::read_dir(&shipped)? {
            let p = e?.path();
            if let Some(n) = p.file_name() {
                std::fs::copy(&p, parts_dir.join(n))?;
            }
        }
        // The bin: the default cell's mix, or as many generated types.
        let mix: Vec<(String, u32)> = match set {
            "shipped" => {
                let cfg = crate::base_config()?;
                cfg.scene
                    .parts
                    .iter()
                    .map(|p| (p.name.clone(), p.count))
                    .collect()
            }
            "generated" => hw::partgen::write_set(&parts_dir, self.seed_base + 1, 4)?
                .into_iter()
                .map(|n| (n, 2))
                .collect(),
            other => bail!("unknown part set '{other}': shipped or generated"),
        };
        let cell_base = format!("ab{}x{k}", std::process::id());
        // Calibrate the gate for this camera, as a user would.
        let cal_cfg = self.config(
            &dir.join("calibrate"),
            pose,
            model,
            &parts_dir,
            &cell_base,
            None,
        )?;
        let t0 = Instant::now();
        let mut cal_parts: Vec<&str> = mix.iter().map(|m| m.0.as_str()).collect();
        cal_parts.sort();
        cal_parts.dedup();
        let mut tally = Tally::default();
        for p in &cal_parts {
            let out = Command::new(&self.pickcell)
                .args(["calibrate", "--config"])
                .arg(&cal_cfg)
                .args([
                    "--part",
                    p,
                    "--samples",
                    &self.calibration_samples.to_string(),
                ])
                .output()?;
            if !out.status.success() {
                // A cell that cannot be calibrated for this camera does not start: every part
                // of every order is undelivered.
                let err = String::from_utf8_lossy(&out.stderr);
                let why = err
                    .split(['\n', '\r'])
                    .rfind(|l| l.starts_with("error"))
                    .unwrap_or("calibration failed")
                    .to_string();
                tally.broken.push(format!(
                    "calibrating '{p}' failed, the cell cannot start: {why}"
                ));
                tally.asked = (self.orders * self.parts) as u64;
                eprintln!("{pose} / {model} / {set}: calibrating {p} failed: {why}");
                return Ok(tally);
            }
        }
        eprintln!(
            "{pose} / {model} / {set}: calibrated {} part types in {:.0} s",
            cal_parts.len(),
            t0.elapsed().as_secs_f64()
        );
        let station = match self.operator.as_str() {
            "sim" => None,
            "station" => Some(crate::person::Station::start(
                &self.pickcell,
                &cal_cfg,
                &cell_base,
            )?),
            other => bail!("unknown operator '{other}': sim or station"),
        };
        for i in 0..self.orders {
            let seed = self.seed_base + 10 * i as u64 + 7;
            let items = order_items(&mix, self.parts, seed);
            let odir = dir.join(format!("order-{i:02}"));
            let cell = format!("{cell_base}o{i}");
            let cfg = self.config(
                &odir,
                pose,
                model,
                &parts_dir,
                &cell,
                Some((seed, &items, &mix)),
            )?;
            let t = Instant::now();
            let log = std::fs::File::create(odir.join("run.log"))?;
            let mut child = Command::new(&self.pickcell)
                .args(["run", "--exit-when-idle", "--config"])
                .arg(&cfg)
                .stdout(log.try_clone()?)
                .stderr(log)
                .spawn()?;
            let world = odir.join("state").join(format!("{cell}-world.json"));
            let stop = std::sync::Arc::new(std::sync::atomic::AtomicBool::new(false));
            let limit = Duration::from_secs(900);
            let (status, answered) = std::thread::scope(|sc| -> Result<_> {
                // The person at the station answers while the order runs.
                let person = station.as_ref().map(|st| {
                    let (cell, world, parts, stop) =
                        (cell.clone(), world.clone(), parts_dir.clone(), stop.clone());
                    sc.spawn(move || crate::person::answer_until(st, &cell, world, parts, stop))
                });
                let status = loop {
                    if let Some(s) = child.try_wait()? {
                        break Some(s);
                    }
                    if t.elapsed() > limit {
                        // SIGTERM first: the cell stops its stages and cleans up after itself.
                        // SAFETY: kill(2) on our own child's pid; no memory is involved.
                        unsafe { libc::kill(child.id() as i32, libc::SIGTERM) };
                        std::thread::sleep(Duration::from_secs(10));
                        let _ = child.kill();
                        let _ = child.wait();
                        break None;
                    }
                    std::thread::sleep(Duration::from_millis(100));
                };
                stop.store(true, std::sync::atomic::Ordering::Relaxed);
                Ok((status, person.and_then(|h| h.join().ok())))
            })?;
            if let Some((n, refused)) = answered {
                tally.page_answers.0 += n;
                tally.page_answers.1.extend(refused);
            }
            match status {
                None => tally
                    .broken
                    .push(format!("order {i}: no end after {} s", limit.as_secs())),
                Some(s) if !s.success() && s.code() != Some(1) => tally
                    .broken
                    .push(format!("order {i}: pickcell exited with {s}")),
                _ => {}
            }
            let journal = odir.join("state").join(format!("{cell}-journal.sqlite"));
            read_journal(&journal, &world, &mut tally)
                .with_context(|| format!("reading {}", journal.display()))?;
            eprintln!(
                "{pose} / {model} / {set}: order {i} ({items:?}) done in {:.1} s: {} of {} delivered so far",
                t.elapsed().as_secs_f64(),
                tally.delivered,
                tally.asked
            );
        }
        if let Some(st) = &station {
            tally.page_ms = st.state(None).ok().map(|s| s["request_to_page_ms"].clone());
        }
        Ok(tally)
    }
}

/// `n` parts drawn from the bin's mix (without replacement), grouped by type.
fn order_items(mix: &[(String, u32)], n: usize, seed: u64) -> Vec<(String, u32)> {
    use rand::{Rng, SeedableRng};
    let mut pool: Vec<&str> = mix
        .iter()
        .flat_map(|(p, c)| std::iter::repeat_n(p.as_str(), *c as usize))
        .collect();
    let mut rng = rand_xoshiro::Xoshiro256PlusPlus::seed_from_u64(seed);
    let mut out: Vec<(String, u32)> = Vec::new();
    for _ in 0..n.min(pool.len()) {
        let p = pool.swap_remove(rng.random_range(0..pool.len()));
        match out.iter_mut().find(|o| o.0 == p) {
            Some(o) => o.1 += 1,
            None => out.push((p.to_string(), 1)),
        }
    }
    out
}

/// Adds what one order's journal (and world file) says to `t`.
fn read_journal(journal: &Path, world: &Path, t: &mut Tally) -> Result<()> {
    let c =
        rusqlite::Connection::open_with_flags(journal, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let mut items: BTreeMap<(i64, i64), String> = BTreeMap::new();
    {
        let mut st = c.prepare("SELECT order_id, idx, part, count, delivered, state FROM items")?;
        let rows = st.query_map([], |r| {
            Ok((
                r.get::<_, i64>(0)?,
                r.get::<_, i64>(1)?,
                r.get::<_, String>(2)?,
                r.get::<_, i64>(3)?,
                r.get::<_, i64>(4)?,
                r.get::<_, String>(5)?,
            ))
        })?;
        for row in rows {
            let (o, i, part, count, delivered, state) = row?;
            t.asked += count as u64;
            t.delivered += delivered as u64;
            t.given_up += (state == "gave-up") as u64;
            items.insert((o, i), part);
        }
    }
    // Cycles in order: an item's delivery is autonomous if no person was asked since its last.
    let interventions: std::collections::HashSet<i64> = {
        let mut st = c.prepare("SELECT cycle_id FROM interventions")?;
        st.query_map([], |r| r.get::<_, i64>(0))?
            .collect::<Result<_, _>>()?
    };
    t.interventions += interventions.len() as u64;
    // Why people were asked and the bin re-piled: where the next improvement lies.
    let mut st = c.prepare("SELECT part, reason FROM interventions")?;
    for r in st.query_map([], |r| {
        Ok((
            r.get::<_, Option<String>>(0)?.unwrap_or_default(),
            r.get::<_, Option<String>>(1)?.unwrap_or_default(),
        ))
    })? {
        let (part, why) = r?;
        *t.asked_why.entry(format!("{part}: {why}")).or_default() += 1;
    }
    let mut st = c.prepare("SELECT why FROM randomizations")?;
    for r in st.query_map([], |r| r.get::<_, Option<String>>(0))? {
        *t.randomize_why.entry(r?.unwrap_or_default()).or_default() += 1;
        t.randomizes += 1;
    }
    let mut asked_since: BTreeMap<(i64, i64), bool> = BTreeMap::new();
    let mut st = c.prepare(
        "SELECT c.id, c.order_id, c.item, c.decision, c.release_ms, p.outcome, p.duration_s, c.hinted, c.reason FROM cycles c LEFT JOIN picks p ON p.cycle_id = c.id ORDER BY c.id",
    )?;
    let rows = st.query_map([], |r| {
        Ok((
            r.get::<_, i64>(0)?,
            r.get::<_, Option<i64>>(1)?,
            r.get::<_, Option<i64>>(2)?,
            r.get::<_, String>(3)?,
            r.get::<_, Option<f64>>(4)?,
            r.get::<_, Option<String>>(5)?,
            r.get::<_, Option<f64>>(6)?,
            r.get::<_, Option<bool>>(7)?.unwrap_or(false),
            r.get::<_, Option<String>>(8)?.unwrap_or_default(),
        ))
    })?;
    for row in rows {
        let (id, order, item, decision, release_ms, outcome, duration, hinted, reason) = row?;
        t.cycles += 1;
        if hinted {
            // The gate accepted the refined pose: a plan was released, or none was found for
            // it (a re-pile then, which is the planner's, not the gate's).
            t.hinted += 1;
            t.hinted_accepted += u64::from(
                decision == "released" || reason == "no-plan" || reason == "repeat-of-failed-pick",
            );
        }
        *t.decisions.entry(decision.clone()).or_default() += 1;
        let key = (order.unwrap_or(-1), item.unwrap_or(-1));
        if interventions.contains(&id) {
            asked_since.insert(key, true);
        }
        if decision == "released"
            && let Some(ms) = release_ms
        {
            t.release_ms.push(ms);
        }
        if let Some(o) = outcome {
            t.picks += 1;
            t.motion_s += duration.unwrap_or(0.0);
            if o == "success" {
                if !asked_since.get(&key).copied().unwrap_or(false) {
                    t.autonomous += 1;
                }
                asked_since.insert(key, false);
            } else {
                t.failed_picks += 1;
            }
        }
    }
    let (first, last): (Option<f64>, Option<f64>) = c.query_row(
        "SELECT MIN(submitted_unix_s), MAX(finished_unix_s) FROM orders",
        [],
        |r| Ok((r.get(0)?, r.get(1)?)),
    )?;
    if let (Some(a), Some(b)) = (first, last) {
        t.wall_s += b - a;
    }
    // Wrong parts: what the simulated world says was delivered, against the item of the pick.
    let picked: BTreeMap<i64, String> = {
        let mut st = c.prepare("SELECT cycle_id, part FROM picks")?;
        st.query_map([], |r| Ok((r.get::<_, i64>(0)?, r.get::<_, String>(1)?)))?
            .collect::<Result<_, _>>()?
    };
    if let Ok(text) = std::fs::read_to_string(world) {
        let w: serde_json::Value = serde_json::from_str(&text)?;
        for d in w["deliveries"].as_array().into_iter().flatten() {
            let part = d["part"].as_str().unwrap_or_default();
            let cycle = d["cycle_id"].as_i64().unwrap_or(-1);
            if picked.get(&cycle).is_some_and(|want| want != part) {
                t.wrong += 1;
            }
        }
    }
    Ok(())
}
