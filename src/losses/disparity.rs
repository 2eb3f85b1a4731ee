//! PSMNet's supervised disparity loss (SPEC §2).

use super::photometric::masked_mean;
use crate::tensor::{Element, Tensor};

/// Settings of [`disparity_loss`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DisparityLossConfig {
    /// Weight of each prediction (PSMNet's three hourglass outputs: 0.5, 0.7, 1.0).
    pub weights: Vec<f64>,
    /// Ground truth at or above this disparity is ignored (PSMNet's `maxdisp`).
    pub maxdisp: f64,
    /// Smooth-L1 transition `β` (PyTorch's default 1.0).
    pub beta: f64,
}

impl DisparityLossConfig {
    /// PSMNet's weights `[0.5, 0.7, 1.0]` with `β = 1` and the given `maxdisp`.
    pub fn psmnet(maxdisp: f64) -> Self {
        DisparityLossConfig {
            weights: vec![0.5, 0.7, 1.0],
            maxdisp,
            beta: 1.0,
        }
    }
}

/// The valid ground-truth pixels `0 < d_gt < maxdisp` as a constant 0/1 map (same shape).
pub fn valid_disparity_mask<T: Element>(gt: &Tensor<T>, maxdisp: f64) -> Tensor<T> {
    let m = T::of(maxdisp);
    let v: Vec<T> = gt
        .data()
        .iter()
        .map(|&d| {
            if d > T::zero() && d < m {
                T::one()
            } else {
                T::zero()
            }
        })
        .collect();
    Tensor::from_vec(v, gt.shape())
}

/// Stereo loss (SPEC §2): `Σ_k w_k · mean_{valid} SmoothL1_β(d̂_k − d_gt)` over the pixels with
/// `0 < d_gt < maxdisp` (the mean is a [`masked_mean`]; 0 if no pixel is valid).
/// `preds`: one disparity map per weight, each the shape of `gt` (e.g. `(N,H,W)` or
/// `(N,1,H,W)`) → scalar. Differentiable in the predictions.
pub fn disparity_loss<T: Element>(
    preds: &[Tensor<T>],
    gt: &Tensor<T>,
    cfg: &DisparityLossConfig,
) -> Tensor<T> {
    assert_eq!(
        preds.len(),
        cfg.weights.len(),
        "disparity_loss: {} predictions for {} weights",
        preds.len(),
        cfg.weights.len()
    );
    let valid = valid_disparity_mask(gt, cfg.maxdisp);
    let gt = gt.detach();
    let mut total: Option<Tensor<T>> = None;
    for (p, &w) in preds.iter().zip(&cfg.weights) {
        let term = masked_mean(&p.sub(&gt).smooth_l1(cfg.beta), &valid) * w;
        total = Some(match total {
            None => term,
            Some(t) => t.add(&term),
        });
    }
    total.unwrap_or_else(|| Tensor::scalar(T::zero()))
}
