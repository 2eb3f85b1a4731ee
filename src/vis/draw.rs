//! Vector drawing into images: clipped lines and arrows (the motion arrows of `resflow infer`),
//! and the palette of region colours.

use crate::data::image::ImageF32;

/// Colours of the moving regions in pictures, used in turn.
pub const INSTANCE_COLOURS: [[f32; 3]; 6] = [
    [1.0, 0.2, 0.2],
    [0.2, 0.6, 1.0],
    [1.0, 0.85, 0.1],
    [0.2, 1.0, 0.4],
    [1.0, 0.3, 1.0],
    [0.1, 1.0, 1.0],
];

/// Draws the segment (x0, y0)–(x1, y1) (pixel centres at integer coordinates) into `img`: the
/// segment is clipped to the image (Liang–Barsky) and sampled once per pixel step along its
/// longer axis (a DDA), each sample rounded to the nearest pixel.
pub fn draw_line(img: &mut ImageF32, x0: f64, y0: f64, x1: f64, y1: f64, colour: [f32; 3]) {
    if img.width == 0 || img.height == 0 || ![x0, y0, x1, y1].iter().all(|v| v.is_finite()) {
        return;
    }
    let (dx, dy) = (x1 - x0, y1 - y0);
    let (lo_x, hi_x) = (-0.5, img.width as f64 - 0.5);
    let (lo_y, hi_y) = (-0.5, img.height as f64 - 0.5);
    let (mut t0, mut t1) = (0.0f64, 1.0f64);
    for (p, q) in [
        (-dx, x0 - lo_x),
        (dx, hi_x - x0),
        (-dy, y0 - lo_y),
        (dy, hi_y - y0),
    ] {
        if p == 0.0 {
            if q < 0.0 {
                return;
            }
        } else {
            let r = q / p;
            if p < 0.0 {
                t0 = t0.max(r);
            } else {
                t1 = t1.min(r);
            }
        }
    }
    if t0 > t1 {
        return;
    }
    let (ax, ay) = (x0 + t0 * dx, y0 + t0 * dy);
    let (bx, by) = (x0 + t1 * dx, y0 + t1 * dy);
    let steps = (bx - ax).abs().max((by - ay).abs()).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let x = (ax + t * (bx - ax)).round();
        let y = (ay + t * (by - ay)).round();
        if x >= 0.0 && y >= 0.0 && (x as usize) < img.width && (y as usize) < img.height {
            img.set_pixel(x as usize, y as usize, colour);
        }
    }
}

/// Draws an arrow from `from` to `to`: the shaft and two head strokes of length `head` pixels at
/// ±30° from the shaft; a shaft shorter than a pixel is drawn as a small cross.
pub fn draw_arrow(
    img: &mut ImageF32,
    from: (f64, f64),
    to: (f64, f64),
    head: f64,
    colour: [f32; 3],
) {
    let (dx, dy) = (to.0 - from.0, to.1 - from.1);
    let len = dx.hypot(dy);
    if len.is_nan() || len < 1.0 {
        draw_line(img, from.0 - 1.0, from.1, from.0 + 1.0, from.1, colour);
        draw_line(img, from.0, from.1 - 1.0, from.0, from.1 + 1.0, colour);
        return;
    }
    draw_line(img, from.0, from.1, to.0, to.1, colour);
    let (ux, uy) = (dx / len, dy / len);
    let head = head.min(0.5 * len).max(1.0);
    for angle in [30f64.to_radians(), -30f64.to_radians()] {
        let (s, c) = angle.sin_cos();
        let (bx, by) = (-(c * ux - s * uy), -(s * ux + c * uy));
        draw_line(img, to.0, to.1, to.0 + head * bx, to.1 + head * by, colour);
    }
}
