//! Exact nearest-neighbour and radius queries over one frame's scene points, through a uniform
//! grid of cubic cells.
//!
//! Why not the KD-tree: the matcher asks ~70 000 nearest-point questions per frame (ICP, the
//! docking line search, the final scores), all within a centimetre of the scene's surfaces, of
//! ~150 000 points that change every frame. A KD-tree answers each in ~0.5–0.8 µs here (its
//! descent misses the cache on every level) and costs ~20 ms to build; the grid is built by one
//! counting sort (a few ms) and answers a query near a surface from the 27 cells around it,
//! stored next to each other. The answers are exact, not approximate: the rings of cells around
//! the query are searched until no unsearched cell can hold a nearer point.

/// Points sorted into cubic cells (compressed rows: the points of cell `c` are
/// `points[starts[c]..starts[c + 1]]`, cells ordered x fastest, then y, then z).
#[derive(Debug, Clone)]
pub struct PointGrid {
    origin: [f32; 3],
    cell_m: f32,
    inv_cell: f32,
    dims: [usize; 3],
    starts: Vec<u32>,
    points: Vec<[f32; 3]>,
    ids: Vec<u32>,
    /// Points far outside the bulk of the cloud (a stray return metres away), searched one by
    /// one: boxed in with the rest, they would make every cell huge.
    outliers: Vec<([f32; 3], u32)>,
}

/// Relative slack on the search's bounds (a few f32 epsilons).
const SLACK: f32 = 1e-5;

/// Default cell edge, metres: about 2.5 × the matcher's scene point spacing, so the 27 cells
/// around a query near a surface hold a few dozen points and most answers (≲ 2 mm) end there.
pub const DEFAULT_CELL_M: f32 = 0.003;

/// Most cells a grid allocates (4 bytes each): a cloud spread wider than the cell size allows
/// gets larger cells, never more memory.
pub const MAX_CELLS: usize = 1 << 21;

impl PointGrid {
    /// Sorts `points` into cells of about `cell_m` (larger when the points' bounding box would
    /// need more than [`MAX_CELLS`] cells). Non-finite points are left out; every answer names a
    /// point by its index in `points`.
    pub fn new(points: &[[f32; 3]], cell_m: f32) -> PointGrid {
        let finite = |p: &[f32; 3]| p.iter().all(|c| c.is_finite());
        let h0 = if cell_m.is_finite() && cell_m > 1e-6 {
            cell_m
        } else {
            DEFAULT_CELL_M
        };
        let Some((lo, hi, outliers)) = core_box(points) else {
            return PointGrid {
                origin: [0.0; 3],
                cell_m: h0,
                inv_cell: 1.0 / h0,
                dims: [0; 3],
                starts: vec![0],
                points: Vec::new(),
                ids: Vec::new(),
                outliers: Vec::new(),
            };
        };
        let inside = |p: &[f32; 3]| (0..3).all(|a| p[a] >= lo[a] && p[a] <= hi[a]);
        let extent = [hi[0] - lo[0], hi[1] - lo[1], hi[2] - lo[2]];
        let cells_for = |h: f32| -> f64 {
            extent
                .iter()
                .map(|e| ((e / h) as f64).floor() + 1.0)
                .product()
        };
        let mut h = h0;
        while cells_for(h) > MAX_CELLS as f64 {
            h *= 1.25;
        }
        let inv = 1.0 / h;
        let dims = [0, 1, 2].map(|a| (extent[a] * inv).floor() as usize + 1);
        let cell_of = |p: &[f32; 3]| -> usize {
            let c = [0, 1, 2].map(|a| (((p[a] - lo[a]) * inv) as usize).min(dims[a] - 1));
            (c[2] * dims[1] + c[1]) * dims[0] + c[0]
        };
        let n_cells = dims[0] * dims[1] * dims[2];
        let mut starts = vec![0u32; n_cells + 1];
        let cells: Vec<u32> = points
            .iter()
            .map(|p| {
                if finite(p) && inside(p) {
                    cell_of(p) as u32
                } else {
                    u32::MAX
                }
            })
            .collect();
        for &c in cells.iter().filter(|&&c| c != u32::MAX) {
            starts[c as usize + 1] += 1;
        }
        for i in 1..starts.len() {
            starts[i] += starts[i - 1];
        }
        let total = starts[n_cells] as usize;
        let mut fill: Vec<u32> = starts[..n_cells].to_vec();
        let mut sorted = vec![[0f32; 3]; total];
        let mut ids = vec![0u32; total];
        for (i, &c) in cells.iter().enumerate() {
            if c == u32::MAX {
                continue;
            }
            let slot = &mut fill[c as usize];
            sorted[*slot as usize] = points[i];
            ids[*slot as usize] = i as u32;
            *slot += 1;
        }
        PointGrid {
            origin: lo,
            cell_m: h,
            inv_cell: inv,
            dims,
            starts,
            points: sorted,
            ids,
            outliers,
        }
    }

    /// Points indexed.
    pub fn len(&self) -> usize {
        self.points.len() + self.outliers.len()
    }

    /// True when no point is indexed.
    pub fn is_empty(&self) -> bool {
        self.points.is_empty() && self.outliers.is_empty()
    }

    /// The cell edge used, metres.
    pub fn cell_m(&self) -> f32 {
        self.cell_m
    }

    /// The cell coordinates of `q` (may lie outside the grid).
    #[inline]
    fn cell_coords(&self, q: &[f32; 3]) -> [i64; 3] {
        [0, 1, 2].map(|a| ((q[a] - self.origin[a]) * self.inv_cell).floor() as i64)
    }

    /// The points of cells `x0..=x1` of row (`y`, `z`), clipped to the grid: a range of
    /// `points` (empty outside the grid).
    #[inline]
    fn row_range(&self, x0: i64, x1: i64, y: i64, z: i64) -> std::ops::Range<usize> {
        let [nx, ny, nz] = self.dims.map(|d| d as i64);
        let (x0, x1) = (x0.max(0), x1.min(nx - 1));
        if y < 0 || y >= ny || z < 0 || z >= nz || x0 > x1 {
            return 0..0;
        }
        let row = (z * ny + y) * nx;
        self.starts[(row + x0) as usize] as usize..self.starts[(row + x1 + 1) as usize] as usize
    }

    /// Scans the points of cells `x0..=x1` of row (`y`, `z`) that `keep` accepts, keeping the
    /// nearest in `best`.
    #[inline]
    #[allow(clippy::too_many_arguments)]
    fn scan_row(
        &self,
        q: &[f32; 3],
        x0: i64,
        x1: i64,
        y: i64,
        z: i64,
        best: &mut (f32, u32),
        keep: &impl Fn(u32) -> bool,
    ) {
        let r = self.row_range(x0, x1, y, z);
        // Skipping cells that cannot beat the best so far costs more than scanning their few
        // points (measured: the matcher's refinement 22 → 29 ms per frame with such pruning).
        for (k, p) in self.points[r.clone()].iter().enumerate() {
            let d2 = dist2(p, q);
            if d2 < best.0 {
                let id = self.ids[r.start + k];
                if keep(id) {
                    *best = (d2, id);
                }
            }
        }
    }

    /// The nearest point within `max_m` of `q` (exact): its squared distance and index, or
    /// `None` when no point lies that close (or `q` is not finite).
    pub fn nearest_within(&self, q: &[f32; 3], max_m: f32) -> Option<(f32, u32)> {
        self.nearest_within_where(q, max_m, |_| true)
    }

    /// [`PointGrid::nearest_within`] among the points whose index `keep` accepts: one index of
    /// a frame serves several questions that each leave some of its points out (the planner's
    /// pile without the part it plans for).
    pub fn nearest_within_where(
        &self,
        q: &[f32; 3],
        max_m: f32,
        keep: impl Fn(u32) -> bool,
    ) -> Option<(f32, u32)> {
        if self.is_empty() || !q.iter().all(|c| c.is_finite()) || max_m.is_nan() {
            return None;
        }
        let c = self.cell_coords(q);
        let limit2 = max_m * max_m;
        // A point counts when d² < best: start just above the limit so one at the limit counts.
        let mut best = (
            if limit2.is_finite() {
                f32::from_bits(limit2.to_bits() + 1)
            } else {
                f32::INFINITY
            },
            u32::MAX,
        );
        // The stray points first: a query near one of them then ends the ring search at once.
        for (p, id) in &self.outliers {
            let d2 = dist2(p, q);
            if d2 < best.0 && keep(*id) {
                best = (d2, *id);
            }
        }
        // How far the query lies from the nearest face of its own cell: with it, every point
        // of ring k (the cells at Chebyshev distance k) lies at least (k − 1) cell edges + this
        // away, so the search ends when that is no nearer than the best so far, or the rings
        // have left the grid.
        let inner = (0..3)
            .map(|a| {
                let lo = self.origin[a] + c[a] as f32 * self.cell_m;
                (q[a] - lo).min(lo + self.cell_m - q[a]).max(0.0)
            })
            .fold(f32::INFINITY, f32::min);
        let far = self.dims.iter().map(|&d| d as i64).max().unwrap_or(0)
            + c.iter().map(|v| v.abs()).max().unwrap_or(0);
        // Rings that lie wholly outside the grid hold nothing: start at the first that reaches it.
        let mut k: i64 = (0..3)
            .map(|a| (-c[a]).max(c[a] - (self.dims[a] as i64 - 1)).max(0))
            .max()
            .unwrap_or(0);
        loop {
            if k >= 1 {
                let lower = (k - 1) as f32 * self.cell_m + inner;
                if lower * lower * (1.0 - SLACK) >= best.0 || k > far {
                    break;
                }
            }
            // Only the rows of the ring inside the grid: a query far outside it costs rings,
            // not cells.
            let [_, ny, nz] = self.dims.map(|d| d as i64);
            for dz in (-k).max(-c[2])..=k.min(nz - 1 - c[2]) {
                for dy in (-k).max(-c[1])..=k.min(ny - 1 - c[1]) {
                    let (y, z) = (c[1] + dy, c[2] + dz);
                    if dz.abs() == k || dy.abs() == k {
                        self.scan_row(q, c[0] - k, c[0] + k, y, z, &mut best, &keep);
                    } else {
                        self.scan_row(q, c[0] - k, c[0] - k, y, z, &mut best, &keep);
                        self.scan_row(q, c[0] + k, c[0] + k, y, z, &mut best, &keep);
                    }
                }
            }
            k += 1;
        }
        (best.1 != u32::MAX && best.0 <= limit2).then_some(best)
    }

    /// The nearest point to `q` however far (exact): squared distance and index, `None` only
    /// for an empty grid or a non-finite `q`.
    pub fn nearest(&self, q: &[f32; 3]) -> Option<(f32, u32)> {
        self.nearest_within(q, f32::INFINITY)
    }

    /// Calls `f(index, point)` for every point within `r_m` of `q`, in no particular order.
    pub fn for_each_within(&self, q: &[f32; 3], r_m: f32, mut f: impl FnMut(u32, &[f32; 3])) {
        if self.is_empty() || !q.iter().all(|c| c.is_finite()) || r_m.is_nan() {
            return;
        }
        let r2 = r_m * r_m;
        for (p, id) in &self.outliers {
            if dist2(p, q) <= r2 {
                f(*id, p);
            }
        }
        if self.points.is_empty() {
            return;
        }
        let lo = self.cell_coords(&[q[0] - r_m, q[1] - r_m, q[2] - r_m]);
        let hi = self.cell_coords(&[q[0] + r_m, q[1] + r_m, q[2] + r_m]);
        let [_, ny, nz] = self.dims.map(|d| d as i64);
        for z in lo[2].max(0)..=hi[2].min(nz - 1) {
            for y in lo[1].max(0)..=hi[1].min(ny - 1) {
                let r = self.row_range(lo[0], hi[0], y, z);
                for (k, p) in self.points[r.clone()].iter().enumerate() {
                    if dist2(p, q) <= r2 {
                        f(self.ids[r.start + k], p);
                    }
                }
            }
        }
    }
}

/// Squared distance, in the order every answer of the grid computes it (so equal points give
/// equal answers).
#[inline]
fn dist2(p: &[f32; 3], q: &[f32; 3]) -> f32 {
    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
    d[0] * d[0] + d[1] * d[1] + d[2] * d[2]
}

/// Most points left out of the grid as outliers: more than this many far points are a wide
/// scene, not strays, and are boxed in with the rest.
const MAX_OUTLIERS: usize = 64;

/// The points outside a box, with their indices.
type Outliers = Vec<([f32; 3], u32)>;

/// The box the grid covers and the finite points outside it: the finite points' box (none
/// outside), or, when a few points lie far outside the bulk (at most [`MAX_OUTLIERS`]), the
/// bulk's box — per axis the 0.5 % and 99.5 % quantiles of a sample, widened by their spread and
/// 5 cm — and those few. `None` without a finite point.
fn core_box(points: &[[f32; 3]]) -> Option<([f32; 3], [f32; 3], Outliers)> {
    let finite = |p: &&[f32; 3]| p.iter().all(|c| c.is_finite());
    let mut lo = [f32::INFINITY; 3];
    let mut hi = [f32::NEG_INFINITY; 3];
    let mut n = 0usize;
    for p in points.iter().filter(finite) {
        n += 1;
        for a in 0..3 {
            lo[a] = lo[a].min(p[a]);
            hi[a] = hi[a].max(p[a]);
        }
    }
    if n == 0 {
        return None;
    }
    let stride = (points.len() / 4096).max(1);
    let sample: Vec<[f32; 3]> = points
        .iter()
        .step_by(stride)
        .filter(finite)
        .copied()
        .collect();
    if sample.len() < 16 {
        return Some((lo, hi, Vec::new()));
    }
    let mut core_lo = lo;
    let mut core_hi = hi;
    for a in 0..3 {
        let mut v: Vec<f32> = sample.iter().map(|p| p[a]).collect();
        v.sort_by(f32::total_cmp);
        let k = v.len() / 200;
        let (qlo, qhi) = (v[k], v[v.len() - 1 - k]);
        let margin = (qhi - qlo) + 0.05;
        core_lo[a] = lo[a].max(qlo - margin);
        core_hi[a] = hi[a].min(qhi + margin);
    }
    let mut out = Vec::new();
    for (i, p) in points.iter().enumerate().filter(|(_, p)| finite(p)) {
        if (0..3).any(|a| p[a] < core_lo[a] || p[a] > core_hi[a]) {
            if out.len() == MAX_OUTLIERS {
                return Some((lo, hi, Vec::new()));
            }
            out.push((*p, i as u32));
        }
    }
    Some((core_lo, core_hi, out))
}

#[cfg(test)]
mod tests {
    use super::*;
    use proptest::prelude::*;

    fn brute(points: &[[f32; 3]], q: &[f32; 3]) -> Option<(f32, u32)> {
        points
            .iter()
            .enumerate()
            .filter(|(_, p)| p.iter().all(|c| c.is_finite()))
            .map(|(i, p)| {
                let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                (d[0] * d[0] + d[1] * d[1] + d[2] * d[2], i as u32)
            })
            .min_by(|a, b| a.0.total_cmp(&b.0))
    }

    #[test]
    fn an_empty_or_non_finite_cloud_answers_nothing_and_a_nan_query_too() {
        let g = PointGrid::new(&[], DEFAULT_CELL_M);
        assert!(g.is_empty());
        assert_eq!(g.nearest(&[0.0; 3]), None);
        let g = PointGrid::new(&[[f32::NAN, 0.0, 0.0], [f32::INFINITY, 1.0, 1.0]], 0.003);
        assert!(g.is_empty());
        let g = PointGrid::new(&[[f32::NAN, 0.0, 0.0], [0.01, 0.0, 0.0]], 0.003);
        assert_eq!(g.len(), 1);
        assert_eq!(g.nearest(&[0.0; 3]).map(|r| r.1), Some(1));
        assert_eq!(g.nearest(&[f32::NAN, 0.0, 0.0]), None);
    }

    #[test]
    fn a_cloud_wider_than_the_cell_budget_gets_larger_cells() {
        // 10 m × 10 m × 10 m at 3 mm would need 3.7 × 10¹⁰ cells.
        let g = PointGrid::new(&[[0.0; 3], [10.0, 10.0, 10.0]], 0.003);
        assert!(g.cell_m() > 0.05, "cell {} m", g.cell_m());
        assert_eq!(g.nearest(&[9.0, 9.0, 9.0]).map(|r| r.1), Some(1));
    }

    #[test]
    fn a_stray_point_far_away_does_not_make_the_cells_huge() {
        // A bin of points and one stray return a kilometre off (a user's recording).
        let mut pts: Vec<[f32; 3]> = (0..2000)
            .map(|i| [(i % 50) as f32 * 0.002, (i / 50) as f32 * 0.002, 0.0])
            .collect();
        pts.push([1000.0, -1000.0, 500.0]);
        let g = PointGrid::new(&pts, 0.003);
        assert!(g.cell_m() < 0.004, "cell {} m", g.cell_m());
        assert_eq!(g.len(), pts.len());
        assert_eq!(g.nearest(&[999.0, -999.0, 499.0]).map(|r| r.1), Some(2000));
        assert_eq!(g.nearest(&[0.0011, 0.0, 0.0]).map(|r| r.1), Some(1));
        let mut n = 0;
        g.for_each_within(&[1000.0, -1000.0, 500.0], 0.001, |i, _| {
            assert_eq!(i, 2000);
            n += 1;
        });
        assert_eq!(n, 1);
        assert!(g.nearest_within(&[999.0, -999.0, 499.0], 1.0).is_none());
    }

    #[test]
    fn within_a_radius_means_within_it() {
        let pts: Vec<[f32; 3]> = (0..100).map(|i| [i as f32 * 0.001, 0.0, 0.0]).collect();
        let g = PointGrid::new(&pts, 0.003);
        assert_eq!(g.nearest_within(&[0.0, 0.0, 0.02], 0.0199), None);
        assert_eq!(
            g.nearest_within(&[0.0, 0.0, 0.02], 0.0201).map(|r| r.1),
            Some(0)
        );
        let mut seen = Vec::new();
        g.for_each_within(&[0.05, 0.0, 0.0], 0.0105, |i, _| seen.push(i));
        seen.sort();
        assert_eq!(seen, (40..=60).collect::<Vec<u32>>());
    }

    proptest! {
        #![proptest_config(ProptestConfig::with_cases(64))]
        /// The grid's answers are the brute-force answers, near the points and far from them, with
        /// the cell size much smaller or larger than the spacing.
        #[test]
        fn nearest_is_exact(
            pts in prop::collection::vec(prop::array::uniform3(-0.2f32..0.2), 1..300),
            far in prop::collection::vec(prop::array::uniform3(-1000f32..1000.0), 0..3),
            qs in prop::collection::vec(prop::array::uniform3(-0.5f32..0.5), 1..40),
            cell in 0.001f32..0.1,
            r in 0.0f32..0.3,
        ) {
            // A few stray points far away too (kept out of the cells as outliers).
            let mut pts = pts;
            pts.extend(far.iter().copied());
            let mut qs = qs;
            qs.extend(far.iter().map(|p| [p[0] + 0.1, p[1], p[2]]));
            let g = PointGrid::new(&pts, cell);
            for q in &qs {
                let want = brute(&pts, q);
                let got = g.nearest(q);
                prop_assert_eq!(got.map(|x| x.0), want.map(|x| x.0));
                let within = g.nearest_within(q, r);
                let want_within = want.filter(|w| w.0 <= r * r);
                prop_assert_eq!(within.map(|x| x.0), want_within.map(|x| x.0));
                // Every third point left out (the planner's pile without its part).
                let kept: Vec<[f32; 3]> = pts.iter().enumerate().map(|(i, p)| {
                    if i % 3 == 0 { [f32::NAN; 3] } else { *p }
                }).collect();
                let got = g.nearest_within_where(q, r, |i| i % 3 != 0);
                let want = brute(&kept, q).filter(|w| w.0 <= r * r);
                prop_assert_eq!(got.map(|x| x.0), want.map(|x| x.0));
                prop_assert!(got.is_none_or(|(_, i)| i % 3 != 0));
                let mut n = 0;
                g.for_each_within(q, r, |_, _| n += 1);
                let m = pts.iter().filter(|p| {
                    let d = [p[0] - q[0], p[1] - q[1], p[2] - q[2]];
                    d[0] * d[0] + d[1] * d[1] + d[2] * d[2] <= r * r
                }).count();
                prop_assert_eq!(n, m);
            }
        }

        /// The same where points and queries sit on cell faces and corners (a lattice at the
        /// cell size), where rounding decides which cell a point falls in.
        #[test]
        fn nearest_is_exact_on_cell_faces(
            pts in prop::collection::vec(prop::array::uniform3(-20i32..20), 1..200),
            qs in prop::collection::vec(prop::array::uniform3(-40i32..40), 1..40),
            cell_mm in 1i32..4,
        ) {
            let pts: Vec<[f32; 3]> = pts.iter().map(|p| p.map(|c| c as f32 * 0.001)).collect();
            let g = PointGrid::new(&pts, cell_mm as f32 * 0.001);
            for q in qs.iter().map(|q| q.map(|c| c as f32 * 0.0005)) {
                prop_assert_eq!(g.nearest(&q).map(|x| x.0), brute(&pts, &q).map(|x| x.0));
            }
        }
    }
}
