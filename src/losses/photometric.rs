//! The photometric error of Eq. 3 and the masked mean of Eq. 5–6.

use super::ssim::{SsimConfig, box_mean3, dssim, reflect_pad1};
use crate::tensor::{Element, Tensor};

/// The paper's SSIM weight `α` in Eq. 3 (SPEC §4; the reference also uses 0.7).
pub const DEFAULT_ALPHA: f64 = 0.7;

/// Photometric error (Eq. 3):
/// `E(x) = (1−α)·mean_c |I_t − Î_t| + α·mean_c clamp((1 − SSIM(I_t, Î_t))/2, 0, 1)`.
/// `tgt`, `warped (N,C,H,W)` → `(N,1,H,W)`. Differentiable in both (`d|a|/da = 0` at 0).
pub fn photometric_error<T: Element>(tgt: &Tensor<T>, warped: &Tensor<T>, alpha: f64) -> Tensor<T> {
    photometric_error_with(tgt, warped, alpha, &SsimConfig::default())
}

/// [`photometric_error`] with explicit SSIM constants.
pub fn photometric_error_with<T: Element>(
    tgt: &Tensor<T>,
    warped: &Tensor<T>,
    alpha: f64,
    ssim: &SsimConfig,
) -> Tensor<T> {
    let l1 = tgt.sub(warped).abs().mean_axes(&[1], true);
    let ds = dssim(tgt, warped, ssim).mean_axes(&[1], true);
    (l1 * (1.0 - alpha)).add(&(ds * alpha))
}

/// A photometric error map `E(I_t, Î_t)`: `tgt`, `warped (N,C,H,W)` → `(N,1,H,W)`.
///
/// The losses take any implementation: [`Photometric`] (Eq. 3) or a closure
/// `|tgt, warped| -> Tensor`.
pub trait PhotometricFn<T: Element> {
    /// The per-pixel error `(N,1,H,W)`.
    fn error(&self, tgt: &Tensor<T>, warped: &Tensor<T>) -> Tensor<T>;
}

impl<T: Element, F> PhotometricFn<T> for F
where
    F: Fn(&Tensor<T>, &Tensor<T>) -> Tensor<T>,
{
    fn error(&self, tgt: &Tensor<T>, warped: &Tensor<T>) -> Tensor<T> {
        self(tgt, warped)
    }
}

/// Eq. 3 with its parameters, as a [`PhotometricFn`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Photometric {
    /// SSIM weight `α` (0.7).
    pub alpha: f64,
    /// SSIM constants.
    pub ssim: SsimConfig,
    /// Smooth both images with a 3×3 box (reflection at the border) before comparing them:
    /// `E(B∗I_t, B∗Î_t)`. A bilinear warp at a fractional position blurs the source; on
    /// texture at the pixel scale that blur alone costs error, so the plain error prefers
    /// flows that land on whole pixels (an error the network can "win" by snapping the flow,
    /// up to ±½ px off the truth); after a common blur the warp's own blur matters far less.
    /// (false: Eq. 3 as printed.)
    pub pre_smooth: bool,
}

impl Default for Photometric {
    fn default() -> Self {
        Photometric {
            alpha: DEFAULT_ALPHA,
            ssim: SsimConfig::default(),
            pre_smooth: false,
        }
    }
}

impl<T: Element> PhotometricFn<T> for Photometric {
    fn error(&self, tgt: &Tensor<T>, warped: &Tensor<T>) -> Tensor<T> {
        if self.pre_smooth {
            let b = |x: &Tensor<T>| box_mean3(&reflect_pad1(x));
            photometric_error_with(&b(tgt), &b(warped), self.alpha, &self.ssim)
        } else {
            photometric_error_with(tgt, warped, self.alpha, &self.ssim)
        }
    }
}

/// Masked mean (the normalisation of Eq. 5–6, SPEC §4 choice):
/// `Σ_x M(x)·E(x) / max(Σ_x M(x), 1)`. `err` and `mask` have the same shape (typically
/// `(N,1,H,W)`); the mask is a constant (no gradient flows into it) → scalar `[]`.
pub fn masked_mean<T: Element>(err: &Tensor<T>, mask: &Tensor<T>) -> Tensor<T> {
    assert_eq!(
        err.shape(),
        mask.shape(),
        "masked_mean: error {:?} and mask {:?} differ in shape",
        err.shape(),
        mask.shape()
    );
    let count = mask.detach().sum().maximum_scalar(1.0);
    err.mask(mask).sum().div(&count)
}
