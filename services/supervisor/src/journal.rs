//! The cell's journal (SQLite): orders and their items, every cycle's decision and timings,
//! every pick and its outcome, interventions and randomizations.
//!
//! The view `cycle_log` joins each cycle with its pick's outcome: `sqlite3
//! state/default-journal.sqlite 'SELECT * FROM cycle_log'`.
//!
//! One writer thread owns the connection, so the cycle loop only queues records (the write
//! happens off the hot path). The records an order's progress depends on — a pick about to
//! start, a pick's outcome — are followed by [`Journal::sync`], which returns once everything
//! queued is committed; a crash after that point cannot lose them. On start, the daemon reads
//! unfinished orders and picks that started but never finished ([`Journal::open`]).

use crossbeam::channel::{Receiver, Sender, bounded, unbounded};
use rusqlite::{Connection, OptionalExtension, params};
use std::path::{Path, PathBuf};
use std::thread::JoinHandle;

/// Errors opening or reading the journal.
#[derive(Debug, thiserror::Error)]
pub enum JournalOpenError {
    /// SQLite refused.
    #[error(
        "journal {path}: {source}; if the file is damaged, move it away (the cell starts a new one)"
    )]
    Sql {
        /// The file.
        path: PathBuf,
        /// Cause.
        source: rusqlite::Error,
    },
    /// Its folder could not be made.
    #[error("journal folder {path}: {source}")]
    Dir {
        /// The folder.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The writer thread is gone (it logged why).
    #[error("the journal writer stopped; see the log above")]
    WriterGone,
}

/// One item of an order as journaled.
#[derive(Debug, Clone, PartialEq)]
pub struct ItemRow {
    /// Position in the order.
    pub idx: u32,
    /// Part type.
    pub part: String,
    /// Parts wanted.
    pub count: u32,
    /// Required accuracy, mm.
    pub accuracy_mm: f64,
    /// Required accuracy, degrees.
    pub accuracy_deg: f64,
    /// Parts delivered.
    pub delivered: u32,
    /// Captures spent on its next part (reset by each delivery).
    pub attempts: u32,
    /// "pending", "done" or "gave-up".
    pub state: String,
}

/// An order as journaled.
#[derive(Debug, Clone, PartialEq)]
pub struct OrderRow {
    /// Order id.
    pub id: i64,
    /// Where it came from (config file, order file).
    pub source: String,
    /// Its items.
    pub items: Vec<ItemRow>,
}

/// A pick that was started but whose outcome was never recorded (the daemon died meanwhile).
#[derive(Debug, Clone, PartialEq)]
pub struct OpenPick {
    /// Cycle.
    pub cycle_id: u64,
    /// Order.
    pub order_id: i64,
    /// Item index.
    pub item: u32,
}

/// One cycle's record.
#[derive(Debug, Clone, Default)]
pub struct CycleRecord {
    /// Cycle id.
    pub cycle_id: u64,
    /// Order (0 = none).
    pub order_id: i64,
    /// Item index.
    pub item: u32,
    /// Part sought.
    pub part: String,
    /// Decision (released, intervention, randomize, low-confidence, deadline-missed, …).
    pub decision: String,
    /// Reason code name, if any.
    pub reason: String,
    /// The cycle started from an operator's pose.
    pub hinted: bool,
    /// Capture → detections, ms (NaN = not reached).
    pub match_ms: f64,
    /// Capture → verdict, ms.
    pub gate_ms: f64,
    /// Capture → plan, ms.
    pub plan_ms: f64,
    /// Capture → release, ms.
    pub release_ms: f64,
    /// Stage kind that missed the deadline (0 = none).
    pub late_stage: u32,
}

type Job = Box<dyn FnOnce(&mut Connection) -> rusqlite::Result<()> + Send>;

enum Msg {
    Run(Job),
    Sync(Sender<()>),
}

/// The journal of one cell.
pub struct Journal {
    tx: Option<Sender<Msg>>,
    writer: Option<JoinHandle<()>>,
    path: PathBuf,
}

fn unix_s() -> f64 {
    std::time::SystemTime::now()
        .duration_since(std::time::UNIX_EPOCH)
        .map_or(0.0, |d| d.as_secs_f64())
}

const SCHEMA: &str = "
PRAGMA journal_mode = WAL;
PRAGMA synchronous = FULL;
CREATE TABLE IF NOT EXISTS orders (
    id INTEGER PRIMARY KEY, source TEXT NOT NULL, submitted_unix_s REAL NOT NULL,
    state TEXT NOT NULL, finished_unix_s REAL);
CREATE TABLE IF NOT EXISTS items (
    order_id INTEGER NOT NULL, idx INTEGER NOT NULL, part TEXT NOT NULL, count INTEGER NOT NULL,
    accuracy_mm REAL NOT NULL, accuracy_deg REAL NOT NULL, delivered INTEGER NOT NULL,
    attempts INTEGER NOT NULL, state TEXT NOT NULL, PRIMARY KEY (order_id, idx));
CREATE TABLE IF NOT EXISTS cycles (
    id INTEGER PRIMARY KEY, order_id INTEGER, item INTEGER, part TEXT, decision TEXT NOT NULL,
    reason TEXT, hinted INTEGER, match_ms REAL, gate_ms REAL, plan_ms REAL, release_ms REAL,
    late_stage INTEGER, unix_s REAL NOT NULL);
CREATE TABLE IF NOT EXISTS picks (
    cycle_id INTEGER PRIMARY KEY, order_id INTEGER NOT NULL, item INTEGER NOT NULL,
    part TEXT NOT NULL, slot INTEGER NOT NULL, strategy INTEGER NOT NULL,
    started_unix_s REAL NOT NULL, outcome TEXT, placement_error_mm REAL,
    placement_error_deg REAL, within_accuracy INTEGER, duration_s REAL, recovered INTEGER);
CREATE TABLE IF NOT EXISTS interventions (
    cycle_id INTEGER NOT NULL, order_id INTEGER, part TEXT, reason TEXT, image_path TEXT,
    cloud_path TEXT, asked_unix_s REAL NOT NULL, answered_s REAL, found INTEGER, operator TEXT);
CREATE TABLE IF NOT EXISTS randomizations (
    cycle_id INTEGER NOT NULL, order_id INTEGER, why TEXT, unix_s REAL NOT NULL);
CREATE TABLE IF NOT EXISTS swaps (
    unix_s REAL NOT NULL, from_generation INTEGER NOT NULL, to_generation INTEGER NOT NULL,
    what TEXT NOT NULL, outcome TEXT NOT NULL, why TEXT NOT NULL, after_ms REAL NOT NULL,
    truth TEXT NOT NULL DEFAULT '');
CREATE VIEW IF NOT EXISTS cycle_log AS
    SELECT c.id, c.order_id, c.item, c.part, c.decision, c.reason, c.hinted, c.match_ms,
           c.gate_ms, c.plan_ms, c.release_ms, c.late_stage, p.strategy, p.outcome,
           p.placement_error_mm, p.placement_error_deg, p.within_accuracy, p.duration_s
    FROM cycles c LEFT JOIN picks p ON p.cycle_id = c.id ORDER BY c.id;
";

impl Journal {
    /// Opens (or creates) the journal at `path` and starts its writer. Returns it with the
    /// orders that are not finished and the picks that started without an outcome.
    pub fn open(path: &Path) -> Result<(Journal, Vec<OrderRow>, Vec<OpenPick>), JournalOpenError> {
        let sql = |source| JournalOpenError::Sql {
            path: path.to_path_buf(),
            source,
        };
        if let Some(dir) = path.parent().filter(|d| !d.as_os_str().is_empty()) {
            std::fs::create_dir_all(dir).map_err(|source| JournalOpenError::Dir {
                path: dir.to_path_buf(),
                source,
            })?;
        }
        let conn = Connection::open(path).map_err(sql)?;
        conn.execute_batch(SCHEMA).map_err(sql)?;
        // A journal from before the shadow's truth check gets its column.
        if !has_column(&conn, "swaps", "truth").map_err(sql)? {
            conn.execute_batch("ALTER TABLE swaps ADD COLUMN truth TEXT NOT NULL DEFAULT ''")
                .map_err(sql)?;
        }
        let orders = read_unfinished(&conn).map_err(sql)?;
        let open = {
            let mut st = conn
                .prepare("SELECT cycle_id, order_id, item FROM picks WHERE outcome IS NULL ORDER BY cycle_id")
                .map_err(sql)?;
            st.query_map([], |r| {
                Ok(OpenPick {
                    cycle_id: r.get::<_, i64>(0)? as u64,
                    order_id: r.get(1)?,
                    item: r.get(2)?,
                })
            })
            .and_then(|rows| rows.collect::<Result<Vec<_>, _>>())
            .map_err(sql)?
        };
        let (tx, rx) = unbounded::<Msg>();
        let shown = path.display().to_string();
        let writer = std::thread::Builder::new()
            .name("journal".into())
            .spawn(move || writer(conn, rx, shown))
            .map_err(|source| JournalOpenError::Dir {
                path: path.to_path_buf(),
                source,
            })?;
        Ok((
            Journal {
                tx: Some(tx),
                writer: Some(writer),
                path: path.to_path_buf(),
            },
            orders,
            open,
        ))
    }

    /// The file.
    pub fn path(&self) -> &Path {
        &self.path
    }

    fn run(&self, job: Job) {
        if let Some(tx) = &self.tx
            && tx.send(Msg::Run(job)).is_err()
        {
            tracing::error!("journal writer gone; record lost");
        }
    }

    /// Waits until everything queued so far is committed.
    pub fn sync(&self) -> Result<(), JournalOpenError> {
        let (ack_tx, ack_rx) = bounded(1);
        self.tx
            .as_ref()
            .ok_or(JournalOpenError::WriterGone)?
            .send(Msg::Sync(ack_tx))
            .map_err(|_| JournalOpenError::WriterGone)?;
        ack_rx.recv().map_err(|_| JournalOpenError::WriterGone)
    }

    /// Runs a query on the writer's connection and waits for its result.
    fn query<T: Send + 'static>(
        &self,
        f: impl FnOnce(&mut Connection) -> rusqlite::Result<T> + Send + 'static,
    ) -> Result<T, JournalOpenError> {
        let (tx, rx) = bounded(1);
        let path = self.path.clone();
        self.run(Box::new(move |c| {
            let _ = tx.send(f(c));
            Ok(())
        }));
        rx.recv()
            .map_err(|_| JournalOpenError::WriterGone)?
            .map_err(|source| JournalOpenError::Sql { path, source })
    }

    /// Records a new order and returns its id (committed when this returns).
    pub fn submit_order(&self, source: &str, items: Vec<ItemRow>) -> Result<i64, JournalOpenError> {
        let source = source.to_string();
        self.query(move |c| {
            let tx = c.transaction()?;
            tx.execute(
                "INSERT INTO orders (source, submitted_unix_s, state) VALUES (?1, ?2, 'pending')",
                params![source, unix_s()],
            )?;
            let id = tx.last_insert_rowid();
            for it in &items {
                tx.execute(
                    "INSERT INTO items VALUES (?1, ?2, ?3, ?4, ?5, ?6, 0, 0, 'pending')",
                    params![
                        id,
                        it.idx,
                        it.part,
                        it.count,
                        it.accuracy_mm,
                        it.accuracy_deg
                    ],
                )?;
            }
            tx.commit()?;
            Ok(id)
        })
    }

    /// Largest cycle id ever used (0 for a new journal), so ids stay unique across restarts.
    pub fn max_cycle_id(&self) -> Result<u64, JournalOpenError> {
        self.query(|c| {
            let a: Option<i64> = c.query_row("SELECT MAX(id) FROM cycles", [], |r| r.get(0))?;
            let b: Option<i64> =
                c.query_row("SELECT MAX(cycle_id) FROM picks", [], |r| r.get(0))?;
            let d: Option<i64> =
                c.query_row("SELECT MAX(cycle_id) FROM interventions", [], |r| r.get(0))?;
            Ok(a.unwrap_or(0)
                .max(b.unwrap_or(0))
                .max(d.unwrap_or(0))
                .max(0) as u64)
        })
    }

    /// Successful picks of an order so far (the next destination slot).
    pub fn delivered_in_order(&self, order_id: i64) -> Result<u32, JournalOpenError> {
        self.query(move |c| {
            c.query_row(
                "SELECT COUNT(*) FROM picks WHERE order_id = ?1 AND outcome = 'success'",
                params![order_id],
                |r| r.get(0),
            )
        })
    }

    /// Queues a cycle record.
    pub fn cycle(&self, r: CycleRecord) {
        self.run(Box::new(move |c| {
            c.execute(
                "INSERT INTO cycles VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8, ?9, ?10, ?11, ?12, ?13)",
                params![
                    r.cycle_id as i64,
                    r.order_id,
                    r.item,
                    r.part,
                    r.decision,
                    r.reason,
                    r.hinted,
                    nan_null(r.match_ms),
                    nan_null(r.gate_ms),
                    nan_null(r.plan_ms),
                    nan_null(r.release_ms),
                    r.late_stage,
                    unix_s()
                ],
            )?;
            Ok(())
        }));
    }

    /// Queues "pick started" (call [`Journal::sync`] before the arm moves).
    pub fn pick_started(
        &self,
        cycle_id: u64,
        order_id: i64,
        item: u32,
        part: &str,
        slot: u32,
        strategy: u32,
    ) {
        let part = part.to_string();
        self.run(Box::new(move |c| {
            c.execute(
                "INSERT OR REPLACE INTO picks (cycle_id, order_id, item, part, slot, strategy, started_unix_s) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                params![cycle_id as i64, order_id, item, part, slot, strategy, unix_s()],
            )?;
            Ok(())
        }));
    }

    /// Queues a pick's outcome together with its item's progress, in one transaction.
    #[allow(clippy::too_many_arguments)]
    pub fn pick_finished(
        &self,
        cycle_id: u64,
        outcome: &str,
        placement_error_mm: f64,
        placement_error_deg: f64,
        within: bool,
        duration_s: f64,
        recovered: bool,
        item: (i64, &ItemRow),
    ) {
        let outcome = outcome.to_string();
        let (order_id, it) = (item.0, item.1.clone());
        self.run(Box::new(move |c| {
            let tx = c.transaction()?;
            tx.execute(
                "UPDATE picks SET outcome = ?2, placement_error_mm = ?3, placement_error_deg = ?4, within_accuracy = ?5, duration_s = ?6, recovered = ?7 WHERE cycle_id = ?1",
                params![cycle_id as i64, outcome, nan_null(placement_error_mm), nan_null(placement_error_deg), within, nan_null(duration_s), recovered],
            )?;
            update_item(&tx, order_id, &it)?;
            tx.commit()
        }));
    }

    /// Queues an item's progress.
    pub fn item(&self, order_id: i64, it: &ItemRow) {
        let it = it.clone();
        self.run(Box::new(move |c| update_item(c, order_id, &it).map(|_| ())));
    }

    /// Queues an order's new state ("done" or "incomplete" — an item was given up — finish it).
    pub fn order_state(&self, order_id: i64, state: &str) {
        let state = state.to_string();
        self.run(Box::new(move |c| {
            c.execute(
                "UPDATE orders SET state = ?2, finished_unix_s = CASE WHEN ?2 IN ('done', 'incomplete') THEN ?3 ELSE NULL END WHERE id = ?1",
                params![order_id, state, unix_s()],
            )?;
            Ok(())
        }));
    }

    /// Queues an intervention request.
    pub fn intervention(
        &self,
        cycle_id: u64,
        order_id: i64,
        part: &str,
        reason: &str,
        image: &str,
        cloud: &str,
    ) {
        let (part, reason, image, cloud) = (
            part.to_string(),
            reason.to_string(),
            image.to_string(),
            cloud.to_string(),
        );
        self.run(Box::new(move |c| {
            c.execute(
                "INSERT INTO interventions (cycle_id, order_id, part, reason, image_path, cloud_path, asked_unix_s) VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7)",
                params![cycle_id as i64, order_id, part, reason, image, cloud, unix_s()],
            )?;
            Ok(())
        }));
    }

    /// Queues an intervention's answer.
    pub fn intervention_answered(&self, cycle_id: u64, found: bool, operator: &str, after_s: f64) {
        let operator = operator.to_string();
        self.run(Box::new(move |c| {
            c.execute(
                "UPDATE interventions SET answered_s = ?2, found = ?3, operator = ?4 WHERE cycle_id = ?1",
                params![cycle_id as i64, after_s, found, operator],
            )?;
            Ok(())
        }));
    }

    /// Queues a planner swap's outcome (became active, or aborted and why).
    pub fn swap(&self, r: &crate::swap::SwapRecord) {
        let r = r.clone();
        self.run(Box::new(move |c| {
            c.execute(
                "INSERT INTO swaps (unix_s, from_generation, to_generation, what, outcome, why, after_ms, truth)
                 VALUES (?1, ?2, ?3, ?4, ?5, ?6, ?7, ?8)",
                params![
                    unix_s(),
                    r.from as i64,
                    r.to as i64,
                    r.what,
                    r.outcome,
                    r.why,
                    r.after_ms,
                    r.truth
                ],
            )?;
            Ok(())
        }));
    }

    /// Queues a randomize-bin record.
    pub fn randomized(&self, cycle_id: u64, order_id: i64, why: &str) {
        let why = why.to_string();
        self.run(Box::new(move |c| {
            c.execute(
                "INSERT INTO randomizations VALUES (?1, ?2, ?3, ?4)",
                params![cycle_id as i64, order_id, why, unix_s()],
            )?;
            Ok(())
        }));
    }
}

fn nan_null(v: f64) -> Option<f64> {
    v.is_finite().then_some(v)
}

fn update_item(c: &Connection, order_id: i64, it: &ItemRow) -> rusqlite::Result<usize> {
    c.execute(
        "UPDATE items SET delivered = ?3, attempts = ?4, state = ?5 WHERE order_id = ?1 AND idx = ?2",
        params![order_id, it.idx, it.delivered, it.attempts, it.state],
    )
}

fn read_unfinished(c: &Connection) -> rusqlite::Result<Vec<OrderRow>> {
    let mut st = c.prepare(
        "SELECT id, source FROM orders WHERE state NOT IN ('done', 'incomplete') ORDER BY id",
    )?;
    let orders: Vec<(i64, String)> = st
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?)))?
        .collect::<Result<_, _>>()?;
    let mut out = Vec::new();
    for (id, source) in orders {
        let mut st = c.prepare(
            "SELECT idx, part, count, accuracy_mm, accuracy_deg, delivered, attempts, state FROM items WHERE order_id = ?1 ORDER BY idx",
        )?;
        let items = st
            .query_map(params![id], |r| {
                Ok(ItemRow {
                    idx: r.get(0)?,
                    part: r.get(1)?,
                    count: r.get(2)?,
                    accuracy_mm: r.get(3)?,
                    accuracy_deg: r.get(4)?,
                    delivered: r.get(5)?,
                    attempts: r.get(6)?,
                    state: r.get(7)?,
                })
            })?
            .collect::<Result<_, _>>()?;
        out.push(OrderRow { id, source, items });
    }
    Ok(out)
}

fn writer(mut conn: Connection, rx: Receiver<Msg>, path: String) {
    while let Ok(m) = rx.recv() {
        match m {
            Msg::Run(job) => {
                if let Err(e) = job(&mut conn) {
                    tracing::error!(journal = %path, error = %e, "journal write failed");
                }
            }
            Msg::Sync(ack) => {
                let _ = ack.send(());
            }
        }
    }
}

impl Drop for Journal {
    fn drop(&mut self) {
        self.tx.take();
        if let Some(w) = self.writer.take() {
            let _ = w.join();
        }
    }
}

/// One pick as read back: (cycle, order, item, destination slot, outcome).
pub type PickRow = (u64, i64, u32, u32, Option<String>);

/// Reads a journal's picks for reports and tests.
pub fn read_picks(path: &Path) -> rusqlite::Result<Vec<PickRow>> {
    let c = Connection::open(path)?;
    let mut st =
        c.prepare("SELECT cycle_id, order_id, item, slot, outcome FROM picks ORDER BY cycle_id")?;
    st.query_map([], |r| {
        Ok((
            r.get::<_, i64>(0)? as u64,
            r.get(1)?,
            r.get(2)?,
            r.get(3)?,
            r.get(4)?,
        ))
    })?
    .collect()
}

/// A readable account of a journal: every order with its items, then the last `cycles` cycles
/// with their decisions, timings and pick outcomes (`pickcell journal`).
pub fn describe(path: &Path, cycles: usize) -> rusqlite::Result<String> {
    let c = Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let mut out = String::new();
    let mut st = c.prepare("SELECT id, source, state FROM orders ORDER BY id")?;
    let orders: Vec<(i64, String, String)> = st
        .query_map([], |r| Ok((r.get(0)?, r.get(1)?, r.get(2)?)))?
        .collect::<Result<_, _>>()?;
    for (id, source, state) in orders {
        out += &format!("order {id} ({state}) from {source}\n");
        let mut it = c.prepare(
            "SELECT part, delivered, count, state, accuracy_mm, accuracy_deg FROM items WHERE order_id = ?1 ORDER BY idx",
        )?;
        let rows = it.query_map(params![id], |r| {
            Ok(format!(
                "  {:<20} {}/{} delivered  {:<8} accuracy {} mm / {}°\n",
                r.get::<_, String>(0)?,
                r.get::<_, u32>(1)?,
                r.get::<_, u32>(2)?,
                r.get::<_, String>(3)?,
                r.get::<_, f64>(4)?,
                r.get::<_, f64>(5)?
            ))
        })?;
        for row in rows {
            out += &row?;
        }
    }
    let mut st = c.prepare(
        // The join of the view `cycle_log`, spelled out so a journal from before the view reads too.
        "SELECT c.id, c.part, c.decision, c.reason, c.hinted, c.release_ms, p.strategy, p.outcome, p.placement_error_mm, p.placement_error_deg FROM cycles c LEFT JOIN picks p ON p.cycle_id = c.id ORDER BY c.id DESC LIMIT ?1",
    )?;
    let f = |v: Option<f64>, unit: &str| v.map_or(String::new(), |x| format!("{x:.2}{unit}"));
    let mut lines: Vec<String> = st
        .query_map(params![cycles as i64], |r| {
            Ok(format!(
                "  cycle {:>5}  {:<18} {:<16} {:<14} {:<6} {:>10}  {}{} {} {}\n",
                r.get::<_, i64>(0)?,
                r.get::<_, Option<String>>(1)?.unwrap_or_default(),
                r.get::<_, String>(2)?,
                r.get::<_, Option<String>>(3)?.unwrap_or_default(),
                if r.get::<_, Option<bool>>(4)?.unwrap_or(false) {
                    "hinted"
                } else {
                    ""
                },
                f(r.get(5)?, " ms"),
                r.get::<_, Option<u32>>(6)?
                    .map_or(String::new(), |s| format!("strategy {s} ")),
                r.get::<_, Option<String>>(7)?.unwrap_or_default(),
                f(r.get(8)?, " mm"),
                f(r.get(9)?, "°"),
            ))
        })?
        .collect::<Result<_, _>>()?;
    lines.reverse();
    out += &format!(
        "last {} cycles (decision, reason, capture → release, pick):\n",
        lines.len()
    );
    for l in lines {
        out += &l;
    }
    let swaps = read_swaps(path)?;
    if !swaps.is_empty() {
        out += "planner swaps (from → to, outcome, request → outcome):\n";
        for s in swaps {
            out += &format!(
                "  generation {} → {}  {:<8} {:>8.0} ms  {}{}{}\n",
                s.from,
                s.to,
                s.outcome,
                s.after_ms,
                s.what,
                if s.why.is_empty() {
                    String::new()
                } else {
                    format!(": {}", s.why)
                },
                if s.truth.is_empty() {
                    String::new()
                } else {
                    format!(" (in shadow {})", s.truth)
                }
            );
        }
    }
    Ok(out)
}

/// Who answered each intervention, oldest first ("" for one not answered).
pub fn intervention_operators(path: &Path) -> rusqlite::Result<Vec<String>> {
    let c = Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let mut st = c.prepare("SELECT operator FROM interventions ORDER BY rowid")?;
    st.query_map([], |r| {
        Ok(r.get::<_, Option<String>>(0)?.unwrap_or_default())
    })?
    .collect()
}

/// A journaled planner swap.
#[derive(Debug, Clone, PartialEq)]
pub struct SwapRow {
    /// Generation replaced.
    pub from: u64,
    /// Generation started.
    pub to: u64,
    /// What was asked for.
    pub what: String,
    /// "active" or "aborted".
    pub outcome: String,
    /// Why it was aborted.
    pub why: String,
    /// Request → outcome, ms.
    pub after_ms: f64,
    /// How the shadow's picks fared on the true scene ("" if not judged).
    pub truth: String,
}

/// Whether `table` has column `column`.
fn has_column(c: &Connection, table: &str, column: &str) -> rusqlite::Result<bool> {
    c.query_row(
        "SELECT count(*) FROM pragma_table_info(?1) WHERE name = ?2",
        params![table, column],
        |r| r.get::<_, i64>(0),
    )
    .map(|n| n > 0)
}

/// Every planner swap of a journal, oldest first (none for a journal from before swaps).
pub fn read_swaps(path: &Path) -> rusqlite::Result<Vec<SwapRow>> {
    let c = Connection::open_with_flags(path, rusqlite::OpenFlags::SQLITE_OPEN_READ_ONLY)?;
    let has: i64 = c.query_row(
        "SELECT count(*) FROM sqlite_master WHERE type = 'table' AND name = 'swaps'",
        [],
        |r| r.get(0),
    )?;
    if has == 0 {
        return Ok(Vec::new());
    }
    // A journal written before the truth check, opened read-only, has no truth column.
    let truth = if has_column(&c, "swaps", "truth")? {
        "truth"
    } else {
        "''"
    };
    let mut st = c.prepare(&format!(
        "SELECT from_generation, to_generation, what, outcome, why, after_ms, {truth} FROM swaps ORDER BY rowid",
    ))?;
    st.query_map([], |r| {
        Ok(SwapRow {
            from: r.get::<_, i64>(0)? as u64,
            to: r.get::<_, i64>(1)? as u64,
            what: r.get(2)?,
            outcome: r.get(3)?,
            why: r.get(4)?,
            after_ms: r.get(5)?,
            truth: r.get(6)?,
        })
    })?
    .collect()
}

/// The number of rows of `table` (`cycles`, `interventions`, `randomizations`, …) of a journal.
pub fn count_rows(path: &Path, table: &str) -> rusqlite::Result<i64> {
    let c = Connection::open(path)?;
    // Table names cannot be bound; allow only the journal's own.
    let allowed = [
        "orders",
        "items",
        "cycles",
        "picks",
        "interventions",
        "randomizations",
        "swaps",
    ];
    if !allowed.contains(&table) {
        return Err(rusqlite::Error::InvalidParameterName(table.into()));
    }
    c.query_row(&format!("SELECT COUNT(*) FROM {table}"), [], |r| r.get(0))
        .optional()
        .map(|v| v.unwrap_or(0))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn item(idx: u32, part: &str, count: u32) -> ItemRow {
        ItemRow {
            idx,
            part: part.into(),
            count,
            accuracy_mm: 2.0,
            accuracy_deg: 2.0,
            delivered: 0,
            attempts: 0,
            state: "pending".into(),
        }
    }

    #[test]
    fn progress_survives_reopening_and_open_picks_are_reported() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("j.sqlite");
        {
            let (j, orders, open) = Journal::open(&p).unwrap();
            assert!(orders.is_empty() && open.is_empty());
            let id = j
                .submit_order("test", vec![item(0, "shaft", 2), item(1, "wedge", 1)])
                .unwrap();
            j.cycle(CycleRecord {
                cycle_id: 7,
                order_id: id,
                decision: "released".into(),
                ..Default::default()
            });
            j.pick_started(7, id, 0, "shaft", 0, 2);
            let mut it = item(0, "shaft", 2);
            it.delivered = 1;
            it.attempts = 1;
            j.pick_finished(7, "success", 0.5, 0.2, true, 3.0, false, (id, &it));
            j.pick_started(8, id, 0, "shaft", 1, 2);
            j.sync().unwrap();
            assert_eq!(j.max_cycle_id().unwrap(), 8);
            assert_eq!(j.delivered_in_order(id).unwrap(), 1);
            // Dropped without finishing pick 8: as if the daemon died during it.
        }
        let (j, orders, open) = Journal::open(&p).unwrap();
        assert_eq!(orders.len(), 1);
        assert_eq!(orders[0].items[0].delivered, 1);
        assert_eq!(orders[0].items[1].state, "pending");
        assert_eq!(
            open,
            vec![OpenPick {
                cycle_id: 8,
                order_id: orders[0].id,
                item: 0
            }]
        );
        j.order_state(orders[0].id, "done");
        j.sync().unwrap();
        drop(j);
        let (_j, orders, _) = Journal::open(&p).unwrap();
        assert!(orders.is_empty());
        assert_eq!(read_picks(&p).unwrap().len(), 2);
        assert_eq!(count_rows(&p, "cycles").unwrap(), 1);
        let c = Connection::open(&p).unwrap();
        let (decision, outcome): (String, String) = c
            .query_row(
                "SELECT decision, outcome FROM cycle_log WHERE id = 7",
                [],
                |r| Ok((r.get(0)?, r.get(1)?)),
            )
            .unwrap();
        assert_eq!(
            (decision.as_str(), outcome.as_str()),
            ("released", "success")
        );
        let text = describe(&p, 10).unwrap();
        assert!(text.contains("order 1 (done) from test"), "{text}");
        assert!(
            text.contains("shaft                1/2 delivered"),
            "{text}"
        );
        assert!(
            text.contains("released") && text.contains("strategy 2 success 0.50 mm"),
            "{text}"
        );
        assert!(count_rows(&p, "cycles; DROP TABLE picks").is_err());
    }

    #[test]
    fn a_file_that_is_not_a_journal_is_a_clear_error() {
        let d = tempfile::tempdir().unwrap();
        let p = d.path().join("j.sqlite");
        std::fs::write(&p, vec![7u8; 4096]).unwrap();
        let e = Journal::open(&p).err().unwrap().to_string();
        assert!(e.contains("move it away"), "{e}");
    }
}
