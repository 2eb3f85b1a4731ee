//! Optical flow → colour, the Middlebury convention (Baker et al., `computeColor`): hue from
//! the flow direction on a 55-colour wheel (RY 15, YG 6, GC 4, CB 11, BM 13, MR 6), saturation
//! from the magnitude normalised by the largest valid magnitude (or a given maximum); vectors
//! longer than the maximum are darkened to 75 %, invalid pixels are black.

use std::path::Path;

use crate::data::error::Result;
use crate::data::image::ImageF32;
use crate::data::kitti::FlowMap;

const RY: usize = 15;
const YG: usize = 6;
const GC: usize = 4;
const CB: usize = 11;
const BM: usize = 13;
const MR: usize = 6;
/// Number of colours on the wheel.
pub const NCOLS: usize = RY + YG + GC + CB + BM + MR;

/// The colour wheel, `NCOLS` RGB entries in 0..=255.
pub fn colour_wheel() -> [[f32; 3]; NCOLS] {
    let mut w = [[0.0f32; 3]; NCOLS];
    let mut k = 0;
    let ramp = |i: usize, n: usize| (255 * i / n) as f32;
    for i in 0..RY {
        w[k] = [255.0, ramp(i, RY), 0.0];
        k += 1;
    }
    for i in 0..YG {
        w[k] = [255.0 - ramp(i, YG), 255.0, 0.0];
        k += 1;
    }
    for i in 0..GC {
        w[k] = [0.0, 255.0, ramp(i, GC)];
        k += 1;
    }
    for i in 0..CB {
        w[k] = [0.0, 255.0 - ramp(i, CB), 255.0];
        k += 1;
    }
    for i in 0..BM {
        w[k] = [ramp(i, BM), 0.0, 255.0];
        k += 1;
    }
    for i in 0..MR {
        w[k] = [255.0, 0.0, 255.0 - ramp(i, MR)];
        k += 1;
    }
    w
}

/// The colour of a flow vector already divided by the normalising magnitude.
pub fn flow_colour(wheel: &[[f32; 3]; NCOLS], u: f32, v: f32) -> [f32; 3] {
    let rad = (u * u + v * v).sqrt();
    let a = (-v).atan2(-u) / std::f32::consts::PI;
    let fk = (a + 1.0) / 2.0 * (NCOLS - 1) as f32;
    let k0 = (fk.floor() as usize).min(NCOLS - 1);
    let k1 = (k0 + 1) % NCOLS;
    let f = fk - k0 as f32;
    let mut out = [0.0; 3];
    for (c, o) in out.iter_mut().enumerate() {
        let col0 = wheel[k0][c] / 255.0;
        let col1 = wheel[k1][c] / 255.0;
        let col = (1.0 - f) * col0 + f * col1;
        *o = if rad <= 1.0 {
            1.0 - rad * (1.0 - col)
        } else {
            col * 0.75
        };
    }
    out
}

/// Colours `u, v` (row-major `H·W`) with validity; `max` normalises the magnitude (default:
/// the largest valid magnitude).
pub fn flow_uv_to_image(
    u: &[f32],
    v: &[f32],
    valid: &[bool],
    w: usize,
    h: usize,
    max: Option<f32>,
) -> ImageF32 {
    let wheel = colour_wheel();
    let maxrad = max.unwrap_or_else(|| {
        (0..w * h)
            .filter(|&i| valid[i] && u[i].is_finite() && v[i].is_finite())
            .map(|i| (u[i] * u[i] + v[i] * v[i]).sqrt())
            .fold(0.0f32, f32::max)
    });
    let maxrad = if maxrad > 0.0 { maxrad } else { 1.0 };
    ImageF32::from_fn(w, h, |x, y| {
        let i = y * w + x;
        if valid[i] && u[i].is_finite() && v[i].is_finite() {
            flow_colour(&wheel, u[i] / maxrad, v[i] / maxrad)
        } else {
            [0.0; 3]
        }
    })
}

/// Colours a [`FlowMap`] (see [`flow_uv_to_image`]).
pub fn flow_to_image(flow: &FlowMap, max: Option<f32>) -> ImageF32 {
    flow_uv_to_image(&flow.u, &flow.v, &flow.valid, flow.width, flow.height, max)
}

/// Writes the colour picture of `flow` as an 8-bit PNG.
pub fn save_flow_png(path: impl AsRef<Path>, flow: &FlowMap, max: Option<f32>) -> Result<()> {
    flow_to_image(flow, max).save_png(path)
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn wheel_directions() {
        let w = colour_wheel();
        // Zero flow is white; flow to the right (+u) is red-magenta side of the wheel's end.
        assert_eq!(flow_colour(&w, 0.0, 0.0), [1.0, 1.0, 1.0]);
        // u = −1 (left): a = atan2(0, 1) = 0 → k = 27: cyan-blue region (G and B high, R 0).
        let c = flow_colour(&w, -1.0, 0.0);
        assert!(c[0] < 0.05 && c[2] > 0.9, "{c:?}");
        // v = +1 (down): a = atan2(−1, 0) = −π/2 → k ≈ 13.5: red to yellow (R = 1, B = 0).
        let c = flow_colour(&w, 0.0, 1.0);
        assert!(c[0] > 0.99 && c[2] < 0.01 && c[1] > 0.7, "{c:?}");
        // Out of range is darkened.
        let c = flow_colour(&w, 0.0, 2.0);
        assert!(c[0] <= 0.75 + 1e-6);
    }
}
