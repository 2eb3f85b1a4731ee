//! Line plots as PNG, drawn by `plotters` (bitmap backend, the bundled font of
//! [`super::text`]): loss curves with axis titles, a logarithmic y axis where the values span
//! decades, one colour per series with a legend, and several panels stacked in one figure
//! (the training loss above, the validation metrics per epoch below; or one panel per phase).

use std::path::Path;

use plotters::coord::ranged1d::ValueFormatter;
use plotters::coord::types::RangedCoordf64;
use plotters::prelude::*;

use super::text::{FAMILY, from_rgb8, register_font, rgb};
use crate::data::error::Result;
use crate::data::image::ImageF32;

/// Series colours (matplotlib's tab10).
pub const PALETTE: [[f32; 3]; 10] = [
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

/// The y axis of a panel.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub enum YScale {
    /// Linear.
    Linear,
    /// Logarithmic (non-positive values are left out).
    Log,
    /// Logarithmic when the positive values span more than a decade (max / min > 10), else
    /// linear.
    #[default]
    Auto,
}

/// One named series of `(x, y)` points (non-finite points are left out).
#[derive(Clone, Debug, PartialEq)]
pub struct Series {
    /// Legend entry.
    pub name: String,
    /// Points in drawing order.
    pub points: Vec<(f64, f64)>,
}

impl Series {
    /// A series named `name`.
    pub fn new(name: impl Into<String>, points: Vec<(f64, f64)>) -> Self {
        Series {
            name: name.into(),
            points,
        }
    }
}

/// One chart of a figure.
#[derive(Clone, Debug, Default, PartialEq)]
pub struct Panel {
    /// Drawn above the chart.
    pub title: Option<String>,
    /// Axis titles.
    pub x_label: String,
    /// Axis titles.
    pub y_label: String,
    /// Linear, logarithmic or chosen from the data.
    pub y_scale: YScale,
    /// The lines.
    pub series: Vec<Series>,
}

/// Plot layout options of [`line_plot_with`] (one panel).
#[derive(Clone, Debug, PartialEq)]
pub struct PlotOptions {
    /// Picture width in pixels (default 640).
    pub width: usize,
    /// Picture height in pixels (default 400).
    pub height: usize,
    /// Logarithmic y axis (non-positive values are skipped); default false (linear).
    pub log_y: bool,
    /// Title drawn above the axes.
    pub title: Option<String>,
    /// Title of the x axis (default "step").
    pub x_label: Option<String>,
    /// Title of the y axis (default "loss").
    pub y_label: Option<String>,
}

impl Default for PlotOptions {
    fn default() -> Self {
        PlotOptions {
            width: 640,
            height: 400,
            log_y: false,
            title: None,
            x_label: None,
            y_label: None,
        }
    }
}

/// Writes a line plot of `series` (`(name, points)`) to `path` with default options.
pub fn line_plot<S: AsRef<str>>(
    series: &[(S, Vec<(f64, f64)>)],
    path: impl AsRef<Path>,
) -> Result<()> {
    line_plot_with(series, path, &PlotOptions::default())
}

/// Writes a one-panel line plot with the given options.
pub fn line_plot_with<S: AsRef<str>>(
    series: &[(S, Vec<(f64, f64)>)],
    path: impl AsRef<Path>,
    opts: &PlotOptions,
) -> Result<()> {
    let panel = Panel {
        title: opts.title.clone(),
        x_label: opts.x_label.clone().unwrap_or_else(|| "step".into()),
        y_label: opts.y_label.clone().unwrap_or_else(|| "loss".into()),
        y_scale: if opts.log_y {
            YScale::Log
        } else {
            YScale::Linear
        },
        series: series
            .iter()
            .map(|(n, p)| Series::new(n.as_ref(), p.clone()))
            .collect(),
    };
    render_panels(&[panel], opts.width, opts.height).save_png(path)
}

/// Writes `panels` stacked top to bottom, `width` × `panel_height` pixels each, to `path`.
pub fn save_panels(
    panels: &[Panel],
    width: usize,
    panel_height: usize,
    path: impl AsRef<Path>,
) -> Result<()> {
    render_panels(panels, width, panel_height * panels.len().max(1)).save_png(path)
}

/// Whether a panel's y axis is logarithmic.
fn is_log(scale: YScale, series: &[Series]) -> bool {
    match scale {
        YScale::Linear => false,
        YScale::Log => true,
        YScale::Auto => {
            let (lo, hi) = series
                .iter()
                .flat_map(|s| s.points.iter())
                .map(|p| p.1)
                .filter(|y| y.is_finite() && *y > 0.0)
                .fold((f64::INFINITY, 0.0f64), |(a, b), y| (a.min(y), b.max(y)));
            lo.is_finite() && hi / lo > 10.0
        }
    }
}

/// `[lo, hi]` of `v` with 4 % padding (±10 % around a constant, ±0.5 around 0; `[0, 1]` if
/// empty).
fn padded_range(v: impl Iterator<Item = f64>) -> (f64, f64) {
    let (lo, hi) = v.fold((f64::INFINITY, f64::NEG_INFINITY), |(a, b), x| {
        (a.min(x), b.max(x))
    });
    if !lo.is_finite() {
        (0.0, 1.0)
    } else if hi - lo < 1e-12 * (1.0 + lo.abs()) {
        let pad = if lo == 0.0 { 0.5 } else { 0.1 * lo.abs() };
        (lo - pad, hi + pad)
    } else {
        let pad = 0.04 * (hi - lo);
        (lo - pad, hi + pad)
    }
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

/// A tick label of a log axis at `log10 y = e`: `1e-3` style away from 1, decimals near it.
fn log_tick(e: f64) -> String {
    let v = 10f64.powf(e);
    if (1e-2..1e4).contains(&v) {
        let d = (2.0 - v.log10().floor()).clamp(0.0, 4.0) as usize;
        format!("{v:.d$}")
    } else {
        format!("{v:.0e}")
    }
}

/// Renders `panels` stacked top to bottom into a `width` × `height` picture.
pub fn render_panels(panels: &[Panel], width: usize, height: usize) -> ImageF32 {
    register_font();
    let (w, h) = (width.max(160), height.max(100));
    let mut buf = vec![255u8; 3 * w * h];
    {
        let root = BitMapBackend::with_buffer(&mut buf, (w as u32, h as u32)).into_drawing_area();
        let areas = root.split_evenly((panels.len().max(1), 1));
        for (panel, area) in panels.iter().zip(&areas) {
            draw_panel(area, panel).unwrap_or_else(|e| panic!("plot {w}×{h}: plotters: {e}"));
        }
        root.present()
            .unwrap_or_else(|e| panic!("plot {w}×{h}: plotters failed to present: {e}"));
    }
    from_rgb8(w, h, &buf)
}

fn draw_panel<'a, 'b: 'a>(
    area: &'a DrawingArea<BitMapBackend<'b>, plotters::coord::Shift>,
    panel: &Panel,
) -> std::result::Result<(), Box<dyn std::error::Error>> {
    let log = is_log(panel.y_scale, &panel.series);
    let keep = move |p: &(f64, f64)| p.0.is_finite() && p.1.is_finite() && (!log || p.1 > 0.0);
    let pts = || {
        panel
            .series
            .iter()
            .flat_map(|s| s.points.iter())
            .filter(|p| keep(p))
    };
    let (x0, x1) = padded_range(pts().map(|p| p.0));
    let mut b = ChartBuilder::on(area);
    b.margin(8).x_label_area_size(36).y_label_area_size(62);
    if let Some(t) = &panel.title {
        b.caption(t, (FAMILY, 17.0));
    }
    if log {
        // padded in log10 y, the axis in y (plotters' log coordinate: ticks at 1, 2, 5 × 10^k)
        let (e0, e1) = padded_range(pts().map(|p| p.1.log10()));
        let chart = b.build_cartesian_2d(x0..x1, (10f64.powf(e0)..10f64.powf(e1)).log_scale())?;
        let fmt = |v: &f64| log_tick(v.log10());
        finish_chart(
            chart,
            panel,
            &keep,
            &fmt,
            format!("{} (log scale)", panel.y_label),
        )
    } else {
        let (y0, y1) = padded_range(pts().map(|p| p.1));
        let chart = b.build_cartesian_2d(x0..x1, y0..y1)?;
        let a = (y1 - y0).abs();
        let d = if a >= 10.0 {
            0
        } else {
            (1.0 - a.log10().floor()).clamp(1.0, 5.0) as usize
        };
        let fmt = move |v: &f64| format!("{v:.d$}");
        finish_chart(chart, panel, &keep, &fmt, panel.y_label.clone())
    }
}

/// The corner of the chart where the legend hides the fewest points (of a box a third of the
/// chart wide and high), upper right on ties.
fn emptiest_corner<Y: Ranged<ValueType = f64>>(
    panel: &Panel,
    keep: &dyn Fn(&(f64, f64)) -> bool,
    chart: &ChartContext<'_, BitMapBackend<'_>, Cartesian2d<RangedCoordf64, Y>>,
) -> SeriesLabelPosition {
    let (px, py) = chart.plotting_area().get_pixel_range();
    let (w, h) = (
        (px.end - px.start).max(1) as f64,
        (py.end - py.start).max(1) as f64,
    );
    let mut counts = [0usize; 4]; // upper right, upper left, lower right, lower left
    for p in panel
        .series
        .iter()
        .flat_map(|s| s.points.iter())
        .filter(|p| keep(p))
    {
        let (x, y) = chart.backend_coord(p);
        let fx = (x - px.start) as f64 / w;
        let fy = (y - py.start) as f64 / h;
        let (right, left, upper, lower) = (fx > 0.62, fx < 0.38, fy < 0.38, fy > 0.62);
        for (k, hit) in [right && upper, left && upper, right && lower, left && lower]
            .into_iter()
            .enumerate()
        {
            counts[k] += usize::from(hit);
        }
    }
    let best = (0..4).min_by_key(|&k| counts[k]).unwrap_or(0);
    [
        SeriesLabelPosition::UpperRight,
        SeriesLabelPosition::UpperLeft,
        SeriesLabelPosition::LowerRight,
        SeriesLabelPosition::LowerLeft,
    ][best]
        .clone()
}

/// The mesh, the axis titles, the series and the legend of a chart whose y coordinate is
/// linear or logarithmic.
fn finish_chart<'a, 'b: 'a, Y>(
    mut chart: ChartContext<'a, BitMapBackend<'b>, Cartesian2d<RangedCoordf64, Y>>,
    panel: &Panel,
    keep: &dyn Fn(&(f64, f64)) -> bool,
    y_fmt: &dyn Fn(&f64) -> String,
    y_desc: String,
) -> std::result::Result<(), Box<dyn std::error::Error>>
where
    Y: Ranged<ValueType = f64> + ValueFormatter<f64>,
{
    chart
        .configure_mesh()
        .x_desc(panel.x_label.as_str())
        .y_desc(y_desc)
        .axis_desc_style((FAMILY, 13.0))
        .label_style((FAMILY, 12.0))
        .light_line_style(RGBColor(240, 240, 240))
        .bold_line_style(RGBColor(215, 215, 215))
        .y_label_formatter(y_fmt)
        .x_label_formatter(&|v: &f64| {
            if v.abs() >= 100.0 || v.fract() == 0.0 {
                format!("{v:.0}")
            } else {
                format!("{v:.1}")
            }
        })
        .draw()?;
    let mut any = false;
    for (i, s) in panel.series.iter().enumerate() {
        let c = rgb(PALETTE[i % PALETTE.len()]);
        let points: Vec<(f64, f64)> = s.points.iter().copied().filter(|p| keep(p)).collect();
        if points.is_empty() {
            continue;
        }
        let style = ShapeStyle::from(&c).stroke_width(2);
        let drawn = if points.len() == 1 {
            chart.draw_series(std::iter::once(Circle::new(points[0], 3, style.filled())))?
        } else {
            chart.draw_series(LineSeries::new(points, style))?
        };
        drawn
            .label(s.name.as_str())
            .legend(move |(x, y)| PathElement::new(vec![(x, y), (x + 18, y)], style));
        any = true;
    }
    if any {
        let corner = emptiest_corner(panel, keep, &chart);
        chart
            .configure_series_labels()
            .position(corner)
            .label_font((FAMILY, 12.0))
            .background_style(WHITE.mix(0.85))
            .border_style(RGBColor(160, 160, 160))
            .draw()?;
    }
    Ok(())
}
