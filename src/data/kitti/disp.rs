//! KITTI disparity PNGs (devkit `disp_read` / `disp_write`, SPEC §10).
//!
//! 16-bit, 1 channel, `d = value/256`, value 0 = invalid. Writing follows the devkit:
//! valid pixels get `clamp(round(d·256), 1, 65535)` (so a valid disparity below 1/512 px stays
//! valid, as the smallest representable 1/256), invalid pixels 0. Reading gives `d = 0` at
//! invalid pixels; both round trips are bit-exact for quantised maps.

use std::path::Path;

use crate::data::error::{DataError, Result};
use crate::data::image::nearest_index;
use crate::data::png_io::{read_png, write_png_u16};

/// A disparity map in pixels (left image x minus right image x, ≥ 0), row-major `H·W`.
#[derive(Clone, Debug, PartialEq)]
pub struct DispMap {
    /// Width W.
    pub width: usize,
    /// Height H.
    pub height: usize,
    /// Disparity in pixels, `H·W` (0 where invalid).
    pub disp: Vec<f32>,
    /// Which pixels carry ground truth, `H·W`.
    pub valid: Vec<bool>,
}

impl DispMap {
    /// Nearest-neighbour resize ([`nearest_index`]) to `w × h`, values scaled by `w / W`;
    /// mirrored left–right when `flip`.
    pub fn resize_nearest(&self, w: usize, h: usize, flip: bool) -> DispMap {
        let (xs, ys) = (nearest_index(self.width, w), nearest_index(self.height, h));
        let s = w as f32 / self.width as f32;
        let mut out = DispMap::new(w, h);
        for (y, &sy) in ys.iter().enumerate() {
            for x in 0..w {
                let sx = xs[if flip { w - 1 - x } else { x }];
                let i = sy * self.width + sx;
                out.disp[y * w + x] = self.disp[i] * s;
                out.valid[y * w + x] = self.valid[i];
            }
        }
        out
    }

    /// An all-invalid map.
    pub fn new(width: usize, height: usize) -> Self {
        DispMap {
            width,
            height,
            disp: vec![0.0; width * height],
            valid: vec![false; width * height],
        }
    }

    /// Number of valid pixels.
    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|&&b| b).count()
    }

    /// The map after a write + read (valid values to multiples of 1/256, at least 1/256).
    pub fn quantized(&self) -> Self {
        let mut out = self.clone();
        for i in 0..self.disp.len() {
            out.disp[i] = if self.valid[i] {
                encode(self.disp[i]) as f32 / 256.0
            } else {
                0.0
            };
        }
        out
    }

    /// Depth `B·fx / d` in metres (`f32::INFINITY` where invalid), row-major `H·W`.
    pub fn to_depth(&self, fx: f64, baseline: f64) -> Vec<f32> {
        self.disp
            .iter()
            .zip(&self.valid)
            .map(|(&d, &ok)| {
                if ok && d > 0.0 {
                    (baseline * fx / d as f64) as f32
                } else {
                    f32::INFINITY
                }
            })
            .collect()
    }
}

fn encode(d: f32) -> u16 {
    ((d as f64) * 256.0).round().clamp(1.0, 65535.0) as u16
}

/// Reads a KITTI disparity PNG. Errors: missing file, not 16-bit, not 1 channel.
pub fn read_disp_png(path: impl AsRef<Path>) -> Result<DispMap> {
    let path = path.as_ref();
    let raw = read_png(path, "KITTI disparity PNG")?;
    raw.expect_channels(path, 1, "grey")?;
    raw.expect_16bit(path)?;
    let mut out = DispMap::new(raw.width, raw.height);
    for (i, &s) in raw.samples.iter().enumerate() {
        if s > 0 {
            out.disp[i] = s as f32 / 256.0;
            out.valid[i] = true;
        }
    }
    Ok(out)
}

/// Writes a KITTI disparity PNG. Errors: inconsistent lengths, a valid value that is negative
/// or not finite.
pub fn write_disp_png(path: impl AsRef<Path>, disp: &DispMap) -> Result<()> {
    let path = path.as_ref();
    let n = disp.width * disp.height;
    if disp.disp.len() != n || disp.valid.len() != n {
        return Err(DataError::invalid(
            path,
            format!(
                "DispMap {}x{} has disp/valid lengths {}/{}",
                disp.width,
                disp.height,
                disp.disp.len(),
                disp.valid.len()
            ),
        ));
    }
    let mut samples = vec![0u16; n];
    for (i, sample) in samples.iter_mut().enumerate() {
        if disp.valid[i] {
            let d = disp.disp[i];
            if !d.is_finite() || d < 0.0 {
                return Err(DataError::invalid(
                    path,
                    format!(
                        "disparity {d} at valid pixel ({}, {}) (must be finite and ≥ 0)",
                        i % disp.width,
                        i / disp.width
                    ),
                ));
            }
            *sample = encode(d);
        }
    }
    write_png_u16(path, disp.width, disp.height, 1, &samples)
}
