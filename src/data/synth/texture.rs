//! Procedural, band-limited surface textures for the synthetic street scene.
//!
//! A surface's colour is a pure function of the point on the surface (in the surface owner's
//! own frame) and of the filter width `fp` (metres covered by one pixel at that point): lighting
//! is baked into each face as a constant factor, so a point keeps its colour when the camera or
//! the object moves. Texture detail finer than about two pixels is faded out with the footprint
//! (a procedural mip-map) so that images stay smooth at the pixel scale and bilinear warping
//! works; with [`super::SynthConfig::antialias_textures`] off, `fp = 0` and colours are exactly
//! view-independent (brightness constancy holds to the bit) at the price of aliasing far away.

/// An RGB colour in linear [0, 1] units.
pub type Rgb = [f64; 3];

/// The surface patterns of the scene.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum Pattern {
    /// Road asphalt with lane markings (coordinates are world x, z).
    Road {
        /// Lane width in metres.
        lane_width: f64,
    },
    /// Sidewalk paving tiles (top faces) and kerb concrete (side faces).
    Paving,
    /// Plastered facade with a grid of windows.
    Plaster {
        /// Horizontal window spacing, metres.
        window_spacing: f64,
        /// Horizontal offset of the window grid, metres.
        window_offset: f64,
    },
    /// Brick facade with a grid of windows.
    Bricks {
        /// Horizontal window spacing, metres.
        window_spacing: f64,
        /// Horizontal offset of the window grid, metres.
        window_offset: f64,
    },
    /// Car body paint with trim and door seams.
    Paint,
    /// Car cabin: tinted glass with paint-coloured pillars.
    Glass,
    /// Poles: metal with rings.
    Metal,
}

/// A material: a pattern with its colours and noise seed.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Material {
    /// The pattern.
    pub pattern: Pattern,
    /// Main colour.
    pub base: Rgb,
    /// Secondary colour (mortar, markings tint, trim, frames).
    pub alt: Rgb,
    /// Seed of this surface's noise.
    pub seed: u32,
}

/// 64-bit integer hash of a lattice point to [0, 1).
pub fn hash2(ix: i64, iy: i64, seed: u32) -> f64 {
    let mut h = (ix as u64).wrapping_mul(0x9E37_79B9_7F4A_7C15)
        ^ (iy as u64).wrapping_mul(0xC2B2_AE3D_27D4_EB4F)
        ^ (seed as u64 + 1).wrapping_mul(0x1656_67B1_9E37_79F9);
    h ^= h >> 33;
    h = h.wrapping_mul(0xFF51_AFD7_ED55_8CCD);
    h ^= h >> 33;
    h = h.wrapping_mul(0xC4CE_B9FE_1A85_EC53);
    h ^= h >> 33;
    (h >> 11) as f64 / (1u64 << 53) as f64
}

fn fade(t: f64) -> f64 {
    t * t * t * (t * (t * 6.0 - 15.0) + 10.0)
}

/// Value noise in [0, 1] with unit lattice spacing and C² quintic interpolation.
pub fn value_noise(x: f64, y: f64, seed: u32) -> f64 {
    let (fx, fy) = (x.floor(), y.floor());
    let (ix, iy) = (fx as i64, fy as i64);
    let (tx, ty) = (fade(x - fx), fade(y - fy));
    let a = hash2(ix, iy, seed);
    let b = hash2(ix + 1, iy, seed);
    let c = hash2(ix, iy + 1, seed);
    let d = hash2(ix + 1, iy + 1, seed);
    let top = a + (b - a) * tx;
    let bot = c + (d - c) * tx;
    top + (bot - top) * ty
}

/// Smoothstep from `e0` to `e1`.
pub fn smoothstep(e0: f64, e1: f64, x: f64) -> f64 {
    let t = ((x - e0) / (e1 - e0)).clamp(0.0, 1.0);
    t * t * (3.0 - 2.0 * t)
}

/// Level-of-detail weight of a feature of size `lambda` metres under filter width `fp`:
/// 1 when the feature spans ≥ 4 pixels, 0 at ≤ 2 pixels (always 1 when `fp = 0`).
pub fn lod(lambda: f64, fp: f64) -> f64 {
    if fp <= 0.0 {
        1.0
    } else {
        smoothstep(2.0 * fp, 4.0 * fp, lambda)
    }
}

/// Fractal (multi-octave) value noise, zero mean, roughly in [−1, 1]: octaves of wavelength
/// `lambda0 / 2^k`, amplitude `0.55^k`, each faded by [`lod`].
pub fn fbm(x: f64, y: f64, seed: u32, lambda0: f64, octaves: u32, fp: f64) -> f64 {
    let (mut sum, mut norm, mut amp, mut lambda) = (0.0, 0.0, 1.0, lambda0);
    for k in 0..octaves {
        let w = lod(lambda, fp);
        norm += amp;
        if w > 0.0 {
            let n = value_noise(
                x / lambda + 17.3 * k as f64,
                y / lambda - 5.1 * k as f64,
                seed.wrapping_add(k),
            );
            sum += amp * w * (2.0 * n - 1.0);
        }
        amp *= 0.55;
        lambda *= 0.5;
    }
    sum / norm * 1.6
}

/// Fraction of the window `[x − h, x + h]` inside `[a, b]` (box-filtered indicator; a step
/// when `h = 0`).
pub fn box_cov(x: f64, a: f64, b: f64, h: f64) -> f64 {
    if h <= 0.0 {
        return if x >= a && x < b { 1.0 } else { 0.0 };
    }
    let lo = (x - h).max(a);
    let hi = (x + h).min(b);
    ((hi - lo) / (2.0 * h)).clamp(0.0, 1.0)
}

/// Box-filtered coverage of the periodic pulse `[a, b] + k·period`, fading to the duty cycle
/// when the period falls below the filter size.
pub fn periodic_cov(x: f64, period: f64, a: f64, b: f64, h: f64) -> f64 {
    let duty = (b - a) / period;
    let w = lod(period, 2.0 * h);
    if w <= 0.0 {
        return duty;
    }
    let xm = x.rem_euclid(period);
    let hh = h.min(0.5 * period);
    let c: f64 = (-1..=1)
        .map(|k| box_cov(xm + k as f64 * period, a, b, hh))
        .sum();
    duty + w * (c.min(1.0) - duty)
}

fn mix(a: Rgb, b: Rgb, t: f64) -> Rgb {
    [
        a[0] + (b[0] - a[0]) * t,
        a[1] + (b[1] - a[1]) * t,
        a[2] + (b[2] - a[2]) * t,
    ]
}

fn scale(a: Rgb, s: f64) -> Rgb {
    [a[0] * s, a[1] * s, a[2] * s]
}

/// Edge half-width of markings and frames: about one pixel, at least 5 mm.
fn edge(fp: f64) -> f64 {
    fp.max(0.005)
}

/// A window grid over a facade: coverage of glass and of the frame around it.
fn windows(s: f64, t: f64, spacing: f64, offset: f64, fp: f64) -> (f64, f64) {
    let h = edge(fp);
    let floor_h = 3.2;
    // Ground floor (t < 3 m) has no windows: shop fronts are plain.
    let above = box_cov(t, 3.0, 1e9, h);
    let glass = periodic_cov(s - offset, spacing, 0.8, 0.8 + 1.2, h)
        * periodic_cov(t, floor_h, 1.0, 2.4, h)
        * above;
    let frame = periodic_cov(s - offset, spacing, 0.7, 0.7 + 1.4, h)
        * periodic_cov(t, floor_h, 0.9, 2.5, h)
        * above;
    (glass, (frame - glass).max(0.0))
}

impl Material {
    /// Colour at surface coordinates `(s, t)` (metres, in the owner's frame) of face `face`
    /// (lighting factor) with filter width `fp` metres.
    pub fn shade(&self, s: f64, t: f64, face_light: f64, fp: f64) -> Rgb {
        let seed = self.seed;
        let c = match self.pattern {
            Pattern::Road { lane_width } => {
                let n = fbm(s, t, seed, 3.0, 9, fp);
                let speck = fbm(s, t, seed + 101, 0.12, 3, fp);
                let patch = smoothstep(0.2, 0.6, fbm(s, t, seed + 202, 9.0, 2, fp));
                let asphalt = scale(self.base, 1.0 + 0.30 * n + 0.18 * speck - 0.25 * patch);
                let h = edge(fp);
                let lw = lane_width;
                let solid_r = box_cov(s, 0.5 * lw, 0.5 * lw + 0.15, h);
                let solid_l = box_cov(s, -1.5 * lw - 0.15, -1.5 * lw, h);
                let dashed = box_cov(s, -0.5 * lw - 0.075, -0.5 * lw + 0.075, h)
                    * periodic_cov(t, 9.0, 0.0, 3.0, h);
                let paint = (solid_r + solid_l + dashed).min(1.0);
                let wear = 0.85 + 0.15 * fbm(s, t, seed + 303, 0.4, 3, fp);
                mix(asphalt, scale(self.alt, wear), paint)
            }
            Pattern::Paving => {
                let h = edge(fp);
                let tile = 0.5;
                let seam =
                    periodic_cov(s, tile, 0.0, 0.025, h).max(periodic_cov(t, tile, 0.0, 0.025, h));
                let var = (hash2((s / tile).floor() as i64, (t / tile).floor() as i64, seed) - 0.5)
                    * 0.25
                    * lod(tile, fp);
                let n = fbm(s, t, seed + 7, 1.0, 7, fp);
                let stone = scale(self.base, 1.0 + var + 0.15 * n);
                mix(stone, self.alt, seam * 0.8)
            }
            Pattern::Plaster {
                window_spacing,
                window_offset,
            } => {
                let n = fbm(s, t, seed, 2.0, 8, fp);
                let wall = scale(self.base, 1.0 + 0.22 * n);
                let (glass, frame) = windows(s, t, window_spacing, window_offset, fp);
                let refl = fbm(s, t, seed + 55, 1.5, 3, fp);
                let glass_c = scale([0.10, 0.13, 0.17], 1.0 + 0.6 * refl);
                mix(mix(wall, self.alt, frame), glass_c, glass)
            }
            Pattern::Bricks {
                window_spacing,
                window_offset,
            } => {
                let h = edge(fp);
                let (bw, bh) = (0.24, 0.075);
                let row = (t / bh).floor();
                let s2 = s + if (row as i64).rem_euclid(2) == 1 {
                    0.5 * bw
                } else {
                    0.0
                };
                let mortar =
                    periodic_cov(t, bh, 0.0, 0.012, h).max(periodic_cov(s2, bw, 0.0, 0.012, h));
                let var =
                    (hash2((s2 / bw).floor() as i64, row as i64, seed) - 0.5) * 0.35 * lod(bh, fp);
                let n = fbm(s, t, seed + 9, 1.5, 7, fp);
                let brick = scale(self.base, 1.0 + var + 0.12 * n);
                let wall = mix(brick, [0.72, 0.70, 0.66], mortar * 0.85);
                let (glass, frame) = windows(s, t, window_spacing, window_offset, fp);
                let refl = fbm(s, t, seed + 56, 1.5, 3, fp);
                let glass_c = scale([0.09, 0.11, 0.14], 1.0 + 0.6 * refl);
                mix(mix(wall, self.alt, frame), glass_c, glass)
            }
            Pattern::Paint => {
                let h = edge(fp);
                let n = fbm(s, t, seed, 0.8, 7, fp);
                let body = scale(self.base, 1.0 + 0.10 * n);
                // A dark trim band and two door seams (coordinates centred on the box).
                let trim = box_cov(t, 0.05, 0.16, h);
                let seams = box_cov(s, -0.62, -0.60, h) + box_cov(s, 0.55, 0.57, h);
                let dirt = smoothstep(0.1, 0.7, fbm(s, t, seed + 3, 0.3, 4, fp)) * 0.25;
                let c = mix(body, self.alt, (trim + seams).min(1.0));
                scale(c, 1.0 - dirt)
            }
            Pattern::Glass => {
                let refl = fbm(s, t, seed, 1.2, 5, fp);
                scale([0.12, 0.14, 0.17], 1.0 + 0.7 * refl)
            }
            Pattern::Metal => {
                let h = edge(fp);
                let rings = periodic_cov(t, 1.0, 0.0, 0.08, h);
                let n = fbm(s, t, seed, 0.5, 5, fp);
                mix(scale(self.base, 1.0 + 0.1 * n), self.alt, rings)
            }
        };
        let c = scale(c, face_light);
        [
            c[0].clamp(0.0, 1.0),
            c[1].clamp(0.0, 1.0),
            c[2].clamp(0.0, 1.0),
        ]
    }
}

/// Sky colour along the unit world direction `d` (y down): a horizon-to-zenith gradient with
/// soft low-frequency clouds. A function of direction only, consistent with infinite depth.
pub fn sky(d: [f64; 3], seed: u32) -> Rgb {
    let elev = (-d[1]).clamp(-1.0, 1.0);
    let az = d[0].atan2(d[2]);
    let horizon = [0.78, 0.82, 0.86];
    let zenith = [0.36, 0.52, 0.78];
    let base = mix(horizon, zenith, smoothstep(0.0, 0.45, elev));
    let cloud = smoothstep(
        0.45,
        0.8,
        value_noise(az * 5.0, elev * 9.0, seed) * 0.6
            + value_noise(az * 11.0, elev * 20.0, seed + 1) * 0.4,
    );
    let c = mix(base, [0.93, 0.93, 0.95], cloud * 0.8);
    [
        c[0].clamp(0.0, 1.0),
        c[1].clamp(0.0, 1.0),
        c[2].clamp(0.0, 1.0),
    ]
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn noise_is_continuous_and_in_range() {
        for i in 0..200 {
            let x = i as f64 * 0.037 - 3.0;
            let a = value_noise(x, 0.3 * x, 5);
            let b = value_noise(x + 1e-6, 0.3 * x, 5);
            assert!((0.0..=1.0).contains(&a));
            assert!((a - b).abs() < 1e-4);
        }
    }

    #[test]
    fn coverage_is_exact_box_filter() {
        assert!((box_cov(0.5, 0.0, 1.0, 0.1) - 1.0).abs() < 1e-12);
        assert_eq!(box_cov(2.0, 0.0, 1.0, 0.1), 0.0);
        assert!((box_cov(1.0, 0.0, 1.0, 0.1) - 0.5).abs() < 1e-12);
        assert!((periodic_cov(0.0, 1.0, 0.0, 0.5, 0.1) - 0.5).abs() < 1e-12);
        // Huge filter: the duty cycle.
        assert!((periodic_cov(0.3, 1.0, 0.0, 0.25, 10.0) - 0.25).abs() < 1e-12);
    }
}
