//! PSMNet's supervised disparity loss (SPEC §2), written once: stereo pre-training calls
//! [`disparity_loss`] with its network's `PsmNetConfig::loss_config` and the dataset's
//! validity map.

use crate::tensor::{Element, Tensor};

/// PSMNet's loss weights of its three hourglass outputs, first to last (the released
/// network's; a network with `n < 3` hourglasses uses the last `n`).
pub const PSMNET_LOSS_WEIGHTS: [f64; 3] = [0.5, 0.7, 1.0];

/// Settings of [`disparity_loss`].
#[derive(Clone, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct DisparityLossConfig {
    /// Weight of each prediction (PSMNet's three hourglass outputs: [`PSMNET_LOSS_WEIGHTS`]).
    pub weights: Vec<f64>,
    /// Ground truth at or above this disparity is ignored (PSMNet's `maxdisp`).
    pub maxdisp: f64,
    /// Smooth-L1 transition `β` (PyTorch's default 1.0).
    pub beta: f64,
}

impl DisparityLossConfig {
    /// PSMNet's weights [`PSMNET_LOSS_WEIGHTS`] with `β = 1` and the given `maxdisp`.
    pub fn psmnet(maxdisp: f64) -> Self {
        DisparityLossConfig {
            weights: PSMNET_LOSS_WEIGHTS.to_vec(),
            maxdisp,
            beta: 1.0,
        }
    }
}

/// The 0/1 values of the loss mask: `0 < gt < maxdisp`, or with `valid`,
/// `valid ≠ 0 and gt < maxdisp` (compared in `f64`).
fn mask_values<T: Element>(gt: &[T], valid: Option<&[T]>, maxdisp: f64) -> Vec<T> {
    let bit = |b: bool| T::of(if b { 1.0 } else { 0.0 });
    match valid {
        None => gt
            .iter()
            .map(|&g| {
                let g = g.as_f64();
                bit(g > 0.0 && g < maxdisp)
            })
            .collect(),
        Some(v) => gt
            .iter()
            .zip(v)
            .map(|(&g, &m)| bit(m != T::zero() && g.as_f64() < maxdisp))
            .collect(),
    }
}

/// The valid ground-truth pixels `0 < d_gt < maxdisp` as a constant 0/1 map (same shape).
pub fn valid_disparity_mask<T: Element>(gt: &Tensor<T>, maxdisp: f64) -> Tensor<T> {
    Tensor::from_vec(mask_values(gt.data(), None, maxdisp), gt.shape())
}

/// The stereo loss (SPEC §2) and its unweighted terms: returns
/// `(Σ_k w_k · term_k, [term_k])`, `term_k = Σ_valid SmoothL1_β(d̂_k − d_gt) / #valid`, one
/// term per weight of `cfg` (PSMNet's three hourglass outputs). Differentiable in the
/// predictions.
///
/// The valid pixels are `0 < d_gt < maxdisp`, or with `valid` (a 0/1 map with as many
/// elements as `gt`, e.g. a dataset's validity channel) `valid ≠ 0 and d_gt < maxdisp`.
/// `gt` is `(N, H, W)` or `(N, 1, H, W)`; each prediction has as many elements (`(N, 1, H, W)`
/// from PSMNet) and is read as `(N, 1, H, W)`. With no valid pixel every term is
/// `0 · Σ d̂_k`, still attached to the graph. Panics if there are not as many predictions as
/// weights.
pub fn disparity_loss<T: Element>(
    preds: &[Tensor<T>],
    gt: &Tensor<T>,
    cfg: &DisparityLossConfig,
    valid: Option<&Tensor<T>>,
) -> (Tensor<T>, Vec<Tensor<T>>) {
    assert_eq!(
        preds.len(),
        cfg.weights.len(),
        "disparity_loss: {} predictions for {} weights",
        preds.len(),
        cfg.weights.len()
    );
    let n = gt.shape()[0];
    let (h, w) = (gt.shape()[gt.rank() - 2], gt.shape()[gt.rank() - 1]);
    let gt4 = gt.detach().reshape(&[n, 1, h, w]);
    if let Some(v) = valid {
        assert_eq!(
            v.numel(),
            gt.numel(),
            "disparity_loss: validity map {:?} for ground truth {:?}",
            v.shape(),
            gt.shape()
        );
    }
    let mask = mask_values(gt4.data(), valid.map(|v| v.data()), cfg.maxdisp);
    let count = mask.iter().filter(|m| **m != T::zero()).count();
    let mask = Tensor::from_vec(mask, &[n, 1, h, w]);
    let terms: Vec<Tensor<T>> = preds
        .iter()
        .map(|p| {
            let p4 = p.reshape(&[n, 1, h, w]);
            if count > 0 {
                p4.sub(&gt4)
                    .smooth_l1(cfg.beta)
                    .mask(&mask)
                    .sum()
                    .mul_scalar(1.0 / count as f64)
            } else {
                p4.sum().mul_scalar(0.0)
            }
        })
        .collect();
    let mut total: Option<Tensor<T>> = None;
    for (t, &wk) in terms.iter().zip(&cfg.weights) {
        let term = t.mul_scalar(wk);
        total = Some(match total {
            None => term,
            Some(s) => s.add(&term),
        });
    }
    let total = total.unwrap_or_else(|| Tensor::scalar(T::zero()));
    (total, terms)
}
