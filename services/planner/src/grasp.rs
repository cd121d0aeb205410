//! Offline grasp synthesis (§5.1.1): antipodal contact pairs on the part's mesh, a friction-cone
//! force-closure test, and a quality per grasp: the fraction of the pads' contact points whose
//! opposite contacts satisfy force closure.

use domain::gripper::Gripper;
use domain::model::Model;
use nalgebra::{Isometry3, Point3, Rotation3, Translation3, UnitQuaternion, Vector3};
use parry3d::query::{Ray, RayCast};

/// A grasp in the part frame.
#[derive(Debug, Clone, Copy)]
pub struct Grasp {
    /// The tool pose at grasp (closing axis x through both contacts, approach z).
    pub part_from_tool: Isometry3<f64>,
    /// The two contact points (part frame), on −x and +x of the tool.
    pub contacts: [Point3<f64>; 2],
    /// Distance between the contacts, metres.
    pub width_m: f64,
    /// Fraction of pad contact points in force closure, 0–1.
    pub quality: f64,
}

/// Two point contacts with Coulomb friction μ at `p1`, `p2` with outward normals `n1`, `n2` are
/// in force closure when the line between them lies inside both friction cones (half-angle
/// atan μ about the inward normals).
pub fn force_closure(
    p1: &Point3<f64>,
    n1: &Vector3<f64>,
    p2: &Point3<f64>,
    n2: &Vector3<f64>,
    mu: f64,
) -> bool {
    let Some(a) = (p2 - p1).try_normalize(1e-12) else {
        return false;
    };
    let cone = mu.max(0.0).atan();
    // The finger at p1 pushes along +a (into the part); its inward normal is −n1.
    (-n1).angle(&a) <= cone && (-n2).angle(&-a) <= cone
}

/// Where a ray from `origin` along `dir` first meets the mesh, with the outward normal there
/// (`inside`: the ray starts inside the part, so it leaves through the surface). parry reports
/// a triangle's normal facing the ray; a closed mesh's outward side is known from `inside`.
fn hit(
    model: &Model,
    origin: &Point3<f64>,
    dir: &Vector3<f64>,
    max: f64,
    inside: bool,
) -> Option<(Point3<f64>, Vector3<f64>)> {
    let ray = Ray::new(origin.cast::<f32>(), dir.cast::<f32>());
    let h = model
        .mesh
        .cast_local_ray_and_get_normal(&ray, max as f32, false)?;
    let mut n = h.normal.cast::<f64>();
    if (n.dot(dir) > 0.0) != inside {
        n = -n;
    }
    Some((origin + dir * h.time_of_impact as f64, n))
}

/// Settings of the synthesis.
#[derive(Debug, Clone, Copy)]
pub struct SynthesisParams {
    /// Coulomb friction coefficient between pads and part.
    pub friction: f64,
    /// Pad contact points per side of the pad grid (n × n).
    pub pad_grid: usize,
    /// Approach directions tried about each closing axis.
    pub approaches: usize,
    /// Grasps kept (best quality first; every approach of a contact pair counts).
    pub keep: usize,
    /// Contacts this close to an already kept grasp's are the same grasp, metres.
    pub distinct_m: f64,
}

impl Default for SynthesisParams {
    fn default() -> Self {
        Self {
            friction: 0.5,
            pad_grid: 5,
            approaches: 8,
            keep: 2000,
            distinct_m: 0.006,
        }
    }
}

/// The quality of closing along +x of `part_from_tool`: the pads' n × n contact grid (pad width
/// × pad length), each row cast from outside the part towards it from both sides; the share of
/// grid points whose two contacts are in force closure.
pub fn quality(
    model: &Model,
    gripper: &Gripper,
    part_from_tool: &Isometry3<f64>,
    prm: &SynthesisParams,
) -> f64 {
    let r = part_from_tool.rotation;
    let (x, y, z) = (r * Vector3::x(), r * Vector3::y(), r * Vector3::z());
    let o = part_from_tool.translation.vector;
    let reach = model.radius * 2.0 + gripper.max_opening_m;
    let n = prm.pad_grid.max(1);
    let mut ok = 0;
    for i in 0..n {
        for j in 0..n {
            let fy = (i as f64 + 0.5) / n as f64 - 0.5;
            let fz = (j as f64 + 0.5) / n as f64 - 0.5;
            let c = Point3::from(
                o + y * (fy * gripper.finger_width_m) + z * (fz * gripper.pad_length_m),
            );
            let (Some((p1, n1)), Some((p2, n2))) = (
                hit(model, &(c - x * reach), &x, 2.0 * reach, false),
                hit(model, &(c + x * reach), &-x, 2.0 * reach, false),
            ) else {
                continue;
            };
            if (p2 - p1).dot(&x) > gripper.max_opening_m {
                continue;
            }
            // Parallel pads press along ±x: the contact pair must be in force closure with the
            // pads' own line of action.
            let cone = prm.friction.max(0.0).atan();
            if (-n1).angle(&x) <= cone && (-n2).angle(&-x) <= cone {
                ok += 1;
            }
        }
    }
    ok as f64 / (n * n) as f64
}

/// Antipodal grasps of the part, best quality first: for every surface sample, the opposite
/// surface along the inward normal; pairs in force closure within the gripper's opening, each
/// with `approaches` approach directions about the closing axis.
pub fn synthesize(model: &Model, gripper: &Gripper, prm: &SynthesisParams) -> Vec<Grasp> {
    // Distinct antipodal contact pairs in force closure.
    let mut pairs: Vec<(Point3<f64>, Point3<f64>)> = Vec::new();
    for (p, n) in model.points.iter().zip(&model.normals) {
        let inward = -n;
        let Some((q, m)) = hit(
            model,
            &(p + inward * 1e-4),
            &inward,
            model.radius * 2.0 + 0.01,
            true,
        ) else {
            continue;
        };
        let w = (q - p).norm();
        if w < 1e-3 || w > gripper.max_opening_m * 0.95 {
            continue;
        }
        if !force_closure(p, n, &q, &m, prm.friction) {
            continue;
        }
        let same = |a: &Point3<f64>, b: &Point3<f64>| (a - b).norm() < prm.distinct_m;
        if pairs
            .iter()
            .any(|(a, b)| (same(a, p) && same(b, &q)) || (same(a, &q) && same(b, p)))
        {
            continue;
        }
        pairs.push((*p, q));
    }
    // Each pair with `approaches` approach directions about its closing axis, scored.
    let mut out = Vec::new();
    for (p, q) in pairs {
        let w = (q - p).norm();
        let a = (q - p) / w;
        let centre = Point3::from((p.coords + q.coords) / 2.0);
        // Any unit vector ⟂ a, then the approaches about a.
        let helper = if a.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        };
        let z0 = a.cross(&helper).normalize();
        for k in 0..prm.approaches.max(1) {
            let ang = std::f64::consts::TAU * k as f64 / prm.approaches.max(1) as f64;
            let z = UnitQuaternion::from_axis_angle(&nalgebra::Unit::new_unchecked(a), ang) * z0;
            let y = z.cross(&a);
            let rot = Rotation3::from_basis_unchecked(&[a, y, z]);
            let part_from_tool = Isometry3::from_parts(
                Translation3::from(centre.coords),
                UnitQuaternion::from_rotation_matrix(&rot),
            );
            out.push(Grasp {
                part_from_tool,
                contacts: [p, q],
                width_m: w,
                quality: quality(model, gripper, &part_from_tool, prm),
            });
        }
    }
    // Quality alone would keep only one family (say, closing top to bottom, which no
    // top-down approach can reach): keep every grasp with some force closure, best first.
    out.retain(|g| g.quality > 0.0);
    out.sort_by(|a, b| b.quality.total_cmp(&a.quality));
    out.truncate(prm.keep.max(1));
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn opposite_parallel_faces_are_in_force_closure_and_a_corner_is_not() {
        // Two opposite faces of a box.
        let (p1, n1) = (Point3::new(-0.02, 0.0, 0.0), -Vector3::x());
        let (p2, n2) = (Point3::new(0.02, 0.0, 0.0), Vector3::x());
        assert!(force_closure(&p1, &n1, &p2, &n2, 0.3));
        // Slightly tilted within the cone still holds; beyond it does not.
        let tilt =
            |deg: f64| UnitQuaternion::from_axis_angle(&Vector3::z_axis(), deg.to_radians()) * n2;
        assert!(force_closure(&p1, &n1, &p2, &tilt(10.0), 0.3)); // atan 0.3 = 16.7°
        assert!(!force_closure(&p1, &n1, &p2, &tilt(25.0), 0.3));
        // Two faces meeting at a right-angle corner: the line between the contacts leaves
        // both cones.
        let (c1, m1) = (Point3::new(0.0, 0.01, 0.0), -Vector3::x());
        let (c2, m2) = (Point3::new(0.01, 0.0, 0.0), -Vector3::y());
        assert!(!force_closure(&c1, &m1, &c2, &m2, 0.5));
        // No friction: only exactly opposite normals on the line hold.
        assert!(force_closure(&p1, &n1, &p2, &n2, 0.0));
    }
}
