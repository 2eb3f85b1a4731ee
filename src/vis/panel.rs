//! Composition: masks over images and side-by-side / stacked / grid panels.

use crate::data::image::ImageF32;

/// `img` with `colour` blended at opacity `alpha` wherever `mask` (row-major `H·W`) is true.
pub fn overlay_mask(img: &ImageF32, mask: &[bool], colour: [f32; 3], alpha: f32) -> ImageF32 {
    let mut out = img.clone();
    let n = img.pixels();
    for (i, &m) in mask.iter().enumerate().take(n) {
        if m {
            for (c, &col) in colour.iter().enumerate() {
                let v = &mut out.data[c * n + i];
                *v = *v * (1.0 - alpha) + col * alpha;
            }
        }
    }
    out
}

fn blit(dst: &mut ImageF32, src: &ImageF32, x0: usize, y0: usize) {
    for y in 0..src.height.min(dst.height.saturating_sub(y0)) {
        for x in 0..src.width.min(dst.width.saturating_sub(x0)) {
            dst.set_pixel(x0 + x, y0 + y, src.pixel(x, y));
        }
    }
}

/// Images left to right with `gap` white pixels between them (shorter ones padded white).
pub fn hstack(images: &[&ImageF32], gap: usize) -> ImageF32 {
    grid(images, images.len().max(1), gap)
}

/// Images top to bottom with `gap` white pixels between them, each at its own height
/// (narrower ones padded white on the right).
pub fn vstack(images: &[&ImageF32], gap: usize) -> ImageF32 {
    let w = images.iter().map(|i| i.width).max().unwrap_or(1).max(1);
    let h = images.iter().map(|i| i.height).sum::<usize>() + gap * images.len().saturating_sub(1);
    let h = h.max(1);
    let mut out = ImageF32::from_planar(w, h, vec![1.0; 3 * w * h]).expect("sizes agree");
    let mut y = 0;
    for img in images {
        blit(&mut out, img, 0, y);
        y += img.height + gap;
    }
    out
}

/// Images in rows of `cols`, each cell as large as the largest image, white background.
pub fn grid(images: &[&ImageF32], cols: usize, gap: usize) -> ImageF32 {
    let cols = cols.max(1);
    let cw = images.iter().map(|i| i.width).max().unwrap_or(1);
    let ch = images.iter().map(|i| i.height).max().unwrap_or(1);
    let rows = images.len().div_ceil(cols).max(1);
    let ncols = cols.min(images.len().max(1));
    let (w, h) = (ncols * cw + (ncols - 1) * gap, rows * ch + (rows - 1) * gap);
    let mut out = ImageF32::from_planar(w, h, vec![1.0; 3 * w * h]).expect("sizes agree");
    for (k, img) in images.iter().enumerate() {
        let (r, c) = (k / cols, k % cols);
        blit(&mut out, img, c * (cw + gap), r * (ch + gap));
    }
    out
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn hstack_places_images() {
        let a = ImageF32::from_fn(3, 2, |_, _| [1.0, 0.0, 0.0]);
        let b = ImageF32::from_fn(2, 3, |_, _| [0.0, 0.0, 1.0]);
        let p = hstack(&[&a, &b], 1);
        assert_eq!((p.width, p.height), (7, 3));
        assert_eq!(p.pixel(0, 0), [1.0, 0.0, 0.0]);
        assert_eq!(p.pixel(0, 2), [1.0, 1.0, 1.0]);
        assert_eq!(p.pixel(4, 2), [0.0, 0.0, 1.0]);
        let m = overlay_mask(
            &a,
            &[true, false, false, false, false, false],
            [0.0, 1.0, 0.0],
            0.5,
        );
        assert_eq!(m.pixel(0, 0), [0.5, 0.5, 0.0]);
        assert_eq!(m.pixel(1, 0), [1.0, 0.0, 0.0]);
        // top to bottom, each image at its own height
        let v = vstack(&[&a, &b], 1);
        assert_eq!((v.width, v.height), (3, 6));
        assert_eq!(v.pixel(0, 3), [0.0, 0.0, 1.0]);
        assert_eq!(v.pixel(2, 3), [1.0, 1.0, 1.0]);
    }
}
