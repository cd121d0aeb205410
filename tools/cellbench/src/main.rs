//! `cellbench`: pickcell benchmarks that print figures.
//!
//! - `cellbench render`: time to render one simulated frame (default 1280 × 1024) on one core.
//! - `cellbench delivery`: frame delivery latency from a publisher to a subscriber in another
//!   process, for frame sizes from 64 KiB to 64 MiB, over three transports measured side by side
//!   in one run: pickcell's cloud path (runtime + ingest's `CloudPublisher`), raw iceoryx2
//!   (loan/send/receive, no pickcell code), and a copy-based Unix domain socket.
//!
//! Latency is measured from a CLOCK_MONOTONIC stamp taken just before `send` to the moment the
//! subscriber has the frame (for the socket: has read its last byte). Filling the frame is not
//! timed: it is the camera's work, the same for every transport.

mod autonomy;
mod faults;
mod gate_bench;
mod live;
mod match_bench;
mod person;
mod plan_bench;
mod reliability;
mod soak;

use anyhow::{Context, Result, bail};
use clap::{Parser, Subcommand};
use core::time::Duration;
use hdrhistogram::Histogram;
use hw::camera::{Camera, CameraCaptureError, FrameInfo};
use iceoryx2::prelude::*;
use runtime::{Cell, monotonic_ns};
use shared_types::PointXyz;
use std::io::{BufRead, BufReader, Read, Write};
use std::os::unix::net::{UnixListener, UnixStream};
use std::process::{Command, Stdio};

#[derive(Parser)]
#[command(name = "cellbench", about = "pickcell benchmarks that print figures")]
struct Cli {
    /// A config setting over the embedded default for every bench (and every pickcell run of
    /// `autonomy`), as section.key=value (TOML value); repeatable.
    #[arg(long, global = true)]
    set: Vec<String>,
    #[command(subcommand)]
    cmd: Cmd,
}

#[derive(Subcommand)]
enum Cmd {
    /// Render time of the simulated camera on the default scene (one core).
    Render {
        /// Frames to time.
        #[arg(long, default_value_t = 30)]
        frames: usize,
        /// Image width.
        #[arg(long, default_value_t = 1280)]
        width: u32,
        /// Image height.
        #[arg(long, default_value_t = 1024)]
        height: u32,
    },
    /// Frame delivery latency: pickcell vs raw iceoryx2 vs a Unix socket.
    Delivery {
        /// Frame sizes in KiB.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "64,1024,4096,16384,65536"
        )]
        sizes_kib: Vec<usize>,
        /// Timed frames per size and transport.
        #[arg(long, default_value_t = 200)]
        samples: usize,
    },
    /// Matcher accuracy and speed over generated bins: camera poses, sensor models, shipped and
    /// generated part types, complexity classes, absent targets, lone parts; optionally the
    /// FPFH + RANSAC + ICP peer on the same frames.
    Match {
        /// Bins per class and cell.
        #[arg(long, default_value_t = 50)]
        bins: usize,
        /// Lone-part frames per part type.
        #[arg(long, default_value_t = 10)]
        lone: usize,
        /// Image width (height = 0.8 × width).
        #[arg(long, default_value_t = 1280)]
        width: u32,
        /// Camera poses: overhead, oblique (the default cell's), or degrees off vertical.
        #[arg(long, value_delimiter = ',', default_value = "overhead,15,oblique,35")]
        poses: Vec<String>,
        /// Sensor models.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "structured-light,active-stereo"
        )]
        noise_models: Vec<String>,
        /// Part sets: shipped, generated.
        #[arg(long, value_delimiter = ',', default_value = "shipped,generated")]
        parts: Vec<String>,
        /// Classes: 1 (one type apart), 2 (one type piled), 3 (mixed types piled), absent (the
        /// target is not in the bin: success = no detection), lone (one part alone), four (two
        /// each of four types piled, the autonomy bench's bin; not in the default list).
        #[arg(long, value_delimiter = ',', default_value = "1,2,3,absent,lone")]
        classes: Vec<String>,
        /// Seeds of bins and generated parts start here (tune on one base, report on another).
        #[arg(long, default_value_t = 100_000)]
        seed_base: u64,
        /// Generated part types.
        #[arg(long, default_value_t = 6)]
        generated: usize,
        /// Run the peer (tools/peer, Open3D) on the first N frames of each cell.
        #[arg(long, default_value_t = 0)]
        peer_frames: usize,
        /// Keep the exported frames in this folder.
        #[arg(long)]
        export: Option<std::path::PathBuf>,
        /// Match on the valid points only, as an unorganised cloud (no image grid).
        #[arg(long)]
        unorganised: bool,
    },
    /// Confidence gate confusion table over generated bins and adversarial cases, per camera
    /// pose, sensor model and part set, calibrated for the same sensor or the other one.
    Gate {
        /// Bins per category.
        #[arg(long, default_value_t = 30)]
        bins: usize,
        /// Camera poses: overhead, oblique, or degrees off vertical.
        #[arg(long, value_delimiter = ',', default_value = "oblique,overhead")]
        poses: Vec<String>,
        /// Sensor models the bins are judged with.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "structured-light,active-stereo"
        )]
        noise_models: Vec<String>,
        /// Part sets: shipped, generated.
        #[arg(long, value_delimiter = ',', default_value = "shipped,generated")]
        parts: Vec<String>,
        /// Calibrate for the judged sensor model ("same") and/or the other one ("other").
        #[arg(long, value_delimiter = ',', default_value = "same,other")]
        calibrate_on: Vec<String>,
        /// Lone-part calibration frames per part type.
        #[arg(long, default_value_t = 40)]
        samples: usize,
        /// Seed of the calibration frames.
        #[arg(long, default_value_t = 1)]
        calibration_seed: u64,
        /// Seeds of the judged bins (and the generated part types) start here.
        #[arg(long, default_value_t = 300_000)]
        seed_base: u64,
        /// Generated part types.
        #[arg(long, default_value_t = 6)]
        generated: usize,
        /// Keep (and reuse) the calibrations in this folder.
        #[arg(long)]
        keep: Option<std::path::PathBuf>,
        /// Near misses beside each right calibration match: "LO,HI" mm (and degrees), or "none".
        #[arg(long, default_value = "3,8")]
        near_miss_mm: String,
        /// Piled calibration frames per lone one.
        #[arg(long, default_value_t = 1.5)]
        piled_per_lone: f64,
        /// Heaped calibration frames (eight of the part, nothing else) per lone one.
        #[arg(long, default_value_t = 0.5)]
        heaped_per_lone: f64,
        /// Write every judged detection (setup, part, category, label, probability, pose error,
        /// each feature) to this CSV file.
        #[arg(long)]
        cases_csv: Option<std::path::PathBuf>,
    },
    /// Planner timing: grasp synthesis, scene preparation, Monte-Carlo evaluation per plan.
    Plan {
        /// Bins per part type.
        #[arg(long, default_value_t = 5)]
        bins: usize,
        /// Trials per plan.
        #[arg(long, default_value_t = 100)]
        trials: usize,
    },
    /// Planner calibration: predicted success vs the ground-truth check, by bucket.
    PlanTruth {
        /// Cases per camera pose and sensor model.
        #[arg(long, default_value_t = 200)]
        cases: usize,
        /// Camera poses: overhead, oblique, or degrees off vertical.
        #[arg(long, value_delimiter = ',', default_value = "oblique,overhead")]
        poses: Vec<String>,
        /// Sensor models.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "structured-light,active-stereo"
        )]
        noise_models: Vec<String>,
        /// Part sets: shipped, generated (six types built from `--seed`).
        #[arg(long, value_delimiter = ',', default_value = "shipped,generated")]
        parts_set: Vec<String>,
        /// Seed of the generated part types.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// Trial poses per case on which the best plan is judged both by the planner and by the
        /// true world with the part moved there (0: not done).
        #[arg(long, default_value_t = 0)]
        truth_mc: usize,
        /// The estimate's error: `isotropic` (every axis, the default) or `lateral` (x, y and the
        /// turn about the vertical only; the planner still samples every axis).
        #[arg(long, default_value = "isotropic")]
        estimate_error: String,
        /// Seed of the cases (bins and estimate errors): 0 is the set every figure before
        /// 2026-12-24 was measured on; another value gives cases no change was chosen on.
        #[arg(long, default_value_t = 0)]
        case_seed: u64,
    },
    /// Fault injection: SIGKILL each stage of a streaming cell many times; recovery times and
    /// the cell's own accounting.
    Faults {
        /// Kills per stage (ingest, matcher, gate, planner in turn).
        #[arg(long, default_value_t = 20)]
        kills: usize,
        /// Stream rate, Hz.
        #[arg(long, default_value_t = 10.0)]
        hz: f64,
        /// Seed of the kill times.
        #[arg(long, default_value_t = 1)]
        seed: u64,
        /// The pickcell binary (default: beside this one).
        #[arg(long)]
        pickcell: Option<std::path::PathBuf>,
        /// Order mode instead: deliver an order while stages are killed; parts lost or twice.
        #[arg(long)]
        order: bool,
        /// Order mode: orders (each on its own bin).
        #[arg(long, default_value_t = 5)]
        rounds: usize,
    },
    /// Planner hot-swaps on a streaming cell: command → active, releases of an inactive
    /// generation (from the bench's own subscription), cycles missed or lost.
    Swap {
        /// Swaps (alternating planner.trials 80 and 100).
        #[arg(long, default_value_t = 20)]
        swaps: usize,
        /// Stream rate, Hz.
        #[arg(long, default_value_t = 10.0)]
        hz: f64,
        /// The pickcell binary (default: beside this one).
        #[arg(long)]
        pickcell: Option<std::path::PathBuf>,
    },
    /// Probe overhead: capture → release p99 with and without `pickcell probe` attached, in one
    /// streaming run (alternating windows), then repeated attach/detach.
    Probe {
        /// Stream rate, Hz.
        #[arg(long, default_value_t = 10.0)]
        hz: f64,
        /// Length of each window, s.
        #[arg(long, default_value_t = 20.0)]
        window_s: f64,
        /// Windows of each kind.
        #[arg(long, default_value_t = 3)]
        rounds: usize,
        /// Attach/detach cycles at the end.
        #[arg(long, default_value_t = 20)]
        attaches: usize,
        /// The pickcell binary (default: beside this one).
        #[arg(long)]
        pickcell: Option<std::path::PathBuf>,
    },
    /// Soak: the default cell streaming for a long time; memory of its processes and its
    /// shared memory (slopes), decisions, deadline misses, capture → release and per-stage p99.
    Soak {
        /// Length, minutes.
        #[arg(long, default_value_t = 30.0)]
        minutes: f64,
        /// Stream rate, Hz.
        #[arg(long, default_value_t = 10.0)]
        hz: f64,
        /// Seconds between memory samples.
        #[arg(long, default_value_t = 10.0)]
        sample_s: f64,
        /// Seconds left out of the slopes at the start (allocators and caches filling).
        #[arg(long, default_value_t = 120.0)]
        warmup_s: f64,
        /// The pickcell binary (default: beside this one).
        #[arg(long)]
        pickcell: Option<std::path::PathBuf>,
    },
    /// The whole cell end to end on many bins (pickcell run --exit-when-idle, every stage
    /// process, fast simulated arm, simulated operator): parts delivered without a person,
    /// wrong parts, interventions, randomizes, failed picks, time per part, latency.
    Autonomy {
        /// Orders per setup.
        #[arg(long, default_value_t = 10)]
        orders: usize,
        /// Parts per order.
        #[arg(long, default_value_t = 5)]
        parts: usize,
        /// Camera poses: overhead, oblique, or degrees off vertical.
        #[arg(long, value_delimiter = ',', default_value = "oblique,overhead")]
        poses: Vec<String>,
        /// Sensor models.
        #[arg(
            long,
            value_delimiter = ',',
            default_value = "structured-light,active-stereo"
        )]
        noise_models: Vec<String>,
        /// Part sets: shipped (the default cell's bin), generated (four generated types).
        #[arg(long, value_delimiter = ',', default_value = "shipped")]
        parts_set: Vec<String>,
        /// Bin seeds start here.
        #[arg(long, default_value_t = 200_000)]
        seed_base: u64,
        /// Camera width (height 0.8 ×).
        #[arg(long, default_value_t = 1280)]
        width: u32,
        /// The simulated arm's motion runs this many times faster than real time.
        #[arg(long, default_value_t = 20.0)]
        time_scale: f64,
        /// Reference clouds per part type for the gate calibration of each setup.
        #[arg(long, default_value_t = 60)]
        calibration_samples: usize,
        /// The pickcell binary (default: beside this one).
        #[arg(long)]
        pickcell: Option<std::path::PathBuf>,
        /// Keep every run's config, journal and log in this folder.
        #[arg(long)]
        keep: Option<std::path::PathBuf>,
        /// A small setting for tests: 1 order of 2 parts, oblique camera, structured light,
        /// 640 × 512, 20 calibration clouds.
        #[arg(long)]
        quick: bool,
        /// Who answers the cell: `sim` (the simulated operator) or `station` (a person at
        /// `pickcell operator-station`, answering through its page API with the true pose).
        #[arg(long, default_value = "sim")]
        operator: String,
    },
    /// (internal) The subscriber side of `delivery`, run as a separate process.
    #[command(hide = true)]
    Sub {
        transport: String,
        name: String,
        bytes: usize,
    },
}

/// The pickcell binary given, else the one beside this benchmark's.
fn pickcell_or_beside(given: Option<std::path::PathBuf>) -> Result<std::path::PathBuf> {
    match given {
        Some(p) => Ok(p),
        None => Ok(std::env::current_exe()?
            .parent()
            .context("no folder of the running binary")?
            .join("pickcell")),
    }
}

/// `--near-miss-mm`: "LO,HI" (mm) or "none".
fn near_miss(s: &str) -> Result<Option<(f64, f64)>> {
    if s == "none" {
        return Ok(None);
    }
    let v: Vec<f64> = s
        .split(',')
        .map(|x| x.trim().parse::<f64>())
        .collect::<Result<_, _>>()
        .with_context(|| format!("--near-miss-mm '{s}': expected LO,HI in mm or none"))?;
    match v[..] {
        [lo, hi] if lo > 0.0 && hi > lo && hi.is_finite() => Ok(Some((lo * 1e-3, hi * 1e-3))),
        _ => bail!("--near-miss-mm '{s}': expected LO,HI with 0 < LO < HI, in mm, or none"),
    }
}

// The cell's allocator, so that what the bench times in-process is what the stages do.
#[global_allocator]
static ALLOCATOR: runtime::CellAllocator = runtime::CellAllocator;

fn main() -> Result<()> {
    runtime::init_tracing(false);
    let cli = Cli::parse();
    let set = cli.set.clone();
    SETTINGS.get_or_init(|| cli.set);
    match cli.cmd {
        Cmd::Render {
            frames,
            width,
            height,
        } => render(frames, width, height),
        Cmd::Delivery { sizes_kib, samples } => delivery(&sizes_kib, samples),
        Cmd::Match {
            bins,
            lone,
            width,
            poses,
            noise_models,
            parts,
            classes,
            seed_base,
            generated,
            peer_frames,
            export,
            unorganised,
        } => match_bench::MatchBench {
            bins,
            lone,
            width,
            poses: poses
                .iter()
                .map(|p| match_bench::pose(p))
                .collect::<Result<_>>()?,
            models: noise_models
                .iter()
                .map(|m| noise_model(m))
                .collect::<Result<_>>()?,
            sets: parts,
            classes,
            seed_base,
            generated,
            peer_frames,
            export,
            unorganised,
            warmed: Default::default(),
        }
        .run(),
        Cmd::Gate {
            bins,
            poses,
            noise_models,
            parts,
            calibrate_on,
            samples,
            calibration_seed,
            seed_base,
            generated,
            keep,
            near_miss_mm,
            piled_per_lone,
            heaped_per_lone,
            cases_csv,
        } => gate_bench::GateBench {
            bins,
            poses,
            models: noise_models
                .iter()
                .map(|m| noise_model(m))
                .collect::<Result<_>>()?,
            sets: parts,
            calibrate_on,
            samples,
            calibration_seed,
            seed_base,
            generated,
            keep,
            near_miss_m: near_miss(&near_miss_mm)?,
            piled_per_lone,
            heaped_per_lone,
            cases_csv,
        }
        .run(),
        Cmd::Plan { bins, trials } => plan_bench::plan_bench(bins, trials),
        Cmd::PlanTruth {
            cases,
            poses,
            noise_models,
            parts_set,
            seed,
            truth_mc,
            estimate_error,
            case_seed,
        } => reliability::plan_truth(
            cases,
            &poses
                .iter()
                .map(|p| match_bench::pose(p))
                .collect::<Result<Vec<_>>>()?,
            &noise_models
                .iter()
                .map(|m| noise_model(m))
                .collect::<Result<Vec<_>>>()?,
            &parts_set,
            seed,
            &reliability::TruthOptions {
                truth_mc,
                case_seed,
                lateral_error: match estimate_error.as_str() {
                    "isotropic" => false,
                    "lateral" => true,
                    other => bail!("unknown --estimate-error '{other}': isotropic or lateral"),
                },
            },
        ),
        Cmd::Faults {
            kills,
            hz,
            seed,
            pickcell,
            order,
            rounds,
        } => {
            let pickcell = pickcell_or_beside(pickcell)?;
            if order {
                faults::faults_order(&pickcell, seed, rounds)
            } else {
                faults::faults(&pickcell, kills, hz, seed)
            }
        }
        Cmd::Swap {
            swaps,
            hz,
            pickcell,
        } => live::swaps(&pickcell_or_beside(pickcell)?, swaps, hz),
        Cmd::Soak {
            minutes,
            hz,
            sample_s,
            warmup_s,
            pickcell,
        } => soak::soak(
            &pickcell_or_beside(pickcell)?,
            minutes,
            hz,
            sample_s,
            warmup_s,
        ),
        Cmd::Probe {
            hz,
            window_s,
            rounds,
            attaches,
            pickcell,
        } => live::probe_overhead(
            &pickcell_or_beside(pickcell)?,
            hz,
            window_s,
            rounds,
            attaches,
        ),
        Cmd::Autonomy {
            orders,
            parts,
            poses,
            noise_models,
            parts_set,
            seed_base,
            width,
            time_scale,
            calibration_samples,
            pickcell,
            keep,
            quick,
            operator,
        } => {
            let pickcell = pickcell_or_beside(pickcell)?;
            let a = if quick {
                autonomy::Autonomy {
                    orders: 1,
                    parts: 2,
                    poses: vec!["oblique".into()],
                    models: vec!["structured-light".into()],
                    sets: vec!["shipped".into()],
                    seed_base,
                    width: 640,
                    time_scale: 50.0,
                    calibration_samples: 20,
                    set,
                    operator,
                    pickcell,
                    keep,
                }
            } else {
                autonomy::Autonomy {
                    orders,
                    parts,
                    poses,
                    models: noise_models,
                    sets: parts_set,
                    seed_base,
                    width,
                    time_scale,
                    calibration_samples,
                    set,
                    operator,
                    pickcell,
                    keep,
                }
            };
            a.run().map(|_| ())
        }
        Cmd::Sub {
            transport,
            name,
            bytes,
        } => sub(&transport, &name, bytes),
    }
}

fn quantiles(v: &mut [u64]) -> (f64, f64, f64) {
    v.sort_unstable();
    let q = |p: f64| v[((v.len() - 1) as f64 * p).round() as usize] as f64;
    (q(0.5), q(0.95), q(0.99))
}

/// The `--set` settings of the command line.
static SETTINGS: std::sync::OnceLock<Vec<String>> = std::sync::OnceLock::new();

/// The embedded default config with the command line's `--set` settings applied: what every
/// bench starts from.
pub(crate) fn base_config() -> Result<runtime::CellConfig> {
    let path = std::path::Path::new("<embedded config/cell.toml>");
    let sets = SETTINGS.get().map(Vec::as_slice).unwrap_or(&[]);
    let text = runtime::config::apply_settings(runtime::config::EMBEDDED_CELL_TOML, path, sets)?;
    Ok(runtime::CellConfig::from_str(
        &text,
        path,
        std::path::Path::new(runtime::config::EMBEDDED_CONFIG_DIR),
    )?)
}

fn render(frames: usize, width: u32, height: u32) -> Result<()> {
    let mut cfg = base_config()?;
    if let runtime::config::CameraSection::Sim(s) = &mut cfg.camera {
        s.focal_length_px *= width as f64 / s.width as f64;
        s.width = width;
        s.height = height;
    }
    let mut cam = ingest::build_camera(&cfg)?;
    let n = (width * height) as usize;
    let mut buf = vec![PointXyz::NAN; n];
    cam.capture(&mut buf)?; // warm-up
    let mut t = Vec::with_capacity(frames);
    let mut valid = 0;
    for _ in 0..frames {
        let t0 = monotonic_ns();
        let info = cam.capture(&mut buf)?;
        t.push(monotonic_ns() - t0);
        valid = info.valid_points;
    }
    let (p50, p95, _) = quantiles(&mut t);
    println!("render {width} x {height}: {frames} frames, {valid} valid points/frame");
    println!(
        "  median {:.2} ms   p95 {:.2} ms   (one thread)",
        p50 / 1e6,
        p95 / 1e6
    );
    // What the ingest's loan costs around the render: a default-initialised loan writes every
    // point (NaN) before the camera writes it again; an uninitialised one is written once.
    let mut raw = vec![std::mem::MaybeUninit::new(PointXyz::NAN); n];
    let timed = |f: &mut dyn FnMut() -> Result<()>| -> Result<(f64, f64)> {
        let mut t = Vec::with_capacity(frames);
        for _ in 0..frames {
            let t0 = monotonic_ns();
            f()?;
            t.push(monotonic_ns() - t0);
        }
        let (p50, p95, _) = quantiles(&mut t);
        Ok((p50 / 1e6, p95 / 1e6))
    };
    let prefill = timed(&mut || {
        let mut frame = hw::FrameWriter::new(&mut raw).fill(PointXyz::NAN);
        cam.capture(frame.points_mut())?;
        Ok(())
    })?;
    let once = timed(&mut || {
        cam.capture_into(hw::FrameWriter::new(&mut raw))?;
        Ok(())
    })?;
    let cell_name = format!("bench-render-{}", std::process::id());
    let cell = Cell::new(&cell_name)?;
    let node = cell.node("bench-render")?;
    let svc = cell.cloud(&node)?;
    let publisher = ingest::CloudPublisher::new(&cell, &svc, n)?;
    let mut k = 0;
    let published = timed(&mut || {
        k += 1;
        publisher.publish(cam.as_mut(), k, Default::default())?;
        Ok(())
    })?;
    drop(publisher);
    drop(svc);
    drop(node);
    cell.remove_leftovers();
    for (what, (p50, p95)) in [
        (
            "NaN pre-fill, then capture (a default-initialised loan)",
            prefill,
        ),
        (
            "capture into an uninitialised buffer (the ingest now)",
            once,
        ),
        ("ingest publish: loan, capture, send", published),
    ] {
        println!("  {what}: median {p50:.2} ms   p95 {p95:.2} ms");
    }
    Ok(())
}

/// A camera that writes one point: the loaned frame is initialised first (`Camera::capture_into`'s
/// provided NaN fill) as `loan_slice` does in the raw iceoryx2 path, so both producers leave the
/// caches in the same state.
/// (A producer that rewrites every point of a 64 MiB frame with ordinary stores adds ~3 µs to the
/// next delivery, whatever the transport: measured, see BENCHMARKS.md.)
struct PatternCamera {
    points: usize,
    last_ns: u64,
}

impl Camera for PatternCamera {
    fn next_frame_dims(&mut self) -> Result<(u32, u32), CameraCaptureError> {
        Ok((self.points as u32, 1))
    }
    fn capture(&mut self, out: &mut [PointXyz]) -> Result<FrameInfo, CameraCaptureError> {
        if let Some(p) = out.first_mut() {
            *p = PointXyz {
                x: 0.0,
                y: 0.5,
                z: 1.0,
            };
        }
        self.last_ns = monotonic_ns().max(self.last_ns + 1);
        Ok(FrameInfo {
            width: self.points as u32,
            height: 1,
            intrinsics: Default::default(),
            base_from_camera: nalgebra::Isometry3::identity(),
            capture_ns: self.last_ns,
            valid_points: out.len() as u32,
            source: 0,
        })
    }
    fn max_points(&self) -> usize {
        self.points
    }
}

const WARMUP: usize = 10;

struct SubProc {
    child: std::process::Child,
    lines: std::io::Lines<BufReader<std::process::ChildStdout>>,
}

impl SubProc {
    fn start(transport: &str, name: &str, bytes: usize) -> Result<SubProc> {
        let mut child = Command::new(std::env::current_exe()?)
            .args(["sub", transport, name, &bytes.to_string()])
            .stdout(Stdio::piped())
            .spawn()?;
        let mut lines = BufReader::new(child.stdout.take().context("stdout")?).lines();
        match lines.next() {
            Some(Ok(l)) if l == "ready" => Ok(SubProc { child, lines }),
            other => bail!("subscriber did not start: {other:?}"),
        }
    }
    fn result(mut self) -> Result<(f64, f64, f64)> {
        let line = self.lines.next().context("no result")??;
        self.child.wait()?;
        let v: Vec<f64> = line
            .split_whitespace()
            .map(|s| s.parse())
            .collect::<Result<_, _>>()?;
        Ok((v[0], v[1], v[2]))
    }
}

fn delivery(sizes_kib: &[usize], samples: usize) -> Result<()> {
    let pace = Duration::from_millis(2);
    println!(
        "frame delivery, publisher → subscriber in another process; {samples} frames per cell; latency in µs (p50 / p99)"
    );
    println!(
        "{:>10} | {:>21} | {:>21} | {:>21} | {:>12} | {:>13}",
        "frame", "pickcell", "raw iceoryx2", "unix socket", "pickcell/raw", "socket/pickcell"
    );
    for &kib in sizes_kib {
        let bytes = kib * 1024;
        let points = bytes / std::mem::size_of::<PointXyz>();
        // pickcell path: runtime's cell + ingest's CloudPublisher, as the ingest stage runs it.
        let cell_name = format!("bench-{}-{kib}", std::process::id());
        let pc = {
            let cell = Cell::new(&cell_name)?;
            let node = cell.node("bench-pub")?;
            let svc = cell.cloud(&node)?;
            let publisher = ingest::CloudPublisher::new(&cell, &svc, points)?;
            let sp = SubProc::start("pickcell", &cell_name, bytes)?;
            let mut cam = PatternCamera { points, last_ns: 0 };
            for k in 0..(samples + WARMUP) {
                publisher.publish(&mut cam, k as u64 + 1, Default::default())?;
                std::thread::sleep(pace);
            }
            publisher.publish(&mut cam, 0, Default::default())?; // cycle 0 = stop
            let r = sp.result()?;
            drop(publisher);
            drop(svc);
            drop(node);
            cell.remove_leftovers();
            r
        };
        // Raw iceoryx2: a [u8] slice with a u64 send stamp as user header.
        let raw_name = format!("bench-raw-{}-{kib}", std::process::id());
        let raw = {
            let node = NodeBuilder::new().create::<ipc::Service>()?;
            let svc = node
                .service_builder(&ServiceName::new(&raw_name)?)
                .publish_subscribe::<[u8]>()
                .user_header::<u64>()
                .max_subscribers(6)
                .subscriber_max_buffer_size(1)
                .subscriber_max_borrowed_samples(1)
                .open_or_create()?;
            let publisher = svc
                .publisher_builder()
                .initial_max_slice_len(bytes)
                .max_loaned_samples(1)
                .create()?;
            let sp = SubProc::start("raw", &raw_name, bytes)?;
            for k in 0..=(samples + WARMUP) {
                let mut s = publisher.loan_slice(bytes)?;
                s.payload_mut()[0] = k as u8;
                *s.user_header_mut() = if k == samples + WARMUP {
                    0
                } else {
                    monotonic_ns()
                };
                s.send()?;
                std::thread::sleep(pace);
            }
            sp.result()?
        };
        // Unix domain socket: the frame is copied through the kernel.
        let path =
            std::env::temp_dir().join(format!("cellbench-{}-{kib}.sock", std::process::id()));
        let _ = std::fs::remove_file(&path);
        let uds = {
            let listener = UnixListener::bind(&path)?;
            let sp = SubProc::start("uds", &path.display().to_string(), bytes)?;
            let (mut sock, _) = listener.accept()?;
            let frame = vec![7u8; bytes];
            for k in 0..=(samples + WARMUP) {
                let stamp = if k == samples + WARMUP {
                    0
                } else {
                    monotonic_ns()
                };
                sock.write_all(&stamp.to_le_bytes())?;
                sock.write_all(&frame)?;
                std::thread::sleep(pace);
            }
            let r = sp.result()?;
            let _ = std::fs::remove_file(&path);
            r
        };
        let us = |ns: f64| ns / 1e3;
        println!(
            "{:>7} KiB | {:>9.1} / {:>9.1} | {:>9.1} / {:>9.1} | {:>9.1} / {:>9.1} | {:>11.2}x | {:>12.0}x",
            kib,
            us(pc.0),
            us(pc.2),
            us(raw.0),
            us(raw.2),
            us(uds.0),
            us(uds.2),
            pc.0 / raw.0,
            uds.0 / pc.0
        );
    }
    Ok(())
}

/// The subscriber: prints "ready", receives until the stop frame, prints "p50 p95 p99" in ns.
fn sub(transport: &str, name: &str, bytes: usize) -> Result<()> {
    let mut lat = Vec::new();
    let mut seen = 0usize;
    let mut record = |sent: u64, now: u64| {
        seen += 1;
        if seen > WARMUP {
            lat.push(now.saturating_sub(sent));
        }
    };
    match transport {
        "pickcell" => {
            let cell = Cell::new(name)?;
            let node = cell.node("bench-sub")?;
            let svc = cell.cloud(&node)?;
            let s = svc.subscriber_builder().create()?;
            println!("ready");
            std::io::stdout().flush()?;
            loop {
                if let Some(sample) = s.receive()? {
                    let now = monotonic_ns();
                    let h = sample.user_header();
                    if h.cycle_id == 0 {
                        break;
                    }
                    // Touch the frame as a consumer would (first and last point).
                    let p = sample.payload();
                    std::hint::black_box((p[0].x, p[p.len() - 1].x));
                    record(h.publish_ns, now);
                }
            }
        }
        "raw" => {
            let node = NodeBuilder::new().create::<ipc::Service>()?;
            let svc = node
                .service_builder(&ServiceName::new(name)?)
                .publish_subscribe::<[u8]>()
                .user_header::<u64>()
                .open_or_create()?;
            let s = svc.subscriber_builder().create()?;
            println!("ready");
            std::io::stdout().flush()?;
            loop {
                if let Some(sample) = s.receive()? {
                    let now = monotonic_ns();
                    let sent = *sample.user_header();
                    if sent == 0 {
                        break;
                    }
                    let p = sample.payload();
                    std::hint::black_box((p[0], p[p.len() - 1]));
                    record(sent, now);
                }
            }
        }
        "uds" => {
            let mut sock = UnixStream::connect(name)?;
            println!("ready");
            std::io::stdout().flush()?;
            let mut buf = vec![0u8; bytes];
            loop {
                let mut st = [0u8; 8];
                sock.read_exact(&mut st)?;
                sock.read_exact(&mut buf)?;
                let now = monotonic_ns();
                let sent = u64::from_le_bytes(st);
                if sent == 0 {
                    break;
                }
                record(sent, now);
            }
        }
        other => bail!("unknown transport {other}"),
    }
    let mut h = Histogram::<u64>::new(3)?;
    for v in &lat {
        h.record(*v)?;
    }
    println!(
        "{} {} {}",
        h.value_at_quantile(0.5),
        h.value_at_quantile(0.95),
        h.value_at_quantile(0.99)
    );
    Ok(())
}

/// The parts, counts and layout of bin `b` of complexity `class` for target `b % parts.len()`
/// (1: four of the target apart; 2: five piled; 3: two each of two or three types piled, the
/// target among them; 4: two each of two other types piled, the target absent; 6: two each of
/// four types piled, the target among them — the autonomy bench's bin).
pub(crate) fn class_bin(
    parts: &[std::sync::Arc<hw::part::PartModel>],
    class: u32,
    b: usize,
) -> (
    Vec<std::sync::Arc<hw::part::PartModel>>,
    Vec<u32>,
    hw::scene::Layout,
) {
    use hw::scene::Layout;
    let target = b % parts.len();
    match class {
        1 => (vec![parts[target].clone()], vec![4], Layout::Separated),
        2 => (vec![parts[target].clone()], vec![5], Layout::Piled),
        // Wrong part: the target type is not in the bin; success is no detection.
        4 => {
            let n = parts.len();
            let others: Vec<usize> = (1..n).map(|k| (target + k) % n).collect();
            if others.is_empty() {
                return (vec![parts[target].clone()], vec![0], Layout::Piled);
            }
            let o1 = others[(b / n) % others.len()];
            let o2 = others[(b / n + 2) % others.len()];
            let (m, c) = if o1 == o2 {
                (vec![parts[o1].clone()], vec![4])
            } else {
                (vec![parts[o1].clone(), parts[o2].clone()], vec![2, 2])
            };
            (m, c, Layout::Piled)
        }
        6 => {
            let n = parts.len();
            let m: Vec<_> = (0..n.min(4))
                .map(|k| parts[(target + k) % n].clone())
                .collect();
            let c = vec![2; m.len()];
            (m, c, Layout::Piled)
        }
        _ => {
            let o1 = (target + 1 + b / parts.len()) % parts.len();
            let o2 = (target + 3) % parts.len();
            let mut m = vec![parts[target].clone(), parts[o1].clone()];
            if o2 != target && o2 != o1 {
                m.push(parts[o2].clone());
            }
            let c = vec![2; m.len()];
            (m, c, Layout::Piled)
        }
    }
}

/// A sensor model by its config name.
pub(crate) fn noise_model(name: &str) -> Result<hw::sim_camera::NoiseModel> {
    use hw::sim_camera::NoiseModel;
    Ok(match name {
        "structured-light" => NoiseModel::StructuredLight,
        "active-stereo" => NoiseModel::ActiveStereo,
        other => bail!("unknown sensor model '{other}': structured-light or active-stereo"),
    })
}
