//! Small conversions between pickcell's f64 math, parry's f32 shapes and the row-major 4 × 4
//! matrices of the messages and files.

use nalgebra::{Isometry3, Matrix3, Matrix4, Point3, Rotation3, Translation3, UnitQuaternion};

/// f64 points → parry (f32) points.
pub fn to_f32_points(p: &[Point3<f64>]) -> Vec<parry3d::math::Point<f32>> {
    p.iter().map(|v| v.cast::<f32>()).collect()
}

/// f64 isometry → parry (f32) isometry.
pub fn to_f32_iso(iso: &Isometry3<f64>) -> parry3d::math::Isometry<f32> {
    iso.cast::<f32>()
}

/// Isometry → row-major 4 × 4.
pub fn row_major_from_iso(iso: &Isometry3<f64>) -> [f64; 16] {
    let m = iso.to_homogeneous();
    let mut out = [0.0; 16];
    for r in 0..4 {
        for c in 0..4 {
            out[r * 4 + c] = m[(r, c)];
        }
    }
    out
}

/// Row-major 4 × 4 → isometry, if it is a rigid transform (orthonormal rotation, det +1, last
/// row 0 0 0 1, finite) within `tol`. Returns what is wrong otherwise.
pub fn iso_from_row_major(m: &[f64; 16], tol: f64) -> Result<Isometry3<f64>, String> {
    if m.iter().any(|v| !v.is_finite()) {
        return Err("it has a non-finite entry".into());
    }
    let h = Matrix4::from_row_slice(m);
    let last = [h[(3, 0)], h[(3, 1)], h[(3, 2)], h[(3, 3)]];
    if (last[0].abs() + last[1].abs() + last[2].abs() + (last[3] - 1.0).abs()) > tol {
        return Err(format!("its last row is {last:?}, expected [0, 0, 0, 1]"));
    }
    let r: Matrix3<f64> = h.fixed_view::<3, 3>(0, 0).into_owned();
    let err = (r.transpose() * r - Matrix3::identity()).abs().max();
    if err > tol || r.determinant() < 0.0 {
        return Err(format!(
            "its rotation part is not a proper rotation (orthonormality error {err:.2e}, det {:.3})",
            r.determinant()
        ));
    }
    let rot = UnitQuaternion::from_rotation_matrix(&Rotation3::from_matrix_unchecked(r));
    Ok(Isometry3::from_parts(
        Translation3::new(h[(0, 3)], h[(1, 3)], h[(2, 3)]),
        rot,
    ))
}

#[cfg(test)]
mod tests {
    use super::*;
    use nalgebra::Vector3;

    #[test]
    fn row_major_round_trip() {
        let iso = Isometry3::new(Vector3::new(0.1, -0.2, 0.3), Vector3::new(0.3, 0.2, -1.0));
        let m = row_major_from_iso(&iso);
        assert_eq!(m[3], iso.translation.x);
        let back = iso_from_row_major(&m, 1e-9).unwrap();
        assert!((back.to_homogeneous() - iso.to_homogeneous()).abs().max() < 1e-12);
    }

    #[test]
    fn non_rigid_matrices_are_refused() {
        let mut m = row_major_from_iso(&Isometry3::identity());
        m[0] = 2.0;
        assert!(
            iso_from_row_major(&m, 1e-6)
                .unwrap_err()
                .contains("rotation")
        );
        let mut m = row_major_from_iso(&Isometry3::identity());
        m[14] = 1.0;
        assert!(
            iso_from_row_major(&m, 1e-6)
                .unwrap_err()
                .contains("last row")
        );
        let mut m = row_major_from_iso(&Isometry3::identity());
        m[5] = f64::NAN;
        assert!(iso_from_row_major(&m, 1e-6).is_err());
    }
}
