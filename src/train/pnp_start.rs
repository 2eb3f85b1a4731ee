//! A second starting point for the direct alignment of the camera motion, independent of
//! PoseNet (`pose_refine_from = "posenet-and-stereo-pnp"`).
//!
//! The refined pose `refine(PoseNet)` is what the losses use and what PoseNet is taught
//! (`pose_distill`, the pose replay). Started from PoseNet alone, the alignment inherits
//! PoseNet's mistakes outside its basin: on training sequences with stops and speeds up to
//! 2 m/frame an untrained PoseNet's guess is far from the truth, the alignment stays near the
//! guess, and PoseNet is then taught its own guess (measured in the README: with varied speeds
//! the refined motion's validation error was 0.14–0.17 m/frame from the first epoch on,
//! against 0.04 on constant speeds, and PoseNet collapsed to no motion).
//!
//! This module gives the alignment a classical second start: stereo visual odometry
//! ([`crate::eval::odometry::stereo_pnp`]: Lucas–Kanade tracks of the left image at t in the
//! left image at t+1, the frozen stereo network's depths `D_t`, `D_{t+1}`, a RANSAC rigid fit),
//! per sample. [`super::phases::batch_pose`] aligns from both starts and keeps, per sample,
//! the result with the lower photometric cost — so the target never depends on PoseNet alone,
//! and a good PoseNet still wins where it is better. No labels are used.

use nalgebra::Matrix3;
use rayon::prelude::*;

use crate::eval::odometry::lk::{LkPyramid, gray_from_planes};
use crate::eval::odometry::stereo_pnp::{
    MatchSource, PnpFrame, StereoPnpConfig, estimate_stereo_motion,
};
use crate::geometry::isometry_to_pose_vec;
use crate::tensor::Tensor;

/// Luma of sample `i` of an `(N,3,H,W)` image batch ([`gray_from_planes`]).
fn luma(images: &[f32], i: usize, hw: usize) -> Vec<f32> {
    let plane = |c: usize| &images[(3 * i + c) * hw..(3 * i + c + 1) * hw];
    gray_from_planes(plane(0), plane(1), plane(2))
}

/// Stereo-PnP camera motion `[tx, ty, tz, rx, ry, rz]` (`T_{t→t+1}`, the pose convention) per
/// sample of a batch, or `None` where the fit failed (too few tracks or inliers).
///
/// Shapes: `left_t`, `left_t1` `(N,3,H,W)`; `depth_t`, `depth_t1` `(N,1,H,W)` in metres;
/// `k` `(N,3,3)`. `seed` seeds each sample's RANSAC (`seed + i`), so a batch gives the same
/// poses every time.
pub fn stereo_pnp_poses(
    left_t: &Tensor<f32>,
    left_t1: &Tensor<f32>,
    depth_t: &Tensor<f32>,
    depth_t1: &Tensor<f32>,
    k: &Tensor<f32>,
    seed: u64,
) -> Vec<Option<[f32; 6]>> {
    let s = left_t.shape();
    assert!(
        s.len() == 4 && s[1] == 3 && left_t1.shape() == s,
        "stereo_pnp_poses: images {:?} and {:?} must both be (N,3,H,W)",
        s,
        left_t1.shape()
    );
    let (n, h, w) = (s[0], s[2], s[3]);
    assert!(
        depth_t.shape() == [n, 1, h, w] && depth_t1.shape() == [n, 1, h, w],
        "stereo_pnp_poses: depths {:?} and {:?} must be ({n},1,{h},{w})",
        depth_t.shape(),
        depth_t1.shape()
    );
    assert_eq!(
        k.shape(),
        [n, 3, 3],
        "stereo_pnp_poses: K must be ({n},3,3)"
    );
    let hw = h * w;
    let (it, it1, dt, dt1, kd) = (
        left_t.data(),
        left_t1.data(),
        depth_t.data(),
        depth_t1.data(),
        k.data(),
    );
    (0..n)
        .into_par_iter()
        .map(|i| {
            let mut cfg = StereoPnpConfig::default();
            cfg.ransac.seed = seed.wrapping_add(i as u64);
            let prev = LkPyramid::new(&luma(it, i, hw), w, h, cfg.lk.levels);
            let next = LkPyramid::new(&luma(it1, i, hw), w, h, cfg.lk.levels);
            let kk = &kd[9 * i..9 * i + 9];
            let intrinsics = Matrix3::from_fn(|r, c| f64::from(kk[3 * r + c]));
            let frame = PnpFrame {
                width: w,
                height: h,
                intrinsics,
                depth_t: &dt[hw * i..hw * (i + 1)],
                depth_t1: &dt1[hw * i..hw * (i + 1)],
            };
            let source = MatchSource::Lk {
                prev: &prev,
                next: &next,
                initial_flow: None,
            };
            estimate_stereo_motion(&frame, source, None, &cfg)
                .ok()
                .map(|e| isometry_to_pose_vec(&e.motion).map(|v| v as f32))
        })
        .collect()
}
