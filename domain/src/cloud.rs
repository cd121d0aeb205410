//! The cloud as every stage reads it: a view of one frame's points (organised image grid or
//! a plain list), seen from a camera centre, with the pixel size that scales pixel-based settings.

use nalgebra::{Isometry3, Point3, Vector3};
use shared_types::PointXyz;

/// A view of one cloud.
#[derive(Debug, Clone, Copy)]
pub struct CloudView<'a> {
    /// Points (base frame), row-major if organised; NaN = no return.
    pub points: &'a [PointXyz],
    /// Width (point count if unorganised).
    pub width: usize,
    /// Height (1 if unorganised).
    pub height: usize,
    /// Camera centre in the base frame.
    pub camera: Point3<f64>,
    /// Size of one pixel on the surface at the working distance (range / focal length), metres;
    /// pixel-based settings are scaled by it so 640 × 512 and 1280 × 1024 behave alike.
    pub pixel_m: f64,
}

impl<'a> CloudView<'a> {
    /// The view of a frame as the cloud service carries it: organised if its header's width ×
    /// height is the point count (else one row), seen from `base_from_camera`'s centre, one
    /// pixel = 1 / fx (0 without intrinsics).
    pub fn of_frame(
        h: &shared_types::CloudHeader,
        points: &'a [PointXyz],
        base_from_camera: &Isometry3<f64>,
    ) -> CloudView<'a> {
        let (w, hh) = (h.width as usize, h.height as usize);
        let organised = hh > 1 && w * hh == points.len();
        CloudView {
            points,
            width: if organised { w } else { points.len() },
            height: if organised { hh } else { 1 },
            camera: base_from_camera * Point3::origin(),
            pixel_m: if h.intrinsics.fx > 0.0 {
                1.0 / h.intrinsics.fx
            } else {
                0.0
            },
        }
    }
}

impl CloudView<'_> {
    /// True if the cloud is an image grid.
    #[inline]
    pub fn organised(&self) -> bool {
        self.height > 1
    }
    /// A length on the surface in pixels (at least 1, at most 32).
    #[inline]
    pub fn px(&self, m: f64) -> usize {
        if self.pixel_m > 0.0 {
            ((m / self.pixel_m).round() as usize).clamp(1, 32)
        } else {
            2
        }
    }
    /// Point `i` if it has a return.
    #[inline]
    pub fn point(&self, i: usize) -> Option<Vector3<f64>> {
        let q = self.points[i];
        q.is_valid()
            .then(|| Vector3::new(q.x as f64, q.y as f64, q.z as f64))
    }
    /// Point `i` in single precision if it has a return.
    #[inline]
    pub fn point_f32(&self, i: usize) -> Option<Vector3<f32>> {
        let q = self.points[i];
        q.is_valid().then(|| Vector3::new(q.x, q.y, q.z))
    }
}

/// Camera centre of a pose.
#[inline]
pub fn camera_centre(base_from_camera: &Isometry3<f64>) -> Point3<f64> {
    base_from_camera * Point3::origin()
}
