//! Evidence beyond the signature that the gate weighs, computed from the cloud at the matched
//! posture: scene normals against the model's, observed points inside the solid, and whether the
//! scene's surfaces carry on beyond the part's outline in the image (a larger object that the
//! model sits inside: a part 20 % larger than its model, or a piece of a bigger part).

use domain::cloud::CloudView;
use domain::model::Model;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::query::PointQueryWithLocation;
use shared_types::Intrinsics;

/// The names of the classifier's features, in the order of [`Evidence::features`].
pub const FEATURES: [&str; 12] = [
    "dissimilarity",
    "rho-mm",
    "filtered",
    "hidden-shallow",
    "seen-through",
    "supported",
    "continuation",
    "normal-disagreement",
    "inside",
    "xi-0.5mm",
    "log-sigma-position-mm",
    "log-visible-points",
];

/// Everything the gate knows about one matched posture.
#[derive(Debug, Clone, Default, PartialEq)]
pub struct Evidence {
    /// Signature dissimilarity to the ideal (§4.2).
    pub dissimilarity: f64,
    /// The matcher's ρ, mm.
    pub rho_mm: f64,
    /// Fraction of the model filtered out (not visible).
    pub filtered: f64,
    /// Of the camera-facing model points, the share hidden less than 8 mm behind an observed
    /// surface: the model would lie inside what the camera saw (a larger object), unless a thin
    /// part lies on it.
    pub hidden_shallow: f64,
    /// Of the visible model points, the share where the camera saw through (free space where
    /// the model claims surface).
    pub seen_through: f64,
    /// Of the visible model points, the share within 1 mm of the scene.
    pub supported: f64,
    /// Of the image pixels in a ring just outside the part's outline, the share where the scene
    /// continues one of the part's visible faces.
    pub continuation: f64,
    /// 1 − mean |cos| between model and scene normals at supported points.
    pub normal_disagreement: f64,
    /// Observed points deeper than 3 mm inside the solid, per visible model point.
    pub inside: f64,
    /// The signature at 0.5 mm.
    pub xi_05: f64,
    /// The detection's own 1-σ position uncertainty, mm.
    pub sigma_position_mm: f64,
    /// Visible model points.
    pub visible: usize,
}

impl Evidence {
    /// The feature vector of [`FEATURES`].
    pub fn features(&self) -> Vec<f64> {
        vec![
            self.dissimilarity,
            self.rho_mm,
            self.filtered,
            self.hidden_shallow,
            self.seen_through,
            self.supported,
            self.continuation,
            self.normal_disagreement,
            self.inside,
            self.xi_05,
            self.sigma_position_mm.max(0.01).ln(),
            (self.visible.max(1) as f64).ln(),
        ]
    }
}

/// The pixel (u, v) of a base-frame point, if in front of the camera and inside the image.
pub fn pixel(
    view: &CloudView,
    k: &Intrinsics,
    camera_from_base: &Isometry3<f64>,
    p: &Point3<f64>,
) -> Option<(usize, usize)> {
    let c = camera_from_base * p;
    if c.z <= 0.0 || k.fx <= 0.0 {
        return None;
    }
    let u = (k.fx * c.x / c.z + k.cx).round();
    let v = (k.fy * c.y / c.z + k.cy).round();
    (u >= 0.0 && v >= 0.0 && (u as usize) < view.width && (v as usize) < view.height)
        .then_some((u as usize, v as usize))
}

fn at(view: &CloudView, u: usize, v: usize) -> Option<Vector3<f64>> {
    let q = *view.points.get(v * view.width + u)?;
    q.is_valid()
        .then(|| Vector3::new(q.x as f64, q.y as f64, q.z as f64))
}

/// The scene's normal at pixel (u, v) from central differences `k` pixels wide (organised
/// clouds), `None` where a neighbour is missing.
pub fn scene_normal(view: &CloudView, u: usize, v: usize, k: usize) -> Option<Vector3<f64>> {
    if u < k || v < k || u + k >= view.width || v + k >= view.height {
        return None;
    }
    let (l, r) = (at(view, u - k, v)?, at(view, u + k, v)?);
    let (d, up) = (at(view, u, v - k)?, at(view, u, v + k)?);
    (r - l).cross(&(up - d)).try_normalize(1e-18)
}

/// The scene's point-to-plane noise around `centre` (1 σ, metres), measured on the frame itself:
/// at about 2 300 pixels within `radius_m` of it in the image, the second difference of the
/// points 1.5 mm to either side (along the rows and the columns) taken along the local normal.
/// On any plane, however steep or foreshortened, that is zero; with independent noise of σ on
/// each point it is N(0, 6 σ²), so σ = 1.4826 · median |·| / √6. Depth jumps and edges give
/// large values, beyond 3 mm they are left out and the median ignores the rest of them. `None`
/// for an unorganised cloud or fewer than 100 measurable pixels. Why: the gate compares
/// distances with what its calibration saw; a camera noisier or smoother than the calibration's
/// shifts every right match's distances, and the frame says by how much.
pub fn surface_noise_m(
    view: &CloudView,
    k: &Intrinsics,
    camera_from_base: &Isometry3<f64>,
    centre: &Point3<f64>,
    radius_m: f64,
) -> Option<f64> {
    let c = camera_from_base * centre;
    if !view.organised() || k.fx <= 0.0 || c.z <= 0.0 {
        return None;
    }
    let (u0, v0) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
    let r = (k.fx * radius_m / c.z).clamp(8.0, 400.0);
    let s = view.px(0.0015).max(1);
    let stride = ((2.0 * r) / 48.0).max(1.0) as usize;
    let (w, h) = (view.width, view.height);
    if w <= 2 * s || h <= 2 * s {
        return None;
    }
    let clamp = |x: f64, hi: usize| (x.round().max(s as f64) as usize).min(hi - 1 - s);
    let (ua, ub) = (clamp(u0 - r, w), clamp(u0 + r, w));
    let (va, vb) = (clamp(v0 - r, h), clamp(v0 + r, h));
    let mut res = Vec::with_capacity(4800);
    for v in (va..=vb).step_by(stride) {
        for u in (ua..=ub).step_by(stride) {
            let (Some(p), Some(l), Some(rr), Some(d), Some(up)) = (
                at(view, u, v),
                at(view, u - s, v),
                at(view, u + s, v),
                at(view, u, v - s),
                at(view, u, v + s),
            ) else {
                continue;
            };
            let Some(n) = (rr - l).cross(&(up - d)).try_normalize(1e-18) else {
                continue;
            };
            for e in [l + rr - 2.0 * p, d + up - 2.0 * p] {
                let x = e.dot(&n).abs();
                if x < 0.003 {
                    res.push(x);
                }
            }
        }
    }
    if res.len() < 100 {
        return None;
    }
    let m = res.len() / 2;
    let (_, med, _) = res.select_nth_unstable_by(m, f64::total_cmp);
    Some(1.4826 * *med / 6f64.sqrt())
}

/// Observed points deeper than `depth_m` inside the solid at `pose`, per `visible` point.
/// `near` are scene points around the part (base frame).
pub fn inside(
    model: &Model,
    pose: &Isometry3<f64>,
    near: &[[f32; 3]],
    visible: usize,
    depth_m: f64,
) -> f64 {
    let part_from_base = pose.inverse();
    // Every other point: the share, not the exact count, matters.
    let n = near
        .iter()
        .step_by(2)
        .filter(|t| {
            let q = part_from_base * Point3::new(t[0] as f64, t[1] as f64, t[2] as f64);
            let q = q.cast::<f32>();
            let (proj, _) = model.mesh.project_local_point_and_get_location(&q, false);
            proj.is_inside && ((proj.point - q).norm() as f64) > depth_m
        })
        .count()
        * 2;
    n as f64 / visible.max(1) as f64
}

/// The ring of the outline test: its width outside the footprint, and how far behind and in
/// front of a model face's plane a ring point still continues that face, metres.
#[derive(Debug, Clone, Copy)]
pub struct Ring {
    /// Width of the ring.
    pub width_m: f64,
    /// Tolerance behind the plane.
    pub behind_m: f64,
    /// Tolerance in front of the plane.
    pub in_front_m: f64,
}

/// The outline continuation: splat the visible model points (`footprint`, base frame) into the
/// image, take the ring of pixels within `ring.width_m` outside that footprint, and return the share
/// of the ring's valid pixels whose point lies on the tangent plane of a nearby visible model
/// point (`surface`, with normals; from `ring.behind_m` behind it to `ring.in_front_m` in front). A real
/// part's faces end at its outline; a larger object's go on, on the same planes or just in
/// front of them (the model then sits inside it).
pub fn continuation(
    view: &CloudView,
    k: &Intrinsics,
    camera_from_base: &Isometry3<f64>,
    footprint: &[Point3<f64>],
    surface: &[(Point3<f64>, Vector3<f64>)],
    ring: &Ring,
) -> f64 {
    let Ring {
        width_m: ring_m,
        behind_m: plane_m,
        in_front_m: envelope_m,
    } = *ring;
    if !view.organised() || surface.is_empty() || footprint.is_empty() {
        return 0.0;
    }
    let px: Vec<(i64, i64)> = footprint
        .iter()
        .filter_map(|p| pixel(view, k, camera_from_base, p))
        .map(|(u, v)| (u as i64, v as i64))
        .collect();
    if px.is_empty() {
        return 0.0;
    }
    // Pixel sizes at the part's range: model samples ~2 mm apart must close up.
    let range = footprint[0].coords.metric_distance(&view.camera.coords);
    let per_px = range * view.pixel_m;
    if per_px <= 0.0 {
        return 0.0;
    }
    let r_fill = ((0.0015 / per_px).ceil() as i64).max(1);
    let r_ring = r_fill + ((ring_m / per_px).ceil() as i64).max(1);
    let ring_px = domain::footprint::ring_pixels(
        &px,
        r_fill,
        r_ring,
        domain::footprint::Reach::Disc,
        view.width,
        view.height,
    );
    if ring_px.is_empty() {
        return 0.0;
    }
    let pts: Vec<[f32; 3]> = surface
        .iter()
        .map(|(p, _)| [p.x as f32, p.y as f32, p.z as f32])
        .collect();
    let Ok(tree) = kiddo::ImmutableKdTree::<f32, 3>::new_from_slice(&pts) else {
        return 0.0;
    };
    let reach2 = ((ring_m + 0.004) * (ring_m + 0.004)) as f32;
    let k_normal = ((0.002 / per_px).round() as usize).max(1);
    let (mut ring, mut cont) = (0usize, 0usize);
    for &(u, v) in &ring_px {
        let Some(q) = at(view, u, v) else {
            continue;
        };
        ring += 1;
        let nn = tree
            .query(&[q.x as f32, q.y as f32, q.z as f32])
            .nearest_one::<kiddo::SquaredEuclidean<f32>>()
            .execute();
        if nn.distance > reach2 {
            continue;
        }
        let (p, n) = surface[nn.item as usize];
        // On the face's plane, or a little in front of it (an enveloping object's face),
        // and parallel to it: the floor meeting a side face crosses its plane at an angle.
        let h = (q - p.coords).dot(&n);
        if h >= -plane_m
            && h <= envelope_m
            && scene_normal(view, u, v, k_normal).is_some_and(|ns| ns.dot(&n).abs() >= 0.9)
        {
            cont += 1;
        }
    }
    if ring == 0 {
        0.0
    } else {
        cont as f64 / ring as f64
    }
}
