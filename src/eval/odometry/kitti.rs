//! The KITTI odometry devkit's segment metric (`evaluate_odometry.cpp`): for every first
//! frame (step 10 frames) and every length L ∈ {100, 200, …, 800} m, the segment ends at the
//! first frame whose ground-truth path distance exceeds L; its error pose is
//! E = (G_p,first⁻¹·G_p,last)⁻¹ · (G_g,first⁻¹·G_g,last); translation error ‖t_E‖/L,
//! rotation error acos(clamp((tr R_E − 1)/2, −1, 1))/L; both averaged over all segments of
//! all lengths. Reported in % and deg/100 m, as the KITTI leaderboard.

use nalgebra::Isometry3;
use serde::{Deserialize, Serialize};

use super::poses::check_pair;
use crate::eval::{EvalError, Result};

/// Segment settings.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KittiOdometryConfig {
    /// Segment lengths in metres (devkit: 100, 200, …, 800).
    pub lengths_m: Vec<f64>,
    /// Frames between segment starts (devkit: 10, "every second").
    pub step_frames: usize,
}

impl Default for KittiOdometryConfig {
    fn default() -> Self {
        Self {
            lengths_m: (1..=8).map(|k| 100.0 * f64::from(k)).collect(),
            step_frames: 10,
        }
    }
}

/// The error of one segment (the devkit's `errors` struct).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KittiSegmentError {
    /// First frame of the segment.
    pub first_frame: usize,
    /// Last frame: the first whose path distance exceeds that of `first_frame` by the length.
    pub last_frame: usize,
    /// Nominal segment length L (m).
    pub length_m: f64,
    /// ‖t_E‖ / L (dimensionless: metres per metre).
    pub translation_error: f64,
    /// angle(R_E) / L (radians per metre).
    pub rotation_error_rad_per_m: f64,
}

/// Averages over the segments of one length.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct KittiLengthStats {
    /// Segment length (m).
    pub length_m: f64,
    /// Segments of this length.
    pub segments: usize,
    /// Mean translation error in percent.
    pub translation_percent: f64,
    /// Mean rotation error in degrees per 100 m.
    pub rotation_deg_per_100m: f64,
}

/// The KITTI segment metric of one sequence.
#[derive(Clone, Debug, PartialEq, Serialize, Deserialize)]
pub struct KittiOdometryMetrics {
    /// Ground-truth path length (m).
    pub path_length_m: f64,
    /// Segments evaluated (all lengths).
    pub segments: usize,
    /// Mean over all segments of ‖t_E‖/L, in percent.
    pub translation_percent: f64,
    /// Mean over all segments of angle(R_E)/L, in degrees per 100 m.
    pub rotation_deg_per_100m: f64,
    /// The same per length (lengths without segments are left out).
    pub per_length: Vec<KittiLengthStats>,
}

/// Cumulative path distance of camera-to-world poses: dist_0 = 0,
/// dist_k = dist_{k−1} + ‖t_k − t_{k−1}‖ (devkit `trajectoryDistances`).
pub fn trajectory_distances(poses: &[Isometry3<f64>]) -> Vec<f64> {
    let mut dist = Vec::with_capacity(poses.len());
    let mut total = 0.0;
    for (k, pose) in poses.iter().enumerate() {
        if k > 0 {
            total += (pose.translation.vector - poses[k - 1].translation.vector).norm();
        }
        dist.push(total);
    }
    dist
}

/// The first frame i ≥ `first_frame` with dist_i > dist_first + `length` (devkit
/// `lastFrameFromSegmentLength`; note the strict inequality), or `None`.
pub fn last_frame_from_segment_length(
    dist: &[f64],
    first_frame: usize,
    length: f64,
) -> Option<usize> {
    let start = *dist.get(first_frame)?;
    (first_frame..dist.len()).find(|&i| dist[i] > start + length)
}

/// Rotation angle of an error pose, acos(clamp((a + b + c − 1)/2, −1, 1)) with a, b, c the
/// diagonal of its rotation matrix (devkit `rotationError`), in radians.
pub fn rotation_error(pose_error: &Isometry3<f64>) -> f64 {
    let r = pose_error.rotation.to_rotation_matrix();
    let m = r.matrix();
    let d = 0.5 * (m[(0, 0)] + m[(1, 1)] + m[(2, 2)] - 1.0);
    d.clamp(-1.0, 1.0).acos()
}

/// Translation length of an error pose, ‖t_E‖ (devkit `translationError`).
pub fn translation_error(pose_error: &Isometry3<f64>) -> f64 {
    pose_error.translation.vector.norm()
}

/// Every segment error of a sequence (devkit `calcSequenceErrors`), from camera-to-world
/// trajectories of equal length.
///
/// Errors: different lengths, empty or non-finite poses, an invalid config.
pub fn kitti_segment_errors(
    gt: &[Isometry3<f64>],
    pred: &[Isometry3<f64>],
    config: &KittiOdometryConfig,
) -> Result<Vec<KittiSegmentError>> {
    check_pair("ground-truth trajectory", gt, "predicted trajectory", pred)?;
    if config.step_frames == 0
        || config.lengths_m.is_empty()
        || config
            .lengths_m
            .iter()
            .any(|l| !(l.is_finite() && *l > 0.0))
    {
        return Err(EvalError::Invalid {
            what: "KITTI odometry config",
            reason: format!(
                "need step_frames ≥ 1 and positive finite lengths, got {} and {:?}",
                config.step_frames, config.lengths_m
            ),
        });
    }
    let dist = trajectory_distances(gt);
    let mut errors = Vec::new();
    for first in (0..gt.len()).step_by(config.step_frames) {
        for &length in &config.lengths_m {
            let Some(last) = last_frame_from_segment_length(&dist, first, length) else {
                continue;
            };
            let delta_gt = gt[first].inverse() * gt[last];
            let delta_pred = pred[first].inverse() * pred[last];
            let pose_error = delta_pred.inverse() * delta_gt;
            errors.push(KittiSegmentError {
                first_frame: first,
                last_frame: last,
                length_m: length,
                translation_error: translation_error(&pose_error) / length,
                rotation_error_rad_per_m: rotation_error(&pose_error) / length,
            });
        }
    }
    Ok(errors)
}

/// The KITTI segment metric of a sequence: [`kitti_segment_errors`] averaged over all
/// segments and per length, in % and deg/100 m.
///
/// Errors: as [`kitti_segment_errors`], and [`EvalError::TrajectoryTooShort`] when the
/// ground-truth path is not longer than the shortest segment length.
pub fn kitti_odometry_metrics(
    gt: &[Isometry3<f64>],
    pred: &[Isometry3<f64>],
    config: &KittiOdometryConfig,
) -> Result<KittiOdometryMetrics> {
    let errors = kitti_segment_errors(gt, pred, config)?;
    let path_length_m = *trajectory_distances(gt).last().expect("non-empty");
    if errors.is_empty() {
        return Err(EvalError::TrajectoryTooShort {
            length_m: path_length_m,
            needed_m: config
                .lengths_m
                .iter()
                .copied()
                .fold(f64::INFINITY, f64::min),
        });
    }
    let summarise = |segs: &[&KittiSegmentError]| -> (f64, f64) {
        let n = segs.len() as f64;
        let t = segs.iter().map(|e| e.translation_error).sum::<f64>() / n;
        let r = segs.iter().map(|e| e.rotation_error_rad_per_m).sum::<f64>() / n;
        (100.0 * t, r.to_degrees() * 100.0)
    };
    let all: Vec<&KittiSegmentError> = errors.iter().collect();
    let (translation_percent, rotation_deg_per_100m) = summarise(&all);
    let per_length = config
        .lengths_m
        .iter()
        .filter_map(|&length| {
            let segs: Vec<&KittiSegmentError> =
                errors.iter().filter(|e| e.length_m == length).collect();
            (!segs.is_empty()).then(|| {
                let (t, r) = summarise(&segs);
                KittiLengthStats {
                    length_m: length,
                    segments: segs.len(),
                    translation_percent: t,
                    rotation_deg_per_100m: r,
                }
            })
        })
        .collect();
    Ok(KittiOdometryMetrics {
        path_length_m,
        segments: errors.len(),
        translation_percent,
        rotation_deg_per_100m,
        per_length,
    })
}
