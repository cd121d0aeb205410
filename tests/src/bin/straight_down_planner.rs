//! A second planner, trivially simple, to show (and test) that any process implementing the
//! cycle-stage skeleton (`runtime::stage::CycleStage`) can stand in for pickcell's planner through
//! `[stages] planner = { command = [...] }`: for every trusted verdict it plans a straight-down
//! approach to the detection's origin, without grasp synthesis, collision checks or Monte Carlo
//! (`trials = 0`, `p_fail` NaN: it claims nothing about success). A refused verdict gets "no
//! plan".
//!
//! `straight_down_planner [--delay-ms N] [--beside-mm D] --cell NAME [--config FILE]
//! [--generation G]` (the supervisor appends the cell, config and generation arguments).
//! `--delay-ms` makes it a planner that takes N ms per plan (a swap test's planner that misses the
//! budget); `--beside-mm` one that grasps D mm beside the part along the base's Y axis (plans in
//! budget whose picks close on nothing: a swap test's planner the ground truth must refuse).
#![allow(clippy::unwrap_used, clippy::expect_used)]

use core::time::Duration;
use runtime::stage::{CycleStage, Frame};
use shared_types::catalogue::{self, ServiceSpec};
use shared_types::{Plan, StageStamp, Verdict, Waypoint, phase, reason, stage, verdict};

fn arg(args: &[String], name: &str) -> Option<String> {
    args.iter()
        .position(|a| a == name)
        .and_then(|i| args.get(i + 1).cloned())
}

struct StraightDown {
    generation: u64,
    delay: Duration,
    beside_m: f64,
}

impl StraightDown {
    fn plan(&self, v: &Verdict, start_ns: u64, why: u32) -> Plan {
        Plan {
            stamp: StageStamp {
                cycle_id: v.stamp.cycle_id,
                capture_ns: v.stamp.capture_ns,
                start_ns,
                end_ns: runtime::monotonic_ns(),
            },
            part: v.part,
            planner_id: std::process::id(),
            reason: why,
            generation: self.generation,
            p_fail: f64::NAN,
            sigma_position_m: v.sigma_position_m,
            sigma_rotation_rad: v.sigma_rotation_rad,
            base_from_part: v.detection.base_from_part,
            ..Default::default()
        }
    }
}

impl CycleStage for StraightDown {
    type In = Verdict;
    type Out = Plan;
    type Part = ();
    type Side = Verdict;
    type Kept = ();
    const KIND: u32 = stage::PLANNER;
    const NAME: &'static str = "planner";

    fn input(&self) -> &'static ServiceSpec {
        &catalogue::VERDICTS
    }

    fn output(&self) -> &'static ServiceSpec {
        &catalogue::PLANS
    }

    fn budget_ns(&self) -> u64 {
        10_000_000_000
    }

    fn prepare(&mut self, _part: &str) -> Result<(), String> {
        Ok(())
    }

    fn answer(
        &mut self,
        v: &Verdict,
        _side: Option<&Verdict>,
        _frame: Option<Frame<'_, ()>>,
        _part: &mut (),
        start_ns: u64,
    ) -> Plan {
        std::thread::sleep(self.delay);
        if v.verdict != verdict::ACCEPT {
            return self.plan(v, start_ns, reason::NO_PLAN);
        }
        let mut p = self.plan(v, start_ns, reason::NONE);
        // Tool z down over the part's origin: 100 mm above, at it, 100 mm above again.
        let o = &v.detection.base_from_part;
        let at = |dz: f64, t_s: f64, ph: u32| {
            let mut m = [
                1.0, 0.0, 0.0, o[3], 0.0, -1.0, 0.0, o[7], 0.0, 0.0, -1.0, o[11], 0.0, 0.0, 0.0,
                1.0,
            ];
            m[11] += dz;
            m[7] += self.beside_m;
            Waypoint {
                base_from_tool: m,
                t_s,
                gripper_width_m: 0.085,
                phase: ph,
                reserved: 0,
            }
        };
        p.waypoints[0] = at(0.1, 0.0, phase::APPROACH);
        p.waypoints[1] = at(0.0, 1.0, phase::GRASP);
        p.waypoints[2] = at(0.1, 2.0, phase::EXTRACTION);
        p.waypoint_count = 3;
        tracing::info!(cycle_id = v.stamp.cycle_id, "straight-down plan");
        p
    }

    fn refuse(&mut self, v: &Verdict, _why: Option<&str>, start_ns: u64) -> Plan {
        self.plan(v, start_ns, reason::SHED_STALE)
    }
}

fn main() {
    runtime::init_tracing(false);
    let args: Vec<String> = std::env::args().collect();
    let cell = runtime::Cell::new(&arg(&args, "--cell").expect("--cell")).unwrap();
    let generation = arg(&args, "--generation").map_or(1, |g| g.parse().unwrap());
    let delay = Duration::from_millis(arg(&args, "--delay-ms").map_or(0, |d| d.parse().unwrap()));
    let beside_m = arg(&args, "--beside-mm").map_or(0.0, |d| d.parse::<f64>().unwrap() * 1e-3);
    let mut st = StraightDown {
        generation,
        delay,
        beside_m,
    };
    runtime::stage::run(&mut st, &cell, Duration::from_millis(100)).unwrap();
}
