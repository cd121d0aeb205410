//! Docking the model along scene edges and scoring postures (§4.1 step 4), then refinement.
//!
//! For a scene edge and a model edge with the same convexity and a matching angle between face
//! normals, the model is rotated so its two face normals meet the scene's (both assignments),
//! its edge is put on the scene edge's line, and a line search over the translation s along the
//! edge minimises ρ: the mean distance from the visible model points Q_f to their nearest scene
//! point (kiddo KD-tree). Visibility: back-facing model points, points hidden by the model itself
//! (ray cast against its mesh) and points hidden by other objects (the organised cloud sees
//! something nearer along that pixel's ray) are filtered out; their share is the filtered
//! fraction of §4.2.

use crate::boundary::BoundaryEdge;
use crate::features::{CloudView, SceneEdge};
use crate::model::{Model, ModelEdge, SilhouetteEdge};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};
use parry3d::query::{Ray, RayCast};
use shared_types::Intrinsics;

/// The scene as the scorer needs it.
pub struct ScoreScene<'a> {
    /// The cloud.
    pub view: CloudView<'a>,
    /// KD-tree over (a subsample of) the valid scene points.
    pub tree: ImmutableKdTree<f32, 3>,
    /// Tree points.
    pub tree_points: Vec<[f32; 3]>,
    /// Normal at each tree point (zero if undefined).
    pub tree_normals: Vec<Vector3<f64>>,
    /// Index of each tree point in the feature image (the cloud, or its subsample).
    pub tree_feature: Vec<u32>,
    /// Maps base to camera coordinates.
    pub camera_from_base: Isometry3<f64>,
    /// Intrinsics, for the occlusion test in organised clouds.
    pub intrinsics: Option<Intrinsics>,
}

/// Result of scoring one posture.
#[derive(Debug, Clone, Copy)]
pub struct Score {
    /// ρ over visible points (distances truncated at the cutoff), metres.
    pub rho: f64,
    /// Fraction of model points filtered out.
    pub filtered: f64,
    /// Visible points used.
    pub visible: usize,
    /// Where every model point of the subset went.
    pub census: Census,
}

/// Where the model points of one scored posture went.
#[derive(Debug, Clone, Copy, Default, PartialEq)]
pub struct Census {
    /// Facing away from the camera.
    pub back_facing: usize,
    /// Seen nearly edge-on (filtered out of ρ).
    pub grazing: usize,
    /// Of those, hidden less than `ScoreParams::occluder_min_m` behind an observed surface.
    pub grazing_shallow: usize,
    /// Of those, where the camera saw farther than the point.
    pub grazing_through: usize,
    /// Hidden by the model itself.
    pub self_hidden: usize,
    /// Hidden by something nearer in the scene.
    pub hidden: usize,
    /// Of those, hidden less than `ScoreParams::occluder_min_m` behind the observed surface: the
    /// model would sit inside whatever the camera saw there.
    pub hidden_shallow: usize,
    /// The camera saw farther than the point (free space where the model claims surface).
    pub seen_through: usize,
    /// At the observed depth (or no return / unorganised), scored by distance.
    pub consistent: usize,
    /// Of those, within `ScoreParams::support_m` of the scene.
    pub supported: usize,
}

impl ScoreScene<'_> {
    /// Distance and tree index of the nearest scene point.
    pub fn nearest(&self, p: &Point3<f64>) -> (f64, usize) {
        let q = [p.x as f32, p.y as f32, p.z as f32];
        let r = self
            .tree
            .query(&q)
            .nearest_one::<SquaredEuclidean<f32>>()
            .execute();
        ((r.distance as f64).sqrt(), r.item as usize)
    }

    /// What the organised cloud saw along the pixel ray through `p`.
    fn sight(&self, p: &Point3<f64>, tol: f64) -> Sight {
        self.sight_gap(p, tol).0
    }

    /// [`Self::sight`] and how far behind the observed surface the point lies, metres (0 unless
    /// hidden).
    fn sight_gap(&self, p: &Point3<f64>, tol: f64) -> (Sight, f64) {
        let Some(k) = self.intrinsics.filter(|k| k.fx > 0.0) else {
            return (Sight::Unknown, 0.0);
        };
        if !self.view.organised() {
            return (Sight::Unknown, 0.0);
        }
        let pc = self.camera_from_base * p;
        if pc.z <= 0.0 {
            return (Sight::Hidden, f64::INFINITY);
        }
        let u = (k.fx * pc.x / pc.z + k.cx).round();
        let v = (k.fy * pc.y / pc.z + k.cy).round();
        if u < 0.0 || v < 0.0 || u >= self.view.width as f64 || v >= self.view.height as f64 {
            return (Sight::Hidden, f64::INFINITY); // outside the image: not seen
        }
        let q = self.view.points[v as usize * self.view.width + u as usize];
        if !q.is_valid() {
            return (Sight::Unknown, 0.0);
        }
        let qc = self.camera_from_base * Point3::new(q.x as f64, q.y as f64, q.z as f64);
        if qc.z < pc.z - tol {
            (Sight::Hidden, pc.z - qc.z)
        } else if qc.z > pc.z + tol {
            (Sight::SeenThrough, 0.0)
        } else {
            (Sight::Consistent, 0.0)
        }
    }

    fn occluded_by_scene(&self, p: &Point3<f64>, tol: f64) -> bool {
        self.sight(p, tol) == Sight::Hidden
    }
}

/// What the camera saw along a model point's pixel ray.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sight {
    /// Something nearer hides the point (occlusion by another object): filtered out.
    Hidden,
    /// The camera saw farther than the point: the model claims a surface where there is none.
    SeenThrough,
    /// The observed surface is at the point.
    Consistent,
    /// No return at that pixel, or an unorganised cloud.
    Unknown,
}

/// Scoring settings.
#[derive(Debug, Clone, Copy)]
pub struct ScoreParams {
    /// Nearest-neighbour distances are truncated here, so one outlier cannot dominate, metres.
    pub cutoff_m: f64,
    /// A model point is hidden by the scene if the scene is this much nearer, metres.
    pub occlusion_tolerance_m: f64,
    /// Test self-occlusion by ray casting (exact, slower).
    pub self_occlusion: bool,
    /// Thinnest occluder expected (the thinnest wall of any part), metres: a model point hidden
    /// by less than this would lie inside the occluding object.
    pub occluder_min_m: f64,
    /// A consistent point this close to the scene supports the posture, metres.
    pub support_m: f64,
    /// A model point whose surface the camera sees at a cosine of incidence below this counts as
    /// not visible (filtered): depth cameras return little, and that little unreliable, from
    /// surfaces seen nearly edge-on (the side walls of a part under an overhead camera).
    pub min_incidence_cos: f64,
}

/// What became of one model point in a posture.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum PointFate {
    /// Facing away from the camera: filtered out.
    BackFacing,
    /// Seen nearly edge-on (below `ScoreParams::min_incidence_cos`): filtered out of ρ, but what
    /// the camera saw along its ray is kept as evidence: hidden behind an observed surface by
    /// this much (metres), or the camera saw through it.
    Grazing {
        /// Hidden behind the observed surface by this much, metres.
        hidden_gap: Option<f64>,
        /// The camera saw farther than the point.
        seen_through: bool,
    },
    /// Hidden by the model itself: filtered out.
    SelfHidden,
    /// Hidden by something nearer in the scene, this far behind it (metres): filtered out.
    Hidden(f64),
    /// The camera saw farther than the point: free space where the model claims surface.
    SeenThrough,
    /// Seen (at the observed depth, or no return / unorganised), this far from the nearest scene
    /// point (metres) and that point's tree index.
    Seen(f64, usize),
}

/// Classifies model point `i` of `model` in `pose`; `cam_model` is the camera centre in the part
/// frame.
pub fn point_fate(
    scene: &ScoreScene,
    model: &Model,
    pose: &Isometry3<f64>,
    cam_model: &Point3<f64>,
    i: usize,
    prm: &ScoreParams,
) -> PointFate {
    let q = model.points[i];
    let to_cam = cam_model - q;
    let facing = model.normals[i].dot(&to_cam);
    if facing <= 0.02 * to_cam.norm() {
        return PointFate::BackFacing;
    }
    if prm.self_occlusion {
        let dist = to_cam.norm();
        let dir = to_cam / dist;
        let origin = q + dir * 1e-4;
        let ray = Ray::new(origin.cast::<f32>(), dir.cast::<f32>());
        if model.mesh.cast_local_ray(&ray, dist as f32, true).is_some() {
            return PointFate::SelfHidden;
        }
    }
    let p = pose * q;
    let sight = scene.sight_gap(&p, prm.occlusion_tolerance_m);
    if facing <= prm.min_incidence_cos * to_cam.norm() {
        return PointFate::Grazing {
            hidden_gap: (sight.0 == Sight::Hidden).then_some(sight.1),
            seen_through: sight.0 == Sight::SeenThrough,
        };
    }
    match sight {
        (Sight::Hidden, gap) => PointFate::Hidden(gap),
        (Sight::SeenThrough, _) => PointFate::SeenThrough,
        (Sight::Consistent | Sight::Unknown, _) => {
            let (d, k) = scene.nearest(&p);
            PointFate::Seen(d, k)
        }
    }
}

/// The camera centre in the part frame of `pose`.
pub fn camera_in_part(scene: &ScoreScene, pose: &Isometry3<f64>) -> Point3<f64> {
    pose.inverse() * (scene.camera_from_base.inverse() * Point3::origin())
}

/// Scores `pose` with the model points `subset` (indices into `model.points`).
pub fn score(
    scene: &ScoreScene,
    model: &Model,
    pose: &Isometry3<f64>,
    subset: &[usize],
    prm: &ScoreParams,
) -> Score {
    let cam_model = camera_in_part(scene, pose);
    let mut sum = 0.0;
    let mut visible = 0usize;
    let mut c = Census::default();
    for &i in subset {
        match point_fate(scene, model, pose, &cam_model, i, prm) {
            PointFate::BackFacing => c.back_facing += 1,
            PointFate::Grazing {
                hidden_gap,
                seen_through,
            } => {
                c.grazing += 1;
                if hidden_gap.is_some_and(|g| g < prm.occluder_min_m) {
                    c.grazing_shallow += 1;
                }
                c.grazing_through += seen_through as usize;
            }
            PointFate::SelfHidden => c.self_hidden += 1,
            PointFate::Hidden(gap) => {
                c.hidden += 1;
                if gap < prm.occluder_min_m {
                    c.hidden_shallow += 1;
                }
            }
            // Free space where the model says surface: the worst a point can score, whatever
            // surface happens to lie near it.
            PointFate::SeenThrough => {
                c.seen_through += 1;
                sum += prm.cutoff_m;
                visible += 1;
            }
            PointFate::Seen(d, _) => {
                c.consistent += 1;
                if d <= prm.support_m {
                    c.supported += 1;
                }
                sum += d.min(prm.cutoff_m);
                visible += 1;
            }
        }
    }
    let filtered = 1.0 - visible as f64 / subset.len().max(1) as f64;
    let rho = if visible == 0 {
        f64::INFINITY
    } else {
        sum / visible as f64
    };
    Score {
        rho,
        filtered,
        visible,
        census: c,
    }
}

/// Rotation taking the pair of unit vectors (a1, a2) onto (b1, b2), splitting any mismatch of
/// their angles evenly (frames built on the bisectors).
pub fn align_pairs(
    a1: &Vector3<f64>,
    a2: &Vector3<f64>,
    b1: &Vector3<f64>,
    b2: &Vector3<f64>,
) -> Option<UnitQuaternion<f64>> {
    let frame = |x: &Vector3<f64>, y: &Vector3<f64>| {
        let s = (x + y).try_normalize(1e-9)?;
        let d = (x - y).try_normalize(1e-9)?;
        Some(Matrix3::from_columns(&[s, d, s.cross(&d)]))
    };
    let fa = frame(a1, a2)?;
    let fb = frame(b1, b2)?;
    let r = fb * fa.transpose();
    Some(UnitQuaternion::from_rotation_matrix(
        &Rotation3::from_matrix_unchecked(r),
    ))
}

/// One docking: the model's rotation, a point on the scene edge line, the model edge's direction
/// there, and the line-search interval [lo, hi] of the model edge's start along it.
pub type Docking = (UnitQuaternion<f64>, Point3<f64>, Vector3<f64>, f64, f64);

/// The docked postures to search for one (scene edge, model edge) pair: for each face
/// assignment, a rotation and the line-search interval. Empty if incompatible.
pub fn dockings(e: &SceneEdge, m: &ModelEdge, angle_tol: f64) -> Vec<Docking> {
    let mut out = Vec::new();
    if e.convex != m.convex {
        return out;
    }
    if (e.n1.angle(&e.n2) - m.normal_angle()).abs() > angle_tol {
        return out;
    }
    // An observed edge can be shorter than the model's (occlusion), not much longer.
    let len = m.length();
    if e.length() > len + 0.006 {
        return out;
    }
    for (s1, s2) in [(m.n1, m.n2), (m.n2, m.n1)] {
        let Some(rot) = align_pairs(&s1, &s2, &e.n1, &e.n2) else {
            continue;
        };
        let dir_m = rot * (m.b - m.a) / len;
        // Scene extent in the model edge's direction.
        let sign = dir_m.dot(&e.dir).signum();
        let (lo, hi) = if sign > 0.0 {
            e.extent
        } else {
            (-e.extent.1, -e.extent.0)
        };
        // The model edge [0, len] from its start must cover [lo, hi]: start s ∈ [hi − len, lo].
        let (a, b) = if hi - len <= lo {
            (hi - len, lo)
        } else {
            ((lo + hi - len) / 2.0, (lo + hi - len) / 2.0)
        };
        out.push((rot, e.point, dir_m, a, b));
    }
    out
}

/// The docked posture to search for one (scene boundary edge, model silhouette edge) pair: the
/// rotation that lays the model face on the scene face with its edge on the line and its outside
/// towards the drop, and the line-search interval. `None` if the seen face or line cannot be part
/// of that model face (longer, or reaching farther inwards than it, beyond the tolerances).
pub fn boundary_docking(e: &BoundaryEdge, m: &SilhouetteEdge) -> Option<Docking> {
    let len = m.length();
    if e.length() > len + 0.006 || e.depth > m.depth + 0.004 {
        return None;
    }
    // A seen face much larger than the model's face is another object (coplanar neighbours can
    // merge into one segment, hence the slack).
    if e.face_area > 1.5 * m.face_area + 4e-4 {
        return None;
    }
    let rot = align_pairs(&m.normal, &m.outward, &e.normal, &e.outward)?;
    let dir_m = rot * (m.b - m.a) / len;
    let sign = dir_m.dot(&e.dir).signum();
    let (lo, hi) = if sign > 0.0 {
        e.extent
    } else {
        (-e.extent.1, -e.extent.0)
    };
    let (a, b) = if hi - len <= lo {
        (hi - len, lo)
    } else {
        ((lo + hi - len) / 2.0, (lo + hi - len) / 2.0)
    };
    // The line's direction in the model edge's sense.
    Some((rot, e.point, e.dir * sign, a, b))
}

/// Silhouette edges up to the model's symmetry: one representative per orbit.
pub fn distinct_silhouette_edges(model: &Model) -> Vec<SilhouetteEdge> {
    let mut keep: Vec<SilhouetteEdge> = Vec::new();
    let same = |x: &Point3<f64>, y: &Point3<f64>| (x - y).norm() < 1e-6;
    for e in &model.silhouette_edges {
        let dup = keep.iter().any(|k| {
            model.symmetry.iter().any(|g| {
                let (a, b) = (g * e.a, g * e.b);
                ((same(&a, &k.a) && same(&b, &k.b)) || (same(&a, &k.b) && same(&b, &k.a)))
                    && (g * e.normal - k.normal).norm() < 1e-6
            })
        });
        if !dup {
            keep.push(*e);
        }
    }
    keep
}

/// The pose for start offset `s` of a docking.
pub fn docked_pose(
    rot: &UnitQuaternion<f64>,
    on_line: &Point3<f64>,
    dir: &Vector3<f64>,
    model_a: &Point3<f64>,
    s: f64,
) -> Isometry3<f64> {
    let start = on_line + dir * s;
    let t = start.coords - rot * model_a.coords;
    Isometry3::from_parts(Translation3::from(t), *rot)
}

/// Weight of the tangential (point-to-point) part of an ICP residual relative to its
/// point-to-plane part. Point-to-plane alone leaves a single seen face free to slide and turn in
/// its plane (a part lying flat under an overhead camera shows one face): the weak tangential
/// pull of the face's outline holds it, and barely moves a pose the planes already fix.
pub const ICP_TANGENTIAL_WEIGHT: f64 = 0.3;

/// Point-to-plane ICP from `pose`, with a weak point-to-point term in the plane
/// ([`ICP_TANGENTIAL_WEIGHT`]); returns the refined pose, the point-to-plane residual σ (m) and
/// the 6 × 6 information matrix JᵀJ (rotation first, then translation).
pub fn refine(
    scene: &ScoreScene,
    model: &Model,
    pose: &Isometry3<f64>,
    subset: &[usize],
    prm: &ScoreParams,
    iterations: usize,
) -> (Isometry3<f64>, f64, Matrix6<f64>) {
    let mut pose = *pose;
    let mut sigma = f64::INFINITY;
    let mut info = Matrix6::zeros();
    let cam_base = scene.camera_from_base.inverse() * Point3::origin();
    for it in 0..iterations {
        let gate = if it < iterations / 2 { 0.006 } else { 0.003 };
        let cam_model = pose.inverse() * cam_base;
        let mut jtj = Matrix6::zeros();
        let mut jtr = Vector6::zeros();
        let mut sr2 = 0.0;
        let mut n = 0usize;
        for &i in subset {
            let q = model.points[i];
            let to_cam = cam_model - q;
            if model.normals[i].dot(&to_cam) <= prm.min_incidence_cos * to_cam.norm() {
                continue;
            }
            let p = pose * q;
            if scene.occluded_by_scene(&p, prm.occlusion_tolerance_m) {
                continue;
            }
            let (d, k) = scene.nearest(&p);
            if d > gate {
                continue;
            }
            // The scene's normal where it has one; within a normal baseline of a jump it has
            // none, and the model's own normal stands in (the points there hold the outline).
            let ns = scene.tree_normals[k];
            let nq = if ns.norm_squared() >= 0.5 {
                ns
            } else {
                pose.rotation * model.normals[i]
            };
            let tp = scene.tree_points[k];
            let s = Vector3::new(tp[0] as f64, tp[1] as f64, tp[2] as f64);
            let diff = s - p.coords;
            let r = diff.dot(&nq);
            let row = |dir: &Vector3<f64>| {
                Vector6::from_iterator(
                    p.coords
                        .cross(dir)
                        .iter()
                        .copied()
                        .chain(dir.iter().copied()),
                )
            };
            let j = row(&nq);
            jtj += j * j.transpose();
            jtr += j * r;
            let t1 = nq
                .cross(&if nq.x.abs() < 0.9 {
                    Vector3::x()
                } else {
                    Vector3::y()
                })
                .normalize();
            let t2 = nq.cross(&t1);
            for t in [t1, t2] {
                let jt = row(&t) * ICP_TANGENTIAL_WEIGHT;
                jtj += jt * jt.transpose();
                jtr += jt * (diff.dot(&t) * ICP_TANGENTIAL_WEIGHT);
            }
            sr2 += r * r;
            n += 1;
        }
        if n < 12 {
            break;
        }
        let Some(x) = jtj.cholesky().map(|c| c.solve(&jtr)) else {
            break;
        };
        let w = Vector3::new(x[0], x[1], x[2]);
        let t = Vector3::new(x[3], x[4], x[5]);
        let dr = UnitQuaternion::from_scaled_axis(w);
        pose = Isometry3::from_parts(
            Translation3::from(dr * pose.translation.vector + t),
            dr * pose.rotation,
        );
        sigma = (sr2 / (n as f64 - 6.0).max(1.0)).sqrt();
        info = jtj;
        if w.norm() < 1e-6 && t.norm() < 1e-7 {
            break;
        }
    }
    (pose, sigma, info)
}

/// Model edges up to the model's symmetry: one representative per orbit.
pub fn distinct_edges(model: &Model) -> Vec<ModelEdge> {
    let mut keep: Vec<ModelEdge> = Vec::new();
    let same = |x: &Point3<f64>, y: &Point3<f64>| (x - y).norm() < 1e-6;
    for e in &model.edges {
        let dup = keep.iter().any(|k| {
            model.symmetry.iter().any(|g| {
                let (a, b) = (g * e.a, g * e.b);
                (same(&a, &k.a) && same(&b, &k.b)) || (same(&a, &k.b) && same(&b, &k.a))
            })
        });
        if !dup {
            keep.push(*e);
        }
    }
    keep
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn align_pairs_maps_normals() {
        let r0 = UnitQuaternion::from_euler_angles(0.3, -0.7, 1.1);
        let (a1, a2) = (Vector3::x(), Vector3::y());
        let (b1, b2) = (r0 * a1, r0 * a2);
        let r = align_pairs(&a1, &a2, &b1, &b2).unwrap();
        assert!(r.angle_to(&r0) < 1e-9);
    }
}
