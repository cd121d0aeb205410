//! In-plane alignment of a face the camera sees whole.
//!
//! ICP on a flat face seen from the front holds the face in its plane but barely within it: the
//! only in-plane pull comes from the face's outline, and the outline is where a depth camera is
//! worst (mixed pixels, lateral jitter, dropout on the side walls). A part lying flat under an
//! overhead stereo camera is the case: detections slide 1–5 mm along the face. The face's area,
//! though, is seen with thousands of points, and the area's centroid and principal axes hardly
//! depend on the noise at its edge. When the scene's surface on a model face's plane around the
//! posture is that face (the same area, give or take what the outline loses; its hidden part left
//! out of both), [`align`] measures the shift and turn that put the face's centroid and axes on
//! the scene's, and [`FaceFit::fuse`] weighs that measurement against what ICP's point-to-plane
//! rows fix: the face decides in its plane only where nothing else does.

use domain::cloud::camera_centre;
use domain::model::Model;
use domain::visibility::ScoreScene;
use nalgebra::{
    Isometry3, Matrix2, Matrix6, Point3, Translation3, Unit, UnitQuaternion, Vector2, Vector3,
    Vector6,
};

/// Two unit vectors spanning the plane with unit normal `n`.
fn plane_basis(n: &Vector3<f64>) -> [Vector3<f64>; 2] {
    let u = if n.x.abs() < 0.9 {
        Vector3::x().cross(n).normalize()
    } else {
        Vector3::y().cross(n).normalize()
    };
    [u, n.cross(&u)]
}

/// Limits of the alignment.
#[derive(Debug, Clone, Copy)]
pub struct FaceParams {
    /// A model triangle belongs to the face when its normal is within this of the segment's, rad.
    pub normal_tolerance_rad: f64,
    /// … and its centroid within this of the segment's plane, metres.
    pub plane_tolerance_m: f64,
    /// The scene's surface on the face's plane around the face, as a share of the seen model
    /// face's area: below the first the face is not seen whole, above the second the surface is
    /// more than this face (a neighbour of the same height, a larger object).
    pub area_ratio: [f64; 2],
    /// Most of the face's area that something nearer may hide.
    pub max_hidden: f64,
    /// Spacing of the samples of the model face, metres.
    pub sample_m: f64,
    /// The largest shift the alignment may make, metres (farther, it is another face).
    pub max_shift_m: f64,
    /// The scene's face is looked for this far around the model face's footprint, metres.
    pub search_margin_m: f64,
    /// A scene point within this of the segment's plane is on the face, metres.
    pub on_plane_m: f64,
    /// The largest turn it may make, rad.
    pub max_turn_rad: f64,
    /// The largest turn at which the outline's handedness is still judged, rad (a turned-over
    /// face lies farther off the scene's axes than a right one ICP has fitted).
    pub max_told_turn_rad: f64,
    /// How well the face's centroid places the face in its plane (1 σ), metres.
    pub sigma_shift_m: f64,
    /// How well its axes turn it (1 σ), rad.
    pub sigma_turn_rad: f64,
    /// The weight of the turn a face without axes gets from its outline's harmonic, as a 1 σ,
    /// rad. Below what the harmonic achieves (on the shipped hexagonal prism lying flat under an
    /// overhead camera at 1280 × 1024, 20 yaws: mean error 0.37° with structured light, 0.75°
    /// with active stereo, the largest 0.9° and 1.9°), because what it is weighed against is
    /// worse than it claims: ICP's rotation about the face's normal comes from the outline's
    /// mixed pixels matched to side walls the camera does not see, and left flat hexagons
    /// 2–5° off while its information said ≈ 0.7° (gate bench, overhead stereo; 1° there left
    /// 8 wrong detections accepted, 0.3° 6).
    pub sigma_harmonic_turn_rad: f64,
    /// A face with axes is turned by its outline ([`outline_turn`]) when its outline lies at
    /// least this many pixels from its centre (RMS): resolved that finely the outline is the
    /// finer measure of the turn (1280 × 1024 at 1 m, generated parts and the calibration block
    /// lying flat: 0.24° / 0.37° off on average with structured light / stereo), coarser it is not
    /// (640 × 512: 0.98°, and a slid extrusion left 3° off while its least-squares σ claimed
    /// 0.2°; the axes were right there).
    pub min_outline_radius_px: f64,
    /// The ICP residual σ is taken as at least this when the two are weighed, metres.
    pub min_sigma_m: f64,
    /// The face is not consulted when the surfaces' in-plane information is this many times
    /// its own ([`pinned`]).
    pub pinned_ratio: f64,
    /// The face's principal axes are used for the turn only when its second moments differ by
    /// this ratio (a nearly round face has no axis to align).
    pub min_axis_ratio: f64,
    /// A face without principal axes is turned by its lowest angular harmonic of order three up
    /// to this one ([`harmonic_turn`])…
    pub max_harmonic: u32,
    /// … whose strength (|∫ zⁿ dA| over ∫ |z|ⁿ dA of the face filled out to its outline,
    /// [`harmonic`]) is at least this (a regular hexagon's sixth: 0.24, a square's fourth:
    /// 0.43; the second of a face at `min_axis_ratio`: 0.07).
    pub min_harmonic: f64,
    /// An angle where the scene's outline and the seen model face's differ by more than this
    /// is left out of the harmonic, metres (a turn of 8° moves a 25 mm corner 3.5 mm).
    pub outline_agreement_m: f64,
    /// The outline's handedness is judged only when its lopsidedness (third moments over size³)
    /// is at least this, and the outlines disagree by at least this much.
    pub min_skew: f64,
    /// … and a half turn or a mirror image fits the scene's outline this many times better than
    /// the face as it lies.
    pub skew_ratio: f64,
}

impl Default for FaceParams {
    fn default() -> Self {
        FaceParams {
            normal_tolerance_rad: 8f64.to_radians(),
            plane_tolerance_m: 0.002,
            area_ratio: [0.8, 1.05],
            max_hidden: 0.5,
            sample_m: 0.001,
            sigma_shift_m: 0.001,
            sigma_turn_rad: 3f64.to_radians(),
            sigma_harmonic_turn_rad: 0.3f64.to_radians(),
            min_outline_radius_px: 25.0,
            min_sigma_m: 0.0003,
            pinned_ratio: 25.0,
            max_shift_m: 0.004,
            search_margin_m: 0.005,
            on_plane_m: 0.002,
            max_turn_rad: 8f64.to_radians(),
            max_told_turn_rad: 30f64.to_radians(),
            min_axis_ratio: 1.15,
            max_harmonic: 8,
            min_harmonic: 0.07,
            outline_agreement_m: 0.003,
            min_skew: 0.03,
            skew_ratio: 1.5,
        }
    }
}

/// Area, centroid and central second and third moments of a planar region in a 2-D basis.
#[derive(Debug, Clone, Copy)]
struct Moments {
    area: f64,
    centroid: Vector2<f64>,
    second: Matrix2<f64>,
    /// E[x³], E[x²y], E[xy²], E[y³] about the centroid.
    third: [f64; 4],
}

impl Moments {
    /// The third moments in axes turned by `theta` (x′ along (cos θ, sin θ)), divided by the
    /// cube of the region's size (√ of the second moments' trace): what an outline's lopsidedness
    /// looks like, whatever its size and in-plane turn.
    fn skew(&self, theta: f64) -> Option<[f64; 4]> {
        let size = (self.second[(0, 0)] + self.second[(1, 1)]).sqrt();
        if size <= 0.0 {
            return None;
        }
        let (c, s) = (theta.cos(), theta.sin());
        let [t30, t21, t12, t03] = self.third;
        let rot = [
            c * c * c * t30 + 3.0 * c * c * s * t21 + 3.0 * c * s * s * t12 + s * s * s * t03,
            -c * c * s * t30
                + (c * c * c - 2.0 * c * s * s) * t21
                + (2.0 * c * c * s - s * s * s) * t12
                + c * s * s * t03,
            c * s * s * t30
                + (s * s * s - 2.0 * c * c * s) * t21
                + (c * c * c - 2.0 * c * s * s) * t12
                + c * c * s * t03,
            -s * s * s * t30 + 3.0 * s * s * c * t21 - 3.0 * s * c * c * t12 + c * c * c * t03,
        ];
        Some(rot.map(|t| t / size.powi(3)))
    }
}

#[derive(Default)]
struct Acc {
    area: f64,
    first: Vector2<f64>,
    second: Matrix2<f64>,
    third: [f64; 4],
}

impl Acc {
    fn add(&mut self, w: f64, f: Vector2<f64>) {
        self.area += w;
        self.first += w * f;
        self.second += w * f * f.transpose();
        let (x, y) = (f.x, f.y);
        for (t, m) in self
            .third
            .iter_mut()
            .zip([x * x * x, x * x * y, x * y * y, y * y * y])
        {
            *t += w * m;
        }
    }

    fn finish(&self) -> Option<Moments> {
        if self.area <= 0.0 {
            return None;
        }
        let c = self.first / self.area;
        let raw2 = self.second / self.area;
        let [m30, m21, m12, m03] = self.third.map(|t| t / self.area);
        let (a, b) = (c.x, c.y);
        let (m20, m11, m02) = (raw2[(0, 0)], raw2[(0, 1)], raw2[(1, 1)]);
        Some(Moments {
            area: self.area,
            centroid: c,
            second: raw2 - c * c.transpose(),
            third: [
                m30 - 3.0 * a * m20 + 2.0 * a * a * a,
                m21 - 2.0 * a * m11 - b * m20 + 2.0 * a * a * b,
                m12 - 2.0 * b * m11 - a * m02 + 2.0 * a * b * b,
                m03 - 3.0 * b * m02 + 2.0 * b * b * b,
            ],
        })
    }
}

/// How the scene's outline of a face relates to the seen model face's, beyond what their
/// centroids and axes can tell (an outline, its mirror image and its half turn share both): from
/// the third moments. A flat polygon extrusion turned over shows its other face, the mirror
/// image of the one the camera sees; ICP and the centroid and axes fit it as well as the right
/// way up.
#[derive(Debug, Clone, Copy, PartialEq)]
pub enum Handedness {
    /// The outlines agree, or the face is too symmetric to tell.
    Same,
    /// The scene's outline is the model face's turned by a half turn about the normal.
    HalfTurn,
    /// The scene's outline is the model face's mirrored about this in-plane axis (unit, base
    /// frame, through the seen face's centroid): the part lies turned over about it.
    Mirrored(Vector3<f64>),
}

/// The direction of the larger principal axis, rad in (−π/2, π/2], and the ratio of the two
/// second moments.
fn axis(m: &Matrix2<f64>) -> (f64, f64) {
    let phi = 0.5 * (2.0 * m[(0, 1)]).atan2(m[(0, 0)] - m[(1, 1)]);
    let tr = m[(0, 0)] + m[(1, 1)];
    let det = m[(0, 0)] * m[(1, 1)] - m[(0, 1)] * m[(0, 1)];
    let disc = (tr * tr / 4.0 - det).max(0.0).sqrt();
    let (l1, l2) = (tr / 2.0 + disc, tr / 2.0 - disc);
    (phi, if l2 > 0.0 { l1 / l2 } else { f64::INFINITY })
}

/// Wraps an angle between two axes into (−π/2, π/2].
fn axis_difference(a: f64) -> f64 {
    let mut d = a % std::f64::consts::PI;
    if d > std::f64::consts::FRAC_PI_2 {
        d -= std::f64::consts::PI;
    } else if d <= -std::f64::consts::FRAC_PI_2 {
        d += std::f64::consts::PI;
    }
    d
}

/// Angular bins of [`outline`].
const OUTLINE_BINS: usize = 120;

/// The region's outline seen from `centre`: the farthest point in each of [`OUTLINE_BINS`]
/// equal angular bins (`None` where the bin holds none). A hole inside the region (a specular
/// hole in a face facing a stereo camera, a dropout) does not change it, where it would change
/// the region's own moments.
fn outline(pts: &[(f64, Vector2<f64>)], centre: &Vector2<f64>) -> Vec<Option<f64>> {
    outline_in(pts, centre, OUTLINE_BINS)
}

/// [`outline`] in `bins` equal angular bins.
fn outline_in(pts: &[(f64, Vector2<f64>)], centre: &Vector2<f64>, bins: usize) -> Vec<Option<f64>> {
    let mut far = vec![None; bins];
    let tau = 2.0 * std::f64::consts::PI;
    for (_, p) in pts {
        let d = p - centre;
        let r = d.norm();
        if r <= 0.0 {
            continue;
        }
        let at = ((d.y.atan2(d.x).rem_euclid(tau) / tau) * bins as f64) as usize;
        if let Some(f) = far.get_mut(at.min(bins - 1)) {
            *f = Some(f.map_or(r, |x: f64| x.max(r)));
        }
    }
    far
}

/// The angular harmonic of order `n` of the region inside an outline (filled out to it from
/// the centre: ∫ zⁿ dA = Σ r^(n+2)/(n+2) e^(inθ) Δθ over the bins), over the bins both outlines
/// fill, and the most it could be (its magnitude were all the area at one angle).
fn harmonic(outline: &[Option<f64>], both: &[Option<f64>], n: u32) -> (Vector2<f64>, f64) {
    let (mut sum, mut most) = (Vector2::zeros(), 0.0);
    for (i, (r, o)) in outline.iter().zip(both).enumerate() {
        let (Some(r), Some(_)) = (r, o) else {
            continue;
        };
        let w = r.powi(n as i32 + 2);
        let a = n as f64 * (i as f64 + 0.5) * 2.0 * std::f64::consts::PI / OUTLINE_BINS as f64;
        sum += Vector2::new(a.cos(), a.sin()) * w;
        most += w;
    }
    (sum, most)
}

/// The three outlines a face's turn is measured by, all from the whole face's centre `wc` (the
/// scene's moved with the seen parts' centroids), and the angles where they may be compared:
/// where something nearer hides part of the face, the seen part ends at the occluder's edge,
/// which stays where it is whatever the posture's turn, so only the angles where the seen
/// outline is the face's own edge count; and an angle where the scene's outline runs far beyond
/// the model's (a neighbour's face at the same height, touching) or falls far short is not this
/// face's outline either.
struct Outlines {
    /// The whole face's (every sample, hidden or not).
    whole: Vec<Option<f64>>,
    /// The seen part of the model face's.
    model: Vec<Option<f64>>,
    /// The scene's.
    scene: Vec<Option<f64>>,
    /// Angles where the seen outline is the face's own edge and the scene's agrees with it.
    compared: Vec<bool>,
}

impl Outlines {
    fn new(
        whole: &[(f64, Vector2<f64>)],
        wc: &Vector2<f64>,
        model: &[(f64, Vector2<f64>)],
        model_centre: &Vector2<f64>,
        scene: &[(f64, Vector2<f64>)],
        scene_centre: &Vector2<f64>,
        prm: &FaceParams,
    ) -> Outlines {
        let (wo, mo, so) = (
            outline(whole, wc),
            outline(model, wc),
            outline(scene, &(scene_centre + (wc - model_centre))),
        );
        let near = |a: Option<f64>, b: Option<f64>, tol: f64| matches!((a, b), (Some(a), Some(b)) if (a - b).abs() <= tol);
        let compared = (0..OUTLINE_BINS)
            .map(|i| {
                near(mo[i], wo[i], 0.25 * prm.outline_agreement_m)
                    && near(mo[i], so[i], prm.outline_agreement_m)
            })
            .collect();
        Outlines {
            whole: wo,
            model: mo,
            scene: so,
            compared,
        }
    }
}

/// The turn about the normal that brings the model face's lowest clear angular harmonic of order
/// three or more (its order n: the turns by 2π/n that leave the face alone) onto the scene's,
/// in (−π/n, π/n]; `None` when the face has none up to [`FaceParams::max_harmonic`] (a disc) or
/// the scene's region shows none. The order is the whole face's (every sample, hidden or not:
/// a hidden corner or a sector the scene lacks would make a lower one appear); the turn compares
/// the seen part of the face with the scene, both by their outlines, over the angles
/// [`Outlines`] compares.
fn harmonic_turn(o: &Outlines, prm: &FaceParams) -> Option<f64> {
    let wo = &o.whole;
    let n = (3..=prm.max_harmonic).find(|&n| {
        let (m, most) = harmonic(wo, wo, n);
        most > 0.0 && m.norm() >= prm.min_harmonic * most
    })?;
    let only_compared = |v: &[Option<f64>]| -> Vec<Option<f64>> {
        v.iter()
            .zip(&o.compared)
            .map(|(r, c)| r.filter(|_| *c))
            .collect()
    };
    let (mo, so) = (only_compared(&o.model), only_compared(&o.scene));
    let (m, m_most) = harmonic(&mo, &so, n);
    let (s, s_most) = harmonic(&so, &mo, n);
    let clear =
        |v: Vector2<f64>, most: f64| most > 0.0 && v.norm() >= 0.5 * prm.min_harmonic * most;
    if !clear(m, m_most) || !clear(s, s_most) {
        return None;
    }
    let mut d = s.y.atan2(s.x) - m.y.atan2(m.x);
    let tau = 2.0 * std::f64::consts::PI;
    d = (d + std::f64::consts::PI).rem_euclid(tau) - std::f64::consts::PI;
    tracing::trace!(
        n,
        turn_deg = (d / n as f64).to_degrees(),
        "face: turned by its harmonic"
    );
    Some(d / n as f64)
}

/// The turn about the normal that lays the seen model face's outline onto the scene's, with
/// its 1 σ, for a face of any shape: the turn within ±[`FaceParams::max_turn_rad`] with the
/// least mean squared difference of the scene's outline and the seen model face's (`model`, its
/// samples, outlined again finely from the whole face's centre `wc`) over the angles
/// [`Outlines`] compares, refined by a parabola. σ is a one-parameter least-squares fit's (the
/// residual over the curvature and the angles compared), at least
/// [`FaceParams::sigma_harmonic_turn_rad`]:
/// neighbouring angles share their errors, so the formula flatters (at 640 × 512 it claimed 0.2°
/// for a turn 3° off), which is why a face resolved coarser than
/// [`FaceParams::min_outline_radius_px`] (`pixel_m`: a pixel's footprint on the face) is left
/// to its axes. `None` then, when fewer than 60° of outline can be compared, or when the best
/// turn lies at the range's end (a larger turn is the axes' to find). Where a face's second
/// moments give it axes, those axes turn it only weakly (σ 3°: under stereo they are pulled by
/// the same outline losses as ICP), and ICP's turn about the normal of a part lying flat under
/// an overhead camera comes from the outline's mixed pixels matched to side walls it does not
/// see; the outline itself, bin by bin, is the better-measured thing.
fn outline_turn(
    o: &Outlines,
    model: &[(f64, Vector2<f64>)],
    wc: &Vector2<f64>,
    pixel_m: f64,
    prm: &FaceParams,
) -> Option<(f64, f64)> {
    // Resolved finely enough: the face's outline radius this many pixels at least.
    let (r2, count) = o
        .whole
        .iter()
        .flatten()
        .fold((0.0, 0usize), |(s, n), r| (s + r * r, n + 1));
    let r_rms = (r2 / count.max(1) as f64).sqrt();
    if r_rms < prm.min_outline_radius_px * pixel_m {
        return None;
    }
    // The angles compared are chosen once, at no turn, so every turn is judged on the same ones.
    let (mask, so) = (&o.compared, &o.scene);
    let bins = mask.iter().filter(|m| **m).count();
    if bins < OUTLINE_BINS / 6 {
        return None;
    }
    // The model's outline at a fine angular step (0.25°), once: a turn by whole fine steps only
    // shifts it, so no turn needs the samples again.
    let fine_per_bin = 12usize;
    let fine_bins = OUTLINE_BINS * fine_per_bin;
    let tau = 2.0 * std::f64::consts::PI;
    let fine = outline_in(model, wc, fine_bins);
    let cost_steps = |i: i64| -> Option<f64> {
        let (mut sum, mut n) = (0.0, 0usize);
        for b in (0..OUTLINE_BINS).filter(|&b| mask[b]) {
            let mut m: Option<f64> = None;
            for j in 0..fine_per_bin {
                let at = ((b * fine_per_bin + j) as i64 - i).rem_euclid(fine_bins as i64) as usize;
                if let Some(r) = fine[at] {
                    m = Some(m.map_or(r, |x| x.max(r)));
                }
            }
            if let (Some(x), Some(y)) = (m, so[b]) {
                sum += (x - y).powi(2);
                n += 1;
            }
        }
        // A turn that leaves half the compared angles without a model outline is not judged.
        (n * 2 >= bins).then(|| sum / n as f64)
    };
    // Every fourth fine step over the range, then every step around the best of those.
    let step = tau / fine_bins as f64;
    let coarse = 4i64;
    let k = (prm.max_turn_rad / step / coarse as f64).floor() as i64 * coarse;
    let best = |range: &mut dyn Iterator<Item = i64>| {
        range
            .filter_map(|i| cost_steps(i).map(|c| (i, c)))
            .min_by(|a, b| a.1.total_cmp(&b.1))
    };
    let (ic, _) = best(&mut (-k..=k).step_by(coarse as usize))?;
    let (i0, c0) = best(&mut ((ic - coarse + 1).max(-k)..=(ic + coarse - 1).min(k)))?;
    if i0.abs() >= k {
        return None;
    }
    let (cm, cp) = (cost_steps(i0 - 1)?, cost_steps(i0 + 1)?);
    let curv = (cm + cp - 2.0 * c0) / (step * step);
    if curv <= 0.0 {
        return None;
    }
    let turn = i0 as f64 * step - (cp - cm) / (2.0 * step * curv);
    let sigma = (2.0 * c0.max(1e-12) / (bins as f64 * curv)).sqrt();
    tracing::trace!(
        turn_deg = turn.to_degrees(),
        sigma_deg = sigma.to_degrees(),
        bins,
        "face: turned by its outline"
    );
    Some((turn, sigma.max(prm.sigma_harmonic_turn_rad)))
}

/// The posture moved in the plane through `on_plane` with unit `normal` (a scene segment's, the
/// normal towards the camera) so that the seen part of the model face lying on that plane has the
/// centroid and principal axes of the scene's surface there, or `None` when that surface is not
/// the face (another size, mostly hidden, too far off) — then the posture is left as it was.
///
/// `pixel_step`: every this many pixels of the image are looked at.
pub fn align(
    model: &Model,
    pose: &Isometry3<f64>,
    scene: &ScoreScene,
    normal: &Vector3<f64>,
    on_plane: &Point3<f64>,
    pixel_step: usize,
    prm: &FaceParams,
) -> Option<FaceFit> {
    let k = scene.intrinsics.filter(|k| k.fx > 0.0 && k.fy > 0.0)?;
    let n = normal.try_normalize(1e-9)?;
    let c = *on_plane;
    let [u, v] = plane_basis(&n);
    let flat = |p: &Point3<f64>| {
        let d = p - c;
        Vector2::new(d.dot(&u), d.dot(&v))
    };
    let cos_tol = prm.normal_tolerance_rad.cos();

    // The model face: the triangles lying on the segment's plane, facing the same way, sampled
    // finely; a sample hidden by something nearer is not part of what the camera can see of the
    // face, so the comparison is between the seen part of the face and the scene's.
    let project = |p: &Point3<f64>| {
        let pc = scene.camera_from_base * p;
        (pc.z > 0.0).then(|| (k.fx * pc.x / pc.z + k.cx, k.fy * pc.y / pc.z + k.cy))
    };
    let verts = model.mesh.vertices();
    let h = prm.sample_m;
    let mut mf = Acc::default();
    let (mut face_area, mut hidden_area) = (0.0, 0.0);
    let (mut lo, mut hi) = (
        Vector2::repeat(f64::INFINITY),
        Vector2::repeat(f64::NEG_INFINITY),
    );
    let mut face_pts: Vec<(f64, Vector2<f64>)> = Vec::new();
    // Every sample, hidden or not: the face's own turn symmetry.
    let mut whole: Vec<(f64, Vector2<f64>)> = Vec::new();
    let (mut umin, mut vmin, mut umax, mut vmax) = (f64::INFINITY, f64::INFINITY, 0.0f64, 0.0f64);
    for t in model.mesh.indices() {
        let [a, b, cc] = t.map(|i| {
            let q = verts[i as usize];
            pose * Point3::new(q.x as f64, q.y as f64, q.z as f64)
        });
        let cr = (b - a).cross(&(cc - a));
        let area = 0.5 * cr.norm();
        if area <= 0.0 || (cr / (2.0 * area)).dot(&n).abs() < cos_tol {
            continue;
        }
        let g = Point3::from((a.coords + b.coords + cc.coords) / 3.0);
        if (g - c).dot(&n).abs() > prm.plane_tolerance_m {
            continue;
        }
        face_area += area;
        // n² equal sub-triangles; each one's centroid stands for its area.
        let longest = (b - a).norm().max((cc - b).norm()).max((a - cc).norm());
        let m = ((longest / h).ceil() as usize).clamp(1, 400);
        let w = area / (m * m) as f64;
        let (e1, e2) = ((b - a) / m as f64, (cc - a) / m as f64);
        for i in 0..m {
            for j in 0..m - i {
                let up = [(i as f64 + 1.0 / 3.0, j as f64 + 1.0 / 3.0)];
                let down = [(i as f64 + 2.0 / 3.0, j as f64 + 2.0 / 3.0)];
                let both = if j + 1 < m - i {
                    &[up[0], down[0]][..]
                } else {
                    &up[..]
                };
                for &(x, y) in both {
                    let p = a + e1 * x + e2 * y;
                    whole.push((w, flat(&p)));
                    if scene.occluded_by_scene(&p, 0.003) {
                        hidden_area += w;
                        continue;
                    }
                    let f = flat(&p);
                    mf.add(w, f);
                    lo = lo.inf(&f);
                    hi = hi.sup(&f);
                    face_pts.push((w, f));
                    let (pu, pv) = project(&p)?;
                    (umin, vmin, umax, vmax) =
                        (umin.min(pu), vmin.min(pv), umax.max(pu), vmax.max(pv));
                }
            }
        }
    }
    if face_area <= 0.0 || hidden_area > prm.max_hidden * face_area {
        tracing::trace!(
            face_area_mm2 = face_area * 1e6,
            hidden = hidden_area / face_area.max(1e-12),
            "face: hidden"
        );
        return None;
    }
    let mf = mf.finish()?;
    let cell = prm.sample_m.max(0.0005);
    let margin = prm.search_margin_m;
    let reach = (margin / cell).ceil() as i64 + 2;
    lo -= Vector2::repeat(margin + 2.0 * cell);
    let gw = ((hi.x - lo.x + margin) / cell).ceil() as i64 + 2;
    let gh = ((hi.y - lo.y + margin) / cell).ceil() as i64 + 2;
    let cells = (gw * gh).max(0) as usize;
    let mut on = vec![false; cells];
    for (_, f) in &face_pts {
        let (gx, gy) = (((f.x - lo.x) / cell) as i64, ((f.y - lo.y) / cell) as i64);
        if gx >= 0 && gy >= 0 && gx < gw && gy < gh {
            on[(gy * gw + gx) as usize] = true;
        }
    }
    // Grown by the margin: a disk stamped on every cell at the edge of the face's cells.
    let mut near = on.clone();
    let r2 = (margin / cell).powi(2);
    let at = |x: i64, y: i64| x >= 0 && y >= 0 && x < gw && y < gh && on[(y * gw + x) as usize];
    for gy in 0..gh {
        for gx in 0..gw {
            if !at(gx, gy) || (at(gx - 1, gy) && at(gx + 1, gy) && at(gx, gy - 1) && at(gx, gy + 1))
            {
                continue;
            }
            for dy in -reach..=reach {
                for dx in -reach..=reach {
                    let (x, y) = (gx + dx, gy + dy);
                    if x < 0 || y < 0 || x >= gw || y >= gh || ((dx * dx + dy * dy) as f64) > r2 {
                        continue;
                    }
                    near[(y * gw + x) as usize] = true;
                }
            }
        }
    }
    let in_reach = |f: &Vector2<f64>| {
        let (x, y) = (((f.x - lo.x) / cell) as i64, ((f.y - lo.y) / cell) as i64);
        x >= 0 && y >= 0 && x < gw && y < gh && near[(y * gw + x) as usize]
    };

    // The scene's face: the pixels near the model face's footprint that lie on the segment's
    // plane, each weighted by the area its pixel covers on the plane. Mixed pixels at the
    // outline lie off the plane on both sides alike, so they shift neither centroid nor axes.
    let view = &scene.view;
    let cam = camera_centre(&scene.camera_from_base.inverse());
    let axis_c = scene.camera_from_base.inverse().rotation * Vector3::z();
    let step = pixel_step.max(1);
    let pixel_sr = (step * step) as f64 / (k.fx * k.fy);
    let depth = (scene.camera_from_base * c).z.max(1e-3);
    let pad = (margin + 2.0 * cell) * k.fx.max(k.fy) / depth;
    let u0 = (umin - pad).floor().max(0.0) as usize;
    let v0 = (vmin - pad).floor().max(0.0) as usize;
    let u1 = ((umax + pad).ceil() as usize).min(view.width.saturating_sub(1));
    let v1 = ((vmax + pad).ceil() as usize).min(view.height.saturating_sub(1));
    let mut sf = Acc::default();
    let mut scene_pts: Vec<(f64, Vector2<f64>)> = Vec::new();
    for v in (v0..=v1).step_by(step) {
        for u in (u0..=u1).step_by(step) {
            let Some(q) = view.points.get(v * view.width + u) else {
                continue;
            };
            if !q.is_valid() {
                continue;
            }
            let p = Point3::new(q.x as f64, q.y as f64, q.z as f64);
            if (p - c).dot(&n).abs() > prm.on_plane_m {
                continue;
            }
            let f = flat(&p);
            if !in_reach(&f) {
                continue;
            }
            let ray = p - cam;
            let d = ray.norm();
            if d <= 0.0 {
                continue;
            }
            let r = ray / d;
            let cos_in = r.dot(&n).abs().max(0.2);
            let cos_ax = r.dot(&axis_c).max(0.1);
            let w = pixel_sr * cos_ax.powi(3) * d * d / cos_in;
            sf.add(w, f);
            scene_pts.push((w, f));
        }
    }
    let sf = sf.finish()?;
    let ratio = sf.area / mf.area;
    if ratio < prm.area_ratio[0] || ratio > prm.area_ratio[1] {
        tracing::trace!(
            ratio,
            model_mm2 = mf.area * 1e6,
            hidden_mm2 = hidden_area * 1e6,
            scene_mm2 = sf.area * 1e6,
            "face: not seen whole"
        );
        return None;
    }
    let shift = sf.centroid - mf.centroid;
    if shift.norm() > prm.max_shift_m {
        tracing::trace!(shift_mm = shift.norm() * 1e3, "face: too far");
        return None;
    }
    let (phi_m, ratio_m) = axis(&mf.second);
    let (phi_s, _) = axis(&sf.second);
    // A face with no principal axis (a square, a hexagon: any face with a turn symmetry of
    // order three or more has round second moments) is turned by the lowest angular harmonic it
    // has, modulo that symmetry — also when part of it is hidden and the seen part has axes:
    // those axes turn it only as weakly as any face's (σ 3°), the harmonic as well as a whole
    // face's.
    let whole_face = {
        let mut a = Acc::default();
        for (w, f) in &whole {
            a.add(*w, *f);
        }
        a.finish()
    };
    // Outlined only for a face one of the two turns may use: round as a whole, or with axes.
    let outlines = whole_face
        .filter(|wf| axis(&wf.second).1 < prm.min_axis_ratio || ratio_m >= prm.min_axis_ratio)
        .map(|wf| {
            let o = Outlines::new(
                &whole,
                &wf.centroid,
                &face_pts,
                &mf.centroid,
                &scene_pts,
                &sf.centroid,
                prm,
            );
            (wf, o)
        });
    let by_harmonic = match &outlines {
        Some((wf, o)) if axis(&wf.second).1 < prm.min_axis_ratio => harmonic_turn(o, prm),
        _ => None,
    };
    // A face with axes is turned by its outline where the outline can tell, by its axes where
    // it cannot (a turn beyond the outline's range: the turned-over check needs it).
    let by_outline = match &outlines {
        Some((wf, o)) if by_harmonic.is_none() && ratio_m >= prm.min_axis_ratio => {
            outline_turn(o, &face_pts, &wf.centroid, depth / k.fx, prm)
        }
        _ => None,
    };
    let (turn, sigma_turn_rad) = match (by_harmonic, by_outline) {
        (Some(t), _) => (t, prm.sigma_harmonic_turn_rad),
        (None, Some(t)) => t,
        (None, _) if ratio_m >= prm.min_axis_ratio => {
            (axis_difference(phi_s - phi_m), prm.sigma_turn_rad)
        }
        (None, _) => (0.0, prm.sigma_turn_rad),
    };
    if turn.abs() > prm.max_told_turn_rad {
        tracing::trace!(turn_deg = turn.to_degrees(), "face: turn too large");
        return None;
    }
    // Both outlines' lopsidedness in the model face's principal axes (the scene's turned by the
    // turn found): equal when the face is the right way round, of opposite sign under a half
    // turn, one axis's odd terms flipped when mirrored.
    let skews = if ratio_m >= prm.min_axis_ratio {
        mf.skew(phi_m).zip(sf.skew(phi_m + turn))
    } else {
        None
    };
    let handedness = match skews {
        Some((tm, ts)) if tm.iter().map(|t| t * t).sum::<f64>().sqrt() >= prm.min_skew => {
            let d = |sign: [f64; 4]| {
                ts.iter()
                    .zip(tm.iter().zip(sign))
                    .map(|(s, (m, g))| (s - g * m).powi(2))
                    .sum::<f64>()
                    .sqrt()
            };
            let same = d([1.0; 4]);
            let alternatives = [
                (d([-1.0; 4]), Handedness::HalfTurn),
                (
                    d([1.0, -1.0, 1.0, -1.0]),
                    Handedness::Mirrored(u * phi_m.cos() + v * phi_m.sin()),
                ),
                (
                    d([-1.0, 1.0, -1.0, 1.0]),
                    Handedness::Mirrored(-u * phi_m.sin() + v * phi_m.cos()),
                ),
            ];
            let (best, h) = alternatives
                .into_iter()
                .min_by(|a, b| a.0.total_cmp(&b.0))
                .unwrap_or((f64::INFINITY, Handedness::Same));
            tracing::trace!(same, best, ?h, "face: handedness");
            if same > prm.skew_ratio * best && same >= prm.min_skew {
                h
            } else {
                Handedness::Same
            }
        }
        _ => Handedness::Same,
    };
    // A turn beyond what the face may make is worth reporting only when the outline says the
    // posture is turned (ICP leaves a turned-over face up to 20° off the scene's axes): the
    // turned posture is then polished afresh, and this fit is not fused.
    let placed = turn.abs() <= prm.max_turn_rad;
    if !placed && handedness == Handedness::Same {
        tracing::trace!(turn_deg = turn.to_degrees(), "face: turn too large");
        return None;
    }
    tracing::trace!(
        ratio,
        shift_mm = shift.norm() * 1e3,
        turn_deg = turn.to_degrees(),
        ?handedness,
        "face aligned"
    );
    let pivot = c + u * mf.centroid.x + v * mf.centroid.y;
    Some(FaceFit {
        normal: n,
        pivot,
        shift: u * shift.x + v * shift.y,
        turn,
        sigma_turn_rad,
        in_plane: [u, v],
        handedness,
        placed,
    })
}

/// True when ICP's surfaces already hold the posture in the plane with `normal` far better than
/// a face could (`plane_info` and `sigma` as for [`FaceFit::fuse`]): both in-plane directions
/// carry more than `pinned_ratio` times the face's information, so the face would hardly move it.
pub fn pinned(
    plane_info: &Matrix6<f64>,
    sigma: f64,
    normal: &Vector3<f64>,
    prm: &FaceParams,
) -> bool {
    if !sigma.is_finite() || sigma <= 0.0 {
        return false;
    }
    let Some(n) = normal.try_normalize(1e-9) else {
        return false;
    };
    let [u, v] = plane_basis(&n);
    // The translational block, with the rotations left free (its Schur complement): what the
    // surfaces fix of a translation whatever the turn.
    let l = plane_info / sigma.max(prm.min_sigma_m).powi(2);
    let (a, b, c) = (
        l.fixed_view::<3, 3>(0, 0).into_owned(),
        l.fixed_view::<3, 3>(0, 3).into_owned(),
        l.fixed_view::<3, 3>(3, 3).into_owned(),
    );
    let Some(ai) = (a + nalgebra::Matrix3::identity() * 1e-9).try_inverse() else {
        return false;
    };
    let t = c - b.transpose() * ai * b;
    let face = 1.0 / (prm.sigma_shift_m * prm.sigma_shift_m);
    [u, v]
        .iter()
        .all(|d| (d.transpose() * t * d)[(0, 0)] > prm.pinned_ratio * face)
}

/// What the face says of a posture: turn it by `turn` about `normal` through `pivot`, then move
/// it by `shift` (in the face's plane).
#[derive(Debug, Clone, Copy)]
pub struct FaceFit {
    /// The face's normal (towards the camera).
    pub normal: Vector3<f64>,
    /// The seen model face's centroid, base frame.
    pub pivot: Point3<f64>,
    /// In-plane shift of the centroid onto the scene's, metres.
    pub shift: Vector3<f64>,
    /// Turn about the normal, rad.
    pub turn: f64,
    /// How well the turn is known (1 σ), rad.
    pub sigma_turn_rad: f64,
    /// A basis of the face's plane.
    pub in_plane: [Vector3<f64>; 2],
    /// Whether the face's outline is the scene's the right way round.
    pub handedness: Handedness,
    /// False when the turn is more than the face may make ([`FaceParams::max_turn_rad`]): the
    /// fit then only says how the posture is turned, and is not to be fused.
    pub placed: bool,
}

impl FaceFit {
    /// `pose` (the posture this fit was measured on) turned the way its face's outline says
    /// — a half turn about the face's normal, or turned over about the mirror axis with its
    /// highest point kept at the same height above the face's plane — or `None` when the face
    /// is the right way round.
    pub fn turned(&self, model: &Model, pose: &Isometry3<f64>) -> Option<Isometry3<f64>> {
        // On the scene's face first (centroid and axes), then turned about the scene face's
        // axis through its centroid.
        let placed = self.apply(pose);
        let spin = UnitQuaternion::from_axis_angle(&Unit::new_normalize(self.normal), self.turn);
        let axis = match self.handedness {
            Handedness::Same => return None,
            Handedness::HalfTurn => self.normal,
            Handedness::Mirrored(a) => spin * a,
        };
        let centre = self.pivot + self.shift;
        let rot = UnitQuaternion::from_axis_angle(&Unit::new_normalize(axis), std::f64::consts::PI);
        let about = Translation3::from(centre.coords);
        let turned = about * rot * about.inverse() * placed;
        let top = |p: &Isometry3<f64>| {
            model
                .vertices
                .iter()
                .map(|v| (p * v - centre).dot(&self.normal))
                .fold(f64::NEG_INFINITY, f64::max)
        };
        let lift = top(&placed) - top(&turned);
        Some(Translation3::from(self.normal * lift) * turned)
    }

    /// `pose` moved all the way to what the face says.
    pub fn apply(&self, pose: &Isometry3<f64>) -> Isometry3<f64> {
        self.moved(pose, self.turn, &self.shift)
    }

    fn moved(&self, pose: &Isometry3<f64>, turn: f64, shift: &Vector3<f64>) -> Isometry3<f64> {
        let rot = UnitQuaternion::from_axis_angle(&Unit::new_normalize(self.normal), turn);
        let to = self.pivot.coords + shift;
        Isometry3::from_parts(Translation3::from(to - rot * self.pivot.coords), rot) * pose
    }

    /// `pose` moved as far as the face's evidence weighs against what ICP's surfaces fixed:
    /// `plane_info` is the point-to-plane information JᵀJ of the ICP at `pose` (rotation about
    /// the base origin first, then translation) and `sigma` its residual σ. Where the seen
    /// surfaces hold the pose in the face's plane (side walls seen obliquely) the face moves it
    /// little; where only the face is seen (it fixes nothing in its own plane) the face decides.
    pub fn fuse(
        &self,
        pose: &Isometry3<f64>,
        plane_info: &Matrix6<f64>,
        sigma: f64,
        prm: &FaceParams,
    ) -> Isometry3<f64> {
        if !sigma.is_finite() || sigma <= 0.0 {
            return self.apply(pose);
        }
        let s2 = sigma.max(prm.min_sigma_m).powi(2);
        let lambda = plane_info / s2;
        // The face measures the pivot's in-plane motion and the turn about the normal:
        // m = H x for a small motion x = (w, t) acting as p ↦ p + w × p + t.
        let g = self.pivot.coords;
        let [u, v] = self.in_plane;
        let row = |a: Vector3<f64>, b: Vector3<f64>| Vector6::new(a.x, a.y, a.z, b.x, b.y, b.z);
        let rows = [
            (row(g.cross(&u), u), self.shift.dot(&u), prm.sigma_shift_m),
            (row(g.cross(&v), v), self.shift.dot(&v), prm.sigma_shift_m),
            (
                row(self.normal, Vector3::zeros()),
                self.turn,
                self.sigma_turn_rad,
            ),
        ];
        let mut f = Matrix6::zeros();
        let mut fm = Vector6::zeros();
        for (h, m, sd) in rows {
            let w = 1.0 / (sd * sd);
            f += h * h.transpose() * w;
            fm += h * (m * w);
        }
        let Some(x) = (lambda + f).cholesky().map(|c| c.solve(&fm)) else {
            return *pose;
        };
        let w = Vector3::new(x[0], x[1], x[2]);
        let t = Vector3::new(x[3], x[4], x[5]);
        let dr = UnitQuaternion::from_scaled_axis(w);
        Isometry3::from_parts(
            Translation3::from(dr * pose.translation.vector + t),
            dr * pose.rotation,
        )
    }
}

#[cfg(test)]
pub(crate) mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use domain::cloud::CloudView;
    use hw::Camera;
    use hw::part::PartModel;
    use hw::scene::SimScene;
    use hw::sim_camera::{NoiseModel, SimCamera, SimCameraConfig};
    use shared_types::PointXyz;
    use std::sync::Arc;

    /// A generated part alone, lying flat, seen straight down from 1 m: the model, its true pose,
    /// the frame and the camera.
    fn lone_from_above(
        k: usize,
        noise: NoiseModel,
    ) -> (Model, Isometry3<f64>, Vec<PointXyz>, hw::FrameInfo) {
        lone_seen_from(k, noise, [0.0, 0.0, 1000.0])
    }

    /// [`lone_from_above`] with the camera at `position_mm`, looking at the origin.
    fn lone_seen_from(
        k: usize,
        noise: NoiseModel,
        position_mm: [f64; 3],
    ) -> (Model, Isometry3<f64>, Vec<PointXyz>, hw::FrameInfo) {
        let dir = tempfile::tempdir().unwrap();
        let names = hw::partgen::write_set(dir.path(), 7, 3).unwrap();
        let part = Arc::new(PartModel::load(dir.path(), &names[k]).unwrap());
        lone_part_seen_from(part, noise, position_mm, 0.4, 3, 1)
    }

    /// `part` alone, lying flat turned by `yaw`, seen from `position_mm` (looking at the
    /// origin), the camera's noise drawn from `seed`, at 640 × 512 (focal length 700 px) times
    /// `scale`.
    fn lone_part_seen_from(
        part: Arc<PartModel>,
        noise: NoiseModel,
        position_mm: [f64; 3],
        yaw: f64,
        seed: u64,
        scale: u32,
    ) -> (Model, Isometry3<f64>, Vec<PointXyz>, hw::FrameInfo) {
        let scene = SimScene::lone(part.clone(), yaw).unwrap();
        let truth = scene.parts[0].base_from_part;
        let (pts, info) = render(scene, noise, position_mm, seed, scale);
        let model = Model::new(&part, domain::model::DEFAULT_SPACING_M).unwrap();
        (model, truth, pts, info)
    }

    /// `scene` seen from `position_mm` (looking at the origin) at 640 × 512 (focal length
    /// 700 px) times `scale`, the camera's noise drawn from `seed`.
    fn render(
        scene: SimScene,
        noise: NoiseModel,
        position_mm: [f64; 3],
        seed: u64,
        scale: u32,
    ) -> (Vec<PointXyz>, hw::FrameInfo) {
        let cfg = SimCameraConfig {
            width: 640 * scale,
            height: 512 * scale,
            focal_length_px: 700.0 * scale as f64,
            position_mm,
            look_at_mm: [0.0, 0.0, 0.0],
            noise_model: noise,
            seed,
            ..Default::default()
        };
        let mut cam = SimCamera::new(cfg, scene);
        let mut pts = vec![PointXyz::NAN; (640 * 512 * scale * scale) as usize];
        let info = cam.capture(&mut pts).unwrap();
        (pts, info)
    }

    /// How far (degrees, modulo the symmetry) `truth` turned by `turn_deg` about the vertical
    /// through its origin is still off after one face alignment on the plane through `on`, and
    /// the fit that turned it.
    fn turned_back_fit(
        model: &Model,
        truth: &Isometry3<f64>,
        scene: &ScoreScene,
        on: &Point3<f64>,
        turn_deg: f64,
    ) -> (f64, FaceFit) {
        let c = truth.translation.vector;
        let rot = UnitQuaternion::from_axis_angle(&Vector3::z_axis(), turn_deg.to_radians());
        let off = Translation3::from(c) * rot * Translation3::from(-c) * truth;
        let fit = align(
            model,
            &off,
            scene,
            &Vector3::z(),
            on,
            1,
            &FaceParams::default(),
        )
        .unwrap_or_else(|| panic!("turned {turn_deg}°: not aligned"));
        let r = crate::pose_error(&fit.apply(&off), truth, &model.symmetry)
            .1
            .to_degrees();
        (r, fit)
    }

    /// `part` lying flat under an overhead camera at the cell's 1280 × 1024, turned by a yaw the
    /// noise seed `seed` also gives.
    fn flat_from_above(
        part: &Arc<PartModel>,
        noise: NoiseModel,
        seed: u64,
    ) -> (Model, Isometry3<f64>, Vec<PointXyz>, hw::FrameInfo) {
        let yaw = (seed as f64 * 0.77).sin() * 3.0;
        lone_part_seen_from(part.clone(), noise, [0.0, 0.0, 1000.0], yaw, seed, 2)
    }

    /// The scorer's scene of a frame.
    pub(crate) fn scene_of<'a>(pts: &'a [PointXyz], info: &hw::FrameInfo) -> ScoreScene<'a> {
        let index_points: Vec<[f32; 3]> = pts
            .iter()
            .filter(|p| p.is_valid())
            .map(|p| [p.x, p.y, p.z])
            .collect();
        ScoreScene {
            view: CloudView {
                points: pts,
                width: info.width as usize,
                height: info.height as usize,
                camera: camera_centre(&info.base_from_camera),
                pixel_m: 1.0 / info.intrinsics.fx,
            },
            grid: domain::grid::PointGrid::new(&index_points, domain::grid::DEFAULT_CELL_M),
            index_normals: vec![Vector3::zeros(); index_points.len()],
            index_feature: vec![0; index_points.len()],
            index_points,
            camera_from_base: info.base_from_camera.inverse(),
            intrinsics: Some(info.intrinsics),
        }
    }

    /// The top of a part lying flat: the highest vertex's height.
    fn top(model: &Model, pose: &Isometry3<f64>) -> Point3<f64> {
        let z = model
            .vertices
            .iter()
            .map(|v| (pose * v).z)
            .fold(f64::NEG_INFINITY, f64::max);
        Point3::new(pose.translation.x, pose.translation.y, z)
    }

    /// A posture slid 2 mm along the top face and turned 3° about its normal, as ICP leaves a
    /// flat part under an overhead stereo camera, comes back to the true pose, with either sensor
    /// model, for a polygon extrusion and a plate with a hole.
    #[test]
    fn a_slid_flat_part_is_put_back_on_its_face() {
        for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
            for k in [0, 1] {
                let (model, truth, pts, info) = lone_from_above(k, noise);
                let scene = scene_of(&pts, &info);
                let on = top(&model, &truth);
                let slide = Isometry3::from_parts(
                    Translation3::new(0.0016, -0.0012, 0.0),
                    UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 3f64.to_radians()),
                );
                let c = truth.translation.vector;
                let off = Translation3::from(c) * slide * Translation3::from(-c) * truth;
                let (e0, r0) = crate::pose_error(&off, &truth, &[]);
                let prm = FaceParams::default();
                let mut pose = off;
                for _ in 0..2 {
                    pose = align(&model, &pose, &scene, &Vector3::z(), &on, 1, &prm)
                        .unwrap_or_else(|| panic!("{noise:?} part {k}: not aligned"))
                        .apply(&pose);
                }
                let (e, r) = crate::pose_error(&pose, &truth, &[]);
                assert!(
                    e < 0.8e-3 && r < 1.5f64.to_radians(),
                    "{noise:?} part {k}: {:.2} mm {:.2}° → {:.2} mm {:.2}°",
                    e0 * 1e3,
                    r0.to_degrees(),
                    e * 1e3,
                    r.to_degrees()
                );
            }
        }
    }

    /// A face with principal axes (generated polygon extrusions, a plate with a hole, the
    /// calibration block's 80 × 60 top), lying flat under an overhead camera at the cell's
    /// 1280 × 1024, is turned by its outline: from 3° either way, at five yaws, with either sensor
    /// model, the fit lays it back within 1° (0.5° on average; measured 0.24° / 0.37°, at most
    /// 0.76°), and its turn weighs with a σ under 1° — where the axes' turn weighed 3° and ICP's
    /// turn about the normal decided (the gate bench's false accepts of flat parts 2–6° off).
    #[test]
    fn a_face_with_axes_seen_from_above_is_turned_by_its_outline() {
        let dir = tempfile::tempdir().unwrap();
        let names = hw::partgen::write_set(dir.path(), 11, 3).unwrap();
        let shipped = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let parts: Vec<Arc<PartModel>> = [names[0].as_str(), names[1].as_str()]
            .iter()
            .map(|n| Arc::new(PartModel::load(dir.path(), n).unwrap()))
            .chain([Arc::new(
                PartModel::load(&shipped, "calibration-block").unwrap(),
            )])
            .collect();
        for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
            let (mut sum, mut n) = (0.0, 0);
            for part in &parts {
                for seed in 3..8u64 {
                    let (model, truth, pts, info) = flat_from_above(part, noise, seed);
                    let scene = scene_of(&pts, &info);
                    let on = top(&model, &truth);
                    for turn_deg in [3.0f64, -3.0] {
                        let (r, fit) = turned_back_fit(&model, &truth, &scene, &on, turn_deg);
                        assert!(
                            r < 1.0 && fit.sigma_turn_rad < 1f64.to_radians(),
                            "{noise:?} {} seed {seed}, turned {turn_deg}°: {r:.2}° off after the fit, weighing σ {:.2}°",
                            part.name,
                            fit.sigma_turn_rad.to_degrees()
                        );
                        sum += r;
                        n += 1;
                    }
                }
            }
            let mean_deg = sum / n as f64;
            assert!(mean_deg < 0.5, "{noise:?}: {mean_deg:.2}° off on average");
        }
    }

    /// A face with no principal axis (the shipped hexagonal prism's, lying flat under an overhead
    /// camera at the cell's 1280 × 1024) is turned by its sixth angular harmonic: a posture
    /// turned 3° either way about the prism's axis comes back to within 1.2° (structured light)
    /// and 2.5° (active stereo) at every one of ten yaws, and within 0.6° / 1.2° on average
    /// (the harmonic is told modulo 60°; without it the turn stays at 3°).
    #[test]
    fn a_hexagon_seen_from_above_is_turned_back_by_its_outline() {
        let parts = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let part = Arc::new(PartModel::load(&parts, "hex-prism").unwrap());
        for (noise, worst, mean) in [
            (NoiseModel::StructuredLight, 1.2, 0.6),
            (NoiseModel::ActiveStereo, 2.5, 1.2),
        ] {
            let mut sum = 0.0;
            let mut n = 0;
            for seed in 3..13u64 {
                let (model, truth, pts, info) = flat_from_above(&part, noise, seed);
                let scene = scene_of(&pts, &info);
                let on = top(&model, &truth);
                for turn_deg in [3.0f64, -3.0] {
                    let r = turned_back_fit(&model, &truth, &scene, &on, turn_deg).0;
                    assert!(
                        r < worst,
                        "{noise:?} seed {seed}, turned {turn_deg}°: {r:.2}° off after the fit"
                    );
                    sum += r;
                    n += 1;
                }
            }
            let mean_deg = sum / n as f64;
            assert!(mean_deg < mean, "{noise:?}: {mean_deg:.2}° off on average");
        }
    }

    /// A hexagon partly hidden by something nearer (a block held 10 mm above it, over its
    /// outer third) is still turned by its harmonic, not by its seen part's axes (which it has:
    /// with the rule "harmonic only where the seen part has no axes" this test fails). At the
    /// true pose the turn found is within 1° of 0, and a posture turned 3° either way comes back
    /// as well as a whole hexagon's (`a_hexagon_seen_from_above_is_turned_back_by_its_outline`),
    /// with either sensor model. (Leaving out the occluder's edge is not what this set-up
    /// tests: here the result is the same without it; it mattered in a pile of prisms, see
    /// BENCHMARKS.md, Matcher, 2026-12-23 evening.)
    #[test]
    fn a_partly_hidden_hexagon_is_turned_by_its_own_edges() {
        let parts = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let hex = Arc::new(PartModel::load(&parts, "hex-prism").unwrap());
        let block = Arc::new(PartModel::load(&parts, "calibration-block").unwrap());
        let prm = FaceParams::default();
        for (noise, worst) in [
            (NoiseModel::StructuredLight, 1.2),
            (NoiseModel::ActiveStereo, 2.5),
        ] {
            for (seed, yaw) in [(3u64, 0.4), (4, 1.3), (5, -0.7)] {
                let lone = SimScene::lone(hex.clone(), yaw).unwrap();
                let truth = lone.parts[0].base_from_part;
                // The block's bottom 10 mm above the prism's top, its edge 8 mm past the centre.
                let over = Isometry3::translation(0.048, 0.0, 0.050);
                let scene = SimScene::from_parts(
                    &hw::scene::BinConfig::default(),
                    vec![hex.clone(), block.clone()],
                    vec![
                        hw::scene::PlacedPart {
                            model: 0,
                            base_from_part: truth,
                        },
                        hw::scene::PlacedPart {
                            model: 1,
                            base_from_part: over,
                        },
                    ],
                )
                .unwrap();
                let (pts, info) = render(scene, noise, [0.0, 0.0, 1000.0], seed, 2);
                let model = Model::new(&hex, domain::model::DEFAULT_SPACING_M).unwrap();
                let scene = scene_of(&pts, &info);
                let on = top(&model, &truth);
                let at_truth = align(&model, &truth, &scene, &Vector3::z(), &on, 1, &prm)
                    .unwrap_or_else(|| panic!("{noise:?} seed {seed}: not aligned at the truth"));
                assert_eq!(
                    at_truth.sigma_turn_rad, prm.sigma_harmonic_turn_rad,
                    "{noise:?} seed {seed}: not turned by the harmonic"
                );
                assert!(
                    at_truth.turn.abs() < 1f64.to_radians(),
                    "{noise:?} seed {seed}: turned {:.2}° at the truth",
                    at_truth.turn.to_degrees()
                );
                for turn_deg in [3.0f64, -3.0] {
                    let r = turned_back_fit(&model, &truth, &scene, &on, turn_deg).0;
                    assert!(
                        r < worst,
                        "{noise:?} seed {seed}, turned {turn_deg}°: {r:.2}° off after the fit"
                    );
                }
            }
        }
    }

    /// A flat part turned over (about an axis in its top face, its top kept at the same
    /// height) or by a half turn in its face sits on the seen face with the same centroid and
    /// axes; the outline's third moments tell, and the turned posture comes back to the truth.
    /// The true pose is left as it is. Both sensor models; the polygon extrusion and the plate.
    #[test]
    fn a_part_turned_over_or_round_is_told_by_its_outline() {
        for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
            for k in [0, 1] {
                let (model, truth, pts, info) = lone_from_above(k, noise);
                let scene = scene_of(&pts, &info);
                let on = top(&model, &truth);
                let prm = FaceParams::default();
                let fit = |pose: &Isometry3<f64>| {
                    align(&model, pose, &scene, &Vector3::z(), &on, 1, &prm)
                        .unwrap_or_else(|| panic!("{noise:?} part {k}: not aligned"))
                };
                assert_eq!(
                    fit(&truth).handedness,
                    Handedness::Same,
                    "{noise:?} part {k}"
                );
                // ICP leaves a turned-over face with its axes on the scene face's: turned over
                // about one of the seen top face's principal axes (from the frame's points on
                // it, not the bin's rim at the same height), through its centroid.
                let on_top: Vec<Vector2<f64>> = pts
                    .iter()
                    .filter(|p| {
                        p.is_valid()
                            && (p.z as f64 - on.z).abs() < 0.0015
                            && (p.x as f64 - on.x).hypot(p.y as f64 - on.y) < 0.1
                    })
                    .map(|p| Vector2::new(p.x as f64, p.y as f64))
                    .collect();
                let mean = on_top.iter().sum::<Vector2<f64>>() / on_top.len() as f64;
                let cov = on_top
                    .iter()
                    .map(|p| (p - mean) * (p - mean).transpose())
                    .sum::<Matrix2<f64>>();
                let (phi, _) = axis(&cov);

                let c = Point3::new(mean.x, mean.y, on.z);
                let major = Vector3::new(phi.cos(), phi.sin(), 0.0);
                let minor = Vector3::new(-phi.sin(), phi.cos(), 0.0);
                for (name, axis) in [
                    ("turned over", major),
                    ("turned over", minor),
                    ("half turn", Vector3::z()),
                ] {
                    let r = UnitQuaternion::from_axis_angle(
                        &Unit::new_normalize(axis),
                        std::f64::consts::PI,
                    );
                    let about = Translation3::from(c.coords);
                    let mut wrong = about * r * about.inverse() * truth;
                    // Its top on the true top.
                    wrong = Translation3::new(0.0, 0.0, on.z - top(&model, &wrong).z) * wrong;
                    let (e0, r0) = crate::pose_error(&wrong, &truth, &[]);
                    let f = fit(&wrong);
                    let mut back = f.turned(&model, &wrong).unwrap_or_else(|| {
                        panic!("{noise:?} part {k} {name} about {axis:?}: not told ({e0:.4} m {r0:.2} rad)")
                    });
                    // Turned about the face's own axis, which the flip's axis only approximates:
                    // then aligned as the matcher does.
                    for _ in 0..2 {
                        let f = fit(&back);
                        assert_eq!(f.handedness, Handedness::Same, "{noise:?} part {k} {name}");
                        back = f.apply(&back);
                    }
                    let (e, r) = crate::pose_error(&back, &truth, &[]);
                    assert!(
                        e < 1e-3 && r < 2f64.to_radians(),
                        "{noise:?} part {k} {name}: {:.2} mm {:.1}° → {:.2} mm {:.1}°",
                        e0 * 1e3,
                        r0.to_degrees(),
                        e * 1e3,
                        r.to_degrees()
                    );
                }
            }
        }
    }

    /// A model whose face is not the surface seen (the part scaled to 85 %) is left alone.
    #[test]
    fn a_face_of_another_size_is_left_alone() {
        let (model, truth, pts, info) = lone_from_above(1, NoiseModel::StructuredLight);
        let scene = scene_of(&pts, &info);
        let dir = tempfile::tempdir().unwrap();
        let names = hw::partgen::write_set(dir.path(), 7, 3).unwrap();
        let small = PartModel::load(dir.path(), &names[1]).unwrap().scaled(0.85);
        let small = Model::new(&small, domain::model::DEFAULT_SPACING_M).unwrap();
        let on = top(&model, &truth);
        // The small plate's top on the big one's top.
        let lift = on.z - top(&small, &truth).z;
        let pose = Translation3::new(0.0, 0.0, lift) * truth;
        assert!(
            align(
                &small,
                &pose,
                &scene,
                &Vector3::z(),
                &on,
                1,
                &FaceParams::default()
            )
            .is_none()
        );
    }

    /// Of a posture's model points (`domain::visibility::point_fate`): seen through off any
    /// rim, seen through on a silhouette's rim, steep on a pixel without a return, and scored
    /// by distance on a pixel without a return.
    fn fates(scene: &ScoreScene, model: &Model, pose: &Isometry3<f64>) -> [usize; 4] {
        use domain::visibility::{PointFate, ScoreParams, camera_in_part, point_fate};
        let prm = ScoreParams::default();
        let cam = camera_in_part(scene, pose);
        let mut n = [0; 4];
        for i in 0..model.points.len() {
            match point_fate(scene, model, pose, &cam, i, &prm) {
                PointFate::SeenThrough => n[0] += 1,
                PointFate::RimThrough(..) => n[1] += 1,
                PointFate::NoReturn => n[2] += 1,
                PointFate::Seen(..) => {
                    n[3] += usize::from(pixel_of(scene, &(pose * model.points[i])).is_some_and(
                        |(u, v)| !scene.view.points[v * scene.view.width + u].is_valid(),
                    ))
                }
                _ => {}
            }
        }
        n
    }

    /// The pixel `p` (base frame) falls on.
    fn pixel_of(scene: &ScoreScene, p: &Point3<f64>) -> Option<(usize, usize)> {
        let k = scene.intrinsics?;
        let c = scene.camera_from_base * p;
        let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
        (u >= 0.0
            && v >= 0.0
            && (u as usize) < scene.view.width
            && (v as usize) < scene.view.height)
            .then(|| (u.round() as usize, v.round() as usize))
    }

    /// Blanks the 9 × 9 pixels around the centre of the part's top face (a specular hole).
    fn punch_top(
        pts: &mut [PointXyz],
        model: &Model,
        truth: &Isometry3<f64>,
        info: &hw::FrameInfo,
    ) {
        let (cu, cv) = pixel_of(&scene_of(pts, info), &top(model, truth)).unwrap();
        for v in cv - 4..=cv + 4 {
            for u in cu - 4..=cu + 4 {
                pts[v * 640 + u] = PointXyz::NAN;
            }
        }
    }

    #[test]
    fn a_silhouette_rim_is_not_free_space_and_a_posture_hanging_beyond_the_edge_is() {
        for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
            for k in [0, 1] {
                let (model, truth, pts, info) = lone_from_above(k, noise);
                let scene = scene_of(&pts, &info);
                let [free, rim, ..] = fates(&scene, &model, &truth);
                // The true pose: what the camera saw farther lies on the outline's rim (every
                // sensor places an edge to a pixel; stereo mixes the two depths there).
                assert!(
                    free <= 2 && rim > 0,
                    "{noise:?} part {k}: truth {free} free, {rim} rim"
                );
                // Moved 6 mm sideways it hangs over the floor: free space, off the rim.
                let hanging = Translation3::new(0.006, 0.0, 0.0) * truth;
                let [free, rim, ..] = fates(&scene, &model, &hanging);
                assert!(
                    free >= 40 && free > rim / 2,
                    "{noise:?} part {k}: hanging {free} free, {rim} rim"
                );
            }
        }
    }

    #[test]
    fn a_hole_in_a_face_seen_squarely_speaks_against_a_posture_and_one_in_a_steep_face_does_not() {
        for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
            // From above, the top face is seen squarely: its points on the hole are scored.
            let (model, truth, mut pts, info) = lone_from_above(0, noise);
            let [.., steep, scored] = fates(&scene_of(&pts, &info), &model, &truth);
            punch_top(&mut pts, &model, &truth, &info);
            let [.., steep_h, scored_h] = fates(&scene_of(&pts, &info), &model, &truth);
            assert_eq!(steep_h, steep, "{noise:?} from above");
            assert!(
                scored_h >= scored + 10,
                "{noise:?} from above: {scored} → {scored_h}"
            );
            // From 70° off vertical the same face is steep (cos 0.34): its hole is left out.
            let s = 70f64.to_radians();
            let (model, truth, mut pts, info) =
                lone_seen_from(0, noise, [0.0, -1000.0 * s.sin(), 1000.0 * s.cos()]);
            let [.., steep, scored] = fates(&scene_of(&pts, &info), &model, &truth);
            punch_top(&mut pts, &model, &truth, &info);
            let [.., steep_h, scored_h] = fates(&scene_of(&pts, &info), &model, &truth);
            assert!(
                steep_h >= steep + 10,
                "{noise:?} from 70°: {steep} → {steep_h}"
            );
            assert_eq!(scored_h, scored, "{noise:?} from 70°");
        }
    }

    /// The scene carries on across the edges of a posture fitted inside a larger face, and not
    /// across those of the part itself: a generated plate and extrusion alone under an overhead
    /// camera, with either sensor model, and the same part shrunk to half its size with its top face in
    /// the true top face's plane (the absent-type detections the matcher refuses by it).
    #[test]
    fn the_scene_carries_on_beyond_a_smaller_face_fitted_inside_a_larger_one() {
        use domain::visibility::{ContinuationParams, continuation};
        let dir = tempfile::tempdir().unwrap();
        let names = hw::partgen::write_set(dir.path(), 7, 3).unwrap();
        for noise in [NoiseModel::StructuredLight, NoiseModel::ActiveStereo] {
            for k in [0, 1] {
                let (model, truth, pts, info) = lone_from_above(k, noise);
                let scene = scene_of(&pts, &info);
                let prm = ContinuationParams::default();
                let own = continuation(&scene, &model, &truth, &prm);
                assert!(
                    own.ended > 10 && own.share() < 0.05,
                    "{noise:?} part {k}, true pose: {own:?}"
                );
                let part = PartModel::load(dir.path(), &names[k]).unwrap();
                let small =
                    Model::new(&part.scaled(0.5), domain::model::DEFAULT_SPACING_M).unwrap();
                // The shrunk part's top face at the true top, over the true face's centre.
                let lift = top(&model, &truth).z - top(&small, &truth).z;
                let centre = |m: &Model| {
                    let n = m.points.len() as f64;
                    m.points.iter().fold(Vector3::zeros(), |a, p| a + p.coords) / n
                };
                let shift = truth.rotation * (centre(&model) - centre(&small));
                let inside = Translation3::new(shift.x, shift.y, lift) * truth;
                let fitted = continuation(&scene, &small, &inside, &prm);
                assert!(
                    fitted.continued + fitted.ended > 10 && fitted.share() > 0.6,
                    "{noise:?} part {k}, shrunk inside the face: {fitted:?}"
                );
            }
        }
    }
}

#[cfg(test)]
mod fuse_tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn fit() -> FaceFit {
        FaceFit {
            normal: Vector3::z(),
            pivot: Point3::new(0.05, -0.02, 0.03),
            shift: Vector3::new(0.002, -0.001, 0.0),
            turn: 2f64.to_radians(),
            sigma_turn_rad: FaceParams::default().sigma_turn_rad,
            in_plane: [Vector3::x(), Vector3::y()],
            handedness: Handedness::Same,
            placed: true,
        }
    }

    fn pose() -> Isometry3<f64> {
        Isometry3::new(Vector3::new(0.05, -0.02, 0.02), Vector3::new(0.0, 0.0, 0.4))
    }

    /// Where ICP's surfaces fix nothing in the face's plane (one flat face: only the height and
    /// the two tilts are held), the fused posture is the face's.
    #[test]
    fn a_lone_face_decides_its_plane() {
        let mut info = Matrix6::zeros();
        // Point-to-plane rows of points on the plane z = 0.03 around the pivot: normal (0, 0, 1).
        for (x, y) in [(0.04, -0.03), (0.06, -0.03), (0.05, -0.01), (0.045, -0.015)] {
            let p = Vector3::new(x, y, 0.03);
            let n = Vector3::z();
            let j = Vector6::from_iterator(p.cross(&n).iter().copied().chain(n.iter().copied()));
            info += j * j.transpose() * 1e3;
        }
        let f = fit();
        let fused = f.fuse(&pose(), &info, 0.0005, &FaceParams::default());
        let full = f.apply(&pose());
        let (e, r) = crate::pose_error(&fused, &full, &[]);
        assert!(e < 5e-5 && r < 0.05f64.to_radians(), "{e} m {r} rad");
    }

    /// Where the surfaces pin the posture (information far beyond the face's σ), it hardly moves.
    #[test]
    fn surfaces_that_pin_the_pose_outweigh_the_face() {
        let info = Matrix6::identity() * 1e6;
        let f = fit();
        let fused = f.fuse(&pose(), &info, 0.0005, &FaceParams::default());
        let (e, r) = crate::pose_error(&fused, &pose(), &[]);
        let (e_full, _) = crate::pose_error(&f.apply(&pose()), &pose(), &[]);
        assert!(e < 0.1 * e_full && r < 0.2f64.to_radians(), "{e} m {r} rad");
    }
}
