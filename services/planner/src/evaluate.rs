//! Monte-Carlo evaluation of a candidate plan (§5.1.2).
//!
//! The scene is split into "the bin without the part" (the cloud minus the points within a few
//! millimetres of the estimated part) and "the part" (its model). Each trial draws the part's
//! true pose from N(estimate, σ) and checks every waypoint with the paper's phase rules:
//! approach — the gripper against the whole scene (bin and part); grasp — the gripper against
//! the bin without the part, and the part must lie between the pads; extraction — the gripper
//! against the bin without the part and the carried part against the rest of the bin. A
//! clearance below the threshold is a collision; P_f = failed trials / trials.
//!
//! The gripper's clearance to the bin does not depend on the trial (the plan is fixed, only the
//! part moves), so it is computed once per plan; trials check only what the part's pose changes.
//! The carried part's clearance during the lift is measured once per plan at the estimated pose;
//! a trial's part point lies at most |Δt| + Δθ · radius from its estimated place, so only the
//! points whose estimated clearance is within that of the threshold are measured again.

use crate::plan::CandidatePlan;
use crate::sight::FrameSight;
use crate::{Estimate, PlannerParams};
use domain::grid::PointGrid;
use domain::gripper::{Gripper, ToolBox, distance_to_boxes};
use domain::model::Model;
use hw::cloud_filter::{FrameGeometry, MixedPixelTest};
use kiddo::{ImmutableKdTree, SquaredEuclidean};
use nalgebra::{Isometry3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::SeedableRng;
use rand_distr::{Distribution, Normal};
use rand_xoshiro::Xoshiro256PlusPlus;
use shared_types::{PointXyz, phase};
use std::sync::Arc;

/// The bin without the part: the frame's points indexed for nearest-point queries
/// (`domain::grid`), and the bin's own floor and walls where the cell's configuration gives them
/// ([`PlanScene::with_bin`]).
pub struct PlanScene {
    /// The frame's voxels and their index, shared by every detection planned in the frame.
    pile: Arc<PileIndex>,
    /// The pile's points taken for the part's own, a bit per point of `pile.points` (empty:
    /// none).
    removed: Vec<u64>,
    /// How many bits of `removed` are set.
    n_removed: usize,
    /// The distance bounds without the removed points, where there are any (else the pile's).
    bounds: Option<DistanceBounds>,
    /// The bin's floor and walls: (box centre, half extents), base frame, metres. They are
    /// there whether the camera sees them or not (the floor beside a part lying on it is in the
    /// part's shadow from an oblique camera, just where its fingers go). The gripper is checked
    /// against all of them.
    statics: Vec<(Isometry3<f64>, Vector3<f64>)>,
    /// The walls alone (`statics` without the floor), what the carried part is checked against:
    /// a part lifted off the floor cannot meet it again.
    walls: Vec<(Isometry3<f64>, Vector3<f64>)>,
    /// Height of the bin's floor (base frame), where the configuration gives the bin: no part
    /// lies below it, so a trial pose that sinks into it is lifted onto it ([`onto_floor`]).
    floor_z: Option<f64>,
    /// What the camera saw, where the frame gives it ([`FrameVoxels::with_sight`]): trial poses
    /// the observation rules out are drawn again ([`crate::sight`]).
    sight: Option<Arc<FrameSight>>,
}

/// A coarse grid of Chebyshev cell distances to the nearest occupied cell, capped at
/// [`DistanceBounds::MAX_CELLS`]. Two points whose cells are k cells apart along some axis are
/// more than (k − 1) cells apart, so the grid gives a lower bound of the distance to the nearest
/// point for any query point with one lookup; the planner's clearance checks only need the exact
/// distance where that bound is below the threshold (near the pile), which is where few queries
/// fall.
struct DistanceBounds {
    origin: [f32; 3],
    cell_m: f32,
    dims: [usize; 3],
    cells: Vec<u8>,
}

impl DistanceBounds {
    /// Cap of the stored distance, in cells (the grid reaches this far beyond the points).
    const MAX_CELLS: usize = 5;

    fn new(points: &[[f32; 3]], cell_m: f32) -> DistanceBounds {
        let k = Self::MAX_CELLS;
        let mut lo = [f32::INFINITY; 3];
        let mut hi = [f32::NEG_INFINITY; 3];
        for p in points {
            for a in 0..3 {
                lo[a] = lo[a].min(p[a]);
                hi[a] = hi[a].max(p[a]);
            }
        }
        if points.is_empty() || cell_m.is_nan() || cell_m <= 0.0 {
            return DistanceBounds {
                origin: [0.0; 3],
                cell_m: 1.0,
                dims: [0; 3],
                cells: Vec::new(),
            };
        }
        let origin = [
            lo[0] - k as f32 * cell_m,
            lo[1] - k as f32 * cell_m,
            lo[2] - k as f32 * cell_m,
        ];
        let dims = [0, 1, 2].map(|a| ((hi[a] - lo[a]) / cell_m) as usize + 2 * k + 1);
        let idx = |x: usize, y: usize, z: usize| (z * dims[1] + y) * dims[0] + x;
        let mut occ = vec![false; dims[0] * dims[1] * dims[2]];
        for p in points {
            let c = [0, 1, 2].map(|a| (((p[a] - origin[a]) / cell_m) as usize).min(dims[a] - 1));
            occ[idx(c[0], c[1], c[2])] = true;
        }
        DistanceBounds {
            origin,
            cell_m,
            dims,
            cells: chebyshev_capped(&occ, dims, k),
        }
    }

    /// The cell of `p` (clamped into the grid).
    fn cell_of(&self, p: &[f32; 3]) -> [usize; 3] {
        [0, 1, 2].map(|a| {
            let f = (p[a] - self.origin[a]) / self.cell_m;
            if f.is_nan() || f < 0.0 {
                0
            } else {
                (f as usize).min(self.dims[a].saturating_sub(1))
            }
        })
    }

    /// The same bounds without the points of `points` that `gone` names, all of which lie in
    /// the box `lo`–`hi`: only cells within [`DistanceBounds::MAX_CELLS`] of that box can
    /// change, and their values depend only on cells as far again, so only that much of the
    /// grid is computed again (the part's neighbourhood instead of the whole bin).
    fn without(
        &self,
        points: &[[f32; 3]],
        gone: impl Fn(usize) -> bool,
        lo: &[f32; 3],
        hi: &[f32; 3],
    ) -> DistanceBounds {
        let mut out = DistanceBounds {
            origin: self.origin,
            cell_m: self.cell_m,
            dims: self.dims,
            cells: self.cells.clone(),
        };
        if self.cells.is_empty() {
            return out;
        }
        let k = Self::MAX_CELLS;
        let (c_lo, c_hi) = (self.cell_of(lo), self.cell_of(hi));
        // Cells whose value may change (`v`), and the cells those values depend on (`w`).
        let v_lo = c_lo.map(|c| c.saturating_sub(k));
        let v_hi = [0, 1, 2].map(|a| (c_hi[a] + k).min(self.dims[a] - 1));
        let w_lo = c_lo.map(|c| c.saturating_sub(2 * k));
        let w_hi = [0, 1, 2].map(|a| (c_hi[a] + 2 * k).min(self.dims[a] - 1));
        let wd = [0, 1, 2].map(|a| w_hi[a] - w_lo[a] + 1);
        let widx =
            |c: [usize; 3]| ((c[2] - w_lo[2]) * wd[1] + c[1] - w_lo[1]) * wd[0] + c[0] - w_lo[0];
        let mut occ = vec![false; wd[0] * wd[1] * wd[2]];
        for (i, p) in points.iter().enumerate() {
            // The same cell as `new` gives the point (its index, clamped into the grid).
            let c = [0, 1, 2]
                .map(|a| (((p[a] - self.origin[a]) / self.cell_m) as usize).min(self.dims[a] - 1));
            if (0..3).all(|a| c[a] >= w_lo[a] && c[a] <= w_hi[a]) && !gone(i) {
                occ[widx(c)] = true;
            }
        }
        let local = chebyshev_capped(&occ, wd, k);
        for z in v_lo[2]..=v_hi[2] {
            for y in v_lo[1]..=v_hi[1] {
                for x in v_lo[0]..=v_hi[0] {
                    out.cells[(z * self.dims[1] + y) * self.dims[0] + x] = local[widx([x, y, z])];
                }
            }
        }
        out
    }

    /// A lower bound of the distance from `p` to the nearest point (0 near the points).
    fn lower_bound(&self, p: &Point3<f64>) -> f64 {
        let far = (Self::MAX_CELLS - 1) as f64 * self.cell_m as f64;
        if self.cells.is_empty() {
            return f64::INFINITY;
        }
        let mut c = [0usize; 3];
        for (a, v) in [p.x, p.y, p.z].into_iter().enumerate() {
            let f = (v as f32 - self.origin[a]) / self.cell_m;
            if f.is_nan() || f < 0.0 || f as usize >= self.dims[a] {
                // Outside the grid: at least MAX_CELLS cells from every point.
                return far;
            }
            c[a] = f as usize;
        }
        let k = self.cells[(c[2] * self.dims[1] + c[1]) * self.dims[0] + c[0]];
        (k.max(1) - 1) as f64 * self.cell_m as f64
    }
}

/// The Chebyshev distance in cells from every cell of a `dims` grid to the nearest cell `occ`
/// marks, capped at `k` (cells outside the grid count as empty).
fn chebyshev_capped(occ: &[bool], dims: [usize; 3], k: usize) -> Vec<u8> {
    let cap = k as u8;
    let idx = |x: usize, y: usize, z: usize| (z * dims[1] + y) * dims[0] + x;
    // Along x: the exact 1-D distance to the nearest occupied cell (two sweeps).
    let mut g = vec![cap; occ.len()];
    for z in 0..dims[2] {
        for y in 0..dims[1] {
            let mut d = cap;
            for x in 0..dims[0] {
                let i = idx(x, y, z);
                d = if occ[i] {
                    0
                } else {
                    d.saturating_add(1).min(cap)
                };
                g[i] = d;
            }
            let mut d = cap;
            for x in (0..dims[0]).rev() {
                let i = idx(x, y, z);
                d = if occ[i] {
                    0
                } else {
                    d.saturating_add(1).min(cap)
                };
                g[i] = g[i].min(d);
            }
        }
    }
    // Along y, then z: r(j) = min over |o| ≤ cap of max(|o|, g(j + o)), which composes the
    // axes into the Chebyshev distance.
    let mut line = Vec::new();
    for axis in [1usize, 2] {
        let (n_axis, stride) = if axis == 1 {
            (dims[1], dims[0])
        } else {
            (dims[2], dims[0] * dims[1])
        };
        let others: Vec<usize> = if axis == 1 {
            (0..dims[2])
                .flat_map(|z| (0..dims[0]).map(move |x| idx(x, 0, z)))
                .collect()
        } else {
            (0..dims[1])
                .flat_map(|y| (0..dims[0]).map(move |x| idx(x, y, 0)))
                .collect()
        };
        for base in others {
            line.clear();
            line.extend((0..n_axis).map(|j| g[base + j * stride]));
            for j in 0..n_axis {
                let mut r = line[j];
                for o in 1..=k.min(r as usize) {
                    let o8 = o as u8;
                    if j >= o {
                        r = r.min(o8.max(line[j - o]));
                    }
                    if j + o < n_axis {
                        r = r.min(o8.max(line[j + o]));
                    }
                }
                g[base + j * stride] = r;
            }
        }
    }
    g
}

/// How far around the estimated part the planner takes the frame's points for the part's own
/// (`PlanScene::from_voxels`), at the least, m: what is left is the pile the gripper must clear.
pub const PART_REMOVAL_M: f64 = 0.004;

/// The removal band for an estimate of 1-σ position uncertainty `sigma_position_m`:
/// [`PART_REMOVAL_M`] + 2σ, so the part's own surface, off by up to 2σ from where the estimate
/// puts it, is not taken for an obstacle. One rule for the planner stage, the offline `pickcell
/// plan` and the benches, so a bench measures the pile the cell plans in.
pub fn part_removal_m(sigma_position_m: f64) -> f64 {
    let s = if sigma_position_m.is_finite() {
        sigma_position_m.clamp(0.0, 0.01)
    } else {
        0.0
    };
    PART_REMOVAL_M + 2.0 * s
}

/// The valid points of a frame thinned to one per voxel and indexed: made once per frame and
/// shared by every detection planned in it (only the removal of the part differs between them).
pub struct FrameVoxels {
    pile: Arc<PileIndex>,
    /// The frame's depth per pixel block, for the trials' check against the observation.
    sight: Option<Arc<FrameSight>>,
}

/// A frame's voxels with their point index and distance bounds, built once per frame (≈ 10 ms
/// of the planner's ≈ 20 ms preparation per 1280 × 1024 frame): a detection's pile is this with
/// its part's points marked as removed, not a new index.
struct PileIndex {
    points: Vec<[f32; 3]>,
    grid: PointGrid,
    /// Lower bounds of the distance to the nearest point, to skip most exact queries.
    bounds: DistanceBounds,
}

impl PileIndex {
    fn new(points: Vec<[f32; 3]>) -> PileIndex {
        PileIndex {
            grid: PointGrid::new(&points, PILE_CELL_M),
            bounds: DistanceBounds::new(&points, BOUND_CELL_M),
            points,
        }
    }
}

impl FrameVoxels {
    /// The points themselves as voxels (already thinned, or a test's few).
    fn of_points(points: Vec<[f32; 3]>) -> FrameVoxels {
        FrameVoxels {
            pile: Arc::new(PileIndex::new(points)),
            sight: None,
        }
    }

    /// One point per `voxel_m` cube of the valid points of `cloud` (the first seen).
    pub fn new(cloud: &[PointXyz], voxel_m: f64) -> FrameVoxels {
        Self::thinned(cloud, voxel_m, |_| true)
    }

    /// As [`FrameVoxels::new`], without the mixed pixels of an organised frame that hang beside
    /// a surface the frame has ([`hw::cloud_filter`]: points inside a depth jump within
    /// `mixed_deg` of the viewing ray whose nearer side is a surface point; 0 keeps every
    /// point): they hang in the air beside edges, where fingers go, and the edge's own points
    /// mark it. A mixed pixel with no surface point in front of it within two pixels stays: it
    /// is all the frame has there (the top of a thin wall seen from above, a frayed edge), and
    /// dropping those took whole walls out of the pile. Only a point that would stand for its
    /// voxel is tested, so the test costs one look per voxel, not per pixel.
    pub fn without_mixed_pixels(
        cloud: &[PointXyz],
        frame: Option<&FrameGeometry>,
        mixed_deg: f64,
        voxel_m: f64,
    ) -> FrameVoxels {
        match (frame, MixedPixelTest::new(mixed_deg)) {
            (Some(g), Some(test)) if g.width.saturating_mul(g.height) == cloud.len() => {
                Self::thinned(cloud, voxel_m, |i| !test.is_beside_a_surface(cloud, g, i))
            }
            _ => Self::new(cloud, voxel_m),
        }
    }

    /// The same voxels with what the camera saw of the frame, made by `sight` if `prm` checks
    /// the trials or the estimate against it (trial poses the frame rules out are then drawn
    /// again, an estimate it contradicts is not planned for; `None` checks neither).
    pub fn with_sight(
        mut self,
        prm: &PlannerParams,
        sight: impl FnOnce() -> Option<FrameSight>,
    ) -> FrameVoxels {
        self.sight = prm.needs_sight().then(sight).flatten().map(Arc::new);
        self
    }

    /// The points left.
    pub fn len(&self) -> usize {
        self.pile.points.len()
    }

    /// True if no point is left.
    pub fn is_empty(&self) -> bool {
        self.pile.points.is_empty()
    }

    /// One point per voxel among the valid points whose index `keep` accepts.
    fn thinned(cloud: &[PointXyz], voxel_m: f64, keep: impl Fn(usize) -> bool) -> FrameVoxels {
        let inv = 1.0 / voxel_m.max(1e-4);
        // ⌊x⌋ without a call to libm's floor (not inlined on the baseline x86-64 target): a
        // third of this loop's time per 1280 × 1024 frame was spent there.
        let cell = |x: f32| {
            let f = x as f64 * inv;
            let t = f as i64;
            t - ((t as f64) > f) as i64
        };
        let key = |p: &PointXyz| [cell(p.x), cell(p.y), cell(p.z)];
        // The box of the keys is the keys of the points' box (a cell index grows with its
        // coordinate), so this pass only compares floats.
        let mut lo_f = [f32::INFINITY; 3];
        let mut hi_f = [f32::NEG_INFINITY; 3];
        for p in cloud.iter().filter(|p| p.is_valid()) {
            for (a, v) in [p.x, p.y, p.z].into_iter().enumerate() {
                lo_f[a] = lo_f[a].min(v);
                hi_f[a] = hi_f[a].max(v);
            }
        }
        let mut points = Vec::new();
        if lo_f[0] > hi_f[0] {
            return FrameVoxels::of_points(points);
        }
        let lo = [cell(lo_f[0]), cell(lo_f[1]), cell(lo_f[2])];
        let hi = [cell(hi_f[0]), cell(hi_f[1]), cell(hi_f[2])];
        let valid = cloud.iter().enumerate().filter(|(_, p)| p.is_valid());
        let dims = [0, 1, 2].map(|a| (hi[a] - lo[a] + 1) as u64);
        let cells = dims[0].saturating_mul(dims[1]).saturating_mul(dims[2]);
        if cells <= 1 << 28 {
            // A bit per cell of the cloud's box: a frame of a bin is a few million cells.
            let mut seen = vec![0u64; cells.div_ceil(64) as usize];
            for (i, p) in valid {
                let k = key(p);
                let c = (((k[2] - lo[2]) as u64 * dims[1] + (k[1] - lo[1]) as u64) * dims[0]
                    + (k[0] - lo[0]) as u64) as usize;
                let (w, b) = (c / 64, 1u64 << (c % 64));
                if seen[w] & b == 0 && keep(i) {
                    seen[w] |= b;
                    points.push([p.x, p.y, p.z]);
                }
            }
        } else {
            // Far-flung outliers make the box huge: hash the occupied cells instead.
            let mut seen = std::collections::HashSet::new();
            for (i, p) in valid {
                let k = key(p);
                if !seen.contains(&k) && keep(i) {
                    seen.insert(k);
                    points.push([p.x, p.y, p.z]);
                }
            }
        }
        FrameVoxels::of_points(points)
    }
}

impl PlanScene {
    /// The valid points of `cloud` thinned to one per `voxel_m` cube, without those within
    /// `remove_m` of the part `model` at `base_from_part`.
    pub fn new(
        cloud: &[PointXyz],
        model: &Model,
        base_from_part: &Isometry3<f64>,
        remove_m: f64,
        voxel_m: f64,
    ) -> PlanScene {
        Self::from_voxels(
            &FrameVoxels::new(cloud, voxel_m),
            model,
            base_from_part,
            remove_m,
        )
    }

    /// The frame's voxels without the part `model` where `est` puts it, within
    /// [`part_removal_m`] of its uncertainty: the pile the cell plans this detection in.
    pub fn around(voxels: &FrameVoxels, model: &Model, est: &crate::Estimate) -> PlanScene {
        Self::from_voxels(
            voxels,
            model,
            &est.base_from_part,
            part_removal_m(est.sigma_position_m),
        )
    }

    /// The frame's voxels without those within `remove_m` of the part `model` at
    /// `base_from_part`: the bin without the part.
    pub fn from_voxels(
        voxels: &FrameVoxels,
        model: &Model,
        base_from_part: &Isometry3<f64>,
        remove_m: f64,
    ) -> PlanScene {
        let pile = voxels.pile.clone();
        let mp: Vec<[f32; 3]> = model
            .points
            .iter()
            .map(|p| [p.x as f32, p.y as f32, p.z as f32])
            .collect();
        let mut removed = Vec::new();
        let mut n_removed = 0;
        let mut bounds = None;
        if let Ok(model_tree) = ImmutableKdTree::<f32, 3>::new_from_slice(&mp)
            && remove_m.is_finite()
            && !pile.points.is_empty()
        {
            let centre = base_from_part * Point3::origin();
            let inv = base_from_part.inverse();
            let reach = (model.radius + remove_m) as f32;
            let mut bits = vec![0u64; pile.points.len().div_ceil(64)];
            let (mut lo, mut hi) = ([f32::INFINITY; 3], [f32::NEG_INFINITY; 3]);
            let c = [centre.x as f32, centre.y as f32, centre.z as f32];
            // Only points within the part's sphere (and the band) can be its own.
            pile.grid.for_each_within(&c, reach, |id, q| {
                let m = inv * Point3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                let d2 = model_tree
                    .query(&[m.x as f32, m.y as f32, m.z as f32])
                    .nearest_one::<SquaredEuclidean<f32>>()
                    .execute()
                    .distance;
                if (d2 as f64) <= remove_m * remove_m {
                    bits[id as usize / 64] |= 1 << (id % 64);
                    n_removed += 1;
                    for a in 0..3 {
                        lo[a] = lo[a].min(q[a]);
                        hi[a] = hi[a].max(q[a]);
                    }
                }
            });
            if n_removed > 0 {
                let gone = |i: usize| bits[i / 64] >> (i % 64) & 1 == 1;
                bounds = Some(pile.bounds.without(&pile.points, gone, &lo, &hi));
                removed = bits;
            }
        }
        PlanScene {
            pile,
            removed,
            n_removed,
            bounds,
            statics: Vec::new(),
            walls: Vec::new(),
            floor_z: None,
            sight: voxels.sight.clone(),
        }
    }

    /// `points` as the whole pile, nothing removed.
    #[cfg(test)]
    fn of_points(points: Vec<[f32; 3]>) -> PlanScene {
        PlanScene {
            pile: FrameVoxels::of_points(points).pile,
            removed: Vec::new(),
            n_removed: 0,
            bounds: None,
            statics: Vec::new(),
            walls: Vec::new(),
            floor_z: None,
            sight: None,
        }
    }

    /// True if the pile's point `id` was taken for the part's own.
    #[inline]
    fn is_removed(&self, id: u32) -> bool {
        !self.removed.is_empty() && self.removed[id as usize / 64] >> (id % 64) & 1 == 1
    }

    /// The distance bounds of the pile without the part.
    fn bounds(&self) -> &DistanceBounds {
        self.bounds.as_ref().unwrap_or(&self.pile.bounds)
    }

    /// The pile's points left (without the part's).
    fn kept_points(&self) -> impl Iterator<Item = &[f32; 3]> {
        self.pile
            .points
            .iter()
            .enumerate()
            .filter(|(i, _)| !self.is_removed(*i as u32))
            .map(|(_, p)| p)
    }

    /// The share of `model`'s camera-facing surface at the estimated pose that lies where the
    /// camera saw farther, if the frame's sight is here, the check is on
    /// (`PlannerParams::max_estimate_seen_through` < 1) and the share is beyond it.
    pub fn estimate_seen_through(
        &self,
        model: &Model,
        estimate: &Estimate,
        prm: &PlannerParams,
    ) -> Option<f64> {
        if prm.max_estimate_seen_through >= 1.0 {
            return None;
        }
        self.sight
            .as_deref()?
            .seen_through_share(model, &estimate.base_from_part, &sight_subset(model))
            .filter(|&s| s > prm.max_estimate_seen_through)
    }

    /// The same scene with the bin's floor and walls as exact obstacles besides the points.
    pub fn with_bin(mut self, bin: &hw::scene::BinConfig) -> PlanScene {
        self.statics = bin.boxes();
        // `BinConfig::boxes`: the floor slab's top face is the base frame's z = 0.
        self.floor_z = Some(0.0);
        self.walls = bin.walls();
        self
    }

    /// Distance from `p` to the nearest of the bin's walls (∞ without them).
    fn wall_distance(&self, p: &Point3<f64>) -> f64 {
        Self::box_distance(&self.walls, p)
    }

    fn box_distance(boxes: &[(Isometry3<f64>, Vector3<f64>)], p: &Point3<f64>) -> f64 {
        boxes
            .iter()
            .map(|(iso, half)| {
                let q = iso.inverse_transform_point(p);
                Vector3::new(
                    (q.x.abs() - half.x).max(0.0),
                    (q.y.abs() - half.y).max(0.0),
                    (q.z.abs() - half.z).max(0.0),
                )
                .norm()
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// True if a bin point (or a wall of the bin) lies closer than `r` to `p`.
    pub fn closer_than(&self, p: &Point3<f64>, r: f64) -> bool {
        self.wall_distance(p) < r
            || (self.bounds().lower_bound(p) < r
                && self
                    .pile
                    .grid
                    .nearest_within_where(&[p.x as f32, p.y as f32, p.z as f32], r as f32, |i| {
                        !self.is_removed(i)
                    })
                    .is_some_and(|(d2, _)| (d2 as f64).sqrt() < r))
    }

    /// The distance from `p` to the nearest bin point (or a wall) where it is below
    /// `r`, else a lower bound of it that is at least `r` (cheap far from the pile).
    pub fn nearest_below(&self, p: &Point3<f64>, r: f64) -> f64 {
        let lb = self.bounds().lower_bound(p);
        let pts = if lb >= r { lb } else { self.points_nearest(p) };
        pts.min(self.wall_distance(p))
    }

    /// Points kept.
    pub fn len(&self) -> usize {
        self.pile.points.len() - self.n_removed
    }

    /// True if no point is left (an empty bin cloud).
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }

    /// Highest bin point (or top of a wall) within `r` (horizontally) of the
    /// segment from `a` to `b`'s vertical projection (−∞ if none): above it, nothing can be hit.
    pub fn top_near(&self, a: &Point3<f64>, b: &Point3<f64>, r: f64) -> f64 {
        let (ax, ay, bx, by) = (a.x, a.y, b.x, b.y);
        let (dx, dy) = (bx - ax, by - ay);
        let l2 = dx * dx + dy * dy;
        let mut top = f64::NEG_INFINITY;
        for (iso, half) in &self.walls {
            let c = iso.translation.vector;
            let lo = [c.x - half.x, c.y - half.y];
            let hi = [c.x + half.x, c.y + half.y];
            if segment_to_rectangle(&[ax, ay], &[bx, by], &lo, &hi) <= r {
                top = top.max(c.z + half.z);
            }
        }
        for q in self.kept_points() {
            let (px, py) = (q[0] as f64 - ax, q[1] as f64 - ay);
            let t = if l2 > 0.0 {
                ((px * dx + py * dy) / l2).clamp(0.0, 1.0)
            } else {
                0.0
            };
            let (ex, ey) = (px - t * dx, py - t * dy);
            if ex * ex + ey * ey <= r * r {
                top = top.max(q[2] as f64);
            }
        }
        top
    }

    /// The horizontal direction away from the neighbours around a part at `base_from_part`:
    /// the opposite of the mean horizontal offset of the bin points within `radius`
    /// (horizontally) that are not below the part's centre by more than 10 mm; `None` if they
    /// balance out (or there are none).
    pub fn away_from_neighbours(
        &self,
        base_from_part: &Isometry3<f64>,
        radius: f64,
    ) -> Option<[f64; 2]> {
        let c = base_from_part.translation.vector;
        let (mut sx, mut sy, mut n) = (0.0, 0.0, 0usize);
        for q in self.kept_points() {
            let (dx, dy) = (q[0] as f64 - c.x, q[1] as f64 - c.y);
            if dx * dx + dy * dy <= radius * radius && (q[2] as f64) > c.z - 0.01 {
                sx += dx;
                sy += dy;
                n += 1;
            }
        }
        if n < 10 {
            return None;
        }
        let (mx, my) = (sx / n as f64, sy / n as f64);
        let norm = (mx * mx + my * my).sqrt();
        (norm > 0.002).then(|| [-mx / norm, -my / norm])
    }

    /// Distance from `p` to the nearest bin point or wall of the bin (∞ for an empty scene).
    pub fn nearest(&self, p: &Point3<f64>) -> f64 {
        self.points_nearest(p).min(self.wall_distance(p))
    }

    /// Distance from `p` to the nearest of the frame's points (∞ for none).
    fn points_nearest(&self, p: &Point3<f64>) -> f64 {
        self.pile
            .grid
            .nearest_within_where(&[p.x as f32, p.y as f32, p.z as f32], f32::INFINITY, |i| {
                !self.is_removed(i)
            })
            .map_or(f64::INFINITY, |(d2, _)| (d2 as f64).sqrt())
    }

    /// The distance from `p` to the nearest of the frame's points if below `r`, else `r` (a
    /// lower bound): the search stops at `r`, however far the pile is.
    fn points_nearest_below(&self, p: &Point3<f64>, r: f64) -> f64 {
        self.pile
            .grid
            .nearest_within_where(&[p.x as f32, p.y as f32, p.z as f32], r as f32, |i| {
                !self.is_removed(i)
            })
            .map_or(r, |(d2, _)| (d2 as f64).sqrt().min(r))
    }

    /// The distance from `p` to the nearest bin point (or a wall) if below `r`, else a lower
    /// bound of it that is at least `r`: for questions asked far above the pile, where only
    /// whether the answer reaches `r` matters.
    pub fn nearest_capped(&self, p: &Point3<f64>, r: f64) -> f64 {
        self.points_nearest_below(p, r).min(self.wall_distance(p))
    }

    /// Clearance between a gripper box at `base_from_tool` and the bin (its points, floor and
    /// walls), exact below `cap` (returns at least `cap` when the box is farther than that).
    pub fn box_clearance(&self, b: &ToolBox, base_from_tool: &Isometry3<f64>, cap: f64) -> f64 {
        self.bin_box_clearance(b, base_from_tool, cap)
            .min(self.pile_box_clearance(b, base_from_tool, cap))
    }

    /// [`PlanScene::box_clearance`] to the bin's floor and walls alone (∞ without them).
    pub fn bin_box_clearance(&self, b: &ToolBox, base_from_tool: &Isometry3<f64>, cap: f64) -> f64 {
        let base_from_box = base_from_tool * b.tool_from_box;
        let c = base_from_box * Point3::origin();
        if Self::box_distance(&self.statics, &c) - b.radius() >= cap {
            return f64::INFINITY;
        }
        let cube = b.cuboid();
        self.statics
            .iter()
            .map(|(iso, half)| {
                let s = parry3d::shape::Cuboid::new(half.cast::<f32>());
                domain::world::gap(&base_from_box, &cube, iso, &s)
            })
            .fold(f64::INFINITY, f64::min)
    }

    /// [`PlanScene::box_clearance`] to the frame's points alone (the pile).
    pub fn pile_box_clearance(
        &self,
        b: &ToolBox,
        base_from_tool: &Isometry3<f64>,
        cap: f64,
    ) -> f64 {
        if self.is_empty() {
            return f64::INFINITY;
        }
        let base_from_box = base_from_tool * b.tool_from_box;
        let c = base_from_box * Point3::origin();
        let r = b.radius();
        // No point within the box's sphere + cap: the box is at least cap away.
        let lower = self.points_nearest_below(&c, r + cap) - r;
        if lower >= cap {
            return lower;
        }
        let reach = (r + cap) as f32;
        let tool_from_base = base_from_tool.inverse();
        let mut best = cap;
        self.pile
            .grid
            .for_each_within(&[c.x as f32, c.y as f32, c.z as f32], reach, |i, q| {
                if self.is_removed(i) {
                    return;
                }
                let pt = tool_from_base * Point3::new(q[0] as f64, q[1] as f64, q[2] as f64);
                best = best.min(b.distance(&pt));
            });
        best
    }
}

/// Distance in the plane from the segment `a`–`b` to the axis-aligned rectangle `lo`–`hi`
/// (0 where they meet): apart, the nearest pair has an endpoint of the segment or a corner of
/// the rectangle in it.
fn segment_to_rectangle(a: &[f64; 2], b: &[f64; 2], lo: &[f64; 2], hi: &[f64; 2]) -> f64 {
    // Liang–Barsky: does any part of the segment lie inside?
    let d = [b[0] - a[0], b[1] - a[1]];
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    let mut inside = true;
    for k in 0..2 {
        if d[k].abs() < 1e-15 {
            if a[k] < lo[k] || a[k] > hi[k] {
                inside = false;
            }
        } else {
            let (u, v) = ((lo[k] - a[k]) / d[k], (hi[k] - a[k]) / d[k]);
            t0 = t0.max(u.min(v));
            t1 = t1.min(u.max(v));
        }
    }
    if inside && t0 <= t1 {
        return 0.0;
    }
    let to_rect = |p: &[f64; 2]| {
        let dx = (lo[0] - p[0]).max(0.0).max(p[0] - hi[0]);
        let dy = (lo[1] - p[1]).max(0.0).max(p[1] - hi[1]);
        dx.hypot(dy)
    };
    let to_seg = |p: &[f64; 2]| {
        let l2 = d[0] * d[0] + d[1] * d[1];
        let t = if l2 > 0.0 {
            (((p[0] - a[0]) * d[0] + (p[1] - a[1]) * d[1]) / l2).clamp(0.0, 1.0)
        } else {
            0.0
        };
        (p[0] - a[0] - t * d[0]).hypot(p[1] - a[1] - t * d[1])
    };
    let corners = [
        [lo[0], lo[1]],
        [lo[0], hi[1]],
        [hi[0], lo[1]],
        [hi[0], hi[1]],
    ];
    corners
        .iter()
        .map(to_seg)
        .chain([to_rect(a), to_rect(b)])
        .fold(f64::INFINITY, f64::min)
}

/// The result of evaluating one plan.
#[derive(Debug, Clone)]
pub struct Evaluation {
    /// P_f = failed trials / trials.
    pub p_fail: f64,
    /// Trials run.
    pub trials: usize,
    /// Failed trials by the phase that failed first: approach, grasp, extraction.
    pub failures: [usize; 3],
    /// The gripper's clearance to the bin at each waypoint (capped at 2 × the threshold).
    pub bin_clearance_m: Vec<f64>,
    /// The first waypoint where the gripper meets the bin whatever the part's pose (then every
    /// trial fails there).
    pub blocked_at: Option<usize>,
}

/// The pose of trial `i`: the estimate perturbed by N(0, σ) per axis in position and in
/// orientation (a rotation vector about the part's origin).
pub fn trial_pose(est: &Estimate, rng: &mut Xoshiro256PlusPlus) -> Isometry3<f64> {
    let mut g = |s: f64| {
        if s > 0.0 {
            Normal::new(0.0, s).map_or(0.0, |n| n.sample(rng))
        } else {
            0.0
        }
    };
    let dt = Vector3::new(
        g(est.sigma_position_m),
        g(est.sigma_position_m),
        g(est.sigma_position_m),
    );
    let dr = Vector3::new(
        g(est.sigma_rotation_rad),
        g(est.sigma_rotation_rad),
        g(est.sigma_rotation_rad),
    );
    Isometry3::from_parts(
        Translation3::from(est.base_from_part.translation.vector + dt),
        UnitQuaternion::from_scaled_axis(dr) * est.base_from_part.rotation,
    )
}

/// `pose` raised until the lowest of `vertices` (part frame) is no lower than `floor_z`: the
/// sampled error knows no floor, the part does. A part lying on the floor is known far better
/// downwards than N(0, σ) says, and a trial that sinks it into the floor (its contacts below the
/// pads, its side walls low beside the finger tips) fails where the part cannot be.
pub fn onto_floor(pose: Isometry3<f64>, vertices: &[Point3<f64>], floor_z: f64) -> Isometry3<f64> {
    let lowest = vertices
        .iter()
        .map(|v| (pose * v).z)
        .fold(f64::INFINITY, f64::min);
    if lowest < floor_z {
        Isometry3::from_parts(
            Translation3::from(pose.translation.vector + Vector3::z() * (floor_z - lowest)),
            pose.rotation,
        )
    } else {
        pose
    }
}

/// Draws of a trial pose before the least ruled-out one is taken: at a σ far larger than the
/// estimate's real error nearly every draw is ruled out, and the trials must still end.
const MAX_DRAWS: usize = 16;

/// Model points used for the trials' check against the observation: about 400 of the 2 mm
/// samples, evenly spread (half face the camera: a share to half a per cent, at a few µs a
/// check, against the few tens of µs a trial takes).
pub fn sight_subset(model: &Model) -> Vec<usize> {
    let step = model.points.len().div_ceil(400).max(1);
    (0..model.points.len()).step_by(step).collect()
}

/// One trial's true pose: N(estimate, σ) lifted onto the floor, drawn again (up to
/// [`MAX_DRAWS`] times) while the frame's sight rules it out — more of the model's seen surface
/// than `max_seen_through` lies where the camera looked past it. Without a sight (or with the
/// check off, `max_seen_through` ≥ 1) the first draw stands.
pub fn draw_trial(
    scene: &PlanScene,
    model: &Model,
    est: &Estimate,
    subset: &[usize],
    max_seen_through: f64,
    rng: &mut Xoshiro256PlusPlus,
) -> Isometry3<f64> {
    let one = |rng: &mut Xoshiro256PlusPlus| {
        let t = trial_pose(est, rng);
        match scene.floor_z {
            Some(z) => onto_floor(t, &model.vertices, z),
            None => t,
        }
    };
    let first = one(rng);
    let Some(sight) = scene.sight.as_deref().filter(|_| max_seen_through < 1.0) else {
        return first;
    };
    let mut best = (f64::INFINITY, first);
    let mut pose = first;
    for _ in 0..MAX_DRAWS {
        match sight.seen_through_share(model, &pose, subset) {
            None => return pose,
            Some(s) if s <= max_seen_through => return pose,
            Some(s) if s < best.0 => best = (s, pose),
            Some(_) => {}
        }
        pose = one(rng);
    }
    best.1
}

/// The trial streams' seed for one estimate: the planner's seed mixed with the estimate's pose
/// and σ. With the planner's seed alone every detection's plans were judged on the same offsets,
/// so whatever that one sample got wrong (kind or harsh at a σ level) every prediction of the
/// cell shared; now each estimate has its own sample, and the same estimate still gets the same
/// trials (a seed fixes the result).
fn stream_seed(seed: u64, est: &Estimate) -> u64 {
    let t = est.base_from_part.translation.vector;
    let q = est.base_from_part.rotation.coords;
    [
        t.x,
        t.y,
        t.z,
        q.x,
        q.y,
        q.z,
        q.w,
        est.sigma_position_m,
        est.sigma_rotation_rad,
    ]
    .iter()
    .fold(seed, |h, v| {
        mix64((h ^ v.to_bits()).wrapping_add(0x9E37_79B9_7F4A_7C15))
    })
}

/// SplitMix64's finaliser: nearby inputs give unrelated outputs.
fn mix64(mut z: u64) -> u64 {
    z = (z ^ (z >> 30)).wrapping_mul(0xBF58_476D_1CE4_E5B9);
    z = (z ^ (z >> 27)).wrapping_mul(0x94D0_49BB_1331_11EB);
    z ^ (z >> 31)
}

/// The generator of trial `i` of plan `plan`: independent of how trials are split over threads.
fn trial_rng(seed: u64, plan: u64, i: u64) -> Xoshiro256PlusPlus {
    // SplitMix64 of the three, so neighbouring indices give unrelated streams.
    let z = seed
        .wrapping_mul(0x9E37_79B9_7F4A_7C15)
        .wrapping_add(plan.wrapping_mul(0xBF58_476D_1CE4_E5B9))
        .wrapping_add(i.wrapping_mul(0x94D0_49BB_1331_11EB));
    Xoshiro256PlusPlus::seed_from_u64(mix64(z))
}

/// Model points used for the part in collision checks: every 3rd of the 2 mm surface samples.
fn part_subset(model: &Model) -> Vec<usize> {
    (0..model.points.len()).step_by(3).collect()
}

/// Evaluates `plan` (index `plan_index` for the trial streams) with `prm.trials` trials.
pub fn evaluate(
    plan: &CandidatePlan,
    scene: &PlanScene,
    model: &Model,
    gripper: &Gripper,
    est: &Estimate,
    prm: &PlannerParams,
    plan_index: u64,
) -> Evaluation {
    let clr = prm.clearance_m;
    let cap = 2.0 * clr;
    // Trial-independent: the gripper against the bin without the part, every phase.
    let bin_clearance_m: Vec<f64> = plan
        .waypoints
        .iter()
        .map(|w| {
            gripper
                .boxes(w.opening_m)
                .iter()
                .map(|b| scene.box_clearance(b, &w.base_from_tool, cap))
                .fold(f64::INFINITY, f64::min)
        })
        .collect();
    let blocked_at = bin_clearance_m.iter().position(|c| *c < clr);
    let n = prm.trials.max(1);
    if let Some(i) = blocked_at {
        let mut failures = [0; 3];
        failures[phase_slot(plan.waypoints[i].phase)] = n;
        return Evaluation {
            p_fail: 1.0,
            trials: n,
            failures,
            bin_clearance_m,
            blocked_at,
        };
    }
    let subset = part_subset(model);
    // Each subset point's distance from the part's origin (fixed in the part's frame).
    let radii: Vec<f64> = subset
        .iter()
        .map(|&k| model.points[k].coords.norm())
        .collect();
    let grasp_inv = plan.base_from_grasp.inverse();
    // The highest bin point under the extraction path (with room for the part's perturbation):
    // a carried part entirely above it cannot hit the bin.
    let lift_end = plan
        .waypoints
        .last()
        .map_or(plan.base_from_grasp.translation.vector, |w| {
            w.base_from_tool.translation.vector
        });
    let spread =
        4.0 * est.sigma_position_m + model.radius * (4.0 * est.sigma_rotation_rad).min(2.0);
    let top = scene.top_near(
        &Point3::from(plan.base_from_grasp.translation.vector),
        &Point3::from(lift_end),
        2.0 * model.radius + spread + clr,
    );
    // Per waypoint: the inverse pose and the gripper's boxes at its opening.
    let frames: Vec<(Isometry3<f64>, [ToolBox; 3])> = plan
        .waypoints
        .iter()
        .map(|w| (w.base_from_tool.inverse(), gripper.boxes(w.opening_m)))
        .collect();
    let lift_start = plan.base_from_grasp.translation.vector.z;
    // The carried part's clearance to the bin at every lift waypoint for the *estimated* pose,
    // once per plan: a trial's part point is displaced from its estimated place by at most
    // |Δt| + Δθ · radius, so only points whose estimated clearance is within that of the
    // threshold need measuring again.
    // Waypoints where the whole part is far from the bin keep one lower bound instead of one
    // clearance per point.
    let lift_at = |w: &crate::plan::PlanWaypoint| -> Option<Lift> {
        (w.phase == phase::EXTRACTION
            && w.base_from_tool.translation.vector.z - lift_start >= 2.0 * clr)
            .then(|| {
                let carried = w.base_from_tool * grasp_inv * est.base_from_part;
                let c = carried * Point3::origin();
                let above = c.z - model.radius - top;
                // Only whether the lower bound reaches clr + 1 cm decides; a capped answer
                // (still a lower bound) lets the search stop there, far above the pile.
                let lb =
                    (scene.nearest_capped(&c, model.radius + clr + 0.02) - model.radius).max(above);
                if lb >= clr + 0.01 {
                    return Lift::Far(lb);
                }
                Lift::Points(
                    subset
                        .iter()
                        .map(|&k| scene.nearest_below(&(carried * model.points[k]), clr))
                        .collect(),
                )
            })
    };
    // Spread over the worker threads (contiguous chunks, results in waypoint order).
    let per_w = plan.waypoints.len().div_ceil(prm.threads.max(1)).max(1);
    let mut lifted: Vec<Option<Lift>> = Vec::with_capacity(plan.waypoints.len());
    let _ = crossbeam::scope(|s| {
        let hs: Vec<_> = plan
            .waypoints
            .chunks(per_w)
            .map(|ch| {
                let lift_at = &lift_at;
                s.spawn(move |_| ch.iter().map(lift_at).collect::<Vec<_>>())
            })
            .collect();
        for h in hs {
            if let Ok(v) = h.join() {
                lifted.extend(v);
            }
        }
    });
    if lifted.len() != plan.waypoints.len() {
        // A worker died: measure on this thread instead.
        lifted = plan.waypoints.iter().map(lift_at).collect();
    }
    // The part's clearance to the gripper at every approach waypoint for the *estimated* pose,
    // once per plan, sorted: a trial's part point is displaced from its estimated place by at
    // most |Δt| + Δθ · radius and a box's distance is 1-Lipschitz, so only the points whose
    // estimated clearance is under the threshold plus that displacement need measuring again
    // (a prefix of the sorted list). A point far from the gripper keeps a lower bound from the
    // part's origin (a point ρ from it is at least the origin's distance − ρ away).
    let approach: Vec<Option<Vec<(f64, usize)>>> = plan
        .waypoints
        .iter()
        .zip(&frames)
        .map(|(w, (tool_from_base, boxes))| {
            (w.phase == phase::APPROACH).then(|| {
                let tool_from_part = tool_from_base * est.base_from_part;
                let c = tool_from_part * Point3::origin();
                let centre_clear = distance_to_boxes(boxes, &c);
                let mut v: Vec<(f64, usize)> = subset
                    .iter()
                    .zip(&radii)
                    .map(|(&k, rho)| {
                        let lb = centre_clear - rho;
                        if lb >= clr + APPROACH_EXACT_M {
                            return (lb, k);
                        }
                        (
                            distance_to_boxes(boxes, &(tool_from_part * model.points[k])),
                            k,
                        )
                    })
                    .collect();
                v.sort_unstable_by(|a, b| a.0.total_cmp(&b.0));
                v
            })
        })
        .collect();
    let sight_subset = if scene.sight.is_some() && prm.checks_sight() {
        sight_subset(model)
    } else {
        Vec::new()
    };
    let streams = stream_seed(prm.seed, est);
    let run = |i: usize| -> Option<usize> {
        let mut rng = trial_rng(streams, plan_index, i as u64);
        let truth = draw_trial(
            scene,
            model,
            est,
            &sight_subset,
            prm.max_seen_through,
            &mut rng,
        );
        let rel = est.base_from_part.inverse() * truth;
        let disp = rel.translation.vector.norm() + rel.rotation.angle() * model.radius;
        for (wi, (w, (tool_from_base, boxes))) in plan.waypoints.iter().zip(&frames).enumerate() {
            match w.phase {
                phase::APPROACH => {
                    let Some(sorted) = &approach[wi] else {
                        continue;
                    };
                    let n_near = sorted.partition_point(|(d, _)| *d - disp < clr);
                    if n_near == 0 {
                        continue;
                    }
                    let tool_from_part = tool_from_base * truth;
                    if sorted[..n_near].iter().any(|&(_, k)| {
                        distance_to_boxes(boxes, &(tool_from_part * model.points[k])) < clr
                    }) {
                        return Some(0);
                    }
                }
                phase::GRASP => {
                    // The part must be between the pads: both contacts on the pad areas.
                    let tool_from_part = grasp_inv * truth;
                    let on_pads = plan.grasp.contacts.iter().all(|c| {
                        let q = tool_from_part * c;
                        q.y.abs() <= gripper.finger_width_m / 2.0
                            && q.z.abs() <= gripper.pad_length_m / 2.0
                            && q.x.abs() <= plan.open_m / 2.0
                    });
                    if !on_pads {
                        return Some(1);
                    }
                }
                _ => {
                    // The carried part, once lifted clear of what it rested on, against the bin.
                    let Some(lift) = &lifted[wi] else {
                        continue;
                    };
                    let base_from_carried = w.base_from_tool * grasp_inv * truth;
                    let c = base_from_carried * Point3::origin();
                    if c.z - model.radius > top + clr {
                        continue;
                    }
                    let near_estimate = |k: usize| match lift {
                        Lift::Far(lb) => *lb,
                        Lift::Points(v) => v[k],
                    };
                    for (j, &k) in subset.iter().enumerate() {
                        if near_estimate(j) - disp >= clr {
                            continue;
                        }
                        if scene.closer_than(&(base_from_carried * model.points[k]), clr) {
                            return Some(2);
                        }
                    }
                }
            }
        }
        None
    };
    let threads = prm.threads.max(1);
    // τ_s is out of reach once more trials failed than n (1 − τ_s) allows.
    let allowed = ((1.0 - prm.success_threshold) * n as f64 + 1e-9).floor() as usize;
    let mut failures = [0usize; 3];
    let mut done = 0usize;
    // Batches of trials, every batch run in full whatever the threads: the stop decision (and
    // so the result) depends only on the seed.
    let batch = if prm.sequential { BATCH } else { n };
    while done < n {
        let hi = (done + batch).min(n);
        let per = (hi - done).div_ceil(threads);
        let _ = crossbeam::scope(|s| {
            let handles: Vec<_> = (0..threads)
                .map(|t| {
                    let run = &run;
                    s.spawn(move |_| {
                        let mut f = [0usize; 3];
                        for i in (done + t * per)..(done + (t + 1) * per).min(hi) {
                            if let Some(k) = run(i) {
                                f[k] += 1;
                            }
                        }
                        f
                    })
                })
                .collect();
            for h in handles {
                if let Ok(f) = h.join() {
                    for k in 0..3 {
                        failures[k] += f[k];
                    }
                }
            }
        });
        done = hi;
        if prm.sequential && failures.iter().sum::<usize>() > allowed {
            break;
        }
    }
    Evaluation {
        p_fail: failures.iter().sum::<usize>() as f64 / done.max(1) as f64,
        trials: done,
        failures,
        bin_clearance_m,
        blocked_at: None,
    }
}

/// Cell of the distance-bound grid: 5 mm, so a point two cells from the pile is ≥ 5 mm clear
/// (above the 3 mm default clearance).
const BOUND_CELL_M: f32 = 0.005;

/// Cell of the pile's point index (`domain::grid`), metres: 2.5 × the 2 mm voxels, so the 27
/// cells around a query near the pile hold a few dozen points.
const PILE_CELL_M: f32 = 0.005;

/// Below the clearance plus this, a point's estimated clearance to the gripper during the
/// approach is measured exactly (above it the origin's bound serves): trials displace points by
/// a few σ, far less.
const APPROACH_EXACT_M: f64 = 0.02;

/// Trials per batch of the sequential stop.
pub const BATCH: usize = 10;

/// The carried part's clearance to the bin at one lift waypoint, for the estimated pose.
enum Lift {
    /// Every point is at least this far (the part is well clear).
    Far(f64),
    /// Per point of the collision subset.
    Points(Vec<f64>),
}

fn phase_slot(p: u32) -> usize {
    match p {
        phase::APPROACH => 0,
        phase::GRASP => 1,
        _ => 2,
    }
}

#[cfg(test)]
mod bound_tests {
    use super::*;
    use rand::Rng;

    #[test]
    fn two_estimates_are_judged_on_their_own_trial_offsets_and_one_estimate_on_the_same() {
        let est = |x: f64| Estimate {
            base_from_part: Isometry3::from_parts(
                Translation3::new(x, 0.02, 0.05),
                UnitQuaternion::from_scaled_axis(Vector3::new(0.0, 0.0, 0.7)),
            ),
            sigma_position_m: 0.003,
            sigma_rotation_rad: 2f64.to_radians(),
        };
        // The trial's offset from its estimate, in the part's frame.
        let offsets = |e: &Estimate| -> Vec<Isometry3<f64>> {
            (0..20)
                .map(|i| {
                    let pose = trial_pose(e, &mut trial_rng(stream_seed(1, e), 0, i));
                    e.base_from_part.inverse() * pose
                })
                .collect()
        };
        let (a, b) = (est(0.1), est(0.1 + 1e-6));
        assert_eq!(offsets(&a), offsets(&a));
        // With the planner's seed alone, estimates 1 µm apart got the very same offsets.
        let apart = offsets(&a)
            .iter()
            .zip(offsets(&b))
            .filter(|(p, q)| (p.translation.vector - q.translation.vector).norm() > 1e-4)
            .count();
        assert!(apart >= 15, "only {apart} of 20 offsets differ");
    }

    #[test]
    fn a_trial_pose_below_the_floor_is_lifted_onto_it_and_one_above_is_kept() {
        // A 20 mm cube's corners, centred on the part origin.
        let v: Vec<Point3<f64>> = (0..8)
            .map(|k| {
                let s = |b: usize| if k & b == 0 { -0.01 } else { 0.01 };
                Point3::new(s(1), s(2), s(4))
            })
            .collect();
        let tilt = UnitQuaternion::from_scaled_axis(Vector3::new(0.1, 0.0, 0.0));
        let sunk = Isometry3::from_parts(Translation3::new(0.01, 0.02, 0.006), tilt);
        let lifted = onto_floor(sunk, &v, 0.0);
        let lowest = v
            .iter()
            .map(|p| (lifted * p).z)
            .fold(f64::INFINITY, f64::min);
        assert!(lowest.abs() < 1e-12, "lowest corner at {lowest}");
        // Only raised: same rotation, same x and y.
        assert_eq!(lifted.rotation, sunk.rotation);
        assert_eq!(lifted.translation.x, sunk.translation.x);
        assert_eq!(lifted.translation.y, sunk.translation.y);
        assert!(lifted.translation.z > sunk.translation.z);
        let above = Isometry3::from_parts(Translation3::new(0.0, 0.0, 0.03), tilt);
        assert_eq!(onto_floor(above, &v, 0.0), above);
    }

    #[test]
    fn segment_to_rectangle_is_the_planar_distance() {
        let (lo, hi) = ([0.0, 0.0], [1.0, 2.0]);
        // Crossing, inside, beside an edge, off a corner.
        assert_eq!(
            segment_to_rectangle(&[-1.0, 1.0], &[2.0, 1.0], &lo, &hi),
            0.0
        );
        assert_eq!(
            segment_to_rectangle(&[0.2, 0.2], &[0.3, 0.3], &lo, &hi),
            0.0
        );
        let d = segment_to_rectangle(&[1.5, -1.0], &[1.5, 3.0], &lo, &hi);
        assert!((d - 0.5).abs() < 1e-12, "{d}");
        let d = segment_to_rectangle(&[2.0, 3.0], &[3.0, 3.0], &lo, &hi);
        assert!((d - 2f64.sqrt()).abs() < 1e-12, "{d}");
        // A corner nearest the middle of a slanted segment.
        let d = segment_to_rectangle(&[1.0, 3.0], &[2.0, 2.0], &lo, &hi);
        assert!((d - 0.5f64.sqrt()).abs() < 1e-12, "{d}");
    }

    /// The approach check's bounds change no verdict: the trials that fail the approach are
    /// exactly those where some part point comes within the clearance of the gripper at some
    /// approach waypoint, measured point by point without any bound.
    #[test]
    fn approach_failures_match_a_point_by_point_check() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let part = hw::part::PartModel::load(&dir, "calibration-block").expect("shipped part");
        let model = Model::new(&part, 0.002).expect("model");
        let gripper = Gripper::default();
        let grasps = crate::synthesize(&model, &gripper, &crate::SynthesisParams::default());
        let zmin = model
            .vertices
            .iter()
            .map(|v| v.z)
            .fold(f64::INFINITY, f64::min);
        let pose = Isometry3::from_parts(Translation3::new(0.0, 0.0, -zmin), Default::default());
        let prm = PlannerParams {
            trials: 200,
            candidates: 4,
            sequential: false,
            threads: 1,
            ..Default::default()
        };
        let scene = PlanScene::new(&[], &model, &pose, 0.002, 0.002);
        let subset = part_subset(&model);
        let mut some_failed = 0;
        for (k, plan) in crate::candidate_plans(&grasps, &gripper, &pose, &prm)
            .iter()
            .take(4)
            .enumerate()
        {
            // σ large enough that some trials put the part under a finger.
            let est = crate::Estimate {
                base_from_part: pose,
                sigma_position_m: 0.006,
                sigma_rotation_rad: 4f64.to_radians(),
            };
            let e = evaluate(plan, &scene, &model, &gripper, &est, &prm, k as u64);
            let brute = (0..prm.trials)
                .filter(|&i| {
                    let truth = trial_pose(
                        &est,
                        &mut trial_rng(stream_seed(prm.seed, &est), k as u64, i as u64),
                    );
                    plan.waypoints
                        .iter()
                        .filter(|w| w.phase == phase::APPROACH)
                        .any(|w| {
                            let tool_from_part = w.base_from_tool.inverse() * truth;
                            subset.iter().any(|&j| {
                                gripper.distance(w.opening_m, &(tool_from_part * model.points[j]))
                                    < prm.clearance_m
                            })
                        })
                })
                .count();
            assert_eq!(e.failures[0], brute, "plan {k}: {:?}", e.failures);
            if brute > 0 && brute < prm.trials {
                some_failed += 1;
            }
        }
        assert!(
            some_failed > 0,
            "no plan had both passing and failing approaches"
        );
    }

    /// The grid's bound never exceeds the exact distance, and is useful (non-zero) far away.
    #[test]
    fn distance_bound_is_a_lower_bound() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(7);
        let points: Vec<[f32; 3]> = (0..3000)
            .map(|_| {
                [
                    rng.random_range(-0.1..0.1f32),
                    rng.random_range(-0.05..0.05f32),
                    rng.random_range(0.0..0.02f32),
                ]
            })
            .collect();
        let scene = PlanScene::of_points(points);
        let mut useful = 0;
        for _ in 0..20_000 {
            let p = Point3::new(
                rng.random_range(-0.2..0.2),
                rng.random_range(-0.15..0.15),
                rng.random_range(-0.05..0.1),
            );
            let exact = scene.nearest(&p);
            let lb = scene.bounds().lower_bound(&p);
            assert!(
                lb <= exact + 1e-6,
                "bound {lb} above exact {exact} at {p:?}"
            );
            assert_eq!(scene.closer_than(&p, 0.003), exact < 0.003);
            if lb >= 0.003 {
                useful += 1;
            }
        }
        assert!(
            useful > 5_000,
            "the bound skipped only {useful} of 20000 queries"
        );
    }
}

#[cfg(test)]
mod shared_index_tests {
    use super::*;
    use rand::Rng;

    /// A detection's pile from the frame's shared index with the part's points marked removed
    /// answers every question as a pile indexed afresh from the points left: nearest point,
    /// clearance below a radius, the bound (never above the exact distance), the highest point
    /// near a segment, a gripper box's clearance.
    #[test]
    fn a_pile_with_its_part_removed_answers_as_one_indexed_without_it() {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        let part = hw::part::PartModel::load(&dir, "calibration-block").expect("shipped part");
        let model = Model::new(&part, 0.002).expect("model");
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(11);
        let pose = Isometry3::from_parts(
            Translation3::new(0.02, -0.01, 0.03),
            UnitQuaternion::from_euler_angles(0.3, -0.2, 1.1),
        );
        // The part's own surface (noisy) and a pile around and under it.
        let mut points: Vec<[f32; 3]> = model
            .points
            .iter()
            .map(|p| {
                let q = pose * p;
                [
                    q.x as f32 + rng.random_range(-0.001..0.001),
                    q.y as f32 + rng.random_range(-0.001..0.001),
                    q.z as f32 + rng.random_range(-0.001..0.001),
                ]
            })
            .collect();
        points.extend((0..20_000).map(|_| {
            [
                rng.random_range(-0.2..0.2f32),
                rng.random_range(-0.15..0.15f32),
                rng.random_range(0.0..0.06f32),
            ]
        }));
        let remove_m = 0.003;
        let voxels = FrameVoxels::of_points(points.clone());
        let shared = PlanScene::from_voxels(&voxels, &model, &pose, remove_m);
        assert!(
            shared.n_removed > model.points.len() / 2,
            "{}",
            shared.n_removed
        );
        let left: Vec<[f32; 3]> = points
            .iter()
            .enumerate()
            .filter(|(i, _)| !shared.is_removed(*i as u32))
            .map(|(_, p)| *p)
            .collect();
        assert_eq!(left.len(), shared.len());
        let fresh = PlanScene::of_points(left);
        // The bounds patched around the part are the bounds of the whole grid computed again.
        let whole = shared.pile.bounds.without(
            &shared.pile.points,
            |i| shared.is_removed(i as u32),
            &[f32::NEG_INFINITY; 3],
            &[f32::INFINITY; 3],
        );
        assert_eq!(shared.bounds().cells, whole.cells);
        assert_ne!(shared.bounds().cells, shared.pile.bounds.cells);
        let gripper = Gripper::default();
        let boxes = gripper.boxes(0.05);
        for _ in 0..5_000 {
            let p = pose
                * Point3::new(
                    rng.random_range(-0.12..0.12),
                    rng.random_range(-0.12..0.12),
                    rng.random_range(-0.12..0.12),
                );
            let exact = fresh.nearest(&p);
            assert_eq!(shared.nearest(&p), exact, "at {p:?}");
            assert!(shared.bounds().lower_bound(&p) <= exact + 1e-6, "at {p:?}");
            for r in [0.003, 0.01] {
                assert_eq!(shared.closer_than(&p, r), fresh.closer_than(&p, r));
                // Exact below r; beyond it a bound of each grid's own (they differ in origin).
                let (a, b) = (shared.nearest_below(&p, r), fresh.nearest_below(&p, r));
                if exact < r {
                    assert_eq!((a, b), (exact, exact));
                } else {
                    assert!(a >= r && b >= r && a <= exact + 1e-6, "{a} {b} {exact}");
                }
                assert_eq!(shared.nearest_capped(&p, r), fresh.nearest_capped(&p, r));
            }
        }
        for _ in 0..200 {
            let a = pose
                * Point3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    0.1,
                );
            let b = pose
                * Point3::new(
                    rng.random_range(-0.1..0.1),
                    rng.random_range(-0.1..0.1),
                    0.1,
                );
            assert_eq!(shared.top_near(&a, &b, 0.01), fresh.top_near(&a, &b, 0.01));
            let tool = Isometry3::from_parts(
                Translation3::from(a.coords),
                UnitQuaternion::from_euler_angles(rng.random_range(-0.5..0.5), 0.0, 0.0),
            );
            for b in &boxes {
                assert_eq!(
                    shared.pile_box_clearance(b, &tool, 0.01),
                    fresh.pile_box_clearance(b, &tool, 0.01)
                );
            }
        }
        assert_eq!(
            shared.away_from_neighbours(&pose, 0.1),
            fresh.away_from_neighbours(&pose, 0.1)
        );
    }
}
