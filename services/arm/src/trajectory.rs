//! Timed tool paths: waypoints joined by straight segments, each timed by the speed of its kind
//! (coarse or fine, §6) and the arm's rotation and finger speeds.

use hw::TimedPose;
use nalgebra::Isometry3;

/// Speeds of the two kinds of motion, SI units.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct MotionParams {
    /// Coarse (transport) speed, m/s.
    pub coarse_speed_m_s: f64,
    /// Fine speed, m/s.
    pub fine_speed_m_s: f64,
    /// Rotation speed, rad/s.
    pub angular_speed_rad_s: f64,
    /// Finger speed, m/s.
    pub gripper_speed_m_s: f64,
    /// Length of the fine approach before a grasp or a drop-off, m.
    pub fine_distance_m: f64,
}

impl Default for MotionParams {
    fn default() -> Self {
        Self {
            coarse_speed_m_s: 0.8,
            fine_speed_m_s: 0.06,
            angular_speed_rad_s: std::f64::consts::PI,
            gripper_speed_m_s: 0.15,
            fine_distance_m: 0.03,
        }
    }
}

/// Kind of a segment.
#[derive(Debug, Clone, Copy, PartialEq, Eq)]
pub enum Speed {
    /// Transport.
    Coarse,
    /// Near contact.
    Fine,
}

/// A path under construction; starts at the arm's current pose at t = 0.
#[derive(Debug, Clone)]
pub struct Path {
    poses: Vec<TimedPose>,
    prm: MotionParams,
}

impl Path {
    /// A path starting at `pose` with the fingers at `width_m`.
    pub fn start(pose: Isometry3<f64>, width_m: f64, prm: MotionParams) -> Path {
        Path {
            poses: vec![TimedPose {
                t_s: 0.0,
                base_from_tool: pose,
                gripper_width_m: width_m,
            }],
            prm,
        }
    }

    /// The last pose.
    pub fn end(&self) -> TimedPose {
        self.poses[self.poses.len() - 1]
    }

    /// Appends a segment to `pose` with the fingers moving to `width_m`; a segment that moves
    /// nothing is skipped.
    pub fn to(&mut self, pose: Isometry3<f64>, width_m: f64, speed: Speed) -> &mut Path {
        let a = self.end();
        let d = (pose.translation.vector - a.base_from_tool.translation.vector).norm();
        let ang = a.base_from_tool.rotation.angle_to(&pose.rotation);
        let v = match speed {
            Speed::Coarse => self.prm.coarse_speed_m_s,
            Speed::Fine => self.prm.fine_speed_m_s,
        };
        // A fine rotation turns at a quarter of the arm's rotation speed.
        let w = match speed {
            Speed::Coarse => self.prm.angular_speed_rad_s,
            Speed::Fine => self.prm.angular_speed_rad_s / 4.0,
        };
        let dt = (d / v)
            .max(ang / w)
            .max((width_m - a.gripper_width_m).abs() / self.prm.gripper_speed_m_s);
        if dt < 1e-6 {
            return self;
        }
        self.poses.push(TimedPose {
            t_s: a.t_s + dt,
            base_from_tool: pose,
            gripper_width_m: width_m,
        });
        self
    }

    /// Moves the fingers only.
    pub fn grip(&mut self, width_m: f64) -> &mut Path {
        let pose = self.end().base_from_tool;
        self.to(pose, width_m, Speed::Fine)
    }

    /// Holds still for `s` seconds.
    pub fn wait(&mut self, s: f64) -> &mut Path {
        let a = self.end();
        if s > 0.0 {
            self.poses.push(TimedPose {
                t_s: a.t_s + s,
                ..a
            });
        }
        self
    }

    /// Appends `other`, which must start where this path ends (its start pose is dropped).
    pub fn extend(&mut self, other: &Path) -> &mut Path {
        let t0 = self.duration_s();
        self.poses
            .extend(other.poses[1..].iter().map(|p| TimedPose {
                t_s: p.t_s + t0,
                ..*p
            }));
        self
    }

    /// Total duration, s.
    pub fn duration_s(&self) -> f64 {
        self.end().t_s
    }

    /// The timed poses (the first is the start at t = 0).
    pub fn poses(&self) -> &[TimedPose] {
        &self.poses
    }

    /// Number of segments so far.
    pub fn len(&self) -> usize {
        self.poses.len() - 1
    }

    /// True if no segment was added.
    pub fn is_empty(&self) -> bool {
        self.len() == 0
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use hw::Arm;
    use hw::arm::{SimArm, SimArmConfig};
    use nalgebra::{Translation3, UnitQuaternion, Vector3};

    #[test]
    fn segments_are_timed_by_their_kind_and_the_sim_arm_accepts_them() {
        let cfg = SimArmConfig::default();
        let home = cfg.home();
        let prm = MotionParams::default();
        let mut p = Path::start(home, 0.1, prm);
        let down = Isometry3::from_parts(
            Translation3::from(home.translation.vector - Vector3::new(0.0, 0.0, 0.2)),
            home.rotation,
        );
        p.to(down, 0.1, Speed::Coarse);
        assert!((p.duration_s() - 0.2 / 0.8).abs() < 1e-9);
        let near = Isometry3::from_parts(
            Translation3::from(down.translation.vector - Vector3::new(0.0, 0.0, 0.03)),
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), 0.3) * down.rotation,
        );
        let t0 = p.duration_s();
        p.to(near, 0.1, Speed::Fine);
        // 30 mm at 60 mm/s = 0.5 s; 0.3 rad at π/4 rad/s = 0.38 s: the slower wins.
        assert!((p.duration_s() - t0 - 0.5).abs() < 1e-9);
        p.grip(0.02);
        p.to(down, 0.02, Speed::Fine).to(down, 0.02, Speed::Fine);
        assert_eq!(p.len(), 4, "a segment that moves nothing is skipped");
        let mut arm = SimArm::new(cfg, None);
        arm.load_trajectory(&p.poses()[1..]).unwrap();
        let mut t = 0.0;
        while arm.state().moving {
            arm.advance(0.002);
            t += 0.002;
        }
        assert!((t - p.duration_s()).abs() < 0.003);
        assert!((arm.state().gripper_width_m - 0.02).abs() < 1e-9);
    }
}
