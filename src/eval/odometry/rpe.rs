//! Relative pose error per frame pair.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::poses::check_pair;
use crate::eval::Result;

/// Per-frame relative pose errors and their summaries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RelativePoseErrors {
    /// ‖t_E‖ for E_k = T_gt,k⁻¹·T_pred,k, in metres (equals ‖t_pred,k − t_gt,k‖).
    pub translation_m: Vec<f64>,
    /// Rotation angle of E_k, acos((tr R_E − 1)/2), in degrees.
    pub rotation_deg: Vec<f64>,
    /// Mean of `translation_m`.
    pub mean_translation_m: f64,
    /// √(mean of squares) of `translation_m`.
    pub rmse_translation_m: f64,
    /// Mean of `rotation_deg`.
    pub mean_rotation_deg: f64,
    /// √(mean of squares) of `rotation_deg`.
    pub rmse_rotation_deg: f64,
}

/// Relative pose error of each predicted 2-frame motion against the ground truth
/// (`gt_rel[k]`, `pred_rel[k]` = [R|T]_{k→k+1}): E_k = T_gt,k⁻¹·T_pred,k, translation error
/// ‖t_E‖ (m), rotation error = angle of R_E (deg).
///
/// Errors: different lengths, empty or non-finite poses.
pub fn relative_pose_errors(
    gt_rel: &[Isometry3<f64>],
    pred_rel: &[Isometry3<f64>],
) -> Result<RelativePoseErrors> {
    check_pair(
        "ground-truth relative poses",
        gt_rel,
        "predicted relative poses",
        pred_rel,
    )?;
    let (translation_m, rotation_deg): (Vec<f64>, Vec<f64>) = gt_rel
        .iter()
        .zip(pred_rel)
        .map(|(g, p)| {
            let e = g.inverse() * p;
            (
                e.translation.vector.norm(),
                super::rotation_error(&e).to_degrees(),
            )
        })
        .unzip();
    let n = translation_m.len() as f64;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n;
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    Ok(RelativePoseErrors {
        mean_translation_m: mean(&translation_m),
        rmse_translation_m: rms(&translation_m),
        mean_rotation_deg: mean(&rotation_deg),
        rmse_rotation_deg: rms(&rotation_deg),
        translation_m,
        rotation_deg,
    })
}
