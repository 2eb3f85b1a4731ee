//! Pose conversions: KITTI rows and 4×4 matrices to isometries; relative poses ↔ trajectories.

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::eval::{EvalError, Result, check};

/// Largest tolerated ‖RᵀR − I‖_max of an input rotation before projection onto SO(3)
/// (KITTI's text poses carry about 6 significant digits).
const ORTHONORMALITY_TOLERANCE: f64 = 1e-3;

/// A 4×4 rigid transform to an isometry. The rotation block is projected onto SO(3)
/// (R = U·Vᵀ from its SVD) to absorb the rounding of text files.
///
/// Errors: non-finite entries; last row not (0, 0, 0, 1); rotation block not orthonormal
/// within 1e-3 or a reflection.
pub fn isometry_from_matrix(m: &Matrix4<f64>) -> Result<Isometry3<f64>> {
    check::finite_f64("pose matrix", m.iter().copied())?;
    let last = m.fixed_view::<1, 4>(3, 0);
    if (last - nalgebra::RowVector4::new(0.0, 0.0, 0.0, 1.0)).amax() > 1e-9 {
        return Err(EvalError::Invalid {
            what: "pose matrix",
            reason: format!("last row must be (0, 0, 0, 1), got {last}"),
        });
    }
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let deviation = (r.transpose() * r - Matrix3::identity()).amax();
    if deviation > ORTHONORMALITY_TOLERANCE || r.determinant() <= 0.0 {
        return Err(EvalError::Invalid {
            what: "pose matrix",
            reason: format!(
                "rotation block is not a rotation (‖RᵀR − I‖ = {deviation:e}, det = {})",
                r.determinant()
            ),
        });
    }
    let svd = r.svd(true, true);
    let (u, v_t) = (svd.u.expect("u computed"), svd.v_t.expect("v computed"));
    let rotation = Rotation3::from_matrix_unchecked(u * v_t);
    let t = Vector3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]);
    Ok(Isometry3::from_parts(
        Translation3::from(t),
        UnitQuaternion::from_rotation_matrix(&rotation),
    ))
}

/// One line of a KITTI poses file (12 numbers, the 3×4 matrix row-major) to an isometry,
/// as [`isometry_from_matrix`].
pub fn isometry_from_kitti_row(row: &[f64; 12]) -> Result<Isometry3<f64>> {
    let mut m = Matrix4::identity();
    for r in 0..3 {
        for c in 0..4 {
            m[(r, c)] = row[4 * r + c];
        }
    }
    isometry_from_matrix(&m)
}

/// Chains relative poses T_k = [R|T]_{k→k+1} into camera-to-world poses with G_0 = I:
/// G_{k+1} = G_k·T_k⁻¹ (camera k+1 seen from camera k is T_k⁻¹). Returns `relative.len() + 1`
/// poses.
pub fn chain_relative_poses(relative: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    let mut poses = Vec::with_capacity(relative.len() + 1);
    let mut g = Isometry3::identity();
    poses.push(g);
    for t in relative {
        g *= t.inverse();
        poses.push(g);
    }
    poses
}

/// Relative poses of a camera-to-world trajectory: T_k = G_{k+1}⁻¹·G_k = [R|T]_{k→k+1}.
/// Returns `trajectory.len() − 1` poses (none for fewer than 2).
pub fn relative_poses(trajectory: &[Isometry3<f64>]) -> Vec<Isometry3<f64>> {
    trajectory
        .windows(2)
        .map(|w| w[1].inverse() * w[0])
        .collect()
}

/// Non-empty, finite poses.
pub(crate) fn check_poses(what: &'static str, poses: &[Isometry3<f64>]) -> Result<()> {
    if poses.is_empty() {
        return Err(EvalError::Empty { what });
    }
    let values = poses.iter().flat_map(|p| {
        let t = p.translation.vector;
        let q = p.rotation.coords;
        [t.x, t.y, t.z, q.x, q.y, q.z, q.w]
    });
    match check::finite_f64(what, values) {
        Err(EvalError::NonFinite { what, index }) => Err(EvalError::NonFinite {
            what,
            index: index / 7,
        }),
        other => other,
    }
}

/// Two pose lists of equal, non-zero length with finite values.
pub(crate) fn check_pair(
    gt_what: &'static str,
    gt: &[Isometry3<f64>],
    pred_what: &'static str,
    pred: &[Isometry3<f64>],
) -> Result<()> {
    check_poses(gt_what, gt)?;
    check_poses(pred_what, pred)?;
    check::len(pred_what, pred.len(), gt.len())
}
