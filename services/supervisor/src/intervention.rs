//! The files of an intervention request, made off the order loop.
//!
//! Writing a 1280 × 1024 cloud as PLY and drawing its height image takes a few hundred
//! milliseconds; inside the order loop that time would stop the control server, the heartbeat
//! watch and the arm's outcomes. The loop hands a copy of the frame to one worker thread and
//! publishes the request when the worker says its files are written (or could not be), so a
//! person never gets a request whose files are still being written.

use crossbeam::channel::{Receiver, Sender, TryRecvError, unbounded};
use shared_types::PointXyz;
use std::path::{Path, PathBuf};

/// Height of the title band above an intervention image's pixels (the image's row v is the
/// cloud's row v − this).
pub const INTERVENTION_TITLE_PX: u32 = 44;

/// What to draw for one request.
#[derive(Debug, Clone)]
pub struct Job {
    /// The folder of the files.
    pub dir: PathBuf,
    /// The cycle asked about: the files are `cycle-<id>.png` and `.ply`.
    pub cycle: u64,
    /// The organised cloud, row by row.
    pub points: Vec<PointXyz>,
    /// Its width, px.
    pub width: u32,
    /// The part a person is asked to find.
    pub part: String,
    /// Why the cell asks, for the title.
    pub why: String,
    /// The cell's best guess of the part's position (base frame), ringed in red.
    pub guess: Option<[f64; 3]>,
}

/// A finished job: the image and cloud paths, or why they could not be written.
#[derive(Debug, Clone, PartialEq)]
pub struct Rendered {
    /// The job's cycle.
    pub cycle: u64,
    /// (image, cloud) paths, or the error text.
    pub files: Result<(String, String), String>,
    /// How long writing them took (the time the loop would have stood still), s.
    pub took_s: f64,
}

/// The worker thread that writes intervention files, one job at a time in order.
pub struct Renderer {
    jobs: Option<Sender<Job>>,
    done: Receiver<Rendered>,
    worker: Option<std::thread::JoinHandle<()>>,
}

/// What [`Renderer::poll`] found.
#[derive(Debug, Clone, PartialEq)]
pub enum Poll {
    /// A job finished.
    Ready(Rendered),
    /// Nothing finished yet.
    Pending,
    /// The worker is gone (it panicked): no job will finish.
    Gone,
}

impl Renderer {
    /// Starts the worker.
    pub fn start() -> std::io::Result<Self> {
        let (jobs, inbox) = unbounded::<Job>();
        let (outbox, done) = unbounded::<Rendered>();
        let worker = std::thread::Builder::new()
            .name("intervention-files".into())
            .spawn(move || {
                for job in inbox {
                    let t0 = std::time::Instant::now();
                    let files = render(&job);
                    if outbox
                        .send(Rendered {
                            cycle: job.cycle,
                            files,
                            took_s: t0.elapsed().as_secs_f64(),
                        })
                        .is_err()
                    {
                        break;
                    }
                }
            })?;
        Ok(Self {
            jobs: Some(jobs),
            done,
            worker: Some(worker),
        })
    }

    /// Queues a job; `Err` gives it back when the worker is gone.
    pub fn submit(&self, job: Job) -> Result<(), Box<Job>> {
        match &self.jobs {
            Some(tx) => tx.send(job).map_err(|e| Box::new(e.into_inner())),
            None => Err(Box::new(job)),
        }
    }

    /// A finished job, if any, without waiting.
    pub fn poll(&self) -> Poll {
        match self.done.try_recv() {
            Ok(r) => Poll::Ready(r),
            Err(TryRecvError::Empty) => Poll::Pending,
            Err(TryRecvError::Disconnected) => Poll::Gone,
        }
    }
}

impl Drop for Renderer {
    fn drop(&mut self) {
        // Closing the queue ends the worker after the job in hand.
        self.jobs = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

/// The files of one request: the cloud as PLY and a height image (brighter = higher, black =
/// no return) under a title that says what is asked and how to read it, with the cell's best
/// guess ringed in red.
pub fn render(job: &Job) -> Result<(String, String), String> {
    let dir: &Path = &job.dir;
    std::fs::create_dir_all(dir).map_err(|e| format!("{}: {e}", dir.display()))?;
    let (cycle, pts, w) = (job.cycle, &job.points[..], job.width.max(1));
    let hgt = pts.len() as u32 / w;
    if hgt == 0 {
        return Err(format!(
            "cycle {cycle}: the frame has {} points, less than one row of {w}",
            pts.len()
        ));
    }
    let png = dir.join(format!("cycle-{cycle}.png"));
    let ply = dir.join(format!("cycle-{cycle}.ply"));
    hw::ply::write_cloud(&ply, pts, w, hgt).map_err(|e| format!("{}: {e}", ply.display()))?;
    let (lo, hi) = pts
        .iter()
        .filter(|p| p.is_valid())
        .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), p| {
            (a.min(p.z), b.max(p.z))
        });
    // The pixel whose point is horizontally nearest the guess (the cloud is organised).
    let ring = job.guess.and_then(|g| {
        pts.iter()
            .enumerate()
            .filter(|(_, p)| p.is_valid())
            .map(|(i, p)| (i, (p.x as f64 - g[0]).powi(2) + (p.y as f64 - g[1]).powi(2)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
            .filter(|(_, d2)| *d2 < 0.05f64.powi(2))
            .map(|(i, _)| ((i as u32 % w) as i32, (i as u32 / w) as i32))
    });
    let band = INTERVENTION_TITLE_PX;
    {
        use plotters::prelude::*;
        let e = |e: plotters::drawing::DrawingAreaErrorKind<_>| e.to_string();
        runtime::figure::font();
        let root = BitMapBackend::new(&png, (w, hgt + band)).into_drawing_area();
        root.fill(&WHITE).map_err(e)?;
        let (title, img) = root.split_vertically(band);
        let text = (runtime::figure::FAMILY, 15).into_font().color(&BLACK);
        title
            .draw_text(
                &format!("cycle {cycle}: where is the '{}'? ({})", job.part, job.why),
                &text,
                (6, 4),
            )
            .map_err(e)?;
        title
            .draw_text(
                &format!(
                    "height image, brighter = higher ({:.0}–{:.0} mm above the base), black = no return; red ring: the cell's best guess",
                    lo * 1e3,
                    hi * 1e3
                ),
                &(runtime::figure::FAMILY, 12).into_font().color(&BLACK),
                (6, 24),
            )
            .map_err(e)?;
        img.fill(&BLACK).map_err(e)?;
        for (i, p) in pts.iter().enumerate() {
            if !p.is_valid() {
                continue;
            }
            let v = ((p.z - lo) / (hi - lo).max(1e-6) * 215.0 + 40.0) as u8;
            let (u, vv) = ((i as u32 % w) as i32, (i as u32 / w) as i32);
            img.draw_pixel((u, vv), &RGBColor(v, v, v)).map_err(e)?;
        }
        if let Some(c) = ring {
            let r = (w / 40).max(6) as i32;
            img.draw(&Circle::new(c, r, RED.stroke_width(3)))
                .map_err(e)?;
        }
        root.present().map_err(e)?;
    }
    Ok((png.display().to_string(), ply.display().to_string()))
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn frame(w: u32, h: u32) -> Vec<PointXyz> {
        (0..w * h)
            .map(|i| {
                let (u, v) = ((i % w) as f32, (i / w) as f32);
                if i % 7 == 0 {
                    PointXyz::NAN
                } else {
                    PointXyz {
                        x: u * 0.002 - 0.05,
                        y: v * 0.002 - 0.04,
                        z: 0.001 * u,
                    }
                }
            })
            .collect()
    }

    fn job(dir: &Path, cycle: u64) -> Job {
        Job {
            dir: dir.to_path_buf(),
            cycle,
            points: frame(48, 40),
            width: 48,
            part: "shaft".into(),
            why: "low-probability".into(),
            guess: Some([0.0, 0.0, 0.0]),
        }
    }

    fn wait(r: &Renderer) -> Poll {
        loop {
            match r.poll() {
                Poll::Pending => std::thread::sleep(std::time::Duration::from_millis(5)),
                p => return p,
            }
        }
    }

    #[test]
    fn the_worker_writes_both_files_and_reports_them_in_order() {
        let d = tempfile::tempdir().unwrap();
        let r = Renderer::start().unwrap();
        r.submit(job(d.path(), 11)).unwrap();
        r.submit(job(d.path(), 12)).unwrap();
        for cycle in [11, 12] {
            let Poll::Ready(done) = wait(&r) else {
                panic!("worker gone")
            };
            assert_eq!(done.cycle, cycle);
            let (png, ply) = done.files.unwrap();
            assert!(png.ends_with(&format!("cycle-{cycle}.png")), "{png}");
            let img = std::fs::read(&png).unwrap();
            assert_eq!(&img[1..4], b"PNG");
            // The image is the frame plus the title band.
            let (w, h) = (
                u32::from_be_bytes(img[16..20].try_into().unwrap()),
                u32::from_be_bytes(img[20..24].try_into().unwrap()),
            );
            assert_eq!((w, h), (48, 40 + INTERVENTION_TITLE_PX));
            let cloud = hw::ply::read_cloud(Path::new(&ply), 1 << 20).unwrap();
            assert_eq!(cloud.points.len(), 48 * 40);
        }
        assert_eq!(r.poll(), Poll::Pending);
    }

    #[test]
    fn a_folder_that_cannot_be_made_is_an_error_that_names_it_not_a_lost_request() {
        let d = tempfile::tempdir().unwrap();
        let file = d.path().join("not-a-folder");
        std::fs::write(&file, b"x").unwrap();
        let r = Renderer::start().unwrap();
        r.submit(job(&file.join("sub"), 3)).unwrap();
        let Poll::Ready(done) = wait(&r) else {
            panic!("worker gone")
        };
        assert_eq!(done.cycle, 3);
        let e = done.files.unwrap_err();
        assert!(e.contains("not-a-folder"), "{e}");
    }

    #[test]
    fn an_empty_frame_is_refused_with_its_size() {
        let d = tempfile::tempdir().unwrap();
        let mut j = job(d.path(), 5);
        j.points.truncate(10);
        let e = render(&j).unwrap_err();
        assert!(e.contains("10 points"), "{e}");
    }
}
