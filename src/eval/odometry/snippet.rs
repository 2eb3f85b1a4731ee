//! SfMLearner's snippet ATE (`kitti_eval/pose_evaluation_utils.py::compute_ate`), as used by
//! the paper's Table II.
//!
//! The 2-frame relative poses are chained into overlapping snippets of `L = 5` frames (one
//! per start frame). Ground truth and prediction are both expressed in the snippet's first
//! camera, giving positions g_j, p_j (j = 0…L−1, g_0 = p_0 = 0). SfMLearner then
//! 1. aligns the first positions: p_j ← p_j + (g_0 − p_0);
//! 2. fits one scale s = Σ_j g_j·p_j / Σ_j ‖p_j‖²;
//! 3. ATE = √(Σ_j ‖s·p_j − g_j‖²) / L (the Frobenius norm divided by the number of frames,
//!    not by √L);
//!
//! and reports the mean ± population standard deviation (`np.std`) over snippets. Stereo
//! gives metric scale, so the same error with s = 1 is reported too.
//!
//! Positions are camera centres in the first camera's frame, as in SfMLearner's ground-truth
//! snippet files. monodepth2's re-implementation differs in two details that are *not*
//! reproduced: its `dump_xyz` multiplies the relative matrices as given (not their inverses),
//! and it also scores the shorter snippets at the end of a sequence.

use nalgebra::{Isometry3, Vector3};
use serde::{Deserialize, Serialize};

use super::poses::{chain_relative_poses, check_pair};
use crate::eval::{EvalError, Result, check};

/// Snippet settings.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub struct SnippetAteConfig {
    /// Frames per snippet, L (SfMLearner: 5).
    pub snippet_len: usize,
    /// Frames between the first frames of consecutive snippets (SfMLearner: 1).
    pub stride: usize,
}

impl Default for SnippetAteConfig {
    fn default() -> Self {
        Self {
            snippet_len: 5,
            stride: 1,
        }
    }
}

/// Mean and population standard deviation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MeanStd {
    /// Arithmetic mean.
    pub mean: f64,
    /// √(mean of squared deviations) — `np.std` with ddof = 0.
    pub std: f64,
}

impl MeanStd {
    /// Mean and population std of `values`; `None` when empty.
    pub fn of(values: &[f64]) -> Option<Self> {
        if values.is_empty() {
            return None;
        }
        let n = values.len() as f64;
        let mean = values.iter().sum::<f64>() / n;
        let var = values.iter().map(|v| (v - mean).powi(2)).sum::<f64>() / n;
        Some(Self {
            mean,
            std: var.sqrt(),
        })
    }
}

/// The ATE of one snippet.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct SnippetScore {
    /// Least-squares scale s = Σ g·p / Σ ‖p‖² (1 when the prediction has no extent).
    pub scale: f64,
    /// √(Σ ‖s·p_j − g_j‖²) / L.
    pub ate_scaled: f64,
    /// √(Σ ‖p_j − g_j‖²) / L.
    pub ate_unscaled: f64,
}

/// Snippet ATE over a sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct SnippetAte {
    /// Settings used.
    pub config: SnippetAteConfig,
    /// Number of snippets.
    pub snippets: usize,
    /// With the per-snippet scale (SfMLearner, the paper's Table II).
    pub scaled: MeanStd,
    /// Without scale (s = 1): metric stereo predictions.
    pub unscaled: MeanStd,
    /// One score per snippet; snippet i starts at frame i·stride.
    pub per_snippet: Vec<SnippetScore>,
}

/// Positions of cameras 0…k in the coordinates of camera 0, from relative poses
/// T_j = [R|T]_{j→j+1}: the translations of G_0 = I, G_{j+1} = G_j·T_j⁻¹.
pub fn snippet_positions(relative: &[Isometry3<f64>]) -> Vec<Vector3<f64>> {
    chain_relative_poses(relative)
        .iter()
        .map(|g| g.translation.vector)
        .collect()
}

/// SfMLearner's `compute_ate` on one snippet of positions (see the module doc).
///
/// Errors: different lengths, empty input, non-finite values.
pub fn snippet_ate_positions(gt: &[Vector3<f64>], pred: &[Vector3<f64>]) -> Result<SnippetScore> {
    if gt.is_empty() {
        return Err(EvalError::Empty {
            what: "snippet ground-truth positions",
        });
    }
    check::len("snippet predicted positions", pred.len(), gt.len())?;
    check::finite_f64(
        "snippet ground-truth positions",
        gt.iter().flatten().copied(),
    )?;
    check::finite_f64(
        "snippet predicted positions",
        pred.iter().flatten().copied(),
    )?;
    let offset = gt[0] - pred[0];
    let aligned: Vec<Vector3<f64>> = pred.iter().map(|p| p + offset).collect();
    let gp: f64 = gt.iter().zip(&aligned).map(|(g, p)| g.dot(p)).sum();
    let pp: f64 = aligned.iter().map(|p| p.norm_squared()).sum();
    let scale = if pp > 0.0 { gp / pp } else { 1.0 };
    let ate = |s: f64| -> f64 {
        let sq: f64 = gt
            .iter()
            .zip(&aligned)
            .map(|(g, p)| (s * p - g).norm_squared())
            .sum();
        sq.sqrt() / gt.len() as f64
    };
    Ok(SnippetScore {
        scale,
        ate_scaled: ate(scale),
        ate_unscaled: ate(1.0),
    })
}

/// Snippet ATE of a sequence from ground-truth and predicted relative poses
/// (`gt_rel[k]`, `pred_rel[k]` = [R|T]_{k→k+1}; use [`relative_poses`](super::relative_poses)
/// for a ground-truth trajectory). Snippets start at frames 0, stride, 2·stride, … while all L
/// frames exist.
///
/// Errors: different lengths, non-finite poses, `snippet_len < 2` or `stride = 0`, fewer than
/// `snippet_len` frames.
pub fn snippet_ate(
    gt_rel: &[Isometry3<f64>],
    pred_rel: &[Isometry3<f64>],
    config: &SnippetAteConfig,
) -> Result<SnippetAte> {
    check_pair(
        "ground-truth relative poses",
        gt_rel,
        "predicted relative poses",
        pred_rel,
    )?;
    if config.snippet_len < 2 || config.stride == 0 {
        return Err(EvalError::Invalid {
            what: "snippet config",
            reason: format!(
                "need snippet_len ≥ 2 and stride ≥ 1, got {} and {}",
                config.snippet_len, config.stride
            ),
        });
    }
    let steps = config.snippet_len - 1;
    if gt_rel.len() < steps {
        return Err(EvalError::Empty {
            what: "snippets (fewer frames than one snippet)",
        });
    }
    let per_snippet = (0..=gt_rel.len() - steps)
        .step_by(config.stride)
        .map(|i| {
            let g = snippet_positions(&gt_rel[i..i + steps]);
            let p = snippet_positions(&pred_rel[i..i + steps]);
            snippet_ate_positions(&g, &p)
        })
        .collect::<Result<Vec<_>>>()?;
    let scaled: Vec<f64> = per_snippet.iter().map(|s| s.ate_scaled).collect();
    let unscaled: Vec<f64> = per_snippet.iter().map(|s| s.ate_unscaled).collect();
    Ok(SnippetAte {
        config: *config,
        snippets: per_snippet.len(),
        scaled: MeanStd::of(&scaled).expect("at least one snippet"),
        unscaled: MeanStd::of(&unscaled).expect("at least one snippet"),
        per_snippet,
    })
}
