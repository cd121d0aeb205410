//! The part model as the matcher uses it: uniform surface samples with normals (the point cloud
//! Q of §4.1), the sharp edges of the mesh with their two face normals (for docking), and a
//! collision mesh for self-occlusion tests.

use hw::part::PartModel;
use nalgebra::{Point3, UnitQuaternion, Vector3};
use parry3d::shape::TriMesh;
use std::collections::HashMap;

/// Surface sampling spacing of the model the matcher and the gate share, metres: the gate
/// judges a match with the same model points the matcher scored it with.
pub const DEFAULT_SPACING_M: f64 = 0.002;

/// A sharp edge of the model, in the part frame.
#[derive(Debug, Clone, Copy)]
pub struct ModelEdge {
    /// Start point.
    pub a: Point3<f64>,
    /// End point.
    pub b: Point3<f64>,
    /// Outward normal of the first adjacent face.
    pub n1: Vector3<f64>,
    /// Outward normal of the second adjacent face.
    pub n2: Vector3<f64>,
    /// True if the edge is convex (the solid's inside angle is below 180°).
    pub convex: bool,
}

impl ModelEdge {
    /// Length, metres.
    pub fn length(&self) -> f64 {
        (self.b - self.a).norm()
    }
    /// Angle between the two face normals, radians (π/2 for a box edge).
    pub fn normal_angle(&self) -> f64 {
        self.n1.angle(&self.n2)
    }
}

/// A convex edge of the model with one of its two faces: where that face ends. Seen from a
/// camera that does not see the other face, the face ends at a drop along this line (a one-plane
/// boundary edge of the scene, found by the matcher's `boundary` module).
#[derive(Debug, Clone, Copy)]
pub struct SilhouetteEdge {
    /// Start point.
    pub a: Point3<f64>,
    /// End point.
    pub b: Point3<f64>,
    /// Outward normal of the face.
    pub normal: Vector3<f64>,
    /// In the face's plane, perpendicular to the edge, pointing out of the face.
    pub outward: Vector3<f64>,
    /// How far the (planar) face reaches inwards from the edge, metres.
    pub depth: f64,
    /// Area of the planar face, m².
    pub face_area: f64,
}

impl SilhouetteEdge {
    /// Length, metres.
    pub fn length(&self) -> f64 {
        (self.b - self.a).norm()
    }
}

/// The matcher's view of a part type.
pub struct Model {
    /// Part name.
    pub name: String,
    /// Surface samples, part frame.
    pub points: Vec<Point3<f64>>,
    /// Outward normals of the samples.
    pub normals: Vec<Vector3<f64>>,
    /// Sharp edges.
    pub edges: Vec<ModelEdge>,
    /// Convex edges with the face on either side, for docking on one-plane boundary edges.
    pub silhouette_edges: Vec<SilhouetteEdge>,
    /// Collision mesh (f32) for self-occlusion.
    pub mesh: TriMesh,
    /// Symmetry rotations (identity included).
    pub symmetry: Vec<UnitQuaternion<f64>>,
    /// Radius of the bounding sphere about the part origin, metres.
    pub radius: f64,
    /// Mesh vertices, part frame.
    pub vertices: Vec<Point3<f64>>,
}

/// Errors preparing a model.
#[derive(Debug, thiserror::Error)]
pub enum ModelPrepareError {
    /// The mesh has no sharp edge to dock on (a smooth part).
    #[error(
        "part '{0}' has no sharp edge (two faces meeting at 20° or more); the edge-docking matcher cannot find it"
    )]
    NoEdges(String),
    /// The mesh could not become a collision mesh.
    #[error("part '{part}': {message}")]
    Mesh {
        /// Part.
        part: String,
        /// Cause.
        message: String,
    },
}

impl Model {
    /// Samples the surface every `spacing_m` (stratified, deterministic) and finds sharp edges.
    pub fn new(part: &PartModel, spacing_m: f64) -> Result<Model, ModelPrepareError> {
        let mesh = &part.mesh;
        let mut points = Vec::new();
        let mut normals = Vec::new();
        for t in &mesh.triangles {
            let [a, b, c] = mesh.corners(t);
            let cr = (b - a).cross(&(c - a));
            let area = cr.norm() / 2.0;
            if area <= 0.0 {
                continue;
            }
            let n = cr.normalize();
            // A k × k lattice in barycentric coordinates gives k² / 2 points per triangle.
            let want = (area / (spacing_m * spacing_m)).max(1.0);
            let k = ((2.0 * want).sqrt().ceil() as usize).max(1);
            for i in 0..k {
                for j in 0..(k - i) {
                    let u = (i as f64 + 1.0 / 3.0) / k as f64;
                    let v = (j as f64 + 1.0 / 3.0) / k as f64;
                    if u + v > 1.0 {
                        continue;
                    }
                    points.push(a + (b - a) * u + (c - a) * v);
                    normals.push(n);
                }
            }
        }
        let edges = sharp_edges(part);
        if edges.is_empty() {
            return Err(ModelPrepareError::NoEdges(part.name.clone()));
        }
        let verts: Vec<_> = mesh.vertices.iter().map(|p| p.cast::<f32>()).collect();
        // Oriented: pseudo-normals tell inside from outside (the free-space test of observed
        // points against the solid).
        let tri = TriMesh::with_flags(
            verts,
            mesh.triangles.clone(),
            parry3d::shape::TriMeshFlags::ORIENTED,
        )
        .map_err(|e| ModelPrepareError::Mesh {
            part: part.name.clone(),
            message: e.to_string(),
        })?;
        let radius = mesh
            .vertices
            .iter()
            .map(|v| v.coords.norm())
            .fold(0.0, f64::max);
        Ok(Model {
            name: part.name.clone(),
            points,
            normals,
            silhouette_edges: silhouette_edges(part),
            edges,
            mesh: tri,
            symmetry: part.symmetry_rotations(),
            radius,
            vertices: mesh.vertices.clone(),
        })
    }
}

fn sharp_edges(part: &PartModel) -> Vec<ModelEdge> {
    let mesh = &part.mesh;
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (ti, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(ti);
        }
    }
    let normal = |ti: usize| {
        let [a, b, c] = mesh.corners(&mesh.triangles[ti]);
        (b - a).cross(&(c - a)).normalize()
    };
    let centroid = |ti: usize| {
        let [a, b, c] = mesh.corners(&mesh.triangles[ti]);
        Point3::from((a.coords + b.coords + c.coords) / 3.0)
    };
    let mut out = Vec::new();
    let mut keys: Vec<_> = by_edge.keys().copied().collect();
    keys.sort_unstable();
    for key in keys {
        let tris = &by_edge[&key];
        if tris.len() != 2 {
            continue;
        }
        let (n1, n2) = (normal(tris[0]), normal(tris[1]));
        if n1.angle(&n2) < 20f64.to_radians() {
            continue;
        }
        let a = mesh.vertices[key.0 as usize];
        let b = mesh.vertices[key.1 as usize];
        // Convex if the second face lies behind the first face's plane.
        let convex = (centroid(tris[1]) - a).dot(&n1) < 0.0;
        out.push(ModelEdge {
            a,
            b,
            n1,
            n2,
            convex,
        });
    }
    out
}

/// Planar faces of the mesh: each triangle's face id (triangles sharing an edge whose normals
/// agree within 1° are one face).
fn planar_faces(part: &PartModel) -> Vec<usize> {
    let mesh = &part.mesh;
    let n = mesh.triangles.len();
    let mut parent: Vec<usize> = (0..n).collect();
    fn find(p: &mut [usize], mut i: usize) -> usize {
        while p[i] != i {
            p[i] = p[p[i]];
            i = p[i];
        }
        i
    }
    let normal = |ti: usize| {
        let [a, b, c] = mesh.corners(&mesh.triangles[ti]);
        (b - a).cross(&(c - a)).normalize()
    };
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (ti, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(ti);
        }
    }
    let mut keys: Vec<_> = by_edge.keys().copied().collect();
    keys.sort_unstable();
    for k in keys {
        let ts = &by_edge[&k];
        if ts.len() == 2 && normal(ts[0]).angle(&normal(ts[1])) < 1f64.to_radians() {
            let (ra, rb) = (find(&mut parent, ts[0]), find(&mut parent, ts[1]));
            parent[ra] = rb;
        }
    }
    (0..n).map(|i| find(&mut parent, i)).collect()
}

fn silhouette_edges(part: &PartModel) -> Vec<SilhouetteEdge> {
    let mesh = &part.mesh;
    let face = planar_faces(part);
    let mut area: HashMap<usize, f64> = HashMap::new();
    let mut verts: HashMap<usize, Vec<u32>> = HashMap::new();
    for (ti, t) in mesh.triangles.iter().enumerate() {
        let [a, b, c] = mesh.corners(t);
        *area.entry(face[ti]).or_default() += (b - a).cross(&(c - a)).norm() / 2.0;
        verts.entry(face[ti]).or_default().extend(t);
    }
    let normal = |ti: usize| {
        let [a, b, c] = mesh.corners(&mesh.triangles[ti]);
        (b - a).cross(&(c - a)).normalize()
    };
    let centroid = |ti: usize| {
        let [a, b, c] = mesh.corners(&mesh.triangles[ti]);
        Point3::from((a.coords + b.coords + c.coords) / 3.0)
    };
    let mut by_edge: HashMap<(u32, u32), Vec<usize>> = HashMap::new();
    for (ti, t) in mesh.triangles.iter().enumerate() {
        for k in 0..3 {
            let (a, b) = (t[k], t[(k + 1) % 3]);
            by_edge.entry((a.min(b), a.max(b))).or_default().push(ti);
        }
    }
    let mut keys: Vec<_> = by_edge.keys().copied().collect();
    keys.sort_unstable();
    let mut out = Vec::new();
    for key in keys {
        let tris = &by_edge[&key];
        if tris.len() != 2 {
            continue;
        }
        let (n1, n2) = (normal(tris[0]), normal(tris[1]));
        let a = mesh.vertices[key.0 as usize];
        let b = mesh.vertices[key.1 as usize];
        let convex = (centroid(tris[1]) - a).dot(&n1) < -1e-9;
        if n1.angle(&n2) < 20f64.to_radians() || !convex {
            continue;
        }
        let e = (b - a).normalize();
        for t in [tris[0], tris[1]] {
            let n = normal(t);
            let mut outward = e.cross(&n);
            if outward.dot(&(centroid(t) - a)) > 0.0 {
                outward = -outward;
            }
            let depth = verts[&face[t]]
                .iter()
                .map(|&v| -(mesh.vertices[v as usize] - a).dot(&outward))
                .fold(0.0, f64::max);
            out.push(SilhouetteEdge {
                a,
                b,
                normal: n,
                outward,
                depth,
                face_area: area[&face[t]],
            });
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use std::path::Path;

    fn part(name: &str) -> PartModel {
        PartModel::load(
            &Path::new(env!("CARGO_MANIFEST_DIR")).join("../config/parts"),
            name,
        )
        .unwrap()
    }

    #[test]
    fn cuboid_has_twelve_convex_right_angle_edges_and_uniform_samples() {
        let m = Model::new(&part("calibration-block"), 0.002).unwrap();
        assert_eq!(m.edges.len(), 12);
        assert!(
            m.edges
                .iter()
                .all(|e| e.convex && (e.normal_angle() - std::f64::consts::FRAC_PI_2).abs() < 1e-9)
        );
        // About area / spacing² samples: 2(80·60 + 80·40 + 60·40) mm² / 4 mm².
        let expect = 2.0 * (80.0 * 60.0 + 80.0 * 40.0 + 60.0 * 40.0) / 4.0;
        let n = m.points.len() as f64;
        assert!(n > 0.8 * expect && n < 1.6 * expect, "{n} vs {expect}");
        // Every sample lies on the surface of the block.
        for p in &m.points {
            let on = (p.x.abs() - 0.04).abs() < 1e-9
                || (p.y.abs() - 0.03).abs() < 1e-9
                || (p.z.abs() - 0.02).abs() < 1e-9;
            assert!(on, "{p}");
        }
    }

    #[test]
    fn cuboid_faces_end_at_every_edge_with_their_extent_inwards() {
        let m = Model::new(&part("calibration-block"), 0.002).unwrap();
        // 12 edges × the face on either side.
        assert_eq!(m.silhouette_edges.len(), 24);
        for s in &m.silhouette_edges {
            assert!(s.normal.dot(&s.outward).abs() < 1e-9);
            assert!(s.outward.dot(&(s.b - s.a)).abs() < 1e-9);
            // The face's centre lies inwards, at half its depth.
            let centre = Point3::from(s.normal.component_mul(&Vector3::new(0.04, 0.03, 0.02)));
            let inward = -(centre - s.a).dot(&s.outward);
            assert!((inward - s.depth / 2.0).abs() < 1e-9, "{s:?}");
            let dims = [0.08, 0.06, 0.04];
            assert!(dims.iter().any(|d| (s.depth - d).abs() < 1e-9));
            let area = s.face_area;
            assert!(
                [0.08 * 0.06, 0.08 * 0.04, 0.06 * 0.04]
                    .iter()
                    .any(|a| (area - a).abs() < 1e-9)
            );
        }
    }

    #[test]
    fn l_bracket_has_one_concave_edge() {
        let m = Model::new(&part("l-bracket"), 0.002).unwrap();
        assert_eq!(m.edges.iter().filter(|e| !e.convex).count(), 1);
    }
}
