//! Pyramidal Lucas–Kanade point tracking (Bouguet, "Pyramidal implementation of the Lucas
//! Kanade feature tracker", 2000) with Shi–Tomasi point selection and a forward–backward
//! consistency check, on plain grayscale `f32` images. Pixel correspondences t → t+1 that do
//! not depend on any network: the classical half of the stereo visual-odometry reference
//! ([`super::stereo_pnp`]).
//!
//! Images are row-major `H·W` grayscale slices, pixel centres at integer coordinates (SPEC §0).
//! Everything here is a deterministic function of its inputs (no randomness, no threads).
//!
//! The tracker, for a point p of image I (time t) and image J (time t+1), at every pyramid
//! level ℓ from the coarsest (L−1) to the finest (0), with p_ℓ the point at that level and
//! g_ℓ the displacement guess carried down from level ℓ+1:
//!
//! - gradients (Scharr) I_x, I_y of I_ℓ and the spatial gradient matrix over the
//!   (2r+1)×(2r+1) window W around p_ℓ (bilinear samples of I_ℓ, I_x, I_y at p_ℓ + w):
//!   G = Σ_{w∈W} [I_x², I_x·I_y; I_x·I_y, I_y²];
//! - iterations k = 1…K: the image mismatch b = Σ_w (I_ℓ(p_ℓ+w) − J_ℓ(p_ℓ+w+g_ℓ+d))·[I_x, I_y]ᵀ,
//!   δ = G⁻¹·b, d ← d + δ, stop when ‖δ‖ < ε;
//! - g_{ℓ−1} = (g_ℓ + d) scaled by the size ratio of the two levels.
//!
//! Levels whose shorter side is below 4r are not used (the window would cover most of the
//! image). A point is lost when G's smallest eigenvalue per window pixel is below
//! [`LkConfig::min_eigen`] at level 0 (at a coarser level that level is skipped and the guess
//! passed on unchanged), or when it leaves `[0, W−1]×[0, H−1]`. The forward–backward check
//! tracks the result p̂ from J back to I (starting from −(p̂ − p)) and keeps the track only
//! if the point comes back within [`LkConfig::max_forward_backward_px`] of p.

use crate::data::image::{ImageF32, resize_area_planar};

/// Settings of the pyramidal tracker.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct LkConfig {
    /// Pyramid levels including the full resolution (default 4); fewer are used when a level's
    /// shorter side would be below 4·`window_radius` (or below 8 pixels, where
    /// [`LkPyramid::new`] stops).
    pub levels: usize,
    /// Window half-size r: the window is (2r+1)×(2r+1) pixels at every level (default 3, i.e.
    /// 7×7; on the synthetic 208×64 sequences with ground-truth depth, 21 frame pairs, stereo
    /// PnP's mean translation error was 1.3 % with r = 3 against 2.2 % with r = 4 and 2.4 %
    /// with r = 6: the perspective deformation of a window under forward motion grows with its
    /// size).
    pub window_radius: usize,
    /// Gauss–Newton iterations per level (default 10).
    pub iterations: usize,
    /// Convergence: stop a level when the update ‖δ‖ is below this, pixels (default 0.01).
    pub epsilon_px: f64,
    /// Smallest eigenvalue of G / (2r+1)² (grayscale in [0, 1], gradients per pixel) for a
    /// trackable window (default 1e-6).
    pub min_eigen: f64,
    /// Largest forward–backward error ‖p_back − p‖ of a kept track, pixels (default 0.5).
    pub max_forward_backward_px: f64,
}

impl Default for LkConfig {
    fn default() -> Self {
        Self {
            levels: 4,
            window_radius: 3,
            iterations: 10,
            epsilon_px: 0.01,
            min_eigen: 1e-6,
            max_forward_backward_px: 0.5,
        }
    }
}

/// Settings of the Shi–Tomasi point selection on a grid of cells.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct FeatureConfig {
    /// Cell size in pixels: at most one point per `cell × cell` block (default 3).
    pub cell: usize,
    /// Window half-size of the structure tensor (default 2, a 5×5 window).
    pub window_radius: usize,
    /// Keep a point when its score is at least this fraction of the image's best score
    /// (OpenCV's `qualityLevel`; default 0.01).
    pub quality: f64,
    /// Absolute floor of the score (smallest eigenvalue of the mean structure tensor;
    /// default 1e-6).
    pub min_eigen: f64,
    /// Pixels closer than this to the image border are never selected (default 4).
    pub border: usize,
}

impl Default for FeatureConfig {
    fn default() -> Self {
        Self {
            cell: 3,
            window_radius: 2,
            quality: 0.01,
            min_eigen: 1e-6,
            border: 4,
        }
    }
}

/// Luma of an RGB image, `0.299·R + 0.587·G + 0.114·B`, row-major `H·W`.
pub fn gray_from_rgb(img: &ImageF32) -> Vec<f32> {
    gray_from_planes(img.channel(0), img.channel(1), img.channel(2))
}

/// [`gray_from_rgb`] of three colour planes of equal length (e.g. one sample of an
/// `(N,3,H,W)` batch).
pub fn gray_from_planes(r: &[f32], g: &[f32], b: &[f32]) -> Vec<f32> {
    r.iter()
        .zip(g)
        .zip(b)
        .map(|((r, g), b)| 0.299 * r + 0.587 * g + 0.114 * b)
        .collect()
}

/// One pyramid level: the image and its Scharr gradients, row-major `height·width`.
#[derive(Clone, Debug, PartialEq)]
pub struct PyramidLevel {
    /// Width.
    pub width: usize,
    /// Height.
    pub height: usize,
    /// Intensities.
    pub image: Vec<f32>,
    /// ∂I/∂x per pixel.
    pub grad_x: Vec<f32>,
    /// ∂I/∂y per pixel.
    pub grad_y: Vec<f32>,
}

/// An image pyramid for tracking: level 0 is the input, level ℓ+1 the area (box) resize of
/// level ℓ to ⌊W/2⌋ × ⌊H/2⌋. A point maps between levels by the pixel-centre rule
/// x_ℓ = (x_0 + 0.5)·W_ℓ/W_0 − 0.5 (likewise y). Build it once per frame: the same pyramid
/// serves as I for the pair (t, t+1) and as J for (t−1, t).
#[derive(Clone, Debug, PartialEq)]
pub struct LkPyramid {
    /// Levels, finest first.
    pub levels: Vec<PyramidLevel>,
}

impl LkPyramid {
    /// The pyramid of a `width × height` grayscale image with at most `levels` levels (at
    /// least one; a level is added only while both sides stay ≥ 8).
    ///
    /// Panics if `gray.len() != width·height` or the image is empty.
    pub fn new(gray: &[f32], width: usize, height: usize, levels: usize) -> Self {
        assert_eq!(gray.len(), width * height, "LkPyramid: image size");
        assert!(width > 0 && height > 0, "LkPyramid: empty image");
        let mut out = vec![level(gray.to_vec(), width, height)];
        while out.len() < levels.max(1) {
            let last = out.last().expect("one level");
            let (w, h) = (last.width / 2, last.height / 2);
            if w < 8 || h < 8 {
                break;
            }
            let img = resize_area_planar(&last.image, 1, last.width, last.height, w, h);
            out.push(level(img, w, h));
        }
        LkPyramid { levels: out }
    }

    /// Width of level 0.
    pub fn width(&self) -> usize {
        self.levels[0].width
    }

    /// Height of level 0.
    pub fn height(&self) -> usize {
        self.levels[0].height
    }
}

fn level(image: Vec<f32>, width: usize, height: usize) -> PyramidLevel {
    let (grad_x, grad_y) = scharr(&image, width, height);
    PyramidLevel {
        width,
        height,
        image,
        grad_x,
        grad_y,
    }
}

/// Scharr derivatives normalised to intensity per pixel (a ramp of slope s gives s):
/// ∂x = (3·(I₋₁,₊₁ − I₋₁,₋₁) + 10·(I₀,₊₁ − I₀,₋₁) + 3·(I₊₁,₊₁ − I₊₁,₋₁)) / 32, borders clamped.
fn scharr(img: &[f32], w: usize, h: usize) -> (Vec<f32>, Vec<f32>) {
    let at = |x: isize, y: isize| -> f32 {
        let xc = x.clamp(0, w as isize - 1) as usize;
        let yc = y.clamp(0, h as isize - 1) as usize;
        img[yc * w + xc]
    };
    let mut gx = vec![0.0f32; w * h];
    let mut gy = vec![0.0f32; w * h];
    for y in 0..h as isize {
        for x in 0..w as isize {
            let dx = |yy: isize| at(x + 1, yy) - at(x - 1, yy);
            let dy = |xx: isize| at(xx, y + 1) - at(xx, y - 1);
            let i = y as usize * w + x as usize;
            gx[i] = (3.0 * dx(y - 1) + 10.0 * dx(y) + 3.0 * dx(y + 1)) / 32.0;
            gy[i] = (3.0 * dy(x - 1) + 10.0 * dy(x) + 3.0 * dy(x + 1)) / 32.0;
        }
    }
    (gx, gy)
}

/// Bilinear sample at (x, y), coordinates clamped to the image (border replication).
fn sample(img: &[f32], w: usize, h: usize, x: f64, y: f64) -> f64 {
    let x = x.clamp(0.0, (w - 1) as f64);
    let y = y.clamp(0.0, (h - 1) as f64);
    let (x0, y0) = (x.floor() as usize, y.floor() as usize);
    let (x1, y1) = ((x0 + 1).min(w - 1), (y0 + 1).min(h - 1));
    let (fx, fy) = (x - x0 as f64, y - y0 as f64);
    let v = |xx: usize, yy: usize| f64::from(img[yy * w + xx]);
    let top = v(x0, y0) * (1.0 - fx) + v(x1, y0) * fx;
    let bottom = v(x0, y1) * (1.0 - fx) + v(x1, y1) * fx;
    top * (1.0 - fy) + bottom * fy
}

/// The smallest eigenvalue of the symmetric 2×2 matrix [[a, b], [b, c]].
fn min_eigenvalue(a: f64, b: f64, c: f64) -> f64 {
    0.5 * (a + c) - (0.25 * (a - c) * (a - c) + b * b).sqrt()
}

/// Tracks each point of `prev` (level-0 pixel coordinates) into `next` by pyramidal LK, in
/// one direction. `initial` (one displacement per point, level-0 pixels) seeds the search,
/// zero without it. Returns the tracked position per point, `None` where the point was lost
/// (see the module doc).
///
/// Panics if the two pyramids differ in size or `initial` has another length than `points`.
pub fn track_one_way(
    prev: &LkPyramid,
    next: &LkPyramid,
    points: &[[f64; 2]],
    initial: Option<&[[f64; 2]]>,
    cfg: &LkConfig,
) -> Vec<Option<[f64; 2]>> {
    assert_eq!(
        (prev.width(), prev.height()),
        (next.width(), next.height()),
        "track_one_way: pyramids of different sizes"
    );
    if let Some(init) = initial {
        assert_eq!(init.len(), points.len(), "track_one_way: initial guesses");
    }
    let levels = usable_levels(prev, cfg).min(usable_levels(next, cfg));
    points
        .iter()
        .enumerate()
        .map(|(i, p)| {
            let init = initial.map_or([0.0, 0.0], |g| g[i]);
            track_point(prev, next, levels, *p, init, cfg)
        })
        .collect()
}

/// Levels of `p` the tracker uses: at most `cfg.levels`, and only levels whose shorter side is
/// at least 4r (a coarser level is mostly window border, and misleads the finer ones).
fn usable_levels(p: &LkPyramid, cfg: &LkConfig) -> usize {
    let min_side = 4 * cfg.window_radius.max(1);
    let fit = p
        .levels
        .iter()
        .take_while(|l| l.width.min(l.height) >= min_side)
        .count();
    fit.clamp(1, cfg.levels.max(1))
}

fn track_point(
    prev: &LkPyramid,
    next: &LkPyramid,
    levels: usize,
    p: [f64; 2],
    init: [f64; 2],
    cfg: &LkConfig,
) -> Option<[f64; 2]> {
    if !(p[0].is_finite() && p[1].is_finite() && init[0].is_finite() && init[1].is_finite()) {
        return None;
    }
    let (w0, h0) = (prev.width() as f64, prev.height() as f64);
    let r = cfg.window_radius as isize;
    let window = ((2 * r + 1) * (2 * r + 1)) as f64;
    let top = &prev.levels[levels - 1];
    // Displacement guess at the coarsest level.
    let mut g = [
        init[0] * top.width as f64 / w0,
        init[1] * top.height as f64 / h0,
    ];
    for l in (0..levels).rev() {
        let (li, lj) = (&prev.levels[l], &next.levels[l]);
        let (w, h) = (li.width, li.height);
        let (sx, sy) = (w as f64 / w0, h as f64 / h0);
        let (px, py) = ((p[0] + 0.5) * sx - 0.5, (p[1] + 0.5) * sy - 0.5);
        // Template and gradients over the window; window pixels outside image I are unused.
        let inside = |x: f64, y: f64| {
            (0.0..=(w - 1) as f64).contains(&x) && (0.0..=(h - 1) as f64).contains(&y)
        };
        let mut tpl = Vec::with_capacity(window as usize);
        for dy in -r..=r {
            for dx in -r..=r {
                let (x, y) = (px + dx as f64, py + dy as f64);
                if inside(x, y) {
                    let ix = sample(&li.grad_x, w, h, x, y);
                    let iy = sample(&li.grad_y, w, h, x, y);
                    tpl.push((dx as f64, dy as f64, sample(&li.image, w, h, x, y), ix, iy));
                }
            }
        }
        let mut d = [0.0, 0.0];
        let mut tracked = false;
        for _ in 0..cfg.iterations {
            // G and b over the window pixels whose target in J is inside the image too.
            let (mut gxx, mut gxy, mut gyy, mut bx, mut by) = (0.0, 0.0, 0.0, 0.0, 0.0);
            let mut used = 0usize;
            for &(dx, dy, it, ix, iy) in &tpl {
                let (x, y) = (px + dx + g[0] + d[0], py + dy + g[1] + d[1]);
                if !inside(x, y) {
                    continue;
                }
                let e = it - sample(&lj.image, w, h, x, y);
                gxx += ix * ix;
                gxy += ix * iy;
                gyy += iy * iy;
                bx += e * ix;
                by += e * iy;
                used += 1;
            }
            let det = gxx * gyy - gxy * gxy;
            let enough = 2 * used >= window as usize
                && det > 0.0
                && min_eigenvalue(gxx, gxy, gyy) / used as f64 >= cfg.min_eigen;
            if !enough {
                tracked = false;
                break;
            }
            tracked = true;
            let ddx = (gyy * bx - gxy * by) / det;
            let ddy = (gxx * by - gxy * bx) / det;
            d[0] += ddx;
            d[1] += ddy;
            if !(d[0].is_finite() && d[1].is_finite()) {
                return None;
            }
            if ddx.hypot(ddy) < cfg.epsilon_px {
                break;
            }
        }
        if !tracked {
            if l == 0 {
                return None;
            }
            d = [0.0, 0.0];
        }
        let total = [g[0] + d[0], g[1] + d[1]];
        if l == 0 {
            let q = [p[0] + total[0], p[1] + total[1]];
            let inside = (0.0..=w0 - 1.0).contains(&q[0]) && (0.0..=h0 - 1.0).contains(&q[1]);
            return inside.then_some(q);
        }
        let finer = &prev.levels[l - 1];
        g = [
            total[0] * finer.width as f64 / w as f64,
            total[1] * finer.height as f64 / h as f64,
        ];
    }
    unreachable!("level 0 returns")
}

/// A kept track.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Track {
    /// p in image I (t), level-0 pixels.
    pub from: [f64; 2],
    /// p̂ in image J (t+1).
    pub to: [f64; 2],
    /// ‖p_back − p‖ of the forward–backward check, pixels.
    pub forward_backward_px: f64,
}

/// Tracks `points` from `prev` to `next` and back (see the module doc) and returns the tracks
/// that pass the forward–backward check, in the order of `points`. `initial`: as in
/// [`track_one_way`] (the backward pass starts from minus the forward displacement).
pub fn track_points(
    prev: &LkPyramid,
    next: &LkPyramid,
    points: &[[f64; 2]],
    initial: Option<&[[f64; 2]]>,
    cfg: &LkConfig,
) -> Vec<Track> {
    let forward = track_one_way(prev, next, points, initial, cfg);
    let (idx, fwd): (Vec<usize>, Vec<[f64; 2]>) = forward
        .iter()
        .enumerate()
        .filter_map(|(i, q)| q.map(|q| (i, q)))
        .unzip();
    let back_init: Vec<[f64; 2]> = idx
        .iter()
        .zip(&fwd)
        .map(|(&i, q)| [points[i][0] - q[0], points[i][1] - q[1]])
        .collect();
    let backward = track_one_way(next, prev, &fwd, Some(&back_init), cfg);
    idx.iter()
        .zip(&fwd)
        .zip(&backward)
        .filter_map(|((&i, q), b)| {
            let b = (*b)?;
            let p = points[i];
            let e = (b[0] - p[0]).hypot(b[1] - p[1]);
            (e <= cfg.max_forward_backward_px).then_some(Track {
                from: p,
                to: *q,
                forward_backward_px: e,
            })
        })
        .collect()
}

/// Shi–Tomasi points on a grid: the score of pixel p is the smallest eigenvalue of the mean
/// structure tensor (1/N)·Σ_{w} [I_x², I_x·I_y; I_x·I_y, I_y²] over the (2r+1)² window around
/// p; in each `cell × cell` block the best-scoring pixel (first in raster order on ties) is
/// kept if its score is ≥ max(`quality`·best score of the image, `min_eigen`), it lies at
/// least `border` pixels inside the image and `mask` (if given, row-major `H·W`) allows it.
/// Returns integer pixel positions in raster order of the cells.
///
/// Uses level 0 of `pyramid`. Panics if `mask` has another size than the image.
pub fn select_points(
    pyramid: &LkPyramid,
    mask: Option<&[bool]>,
    cfg: &FeatureConfig,
) -> Vec<[f64; 2]> {
    let l0 = &pyramid.levels[0];
    let (w, h) = (l0.width, l0.height);
    if let Some(m) = mask {
        assert_eq!(m.len(), w * h, "select_points: mask size");
    }
    let r = cfg.window_radius;
    let border = cfg.border.max(r);
    if w <= 2 * border || h <= 2 * border {
        return Vec::new();
    }
    // Box sums of the structure tensor by integral images.
    let products: [Vec<f64>; 3] = [
        l0.grad_x
            .iter()
            .map(|g| f64::from(*g) * f64::from(*g))
            .collect(),
        l0.grad_x
            .iter()
            .zip(&l0.grad_y)
            .map(|(a, b)| f64::from(*a) * f64::from(*b))
            .collect(),
        l0.grad_y
            .iter()
            .map(|g| f64::from(*g) * f64::from(*g))
            .collect(),
    ];
    let integral = |v: &[f64]| -> Vec<f64> {
        let mut s = vec![0.0; (w + 1) * (h + 1)];
        for y in 0..h {
            let mut row = 0.0;
            for x in 0..w {
                row += v[y * w + x];
                s[(y + 1) * (w + 1) + x + 1] = s[y * (w + 1) + x + 1] + row;
            }
        }
        s
    };
    let sums: Vec<Vec<f64>> = products.iter().map(|v| integral(v)).collect();
    let n = ((2 * r + 1) * (2 * r + 1)) as f64;
    let boxed = |s: &[f64], x: usize, y: usize| -> f64 {
        let (x0, y0, x1, y1) = (x - r, y - r, x + r + 1, y + r + 1);
        s[y1 * (w + 1) + x1] - s[y0 * (w + 1) + x1] - s[y1 * (w + 1) + x0] + s[y0 * (w + 1) + x0]
    };
    let mut score = vec![f64::NEG_INFINITY; w * h];
    let mut best = 0.0f64;
    for y in border..h - border {
        for x in border..w - border {
            if mask.is_some_and(|m| !m[y * w + x]) {
                continue;
            }
            let s = min_eigenvalue(
                boxed(&sums[0], x, y) / n,
                boxed(&sums[1], x, y) / n,
                boxed(&sums[2], x, y) / n,
            );
            score[y * w + x] = s;
            best = best.max(s);
        }
    }
    let threshold = (cfg.quality * best).max(cfg.min_eigen);
    let cell = cfg.cell.max(1);
    let mut out = Vec::new();
    for cy in (0..h).step_by(cell) {
        for cx in (0..w).step_by(cell) {
            let mut pick: Option<(usize, usize, f64)> = None;
            for y in cy..(cy + cell).min(h) {
                for x in cx..(cx + cell).min(w) {
                    let s = score[y * w + x];
                    if s >= threshold && pick.is_none_or(|(_, _, b)| s > b) {
                        pick = Some((x, y, s));
                    }
                }
            }
            if let Some((x, y, _)) = pick {
                out.push([x as f64, y as f64]);
            }
        }
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    /// Lattice value noise: a hash of the integer lattice point in [0, 1).
    fn lattice(ix: i64, iy: i64, octave: u64) -> f64 {
        let mut z = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
            ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
            ^ octave.wrapping_mul(0x1656_67B1_9E37_79F9);
        z ^= z >> 31;
        z = z.wrapping_mul(0xBF58_476D_1CE4_E5B9);
        z ^= z >> 29;
        (z >> 11) as f64 / (1u64 << 53) as f64
    }

    /// A continuous, non-periodic texture: smoothstep-interpolated value noise at periods of
    /// 12, 6 and 3 pixels, sampled at (x − shift.0, y − shift.1).
    pub(super) fn texture(w: usize, h: usize, shift: (f64, f64)) -> Vec<f32> {
        let noise = |x: f64, y: f64, period: f64, octave: u64| {
            let (u, v) = (x / period, y / period);
            let (i, j) = (u.floor(), v.floor());
            let s = |t: f64| t * t * (3.0 - 2.0 * t);
            let (a, b) = (s(u - i), s(v - j));
            let l = |di: i64, dj: i64| lattice(i as i64 + di, j as i64 + dj, octave);
            (l(0, 0) * (1.0 - a) + l(1, 0) * a) * (1.0 - b)
                + (l(0, 1) * (1.0 - a) + l(1, 1) * a) * b
        };
        let mut out = vec![0.0f32; w * h];
        for y in 0..h {
            for x in 0..w {
                let (xf, yf) = (x as f64 - shift.0, y as f64 - shift.1);
                let v = 0.5 * noise(xf, yf, 12.0, 0)
                    + 0.3 * noise(xf, yf, 6.0, 1)
                    + 0.2 * noise(xf, yf, 3.0, 2);
                out[y * w + x] = v as f32;
            }
        }
        out
    }

    #[test]
    fn lk_tracks_a_subpixel_translation() {
        let (w, h) = (96, 64);
        let shift = (5.3, -2.6);
        let a = LkPyramid::new(&texture(w, h, (0.0, 0.0)), w, h, 4);
        let b = LkPyramid::new(&texture(w, h, shift), w, h, 4);
        assert_eq!(a.levels.len(), 4, "96×64 → 48×32 → 24×16 → 12×8");
        let pts = select_points(&a, None, &FeatureConfig::default());
        assert!(pts.len() > 100, "{} points", pts.len());
        let tracks = track_points(&a, &b, &pts, None, &LkConfig::default());
        assert!(
            tracks.len() > pts.len() * 8 / 10,
            "{} of {}",
            tracks.len(),
            pts.len()
        );
        let errors: Vec<f64> = tracks
            .iter()
            .map(|t| (t.to[0] - t.from[0] - shift.0).hypot(t.to[1] - t.from[1] - shift.1))
            .collect();
        let mean = errors.iter().sum::<f64>() / errors.len() as f64;
        let max = errors.iter().copied().fold(0.0, f64::max);
        // Bilinear interpolation of the 3-px octave limits the accuracy (the shift is not an
        // exact resampling of the pixels); points whose window the border cuts are the worst.
        assert!(mean < 0.03 && max < 0.25, "mean {mean}, max {max}");
    }

    #[test]
    fn flat_regions_give_no_points_and_masks_are_respected() {
        let (w, h) = (48, 32);
        let flat = LkPyramid::new(&vec![0.5; w * h], w, h, 3);
        assert!(select_points(&flat, None, &FeatureConfig::default()).is_empty());
        let tex = LkPyramid::new(&texture(w, h, (0.0, 0.0)), w, h, 3);
        let mask: Vec<bool> = (0..w * h).map(|i| i % w < w / 2).collect();
        let pts = select_points(&tex, Some(&mask), &FeatureConfig::default());
        assert!(!pts.is_empty());
        assert!(pts.iter().all(|p| (p[0] as usize) < w / 2));
    }
}
