//! Scalar → colour maps for disparity, depth and errors: magma (17 stops of matplotlib's
//! table, linearly interpolated) and turbo (Google's polynomial approximation).

use crate::data::image::ImageF32;
use crate::data::kitti::DispMap;

/// A perceptual colour map.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Colormap {
    /// Black → purple → orange → pale yellow.
    Magma,
    /// Dark blue → cyan → green → yellow → red.
    Turbo,
}

/// Magma at `i/255` for `i = 0, 16, …, 240, 255` (matplotlib's CC0 table).
const MAGMA: [(f32, [f32; 3]); 17] = [
    (0.0, [0.001462, 0.000466, 0.013866]),
    (16.0, [0.039608, 0.031090, 0.133515]),
    (32.0, [0.113094, 0.065492, 0.276784]),
    (48.0, [0.211718, 0.061992, 0.418647]),
    (64.0, [0.316654, 0.071690, 0.485380]),
    (80.0, [0.414709, 0.110431, 0.504662]),
    (96.0, [0.512831, 0.148179, 0.507648]),
    (112.0, [0.613617, 0.181811, 0.498536]),
    (128.0, [0.716387, 0.214982, 0.475290]),
    (144.0, [0.816914, 0.255895, 0.436461]),
    (160.0, [0.904281, 0.319610, 0.388137]),
    (176.0, [0.960949, 0.418323, 0.359630]),
    (192.0, [0.986700, 0.535582, 0.382210]),
    (208.0, [0.996096, 0.653659, 0.446213]),
    (224.0, [0.996898, 0.769591, 0.534892]),
    (240.0, [0.992440, 0.884330, 0.640099]),
    (255.0, [0.987053, 0.991438, 0.749504]),
];

impl Colormap {
    /// The colour of `t ∈ [0, 1]` (clamped; NaN → 0).
    pub fn map(self, t: f32) -> [f32; 3] {
        let t = if t.is_nan() { 0.0 } else { t.clamp(0.0, 1.0) };
        match self {
            Colormap::Magma => {
                let x = t * 255.0;
                let k = MAGMA
                    .iter()
                    .rposition(|(p, _)| *p <= x)
                    .unwrap_or(0)
                    .min(MAGMA.len() - 2);
                let (p0, c0) = MAGMA[k];
                let (p1, c1) = MAGMA[k + 1];
                let f = ((x - p0) / (p1 - p0)).clamp(0.0, 1.0);
                [
                    c0[0] + (c1[0] - c0[0]) * f,
                    c0[1] + (c1[1] - c0[1]) * f,
                    c0[2] + (c1[2] - c0[2]) * f,
                ]
            }
            Colormap::Turbo => {
                let x = t as f64;
                let poly = |c: [f64; 6]| {
                    (c[0] + x * (c[1] + x * (c[2] + x * (c[3] + x * (c[4] + x * c[5])))))
                        .clamp(0.0, 1.0) as f32
                };
                [
                    poly([
                        0.13572138,
                        4.61539260,
                        -42.66032258,
                        132.13108234,
                        -152.94239396,
                        59.28637943,
                    ]),
                    poly([
                        0.09140261,
                        2.19418839,
                        4.84296658,
                        -14.18503333,
                        4.27729857,
                        2.82956604,
                    ]),
                    poly([
                        0.10667330,
                        12.64194608,
                        -60.58204836,
                        110.36276771,
                        -89.90310912,
                        27.34824973,
                    ]),
                ]
            }
        }
    }
}

/// Colours `values` (row-major `H·W`) mapping `range.0 → 0` and `range.1 → 1` (default: the
/// valid minimum and maximum); invalid or non-finite pixels are black.
pub fn colorize(
    values: &[f32],
    valid: &[bool],
    w: usize,
    h: usize,
    map: Colormap,
    range: Option<(f32, f32)>,
) -> ImageF32 {
    let ok = |i: usize| valid[i] && values[i].is_finite();
    let (lo, hi) = range.unwrap_or_else(|| {
        (0..w * h)
            .filter(|&i| ok(i))
            .fold((f32::INFINITY, f32::NEG_INFINITY), |(a, b), i| {
                (a.min(values[i]), b.max(values[i]))
            })
    });
    let span = if hi > lo { hi - lo } else { 1.0 };
    ImageF32::from_fn(w, h, |x, y| {
        let i = y * w + x;
        if ok(i) {
            map.map((values[i] - lo) / span)
        } else {
            [0.0; 3]
        }
    })
}

/// Disparity in magma, `0 → black`, `max` (default: the largest valid disparity) → bright.
pub fn disparity_to_image(d: &DispMap, max: Option<f32>) -> ImageF32 {
    let m = max.unwrap_or_else(|| {
        d.disp
            .iter()
            .zip(&d.valid)
            .filter(|(_, v)| **v)
            .map(|(x, _)| *x)
            .fold(0.0, f32::max)
    });
    colorize(
        &d.disp,
        &d.valid,
        d.width,
        d.height,
        Colormap::Magma,
        Some((0.0, m.max(1e-6))),
    )
}

/// Depth (metres, row-major) as inverse depth in magma: near = bright, `max_depth` and beyond
/// (and non-finite) = dark.
pub fn depth_to_image(depth: &[f32], w: usize, h: usize, min_depth: f32) -> ImageF32 {
    let inv: Vec<f32> = depth
        .iter()
        .map(|&z| {
            if z > 0.0 && z.is_finite() {
                min_depth / z
            } else {
                0.0
            }
        })
        .collect();
    let valid = vec![true; w * h];
    colorize(&inv, &valid, w, h, Colormap::Magma, Some((0.0, 1.0)))
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn maps_hit_their_end_points() {
        assert_eq!(Colormap::Magma.map(0.0), MAGMA[0].1);
        let top = Colormap::Magma.map(1.0);
        assert!((top[0] - 0.987053).abs() < 1e-6 && (top[2] - 0.749504).abs() < 1e-6);
        let mid = Colormap::Magma.map(128.0 / 255.0);
        assert!((mid[0] - 0.716387).abs() < 1e-5);
        // Turbo: bluish at 0, dark red at 1, bright green in the middle.
        let (a, b, m) = (
            Colormap::Turbo.map(0.0),
            Colormap::Turbo.map(1.0),
            Colormap::Turbo.map(0.5),
        );
        assert!(a[2] > a[1] && b[0] > b[1] && b[0] > b[2] && m[1] > 0.8);
    }
}
