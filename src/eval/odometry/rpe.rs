//! Relative pose error per frame pair.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::poses::check_pair;
use crate::eval::Result;

/// Frames whose true translation is shorter than this (metres) have no relative translation
/// error (1 cm).
pub const MIN_MOTION_M: f64 = 0.01;

/// Per-frame relative pose errors and their summaries.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct RelativePoseErrors {
    /// ‖t_E‖ for E_k = T_gt,k⁻¹·T_pred,k, in metres (equals ‖t_pred,k − t_gt,k‖).
    pub translation_m: Vec<f64>,
    /// Rotation angle of E_k, acos((tr R_E − 1)/2), in degrees (= angle(R_gtᵀ·R_pred)).
    pub rotation_deg: Vec<f64>,
    /// ‖t_pred,k − t_gt,k‖ / ‖t_gt,k‖ · 100: the translation error as a percentage of the
    /// frame's true motion; `None` for frames that move less than [`MIN_MOTION_M`].
    pub translation_percent: Vec<Option<f64>>,
    /// Mean of the defined `translation_percent` values; `None` if no frame moves.
    pub mean_translation_percent: Option<f64>,
    /// Number of frames in `mean_translation_percent`.
    pub translation_percent_frames: usize,
    /// Mean of `translation_m`.
    pub mean_translation_m: f64,
    /// √(mean of squares) of `translation_m`.
    pub rmse_translation_m: f64,
    /// Mean of `rotation_deg`.
    pub mean_rotation_deg: f64,
    /// √(mean of squares) of `rotation_deg`.
    pub rmse_rotation_deg: f64,
    /// Standard deviation over the frames of the predicted per-frame translation length
    /// ‖t_pred,k‖ (m): beside `true_speed_std_m`, it shows an estimator whose output does not
    /// follow the motion (a collapsed network predicts one speed: ≈ 0 here).
    pub predicted_speed_std_m: f64,
    /// The same for the true motion, ‖t_gt,k‖ (m).
    pub true_speed_std_m: f64,
}

/// Relative pose error of each predicted 2-frame motion against the ground truth
/// (`gt_rel[k]`, `pred_rel[k]` = [R|T]_{k→k+1}): E_k = T_gt,k⁻¹·T_pred,k, translation error
/// ‖t_E‖ (m), rotation error = angle of R_E (deg), and the translation error relative to the
/// true motion, ‖t_pred − t_gt‖/‖t_gt‖ (%, frames with ‖t_gt‖ ≥ [`MIN_MOTION_M`]).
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
    let translation_percent: Vec<Option<f64>> = gt_rel
        .iter()
        .zip(&translation_m)
        .map(|(g, e)| {
            let m = g.translation.vector.norm();
            (m >= MIN_MOTION_M).then(|| 100.0 * e / m)
        })
        .collect();
    let defined: Vec<f64> = translation_percent.iter().flatten().copied().collect();
    let mean_translation_percent =
        (!defined.is_empty()).then(|| defined.iter().sum::<f64>() / defined.len() as f64);
    let n = translation_m.len() as f64;
    let mean = |v: &[f64]| v.iter().sum::<f64>() / n;
    let rms = |v: &[f64]| (v.iter().map(|x| x * x).sum::<f64>() / n).sqrt();
    let speed_std = |rel: &[Isometry3<f64>]| {
        let v: Vec<f64> = rel.iter().map(|g| g.translation.vector.norm()).collect();
        let m = mean(&v);
        (v.iter().map(|x| (x - m) * (x - m)).sum::<f64>() / n).sqrt()
    };
    Ok(RelativePoseErrors {
        predicted_speed_std_m: speed_std(pred_rel),
        true_speed_std_m: speed_std(gt_rel),
        mean_translation_m: mean(&translation_m),
        rmse_translation_m: rms(&translation_m),
        mean_rotation_deg: mean(&rotation_deg),
        rmse_rotation_deg: rms(&rotation_deg),
        translation_m,
        rotation_deg,
        translation_percent,
        mean_translation_percent,
        translation_percent_frames: defined.len(),
    })
}

/// The least-squares scale of predicted per-frame translations against the true ones,
/// s* = argmin_s Σ_k ‖s·t_pred,k − t_gt,k‖² = Σ_k t_gt,k·t_pred,k / Σ_k ‖t_pred,k‖²
/// (the scale a Sim3 alignment of the motions would apply: s* > 1 means the prediction is too
/// slow, s* < 1 too fast). A network that learned one average speed shows s* > 1 on fast
/// sequences and s* < 1 on slow ones.
///
/// Returns `None` when the inputs are empty, of different lengths, or every predicted
/// translation is zero (no scale is defined).
pub fn motion_scale(
    gt_translations: &[nalgebra::Vector3<f64>],
    pred_translations: &[nalgebra::Vector3<f64>],
) -> Option<f64> {
    if gt_translations.is_empty() || gt_translations.len() != pred_translations.len() {
        return None;
    }
    let gp: f64 = gt_translations
        .iter()
        .zip(pred_translations)
        .map(|(g, p)| g.dot(p))
        .sum();
    let pp: f64 = pred_translations.iter().map(|p| p.norm_squared()).sum();
    (pp > 0.0 && gp.is_finite()).then(|| gp / pp)
}
