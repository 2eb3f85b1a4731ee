//! KITTI optical-flow PNGs (devkit `flow_read` / `flow_write`, SPEC §10).
//!
//! 16-bit, 3 channels: R = u, G = v, B = valid. Reading: `u = (R − 2¹⁵)/64`,
//! `v = (G − 2¹⁵)/64`, valid where `B > 0`. Writing: `clamp(round(u·64 + 2¹⁵), 0, 65535)`,
//! B = 1 for valid pixels. Invalid pixels are read as `u = v = 0` and written as `(0, 0, 0)`
//! (as in the KITTI ground truth files), so both round trips are bit-exact: PNG → map → PNG
//! for any file whose invalid pixels are zero, and map → PNG → map for any map whose valid
//! values are multiples of 1/64 inside [−512, 511.984375] and whose invalid values are zero.

use std::path::Path;

use crate::data::error::{DataError, Result};
use crate::data::image::nearest_index;
use crate::data::png_io::{read_png, write_png_u16};

/// A dense flow field with a validity mask, row-major `H·W` per array.
///
/// `u` is the displacement along x (columns), `v` along y (rows), in pixels of this map's
/// resolution; `(x, y) → (x + u, y + v)` from the first frame to the second (SPEC §0).
#[derive(Clone, Debug, PartialEq)]
pub struct FlowMap {
    /// Width W.
    pub width: usize,
    /// Height H.
    pub height: usize,
    /// Horizontal flow, `H·W`.
    pub u: Vec<f32>,
    /// Vertical flow, `H·W`.
    pub v: Vec<f32>,
    /// Which pixels carry ground truth, `H·W`.
    pub valid: Vec<bool>,
}

impl FlowMap {
    /// Nearest-neighbour resize ([`nearest_index`]) to `w × h`, `u` scaled by `w / W`, `v` by
    /// `h / H`; mirrored (with `u → −u`) when `flip`.
    pub fn resize_nearest(&self, w: usize, h: usize, flip: bool) -> FlowMap {
        let (xs, ys) = (nearest_index(self.width, w), nearest_index(self.height, h));
        let (su, sv) = (w as f32 / self.width as f32, h as f32 / self.height as f32);
        let mut out = FlowMap::new(w, h);
        for (y, &sy) in ys.iter().enumerate() {
            for x in 0..w {
                let sx = xs[if flip { w - 1 - x } else { x }];
                let i = sy * self.width + sx;
                let o = y * w + x;
                out.u[o] = if flip {
                    -self.u[i] * su
                } else {
                    self.u[i] * su
                };
                out.v[o] = self.v[i] * sv;
                out.valid[o] = self.valid[i];
            }
        }
        out
    }

    /// An all-invalid zero flow of the given size.
    pub fn new(width: usize, height: usize) -> Self {
        let n = width * height;
        FlowMap {
            width,
            height,
            u: vec![0.0; n],
            v: vec![0.0; n],
            valid: vec![false; n],
        }
    }

    /// Number of valid pixels.
    pub fn valid_count(&self) -> usize {
        self.valid.iter().filter(|&&b| b).count()
    }

    /// The map as KITTI would store it: valid values rounded to 1/64 px and clamped to the
    /// 16-bit range, invalid values set to zero (what a write + read gives back).
    pub fn quantized(&self) -> Self {
        let mut out = self.clone();
        for i in 0..self.u.len() {
            if self.valid[i] {
                out.u[i] = decode(encode(self.u[i]));
                out.v[i] = decode(encode(self.v[i]));
            } else {
                out.u[i] = 0.0;
                out.v[i] = 0.0;
            }
        }
        out
    }
}

/// `clamp(round(x·64 + 2¹⁵), 0, 65535)`.
pub fn encode(x: f32) -> u16 {
    ((x as f64) * 64.0 + 32768.0).round().clamp(0.0, 65535.0) as u16
}

/// `(s − 2¹⁵)/64`, exact in f32.
pub fn decode(s: u16) -> f32 {
    (s as f32 - 32768.0) / 64.0
}

/// Reads a KITTI flow PNG. Errors: missing file, not 16-bit, not 3 channels.
pub fn read_flow_png(path: impl AsRef<Path>) -> Result<FlowMap> {
    let path = path.as_ref();
    let raw = read_png(path, "KITTI flow PNG")?;
    raw.expect_channels(path, 3, "R=u, G=v, B=valid")?;
    raw.expect_16bit(path)?;
    let mut flow = FlowMap::new(raw.width, raw.height);
    for i in 0..raw.width * raw.height {
        let (r, g, b) = (
            raw.samples[3 * i],
            raw.samples[3 * i + 1],
            raw.samples[3 * i + 2],
        );
        if b > 0 {
            flow.u[i] = decode(r);
            flow.v[i] = decode(g);
            flow.valid[i] = true;
        }
    }
    Ok(flow)
}

/// Writes a KITTI flow PNG. Errors: inconsistent array lengths, non-finite valid values.
pub fn write_flow_png(path: impl AsRef<Path>, flow: &FlowMap) -> Result<()> {
    let path = path.as_ref();
    let n = flow.width * flow.height;
    if flow.u.len() != n || flow.v.len() != n || flow.valid.len() != n {
        return Err(DataError::invalid(
            path,
            format!(
                "FlowMap {}x{} has u/v/valid lengths {}/{}/{}",
                flow.width,
                flow.height,
                flow.u.len(),
                flow.v.len(),
                flow.valid.len()
            ),
        ));
    }
    let mut samples = vec![0u16; 3 * n];
    for i in 0..n {
        if !flow.valid[i] {
            continue;
        }
        let (u, v) = (flow.u[i], flow.v[i]);
        if !u.is_finite() || !v.is_finite() {
            let (x, y) = (i % flow.width, i / flow.width);
            return Err(DataError::invalid(
                path,
                format!("non-finite flow ({u}, {v}) at valid pixel ({x}, {y})"),
            ));
        }
        samples[3 * i] = encode(u);
        samples[3 * i + 1] = encode(v);
        samples[3 * i + 2] = 1;
    }
    write_png_u16(path, flow.width, flow.height, 3, &samples)
}
