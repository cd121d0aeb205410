//! The camera trait: fill a caller-provided buffer (the loaned shared-memory sample) with an
//! organised cloud in the base frame.

use crate::geom::{iso_from_row_major, row_major_from_iso};
use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};
use shared_types::{Intrinsics, PointXyz};
use std::mem::MaybeUninit;
use std::path::{Path, PathBuf};

/// What a camera reports about one frame.
#[derive(Debug, Clone, PartialEq)]
pub struct FrameInfo {
    /// Width, pixels (the point count for an unorganised cloud).
    pub width: u32,
    /// Height, pixels (1 for an unorganised cloud).
    pub height: u32,
    /// Pinhole intrinsics (zero for an unorganised cloud without a camera file).
    pub intrinsics: Intrinsics,
    /// Camera pose in the base frame.
    pub base_from_camera: Isometry3<f64>,
    /// CLOCK_MONOTONIC time of exposure, ns.
    pub capture_ns: u64,
    /// Points with finite coordinates.
    pub valid_points: u32,
    /// One of `shared_types::cloud_source`.
    pub source: u32,
}

/// Errors capturing a frame.
#[derive(Debug, thiserror::Error)]
pub enum CameraCaptureError {
    /// The buffer does not hold exactly one frame.
    #[error("capture buffer holds {got} points but the frame has {width} × {height} = {need}")]
    BufferSize {
        /// Points the buffer holds.
        got: usize,
        /// Points the frame needs.
        need: usize,
        /// Frame width.
        width: u32,
        /// Frame height.
        height: u32,
    },
    /// A recorded cloud could not be read.
    #[error(transparent)]
    Read(#[from] crate::ply::CloudReadError),
    /// A replay camera has played every file and does not loop.
    #[error("replay finished: all {files} recorded clouds were played (set loop = true to repeat)")]
    Exhausted {
        /// Number of files played.
        files: usize,
    },
    /// The frame would be larger than the cell's cloud service accepts.
    #[error(
        "frame of {points} points exceeds the cell's maximum of {max}; raise camera.width × camera.height in cell.toml or record smaller clouds"
    )]
    Oversized {
        /// Points in the frame.
        points: usize,
        /// Maximum.
        max: usize,
    },
    /// The frame has no points at all.
    #[error("the camera produced an empty frame (0 points)")]
    Empty,
}

/// A depth camera that delivers organised clouds in the base frame.
pub trait Camera: Send {
    /// Width and height of the next frame, so the caller can loan a buffer of that size. May
    /// load the next recording (replay), hence `&mut`.
    fn next_frame_dims(&mut self) -> Result<(u32, u32), CameraCaptureError>;

    /// Captures the next frame into `out`, which must hold exactly `width × height` points of
    /// the dimensions just reported. Pixels with no return are written as [`PointXyz::NAN`].
    fn capture(&mut self, out: &mut [PointXyz]) -> Result<FrameInfo, CameraCaptureError>;

    /// [`Camera::capture`] into memory that need not be initialised (a loaned shared-memory
    /// sample), so a frame's 1.3 M points are written once, not pre-filled and then written.
    /// The provided version fills the buffer with NaN and calls `capture`; a camera that
    /// writes every pixel in order anyway overrides it and pushes each point through `out`.
    fn capture_into<'a>(
        &mut self,
        out: FrameWriter<'a>,
    ) -> Result<(FrameInfo, Frame<'a>), CameraCaptureError> {
        let mut frame = out.fill(PointXyz::NAN);
        let info = self.capture(frame.points_mut())?;
        Ok((info, frame))
    }

    /// The largest frame this camera will deliver, points.
    fn max_points(&self) -> usize;
}

/// Writes a frame's points in pixel order into a buffer that need not be initialised. The only
/// way to get a [`Frame`] out of it is to have written every element, so the caller may treat
/// the buffer as initialised once it holds the `Frame` (the ingest's loaned sample).
#[derive(Debug)]
pub struct FrameWriter<'a> {
    out: &'a mut [MaybeUninit<PointXyz>],
    written: usize,
}

impl<'a> FrameWriter<'a> {
    /// A writer over `out`, whose contents are not read.
    pub fn new(out: &'a mut [MaybeUninit<PointXyz>]) -> Self {
        Self { out, written: 0 }
    }

    /// A writer over an initialised buffer (the plain [`Camera::capture`] path).
    pub fn over(out: &'a mut [PointXyz]) -> Self {
        let len = out.len();
        // SAFETY: `MaybeUninit<T>` has the layout of `T`, and the writer only ever stores
        // initialised points, so `out` stays initialised whatever happens.
        let out = unsafe {
            std::slice::from_raw_parts_mut(out.as_mut_ptr().cast::<MaybeUninit<PointXyz>>(), len)
        };
        Self { out, written: 0 }
    }

    /// Points the buffer holds (the frame must have exactly this many).
    pub fn len(&self) -> usize {
        self.out.len()
    }

    /// Whether the buffer holds no point.
    pub fn is_empty(&self) -> bool {
        self.out.is_empty()
    }

    /// Writes the next pixel's point; points past the end are ignored (and [`Self::finish`]
    /// then refuses).
    #[inline]
    pub fn push(&mut self, p: PointXyz) {
        if let Some(slot) = self.out.get_mut(self.written) {
            slot.write(p);
        }
        self.written += 1;
    }

    /// The written frame, if exactly every element was written.
    pub fn finish(self) -> Option<Frame<'a>> {
        (self.written == self.out.len()).then(|| self.into_frame())
    }

    /// Every element set to `p` (then overwritten by a camera's `capture`).
    pub fn fill(mut self, p: PointXyz) -> Frame<'a> {
        for slot in self.out.iter_mut() {
            slot.write(p);
        }
        self.written = self.out.len();
        self.into_frame()
    }

    /// The buffer as points; only called once `written` covers every element.
    fn into_frame(self) -> Frame<'a> {
        debug_assert_eq!(self.written, self.out.len());
        let len = self.out.len();
        // SAFETY: callers reach here only once all `len` elements were written (`finish`
        // checks it, `fill` has just written them).
        let points = unsafe {
            std::slice::from_raw_parts_mut(self.out.as_mut_ptr().cast::<PointXyz>(), len)
        };
        Frame { points }
    }
}

/// A frame whose every point has been written through a [`FrameWriter`].
#[derive(Debug)]
pub struct Frame<'a> {
    points: &'a mut [PointXyz],
}

impl Frame<'_> {
    /// The points.
    pub fn points(&self) -> &[PointXyz] {
        self.points
    }

    /// The points, to post-process in place.
    pub fn points_mut(&mut self) -> &mut [PointXyz] {
        self.points
    }
}

/// The `[camera]` table of `truth.toml` and of camera files: what a consumer needs to interpret
/// an organised cloud.
#[derive(Debug, Clone, PartialEq, Serialize, Deserialize)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct CameraInfo {
    /// Camera pose: maps camera coordinates into the base frame, 4 × 4 row-major, metres.
    pub base_from_camera: [f64; 16],
    /// Image width, pixels.
    pub width: u32,
    /// Image height, pixels.
    pub height: u32,
    /// Focal length x, pixels.
    pub fx: f64,
    /// Focal length y, pixels.
    pub fy: f64,
    /// Principal point x, pixels.
    pub cx: f64,
    /// Principal point y, pixels.
    pub cy: f64,
}

/// Errors reading a camera file.
#[derive(Debug, thiserror::Error)]
pub enum CameraInfoReadError {
    /// The file could not be read.
    #[error("cannot read camera file {path}: {source}")]
    Io {
        /// File.
        path: PathBuf,
        /// Cause.
        source: std::io::Error,
    },
    /// The file is not a valid camera file.
    #[error("invalid camera file {path}: {message}")]
    Invalid {
        /// File.
        path: PathBuf,
        /// What is wrong.
        message: String,
    },
}

#[derive(Deserialize)]
struct CameraFile {
    camera: CameraInfo,
}

impl CameraInfo {
    /// Builds it from a frame's info.
    pub fn from_frame(f: &FrameInfo) -> CameraInfo {
        CameraInfo {
            base_from_camera: row_major_from_iso(&f.base_from_camera),
            width: f.width,
            height: f.height,
            fx: f.intrinsics.fx,
            fy: f.intrinsics.fy,
            cx: f.intrinsics.cx,
            cy: f.intrinsics.cy,
        }
    }

    /// The camera pose as an isometry (validated).
    pub fn pose(&self) -> Result<Isometry3<f64>, String> {
        iso_from_row_major(&self.base_from_camera, 1e-6)
            .map_err(|e| format!("camera.base-from-camera: {e}"))
    }

    /// The intrinsics.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            fx: self.fx,
            fy: self.fy,
            cx: self.cx,
            cy: self.cy,
        }
    }

    /// Reads the `[camera]` table of a TOML file (a camera file or a `truth.toml`; other tables
    /// are ignored).
    pub fn read(path: &Path) -> Result<CameraInfo, CameraInfoReadError> {
        let text = std::fs::read_to_string(path).map_err(|source| CameraInfoReadError::Io {
            path: path.to_path_buf(),
            source,
        })?;
        let table: toml::Table =
            toml::from_str(&text).map_err(|e| CameraInfoReadError::Invalid {
                path: path.to_path_buf(),
                message: e.to_string(),
            })?;
        let cam = table
            .get("camera")
            .cloned()
            .ok_or_else(|| CameraInfoReadError::Invalid {
                path: path.to_path_buf(),
                message: "no [camera] table".into(),
            })?;
        let file: CameraFile =
            toml::Value::Table(toml::Table::from_iter([("camera".to_string(), cam)]))
                .try_into()
                .map_err(|e: toml::de::Error| CameraInfoReadError::Invalid {
                    path: path.to_path_buf(),
                    message: e.to_string(),
                })?;
        let c = file.camera;
        let bad = |message: String| CameraInfoReadError::Invalid {
            path: path.to_path_buf(),
            message,
        };
        c.pose().map_err(bad)?;
        if !(c.fx > 0.0 && c.fy > 0.0 && c.cx.is_finite() && c.cy.is_finite()) {
            return Err(bad(format!(
                "camera.fx/fy must be positive and cx/cy finite (got fx {} fy {} cx {} cy {})",
                c.fx, c.fy, c.cx, c.cy
            )));
        }
        if c.width == 0 || c.height == 0 {
            return Err(bad("camera.width and camera.height must be positive".into()));
        }
        Ok(c)
    }
}

#[cfg(test)]
mod tests {
    use super::*;

    fn pt(x: f32) -> PointXyz {
        PointXyz { x, y: 0.0, z: 0.0 }
    }

    #[test]
    fn a_frame_exists_only_once_every_point_was_written() {
        let mut raw = vec![MaybeUninit::new(pt(7.0)); 3];
        let mut w = FrameWriter::new(&mut raw);
        w.push(pt(1.0));
        w.push(pt(2.0));
        assert!(w.finish().is_none(), "two of three written");

        let mut w = FrameWriter::new(&mut raw);
        for x in [1.0, 2.0, 3.0, 4.0] {
            w.push(pt(x));
        }
        assert!(w.finish().is_none(), "four pushed into three");

        let mut w = FrameWriter::new(&mut raw);
        for x in [1.0, 2.0, 3.0] {
            w.push(pt(x));
        }
        let f = w.finish().unwrap();
        assert_eq!(f.points(), &[pt(1.0), pt(2.0), pt(3.0)]);
    }

    #[test]
    fn writing_over_an_initialised_buffer_changes_it_in_place() {
        let mut buf = vec![pt(7.0); 2];
        let mut w = FrameWriter::over(&mut buf);
        w.push(pt(1.0));
        w.push(pt(2.0));
        assert!(w.finish().is_some());
        assert_eq!(buf, vec![pt(1.0), pt(2.0)]);
        let f = FrameWriter::over(&mut buf).fill(PointXyz::NAN);
        assert!(f.points().iter().all(|p| p.x.is_nan()));
    }
}
