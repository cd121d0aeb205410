//! Scene features (§4.1 steps 1–3): normals, planar segments, oriented edges.
//!
//! Organised clouds use the image grid: normals from the cross product of central differences,
//! segments by region growing over 4-neighbours (normal agreement + spatial connectivity: a Gauss
//! map clustering restricted to connected regions). Unorganised clouds get k-NN normals and
//! radius-based region growing through a kiddo KD-tree.

use domain::cloud::CloudView;
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Matrix3, Point3, SymmetricEigen, Vector3};
use shared_types::PointXyz;
use std::num::NonZero;

/// Feature extraction settings.
#[derive(Debug, Clone)]
pub struct FeatureParams {
    /// Baseline of the central differences for normals, metres (converted to pixels).
    pub normal_baseline_m: f64,
    /// Neighbours farther than this (along the ray) break a normal, metres.
    pub normal_max_jump_m: f64,
    /// Neighbouring normals must agree within this to grow a segment, radians.
    pub grow_angle_rad: f64,
    /// …and with the segment's mean normal within this, radians.
    pub segment_angle_rad: f64,
    /// …and lie within this of the segment's plane, metres.
    pub plane_tolerance_m: f64,
    /// Smallest segment kept, points.
    pub min_segment_points: usize,
    /// k of the k-NN normals (unorganised clouds).
    pub knn: usize,
    /// Segments whose borders come within this are adjacent, metres (converted to pixels).
    pub adjacency_m: f64,
    /// Radius for adjacency and growth in unorganised clouds, metres.
    pub radius_m: f64,
    /// A segment narrower than this (standard deviation across its long axis) is dropped, metres.
    pub min_segment_width_m: f64,
}

impl Default for FeatureParams {
    fn default() -> Self {
        Self {
            normal_baseline_m: 0.004,
            normal_max_jump_m: 0.004,
            grow_angle_rad: 10f64.to_radians(),
            segment_angle_rad: 15f64.to_radians(),
            plane_tolerance_m: 0.003,
            min_segment_points: 60,
            knn: 12,
            adjacency_m: 0.012,
            radius_m: 0.004,
            min_segment_width_m: 0.0015,
        }
    }
}

/// A planar segment.
#[derive(Debug, Clone)]
pub struct Segment {
    /// Point indices.
    pub indices: Vec<usize>,
    /// Unit normal (towards the camera).
    pub normal: Vector3<f64>,
    /// Centroid.
    pub centroid: Point3<f64>,
}

/// An oriented edge from two adjacent planes.
#[derive(Debug, Clone)]
pub struct SceneEdge {
    /// A point on the line (middle of the supported extent).
    pub point: Point3<f64>,
    /// Unit direction.
    pub dir: Vector3<f64>,
    /// Supported extent along `dir` from `point`: [lo, hi], metres.
    pub extent: (f64, f64),
    /// Normal of the first segment.
    pub n1: Vector3<f64>,
    /// Normal of the second segment.
    pub n2: Vector3<f64>,
    /// Convex (a ridge seen from the camera) or concave (a valley).
    pub convex: bool,
    /// Segment indices.
    pub segments: (usize, usize),
}

impl SceneEdge {
    /// Supported length, metres.
    pub fn length(&self) -> f64 {
        self.extent.1 - self.extent.0
    }
}

/// Points as KD-tree entries, invalid ones moved far away so indices stay those of the cloud.
fn far_for_invalid(points: &[PointXyz]) -> Vec<[f32; 3]> {
    points
        .iter()
        .map(|p| {
            if p.is_valid() {
                [p.x, p.y, p.z]
            } else {
                [1e9, 1e9, 1e9]
            }
        })
        .collect()
}

/// A unit normal towards the camera; `None` where undefined. Single precision: it halves the
/// memory the region growing streams through, and f32 resolves a 4 mm baseline far below the
/// sensor noise.
pub type Normal = Option<Vector3<f32>>;

/// Per-point normals.
pub fn normals(cloud: &CloudView, p: &FeatureParams) -> Vec<Normal> {
    if cloud.organised() {
        organised_normals(cloud, p)
    } else {
        knn_normals(cloud, p)
    }
}

fn organised_normals(c: &CloudView, prm: &FeatureParams) -> Vec<Normal> {
    let (w, h) = (c.width, c.height);
    let k = c.px(prm.normal_baseline_m);
    let mut out = vec![None; w * h];
    let camera: Vector3<f32> = c.camera.coords.cast();
    let j2 = (prm.normal_max_jump_m * prm.normal_max_jump_m) as f32;
    // The central differences' normal, or `Err(true)` where all four neighbours returned but
    // the differences cross a depth jump (the patch below may give one there), `Err(false)`
    // where they cannot.
    let central = |i: usize| -> Result<Vector3<f32>, bool> {
        let (Some(p0), Some(l), Some(r), Some(d), Some(uu)) = (
            c.point_f32(i),
            c.point_f32(i - k),
            c.point_f32(i + k),
            c.point_f32(i - k * w),
            c.point_f32(i + k * w),
        ) else {
            return Err(false);
        };
        // On a surface the second difference is ~0; across a depth discontinuity it is the
        // size of the jump.
        if (r - p0 - (p0 - l)).norm_squared() > j2 || (uu - p0 - (p0 - d)).norm_squared() > j2 {
            return Err(true);
        }
        let n = (r - l).cross(&(uu - d)).try_normalize(1e-20).ok_or(false)?;
        Ok(if n.dot(&(camera - p0)) < 0.0 { -n } else { n })
    };
    // Where the differences cross a depth jump: the plane of the window's points within 1.5
    // baselines of the pixel in space (a jump's far side is not), if they spread in two
    // directions and lie flat. Why: a face narrower than two baselines (the 6 mm top of a
    // plate standing on edge, seen from above) had no pixel with a normal, so no segment.
    let r2 = (1.5 * prm.normal_baseline_m).powi(2) as f32;
    let patch_normal = |i: usize| -> Normal {
        let p0 = c.point_f32(i)?;
        let (u0, v0) = ((i % w) as isize, (i / w) as isize);
        let kk = k as isize;
        // The scatter about the pixel itself (no allocation: this runs for every pixel beside
        // a jump).
        let (mut n_pts, mut sum, mut sq) =
            (0usize, Vector3::<f64>::zeros(), Matrix3::<f64>::zeros());
        // Every other pixel of the window: a quarter of the look-ups, and a 6 mm face still
        // gives eight of them.
        let step = if kk >= 3 { 2 } else { 1 };
        for dv in (-kk..=kk).step_by(step) {
            for du in (-kk..=kk).step_by(step) {
                let (u, v) = (u0 + du, v0 + dv);
                if u < 0 || v < 0 || u >= w as isize || v >= h as isize {
                    continue;
                }
                if let Some(q) = c.point_f32(v as usize * w + u as usize)
                    && (q - p0).norm_squared() <= r2
                {
                    let d: Vector3<f64> = (q - p0).cast();
                    n_pts += 1;
                    sum += d;
                    sq += d * d.transpose();
                }
            }
        }
        if n_pts < 6 {
            return None;
        }
        let mean = sum / n_pts as f64;
        let scatter = sq / n_pts as f64 - mean * mean.transpose();
        let (n, var) = smallest_axis(&scatter)?;
        // Spread across the face at least a millimetre each way, and flat: the smallest spread
        // a twentieth of the other two (a step's two levels are not).
        if var[1] < 1e-6 || var[0] > 0.05 * var[1] {
            return None;
        }
        let n: Vector3<f32> = n.cast();
        Some(if n.dot(&(camera - p0)) < 0.0 { -n } else { n })
    };
    // The patch only beside a jump: beside a hole in the returns the window has little to
    // offer, and those pixels are many.
    let normal_at = |i: usize| -> Normal {
        match central(i) {
            Ok(n) => Some(n),
            Err(true) => patch_normal(i),
            Err(false) => None,
        }
    };
    if h <= 2 * k || w <= 2 * k {
        return out;
    }
    // Rows are independent: split them over two threads.
    let rows: Vec<(usize, &mut [Normal])> = out.chunks_mut(w).enumerate().collect();
    let half = rows.len() / 2;
    let mut rows = rows;
    let second = rows.split_off(half);
    let work = |chunk: Vec<(usize, &mut [Normal])>| {
        for (v, row) in chunk {
            if v < k || v + k >= h {
                continue;
            }
            for (u, slot) in row.iter_mut().enumerate().take(w - k).skip(k) {
                *slot = normal_at(v * w + u);
            }
        }
    };
    let _ = crossbeam::scope(|s| {
        s.spawn(|_| work(second));
        work(rows);
    });
    out
}

/// PCA plane of a set of points: (normal = smallest-eigenvalue eigenvector, centroid, variances
/// along the three principal axes, smallest first).
pub fn pca(
    points: impl Iterator<Item = Vector3<f64>>,
) -> Option<(Vector3<f64>, Vector3<f64>, [f64; 3])> {
    let pts: Vec<_> = points.collect();
    if pts.len() < 3 {
        return None;
    }
    let c = pts.iter().sum::<Vector3<f64>>() / pts.len() as f64;
    let mut m = Matrix3::zeros();
    for p in &pts {
        let d = p - c;
        m += d * d.transpose();
    }
    m /= pts.len() as f64;
    Some(plane_of_scatter(m, c))
}

/// The plane of a scatter matrix (covariance) about `centroid`: (normal, centroid, variances
/// smallest first).
fn plane_of_scatter(
    m: Matrix3<f64>,
    centroid: Vector3<f64>,
) -> (Vector3<f64>, Vector3<f64>, [f64; 3]) {
    let e = SymmetricEigen::new(m);
    let mut idx = [0usize, 1, 2];
    idx.sort_by(|&a, &b| e.eigenvalues[a].total_cmp(&e.eigenvalues[b]));
    let var = [
        e.eigenvalues[idx[0]],
        e.eigenvalues[idx[1]],
        e.eigenvalues[idx[2]],
    ];
    (e.eigenvectors.column(idx[0]).into_owned(), centroid, var)
}

/// The eigenvalues of a symmetric 3 × 3 scatter matrix (smallest first) and the unit axis of the
/// smallest, in closed form (the trigonometric solution of the characteristic cubic): a few
/// dozen flops, where `SymmetricEigen`'s iterations cost 5–8 ms more per frame on this machine's
/// bench, and this runs for every pixel beside a depth jump. `None` when that axis is not defined (two smallest equal).
fn smallest_axis(m: &Matrix3<f64>) -> Option<(Vector3<f64>, [f64; 3])> {
    let p1 = m[(0, 1)].powi(2) + m[(0, 2)].powi(2) + m[(1, 2)].powi(2);
    let q = m.trace() / 3.0;
    let p2 = (m[(0, 0)] - q).powi(2) + (m[(1, 1)] - q).powi(2) + (m[(2, 2)] - q).powi(2) + 2.0 * p1;
    let p = (p2 / 6.0).sqrt();
    // A zero or NaN scatter has no axis.
    if p.is_nan() || p <= 0.0 {
        return None;
    }
    let b = (m - Matrix3::identity() * q) / p;
    let r = (b.determinant() / 2.0).clamp(-1.0, 1.0);
    let phi = r.acos() / 3.0;
    let largest = q + 2.0 * p * phi.cos();
    let smallest = q + 2.0 * p * (phi + 2.0 * std::f64::consts::FRAC_PI_3).cos();
    let middle = 3.0 * q - largest - smallest;
    // The smallest's axis is orthogonal to every row of m − λ I: the longest cross product of
    // two rows is the best conditioned.
    let a = m - Matrix3::identity() * smallest;
    let (r0, r1, r2) = (
        a.row(0).transpose(),
        a.row(1).transpose(),
        a.row(2).transpose(),
    );
    let axis = [r0.cross(&r1), r0.cross(&r2), r1.cross(&r2)]
        .into_iter()
        .max_by(|x, y| x.norm_squared().total_cmp(&y.norm_squared()))?;
    let axis = axis.try_normalize(1e-30)?;
    Some((axis, [smallest, middle, largest]))
}

fn knn_normals(c: &CloudView, prm: &FeatureParams) -> Vec<Normal> {
    let valid: Vec<usize> = (0..c.points.len())
        .filter(|&i| c.points[i].is_valid())
        .collect();
    let mut out = vec![None; c.points.len()];
    if valid.len() < prm.knn {
        return out;
    }
    let pts: Vec<[f32; 3]> = valid
        .iter()
        .map(|&i| [c.points[i].x, c.points[i].y, c.points[i].z])
        .collect();
    let Ok(tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&pts) else {
        return out;
    };
    let Some(k) = NonZero::new(prm.knn) else {
        return out;
    };
    let normal_at = |vi: &usize| -> Normal {
        let nn = tree
            .query(&pts[*vi])
            .nearest_n::<SquaredEuclidean<f32>>(k)
            .execute();
        let (n, _, var) = pca(nn.iter().map(|r| {
            let q = pts[r.item as usize];
            Vector3::new(q[0] as f64, q[1] as f64, q[2] as f64)
        }))?;
        if var[0] > 0.05 * var[2] {
            return None; // not planar enough here (an edge or noise)
        }
        let p0 = Vector3::new(pts[*vi][0] as f64, pts[*vi][1] as f64, pts[*vi][2] as f64);
        Some(if n.dot(&(c.camera.coords - p0)) < 0.0 {
            -n.cast()
        } else {
            n.cast()
        })
    };
    let order: Vec<usize> = (0..valid.len()).collect();
    for (vi, n) in par_map(&order, 2, normal_at).into_iter().enumerate() {
        out[valid[vi]] = n;
    }
    out
}

/// `f` over `items` on up to `threads` threads, results in order. Items are handed out in small
/// runs as threads get free, not in one contiguous share each: the items of a search differ
/// widely in cost (a candidate that gets the turned-posture check costs several of one that does
/// not), and with fixed shares one thread sat idle while the other finished.
pub(crate) fn par_map<T: Sync, R: Send>(
    items: &[T],
    threads: usize,
    f: impl Fn(&T) -> R + Sync,
) -> Vec<R> {
    use std::sync::atomic::{AtomicUsize, Ordering};
    let threads = threads.clamp(1, items.len().max(1));
    if threads == 1 {
        return items.iter().map(f).collect();
    }
    // Runs of about an eighth of a thread's share: few enough hand-outs for cheap items.
    let run = (items.len() / (threads * 8)).max(1);
    let next = AtomicUsize::new(0);
    let (f, next) = (&f, &next);
    let mut parts: Vec<Vec<(usize, R)>> = Vec::with_capacity(threads);
    let _ = crossbeam::scope(|s| {
        let handles: Vec<_> = (0..threads)
            .map(|_| {
                s.spawn(move |_| {
                    let mut out = Vec::new();
                    loop {
                        let start = next.fetch_add(run, Ordering::Relaxed);
                        if start >= items.len() {
                            break;
                        }
                        for (i, item) in items.iter().enumerate().skip(start).take(run) {
                            out.push((i, f(item)));
                        }
                    }
                    out
                })
            })
            .collect();
        for h in handles {
            if let Ok(v) = h.join() {
                parts.push(v);
            }
        }
    });
    let mut all: Vec<(usize, R)> = parts.into_iter().flatten().collect();
    all.sort_unstable_by_key(|x| x.0);
    all.into_iter().map(|x| x.1).collect()
}

/// `a` on this thread while `b` runs on a second one; `None` if the second thread failed.
pub(crate) fn on_two_threads<A, B: Send>(
    a: impl FnOnce() -> A,
    b: impl FnOnce() -> B + Send,
) -> Option<(A, B)> {
    crossbeam::scope(|s| {
        let second = s.spawn(|_| b());
        let first = a();
        second.join().ok().map(|b| (first, b))
    })
    .ok()
    .flatten()
}

/// Planar segments by region growing; also returns the segment label of every point
/// (`usize::MAX` = none).
pub fn segments(
    c: &CloudView,
    normals: &[Normal],
    prm: &FeatureParams,
) -> (Vec<Segment>, Vec<usize>) {
    let n = c.points.len();
    let mut label = vec![usize::MAX; n];
    let mut segs = Vec::new();
    let tree = (!c.organised()).then(|| {
        let pts = far_for_invalid(c.points);
        (ImmutableKdTree::<f32, 3>::new_from_slice(&pts).ok(), pts)
    });
    let cos_grow = prm.grow_angle_rad.cos() as f32;
    let cos_seg = prm.segment_angle_rad.cos() as f32;
    let mut stack = Vec::new();
    let mut members = Vec::new();
    for seed in 0..n {
        if label[seed] != usize::MAX || normals[seed].is_none() {
            continue;
        }
        let id = segs.len();
        members.clear();
        stack.clear();
        stack.push(seed);
        label[seed] = id;
        // Sums in f64 (a segment can have 10⁵ points), tests in f32. The point sums are taken
        // about the seed, so the scatter matrix from them keeps its precision: the plane comes
        // from these moments without a second pass over the members.
        let mut sum_n = Vector3::<f64>::zeros();
        let mut sum_p = Vector3::<f64>::zeros();
        let mut sum_pp = Matrix3::<f64>::zeros();
        let origin = c.point(seed).unwrap_or_else(Vector3::zeros);
        let (mut mean_n, mut mean_p) = (Vector3::<f32>::zeros(), Vector3::<f32>::zeros());
        while let Some(i) = stack.pop() {
            members.push(i);
            let (Some(ni), Some(pi)) = (normals[i], c.point_f32(i)) else {
                continue;
            };
            sum_n += ni.cast::<f64>();
            let d = pi.cast::<f64>() - origin;
            sum_p += d;
            sum_pp += d * d.transpose();
            // The segment's plane moves little once it has a few dozen points: refresh it at
            // every point while small, then every 16th.
            if members.len() < 64 || members.len() % 16 == 0 {
                mean_n = sum_n.normalize().cast();
                mean_p = (origin + sum_p / members.len() as f64).cast();
            }
            let tol = (prm.plane_tolerance_m.max(0.0) + if members.len() < 20 { 0.01 } else { 0.0 })
                as f32;
            let mut try_push = |j: usize, stack: &mut Vec<usize>| {
                if label[j] != usize::MAX {
                    return;
                }
                let (Some(nj), Some(pj)) = (normals[j], c.point_f32(j)) else {
                    return;
                };
                if nj.dot(&ni) >= cos_grow
                    && nj.dot(&mean_n) >= cos_seg
                    && ((pj - mean_p).dot(&mean_n)).abs() <= tol
                    && (pj - pi).norm_squared() < 1e-4
                {
                    label[j] = id;
                    stack.push(j);
                }
            };
            if c.organised() {
                // The row neighbours go on the stack last, so the growth runs along rows: the
                // next pixels' label, normal and point share cache lines with this one's.
                let (u, v, w) = (i % c.width, i / c.width, c.width);
                if v > 0 {
                    try_push(i - w, &mut stack);
                }
                if v + 1 < c.height {
                    try_push(i + w, &mut stack);
                }
                if u > 0 {
                    try_push(i - 1, &mut stack);
                }
                if u + 1 < w {
                    try_push(i + 1, &mut stack);
                }
            } else if let Some((Some(t), pts)) = &tree {
                let r2 = (prm.radius_m * prm.radius_m) as f32;
                for r in t
                    .query(&pts[i])
                    .within::<SquaredEuclidean<f32>>(r2)
                    .execute()
                {
                    try_push(r.item as usize, &mut stack);
                }
            }
        }
        let plane = (members.len() >= prm.min_segment_points)
            .then(|| {
                let k = members.len() as f64;
                let mean = sum_p / k;
                plane_of_scatter(sum_pp / k - mean * mean.transpose(), origin + mean)
            })
            // A strip (one pixel wide along a ridge) is not a plane: its normal is undefined.
            .filter(|(_, _, var)| var[1].sqrt() >= prm.min_segment_width_m);
        let Some((mut normal, centroid, _)) = plane else {
            for &m in &members {
                label[m] = usize::MAX - 1; // visited, not a segment
            }
            continue;
        };
        if normal.dot(&(c.camera.coords - centroid)) < 0.0 {
            normal = -normal;
        }
        segs.push(Segment {
            indices: std::mem::take(&mut members),
            normal,
            centroid: Point3::from(centroid),
        });
    }
    for l in &mut label {
        if *l == usize::MAX - 1 {
            *l = usize::MAX;
        }
    }
    (segs, label)
}

/// Oriented edges where two adjacent segments meet at an angle between 30° and 150°.
pub fn edges(
    c: &CloudView,
    segs: &[Segment],
    label: &[usize],
    prm: &FeatureParams,
) -> Vec<SceneEdge> {
    // Border points per adjacent pair.
    let mut pairs: std::collections::HashMap<(usize, usize), Vec<usize>> =
        std::collections::HashMap::new();
    let mut add = |a: usize, b: usize, i: usize, j: usize| {
        if a == b || a >= segs.len() || b >= segs.len() {
            return;
        }
        let key = (a.min(b), a.max(b));
        let v = pairs.entry(key).or_default();
        v.push(i);
        v.push(j);
    };
    if c.organised() {
        let (w, h) = (c.width, c.height);
        let r = c.px(prm.adjacency_m).max(2);
        for v in 0..h {
            for u in 0..w {
                let i = v * w + u;
                let a = label[i];
                if a == usize::MAX {
                    continue;
                }
                if u + r < w {
                    add(a, label[i + r], i, i + r);
                }
                if v + r < h {
                    add(a, label[i + r * w], i, i + r * w);
                }
            }
        }
    } else {
        let pts = far_for_invalid(c.points);
        if let Ok(t) = ImmutableKdTree::<f32, 3>::new_from_slice(&pts) {
            let r2 = (4.0 * prm.radius_m * prm.radius_m) as f32;
            // Every third labelled point asks for its neighbours: a border is still sampled
            // every ~2 mm, for a third of the (dominant) radius queries.
            let askers: Vec<usize> = (0..pts.len())
                .filter(|&i| label[i] != usize::MAX)
                .step_by(3)
                .collect();
            let across = |&i: &usize| -> Vec<usize> {
                t.query(&pts[i])
                    .within::<SquaredEuclidean<f32>>(r2)
                    .execute()
                    .iter()
                    .map(|r| r.item as usize)
                    .filter(|&j| label[j] != usize::MAX && label[j] != label[i])
                    .collect()
            };
            for (i, js) in askers.iter().zip(par_map(&askers, 2, across)) {
                for j in js {
                    add(label[*i], label[j], *i, j);
                }
            }
        }
    }
    let mut out = Vec::new();
    let mut keys: Vec<_> = pairs.keys().copied().collect();
    keys.sort_unstable();
    for (a, b) in keys {
        let border = &pairs[&(a, b)];
        if border.len() < 10 {
            continue;
        }
        let (sa, sb) = (&segs[a], &segs[b]);
        let ang = sa.normal.angle(&sb.normal);
        if !(30f64.to_radians()..=150f64.to_radians()).contains(&ang) {
            continue;
        }
        let (n1, n2) = (sa.normal, sb.normal);
        let (d1, d2) = (n1.dot(&sa.centroid.coords), n2.dot(&sb.centroid.coords));
        let dir = n1.cross(&n2).normalize();
        let n12 = n1.dot(&n2);
        let det = 1.0 - n12 * n12;
        let p0 = (n1 * (d1 - d2 * n12) + n2 * (d2 - d1 * n12)) / det;
        // Border points near the line define the supported extent.
        let ts: Vec<f64> = border
            .iter()
            .filter_map(|&i| c.point(i))
            .filter(|q| {
                let d = q - p0;
                (d - dir * d.dot(&dir)).norm() < 0.006
            })
            .map(|q| (q - p0).dot(&dir))
            .collect();
        if ts.len() < 6 {
            continue;
        }
        let mut ts = ts;
        ts.sort_by(|x, y| x.total_cmp(y));
        // Robust ends: drop the outer 2 % on each side.
        let k = ts.len() / 50;
        let (lo, hi) = (ts[k], ts[ts.len() - 1 - k]);
        if hi - lo < 0.008 {
            continue;
        }
        let mid = (lo + hi) / 2.0;
        let point = Point3::from(p0 + dir * mid);
        // A ridge: each segment lies behind the other's plane.
        let convex = (sb.centroid - point).dot(&n1) < 0.0 && (sa.centroid - point).dot(&n2) < 0.0;
        out.push(SceneEdge {
            point,
            dir,
            extent: (lo - mid, hi - mid),
            n1,
            n2,
            convex,
            segments: (a, b),
        });
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// An organised view of a synthetic scene given as a depth function of the pixel.
    pub(crate) fn render(
        w: usize,
        h: usize,
        f: f64,
        depth: impl Fn(f64, f64) -> Option<f64>,
    ) -> Vec<PointXyz> {
        // Camera at (0,0,1) looking down: x right, y = −base y.
        let mut v = Vec::with_capacity(w * h);
        for j in 0..h {
            for i in 0..w {
                let (x, y) = (
                    (i as f64 - w as f64 / 2.0) / f,
                    (j as f64 - h as f64 / 2.0) / f,
                );
                match depth(x, y) {
                    Some(z) => v.push(PointXyz {
                        x: (x * z) as f32,
                        y: (-y * z) as f32,
                        z: (1.0 - z) as f32,
                    }),
                    None => v.push(PointXyz::NAN),
                }
            }
        }
        v
    }

    #[test]
    fn normals_of_a_known_plane() {
        // The plane z = 0.1 x (tilted about y), seen from above.
        let pts = render(80, 60, 100.0, |x, _| Some(1.0 / (1.0 + 0.1 * x)));
        let c = CloudView {
            points: &pts,
            width: 80,
            height: 60,
            camera: Point3::new(0.0, 0.0, 1.0),
            pixel_m: 0.01,
        };
        let ns = normals(&c, &FeatureParams::default());
        let expect = Vector3::new(-0.1, 0.0, 1.0).normalize();
        let got: Vec<_> = ns.iter().flatten().collect();
        assert!(got.len() > 60 * 80 / 2);
        for n in got {
            assert!(n.cast::<f64>().angle(&expect) < 1e-3, "{n:?}");
        }
        // Unorganised: k-NN normals agree.
        let c2 = CloudView {
            points: &pts,
            width: pts.len(),
            height: 1,
            camera: Point3::new(0.0, 0.0, 1.0),
            pixel_m: 0.0,
        };
        let ns2 = normals(&c2, &FeatureParams::default());
        let good = ns2
            .iter()
            .flatten()
            .filter(|n| n.cast::<f64>().angle(&expect) < 0.01)
            .count();
        assert!(good > pts.len() * 9 / 10, "{good}");
    }

    #[test]
    fn a_face_narrower_than_two_baselines_gets_normals() {
        // A strip 6 mm wide, 40 mm above the floor, seen straight down from 1 m with 1 mm
        // pixels (the top of a plate standing on edge): every central difference of the 4 mm
        // baseline crosses one of its edges, so only the patch fallback can give it normals.
        let (w, h, f) = (120usize, 100usize, 1000.0);
        let on_strip = |x: f64| (x * 0.96).abs() < 0.003;
        let pts = render(w, h, f, |x, _| Some(if on_strip(x) { 0.96 } else { 1.0 }));
        let c = CloudView {
            points: &pts,
            width: w,
            height: h,
            camera: Point3::new(0.0, 0.0, 1.0),
            pixel_m: 0.001,
        };
        let ns = normals(&c, &FeatureParams::default());
        let (mut strip, mut with_normal) = (0, 0);
        for j in 10..h - 10 {
            for i in 0..w {
                let x = (i as f64 - w as f64 / 2.0) / f;
                if !on_strip(x) {
                    continue;
                }
                strip += 1;
                if let Some(n) = ns[j * w + i] {
                    with_normal += 1;
                    assert!(n.cast::<f64>().angle(&Vector3::z()) < 0.02, "{n:?}");
                }
            }
        }
        assert!(strip > 300, "{strip}");
        assert!(with_normal * 10 >= strip * 9, "{with_normal} of {strip}");
        // Nothing beside the strip averages its two levels: every normal on the image is up.
        for n in ns.iter().flatten() {
            assert!(n.cast::<f64>().angle(&Vector3::z()) < 0.02, "{n:?}");
        }
    }

    #[test]
    fn the_closed_form_axis_agrees_with_the_iterative_one() {
        use rand::{Rng, SeedableRng};
        let mut rng = rand::rngs::StdRng::seed_from_u64(7);
        for _ in 0..500 {
            // Scatters like a pixel's window: spreads of millimetres, a thin third axis.
            let rot = nalgebra::Rotation3::from_scaled_axis(Vector3::new(
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
                rng.random_range(-3.0..3.0),
            ));
            let d = Matrix3::from_diagonal(&Vector3::new(
                rng.random_range(1e-9..1e-7),
                rng.random_range(1e-6..1e-5),
                rng.random_range(1e-5..4e-5),
            ));
            let m = rot.matrix() * d * rot.matrix().transpose();
            let (n0, _, v0) = plane_of_scatter(m, Vector3::zeros());
            let (n1, v1) = smallest_axis(&m).expect("a defined axis");
            assert!(n0.dot(&n1).abs() > 1.0 - 1e-9, "{n0:?} {n1:?}");
            for k in 0..3 {
                assert!((v0[k] - v1[k]).abs() < 1e-12, "{v0:?} {v1:?}");
            }
        }
        assert!(smallest_axis(&Matrix3::zeros()).is_none());
    }

    fn cuboid_scene() -> (Vec<PointXyz>, Point3<f64>) {
        // The floor at z = 0 and a box [−0.05,0.05]×[−0.04,0.04]×[0,0.06] rotated 30° about z,
        // seen obliquely from a camera at (0.3, 0.2, 0.8) so three faces are visible.
        let cam = Point3::new(0.25, 0.45, 0.8);
        let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5);
        let look = (Point3::new(0.0, 0.0, 0.03) - cam).normalize();
        let x = (-Vector3::y()).cross(&look).normalize();
        let y = look.cross(&x);
        let (w, h, f) = (240usize, 200usize, 700.0);
        let mut pts = Vec::new();
        for j in 0..h {
            for i in 0..w {
                let d = (x * ((i as f64 - w as f64 / 2.0) / f)
                    + y * ((j as f64 - h as f64 / 2.0) / f)
                    + look)
                    .normalize();
                // Ray-box (slab) in the box frame, then the floor.
                let o = rot.inverse() * cam.coords;
                let dd = rot.inverse() * d;
                let (lo, hi) = (
                    Vector3::new(-0.05, -0.04, 0.0),
                    Vector3::new(0.05, 0.04, 0.06),
                );
                let (mut t0, mut t1) = (0.0f64, f64::MAX);
                for k in 0..3 {
                    let (a, b) = ((lo[k] - o[k]) / dd[k], (hi[k] - o[k]) / dd[k]);
                    t0 = t0.max(a.min(b));
                    t1 = t1.min(a.max(b));
                }
                let t = if t0 <= t1 { t0 } else { -cam.z / d.z };
                let p = cam.coords + d * t;
                pts.push(PointXyz {
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                });
            }
        }
        (pts, cam)
    }

    #[test]
    fn a_cuboid_gives_three_faces_and_their_edges() {
        let (pts, cam) = cuboid_scene();
        let c = CloudView {
            points: &pts,
            width: 240,
            height: 200,
            camera: cam,
            pixel_m: 0.9 / 700.0,
        };
        let p = FeatureParams::default();
        let ns = normals(&c, &p);
        let (segs, label) = segments(&c, &ns, &p);
        // Floor + three visible box faces.
        let rot = nalgebra::Rotation3::from_axis_angle(&Vector3::z_axis(), 0.5);
        let faces = [Vector3::z(), rot * Vector3::x(), rot * Vector3::y()];
        for f in faces {
            assert!(
                segs.iter().any(|s| s.normal.angle(&f) < 0.02),
                "no segment with normal {f:?}: {:?}",
                segs.iter()
                    .map(|s| (s.normal, s.indices.len()))
                    .collect::<Vec<_>>()
            );
        }
        // The box's three visible faces meet in three convex edges (top edges and a vertical one).
        let es = edges(&c, &segs, &label, &p);
        let convex: Vec<_> = es.iter().filter(|e| e.convex).collect();
        assert!(convex.len() >= 3, "{es:?}");
        let vertical = rot * Vector3::z();
        assert!(
            convex.iter().any(|e| e.dir.cross(&vertical).norm() < 0.02
                && e.length() > 0.035
                && e.length() < 0.066),
            "{convex:?}"
        );
    }

    #[test]
    fn the_edge_of_two_known_planes() {
        // Two planes meeting at x = 0: z = 0.1 + 0.5 x for x < 0 and z = 0.1 - 0.5 x for x > 0 (a ridge).
        let cam = Point3::new(0.0, 0.0, 1.0);
        let mut pts = Vec::new();
        let (w, h, f) = (120usize, 100usize, 900.0);
        for j in 0..h {
            for i in 0..w {
                let (dx, dy) = ((i as f64 - 60.0) / f, (j as f64 - 50.0) / f);
                let d = Vector3::new(dx, -dy, -1.0);
                // The roof z = 0.1 - 0.5 |x| hit by the ray cam + t d.
                let t = 0.9 / (1.0 - 0.5 * dx.abs());
                let p = cam.coords + d * t;
                pts.push(PointXyz {
                    x: p.x as f32,
                    y: p.y as f32,
                    z: p.z as f32,
                });
            }
        }
        let c = CloudView {
            points: &pts,
            width: w,
            height: h,
            camera: cam,
            pixel_m: 0.9 / 900.0,
        };
        let p = FeatureParams::default();
        let ns = normals(&c, &p);
        let (segs, label) = segments(&c, &ns, &p);
        assert_eq!(
            segs.len(),
            2,
            "{:?}",
            segs.iter().map(|s| s.normal).collect::<Vec<_>>()
        );
        let es = edges(&c, &segs, &label, &p);
        assert_eq!(es.len(), 1);
        let e = &es[0];
        assert!(e.convex);
        assert!(e.dir.cross(&Vector3::y()).norm() < 1e-3, "{:?}", e.dir);
        assert!(
            e.point.x.abs() < 5e-4 && (e.point.z - 0.1).abs() < 5e-4,
            "{:?}",
            e.point
        );
        assert!((e.n1.angle(&e.n2) - 2.0 * 0.5f64.atan()).abs() < 0.01);
    }
}
