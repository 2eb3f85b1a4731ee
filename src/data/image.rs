//! [`ImageF32`]: a planar (CHW) RGB image with values in [0, 1], the form every image takes
//! inside resflow (SPEC §0), plus PNG I/O and resizing.
//!
//! Pixel centres are at integer coordinates (SPEC §0). Resizing from `W` to `W'` maps an output
//! centre `x'` to the input position `x = (x' + 0.5)·W/W' − 0.5`, the exact rule for pixel
//! centres that matches `cx' = s·(cx + 0.5) − 0.5` for the intrinsics.

use std::path::Path;

use super::error::{DataError, Result};
use super::png_io::{read_png, write_png_u8};

/// A planar RGB image: `data[c·H·W + y·W + x]`, `c ∈ {0: R, 1: G, 2: B}`, values in [0, 1].
#[derive(Clone, Debug, PartialEq)]
pub struct ImageF32 {
    /// Width W in pixels.
    pub width: usize,
    /// Height H in pixels.
    pub height: usize,
    /// `3·H·W` samples, channel-major (CHW).
    pub data: Vec<f32>,
}

impl ImageF32 {
    /// A black `width × height` image.
    pub fn new(width: usize, height: usize) -> Self {
        ImageF32 {
            width,
            height,
            data: vec![0.0; 3 * width * height],
        }
    }

    /// Builds an image from `f(x, y) -> [r, g, b]`.
    pub fn from_fn(width: usize, height: usize, f: impl Fn(usize, usize) -> [f32; 3]) -> Self {
        let mut img = Self::new(width, height);
        for y in 0..height {
            for x in 0..width {
                img.set_pixel(x, y, f(x, y));
            }
        }
        img
    }

    /// Wraps CHW data; fails unless `data.len() == 3·width·height`.
    pub fn from_planar(width: usize, height: usize, data: Vec<f32>) -> Result<Self> {
        if data.len() != 3 * width * height {
            return Err(DataError::Config(format!(
                "ImageF32::from_planar: {} samples for 3x{height}x{width}",
                data.len()
            )));
        }
        Ok(ImageF32 {
            width,
            height,
            data,
        })
    }

    /// Number of pixels H·W.
    pub fn pixels(&self) -> usize {
        self.width * self.height
    }

    /// Channel `c` as an `H·W` row-major slice.
    pub fn channel(&self, c: usize) -> &[f32] {
        let n = self.pixels();
        &self.data[c * n..(c + 1) * n]
    }

    /// The `[r, g, b]` value at integer pixel `(x, y)`.
    pub fn pixel(&self, x: usize, y: usize) -> [f32; 3] {
        let n = self.pixels();
        let i = y * self.width + x;
        [self.data[i], self.data[n + i], self.data[2 * n + i]]
    }

    /// Sets the `[r, g, b]` value at integer pixel `(x, y)`.
    pub fn set_pixel(&mut self, x: usize, y: usize, rgb: [f32; 3]) {
        let n = self.pixels();
        let i = y * self.width + x;
        self.data[i] = rgb[0];
        self.data[n + i] = rgb[1];
        self.data[2 * n + i] = rgb[2];
    }

    /// Loads an 8- or 16-bit RGB PNG, scaling to [0, 1] (÷255 or ÷65535).
    ///
    /// Grey, grey+alpha and RGBA files are rejected with [`DataError::Channels`].
    pub fn load_png(path: impl AsRef<Path>) -> Result<Self> {
        let path = path.as_ref();
        let raw = read_png(path, "RGB image")?;
        raw.expect_channels(path, 3, "RGB")?;
        let scale = if raw.bit_depth == 16 {
            1.0 / 65535.0
        } else {
            1.0 / 255.0
        };
        let n = raw.width * raw.height;
        let mut data = vec![0.0f32; 3 * n];
        for i in 0..n {
            for c in 0..3 {
                data[c * n + i] = raw.samples[3 * i + c] as f32 * scale;
            }
        }
        Ok(ImageF32 {
            width: raw.width,
            height: raw.height,
            data,
        })
    }

    /// The 8-bit interleaved RGB bytes `round(clamp(v, 0, 1)·255)` (what [`save_png`] writes).
    ///
    /// [`save_png`]: ImageF32::save_png
    pub fn to_rgb8(&self) -> Vec<u8> {
        let n = self.pixels();
        let mut out = vec![0u8; 3 * n];
        for i in 0..n {
            for c in 0..3 {
                out[3 * i + c] = to_u8(self.data[c * n + i]);
            }
        }
        out
    }

    /// Writes an 8-bit RGB PNG (values clamped to [0, 1], rounded to nearest; NaN → 0).
    pub fn save_png(&self, path: impl AsRef<Path>) -> Result<()> {
        write_png_u8(path.as_ref(), self.width, self.height, 3, &self.to_rgb8())
    }

    /// The image after an 8-bit PNG round trip (each value rounded to a multiple of 1/255).
    pub fn quantized_u8(&self) -> Self {
        ImageF32 {
            width: self.width,
            height: self.height,
            data: self.data.iter().map(|&v| to_u8(v) as f32 / 255.0).collect(),
        }
    }

    /// Area (box-filter) resize to `w × h`: each output pixel is the exact area-weighted mean of
    /// the input pixels its footprint covers (the anti-aliased choice for downsampling).
    pub fn resize_area(&self, w: usize, h: usize) -> Self {
        ImageF32 {
            width: w,
            height: h,
            data: resize_area_planar(&self.data, 3, self.width, self.height, w, h),
        }
    }

    /// Bilinear resize to `w × h` with the pixel-centre rule `x = (x' + 0.5)·W/W' − 0.5`,
    /// clamped to the border.
    pub fn resize_bilinear(&self, w: usize, h: usize) -> Self {
        ImageF32 {
            width: w,
            height: h,
            data: resize_bilinear_planar(&self.data, 3, self.width, self.height, w, h),
        }
    }

    /// Mirror image: `out(x, y) = in(W − 1 − x, y)`.
    pub fn flip_horizontal(&self) -> Self {
        ImageF32 {
            width: self.width,
            height: self.height,
            data: flip_planar(&self.data, 3, self.width, self.height),
        }
    }
}

fn to_u8(v: f32) -> u8 {
    if v.is_nan() {
        0
    } else {
        (v.clamp(0.0, 1.0) * 255.0).round() as u8
    }
}

/// Horizontal mirror of `c` planes of `w × h`.
pub fn flip_planar(data: &[f32], c: usize, w: usize, h: usize) -> Vec<f32> {
    let mut out = vec![0.0; data.len()];
    for row in 0..c * h {
        let src = &data[row * w..(row + 1) * w];
        let dst = &mut out[row * w..(row + 1) * w];
        for x in 0..w {
            dst[x] = src[w - 1 - x];
        }
    }
    out
}

/// Box-filter weights: for each output index, the `(input index, weight)` pairs covering
/// `[o·n/m, (o+1)·n/m)`, weights summing to 1.
fn area_weights(n: usize, m: usize) -> Vec<Vec<(usize, f64)>> {
    let scale = n as f64 / m as f64;
    (0..m)
        .map(|o| {
            let a = o as f64 * scale;
            let b = (o + 1) as f64 * scale;
            let mut taps = Vec::new();
            let first = a.floor() as usize;
            let last = (b.ceil() as usize).min(n);
            for i in first..last {
                let lo = a.max(i as f64);
                let hi = b.min((i + 1) as f64);
                if hi > lo {
                    taps.push((i, (hi - lo) / scale));
                }
            }
            taps
        })
        .collect()
}

/// Area resize of `c` planes from `w × h` to `nw × nh` (separable box filter).
pub fn resize_area_planar(
    data: &[f32],
    c: usize,
    w: usize,
    h: usize,
    nw: usize,
    nh: usize,
) -> Vec<f32> {
    let wx = area_weights(w, nw);
    let wy = area_weights(h, nh);
    let mut out = vec![0.0f32; c * nw * nh];
    let mut tmp = vec![0.0f64; h * nw];
    for ch in 0..c {
        let plane = &data[ch * w * h..(ch + 1) * w * h];
        for y in 0..h {
            for (ox, taps) in wx.iter().enumerate() {
                tmp[y * nw + ox] = taps
                    .iter()
                    .map(|&(i, wt)| wt * plane[y * w + i] as f64)
                    .sum();
            }
        }
        for (oy, taps) in wy.iter().enumerate() {
            for ox in 0..nw {
                let v: f64 = taps.iter().map(|&(j, wt)| wt * tmp[j * nw + ox]).sum();
                out[ch * nw * nh + oy * nw + ox] = v as f32;
            }
        }
    }
    out
}

/// Bilinear taps `(i0, i1, frac)` for each output index, pixel-centre rule, border clamp.
fn bilinear_taps(n: usize, m: usize) -> Vec<(usize, usize, f32)> {
    let scale = n as f64 / m as f64;
    (0..m)
        .map(|o| {
            let x = ((o as f64 + 0.5) * scale - 0.5).clamp(0.0, (n - 1) as f64);
            let i0 = x.floor() as usize;
            let i1 = (i0 + 1).min(n - 1);
            (i0, i1, (x - i0 as f64) as f32)
        })
        .collect()
}

/// Bilinear resize of `c` planes from `w × h` to `nw × nh` (pixel-centre rule).
pub fn resize_bilinear_planar(
    data: &[f32],
    c: usize,
    w: usize,
    h: usize,
    nw: usize,
    nh: usize,
) -> Vec<f32> {
    let tx = bilinear_taps(w, nw);
    let ty = bilinear_taps(h, nh);
    let mut out = vec![0.0f32; c * nw * nh];
    for ch in 0..c {
        let plane = &data[ch * w * h..(ch + 1) * w * h];
        for (oy, &(y0, y1, fy)) in ty.iter().enumerate() {
            for (ox, &(x0, x1, fx)) in tx.iter().enumerate() {
                let top = plane[y0 * w + x0] * (1.0 - fx) + plane[y0 * w + x1] * fx;
                let bot = plane[y1 * w + x0] * (1.0 - fx) + plane[y1 * w + x1] * fx;
                out[ch * nw * nh + oy * nw + ox] = top * (1.0 - fy) + bot * fy;
            }
        }
    }
    out
}

/// For each of `m` output pixels, the index of the source pixel (of `n`) holding its centre:
/// `⌊(o + ½)·n / m⌋`, at most `n − 1`. The one nearest-neighbour rule of the crate (the
/// loader's ground-truth resizes, the inference path's depth, flow and label resizes).
pub fn nearest_index(n: usize, m: usize) -> Vec<usize> {
    (0..m)
        .map(|o| (((o as f64 + 0.5) * n as f64 / m as f64).floor() as usize).min(n - 1))
        .collect()
}

/// A row-major `w × h` plane resized to `nw × nh` by nearest neighbour ([`nearest_index`]).
pub fn resize_nearest<T: Copy>(plane: &[T], w: usize, h: usize, nw: usize, nh: usize) -> Vec<T> {
    let (xs, ys) = (nearest_index(w, nw), nearest_index(h, nh));
    let mut out = Vec::with_capacity(nw * nh);
    for &sy in &ys {
        out.extend(xs.iter().map(|&sx| plane[sy * w + sx]));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn area_resize_by_two_is_block_mean() {
        let img = ImageF32::from_fn(4, 2, |x, y| [x as f32, y as f32, (x + y) as f32]);
        let r = img.resize_area(2, 1);
        assert_eq!(r.pixel(0, 0), [0.5, 0.5, 1.0]);
        assert_eq!(r.pixel(1, 0), [2.5, 0.5, 3.0]);
    }

    #[test]
    fn area_resize_odd_ratio_preserves_mean() {
        let img = ImageF32::from_fn(7, 5, |x, y| [(x * y) as f32, x as f32, y as f32]);
        let r = img.resize_area(3, 2);
        for c in 0..3 {
            let m0: f32 = img.channel(c).iter().sum::<f32>() / 35.0;
            let m1: f32 = r.channel(c).iter().sum::<f32>() / 6.0;
            assert!((m0 - m1).abs() < 1e-5, "{m0} vs {m1}");
        }
    }

    #[test]
    fn bilinear_identity_and_linear_ramp() {
        let img = ImageF32::from_fn(8, 4, |x, _| [x as f32, 0.0, 0.0]);
        assert_eq!(img.resize_bilinear(8, 4), img);
        // Downsample by 2: centre x' maps to 2x' + 0.5, a linear ramp gives exactly that value.
        let r = img.resize_bilinear(4, 2);
        for x in 0..4 {
            assert!((r.pixel(x, 0)[0] - (2.0 * x as f32 + 0.5)).abs() < 1e-6);
        }
    }

    #[test]
    fn flip_twice_is_identity() {
        let img = ImageF32::from_fn(5, 3, |x, y| [x as f32, y as f32, 0.5]);
        let f = img.flip_horizontal();
        assert_eq!(f.pixel(0, 1), img.pixel(4, 1));
        assert_eq!(f.flip_horizontal(), img);
    }
}
