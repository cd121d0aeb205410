//! The simulated depth camera, with two independent sensor models.
//!
//! A pinhole camera renders the simulated bin with a z-buffer rasteriser (one pass over the
//! triangles, depth interpolated as 1/z, which is affine in screen space), then a sensor model
//! turns each pixel into a point (or NaN for no return):
//!
//! - **`structured-light`** (the default): Gaussian depth noise of constant σ along the viewing
//!   ray, and dropout that is much more likely next to depth discontinuities (where structured
//!   light loses the pattern). These are the error sources the paper lists in §4.2.
//! - **`active-stereo`** ([`StereoModel`]): an independent model of a projected-texture stereo
//!   camera such as the paper's Ensenso: depth noise growing with range², lateral jitter, mixed
//!   ("flying") pixels interpolated between foreground and background across depth jumps,
//!   dropout rising with the incidence angle, and small specular holes on faces that nearly face
//!   the camera. Each term is documented at its field with the sensor behaviour it stands for.
//!
//! The matcher, gate and planner are measured on both (`cellbench match --noise-model …`), so
//! nothing is tuned to the quirks of one renderer.

use crate::camera::{Camera, CameraCaptureError, Frame, FrameInfo, FrameWriter};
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
    /// Which sensor model turns the rendered depth into points.
    #[serde(default)]
    pub noise_model: NoiseModel,
    /// Settings of the `active-stereo` model (`[camera.stereo]`); ignored by the other model.
    #[serde(default)]
    pub stereo: StereoModel,
    /// The camera's own mixed-pixel filter, as stereo camera SDKs offer one
    /// ([`crate::cloud_filter`]): a point inside a depth jump that runs within this angle of its
    /// viewing ray is returned as no-return. 0 = off.
    #[serde(default)]
    pub mixed_pixel_filter_deg: f64,
}

/// The sensor model of the simulated camera (`camera.noise-model`).
#[derive(Debug, Clone, Copy, Default, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum NoiseModel {
    /// Constant Gaussian depth noise, dropout at depth discontinuities (§4.2's error sources).
    #[default]
    StructuredLight,
    /// A projected-texture stereo camera ([`StereoModel`]).
    ActiveStereo,
}

impl NoiseModel {
    /// The config spelling.
    pub fn name(self) -> &'static str {
        match self {
            NoiseModel::StructuredLight => "structured-light",
            NoiseModel::ActiveStereo => "active-stereo",
        }
    }
}

/// The `active-stereo` sensor model (`[camera.stereo]`). Each term stands for a behaviour of
/// real stereo / structured-light cameras; the defaults are of the order of an industrial
/// projected-texture stereo camera at about 1 m (e.g. the Ensenso of the paper).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct StereoModel {
    /// 1-σ depth noise at 1 m range, mm; it grows with range²: triangulation gives
    /// σ_z = z² σ_d / (f b) for a disparity error σ_d, focal length f and baseline b.
    #[serde(default = "d_st_noise")]
    pub depth_noise_mm_at_1m: f64,
    /// 1-σ lateral jitter of where a point is placed in the image, pixels: the sub-pixel
    /// correlation peak is found with an error in both image directions, not only in depth.
    #[serde(default = "d_st_jitter")]
    pub lateral_jitter_px: f64,
    /// Probability that a pixel whose correlation window straddles a depth jump returns a
    /// depth interpolated between foreground and background ("mixed" or "flying" pixels: the
    /// window sees both surfaces and the matcher settles in between) instead of either surface.
    #[serde(default = "d_st_mixed")]
    pub mixed_pixel_probability: f64,
    /// Half size of the correlation window, pixels: a depth jump within it makes a mixed pixel.
    #[serde(default = "d_st_window")]
    pub window_half_px: u32,
    /// Probability that a pixel at a depth jump returns nothing (the other outcome at a jump;
    /// it cannot exceed 1 − mixed-pixel-probability).
    #[serde(default = "d_st_edge_drop")]
    pub dropout_jump: f64,
    /// Incidence angle (surface normal vs viewing ray) where dropout starts to rise, degrees:
    /// at grazing incidence the projected texture is stretched and little light comes back,
    /// so the stereo match fails more and more often.
    #[serde(default = "d_st_graze0")]
    pub grazing_start_deg: f64,
    /// Incidence angle at which nothing is returned any more, degrees.
    #[serde(default = "d_st_graze1")]
    pub grazing_end_deg: f64,
    /// Faces within this angle of facing the camera can get specular holes, degrees: a shiny
    /// face that mirrors the projector into the cameras saturates them, and the pattern is lost.
    #[serde(default = "d_st_spec_angle")]
    pub specular_angle_deg: f64,
    /// Holes per such pixel (the seed rate of the holes).
    #[serde(default = "d_st_spec_rate")]
    pub specular_hole_rate: f64,
    /// Largest radius of a specular hole, pixels (radii are uniform in [1, this]).
    #[serde(default = "d_st_spec_r")]
    pub specular_hole_radius_px: f64,
}
fn d_st_noise() -> f64 {
    0.35
}
fn d_st_jitter() -> f64 {
    0.3
}
fn d_st_mixed() -> f64 {
    0.6
}
fn d_st_window() -> u32 {
    1
}
fn d_st_edge_drop() -> f64 {
    0.2
}
fn d_st_graze0() -> f64 {
    60.0
}
fn d_st_graze1() -> f64 {
    82.0
}
fn d_st_spec_angle() -> f64 {
    6.0
}
fn d_st_spec_rate() -> f64 {
    0.0015
}
fn d_st_spec_r() -> f64 {
    4.0
}

impl Default for StereoModel {
    fn default() -> Self {
        toml::from_str("").unwrap_or_else(|_| unreachable!("all fields default"))
    }
}

impl StereoModel {
    fn validate(&self) -> Result<(), crate::ParamError> {
        use crate::check_range as r;
        r(
            "camera.stereo.depth-noise-mm-at-1m",
            self.depth_noise_mm_at_1m,
            0.0,
            50.0,
        )?;
        r(
            "camera.stereo.lateral-jitter-px",
            self.lateral_jitter_px,
            0.0,
            5.0,
        )?;
        r(
            "camera.stereo.mixed-pixel-probability",
            self.mixed_pixel_probability,
            0.0,
            1.0,
        )?;
        r(
            "camera.stereo.window-half-px",
            self.window_half_px as f64,
            1.0,
            8.0,
        )?;
        r(
            "camera.stereo.dropout-jump",
            self.dropout_jump,
            0.0,
            1.0 - self.mixed_pixel_probability,
        )?;
        r(
            "camera.stereo.grazing-start-deg",
            self.grazing_start_deg,
            0.0,
            90.0,
        )?;
        r(
            "camera.stereo.grazing-end-deg",
            self.grazing_end_deg,
            self.grazing_start_deg,
            90.0,
        )?;
        r(
            "camera.stereo.specular-angle-deg",
            self.specular_angle_deg,
            0.0,
            45.0,
        )?;
        r(
            "camera.stereo.specular-hole-rate",
            self.specular_hole_rate,
            0.0,
            0.1,
        )?;
        r(
            "camera.stereo.specular-hole-radius-px",
            self.specular_hole_radius_px,
            1.0,
            50.0,
        )?;
        Ok(())
    }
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
            "camera.mixed-pixel-filter-deg",
            self.mixed_pixel_filter_deg,
            0.0,
            30.0,
        )?;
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
        self.stereo.validate()?;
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
    /// Per pixel, the triangle that won the z-test (index into `normals`), for the sensor
    /// models that depend on the incidence angle; `u32::MAX` where nothing was hit.
    triangle: Vec<u32>,
    /// Unit normal of every rasterised triangle, camera frame.
    normals: Vec<Vector3<f32>>,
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
            triangle: Vec::new(),
            normals: Vec::new(),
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
        // Only the active-stereo model needs to know which surface a pixel sees.
        let track = self.cfg.noise_model == NoiseModel::ActiveStereo;
        self.normals.clear();
        if track {
            self.triangle.clear();
            self.triangle.resize(self.depth.len(), u32::MAX);
        }
        let camera_from_base = self.base_from_camera.inverse();
        let k = self.cfg.intrinsics();
        let (w, h) = (self.cfg.width as i64, self.cfg.height as i64);
        let near = (self.cfg.min_range_mm * 1e-3 * 0.5).max(1e-3);
        let depth = &mut self.depth;
        let triangle = &mut self.triangle;
        let normals = &mut self.normals;
        let mut raster = |tri: [Point3<f64>; 3]| {
            let c = tri.map(|p| camera_from_base * p);
            let id = normals.len() as u32;
            if track {
                let n = (c[1] - c[0]).cross(&(c[2] - c[0]));
                normals.push(n.try_normalize(1e-30).unwrap_or_else(Vector3::z).cast());
            }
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
                            if track {
                                triangle[row + u as usize] = id;
                            }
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

    /// Turns the depth image into points with the configured sensor model, writing every element
    /// of `out`; returns the number of valid points.
    fn points_into(&mut self, out: &mut FrameWriter<'_>) -> u32 {
        match self.cfg.noise_model {
            NoiseModel::StructuredLight => self.structured_light(out),
            NoiseModel::ActiveStereo => self.active_stereo(out),
        }
    }

    /// The `structured-light` model: constant Gaussian depth noise, dropout at discontinuities.
    fn structured_light(&mut self, out: &mut FrameWriter<'_>) -> u32 {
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
                let p = 'pixel: {
                    if !(z0 >= zmin && z0 <= zmax) {
                        break 'pixel None;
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
                        break 'pixel None;
                    }
                    let n: f32 = rng.sample(StandardNormal);
                    let z = z0 + sigma * n;
                    let pc = Vector3::new((u as f32 - cx) / fx * z, (v as f32 - cy) / fy * z, z);
                    Some(to_base(&r, &t, pc))
                };
                valid += u32::from(p.is_some());
                out.push(p.unwrap_or(PointXyz::NAN));
            }
        }
        valid
    }

    /// The `active-stereo` model ([`StereoModel`]).
    fn active_stereo(&mut self, out: &mut FrameWriter<'_>) -> u32 {
        let st = &self.cfg.stereo;
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(self.cfg.seed.wrapping_add(self.frame));
        let k = self.cfg.intrinsics();
        let (w, h) = (self.cfg.width as usize, self.cfg.height as usize);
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
        // cos of the incidence angle of pixel i (0 where nothing was hit).
        let incidence_cos = |i: usize| -> f32 {
            let Some(n) = self.normals.get(self.triangle[i] as usize) else {
                return 0.0;
            };
            let (u, v) = ((i % w) as f32, (i / w) as f32);
            let ray = Vector3::new((u - cx) / fx, (v - cy) / fy, 1.0);
            (n.dot(&ray) / ray.norm()).abs()
        };
        // Specular holes: seeds on near-facing pixels, each a disc of no return that stays on
        // the near-facing surface (a highlight does not spill onto a face turned away).
        let cos_spec = (st.specular_angle_deg.to_radians().cos()) as f32;
        let cos_spec_spill = ((st.specular_angle_deg + 4.0).min(89.0).to_radians().cos()) as f32;
        let mut holes = vec![false; w * h];
        if st.specular_hole_rate > 0.0 {
            let mut seeds = Vec::new();
            for (i, z) in d.iter().enumerate() {
                if z.is_finite()
                    && incidence_cos(i) >= cos_spec
                    && rng.random::<f64>() < st.specular_hole_rate
                {
                    seeds.push((i, rng.random_range(1.0..=st.specular_hole_radius_px)));
                }
            }
            for (i, rad) in seeds {
                let (u0, v0) = ((i % w) as i64, (i / w) as i64);
                let ri = rad.ceil() as i64;
                for dv in -ri..=ri {
                    for du in -ri..=ri {
                        let (u, v) = (u0 + du, v0 + dv);
                        if u < 0 || v < 0 || u >= w as i64 || v >= h as i64 {
                            continue;
                        }
                        if ((du * du + dv * dv) as f64) > rad * rad {
                            continue;
                        }
                        let j = v as usize * w + u as usize;
                        if incidence_cos(j) >= cos_spec_spill {
                            holes[j] = true;
                        }
                    }
                }
            }
        }
        let (c0, c1) = (
            st.grazing_start_deg.to_radians().cos() as f32,
            st.grazing_end_deg.to_radians().cos() as f32,
        );
        let win = st.window_half_px as usize;
        let sigma_1m = (st.depth_noise_mm_at_1m * 1e-3) as f32;
        let jitter = st.lateral_jitter_px as f32;
        let mut valid = 0u32;
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let z0 = d[i];
                let p = 'pixel: {
                    if !(z0 >= zmin && z0 <= zmax) || holes[i] {
                        break 'pixel None;
                    }
                    // Nearest and farthest surface in the correlation window, and whether the
                    // window straddles a jump: a second difference across the pixel (zero on any
                    // plane, however steep) larger than the jump threshold, or no surface at all.
                    let (mut lo, mut hi, mut empty) = (z0, z0, false);
                    for vv in v.saturating_sub(win)..(v + win + 1).min(h) {
                        for uu in u.saturating_sub(win)..(u + win + 1).min(w) {
                            let z = d[vv * w + uu];
                            if z.is_finite() {
                                lo = lo.min(z);
                                hi = hi.max(z);
                            } else {
                                empty = true;
                            }
                        }
                    }
                    let straddles = empty
                        || (u >= win
                            && v >= win
                            && u + win < w
                            && v + win < h
                            && [
                                (win, 0),
                                (0, win * w),
                                (win * w + win, 0),
                                (win * w - win, 0),
                            ]
                            .iter()
                            .any(|&(a, b)| {
                                let step = a + b;
                                let second = d[i + step] + d[i - step] - 2.0 * z0;
                                second.abs() > jump
                            }));
                    let mut z = z0;
                    if straddles {
                        let x: f64 = rng.random();
                        if x < st.dropout_jump
                            || (empty && x < st.dropout_jump + st.mixed_pixel_probability)
                        {
                            // Nothing behind to mix with (no return there): the pixel is lost.
                            break 'pixel None;
                        }
                        if x < st.dropout_jump + st.mixed_pixel_probability {
                            z = lo + (hi - lo) * rng.random::<f32>();
                        }
                    } else {
                        let c = incidence_cos(i);
                        let p_drop = if c >= c0 {
                            self.cfg.dropout_base
                        } else if c <= c1 {
                            1.0
                        } else {
                            let s = ((c0 - c) / (c0 - c1)) as f64;
                            self.cfg.dropout_base + (1.0 - self.cfg.dropout_base) * s * s
                        };
                        if p_drop > 0.0 && rng.random::<f64>() < p_drop {
                            break 'pixel None;
                        }
                    }
                    if !(z >= zmin && z <= zmax) {
                        break 'pixel None;
                    }
                    let n: f32 = rng.sample(StandardNormal);
                    let z = z + sigma_1m * z * z * n;
                    let (ju, jv): (f32, f32) = if jitter > 0.0 {
                        (
                            jitter * rng.sample::<f32, _>(StandardNormal),
                            jitter * rng.sample::<f32, _>(StandardNormal),
                        )
                    } else {
                        (0.0, 0.0)
                    };
                    let pc = Vector3::new(
                        (u as f32 + ju - cx) / fx * z,
                        (v as f32 + jv - cy) / fy * z,
                        z,
                    );
                    Some(to_base(&r, &t, pc))
                };
                valid += u32::from(p.is_some());
                out.push(p.unwrap_or(PointXyz::NAN));
            }
        }
        valid
    }
}

/// A camera-frame point in the base frame (`r`, `t`: base_from_camera).
#[inline]
fn to_base(r: &Matrix3<f32>, t: &Vector3<f32>, pc: Vector3<f32>) -> PointXyz {
    let pb = r * pc + t;
    PointXyz {
        x: pb.x,
        y: pb.y,
        z: pb.z,
    }
}

impl Camera for SimCamera {
    fn next_frame_dims(&mut self) -> Result<(u32, u32), CameraCaptureError> {
        Ok((self.cfg.width, self.cfg.height))
    }

    fn capture(&mut self, out: &mut [PointXyz]) -> Result<FrameInfo, CameraCaptureError> {
        self.capture_into(FrameWriter::over(out))
            .map(|(info, _)| info)
    }

    fn capture_into<'a>(
        &mut self,
        mut out: FrameWriter<'a>,
    ) -> Result<(FrameInfo, Frame<'a>), CameraCaptureError> {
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
        let valid_points = self.points_into(&mut out);
        // Both noise models write every pixel once, in order.
        let mut frame = out.finish().ok_or(CameraCaptureError::BufferSize {
            got: need,
            need,
            width: self.cfg.width,
            height: self.cfg.height,
        })?;
        self.frame += 1;
        let mut info = FrameInfo {
            width: self.cfg.width,
            height: self.cfg.height,
            intrinsics: self.cfg.intrinsics(),
            base_from_camera: self.base_from_camera,
            capture_ns,
            valid_points,
            source: cloud_source::SIMULATED,
        };
        let test = crate::cloud_filter::MixedPixelTest::new(self.cfg.mixed_pixel_filter_deg);
        if let (Some(test), Some(g)) = (test, crate::cloud_filter::FrameGeometry::of_info(&info)) {
            let dropped = crate::cloud_filter::drop_mixed_pixels(frame.points_mut(), &g, &test);
            info.valid_points = valid_points.saturating_sub(dropped as u32);
        }
        Ok((info, frame))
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

    /// An empty bin (low walls, so a low camera sees the floor) seen by a stereo camera at
    /// `pos` (mm) looking at the floor centre.
    fn stereo_view(pos: [f64; 3], parts: &[(&str, u32)]) -> (SimCamera, Vec<PointXyz>) {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
        let models = parts
            .iter()
            .map(|(n, _)| Arc::new(PartModel::load(&dir, n).unwrap()))
            .collect();
        let counts: Vec<u32> = parts.iter().map(|p| p.1).collect();
        let bin = BinConfig {
            wall_height_mm: if parts.is_empty() { 10.0 } else { 150.0 },
            ..BinConfig::default()
        };
        let s = SimScene::generate(&bin, models, &counts, Layout::Separated, 5).unwrap();
        let cfg = SimCameraConfig {
            width: 400,
            height: 320,
            focal_length_px: 440.0,
            position_mm: pos,
            noise_model: NoiseModel::ActiveStereo,
            ..Default::default()
        };
        cfg.validate().unwrap();
        let mut cam = SimCamera::new(cfg, s);
        let mut out = vec![PointXyz::NAN; 400 * 320];
        cam.capture(&mut out).unwrap();
        (cam, out)
    }

    /// Floor pixels (noise-free depth, camera frame) away from any depth jump, with the
    /// observed point (None if dropped) and the distance of the floor point from the centre.
    fn floor_pixels(cam: &SimCamera, out: &[PointXyz]) -> Vec<(f32, Option<f64>, f64)> {
        let cfg = cam.config().clone();
        let (w, h) = (cfg.width as usize, cfg.height as usize);
        let inv = cfg.base_from_camera().inverse();
        let k = cfg.intrinsics();
        let d = cam.depth();
        let mut v = Vec::new();
        for j in 2..h - 2 {
            for i in 2..w - 2 {
                let z0 = d[j * w + i];
                if !z0.is_finite() {
                    continue;
                }
                let on_floor = |i: usize, j: usize| {
                    let z = d[j * w + i] as f64;
                    let ray = Vector3::new((i as f64 - k.cx) / k.fx, (j as f64 - k.cy) / k.fy, 1.0);
                    z.is_finite() && (cfg.base_from_camera() * Point3::from(ray * z)).z.abs() < 1e-4
                };
                let flat = (j - 2..=j + 2).all(|jj| (i - 2..=i + 2).all(|ii| on_floor(ii, jj)));
                if !flat {
                    continue;
                }
                let ray = Vector3::new((i as f64 - k.cx) / k.fx, (j as f64 - k.cy) / k.fy, 1.0);
                let pb = cfg.base_from_camera() * Point3::from(ray * z0 as f64);
                let p = out[j * w + i];
                let obs = p
                    .is_valid()
                    .then(|| (inv * Point3::new(p.x as f64, p.y as f64, p.z as f64)).z);
                v.push((z0, obs, (pb.x * pb.x + pb.y * pb.y).sqrt()));
            }
        }
        v
    }

    #[test]
    fn stereo_depth_noise_grows_with_range_squared() {
        let sd = |h: f64| {
            let (cam, out) = stereo_view([0.0, 0.0, h], &[]);
            let res: Vec<f64> = floor_pixels(&cam, &out)
                .iter()
                .filter_map(|(z0, obs, _)| obs.map(|z| z - *z0 as f64))
                .collect();
            let n = res.len() as f64;
            assert!(n > 10_000.0, "{n}");
            let mean = res.iter().sum::<f64>() / n;
            (res.iter().map(|r| (r - mean).powi(2)).sum::<f64>() / n).sqrt()
        };
        let (near, far) = (sd(600.0), sd(1200.0));
        // 0.35 mm at 1 m, times range²; the range varies a little over the image.
        assert!(
            (near / (0.35e-3 * 0.36) - 1.0).abs() < 0.1,
            "σ at 0.6 m = {near}"
        );
        assert!((far / near - 4.0).abs() < 0.4, "ratio {}", far / near);
    }

    #[test]
    fn stereo_mixed_pixels_lie_between_foreground_and_background() {
        // Blocks on the floor, straight down. A point more than 3 mm (≫ the noise) off the
        // surface its pixel sees is a mixed pixel; it must lie between the nearest and farthest
        // surface of its correlation window.
        let off_surface = |model: NoiseModel| {
            let (cam, _) = stereo_view([0.0, 0.0, 900.0], &[("calibration-block", 3)]);
            let mut cfg = cam.config().clone();
            cfg.noise_model = model;
            let mut cam = SimCamera::new(cfg.clone(), cam.scene().clone());
            let mut out = vec![PointXyz::NAN; 400 * 320];
            cam.capture(&mut out).unwrap();
            let inv = cfg.base_from_camera().inverse();
            let (w, h) = (400usize, 320usize);
            let d = cam.depth();
            let mut n = 0;
            for (i, p) in out.iter().enumerate() {
                if !p.is_valid() {
                    continue;
                }
                let z = (inv * Point3::new(p.x as f64, p.y as f64, p.z as f64)).z;
                if (z - d[i] as f64).abs() < 0.003 {
                    continue;
                }
                n += 1;
                let (u, v) = (i % w, i / w);
                let (mut lo, mut hi) = (f64::MAX, f64::MIN);
                for vv in v.saturating_sub(1)..(v + 2).min(h) {
                    for uu in u.saturating_sub(1)..(u + 2).min(w) {
                        let zz = d[vv * w + uu] as f64;
                        if zz.is_finite() {
                            lo = lo.min(zz);
                            hi = hi.max(zz);
                        }
                    }
                }
                assert!(
                    z > lo - 0.002 && z < hi + 0.002,
                    "pixel {u},{v}: {z} outside [{lo}, {hi}]"
                );
            }
            n
        };
        let (stereo, structured) = (
            off_surface(NoiseModel::ActiveStereo),
            off_surface(NoiseModel::StructuredLight),
        );
        assert!(
            stereo > 100 && structured == 0,
            "points off their surface: stereo {stereo}, structured light {structured}"
        );
    }

    #[test]
    fn the_mixed_pixel_filter_drops_points_in_the_air_and_keeps_the_surfaces() {
        // Blocks on the floor seen 30° off vertical (jumps seen at an angle, as the default
        // cell sees them): (points in the air, more than 10 mm off the surface their pixel sees;
        // points on it, within 3 mm). Mixed pixels a few mm off a surface (across a crease, or
        // near one end of a jump) are not told from noise and stay.
        let count = |model: NoiseModel, filter_deg: f64| {
            let (cam, _) = stereo_view([0.0, -450.0, 780.0], &[("calibration-block", 3)]);
            let cfg = SimCameraConfig {
                noise_model: model,
                mixed_pixel_filter_deg: filter_deg,
                ..cam.config().clone()
            };
            cfg.validate().unwrap();
            let mut cam = SimCamera::new(cfg.clone(), cam.scene().clone());
            let mut out = vec![PointXyz::NAN; 400 * 320];
            let info = cam.capture(&mut out).unwrap();
            assert_eq!(
                info.valid_points as usize,
                out.iter().filter(|p| p.is_valid()).count()
            );
            let inv = cfg.base_from_camera().inverse();
            let d = cam.depth();
            let (mut off, mut on) = (0usize, 0usize);
            for (i, p) in out.iter().enumerate().filter(|(_, p)| p.is_valid()) {
                let z = (inv * Point3::new(p.x as f64, p.y as f64, p.z as f64)).z;
                let e = (z - d[i] as f64).abs();
                if e < 0.003 {
                    on += 1;
                } else if e > 0.010 {
                    off += 1;
                }
            }
            (off, on)
        };
        let (off_raw, on_raw) = count(NoiseModel::ActiveStereo, 0.0);
        let (off_filtered, on_filtered) = count(NoiseModel::ActiveStereo, 10.0);
        assert!(off_raw > 100, "the frame has mixed pixels: {off_raw}");
        assert!(
            off_filtered * 5 < off_raw,
            "most points in the air go: {off_raw} before, {off_filtered} after"
        );
        assert!(
            on_filtered * 100 > on_raw * 97,
            "the surfaces stay: {on_raw} points before, {on_filtered} after"
        );
        // Structured light has no mixed pixels: the filter takes only surfaces seen beyond 80°
        // incidence (here the bin's side walls, almost edge-on; 1.9 % of the points).
        let (_, on_sl_raw) = count(NoiseModel::StructuredLight, 0.0);
        let (_, on_sl_filtered) = count(NoiseModel::StructuredLight, 10.0);
        assert!(
            on_sl_filtered * 100 > on_sl_raw * 97,
            "structured light: {on_sl_raw} points before, {on_sl_filtered} after"
        );
    }

    #[test]
    fn stereo_dropout_rises_with_the_incidence_angle() {
        let dropped = |pos: [f64; 3]| {
            let (cam, out) = stereo_view(pos, &[]);
            let px = floor_pixels(&cam, &out);
            // The centre of the floor, where the incidence angle is about that of the axis.
            let c: Vec<_> = px.iter().filter(|p| p.2 < 0.05).collect();
            assert!(c.len() > 200, "{}", c.len());
            c.iter().filter(|p| p.1.is_none()).count() as f64 / c.len() as f64
        };
        // Straight down ~0°; from the side ~73° (between the 60° start and the 82° end).
        let (steep, grazing) = (
            dropped([0.0, -150.0, 1000.0]),
            dropped([0.0, -800.0, 245.0]),
        );
        assert!(steep < 0.02, "steep {steep}");
        assert!(grazing > 0.2 && grazing < 0.7, "grazing {grazing}");
    }

    #[test]
    fn stereo_specular_holes_are_small_clusters_on_faces_facing_the_camera() {
        let (cam, out) = stereo_view([0.0, 0.0, 1000.0], &[]);
        let w = cam.config().width as usize;
        let px = floor_pixels(&cam, &out);
        let rate = |sel: &dyn Fn(f64) -> bool| {
            let v: Vec<_> = px.iter().filter(|p| sel(p.2)).collect();
            v.iter().filter(|p| p.1.is_none()).count() as f64 / v.len() as f64
        };
        // Within ~5° of the axis the floor faces the camera; beyond ~9° it does not.
        let (facing, turned) = (rate(&|r| r < 0.08), rate(&|r| r > 0.16));
        assert!(
            facing > 0.01 && turned < 0.008,
            "facing {facing} turned {turned}"
        );
        // Holes, not scattered pixels: most dropped central pixels have a dropped neighbour.
        let d = cam.depth();
        let (mut lone, mut clustered) = (0, 0);
        for (i, p) in out.iter().enumerate() {
            let (u, v) = (i % w, i / w);
            if p.is_valid() || !d[i].is_finite() || u < 1 || v < 1 || u + 1 >= w || v + 1 >= 320 {
                continue;
            }
            let r = ((u as f64 - 200.0).powi(2) + (v as f64 - 160.0).powi(2)).sqrt();
            if r > 30.0 {
                continue;
            }
            if [i - 1, i + 1, i - w, i + w]
                .iter()
                .any(|&j| !out[j].is_valid())
            {
                clustered += 1;
            } else {
                lone += 1;
            }
        }
        assert!(clustered > 4 * lone, "clustered {clustered} lone {lone}");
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
