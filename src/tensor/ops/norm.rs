//! Batch normalisation of `(N, C, H, W)` and `(N, C, D, H, W)` tensors (PyTorch
//! `F.batch_norm`). Kernels: [`crate::tensor::kernels::norm`].
//!
//! The recorded op keeps the input (shared storage with the caller's tensor, no copy), γ, and
//! the per-channel mean and `1/√(σ² + ε)` — never `x̂` or the output.

use super::Op;
use crate::tensor::kernels::norm::{
    NormDims, batch_norm_input_grad, channel_affine, channel_grad_sums, channel_mean_var,
};
use crate::tensor::{Element, Tensor};

/// A recorded batch norm. Inputs, in order: `x`, `γ`, `β`.
pub(crate) enum NormOp<T: Element> {
    BatchNorm {
        x: Tensor<T>,
        gamma: Tensor<T>,
        /// The statistics used to normalise (batch ones in training, running ones in eval).
        mean: Vec<T>,
        inv_std: Vec<T>,
        dims: NormDims,
        /// Whether the statistics depend on `x` (training mode).
        training: bool,
    },
}

impl<T: Element> NormOp<T> {
    pub(crate) fn backward(self, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            NormOp::BatchNorm {
                x,
                gamma,
                mean,
                inv_std,
                dims,
                training,
            } => {
                let g = grad.data();
                let (sg, sgx) = channel_grad_sums(g, x.data(), dims, &mean, &inv_std);
                let c = dims.c;
                let gx = needs[0].then(|| {
                    let m = dims.per_channel() as f64;
                    let cg: Vec<T> = (0..c).map(|k| gamma.data()[k] * inv_std[k]).collect();
                    let (c0, cx): (Vec<T>, Vec<T>) = if training {
                        (0..c)
                            .map(|k| {
                                let a = cg[k].as_f64();
                                (
                                    T::of(-a * sg[k] / m),
                                    T::of(-a * inv_std[k].as_f64() * sgx[k] / m),
                                )
                            })
                            .unzip()
                    } else {
                        (vec![T::zero(); c], vec![T::zero(); c])
                    };
                    let dx = batch_norm_input_grad(g, x.data(), dims, &mean, &cg, &c0, &cx);
                    Tensor::from_vec(dx, x.shape())
                });
                let ggamma = needs[1]
                    .then(|| Tensor::from_vec(sgx.iter().map(|&v| T::of(v)).collect(), &[c]));
                let gbeta = needs[2]
                    .then(|| Tensor::from_vec(sg.iter().map(|&v| T::of(v)).collect(), &[c]));
                vec![gx, ggamma, gbeta]
            }
        }
    }
}

/// Batch normalisation, the free-function form of [`Tensor::batch_norm`].
#[allow(clippy::too_many_arguments)]
pub fn batch_norm<T: Element>(
    x: &Tensor<T>,
    gamma: &Tensor<T>,
    beta: &Tensor<T>,
    running_mean: &mut Tensor<T>,
    running_var: &mut Tensor<T>,
    training: bool,
    momentum: f64,
    eps: f64,
) -> Tensor<T> {
    x.batch_norm(
        gamma,
        beta,
        running_mean,
        running_var,
        training,
        momentum,
        eps,
    )
}

impl<T: Element> Tensor<T> {
    /// Batch normalisation of `x (N, C, …)` (4-D or 5-D) with affine `γ, β (C)`:
    ///
    /// `y[n,c,…] = γ_c·(x[n,c,…] − μ_c)/√(σ²_c + ε) + β_c`.
    ///
    /// **Training** (`training = true`): `μ_c`, `σ²_c` are the batch mean and the *biased*
    /// variance over all axes but C (`M = N·D·H·W` values per channel), gradients flow through
    /// them, and the running buffers (`C`, no gradient) are updated in place:
    /// `rm ← (1 − momentum)·rm + momentum·μ`, `rv ← (1 − momentum)·rv + momentum·σ²·M/(M − 1)`
    /// (unbiased). Panics if `M = 1`, like PyTorch. **Eval**: `μ, σ²` are the running buffers
    /// (constants), which are left unchanged.
    ///
    /// Gradients: `∂β = Σ g`, `∂γ = Σ g·x̂`, and in training
    /// `∂x = γ/√(σ² + ε)·(g − Σg/M − x̂·Σ(g·x̂)/M)` (eval: `∂x = γ/√(σ² + ε)·g`).
    #[allow(clippy::too_many_arguments)]
    pub fn batch_norm(
        &self,
        gamma: &Tensor<T>,
        beta: &Tensor<T>,
        running_mean: &mut Tensor<T>,
        running_var: &mut Tensor<T>,
        training: bool,
        momentum: f64,
        eps: f64,
    ) -> Tensor<T> {
        let shape = self.shape();
        assert!(
            shape.len() == 4 || shape.len() == 5,
            "batch_norm: expected a 4-d (N,C,H,W) or 5-d (N,C,D,H,W) tensor, got shape {shape:?}"
        );
        let dims = NormDims {
            n: shape[0],
            c: shape[1],
            s: shape[2..].iter().product(),
        };
        let c = dims.c;
        for (name, t) in [
            ("gamma", gamma.shape()),
            ("beta", beta.shape()),
            ("running_mean", running_mean.shape()),
            ("running_var", running_var.shape()),
        ] {
            assert!(
                t == [c],
                "batch_norm: {name} has shape {t:?}, expected [{c}] for input shape {shape:?}"
            );
        }
        let (mean, var): (Vec<f64>, Vec<f64>) = if training {
            let m = dims.per_channel();
            assert!(
                m > 1,
                "batch_norm: expected more than 1 value per channel when training, got input shape {shape:?}"
            );
            let (mean, var) = channel_mean_var(self.data(), dims);
            let unbias = m as f64 / (m as f64 - 1.0);
            let rm = running_mean.data_mut();
            for k in 0..c {
                rm[k] = T::of((1.0 - momentum) * rm[k].as_f64() + momentum * mean[k]);
            }
            let rv = running_var.data_mut();
            for k in 0..c {
                rv[k] = T::of((1.0 - momentum) * rv[k].as_f64() + momentum * var[k] * unbias);
            }
            (mean, var)
        } else {
            (running_mean.to_f64_vec(), running_var.to_f64_vec())
        };
        let inv_std_f: Vec<f64> = var.iter().map(|v| 1.0 / (v + eps).sqrt()).collect();
        let mean_t: Vec<T> = mean.iter().map(|&v| T::of(v)).collect();
        let inv_std: Vec<T> = inv_std_f.iter().map(|&v| T::of(v)).collect();
        let scale: Vec<T> = (0..c)
            .map(|k| T::of(gamma.data()[k].as_f64() * inv_std_f[k]))
            .collect();
        let y = channel_affine(self.data(), dims, &mean_t, &scale, beta.data());
        Tensor::from_op(y, shape.to_vec(), &[self, gamma, beta], || {
            Op::Norm(NormOp::BatchNorm {
                x: self.detach(),
                gamma: gamma.detach(),
                mean: mean_t,
                inv_std,
                dims,
                training,
            })
        })
    }
}
