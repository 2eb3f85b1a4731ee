//! Back-projection Ω, projection π and the rigid flow of SPEC Eq. 2.
//!
//! Pixel `p = (u, v)` has its centre at integer coordinates (u along W, v along H);
//! `p̃ = [u, v, 1]`. Points are batched as `(N,3,M)` with `M = H·W` in row-major pixel order.

use nalgebra::Matrix3;

use super::pose::RigidTransform;
use crate::tensor::{Element, Tensor};

/// Smallest depth a projected point may have (SPEC §3 choice): `z` is clamped to `≥ 1e-3`
/// before dividing, so points behind the camera do not flip through infinity.
pub const Z_MIN: f64 = 1e-3;

/// The homogeneous pixel grid `p̃ = [u, v, 1]` of an `H×W` image, `(3, H·W)`, row-major
/// pixel order (a constant).
pub fn pixel_grid<T: Element>(h: usize, w: usize) -> Tensor<T> {
    let m = h * w;
    let mut v = vec![0.0; 3 * m];
    for y in 0..h {
        for x in 0..w {
            let i = y * w + x;
            v[i] = x as f64;
            v[m + i] = y as f64;
            v[2 * m + i] = 1.0;
        }
    }
    Tensor::from_f64s(&v, &[3, m])
}

/// `K` broadcast to a batch of `n` (`(1,3,3)` is expanded; `(n,3,3)` is returned as is).
pub(crate) fn k_for_batch<T: Element>(k: &Tensor<T>, n: usize, op: &str) -> Tensor<T> {
    let [kn, a, b] = k.dims::<3>(op);
    assert!(
        a == 3 && b == 3 && (kn == n || kn == 1),
        "{op}: K must be (N,3,3) or (1,3,3) for a batch of {n}, got {:?}",
        k.shape()
    );
    if kn == n {
        k.clone()
    } else {
        k.expand(&[n, 3, 3])
    }
}

/// `K⁻¹ (N,3,3)` as a constant (computed in f64 per batch element). Panics on a singular K.
pub fn inverse_intrinsics<T: Element>(k: &Tensor<T>) -> Tensor<T> {
    let [n, _, _] = k.dims::<3>("inverse_intrinsics");
    let v = k.to_f64_vec();
    let mut out = Vec::with_capacity(9 * n);
    for b in 0..n {
        let m = Matrix3::from_row_slice(&v[b * 9..b * 9 + 9]);
        let inv = m
            .try_inverse()
            .unwrap_or_else(|| panic!("inverse_intrinsics: K of batch element {b} is singular"));
        for i in 0..3 {
            for j in 0..3 {
                out.push(inv[(i, j)]);
            }
        }
    }
    Tensor::from_f64s(&out, &[n, 3, 3])
}

/// Back-projection (SPEC §8) `Ω(D, p) = D(p)·K⁻¹p̃`: the 3-D point of every pixel in camera
/// coordinates. `depth (N,1,H,W)`, `K (N,3,3)` or `(1,3,3)` → `points (N,3,H·W)`.
/// Differentiable in the depth; `K` is a constant here.
pub fn back_project<T: Element>(depth: &Tensor<T>, k: &Tensor<T>) -> Tensor<T> {
    let [n, c, h, w] = depth.dims::<4>("back_project");
    assert_eq!(c, 1, "back_project: depth must be (N,1,H,W)");
    let kinv = inverse_intrinsics(&k_for_batch(k, n, "back_project"));
    let rays = kinv.matmul(&pixel_grid(h, w)); // (N,3,HW)
    rays.mul(&depth.reshape(&[n, 1, h * w]))
}

/// Projection `π(K·X)` of points `(N,3,M)` to pixels `(N,2,M)` (rows u, v):
/// `z = max(Z, z_min)`, `[u, v] = K[:2]·[X/z, Y/z, 1]` — i.e. `u = fx·X/z + cx`,
/// `v = fy·Y/z + cy` for zero skew. Differentiable in the points and in `K`.
pub fn project<T: Element>(points: &Tensor<T>, k: &Tensor<T>, z_min: f64) -> Tensor<T> {
    let [n, c, m] = points.dims::<3>("project");
    assert_eq!(c, 3, "project: points must be (N,3,M)");
    let k = k_for_batch(k, n, "project");
    // clamp from below (gradient passes on the closed interval, as PyTorch's clamp(min));
    // written as `clamp` because the engine's `maximum_scalar` cannot back-propagate into a
    // broadcast rank-0 operand yet
    let z = points.narrow(1, 2, 1).clamp(z_min, f64::INFINITY);
    let xy = points.narrow(1, 0, 2).div(&z);
    let homog = Tensor::cat(&[&xy, &Tensor::ones(&[n, 1, m])], 1);
    k.narrow(1, 0, 2).matmul(&homog)
}

/// Rigid flow (SPEC Eq. 2) of a given transform:
/// `F(p) = π(K·(R·D(p)·K⁻¹p̃ + T)) − p`, with `z` clamped at `z_min`.
/// `depth (N,1,H,W)` of the frame the flow starts from, `K (N,3,3)` or `(1,3,3)`;
/// returns the flow `(N,2,H,W)` in pixels (channel 0 = dx along W, 1 = dy along H).
/// Differentiable in depth and transform.
pub fn rigid_flow_from_transform<T: Element>(
    depth: &Tensor<T>,
    transform: &RigidTransform<T>,
    k: &Tensor<T>,
    z_min: f64,
) -> Tensor<T> {
    let [n, _, h, w] = depth.dims::<4>("rigid_flow");
    assert_eq!(
        transform.batch(),
        n,
        "rigid_flow: {} poses for a batch of {n} depth maps",
        transform.batch()
    );
    let points = transform.transform_points(&back_project(depth, k));
    let uv = project(&points, k, z_min);
    uv.sub(&pixel_grid(h, w).narrow(0, 0, 2))
        .reshape(&[n, 2, h, w])
}

/// Rigid flow (SPEC Eq. 2) from PoseNet's pose vectors: `pose (N,6)` is the target→source
/// motion `[R|T]_{t,t+1}`; `reverse = false` gives `F^rig_{t,t+1}` from `depth = D_t`,
/// `reverse = true` the backward flow `F^rig_{t+1,t}` from `depth = D_{t+1}` and the inverse
/// transform `[R|T]⁻¹` (SPEC §3 choice). `z` is clamped at [`Z_MIN`]. Shapes as in
/// [`rigid_flow_from_transform`]; differentiable in depth and pose.
pub fn rigid_flow<T: Element>(
    depth: &Tensor<T>,
    pose: &Tensor<T>,
    k: &Tensor<T>,
    reverse: bool,
) -> Tensor<T> {
    let tr = RigidTransform::from_pose_vec(pose);
    let tr = if reverse { tr.inverse() } else { tr };
    rigid_flow_from_transform(depth, &tr, k, Z_MIN)
}
