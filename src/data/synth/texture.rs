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
    /// Car body paint with trim and door seams (the flat car look,
    /// [`super::SynthConfig::car_texture`] off).
    Paint,
    /// Car cabin: tinted glass (the flat car look).
    Glass,
    /// Poles: metal with rings.
    Metal,
    /// Detailed car body (the lower box of a car; `base` = paint, `alt` = dark trim): sides
    /// with shaded panels, door gaps, handles, mirrors, a rubbing strip, dark sills and wheel
    /// arches; front and back with bumpers, head or tail lights, a grille or boot lid and a
    /// licence plate; a hood and boot on top. Layout in the box's own frame (see
    /// [`Material::shade_face`]).
    CarBody {
        /// Half extents of the body box (x across, y up/down, z along the car), metres.
        half: [f64; 3],
    },
    /// Detailed car cabin (`base` = paint, `alt` = dark trim): side windows between pillars,
    /// windscreen, rear window with a brake light, painted roof.
    CarCabin {
        /// Half extents of the cabin box, metres.
        half: [f64; 3],
        /// Length of the car's body, metres (places the pillars over the body's door gaps).
        car_length: f64,
    },
    /// Detailed wheel (`base` = tyre colour): on its outer faces a tyre, a rim with spokes
    /// and a hub, dark wheel well in the corners; tread on the others.
    CarWheel {
        /// Half extents of the wheel box, metres (radius = the smaller of y and z).
        half: [f64; 3],
    },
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
    /// Colour at surface coordinates `(s, t)` (metres, in the owner's frame) of a face with
    /// lighting factor `face_light` with filter width `fp` metres. The car patterns, which
    /// depend on the face, are shaded as a side face (face 1, see [`Material::shade_face`]).
    pub fn shade(&self, s: f64, t: f64, face_light: f64, fp: f64) -> Rgb {
        let seed = self.seed;
        let c = match self.pattern {
            Pattern::CarBody { .. } | Pattern::CarCabin { .. } | Pattern::CarWheel { .. } => {
                return self.shade_face(1, s, t, face_light, fp);
            }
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

    /// Colour of face `face` of a box at its face coordinates `(s, t)` (metres), lighting
    /// factor `face_light`, filter width `fp` metres. Faces are numbered `2·axis + (normal
    /// sign > 0)` in the box frame (x across, y down, z forward): 0/1 = the sides (`s` along
    /// z from the back end, `t` up from the bottom), 2 = top (`s` along x, `t` along z from
    /// the back), 3 = bottom, 4 = back, 5 = front (`s` along x, `t` up from the bottom). Only
    /// the car patterns depend on the face; the others are [`Material::shade`].
    pub fn shade_face(&self, face: usize, s: f64, t: f64, face_light: f64, fp: f64) -> Rgb {
        let c = match self.pattern {
            Pattern::CarBody { half } => car_body(self, half, face, s, t, fp),
            Pattern::CarCabin { half, car_length } => {
                car_cabin(self, half, car_length, face, s, t, fp)
            }
            Pattern::CarWheel { half } => car_wheel(self, half, face, s, t, fp),
            _ => return self.shade(s, t, face_light, fp),
        };
        let c = scale(c, face_light);
        [
            c[0].clamp(0.0, 1.0),
            c[1].clamp(0.0, 1.0),
            c[2].clamp(0.0, 1.0),
        ]
    }
}

// ---------------------------------------------------------------------------------------------
// Detailed cars. Every feature is a box-filtered indicator (`box_cov` with the footprint's
// half-width), so it averages out exactly as it shrinks below a pixel; noise is `fbm` (faded
// by `lod`). Coordinates: `u` along the face's first axis, `v` up from the face's bottom.

/// Luminance (Rec. 601 weights).
fn luma(c: Rgb) -> f64 {
    0.299 * c[0] + 0.587 * c[1] + 0.114 * c[2]
}

/// Box-filtered indicator of the rectangle `[u0, u1] × [v0, v1]`.
fn rect(u: f64, v: f64, u0: f64, u1: f64, v0: f64, v1: f64, h: f64) -> f64 {
    box_cov(u, u0, u1, h) * box_cov(v, v0, v1, h)
}

/// `rect` and its mirror image about `u = w/2` (a symmetric pair of lights).
fn rect_pair(u: f64, v: f64, w: f64, u0: f64, u1: f64, v0: f64, v1: f64, h: f64) -> f64 {
    (rect(u, v, u0, u1, v0, v1, h) + rect(u, v, w - u1, w - u0, v0, v1, h)).min(1.0)
}

/// Black plastic (bumpers, sills, seals).
const PLASTIC: Rgb = [0.085, 0.085, 0.09];
/// Near-black of wheel wells and gaps.
const SHADOW: Rgb = [0.03, 0.03, 0.03];
/// Lit head lights / reverse lights.
const LAMP: Rgb = [0.93, 0.93, 0.88];
/// Tail light red.
const TAIL: Rgb = [0.70, 0.05, 0.04];
/// Licence plate white.
const PLATE: Rgb = [0.88, 0.88, 0.84];
/// Polished metal (rims, chrome strips).
const CHROME: Rgb = [0.66, 0.67, 0.69];

/// A trim colour that stands out from the paint: chrome on dark paint, black on light paint.
fn contrast(paint: Rgb) -> Rgb {
    if luma(paint) < 0.3 { CHROME } else { PLASTIC }
}

/// 3×5 glyphs (digits and a few letters), bit `3·row + col`, row 0 at the top.
const GLYPHS: [u16; 16] = [
    0b111_101_101_101_111, // 0
    0b111_010_010_011_010, // 1
    0b111_001_111_100_111, // 2
    0b111_100_111_100_111, // 3
    0b100_100_111_101_101, // 4
    0b111_100_111_001_111, // 5
    0b111_101_111_001_111, // 6
    0b010_010_010_100_111, // 7
    0b111_101_111_101_111, // 8
    0b111_100_111_101_111, // 9
    0b101_101_111_101_010, // A
    0b011_101_011_101_011, // B
    0b111_001_001_001_111, // C
    0b111_001_011_001_111, // E
    0b101_101_111_101_101, // H
    0b101_111_111_101_101, // M
];

/// A licence plate (0.52 × 0.11 m) with its lower left corner at `(u0, v0)`: coverage of the
/// plate, of its dark glyphs (7 characters from `seed`) and of its blue band.
fn plate(u: f64, v: f64, u0: f64, v0: f64, seed: u32, h: f64) -> (f64, f64, f64) {
    let (pw, ph) = (0.52, 0.11);
    if u < u0 - h || u > u0 + pw + h || v < v0 - h || v > v0 + ph + h {
        return (0.0, 0.0, 0.0);
    }
    let cover = rect(u, v, u0, u0 + pw, v0, v0 + ph, h);
    let band = rect(u, v, u0, u0 + 0.045, v0, v0 + ph, h);
    let (cw, rh, pitch, x0, top) = (0.016, 0.015, 0.064, u0 + 0.065, v0 + 0.093);
    let mut ink = 0.0;
    for k in 0..7 {
        let cx = x0 + pitch * k as f64;
        if u + h < cx || u - h > cx + 3.0 * cw {
            continue;
        }
        let g = GLYPHS[(hash2(k, 7, seed) * 16.0) as usize % 16];
        for bit in 0..15 {
            if g >> bit & 1 == 1 {
                let (row, col) = ((bit / 3) as f64, (bit % 3) as f64);
                ink += rect(
                    u,
                    v,
                    cx + col * cw,
                    cx + (col + 1.0) * cw,
                    top - (row + 1.0) * rh,
                    top - row * rh,
                    h,
                );
            }
        }
    }
    (cover, ink.min(1.0), band)
}

/// Tinted glass with a baked sky reflection: dark below, lighter towards the top (`rise` in
/// [0, 1]), with soft cloud-like streaks.
fn glass(u: f64, v: f64, rise: f64, sky: f64, seed: u32, fp: f64) -> Rgb {
    let dark = [0.06, 0.07, 0.09];
    let refl = [0.50, 0.55, 0.62];
    let streak = fbm(u + 0.6 * v, v, seed, 0.9, 3, fp);
    let k = (sky * smoothstep(0.0, 1.0, rise) + 0.18 * streak).clamp(0.0, 0.9);
    mix(dark, refl, k)
}

/// Door lines along a car of length `l` (from its back end): the rear door's rear edge, the
/// B pillar and the front door's front edge.
fn door_lines(l: f64) -> [f64; 3] {
    use super::scene::{CAR_CABIN_CENTRE, CAR_CABIN_HALF, CAR_WHEEL_INSET};
    let d0 = CAR_WHEEL_INSET + 0.42;
    let d2 = l * (0.5 + CAR_CABIN_CENTRE + CAR_CABIN_HALF) + 0.04;
    [d0, 0.5 * (d0 + d2), d2]
}

fn car_body(m: &Material, half: [f64; 3], face: usize, s: f64, t: f64, fp: f64) -> Rgb {
    use super::scene::{
        CAR_BODY_CLEARANCE, CAR_CABIN_CENTRE, CAR_CABIN_HALF, CAR_WHEEL_INSET, CAR_WHEEL_RADIUS,
    };
    let h = edge(fp);
    let (w, hh, l) = (2.0 * half[0], 2.0 * half[1], 2.0 * half[2]);
    let seed = m.seed;
    let paint = m.base;
    let trim = contrast(paint);
    let grain = 1.0 + 0.06 * fbm(s, t, seed, 0.8, 5, fp);
    match face {
        0 | 1 => {
            let (u, v) = (s, t);
            let doors = door_lines(l);
            // Panels (quarter, rear door, front door, wing) shaded like different reflections.
            let edges = [-1.0, doors[0], doors[1], doors[2], l + 1.0];
            let mut panel = 0.0;
            for k in 0..4 {
                let f = 0.76 + 0.48 * hash2(k, face as i64, seed);
                panel += f * box_cov(u, edges[k as usize], edges[k as usize + 1], h);
            }
            // The shoulder line: sky reflected above, the street below; darker towards the sill.
            let shoulder = 0.80 + 0.42 * box_cov(v, 0.60 * hh, 1e9, h.max(0.015));
            let low = 0.72 + 0.28 * smoothstep(0.05, 0.45, v);
            // Reflections of the street, stretched along the car.
            let refl = 1.0 + 0.22 * fbm(0.5 * s, 2.0 * t, seed + 21, 0.45, 3, fp);
            let mut c = scale(paint, panel * shoulder * low * refl * grain);
            // The window line's seal.
            c = mix(c, trim, 0.9 * box_cov(v, hh - 0.045, 1e9, h));
            // Rubbing strip between the arches, handles, gaps, mirror.
            let strip = rect(u, v, 1.2, l - 1.2, 0.30, 0.35, h);
            c = mix(c, trim, 0.85 * strip);
            for &d in &doors[..2] {
                c = mix(
                    c,
                    trim,
                    0.9 * rect(u, v, d + 0.10, d + 0.28, 0.58, 0.635, h),
                );
            }
            let gaps: f64 = doors
                .iter()
                .map(|&d| box_cov(u, d - 0.012, d + 0.012, h))
                .sum::<f64>()
                * box_cov(v, 0.10, hh - 0.02, h);
            c = mix(c, SHADOW, 0.9 * gaps.min(1.0));
            let mirror = rect(u, v, doors[2] - 0.26, doors[2] - 0.03, hh - 0.15, hh, h);
            c = mix(c, PLASTIC, 0.95 * mirror);
            // Bumper corners, head and tail light wrap-arounds.
            let bumper = (box_cov(u, -1.0, 0.28, h) + box_cov(u, l - 0.28, l + 1.0, h))
                * box_cov(v, 0.06, 0.34, h);
            c = mix(c, PLASTIC, 0.9 * bumper);
            c = mix(c, TAIL, rect(u, v, -1.0, 0.10, 0.50, 0.70, h));
            c = mix(c, LAMP, 0.9 * rect(u, v, l - 0.12, l + 1.0, 0.48, 0.62, h));
            // Dark sill, dirt, and the wheel arches over everything.
            c = mix(c, PLASTIC, 0.85 * box_cov(v, -1.0, 0.10, h));
            let dirt = smoothstep(0.1, 0.7, fbm(s, t, seed + 3, 0.3, 4, fp)) * 0.12;
            c = scale(c, 1.0 - dirt * (1.0 - smoothstep(0.0, 0.5, v)));
            let vw = CAR_WHEEL_RADIUS - CAR_BODY_CLEARANCE;
            for uw in [CAR_WHEEL_INSET, l - CAR_WHEEL_INSET] {
                let r = ((u - uw).powi(2) + (v - vw).powi(2)).sqrt();
                c = mix(
                    c,
                    SHADOW,
                    0.95 * box_cov(r, -1.0, CAR_WHEEL_RADIUS + 0.09, h),
                );
            }
            c
        }
        4 | 5 => {
            // Seen from outside, the front face's x runs right to left: mirror it so that the
            // plate reads left to right.
            let (u, v) = (if face == 5 { w - s } else { s }, t);
            let shoulder = 0.88 + 0.26 * box_cov(v, 0.64 * hh, 1e9, h.max(0.015));
            let low = 0.75 + 0.25 * smoothstep(0.05, 0.45, v);
            let mut c = scale(paint, shoulder * low * grain);
            let (plate_v, bumper_top) = if face == 5 {
                (0.15, 0.30)
            } else {
                (0.38, 0.32)
            };
            c = mix(c, PLASTIC, 0.92 * box_cov(v, 0.03, bumper_top, h));
            if face == 5 {
                // Front: lower air intake, grille with slats, head lights, indicators.
                c = mix(
                    c,
                    SHADOW,
                    0.9 * rect(u, v, 0.25 * w, 0.75 * w, 0.05, 0.13, h),
                );
                let grille = rect(u, v, 0.30 * w, 0.70 * w, 0.36, 0.58, h);
                let slats = periodic_cov(v - 0.36, 0.055, 0.0, 0.018, h);
                c = mix(c, mix(SHADOW, CHROME, 0.6 * slats), 0.95 * grille);
                let lights = rect_pair(u, v, w, 0.04 * w, 0.27 * w, 0.44, 0.62, h);
                c = mix(c, [0.55, 0.57, 0.60], lights);
                let lamps = rect_pair(u, v, w, 0.07 * w, 0.18 * w, 0.47, 0.59, h);
                c = mix(c, LAMP, lamps);
                let ind = rect_pair(u, v, w, 0.06 * w, 0.20 * w, 0.37, 0.42, h);
                c = mix(c, [0.90, 0.55, 0.10], 0.9 * ind);
            } else {
                // Back: boot lid outline, tail lights with reverse lamps, reflectors, badge.
                let lid = (rect(u, v, 0.26 * w, 0.74 * w, 0.345, 0.36, h)
                    + (box_cov(u, 0.265 * w - 0.01, 0.265 * w + 0.01, h)
                        + box_cov(u, 0.735 * w - 0.01, 0.735 * w + 0.01, h))
                        * box_cov(v, 0.35, hh - 0.03, h))
                .min(1.0);
                c = mix(c, SHADOW, 0.85 * lid);
                let lights = rect_pair(u, v, w, 0.03 * w, 0.25 * w, 0.48, 0.70, h);
                c = mix(c, TAIL, lights);
                let bright = rect_pair(u, v, w, 0.05 * w, 0.17 * w, 0.58, 0.66, h);
                c = mix(c, [0.95, 0.22, 0.16], bright);
                let reverse = rect_pair(u, v, w, 0.18 * w, 0.24 * w, 0.50, 0.57, h);
                c = mix(c, LAMP, 0.9 * reverse);
                let refl = rect_pair(u, v, w, 0.05 * w, 0.16 * w, 0.19, 0.23, h);
                c = mix(c, TAIL, 0.9 * refl);
                c = mix(
                    c,
                    CHROME,
                    0.9 * rect(u, v, 0.46 * w, 0.54 * w, 0.56, 0.60, h),
                );
            }
            let (cover, ink, band) = plate(u, v, 0.5 * w - 0.26, plate_v, seed + 77, h);
            c = mix(c, PLATE, 0.95 * cover);
            c = mix(c, [0.10, 0.20, 0.55], band);
            c = mix(c, [0.05, 0.05, 0.06], 0.9 * ink);
            c = mix(c, PLASTIC, 0.85 * box_cov(v, -1.0, 0.03, h));
            c
        }
        2 => {
            // Top: boot behind the cabin, hood in front of it with creases, a dark cowl at the
            // windscreen's foot and the hood's panel gaps.
            let (u, tz) = (s, t);
            let c0 = l * (0.5 + CAR_CABIN_CENTRE - CAR_CABIN_HALF);
            let c1 = l * (0.5 + CAR_CABIN_CENTRE + CAR_CABIN_HALF);
            let sky = 1.0 + 0.22 * fbm(s, t, seed + 11, 1.1, 3, fp);
            let mut c = scale(paint, 1.05 * sky * grain);
            let creases = (box_cov(u, 0.28 * w - 0.012, 0.28 * w + 0.012, h)
                + box_cov(u, 0.72 * w - 0.012, 0.72 * w + 0.012, h))
                * box_cov(tz, c1, l, h);
            c = scale(c, 1.0 - 0.35 * creases);
            let gaps = ((box_cov(u, 0.09 * w - 0.01, 0.09 * w + 0.01, h)
                + box_cov(u, 0.91 * w - 0.01, 0.91 * w + 0.01, h))
                * box_cov(tz, c1, l, h)
                + box_cov(tz, c0 - 0.16, c0 - 0.14, h) * box_cov(u, 0.08 * w, 0.92 * w, h))
            .min(1.0);
            c = mix(c, SHADOW, 0.85 * gaps);
            c = mix(c, PLASTIC, 0.92 * box_cov(tz, c1 - 0.02, c1 + 0.10, h));
            c = mix(c, PLASTIC, 0.6 * box_cov(tz, l - 0.05, l + 1.0, h));
            c
        }
        _ => scale(PLASTIC, 0.6),
    }
}

fn car_cabin(
    m: &Material,
    half: [f64; 3],
    car_length: f64,
    face: usize,
    s: f64,
    t: f64,
    fp: f64,
) -> Rgb {
    use super::scene::CAR_CABIN_CENTRE;
    let h = edge(fp);
    let (w, hc, lc) = (2.0 * half[0], 2.0 * half[1], 2.0 * half[2]);
    let seed = m.seed;
    let paint = scale(m.base, 1.0 + 0.05 * fbm(s, t, seed, 0.8, 4, fp));
    match face {
        0 | 1 => {
            // Along the car from the cabin's back end; pillars over the body's door lines.
            let (u, v) = (s, t);
            let rear = car_length * (0.5 + CAR_CABIN_CENTRE) - half[2];
            let doors = door_lines(car_length).map(|d| d - rear);
            let (vb, vr) = (0.06, hc - 0.07);
            let k = v / hc;
            let c_pillar = 0.10 + 0.30 * k;
            let a_pillar = lc - 0.05 - 0.30 * k;
            let quarter = rect(u, v, c_pillar, doors[0] - 0.05, vb, vr, h);
            let back = rect(u, v, doors[0] + 0.04, doors[1] - 0.05, vb, vr, h);
            let front = rect(u, v, doors[1] + 0.05, a_pillar, vb, vr, h);
            let b_pillar = rect(u, v, doors[1] - 0.05, doors[1] + 0.05, vb, vr, h);
            let glass_cov = (quarter + back + front).min(1.0);
            let g = glass(u, v, (v - vb) / (vr - vb), 0.55, seed + 5, fp);
            let c = mix(paint, m.alt, 0.9 * b_pillar);
            mix(c, g, glass_cov)
        }
        4 | 5 => {
            let (u, v) = (s, t);
            if face == 5 {
                // Windscreen (raked: it reflects more sky) with the rear-view mirror.
                let screen = rect(u, v, 0.05 * w, 0.95 * w, 0.05, hc - 0.05, h);
                let g = glass(u, v, (v - 0.05) / (hc - 0.1), 0.75, seed + 6, fp);
                let g = mix(
                    g,
                    PLASTIC,
                    rect(u, v, 0.44 * w, 0.56 * w, hc - 0.17, hc - 0.11, h),
                );
                mix(paint, g, screen)
            } else {
                let window = rect(u, v, 0.09 * w, 0.91 * w, 0.08, hc - 0.07, h);
                let g = glass(u, v, (v - 0.08) / (hc - 0.15), 0.6, seed + 7, fp);
                let brake = rect(u, v, 0.40 * w, 0.60 * w, hc - 0.13, hc - 0.10, h);
                mix(mix(paint, g, window), TAIL, 0.9 * brake)
            }
        }
        2 => {
            // Roof, with a sunroof on some cars.
            let sky = 1.0 + 0.2 * fbm(s, t, seed + 13, 1.0, 3, fp);
            let c = scale(paint, 1.08 * sky);
            if hash2(3, 3, seed) < 0.35 {
                let sun = rect(s, t, 0.22 * w, 0.78 * w, 0.50 * lc, 0.80 * lc, h);
                mix(c, glass(s, t, 0.3, 0.5, seed + 8, fp), sun)
            } else {
                c
            }
        }
        _ => scale(PLASTIC, 0.6),
    }
}

fn car_wheel(m: &Material, half: [f64; 3], face: usize, s: f64, t: f64, fp: f64) -> Rgb {
    let h = edge(fp);
    let seed = m.seed;
    if face > 1 {
        // Tread.
        let groove = periodic_cov(s, 0.06, 0.0, 0.015, h);
        return mix(m.base, SHADOW, 0.6 * groove);
    }
    let r0 = half[1].min(half[2]);
    let (du, dv) = (s - half[2], t - half[1]);
    let r = (du * du + dv * dv).sqrt();
    let rim_c = if hash2(5, 5, seed) < 0.75 {
        CHROME
    } else {
        [0.32, 0.33, 0.35]
    };
    // Five spokes: dark gaps between them, box-filtered in angle.
    let theta = dv.atan2(du);
    let period = std::f64::consts::TAU / 5.0;
    let gaps = periodic_cov(theta, period, 0.0, 0.5 * period, h / r.max(1e-3))
        * box_cov(r, 0.20 * r0, 0.56 * r0, h);
    let mut c = mix(rim_c, SHADOW, 0.9 * gaps);
    c = mix(c, [0.45, 0.45, 0.47], box_cov(r, -1.0, 0.14 * r0, h));
    c = mix(c, [0.80, 0.81, 0.83], box_cov(r, 0.58 * r0, 0.66 * r0, h));
    let tyre = mix(
        m.base,
        [0.11, 0.11, 0.11],
        box_cov(r, 0.84 * r0, 0.89 * r0, h),
    );
    c = mix(c, tyre, box_cov(r, 0.66 * r0, 1e9, h));
    mix(c, SHADOW, box_cov(r, r0, 1e9, h))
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

    #[test]
    fn car_patterns_are_filtered_with_the_footprint() {
        // With a footprint, every car feature is box-filtered: a step of a twentieth of the
        // footprint changes the colour by little (no sub-footprint edge survives), while at
        // fp = 0 the same surfaces have hard edges and strong contrast.
        let (l, w) = (4.3, 1.8);
        let mats = [
            Pattern::CarBody {
                half: [0.5 * w, 0.44, 0.5 * l],
            },
            Pattern::CarCabin {
                half: [0.5 * w - 0.1, 0.30, 0.27 * l],
                car_length: l,
            },
            Pattern::CarWheel {
                half: [0.12, 0.32, 0.32],
            },
        ]
        .map(|pattern| Material {
            pattern,
            base: [0.6, 0.1, 0.08],
            alt: [0.07, 0.07, 0.08],
            seed: 9,
        });
        for m in &mats {
            let half = match m.pattern {
                Pattern::CarBody { half }
                | Pattern::CarCabin { half, .. }
                | Pattern::CarWheel { half } => half,
                _ => unreachable!(),
            };
            for face in 0..6 {
                let axis = face / 2;
                let (su, tv) = match axis {
                    0 => (2.0 * half[2], 2.0 * half[1]),
                    1 => (2.0 * half[0], 2.0 * half[2]),
                    _ => (2.0 * half[0], 2.0 * half[1]),
                };
                let (mut lo, mut hi) = (f64::INFINITY, f64::NEG_INFINITY);
                for fp in [0.03, 0.1, 0.25] {
                    let d = 0.05 * fp;
                    let mut worst: f64 = 0.0;
                    for i in 0..120 {
                        for j in 0..40 {
                            let (s, t) = (su * i as f64 / 120.0, tv * j as f64 / 40.0);
                            let c = m.shade_face(face, s, t, 1.0, fp);
                            let cs = m.shade_face(face, s + d, t, 1.0, fp);
                            let ct = m.shade_face(face, s, t + d, 1.0, fp);
                            for k in 0..3 {
                                worst = worst.max((c[k] - cs[k]).abs()).max((c[k] - ct[k]).abs());
                            }
                            lo = lo.min(luma(c));
                            hi = hi.max(luma(c));
                        }
                    }
                    assert!(
                        worst < 0.1,
                        "{:?} face {face} fp {fp}: step {worst}",
                        m.pattern
                    );
                }
                // Bottoms and a tyre's tread are plain dark.
                let wheel = matches!(m.pattern, Pattern::CarWheel { .. });
                if face != 3 && !(wheel && face > 1) {
                    assert!(hi - lo > 0.1, "{:?} face {face}: flat", m.pattern);
                }
            }
        }
    }
}
