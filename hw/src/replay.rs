//! A camera that replays recorded clouds (PLY files) so recorded data runs through the cell.

use crate::camera::{Camera, CameraCaptureError, CameraInfo, Frame, FrameInfo, FrameWriter};
use crate::clock::monotonic_ns;
use crate::ply::{Cloud, read_cloud};
use nalgebra::Isometry3;
use shared_types::{Intrinsics, PointXyz, cloud_source};
use std::path::PathBuf;

/// Replays `files` in order. Intrinsics and camera pose come from an optional camera file; without
/// one the pose is the identity and the intrinsics zero (an unorganised recording).
pub struct ReplayCamera {
    files: Vec<PathBuf>,
    next: usize,
    looping: bool,
    max_points: usize,
    info: Option<CameraInfo>,
    pose: Isometry3<f64>,
    pending: Option<Cloud>,
    last_ns: u64,
}

impl ReplayCamera {
    /// A replay camera over `files`; `info` must have been read with [`CameraInfo::read`].
    pub fn new(
        files: Vec<PathBuf>,
        info: Option<CameraInfo>,
        looping: bool,
        max_points: usize,
    ) -> ReplayCamera {
        let pose = info
            .as_ref()
            .and_then(|i| i.pose().ok())
            .unwrap_or_else(Isometry3::identity);
        ReplayCamera {
            files,
            next: 0,
            looping,
            max_points,
            info,
            pose,
            pending: None,
            last_ns: 0,
        }
    }

    /// All `*.ply` files of `dir`, sorted by name.
    pub fn files_in(dir: &std::path::Path) -> std::io::Result<Vec<PathBuf>> {
        let mut v: Vec<PathBuf> = std::fs::read_dir(dir)?
            .filter_map(|e| e.ok().map(|e| e.path()))
            .filter(|p| p.extension().is_some_and(|x| x == "ply"))
            .collect();
        v.sort();
        Ok(v)
    }

    fn load_next(&mut self) -> Result<&Cloud, CameraCaptureError> {
        if self.pending.is_none() {
            if self.next >= self.files.len() {
                if self.looping && !self.files.is_empty() {
                    self.next = 0;
                } else {
                    return Err(CameraCaptureError::Exhausted {
                        files: self.files.len(),
                    });
                }
            }
            let path = &self.files[self.next];
            self.next += 1;
            let cloud = read_cloud(path, self.max_points)?;
            self.pending = Some(cloud);
        }
        self.pending.as_ref().ok_or(CameraCaptureError::Empty)
    }
}

impl Camera for ReplayCamera {
    fn next_frame_dims(&mut self) -> Result<(u32, u32), CameraCaptureError> {
        let c = self.load_next()?;
        Ok((c.width, c.height))
    }

    fn capture(&mut self, out: &mut [PointXyz]) -> Result<FrameInfo, CameraCaptureError> {
        self.capture_into(FrameWriter::over(out))
            .map(|(info, _)| info)
    }

    fn capture_into<'a>(
        &mut self,
        mut out: FrameWriter<'a>,
    ) -> Result<(FrameInfo, Frame<'a>), CameraCaptureError> {
        self.load_next()?;
        let Some(cloud) = self.pending.take() else {
            return Err(CameraCaptureError::Empty);
        };
        if out.len() != cloud.points.len() {
            let (width, height, need) = (cloud.width, cloud.height, cloud.points.len());
            // Keep the frame for a retry with a buffer of the right size: nothing is lost.
            self.pending = Some(cloud);
            return Err(CameraCaptureError::BufferSize {
                got: out.len(),
                need,
                width,
                height,
            });
        }
        for p in &cloud.points {
            out.push(*p);
        }
        let need = cloud.points.len();
        let frame = out.finish().ok_or(CameraCaptureError::BufferSize {
            got: need,
            need,
            width: cloud.width,
            height: cloud.height,
        })?;
        let capture_ns = monotonic_ns().max(self.last_ns + 1);
        self.last_ns = capture_ns;
        let intrinsics = match (&self.info, cloud.organised) {
            (Some(i), true) => i.intrinsics(),
            _ => Intrinsics::default(),
        };
        let info = FrameInfo {
            width: cloud.width,
            height: cloud.height,
            intrinsics,
            base_from_camera: self.pose,
            capture_ns,
            valid_points: cloud.points.iter().filter(|p| p.is_valid()).count() as u32,
            source: cloud_source::REPLAY,
        };
        Ok((info, frame))
    }

    fn max_points(&self) -> usize {
        self.max_points
    }
}
