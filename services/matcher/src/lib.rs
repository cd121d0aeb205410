//! The matcher stage (Kaipa et al. §4.1): finds instances of one part type in an organised (or
//! unorganised) cloud and estimates each pose with its uncertainty.
//!
//! Steps: normals → planar segments (region growing on the Gauss map with spatial connectivity)
//! → oriented edges where two segments meet, and one-plane boundary edges where a face ends at a
//! drop (`boundary`: so a camera looking straight down, parts lying flat and thin plates work) →
//! for every compatible (scene edge, model edge) pair, dock the model and line-search the
//! translation along the edge for the lowest ρ (mean nearest-neighbour distance of the visible
//! model points), both kinds ranked by the same score → beyond the paper: point-to-plane ICP
//! refinement of the best candidates; a face the camera sees whole (a part lying flat under an
//! overhead camera) then places the posture in the face's plane by its area's centroid and axes,
//! weighed against what ICP's surfaces fix there (`face`); several distinct instances
//! (non-maximum suppression), and a per-detection pose uncertainty from the ICP residual and
//! information matrix.
//!
//! Everything here runs in-process on a [`features::CloudView`]; the stage process wiring is in
//! the `stage` module.

pub mod boundary;
pub mod dock;
pub mod face;
pub mod features;
pub mod stage;

use dock::{
    boundary_docking, distinct_edges, distinct_silhouette_edges, docked_pose, dockings, refine,
};
use domain::cloud::CloudView;
use domain::grid::PointGrid;
use domain::model::Model;
use domain::visibility::{ScoreParams, ScoreScene, score};
use features::{FeatureParams, on_two_threads, par_map};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Isometry3, Matrix6, Point3, SymmetricEigen, UnitQuaternion, Vector3};
use shared_types::{Intrinsics, PointXyz, reason};
use std::time::Instant;

/// Matcher settings.
#[derive(Debug, Clone)]
pub struct MatcherParams {
    /// Scene feature extraction.
    pub features: FeatureParams,
    /// One-plane boundary edges (`None`: two-plane edges only, as in the paper).
    pub boundary: Option<boundary::BoundaryParams>,
    /// Model surface sampling spacing, metres.
    pub model_spacing_m: f64,
    /// Model points used in the coarse line search.
    pub coarse_points: usize,
    /// Model points (at most about) used in the final ICP pass and the reported ρ.
    pub fine_points: usize,
    /// Line-search step along an edge, metres.
    pub step_m: f64,
    /// Tolerance on the angle between face normals when pairing edges, radians.
    pub edge_angle_tolerance_rad: f64,
    /// Coarse candidates refined with ICP on the coarse model points.
    pub refine_candidates: usize,
    /// Of those, the best this many are polished with every model point and scored in full.
    pub polish_candidates: usize,
    /// Rounds of refinement down the candidate list while no posture is accepted (each round
    /// the next `refine_candidates` × 2 distinct candidates and `polish_candidates` polished).
    pub polish_rounds: usize,
    /// ICP iterations.
    pub icp_iterations: usize,
    /// A detection needs ρ at most this, metres.
    pub max_rho_m: f64,
    /// …and at most this fraction of the model filtered out.
    pub max_filtered: f64,
    /// An observed point this far inside the posture's solid contradicts it, metres.
    pub inside_depth_m: f64,
    /// A detection is refused when more scene points than this share of its visible model
    /// points lie inside its solid (`Found::inside`): the camera cannot see into a part, so the
    /// posture claims matter where the camera saw through it (a wrong part type whose seen
    /// faces fit). Right detections of the matcher bench's tuning seeds: at most 0.006.
    pub max_inside: f64,
    /// Instances closer than this (centre distance) are the same instance, metres.
    pub nms_distance_m: f64,
    /// Most instances returned.
    pub max_instances: usize,
    /// Height of the surface the parts rest on (the bin floor) in the base frame, metres: no part
    /// can reach below it, which rules out "ghost" postures that hide behind the floor.
    pub floor_z_m: Option<f64>,
    /// Half length and half width of the bin's inner floor (centred on the base origin), metres:
    /// parts lie inside the bin, so a posture reaching outside it (say, docked on a wall's top
    /// edge) is not a part.
    pub bin_half_extent_m: Option<[f64; 2]>,
    /// Features are extracted on an image subsampled to about this pixel size, metres.
    pub feature_spacing_m: f64,
    /// Scene points are subsampled for the scene index (`domain::grid`) to about this spacing,
    /// metres.
    pub index_spacing_m: f64,
    /// Scoring settings.
    pub score: ScoreParams,
    /// Worker threads for the coarse search.
    pub threads: usize,
    /// Ranking cost = ρ + this × filtered fraction, metres: a posture that hides most of the model
    /// behind other objects explains little of the scene and must not win on a small ρ.
    pub filtered_penalty_m: f64,
    /// A scene point farther than this from every model point lies beyond the model's outline,
    /// metres.
    pub outline_margin_m: f64,
    /// A detection is refused when more than this share of a scene plane that supports it lies
    /// beyond its outline: the plane belongs to a larger object (a wrong part type, or a piece
    /// of a bigger part that looks like this one).
    pub max_overhang: f64,
    /// A detection is refused when more than this share of the model points the camera should
    /// see lie where it saw farther (free space where the posture claims surface): a sub-shape
    /// of another part fitted on it leaves some of its own surface hanging in the air.
    pub max_seen_through: f64,
    /// A detection is refused when the scene carries on in the plane of its seen faces across
    /// more than this share of their edges (`domain::visibility::continuation`): the posture
    /// lies inside a larger object's face.
    pub max_continued: f64,
    /// How the edges are probed for [`MatcherParams::max_continued`].
    pub continuation: domain::visibility::ContinuationParams,
    /// A detection is refused when its lowest point hangs more than this above every surface
    /// the camera saw around its outline, and above the floor (`domain::support`): nothing seen
    /// holds it up, as when a part's face is fitted on another object's top face.
    pub max_float_m: f64,
    /// How the ring around the outline is looked at for [`MatcherParams::max_float_m`].
    pub support: domain::support::SupportParams,
    /// After the polish, a face seen whole is aligned in its plane by its area's centroid and
    /// axes (`face`); `None` leaves every posture as ICP made it.
    pub face: Option<face::FaceParams>,
    /// A posture whose face outline says it lies turned (`face::Handedness`) is replaced by the
    /// turned posture when that one, polished, costs at most this many times as much: the
    /// score barely tells the two apart (a near-symmetric outline), the outline does.
    pub turned_cost_ratio: f64,
}

impl Default for MatcherParams {
    fn default() -> Self {
        Self {
            features: FeatureParams::default(),
            boundary: Some(boundary::BoundaryParams::default()),
            model_spacing_m: domain::model::DEFAULT_SPACING_M,
            coarse_points: 160,
            fine_points: 1200,
            step_m: 0.003,
            edge_angle_tolerance_rad: 10f64.to_radians(),
            refine_candidates: 12,
            polish_candidates: 8,
            polish_rounds: 3,
            icp_iterations: 20,
            max_rho_m: 0.0025,
            max_filtered: 0.9,
            inside_depth_m: 0.003,
            max_inside: 0.05,
            nms_distance_m: 0.02,
            max_instances: shared_types::MAX_DETECTIONS,
            index_spacing_m: 0.0012,
            feature_spacing_m: 0.0006,
            floor_z_m: Some(0.0),
            bin_half_extent_m: Some([0.25, 0.2]),
            score: ScoreParams::default(),
            threads: 2,
            filtered_penalty_m: 0.004,
            outline_margin_m: 0.003,
            max_overhang: 0.05,
            max_seen_through: 0.06,
            max_continued: 0.12,
            continuation: domain::visibility::ContinuationParams::default(),
            max_float_m: 0.008,
            support: domain::support::SupportParams::default(),
            face: Some(face::FaceParams::default()),
            turned_cost_ratio: 1.25,
        }
    }
}

/// One detected instance.
#[derive(Debug, Clone)]
pub struct Found {
    /// Pose of the part in the base frame.
    pub base_from_part: Isometry3<f64>,
    /// ρ, metres (final, all model points, self-occlusion on).
    pub rho_m: f64,
    /// Filtered fraction.
    pub filtered_fraction: f64,
    /// 1-σ position uncertainty, metres.
    pub sigma_position_m: f64,
    /// 1-σ orientation uncertainty, radians.
    pub sigma_rotation_rad: f64,
    /// Where the model points went in the final scoring.
    pub census: domain::visibility::Census,
    /// Worst share of a supporting scene plane beyond the model's outline (see
    /// `MatcherParams::max_overhang`).
    pub overhang: f64,
    /// Observed scene points inside the solid (deeper than `MatcherParams::inside_depth_m`),
    /// as a fraction of the visible model points: the camera cannot see into a solid part.
    pub inside: f64,
    /// What the scene does just beyond the edges of the seen faces (see
    /// `MatcherParams::max_continued`).
    pub continuation: domain::visibility::Continuation,
    /// How far the posture's lowest point hangs above the highest surface the camera saw
    /// around its outline, metres (0 on the floor, NaN where the cloud is not organised; see
    /// `MatcherParams::max_float_m`).
    pub float_m: f64,
}

/// Ring pixels with a return [`domain::support::support`] needs before it decides anything.
const MIN_RING_POINTS: usize = 20;

/// True when more than `max_share` of the model points the camera should see at a posture lie
/// where it saw farther (`MatcherParams::max_seen_through`).
pub fn claims_free_space(census: &domain::visibility::Census, max_share: f64) -> bool {
    // Steep surfaces without a return count as shown: whether the camera returns from a steep
    // face says nothing about free space, and leaving them out would weigh the rest more.
    let seen = census.consistent + census.seen_through + census.no_return;
    // A mixed pixel on the rim is what the camera makes at a real outline (its depth between
    // the part's and the background's), not free space: a narrow face seen by a stereo camera
    // has a fifth of its points on such rims at the true pose.
    (census.seen_through - census.mixed_rim) as f64 > max_share * seen.max(1) as f64
}

/// Where the time went, seconds.
#[derive(Debug, Clone, Default)]
pub struct Timings {
    /// Normals.
    pub normals_s: f64,
    /// Segments.
    pub segments_s: f64,
    /// Edges (two-plane and boundary).
    pub edges_s: f64,
    /// Scene index build (`domain::grid`).
    pub index_s: f64,
    /// Docking and line search.
    pub docking_s: f64,
    /// ICP refinement and final scoring.
    pub refine_s: f64,
    /// Total.
    pub total_s: f64,
}

/// The matcher's answer for one cloud.
#[derive(Debug, Clone, Default)]
pub struct MatchOutput {
    /// Instances, best first.
    pub found: Vec<Found>,
    /// `reason::NONE` if any, else why not.
    pub reason: u32,
    /// A sentence for people when nothing was found.
    pub explanation: String,
    /// Docked candidates evaluated.
    pub candidates: u32,
    /// Scene segments and edges found.
    pub segments: usize,
    /// Scene edges (two-plane).
    pub edges: usize,
    /// Scene boundary edges (one-plane).
    pub boundary_edges: usize,
    /// Timings.
    pub timings: Timings,
    /// The search stopped at its deadline.
    pub truncated: bool,
}

/// The feature image the segments were found on (the cloud, or its subsample).
struct FeatureImage<'a> {
    points: &'a [PointXyz],
    label: &'a [usize],
    segments: &'a [features::Segment],
}

/// A matcher for one part type.
pub struct Matcher {
    /// The model.
    pub model: Model,
    /// Settings.
    pub params: MatcherParams,
    coarse: Vec<usize>,
    all: Vec<usize>,
    /// KD-tree over every model point (part frame), for the outline test.
    model_tree: ImmutableKdTree<f32, 3>,
}

impl Matcher {
    /// Prepares the model of `part`.
    pub fn new(
        part: &hw::part::PartModel,
        params: MatcherParams,
    ) -> Result<Matcher, domain::model::ModelPrepareError> {
        let model = Model::new(part, params.model_spacing_m)?;
        let n = model.points.len();
        let stride = (n / params.coarse_points.max(1)).max(1);
        let coarse = (0..n).step_by(stride).collect();
        let fine_stride = (n / params.fine_points.max(1)).max(1);
        let mp: Vec<[f32; 3]> = model
            .points
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let model_tree = ImmutableKdTree::new_from_slice(&mp).map_err(|e| {
            domain::model::ModelPrepareError::Mesh {
                part: model.name.clone(),
                message: format!("cannot index the surface samples: {e}"),
            }
        })?;
        Ok(Matcher {
            model_tree,
            all: (0..n).step_by(fine_stride).collect(),
            coarse,
            model,
            params,
        })
    }

    /// False if the posture puts part of the model below the floor or outside the bin (2 mm
    /// tolerance).
    fn plausible(&self, pose: &Isometry3<f64>) -> bool {
        let tol = 0.002;
        self.model.vertices.iter().all(|v| {
            let w = pose * v;
            self.params.floor_z_m.is_none_or(|z| w.z >= z - tol)
                && self
                    .params
                    .bin_half_extent_m
                    .is_none_or(|[hx, hy]| w.x.abs() <= hx + tol && w.y.abs() <= hy + tol)
        })
    }

    /// Which scene segments the visible model points at `pose` land on (through their nearest
    /// scene point, so organised and unorganised clouds are treated alike): (segment, points).
    fn segment_hits(
        &self,
        pose: &Isometry3<f64>,
        scene: &ScoreScene,
        feat: &FeatureImage,
    ) -> Vec<(usize, usize)> {
        let cam_model = pose.inverse() * (scene.camera_from_base.inverse() * Point3::origin());
        let mut hits: Vec<(usize, usize)> = Vec::new();
        for &i in &self.all {
            let q = self.model.points[i];
            if self.model.normals[i].dot(&(cam_model - q)) <= 0.0 {
                continue;
            }
            let Some((_, k)) = scene.nearest_within(&(pose * q), self.params.score.support_m)
            else {
                continue;
            };
            let Some(&l) = scene
                .index_feature
                .get(k)
                .and_then(|&fi| feat.label.get(fi as usize))
            else {
                continue;
            };
            if l == usize::MAX {
                continue;
            }
            match hits.iter_mut().find(|h| h.0 == l) {
                Some(h) => h.1 += 1,
                None => hits.push((l, 1)),
            }
        }
        hits
    }

    /// The outline test: the share of the scene's planar surface, among the segments that support
    /// the posture, that lies beyond the model's outline (farther than `outline_margin_m` from
    /// every model point). A real part's face ends at its outline; a plane that carries on is a
    /// larger object that happens to contain a piece shaped like the model. Returns the worst
    /// segment's share (0 when no segment supports enough points).
    fn overhang(&self, pose: &Isometry3<f64>, scene: &ScoreScene, feat: &FeatureImage) -> f64 {
        let prm = &self.params;
        let hits = self.segment_hits(pose, scene, feat);
        let part_from_base = pose.inverse();
        let margin2 = (prm.outline_margin_m * prm.outline_margin_m) as f32;
        let mut worst = 0.0f64;
        for (l, count) in hits {
            if count < 20 {
                continue;
            }
            let idx = &feat.segments[l].indices;
            let stride = (idx.len() / 1500).max(1);
            let (mut out, mut all) = (0usize, 0usize);
            for &j in idx.iter().step_by(stride) {
                let q = feat.points[j];
                let pm = part_from_base * Point3::new(q.x as f64, q.y as f64, q.z as f64);
                let d2 = self
                    .model_tree
                    .query(&[pm.x as f32, pm.y as f32, pm.z as f32])
                    .nearest_one::<SquaredEuclidean<f32>>()
                    .execute()
                    .distance;
                all += 1;
                if d2 > margin2 {
                    out += 1;
                }
            }
            tracing::trace!(
                segment = l,
                hits = count,
                segment_points = idx.len(),
                beyond = out as f64 / all.max(1) as f64,
                "outline"
            );
            worst = worst.max(out as f64 / all.max(1) as f64);
        }
        worst
    }

    /// Observed points inside the solid at `pose` (deeper than `inside_depth_m`), as a
    /// fraction of `visible` (the posture's visible model points). A real part's surface is all
    /// the camera can see of it; points inside mean the posture claims matter where the camera
    /// saw through (a wrong part type whose one seen face happens to fit).
    fn inside(&self, pose: &Isometry3<f64>, scene: &ScoreScene, visible: usize) -> f64 {
        let c = pose.translation.vector;
        let r = self.model.radius as f32;
        let part_from_base = pose.inverse();
        let depth = self.params.inside_depth_m as f32;
        let mut inside = 0usize;
        scene
            .grid
            .for_each_within(&[c.x as f32, c.y as f32, c.z as f32], r, |_, t| {
                let q = part_from_base * Point3::new(t[0] as f64, t[1] as f64, t[2] as f64);
                let q = q.cast::<f32>();
                let (proj, _) =
                    parry3d::query::PointQueryWithLocation::project_local_point_and_get_location(
                        &self.model.mesh,
                        &q,
                        false,
                    );
                if proj.is_inside && (proj.point - q).norm() > depth {
                    inside += 1;
                }
            });
        inside as f64 / visible.max(1) as f64
    }

    /// Finds instances of the part in `view`. `base_from_camera` and `intrinsics` describe the
    /// camera (intrinsics with fx = 0 for an unorganised cloud).
    pub fn find(
        &self,
        view: CloudView,
        base_from_camera: &Isometry3<f64>,
        intrinsics: Intrinsics,
    ) -> MatchOutput {
        self.find_within(view, base_from_camera, intrinsics, None)
    }

    /// [`Matcher::find`] that stops searching at `deadline` and returns the best found so far
    /// (`MatchOutput::truncated` says so).
    pub fn find_within(
        &self,
        view: CloudView,
        base_from_camera: &Isometry3<f64>,
        intrinsics: Intrinsics,
        deadline: Option<Instant>,
    ) -> MatchOutput {
        self.search(view, base_from_camera, intrinsics, deadline, None)
    }

    /// Refines a given pose (a person's answer to an intervention, §7) instead of searching:
    /// the same ICP, scoring and acceptance rules as [`Matcher::find`], started from `hint`.
    pub fn refine_from(
        &self,
        view: CloudView,
        base_from_camera: &Isometry3<f64>,
        intrinsics: Intrinsics,
        hint: &Isometry3<f64>,
        deadline: Option<Instant>,
    ) -> MatchOutput {
        self.search(view, base_from_camera, intrinsics, deadline, Some(*hint))
    }

    fn search(
        &self,
        view: CloudView,
        base_from_camera: &Isometry3<f64>,
        intrinsics: Intrinsics,
        deadline: Option<Instant>,
        hint: Option<Isometry3<f64>>,
    ) -> MatchOutput {
        let late = || deadline.is_some_and(|d| Instant::now() > d);
        let t0 = Instant::now();
        let mut tm = Timings::default();
        let none =
            |reason: u32, explanation: String, tm: Timings, segments: usize, edges: usize| {
                MatchOutput {
                    found: Vec::new(),
                    reason,
                    explanation,
                    candidates: 0,
                    segments,
                    edges,
                    boundary_edges: 0,
                    timings: tm,
                    truncated: false,
                }
            };
        let valid = view.points.iter().filter(|p| p.is_valid()).count();
        if valid < 100 {
            return none(
                reason::EMPTY_CLOUD,
                format!("the cloud has {valid} valid points"),
                tm,
                0,
                0,
            );
        }
        let prm = &self.params;
        // Features (normals, segments, edges) need no more than ~1.2 mm pixels: a finer image is
        // subsampled for them, while scoring and ICP keep every point.
        let fs = if view.organised() {
            view.px(prm.feature_spacing_m).max(1)
        } else {
            1
        };
        let (ws, hs) = (view.width.div_ceil(fs), view.height.div_ceil(fs));
        let sub: Vec<PointXyz> = if fs > 1 {
            (0..hs)
                .flat_map(|v| (0..ws).map(move |u| (u, v)))
                .map(|(u, v)| view.points[v * fs * view.width + u * fs])
                .collect()
        } else {
            Vec::new()
        };
        let fview = if fs > 1 {
            CloudView {
                points: &sub,
                width: ws,
                height: hs,
                camera: view.camera,
                pixel_m: view.pixel_m * fs as f64,
            }
        } else {
            view
        };
        let t = Instant::now();
        let normals = features::normals(&fview, &prm.features);
        tm.normals_s = t.elapsed().as_secs_f64();
        // The scene index does not depend on the segments: build it on a second thread while
        // this one grows them (region growing is sequential).
        let build_index = || {
            let t = Instant::now();
            // Keep the scene's point spacing near `index_spacing_m` whatever the resolution.
            let stride = if view.organised() {
                view.px(prm.index_spacing_m).max(1)
            } else {
                1
            };
            let mut index_points = Vec::new();
            let mut index_normals = Vec::new();
            let mut index_feature = Vec::new();
            // Only the kept pixels are visited (rows and columns on the stride).
            let (rows, cols) = if view.organised() {
                (view.height, view.width)
            } else {
                (1, view.points.len())
            };
            let width = if view.organised() { view.width } else { cols };
            for v in (0..rows).step_by(stride) {
                for u in (0..cols).step_by(stride) {
                    let i = v * width + u;
                    let Some(p) = view.points.get(i).filter(|p| p.is_valid()) else {
                        continue;
                    };
                    index_points.push([p.x, p.y, p.z]);
                    let fi = if fs > 1 {
                        (v / fs).min(hs - 1) * ws + (u / fs).min(ws - 1)
                    } else {
                        i
                    };
                    index_normals.push(normals[fi].map_or_else(Vector3::zeros, |n| n.cast()));
                    index_feature.push(fi as u32);
                }
            }
            let grid = PointGrid::new(&index_points, domain::grid::DEFAULT_CELL_M);
            (
                index_points,
                index_normals,
                index_feature,
                grid,
                t.elapsed().as_secs_f64(),
            )
        };
        let grow = || {
            let t = Instant::now();
            let (segs, label) = features::segments(&fview, &normals, &prm.features);
            (segs, label, t.elapsed().as_secs_f64())
        };
        let Some((
            (segs, label, segments_s),
            (index_points, index_normals, index_feature, grid, index_s),
        )) = on_two_threads(grow, build_index)
        else {
            return none(
                reason::EMPTY_CLOUD,
                "the scene index could not be built (worker thread failed)".into(),
                tm,
                0,
                0,
            );
        };
        tm.segments_s = segments_s;
        tm.index_s = index_s;
        for sg in &segs {
            tracing::trace!(
                at_mm = ?(sg.centroid.coords * 1e3).as_slice(),
                points = sg.indices.len(),
                normal = ?sg.normal.as_slice(),
                "segment"
            );
        }
        let t = Instant::now();
        let inside_bin = |p: &Point3<f64>| {
            prm.bin_half_extent_m
                .is_none_or(|[hx, hy]| p.x.abs() <= hx && p.y.abs() <= hy)
        };
        let boundary_edges = || -> Vec<boundary::BoundaryEdge> {
            match (&prm.boundary, hint) {
                (Some(bp), None) => boundary::boundary_edges(&fview, &segs, &label, bp)
                    .into_iter()
                    // A face ending outside the bin (a wall's top) is not a part's.
                    .filter(|e| inside_bin(&e.point))
                    .collect(),
                _ => Vec::new(),
            }
        };
        // The two kinds of edge read the same segments and nothing else: one thread each.
        let two_kinds = on_two_threads(
            || features::edges(&fview, &segs, &label, &prm.features),
            boundary_edges,
        );
        let Some((edges, bedges)) = two_kinds else {
            return none(
                reason::EMPTY_CLOUD,
                "the scene's edges could not be extracted (worker thread failed)".into(),
                tm,
                segs.len(),
                0,
            );
        };
        tm.edges_s = t.elapsed().as_secs_f64();
        if edges.is_empty() && bedges.is_empty() && hint.is_none() {
            tm.total_s = t0.elapsed().as_secs_f64();
            return none(
                reason::NO_FEATURES,
                format!(
                    "{} planar segments but no edge between two of them and no face ending at a drop",
                    segs.len()
                ),
                tm,
                segs.len(),
                0,
            );
        }
        let scene = ScoreScene {
            view,
            grid,
            index_points,
            index_normals,
            index_feature,
            camera_from_base: base_from_camera.inverse(),
            intrinsics: (intrinsics.fx > 0.0).then_some(intrinsics),
        };

        let feat = FeatureImage {
            points: fview.points,
            label: &label,
            segments: &segs,
        };

        // Coarse search over every docking, split across threads.
        let t = Instant::now();
        let medges = distinct_edges(&self.model);
        let mut jobs = Vec::new();
        for e in edges.iter().filter(|_| hint.is_none()) {
            tracing::debug!(
                at_mm = ?(e.point.coords * 1e3).as_slice(),
                length_mm = e.length() * 1e3,
                angle_deg = e.n1.angle(&e.n2).to_degrees(),
                convex = e.convex,
                "scene edge"
            );
            for m in &medges {
                for d in dockings(e, m, prm.edge_angle_tolerance_rad) {
                    jobs.push((d, m.a));
                }
            }
        }
        let sedges = distinct_silhouette_edges(&self.model);
        for e in &bedges {
            tracing::debug!(
                at_mm = ?(e.point.coords * 1e3).as_slice(),
                length_mm = e.length() * 1e3,
                depth_mm = e.depth * 1e3,
                "scene boundary edge"
            );
            for m in &sedges {
                if let Some(d) = boundary_docking(e, m) {
                    jobs.push((d, m.a));
                }
            }
        }
        let coarse_prm = ScoreParams {
            self_occlusion: false,
            ..prm.score
        };
        let threads = prm.threads.max(1);
        let quick_pts: Vec<usize> = self.coarse.iter().copied().step_by(4).collect();
        let dock_one = |((rot, on_line, dir, lo, hi), a): &(dock::Docking, Point3<f64>)|
         -> (Option<(f64, Isometry3<f64>)>, u32) {
            if late() {
                return (None, 0);
            }
            let mut n = 0u32;
            let steps = ((hi - lo) / prm.step_m).ceil().max(0.0) as usize;
            let poses = (0..=steps).filter_map(|k| {
                let sv = (lo + k as f64 * prm.step_m).min(*hi);
                let pose = docked_pose(rot, on_line, dir, a, sv);
                self.plausible(&pose).then_some(pose)
            });
            let cost = |pose: &Isometry3<f64>, pts: &[usize]| {
                let sc = score(&scene, &self.model, pose, pts, &coarse_prm);
                (sc.filtered < prm.max_filtered)
                    .then_some(sc.rho + prm.filtered_penalty_m * sc.filtered)
            };
            // A long search is screened with a quarter of the points; the best two offsets are
            // then scored like every short search.
            let finalists: Vec<Isometry3<f64>> = if steps > 3 {
                let mut quick: Vec<(f64, Isometry3<f64>)> = poses
                    .filter_map(|p| {
                        n += 1;
                        cost(&p, &quick_pts).map(|c| (c, p))
                    })
                    .collect();
                quick.sort_by(|x, y| x.0.total_cmp(&y.0));
                quick.into_iter().take(2).map(|q| q.1).collect()
            } else {
                poses.collect()
            };
            let best = finalists
                .iter()
                .filter_map(|p| {
                    n += 1;
                    cost(p, &self.coarse).map(|c| (c, *p))
                })
                .min_by(|x, y| x.0.total_cmp(&y.0));
            (best, n)
        };
        let mut cands: Vec<(f64, Isometry3<f64>)> = Vec::new();
        let mut evaluated = 0u32;
        for (best, n) in par_map(&jobs, threads, dock_one) {
            cands.extend(best);
            evaluated += n;
        }
        if let Some(h) = hint {
            cands.push((0.0, h));
            evaluated += 1;
        }
        cands.sort_by(|a, b| a.0.total_cmp(&b.0));
        tm.docking_s = t.elapsed().as_secs_f64();
        for (c, p) in cands.iter().take(30) {
            tracing::trace!(cost_mm = c * 1e3, at_mm = ?(p.translation.vector * 1e3).as_slice(), "coarse candidate");
        }

        // Refine the best distinct candidates, split over the worker threads, in rounds: when
        // no posture of a round is accepted (in a bin of flat parts the best-scoring dockings can
        // all be the part's face fitted inside a larger object's face), the next candidates of
        // the list get their turn, up to `polish_rounds` rounds. A frame where something is found
        // in the first round costs what it did with one round.
        let t = Instant::now();
        // Two tiers: every distinct candidate gets the cheap ICP on the coarse model points and a
        // coarse score; only the best `polish_candidates` get the full-model polish and score.
        let coarse_icp = |pose: &Isometry3<f64>| {
            if late() {
                return None;
            }
            let (p1, s1, i1, _) = refine(
                &scene,
                &self.model,
                pose,
                &self.coarse,
                &prm.score,
                prm.icp_iterations,
            );
            let sc = score(&scene, &self.model, &p1, &self.coarse, &prm.score);
            Some((sc.rho + prm.filtered_penalty_m * sc.filtered, p1, s1, i1))
        };
        // A face seen whole places the posture in its plane where ICP cannot (`face`); returns
        // the posture moved and the last fit, whose outline may say the posture is turned.
        let face_step = |pose: Isometry3<f64>,
                         planes: &Matrix6<f64>,
                         sigma: f64|
         -> (Isometry3<f64>, Option<(face::FaceFit, Isometry3<f64>)>) {
            let Some(fp) = &prm.face else {
                return (pose, None);
            };
            let Some(seg) = self
                .segment_hits(&pose, &scene, &feat)
                .into_iter()
                .filter(|h| h.1 >= 30)
                .max_by_key(|h| h.1)
                .and_then(|(l, _)| feat.segments.get(l))
            else {
                return (pose, None);
            };
            if face::pinned(planes, sigma, &seg.normal, fp) {
                return (pose, None);
            }
            let mut moved = pose;
            let mut last = None;
            for _ in 0..2 {
                let Some(fit) = face::align(
                    &self.model,
                    &moved,
                    &scene,
                    &seg.normal,
                    &seg.centroid,
                    fs,
                    fp,
                ) else {
                    break;
                };
                let placed = fit.placed;
                let next = fit.fuse(&moved, planes, sigma, fp);
                last = Some((fit, moved));
                if !placed {
                    break;
                }
                moved = next;
            }
            (moved, last)
        };
        let cost = |sc: &domain::visibility::Score| sc.rho + prm.filtered_penalty_m * sc.filtered;
        let polish_one = |(p1, s1, i1): &(Isometry3<f64>, f64, Matrix6<f64>)| -> Option<Found> {
            if late() {
                return None;
            }
            // A polish with every model point; if it finds too few correspondences, keep the first.
            let (p2, s2, i2, planes) = refine(&scene, &self.model, p1, &self.all, &prm.score, 5);
            let (pose, sigma, info) = if s2.is_finite() {
                (p2, s2, i2)
            } else {
                (*p1, *s1, *i1)
            };
            let (mut pose, mut sigma, mut info) = (pose, sigma, info);
            // The final posture's score, when the turned-posture check already made it.
            let mut scored = None;
            if s2.is_finite() {
                let (moved, fit) = face_step(pose, &planes, sigma);
                pose = moved;
                // The outline says the part lies turned (over, or by a half turn in its face):
                // the turned posture, polished again, replaces this one when its own outline is
                // the right way round and it fits the scene about as well.
                if let Some((fit, at)) = fit
                    && let Some(turned) = fit.turned(&self.model, &at)
                {
                    let (q2, t2, j2, qplanes) =
                        refine(&scene, &self.model, &turned, &self.all, &prm.score, 5);
                    if t2.is_finite() {
                        let (q, qfit) = face_step(q2, &qplanes, t2);
                        let right_way =
                            qfit.is_some_and(|(f, _)| f.handedness == face::Handedness::Same);
                        let before = score(&scene, &self.model, &pose, &self.all, &prm.score);
                        let after = score(&scene, &self.model, &q, &self.all, &prm.score);
                        tracing::trace!(
                            right_way,
                            before_mm = cost(&before) * 1e3,
                            after_mm = cost(&after) * 1e3,
                            "outline says turned"
                        );
                        if right_way && cost(&after) <= prm.turned_cost_ratio * cost(&before) {
                            (pose, sigma, info) = (q, t2, j2);
                            scored = Some(after);
                        } else {
                            scored = Some(before);
                        }
                    }
                }
            }
            let sc =
                scored.unwrap_or_else(|| score(&scene, &self.model, &pose, &self.all, &prm.score));
            let (sp, sr) = uncertainty(sigma, &info);
            Some(Found {
                // Measured below, only for the postures that get that far.
                overhang: 0.0,
                inside: 0.0,
                continuation: Default::default(),
                float_m: f64::NAN,
                base_from_part: pose,
                rho_m: sc.rho,
                filtered_fraction: sc.filtered,
                sigma_position_m: sp,
                sigma_rotation_rad: sr,
                census: sc.census,
            })
        };
        // The coarse search may already have been cut short by the deadline.
        let mut truncated = late();
        let mut found: Vec<Found> = Vec::new();
        // Why postures were refused, for the explanation when none is left.
        let (mut poor_fit, mut hidden, mut implausible, mut beyond_outline) = (0, 0, 0, 0);
        let mut in_free_space = 0;
        let mut carried_on = 0;
        let mut floating = 0;
        let mut inside_solid = 0;
        let mut best_rho = f64::INFINITY;
        let mut tried: Vec<Isometry3<f64>> = Vec::new();
        let mut polished_poses: Vec<Isometry3<f64>> = Vec::new();
        let mut next_cand = 0;
        let mut rounds = 0;
        while found.is_empty() && rounds < prm.polish_rounds.max(1) && !late() {
            rounds += 1;
            let mut batch: Vec<Isometry3<f64>> = Vec::new();
            while next_cand < cands.len() && batch.len() < prm.refine_candidates * 2 {
                let pose = cands[next_cand].1;
                next_cand += 1;
                if !tried
                    .iter()
                    .any(|p| same_instance(p, &pose, &self.model, 0.004, 0.05))
                {
                    tried.push(pose);
                    batch.push(pose);
                }
            }
            if batch.is_empty() {
                break;
            }
            let stage_a = par_map(&batch, threads, coarse_icp);
            truncated |= stage_a.iter().any(Option::is_none);
            let mut stage_a: Vec<_> = stage_a.into_iter().flatten().collect();
            stage_a.sort_by(|a, b| a.0.total_cmp(&b.0));
            let mut polish: Vec<(Isometry3<f64>, f64, Matrix6<f64>)> = Vec::new();
            for (_, p1, s1, i1) in stage_a {
                if polish.len() >= prm.polish_candidates {
                    break;
                }
                if !polished_poses
                    .iter()
                    .chain(polish.iter().map(|q| &q.0))
                    .any(|q| same_instance(q, &p1, &self.model, 0.002, 0.03))
                {
                    polish.push((p1, s1, i1));
                }
            }
            polished_poses.extend(polish.iter().map(|q| q.0));
            let polished = par_map(&polish, threads, polish_one);
            truncated |= polished.iter().any(Option::is_none);
            let mut refined: Vec<Found> = polished.into_iter().flatten().collect();
            for f in &refined {
                tracing::trace!(rho_mm = f.rho_m * 1e3, filtered = f.filtered_fraction, at_mm = ?(f.base_from_part.translation.vector * 1e3).as_slice(), round = rounds, "polished");
            }
            let cost = |f: &Found| f.rho_m + prm.filtered_penalty_m * f.filtered_fraction;
            refined.sort_by(|a, b| cost(a).total_cmp(&cost(b)));
            best_rho = refined.iter().map(|f| f.rho_m).fold(best_rho, f64::min);
            for mut f in refined {
                if f.rho_m > prm.max_rho_m {
                    poor_fit += 1;
                    continue;
                }
                if f.filtered_fraction > prm.max_filtered {
                    hidden += 1;
                    continue;
                }
                if !self.plausible(&f.base_from_part) {
                    implausible += 1;
                    continue;
                }
                if found.iter().any(|g| {
                    (g.base_from_part.translation.vector - f.base_from_part.translation.vector)
                        .norm()
                        < prm.nms_distance_m
                }) {
                    continue;
                }
                f.overhang = self.overhang(&f.base_from_part, &scene, &feat);
                f.inside = self.inside(
                    &f.base_from_part,
                    &scene,
                    f.census.consistent + f.census.seen_through,
                );
                if f.overhang > prm.max_overhang {
                    beyond_outline += 1;
                    continue;
                }
                if f.inside > prm.max_inside {
                    inside_solid += 1;
                    continue;
                }
                if claims_free_space(&f.census, prm.max_seen_through) {
                    in_free_space += 1;
                    continue;
                }
                f.continuation = domain::visibility::continuation(
                    &scene,
                    &self.model,
                    &f.base_from_part,
                    &prm.continuation,
                );
                if f.continuation.share() > prm.max_continued {
                    carried_on += 1;
                    continue;
                }
                f.float_m = domain::support::support(
                    &scene,
                    &self.model,
                    &f.base_from_part,
                    prm.floor_z_m,
                    &prm.support,
                )
                .filter(|s| s.ring_points >= MIN_RING_POINTS)
                .map_or(f64::NAN, |s| s.float_m());
                if f.float_m > prm.max_float_m {
                    floating += 1;
                    continue;
                }
                found.push(f);
                if found.len() >= prm.max_instances {
                    break;
                }
            }
        }
        tm.refine_s = t.elapsed().as_secs_f64();
        tm.total_s = t0.elapsed().as_secs_f64();
        let (reason, explanation) = if found.is_empty() {
            let text = if evaluated == 0 {
                format!(
                    "no scene edge ({} two-plane, {} boundary found) is compatible with an edge of '{}' (angle, convexity, length, face extent): nothing to dock",
                    edges.len(),
                    bedges.len(),
                    self.model.name
                )
            } else {
                // Each cause of refusal with how many postures it refused.
                let causes = [
                    (
                        poor_fit,
                        format!(
                            "fit poorly (best ρ {:.2} mm, limit {:.2} mm)",
                            best_rho * 1e3,
                            prm.max_rho_m * 1e3
                        ),
                    ),
                    (
                        hidden,
                        format!(
                            "left more than {:.0} % of the model unseen",
                            prm.max_filtered * 100.0
                        ),
                    ),
                    (
                        implausible,
                        "reached below the floor or outside the bin".to_string(),
                    ),
                    (
                        in_free_space,
                        format!(
                            "put more than {:.0} % of the surface the camera should see where it saw through (free space)",
                            prm.max_seen_through * 100.0
                        ),
                    ),
                    (
                        inside_solid,
                        format!(
                            "had more than {:.0} % as many scene points inside their solid as seen surface points (the camera saw into them: matter where there is none)",
                            prm.max_inside * 100.0
                        ),
                    ),
                    (
                        floating,
                        format!(
                            "would hang more than {:.0} mm above every surface the camera saw around them (nothing holds them up: a face fitted on another object's top)",
                            prm.max_float_m * 1e3
                        ),
                    ),
                    (
                        carried_on,
                        format!(
                            "lay inside a larger face: the scene carries on in the plane of their faces across more than {:.0} % of their edges",
                            prm.max_continued * 100.0
                        ),
                    ),
                    (
                        beyond_outline,
                        "lay on a plane that carries on beyond the part's outline (a larger object, likely another part type)".to_string(),
                    ),
                ];
                let mut why: Vec<String> = causes
                    .iter()
                    .filter(|(n, _)| *n > 0)
                    .map(|(n, text)| format!("{n} {text}"))
                    .collect();
                if why.is_empty() {
                    why.push("the search was cut short by its deadline".into());
                }
                format!(
                    "{evaluated} postures scored, {} refined in {rounds} round(s), none accepted: {}",
                    polished_poses.len(),
                    why.join("; ")
                )
            };
            (reason::NO_MATCH, text)
        } else {
            (reason::NONE, String::new())
        };
        MatchOutput {
            found,
            reason,
            explanation,
            candidates: evaluated,
            segments: segs.len(),
            edges: edges.len(),
            boundary_edges: bedges.len(),
            timings: tm,
            truncated,
        }
    }
}

/// 1-σ position and orientation uncertainty from the ICP residual σ and information JᵀJ: the
/// largest standard deviation of the translational and rotational blocks of σ²(JᵀJ)⁻¹.
pub fn uncertainty(sigma: f64, info: &nalgebra::Matrix6<f64>) -> (f64, f64) {
    let Some(inv) = info.try_inverse() else {
        return (f64::INFINITY, f64::INFINITY);
    };
    if !sigma.is_finite() {
        return (f64::INFINITY, f64::INFINITY);
    }
    let cov = inv * sigma * sigma;
    let rr = SymmetricEigen::new(cov.fixed_view::<3, 3>(0, 0).into_owned())
        .eigenvalues
        .max();
    let tt = SymmetricEigen::new(cov.fixed_view::<3, 3>(3, 3).into_owned())
        .eigenvalues
        .max();
    (tt.max(0.0).sqrt(), rr.max(0.0).sqrt())
}

/// True if two poses are the same instance up to the model's symmetry.
pub fn same_instance(
    a: &Isometry3<f64>,
    b: &Isometry3<f64>,
    model: &Model,
    pos_m: f64,
    rot_rad: f64,
) -> bool {
    let (e_pos, e_rot) = pose_error(a, b, &model.symmetry);
    e_pos < pos_m && e_rot < rot_rad
}

/// `truth · g` for the symmetry g that brings it closest in orientation to `est`: the same
/// pose of the part, written as near `est` as its symmetry allows.
pub fn closest_equivalent(
    est: &Isometry3<f64>,
    truth: &Isometry3<f64>,
    symmetry: &[UnitQuaternion<f64>],
) -> Isometry3<f64> {
    let id = [UnitQuaternion::identity()];
    let group = if symmetry.is_empty() {
        &id[..]
    } else {
        symmetry
    };
    group
        .iter()
        .map(|g| truth * Isometry3::from_parts(nalgebra::Translation3::identity(), *g))
        .min_by(|a, b| {
            est.rotation
                .angle_to(&a.rotation)
                .total_cmp(&est.rotation.angle_to(&b.rotation))
        })
        .unwrap_or(*truth)
}

/// Position and rotation error between an estimate and the truth, modulo the symmetry group:
/// min over symmetries g of the error between `est` and `truth · g`.
pub fn pose_error(
    est: &Isometry3<f64>,
    truth: &Isometry3<f64>,
    symmetry: &[UnitQuaternion<f64>],
) -> (f64, f64) {
    let t = closest_equivalent(est, truth, symmetry);
    // The part origin lies on every symmetry axis, so position error is symmetry-free; the
    // rotation error is the angle between the orientations.
    (
        (est.translation.vector - t.translation.vector).norm(),
        est.rotation.angle_to(&t.rotation),
    )
}

/// The nearest of `truths` to `est` (by position) as [`closest_equivalent`] writes it; `None`
/// if there is no truth.
pub fn nearest_equivalent<'a>(
    est: &Isometry3<f64>,
    truths: impl IntoIterator<Item = &'a Isometry3<f64>>,
    symmetry: &[UnitQuaternion<f64>],
) -> Option<Isometry3<f64>> {
    let d = |t: &Isometry3<f64>| (t.translation.vector - est.translation.vector).norm();
    truths
        .into_iter()
        .min_by(|a, b| d(a).total_cmp(&d(b)))
        .map(|t| closest_equivalent(est, t, symmetry))
}

/// The error of `est` against the nearest of `truths` (by position), modulo the symmetry;
/// `None` if there is no truth.
pub fn nearest_pose_error<'a>(
    est: &Isometry3<f64>,
    truths: impl IntoIterator<Item = &'a Isometry3<f64>>,
    symmetry: &[UnitQuaternion<f64>],
) -> Option<(f64, f64)> {
    nearest_equivalent(est, truths, symmetry).map(|t| pose_error(est, &t, &[]))
}

#[cfg(test)]
mod support_tests;

#[cfg(test)]
mod tests {
    use super::*;
    use hw::Camera;

    #[test]
    fn the_free_space_test_refuses_what_hangs_in_the_air_and_keeps_right_detections() {
        use domain::visibility::Census;
        // A right calibration block of the matcher bench (tuning seeds: 11 of 316 visible
        // points seen through) and a posture at the absent-type detections' upper quartile
        // (13 % seen through).
        let right = Census {
            consistent: 305,
            seen_through: 11,
            ..Default::default()
        };
        let absent = Census {
            consistent: 348,
            seen_through: 52,
            ..Default::default()
        };
        let p = MatcherParams::default().max_seen_through;
        assert!(!claims_free_space(&right, p));
        assert!(claims_free_space(&absent, p));
        // Nothing seen: nothing claimed.
        assert!(!claims_free_space(&Census::default(), p));
    }
    use hw::part::PartModel;
    use hw::scene::{BinConfig, Layout, SimScene};
    use hw::sim_camera::{SimCamera, SimCameraConfig};
    use shared_types::PointXyz;
    use std::sync::Arc;

    fn parts_dir() -> std::path::PathBuf {
        std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts")
    }

    pub(crate) fn frame(
        names: &[&str],
        counts: &[u32],
        layout: Layout,
        seed: u64,
        w: u32,
        h: u32,
    ) -> (SimScene, Vec<PointXyz>, hw::FrameInfo) {
        let models = names
            .iter()
            .map(|n| Arc::new(PartModel::load(&parts_dir(), n).unwrap()))
            .collect();
        let scene =
            SimScene::generate(&BinConfig::default(), models, counts, layout, seed).unwrap();
        let cfg = SimCameraConfig {
            width: w,
            height: h,
            focal_length_px: 1400.0 * w as f64 / 1280.0,
            ..Default::default()
        };
        let mut cam = SimCamera::new(cfg, scene.clone());
        let mut buf = vec![PointXyz::NAN; (w * h) as usize];
        let info = cam.capture(&mut buf).unwrap();
        (scene, buf, info)
    }

    fn find_in(
        part: &str,
        pts: &[PointXyz],
        info: &hw::FrameInfo,
        w: usize,
        h: usize,
    ) -> (Matcher, MatchOutput) {
        let p = PartModel::load(&parts_dir(), part).unwrap();
        let m = Matcher::new(&p, MatcherParams::default()).unwrap();
        let out = m.find(
            view_of(pts, info, w, h),
            &info.base_from_camera,
            info.intrinsics,
        );
        (m, out)
    }

    /// The organised view of a frame `frame` rendered.
    pub(crate) fn view_of<'a>(
        pts: &'a [PointXyz],
        info: &hw::FrameInfo,
        w: usize,
        h: usize,
    ) -> CloudView<'a> {
        CloudView {
            points: pts,
            width: w,
            height: h,
            camera: domain::cloud::camera_centre(&info.base_from_camera),
            pixel_m: 1.0 / info.intrinsics.fx,
        }
    }

    /// When a round accepts nothing, the next candidates get their turn: with rounds of one
    /// polished candidate, later rounds find right instances the first round did not reach,
    /// and never lose one the first round found.
    #[test]
    fn later_rounds_reach_candidates_the_first_did_not() {
        let p = PartModel::load(&parts_dir(), "wedge").unwrap();
        let (mut gained, mut lost) = (0, 0);
        for seed in 1..=6 {
            let (scene, pts, info) = frame(
                &["wedge", "calibration-block"],
                &[2, 4],
                Layout::Piled,
                seed,
                640,
                512,
            );
            let truths: Vec<_> = scene
                .parts
                .iter()
                .filter(|q| q.model == 0)
                .map(|q| q.base_from_part)
                .collect();
            let view = view_of(&pts, &info, 640, 512);
            let right = |rounds: usize| {
                let m = Matcher::new(
                    &p,
                    MatcherParams {
                        refine_candidates: 1,
                        polish_candidates: 1,
                        polish_rounds: rounds,
                        ..MatcherParams::default()
                    },
                )
                .unwrap();
                let out = m.find(view, &info.base_from_camera, info.intrinsics);
                out.found
                    .iter()
                    .filter(|f| {
                        nearest_pose_error(&f.base_from_part, &truths, &m.model.symmetry)
                            .is_some_and(|e| e.0 <= 0.002 && e.1 <= 2f64.to_radians())
                    })
                    .count()
            };
            let (one, many) = (right(1), right(8));
            gained += usize::from(many > one);
            lost += usize::from(many < one);
        }
        assert_eq!(lost, 0, "more rounds lost a right detection");
        assert!(
            gained > 0,
            "no bin where later rounds found what the first missed"
        );
    }

    #[test]
    fn no_part_only_nan_and_a_bare_plane_give_reasons_not_poses() {
        // Only NaN.
        let pts = vec![PointXyz::NAN; 320 * 256];
        let (_, info) = {
            let (_, _, i) = frame(&["wedge"], &[1], Layout::Separated, 1, 320, 256);
            ((), i)
        };
        let (_, out) = find_in("wedge", &pts, &info, 320, 256);
        assert!(
            out.found.is_empty() && out.reason == reason::EMPTY_CLOUD,
            "{}",
            out.explanation
        );
        // A bare floor seen from above (one plane, no edge).
        let flat: Vec<PointXyz> = (0..320 * 256)
            .map(|i| PointXyz {
                x: (i % 320) as f32 * 0.001,
                y: (i / 320) as f32 * 0.001,
                z: 0.0,
            })
            .collect();
        let (_, out) = find_in("wedge", &flat, &info, 320, 256);
        assert!(
            out.found.is_empty() && out.reason == reason::NO_FEATURES,
            "{}",
            out.explanation
        );
        // An empty bin: floor and walls, no part.
        let (mut scene, _, _) = frame(&["wedge"], &[1], Layout::Separated, 1, 320, 256);
        scene.parts.clear();
        let cfg = SimCameraConfig {
            width: 640,
            height: 512,
            focal_length_px: 700.0,
            ..Default::default()
        };
        let mut cam = SimCamera::new(cfg, scene);
        let mut buf = vec![PointXyz::NAN; 640 * 512];
        let info = cam.capture(&mut buf).unwrap();
        for part in ["wedge", "calibration-block", "l-bracket"] {
            let (_, out) = find_in(part, &buf, &info, 640, 512);
            assert!(
                out.found.is_empty(),
                "{part}: a detection in an empty bin: {:?}",
                out.found
                    .first()
                    .map(|f| (f.base_from_part.translation.vector, f.rho_m))
            );
            assert!(matches!(out.reason, reason::NO_MATCH | reason::NO_FEATURES));
            assert!(!out.explanation.is_empty());
        }
    }

    #[test]
    fn docking_along_a_true_edge_recovers_the_pose() {
        let part = PartModel::load(&parts_dir(), "l-bracket").unwrap();
        let model = Model::new(&part, 0.002).unwrap();
        let truth = Isometry3::new(
            Vector3::new(0.05, -0.02, 0.03),
            Vector3::new(0.4, -0.3, 1.2),
        );
        for e in &model.edges {
            // The scene edge this model edge would produce, observed over its middle half.
            let (a, b) = (truth * e.a, truth * e.b);
            let dir = (b - a).normalize();
            let (n1, n2) = (truth.rotation * e.n1, truth.rotation * e.n2);
            let dir = if n1.cross(&n2).dot(&dir) < 0.0 {
                -dir
            } else {
                dir
            };
            let len = e.length();
            let mid = Point3::from((a.coords + b.coords) / 2.0);
            let se = features::SceneEdge {
                point: mid,
                dir,
                extent: (-len / 4.0, len / 4.0),
                n1,
                n2,
                convex: e.convex,
                segments: (0, 1),
            };
            let ds = dockings(&se, e, 0.1);
            assert!(!ds.is_empty());
            // Some docking, at some offset in its interval, is the true pose.
            let hit = ds.iter().any(|(rot, on, d, lo, hi)| {
                (0..=100).any(|k| {
                    let s = lo + (hi - lo) * k as f64 / 100.0;
                    let p = docked_pose(rot, on, d, &e.a, s);
                    let (ep, er) = pose_error(&p, &truth, &[]);
                    ep < 0.002 && er < 1e-6
                })
            });
            assert!(hit, "edge {e:?} does not dock back onto the true pose");
        }
    }

    #[test]
    fn rho_of_the_model_against_itself_is_zero() {
        let part = PartModel::load(&parts_dir(), "u-channel").unwrap();
        let m = Matcher::new(&part, MatcherParams::default()).unwrap();
        let pose = Isometry3::new(Vector3::new(0.0, 0.0, 0.05), Vector3::new(0.2, 0.1, 0.3));
        let pts: Vec<PointXyz> = m
            .model
            .points
            .iter()
            .map(|p| {
                let q = pose * p;
                PointXyz {
                    x: q.x as f32,
                    y: q.y as f32,
                    z: q.z as f32,
                }
            })
            .collect();
        let index_points: Vec<[f32; 3]> = pts.iter().map(|p| [p.x, p.y, p.z]).collect();
        let camera = Isometry3::new(Vector3::new(0.0, -0.4, 0.9), Vector3::zeros());
        let scene = ScoreScene {
            view: CloudView {
                points: &pts,
                width: pts.len(),
                height: 1,
                camera: camera * Point3::origin(),
                pixel_m: 0.0,
            },
            grid: PointGrid::new(&index_points, domain::grid::DEFAULT_CELL_M),
            index_normals: vec![Vector3::zeros(); pts.len()],
            index_feature: (0..pts.len() as u32).collect(),
            index_points,
            camera_from_base: camera.inverse(),
            intrinsics: None,
        };
        let all: Vec<usize> = (0..m.model.points.len()).collect();
        let sc = score(&scene, &m.model, &pose, &all, &m.params.score);
        assert!(sc.rho < 1e-6, "ρ = {}", sc.rho);
        assert!(
            sc.visible > 0 && sc.filtered > 0.2 && sc.filtered < 0.9,
            "filtered {}",
            sc.filtered
        );
        // Moving the model off by 5 mm in every axis raises ρ.
        let off = Isometry3::translation(0.005, 0.005, 0.005) * pose;
        assert!(score(&scene, &m.model, &off, &all, &m.params.score).rho > 0.001);
    }

    #[test]
    fn finds_separated_blocks_at_their_true_pose() {
        let (scene, pts, info) =
            frame(&["calibration-block"], &[3], Layout::Separated, 4, 640, 512);
        let part = PartModel::load(&parts_dir(), "calibration-block").unwrap();
        let m = Matcher::new(&part, MatcherParams::default()).unwrap();
        let view = view_of(&pts, &info, 640, 512);
        let out = m.find(view, &info.base_from_camera, info.intrinsics);
        eprintln!(
            "{:?} {} {:?}",
            out.timings,
            out.explanation,
            out.found
                .iter()
                .map(|f| (f.rho_m, f.filtered_fraction))
                .collect::<Vec<_>>()
        );
        assert!(!out.found.is_empty(), "{}", out.explanation);
        let best = &out.found[0];
        let err = scene
            .parts
            .iter()
            .map(|p| pose_error(&best.base_from_part, &p.base_from_part, &m.model.symmetry))
            .min_by(|a, b| a.0.total_cmp(&b.0))
            .unwrap();
        assert!(
            err.0 < 0.002 && err.1 < 2f64.to_radians(),
            "error {:.2} mm {:.2}°",
            err.0 * 1e3,
            err.1.to_degrees()
        );
    }
}

#[cfg(test)]
mod wrong_part {
    use super::tests::{frame, view_of};
    use super::*;
    use hw::part::PartModel;
    use hw::scene::Layout;

    #[test]
    fn a_part_type_that_is_not_in_the_bin_gives_no_detection_and_says_why() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let mut outline_refusals = 0;
        for (bin, target) in [
            // A wedge's two square faces fit a block's corner: only the outline test refuses it.
            ("calibration-block", "wedge"),
            ("wedge", "l-bracket"),
            ("hex-prism", "calibration-block"),
        ] {
            let p = PartModel::load(&dir, target).unwrap();
            // One round: the outline test's refusals are what is checked here. Further rounds
            // (the default) go down the candidate list when a round accepts nothing, and can
            // reach a posture no matcher test refuses (a wedge on top of a pile of blocks, ρ
            // 1.6 mm, nothing beyond its outline): then the gate judges it.
            let prm = MatcherParams {
                polish_rounds: 1,
                ..MatcherParams::default()
            };
            let m = Matcher::new(&p, prm).unwrap();
            for seed in 1..3 {
                let (_, pts, info) = frame(&[bin], &[4], Layout::Piled, seed, 640, 512);
                let view = view_of(&pts, &info, 640, 512);
                let out = m.find(view, &info.base_from_camera, info.intrinsics);
                assert!(
                    out.found.is_empty(),
                    "{target} 'found' in a bin of {bin} (seed {seed}): {:?}",
                    out.found
                        .iter()
                        .map(|f| (f.base_from_part.translation.vector, f.rho_m))
                        .collect::<Vec<_>>()
                );
                assert_eq!(out.reason, reason::NO_MATCH, "{}", out.explanation);
                assert!(
                    out.explanation.contains(&p.name) || out.explanation.contains("none accepted")
                );
                outline_refusals += out.explanation.contains("beyond the part's outline") as usize;
            }
        }
        assert!(outline_refusals >= 2, "the outline test refused nothing");
    }
}
