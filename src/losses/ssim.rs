//! Structural similarity with a 3×3 box window (SPEC §4).

use crate::tensor::{Element, Tensor};

/// SSIM stabilising constants.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct SsimConfig {
    /// `C1` (0.01²).
    pub c1: f64,
    /// `C2` (0.03²).
    pub c2: f64,
}

impl Default for SsimConfig {
    /// `C1 = 0.01²`, `C2 = 0.03²` (images in [0, 1]).
    fn default() -> Self {
        SsimConfig {
            c1: 0.01 * 0.01,
            c2: 0.03 * 0.03,
        }
    }
}

/// Reflection padding by one pixel on each side of the last two axes (PyTorch `'reflect'`:
/// the edge pixel is not repeated, `[a b c] → b a b c b`). `(N,C,H,W) → (N,C,H+2,W+2)`;
/// needs `H, W ≥ 2`.
///
/// Written with `narrow`/`cat` (exact and differentiable through the engine's layout ops).
pub fn reflect_pad1<T: Element>(x: &Tensor<T>) -> Tensor<T> {
    let [_, _, h, w] = x.dims::<4>("reflect_pad1");
    assert!(
        h >= 2 && w >= 2,
        "reflect_pad1: needs H, W >= 2, got {:?}",
        x.shape()
    );
    let x = Tensor::cat(&[&x.narrow(2, 1, 1), x, &x.narrow(2, h - 2, 1)], 2);
    Tensor::cat(&[&x.narrow(3, 1, 1), &x, &x.narrow(3, w - 2, 1)], 3)
}

/// The 3×3 mean (÷9, stride 1, no padding) of `(N,C,H+2,W+2)` → `(N,C,H,W)`: separable sums of
/// three shifted slices along W, then along H. Exact and differentiable (the engine's
/// `narrow`/`add`), equal to `avg_pool2d(3, 1)` — and, measured on a 4×3×128×416 f32 batch
/// (forward + backward of the whole SSIM), no slower than the kernels' `pad2d(Reflect)` +
/// `avg_pool2d(3, 1)`, so SSIM keeps this form.
pub fn box_mean3<T: Element>(xp: &Tensor<T>) -> Tensor<T> {
    let [_, _, hp, wp] = xp.dims::<4>("box_mean3");
    assert!(hp >= 3 && wp >= 3, "box_mean3: input smaller than 3×3");
    let (h, w) = (hp - 2, wp - 2);
    let r = xp
        .narrow(3, 0, w)
        .add(&xp.narrow(3, 1, w))
        .add(&xp.narrow(3, 2, w));
    let c = r
        .narrow(2, 0, h)
        .add(&r.narrow(2, 1, h))
        .add(&r.narrow(2, 2, h));
    c * (1.0 / 9.0)
}

/// Per-channel SSIM map (SPEC §4): means and (biased) variances over a 3×3 box window with
/// reflection padding 1,
/// `SSIM = ((2μxμy + C1)(2σxy + C2)) / ((μx² + μy² + C1)(σx² + σy² + C2))`,
/// `σx² = E[x²] − μx²`, `σxy = E[xy] − μxμy`. `x`, `y (N,C,H,W)` → `(N,C,H,W)`.
/// Differentiable in both.
pub fn ssim<T: Element>(x: &Tensor<T>, y: &Tensor<T>, cfg: &SsimConfig) -> Tensor<T> {
    assert_eq!(
        x.shape(),
        y.shape(),
        "ssim: shapes {:?} and {:?} differ",
        x.shape(),
        y.shape()
    );
    // Reflection padding is a copy, so pad(x)·pad(y) = pad(x·y): pad once, multiply padded.
    let (xp, yp) = (reflect_pad1(x), reflect_pad1(y));
    let mu_x = box_mean3(&xp);
    let mu_y = box_mean3(&yp);
    let mu_xx = mu_x.square();
    let mu_yy = mu_y.square();
    let mu_xy = mu_x.mul(&mu_y);
    let s_xx = box_mean3(&xp.square()).sub(&mu_xx);
    let s_yy = box_mean3(&yp.square()).sub(&mu_yy);
    let s_xy = box_mean3(&xp.mul(&yp)).sub(&mu_xy);
    let num = (&mu_xy * 2.0 + cfg.c1).mul(&(&s_xy * 2.0 + cfg.c2));
    let den = (mu_xx.add(&mu_yy) + cfg.c1).mul(&(s_xx.add(&s_yy) + cfg.c2));
    num.div(&den)
}

/// The SSIM dissimilarity `clamp((1 − SSIM)/2, 0, 1)` per channel, `(N,C,H,W)` (SPEC §4
/// choice: halved and clamped, as every reference). Gradient passes on the closed interval.
pub fn dssim<T: Element>(x: &Tensor<T>, y: &Tensor<T>, cfg: &SsimConfig) -> Tensor<T> {
    (ssim(x, y, cfg).rsub_scalar(1.0) * 0.5).clamp(0.0, 1.0)
}
