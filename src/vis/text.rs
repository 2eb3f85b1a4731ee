//! Text in pictures: titles, legends and axis labels rendered by `plotters` (its `ab_glyph`
//! text path) with a font the crate carries, DejaVu Sans (`assets/fonts/`, Bitstream Vera
//! licence in `assets/fonts/LICENSE-DejaVu.txt`), so no system font or font library is needed.
//!
//! [`register_font`] makes the font known to `plotters` under the family name [`FAMILY`];
//! every function here and in [`super::plot`] calls it first (it registers once per process).

use std::sync::OnceLock;

use plotters::prelude::*;
use plotters::style::FontStyle;

use crate::data::image::ImageF32;

/// The family name the bundled font is registered under.
pub const FAMILY: &str = "resflow-sans";

/// DejaVu Sans, regular.
static FONT_BYTES: &[u8] = include_bytes!("../../assets/fonts/DejaVuSans.ttf");

/// Registers the bundled font with `plotters` (idempotent; the first call parses it).
pub fn register_font() {
    static DONE: OnceLock<()> = OnceLock::new();
    DONE.get_or_init(|| {
        plotters::style::register_font(FAMILY, FontStyle::Normal, FONT_BYTES)
            .unwrap_or_else(|_| panic!("the bundled font assets/fonts/DejaVuSans.ttf is invalid"));
    });
}

/// `[0,1]` RGB → a `plotters` colour.
pub fn rgb(c: [f32; 3]) -> RGBColor {
    let q = |v: f32| (v.clamp(0.0, 1.0) * 255.0).round() as u8;
    RGBColor(q(c[0]), q(c[1]), q(c[2]))
}

/// Interleaved 8-bit RGB → [`ImageF32`].
pub fn from_rgb8(width: usize, height: usize, rgb: &[u8]) -> ImageF32 {
    assert_eq!(
        rgb.len(),
        3 * width * height,
        "from_rgb8: {width}×{height} needs {} bytes, got {}",
        3 * width * height,
        rgb.len()
    );
    let n = width * height;
    let mut data = vec![0.0f32; 3 * n];
    for (i, p) in rgb.chunks_exact(3).enumerate() {
        for c in 0..3 {
            data[c * n + i] = f32::from(p[c]) / 255.0;
        }
    }
    ImageF32::from_planar(width, height, data).expect("sizes agree")
}

/// Draws on `img` through a `plotters` drawing area of its size (the picture is converted to
/// 8-bit RGB and back, so it comes back quantised to 1/255).
pub fn draw_on(
    img: &mut ImageF32,
    f: impl FnOnce(&DrawingArea<BitMapBackend<'_>, plotters::coord::Shift>),
) {
    register_font();
    let (w, h) = (img.width, img.height);
    let mut buf = img.to_rgb8();
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
        f(&root);
        root.present()
            .unwrap_or_else(|e| panic!("draw_on {w}×{h}: plotters failed to present: {e}"));
    }
    *img = from_rgb8(w, h, &buf);
}

/// The text style of size `px` (pixels) in `colour`.
pub fn style(px: u32, colour: [f32; 3]) -> TextStyle<'static> {
    register_font();
    let mut s = TextStyle::from((FAMILY, px as f64).into_font());
    s.color = rgb(colour).to_backend_color();
    s
}

/// One string to draw: its top-left corner at `(x, y)`, size `px`, in `colour`.
#[derive(Clone, Copy, Debug)]
pub struct Label<'a> {
    /// Left edge, pixels.
    pub x: i32,
    /// Top edge, pixels.
    pub y: i32,
    /// What is written.
    pub text: &'a str,
    /// Size, pixels.
    pub px: u32,
    /// `[0,1]` RGB.
    pub colour: [f32; 3],
}

impl<'a> Label<'a> {
    /// `text` in black at size `px`, its top-left corner at `(x, y)`.
    pub fn black(x: i32, y: i32, text: &'a str, px: u32) -> Self {
        Label {
            x,
            y,
            text,
            px,
            colour: [0.0; 3],
        }
    }
}

/// Draws every label on `img` in one pass (one conversion to 8-bit RGB and back, through
/// [`draw_on`]), in order.
pub fn draw_labels(img: &mut ImageF32, labels: &[Label<'_>]) {
    draw_on(img, |root| {
        for l in labels {
            let _ = root.draw_text(l.text, &style(l.px, l.colour), (l.x, l.y));
        }
    });
}

/// The width and height in pixels `text` takes at size `px`.
pub fn text_size(text: &str, px: u32) -> (u32, u32) {
    let s = style(px, [0.0; 3]);
    let mut buf = vec![255u8; 3];
    let root = BitMapBackend::with_buffer(&mut buf, (1, 1)).into_drawing_area();
    root.estimate_text_size(text, &s).unwrap_or((0, 0))
}

/// `tile` under a white strip holding `title` (size `px`, centred, black): a labelled panel
/// tile.
pub fn titled(tile: &ImageF32, title: &str, px: u32) -> ImageF32 {
    let strip = (px as usize * 3).div_ceil(2) + 2;
    let (w, h) = (tile.width, tile.height + strip);
    let mut out = ImageF32::from_planar(w, h, vec![1.0; 3 * w * h]).expect("sizes agree");
    for y in 0..tile.height {
        for x in 0..tile.width {
            out.set_pixel(x, y + strip, tile.pixel(x, y));
        }
    }
    let (tw, _) = text_size(title, px);
    let x = (w as i32 - tw as i32).max(0) / 2;
    draw_labels(&mut out, &[Label::black(x, 2, title, px)]);
    out
}

/// `img` enlarged `factor` times by repeating pixels (nearest neighbour: every pixel stays a
/// visible square, no colour is invented).
pub fn upscale_nearest(img: &ImageF32, factor: usize) -> ImageF32 {
    let f = factor.max(1);
    if f == 1 {
        return img.clone();
    }
    ImageF32::from_fn(img.width * f, img.height * f, |x, y| {
        img.pixel(x / f, y / f)
    })
}

/// A horizontal colour bar of `map` from `lo` to `hi` with its end values and a middle one
/// labelled in `unit` (e.g. "m"), `width` pixels wide, and `title` above it: the legend of a
/// picture coloured by [`super::colorize`] over `(lo, hi)`.
pub fn colour_bar(
    map: super::Colormap,
    lo: f32,
    hi: f32,
    unit: &str,
    title: &str,
    width: usize,
) -> ImageF32 {
    let (bar_h, px) = (14usize, 12u32);
    let (w, h) = (width.max(60), bar_h + 2 * px as usize + 12);
    let mut img = ImageF32::from_planar(w, h, vec![1.0; 3 * w * h]).expect("sizes agree");
    let (x0, x1) = (6usize, w - 6);
    let y0 = px as usize + 4;
    for x in x0..x1 {
        let c = map.map((x - x0) as f32 / (x1 - x0 - 1).max(1) as f32);
        for y in y0..y0 + bar_h {
            img.set_pixel(x, y, c);
        }
    }
    let label = |v: f32| {
        if v.abs() >= 10.0 {
            format!("{v:.0} {unit}")
        } else {
            format!("{v:.1} {unit}")
        }
    };
    let ly = (y0 + bar_h + 2) as i32;
    let (a, b, m) = (label(lo), label(hi), label(0.5 * (lo + hi)));
    let (bw, _) = text_size(&b, px);
    let (mw, _) = text_size(&m, px);
    let (tw, _) = text_size(title, px);
    draw_labels(
        &mut img,
        &[
            Label::black((w as i32 - tw as i32).max(0) / 2, 1, title, px),
            Label::black(x0 as i32, ly, &a, px),
            Label::black((w as i32 - mw as i32) / 2, ly, &m, px),
            Label::black((x1 as i32 - bw as i32).max(0), ly, &b, px),
        ],
    );
    img
}

/// The legend of the flow pictures: the colour wheel (direction = hue, length = saturation,
/// white = no motion) as a disk `size` pixels across, with the directions and `rim` (what
/// the rim's length is, e.g. "rim: each tile's px") written beside it.
pub fn flow_wheel_legend(size: usize, title: &str, rim: &str) -> ImageF32 {
    let wheel = super::flow_color::colour_wheel();
    let s = size.max(24);
    let r = (s as f32 - 1.0) / 2.0;
    let disk = ImageF32::from_fn(s, s, |x, y| {
        let (u, v) = ((x as f32 - r) / r, (y as f32 - r) / r);
        if u * u + v * v <= 1.0 {
            super::flow_color::flow_colour(&wheel, u, v)
        } else {
            [1.0; 3]
        }
    });
    let px = 12u32;
    let lines = [
        title.to_string(),
        "hue: direction".to_string(),
        "(right = red, down = yellow,".to_string(),
        " left = cyan, up = blue)".to_string(),
        rim.to_string(),
    ];
    let text_w = lines.iter().map(|l| text_size(l, px).0).max().unwrap_or(0) as usize;
    let (w, h) = (
        s + 12 + text_w + 4,
        s.max(lines.len() * (px as usize + 3)) + 4,
    );
    let mut img = ImageF32::from_planar(w, h, vec![1.0; 3 * w * h]).expect("sizes agree");
    for y in 0..s {
        for x in 0..s {
            img.set_pixel(x + 2, y + 2, disk.pixel(x, y));
        }
    }
    let labels: Vec<Label<'_>> = lines
        .iter()
        .enumerate()
        .map(|(k, l)| Label::black((s + 12) as i32, (2 + k * (px as usize + 3)) as i32, l, px))
        .collect();
    draw_labels(&mut img, &labels);
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn text_leaves_dark_pixels_where_drawn_and_nowhere_else() {
        let mut img = ImageF32::from_planar(120, 30, vec![1.0; 3 * 120 * 30]).unwrap();
        draw_labels(&mut img, &[Label::black(4, 4, "EPE 1.23", 16)]);
        let dark = |x0: usize, x1: usize| {
            (0..img.height)
                .flat_map(|y| (x0..x1).map(move |x| (x, y)))
                .filter(|&(x, y)| img.pixel(x, y)[0] < 0.5)
                .count()
        };
        assert!(dark(0, 60) > 30, "no text drawn");
        assert_eq!(dark(100, 120), 0, "ink beyond the text's extent");
        let (w, h) = text_size("EPE 1.23", 16);
        assert!((40..100).contains(&w) && (8..24).contains(&h), "{w}×{h}");
    }

    /// One pass over a picture's labels gives the pixels of one pass per label (the 8-bit
    /// round trip loses nothing the second time).
    #[test]
    fn labels_drawn_in_one_pass_equal_labels_drawn_one_by_one() {
        let base = ImageF32::from_fn(90, 40, |x, y| [x as f32 / 89.0, y as f32 / 39.0, 0.3]);
        let labels = [
            Label::black(2, 2, "0.0 m", 12),
            Label {
                colour: [0.9, 0.1, 0.2],
                ..Label::black(30, 14, "overlap 12", 14)
            },
            Label::black(34, 18, "z", 12),
        ];
        let mut once = base.clone();
        draw_labels(&mut once, &labels);
        let mut each = base;
        for l in &labels {
            draw_labels(&mut each, std::slice::from_ref(l));
        }
        assert_eq!(once.to_rgb8(), each.to_rgb8());
        let bits = |i: &ImageF32| i.data.iter().map(|v| v.to_bits()).collect::<Vec<_>>();
        assert_eq!(bits(&once), bits(&each));
    }

    #[test]
    fn titled_adds_a_strip_above_and_keeps_the_tile() {
        let tile = ImageF32::from_fn(64, 20, |x, _| [x as f32 / 63.0, 0.0, 0.0]);
        let t = titled(&tile, "depth", 12);
        assert_eq!(t.width, 64);
        let strip = t.height - 20;
        assert!(strip >= 12);
        for x in [0, 31, 63] {
            let (a, b) = (t.pixel(x, strip + 5), tile.pixel(x, 5));
            assert!((a[0] - b[0]).abs() <= 1.0 / 255.0 + 1e-6, "{a:?} vs {b:?}");
        }
        let up = upscale_nearest(&tile, 3);
        assert_eq!((up.width, up.height), (192, 60));
        assert_eq!(up.pixel(5, 7), tile.pixel(1, 2));
    }
}
