//! Image and depth pyramids by area averaging, with the intrinsics of each level.

use super::camera::scale_intrinsics;
use crate::tensor::{Element, Tensor};

/// The `num_scales` levels of an image or depth pyramid: level `s` is `x (N,C,H,W)`
/// area-averaged over `2^s × 2^s` blocks (`avg_pool2d(2^s, 2^s)` of level 0, which equals
/// TF's `resize_area` and repeated 2×2 averaging), `(N,C,H/2^s,W/2^s)`. Level 0 is `x`
/// itself. `H` and `W` must be divisible by `2^(num_scales−1)`. Differentiable.
pub fn pyramid<T: Element>(x: &Tensor<T>, num_scales: usize) -> Vec<Tensor<T>> {
    let [_, _, h, w] = x.dims::<4>("pyramid");
    let f = 1usize << num_scales.saturating_sub(1);
    assert!(
        h % f == 0 && w % f == 0,
        "pyramid: {h}×{w} is not divisible by {f} ({num_scales} scales)"
    );
    (0..num_scales)
        .map(|s| {
            if s == 0 {
                x.clone()
            } else {
                x.avg_pool2d(1 << s, 1 << s)
            }
        })
        .collect()
}

/// `K_s` for each pyramid level (GeoNet rule, as the reference: fx, fy, cx, cy divided by
/// `2^s`; see [`Intrinsics::at_level`](super::Intrinsics::at_level) for the pixel-centre
/// alternative). `K (N,3,3)` → `num_scales` tensors `(N,3,3)`.
pub fn intrinsics_pyramid<T: Element>(k: &Tensor<T>, num_scales: usize) -> Vec<Tensor<T>> {
    (0..num_scales).map(|s| scale_intrinsics(k, s)).collect()
}
