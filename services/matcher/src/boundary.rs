//! One-plane boundary edges: where a planar face of the scene ends and what lies beyond it is
//! behind its plane (a depth jump: the occluding contour of a part's top face over the floor or
//! another part, or a convex edge whose other face is not seen).
//!
//! The two-plane edges of §4.1 need two faces of a part meeting and both seen. Looking straight
//! down, parts lying flat show one face only, and thin plates seen edge-on show strips too narrow
//! for normals; their faces still *end* somewhere, and where a face ends at a drop the line, the
//! face's normal and the direction of the drop fix the part's rotation as fully as two normals
//! do. The matcher docks the model's convex edges (with the face on one side) onto these lines
//! ([`crate::dock::boundary_docking`]) and ranks the postures with the same score as the
//! two-plane ones.
//!
//! Extraction (organised clouds): from every pixel of a segment next to a pixel outside it, walk
//! outwards across the image. Pixels still on the segment's plane (unlabelled ones too: normals
//! are undefined within a few mm of any jump) move the face's end along; no-return pixels are
//! skipped; the walk ends at the first valid pixel off the plane. Behind the plane (or no return
//! at all) means the face ends here; in front of it means something occludes the face, which
//! then does not end here, and the pixel is not used. Per segment the end points are fitted with
//! lines (RANSAC on the plane, with the outward direction of each point as a constraint), split
//! where they have gaps.

use crate::features::Segment;
use domain::cloud::CloudView;
use nalgebra::{Point3, Vector2, Vector3};

/// Where a planar face of the scene ends at a drop.
#[derive(Debug, Clone)]
pub struct BoundaryEdge {
    /// A point on the line, in the face's plane (middle of the supported extent).
    pub point: Point3<f64>,
    /// Unit direction of the line.
    pub dir: Vector3<f64>,
    /// Supported extent along `dir` from `point`: [lo, hi], metres.
    pub extent: (f64, f64),
    /// The face's unit normal (towards the camera).
    pub normal: Vector3<f64>,
    /// In the face's plane, perpendicular to the line, pointing out of the face (towards the
    /// drop).
    pub outward: Vector3<f64>,
    /// How far the seen face reaches inwards from the line (98th percentile), metres: a model
    /// face must reach at least as far (less only by the tolerance).
    pub depth: f64,
    /// Area of the seen face, m².
    pub face_area: f64,
    /// The segment.
    pub segment: usize,
}

impl BoundaryEdge {
    /// Supported length, metres.
    pub fn length(&self) -> f64 {
        self.extent.1 - self.extent.0
    }
}

/// Settings of the boundary-edge extraction.
#[derive(Debug, Clone)]
pub struct BoundaryParams {
    /// A pixel within this of a segment's plane is still the face, metres.
    pub plane_tolerance_m: f64,
    /// How far to walk out from a segment for the end of its plane, metres.
    pub walk_m: f64,
    /// Line inliers lie within this of the line, metres.
    pub line_tolerance_m: f64,
    /// Shortest line kept, metres.
    pub min_length_m: f64,
    /// A gap longer than this along a line splits it, metres.
    pub max_gap_m: f64,
    /// Most lines per segment.
    pub max_lines: usize,
    /// Segments with fewer points than this get no boundary edges.
    pub min_segment_points: usize,
    /// A face that continues into another segment within this distance folds (a two-plane
    /// edge) rather than ends, metres.
    pub fold_m: f64,
}

impl Default for BoundaryParams {
    fn default() -> Self {
        Self {
            plane_tolerance_m: 0.0015,
            walk_m: 0.008,
            line_tolerance_m: 0.0008,
            min_length_m: 0.008,
            max_gap_m: 0.003,
            max_lines: 12,
            min_segment_points: 60,
            fold_m: 0.004,
        }
    }
}

/// A point where a face ends, with the outward direction there (unit, in the plane).
#[derive(Debug, Clone, Copy)]
struct EndPoint {
    p: Vector3<f64>,
    out: Vector3<f64>,
}

/// The boundary edges of every segment of an organised cloud (none for an unorganised one).
pub fn boundary_edges(
    c: &CloudView,
    segs: &[Segment],
    label: &[usize],
    prm: &BoundaryParams,
) -> Vec<BoundaryEdge> {
    if !c.organised() || segs.is_empty() {
        return Vec::new();
    }
    let ends = end_points(c, segs, label, prm);
    let mut out = Vec::new();
    for (s, pts) in ends.iter().enumerate() {
        if pts.len() < 6 || segs[s].indices.len() < prm.min_segment_points {
            continue;
        }
        out.extend(fit_lines(c, &segs[s], s, pts, prm));
    }
    out
}

fn end_points(
    c: &CloudView,
    segs: &[Segment],
    label: &[usize],
    prm: &BoundaryParams,
) -> Vec<Vec<EndPoint>> {
    let (w, h) = (c.width as i64, c.height as i64);
    let walk = c.px(prm.walk_m).max(2) as i64;
    let back = c.px(0.002).max(1) as i64;
    let planes: Vec<(Vector3<f64>, f64)> = segs
        .iter()
        .map(|s| (s.normal, s.normal.dot(&s.centroid.coords)))
        .collect();
    let mut ends: Vec<Vec<EndPoint>> = vec![Vec::new(); segs.len()];
    let at = |u: i64, v: i64| (v * w + u) as usize;
    for v in 0..h {
        for u in 0..w {
            let i = at(u, v);
            let l = label[i];
            if l >= segs.len() || segs[l].indices.len() < prm.min_segment_points {
                continue;
            }
            // Most pixels lie inside their face: no neighbour to walk towards.
            let iw = w as usize;
            if u > 0
                && u + 1 < w
                && v > 0
                && v + 1 < h
                && label[i - 1] == l
                && label[i + 1] == l
                && label[i - iw] == l
                && label[i + iw] == l
            {
                continue;
            }
            let (n, d) = planes[l];
            for (du, dv) in [(1i64, 0i64), (-1, 0), (0, 1), (0, -1)] {
                let (nu, nv) = (u + du, v + dv);
                if nu < 0 || nv < 0 || nu >= w || nv >= h || label[at(nu, nv)] == l {
                    continue;
                }
                let mut last = i;
                let mut nan = 0;
                let mut ends_here = None;
                for s in 1..=walk {
                    let (uu, vv) = (u + s * du, v + s * dv);
                    if uu < 0 || vv < 0 || uu >= w || vv >= h {
                        // The image ends, not the face.
                        ends_here = Some(false);
                        break;
                    }
                    let j = at(uu, vv);
                    if label[j] == l {
                        // Back into the same face: a hole or a notch in it, not its end.
                        ends_here = Some(false);
                        break;
                    }
                    let q = c.points[j];
                    if !q.is_valid() {
                        nan += 1;
                        continue;
                    }
                    let q = Vector3::new(q.x as f64, q.y as f64, q.z as f64);
                    let sd = n.dot(&q) - d;
                    if sd.abs() <= prm.plane_tolerance_m {
                        last = j;
                        continue;
                    }
                    // Off the plane: in front of it, the face is hidden. Behind it, the face
                    // ends — unless the surface folds on continuously into another segment:
                    // that is a two-plane edge, which docks better (both normals known).
                    let fold = label[j] < segs.len()
                        && point(c, last).is_some_and(|pl| (q - pl).norm() < prm.fold_m);
                    ends_here = Some(sd < 0.0 && !fold);
                    break;
                }
                // Only no-return and plane pixels up to the walk's end: the face ends at a
                // hole in the data only if there was some.
                if !ends_here.unwrap_or(nan >= 2) {
                    continue;
                }
                let (iu, iv) = (u - back * du, v - back * dv);
                if iu < 0 || iv < 0 || iu >= w || iv >= h {
                    continue;
                }
                let inner = at(iu, iv);
                let (Some(pl), Some(pi)) = (point(c, last), point(c, inner)) else {
                    continue;
                };
                // Both onto the plane: the end point and the outward direction in it.
                let proj = |p: Vector3<f64>| p - n * (n.dot(&p) - d);
                let (pl, pi) = (proj(pl), proj(pi));
                let Some(out) = (pl - pi).try_normalize(1e-9) else {
                    continue;
                };
                ends[l].push(EndPoint { p: pl, out });
            }
        }
    }
    ends
}

fn point(c: &CloudView, i: usize) -> Option<Vector3<f64>> {
    let q = c.points[i];
    q.is_valid()
        .then(|| Vector3::new(q.x as f64, q.y as f64, q.z as f64))
}

/// A small deterministic generator (the result must not depend on anything but the cloud).
struct SplitMix(u64);
impl SplitMix {
    fn next(&mut self) -> u64 {
        self.0 = self.0.wrapping_add(0x9E37_79B9_7F4A_7C15);
        let mut z = self.0;
        z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
        z ^ (z >> 31)
    }
    fn below(&mut self, n: usize) -> usize {
        (self.next() % n.max(1) as u64) as usize
    }
}

fn fit_lines(
    c: &CloudView,
    seg: &Segment,
    s: usize,
    pts: &[EndPoint],
    prm: &BoundaryParams,
) -> Vec<BoundaryEdge> {
    let n = seg.normal;
    let e1 = n
        .cross(&if n.x.abs() < 0.9 {
            Vector3::x()
        } else {
            Vector3::y()
        })
        .normalize();
    let e2 = n.cross(&e1);
    let o = seg.centroid.coords;
    let to2 = |p: &Vector3<f64>| Vector2::new((p - o).dot(&e1), (p - o).dot(&e2));
    let stride = (pts.len() / 800).max(1);
    let b: Vec<(Vector2<f64>, Vector2<f64>)> = pts
        .iter()
        .step_by(stride)
        .map(|e| (to2(&e.p), Vector2::new(e.out.dot(&e1), e.out.dot(&e2))))
        .collect();
    // The face's own points (for how far it reaches inwards from a line, and its area).
    let fstride = (seg.indices.len() / 3000).max(1);
    let face: Vec<Vector2<f64>> = seg
        .indices
        .iter()
        .step_by(fstride)
        .filter_map(|&i| point(c, i))
        .map(|p| to2(&p))
        .collect();
    let face_area = seg
        .indices
        .iter()
        .step_by(fstride)
        .filter_map(|&i| point(c, i))
        .map(|p| {
            // A pixel's footprint on the face: (range · pixel angle)² / cos(incidence).
            let ray = p - c.camera.coords;
            let r = ray.norm();
            let cos = (ray.dot(&n) / r).abs().max(0.2);
            (r * c.pixel_m).powi(2) / cos
        })
        .sum::<f64>()
        * fstride as f64;
    let mut alive = vec![true; b.len()];
    let mut rng = SplitMix(0x5EED ^ (s as u64).wrapping_mul(0x1234_5678_9ABC));
    let tol = prm.line_tolerance_m;
    let mut out = Vec::new();
    for _ in 0..prm.max_lines {
        let idx: Vec<usize> = (0..b.len()).filter(|&k| alive[k]).collect();
        if idx.len() < 6 {
            break;
        }
        let inlier = |k: usize, p0: &Vector2<f64>, nl: &Vector2<f64>| {
            (b[k].0 - p0).dot(nl).abs() < tol && b[k].1.dot(nl) > 0.2
        };
        let inliers_of = |p0: Vector2<f64>, nl: Vector2<f64>| -> Vec<usize> {
            idx.iter()
                .copied()
                .filter(|&k| inlier(k, &p0, &nl))
                .collect()
        };
        // Hypotheses are counted on a sample; the winner's inliers on every point.
        let sample: Vec<usize> = idx
            .iter()
            .copied()
            .step_by((idx.len() / 160).max(1))
            .collect();
        let mut best: Option<(usize, Vector2<f64>, Vector2<f64>)> = None;
        for _ in 0..60 {
            let (i, j) = (idx[rng.below(idx.len())], idx[rng.below(idx.len())]);
            let d = b[j].0 - b[i].0;
            let len = d.norm();
            if !(0.004..=0.08).contains(&len) || b[i].1.dot(&b[j].1) < 0.3 {
                continue;
            }
            let mut nl = Vector2::new(-d.y, d.x) / len;
            if nl.dot(&(b[i].1 + b[j].1)) < 0.0 {
                nl = -nl;
            }
            let count = sample.iter().filter(|&&k| inlier(k, &b[i].0, &nl)).count();
            if best.is_none_or(|bb| count > bb.0) {
                best = Some((count, b[i].0, nl));
            }
        }
        let Some((_, p0, nl)) = best else {
            break;
        };
        if inliers_of(p0, nl).len() < 6 {
            break;
        }
        // Least squares on the inliers, then the inliers of the refined line.
        let inl = inliers_of(p0, nl);
        let mean = inl.iter().map(|&k| b[k].0).sum::<Vector2<f64>>() / inl.len() as f64;
        let mut cov = nalgebra::Matrix2::zeros();
        for &k in &inl {
            let d = b[k].0 - mean;
            cov += d * d.transpose();
        }
        let eig = nalgebra::SymmetricEigen::new(cov);
        let major = if eig.eigenvalues[0] > eig.eigenvalues[1] {
            eig.eigenvectors.column(0).into_owned()
        } else {
            eig.eigenvectors.column(1).into_owned()
        };
        let mut nl2 = Vector2::new(-major.y, major.x);
        if nl2.dot(&nl) < 0.0 {
            nl2 = -nl2;
        }
        let inl = inliers_of(mean, nl2);
        for &k in &inl {
            alive[k] = false;
        }
        let dir2 = Vector2::new(nl2.y, -nl2.x);
        let mut ts: Vec<f64> = inl.iter().map(|&k| (b[k].0 - mean).dot(&dir2)).collect();
        ts.sort_by(f64::total_cmp);
        // The longest run without a gap.
        let (mut best_run, mut start) = ((0usize, 0usize), 0usize);
        for k in 1..=ts.len() {
            if k == ts.len() || ts[k] - ts[k - 1] > prm.max_gap_m {
                if k - start > best_run.1 - best_run.0 {
                    best_run = (start, k);
                }
                start = k;
            }
        }
        let (a, z) = best_run;
        if z - a < 6 {
            continue;
        }
        let (lo, hi) = (ts[a], ts[z - 1]);
        if hi - lo < prm.min_length_m {
            continue;
        }
        let mid2 = mean + dir2 * ((lo + hi) / 2.0);
        // How far the face reaches inwards (against the outward normal) from the line.
        let mut reach: Vec<f64> = face.iter().map(|p| -(p - mid2).dot(&nl2)).collect();
        let depth = if reach.is_empty() {
            0.0
        } else {
            let k = ((reach.len() as f64 - 1.0) * 0.98).round() as usize;
            *reach.select_nth_unstable_by(k, f64::total_cmp).1
        }
        .max(0.0);
        let to3 = |v: Vector2<f64>| e1 * v.x + e2 * v.y;
        out.push(BoundaryEdge {
            point: Point3::from(o + to3(mid2)),
            dir: to3(dir2),
            extent: (-(hi - lo) / 2.0, (hi - lo) / 2.0),
            normal: n,
            outward: to3(nl2),
            depth,
            face_area,
            segment: s,
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::features::{FeatureParams, normals, segments};
    use shared_types::PointXyz;

    /// A rectangular plate 60 × 40 mm, 8 mm above the floor, seen straight down from 0.6 m.
    fn plate_seen_from_above() -> (Vec<PointXyz>, usize, usize) {
        let (w, h, f) = (320usize, 240usize, 700.0);
        let cam = Vector3::new(0.0, 0.0, 0.6);
        let mut pts = Vec::with_capacity(w * h);
        for j in 0..h {
            for i in 0..w {
                let d = Vector3::new((i as f64 - 160.0) / f, -(j as f64 - 120.0) / f, -1.0);
                let top = cam + d * ((cam.z - 0.008) / -d.z);
                let p = if top.x.abs() <= 0.03 && top.y.abs() <= 0.02 {
                    top
                } else {
                    cam + d * (cam.z / -d.z)
                };
                pts.push(PointXyz {
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                });
            }
        }
        (pts, w, h)
    }

    #[test]
    fn a_plate_seen_straight_down_ends_in_four_lines_at_its_outline() {
        let (pts, w, h) = plate_seen_from_above();
        let c = CloudView {
            points: &pts,
            width: w,
            height: h,
            camera: Point3::new(0.0, 0.0, 0.6),
            pixel_m: 1.0 / 700.0,
        };
        let fp = FeatureParams::default();
        let ns = normals(&c, &fp);
        let (segs, label) = segments(&c, &ns, &fp);
        let es = boundary_edges(&c, &segs, &label, &BoundaryParams::default());
        let top: Vec<_> = es
            .iter()
            .filter(|e| (e.point.z - 0.008).abs() < 0.001)
            .collect();
        assert_eq!(top.len(), 4, "{es:#?}");
        for e in &top {
            assert!(e.normal.z > 0.999);
            // Each line lies on the outline and points out of the plate.
            let on_x = (e.point.x.abs() - 0.03).abs() < 0.0012 && e.dir.y.abs() > 0.999;
            let on_y = (e.point.y.abs() - 0.02).abs() < 0.0012 && e.dir.x.abs() > 0.999;
            assert!(on_x || on_y, "{e:?}");
            assert!(e.outward.dot(&e.point.coords.xy().push(0.0)) > 0.0);
            // Within a normal baseline of the outline there are no normals, so the segment
            // (and with it the seen extent and area) falls a few mm short, never beyond.
            let (len, depth) = if on_x { (0.04, 0.06) } else { (0.06, 0.04) };
            assert!(e.length() > len - 0.01 && e.length() < len + 0.001, "{e:?}");
            assert!(e.depth > depth - 0.007 && e.depth < depth + 0.001, "{e:?}");
            assert!(
                e.face_area > 0.6 * 0.0024 && e.face_area < 1.02 * 0.0024,
                "{}",
                e.face_area
            );
        }
        // The floor does not end at the plate (the plate is in front of it).
        assert!(
            es.iter().all(|e| e.point.z > 0.004),
            "floor boundary: {:?}",
            es.iter().filter(|e| e.point.z < 0.004).collect::<Vec<_>>()
        );
    }
}
