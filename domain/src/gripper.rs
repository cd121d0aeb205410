//! The parallel-jaw gripper: a palm and two finger pads as boxes in the tool frame (parry
//! cuboids for the ground-truth check; the Monte-Carlo trials use the same boxes through a
//! closed-form point-to-box distance, which is all they need and much cheaper).
//!
//! Tool frame: origin midway between the pads' inner faces at the pad centre, x the closing
//! axis (the fingers move along ±x), z the approach direction (from the palm towards the part),
//! y completing the right-handed frame.

use nalgebra::{Isometry3, Point3, Translation3, Vector3};

/// Gripper geometry, metres.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct Gripper {
    /// Largest opening between the pads.
    pub max_opening_m: f64,
    /// Finger length along the approach axis (z).
    pub finger_length_m: f64,
    /// Finger width across (y); also the pad width.
    pub finger_width_m: f64,
    /// Finger thickness along the closing axis (x).
    pub finger_thickness_m: f64,
    /// Pad length along z at the finger tip (the part of the finger that touches the part).
    pub pad_length_m: f64,
    /// Palm size (x, y, z).
    pub palm_m: [f64; 3],
}

impl Default for Gripper {
    fn default() -> Self {
        Self {
            max_opening_m: 0.085,
            finger_length_m: 0.05,
            finger_width_m: 0.02,
            finger_thickness_m: 0.008,
            pad_length_m: 0.02,
            palm_m: [0.12, 0.04, 0.04],
        }
    }
}

/// A box: its pose in the tool frame and half extents.
#[derive(Debug, Clone, Copy)]
pub struct ToolBox {
    /// Box centre and axes in the tool frame.
    pub tool_from_box: Isometry3<f64>,
    /// Half extents.
    pub half: Vector3<f64>,
}

impl ToolBox {
    /// Distance from `p` (tool frame) to the box (0 inside).
    pub fn distance(&self, p: &Point3<f64>) -> f64 {
        let q = self.tool_from_box.inverse_transform_point(p);
        let d = Vector3::new(
            (q.x.abs() - self.half.x).max(0.0),
            (q.y.abs() - self.half.y).max(0.0),
            (q.z.abs() - self.half.z).max(0.0),
        );
        d.norm()
    }

    /// The box as a parry shape (centred at its own origin; place it with `tool_from_box`).
    pub fn cuboid(&self) -> parry3d::shape::Cuboid {
        parry3d::shape::Cuboid::new(self.half.cast::<f32>())
    }

    /// Radius of the sphere about the box centre that holds it.
    pub fn radius(&self) -> f64 {
        self.half.norm()
    }
}

impl Gripper {
    /// Palm and fingers at `opening` (clamped to [0, max]): [palm, finger −x, finger +x]. The
    /// pad centres sit at z = 0 (the tool origin); the fingers extend back towards the palm.
    pub fn boxes(&self, opening: f64) -> [ToolBox; 3] {
        let w = opening.clamp(0.0, self.max_opening_m);
        let t = self.finger_thickness_m;
        let fl = self.finger_length_m;
        // The pad is the last pad_length of the finger; its centre is at z = 0.
        let finger_centre_z = self.pad_length_m / 2.0 - fl / 2.0;
        let finger = |sign: f64| ToolBox {
            tool_from_box: Isometry3::from_parts(
                Translation3::new(sign * (w / 2.0 + t / 2.0), 0.0, finger_centre_z),
                Default::default(),
            ),
            half: Vector3::new(t / 2.0, self.finger_width_m / 2.0, fl / 2.0),
        };
        let palm_z = finger_centre_z - fl / 2.0 - self.palm_m[2] / 2.0;
        [
            ToolBox {
                tool_from_box: Isometry3::from_parts(
                    Translation3::new(0.0, 0.0, palm_z),
                    Default::default(),
                ),
                half: Vector3::from(self.palm_m) / 2.0,
            },
            finger(-1.0),
            finger(1.0),
        ]
    }

    /// Smallest distance from `p` (tool frame) to the gripper at `opening`.
    pub fn distance(&self, opening: f64, p: &Point3<f64>) -> f64 {
        distance_to_boxes(&self.boxes(opening), p)
    }
}

/// Smallest distance from `p` (tool frame) to any of `boxes` (0 inside one).
pub fn distance_to_boxes(boxes: &[ToolBox], p: &Point3<f64>) -> f64 {
    boxes
        .iter()
        .map(|b| b.distance(p))
        .fold(f64::INFINITY, f64::min)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn pads_face_each_other_at_the_opening() {
        let g = Gripper::default();
        let w = 0.05;
        // A point midway between the pads is w/2 from each pad.
        assert!((g.distance(w, &Point3::origin()) - w / 2.0).abs() < 1e-12);
        // A point on a pad's inner face is at 0.
        assert!(g.distance(w, &Point3::new(w / 2.0, 0.0, 0.0)) < 1e-12);
        // Far below the pads (in front of the gripper along z) nothing is near.
        assert!(g.distance(w, &Point3::new(0.0, 0.0, 0.1)) > 0.08);
        // The palm is behind the fingers.
        let [palm, ..] = g.boxes(w);
        assert!(palm.tool_from_box.translation.z < -g.finger_length_m + g.pad_length_m);
    }
}
