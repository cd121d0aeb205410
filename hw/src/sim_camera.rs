//! The simulated structured-light depth camera.
//!
//! A pinhole camera renders the simulated bin with a z-buffer rasteriser (one pass over the
//! triangles, depth interpolated as 1/z, which is affine in screen space), then turns each pixel
//! into a point: Gaussian depth noise along the viewing ray, and dropout that is much more likely
//! next to depth discontinuities (where structured light loses the pattern), reported as NaN.
//! These are the error sources the paper lists in §4.2.

use crate::camera::{Camera, CameraCaptureError, FrameInfo};
use crate::clock::monotonic_ns;
use crate::scene::SimScene;
use nalgebra::{Isometry3, Matrix3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_distr::StandardNormal;
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Deserialize;
use shared_types::{Intrinsics, PointXyz, cloud_source};

/// Simulated camera settings (`[camera]` with `kind = "sim"`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct SimCameraConfig {
    /// Image width, pixels.
    #[serde(default = "d_w")]
    pub width: u32,
    /// Image height, pixels.
    #[serde(default = "d_h")]
    pub height: u32,
    /// Focal length, pixels (same in x and y; the principal point is the image centre).
    #[serde(default = "d_f")]
    pub focal_length_px: f64,
    /// Camera centre in the base frame, mm.
    #[serde(default = "d_pos")]
    pub position_mm: [f64; 3],
    /// Point the optical axis goes through, base frame, mm.
    #[serde(default)]
    pub look_at_mm: [f64; 3],
    /// 1-σ depth noise along the ray, mm.
    #[serde(default = "d_noise")]
    pub depth_noise_mm: f64,
    /// Probability that any pixel returns nothing.
    #[serde(default = "d_drop")]
    pub dropout_base: f64,
    /// Probability that a pixel next to a depth discontinuity returns nothing.
    #[serde(default = "d_drop_edge")]
    pub dropout_edge: f64,
    /// Depth step to a neighbour pixel that counts as a discontinuity, mm.
    #[serde(default = "d_jump")]
    pub edge_jump_mm: f64,
    /// Working range: nearer returns are dropped, mm.
    #[serde(default = "d_min")]
    pub min_range_mm: f64,
    /// Working range: farther returns are dropped, mm.
    #[serde(default = "d_max")]
    pub max_range_mm: f64,
    /// Seed of the noise (frame k uses seed + k, so runs are reproducible).
    #[serde(default = "d_seed")]
    pub seed: u64,
}
fn d_w() -> u32 {
    1280
}
fn d_h() -> u32 {
    1024
}
fn d_f() -> f64 {
    1400.0
}
fn d_pos() -> [f64; 3] {
    [0.0, -450.0, 850.0]
}
fn d_noise() -> f64 {
    0.3
}
fn d_drop() -> f64 {
    0.002
}
fn d_drop_edge() -> f64 {
    0.5
}
fn d_jump() -> f64 {
    3.0
}
fn d_min() -> f64 {
    200.0
}
fn d_max() -> f64 {
    2000.0
}
fn d_seed() -> u64 {
    1
}

impl Default for SimCameraConfig {
    fn default() -> Self {
        toml::from_str("").unwrap_or_else(|_| unreachable!("all fields default"))
    }
}

impl SimCameraConfig {
    /// Range checks, naming the key (prefix `camera.`).
    pub fn validate(&self) -> Result<(), crate::ParamError> {
        use crate::check_range as r;
        r("camera.width", self.width as f64, 8.0, 8192.0)?;
        r("camera.height", self.height as f64, 8.0, 8192.0)?;
        r(
            "camera.focal-length-px",
            self.focal_length_px,
            10.0,
            100_000.0,
        )?;
        r("camera.depth-noise-mm", self.depth_noise_mm, 0.0, 50.0)?;
        r("camera.dropout-base", self.dropout_base, 0.0, 0.5)?;
        r("camera.dropout-edge", self.dropout_edge, 0.0, 1.0)?;
        r("camera.edge-jump-mm", self.edge_jump_mm, 0.1, 1000.0)?;
        r("camera.min-range-mm", self.min_range_mm, 10.0, 10_000.0)?;
        r(
            "camera.max-range-mm",
            self.max_range_mm,
            self.min_range_mm,
            20_000.0,
        )?;
        for (i, v) in self.position_mm.iter().chain(&self.look_at_mm).enumerate() {
            r(
                if i < 3 {
                    "camera.position-mm"
                } else {
                    "camera.look-at-mm"
                },
                *v,
                -10_000.0,
                10_000.0,
            )?;
        }
        let d = Vector3::from(self.look_at_mm) - Vector3::from(self.position_mm);
        if d.norm() < 1.0 {
            return Err(crate::ParamError {
                key: "camera.look-at-mm".into(),
                value: format!("{:?}", self.look_at_mm),
                allowed: "a point at least 1 mm away from camera.position-mm".into(),
            });
        }
        Ok(())
    }

    /// Camera pose from position and look-at: optical axis (z) towards the target, image x
    /// along base x where possible, image y completing a right-handed frame.
    pub fn base_from_camera(&self) -> Isometry3<f64> {
        let p = Vector3::from(self.position_mm) * 1e-3;
        let z = (Vector3::from(self.look_at_mm) * 1e-3 - p).normalize();
        let mut y_hint = -Vector3::y();
        if y_hint.cross(&z).norm() < 1e-6 {
            y_hint = Vector3::x();
        }
        let x = y_hint.cross(&z).normalize();
        let y = z.cross(&x);
        let r = Rotation3::from_matrix_unchecked(Matrix3::from_columns(&[x, y, z]));
        Isometry3::from_parts(
            Translation3::from(p),
            UnitQuaternion::from_rotation_matrix(&r),
        )
    }

    /// The intrinsics.
    pub fn intrinsics(&self) -> Intrinsics {
        Intrinsics {
            fx: self.focal_length_px,
            fy: self.focal_length_px,
            cx: (self.width as f64 - 1.0) / 2.0,
            cy: (self.height as f64 - 1.0) / 2.0,
        }
    }
}

/// The simulated camera. It owns a copy of the scene it looks at; replace it with
/// [`SimCamera::set_scene`] when the world changes (a pick, a randomize).
pub struct SimCamera {
    cfg: SimCameraConfig,
    scene: SimScene,
    base_from_camera: Isometry3<f64>,
    depth: Vec<f32>,
    frame: u64,
    last_ns: u64,
}

impl SimCamera {
    /// A camera looking at `scene`. `cfg` must have passed [`SimCameraConfig::validate`].
    pub fn new(cfg: SimCameraConfig, scene: SimScene) -> SimCamera {
        let n = cfg.width as usize * cfg.height as usize;
        SimCamera {
            base_from_camera: cfg.base_from_camera(),
            cfg,
            scene,
            depth: vec![f32::INFINITY; n],
            frame: 0,
            last_ns: 0,
        }
    }

    /// Replaces the scene (after a pick or a randomize).
    pub fn set_scene(&mut self, scene: SimScene) {
        self.scene = scene;
    }

    /// The scene being rendered.
    pub fn scene(&self) -> &SimScene {
        &self.scene
    }

    /// The camera's configuration.
    pub fn config(&self) -> &SimCameraConfig {
        &self.cfg
    }

    /// Noise-free depth (z along the optical axis, metres; +inf where nothing is hit) of the last
    /// render, row-major.
    pub fn depth(&self) -> &[f32] {
        &self.depth
    }

    /// Renders the noise-free depth image into [`SimCamera::depth`].
    pub fn render_depth(&mut self) {
        self.depth.fill(f32::INFINITY);
        let camera_from_base = self.base_from_camera.inverse();
        let k = self.cfg.intrinsics();
        let (w, h) = (self.cfg.width as i64, self.cfg.height as i64);
        let near = (self.cfg.min_range_mm * 1e-3 * 0.5).max(1e-3);
        let depth = &mut self.depth;
        let mut raster = |tri: [Point3<f64>; 3]| {
            let c = tri.map(|p| camera_from_base * p);
            if c.iter().any(|p| p.z < near) {
                return;
            }
            let s = c.map(|p| (k.fx * p.x / p.z + k.cx, k.fy * p.y / p.z + k.cy, 1.0 / p.z));
            let area =
                (s[1].0 - s[0].0) * (s[2].1 - s[0].1) - (s[1].1 - s[0].1) * (s[2].0 - s[0].0);
            if area.abs() < 1e-12 {
                return;
            }
            let u0 = s
                .iter()
                .map(|p| p.0)
                .fold(f64::MAX, f64::min)
                .ceil()
                .max(0.0) as i64;
            let u1 = s
                .iter()
                .map(|p| p.0)
                .fold(f64::MIN, f64::max)
                .floor()
                .min((w - 1) as f64) as i64;
            let v0 = s
                .iter()
                .map(|p| p.1)
                .fold(f64::MAX, f64::min)
                .ceil()
                .max(0.0) as i64;
            let v1 = s
                .iter()
                .map(|p| p.1)
                .fold(f64::MIN, f64::max)
                .floor()
                .min((h - 1) as f64) as i64;
            if u0 > u1 || v0 > v1 {
                return;
            }
            let inv_area = 1.0 / area;
            // Edge function e_i(u, v) is affine: evaluate at the row start, then step in u.
            let edge = |a: (f64, f64, f64), b: (f64, f64, f64), u: f64, v: f64| {
                (b.0 - a.0) * (v - a.1) - (b.1 - a.1) * (u - a.0)
            };
            let du = [
                -(s[2].1 - s[1].1) * inv_area,
                -(s[0].1 - s[2].1) * inv_area,
                -(s[1].1 - s[0].1) * inv_area,
            ];
            for v in v0..=v1 {
                let (uf, vf) = (u0 as f64, v as f64);
                let mut b = [
                    edge(s[1], s[2], uf, vf) * inv_area,
                    edge(s[2], s[0], uf, vf) * inv_area,
                    edge(s[0], s[1], uf, vf) * inv_area,
                ];
                let row = (v * w) as usize;
                for u in u0..=u1 {
                    if b[0] >= -1e-9 && b[1] >= -1e-9 && b[2] >= -1e-9 {
                        let invz = b[0] * s[0].2 + b[1] * s[1].2 + b[2] * s[2].2;
                        let z = (1.0 / invz) as f32;
                        let d = &mut depth[row + u as usize];
                        if z < *d {
                            *d = z;
                        }
                    }
                    b[0] += du[0];
                    b[1] += du[1];
                    b[2] += du[2];
                }
            }
        };
        for t in self.scene.static_triangles() {
            raster(t);
        }
        for (_, t) in self.scene.part_triangles() {
            raster(t);
        }
    }

    /// Turns the depth image into points with noise and dropout, writing every element of `out`.
    fn points_into(&mut self, out: &mut [PointXyz]) -> u32 {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(self.cfg.seed.wrapping_add(self.frame));
        let k = self.cfg.intrinsics();
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
        let sigma = (self.cfg.depth_noise_mm * 1e-3) as f32;
        let jump = (self.cfg.edge_jump_mm * 1e-3) as f32;
        let (zmin, zmax) = (
            (self.cfg.min_range_mm * 1e-3) as f32,
            (self.cfg.max_range_mm * 1e-3) as f32,
        );
        let r = self.base_from_camera.rotation.to_rotation_matrix();
        let r = r.matrix().cast::<f32>();
        let t = self.base_from_camera.translation.vector.cast::<f32>();
        let (fx, fy, cx, cy) = (k.fx as f32, k.fy as f32, k.cx as f32, k.cy as f32);
        let d = &self.depth;
        let mut valid = 0u32;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let z0 = d[i];
                let out_i = &mut out[i];
                if !(z0 >= zmin && z0 <= zmax) {
                    *out_i = PointXyz::NAN;
                    continue;
                }
                // A neighbour far nearer or farther (or missing) means a discontinuity.
                let near_edge = [
                    (u > 0).then(|| d[i - 1]),
                    (u + 1 < w).then(|| d[i + 1]),
                    (v > 0).then(|| d[i - w]),
                    (v + 1 < h).then(|| d[i + w]),
                ]
                .iter()
                .any(|n| n.is_none_or(|n| (n - z0).abs() > jump || n.is_nan()));
                let p_drop = if near_edge {
                    self.cfg.dropout_edge
                } else {
                    self.cfg.dropout_base
                };
                if p_drop > 0.0 && rng.random::<f64>() < p_drop {
                    *out_i = PointXyz::NAN;
                    continue;
                }
                let n: f32 = rng.sample(StandardNormal);
                let z = z0 + sigma * n;
                let pc = Vector3::new((u as f32 - cx) / fx * z, (v as f32 - cy) / fy * z, z);
                let pb = r * pc + t;
                *out_i = PointXyz {
                    x: pb.x,
                    y: pb.y,
                    z: pb.z,
                };
                valid += 1;
            }
        }
        valid
    }
}

impl Camera for SimCamera {
    fn next_frame_dims(&mut self) -> Result<(u32, u32), CameraCaptureError> {
        Ok((self.cfg.width, self.cfg.height))
    }

    fn capture(&mut self, out: &mut [PointXyz]) -> Result<FrameInfo, CameraCaptureError> {
        let need = self.cfg.width as usize * self.cfg.height as usize;
        if out.len() != need {
            return Err(CameraCaptureError::BufferSize {
                got: out.len(),
                need,
                width: self.cfg.width,
                height: self.cfg.height,
            });
        }
        // A frame's capture time is its exposure: the start of the capture.
        let capture_ns = monotonic_ns().max(self.last_ns + 1);
        self.last_ns = capture_ns;
        self.render_depth();
        let valid_points = self.points_into(out);
        self.frame += 1;
        Ok(FrameInfo {
            width: self.cfg.width,
            height: self.cfg.height,
            intrinsics: self.cfg.intrinsics(),
            base_from_camera: self.base_from_camera,
            capture_ns,
            valid_points,
            source: cloud_source::SIMULATED,
        })
    }

    fn max_points(&self) -> usize {
        self.cfg.width as usize * self.cfg.height as usize
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::part::PartModel;
    use crate::scene::{BinConfig, Layout};
    use parry3d::query::{Ray, RayCast};
    use std::sync::Arc;

    fn scene() -> SimScene {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
        let m = ["calibration-block", "l-bracket", "shaft"]
            .iter()
            .map(|n| Arc::new(PartModel::load(&dir, n).unwrap()))
            .collect();
        SimScene::generate(&BinConfig::default(), m, &[2, 2, 2], Layout::Piled, 3).unwrap()
    }

    fn small() -> SimCameraConfig {
        SimCameraConfig {
            width: 160,
            height: 128,
            focal_length_px: 175.0,
            ..Default::default()
        }
    }

    #[test]
    fn rasteriser_agrees_with_parry_ray_casting() {
        let s = scene();
        let cfg = small();
        let mut cam = SimCamera::new(cfg.clone(), s.clone());
        cam.render_depth();
        // Build the same world for parry: every triangle in the base frame.
        let tris: Vec<[Point3<f64>; 3]> = s
            .static_triangles()
            .into_iter()
            .chain(s.part_triangles().map(|t| t.1))
            .collect();
        let verts: Vec<_> = tris
            .iter()
            .flat_map(|t| t.iter().map(|p| p.cast::<f32>()))
            .collect();
        let idx: Vec<[u32; 3]> = (0..tris.len() as u32)
            .map(|i| [3 * i, 3 * i + 1, 3 * i + 2])
            .collect();
        let mesh = parry3d::shape::TriMesh::new(verts, idx).unwrap();
        let pose = cfg.base_from_camera();
        let k = cfg.intrinsics();
        let (mut checked, mut mismatched) = (0, 0);
        for v in 0..cfg.height {
            for u in 0..cfg.width {
                let dir_c = Vector3::new((u as f64 - k.cx) / k.fx, (v as f64 - k.cy) / k.fy, 1.0);
                let dir_b = pose.rotation * dir_c;
                let ray = Ray::new(
                    Point3::from(pose.translation.vector).cast::<f32>(),
                    dir_b.cast::<f32>(),
                );
                let hit = mesh.cast_local_ray(&ray, 10.0, true).map(|toi| toi as f64);
                let z_ray = hit.unwrap_or(f64::INFINITY); // toi is in units of dir, whose z component is 1
                let z_r = cam.depth()[(v * cfg.width + u) as usize] as f64;
                checked += 1;
                let agree =
                    (z_ray.is_infinite() && z_r.is_infinite()) || (z_ray - z_r).abs() < 1e-4;
                if !agree {
                    mismatched += 1;
                }
            }
        }
        // Only pixels whose centre lies exactly on a triangle edge may differ.
        assert!(
            mismatched * 200 < checked,
            "{mismatched} of {checked} pixels disagree"
        );
    }

    #[test]
    fn noise_and_dropout_behave_like_the_model() {
        let s = scene();
        let mut cfg = small();
        cfg.depth_noise_mm = 0.5;
        let mut cam = SimCamera::new(cfg.clone(), s);
        let mut out = vec![PointXyz::NAN; 160 * 128];
        let info = cam.capture(&mut out).unwrap();
        assert_eq!(
            info.valid_points as usize,
            out.iter().filter(|p| p.is_valid()).count()
        );
        // Noise: the depth residual along the ray has the configured σ.
        let inv = info.base_from_camera.inverse();
        let mut res = Vec::new();
        let (mut edge_total, mut edge_dropped, mut flat_total, mut flat_dropped) = (0, 0, 0, 0);
        let d = cam.depth().to_vec();
        for (i, p) in out.iter().enumerate() {
            let z0 = d[i];
            if !z0.is_finite() {
                continue;
            }
            let (u, v) = (i % 160, i / 160);
            let edge = u == 0
                || v == 0
                || u == 159
                || v == 127
                || [d[i - 1], d[i + 1], d[i - 160], d[i + 160]]
                    .iter()
                    .any(|n| (n - z0).abs() > 0.003 || !n.is_finite());
            if edge {
                edge_total += 1
            } else {
                flat_total += 1
            }
            if !p.is_valid() {
                if edge {
                    edge_dropped += 1
                } else {
                    flat_dropped += 1
                }
                continue;
            }
            let pc = inv * Point3::new(p.x as f64, p.y as f64, p.z as f64);
            res.push(pc.z - z0 as f64);
        }
        let n = res.len() as f64;
        let mean = res.iter().sum::<f64>() / n;
        let sd = (res.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt();
        assert!((sd - 0.0005).abs() < 0.00005, "σ = {sd}");
        assert!(mean.abs() < 0.00005);
        let edge_rate = edge_dropped as f64 / edge_total as f64;
        let flat_rate = flat_dropped as f64 / flat_total as f64;
        assert!(
            edge_rate > 0.3 && flat_rate < 0.01,
            "edge {edge_rate} flat {flat_rate}"
        );
    }

    #[test]
    fn points_lie_on_the_true_surfaces() {
        let s = scene();
        let mut cfg = small();
        cfg.depth_noise_mm = 0.0;
        cfg.dropout_base = 0.0;
        cfg.dropout_edge = 0.0;
        let mut cam = SimCamera::new(cfg, s.clone());
        let mut out = vec![PointXyz::NAN; 160 * 128];
        cam.capture(&mut out).unwrap();
        // Floor points have z = 0, all points are inside the bin's outer box.
        let floor = out
            .iter()
            .filter(|p| p.is_valid() && p.z.abs() < 1e-5)
            .count();
        assert!(floor > 1000, "{floor}");
        assert!(
            out.iter()
                .filter(|p| p.is_valid())
                .all(|p| p.x.abs() < 0.3 && p.y.abs() < 0.25 && p.z > -0.011 && p.z < 0.16)
        );
        // Outside the bin there is nothing (NaN).
        assert!(!out[0].is_valid());
    }

    #[test]
    fn same_seed_same_frame() {
        let s = scene();
        let mut a = SimCamera::new(small(), s.clone());
        let mut b = SimCamera::new(small(), s);
        let mut fa = vec![PointXyz::NAN; 160 * 128];
        let mut fb = fa.clone();
        a.capture(&mut fa).unwrap();
        b.capture(&mut fb).unwrap();
        assert!(
            fa.iter()
                .zip(&fb)
                .all(|(p, q)| (p.is_valid() == q.is_valid()) && (!p.is_valid() || p == q))
        );
    }
}
