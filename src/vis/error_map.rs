//! Error pictures: KITTI's flow error map (devkit `errorImage`: the error relative to the
//! outlier thresholds, `min(EPE/3, EPE/(0.05·|F_gt|))`, on a 10-bin log colour scale from blue
//! (≪ threshold) to red (≫ threshold); pixels without ground truth black) and a plain absolute
//! image difference in turbo.

use super::colormap::{Colormap, colorize};
use crate::data::image::ImageF32;
use crate::data::kitti::FlowMap;

/// KITTI devkit log colour bins: `[lo, hi) → RGB` of the normalised error.
const LOG_COLOURS: [(f32, f32, [u8; 3]); 10] = [
    (0.0, 0.0625, [49, 54, 149]),
    (0.0625, 0.125, [69, 117, 180]),
    (0.125, 0.25, [116, 173, 209]),
    (0.25, 0.5, [171, 217, 233]),
    (0.5, 1.0, [224, 243, 248]),
    (1.0, 2.0, [254, 224, 144]),
    (2.0, 4.0, [253, 174, 97]),
    (4.0, 8.0, [244, 109, 67]),
    (8.0, 16.0, [215, 48, 39]),
    (16.0, f32::INFINITY, [165, 0, 38]),
];

/// The KITTI log-colour of a normalised error (1 = at the outlier threshold).
pub fn log_colour(e: f32) -> [f32; 3] {
    let (_, _, c) = LOG_COLOURS
        .iter()
        .find(|(lo, hi, _)| e >= *lo && e < *hi)
        .copied()
        .unwrap_or(LOG_COLOURS[9]);
    [
        c[0] as f32 / 255.0,
        c[1] as f32 / 255.0,
        c[2] as f32 / 255.0,
    ]
}

/// KITTI flow error map of `pred` against `gt` (same size; pixels invalid in `gt` are black,
/// pixels invalid in `pred` count as zero flow).
pub fn flow_error_image(pred: &FlowMap, gt: &FlowMap) -> ImageF32 {
    let w = gt.width;
    ImageF32::from_fn(gt.width, gt.height, |x, y| {
        let i = y * w + x;
        if !gt.valid[i] {
            return [0.0; 3];
        }
        let (pu, pv) = if pred.valid[i] {
            (pred.u[i], pred.v[i])
        } else {
            (0.0, 0.0)
        };
        let (du, dv) = (pu - gt.u[i], pv - gt.v[i]);
        let epe = (du * du + dv * dv).sqrt();
        let mag = (gt.u[i] * gt.u[i] + gt.v[i] * gt.v[i]).sqrt();
        let e = (epe / 3.0).min(20.0 * epe / mag.max(1e-9));
        log_colour(e)
    })
}

/// Per-pixel mean absolute difference of two images over the channels, in turbo with
/// `0 → blue`, `max → red`.
pub fn abs_error_image(a: &ImageF32, b: &ImageF32, max: f32) -> ImageF32 {
    let n = a.pixels();
    let err: Vec<f32> = (0..n)
        .map(|i| {
            (0..3)
                .map(|c| (a.data[c * n + i] - b.data[c * n + i]).abs())
                .sum::<f32>()
                / 3.0
        })
        .collect();
    colorize(
        &err,
        &vec![true; n],
        a.width,
        a.height,
        Colormap::Turbo,
        Some((0.0, max)),
    )
}
