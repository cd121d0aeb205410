//! Whether anything the camera saw could hold a part up in a posture. A part rests on the floor
//! or on something; what holds it up touches it at its lowest points, and unless it is hidden
//! whole under the part's own footprint, the camera sees some of it just outside the part's
//! outline at about that height. A posture fitted on another object's top (a u-channel's web on
//! a block's top face, a wedge's face on an upright block's end: the same face from an overhead
//! camera) ends where the real object's face ends, but its own lowest points hang in the air
//! above a floor the camera sees all around it.

use crate::model::Model;
use crate::visibility::ScoreScene;
use nalgebra::Isometry3;

/// Settings of [`support`].
#[derive(Debug, Clone, Copy)]
pub struct SupportParams {
    /// The ring around the part's image footprint starts this far out, pixels (beyond the
    /// samples' splat; `domain::footprint`): nearer, a
    /// depth camera's mixed pixels and the outline's jitter lie between the part and what is
    /// behind it.
    pub ring_inner_px: usize,
    /// The ring ends this far out, pixels.
    pub ring_outer_px: usize,
    /// A posture whose lowest point lies within this of the floor rests on it, metres.
    pub floor_tolerance_m: f64,
    /// Distance between the model's surface samples, metres (the footprint is splatted so
    /// that neighbouring samples' pixels join).
    pub sample_spacing_m: f64,
}

impl Default for SupportParams {
    fn default() -> Self {
        Self {
            ring_inner_px: 3,
            ring_outer_px: 8,
            floor_tolerance_m: 0.005,
            sample_spacing_m: 0.002,
        }
    }
}

/// What [`support`] found.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Support {
    /// Height of the posture's lowest mesh vertex, metres (base frame).
    pub lowest_m: f64,
    /// The posture's lowest point is on the floor.
    pub on_floor: bool,
    /// Height of the highest scene point seen in the ring around the footprint, metres (−∞
    /// when the ring returned nothing).
    pub ring_top_m: f64,
    /// Ring pixels that returned a point.
    pub ring_points: usize,
}

impl Support {
    /// How far the lowest point hangs above the highest surface seen around the part, metres:
    /// 0 on the floor, ∞ when the ring saw nothing at all.
    pub fn float_m(&self) -> f64 {
        if self.on_floor {
            0.0
        } else {
            (self.lowest_m - self.ring_top_m).max(0.0)
        }
    }
}

/// What could hold `model` up in `pose`: its lowest point against the floor (`floor_z_m`) and
/// the highest surface the organised image shows in a ring around its footprint. `None`
/// without an organised image (nothing is decided then).
pub fn support(
    scene: &ScoreScene,
    model: &Model,
    pose: &Isometry3<f64>,
    floor_z_m: Option<f64>,
    prm: &SupportParams,
) -> Option<Support> {
    let k = scene.intrinsics.filter(|k| k.fx > 0.0 && k.fy > 0.0)?;
    let view = &scene.view;
    if !view.organised() || model.points.is_empty() {
        return None;
    }
    let lowest_m = model
        .vertices
        .iter()
        .map(|v| (pose * v).z)
        .fold(f64::INFINITY, f64::min);
    let on_floor = floor_z_m.is_some_and(|f| lowest_m - f <= prm.floor_tolerance_m);
    // The footprint: every surface sample's pixel, splatted by the samples' spacing there.
    let mut px = Vec::with_capacity(model.points.len());
    let mut splat = 1usize;
    for q in &model.points {
        let c = scene.camera_from_base * (pose * q);
        if c.z <= 0.0 {
            return None;
        }
        let (u, v) = (k.fx * c.x / c.z + k.cx, k.fy * c.y / c.z + k.cy);
        if !(u.is_finite() && v.is_finite()) {
            return None;
        }
        splat = splat.max((0.75 * prm.sample_spacing_m * k.fx / c.z).ceil() as usize);
        px.push((u.round() as i64, v.round() as i64));
    }
    let splat = splat.min(8) as i64;
    let (mut ring_top_m, mut ring_points) = (f64::NEG_INFINITY, 0usize);
    let ring = crate::footprint::ring_pixels(
        &px,
        splat + prm.ring_inner_px as i64 - 1,
        splat + prm.ring_outer_px as i64,
        crate::footprint::Reach::Square,
        view.width,
        view.height,
    );
    for (u, v) in ring {
        let p = view.points[v * view.width + u];
        if p.is_valid() {
            ring_points += 1;
            ring_top_m = ring_top_m.max(p.z as f64);
        }
    }
    Some(Support {
        lowest_m,
        on_floor,
        ring_top_m,
        ring_points,
    })
}
