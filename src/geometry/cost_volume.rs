//! A local matching-cost volume: how well `a` matches `b` shifted by every integer
//! displacement of a small window — the evidence a flow network matches on (as the
//! correlation layers of FlowNetC / PWC-Net), here as a constant input feature.

use super::pyramid;
use crate::tensor::{Element, PadMode, Tensor, no_grad};

/// Settings of [`local_cost_volume`].
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct CostVolumeConfig {
    /// Window radius `r` in pixels of the matching level: displacements `δ ∈ [−r, r]²`,
    /// `(2r+1)²` channels.
    pub radius: usize,
    /// Matching level `ℓ`: both images are area-downsampled by `2^ℓ` first, so the window
    /// covers `±r·2^ℓ` pixels of the input.
    pub level: usize,
    /// Softmin temperature `τ` of the costs.
    pub temperature: f64,
}

impl CostVolumeConfig {
    /// Number of channels, `(2r+1)²`.
    pub fn channels(&self) -> usize {
        (2 * self.radius + 1).pow(2)
    }
}

/// The local cost volume of `a` against `b`, both `(N,C,H,W)` with `H, W` divisible by
/// `2^ℓ`: with `a_ℓ`, `b_ℓ` the images area-downsampled by `2^ℓ`,
/// `c_δ(p) = box3( mean_c |a_ℓ(p) − b_ℓ(p + δ)| )` (zeros outside `b`, the 3×3 box mean with
/// reflection at the border) for `δ = (dy, dx)`, `dy, dx ∈ [−r, r]` row-major, then
/// `P_δ(p) = softmax_δ(−c_δ(p)/τ)` — a distribution over displacements, peaked where one
/// displacement matches and flat where none does (untextured regions) — upsampled to `H×W`
/// by nearest neighbour. Output `(N, (2r+1)², H, W)`, a constant (no gradient).
pub fn local_cost_volume<T: Element>(
    a: &Tensor<T>,
    b: &Tensor<T>,
    cfg: &CostVolumeConfig,
) -> Tensor<T> {
    let [n, c, h, w] = a.dims::<4>("local_cost_volume");
    assert_eq!(
        b.shape(),
        a.shape(),
        "local_cost_volume: images {:?} and {:?} differ in shape",
        a.shape(),
        b.shape()
    );
    let _ = (n, c);
    no_grad(|| {
        let (a, b) = (a.detach(), b.detach());
        let (al, bl) = if cfg.level == 0 {
            (a, b)
        } else {
            (
                pyramid(&a, cfg.level + 1).swap_remove(cfg.level),
                pyramid(&b, cfg.level + 1).swap_remove(cfg.level),
            )
        };
        let [_, _, hl, wl] = al.dims::<4>("local_cost_volume");
        let r = cfg.radius;
        let bp = bl.pad2d([r, r, r, r], PadMode::Zeros);
        let mut costs = Vec::with_capacity(cfg.channels());
        for dy in 0..=2 * r {
            for dx in 0..=2 * r {
                let shifted = bp.narrow(2, dy, hl).narrow(3, dx, wl);
                let e = al.sub(&shifted).abs().mean_axes(&[1], true);
                let e = if hl > 1 && wl > 1 {
                    e.pad2d([1, 1, 1, 1], PadMode::Reflect).avg_pool2d(3, 1)
                } else {
                    e
                };
                costs.push(e);
            }
        }
        let refs: Vec<&Tensor<T>> = costs.iter().collect();
        let p = Tensor::cat(&refs, 1)
            .mul_scalar(-1.0 / cfg.temperature)
            .softmax(1);
        if cfg.level == 0 {
            p
        } else {
            p.resize_nearest([h, w])
        }
    })
}
