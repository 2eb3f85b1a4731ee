//! KITTI odometry pose files (`poses/SS.txt`: 12 floats a line, the 3×4 row-major
//! camera-to-world matrix of each frame) and `times.txt` (one timestamp in seconds a line),
//! plus the pose algebra the rest of the data layer needs.
//!
//! Convention (SPEC §0): the relative pose `[R|t]_{t,t+1}` maps a point in camera coordinates at
//! `t` to camera coordinates at `t+1`; from camera-to-world matrices `C_t`, `C_{t+1}` it is
//! `C_{t+1}⁻¹·C_t` ([`relative_pose`]). Euler vectors are `[tx, ty, tz, rx, ry, rz]` with
//! `R = Rx(rx)·Ry(ry)·Rz(rz)`.

use std::path::Path;

use nalgebra::{Matrix3, Matrix4, Vector3};

use super::calib::{format_floats, parse_floats, write_text};
use crate::data::error::{DataError, Result};

/// A rigid transform as a homogeneous 4×4 matrix (bottom row `0 0 0 1`).
pub type Pose = Matrix4<f64>;

/// Reads a pose file: one 3×4 row-major matrix per non-empty line.
pub fn read_poses(path: impl AsRef<Path>) -> Result<Vec<Pose>> {
    Ok(read_poses_with_lines(path)?.0)
}

/// [`read_poses`], with the 1-based line number of each pose (blank lines are skipped), for
/// errors that name the line of a pose.
pub fn read_poses_with_lines(path: impl AsRef<Path>) -> Result<(Vec<Pose>, Vec<usize>)> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, "pose file", e))?;
    let (mut out, mut lines) = (Vec::new(), Vec::new());
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        let v = parse_floats::<12>(line, path, i + 1, "pose")?;
        out.push(Matrix4::new(
            v[0], v[1], v[2], v[3], v[4], v[5], v[6], v[7], v[8], v[9], v[10], v[11], 0.0, 0.0,
            0.0, 1.0,
        ));
        lines.push(i + 1);
    }
    Ok((out, lines))
}

/// Writes a pose file (shortest round-trip float text, so reading gives the same bits).
/// Errors on a non-finite entry or a bottom row other than `0 0 0 1`.
pub fn write_poses(path: impl AsRef<Path>, poses: &[Pose]) -> Result<()> {
    let path = path.as_ref();
    let mut text = String::new();
    for (i, p) in poses.iter().enumerate() {
        if p.iter().any(|v| !v.is_finite()) {
            return Err(DataError::invalid(
                path,
                format!("pose {i} has a non-finite entry"),
            ));
        }
        if p[(3, 0)] != 0.0 || p[(3, 1)] != 0.0 || p[(3, 2)] != 0.0 || p[(3, 3)] != 1.0 {
            return Err(DataError::invalid(
                path,
                format!("pose {i} bottom row is not 0 0 0 1"),
            ));
        }
        let row: Vec<f64> = (0..3)
            .flat_map(|r| (0..4).map(move |c| (r, c)))
            .map(|rc| p[rc])
            .collect();
        text.push_str(&format_floats(&row));
        text.push('\n');
    }
    write_text(path, &text)
}

/// Reads `times.txt`: one finite timestamp (seconds) per non-empty line.
pub fn read_times(path: impl AsRef<Path>) -> Result<Vec<f64>> {
    let path = path.as_ref();
    let text = std::fs::read_to_string(path).map_err(|e| DataError::io(path, "times file", e))?;
    let mut out = Vec::new();
    for (i, line) in text.lines().enumerate() {
        if line.trim().is_empty() {
            continue;
        }
        out.push(parse_floats::<1>(line, path, i + 1, "timestamp")?[0]);
    }
    Ok(out)
}

/// Writes `times.txt`.
pub fn write_times(path: impl AsRef<Path>, times: &[f64]) -> Result<()> {
    let path = path.as_ref();
    if let Some(t) = times.iter().find(|t| !t.is_finite()) {
        return Err(DataError::invalid(
            path,
            format!("non-finite timestamp {t}"),
        ));
    }
    let mut text = String::new();
    for t in times {
        text.push_str(&format_floats(&[*t]));
        text.push('\n');
    }
    write_text(path, &text)
}

/// The inverse `[Rᵀ | −Rᵀt]` of a rigid transform.
pub fn rigid_inverse(p: &Pose) -> Pose {
    let r = p.fixed_view::<3, 3>(0, 0).transpose();
    let t = -(r * p.fixed_view::<3, 1>(0, 3));
    let mut out = Pose::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(&r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(&t);
    out
}

/// The relative pose from camera-to-world poses: `C_b⁻¹·C_a`, mapping points in camera `a`
/// coordinates to camera `b` coordinates.
pub fn relative_pose(c2w_a: &Pose, c2w_b: &Pose) -> Pose {
    rigid_inverse(c2w_b) * c2w_a
}

/// Builds `[R|t]` from a rotation and a translation.
pub fn pose_from_rt(r: &Matrix3<f64>, t: &Vector3<f64>) -> Pose {
    let mut out = Pose::identity();
    out.fixed_view_mut::<3, 3>(0, 0).copy_from(r);
    out.fixed_view_mut::<3, 1>(0, 3).copy_from(t);
    out
}

/// Applies a pose to a point: `R·x + t`.
pub fn transform_point(p: &Pose, x: &Vector3<f64>) -> Vector3<f64> {
    p.fixed_view::<3, 3>(0, 0) * x + p.fixed_view::<3, 1>(0, 3)
}

/// `R = Rx(rx)·Ry(ry)·Rz(rz)` (SfMLearner's order).
pub fn euler_to_matrix(rx: f64, ry: f64, rz: f64) -> Matrix3<f64> {
    let (sx, cx) = rx.sin_cos();
    let (sy, cy) = ry.sin_cos();
    let (sz, cz) = rz.sin_cos();
    let mx = Matrix3::new(1.0, 0.0, 0.0, 0.0, cx, -sx, 0.0, sx, cx);
    let my = Matrix3::new(cy, 0.0, sy, 0.0, 1.0, 0.0, -sy, 0.0, cy);
    let mz = Matrix3::new(cz, -sz, 0.0, sz, cz, 0.0, 0.0, 0.0, 1.0);
    mx * my * mz
}

/// The 6-vector `[tx, ty, tz, rx, ry, rz]` of a pose (inverse of [`pose_from_vec`] for
/// `|ry| < π/2`).
pub fn pose_to_vec(p: &Pose) -> [f64; 6] {
    let ry = p[(0, 2)].clamp(-1.0, 1.0).asin();
    let rx = (-p[(1, 2)]).atan2(p[(2, 2)]);
    let rz = (-p[(0, 1)]).atan2(p[(0, 0)]);
    [p[(0, 3)], p[(1, 3)], p[(2, 3)], rx, ry, rz]
}

/// The pose of a 6-vector `[tx, ty, tz, rx, ry, rz]`.
pub fn pose_from_vec(v: &[f64; 6]) -> Pose {
    pose_from_rt(
        &euler_to_matrix(v[3], v[4], v[5]),
        &Vector3::new(v[0], v[1], v[2]),
    )
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn euler_vector_round_trip_and_inverse() {
        let v = [0.1, -0.2, 1.3, 0.01, -0.03, 0.02];
        let p = pose_from_vec(&v);
        let back = pose_to_vec(&p);
        for k in 0..6 {
            assert!((back[k] - v[k]).abs() < 1e-12);
        }
        let id = p * rigid_inverse(&p);
        assert!((id - Pose::identity()).abs().max() < 1e-12);
    }
}
