//! The person at the operator station, for `cellbench autonomy --operator station`: a client of
//! `pickcell operator-station` that waits on its page state as the page does
//! (`/api/state?after=VERSION`), and answers each new request of its cells through the page's
//! own API with what a person sees: the instance of the part on top (the simulated world's
//! truth), its resting face and yaw as the page's controls hold them.

use anyhow::{Context, Result, bail};
use std::collections::BTreeSet;
use std::path::{Path, PathBuf};
use std::sync::Arc;
use std::sync::atomic::{AtomicBool, Ordering};
use std::time::Duration;

/// A running station and its address.
pub struct Station {
    child: std::process::Child,
    /// `http://host:port`.
    pub base: String,
    /// The station's token.
    pub token: String,
}

impl Station {
    /// Starts `pickcell operator-station` for the cells whose names start with `cells`.
    pub fn start(pickcell: &Path, cfg: &Path, cells: &str) -> Result<Station> {
        use std::io::BufRead;
        let mut child = std::process::Command::new(pickcell)
            .args([
                "operator-station",
                "--bind",
                "127.0.0.1:0",
                "--cells",
                cells,
                "--config",
            ])
            .arg(cfg)
            .stdout(std::process::Stdio::piped())
            .stderr(std::process::Stdio::null())
            .spawn()
            .context("starting the operator station")?;
        let out = child.stdout.take().context("station stdout")?;
        let mut line = String::new();
        std::io::BufReader::new(out).read_line(&mut line)?;
        let Some(url) = line.trim().strip_prefix("operator station: ") else {
            let _ = child.kill();
            bail!("the operator station printed no address: {line:?}");
        };
        let (base, token) = url
            .split_once("/?token=")
            .context("no token in the station's address")?;
        Ok(Station {
            base: base.to_string(),
            token: token.to_string(),
            child,
        })
    }

    /// The page state (`after`: hold until it changes from that version, at most a second).
    pub fn state(&self, after: Option<u64>) -> Result<serde_json::Value> {
        let mut url = format!("{}/api/state?token={}", self.base, self.token);
        if let Some(v) = after {
            url.push_str(&format!("&after={v}"));
        }
        let r = ureq::get(&url).timeout(Duration::from_secs(10)).call()?;
        Ok(serde_json::from_str(&r.into_string()?)?)
    }

    /// Posts an answer; the station's verdict (status code, body).
    pub fn answer(&self, body: &serde_json::Value) -> Result<(u16, String)> {
        let url = format!("{}/api/answer?token={}", self.base, self.token);
        match ureq::post(&url)
            .timeout(Duration::from_secs(10))
            .send_string(&body.to_string())
        {
            Ok(r) => Ok((r.status(), r.into_string()?)),
            Err(ureq::Error::Status(c, r)) => Ok((c, r.into_string()?)),
            Err(e) => Err(e.into()),
        }
    }
}

impl Drop for Station {
    /// SIGTERM (the station detaches from its cells and cleans up), then wait.
    fn drop(&mut self) {
        // SAFETY: kill(2) on our own child's pid; no memory is involved.
        unsafe { libc::kill(self.child.id() as i32, libc::SIGTERM) };
        let _ = self.child.wait();
    }
}

/// What a person sees and enters for `part`: the topmost instance in the world file, as
/// position, resting face (most likely first, as the page lists them) and yaw.
pub fn true_answer(world: &Path, parts_dir: &Path, part: &str) -> Result<serde_json::Value> {
    let w = hw::world::SharedWorld::new(world.to_path_buf())
        .read()?
        .context("no world file yet")?;
    let Some(p) = w
        .parts
        .iter()
        .filter(|p| p.part == part)
        .max_by(|a, b| a.base_from_part[11].total_cmp(&b.base_from_part[11]))
    else {
        return Ok(serde_json::json!({"found": false}));
    };
    let iso = hw::geom::iso_from_row_major(&p.base_from_part, 1e-6).map_err(anyhow::Error::msg)?;
    let model = hw::part::PartModel::load(parts_dir, part)?;
    let mut faces = hw::scene::stable_orientations(&model);
    faces.sort_by(|a, b| b.1.total_cmp(&a.1));
    let faces: Vec<_> = faces.into_iter().map(|f| f.0).collect();
    let (face, yaw, _) = operator::desk::face_and_yaw(&iso.rotation, &faces)
        .context("the part has no resting face")?;
    let t = iso.translation.vector * 1e3;
    Ok(
        serde_json::json!({"found": true, "x_mm": t.x, "y_mm": t.y, "z_mm": t.z, "yaw_deg": yaw, "face": face}),
    )
}

/// Answers every open request of cell `cell` until `stop`; returns how many it answered and
/// the station's refusals.
pub fn answer_until(
    station: &Station,
    cell: &str,
    world: PathBuf,
    parts_dir: PathBuf,
    stop: Arc<AtomicBool>,
) -> (u64, Vec<String>) {
    let mut done: BTreeSet<u64> = BTreeSet::new();
    let mut refused = Vec::new();
    let mut version = None;
    while !stop.load(Ordering::Relaxed) {
        let s = match station.state(version) {
            Ok(s) => s,
            Err(_) => {
                std::thread::sleep(Duration::from_millis(200));
                continue;
            }
        };
        version = s["version"].as_u64();
        for r in s["requests"].as_array().into_iter().flatten() {
            let Some(cycle) = r["cycle"].as_u64() else {
                continue;
            };
            if r["cell"] != cell || r["closed"] == true || done.contains(&cycle) {
                continue;
            }
            done.insert(cycle);
            let part = r["part"].as_str().unwrap_or_default();
            let mut a = match true_answer(&world, &parts_dir, part) {
                Ok(a) => a,
                Err(e) => {
                    refused.push(format!("cycle {cycle}: no answer ({e})"));
                    continue;
                }
            };
            a["cell"] = cell.into();
            a["cycle"] = cycle.into();
            match station.answer(&a) {
                Ok((200, _)) => {}
                Ok((c, b)) => refused.push(format!("cycle {cycle}: {c} {b}")),
                Err(e) => refused.push(format!("cycle {cycle}: {e}")),
            }
        }
    }
    (done.len() as u64, refused)
}
