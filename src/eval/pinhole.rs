//! Pinhole-camera helpers shared by [`motion`](super::motion) and
//! [`segment`](super::segment): intrinsics checks, back-projection Ω, bilinear depth sampling.

use nalgebra::{Matrix3, Vector3};

use super::{EvalError, Result, check};

/// Checks K = [[fx, s, cx], [0, fy, cy], [0, 0, 1]] (finite, fx, fy > 0) and returns K⁻¹.
pub(crate) fn inverse_intrinsics(k: &Matrix3<f64>) -> Result<Matrix3<f64>> {
    check::finite_f64("intrinsics K", k.iter().copied())?;
    let bottom_ok = k[(2, 0)] == 0.0 && k[(2, 1)] == 0.0 && k[(2, 2)] == 1.0 && k[(1, 0)] == 0.0;
    if !bottom_ok || k[(0, 0)] <= 0.0 || k[(1, 1)] <= 0.0 {
        return Err(EvalError::Invalid {
            what: "intrinsics K",
            reason: format!("expected [[fx,s,cx],[0,fy,cy],[0,0,1]] with fx, fy > 0, got {k}"),
        });
    }
    k.try_inverse().ok_or_else(|| EvalError::Invalid {
        what: "intrinsics K",
        reason: "singular".into(),
    })
}

/// Ω(D, p) = D·K⁻¹·(x, y, 1)ᵀ.
pub(crate) fn back_project(k_inv: &Matrix3<f64>, x: f64, y: f64, depth: f64) -> Vector3<f64> {
    depth * (k_inv * Vector3::new(x, y, 1.0))
}

/// Whether a depth value is usable (positive; non-finite values are rejected up front).
pub(crate) fn depth_ok(d: f32) -> bool {
    d > 0.0
}

/// The four bilinear taps `(x, y, weight)` of the point (x, y) of a `width × height` grid,
/// pixel centres at integers; `None` outside [0, W−1] × [0, H−1]. Taps past the last row or
/// column clamp to it (with weight 0 exactly there).
pub(crate) fn bilinear_taps(
    width: usize,
    height: usize,
    x: f64,
    y: f64,
) -> Option<[(usize, usize, f64); 4]> {
    let (max_x, max_y) = ((width - 1) as f64, (height - 1) as f64);
    if !(0.0..=max_x).contains(&x) || !(0.0..=max_y).contains(&y) {
        return None;
    }
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(width - 1), (y0 + 1).min(height - 1));
    let (wx, wy) = (x - x0 as f64, y - y0 as f64);
    Some([
        (x0, y0, (1.0 - wx) * (1.0 - wy)),
        (x1, y0, wx * (1.0 - wy)),
        (x0, y1, (1.0 - wx) * wy),
        (x1, y1, wx * wy),
    ])
}

/// `Σ_k w_k·f(D_k)` over the [`bilinear_taps`] of non-zero weight of a row-major depth map;
/// `None` outside the image or when such a tap has no usable depth ([`depth_ok`]).
pub(crate) fn bilinear_depth_sum(
    depth: &[f32],
    width: usize,
    height: usize,
    x: f64,
    y: f64,
    f: impl Fn(f64) -> f64,
) -> Option<f64> {
    let mut sum = 0.0;
    for (tx, ty, w) in bilinear_taps(width, height, x, y)? {
        if w > 0.0 {
            let d = depth[ty * width + tx];
            if !(d.is_finite() && depth_ok(d)) {
                return None;
            }
            sum += w * f(f64::from(d));
        }
    }
    Some(sum)
}

/// Bilinear sample of a row-major depth map at (x, y), pixel centres at integers. `None` when
/// (x, y) is outside [0, W−1] × [0, H−1] or a tap with non-zero weight has invalid depth.
pub(crate) fn sample_depth(
    depth: &[f32],
    width: usize,
    height: usize,
    x: f64,
    y: f64,
) -> Option<f64> {
    bilinear_depth_sum(depth, width, height, x, y, |d| d)
}
