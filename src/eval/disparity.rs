//! Disparity metrics of KITTI 2015: end-point error and D1.
//!
//! EPE(p) = |d(p) − d_gt(p)| over valid ground-truth pixels; a pixel is a D1 outlier when
//! EPE > 3 px **and** EPE > 5% of |d_gt(p)| ([`OutlierRule`], as the devkit's
//! `disparityErrorsOutlier`).

use super::resize::{ResizeMode, resize_bilinear};
use super::stats::{
    Accumulator, EvalConfig, ImageErrors, OutlierMetrics, OutlierRule, Scored, pixel_errors,
    require_dense,
};
use super::{Result, check};
use crate::data::kitti::DispMap;

/// A borrowed disparity map (pixels, left image), row-major `width × height`, with an
/// optional validity mask (`None` = all valid).
#[derive(Clone, Copy, Debug)]
pub struct DispView<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Disparity, `width·height` values.
    pub disp: &'a [f32],
    /// Validity per pixel; `None` means every pixel is valid.
    pub valid: Option<&'a [bool]>,
}

impl<'a> DispView<'a> {
    /// A dense disparity map (every pixel valid).
    pub fn dense(width: usize, height: usize, disp: &'a [f32]) -> Self {
        Self {
            width,
            height,
            disp,
            valid: None,
        }
    }

    /// A KITTI disparity map as a dense prediction (its validity not consulted).
    pub fn dense_map(map: &'a DispMap) -> Self {
        Self::dense(map.width, map.height, &map.disp)
    }

    /// A KITTI disparity map with its validity (as ground truth is scored).
    pub fn of_map(map: &'a DispMap) -> Self {
        Self {
            valid: Some(&map.valid),
            ..Self::dense_map(map)
        }
    }

    /// Whether pixel `i` is valid.
    pub fn is_valid(&self, i: usize) -> bool {
        self.valid.is_none_or(|v| v[i])
    }

    pub(crate) fn check(&self, what: &'static str) -> Result<usize> {
        let n = check::pixel_count(what, self.width, self.height)?;
        check::len(what, self.disp.len(), n)?;
        if let Some(valid) = self.valid {
            check::len(what, valid.len(), n)?;
        }
        check::finite_where(what, self.disp, self.valid)?;
        Ok(n)
    }
}

/// Resizes a dense predicted disparity to `width × height` by bilinear interpolation
/// ([`ResizeMode`]) and rescales it to the new pixel units: d' = d·W_gt/W (disparity is a
/// horizontal displacement). The result is a [`DispMap`] with every pixel valid.
pub fn resize_disparity(
    pred: &DispView<'_>,
    width: usize,
    height: usize,
    mode: ResizeMode,
) -> Result<DispMap> {
    pred.check("predicted disparity")?;
    require_dense("predicted disparity", pred.valid)?;
    check::pixel_count("target size", width, height)?;
    let s = width as f64 / pred.width as f64;
    let disp = resize_bilinear(pred.disp, pred.width, pred.height, width, height, mode)
        .into_iter()
        .map(|d| (f64::from(d) * s) as f32)
        .collect();
    Ok(DispMap {
        width,
        height,
        disp,
        valid: vec![true; width * height],
    })
}

/// EPE and D1 counts of one image: `pred` and `gt` of the same size, the prediction dense;
/// `obj_map` (0 = background) splits into background and foreground.
///
/// EPE(p) = |d − d_gt|; outlier iff `rule.is_outlier(EPE, |d_gt|)`.
pub fn disparity_errors(
    pred: &DispView<'_>,
    gt: &DispView<'_>,
    obj_map: Option<&[u32]>,
    rule: &OutlierRule,
) -> Result<ImageErrors> {
    rule.validate()?;
    let n = gt.check("ground-truth disparity")?;
    pred.check("predicted disparity")?;
    require_dense("predicted disparity", pred.valid)?;
    check::len(
        "predicted disparity (ground-truth width)",
        pred.width,
        gt.width,
    )?;
    check::len(
        "predicted disparity (ground-truth height)",
        pred.height,
        gt.height,
    )?;
    pixel_errors(
        n,
        gt.width,
        obj_map,
        rule,
        |i| gt.is_valid(i),
        |i| {
            let dg = f64::from(gt.disp[i]);
            ((f64::from(pred.disp[i]) - dg).abs(), dg.abs())
        },
    )
}

/// Settings of a disparity evaluation (D1 rule, KITTI: 3 px and 5%).
pub type DispEvalConfig = EvalConfig;

/// The disparity metrics table: EPE and D1, KITTI-pooled and per-image mean, all pixels and
/// background/foreground.
pub type DispMetrics = OutlierMetrics;

/// Disparity as an [`Accumulator`] scores it: EPE and D1.
#[derive(Clone, Copy, Debug)]
pub struct Disparity;

impl Scored for Disparity {
    type View<'a> = DispView<'a>;
    const METRIC: &'static str = "D1";

    /// [`disparity_errors`], `pred` first resized to the ground-truth size when they differ
    /// (disparity rescaled, [`resize_disparity`]).
    fn image_errors(
        pred: &DispView<'_>,
        gt: &DispView<'_>,
        obj_map: Option<&[u32]>,
        config: &EvalConfig,
    ) -> Result<ImageErrors> {
        if (pred.width, pred.height) == (gt.width, gt.height) {
            disparity_errors(pred, gt, obj_map, &config.rule)
        } else {
            gt.check("ground-truth disparity")?;
            let resized = resize_disparity(pred, gt.width, gt.height, config.resize)?;
            disparity_errors(&DispView::dense_map(&resized), gt, obj_map, &config.rule)
        }
    }
}

/// Takes disparity maps one by one and produces [`DispMetrics`].
pub type DispAccumulator = Accumulator<Disparity>;
