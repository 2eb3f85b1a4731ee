//! The forward–backward validity mask (SPEC Eq. 4, UnFlow's test).

use super::warp::warp;
use crate::tensor::{Element, Tensor, no_grad};

/// Thresholds of the forward–backward test.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct MaskConfig {
    /// `γ1`, relative tolerance (0.01).
    pub gamma1: f64,
    /// `γ2`, absolute tolerance in squared pixels of the current scale (0.5).
    pub gamma2: f64,
    /// Also reject pixels whose target `p + F_f(p)` falls outside the image.
    pub out_of_image: bool,
}

impl Default for MaskConfig {
    /// UnFlow's / the SPEC's values: `γ1 = 0.01`, `γ2 = 0.5`, out-of-image pixels rejected.
    fn default() -> Self {
        MaskConfig {
            gamma1: 0.01,
            gamma2: 0.5,
            out_of_image: true,
        }
    }
}

/// Everything the forward–backward test computes (all constants, no gradient).
#[derive(Clone, Debug)]
pub struct ForwardBackward<T: Element> {
    /// `F̂_b(p) = F_b(p + F_f(p))`, `(N,2,H,W)` (bilinear, zeros outside).
    pub bwd_warped: Tensor<T>,
    /// `|F_f + F̂_b|²`, `(N,1,H,W)`.
    pub lhs: Tensor<T>,
    /// `γ1·(|F_f|² + |F̂_b|²) + γ2`, `(N,1,H,W)`.
    pub rhs: Tensor<T>,
    /// 1 where `0 ≤ u + dx ≤ W−1` and `0 ≤ v + dy ≤ H−1`, else 0, `(N,1,H,W)`.
    pub inside: Tensor<T>,
    /// The validity mask `M`, `(N,1,H,W)`.
    pub mask: Tensor<T>,
}

/// The forward–backward test of `fwd = F_{a,b}` against `bwd = F_{b,a}` (both `(N,2,H,W)`,
/// pixels), with all intermediate maps; see [`validity_mask`].
pub fn forward_backward_check<T: Element>(
    fwd: &Tensor<T>,
    bwd: &Tensor<T>,
    cfg: &MaskConfig,
) -> ForwardBackward<T> {
    let [n, c, h, w] = fwd.dims::<4>("validity_mask");
    assert!(
        c == 2 && bwd.shape() == fwd.shape(),
        "validity_mask: flows must both be (N,2,H,W), got {:?} and {:?}",
        fwd.shape(),
        bwd.shape()
    );
    no_grad(|| {
        let (f, b) = (fwd.detach(), bwd.detach());
        let bw = warp(&b, &f);
        let sq = |t: &Tensor<T>| t.square().sum_axes(&[1], true);
        let lhs = sq(&f.add(&bw));
        let rhs = (sq(&f).add(&sq(&bw)) * cfg.gamma1).add_scalar(cfg.gamma2);
        let hw = h * w;
        let fd = f.data();
        let (xmax, ymax) = (T::of((w - 1) as f64), T::of((h - 1) as f64));
        let mut inside = vec![T::zero(); n * hw];
        let mut mask = vec![T::zero(); n * hw];
        for b in 0..n {
            for y in 0..h {
                for x in 0..w {
                    let i = y * w + x;
                    let px = T::of(x as f64) + fd[b * 2 * hw + i];
                    let py = T::of(y as f64) + fd[b * 2 * hw + hw + i];
                    let ins = px >= T::zero() && px <= xmax && py >= T::zero() && py <= ymax;
                    let j = b * hw + i;
                    inside[j] = if ins { T::one() } else { T::zero() };
                    let ok = lhs.data()[j] <= rhs.data()[j] && (ins || !cfg.out_of_image);
                    mask[j] = if ok { T::one() } else { T::zero() };
                }
            }
        }
        ForwardBackward {
            bwd_warped: bw,
            lhs,
            rhs,
            inside: Tensor::from_vec(inside, &[n, 1, h, w]),
            mask: Tensor::from_vec(mask, &[n, 1, h, w]),
        }
    })
}

/// Validity mask of the forward flow (SPEC Eq. 4, UnFlow form): with
/// `F̂_b(x) = F_b(x + F_f(x))` (bilinear, zeros outside),
/// `M(x) = 0` where `|F_f(x) + F̂_b(x)|² > γ1·(|F_f(x)|² + |F̂_b(x)|²) + γ2`, and (if
/// `cfg.out_of_image`) where `x + F_f(x)` lies outside `[0, W−1]×[0, H−1]`; else 1.
/// `fwd`, `bwd (N,2,H,W)` in pixels of their scale → constant 0/1 mask `(N,1,H,W)` (no
/// gradient). The mask of the backward flow is `validity_mask(bwd, fwd, cfg)`.
pub fn validity_mask<T: Element>(fwd: &Tensor<T>, bwd: &Tensor<T>, cfg: &MaskConfig) -> Tensor<T> {
    forward_backward_check(fwd, bwd, cfg).mask
}
