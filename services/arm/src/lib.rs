//! The arm stage (§6): executes plans the supervisor released, through `hw::Arm`, at a fixed
//! control rate; transports the part to its destination, drops it off and fine-positions it with
//! one of the five strategies of §6.2; re-piles the bin on request (randomize-bin).
//!
//! - [`trajectory`]: timed tool paths with coarse and fine motion parameters.
//! - [`control`]: the fixed-rate loop with measured period, jitter and overruns.
//! - [`finepos`]: the strategies' motions and their characterisation (Fig. 31, Figs. 26–27);
//!   the table they make and the choice from it are `domain::finepos`, the pick the world judges
//!   is `domain::pick`.
//! - [`job`]: turns an arm command into a path and what the world will look like after it.
//! - [`stage`]: the process: commands and plans in, status and outcomes out.
//!
//! Everything but [`stage`] works in-process without shared memory.

pub mod control;
pub mod finepos;
pub mod job;
pub mod stage;
pub mod trajectory;

pub use trajectory::MotionParams;

/// Motion parameters of a cell's config.
pub fn motion_for(cfg: &runtime::config::CellConfig) -> MotionParams {
    let runtime::config::ArmSection::Sim(a) = &cfg.arm;
    let m = &cfg.motion;
    MotionParams {
        coarse_speed_m_s: m.coarse_speed_mm_s * 1e-3,
        fine_speed_m_s: m.fine_speed_mm_s * 1e-3,
        angular_speed_rad_s: a.max_angular_speed_deg_s.to_radians(),
        gripper_speed_m_s: m.gripper_speed_mm_s * 1e-3,
        fine_distance_m: m.fine_distance_mm * 1e-3,
    }
}
