//! The ingest stage: frames from a [`hw::Camera`] go straight into a loaned shared-memory sample
//! of the cloud service and are published; every subscriber reads that same sample (no copy, no
//! serialisation).
//!
//! Two modes: order mode captures one frame per capture trigger from the supervisor (the trigger
//! names the cycle id); stream mode free-runs at a set rate and numbers cycles itself. The
//! library part ([`header_for`], [`StreamClock`], [`build_camera`]) is testable without shared
//! memory; [`run`] is the process loop.

use core::time::Duration;
use hw::Camera;
use hw::camera::{CameraCaptureError, CameraInfo, Frame, FrameInfo, FrameWriter};
use hw::geom::row_major_from_iso;
use hw::replay::ReplayCamera;
use hw::scene::SimScene;
use hw::sim_camera::SimCamera;
use runtime::config::{CameraSection, CellConfig};
use runtime::{Cell, CellOpenError, CloudService, Heartbeater, Ipc, keep_running, monotonic_ns};
use shared_types::{CaptureTrigger, CloudHeader, Name32, PointXyz, catalogue, stage};

/// Errors starting the ingest stage.
#[derive(Debug, thiserror::Error)]
pub enum IngestStartError {
    /// The simulated bin could not be built.
    #[error("cannot build the simulated bin: {0}")]
    Scene(String),
    /// The replay recording or camera file could not be opened.
    #[error("cannot open the replay recording: {0}")]
    Replay(String),
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
}

/// Builds the camera the config asks for.
pub fn build_camera(cfg: &CellConfig) -> Result<Box<dyn Camera>, IngestStartError> {
    match &cfg.camera {
        CameraSection::Sim(sim) => Ok(Box::new(SimCamera::new(sim.clone(), fresh_scene(cfg)?))),
        CameraSection::Replay(r) => {
            let dir = cfg.resolve(&r.dir);
            let files = ReplayCamera::files_in(&dir)
                .map_err(|e| IngestStartError::Replay(format!("{}: {e}", dir.display())))?;
            if files.is_empty() {
                return Err(IngestStartError::Replay(format!(
                    "{} has no *.ply file",
                    dir.display()
                )));
            }
            let info = match &r.camera_file {
                Some(f) => Some(
                    CameraInfo::read(&cfg.resolve(f))
                        .map_err(|e| IngestStartError::Replay(e.to_string()))?,
                ),
                None => None,
            };
            Ok(Box::new(ReplayCamera::new(
                files,
                info,
                r.r#loop,
                r.max_points as usize,
            )))
        }
    }
}

/// The simulated bin the config describes (before any pick).
pub fn fresh_scene(cfg: &CellConfig) -> Result<SimScene, IngestStartError> {
    let (models, counts) = cfg
        .scene_models()
        .map_err(|e| IngestStartError::Scene(e.to_string()))?;
    SimScene::generate(&cfg.bin, models, &counts, cfg.scene.layout, cfg.scene.seed)
        .map_err(|e| IngestStartError::Scene(e.to_string()))
}

/// The simulated camera of an order-mode cell, kept in step with the shared world file the
/// simulated arm writes (a pick removes a part, randomize re-piles): before each capture the
/// file's version is compared with the rendered one and the scene reloaded when it moved on.
pub struct WorldCamera {
    camera: SimCamera,
    world: hw::world::SharedWorld,
    version: u64,
    bin: hw::scene::BinConfig,
    models: Vec<std::sync::Arc<hw::part::PartModel>>,
}

impl WorldCamera {
    /// The camera of `cfg` over the world in `path` (the config's bin until the file exists).
    pub fn new(
        cfg: &CellConfig,
        sim: &hw::sim_camera::SimCameraConfig,
        path: std::path::PathBuf,
    ) -> Result<WorldCamera, IngestStartError> {
        let (models, _) = cfg
            .scene_models()
            .map_err(|e| IngestStartError::Scene(e.to_string()))?;
        let mut w = WorldCamera {
            camera: SimCamera::new(sim.clone(), fresh_scene(cfg)?),
            world: hw::world::SharedWorld::new(path),
            version: 0,
            bin: cfg.bin.clone(),
            models,
        };
        w.refresh();
        Ok(w)
    }

    /// Reloads the scene if the world file changed. A damaged file keeps the last scene and is
    /// reported; the capture goes on.
    pub fn refresh(&mut self) {
        match self.world.read() {
            Ok(Some(state)) if state.version != self.version => {
                match state.scene(&self.bin, self.models.clone(), self.world.path()) {
                    Ok(scene) => {
                        tracing::debug!(
                            version = state.version,
                            parts = scene.parts.len(),
                            "simulated world reloaded"
                        );
                        self.camera.set_scene(scene);
                        self.version = state.version;
                    }
                    Err(e) => {
                        tracing::error!(error = %e, "simulated world not loaded; the camera keeps the last one")
                    }
                }
            }
            Ok(_) => {}
            Err(e) => {
                tracing::error!(error = %e, "simulated world not read; the camera keeps the last one")
            }
        }
    }
}

impl Camera for WorldCamera {
    fn next_frame_dims(&mut self) -> Result<(u32, u32), CameraCaptureError> {
        self.refresh();
        self.camera.next_frame_dims()
    }
    fn capture(&mut self, out: &mut [PointXyz]) -> Result<FrameInfo, CameraCaptureError> {
        self.camera.capture(out)
    }
    fn capture_into<'a>(
        &mut self,
        out: FrameWriter<'a>,
    ) -> Result<(FrameInfo, Frame<'a>), CameraCaptureError> {
        self.camera.capture_into(out)
    }
    fn max_points(&self) -> usize {
        self.camera.max_points()
    }
}

/// The cloud header for a captured frame of cycle `cycle_id` looking for `part`.
pub fn header_for(info: &FrameInfo, cycle_id: u64, part: Name32) -> CloudHeader {
    CloudHeader {
        part,
        cycle_id,
        capture_ns: info.capture_ns,
        publish_ns: 0,
        width: info.width,
        height: info.height,
        valid_points: info.valid_points,
        source: info.source,
        intrinsics: info.intrinsics,
        base_from_camera: row_major_from_iso(&info.base_from_camera),
    }
}

/// Drift-free schedule of a free-running camera: tick k is due at `start + k / hz`. When a frame
/// takes longer than a period, the missed ticks are skipped (counted), not bunched up.
#[derive(Debug, Clone)]
pub struct StreamClock {
    start_ns: u64,
    period_ns: u64,
    next: u64,
    /// Ticks skipped because the previous frame overran.
    pub skipped: u64,
}

impl StreamClock {
    /// A clock at `hz` (> 0) starting at `start_ns`.
    pub fn new(hz: f64, start_ns: u64) -> StreamClock {
        StreamClock {
            start_ns,
            period_ns: (1e9 / hz).round().max(1.0) as u64,
            next: 0,
            skipped: 0,
        }
    }

    /// Time of the next due tick, ns.
    pub fn due_ns(&self) -> u64 {
        self.start_ns + self.next * self.period_ns
    }

    /// Call when a tick is taken at `now_ns`; advances past every tick already due.
    pub fn take(&mut self, now_ns: u64) {
        let behind = now_ns.saturating_sub(self.start_ns) / self.period_ns;
        let next = (behind + 1).max(self.next + 1);
        self.skipped += next - self.next - 1;
        self.next = next;
    }
}

/// How the stage is triggered.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Mode {
    /// One frame per capture trigger.
    Order,
    /// Free-running at this rate, Hz.
    Stream(f64),
}

/// What [`run`] did.
#[derive(Debug, Clone, Default)]
pub struct IngestSummary {
    /// Frames published.
    pub published: u64,
    /// Frames that failed (camera or shared-memory errors), each logged.
    pub failed: u64,
    /// Stream ticks skipped because a frame overran its period.
    pub skipped: u64,
}

/// Errors of one frame.
#[derive(Debug, thiserror::Error)]
pub enum IngestFrameError {
    /// The camera failed.
    #[error(transparent)]
    Camera(#[from] CameraCaptureError),
    /// No shared-memory sample could be loaned (all in use by slow subscribers).
    #[error("cannot loan a cloud sample of {points} points: {message}")]
    Loan {
        /// Points.
        points: usize,
        /// Cause.
        message: String,
    },
    /// The sample could not be sent.
    #[error("cannot send the cloud sample: {0}")]
    Send(String),
}

/// The cloud publisher of the ingest stage.
pub struct CloudPublisher {
    publisher: iceoryx2::port::publisher::Publisher<Ipc, [PointXyz], CloudHeader>,
    max_points: usize,
}

impl CloudPublisher {
    /// A publisher able to send frames of up to `max_points`.
    pub fn new(
        cell: &Cell,
        service: &CloudService,
        max_points: usize,
    ) -> Result<CloudPublisher, CellOpenError> {
        let publisher = service
            .publisher_builder()
            .initial_max_slice_len(max_points)
            .max_loaned_samples(catalogue::CLOUD.publisher_loans)
            .create()
            .map_err(|e| CellOpenError::Port {
                service: cell.service_name(&catalogue::CLOUD),
                message: format!("{e:?}"),
            })?;
        Ok(CloudPublisher {
            publisher,
            max_points,
        })
    }

    /// Captures one frame from `camera` directly into a loaned sample and publishes it as
    /// cycle `cycle_id`. Returns the header sent.
    pub fn publish(
        &self,
        camera: &mut dyn Camera,
        cycle_id: u64,
        part: Name32,
    ) -> Result<CloudHeader, IngestFrameError> {
        let (w, h) = camera.next_frame_dims()?;
        let n = w as usize * h as usize;
        if n == 0 {
            return Err(CameraCaptureError::Empty.into());
        }
        if n > self.max_points {
            // Consume the frame so the next capture moves on; report it, keep running.
            let mut scratch = vec![PointXyz::NAN; n.min(64 << 20)];
            let _ = camera.capture(&mut scratch);
            return Err(CameraCaptureError::Oversized {
                points: n,
                max: self.max_points,
            }
            .into());
        }
        // Loaned uninitialised: the camera writes every point once (a default-initialised
        // loan wrote 1.3 M NaN points first, on the capture → release path).
        let mut sample =
            self.publisher
                .loan_slice_uninit(n)
                .map_err(|e| IngestFrameError::Loan {
                    points: n,
                    message: format!("{e:?}"),
                })?;
        let base = sample.payload_mut().as_ptr().cast::<PointXyz>();
        let (info, frame) = camera.capture_into(FrameWriter::new(sample.payload_mut()))?;
        if frame.points().as_ptr() != base || frame.points().len() != n {
            // A camera may only hand back the frame it wrote into the loan.
            return Err(CameraCaptureError::BufferSize {
                got: frame.points().len(),
                need: n,
                width: w,
                height: h,
            }
            .into());
        }
        // SAFETY: `frame` is the loaned buffer (checked above), and a `Frame` exists only once
        // its `FrameWriter` has written every element.
        let mut sample = unsafe { sample.assume_init() };
        let mut header = header_for(&info, cycle_id, part);
        header.publish_ns = monotonic_ns();
        *sample.user_header_mut() = header;
        sample
            .send()
            .map_err(|e| IngestFrameError::Send(format!("{e:?}")))?;
        Ok(header)
    }
}

/// The first stream-mode cycle id of an ingest started at `now_ns` (CLOCK_MONOTONIC): at least
/// `first`, and past every id an earlier ingest of the cell can have used. Ids count frames from
/// the microseconds since boot at start: a stream runs at most 1000 Hz (config limit), so an
/// ingest's ids grow at most one per millisecond and stay behind the clock, and a restarted
/// ingest starts beyond them. (Counting from 1 again made the stages hold the old frame and
/// withhold verdicts until the new ids passed the old ones.)
pub fn stream_first_cycle_id(first: u64, now_ns: u64) -> u64 {
    first.max(now_ns / 1_000)
}

/// Options of the ingest process.
#[derive(Debug, Clone)]
pub struct IngestOptions {
    /// Trigger mode.
    pub mode: Mode,
    /// First cycle id in stream mode.
    pub first_cycle_id: u64,
    /// Stop after this many frames (None = until SIGTERM/SIGINT).
    pub frames: Option<u64>,
    /// Part type stream-mode frames look for (order mode takes it from each trigger).
    pub stream_part: Name32,
    /// A simulated camera follows the shared world file (order mode with the arm).
    pub shared_world: bool,
}

/// The ingest process loop: runs until SIGTERM/SIGINT (or `frames` frames).
pub fn run(
    cfg: &CellConfig,
    cell: &Cell,
    opts: &IngestOptions,
) -> Result<IngestSummary, IngestStartError> {
    // In order mode the simulated camera follows the world the simulated arm changes.
    let mut camera: Box<dyn Camera> = match (&cfg.camera, opts.shared_world) {
        (CameraSection::Sim(sim), true) => {
            Box::new(WorldCamera::new(cfg, sim, cfg.world_path(cell.name()))?)
        }
        _ => build_camera(cfg)?,
    };
    let node = cell.node("ingest")?;
    let cloud = cell.cloud(&node)?;
    let publisher = CloudPublisher::new(
        cell,
        &cloud,
        cfg.max_frame_points().max(camera.max_points()),
    )?;
    let triggers = cell.pubsub::<CaptureTrigger>(&node, &catalogue::CAPTURE_TRIGGER)?;
    let trigger_sub = triggers
        .subscriber_builder()
        .create()
        .map_err(|e| CellOpenError::Port {
            service: cell.service_name(&catalogue::CAPTURE_TRIGGER),
            message: format!("{e:?}"),
        })?;
    let mut heartbeat = Heartbeater::new(
        cell,
        &node,
        stage::INGEST,
        "ingest",
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?;
    tracing::info!(mode = ?opts.mode, max_points = publisher.max_points, "ingest ready");
    let mut summary = IngestSummary::default();
    let mut clock = match opts.mode {
        Mode::Stream(hz) => Some(StreamClock::new(hz, monotonic_ns())),
        Mode::Order => None,
    };
    let mut next_cycle = match opts.mode {
        Mode::Stream(_) => stream_first_cycle_id(opts.first_cycle_id, monotonic_ns()),
        Mode::Order => opts.first_cycle_id,
    };
    let mut last_cycle = 0;
    let mut exhausted = false;
    let done = |s: &IngestSummary| opts.frames.is_some_and(|n| s.published + s.failed >= n);
    while !done(&summary) {
        heartbeat.tick(last_cycle);
        let (cycle, part) = match &mut clock {
            Some(c) => {
                let now = monotonic_ns();
                let due = c.due_ns();
                if now < due {
                    let wait = Duration::from_nanos((due - now).min(5_000_000));
                    if !keep_running(&node, wait) {
                        break;
                    }
                    continue;
                }
                c.take(now);
                let id = next_cycle;
                next_cycle += 1;
                (id, opts.stream_part)
            }
            None => match trigger_sub.receive() {
                Ok(Some(t)) => (t.cycle_id, t.part),
                Ok(None) => {
                    if !keep_running(&node, Duration::from_millis(1)) {
                        break;
                    }
                    continue;
                }
                Err(e) => {
                    tracing::warn!(error = ?e, "capture trigger not received");
                    continue;
                }
            },
        };
        if exhausted {
            continue;
        }
        let span = tracing::debug_span!("cycle", cycle_id = cycle, stage = "ingest");
        let _g = span.enter();
        match publisher.publish(camera.as_mut(), cycle, part) {
            Ok(h) => {
                summary.published += 1;
                last_cycle = cycle;
                tracing::debug!(
                    width = h.width,
                    height = h.height,
                    valid = h.valid_points,
                    capture_to_publish_us = (h.publish_ns - h.capture_ns) / 1000,
                    "frame published"
                );
            }
            Err(IngestFrameError::Camera(CameraCaptureError::Exhausted { files })) => {
                tracing::info!(files, "replay finished; ingest idles");
                exhausted = true;
            }
            Err(e) => {
                summary.failed += 1;
                tracing::error!(cycle_id = cycle, error = %e, "frame dropped");
            }
        }
    }
    summary.skipped = clock.map_or(0, |c| c.skipped);
    tracing::info!(
        published = summary.published,
        failed = summary.failed,
        skipped = summary.skipped,
        "ingest stopped"
    );
    Ok(summary)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn stream_clock_is_drift_free_and_skips_overruns() {
        let mut c = StreamClock::new(10.0, 1_000);
        assert_eq!(c.due_ns(), 1_000);
        c.take(1_000);
        assert_eq!(c.due_ns(), 100_001_000);
        // On time (slightly late) keeps the grid.
        c.take(100_002_000);
        assert_eq!(c.due_ns(), 200_001_000);
        // A frame that overran 2.5 periods skips the missed ticks.
        c.take(450_000_000);
        assert_eq!(c.due_ns(), 500_001_000);
        assert_eq!(c.skipped, 2);
    }

    #[test]
    fn header_carries_frame_geometry() {
        let info = FrameInfo {
            width: 4,
            height: 2,
            intrinsics: shared_types::Intrinsics {
                fx: 1.0,
                fy: 2.0,
                cx: 3.0,
                cy: 4.0,
            },
            base_from_camera: nalgebra::Isometry3::translation(0.0, 0.0, 1.0),
            capture_ns: 77,
            valid_points: 5,
            source: shared_types::cloud_source::SIMULATED,
        };
        let h = header_for(&info, 9, Name32::new("shaft"));
        assert_eq!(
            (h.cycle_id, h.capture_ns, h.width, h.height, h.valid_points),
            (9, 77, 4, 2, 5)
        );
        assert_eq!(h.base_from_camera[11], 1.0);
        assert_eq!(h.intrinsics.cy, 4.0);
    }

    #[test]
    fn a_restarted_stream_never_reuses_a_cycle_id() {
        // An ingest started at 5 s ran 3 s at the 1000 Hz limit; its successor starts then.
        let t0 = 5_000_000_000u64;
        let first = stream_first_cycle_id(1, t0);
        let last_used = first + 3 * 1000 - 1;
        let again = stream_first_cycle_id(1, t0 + 3_000_000_000);
        assert!(again > last_used, "{again} ≤ {last_used}");
        // An explicit first id above the clock is kept.
        assert_eq!(stream_first_cycle_id(u64::MAX / 2, t0), u64::MAX / 2);
    }

    #[test]
    fn publishes_into_shared_memory_read_by_a_subscriber() {
        let cell = Cell::new(&format!("ing{}", std::process::id())).unwrap();
        {
            let cfg = CellConfig::embedded().unwrap();
            let mut cfg = cfg;
            if let CameraSection::Sim(s) = &mut cfg.camera {
                s.width = 64;
                s.height = 48;
                s.focal_length_px = 70.0;
            }
            let mut cam = build_camera(&cfg).unwrap();
            let node = cell.node("t").unwrap();
            let svc = cell.cloud(&node).unwrap();
            let sub = svc.subscriber_builder().create().unwrap();
            let p = CloudPublisher::new(&cell, &svc, 64 * 48).unwrap();
            let h = p.publish(cam.as_mut(), 42, Name32::new("shaft")).unwrap();
            let s = sub.receive().unwrap().unwrap();
            assert_eq!(s.user_header().cycle_id, 42);
            assert_eq!(s.user_header().part.as_str(), "shaft");
            assert_eq!(s.payload().len(), 64 * 48);
            assert_eq!(
                s.payload().iter().filter(|p| p.is_valid()).count() as u32,
                h.valid_points
            );
            drop(s);
            drop(p);
            // A frame larger than the publisher allows is refused, not truncated.
            let small = CloudPublisher::new(&cell, &svc, 100).unwrap();
            let e = small
                .publish(cam.as_mut(), 43, Name32::default())
                .unwrap_err();
            assert!(
                matches!(
                    e,
                    IngestFrameError::Camera(CameraCaptureError::Oversized {
                        points: 3072,
                        max: 100
                    })
                ),
                "{e}"
            );
        }
        cell.remove_leftovers();
        assert!(cell.shm_files().is_empty(), "{:?}", cell.shm_files());
    }
}
