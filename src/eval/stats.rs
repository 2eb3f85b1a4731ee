//! KITTI's outlier rule and the two ways of averaging errors over a data set.
//!
//! Shared by [`flow`](super::flow) (EPE, Fl) and [`disparity`](super::disparity) (EPE, D1).
//! The KITTI devkit sums pixel counts over all images before dividing ("pooled"); GeoNet
//! computes EPE and the outlier rate per image and averages over images ("per-image mean").
//! Both are kept, under those names.

use std::fmt;

use serde::{Deserialize, Serialize};

use super::resize::ResizeMode;
use super::{EvalError, Result, check};

/// KITTI's outlier rule (devkit `flowErrorsOutlier` / `disparityErrorsOutlier`): a valid pixel
/// is an outlier when its end-point error `e` satisfies `e > abs_px` **and** `e > rel·‖gt‖`
/// (the devkit writes `e/‖gt‖ > rel`, which is the same for ‖gt‖ = 0 and e > 0).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct OutlierRule {
    /// Absolute threshold in pixels (KITTI: 3).
    pub abs_px: f64,
    /// Relative threshold as a fraction of the ground-truth magnitude (KITTI: 0.05).
    pub rel: f64,
}

impl Default for OutlierRule {
    fn default() -> Self {
        Self {
            abs_px: 3.0,
            rel: 0.05,
        }
    }
}

impl OutlierRule {
    /// `e > abs_px && e > rel·‖gt‖`.
    pub fn is_outlier(&self, error: f64, gt_magnitude: f64) -> bool {
        error > self.abs_px && error > self.rel * gt_magnitude
    }

    pub(crate) fn validate(&self) -> Result<()> {
        check::non_negative("outlier rule abs_px", self.abs_px)?;
        check::non_negative("outlier rule rel", self.rel)
    }
}

/// Error sums over a set of pixels: the numbers the KITTI devkit accumulates.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ErrorCounts {
    /// Number of valid ground-truth pixels.
    pub pixels: u64,
    /// Number of those that are outliers under the [`OutlierRule`].
    pub outliers: u64,
    /// Σ end-point error over those pixels (pixels).
    pub epe_sum: f64,
}

impl ErrorCounts {
    /// Adds one pixel with end-point error `error`.
    pub fn push(&mut self, error: f64, outlier: bool) {
        self.pixels += 1;
        self.outliers += u64::from(outlier);
        self.epe_sum += error;
    }

    /// Adds another set of counts.
    pub fn merge(&mut self, other: &ErrorCounts) {
        self.pixels += other.pixels;
        self.outliers += other.outliers;
        self.epe_sum += other.epe_sum;
    }

    /// Mean end-point error `epe_sum / pixels`; `None` without pixels.
    pub fn epe(&self) -> Option<f64> {
        (self.pixels > 0).then(|| self.epe_sum / self.pixels as f64)
    }

    /// Outlier fraction `outliers / pixels` in [0, 1]; `None` without pixels.
    pub fn outlier_fraction(&self) -> Option<f64> {
        (self.pixels > 0).then(|| self.outliers as f64 / self.pixels as f64)
    }
}

/// Background pixels within this Chebyshev distance (pixels) of an object pixel form the
/// "near objects" region of the tables: the pixels a moving object covers or uncovers
/// between the two frames, where a residual flow that spills over the object's outline
/// shows up first (the README's "Phase 3" section).
pub const NEAR_OBJECT_PX: usize = 4;

/// Marks the background pixels (id 0) within [`NEAR_OBJECT_PX`] (Chebyshev distance) of a
/// pixel with id > 0, in a `width`-wide row-major object map: a separable max filter,
/// O(n·r).
pub fn near_object_mask(obj_map: &[u32], width: usize) -> Vec<bool> {
    let r = NEAR_OBJECT_PX;
    if width == 0 || obj_map.is_empty() {
        return vec![false; obj_map.len()];
    }
    let height = obj_map.len() / width;
    let fg: Vec<bool> = obj_map.iter().map(|&id| id > 0).collect();
    // rows: any object pixel within r columns
    let mut rows = vec![false; fg.len()];
    for y in 0..height {
        let line = &fg[y * width..(y + 1) * width];
        for x in 0..width {
            let (a, b) = (x.saturating_sub(r), (x + r).min(width - 1));
            rows[y * width + x] = line[a..=b].iter().any(|&f| f);
        }
    }
    // columns of the row result, then keep the background only
    (0..fg.len())
        .map(|i| {
            let (x, y) = (i % width, i / width);
            let (a, b) = (y.saturating_sub(r), (y + r).min(height - 1));
            !fg[i] && (a..=b).any(|yy| rows[yy * width + x])
        })
        .collect()
}

/// The errors of one image: all valid pixels, and, with an object map, the background
/// (object id 0) and foreground (id > 0) subsets, and the background near objects.
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct ImageErrors {
    /// All valid pixels.
    pub all: ErrorCounts,
    /// Valid pixels with object id 0; `None` without an object map.
    pub background: Option<ErrorCounts>,
    /// Valid pixels with object id > 0; `None` without an object map.
    pub foreground: Option<ErrorCounts>,
    /// The background pixels within [`NEAR_OBJECT_PX`] of an object (a subset of
    /// `background`); `None` without an object map.
    #[serde(default)]
    pub near_objects: Option<ErrorCounts>,
}

impl ImageErrors {
    pub(crate) fn new(with_object_map: bool) -> Self {
        let split = with_object_map.then(ErrorCounts::default);
        Self {
            all: ErrorCounts::default(),
            background: split,
            foreground: split,
            near_objects: split,
        }
    }

    /// Adds one pixel; `object` is its object id and whether it is a background pixel near
    /// an object ([`near_object_mask`]) when there is an object map.
    pub(crate) fn push(&mut self, error: f64, outlier: bool, object: Option<(u32, bool)>) {
        self.all.push(error, outlier);
        let region = match object {
            Some((0, _)) => self.background.as_mut(),
            Some(_) => self.foreground.as_mut(),
            None => None,
        };
        if let Some(counts) = region {
            counts.push(error, outlier);
        }
        if let (Some((_, true)), Some(near)) = (object, self.near_objects.as_mut()) {
            near.push(error, outlier);
        }
    }
}

/// Mean EPE and outlier rate of a region.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct Summary {
    /// Mean end-point error (pixels).
    pub epe: f64,
    /// Outliers in percent of the valid pixels.
    pub outlier_percent: f64,
}

/// A region's metrics over the data set, averaged both ways.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RegionMetrics {
    /// Valid pixels over all images.
    pub pixels: u64,
    /// Images with at least one valid pixel in the region (the per-image mean is over these).
    pub images: usize,
    /// KITTI devkit: EPE = Σ_images Σ_pixels e / Σ_images n, outliers = Σ outliers / Σ n.
    pub kitti_pooled: Summary,
    /// GeoNet: the mean over images of each image's EPE and outlier rate.
    pub per_image_mean: Summary,
}

#[derive(Clone, Copy, Debug, Default)]
struct RegionAccumulator {
    pooled: ErrorCounts,
    images: usize,
    epe_sum: f64,
    outlier_fraction_sum: f64,
}

impl RegionAccumulator {
    fn add(&mut self, counts: &ErrorCounts) {
        self.pooled.merge(counts);
        if let (Some(epe), Some(fraction)) = (counts.epe(), counts.outlier_fraction()) {
            self.images += 1;
            self.epe_sum += epe;
            self.outlier_fraction_sum += fraction;
        }
    }

    fn metrics(&self) -> Option<RegionMetrics> {
        let (epe, fraction) = (self.pooled.epe()?, self.pooled.outlier_fraction()?);
        let n = self.images as f64;
        Some(RegionMetrics {
            pixels: self.pooled.pixels,
            images: self.images,
            kitti_pooled: Summary {
                epe,
                outlier_percent: 100.0 * fraction,
            },
            per_image_mean: Summary {
                epe: self.epe_sum / n,
                outlier_percent: 100.0 * self.outlier_fraction_sum / n,
            },
        })
    }
}

/// Accumulates [`ImageErrors`] image by image (the engine of the flow and disparity
/// accumulators).
#[derive(Clone, Debug, Default)]
pub(crate) struct ErrorAccumulator {
    all: RegionAccumulator,
    background: RegionAccumulator,
    foreground: RegionAccumulator,
    near_objects: RegionAccumulator,
    images: usize,
    images_with_object_map: usize,
}

impl ErrorAccumulator {
    pub(crate) fn add(&mut self, errors: &ImageErrors) {
        self.images += 1;
        self.all.add(&errors.all);
        if let (Some(bg), Some(fg)) = (&errors.background, &errors.foreground) {
            self.images_with_object_map += 1;
            self.background.add(bg);
            self.foreground.add(fg);
            if let Some(near) = &errors.near_objects {
                self.near_objects.add(near);
            }
        }
    }

    pub(crate) fn images(&self) -> usize {
        self.images
    }

    pub(crate) fn metrics(&self, label: &str, metric: &str, rule: OutlierRule) -> OutlierMetrics {
        OutlierMetrics {
            label: label.to_owned(),
            metric: metric.to_owned(),
            rule,
            images: self.images,
            images_with_object_map: self.images_with_object_map,
            all: self.all.metrics(),
            background: self.background.metrics(),
            foreground: self.foreground.metrics(),
            near_objects: self.near_objects.metrics(),
        }
    }
}

/// Settings of a flow or disparity evaluation ([`Accumulator`]).
#[derive(Clone, Copy, Debug, Default, PartialEq, Serialize, Deserialize)]
pub struct EvalConfig {
    /// The outlier rule, Fl or D1 (KITTI: 3 px and 5%).
    pub rule: OutlierRule,
    /// How predictions of another size are resized to the ground truth.
    pub resize: ResizeMode,
}

/// A per-pixel quantity scored against its ground truth by end-point error and an outlier
/// rule: what an [`Accumulator`] needs of it ([`super::flow::Flow`],
/// [`super::disparity::Disparity`]).
pub trait Scored {
    /// A borrowed map of the quantity.
    type View<'a>;
    /// The outlier rate's name in the tables ("Fl", "D1").
    const METRIC: &'static str;
    /// The counts of one image: `pred` resized to the ground truth's size first when they
    /// differ (as `config.resize` says), then scored over `gt`'s valid pixels, split by
    /// `obj_map` (0 = background) when given.
    fn image_errors(
        pred: &Self::View<'_>,
        gt: &Self::View<'_>,
        obj_map: Option<&[u32]>,
        config: &EvalConfig,
    ) -> Result<ImageErrors>;
}

/// Takes images of a [`Scored`] quantity one by one and produces its [`OutlierMetrics`]
/// (the flow and disparity accumulators).
#[derive(Clone, Debug)]
pub struct Accumulator<S> {
    label: String,
    config: EvalConfig,
    acc: ErrorAccumulator,
    quantity: std::marker::PhantomData<S>,
}

impl<S: Scored> Accumulator<S> {
    /// A new accumulator; `label` names the table (e.g. "flow noc", "disp occ 0").
    pub fn new(label: impl Into<String>, config: EvalConfig) -> Self {
        Self {
            label: label.into(),
            config,
            acc: ErrorAccumulator::default(),
            quantity: std::marker::PhantomData,
        }
    }

    /// Adds one image ([`Scored::image_errors`]) and returns its counts. On error nothing is
    /// accumulated.
    pub fn add(
        &mut self,
        pred: &S::View<'_>,
        gt: &S::View<'_>,
        obj_map: Option<&[u32]>,
    ) -> Result<ImageErrors> {
        let errors = S::image_errors(pred, gt, obj_map, &self.config)?;
        self.acc.add(&errors);
        Ok(errors)
    }

    /// Number of images added.
    pub fn images(&self) -> usize {
        self.acc.images()
    }

    /// The metrics table so far.
    pub fn metrics(&self) -> OutlierMetrics {
        self.acc.metrics(&self.label, S::METRIC, self.config.rule)
    }
}

impl<S: Scored> fmt::Display for Accumulator<S> {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        self.metrics().fmt(f)
    }
}

/// The metrics table of a data set (flow: EPE and Fl; disparity: EPE and D1).
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct OutlierMetrics {
    /// What was evaluated (e.g. "flow noc").
    pub label: String,
    /// Name of the outlier rate: "Fl" (flow) or "D1" (disparity).
    pub metric: String,
    /// The outlier rule used.
    pub rule: OutlierRule,
    /// Images accumulated.
    pub images: usize,
    /// Images that came with an object map (the background/foreground rows use only these).
    pub images_with_object_map: usize,
    /// All valid pixels; `None` when no image had a valid pixel.
    pub all: Option<RegionMetrics>,
    /// Object id 0; `None` without object maps or pixels.
    pub background: Option<RegionMetrics>,
    /// Object id > 0; `None` without object maps or pixels.
    pub foreground: Option<RegionMetrics>,
    /// Background within [`NEAR_OBJECT_PX`] of an object (part of `background`); `None`
    /// without object maps or such pixels.
    #[serde(default)]
    pub near_objects: Option<RegionMetrics>,
}

impl fmt::Display for OutlierMetrics {
    fn fmt(&self, f: &mut fmt::Formatter<'_>) -> fmt::Result {
        writeln!(
            f,
            "{}: {} images ({} with object map); {} = error > {} px and > {}% of |GT|",
            self.label,
            self.images,
            self.images_with_object_map,
            self.metric,
            self.rule.abs_px,
            100.0 * self.rule.rel
        )?;
        let metric_header = format!("{} [%]", self.metric);
        writeln!(
            f,
            "{:<11} {:>10} | {:^21} | {:^21}",
            "", "", "EPE [px]", metric_header
        )?;
        writeln!(
            f,
            "{:<11} {:>10} | {:>10} {:>10} | {:>10} {:>10}",
            "region", "pixels", "pooled", "per-image", "pooled", "per-image"
        )?;
        let rows = [
            ("all", &self.all),
            ("background", &self.background),
            ("foreground", &self.foreground),
            ("near-object", &self.near_objects),
        ];
        for (name, region) in rows {
            match region {
                Some(r) => writeln!(
                    f,
                    "{:<11} {:>10} | {:>10.4} {:>10.4} | {:>10.3} {:>10.3}",
                    name,
                    r.pixels,
                    r.kitti_pooled.epe,
                    r.per_image_mean.epe,
                    r.kitti_pooled.outlier_percent,
                    r.per_image_mean.outlier_percent
                )?,
                None => writeln!(
                    f,
                    "{:<11} {:>10} | {:>10} {:>10} | {:>10} {:>10}",
                    name, "-", "-", "-", "-", "-"
                )?,
            }
        }
        write!(
            f,
            "pooled = KITTI devkit (counts summed over images); per-image = GeoNet (mean of per-image values); near-object = background within {NEAR_OBJECT_PX} px of an object (part of background)"
        )
    }
}

/// Checks an optional object map against the pixel count.
pub(crate) fn check_object_map(obj_map: Option<&[u32]>, pixels: usize) -> Result<()> {
    if let Some(map) = obj_map {
        check::len("object map", map.len(), pixels)?;
    }
    Ok(())
}

/// The per-pixel pass of [`flow_errors`](super::flow::flow_errors) and
/// [`disparity_errors`](super::disparity::disparity_errors), once their maps are checked:
/// over the `n` pixels of a `width`-wide image that `valid` accepts (the ground truth's),
/// `error(i)` gives the end-point error and the ground truth's magnitude, which `rule` turns
/// into an outlier; `obj_map` (0 = background) splits the counts.
pub(crate) fn pixel_errors(
    n: usize,
    width: usize,
    obj_map: Option<&[u32]>,
    rule: &OutlierRule,
    valid: impl Fn(usize) -> bool,
    error: impl Fn(usize) -> (f64, f64),
) -> Result<ImageErrors> {
    check_object_map(obj_map, n)?;
    let mut errors = ImageErrors::new(obj_map.is_some());
    let near = obj_map.map(|m| near_object_mask(m, width));
    let object = |i: usize| obj_map.zip(near.as_ref()).map(|(m, near)| (m[i], near[i]));
    for i in (0..n).filter(|&i| valid(i)) {
        let (epe, magnitude) = error(i);
        errors.push(epe, rule.is_outlier(epe, magnitude), object(i));
    }
    Ok(errors)
}

/// Rejects a prediction whose validity mask has holes: the KITTI devkit fills such holes by
/// background interpolation, which is not implemented here, so predictions must be dense.
pub(crate) fn require_dense(what: &'static str, valid: Option<&[bool]>) -> Result<()> {
    match valid.and_then(|v| v.iter().position(|&b| !b)) {
        Some(index) => Err(EvalError::Invalid {
            what,
            reason: format!(
                "prediction invalid at pixel {index}; predictions must be dense (KITTI's hole interpolation is not implemented)"
            ),
        }),
        None => Ok(()),
    }
}

/// The arithmetic mean; `None` for no values.
pub fn mean(v: &[f64]) -> Option<f64> {
    (!v.is_empty()).then(|| v.iter().sum::<f64>() / v.len() as f64)
}

/// The median (the mean of the two middle values for an even count); `None` for no values.
pub fn median(v: &[f64]) -> Option<f64> {
    if v.is_empty() {
        return None;
    }
    let mut s = v.to_vec();
    s.sort_by(f64::total_cmp);
    let m = s.len() / 2;
    Some(if s.len() % 2 == 1 {
        s[m]
    } else {
        0.5 * (s[m - 1] + s[m])
    })
}
