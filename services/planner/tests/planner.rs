//! The planner against known geometry: grasps on a block, plans that drive into a wall or into
//! the part, a part off the pads, determinism across thread counts, degenerate inputs.
#![allow(clippy::unwrap_used, clippy::expect_used)]

use domain::model::Model;
use hw::part::PartModel;
use nalgebra::{Isometry3, Point3, Translation3, Vector3};
use planner::*;
use shared_types::PointXyz;
use std::path::Path;

fn block() -> Model {
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
    Model::new(&PartModel::load(&dir, "calibration-block").unwrap(), 0.002).unwrap()
}

/// A floor of points at z = 0 over ±0.2 m, every 2 mm, optionally with a wall.
fn floor(wall_x: Option<f64>) -> Vec<PointXyz> {
    let mut v = Vec::new();
    for i in -100..=100 {
        for j in -100..=100 {
            v.push(PointXyz {
                x: i as f32 * 0.002,
                y: j as f32 * 0.002,
                z: 0.0,
            });
        }
    }
    if let Some(x) = wall_x {
        for j in -100..=100 {
            for k in 0..150 {
                v.push(PointXyz {
                    x: x as f32,
                    y: j as f32 * 0.002,
                    z: k as f32 * 0.002,
                });
            }
        }
    }
    v
}

/// The block resting on the floor at the origin (its z half-height above it).
fn resting(m: &Model) -> Isometry3<f64> {
    let zmin = m.vertices.iter().map(|v| v.z).fold(f64::INFINITY, f64::min);
    Isometry3::from_parts(
        Translation3::new(0.0, 0.0, -zmin + 0.0005),
        Default::default(),
    )
}

fn est(pose: Isometry3<f64>, sp: f64, sr: f64) -> Estimate {
    Estimate {
        base_from_part: pose,
        sigma_position_m: sp,
        sigma_rotation_rad: sr,
    }
}

fn setup() -> (Model, Vec<Grasp>, Gripper, Isometry3<f64>) {
    let m = block();
    let g = Gripper::default();
    let grasps = synthesize(&m, &g, &SynthesisParams::default());
    let pose = resting(&m);
    (m, grasps, g, pose)
}

/// An 80 × 50 × 8 mm generated plate with a hole, its grasps, the gripper, and its pose lying on
/// the floor.
fn plate_setup() -> (Model, Vec<Grasp>, Gripper, Isometry3<f64>) {
    let dir = tempfile::tempdir().unwrap();
    let part = hw::partgen::GeneratedPart {
        name: "test-plate".into(),
        family: hw::partgen::Family::HolePlate,
        mesh: hw::partgen::hole_plate(80.0, 50.0, 8.0, [25.0, 12.0], [15.0, 0.0]),
        description: "an 80 × 50 × 8 mm plate with a hole".into(),
    };
    hw::partgen::write(dir.path(), &part).unwrap();
    let m = Model::new(&PartModel::load(dir.path(), "test-plate").unwrap(), 0.002).unwrap();
    let g = Gripper::default();
    let grasps = synthesize(&m, &g, &SynthesisParams::default());
    let pose = resting(&m);
    (m, grasps, g, pose)
}

#[test]
fn a_block_has_high_quality_grasps_across_parallel_faces() {
    let (m, grasps, g, _) = setup();
    assert!(!grasps.is_empty());
    let best = grasps[0];
    assert!(best.quality >= 0.9, "best quality {}", best.quality);
    // Across two parallel faces: the width is one of the block's dimensions.
    let ext: Vec<f64> = (0..3)
        .map(|k| {
            let (lo, hi) = m
                .vertices
                .iter()
                .fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), v| {
                    (a.min(v[k]), b.max(v[k]))
                });
            hi - lo
        })
        .collect();
    assert!(
        ext.iter().any(|e| (e - best.width_m).abs() < 1e-3),
        "width {} vs {ext:?}",
        best.width_m
    );
    assert!(grasps.iter().all(|x| x.width_m <= g.max_opening_m));
}

#[test]
fn a_clear_bin_gives_p_fail_zero_and_a_wall_in_the_way_gives_one() {
    let (m, grasps, g, pose) = setup();
    let prm = PlannerParams {
        trials: 40,
        ..Default::default()
    };
    let clear = PlanScene::new(&floor(None), &m, &pose, 0.002, 0.002);
    let out = plan_pick(
        &m,
        &grasps,
        &g,
        &clear,
        &est(pose, 0.0005, 0.005),
        &prm,
        None,
    );
    let (_, e) = out.best.as_ref().expect(&out.explanation);
    assert_eq!(e.p_fail, 0.0, "{}", out.explanation);
    assert!(out.released);
    // A wall through the part's site: every approach meets it.
    let wall = PlanScene::new(&floor(Some(0.0)), &m, &pose, 0.002, 0.002);
    let cands = candidate_plans(&grasps, &g, &pose, &prm);
    for (k, c) in cands.iter().enumerate() {
        let e = evaluate(c, &wall, &m, &g, &est(pose, 0.0005, 0.005), &prm, k as u64);
        assert_eq!(e.p_fail, 1.0);
    }
    let out = plan_pick(
        &m,
        &grasps,
        &g,
        &wall,
        &est(pose, 0.0005, 0.005),
        &prm,
        None,
    );
    assert!(!out.released && !out.explanation.is_empty());
}

/// The least clearance of any gripper box at any waypoint of `plan` to `judge`.
fn least_clearance(plan: &CandidatePlan, g: &Gripper, judge: &PlanScene) -> f64 {
    plan.waypoints
        .iter()
        .flat_map(|w| {
            g.boxes(w.opening_m)
                .map(|b| judge.box_clearance(&b, &w.base_from_tool, 1.0))
        })
        .fold(f64::INFINITY, f64::min)
}

#[test]
fn the_bins_floor_and_walls_count_where_the_camera_does_not_see_them() {
    let (m, grasps, g, resting_pose) = setup();
    let prm = PlannerParams {
        trials: 20,
        ..Default::default()
    };
    let bin = hw::scene::BinConfig::default();
    // The block resting against the inner wall at +x; the camera saw nothing of the bin (the
    // floor in the block's shadow, the wall edge-on): no points at all.
    let half_x = m.vertices.iter().map(|v| v.x).fold(0.0f64, f64::max);
    let pose = Isometry3::from_parts(
        Translation3::new(
            bin.inner_length_mm * 5e-4 - half_x - 0.0005,
            0.0,
            resting_pose.translation.z,
        ),
        Default::default(),
    );
    let judge = PlanScene::new(&[], &m, &pose, 0.002, 0.002).with_bin(&bin);
    // A box 2 mm over the floor, far from the walls: 2 mm from the bin, unseen or not.
    let tip = g.boxes(0.05)[0];
    let over_floor =
        Isometry3::translation(0.0, 0.1, 0.002 + tip.half.z) * tip.tool_from_box.inverse();
    let c = judge.box_clearance(&tip, &over_floor, 1.0);
    assert!((c - 0.002).abs() < 2e-4, "clearance to the floor {c}");
    // The carried part meets the walls, not the floor it was lifted off.
    let inner_y = bin.inner_width_mm * 5e-4;
    assert!((judge.nearest(&Point3::new(0.0, inner_y - 0.001, 0.05)) - 0.001).abs() < 1e-9);
    assert!(judge.nearest(&Point3::new(0.0, 0.0, 0.001)) > 0.1);
    let blind = PlanScene::new(&[], &m, &pose, 0.002, 0.002);
    assert!(blind.box_clearance(&tip, &over_floor, 1.0) >= 1.0);
    // Without the bin some candidate puts a finger into the wall; with it none is released.
    let cands = candidate_plans(&grasps, &g, &pose, &prm);
    assert!(
        cands
            .iter()
            .any(|c| least_clearance(c, &g, &judge) < prm.clearance_m),
        "no candidate meets the wall: the test shows nothing"
    );
    let e = est(pose, 0.0005, 0.005);
    let out = plan_pick(&m, &grasps, &g, &judge, &e, &prm, None);
    let (plan, _) = out.best.as_ref().expect(&out.explanation);
    assert!(out.released, "{}", out.explanation);
    let c = least_clearance(plan, &g, &judge);
    assert!(c >= prm.clearance_m, "released plan {c} m from the bin");
}

#[test]
fn phase_rules_catch_the_part_under_a_finger_and_the_part_off_the_pads() {
    let (m, grasps, g, pose) = setup();
    let prm = PlannerParams {
        trials: 10,
        candidates: 1,
        ..Default::default()
    };
    let scene = PlanScene::new(&[], &m, &pose, 0.002, 0.002);
    let plan = candidate_plans(&grasps, &g, &pose, &prm).remove(0);
    let e = evaluate(&plan, &scene, &m, &g, &est(pose, 0.0, 0.0), &prm, 0);
    assert_eq!(e.p_fail, 0.0);
    let x = plan.base_from_grasp.rotation * Vector3::x();
    let y = plan.base_from_grasp.rotation * Vector3::y();
    // The true part 12 mm along the closing axis: a finger comes down on it (approach rule).
    let shifted = Isometry3::from_parts(
        Translation3::from(pose.translation.vector + x * (plan.open_m / 2.0 + 0.002)),
        pose.rotation,
    );
    let e = evaluate(&plan, &scene, &m, &g, &est(shifted, 0.0, 0.0), &prm, 0);
    assert_eq!(e.failures[0], prm.trials, "{:?}", e.failures);
    // 15 mm across the pads (they are 20 mm wide): no collision on the way down, but the
    // contacts are off the pads (grasp rule).
    let across = Isometry3::from_parts(
        Translation3::from(pose.translation.vector + y * 0.015),
        pose.rotation,
    );
    let e = evaluate(&plan, &scene, &m, &g, &est(across, 0.0, 0.0), &prm, 0);
    assert_eq!(e.failures[1], prm.trials, "{:?}", e.failures);
}

#[test]
fn a_seed_fixes_the_result_whatever_the_thread_count() {
    let (m, grasps, g, pose) = setup();
    let scene = PlanScene::new(&floor(Some(0.06)), &m, &pose, 0.002, 0.002);
    let e = est(pose, 0.004, 0.05);
    let run = |threads| {
        let prm = PlannerParams {
            trials: 60,
            threads,
            ..Default::default()
        };
        let out = plan_pick(&m, &grasps, &g, &scene, &e, &prm, None);
        let (p, ev) = out.best.unwrap();
        (
            ev.p_fail,
            ev.failures,
            p.waypoints.len(),
            out.plans_evaluated,
        )
    };
    let one = run(1);
    assert_eq!(one, run(2));
    assert_eq!(one, run(3));
    assert!(
        one.0 > 0.0 && one.0 < 1.0,
        "σ should make some but not all trials fail: {one:?}"
    );
}

#[test]
fn degenerate_inputs_give_clear_verdicts() {
    let (m, grasps, g, pose) = setup();
    let prm = PlannerParams {
        trials: 20,
        ..Default::default()
    };
    let scene = PlanScene::new(&floor(None), &m, &pose, 0.002, 0.002);
    // σ = 0: every trial is the estimate, so P_f is 0 or 1.
    let out = plan_pick(&m, &grasps, &g, &scene, &est(pose, 0.0, 0.0), &prm, None);
    let p = out.best.as_ref().unwrap().1.p_fail;
    assert!(p == 0.0 || p == 1.0);
    // Huge σ: nothing reaches τ_s; the explanation says so.
    let out = plan_pick(&m, &grasps, &g, &scene, &est(pose, 0.5, 3.0), &prm, None);
    assert!(!out.released);
    assert!(out.explanation.contains("trials"), "{}", out.explanation);
    // Non-finite σ is refused before planning.
    let out = plan_pick(
        &m,
        &grasps,
        &g,
        &scene,
        &est(pose, f64::NAN, 0.0),
        &prm,
        None,
    );
    assert!(out.best.is_none() && out.explanation.contains("uncertainty"));
    // An empty bin cloud still plans (nothing to collide with but the part).
    let empty = PlanScene::new(&[], &m, &pose, 0.002, 0.002);
    assert!(empty.is_empty());
    let out = plan_pick(
        &m,
        &grasps,
        &g,
        &empty,
        &est(pose, 0.0005, 0.005),
        &prm,
        None,
    );
    assert!(out.released, "{}", out.explanation);
    // Ungraspable: the block scaled 3× is wider than the gripper opens in every direction.
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
    let mut big = PartModel::load(&dir, "calibration-block").unwrap();
    for v in &mut big.mesh.vertices {
        v.coords *= 3.0;
    }
    let bm = Model::new(&big, 0.004).unwrap();
    let bg = synthesize(&bm, &g, &SynthesisParams::default());
    assert!(bg.is_empty());
    let out = plan_pick(
        &bm,
        &bg,
        &g,
        &scene,
        &est(resting(&bm), 0.0005, 0.005),
        &prm,
        None,
    );
    assert!(
        out.best.is_none() && out.explanation.contains("no reachable grasp"),
        "{}",
        out.explanation
    );
    // An expired deadline returns at once, saying so.
    let past = std::time::Instant::now() - std::time::Duration::from_millis(1);
    let out = plan_pick(
        &m,
        &grasps,
        &g,
        &scene,
        &est(pose, 0.0005, 0.005),
        &prm,
        Some(past),
    );
    assert!(out.truncated && out.best.is_none(), "{out:?}");
    let _ = Point3::<f64>::origin();
}

#[test]
fn the_ground_truth_check_follows_the_true_scene_not_the_estimate() {
    let (_, grasps, g, pose) = setup();
    let dir = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
    let part = std::sync::Arc::new(PartModel::load(&dir, "calibration-block").unwrap());
    let world = hw::scene::SimScene::from_parts(
        &hw::scene::BinConfig::default(),
        vec![part],
        vec![hw::scene::PlacedPart {
            model: 0,
            base_from_part: pose,
        }],
    )
    .unwrap();
    let prm = PlannerParams {
        candidates: 1,
        ..Default::default()
    };
    // Planned at the true pose: it singulates.
    let plan = candidate_plans(&grasps, &g, &pose, &prm).remove(0);
    let t = planner::truth::execute_in_truth(&world, 0, &plan, &g, prm.clearance_m);
    assert!(t.success, "{t:?}");
    // Planned for an estimate 15 mm off across the pads: the true part is not between them.
    let y = plan.base_from_grasp.rotation * Vector3::y();
    let wrong = Isometry3::from_parts(
        Translation3::from(pose.translation.vector - y * 0.015),
        pose.rotation,
    );
    let plan = candidate_plans(&grasps, &g, &wrong, &prm).remove(0);
    let t = planner::truth::execute_in_truth(&world, 0, &plan, &g, prm.clearance_m);
    assert!(!t.success, "{t:?}");
}

#[test]
fn extraction_rule_catches_the_carried_part_under_an_overhang_the_gripper_clears() {
    let (m, grasps, g, pose) = setup();
    let prm = PlannerParams {
        trials: 10,
        candidates: 24,
        ..Default::default()
    };
    // A top-down plan closing across the block's 60 mm side, so its 80 mm length lies along the
    // tool's y axis and reaches 40 mm each way, beyond the palm's 20 mm.
    let cands = candidate_plans(&grasps, &g, &pose, &prm);
    let plan = cands
        .into_iter()
        .find(|c| {
            (c.grasp.width_m - 0.06).abs() < 1e-3
                && (c.base_from_grasp.rotation * Vector3::z()).z < -0.999
        })
        .expect("a top-down grasp across the 60 mm side");
    let top = m
        .vertices
        .iter()
        .map(|v| (pose * v).z)
        .fold(f64::NEG_INFINITY, f64::max);
    // A bar above the block's +y end, 15 mm over its top: 26–34 mm from the grasp axis along
    // tool y, so the palm (±20 mm) passes it by 6 mm but the carried block (±40 mm) does not.
    let mut bar = Vec::new();
    for i in -10..=10 {
        for j in 0..=8 {
            let p =
                plan.base_from_grasp * Point3::new(i as f64 * 0.002, 0.026 + j as f64 * 0.001, 0.0);
            bar.push(PointXyz {
                x: p.x as f32,
                y: p.y as f32,
                z: (top + 0.015) as f32,
            });
        }
    }
    let scene = PlanScene::new(&bar, &m, &pose, 0.002, 0.001);
    let e = evaluate(&plan, &scene, &m, &g, &est(pose, 0.0, 0.0), &prm, 0);
    assert!(
        e.blocked_at.is_none(),
        "the gripper itself meets the bar: {:?}",
        e.bin_clearance_m
    );
    assert_eq!(e.failures[2], prm.trials, "{:?}", e.failures);
    // Without the bar the same plan lifts the block out.
    let clear = PlanScene::new(&[], &m, &pose, 0.002, 0.001);
    assert_eq!(
        evaluate(&plan, &clear, &m, &g, &est(pose, 0.0, 0.0), &prm, 0).p_fail,
        0.0
    );
}

#[test]
fn grasps_are_cached_per_part_and_rebuilt_when_the_gripper_changes() {
    let dir = std::env::temp_dir().join(format!("pickcell-grasp-test-{}", std::process::id()));
    std::fs::remove_dir_all(&dir).ok();
    let parts = Path::new(env!("CARGO_MANIFEST_DIR")).join("../../config/parts");
    let part = PartModel::load(&parts, "wedge").unwrap();
    let m = Model::new(&part, 0.002).unwrap();
    let g = Gripper::default();
    let prm = SynthesisParams::default();
    let (a, s1) = planner::cache::grasps_for(&part, &m, 0.002, &g, &prm, &dir);
    assert_eq!(s1, planner::cache::Source::Synthesised);
    let (b, s2) = planner::cache::grasps_for(&part, &m, 0.002, &g, &prm, &dir);
    assert_eq!(s2, planner::cache::Source::Cache);
    assert_eq!(a.len(), b.len());
    for (x, y) in a.iter().zip(&b) {
        assert!(
            (x.part_from_tool.translation.vector - y.part_from_tool.translation.vector).norm()
                < 1e-12
        );
        assert!(
            x.part_from_tool
                .rotation
                .angle_to(&y.part_from_tool.rotation)
                < 1e-9
        );
        assert_eq!(x.quality, y.quality);
    }
    // Another gripper: a different key, so the grasps are synthesised again.
    let wider = Gripper {
        max_opening_m: 0.06,
        ..g
    };
    let (_, s3) = planner::cache::grasps_for(&part, &m, 0.002, &wider, &prm, &dir);
    assert_eq!(s3, planner::cache::Source::Synthesised);
    // A damaged file is not trusted.
    std::fs::write(
        planner::cache::path(&dir, "wedge"),
        "pickcell-grasps 1 zz\n1 2 3\n",
    )
    .unwrap();
    let (_, s4) = planner::cache::grasps_for(&part, &m, 0.002, &g, &prm, &dir);
    assert_eq!(s4, planner::cache::Source::Synthesised);
    std::fs::remove_dir_all(&dir).ok();
}

#[test]
fn an_obstacle_straight_above_is_passed_with_a_tilted_approach() {
    let (m, grasps, g, pose) = setup();
    let top = m
        .vertices
        .iter()
        .map(|v| (pose * v).z)
        .fold(f64::NEG_INFINITY, f64::max);
    // A shelf 90 mm over the block's top, 60 mm wide across x and 160 mm along y: every
    // straight-down gripper over the block drives into it; one tilted in from +x or −x does not.
    let mut pts = floor(None);
    for i in -15..=15 {
        for j in -40..=40 {
            pts.push(PointXyz {
                x: i as f32 * 0.002,
                y: j as f32 * 0.002,
                z: (top + 0.09) as f32,
            });
        }
    }
    let scene = PlanScene::new(&pts, &m, &pose, 0.002, 0.002);
    let e = est(pose, 0.0005, 0.5f64.to_radians());
    let straight = PlannerParams {
        max_tilt_rad: 5f64.to_radians(),
        ..Default::default()
    };
    let out = plan_pick(&m, &grasps, &g, &scene, &e, &straight, None);
    assert!(
        !out.released,
        "a straight-down plan passed the shelf: {:?}",
        out.best.map(|b| b.1.failures)
    );
    let tilted = PlannerParams {
        max_tilt_rad: 50f64.to_radians(),
        ..Default::default()
    };
    let out = plan_pick(&m, &grasps, &g, &scene, &e, &tilted, None);
    assert!(out.released, "{}", out.explanation);
    let (plan, _) = out.best.unwrap();
    let down = plan.base_from_grasp.rotation * Vector3::z();
    let tilt = down.angle(&-Vector3::z()).to_degrees();
    assert!(tilt > 10.0, "released plan tilted only {tilt:.1}°");
    // Every trial on another stream (no sequential stop) agrees: the anytime release with its
    // confirmation did not let through a plan a full evaluation refuses.
    let full = PlannerParams {
        sequential: false,
        ..tilted
    };
    let again = evaluate(&plan, &scene, &m, &g, &e, &full, 7);
    assert!(1.0 - again.p_fail >= 0.97, "{:?}", again.failures);
}

#[test]
fn a_thin_plate_lying_on_the_floor_is_pinched_near_the_finger_tips() {
    // An 8 mm plate on the floor: with the pads centred on contacts at most 8 mm up, the finger
    // tips would go 10 mm lower, into the floor, for every grasp across it. Held nearer the
    // tips (the contacts in the pad's lower part), its upper edge can be pinched.
    let (m, grasps, g, pose) = plate_setup();
    let scene = PlanScene::new(&floor(None), &m, &pose, 0.002, 0.002);
    let e = est(pose, 0.0005, 0.5f64.to_radians());
    let prm = PlannerParams::default();
    let out = plan_pick(&m, &grasps, &g, &scene, &e, &prm, None);
    assert!(out.released, "{}", out.explanation);
    let (plan, _) = out.best.unwrap();
    // The contacts sit nearer the tips than any depth the default draw reaches (0–0.3 pad
    // lengths, pads centred at 0.15), and still on the pads.
    let tool_from_part = plan.base_from_grasp.inverse() * pose;
    for c in plan.grasp.contacts {
        let q = tool_from_part * c;
        assert!(
            q.z > 0.3 * g.pad_length_m && q.z <= g.pad_length_m / 2.0,
            "contact {:.1} mm along the approach from the pad centre",
            q.z * 1e3
        );
    }
    // Every finger tip stays above the floor by the clearance at the grasp.
    let [_, f1, f2] = g.boxes(plan.grasp.width_m);
    for f in [f1, f2] {
        let tip = plan.base_from_grasp * f.tool_from_box * Point3::new(0.0, 0.0, f.half.z);
        assert!(
            tip.z >= prm.clearance_m - 1e-6,
            "finger tip at {:.1} mm",
            tip.z * 1e3
        );
    }
    // Fully evaluated on another stream, the plan holds.
    let full = PlannerParams {
        sequential: false,
        ..prm
    };
    let again = evaluate(&plan, &scene, &m, &g, &e, &full, 7);
    assert!(1.0 - again.p_fail >= 0.97, "{:?}", again.failures);
}

#[test]
fn trials_do_not_sink_a_plate_into_the_floor_it_lies_on() {
    // An 8 mm plate on the floor, pinched by its upper edge near the finger tips, at 1 mm / 1°.
    // N(0, σ) puts the plate lower than the floor in half the trials, its contacts then below
    // the pads' ends: failures where the plate cannot be. With the bin given, the floor holds
    // it up, and the same plan on the same trial streams fails no more often.
    let (m, grasps, g, pose) = plate_setup();
    let bin = hw::scene::BinConfig::default();
    let cloud = floor(None);
    let blind = PlanScene::new(&cloud, &m, &pose, 0.002, 0.002);
    let with_floor = PlanScene::new(&cloud, &m, &pose, 0.002, 0.002).with_bin(&bin);
    let prm = PlannerParams {
        sequential: false,
        trials: 400,
        ..Default::default()
    };
    let e = est(pose, 0.001, 1f64.to_radians());
    let out = plan_pick(&m, &grasps, &g, &with_floor, &e, &prm, None);
    let (plan, _) = out.best.expect(&out.explanation);
    let a = evaluate(&plan, &blind, &m, &g, &e, &prm, 3);
    let b = evaluate(&plan, &with_floor, &m, &g, &e, &prm, 3);
    // The blind scene has no bin to meet: only the part itself can fail a trial there, and the
    // floor-aware one adds the floor, yet fails less.
    assert!(
        a.failures[1] > 0,
        "no trial put the contacts off the pads without the floor: the test shows nothing ({:?})",
        a.failures
    );
    assert!(
        b.failures[1] < a.failures[1],
        "grasp failures with the floor {} vs without {}",
        b.failures[1],
        a.failures[1]
    );
    assert!(b.p_fail <= a.p_fail, "{:?} vs {:?}", b.failures, a.failures);
}

#[test]
fn a_part_under_an_overhang_leaves_sideways() {
    let (m, grasps, g, pose) = setup();
    let top = m
        .vertices
        .iter()
        .map(|v| (pose * v).z)
        .fold(f64::NEG_INFINITY, f64::max);
    // A plate 40 mm over the block's top, over its −x end (x from −60 to −20 mm): lifted straight
    // up, the block's −x end hits it; moved up and away from it (+x), the block clears it.
    let mut pts = floor(None);
    for i in -30..=-10 {
        for j in -50..=50 {
            pts.push(PointXyz {
                x: i as f32 * 0.002,
                y: j as f32 * 0.002,
                z: (top + 0.04) as f32,
            });
        }
    }
    let scene = PlanScene::new(&pts, &m, &pose, 0.002, 0.002);
    let e = est(pose, 0.0005, 0.5f64.to_radians());
    let prm = PlannerParams::default();
    let out = plan_pick(&m, &grasps, &g, &scene, &e, &prm, None);
    assert!(out.released, "{}", out.explanation);
    let (plan, _) = out.best.unwrap();
    assert_ne!(
        plan.extraction,
        plan::Extraction::Up,
        "{:?}",
        plan.extraction
    );
    let last = plan
        .waypoints
        .last()
        .unwrap()
        .base_from_tool
        .translation
        .vector;
    let start = plan.base_from_grasp.translation.vector;
    assert!(
        last.x - start.x > 0.02,
        "the extraction did not leave away from the plate: {start:?} → {last:?}"
    );
    // Straight up only, the same bin has no plan.
    let up = plan::build_plan(
        &plan.grasp,
        &g,
        &pose,
        plan::GRASP_DEPTHS[0],
        plan::Extraction::Up,
        &prm,
        &mut <rand_xoshiro::Xoshiro256PlusPlus as rand::SeedableRng>::seed_from_u64(3),
    );
    let ev = evaluate(&up, &scene, &m, &g, &e, &prm, 0);
    assert!(ev.p_fail > 0.5, "{:?}", ev.failures);
}

/// An organised frame from a camera 1 m above the floor looking straight down (f = 500 px,
/// 64 × 64): the floor at z = 0 and a step up to z = `step_m` for x > 0. With `mixed`, the
/// first floor column beside the step and the last step column return points on their rays
/// between the two surfaces, as a stereo camera's mixed pixels do. Returns the frame and the
/// indices of the mixed pixels.
fn stepped_frame(step_m: f64, mixed: bool) -> (Vec<PointXyz>, Vec<usize>) {
    let (w, h, f) = (64usize, 64usize, 500.0);
    let cam = Point3::new(0.0, 0.0, 1.0);
    let mut pts = vec![PointXyz::NAN; w * h];
    let mut mixed_at = Vec::new();
    let top_x = |u: usize| (u as f64 + 0.5 - w as f64 / 2.0) / f * (1.0 - step_m);
    for v in 0..h {
        for u in 0..w {
            let d = Vector3::new(
                (u as f64 + 0.5 - w as f64 / 2.0) / f,
                (v as f64 + 0.5 - h as f64 / 2.0) / f,
                -1.0,
            );
            // Where the ray meets the step's top (z = step) and the floor (z = 0).
            let on_top = cam + d * (1.0 - step_m);
            let on_floor = cam + d;
            let top_hit = on_top.x > 0.0;
            let first_top = top_hit && top_x(u.saturating_sub(1)) <= 0.0 && u > 0;
            let last_floor = !top_hit && top_x(u + 1) > 0.0;
            let mut p = if top_hit { on_top } else { on_floor };
            if mixed && (first_top || last_floor) {
                // Between the two surfaces, nearer one or the other by the pixel.
                let t = if first_top { 0.3 } else { 0.6 };
                p = on_top + (on_floor - on_top) * t;
                mixed_at.push(v * w + u);
            }
            pts[v * w + u] = PointXyz {
                x: p.x as f32,
                y: p.y as f32,
                z: p.z as f32,
            };
        }
    }
    (pts, mixed_at)
}

/// How [`stepped_frame`] is laid out and where its camera is.
fn stepped_frame_geometry() -> FrameGeometry {
    FrameGeometry {
        width: 64,
        height: 64,
        camera_m: [0.0, 0.0, 1.0],
    }
}

#[test]
fn mixed_pixels_are_left_out_of_the_pile_and_true_edges_stay() {
    let geometry = stepped_frame_geometry();
    let (pts, mixed_at) = stepped_frame(0.05, true);
    assert_eq!(
        mixed_at.len(),
        2 * 64,
        "one mixed column on each side of the jump"
    );
    // Voxels far smaller than the pixel footprint (2 mm): one point per pixel is kept.
    let all = FrameVoxels::new(&pts, 1e-4);
    assert_eq!(all.len(), 64 * 64);
    let kept = FrameVoxels::without_mixed_pixels(&pts, Some(&geometry), 10.0, 1e-4);
    assert_eq!(
        kept.len(),
        64 * 64 - mixed_at.len(),
        "exactly the mixed pixels go: the step's edge and the floor beside it stay"
    );
    // Off (0°), or with no frame geometry: every point stays.
    assert_eq!(
        FrameVoxels::without_mixed_pixels(&pts, Some(&geometry), 0.0, 1e-4).len(),
        64 * 64
    );
    assert_eq!(
        FrameVoxels::without_mixed_pixels(&pts, None, 10.0, 1e-4).len(),
        64 * 64
    );
    // The same step seen without mixed pixels: nothing is taken away.
    let (clean, none) = stepped_frame(0.05, false);
    assert!(none.is_empty());
    assert_eq!(
        FrameVoxels::without_mixed_pixels(&clean, Some(&geometry), 10.0, 1e-4).len(),
        64 * 64
    );
}

#[test]
fn a_plan_beside_a_step_is_not_blocked_by_its_mixed_pixels() {
    // The pile is the step (its top at 50 mm) and the floor; the mixed pixels hang between
    // the step's edge and the floor. A probe point 10 mm beside the edge at 25 mm height, in
    // the air: with the mixed pixels kept it is within 3 mm of a pile point, without them not.
    let geometry = stepped_frame_geometry();
    let (pts, mixed_at) = stepped_frame(0.05, true);
    let far = Isometry3::translation(5.0, 5.0, 5.0);
    let m = block();
    let probe = {
        let p = pts[mixed_at[mixed_at.len() / 2]];
        Point3::new(p.x as f64, p.y as f64, p.z as f64)
    };
    let raw = PlanScene::from_voxels(&FrameVoxels::new(&pts, 1e-4), &m, &far, 0.002);
    assert!(raw.closer_than(&probe, 0.003));
    let clean = PlanScene::from_voxels(
        &FrameVoxels::without_mixed_pixels(&pts, Some(&geometry), 10.0, 1e-4),
        &m,
        &far,
        0.002,
    );
    assert!(!clean.closer_than(&probe, 0.003));
}

#[test]
fn the_part_s_own_surface_is_not_an_obstacle_within_twice_its_uncertainty() {
    // The part's own surface as the camera saw it, 5 mm from where an estimate of σ 1 mm puts
    // the part: within the band 4 mm + 2σ = 6 mm, so taken away as the part's own. With the bare
    // 4 mm a face of it would stay, a phantom obstacle touching the estimated part.
    let m = block();
    let truth = Isometry3::translation(0.0, 0.0, 0.1);
    let estimate = Isometry3::translation(0.005, 0.0, 0.1);
    let surface: Vec<PointXyz> = m
        .points
        .iter()
        .map(|p| {
            let q = truth * p;
            PointXyz {
                x: q.x as f32,
                y: q.y as f32,
                z: q.z as f32,
            }
        })
        .collect();
    let voxels = FrameVoxels::new(&surface, 1e-4);
    assert!(!voxels.is_empty());
    let wide = PlanScene::from_voxels(&voxels, &m, &estimate, part_removal_m(0.001));
    assert!(wide.is_empty(), "{} points left", wide.len());
    let bare = PlanScene::from_voxels(&voxels, &m, &estimate, PART_REMOVAL_M);
    assert!(!bare.is_empty());
    // The band does not grow without bound, and a σ that is not a number adds nothing.
    assert!((part_removal_m(1.0) - (PART_REMOVAL_M + 0.02)).abs() < 1e-12);
    assert_eq!(part_removal_m(f64::NAN), PART_REMOVAL_M);
    assert_eq!(part_removal_m(-1.0), PART_REMOVAL_M);
}

#[test]
fn a_best_plan_not_released_is_reported_on_fresh_full_trials() {
    // σ 12 mm / 8° on a block on the floor: no plan reaches τ_s, and the sequential stop drops
    // every plan after a batch or two. The best is then judged again on every trial (on a
    // stream no candidate used) and stays unreleased.
    let (m, grasps, g, pose) = setup();
    let scene = PlanScene::new(&floor(None), &m, &pose, 0.002, 0.002)
        .with_bin(&hw::scene::BinConfig::default());
    let prm = PlannerParams::default();
    assert!(prm.sequential);
    let e = est(pose, 0.012, 8f64.to_radians());
    let out = plan_pick(&m, &grasps, &g, &scene, &e, &prm, None);
    assert!(!out.released, "{}", out.explanation);
    let (_, reported) = out.best.expect("a best plan");
    // Without the report the sequential stop's 10–20 trials would stand for it.
    assert_eq!(reported.trials, prm.trials, "{:?}", reported.failures);
    assert!(
        reported.blocked_at.is_none(),
        "the bin blocks the best plan"
    );
    assert!(
        reported.p_fail > 0.0 && reported.p_fail < 1.0,
        "{:?}",
        reported.failures
    );
    assert!(
        out.explanation
            .contains(&format!("of {} trials", prm.trials)),
        "{}",
        out.explanation
    );
}
