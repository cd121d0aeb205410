//! The simulated destination (§6): what happens to a part when the gripper lets go of it on a
//! flat surface, and what each corrective fine-positioning move does to it.
//!
//! This is an error model, not a physics engine. It keeps the mechanisms the paper names and
//! lets each act on the part's planar pose error `(x, y, yaw)` relative to the destination:
//!
//! - **Drop-off**: the part is released tilted by the in-hand rotation about the pinch axis
//!   (tool x, aligned with the destination's X), so it lands on an edge and topples back onto a
//!   face, which moves it along Y by about half its height × sin(tilt); the fall from the release
//!   height makes it slide on along Y and twist about the vertical. The robot's own positioning
//!   error (large with coarse motion parameters, small after a fine move) adds to x and y.
//! - **Squeeze** (translational, X): the pads close around the part with low force and centre
//!   it between them.
//! - **Rotate both ways** (rotational): the closed pads sweep ±α about the vertical; in one of the
//!   two directions a pad meets the part's face and turns it flush (Fig. 28 a, b).
//! - **Push** (translational, Y): a pad comes from −Y and pushes the part up to the destination
//!   line; a flat face pushed over a distance turns towards flush with the pusher. A part that
//!   already lies beyond the line is not touched, which is why the drop-off is offset to −Y.
//!
//! The coefficients are those of [`DropModel::default`]; they put the drop-off error of a 10 mm /
//! 10° grasp uncertainty at a few millimetres and degrees, the magnitude of the paper's Figs.
//! 26–27. Every random draw comes from the caller's generator, so runs are reproducible.

use rand::Rng;
use rand_distr::{Distribution, Normal};

/// A part's planar pose error relative to its destination: metres, metres, radians.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct PlanarError {
    /// Along the destination's X (the pinch axis at release), m.
    pub x_m: f64,
    /// Along Y, m.
    pub y_m: f64,
    /// About the vertical, rad.
    pub yaw_rad: f64,
}

impl PlanarError {
    /// Horizontal position error, m.
    pub fn position_m(&self) -> f64 {
        self.x_m.hypot(self.y_m)
    }
}

/// How the part sits in the gripper relative to where the cell believes it sits.
#[derive(Debug, Clone, Copy, PartialEq, Default)]
pub struct InHand {
    /// Rotation about the pinch axis, rad.
    pub tilt_rad: f64,
    /// Offset along the approach axis, m (positive: the part hangs lower than believed).
    pub drop_z_m: f64,
    /// Rotation about the approach axis, rad (becomes yaw error at the destination).
    pub yaw_rad: f64,
    /// Offset along the pinch axis, m.
    pub x_m: f64,
    /// Offset across the pinch axis (horizontal), m.
    pub y_m: f64,
}

/// Coefficients of the simulated destination.
#[derive(Debug, Clone, Copy, PartialEq)]
pub struct DropModel {
    /// Robot positioning error (1 σ per horizontal axis) with coarse motion parameters, m.
    pub robot_coarse_m: f64,
    /// The same after a fine move, m.
    pub robot_fine_m: f64,
    /// Slide along Y per metre of fall (mean; the draw is uniform in 0.5–1.5 × this).
    pub slide_per_fall: f64,
    /// Yaw twist (1 σ) per radian of tilt at release.
    pub twist_per_tilt: f64,
    /// Yaw twist (1 σ) per metre of fall, rad/m.
    pub twist_per_fall_rad_m: f64,
    /// Centring residual of a squeeze (1 σ), m.
    pub squeeze_residual_m: f64,
    /// Residual of a flush rotation (1 σ), rad.
    pub rotate_residual_rad: f64,
    /// Residual of a push to the line (1 σ), m.
    pub push_residual_m: f64,
    /// Push distance over which a flat face turns flush with the pusher to 1/e of its yaw, m.
    pub push_align_m: f64,
}

impl Default for DropModel {
    fn default() -> Self {
        Self {
            robot_coarse_m: 0.0015,
            robot_fine_m: 0.0002,
            slide_per_fall: 0.08,
            twist_per_tilt: 0.25,
            twist_per_fall_rad_m: 0.6,
            squeeze_residual_m: 0.0003,
            rotate_residual_rad: 0.004,
            push_residual_m: 0.0003,
            push_align_m: 0.010,
        }
    }
}

/// A draw from N(0, σ²); 0 for σ ≤ 0 or not finite (a switched-off error source).
pub fn gauss(rng: &mut impl Rng, sigma: f64) -> f64 {
    if sigma > 0.0 && sigma.is_finite() {
        Normal::new(0.0, sigma).map_or(0.0, |n| n.sample(rng))
    } else {
        0.0
    }
}

impl DropModel {
    /// The part's error after release. `aim` is where the tool aimed relative to the
    /// destination (the offset rule aims short in −Y); `part_height_m` its height as it rests;
    /// `fall_m` the height of its lowest point above the surface at release; `fine` whether a
    /// fine move preceded the release.
    pub fn drop_off(
        &self,
        held: &InHand,
        aim: &PlanarError,
        part_height_m: f64,
        fall_m: f64,
        fine: bool,
        rng: &mut impl Rng,
    ) -> PlanarError {
        let robot = if fine {
            self.robot_fine_m
        } else {
            self.robot_coarse_m
        };
        let fall = fall_m.max(0.0);
        let topple = 0.5 * part_height_m * held.tilt_rad.sin();
        // The slide continues the topple; with no tilt the direction is chance.
        let dir = if held.tilt_rad != 0.0 {
            held.tilt_rad.signum()
        } else if rng.random::<bool>() {
            1.0
        } else {
            -1.0
        };
        let slide = dir * self.slide_per_fall * fall * rng.random_range(0.5..1.5);
        let twist = gauss(
            rng,
            self.twist_per_tilt * held.tilt_rad.abs() + self.twist_per_fall_rad_m * fall,
        );
        PlanarError {
            x_m: aim.x_m + held.x_m + gauss(rng, robot),
            y_m: aim.y_m + held.y_m + topple + slide + gauss(rng, robot),
            yaw_rad: aim.yaw_rad + held.yaw_rad + twist,
        }
    }

    /// Largest drop-off displacement along Y to expect (3 σ of tilt and fall) — the offset rule
    /// aims this far short so that the error is almost always on the −Y side.
    pub fn max_y_displacement(
        &self,
        sigma_tilt_rad: f64,
        part_height_m: f64,
        fall_m: f64,
        fine: bool,
    ) -> f64 {
        let robot = if fine {
            self.robot_fine_m
        } else {
            self.robot_coarse_m
        };
        0.5 * part_height_m * (3.0 * sigma_tilt_rad).min(1.2).sin()
            + 1.5 * self.slide_per_fall * fall_m
            + 3.0 * robot
    }

    /// Largest yaw error to expect after drop-off (3 σ).
    pub fn max_yaw(&self, sigma_tilt_rad: f64, sigma_yaw_rad: f64, fall_m: f64) -> f64 {
        3.0 * (sigma_yaw_rad
            + self.twist_per_tilt * 3.0 * sigma_tilt_rad
            + self.twist_per_fall_rad_m * fall_m)
    }

    /// Pads closing with low force around the part, opened `half_span_m` either side of the
    /// destination: a part within reach is centred; one beyond is pushed by a fingertip only as
    /// far as the span allows.
    pub fn squeeze_x(&self, e: &PlanarError, half_span_m: f64, rng: &mut impl Rng) -> PlanarError {
        let x = if e.x_m.abs() <= half_span_m {
            gauss(rng, self.squeeze_residual_m)
        } else {
            e.x_m - e.x_m.signum() * half_span_m
        };
        PlanarError { x_m: x, ..*e }
    }

    /// The closed pads rotating +α then −α about the vertical at the destination: a yaw error
    /// within α is turned flush, a larger one reduced by α.
    pub fn rotate_both(&self, e: &PlanarError, alpha_rad: f64, rng: &mut impl Rng) -> PlanarError {
        let yaw = if e.yaw_rad.abs() <= alpha_rad {
            gauss(rng, self.rotate_residual_rad)
        } else {
            e.yaw_rad - e.yaw_rad.signum() * alpha_rad
        };
        PlanarError { yaw_rad: yaw, ..*e }
    }

    /// A pad pushing from −Y up to the destination line. Returns the new error and the distance
    /// the part was pushed.
    pub fn push_y(&self, e: &PlanarError, rng: &mut impl Rng) -> (PlanarError, f64) {
        if e.y_m >= 0.0 {
            return (*e, 0.0);
        }
        let pushed = -e.y_m;
        let align = (-pushed / self.push_align_m).exp();
        (
            PlanarError {
                y_m: gauss(rng, self.push_residual_m),
                yaw_rad: e.yaw_rad * align,
                ..*e
            },
            pushed,
        )
    }
}

#[cfg(test)]
mod tests {
    use super::*;
    use rand::SeedableRng;
    use rand_xoshiro::Xoshiro256PlusPlus;

    fn mean_drop(sigma_mm: f64, sigma_deg: f64) -> (f64, f64) {
        let m = DropModel::default();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(5);
        let n = 2000;
        let (mut p, mut r) = (0.0, 0.0);
        for _ in 0..n {
            let held = InHand {
                tilt_rad: gauss(&mut rng, sigma_deg.to_radians()),
                drop_z_m: gauss(&mut rng, sigma_mm * 1e-3),
                ..Default::default()
            };
            let fall = 3.0 * sigma_mm * 1e-3 + held.drop_z_m.max(-3.0 * sigma_mm * 1e-3);
            let e = m.drop_off(&held, &PlanarError::default(), 0.03, fall, true, &mut rng);
            p += e.position_m();
            r += e.yaw_rad.abs();
        }
        (p / n as f64, r / n as f64)
    }

    #[test]
    fn drop_off_error_grows_with_grasp_uncertainty() {
        let small = mean_drop(2.0, 2.0);
        let large = mean_drop(10.0, 10.0);
        assert!(large.0 > 2.0 * small.0, "{small:?} {large:?}");
        assert!(large.1 > 2.0 * small.1, "{small:?} {large:?}");
        // The paper's magnitude at 10 mm / 10°: millimetres and degrees, not centimetres.
        assert!((0.002..0.010).contains(&large.0), "{large:?}");
        assert!(
            (1f64.to_radians()..6f64.to_radians()).contains(&large.1),
            "{large:?}"
        );
    }

    #[test]
    fn corrective_moves_act_only_where_they_can() {
        let m = DropModel::default();
        let mut rng = Xoshiro256PlusPlus::seed_from_u64(1);
        let e = PlanarError {
            x_m: 0.004,
            y_m: -0.006,
            yaw_rad: 0.05,
        };
        let s = m.squeeze_x(&e, 0.010, &mut rng);
        assert!(s.x_m.abs() < 0.0015 && s.y_m == e.y_m && s.yaw_rad == e.yaw_rad);
        let far = m.squeeze_x(&e, 0.001, &mut rng);
        assert!((far.x_m - 0.003).abs() < 1e-12);
        let r = m.rotate_both(&e, 0.1, &mut rng);
        assert!(r.yaw_rad.abs() < 0.02 && r.x_m == e.x_m);
        let short = m.rotate_both(&e, 0.02, &mut rng);
        assert!((short.yaw_rad - 0.03).abs() < 1e-12);
        let (p, d) = m.push_y(&e, &mut rng);
        assert!((d - 0.006).abs() < 1e-12 && p.y_m.abs() < 0.0015);
        assert!(p.yaw_rad.abs() < e.yaw_rad.abs());
        // Beyond the line the push never touches the part.
        let beyond = PlanarError { y_m: 0.002, ..e };
        assert_eq!(m.push_y(&beyond, &mut rng), (beyond, 0.0));
    }
}
