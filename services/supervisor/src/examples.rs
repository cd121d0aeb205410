//! Labelled frames the cell keeps for `pickcell calibrate --from-journal`: the frame of every
//! pick that singulated (labelled with the pose it was picked at) and of every pose an operator
//! gave that the matcher refined (§7). Each is a recording with partial labels
//! (`docs/scene-export.md`) in `<state>/<cell>-examples/cycle-N/`.
//!
//! Writing a 16 MB frame takes tens of milliseconds, so a writer thread does it off the cycle;
//! when it falls behind, a frame is dropped rather than the cycle waiting. The folder is bounded:
//! after each write the oldest frames go until the rest fits.

use crossbeam::channel::{Sender, TrySendError, bounded};
use nalgebra::Isometry3;
use shared_types::{CloudHeader, PointXyz};
use std::path::{Path, PathBuf};

/// One frame to keep.
pub struct Kept {
    /// The cycle it was captured for.
    pub cycle_id: u64,
    /// Its header (size, camera).
    pub header: CloudHeader,
    /// The points, base frame.
    pub points: Vec<PointXyz>,
    /// The part type the label is for.
    pub part: String,
    /// The confirmed pose.
    pub base_from_part: Isometry3<f64>,
    /// Who confirmed it, for the file.
    pub source: String,
}

/// The writer of kept frames.
pub struct ExampleStore {
    tx: Option<Sender<Kept>>,
    worker: Option<std::thread::JoinHandle<()>>,
}

impl ExampleStore {
    /// A store writing into `dir`, keeping at most `max_bytes` (0: keeps nothing).
    pub fn new(dir: PathBuf, max_bytes: u64) -> ExampleStore {
        if max_bytes == 0 {
            return ExampleStore {
                tx: None,
                worker: None,
            };
        }
        let (tx, rx) = bounded::<Kept>(2);
        let worker = std::thread::Builder::new()
            .name("examples".into())
            .spawn(move || {
                for k in rx {
                    match write(&dir, &k) {
                        Ok(()) => tracing::debug!(cycle_id = k.cycle_id, "labelled frame kept"),
                        Err(e) => tracing::warn!(
                            cycle_id = k.cycle_id,
                            dir = %dir.display(),
                            error = %e,
                            "labelled frame not kept (the journal refit will miss it)"
                        ),
                    }
                    prune(&dir, max_bytes);
                }
            })
            .ok();
        ExampleStore {
            tx: worker.is_some().then_some(tx),
            worker,
        }
    }

    /// Whether frames are kept at all (copying one is wasted otherwise).
    pub fn enabled(&self) -> bool {
        self.tx.is_some()
    }

    /// Hands a frame to the writer; never blocks.
    pub fn keep(&self, k: Kept) {
        let Some(tx) = &self.tx else { return };
        match tx.try_send(k) {
            Ok(()) => {}
            Err(TrySendError::Full(k)) => tracing::debug!(
                cycle_id = k.cycle_id,
                "labelled-frame writer busy; frame not kept"
            ),
            Err(TrySendError::Disconnected(_)) => {}
        }
    }
}

impl Drop for ExampleStore {
    fn drop(&mut self) {
        // The frames handed over are written before the daemon exits.
        self.tx = None;
        if let Some(w) = self.worker.take() {
            let _ = w.join();
        }
    }
}

/// Writes one kept frame as a recording with partial labels.
pub fn write(dir: &Path, k: &Kept) -> std::io::Result<()> {
    let h = &k.header;
    let camera = hw::camera::CameraInfo {
        base_from_camera: h.base_from_camera,
        width: h.width,
        height: h.height,
        fx: h.intrinsics.fx,
        fy: h.intrinsics.fy,
        cx: h.intrinsics.cx,
        cy: h.intrinsics.cy,
    };
    let header = [
        "labels = \"partial\"".to_string(),
        format!("source = {:?}", k.source),
        format!("cycle-id = {}", k.cycle_id),
    ];
    let out = dir.join(format!("cycle-{}", k.cycle_id));
    // Written aside and renamed, so a reader never sees half a frame.
    let tmp = dir.join(format!(".cycle-{}.partial", k.cycle_id));
    if tmp.exists() {
        std::fs::remove_dir_all(&tmp)?;
    }
    hw::recording::write(
        &tmp,
        &k.points,
        h.width,
        h.height.max(1),
        &camera,
        &[(k.part.clone(), k.base_from_part)],
        &header,
    )?;
    if out.exists() {
        std::fs::remove_dir_all(&out)?;
    }
    std::fs::rename(&tmp, &out)
}

/// The kept frames in `dir`, oldest (lowest cycle id) first, with their sizes.
pub fn kept_frames(dir: &Path) -> Vec<(u64, PathBuf, u64)> {
    let mut v: Vec<(u64, PathBuf, u64)> = std::fs::read_dir(dir)
        .into_iter()
        .flatten()
        .flatten()
        .filter_map(|e| {
            let name = e.file_name().to_string_lossy().into_owned();
            let id: u64 = name.strip_prefix("cycle-")?.parse().ok()?;
            let p = e.path();
            let size = std::fs::read_dir(&p)
                .into_iter()
                .flatten()
                .flatten()
                .filter_map(|f| f.metadata().ok())
                .map(|m| m.len())
                .sum();
            Some((id, p, size))
        })
        .collect();
    v.sort_by_key(|x| x.0);
    v
}

/// Removes the oldest kept frames until the rest take at most `max_bytes`.
pub fn prune(dir: &Path, max_bytes: u64) {
    let frames = kept_frames(dir);
    let mut total: u64 = frames.iter().map(|f| f.2).sum();
    for (id, p, size) in frames {
        if total <= max_bytes {
            break;
        }
        match std::fs::remove_dir_all(&p) {
            Ok(()) => {
                total -= size;
                tracing::debug!(cycle_id = id, "oldest labelled frame removed (disk bound)");
            }
            Err(e) => {
                tracing::warn!(dir = %p.display(), error = %e, "labelled frame not removed");
                break;
            }
        }
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn kept(id: u64) -> Kept {
        let (w, h) = (8u32, 4u32);
        let header = CloudHeader {
            cycle_id: id,
            width: w,
            height: h,
            intrinsics: shared_types::Intrinsics {
                fx: 10.0,
                fy: 10.0,
                cx: 3.5,
                cy: 1.5,
            },
            base_from_camera: shared_types::IDENTITY_4X4,
            ..Default::default()
        };
        Kept {
            cycle_id: id,
            header,
            points: (0..w * h)
                .map(|i| PointXyz {
                    x: i as f32 * 1e-3,
                    y: 0.0,
                    z: 0.5,
                })
                .collect(),
            part: "wedge".into(),
            base_from_part: Isometry3::translation(0.01, 0.02, 0.03),
            source: "pick singulated".into(),
        }
    }

    #[test]
    fn a_kept_frame_reads_back_as_a_partial_recording() {
        let d = tempfile::tempdir().unwrap();
        write(d.path(), &kept(7)).unwrap();
        let r = hw::recording::Recording::read(&d.path().join("cycle-7"), 1 << 20).unwrap();
        assert!(r.partial);
        assert_eq!(r.parts.len(), 1);
        assert_eq!(r.parts[0].0, "wedge");
        assert!((r.parts[0].1.translation.vector.z - 0.03).abs() < 1e-9);
        assert_eq!((r.cloud.width, r.cloud.height), (8, 4));
        assert_eq!(r.camera.fx, 10.0);
    }

    #[test]
    fn the_folder_is_bounded_by_dropping_the_oldest_frames() {
        let d = tempfile::tempdir().unwrap();
        for id in [3, 1, 2] {
            write(d.path(), &kept(id)).unwrap();
        }
        let one = kept_frames(d.path())[0].2;
        assert!(one > 0);
        prune(d.path(), one * 2);
        let ids: Vec<u64> = kept_frames(d.path()).iter().map(|f| f.0).collect();
        assert_eq!(ids, vec![2, 3]);
        prune(d.path(), 0);
        assert!(kept_frames(d.path()).is_empty());
    }

    #[test]
    fn the_store_writes_in_the_background_and_flushes_on_drop() {
        let d = tempfile::tempdir().unwrap();
        {
            let s = ExampleStore::new(d.path().to_path_buf(), 1 << 30);
            assert!(s.enabled());
            s.keep(kept(5));
        }
        assert_eq!(kept_frames(d.path()).len(), 1);
        let off = ExampleStore::new(d.path().join("none"), 0);
        assert!(!off.enabled());
        off.keep(kept(6));
        drop(off);
        assert!(!d.path().join("none").exists());
    }
}
