//! Full-trajectory ATE after rigid (SE3) or similarity (Sim3) alignment, by Umeyama's method
//! (Umeyama 1991, "Least-squares estimation of transformation parameters between two point
//! patterns").

use nalgebra::{Isometry3, Matrix3, Rotation3, Vector3};
use serde::{Deserialize, Serialize};

use super::poses::check_pair;
use crate::eval::{EvalError, Result, check};

/// A similarity transform x ↦ s·R·x + t.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Sim3 {
    /// Rotation R.
    pub rotation: Rotation3<f64>,
    /// Translation t.
    pub translation: Vector3<f64>,
    /// Scale s (1 for a rigid transform).
    pub scale: f64,
}

impl Sim3 {
    /// The identity.
    pub fn identity() -> Self {
        Self {
            rotation: Rotation3::identity(),
            translation: Vector3::zeros(),
            scale: 1.0,
        }
    }

    /// s·R·x + t.
    pub fn apply(&self, x: &Vector3<f64>) -> Vector3<f64> {
        self.scale * (self.rotation * x) + self.translation
    }
}

/// Which alignment precedes the full-trajectory ATE.
#[derive(Clone, Copy, Debug, PartialEq, Eq, Serialize, Deserialize)]
pub enum Alignment {
    /// None: positions compared as given (both trajectories should start at the same pose).
    None,
    /// Rigid: rotation and translation (metric predictions, e.g. stereo).
    Se3,
    /// Similarity: rotation, translation and scale (monocular predictions).
    Sim3,
}

/// Umeyama's least-squares alignment of `src` onto `dst`: the (s,) R, t minimising
/// Σ_i ‖dst_i − (s·R·src_i + t)‖².
///
/// With means μ_x, μ_y, variance σ_x² = (1/n)Σ‖x_i − μ_x‖² and covariance
/// Σ_xy = (1/n)Σ (y_i − μ_y)(x_i − μ_x)ᵀ = U·D·Vᵀ (SVD): S = diag(1, 1, ±1) with −1 on the
/// smallest singular value when det(U)·det(V) < 0 (the reflection fix), R = U·S·Vᵀ,
/// s = tr(D·S)/σ_x² (s = 1 when `with_scale` is false), t = μ_y − s·R·μ_x.
///
/// Errors: different lengths, fewer than 2 points, non-finite values, all `src` points equal
/// when `with_scale`.
pub fn umeyama(src: &[Vector3<f64>], dst: &[Vector3<f64>], with_scale: bool) -> Result<Sim3> {
    check::len("umeyama destination points", dst.len(), src.len())?;
    if src.len() < 2 {
        return Err(EvalError::Invalid {
            what: "umeyama points",
            reason: format!("need at least 2 point pairs, got {}", src.len()),
        });
    }
    check::finite_f64("umeyama source points", src.iter().flatten().copied())?;
    check::finite_f64("umeyama destination points", dst.iter().flatten().copied())?;
    let n = src.len() as f64;
    let mu_x = src.iter().sum::<Vector3<f64>>() / n;
    let mu_y = dst.iter().sum::<Vector3<f64>>() / n;
    let var_x = src.iter().map(|x| (x - mu_x).norm_squared()).sum::<f64>() / n;
    let cov = src
        .iter()
        .zip(dst)
        .map(|(x, y)| (y - mu_y) * (x - mu_x).transpose())
        .sum::<Matrix3<f64>>()
        / n;
    let svd = cov.svd(true, true);
    let (u, v_t) = (svd.u.expect("u computed"), svd.v_t.expect("v computed"));
    let d = svd.singular_values;
    let mut s_diag = Vector3::new(1.0, 1.0, 1.0);
    if u.determinant() * v_t.determinant() < 0.0 {
        s_diag[d.imin()] = -1.0;
    }
    let rotation = Rotation3::from_matrix_unchecked(u * Matrix3::from_diagonal(&s_diag) * v_t);
    let scale = if with_scale {
        if var_x <= f64::EPSILON * mu_x.norm_squared().max(1.0) {
            return Err(EvalError::Invalid {
                what: "umeyama source points",
                reason: "all points coincide, the scale is undefined".into(),
            });
        }
        d.dot(&s_diag) / var_x
    } else {
        1.0
    };
    let translation = mu_y - scale * (rotation * mu_x);
    Ok(Sim3 {
        rotation,
        translation,
        scale,
    })
}

/// Full-trajectory absolute trajectory error.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct TrajectoryAte {
    /// Alignment applied to the prediction before comparing positions.
    pub alignment: Alignment,
    /// Number of poses.
    pub frames: usize,
    /// √((1/n)·Σ‖g_k − A(p_k)‖²) in metres.
    pub rmse: f64,
    /// Mean of ‖g_k − A(p_k)‖.
    pub mean: f64,
    /// Median of ‖g_k − A(p_k)‖.
    pub median: f64,
    /// Largest ‖g_k − A(p_k)‖.
    pub max: f64,
    /// Scale of the alignment A (1 unless Sim3).
    pub scale: f64,
}

/// ATE of camera positions of two camera-to-world trajectories of equal length after
/// aligning the prediction onto the ground truth ([`umeyama`] on the positions).
///
/// Errors: different lengths, empty or non-finite poses, degenerate alignment (see
/// [`umeyama`]).
pub fn trajectory_ate(
    gt: &[Isometry3<f64>],
    pred: &[Isometry3<f64>],
    alignment: Alignment,
) -> Result<TrajectoryAte> {
    check_pair("ground-truth trajectory", gt, "predicted trajectory", pred)?;
    let g: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
    let p: Vec<Vector3<f64>> = pred.iter().map(|p| p.translation.vector).collect();
    let transform = match alignment {
        Alignment::None => Sim3::identity(),
        Alignment::Se3 => umeyama(&p, &g, false)?,
        Alignment::Sim3 => umeyama(&p, &g, true)?,
    };
    let mut errors: Vec<f64> = g
        .iter()
        .zip(&p)
        .map(|(g, p)| (g - transform.apply(p)).norm())
        .collect();
    let n = errors.len() as f64;
    let rmse = (errors.iter().map(|e| e * e).sum::<f64>() / n).sqrt();
    let mean = errors.iter().sum::<f64>() / n;
    let median = crate::eval::stats::median(&errors).expect("at least one pose");
    errors.sort_by(f64::total_cmp);
    Ok(TrajectoryAte {
        alignment,
        frames: errors.len(),
        rmse,
        mean,
        median,
        max: errors[errors.len() - 1],
        scale: transform.scale,
    })
}
