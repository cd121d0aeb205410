//! Drop-off and fine positioning (§6.2): the five strategies, the motions each one makes, its
//! characterisation (Fig. 31, Figs. 26–27) and the choice of the cheapest strategy whose
//! characterised accuracy meets an order's required accuracy.
//!
//! The motions are real: [`place`] builds the tool path the arm stage executes, and the time a
//! strategy takes is that path's duration. What the part does at the destination comes from the
//! simulated destination ([`hw::placement`]).

use crate::trajectory::{MotionParams, Path, Speed};
use domain::finepos::{FinePositioningTable, StrategyRow};
use hw::placement::{DropModel, InHand, PlanarError, gauss};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;

/// Uses a fine move before release.
pub fn has_fine(strategy: u32) -> bool {
    strategy >= 2
}
/// Corrects yaw by rotating both ways.
pub fn has_rotation(strategy: u32) -> bool {
    strategy == 3 || strategy == 5
}
/// Corrects x by a squeeze and y by a push (with the −Y drop-off offset).
pub fn has_translation(strategy: u32) -> bool {
    strategy == 4 || strategy == 5
}

/// The geometry of one placement.
#[derive(Debug, Clone, Copy)]
pub struct PlaceSetup {
    /// Tool pose at which the part, as the cell believes it is held, rests exactly at its
    /// destination (its lowest point on the surface).
    pub tool_at_destination: Isometry3<f64>,
    /// Destination frame (x = pinch axis at release, z up).
    pub base_from_destination: Isometry3<f64>,
    /// Part height as it rests, m.
    pub part_height_m: f64,
    /// Half extent of the part along the destination's X, m.
    pub half_x_m: f64,
    /// Half extent along Y, m.
    pub half_y_m: f64,
    /// Finger opening holding the part, m.
    pub grip_m: f64,
    /// Opening to release to (the approach opening), m.
    pub open_m: f64,
    /// Grasp uncertainty along the approach axis (1 σ), m.
    pub sigma_z_m: f64,
    /// Grasp uncertainty about the pinch axis (1 σ), rad.
    pub sigma_tilt_rad: f64,
    /// Grasp uncertainty about the approach axis (1 σ), rad.
    pub sigma_yaw_rad: f64,
    /// Safe transport height of the tool, m (base z).
    pub safe_z_m: f64,
}

impl PlaceSetup {
    /// Release clearance of the part's lowest point: 3 σ of the grasp uncertainty plus 2 mm, so
    /// a part that hangs lower than believed still does not hit the surface.
    pub fn release_clearance_m(&self) -> f64 {
        3.0 * self.sigma_z_m + 0.002
    }
}

/// A placement: the path, and what the part did.
#[derive(Debug, Clone)]
pub struct Placement {
    /// Tool path from the start pose to the retreat above the destination.
    pub path: Path,
    /// Final error of the part.
    pub error: PlanarError,
    /// Error right after the drop-off.
    pub drop_error: PlanarError,
}

/// Places a held part with `strategy` (1–5), starting at `start` (tool pose, finger opening).
/// `held` is how the part really sits in the hand relative to the belief.
pub fn place(
    strategy: u32,
    setup: &PlaceSetup,
    start: (Isometry3<f64>, f64),
    held: &InHand,
    model: &DropModel,
    prm: MotionParams,
    rng: &mut impl Rng,
) -> Placement {
    let s = strategy.clamp(1, 5);
    let d = &setup.base_from_destination;
    let fine = has_fine(s);
    let clearance = setup.release_clearance_m();
    let fall = (clearance - held.drop_z_m).max(0.0);
    // Offset rule (§6.2): aim short by the largest expected displacement in −Y so the part ends
    // on the −Y side, where the push can reach it.
    let y_max = model.max_y_displacement(
        setup.sigma_tilt_rad,
        setup.part_height_m,
        clearance + 3.0 * setup.sigma_z_m,
        fine,
    );
    let aim = PlanarError {
        y_m: if has_translation(s) { -y_max } else { 0.0 },
        ..Default::default()
    };
    let tool_rot = setup.tool_at_destination.rotation;
    let release = Isometry3::from_parts(
        Translation3::from(
            setup.tool_at_destination.translation.vector
                + d.rotation * Vector3::new(aim.x_m, aim.y_m, clearance),
        ),
        tool_rot,
    );
    let above = |p: &Isometry3<f64>, dz: f64| {
        Isometry3::from_parts(
            Translation3::from(p.translation.vector + Vector3::new(0.0, 0.0, dz)),
            p.rotation,
        )
    };
    let mut path = Path::start(start.0, start.1, prm);
    let grip = start.1;
    // Transport at the safe height, then down.
    let mut high = release;
    high.translation.vector.z = setup.safe_z_m.max(release.translation.vector.z);
    let mut lift = start.0;
    lift.translation.vector.z = high.translation.vector.z.max(lift.translation.vector.z);
    path.to(lift, grip, Speed::Coarse);
    path.to(high, grip, Speed::Coarse);
    if fine {
        path.to(above(&release, prm.fine_distance_m), grip, Speed::Coarse);
        path.to(release, grip, Speed::Fine);
    } else {
        path.to(release, grip, Speed::Coarse);
    }
    path.grip(setup.open_m);
    let drop_error = model.drop_off(held, &aim, setup.part_height_m, fall, fine, rng);
    let mut e = drop_error;
    // The pads at the part's mid-height, over the destination.
    let settled = Isometry3::from_parts(
        Translation3::from(setup.tool_at_destination.translation.vector),
        tool_rot,
    );
    if has_rotation(s) {
        let alpha =
            model.max_yaw(setup.sigma_tilt_rad, setup.sigma_yaw_rad, clearance) + 2f64.to_radians();
        let turn = |a: f64| {
            Isometry3::from_parts(
                settled.translation,
                UnitQuaternion::from_axis_angle(&Vector3::z_axis(), a) * tool_rot,
            )
        };
        path.to(settled, setup.open_m, Speed::Fine);
        path.grip(setup.grip_m + 0.002);
        path.to(turn(alpha), setup.grip_m + 0.002, Speed::Fine);
        path.to(settled, setup.grip_m + 0.002, Speed::Fine);
        path.to(turn(-alpha), setup.grip_m + 0.002, Speed::Fine);
        path.to(settled, setup.grip_m + 0.002, Speed::Fine);
        path.grip(setup.open_m);
        e = model.rotate_both(&e, alpha, rng);
    }
    if has_translation(s) {
        // Squeeze with low force: centres the part in X.
        path.to(settled, setup.open_m, Speed::Fine);
        path.grip(setup.grip_m);
        path.grip(setup.open_m);
        e = model.squeeze_x(&e, (setup.open_m - setup.grip_m) / 2.0, rng);
        // Behind the part's −Y face by the largest expected error, fingers closed and turned
        // 90° so the pads' flat faces push; then a fixed push to the destination line.
        let back = setup.half_y_m + 2.0 * y_max + 0.01;
        let pusher_rot =
            UnitQuaternion::from_axis_angle(&Vector3::z_axis(), std::f64::consts::FRAC_PI_2)
                * tool_rot;
        let behind = Isometry3::from_parts(
            Translation3::from(
                settled.translation.vector + d.rotation * Vector3::new(0.0, -back, 0.0),
            ),
            pusher_rot,
        );
        let up = setup.part_height_m + 0.01;
        path.to(above(&settled, up), setup.open_m, Speed::Fine);
        path.to(above(&behind, up), 0.0, Speed::Coarse);
        path.to(behind, 0.0, Speed::Fine);
        let line = Isometry3::from_parts(
            Translation3::from(
                behind.translation.vector
                    + d.rotation * Vector3::new(0.0, back - setup.half_y_m, 0.0),
            ),
            pusher_rot,
        );
        path.to(line, 0.0, Speed::Fine);
        let (after, _) = model.push_y(&e, rng);
        e = after;
        let retreat = Isometry3::from_parts(
            Translation3::from(line.translation.vector - d.rotation * Vector3::new(0.0, 0.01, 0.0)),
            pusher_rot,
        );
        path.to(retreat, 0.0, Speed::Fine);
        path.to(above(&retreat, up), setup.open_m, Speed::Fine);
    } else {
        path.to(
            above(&path.end().base_from_tool, 0.05),
            setup.open_m,
            Speed::Fine,
        );
    }
    Placement {
        path,
        error: e,
        drop_error,
    }
}

/// A representative placement setup for characterisation: a part of the given size held by a
/// vertical tool, placed at the origin of the destination frame.
pub fn characterisation_setup(
    part_height_m: f64,
    half_x_m: f64,
    half_y_m: f64,
    sigma: f64,
    max_open_m: f64,
) -> PlaceSetup {
    let dest = Isometry3::translation(0.45, -0.3, 0.0);
    let down = UnitQuaternion::from_axis_angle(&Vector3::x_axis(), std::f64::consts::PI);
    let grip = (2.0 * half_x_m).min(max_open_m);
    PlaceSetup {
        tool_at_destination: Isometry3::from_parts(
            Translation3::new(0.45, -0.3, part_height_m / 2.0),
            down,
        ),
        base_from_destination: dest,
        part_height_m,
        half_x_m,
        half_y_m,
        grip_m: grip,
        open_m: (grip + 0.02).min(max_open_m),
        sigma_z_m: sigma * 1e-3,
        sigma_tilt_rad: sigma.to_radians(),
        sigma_yaw_rad: 0.0,
        safe_z_m: 0.25,
    }
}

/// What to characterise.
#[derive(Debug, Clone, Copy)]
pub struct CharacteriseSpec<'a> {
    /// Part type.
    pub part: &'a str,
    /// Resting size: height, half x, half y, m.
    pub size: (f64, f64, f64),
    /// Grasp uncertainties (mm and degrees alike).
    pub sigmas: &'a [f64],
    /// Placements per strategy and σ.
    pub trials: u32,
    /// Seed.
    pub seed: u64,
    /// The simulated destination.
    pub model: &'a DropModel,
    /// Motion parameters.
    pub motion: MotionParams,
    /// Largest finger opening, m.
    pub max_open_m: f64,
}

/// Runs `trials` placements of every strategy at each σ (mm and degrees alike) and returns the
/// rows. The start pose is a lift 0.4 m away from the destination.
pub fn characterise(
    spec: &CharacteriseSpec,
    mut progress: impl FnMut(usize, usize),
) -> FinePositioningTable {
    let CharacteriseSpec {
        part,
        size,
        sigmas,
        trials,
        seed,
        model,
        motion: prm,
        max_open_m,
    } = *spec;
    let mut rows = Vec::new();
    let total = sigmas.len() * 5;
    for (si, &sigma) in sigmas.iter().enumerate() {
        let setup = characterisation_setup(size.0, size.1, size.2, sigma, max_open_m);
        for strategy in 1..=5u32 {
            let mut pos = Vec::new();
            let mut rot = Vec::new();
            let mut time = 0.0;
            let start = Isometry3::from_parts(
                Translation3::new(0.05, -0.3, 0.25),
                setup.tool_at_destination.rotation,
            );
            for k in 0..trials.max(1) {
                // Common random numbers: trial k of every strategy starts from the same grasp
                // and the same drop-off, so strategies differ only by their moves.
                let mut rng = Xoshiro256PlusPlus::seed_from_u64(
                    seed ^ ((si as u64) << 40) ^ ((k as u64) << 8),
                );
                let held = InHand {
                    tilt_rad: gauss(&mut rng, setup.sigma_tilt_rad),
                    drop_z_m: gauss(&mut rng, setup.sigma_z_m),
                    ..Default::default()
                };
                let p = place(
                    strategy,
                    &setup,
                    (start, setup.grip_m),
                    &held,
                    model,
                    prm,
                    &mut rng,
                );
                pos.push(p.error.position_m() * 1e3);
                rot.push(p.error.yaw_rad.abs().to_degrees());
                time += p.path.duration_s();
            }
            let q95 = |v: &mut Vec<f64>| {
                v.sort_by(f64::total_cmp);
                v[((v.len() - 1) as f64 * 0.95).round() as usize]
            };
            let n = pos.len() as f64;
            rows.push(StrategyRow {
                strategy,
                sigma,
                mean_mm: pos.iter().sum::<f64>() / n,
                p95_mm: q95(&mut pos),
                mean_deg: rot.iter().sum::<f64>() / n,
                p95_deg: q95(&mut rot),
                time_s: time / n,
            });
            progress(si * 5 + strategy as usize, total);
        }
    }
    FinePositioningTable {
        part: part.into(),
        trials,
        seed,
        rows,
    }
}

/// Mean drop-off error (strategy 2) for a grasp uncertainty of `sigma_mm` along the approach axis
/// and `sigma_deg` about the pinch axis: one point of Figs. 26–27.
pub fn drop_off_error(
    size: (f64, f64, f64),
    sigma_mm: f64,
    sigma_deg: f64,
    trials: u32,
    seed: u64,
    model: &DropModel,
) -> (f64, f64) {
    let mut setup = characterisation_setup(size.0, size.1, size.2, sigma_mm, 0.085);
    setup.sigma_tilt_rad = sigma_deg.to_radians();
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(seed);
    let (mut p, mut r) = (0.0, 0.0);
    for _ in 0..trials.max(1) {
        let held = InHand {
            tilt_rad: gauss(&mut rng, setup.sigma_tilt_rad),
            drop_z_m: gauss(&mut rng, setup.sigma_z_m),
            ..Default::default()
        };
        let fall = (setup.release_clearance_m() - held.drop_z_m).max(0.0);
        let e = model.drop_off(
            &held,
            &PlanarError::default(),
            setup.part_height_m,
            fall,
            true,
            &mut rng,
        );
        p += e.position_m();
        r += e.yaw_rad.abs();
    }
    let n = trials.max(1) as f64;
    (p / n * 1e3, (r / n).to_degrees())
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;

    fn table() -> FinePositioningTable {
        characterise(
            &CharacteriseSpec {
                part: "t",
                size: (0.03, 0.015, 0.04),
                sigmas: &[2.0, 10.0],
                trials: 200,
                seed: 1,
                model: &DropModel::default(),
                motion: MotionParams::default(),
                max_open_m: 0.085,
            },
            |_, _| {},
        )
    }

    #[test]
    fn more_corrective_moves_more_accuracy_more_time() {
        let t = table();
        let at = |s: f64, k: u32| {
            *t.rows
                .iter()
                .find(|r| r.sigma == s && r.strategy == k)
                .unwrap()
        };
        for s in [2.0, 10.0] {
            let (r1, r2, r3, r4, r5) = (at(s, 1), at(s, 2), at(s, 3), at(s, 4), at(s, 5));
            assert!(
                r2.time_s > r1.time_s && r5.time_s > r3.time_s && r5.time_s > r4.time_s,
                "{s}: times {:?}",
                t.rows
            );
            assert!(
                r4.mean_mm < r2.mean_mm && r5.mean_mm < r2.mean_mm,
                "{s}: translation {:?}",
                t.rows
            );
            assert!(
                r3.mean_deg < r2.mean_deg && r5.mean_deg < r2.mean_deg,
                "{s}: rotation {:?}",
                t.rows
            );
        }
        // Larger grasp uncertainty, larger drop-off error.
        assert!(at(10.0, 2).mean_mm > at(2.0, 2).mean_mm);
    }

    #[test]
    fn selection_takes_the_cheapest_strategy_that_meets_the_accuracy() {
        let t = table();
        let loose = t.select(1.5, 50.0, 50.0).unwrap();
        assert_eq!(
            loose.strategy, 1,
            "anything meets 50 mm; strategy 1 is the quickest"
        );
        let tight = t.select(8.0, 1.0, 1.0).unwrap();
        assert_eq!(tight.sigma, 10.0, "σ 8 is judged by the 10 row");
        assert_eq!(tight.strategy, 5, "{:?}", t.rows);
        assert!(t.select(8.0, 0.001, 0.001).is_none());
        assert!(
            t.select(30.0, 50.0, 50.0).is_none(),
            "beyond the table nothing is vouched for"
        );
        let d = tempfile::tempdir().unwrap();
        let e = FinePositioningTable::load(d.path(), "t").unwrap_err();
        assert!(
            e.to_string()
                .contains("pickcell characterize fine-positioning --part t"),
            "{e}"
        );
        std::fs::write(
            FinePositioningTable::path(d.path(), "t"),
            toml::to_string(&t).unwrap(),
        )
        .unwrap();
        assert_eq!(FinePositioningTable::load(d.path(), "t").unwrap(), t);
    }
}
