//! Direct photometric alignment of the camera motion: the pose that makes the rigid warp of
//! `I_{t+1}` into `t` (SPEC Eq. 2 with the stereo depth `D_t`) match `I_t`, found by robust
//! Gauss–Newton (Levenberg–Marquardt) on the pixel residuals, coarse to fine.
//!
//! This is the classical "direct" visual odometry (DVO, LSD/DSO's tracking front end)
//! expressed with the crate's own rigid flow and warp. It minimises
//!
//! ```text
//! E(ξ) = Σ_p Σ_c ρ_δ( I_t(p)_c − I_{t+1}(p + F^rig(p; D_t, ξ))_c )
//! ```
//!
//! over the pose vector `ξ = [tx, ty, tz, rx, ry, rz]` (the [`pose`](super::pose)
//! convention), with the Huber penalty `ρ_δ` (iteratively reweighted least squares, so
//! moving objects and occlusions count less) and over the pixels whose warp stays inside the
//! image. The Jacobian `∂r/∂ξ` is taken by forward differences of the warp (6 extra warps
//! an iteration; the warps at these sizes cost far less than a network pass).
//!
//! The photometric objective of the paper (Eq. 3, `L_rig`) has its minimum at the true
//! camera motion when the depth is right (`resflow probe-loss` measures it), but a network
//! regressing the pose from two images needs many thousands of steps to find it; the
//! alignment reaches it per pair in a few iterations. The crate uses it, when configured, as
//! a refinement of PoseNet's output (`pose_refine` in the training configuration) and as an
//! odometry method beside PoseNet and stereo-PnP.

use nalgebra::{Matrix6, Vector6};
use rayon::prelude::*;

use super::Z_MIN;
use super::pyramid::{intrinsics_pyramid, pyramid};
use super::warp::WARP_PADDING;
use crate::tensor::kernels::sample::{SampleDims, sample_forward};
use crate::tensor::{Tensor, no_grad};

/// Settings of [`direct_align`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DirectAlignConfig {
    /// Pyramid levels, coarsest first (3: 1/4, 1/2, 1 of the input size). The input's
    /// height and width must be divisible by `2^(levels−1)`.
    pub levels: usize,
    /// Levenberg–Marquardt iterations per level (5).
    pub iterations: usize,
    /// Huber threshold `δ` of the per-channel residual, in image units (0.01 for images in
    /// [0, 1]: quadratic only within ±2.5 grey levels, so the cost is close to the L1
    /// photometric error of the paper and moving objects weigh little; 0.05 gave 1.5–2× the
    /// translation error on generated sequences with ground-truth depth).
    pub huber: f64,
    /// Forward-difference steps of the Jacobian: metres for the translation, radians for the
    /// rotation (0.01, 0.001).
    pub fd_step: [f64; 2],
    /// Pixels nearer than this many pixels to the border after warping are left out (1).
    pub border: f64,
    /// Pixels of `D_t` deeper than this many metres are left out (`f64::INFINITY`: none).
    /// Stereo depth at small resolutions is least reliable at the smallest disparities
    /// (a soft-argmin over a few pixels of disparity overestimates them, so far depths come
    /// out short and would pull the translation short with them).
    pub max_depth: f64,
}

impl Default for DirectAlignConfig {
    fn default() -> Self {
        DirectAlignConfig {
            levels: 3,
            iterations: 5,
            huber: 0.01,
            fd_step: [0.01, 0.001],
            border: 1.0,
            max_depth: f64::INFINITY,
        }
    }
}

/// The result of [`direct_align`] for a batch.
#[derive(Clone, Debug)]
pub struct DirectAlignment {
    /// The aligned pose vectors `(N,6)`.
    pub pose: Tensor<f32>,
    /// Mean Huber cost per used residual at the finest level, at the initial pose (per sample).
    pub cost_init: Vec<f64>,
    /// The same at the aligned pose.
    pub cost_final: Vec<f64>,
}

/// The least decrease of the mean cost that counts as an improvement: below it the change is
/// rounding noise (a textureless image warps to itself up to f32 rounding, ~1e-16), and a
/// step taken on noise would move the pose at random.
const MIN_GAIN: f64 = 1e-10;

fn huber(r: f64, d: f64) -> (f64, f64) {
    // (penalty, IRLS weight)
    let a = r.abs();
    if a <= d {
        (0.5 * r * r, 1.0)
    } else {
        (d * (a - 0.5 * d), d / a)
    }
}

/// The residual `I_t − I_{t+1}(p + F^rig(p; D_t, ξ))` `(N·C·H·W)` and the in-image mask
/// `(N·H·W)` for one pose batch at one level, in one pass per pixel: back-projection by
/// `D_t` and `K⁻¹`, the rigid transform of `ξ` (the [`pose`](super::pose) convention, in f64),
/// projection `K[:2]·[X/z, Y/z, 1]` with `z` clamped at [`Z_MIN`], and the engine's bilinear sampling kernel with
/// the losses' zero padding — the rigid flow and warp of the losses
/// ([`rigid_flow_from_transform`] then [`warp`](super::warp::warp)) without their tensors
/// (the alignment calls this 8 times an iteration; the tensor path cost ~9 ms a call at
/// 4 × 208×64, most of a `cpu-small` training step). A pixel counts when its depth is at most
/// `max_depth` and its warp lands at least `border` pixels inside the image.
fn warp_residual(
    tgt: &Tensor<f32>,
    src: &Tensor<f32>,
    depth: &Tensor<f32>,
    k: &Tensor<f32>,
    pose: &[[f64; 6]],
    border: f64,
    max_depth: f64,
) -> (Vec<f32>, Vec<bool>) {
    let [n, c, h, w] = tgt.dims::<4>("direct_align");
    let hw = h * w;
    let (kd, z) = (k.data(), depth.data());
    let mut pos = vec![(0f32, 0f32); n * hw];
    let mut ok = vec![false; n * hw];
    for i in 0..n {
        let km = nalgebra::Matrix3::from_fn(|r, q| f64::from(kd[9 * i + 3 * r + q]));
        let kinv = km
            .try_inverse()
            .unwrap_or_else(|| panic!("direct_align: K of sample {i} is singular: {km}"));
        let iso = super::pose::pose_vec_to_isometry(&pose[i]);
        let (rot, t) = (iso.rotation.to_rotation_matrix(), iso.translation.vector);
        // R·K⁻¹: then X'(p) = z·(R K⁻¹) p̃ + t, one matrix–vector per pixel
        let rk = rot.matrix() * kinv;
        for y in 0..h {
            for x in 0..w {
                let p = y * w + x;
                let d = f64::from(z[i * hw + p]);
                let q = rk * nalgebra::Vector3::new(x as f64, y as f64, 1.0) * d + t;
                let zc = q.z.max(Z_MIN);
                let (xn, yn) = (q.x / zc, q.y / zc);
                let u = km[(0, 0)] * xn + km[(0, 1)] * yn + km[(0, 2)];
                let v = km[(1, 0)] * xn + km[(1, 1)] * yn + km[(1, 2)];
                pos[i * hw + p] = (u as f32, v as f32);
                ok[i * hw + p] = d <= max_depth
                    && u >= border
                    && v >= border
                    && u <= (w - 1) as f64 - border
                    && v <= (h - 1) as f64 - border;
            }
        }
    }
    let dims = SampleDims { n, c, h, w, p: hw };
    let warped = sample_forward(src.data(), dims, WARP_PADDING, |i, p| pos[i * hw + p]);
    let t = tgt.data();
    let res = t.iter().zip(&warped).map(|(a, b)| a - b).collect();
    (res, ok)
}

/// Aligns `I_{t+1}` to `I_t` through the rigid flow of `D_t`: `tgt = I_t`, `src = I_{t+1}`
/// `(N,C,H,W)`, `depth_t (N,1,H,W)` metres, `k (N,3,3)` at the input size, `init (N,6)` the
/// starting pose (e.g. PoseNet's). Returns the pose minimising the robust photometric error
/// (see the module docs), detached. Each sample is solved on its own; a sample whose
/// alignment does not lower its cost keeps its initial pose.
pub fn direct_align(
    tgt: &Tensor<f32>,
    src: &Tensor<f32>,
    depth_t: &Tensor<f32>,
    k: &Tensor<f32>,
    init: &Tensor<f32>,
    cfg: &DirectAlignConfig,
) -> DirectAlignment {
    let [n, _, _, _] = tgt.dims::<4>("direct_align");
    assert_eq!(
        init.shape(),
        &[n, 6],
        "direct_align: init pose must be ({n},6), got {:?}",
        init.shape()
    );
    assert!(cfg.levels >= 1, "direct_align: levels must be ≥ 1");
    no_grad(|| {
        let levels = cfg.levels;
        let tp = pyramid(&tgt.detach(), levels);
        let sp = pyramid(&src.detach(), levels);
        let dp = pyramid(&depth_t.detach(), levels);
        let kp = intrinsics_pyramid(&k.detach(), levels);
        let mut pose: Vec<[f64; 6]> = (0..n)
            .map(|i| std::array::from_fn(|j| init.data()[i * 6 + j] as f64))
            .collect();
        let init_pose = pose.clone();
        let steps: [f64; 6] = std::array::from_fn(|j| cfg.fd_step[if j < 3 { 0 } else { 1 }]);
        let cost_of = |res: &[f32], ok: &[bool], c: usize, hw: usize, i: usize| {
            let (mut s, mut m) = (0.0, 0usize);
            for ch in 0..c {
                for p in 0..hw {
                    if ok[i * hw + p] {
                        s += huber(res[(i * c + ch) * hw + p] as f64, cfg.huber).0;
                        m += 1;
                    }
                }
            }
            if m == 0 { f64::INFINITY } else { s / m as f64 }
        };
        let mut cost_init = vec![f64::NAN; n];
        let mut cost_final = vec![f64::NAN; n];
        for level in (0..levels).rev() {
            let (t, s, d, kk) = (&tp[level], &sp[level], &dp[level], &kp[level]);
            let [_, c, h, w] = t.dims::<4>("direct_align");
            let hw = h * w;
            let mut lambda = vec![1e-3f64; n];
            if level == 0 {
                let (r0, ok0) = warp_residual(t, s, d, kk, &init_pose, cfg.border, cfg.max_depth);
                for (i, ci) in cost_init.iter_mut().enumerate() {
                    *ci = cost_of(&r0, &ok0, c, hw, i);
                }
            }
            for _ in 0..cfg.iterations {
                let (r, ok) = warp_residual(t, s, d, kk, &pose, cfg.border, cfg.max_depth);
                // forward differences, one pose component at a time for the whole batch (the
                // Jacobian only steers the steps: the cost that accepts them is exact)
                let mut jac: Vec<Vec<f32>> = Vec::with_capacity(6);
                for j in 0..6 {
                    let p: Vec<[f64; 6]> = pose
                        .iter()
                        .map(|q| {
                            let mut q = *q;
                            q[j] += steps[j];
                            q
                        })
                        .collect();
                    let rp = warp_residual(t, s, d, kk, &p, cfg.border, cfg.max_depth).0;
                    let inv = 1.0 / steps[j] as f32;
                    jac.push(rp.iter().zip(&r).map(|(a, b)| (a - b) * inv).collect());
                }
                // each sample's normal equations on its own (in parallel: per sample, the same
                // sums in the same order whatever the thread count)
                let proposal: Vec<Option<[f64; 6]>> = (0..n)
                    .into_par_iter()
                    .map(|i| {
                        let mut hm = Matrix6::<f64>::zeros();
                        let mut g = Vector6::<f64>::zeros();
                        for ch in 0..c {
                            for p in 0..hw {
                                if !ok[i * hw + p] {
                                    continue;
                                }
                                let e = (i * c + ch) * hw + p;
                                let rv = r[e] as f64;
                                let wgt = huber(rv, cfg.huber).1;
                                let jv = Vector6::from_fn(|a, _| jac[a][e] as f64);
                                hm += wgt * jv * jv.transpose();
                                g += wgt * rv * jv;
                            }
                        }
                        let mut damped = hm;
                        for a in 0..6 {
                            damped[(a, a)] += lambda[i] * hm[(a, a)].max(1e-12);
                        }
                        damped.cholesky().map(|ch| {
                            let delta = ch.solve(&(-g));
                            std::array::from_fn(|a| pose[i][a] + delta[a])
                        })
                    })
                    .collect();
                let candidate: Vec<[f64; 6]> = proposal
                    .iter()
                    .zip(&pose)
                    .map(|(p, q)| p.unwrap_or(*q))
                    .collect();
                let (rc, okc) = warp_residual(t, s, d, kk, &candidate, cfg.border, cfg.max_depth);
                for i in 0..n {
                    let before = cost_of(&r, &ok, c, hw, i);
                    let after = cost_of(&rc, &okc, c, hw, i);
                    if proposal[i].is_some() && after < before - MIN_GAIN {
                        pose[i] = candidate[i];
                        lambda[i] = (lambda[i] / 3.0).max(1e-6);
                    } else {
                        lambda[i] *= 4.0;
                    }
                }
            }
            if level == 0 {
                let (r1, ok1) = warp_residual(t, s, d, kk, &pose, cfg.border, cfg.max_depth);
                for (i, cf) in cost_final.iter_mut().enumerate() {
                    *cf = cost_of(&r1, &ok1, c, hw, i);
                }
            }
        }
        // a sample whose cost did not improve keeps its initial pose
        for i in 0..n {
            if !(cost_final[i] < cost_init[i] - MIN_GAIN) {
                pose[i] = init_pose[i];
                cost_final[i] = cost_init[i];
            }
        }
        let flat: Vec<f32> = pose.iter().flatten().map(|v| *v as f32).collect();
        DirectAlignment {
            pose: Tensor::from_vec(flat, &[n, 6]),
            cost_init,
            cost_final,
        }
    })
}

#[cfg(test)]
mod tests {
    use super::*;
    use crate::geometry::{RigidTransform, rigid_flow_from_transform};

    /// The fused residual is the losses' rigid flow + warp (the tensor path it replaces), up to
    /// the f32 rounding of the sample positions.
    #[test]
    fn fused_residual_matches_the_rigid_flow_and_warp_of_the_losses() {
        let (n, c, h, w) = (2, 3, 16, 40);
        let img = |s: f32| {
            Tensor::from_vec(
                (0..n * c * h * w)
                    .map(|j| {
                        let (x, y) = ((j % w) as f32, ((j / w) % h) as f32);
                        0.5 + 0.3 * (0.37 * x + s).sin() * (0.23 * y + 0.5 * s).cos()
                    })
                    .collect(),
                &[n, c, h, w],
            )
        };
        let (tgt, src) = (img(0.0), img(0.7));
        let depth = Tensor::from_vec(
            (0..n * h * w)
                .map(|j| {
                    4.0 + 20.0 * ((j % w) as f32 / w as f32) + 3.0 * ((j / w) % h) as f32 / h as f32
                })
                .collect(),
            &[n, 1, h, w],
        );
        let kk: Vec<f32> = (0..n)
            .flat_map(|_| [24.0, 0.0, 19.5, 0.0, 25.0, 7.5, 0.0, 0.0, 1.0])
            .collect();
        let k = Tensor::from_vec(kk, &[n, 3, 3]);
        let pose = [
            [0.1, -0.02, 0.8, 0.01, -0.02, 0.005],
            [-0.3, 0.05, -0.4, -0.01, 0.03, 0.0],
        ];
        let (fused, ok) = warp_residual(&tgt, &src, &depth, &k, &pose, 1.0, f64::INFINITY);
        let flat: Vec<f32> = pose.iter().flatten().map(|v| *v as f32).collect();
        let tr = RigidTransform::from_pose_vec(&Tensor::from_vec(flat, &[n, 6]));
        let flow = rigid_flow_from_transform(&depth, &tr, &k, Z_MIN);
        let warped = crate::geometry::warp::warp(&src, &flow);
        let (f, hw) = (flow.data(), h * w);
        let (mut agree, mut used) = (0usize, 0usize);
        for i in 0..n {
            for p in 0..hw {
                let (u, v) = (
                    (p % w) as f32 + f[i * 2 * hw + p],
                    (p / w) as f32 + f[i * 2 * hw + hw + p],
                );
                let inside = u >= 1.0 && v >= 1.0 && u <= (w - 2) as f32 && v <= (h - 2) as f32;
                agree += usize::from(inside == ok[i * hw + p]);
                used += usize::from(ok[i * hw + p]);
                for ch in 0..c {
                    let j = (i * c + ch) * hw + p;
                    let reference = tgt.data()[j] - warped.data()[j];
                    assert!(
                        (fused[j] - reference).abs() < 1e-4,
                        "sample {i} pixel {p} channel {ch}: {} vs {reference}",
                        fused[j]
                    );
                }
            }
        }
        assert!(used > hw / 2, "only {used} pixels in view");
        assert!(
            agree + 2 >= n * hw,
            "in-view masks differ at {} pixels",
            n * hw - agree
        );
    }
}
