//! A local matching-cost volume: how well `a` matches `b` shifted by every integer
//! displacement of a small window — the evidence a flow network matches on (as the
//! correlation layers of FlowNetC / PWC-Net), here as a constant input feature.

use super::pyramid;
use rayon::prelude::*;

use crate::tensor::{Element, Tensor, no_grad};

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
    /// The softmin temperature the networks' input volumes use, `τ = 0.02` (a cost
    /// difference of 0.02 — 2 % of the intensity range — is a factor `e` in probability).
    pub const TEMPERATURE: f64 = 0.02;

    /// Radius `r` at level `ℓ`, temperature [`CostVolumeConfig::TEMPERATURE`].
    pub fn new(radius: usize, level: usize) -> Self {
        CostVolumeConfig {
            radius,
            level,
            temperature: Self::TEMPERATURE,
        }
    }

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
    let [_, _, h, w] = a.dims::<4>("local_cost_volume");
    let p = local_cost_volume_coarse(a, b, cfg);
    if cfg.level == 0 {
        p
    } else {
        no_grad(|| p.resize_nearest([h, w]))
    }
}

/// [`local_cost_volume`] at its matching level, before the upsampling:
/// `(N, (2r+1)², H/2^ℓ, W/2^ℓ)`, a constant (no gradient). The costs are one pass over the
/// images per displacement (no intermediate tensors: a pose step builds this volume for every
/// pair it sees, `resflow bench`'s `posenet_cv1_gn_fwd_bwd`), then [`Tensor::softmax`].
pub fn local_cost_volume_coarse<T: Element>(
    a: &Tensor<T>,
    b: &Tensor<T>,
    cfg: &CostVolumeConfig,
) -> Tensor<T> {
    let [n, c, _, _] = a.dims::<4>("local_cost_volume");
    assert_eq!(
        b.shape(),
        a.shape(),
        "local_cost_volume: images {:?} and {:?} differ in shape",
        a.shape(),
        b.shape()
    );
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
        let (r, d) = (cfg.radius as isize, cfg.channels());
        let (ad, bd) = (al.data(), bl.data());
        let plane = hl * wl;
        let inv_c = T::of(1.0 / c as f64);
        let mut costs = vec![T::zero(); n * d * plane];
        costs.par_chunks_mut(plane).enumerate().for_each_init(
            // one scratch plane of raw costs per worker, reused across displacements
            || vec![T::zero(); plane],
            |e, (k, out)| {
                let (i, delta) = (k / d, (k % d) as isize);
                let (dy, dx) = (delta / (2 * r + 1) - r, delta % (2 * r + 1) - r);
                let (ai, bi) = (&ad[i * c * plane..], &bd[i * c * plane..]);
                // e_δ(p) = mean_c |a(p) − b(p + δ)|, b = 0 outside the image
                for y in 0..hl {
                    let sy = y as isize + dy;
                    let row_in = (0..hl as isize).contains(&sy);
                    for x in 0..wl {
                        let sx = x as isize + dx;
                        let inside = row_in && (0..wl as isize).contains(&sx);
                        let mut s = T::zero();
                        for ch in 0..c {
                            let av = ai[ch * plane + y * wl + x];
                            let bv = if inside {
                                bi[ch * plane + sy as usize * wl + sx as usize]
                            } else {
                                T::zero()
                            };
                            s += (av - bv).abs();
                        }
                        e[y * wl + x] = s * inv_c;
                    }
                }
                if hl > 1 && wl > 1 {
                    // the 3×3 box mean, reflected at the border (index −1 → 1, len → len − 2)
                    let refl = |i: isize, len: usize| -> usize {
                        if i < 0 {
                            1
                        } else if i as usize >= len {
                            len - 2
                        } else {
                            i as usize
                        }
                    };
                    let ninth = T::of(1.0 / 9.0);
                    for y in 0..hl {
                        for x in 0..wl {
                            let mut s = T::zero();
                            for v in -1..=1 {
                                let row = refl(y as isize + v, hl) * wl;
                                for u in -1..=1 {
                                    s += e[row + refl(x as isize + u, wl)];
                                }
                            }
                            out[y * wl + x] = s * ninth;
                        }
                    }
                } else {
                    out.copy_from_slice(e);
                }
            },
        );
        Tensor::from_vec(costs, &[n, d, hl, wl])
            .mul_scalar(-1.0 / cfg.temperature)
            .softmax(1)
    })
}
