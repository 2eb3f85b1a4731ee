//! Optical-flow metrics of KITTI 2015 (SPEC §9): end-point error and Fl.
//!
//! EPE(p) = ‖F(p) − F_gt(p)‖₂ over valid ground-truth pixels; a pixel is an Fl outlier when
//! EPE > 3 px **and** EPE > 5% of ‖F_gt(p)‖ ([`OutlierRule`]). `flow_noc` and `flow_occ` are
//! just different ground-truth maps: evaluate each with its own [`FlowAccumulator`].

use super::resize::{ResizeMode, resize_bilinear};
use super::stats::{
    Accumulator, EvalConfig, ImageErrors, OutlierMetrics, OutlierRule, Scored, pixel_errors,
    require_dense,
};
use super::{Result, check};
use crate::data::kitti::FlowMap;

/// A borrowed flow field: row-major `u`, `v` (pixels, displacement from frame t to t+1) of
/// `width × height`, with an optional validity mask (`None` = all valid).
#[derive(Clone, Copy, Debug)]
pub struct FlowView<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// Horizontal component, `width·height` values.
    pub u: &'a [f32],
    /// Vertical component, `width·height` values.
    pub v: &'a [f32],
    /// Validity per pixel; `None` means every pixel is valid.
    pub valid: Option<&'a [bool]>,
}

impl<'a> FlowView<'a> {
    /// A dense flow field (every pixel valid).
    pub fn dense(width: usize, height: usize, u: &'a [f32], v: &'a [f32]) -> Self {
        Self {
            width,
            height,
            u,
            v,
            valid: None,
        }
    }

    /// A KITTI flow map as a dense prediction (its validity not consulted).
    pub fn dense_map(map: &'a FlowMap) -> Self {
        Self::dense(map.width, map.height, &map.u, &map.v)
    }

    /// A KITTI flow map with its validity (as ground truth is scored).
    pub fn of_map(map: &'a FlowMap) -> Self {
        Self {
            valid: Some(&map.valid),
            ..Self::dense_map(map)
        }
    }

    /// Whether pixel `i` is valid.
    pub fn is_valid(&self, i: usize) -> bool {
        self.valid.is_none_or(|v| v[i])
    }

    /// Checks sizes, and finiteness of `u`, `v` where valid; returns the pixel count.
    pub(crate) fn check(&self, what: &'static str) -> Result<usize> {
        let n = check::pixel_count(what, self.width, self.height)?;
        check::len(what, self.u.len(), n)?;
        check::len(what, self.v.len(), n)?;
        if let Some(valid) = self.valid {
            check::len(what, valid.len(), n)?;
        }
        check::finite_where(what, self.u, self.valid)?;
        check::finite_where(what, self.v, self.valid)?;
        Ok(n)
    }
}

/// Resizes a dense predicted flow to `width × height` (the ground-truth size) by bilinear
/// interpolation ([`ResizeMode`]) and rescales the vectors to the new pixel units:
/// u' = u·W_gt/W, v' = v·H_gt/H (SPEC §9). The result is a [`FlowMap`] with every pixel
/// valid.
///
/// Errors: empty or mis-sized input, non-finite values, a prediction with invalid pixels.
pub fn resize_flow(
    pred: &FlowView<'_>,
    width: usize,
    height: usize,
    mode: ResizeMode,
) -> Result<FlowMap> {
    pred.check("predicted flow")?;
    require_dense("predicted flow", pred.valid)?;
    check::pixel_count("target size", width, height)?;
    let sx = width as f64 / pred.width as f64;
    let sy = height as f64 / pred.height as f64;
    let scale = |channel: &[f32], s: f64| -> Vec<f32> {
        resize_bilinear(channel, pred.width, pred.height, width, height, mode)
            .into_iter()
            .map(|x| (f64::from(x) * s) as f32)
            .collect()
    };
    Ok(FlowMap {
        width,
        height,
        u: scale(pred.u, sx),
        v: scale(pred.v, sy),
        valid: vec![true; width * height],
    })
}

/// EPE and Fl counts of one image: `pred` and `gt` must have the same size (see
/// [`resize_flow`]); the prediction must be dense; `obj_map` (object ids, 0 = background,
/// same size) splits the counts into background and foreground.
///
/// EPE(p) = √((u−u_gt)² + (v−v_gt)²); outlier iff `rule.is_outlier(EPE, ‖F_gt‖)`.
pub fn flow_errors(
    pred: &FlowView<'_>,
    gt: &FlowView<'_>,
    obj_map: Option<&[u32]>,
    rule: &OutlierRule,
) -> Result<ImageErrors> {
    rule.validate()?;
    let n = gt.check("ground-truth flow")?;
    pred.check("predicted flow")?;
    require_dense("predicted flow", pred.valid)?;
    check::len("predicted flow (ground-truth width)", pred.width, gt.width)?;
    check::len(
        "predicted flow (ground-truth height)",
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
            let (ug, vg) = (f64::from(gt.u[i]), f64::from(gt.v[i]));
            let du = f64::from(pred.u[i]) - ug;
            let dv = f64::from(pred.v[i]) - vg;
            (du.hypot(dv), ug.hypot(vg))
        },
    )
}

/// Settings of a flow evaluation (Fl rule, KITTI: 3 px and 5%).
pub type FlowEvalConfig = EvalConfig;

/// The flow metrics table of a data set: EPE and Fl, KITTI-pooled and per-image mean, for all
/// pixels and the background/foreground split.
pub type FlowMetrics = OutlierMetrics;

/// Optical flow as an [`Accumulator`] scores it: EPE and Fl.
#[derive(Clone, Copy, Debug)]
pub struct Flow;

impl Scored for Flow {
    type View<'a> = FlowView<'a>;
    const METRIC: &'static str = "Fl";

    /// [`flow_errors`], `pred` first resized to the ground-truth size when they differ (flow
    /// rescaled, [`resize_flow`]).
    fn image_errors(
        pred: &FlowView<'_>,
        gt: &FlowView<'_>,
        obj_map: Option<&[u32]>,
        config: &EvalConfig,
    ) -> Result<ImageErrors> {
        if (pred.width, pred.height) == (gt.width, gt.height) {
            flow_errors(pred, gt, obj_map, &config.rule)
        } else {
            gt.check("ground-truth flow")?;
            let resized = resize_flow(pred, gt.width, gt.height, config.resize)?;
            flow_errors(&FlowView::dense_map(&resized), gt, obj_map, &config.rule)
        }
    }
}

/// Takes flow images one by one and produces [`FlowMetrics`].
pub type FlowAccumulator = Accumulator<Flow>;
