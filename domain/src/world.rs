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
pub fn gap(p1: &Isometry3<f64>, s1: &dyn Shape, p2: &Isometry3<f64>, s2: &dyn Shape) -> f64 {
    query::distance(&iso32(p1), s1, &iso32(p2), s2).map_or(0.0, |d| d as f64)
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

    /// Clearance of `shape` at `pose` to the world, leaving out part `skip`.
    pub fn clearance(&self, pose: &Isometry3<f64>, shape: &dyn Shape, skip: Option<usize>) -> f64 {
        self.nearest(pose, shape, skip).0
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
