//! Docking the model along scene edges and scoring postures (§4.1 step 4), then refinement.
//!
//! For a scene edge and a model edge with the same convexity and a matching angle between face
//! normals, the model is rotated so its two face normals meet the scene's (both assignments),
//! its edge is put on the scene edge's line, and a line search over the translation s along the
//! edge minimises ρ: the mean distance from the visible model points Q_f to their nearest scene
//! point (`domain::grid`). Visibility: back-facing model points, points hidden by the model itself
//! (ray cast against its mesh) and points hidden by other objects (the organised cloud sees
//! something nearer along that pixel's ray) are filtered out; their share is the filtered
//! fraction of §4.2.

use crate::boundary::BoundaryEdge;
use crate::features::SceneEdge;
use domain::model::{Model, ModelEdge, SilhouetteEdge};
use domain::visibility::{ScoreParams, ScoreScene};
use nalgebra::{
    Isometry3, Matrix3, Matrix6, Point3, Rotation3, Translation3, UnitQuaternion, Vector3, Vector6,
};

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
/// ([`ICP_TANGENTIAL_WEIGHT`]); returns the refined pose, the point-to-plane residual σ (m), the
/// 6 × 6 information matrix JᵀJ (rotation about the base origin first, then translation), and
/// the same of the point-to-plane rows alone in the last step: what the seen surfaces' shapes fix
/// of the pose (a single flat face fixes nothing in its plane), without the tangential pull that
/// holds it there.
pub fn refine(
    scene: &ScoreScene,
    model: &Model,
    pose: &Isometry3<f64>,
    subset: &[usize],
    prm: &ScoreParams,
    iterations: usize,
) -> (Isometry3<f64>, f64, Matrix6<f64>, Matrix6<f64>) {
    let mut pose = *pose;
    let mut sigma = f64::INFINITY;
    let mut info = Matrix6::zeros();
    let mut plane_info = Matrix6::zeros();
    let cam_base = scene.camera_from_base.inverse() * Point3::origin();
    for it in 0..iterations {
        let gate = if it < iterations / 2 { 0.006 } else { 0.003 };
        let cam_model = pose.inverse() * cam_base;
        let mut jtj = Matrix6::zeros();
        let mut jtp = Matrix6::zeros();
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
            let Some((_, k)) = scene.nearest_within(&p, gate) else {
                continue;
            };
            // The scene's normal where it has one; within a normal baseline of a jump it has
            // none, and the model's own normal stands in (the points there hold the outline).
            let ns = scene.index_normals[k];
            let nq = if ns.norm_squared() >= 0.5 {
                ns
            } else {
                pose.rotation * model.normals[i]
            };
            let tp = scene.index_points[k];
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
            jtp += j * j.transpose();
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
        plane_info = jtp;
        if w.norm() < 1e-6 && t.norm() < 1e-7 {
            break;
        }
    }
    (pose, sigma, info, plane_info)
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
