//! The simulated operator (§7): stands in for the remote person who answers an intervention
//! request. It looks at the true world (the simulated world file), picks the instance of the
//! requested part a person would pick — the one nearest the cell's guess, else the topmost —
//! and after a configurable delay answers its pose with Gaussian noise, as a person docking the
//! model by eye and joystick would. A real operator interface answers the same
//! `InterventionAnswer` on the same service.

pub mod desk;

use core::time::Duration;
use hw::geom::{iso_from_row_major, row_major_from_iso};
use hw::placement::gauss;
use hw::world::{SharedWorld, WorldState};
use nalgebra::{Isometry3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_xoshiro::Xoshiro256PlusPlus;
use runtime::config::CellConfig;
use runtime::{Cell, CellOpenError, Heartbeater, keep_running, monotonic_ns};
use shared_types::{InterventionAnswer, InterventionRequest, Name32, catalogue, stage};

/// Errors starting the simulated operator.
#[derive(Debug, thiserror::Error)]
pub enum OperatorStartError {
    /// Shared memory could not be set up.
    #[error(transparent)]
    Cell(#[from] CellOpenError),
}

/// The answer to `req` in `world`: position noise `noise_m` and rotation noise `noise_rad`
/// (1 σ per axis). `found = 0` when the part type is not in the bin.
pub fn answer(
    world: &WorldState,
    req: &InterventionRequest,
    noise_m: f64,
    noise_rad: f64,
    rng: &mut impl Rng,
) -> InterventionAnswer {
    let mut a = InterventionAnswer {
        cycle_id: req.cycle_id,
        operator: Name32::new("simulated-operator"),
        ..Default::default()
    };
    let guess = iso_from_row_major(&req.base_from_part_guess, 1e-3)
        .ok()
        .filter(|g| g.translation.vector.norm() > 1e-9);
    let poses: Vec<Isometry3<f64>> = world
        .parts
        .iter()
        .filter(|p| p.part == req.part.as_str())
        .filter_map(|p| iso_from_row_major(&p.base_from_part, 1e-4).ok())
        .collect();
    let near = guess.and_then(|g| {
        poses
            .iter()
            .filter(|p| (p.translation.vector - g.translation.vector).norm() < 0.03)
            .min_by(|a, b| {
                let d = |p: &&Isometry3<f64>| (p.translation.vector - g.translation.vector).norm();
                d(a).total_cmp(&d(b))
            })
    });
    let top = || {
        poses
            .iter()
            .max_by(|a, b| a.translation.vector.z.total_cmp(&b.translation.vector.z))
    };
    let Some(truth) = near.or_else(top) else {
        return a;
    };
    let dp = Vector3::new(
        gauss(rng, noise_m),
        gauss(rng, noise_m),
        gauss(rng, noise_m),
    );
    let dr = UnitQuaternion::from_scaled_axis(Vector3::new(
        gauss(rng, noise_rad),
        gauss(rng, noise_rad),
        gauss(rng, noise_rad),
    ));
    let noisy = Isometry3::from_parts(
        Translation3::from(truth.translation.vector + dp),
        dr * truth.rotation,
    );
    a.found = 1;
    a.base_from_part = row_major_from_iso(&noisy);
    a
}

/// The process loop: answers each request after the configured delay; runs until SIGTERM.
pub fn run(cfg: &CellConfig, cell: &Cell) -> Result<u64, OperatorStartError> {
    let node = cell.node("operator")?;
    let requests =
        cell.subscriber::<InterventionRequest>(&node, &catalogue::INTERVENTION_REQUESTS)?;
    let answers = cell.publisher::<InterventionAnswer>(&node, &catalogue::INTERVENTION_ANSWERS)?;
    let mut heartbeat = Heartbeater::new(
        cell,
        &node,
        stage::OPERATOR,
        "operator",
        Duration::from_secs_f64(cfg.cell.heartbeat_ms * 1e-3),
    )?;
    let world = SharedWorld::new(cfg.world_path(cell.name()));
    let op = &cfg.operator;
    let mut rng = Xoshiro256PlusPlus::seed_from_u64(op.seed);
    let delay_ns = (op.delay_ms * 1e6) as u64;
    let mut pending: Vec<(u64, InterventionRequest)> = Vec::new();
    let mut answered = 0u64;
    tracing::info!(
        delay_ms = op.delay_ms,
        noise_mm = op.noise_mm,
        "simulated operator ready"
    );
    while keep_running(&node, Duration::from_millis(5)) {
        heartbeat.tick(0);
        while let Ok(Some(r)) = requests.receive() {
            tracing::info!(
                cycle_id = r.cycle_id,
                part = r.part.as_str(),
                image = r.image_path.as_str(),
                "intervention request"
            );
            pending.push((monotonic_ns() + delay_ns, *r));
        }
        let now = monotonic_ns();
        let (due, later): (Vec<_>, Vec<_>) = pending.drain(..).partition(|(t, _)| *t <= now);
        pending = later;
        for (_, r) in due {
            let a = match world.read() {
                Ok(Some(w)) => answer(
                    &w,
                    &r,
                    op.noise_mm * 1e-3,
                    op.noise_deg.to_radians(),
                    &mut rng,
                ),
                Ok(None) | Err(_) => {
                    tracing::warn!("no simulated world to look at; answering 'not found'");
                    InterventionAnswer {
                        cycle_id: r.cycle_id,
                        ..Default::default()
                    }
                }
            };
            tracing::info!(cycle_id = a.cycle_id, found = a.found, "answered");
            if let Err(e) = answers.send_copy(a) {
                tracing::warn!(error = ?e, "answer not sent");
            }
            answered += 1;
        }
    }
    Ok(answered)
}

#[cfg(test)]
mod tests {
    #![allow(clippy::unwrap_used)]
    use super::*;
    use hw::world::WorldPart;

    fn world() -> WorldState {
        let at = |x: f64, z: f64| row_major_from_iso(&Isometry3::translation(x, 0.0, z));
        WorldState {
            version: 1,
            parts: vec![
                WorldPart {
                    part: "shaft".into(),
                    base_from_part: at(0.0, 0.01),
                },
                WorldPart {
                    part: "shaft".into(),
                    base_from_part: at(0.1, 0.03),
                },
                WorldPart {
                    part: "wedge".into(),
                    base_from_part: at(0.2, 0.05),
                },
            ],
            ..Default::default()
        }
    }

    #[test]
    fn answers_the_instance_near_the_guess_else_the_topmost_with_noise() {
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let mut req = InterventionRequest {
            part: Name32::new("shaft"),
            base_from_part_guess: shared_types::IDENTITY_4X4,
            ..Default::default()
        };
        let a = answer(&world(), &req, 0.0, 0.0, &mut rng);
        assert_eq!(a.found, 1);
        assert!(
            (a.base_from_part[3] - 0.1).abs() < 1e-12,
            "no guess: the topmost shaft"
        );
        req.base_from_part_guess = row_major_from_iso(&Isometry3::translation(0.005, 0.0, 0.01));
        let a = answer(&world(), &req, 0.001, 0.01, &mut rng);
        assert!(
            (a.base_from_part[3] - 0.0).abs() < 0.006 && a.base_from_part[3] != 0.0,
            "near the guess, with noise"
        );
        req.part = Name32::new("u-channel");
        assert_eq!(answer(&world(), &req, 0.0, 0.0, &mut rng).found, 0);
    }
}
