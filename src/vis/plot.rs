//! Line plots (e.g. loss curves) as PNG: axes with "nice" ticks and numeric labels in the
//! built-in 5×7 font, light grid lines, one colour per series, a legend, optional log-y.

use std::path::Path;

use super::font::{GLYPH_H, draw_text, text_width};
use crate::data::error::Result;
use crate::data::image::ImageF32;

/// Plot layout options.
#[derive(Clone, Debug, PartialEq)]
pub struct PlotOptions {
    /// Picture width in pixels (default 640).
    pub width: usize,
    /// Picture height in pixels (default 400).
    pub height: usize,
    /// Logarithmic y axis (non-positive values are skipped); default false.
    pub log_y: bool,
    /// Title drawn above the axes.
    pub title: Option<String>,
    /// Label under the x axis.
    pub x_label: Option<String>,
}

impl Default for PlotOptions {
    fn default() -> Self {
        PlotOptions {
            width: 640,
            height: 400,
            log_y: false,
            title: None,
            x_label: None,
        }
    }
}

/// Series colours (matplotlib's tab10).
const PALETTE: [[f32; 3]; 10] = [
    [0.122, 0.467, 0.706],
    [1.000, 0.498, 0.055],
    [0.173, 0.627, 0.173],
    [0.839, 0.153, 0.157],
    [0.580, 0.404, 0.741],
    [0.549, 0.337, 0.294],
    [0.890, 0.467, 0.761],
    [0.498, 0.498, 0.498],
    [0.737, 0.741, 0.133],
    [0.090, 0.745, 0.812],
];

/// Writes a line plot of `series` (`(name, points)`) to `path` with default options.
pub fn line_plot<S: AsRef<str>>(
    series: &[(S, Vec<(f64, f64)>)],
    path: impl AsRef<Path>,
) -> Result<()> {
    line_plot_with(series, path, &PlotOptions::default())
}

/// Writes a line plot with the given options.
pub fn line_plot_with<S: AsRef<str>>(
    series: &[(S, Vec<(f64, f64)>)],
    path: impl AsRef<Path>,
    opts: &PlotOptions,
) -> Result<()> {
    render_line_plot(series, opts).save_png(path)
}

/// "Nice" tick positions (steps of 1, 2 or 5 × 10^k) covering `[lo, hi]`, about `n` of them.
pub fn nice_ticks(lo: f64, hi: f64, n: usize) -> Vec<f64> {
    let span = (hi - lo).max(1e-300);
    let raw = span / n.max(1) as f64;
    let mag = 10f64.powf(raw.log10().floor());
    let step = [1.0, 2.0, 5.0, 10.0]
        .iter()
        .map(|m| m * mag)
        .find(|s| *s >= raw)
        .unwrap_or(10.0 * mag);
    let first = (lo / step).ceil() as i64;
    let last = (hi / step).floor() as i64;
    (first..=last).map(|k| k as f64 * step).collect()
}

/// A compact tick label: plain decimals for moderate values, `1e-3` style otherwise.
pub fn tick_label(v: f64, step: f64) -> String {
    if v == 0.0 {
        return "0".into();
    }
    let a = v.abs();
    if !(1e-3..1e5).contains(&a) {
        let e = a.log10().floor() as i32;
        let m = v / 10f64.powi(e);
        return if (m - m.round()).abs() < 1e-6 {
            format!("{}e{e}", m.round())
        } else {
            format!("{m:.1}e{e}")
        };
    }
    let decimals = if step >= 1.0 {
        0
    } else {
        (-step.log10().floor()) as usize
    };
    format!("{v:.decimals$}")
}

fn blend(img: &mut ImageF32, x: i64, y: i64, c: [f32; 3], a: f32) {
    if x < 0 || y < 0 || x as usize >= img.width || y as usize >= img.height {
        return;
    }
    let p = img.pixel(x as usize, y as usize);
    img.set_pixel(
        x as usize,
        y as usize,
        [
            p[0] + (c[0] - p[0]) * a,
            p[1] + (c[1] - p[1]) * a,
            p[2] + (c[2] - p[2]) * a,
        ],
    );
}

/// An anti-aliased line about 1.5 px wide from `(x0, y0)` to `(x1, y1)`.
fn draw_line(img: &mut ImageF32, (x0, y0): (f64, f64), (x1, y1): (f64, f64), c: [f32; 3]) {
    let len = ((x1 - x0).powi(2) + (y1 - y0).powi(2)).sqrt();
    let steps = (len * 3.0).ceil().max(1.0) as usize;
    for k in 0..=steps {
        let t = k as f64 / steps as f64;
        let (x, y) = (x0 + (x1 - x0) * t, y0 + (y1 - y0) * t);
        for dy in -1..=1i64 {
            for dx in -1..=1i64 {
                let (px, py) = (x.round() as i64 + dx, y.round() as i64 + dy);
                let d = ((px as f64 - x).powi(2) + (py as f64 - y).powi(2)).sqrt();
                let a = (1.25 - d).clamp(0.0, 1.0) as f32;
                if a > 0.0 {
                    blend(img, px, py, c, a);
                }
            }
        }
    }
}

fn hline(img: &mut ImageF32, x0: usize, x1: usize, y: usize, c: [f32; 3]) {
    for x in x0..=x1.min(img.width - 1) {
        if y < img.height {
            img.set_pixel(x, y, c);
        }
    }
}

fn vline(img: &mut ImageF32, x: usize, y0: usize, y1: usize, c: [f32; 3]) {
    for y in y0..=y1.min(img.height - 1) {
        if x < img.width {
            img.set_pixel(x, y, c);
        }
    }
}

/// Renders the plot into an image (see [`line_plot`]).
pub fn render_line_plot<S: AsRef<str>>(
    series: &[(S, Vec<(f64, f64)>)],
    opts: &PlotOptions,
) -> ImageF32 {
    let (w, h) = (opts.width.max(120), opts.height.max(90));
    let mut img = ImageF32::from_planar(w, h, vec![1.0; 3 * w * h]).expect("sizes agree");
    let ty = |y: f64| if opts.log_y { y.log10() } else { y };
    let pts: Vec<(f64, f64)> = series
        .iter()
        .flat_map(|(_, p)| p.iter().copied())
        .filter(|(x, y)| x.is_finite() && y.is_finite() && (!opts.log_y || *y > 0.0))
        .map(|(x, y)| (x, ty(y)))
        .collect();
    let range = |v: &mut dyn Iterator<Item = f64>| {
        let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
            (a.min(x), b.max(x))
        });
        if !lo.is_finite() {
            (0.0, 1.0)
        } else if hi - lo < 1e-12 * (1.0 + lo.abs()) {
            (lo - 0.5 - 0.05 * lo.abs(), hi + 0.5 + 0.05 * hi.abs())
        } else {
            let pad = 0.04 * (hi - lo);
            (lo - pad, hi + pad)
        }
    };
    let (x_lo, x_hi) = range(&mut pts.iter().map(|p| p.0));
    let (y_lo, y_hi) = range(&mut pts.iter().map(|p| p.1));
    let (left, right, top, bottom) = (64usize, 16usize, 28usize, 40usize);
    let (px0, px1, py0, py1) = (left, w - right, top, h - bottom);
    let sx = |x: f64| px0 as f64 + (x - x_lo) / (x_hi - x_lo) * (px1 - px0) as f64;
    let sy = |y: f64| py1 as f64 - (y - y_lo) / (y_hi - y_lo) * (py1 - py0) as f64;
    let (black, grid_c) = ([0.0; 3], [0.88, 0.88, 0.88]);

    // Grid, ticks and labels.
    let xt = nice_ticks(x_lo, x_hi, 6);
    let xstep = if xt.len() > 1 { xt[1] - xt[0] } else { 1.0 };
    for &t in &xt {
        let x = sx(t).round() as usize;
        vline(&mut img, x, py0, py1, grid_c);
        vline(&mut img, x, py1, py1 + 4, black);
        let s = tick_label(t, xstep);
        draw_text(
            &mut img,
            x as i64 - text_width(&s, 1) as i64 / 2,
            (py1 + 7) as i64,
            &s,
            black,
            1,
        );
    }
    let yt: Vec<f64> = if opts.log_y {
        (y_lo.ceil() as i64..=y_hi.floor() as i64)
            .map(|e| e as f64)
            .collect()
    } else {
        nice_ticks(y_lo, y_hi, 6)
    };
    let ystep = if yt.len() > 1 { yt[1] - yt[0] } else { 1.0 };
    for &t in &yt {
        let y = sy(t).round() as usize;
        hline(&mut img, px0, px1, y, grid_c);
        hline(&mut img, px0 - 4, px0, y, black);
        let s = if opts.log_y {
            tick_label(10f64.powf(t), 1.0)
        } else {
            tick_label(t, ystep)
        };
        draw_text(
            &mut img,
            (px0 - 7 - text_width(&s, 1)) as i64,
            y as i64 - 3,
            &s,
            black,
            1,
        );
    }
    hline(&mut img, px0, px1, py1, black);
    vline(&mut img, px0, py0, py1, black);

    // Series.
    for (k, (_, p)) in series.iter().enumerate() {
        let c = PALETTE[k % PALETTE.len()];
        let p: Vec<(f64, f64)> = p
            .iter()
            .copied()
            .filter(|(x, y)| x.is_finite() && y.is_finite() && (!opts.log_y || *y > 0.0))
            .map(|(x, y)| (sx(x), sy(ty(y))))
            .collect();
        if p.len() == 1 {
            draw_line(&mut img, p[0], p[0], c);
        }
        for seg in p.windows(2) {
            draw_line(&mut img, seg[0], seg[1], c);
        }
    }

    // Legend (top right, inside the axes), title and x label.
    let mut ly = py0 + 6;
    for (k, (name, _)) in series.iter().enumerate() {
        let name = name.as_ref();
        let tw = text_width(name, 1);
        let x = px1.saturating_sub(tw + 26);
        draw_line(
            &mut img,
            (x as f64, (ly + 3) as f64),
            ((x + 14) as f64, (ly + 3) as f64),
            PALETTE[k % PALETTE.len()],
        );
        draw_text(&mut img, (x + 18) as i64, ly as i64, name, black, 1);
        ly += GLYPH_H + 5;
    }
    if let Some(t) = &opts.title {
        draw_text(
            &mut img,
            (w as i64 - text_width(t, 2) as i64) / 2,
            6,
            t,
            black,
            2,
        );
    }
    if let Some(t) = &opts.x_label {
        draw_text(
            &mut img,
            (w as i64 - text_width(t, 1) as i64) / 2,
            (h - 12) as i64,
            t,
            black,
            1,
        );
    }
    img
}

#[cfg(test)]
mod tests {
    use super::*;

    #[test]
    fn ticks_are_nice() {
        assert_eq!(
            nice_ticks(0.0, 10.0, 5),
            vec![0.0, 2.0, 4.0, 6.0, 8.0, 10.0]
        );
        assert_eq!(tick_label(0.5, 0.1), "0.5");
        assert_eq!(tick_label(1e-4, 1e-4), "1e-4");
        assert_eq!(tick_label(200.0, 50.0), "200");
    }
}
