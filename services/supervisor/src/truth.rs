//! The simulator's ground truth for a plan the cell will not execute: would it have singulated
//! its part in the true scene? A planner in shadow (hot-swap) has its plans judged this way where
//! the camera is simulated, so a new planner that keeps its deadline but plans picks that fail is
//! not made active. The judgement is the simulated arm's own (`domain::pick::simulate_pick`, no
//! randomness), so a shadow plan is held to exactly what the arm would have done with it.
//!
//! The scene is taken when the cycle's verdict arrives (the frame the plan is for): in order mode
//! the arm may finish a pick and change the world before a slow shadow plan comes in, and the
//! plan must be judged on the bin it saw.

use domain::gripper::Gripper;
use hw::part::PartModel;
use hw::scene::{BinConfig, SimScene};
use hw::world::SharedWorld;
use shared_types::{Plan, outcome, reason};
use std::collections::BTreeMap;
use std::sync::Arc;

/// Where the true scene comes from.
#[derive(Debug, Clone)]
pub enum TruthScene {
    /// The shared world file the simulated arm keeps (order mode): reread when its version moves.
    World {
        /// The world file.
        world: SharedWorld,
        /// The bin the world's parts lie in.
        bin: BinConfig,
        /// The part models the world names.
        models: Vec<Arc<PartModel>>,
    },
    /// One scene for the whole run (stream mode: the simulated camera renders the config's bin).
    Fixed(Arc<SimScene>),
}

/// The judgement of one plan.
#[derive(Debug, Clone, PartialEq)]
pub enum Judged {
    /// The plan singulates a part of its type in the true scene.
    Singulates,
    /// It does not: why (the simulated arm's reason).
    Fails(String),
}

/// Judges plans against the true scene, with the scenes of cycles awaiting a plan kept.
#[derive(Debug, Clone)]
pub struct PlanTruth {
    source: TruthScene,
    gripper: Gripper,
    /// The scene last read from the world file, with its version.
    current: Option<(u64, Arc<SimScene>)>,
    /// The scene of each cycle whose plan is awaited.
    by_cycle: BTreeMap<u64, Arc<SimScene>>,
}

/// Cycles whose scene is kept at most (a shadow owes plans for a few cycles at a time).
const KEPT: usize = 64;

impl PlanTruth {
    /// Truth from `source`, for plans executed by `gripper`.
    pub fn new(source: TruthScene, gripper: Gripper) -> PlanTruth {
        PlanTruth {
            source,
            gripper,
            current: None,
            by_cycle: BTreeMap::new(),
        }
    }

    /// The true scene now; `Err` says why there is none (a world file that cannot be read).
    fn scene_now(&mut self) -> Result<Arc<SimScene>, String> {
        match &self.source {
            TruthScene::Fixed(s) => Ok(s.clone()),
            TruthScene::World { world, bin, models } => {
                let state = world
                    .read()
                    .map_err(|e| e.to_string())?
                    .ok_or_else(|| format!("no simulated world at {}", world.path().display()))?;
                if let Some((v, s)) = &self.current
                    && *v == state.version
                {
                    return Ok(s.clone());
                }
                let s = Arc::new(
                    state
                        .scene(bin, models.clone(), world.path())
                        .map_err(|e| e.to_string())?,
                );
                self.current = Some((state.version, s.clone()));
                Ok(s)
            }
        }
    }

    /// Keeps the true scene of cycle `cycle_id` (its verdict arrived: a plan for it is awaited).
    /// `Err`: no scene could be read; the cycle's plan will not be judged.
    pub fn keep(&mut self, cycle_id: u64) -> Result<(), String> {
        let s = self.scene_now()?;
        self.by_cycle.insert(cycle_id, s);
        while self.by_cycle.len() > KEPT {
            self.by_cycle.pop_first();
        }
        Ok(())
    }

    /// Judges `plan` on the scene kept for its cycle; `None` when no scene was kept for it or
    /// the plan claims no pick ("no plan", skipped as stale). Either way the kept scene is
    /// released: the cycle has had its answer.
    pub fn judge(&mut self, plan: &Plan) -> Option<Judged> {
        let scene = self.by_cycle.remove(&plan.stamp.cycle_id)?;
        (plan.reason == reason::NONE).then(|| judge_on(&scene, &self.gripper, plan))
    }
}

/// What the simulated arm would do with `plan` in `scene`.
pub fn judge_on(scene: &SimScene, gripper: &Gripper, plan: &Plan) -> Judged {
    let steps = match domain::pick::plan_steps(plan, gripper) {
        Ok((s, _)) => s,
        Err(why) => return Judged::Fails(why),
    };
    let t = domain::pick::simulate_pick(scene, gripper, &steps, plan.part.as_str());
    if t.outcome == outcome::SUCCESS {
        Judged::Singulates
    } else {
        Judged::Fails(t.why.to_string())
    }
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use hw::geom::row_major_from_iso;
    use hw::world::WorldState;
    use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
    use shared_types::{Name32, Waypoint, phase};

    fn block() -> Arc<PartModel> {
        let dir = std::path::Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
        Arc::new(PartModel::load(&dir, "calibration-block").unwrap())
    }

    /// One calibration block (80 × 60 × 40 mm) flat at the bin centre, its 60 mm side along x.
    fn one_block() -> SimScene {
        SimScene::lone(block(), std::f64::consts::FRAC_PI_2).unwrap()
    }

    /// A straight-down pick of a calibration block over (x, 0) for cycle `id`: open 80 mm from
    /// 200 mm down to 20 mm, close to 60 mm, lift 180 mm.
    fn pick(id: u64, x: f64) -> Plan {
        let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
        let at = |z: f64, w: f64, ph: u32| Waypoint {
            base_from_tool: row_major_from_iso(&Isometry3::from_parts(
                Translation3::new(x, 0.0, z),
                down,
            )),
            t_s: 0.0,
            gripper_width_m: w,
            phase: ph,
            reserved: 0,
        };
        let mut p = Plan {
            part: Name32::new("calibration-block"),
            ..Default::default()
        };
        p.stamp.cycle_id = id;
        let mut k = 0;
        for i in 0..=8 {
            p.waypoints[k] = at(0.2 - 0.18 * i as f64 / 8.0, 0.08, phase::APPROACH);
            k += 1;
        }
        p.waypoints[k] = at(0.02, 0.06, phase::GRASP);
        k += 1;
        for i in 1..=6 {
            p.waypoints[k] = at(0.02 + 0.18 * i as f64 / 6.0, 0.06, phase::EXTRACTION);
            k += 1;
        }
        p.waypoint_count = k as u32;
        p
    }

    #[test]
    fn a_plan_is_judged_on_the_bin_its_verdict_saw_not_the_bin_after_the_next_pick() {
        let dir = tempfile::tempdir().unwrap();
        let world = SharedWorld::new(dir.path().join("w-world.json"));
        let scene = one_block();
        let mut state = WorldState::of_scene(&scene);
        state.version = 1;
        world.write(&state).unwrap();
        let mut t = PlanTruth::new(
            TruthScene::World {
                world: world.clone(),
                bin: BinConfig::default(),
                models: vec![block()],
            },
            Gripper::default(),
        );
        // Nothing kept for a cycle: nothing to say.
        assert_eq!(t.judge(&pick(9, 0.0)), None);
        t.keep(1).unwrap();
        // The block is picked (the world empties) before the plan of cycle 1 comes in.
        state.parts.clear();
        state.version = 2;
        world.write(&state).unwrap();
        t.keep(2).unwrap();
        assert_eq!(t.judge(&pick(1, 0.0)), Some(Judged::Singulates));
        // Judged once: the kept scene is released.
        assert_eq!(t.judge(&pick(1, 0.0)), None);
        assert!(matches!(t.judge(&pick(2, 0.0)), Some(Judged::Fails(_))));
    }

    #[test]
    fn picks_beside_the_part_or_without_a_grasp_fail_with_the_reason() {
        let mut t = PlanTruth::new(TruthScene::Fixed(Arc::new(one_block())), Gripper::default());
        for id in 1..=3 {
            t.keep(id).unwrap();
        }
        assert_eq!(t.judge(&pick(1, 0.0)), Some(Judged::Singulates));
        assert_eq!(
            t.judge(&pick(2, 0.12)),
            Some(Judged::Fails("the fingers closed on nothing".into()))
        );
        // "No plan" claims no pick: not judged, and its cycle's scene is released.
        t.keep(4).unwrap();
        let mut none = pick(4, 0.0);
        none.reason = shared_types::reason::NO_PLAN;
        assert_eq!(t.judge(&none), None);
        assert_eq!(t.by_cycle.len(), 1);
        let mut p = pick(3, 0.0);
        p.waypoints[9].phase = phase::APPROACH;
        assert_eq!(
            t.judge(&p),
            Some(Judged::Fails("the plan has no grasp waypoint".into()))
        );
    }

    #[test]
    fn a_missing_or_damaged_world_file_is_said_not_judged() {
        let dir = tempfile::tempdir().unwrap();
        let path = dir.path().join("w-world.json");
        let mut t = PlanTruth::new(
            TruthScene::World {
                world: SharedWorld::new(&path),
                bin: BinConfig::default(),
                models: vec![block()],
            },
            Gripper::default(),
        );
        let e = t.keep(1).unwrap_err();
        assert!(e.contains("no simulated world"), "{e}");
        std::fs::write(&path, "{ not json").unwrap();
        assert!(t.keep(1).is_err());
        assert_eq!(t.judge(&pick(1, 0.0)), None);
    }
}
