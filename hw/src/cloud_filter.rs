//! Mixed ("flying") pixels of an organised depth frame.
//!
//! Where a stereo camera's correlation window (or a time-of-flight pixel's footprint) straddles a
//! depth jump, it returns a point between the two surfaces: hanging in the air beside an edge,
//! where a gripper's fingers go to grasp that edge. Camera SDKs offer a filter for them; this is
//! one for any organised frame: a point with, within two pixels along some image direction, a
//! neighbour clearly nearer to the camera on one side and one clearly farther on the other, the
//! jump between those two almost along its viewing ray, lies inside a depth jump: it is mixed,
//! wherever between the two surfaces it landed. A true edge keeps its points: the foreground's
//! edge pixel has no nearer neighbour, the background's no farther one. Surfaces seen at grazing
//! incidence beyond the angle look the same and go too (stereo returns almost nothing there).
//! [`MixedPixelTest::is_beside_a_surface`] tells the mixed pixels whose nearer side is a
//! surface point of the frame (that edge is marked by its own points) from those with only
//! other mixed pixels in front of them (the top of a thin wall seen from above, whose every
//! pixel the camera's window straddles): a planner can drop the first and must keep the second.

use shared_types::PointXyz;

/// How an organised frame is laid out and where the camera was.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct FrameGeometry {
    /// Image width, pixels.
    pub width: usize,
    /// Image height, pixels.
    pub height: usize,
    /// Camera centre in the frame's coordinates (the base frame), m.
    pub camera_m: [f64; 3],
}

impl FrameGeometry {
    /// The geometry of a frame of `len` points from its header (a row-major 4 × 4
    /// `base_from_camera`), if the frame is organised.
    pub fn of_frame(
        len: usize,
        width: u32,
        height: u32,
        base_from_camera: &[f64; 16],
    ) -> Option<Self> {
        let (w, h) = (width as usize, height as usize);
        let camera_m = [
            base_from_camera[3],
            base_from_camera[7],
            base_from_camera[11],
        ];
        (h > 1 && w > 1 && w.checked_mul(h) == Some(len) && camera_m.iter().all(|v| v.is_finite()))
            .then_some(FrameGeometry {
                width: w,
                height: h,
                camera_m,
            })
    }
}

impl FrameGeometry {
    /// The geometry of a frame a [`crate::Camera`] captured, if it is organised.
    pub fn of_info(info: &crate::camera::FrameInfo) -> Option<Self> {
        let t = info.base_from_camera.translation.vector;
        (info.width > 1 && info.height > 1).then_some(FrameGeometry {
            width: info.width as usize,
            height: info.height as usize,
            camera_m: [t.x, t.y, t.z],
        })
    }
}

/// The test of [`MixedPixelTest::is_mixed`] for one angle, prepared once.
#[derive(Debug, Clone, Copy)]
pub struct MixedPixelTest {
    cos2: f32,
}

impl MixedPixelTest {
    /// A jump within `deg` of the viewing ray counts as "along the ray"; `None` if the angle is
    /// not in (0°, 90°) (the filter is off).
    pub fn new(deg: f64) -> Option<MixedPixelTest> {
        (deg > 0.0 && deg < 90.0).then(|| MixedPixelTest {
            cos2: deg.to_radians().cos().powi(2) as f32,
        })
    }

    /// True if the point at pixel `i` of `cloud` (laid out as `g`) is a mixed pixel.
    pub fn is_mixed(&self, cloud: &[PointXyz], g: &FrameGeometry, i: usize) -> bool {
        self.judge(cloud, g, i, false)
    }

    /// True if the pixel is mixed and the nearer neighbour of a pair that makes it so is a
    /// surface point (not itself mixed): the point hangs in the air beside an edge whose own
    /// points the frame has. A mixed pixel without one (a run of them: the top of a thin wall
    /// seen from above, whose every pixel the camera's window straddles; an edge the camera
    /// frayed) is all the frame says of what is there, and this says no.
    pub fn is_beside_a_surface(&self, cloud: &[PointXyz], g: &FrameGeometry, i: usize) -> bool {
        self.judge(cloud, g, i, true)
    }

    /// True if pixel `i` is mixed; with `beside_surface`, only if the nearer neighbour of some
    /// pair that makes it so is not itself mixed. A pixel that is not mixed is looked at in
    /// full either way.
    fn judge(&self, cloud: &[PointXyz], g: &FrameGeometry, i: usize, beside_surface: bool) -> bool {
        let Some(p) = cloud.get(i).copied().filter(PointXyz::is_valid) else {
            return false;
        };
        let ray = [
            p.x - g.camera_m[0] as f32,
            p.y - g.camera_m[1] as f32,
            p.z - g.camera_m[2] as f32,
        ];
        let len = (ray[0] * ray[0] + ray[1] * ray[1] + ray[2] * ray[2]).sqrt();
        if len.is_nan() || len <= 0.0 {
            return false;
        }
        let ray = ray.map(|r| r / len);
        let (u, v) = ((i % g.width) as isize, (i / g.width) as isize);
        // The neighbours `k` = 1, 2 pixels away on one side: (point, depth along p's ray
        // relative to p, pixel), for those clearly nearer or farther than p.
        let side = |du: isize, dv: isize, sign: isize| {
            let mut out = [None; 2];
            for (k, slot) in (1..=2isize).zip(out.iter_mut()) {
                let (uu, vv) = (u + sign * k * du, v + sign * k * dv);
                if uu < 0 || vv < 0 || uu >= g.width as isize || vv >= g.height as isize {
                    break;
                }
                let j = vv as usize * g.width + uu as usize;
                let q = cloud[j];
                if !q.is_valid() {
                    continue;
                }
                let t = (q.x - p.x) * ray[0] + (q.y - p.y) * ray[1] + (q.z - p.z) * ray[2];
                if t.abs() > MARGIN_M {
                    *slot = Some((q, t, j));
                }
            }
            out
        };
        for (du, dv) in [(1isize, 0isize), (0, 1), (1, 1), (1, -1)] {
            let before = side(du, dv, -1);
            if before.iter().all(Option::is_none) {
                continue;
            }
            let after = side(du, dv, 1);
            for (a, ta, ja) in before.iter().flatten() {
                for (b, tb, jb) in after.iter().flatten() {
                    // One nearer, one farther, and the jump between them along the ray.
                    if ta.signum() == tb.signum() {
                        continue;
                    }
                    let d = [b.x - a.x, b.y - a.y, b.z - a.z];
                    let dot = d[0] * ray[0] + d[1] * ray[1] + d[2] * ray[2];
                    let d2 = d[0] * d[0] + d[1] * d[1] + d[2] * d[2];
                    if dot * dot > self.cos2 * d2 {
                        // Beside a curtain of mixed pixels the nearer one of a pair may be
                        // another of them, hanging in the air as much as this one.
                        let nearer = if ta < tb { *ja } else { *jb };
                        if !beside_surface || !self.is_mixed(cloud, g, nearer) {
                            return true;
                        }
                    }
                }
            }
        }
        false
    }
}

/// How far (m) along its ray a neighbour must lie from a point to count as nearer or farther:
/// a few times a stereo camera's depth noise at 1 m, so a point this close to a surface counts
/// as on it.
const MARGIN_M: f32 = 0.0015;

/// Turns the mixed pixels of `cloud` into no-returns (NaN); returns how many there were. Every
/// pixel is judged on the frame as it came, so the result does not depend on the order.
pub fn drop_mixed_pixels(
    cloud: &mut [PointXyz],
    g: &FrameGeometry,
    test: &MixedPixelTest,
) -> usize {
    if g.width.saturating_mul(g.height) != cloud.len() {
        return 0;
    }
    let mixed: Vec<usize> = (0..cloud.len())
        .filter(|&i| test.is_mixed(cloud, g, i))
        .collect();
    for &i in &mixed {
        cloud[i] = PointXyz::NAN;
    }
    mixed.len()
}

#[cfg(test)]
mod tests {
    use super::*;

    fn p(x: f32, y: f32, z: f32) -> PointXyz {
        PointXyz { x, y, z }
    }

    /// A frame of two image rows seen from 1 m straight above: `row` and the same 1 mm over.
    fn two_rows(row: &[PointXyz]) -> (FrameGeometry, Vec<PointXyz>) {
        let g = FrameGeometry {
            width: row.len(),
            height: 2,
            camera_m: [0.0, 0.0, 1.0],
        };
        let mut cloud = row.to_vec();
        cloud.extend(row.iter().map(|q| p(q.x, 0.001, q.z)));
        (g, cloud)
    }

    #[test]
    fn geometry_only_for_organised_frames_with_a_finite_camera() {
        let mut m = [0.0; 16];
        (m[0], m[5], m[10], m[15]) = (1.0, 1.0, 1.0, 1.0);
        (m[3], m[7], m[11]) = (0.1, 0.2, 0.9);
        let g = FrameGeometry::of_frame(12, 4, 3, &m).unwrap();
        assert_eq!(g.camera_m, [0.1, 0.2, 0.9]);
        assert!(
            FrameGeometry::of_frame(12, 12, 1, &m).is_none(),
            "unorganised"
        );
        assert!(
            FrameGeometry::of_frame(11, 4, 3, &m).is_none(),
            "wrong size"
        );
        m[7] = f64::NAN;
        assert!(FrameGeometry::of_frame(12, 4, 3, &m).is_none());
        assert!(MixedPixelTest::new(0.0).is_none() && MixedPixelTest::new(90.0).is_none());
    }

    #[test]
    fn a_point_between_an_edge_and_the_floor_is_mixed_and_the_edge_is_not() {
        // One image row seen from 1 m straight above: a top at 50 mm, one point half-way
        // down the jump, then the floor; 1 mm between pixels.
        let (g, mut cloud) = two_rows(&[
            p(-0.003, 0.0, 0.05),
            p(-0.002, 0.0, 0.05),
            p(-0.001, 0.0, 0.05),
            p(0.0, 0.0, 0.025),
            p(0.001, 0.0, 0.0),
            p(0.002, 0.0, 0.0),
            p(0.003, 0.0, 0.0),
        ]);
        let test = MixedPixelTest::new(10.0).unwrap();
        let mixed: Vec<usize> = (0..7).filter(|&i| test.is_mixed(&cloud, &g, i)).collect();
        assert_eq!(mixed, vec![3]);
        assert_eq!(drop_mixed_pixels(&mut cloud, &g, &test), 2);
        assert!(!cloud[3].is_valid() && !cloud[10].is_valid());
        assert!(cloud[2].is_valid() && cloud[4].is_valid());
    }

    #[test]
    fn a_mixed_pixel_beside_a_surface_goes_and_one_with_none_in_front_stays() {
        let test = MixedPixelTest::new(10.0).unwrap();
        let floor = |x: f32| p(x, 0.0, 0.0);
        let beside = |cloud: &[PointXyz], g: &FrameGeometry| -> Vec<usize> {
            (0..9)
                .filter(|&i| test.is_beside_a_surface(cloud, g, i))
                .collect()
        };
        // Edge, a point half-way down the jump, floor: the mixed one has the edge in front.
        let (g, edge) = two_rows(&[
            p(-0.003, 0.0, 0.05),
            p(-0.002, 0.0, 0.05),
            p(-0.001, 0.0, 0.05),
            p(0.0, 0.0, 0.025),
            floor(0.001),
            floor(0.002),
            floor(0.003),
            floor(0.004),
            floor(0.005),
        ]);
        assert_eq!(beside(&edge, &g), vec![3]);
        // A face seen almost edge-on, 10 mm higher with every pixel up to its top at 50 mm
        // (a wall at grazing incidence: each pixel has a nearer neighbour one way and a farther
        // one the other, all mixed by the test). Within two pixels of the top the top is the
        // surface in front and they go; farther down every nearer neighbour is mixed too, no
        // surface is within the camera's window, and they stay: they are all the frame has of
        // the face.
        let (_, ramp) = two_rows(&[
            floor(-0.004),
            floor(-0.003),
            p(-0.002, 0.0, 0.010),
            p(-0.001, 0.0, 0.020),
            p(0.0, 0.0, 0.030),
            p(0.001, 0.0, 0.040),
            p(0.002, 0.0, 0.050),
            floor(0.003),
            floor(0.004),
        ]);
        assert!((2..=5).all(|i| test.is_mixed(&ramp, &g, i)));
        assert_eq!(beside(&ramp, &g), vec![4, 5]);
        // A thin wall with its top seen (a surface point at 55 mm): the mixed pixel beside it
        // goes, the top stays.
        let (_, seen) = two_rows(&[
            floor(-0.004),
            floor(-0.003),
            floor(-0.002),
            p(-0.001, 0.0, 0.030),
            p(0.0, 0.0, 0.055),
            floor(0.001),
            floor(0.002),
            floor(0.003),
            floor(0.004),
        ]);
        assert!(test.is_beside_a_surface(&seen, &g, 3));
        assert!(!test.is_beside_a_surface(&seen, &g, 4));
    }
}
