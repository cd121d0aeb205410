//! The true scene as collision geometry (simulation): the bin's floor and walls and every part's
//! mesh at its true pose. The planner's ground-truth check and the simulated arm's pick both ask
//! it how close a shape comes to the world.

use hw::scene::SimScene;
use nalgebra::Isometry3;
use parry3d::query;
use parry3d::shape::{Cuboid, Shape};

/// What a clearance in the true world is measured to.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Met {
    /// The bin's floor or a wall.
    Bin,
    /// Part instance `i` of the scene (the target or another).
    Part(usize),
}

fn iso32(i: &Isometry3<f64>) -> Isometry3<f32> {
    i.cast::<f32>()
}

/// Distance between two shapes, or 0 when parry cannot compute it (counted as contact).
///
/// Two cuboids go through GJK on their support maps: parry 0.25's cuboid–cuboid distance (its
/// SAT closest points) overestimates the gap between boxes of different sizes, by tens of
/// centimetres for a gripper finger over the bin's floor slab (dimforge/parry#431, fixed in
/// later releases).
pub fn gap(p1: &Isometry3<f64>, s1: &dyn Shape, p2: &Isometry3<f64>, s2: &dyn Shape) -> f64 {
    let (a, b) = (iso32(p1), iso32(p2));
    if let (Some(c1), Some(c2)) = (s1.as_cuboid(), s2.as_cuboid()) {
        let pos12 = a.inv_mul(&b);
        return query::details::distance_support_map_support_map(&pos12, c1, c2) as f64;
    }
    query::distance(&a, s1, &b, s2).map_or(0.0, |d| d as f64)
}

/// The true scene as collision geometry: the bin's floor and walls (boxes) and every part's
/// mesh at its true pose.
pub struct TrueWorld<'a> {
    scene: &'a SimScene,
    statics: Vec<(Isometry3<f64>, Cuboid)>,
}

impl<'a> TrueWorld<'a> {
    /// The world of `scene`.
    pub fn new(scene: &'a SimScene) -> TrueWorld<'a> {
        let statics = scene
            .static_boxes()
            .into_iter()
            .map(|(iso, h)| (iso, Cuboid::new(h.cast::<f32>())))
            .collect();
        TrueWorld { scene, statics }
    }

    /// Clearance of `shape` at `pose` to the world, leaving out part `skip`, and what it is to.
    pub fn nearest(
        &self,
        pose: &Isometry3<f64>,
        shape: &dyn Shape,
        skip: Option<usize>,
    ) -> (f64, Met) {
        let mut c = self
            .statics
            .iter()
            .map(|(iso, b)| (gap(pose, shape, iso, b), Met::Bin))
            .fold(
                (f64::INFINITY, Met::Bin),
                |a, b| if b.0 < a.0 { b } else { a },
            );
        for (i, p) in self.scene.parts.iter().enumerate() {
            if Some(i) != skip {
                let g = gap(
                    pose,
                    shape,
                    &p.base_from_part,
                    self.scene.shape(p.model).as_ref(),
                );
                if g < c.0 {
                    c = (g, Met::Part(i));
                }
            }
        }
        c
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use parry3d::shape::Cuboid;

    #[test]
    fn the_gap_between_boxes_of_different_sizes_is_the_true_one_either_way() {
        let at = |x: f64, y: f64, z: f64| Isometry3::translation(x, y, z);
        let cube = |x: f32, y: f32, z: f32| Cuboid::new(parry3d::math::Vector::new(x, y, z));
        // A finger 2 mm over the floor slab (parry's own cuboid–cuboid distance: 219 mm).
        let (finger, slab) = (cube(0.06, 0.02, 0.02), cube(0.26, 0.21, 0.005));
        let (pf, ps) = (at(0.0, 0.1, 0.022), at(0.0, 0.0, -0.005));
        for d in [gap(&pf, &finger, &ps, &slab), gap(&ps, &slab, &pf, &finger)] {
            assert!((d - 0.002).abs() < 1e-5, "{d}");
        }
        // Beside a corner: the distance between the nearest edges.
        let big = cube(10.0, 10.0, 0.1);
        let d = gap(
            &at(0.0, 0.0, 0.0),
            &big,
            &at(12.0, 0.0, 3.0),
            &cube(1.0, 1.0, 1.0),
        );
        assert!((d - (1.0f64 + 1.9 * 1.9).sqrt()).abs() < 1e-4, "{d}");
        // Overlapping boxes touch.
        assert_eq!(gap(&pf, &finger, &at(0.0, 0.1, 0.01), &slab), 0.0);
    }
}
