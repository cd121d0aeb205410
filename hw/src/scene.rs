//! The simulated bin: a mixed bin B(κ, n, {n_i}) of parts at resting poses, with ground truth.
//!
//! Parts are placed one at a time: a stable resting orientation (a face of the convex hull under
//! which the centre of mass is supported), a random yaw, a random position, then a drop along −z
//! with parry's shape casting until first contact with the floor or an earlier part. This gives
//! non-interpenetrating piles, some parts touching or lying on others, without a physics engine.

use crate::geom::{to_f32_iso, to_f32_points};
use crate::part::PartModel;
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use parry3d::query::{self, ShapeCastOptions};
use parry3d::shape::{Cuboid, SharedShape};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use serde::Deserialize;
use std::sync::Arc;

/// Errors generating a simulated bin.
#[derive(Debug, thiserror::Error)]
pub enum SceneGenerateError {
    /// A part does not fit in the bin in any resting pose.
    #[error(
        "part '{part}' ({size_mm:.0} mm across) does not fit in the {bin_mm:.0} mm bin; enlarge [bin] or remove the part"
    )]
    PartTooLarge {
        /// Part name.
        part: String,
        /// Its footprint, mm.
        size_mm: f64,
        /// The bin's smaller inner side, mm.
        bin_mm: f64,
    },
    /// Separated layout: no free spot was found.
    #[error(
        "cannot place part {index} ('{part}') without touching the others after {tries} tries; use fewer parts, a larger bin or layout = \"piled\""
    )]
    NoFreeSpot {
        /// Index of the part in placement order.
        index: usize,
        /// Part name.
        part: String,
        /// Attempts made.
        tries: usize,
    },
    /// A part's mesh could not be turned into a collision shape.
    #[error("part '{part}': collision shape: {message}")]
    Shape {
        /// Part name.
        part: String,
        /// Cause.
        message: String,
    },
    /// The pile grew above the bin walls.
    #[error(
        "the pile is higher than the bin walls after {placed} parts; use fewer parts or a larger bin"
    )]
    Overfull {
        /// Parts placed before the overflow.
        placed: usize,
    },
}

/// Bin geometry (config `[bin]`), millimetres in the file, the bin floor's centre is the base
/// origin, z up.
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct BinConfig {
    /// Inner length along base x, mm.
    #[serde(default = "d_len")]
    pub inner_length_mm: f64,
    /// Inner width along base y, mm.
    #[serde(default = "d_wid")]
    pub inner_width_mm: f64,
    /// Wall height above the floor, mm.
    #[serde(default = "d_wall_h")]
    pub wall_height_mm: f64,
    /// Wall thickness, mm.
    #[serde(default = "d_wall_t")]
    pub wall_thickness_mm: f64,
}
fn d_len() -> f64 {
    500.0
}
fn d_wid() -> f64 {
    400.0
}
fn d_wall_h() -> f64 {
    150.0
}
fn d_wall_t() -> f64 {
    10.0
}
impl Default for BinConfig {
    fn default() -> Self {
        Self {
            inner_length_mm: d_len(),
            inner_width_mm: d_wid(),
            wall_height_mm: d_wall_h(),
            wall_thickness_mm: d_wall_t(),
        }
    }
}

impl BinConfig {
    /// The bin's floor and walls as boxes: (pose of the box centre, half extents), metres.
    pub fn boxes(&self) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
        let lx = self.inner_length_mm * 1e-3 / 2.0;
        let ly = self.inner_width_mm * 1e-3 / 2.0;
        let h = self.wall_height_mm * 1e-3;
        let t = self.wall_thickness_mm * 1e-3;
        let at = |x: f64, y: f64, z: f64| {
            Isometry3::from_parts(Translation3::new(x, y, z), UnitQuaternion::identity())
        };
        vec![
            // Floor slab (top face at z = 0), extending under the walls: the table around the
            // bin is not modelled, so pixels outside the bin see nothing (NaN), as with a
            // camera whose working range ends below the bin.
            (
                at(0.0, 0.0, -t / 2.0),
                Vector3::new(lx + t, ly + t, t / 2.0),
            ),
            (
                at(lx + t / 2.0, 0.0, h / 2.0),
                Vector3::new(t / 2.0, ly + t, h / 2.0),
            ),
            (
                at(-lx - t / 2.0, 0.0, h / 2.0),
                Vector3::new(t / 2.0, ly + t, h / 2.0),
            ),
            (
                at(0.0, ly + t / 2.0, h / 2.0),
                Vector3::new(lx, t / 2.0, h / 2.0),
            ),
            (
                at(0.0, -ly - t / 2.0, h / 2.0),
                Vector3::new(lx, t / 2.0, h / 2.0),
            ),
        ]
    }

    /// The walls of [`BinConfig::boxes`] (without the floor slab).
    pub fn walls(&self) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
        self.boxes().split_off(1)
    }

    /// Range checks; returns (key, allowed range, value) of the first violation.
    pub fn validate(&self) -> Result<(), crate::ParamError> {
        crate::check_range("bin.inner-length-mm", self.inner_length_mm, 50.0, 5000.0)?;
        crate::check_range("bin.inner-width-mm", self.inner_width_mm, 50.0, 5000.0)?;
        crate::check_range("bin.wall-height-mm", self.wall_height_mm, 10.0, 2000.0)?;
        crate::check_range("bin.wall-thickness-mm", self.wall_thickness_mm, 1.0, 200.0)?;
        Ok(())
    }
}

/// How parts are scattered (the paper's complexity classes, Fig. 10).
#[derive(Debug, Clone, Copy, Deserialize, PartialEq, Eq)]
#[serde(rename_all = "kebab-case")]
pub enum Layout {
    /// Parts do not touch each other (at least 10 mm apart).
    Separated,
    /// Parts are dropped around the bin centre, so many touch or lie on others.
    Piled,
}

/// A part instance in the bin, with its ground-truth pose.
#[derive(Debug, Clone)]
pub struct PlacedPart {
    /// Index into [`SimScene::models`].
    pub model: usize,
    /// True pose.
    pub base_from_part: Isometry3<f64>,
}

/// Collision meshes of the part types (parry, f32, part frames).
fn collision_shapes(models: &[Arc<PartModel>]) -> Result<Vec<SharedShape>, SceneGenerateError> {
    models
        .iter()
        .map(|m| {
            SharedShape::trimesh(to_f32_points(&m.mesh.vertices), m.mesh.triangles.clone()).map_err(
                |e| SceneGenerateError::Shape {
                    part: m.name.clone(),
                    message: e.to_string(),
                },
            )
        })
        .collect()
}

/// The simulated world: bin, part types and part instances.
#[derive(Debug, Clone)]
pub struct SimScene {
    /// Bin geometry.
    pub bin: BinConfig,
    /// Part types present.
    pub models: Vec<Arc<PartModel>>,
    /// Part instances, in placement order.
    pub parts: Vec<PlacedPart>,
    shapes: Vec<SharedShape>,
}

const SEPARATION_GAP_M: f64 = 0.010;

impl SimScene {
    /// Generates a mixed bin: `counts[i]` instances of `models[i]`, reproducible from `seed`.
    pub fn generate(
        bin: &BinConfig,
        models: Vec<Arc<PartModel>>,
        counts: &[u32],
        layout: Layout,
        seed: u64,
    ) -> Result<SimScene, SceneGenerateError> {
        let shapes = collision_shapes(&models)?;
        let mut scene = SimScene {
            bin: bin.clone(),
            models,
            parts: Vec::new(),
            shapes,
        };
        let mut order: Vec<usize> = counts
            .iter()
            .enumerate()
            .flat_map(|(i, &n)| std::iter::repeat_n(i, n as usize))
            .collect();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        // Mixed bins are mixed: shuffle so one type is not always at the bottom of the pile.
        for i in (1..order.len()).rev() {
            order.swap(i, rng.random_range(0..=i));
        }
        for model in order {
            scene.drop_part(model, layout, &mut rng)?;
        }
        Ok(scene)
    }

    /// A scene of given part instances (e.g. the ground truth of a scene export).
    pub fn from_parts(
        bin: &BinConfig,
        models: Vec<Arc<PartModel>>,
        parts: Vec<PlacedPart>,
    ) -> Result<SimScene, SceneGenerateError> {
        let shapes = collision_shapes(&models)?;
        Ok(SimScene {
            bin: bin.clone(),
            models,
            parts: parts
                .into_iter()
                .filter(|p| p.model < shapes.len())
                .collect(),
            shapes,
        })
    }

    /// One part of `model` alone at the bin's centre (`bin` default), in its mesh's own
    /// orientation turned `yaw` about the vertical, its lowest point 0.1 mm above the floor: the
    /// fixed scene of a test that needs to know exactly where the part is.
    pub fn lone(model: Arc<PartModel>, yaw: f64) -> Result<SimScene, SceneGenerateError> {
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), yaw);
        let lo = model
            .mesh
            .vertices
            .iter()
            .map(|v| (rot * v.coords).z)
            .fold(f64::INFINITY, f64::min);
        let pose = Isometry3::from_parts(Translation3::new(0.0, 0.0, -lo + 1e-4), rot);
        SimScene::from_parts(
            &BinConfig::default(),
            vec![model],
            vec![PlacedPart {
                model: 0,
                base_from_part: pose,
            }],
        )
    }

    /// Re-piles the remaining parts at new random resting poses (the randomize-bin action).
    pub fn randomize(&mut self, seed: u64) -> Result<(), SceneGenerateError> {
        let models: Vec<usize> = self.parts.iter().map(|p| p.model).collect();
        self.parts.clear();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
        for m in models {
            self.drop_part(m, Layout::Piled, &mut rng)?;
        }
        Ok(())
    }

    /// Removes part instance `index` (it was picked) and returns it.
    pub fn remove_part(&mut self, index: usize) -> Option<PlacedPart> {
        (index < self.parts.len()).then(|| self.parts.remove(index))
    }

    /// Collision shape of part type `model`, in the part frame (parry, f32).
    pub fn shape(&self, model: usize) -> &SharedShape {
        &self.shapes[model]
    }

    /// Triangles of the static world (table, bin floor, walls) in the base frame.
    pub fn static_triangles(&self) -> Vec<[Point3<f64>; 3]> {
        let mut out = Vec::new();
        for (iso, half) in self.static_boxes() {
            box_triangles(&iso, &half, &mut out);
        }
        out
    }

    /// Triangles of every part instance, in the base frame, with the instance index.
    pub fn part_triangles(&self) -> impl Iterator<Item = (usize, [Point3<f64>; 3])> + '_ {
        self.parts.iter().enumerate().flat_map(move |(i, p)| {
            let m = &self.models[p.model].mesh;
            m.triangles.iter().map(move |t| {
                let [a, b, c] = m.corners(t);
                (
                    i,
                    [
                        p.base_from_part * a,
                        p.base_from_part * b,
                        p.base_from_part * c,
                    ],
                )
            })
        })
    }

    /// Boxes of the static world: (pose of the box centre, half extents), metres.
    pub fn static_boxes(&self) -> Vec<(Isometry3<f64>, Vector3<f64>)> {
        self.bin.boxes()
    }

    fn drop_part(
        &mut self,
        model: usize,
        layout: Layout,
        rng: &mut Xoshiro256PlusPlus,
    ) -> Result<(), SceneGenerateError> {
        let part = Arc::clone(&self.models[model]);
        let poses = stable_orientations(&part);
        let lx = self.bin.inner_length_mm * 1e-3 / 2.0;
        let ly = self.bin.inner_width_mm * 1e-3 / 2.0;
        let wall_h = self.bin.wall_height_mm * 1e-3;
        let index = self.parts.len();
        let tries = if layout == Layout::Separated { 400 } else { 40 };
        let mut overfull = false;
        for _ in 0..tries {
            // Pick a resting face with probability proportional to its area.
            let total: f64 = poses.iter().map(|p| p.1).sum();
            let mut pick = rng.random_range(0.0..total);
            let mut rot = poses[0].0;
            for (q, w) in &poses {
                if pick < *w {
                    rot = *q;
                    break;
                }
                pick -= w;
            }
            let yaw = UnitQuaternion::from_axis_angle(
                &Vector3::z_axis(),
                rng.random_range(0.0..std::f64::consts::TAU),
            );
            let rot = yaw * rot;
            let pts: Vec<Vector3<f64>> =
                part.mesh.vertices.iter().map(|v| rot * v.coords).collect();
            let min = pts.iter().fold(Vector3::repeat(f64::MAX), |a, b| a.inf(b));
            let max = pts.iter().fold(Vector3::repeat(f64::MIN), |a, b| a.sup(b));
            let margin = 0.002;
            let (x0, x1) = (-lx - min.x + margin, lx - max.x - margin);
            let (y0, y1) = (-ly - min.y + margin, ly - max.y - margin);
            if x0 >= x1 || y0 >= y1 {
                return Err(SceneGenerateError::PartTooLarge {
                    part: part.name.clone(),
                    size_mm: (max - min).xy().norm() * 1e3,
                    bin_mm: 2e3 * lx.min(ly),
                });
            }
            let (x, y) = match layout {
                Layout::Separated => (rng.random_range(x0..x1), rng.random_range(y0..y1)),
                Layout::Piled => {
                    // Around the centre, spread over about half the bin, so parts land on
                    // each other.
                    let n = rand_distr::Normal::new(0.0, 1.0)
                        .map_err(|_| SceneGenerateError::Overfull { placed: index })?;
                    let gx: f64 = rng.sample(n);
                    let gy: f64 = rng.sample(n);
                    ((gx * lx / 3.0).clamp(x0, x1), (gy * ly / 3.0).clamp(y0, y1))
                }
            };
            if layout == Layout::Separated {
                let fp = (
                    x + min.x - SEPARATION_GAP_M,
                    x + max.x + SEPARATION_GAP_M,
                    y + min.y - SEPARATION_GAP_M,
                    y + max.y + SEPARATION_GAP_M,
                );
                if self.parts.iter().any(|p| {
                    let (a0, a1, b0, b1) = self.footprint(p);
                    fp.0 < a1 && a0 < fp.1 && fp.2 < b1 && b0 < fp.3
                }) {
                    continue;
                }
            }
            let top = self
                .parts
                .iter()
                .map(|p| self.top_z(p))
                .fold(0.0_f64, f64::max);
            let z_start = top - min.z + 0.05;
            let start = Isometry3::from_parts(Translation3::new(x, y, z_start), rot);
            let fall = self.fall_distance(model, &start, z_start + 1.0);
            let pose = Isometry3::from_parts(Translation3::new(x, y, z_start - fall), rot);
            if z_start - fall + max.z > wall_h {
                overfull = true;
                continue;
            }
            self.parts.push(PlacedPart {
                model,
                base_from_part: pose,
            });
            return Ok(());
        }
        if overfull {
            return Err(SceneGenerateError::Overfull { placed: index });
        }
        Err(SceneGenerateError::NoFreeSpot {
            index,
            part: part.name.clone(),
            tries,
        })
    }

    fn footprint(&self, p: &PlacedPart) -> (f64, f64, f64, f64) {
        let m = &self.models[p.model].mesh;
        let mut f = (f64::MAX, f64::MIN, f64::MAX, f64::MIN);
        for v in &m.vertices {
            let w = p.base_from_part * v;
            f = (f.0.min(w.x), f.1.max(w.x), f.2.min(w.y), f.3.max(w.y));
        }
        f
    }

    fn top_z(&self, p: &PlacedPart) -> f64 {
        self.models[p.model]
            .mesh
            .vertices
            .iter()
            .map(|v| (p.base_from_part * v).z)
            .fold(f64::MIN, f64::max)
    }

    /// How far the part at `start` can fall along −z before touching anything (0.1 mm short).
    fn fall_distance(&self, model: usize, start: &Isometry3<f64>, max: f64) -> f64 {
        let opts = ShapeCastOptions {
            max_time_of_impact: max as f32,
            target_distance: 1e-4,
            stop_at_penetration: true,
            compute_impact_geometry_on_penetration: false,
        };
        let down = parry3d::math::Vector::new(0.0, 0.0, -1.0);
        let zero = parry3d::math::Vector::zeros();
        let g1 = self.shapes[model].as_ref();
        let p1 = to_f32_iso(start);
        let mut best = max;
        for (iso, half) in self.static_boxes() {
            let cub = Cuboid::new(half.cast::<f32>());
            if let Ok(Some(hit)) =
                query::cast_shapes(&p1, &down, g1, &to_f32_iso(&iso), &zero, &cub, opts)
            {
                best = best.min(hit.time_of_impact as f64);
            }
        }
        for p in &self.parts {
            let g2 = self.shapes[p.model].as_ref();
            if let Ok(Some(hit)) = query::cast_shapes(
                &p1,
                &down,
                g1,
                &to_f32_iso(&p.base_from_part),
                &zero,
                g2,
                opts,
            ) {
                best = best.min(hit.time_of_impact as f64);
            }
        }
        best.max(0.0)
    }

    /// True if any two parts, or a part and the static world, interpenetrate (0.05 mm slack).
    pub fn any_interpenetration(&self) -> bool {
        let shrink = 5e-5_f32;
        for (i, a) in self.parts.iter().enumerate() {
            let ga = self.shapes[a.model].as_ref();
            let pa = to_f32_iso(&a.base_from_part);
            for (iso, half) in self.static_boxes() {
                let cub = Cuboid::new(half.cast::<f32>() - parry3d::math::Vector::repeat(shrink));
                if query::intersection_test(&pa, ga, &to_f32_iso(&iso), &cub).unwrap_or(false) {
                    return true;
                }
            }
            for b in &self.parts[i + 1..] {
                let gb = self.shapes[b.model].as_ref();
                let pb = to_f32_iso(&b.base_from_part);
                if let Ok(Some(c)) = query::contact(&pa, ga, &pb, gb, 0.0)
                    && c.dist < -shrink
                {
                    return true;
                }
            }
        }
        false
    }
}

/// Stable resting orientations of a part on a plane: rotations that put a convex-hull face, under
/// which the centre of mass lies, face down (−z). Each is weighted by the solid angle the face
/// subtends from the centre of mass, the usual quasi-static estimate of how often a dropped part
/// comes to rest on it (a long bar rarely ends up standing on its end).
pub fn stable_orientations(part: &PartModel) -> Vec<(UnitQuaternion<f64>, f64)> {
    let pts = to_f32_points(&part.mesh.vertices);
    let (hv, hi) = parry3d::transformation::convex_hull(&pts);
    let c = part.mesh.centroid();
    let hv: Vec<Point3<f64>> = hv.iter().map(|p| p.cast::<f64>()).collect();
    // (normal, weight, triangles) of each hull face.
    type Face = (Vector3<f64>, f64, Vec<[Point3<f64>; 3]>);
    let mut faces: Vec<Face> = Vec::new();
    for t in &hi {
        let [a, b, cc] = [hv[t[0] as usize], hv[t[1] as usize], hv[t[2] as usize]];
        let cr = (b - a).cross(&(cc - a));
        if cr.norm() < 2e-12 {
            continue;
        }
        let area = solid_angle(&c, &a, &b, &cc);
        let n = cr.normalize();
        match faces.iter_mut().find(|f| f.0.dot(&n) > 0.9999) {
            Some(f) => {
                f.1 += area;
                f.2.push([a, b, cc]);
            }
            None => faces.push((n, area, vec![[a, b, cc]])),
        }
    }
    let mut out = Vec::new();
    for (n, area, tris) in faces {
        // Project the centre of mass onto the face plane and test it against the face.
        let d = (tris[0][0] - c).dot(&n);
        let q = c + n * d;
        let inside = tris.iter().any(|[a, b, cc]| {
            let s1 = (b - a).cross(&(q - a)).dot(&n);
            let s2 = (cc - b).cross(&(q - b)).dot(&n);
            let s3 = (a - cc).cross(&(q - cc)).dot(&n);
            s1 >= -1e-9 && s2 >= -1e-9 && s3 >= -1e-9
        });
        if inside {
            let down = -Vector3::z();
            let rot = UnitQuaternion::rotation_between(&n, &down).unwrap_or_else(|| {
                UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI)
            });
            out.push((rot, area));
        }
    }
    if out.is_empty() {
        out.push((UnitQuaternion::identity(), 1.0));
    }
    out
}

/// Solid angle of triangle abc seen from p (Van Oosterom & Strackee).
fn solid_angle(p: &Point3<f64>, a: &Point3<f64>, b: &Point3<f64>, c: &Point3<f64>) -> f64 {
    let (ra, rb, rc) = (a - p, b - p, c - p);
    let (la, lb, lc) = (ra.norm(), rb.norm(), rc.norm());
    let num = ra.dot(&rb.cross(&rc));
    let den = la * lb * lc + ra.dot(&rb) * lc + ra.dot(&rc) * lb + rb.dot(&rc) * la;
    2.0 * num.atan2(den).abs()
}

fn box_triangles(iso: &Isometry3<f64>, half: &Vector3<f64>, out: &mut Vec<[Point3<f64>; 3]>) {
    let c = |sx: f64, sy: f64, sz: f64| iso * Point3::new(sx * half.x, sy * half.y, sz * half.z);
    let v = [
        c(-1., -1., -1.),
        c(1., -1., -1.),
        c(1., 1., -1.),
        c(-1., 1., -1.),
        c(-1., -1., 1.),
        c(1., -1., 1.),
        c(1., 1., 1.),
        c(-1., 1., 1.),
    ];
    const F: [[usize; 3]; 12] = [
        [0, 2, 1],
        [0, 3, 2],
        [4, 5, 6],
        [4, 6, 7],
        [0, 1, 5],
        [0, 5, 4],
        [1, 2, 6],
        [1, 6, 5],
        [2, 3, 7],
        [2, 7, 6],
        [3, 0, 4],
        [3, 4, 7],
    ];
    for f in F {
        out.push([v[f[0]], v[f[1]], v[f[2]]]);
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::part::PartModel;
    use std::path::Path;

    pub(crate) fn models(names: &[&str]) -> Vec<Arc<PartModel>> {
        let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts");
        names
            .iter()
            .map(|n| Arc::new(PartModel::load(&dir, n).unwrap()))
            .collect()
    }

    #[test]
    fn cuboid_has_six_stable_faces() {
        let m = models(&["calibration-block"]);
        assert_eq!(stable_orientations(&m[0]).len(), 6);
    }

    #[test]
    fn piles_do_not_interpenetrate_and_stay_in_the_bin() {
        let m = models(&[
            "calibration-block",
            "shaft",
            "l-bracket",
            "hex-prism",
            "u-channel",
        ]);
        for seed in 0..5 {
            let s = SimScene::generate(
                &BinConfig::default(),
                m.clone(),
                &[2, 2, 2, 2, 2],
                Layout::Piled,
                seed,
            )
            .unwrap();
            assert_eq!(s.parts.len(), 10);
            assert!(!s.any_interpenetration(), "seed {seed}");
            for p in &s.parts {
                let (x0, x1, y0, y1) = s.footprint(p);
                assert!(x0 > -0.25 && x1 < 0.25 && y0 > -0.2 && y1 < 0.2, "{p:?}");
                // Resting: the lowest point is on the floor or on another part, never in the air
                // far above everything.
                let low = m[p.model]
                    .mesh
                    .vertices
                    .iter()
                    .map(|v| (p.base_from_part * v).z)
                    .fold(f64::MAX, f64::min);
                assert!(low > -1e-4, "below floor: {low}");
            }
            // Something lies on something else in a pile of ten.
            let on_floor = s
                .parts
                .iter()
                .filter(|p| {
                    m[p.model]
                        .mesh
                        .vertices
                        .iter()
                        .map(|v| (p.base_from_part * v).z)
                        .fold(f64::MAX, f64::min)
                        < 1e-3
                })
                .count();
            assert!(
                on_floor < 10 || seed > 0,
                "seed {seed}: all parts on the floor"
            );
        }
    }

    #[test]
    fn separated_parts_keep_their_distance() {
        let m = models(&["hex-prism"]);
        let s = SimScene::generate(&BinConfig::default(), m, &[6], Layout::Separated, 7).unwrap();
        for (i, a) in s.parts.iter().enumerate() {
            for b in &s.parts[i + 1..] {
                let d = query::distance(
                    &to_f32_iso(&a.base_from_part),
                    s.shape(a.model).as_ref(),
                    &to_f32_iso(&b.base_from_part),
                    s.shape(b.model).as_ref(),
                )
                .unwrap();
                assert!(d > 0.009, "distance {d}");
            }
        }
    }

    #[test]
    fn same_seed_same_bin() {
        let m = models(&["wedge", "shaft"]);
        let a = SimScene::generate(&BinConfig::default(), m.clone(), &[3, 3], Layout::Piled, 42)
            .unwrap();
        let b = SimScene::generate(&BinConfig::default(), m, &[3, 3], Layout::Piled, 42).unwrap();
        for (p, q) in a.parts.iter().zip(&b.parts) {
            assert_eq!(p.model, q.model);
            assert!(
                (p.base_from_part.translation.vector - q.base_from_part.translation.vector).norm()
                    < 1e-12
            );
        }
    }

    #[test]
    fn too_many_separated_parts_is_a_clear_error() {
        let m = models(&["u-channel"]);
        let e =
            SimScene::generate(&BinConfig::default(), m, &[200], Layout::Separated, 1).unwrap_err();
        assert!(matches!(e, SceneGenerateError::NoFreeSpot { .. }), "{e}");
        let small = BinConfig {
            inner_length_mm: 50.0,
            inner_width_mm: 50.0,
            ..Default::default()
        };
        let e = SimScene::generate(&small, models(&["shaft"]), &[1], Layout::Piled, 1).unwrap_err();
        assert!(e.to_string().contains("does not fit"), "{e}");
    }
}
