//! What the camera would see of a part in a posture (Kaipa et al. §4.1 step 4's scoring, and the
//! evidence of §4.2): each model point is back-facing, seen edge-on, hidden by the part itself,
//! hidden by something nearer, seen through (free space where the model claims surface) or seen
//! at some distance from the nearest scene point. The matcher ranks postures by it; the gate
//! judges a match by it.

use crate::cloud::CloudView;
use crate::grid::PointGrid;
use crate::model::Model;
use nalgebra::{Isometry3, Point3, Vector3};
use parry3d::query::{Ray, RayCast};
use shared_types::Intrinsics;

/// The scene as the scorer needs it.
pub struct ScoreScene<'a> {
    /// The cloud.
    pub view: CloudView<'a>,
    /// Index over (a subsample of) the valid scene points, `index_points` (exact nearest-point
    /// queries; see [`crate::grid`] for why a grid and not a KD-tree).
    pub grid: PointGrid,
    /// The indexed points.
    pub index_points: Vec<[f32; 3]>,
    /// Normal at each tree point (zero if undefined).
    pub index_normals: Vec<Vector3<f64>>,
    /// Index of each tree point in the feature image (the cloud, or its subsample).
    pub index_feature: Vec<u32>,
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
    /// The camera saw farther than the point (free space where the model claims surface), on a
    /// silhouette's rim or not.
    pub seen_through: usize,
    /// Of those, on a silhouette's rim with the pixel's depth between the point's and a farther
    /// surface beside it: a mixed pixel, what a camera makes at a real outline.
    pub mixed_rim: usize,
    /// At the observed depth (or no return on a surface seen squarely, or an unorganised
    /// cloud), scored by distance.
    pub consistent: usize,
    /// Of those, within `ScoreParams::support_m` of the scene.
    pub supported: usize,
    /// Seen steeply on a pixel that returned nothing: filtered out of ρ.
    pub no_return: usize,
}

impl ScoreScene<'_> {
    /// Distance and index (into `index_points`) of the nearest scene point; (∞, `usize::MAX`)
    /// when the scene has no point.
    #[inline]
    pub fn nearest(&self, p: &Point3<f64>) -> (f64, usize) {
        match self.grid.nearest(&[p.x as f32, p.y as f32, p.z as f32]) {
            Some((d2, i)) => ((d2 as f64).sqrt(), i as usize),
            None => (f64::INFINITY, usize::MAX),
        }
    }

    /// Distance and index of the nearest scene point if it lies within `max_m`: cheaper than
    /// [`ScoreScene::nearest`] where anything farther is discarded anyway.
    #[inline]
    pub fn nearest_within(&self, p: &Point3<f64>, max_m: f64) -> Option<(f64, usize)> {
        self.grid
            .nearest_within(&[p.x as f32, p.y as f32, p.z as f32], max_m as f32)
            .map(|(d2, i)| ((d2 as f64).sqrt(), i as usize))
    }

    /// What the organised cloud saw along the pixel ray through `p`, and how far behind the
    /// observed surface the point lies, metres (0 unless hidden).
    fn sight_gap(&self, p: &Point3<f64>, tol: f64) -> (Sight, f64) {
        match self.look(p) {
            Look::NoImage => (Sight::Unknown, 0.0),
            // Behind the camera or outside the image: not seen.
            Look::OffImage => (Sight::Hidden, f64::INFINITY),
            Look::Pixel { seen: None, .. } => (Sight::NoReturn, 0.0),
            Look::Pixel {
                at: pc,
                seen: Some(qc),
                pixel,
            } => {
                if qc.z < pc.z - tol {
                    (Sight::Hidden, pc.z - qc.z)
                } else if qc.z > pc.z + tol {
                    if self.returned_near(pixel, pc.z, tol) {
                        (
                            Sight::RimThrough {
                                mixed: self.farther_near(pixel, qc.z, tol),
                            },
                            0.0,
                        )
                    } else {
                        (Sight::SeenThrough, 0.0)
                    }
                } else {
                    (Sight::Consistent, 0.0)
                }
            }
        }
    }

    /// True when a pixel within [`SILHOUETTE_BAND_PX`] of `pixel` returned a surface at depth
    /// `z` (camera frame, within `tol`): the point lies on the rim of a surface the camera did
    /// see there, so seeing farther on its own pixel may be what every depth camera does at a
    /// silhouette (the outline placed to a pixel, lateral jitter, a stereo correlation window
    /// straddling the jump) rather than free space.
    fn returned_near(&self, pixel: (usize, usize), z: f64, tol: f64) -> bool {
        self.any_depth_near(pixel, SILHOUETTE_BAND_PX, |d| (d - z).abs() <= tol)
    }

    /// True when a pixel within [`MIXED_BAND_PX`] of `pixel` returned a surface farther than
    /// depth `z` (camera frame) by more than `tol`: a rim pixel whose own depth lies between
    /// the posture's surface and a farther surface beside it is a mixed pixel (a stereo
    /// correlation window or a time-of-flight footprint straddling the jump), which a camera
    /// makes at a real part's outline; a surface that is not there leaves its pixels on the
    /// background itself.
    fn farther_near(&self, pixel: (usize, usize), z: f64, tol: f64) -> bool {
        self.any_depth_near(pixel, MIXED_BAND_PX, |d| d > z + tol)
    }

    /// True when a pixel within `r` of `pixel` (each way) returned a point whose camera-frame
    /// depth satisfies `test`.
    fn any_depth_near(&self, (u, v): (usize, usize), r: usize, test: impl Fn(f64) -> bool) -> bool {
        let (w, h) = (self.view.width, self.view.height);
        (v.saturating_sub(r)..(v + r + 1).min(h)).any(|y| {
            (u.saturating_sub(r)..(u + r + 1).min(w)).any(|x| {
                let q = self.view.points[y * w + x];
                q.is_valid()
                    && test(
                        (self.camera_from_base * Point3::new(q.x as f64, q.y as f64, q.z as f64)).z,
                    )
            })
        })
    }

    /// The pixel ray through `p` (base frame) on the organised image: `p` and the scene point
    /// that pixel returned, both in the camera frame.
    fn look(&self, p: &Point3<f64>) -> Look {
        let Some(k) = self.intrinsics.filter(|k| k.fx > 0.0) else {
            return Look::NoImage;
        };
        if !self.view.organised() {
            return Look::NoImage;
        }
        let pc = self.camera_from_base * p;
        if pc.z <= 0.0 {
            return Look::OffImage;
        }
        let u = k.fx * pc.x / pc.z + k.cx;
        let v = k.fy * pc.y / pc.z + k.cy;
        // The nearest pixel centre, rounding half up: `f64::round` is a library call on the
        // baseline x86-64 target, and this runs for every model point in every posture. The
        // comparisons also send NaN off the image.
        let (w, h) = (self.view.width as f64, self.view.height as f64);
        if !(u >= -0.5 && v >= -0.5 && u < w - 0.5 && v < h - 0.5) {
            return Look::OffImage;
        }
        let (u, v) = ((u + 0.5) as usize, (v + 0.5) as usize);
        let Some(&q) = self.view.points.get(v * self.view.width + u) else {
            return Look::OffImage;
        };
        Look::Pixel {
            pixel: (u, v),
            at: pc,
            seen: q
                .is_valid()
                .then(|| self.camera_from_base * Point3::new(q.x as f64, q.y as f64, q.z as f64)),
        }
    }

    /// True if something nearer than `p` (by more than `tol`, metres) hides it from the camera.
    #[inline]
    pub fn occluded_by_scene(&self, p: &Point3<f64>, tol: f64) -> bool {
        // Only the depth comparison of `sight_gap`: whether a point seen through lies on a rim
        // does not matter here, and ICP asks this of every point in every iteration.
        matches!(self.look(p), Look::Pixel { at, seen: Some(qc), .. } if qc.z < at.z - tol)
    }
}

/// How far from a model point's pixel (pixels, each way) a return at the point's depth puts a point
/// seen through on a silhouette's rim ([`ScoreScene::returned_near`]).
pub const SILHOUETTE_BAND_PX: usize = 1;

/// How far from a rim point's pixel (pixels, each way) a farther return makes that pixel a mixed
/// pixel ([`ScoreScene::farther_near`]): the correlation window's half size and a pixel more,
/// since the background pixel next to a mixed one is often mixed or lost itself.
pub const MIXED_BAND_PX: usize = 2;

/// A point's pixel ray ([`ScoreScene::look`]).
enum Look {
    /// No organised image (or no intrinsics) to look in.
    NoImage,
    /// Behind the camera or outside the image.
    OffImage,
    /// On a pixel: the point in the camera frame, and what the pixel returned (camera frame),
    /// if anything.
    Pixel {
        at: Point3<f64>,
        seen: Option<Point3<f64>>,
        pixel: (usize, usize),
    },
}

/// What the camera saw along a model point's pixel ray.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
enum Sight {
    /// Something nearer hides the point (occlusion by another object): filtered out.
    Hidden,
    /// The camera saw farther than the point: the model claims a surface where there is none.
    SeenThrough,
    /// The camera saw farther than the point, and a pixel next to it saw a surface at its depth
    /// (the rim of a silhouette).
    RimThrough {
        /// The pixel's depth lies between the point's and a farther surface seen beside it.
        mixed: bool,
    },
    /// The observed surface is at the point.
    Consistent,
    /// An unorganised cloud (no image to look in).
    Unknown,
    /// The pixel returned nothing (dropout, a specular hole, a surface seen too obliquely for
    /// this sensor).
    NoReturn,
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
    /// A model point on a pixel that returned nothing is left out of ρ when its surface is seen
    /// at a cosine of incidence below this (depth cameras lose the return from steep surfaces:
    /// a stereo camera's texture is stretched, a structured-light pattern too dim), and scored
    /// by the distance to the nearest return when it faces the camera more squarely, where a
    /// hole is not what the sensor does to that surface and so speaks against the posture.
    pub no_return_cos: f64,
}

impl Default for ScoreParams {
    fn default() -> Self {
        Self {
            cutoff_m: 0.01,
            occlusion_tolerance_m: 0.004,
            self_occlusion: true,
            occluder_min_m: 0.008,
            support_m: 0.0015,
            min_incidence_cos: 0.1,
            no_return_cos: 0.5,
        }
    }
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
    /// The camera saw farther than the point, but a pixel next to its own saw a surface at its
    /// depth: on a silhouette's rim, where depth cameras place the outline to a pixel and mix
    /// the two surfaces' depths. Free space for the free-space test (a posture hanging a pixel
    /// or two beyond a real edge looks just the same), but scored in ρ by the distance to the
    /// nearest scene point (metres), not as the worst a point can score: the right posture of
    /// a part seen at 1 m has dozens of these along its outline. The flag: the pixel's depth
    /// lies between the point's and a farther surface seen beside it (a mixed pixel), which
    /// the free-space test does not count (`Census::mixed_rim`).
    RimThrough(f64, bool),
    /// Seen (at the observed depth, or an unorganised cloud), this far from the nearest scene
    /// point (metres) and that point's tree index.
    Seen(f64, usize),
    /// Its pixel returned nothing and its surface is seen steeply (below
    /// `ScoreParams::no_return_cos`). Filtered out of ρ: scoring it by the distance to the
    /// nearest return would charge the posture for what the sensor does to steep surfaces (a
    /// stereo camera returns little from side walls seen at 75–85°, which the scorer still
    /// counts visible).
    NoReturn,
}

/// Classifies model point `i` of `model` in `pose`; `cam_model` is the camera centre in the part
/// frame.
#[inline]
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
            seen_through: matches!(sight.0, Sight::SeenThrough | Sight::RimThrough { .. }),
        };
    }
    match sight {
        (Sight::Hidden, gap) => PointFate::Hidden(gap),
        (Sight::SeenThrough, _) => PointFate::SeenThrough,
        (Sight::RimThrough { mixed }, _) => PointFate::RimThrough(scene.nearest(&p).0, mixed),
        (Sight::Consistent | Sight::Unknown, _) => {
            let (d, k) = scene.nearest(&p);
            PointFate::Seen(d, k)
        }
        (Sight::NoReturn, _) if facing < prm.no_return_cos * to_cam.norm() => PointFate::NoReturn,
        (Sight::NoReturn, _) => {
            let (d, k) = scene.nearest(&p);
            PointFate::Seen(d, k)
        }
    }
}

/// The camera centre in the part frame of `pose`.
#[inline]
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
            PointFate::RimThrough(d, mixed) => {
                c.seen_through += 1;
                c.mixed_rim += mixed as usize;
                sum += d.min(prm.cutoff_m);
                visible += 1;
            }
            PointFate::NoReturn => c.no_return += 1,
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

/// Settings of [`continuation`].
#[derive(Debug, Clone, Copy)]
pub struct ContinuationParams {
    /// How far beyond a face's edge the scene is probed, metres: past the mixed pixels a depth
    /// camera returns across a jump.
    pub probe_m: f64,
    /// Spacing of the probes along an edge, metres.
    pub step_m: f64,
    /// A probed scene point this close to the face's plane carries the face on, metres.
    pub plane_tolerance_m: f64,
    /// Faces seen at a cosine of incidence below this are not probed (their plane is poorly
    /// measured edge-on).
    pub min_incidence_cos: f64,
    /// The face must be seen at its edge: the scene on the edge's pixel within this depth of
    /// the face, metres; and a probe whose scene point is this much nearer is hidden by
    /// something in front (no evidence either way).
    pub depth_tolerance_m: f64,
}

impl Default for ContinuationParams {
    fn default() -> Self {
        Self {
            probe_m: 0.005,
            step_m: 0.003,
            plane_tolerance_m: 0.0015,
            min_incidence_cos: 0.3,
            depth_tolerance_m: 0.0025,
        }
    }
}

/// What the scene does just beyond the edges of a posture's seen faces ([`continuation`]).
#[derive(Debug, Clone, Copy, Default, PartialEq, Eq)]
pub struct Continuation {
    /// Probes where the scene carries on in the face's plane.
    pub continued: usize,
    /// Probes where it drops away or turns (the face ends there, as a real part's face does).
    pub ended: usize,
}

impl Continuation {
    /// Share of the decided probes where the scene carries on (0 when none was decided).
    pub fn share(&self) -> f64 {
        self.continued as f64 / (self.continued + self.ended).max(1) as f64
    }
}

/// Probes the scene just beyond every edge where a seen face of `model` in `pose` ends (its
/// silhouette edges), on the organised image: a real part's face ends at its outline — beyond
/// it the camera sees the part's next face, something lower, or something in front — while a
/// posture fitted inside a larger object's face (a small plate on a large one, a short
/// extrusion on a long one) has the scene carry on in its plane across its edges. Needs an
/// organised cloud (all zero otherwise).
pub fn continuation(
    scene: &ScoreScene,
    model: &Model,
    pose: &Isometry3<f64>,
    prm: &ContinuationParams,
) -> Continuation {
    let mut out = Continuation::default();
    // The scene point on the pixel of `p` (base frame) and `p`, both in the camera frame; none
    // without an organised image, so nothing is decided there.
    let look = |p: &Point3<f64>| match scene.look(p) {
        Look::Pixel {
            at, seen: Some(q), ..
        } => Some((q, at)),
        _ => None,
    };
    let cam = camera_in_part(scene, pose);
    for e in &model.silhouette_edges {
        let len = e.length();
        if len < 2.0 * prm.step_m {
            continue;
        }
        let mid = Point3::from((e.a.coords + e.b.coords) / 2.0);
        let to_cam = cam - mid;
        if e.normal.dot(&to_cam) < prm.min_incidence_cos * to_cam.norm() {
            continue;
        }
        let n_c = scene.camera_from_base.rotation * (pose.rotation * e.normal);
        let dir = (e.b - e.a) / len;
        let steps = (len / prm.step_m).floor() as usize;
        for i in 1..steps {
            let a = e.a + dir * (i as f64 * prm.step_m);
            // Seen at its edge: just inside the face, the scene lies on it.
            let inside = pose * (a - e.outward * (0.3 * prm.probe_m));
            let Some((qi, pi)) = look(&inside) else {
                continue;
            };
            if (qi.z - pi.z).abs() > prm.depth_tolerance_m {
                continue;
            }
            let a_c = scene.camera_from_base * (pose * a);
            let Some((q, s)) = look(&(pose * (a + e.outward * prm.probe_m))) else {
                continue;
            };
            if q.z < s.z - prm.depth_tolerance_m {
                continue; // something in front: no evidence
            }
            // In the face's plane and at the probe, not in front of it.
            let h1 = n_c.dot(&(q - a_c));
            let carries_on =
                h1.abs() <= prm.plane_tolerance_m && q.z >= s.z - prm.plane_tolerance_m;
            // A surface that crosses the face's plane near the edge (the floor under a tilted
            // face whose edge rests a few millimetres above it) is near the plane at the probe
            // too, but rises out of it towards the face's outer side farther on, where a larger
            // face stays in it (or has ended: then the scene lies behind the plane).
            let touches = || {
                look(&(pose * (a + e.outward * (2.0 * prm.probe_m))))
                    .is_some_and(|(q2, _)| n_c.dot(&(q2 - a_c)) - h1 > 0.5 * prm.plane_tolerance_m)
            };
            if carries_on && !touches() {
                out.continued += 1;
            } else {
                out.ended += 1;
            }
        }
    }
    out
}
