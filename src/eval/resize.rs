//! Bilinear resizing of a prediction to the ground-truth size.

use serde::{Deserialize, Serialize};

/// Where the sample positions of a bilinear resize from width `W` to `W'` lie.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize)]
pub enum ResizeMode {
    /// OpenCV `INTER_LINEAR` / `align_corners=False` (what GeoNet's flow evaluation uses,
    /// `cv2.resize`): pixel x' of the output samples the input at
    /// `x = (x' + 0.5)·W/W' − 0.5`, clamped to [0, W−1]. The default.
    #[default]
    HalfPixel,
    /// `align_corners=True`: `x = x'·(W−1)/(W'−1)` (x = 0 when W' = 1); corner pixel centres
    /// map onto each other.
    AlignCorners,
}

impl ResizeMode {
    /// Input coordinate sampled by output coordinate `dst` when resizing `src_len → dst_len`.
    pub(crate) fn source_coordinate(self, dst: usize, src_len: usize, dst_len: usize) -> f64 {
        let max = (src_len - 1) as f64;
        let x = match self {
            ResizeMode::HalfPixel => (dst as f64 + 0.5) * src_len as f64 / dst_len as f64 - 0.5,
            ResizeMode::AlignCorners if dst_len > 1 => dst as f64 * max / (dst_len - 1) as f64,
            ResizeMode::AlignCorners => 0.0,
        };
        x.clamp(0.0, max)
    }
}

/// Bilinear resize of one row-major channel `src` (`src_w × src_h`) to `dst_w × dst_h`,
/// sample positions as [`ResizeMode`], no anti-aliasing (as `cv2.resize` with
/// `INTER_LINEAR`). Sizes must be non-zero and `src.len() == src_w·src_h`: callers check this
/// (use [`resize_flow`](super::flow::resize_flow) or
/// [`resize_disparity`](super::disparity::resize_disparity) from outside).
pub(crate) fn resize_bilinear(
    src: &[f32],
    src_w: usize,
    src_h: usize,
    dst_w: usize,
    dst_h: usize,
    mode: ResizeMode,
) -> Vec<f32> {
    debug_assert_eq!(src.len(), src_w * src_h);
    let taps = |dst_len: usize, src_len: usize| -> Vec<(usize, usize, f64)> {
        (0..dst_len)
            .map(|d| {
                let x = mode.source_coordinate(d, src_len, dst_len);
                let x0 = x.floor() as usize;
                let x1 = (x0 + 1).min(src_len - 1);
                (x0, x1, x - x0 as f64)
            })
            .collect()
    };
    let xs = taps(dst_w, src_w);
    let ys = taps(dst_h, src_h);
    let mut out = Vec::with_capacity(dst_w * dst_h);
    for &(y0, y1, wy) in &ys {
        let (r0, r1) = (&src[y0 * src_w..][..src_w], &src[y1 * src_w..][..src_w]);
        for &(x0, x1, wx) in &xs {
            let top = f64::from(r0[x0]) * (1.0 - wx) + f64::from(r0[x1]) * wx;
            let bottom = f64::from(r1[x0]) * (1.0 - wx) + f64::from(r1[x1]) * wx;
            out.push((top * (1.0 - wy) + bottom * wy) as f32);
        }
    }
    out
}
