//! The arm trait and the simulated arm.
//!
//! An arm follows a trajectory of timed Cartesian tool poses. The control loop of the arm stage
//! calls [`Arm::advance`] at a fixed rate; a real arm interpolates and streams setpoints to its
//! controller there, the simulated arm moves its kinematic state. Trajectories are checked before
//! they are accepted (finite, increasing time, within speed, workspace and gripper limits, starting
//! at the current pose), so a bad plan is refused instead of jerking the arm.

use crate::scene::SimScene;
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use serde::Deserialize;

/// A timed tool pose.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct TimedPose {
    /// Time from trajectory start, seconds.
    pub t_s: f64,
    /// Tool pose in the base frame.
    pub base_from_tool: Isometry3<f64>,
    /// Finger opening, metres.
    pub gripper_width_m: f64,
}

/// The arm's state.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct ArmState {
    /// Tool pose in the base frame.
    pub base_from_tool: Isometry3<f64>,
    /// Finger opening, metres.
    pub gripper_width_m: f64,
    /// True while a trajectory is being followed.
    pub moving: bool,
    /// Fraction of the current trajectory done (1 when idle after a trajectory).
    pub progress: f64,
    /// True if stopped by [`Arm::halt`].
    pub halted: bool,
}

/// Errors commanding an arm. Every variant leaves the arm as it was.
#[derive(Debug, Clone, PartialEq, thiserror::Error)]
pub enum ArmCommandError {
    /// The trajectory has no waypoint.
    #[error("trajectory is empty")]
    Empty,
    /// A waypoint has a non-finite value.
    #[error("waypoint {index} has a non-finite time, pose or gripper width")]
    NotFinite {
        /// Waypoint index.
        index: usize,
    },
    /// Times do not increase.
    #[error(
        "waypoint {index} at t = {t_s} s is not after the previous one; times must increase strictly from t ≥ 0"
    )]
    TimeOrder {
        /// Waypoint index.
        index: usize,
        /// Its time.
        t_s: f64,
    },
    /// The segment into a waypoint is faster than the arm can go.
    #[error(
        "segment into waypoint {index} needs {needed:.3} {unit}, above the limit {limit:.3} {unit}; slow the plan down"
    )]
    TooFast {
        /// Waypoint index.
        index: usize,
        /// Speed needed.
        needed: f64,
        /// The limit.
        limit: f64,
        /// Unit of the two.
        unit: &'static str,
    },
    /// A waypoint is outside the reachable workspace.
    #[error("waypoint {index} at ({x:.3}, {y:.3}, {z:.3}) m is outside the arm's workspace")]
    Unreachable {
        /// Waypoint index.
        index: usize,
        /// x, m.
        x: f64,
        /// y, m.
        y: f64,
        /// z, m.
        z: f64,
    },
    /// Gripper width out of range.
    #[error(
        "waypoint {index} asks for a {width_mm:.1} mm opening; the gripper opens 0 to {max_mm:.1} mm"
    )]
    Gripper {
        /// Waypoint index.
        index: usize,
        /// Requested, mm.
        width_mm: f64,
        /// Maximum, mm.
        max_mm: f64,
    },
    /// A new trajectory while one is running.
    #[error("the arm is busy with another trajectory; halt it first")]
    Busy,
}

/// An arm that follows timed Cartesian trajectories.
pub trait Arm: Send {
    /// Current state.
    fn state(&self) -> ArmState;
    /// Checks and starts a trajectory. The first waypoint is reached from the current pose
    /// (at its time `t_s`, so `t_s = 0` requires it to equal the current pose).
    fn load_trajectory(&mut self, trajectory: &[TimedPose]) -> Result<(), ArmCommandError>;
    /// Advances time by `dt_s` (one control period) and returns the new state.
    fn advance(&mut self, dt_s: f64) -> ArmState;
    /// Stops now, holding the current pose; the trajectory is dropped.
    fn halt(&mut self);
}

/// Simulated arm limits (`[arm]` with `kind = "sim"`).
#[derive(Debug, Clone, Deserialize, PartialEq)]
#[serde(rename_all = "kebab-case", deny_unknown_fields)]
pub struct SimArmConfig {
    /// Maximum tool speed, mm/s.
    #[serde(default = "d_speed")]
    pub max_speed_mm_s: f64,
    /// Maximum tool rotation speed, degrees/s.
    #[serde(default = "d_ang")]
    pub max_angular_speed_deg_s: f64,
    /// Largest finger opening, mm.
    #[serde(default = "d_open")]
    pub max_opening_mm: f64,
    /// Reachable box, lower corner in the base frame, mm.
    #[serde(default = "d_wmin")]
    pub workspace_min_mm: [f64; 3],
    /// Reachable box, upper corner, mm.
    #[serde(default = "d_wmax")]
    pub workspace_max_mm: [f64; 3],
    /// Home position of the tool (pointing down), mm.
    #[serde(default = "d_home")]
    pub home_mm: [f64; 3],
    /// Simulated in-hand slip at grasp along the approach axis (1 σ), mm: how far a grasped
    /// part settles from where the fingers closed on it.
    #[serde(default = "d_slip_mm")]
    pub grasp_slip_mm: f64,
    /// Simulated in-hand slip about the pinch axis (1 σ), degrees.
    #[serde(default = "d_slip_deg")]
    pub grasp_slip_deg: f64,
    /// Seed of the simulated arm's random draws (slip, drop-off, randomize-bin).
    #[serde(default = "d_arm_seed")]
    pub seed: u64,
}
fn d_slip_mm() -> f64 {
    1.0
}
fn d_slip_deg() -> f64 {
    2.0
}
fn d_arm_seed() -> u64 {
    1
}
fn d_speed() -> f64 {
    1000.0
}
fn d_ang() -> f64 {
    180.0
}
fn d_open() -> f64 {
    100.0
}
fn d_wmin() -> [f64; 3] {
    [-800.0, -800.0, -20.0]
}
fn d_wmax() -> [f64; 3] {
    [800.0, 800.0, 900.0]
}
fn d_home() -> [f64; 3] {
    [0.0, -450.0, 400.0]
}
impl Default for SimArmConfig {
    fn default() -> Self {
        Self {
            max_speed_mm_s: d_speed(),
            max_angular_speed_deg_s: d_ang(),
            max_opening_mm: d_open(),
            workspace_min_mm: d_wmin(),
            workspace_max_mm: d_wmax(),
            home_mm: d_home(),
            grasp_slip_mm: d_slip_mm(),
            grasp_slip_deg: d_slip_deg(),
            seed: d_arm_seed(),
        }
    }
}

impl SimArmConfig {
    /// Range checks, naming the key (prefix `arm.`).
    pub fn validate(&self) -> Result<(), crate::ParamError> {
        use crate::check_range as r;
        r("arm.max-speed-mm-s", self.max_speed_mm_s, 1.0, 10_000.0)?;
        r(
            "arm.max-angular-speed-deg-s",
            self.max_angular_speed_deg_s,
            1.0,
            3600.0,
        )?;
        r("arm.max-opening-mm", self.max_opening_mm, 1.0, 500.0)?;
        r("arm.grasp-slip-mm", self.grasp_slip_mm, 0.0, 100.0)?;
        r("arm.grasp-slip-deg", self.grasp_slip_deg, 0.0, 90.0)?;
        for i in 0..3 {
            r(
                "arm.workspace-min-mm",
                self.workspace_min_mm[i],
                -10_000.0,
                self.workspace_max_mm[i],
            )?;
            r(
                "arm.home-mm",
                self.home_mm[i],
                self.workspace_min_mm[i],
                self.workspace_max_mm[i],
            )?;
        }
        Ok(())
    }

    /// The home pose: at `home-mm`, tool z pointing down (−z of the base).
    pub fn home(&self) -> Isometry3<f64> {
        Isometry3::from_parts(
            Translation3::from(Vector3::from(self.home_mm) * 1e-3),
            UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI),
        )
    }
}

/// A kinematic Cartesian arm: it moves exactly along the accepted trajectory (linear in
/// position, spherical-linear in orientation, linear in gripper width between waypoints). It holds
/// the simulated scene, so pick outcomes can be decided against the true geometry.
pub struct SimArm {
    cfg: SimArmConfig,
    state: ArmState,
    trajectory: Vec<TimedPose>,
    start: TimedPose,
    t_s: f64,
    scene: Option<SimScene>,
}

impl SimArm {
    /// A simulated arm at its home pose, fingers open. `cfg` must have passed validation.
    pub fn new(cfg: SimArmConfig, scene: Option<SimScene>) -> SimArm {
        let home = cfg.home();
        let open = cfg.max_opening_mm * 1e-3;
        SimArm {
            state: ArmState {
                base_from_tool: home,
                gripper_width_m: open,
                moving: false,
                progress: 1.0,
                halted: false,
            },
            start: TimedPose {
                t_s: 0.0,
                base_from_tool: home,
                gripper_width_m: open,
            },
            cfg,
            trajectory: Vec::new(),
            t_s: 0.0,
            scene,
        }
    }

    /// The true scene the arm works in.
    pub fn scene(&self) -> Option<&SimScene> {
        self.scene.as_ref()
    }

    /// The true scene, to change it (a pick removes a part, randomize re-piles).
    pub fn scene_mut(&mut self) -> Option<&mut SimScene> {
        self.scene.as_mut()
    }

    fn check(&self, traj: &[TimedPose]) -> Result<(), ArmCommandError> {
        if traj.is_empty() {
            return Err(ArmCommandError::Empty);
        }
        let lo = Vector3::from(self.cfg.workspace_min_mm) * 1e-3;
        let hi = Vector3::from(self.cfg.workspace_max_mm) * 1e-3;
        let vmax = self.cfg.max_speed_mm_s * 1e-3;
        let wmax = self.cfg.max_angular_speed_deg_s.to_radians();
        let mut prev = TimedPose {
            t_s: 0.0,
            ..self.start_pose()
        };
        for (index, w) in traj.iter().enumerate() {
            let iso = &w.base_from_tool;
            let finite = w.t_s.is_finite()
                && w.gripper_width_m.is_finite()
                && iso.translation.vector.iter().all(|v| v.is_finite())
                && iso.rotation.coords.iter().all(|v| v.is_finite());
            if !finite {
                return Err(ArmCommandError::NotFinite { index });
            }
            let dt = w.t_s - prev.t_s;
            if w.t_s < 0.0 || (index > 0 && dt <= 0.0) {
                return Err(ArmCommandError::TimeOrder { index, t_s: w.t_s });
            }
            let p = iso.translation.vector;
            if (0..3).any(|i| p[i] < lo[i] || p[i] > hi[i]) {
                return Err(ArmCommandError::Unreachable {
                    index,
                    x: p.x,
                    y: p.y,
                    z: p.z,
                });
            }
            let max_open = self.cfg.max_opening_mm * 1e-3;
            if w.gripper_width_m < 0.0 || w.gripper_width_m > max_open + 1e-9 {
                return Err(ArmCommandError::Gripper {
                    index,
                    width_mm: w.gripper_width_m * 1e3,
                    max_mm: self.cfg.max_opening_mm,
                });
            }
            let dist = (p - prev.base_from_tool.translation.vector).norm();
            let ang = prev.base_from_tool.rotation.angle_to(&iso.rotation);
            // Allow 1 µm / 1 µrad of round-off for a waypoint that repeats the current pose.
            let (v, om) = if dt > 0.0 {
                (dist / dt, ang / dt)
            } else if dist < 1e-6 && ang < 1e-6 {
                (0.0, 0.0)
            } else {
                (f64::INFINITY, f64::INFINITY)
            };
            if v > vmax * (1.0 + 1e-9) {
                return Err(ArmCommandError::TooFast {
                    index,
                    needed: v * 1e3,
                    limit: vmax * 1e3,
                    unit: "mm/s",
                });
            }
            if om > wmax * (1.0 + 1e-9) {
                return Err(ArmCommandError::TooFast {
                    index,
                    needed: om.to_degrees(),
                    limit: wmax.to_degrees(),
                    unit: "deg/s",
                });
            }
            prev = *w;
        }
        Ok(())
    }

    fn start_pose(&self) -> TimedPose {
        TimedPose {
            t_s: 0.0,
            base_from_tool: self.state.base_from_tool,
            gripper_width_m: self.state.gripper_width_m,
        }
    }

    fn sample(&self, t: f64) -> (Isometry3<f64>, f64) {
        let mut a = self.start;
        for b in &self.trajectory {
            if t <= b.t_s {
                let s = if b.t_s > a.t_s {
                    ((t - a.t_s) / (b.t_s - a.t_s)).clamp(0.0, 1.0)
                } else {
                    1.0
                };
                let p = a
                    .base_from_tool
                    .translation
                    .vector
                    .lerp(&b.base_from_tool.translation.vector, s);
                let q = a
                    .base_from_tool
                    .rotation
                    .slerp(&b.base_from_tool.rotation, s);
                let g = a.gripper_width_m + (b.gripper_width_m - a.gripper_width_m) * s;
                return (Isometry3::from_parts(Translation3::from(p), q), g);
            }
            a = *b;
        }
        (a.base_from_tool, a.gripper_width_m)
    }
}

impl Arm for SimArm {
    fn state(&self) -> ArmState {
        self.state
    }

    fn load_trajectory(&mut self, trajectory: &[TimedPose]) -> Result<(), ArmCommandError> {
        if self.state.moving {
            return Err(ArmCommandError::Busy);
        }
        self.check(trajectory)?;
        self.start = self.start_pose();
        self.trajectory = trajectory.to_vec();
        self.t_s = 0.0;
        self.state.moving = true;
        self.state.halted = false;
        self.state.progress = 0.0;
        Ok(())
    }

    fn advance(&mut self, dt_s: f64) -> ArmState {
        if !self.state.moving || dt_s.is_nan() || dt_s <= 0.0 {
            return self.state;
        }
        let end = self.trajectory.last().map_or(0.0, |w| w.t_s);
        self.t_s = (self.t_s + dt_s).min(end);
        let (pose, g) = self.sample(self.t_s);
        self.state.base_from_tool = pose;
        self.state.gripper_width_m = g;
        self.state.progress = if end > 0.0 { self.t_s / end } else { 1.0 };
        if self.t_s >= end {
            self.state.moving = false;
            self.state.progress = 1.0;
        }
        self.state
    }

    fn halt(&mut self) {
        self.trajectory.clear();
        self.state.moving = false;
        self.state.halted = true;
    }
}
