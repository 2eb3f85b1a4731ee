//! Odometry metrics against hand computations.

use nalgebra::{Isometry3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use resflow::eval::odometry::{
    chain_relative_poses, isometry_from_kitti_row, isometry_from_matrix, kitti_odometry_metrics,
    relative_pose_errors, relative_poses, snippet_ate, snippet_ate_positions, snippet_positions,
    trajectory_ate, umeyama,
};
use resflow::eval::{Alignment, EvalError, KittiOdometryConfig, SnippetAteConfig};

fn close(a: f64, b: f64, tol: f64) -> bool {
    (a - b).abs() <= tol
}

fn translation(x: f64, y: f64, z: f64) -> Isometry3<f64> {
    Isometry3::translation(x, y, z)
}

/// Camera-to-world poses along +z (the camera looks along +z), `step` metres apart.
fn straight(frames: usize, step: f64) -> Vec<Isometry3<f64>> {
    (0..frames)
        .map(|k| translation(0.0, 0.0, step * k as f64))
        .collect()
}

#[test]
fn relative_poses_and_chaining_are_inverse() {
    let mut rng = ChaCha8Rng::seed_from_u64(7);
    let traj: Vec<Isometry3<f64>> = (0..6)
        .map(|_| {
            let r = Vector3::new(
                rng.gen_range(-0.3..0.3),
                rng.gen_range(-0.3..0.3),
                rng.gen_range(-0.3..0.3),
            );
            let t = Vector3::new(
                rng.gen_range(-5.0..5.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-5.0..5.0),
            );
            Isometry3::new(t, r)
        })
        .collect();
    let rel = relative_poses(&traj);
    assert_eq!(rel.len(), 5);
    // T_k maps camera-k points to camera-(k+1) points: X_{k+1} = G_{k+1}⁻¹·G_k·X_k.
    let x_k = nalgebra::Point3::new(1.0, 2.0, 3.0);
    let world = traj[0] * x_k;
    assert!(((traj[1].inverse() * world) - rel[0] * x_k).norm() < 1e-12);
    // Chaining re-expresses the trajectory in the first camera's frame.
    let chained = chain_relative_poses(&rel);
    for (c, g) in chained.iter().zip(&traj) {
        let expect = traj[0].inverse() * g;
        assert!((c.to_homogeneous() - expect.to_homogeneous()).amax() < 1e-12);
    }
}

/// Camera 0 → camera 1: a 90° turn about y (X_1 = Ry(90°)·X_0); camera 1 → 2: 1 m forward
/// (X_2 = X_1 − (0, 0, 1)). Camera 1 looks along Ry(−90°)·ẑ = (−1, 0, 0) in camera-0
/// coordinates, so camera 2 sits at (−1, 0, 0) in the snippet's first frame.
#[test]
fn snippet_positions_are_in_the_first_camera_frame() {
    let turn = Isometry3::rotation(Vector3::new(0.0, std::f64::consts::FRAC_PI_2, 0.0));
    let forward = translation(0.0, 0.0, -1.0);
    let p = snippet_positions(&[turn, forward]);
    assert_eq!(p.len(), 3);
    assert!(p[0].norm() < 1e-12 && p[1].norm() < 1e-12);
    assert!(
        (p[2] - Vector3::new(-1.0, 0.0, 0.0)).norm() < 1e-12,
        "{}",
        p[2]
    );
}

/// One 5-frame snippet, pure translations.
/// GT: 1 m forward per frame, T_k = (0, 0, −1) → g_j = (0, 0, j), j = 0…4.
/// Prediction: T_k = (−0.1, 0, −0.5) → p_j = (0.1j, 0, 0.5j).
/// Σ g·p = 0.5·Σj² = 0.5·30 = 15;  Σ‖p‖² = 0.26·30 = 7.8;  s = 15/7.8 = 25/13.
/// ‖s·p_j − g_j‖² = j²·(0.26s² − s + 1) = j²/26 at s = 25/13 → Σ = 30/26 = 15/13,
/// ATE = √(15/13)/5 = 0.214834.
/// Without scale: j²·0.26 → Σ = 7.8, ATE = √7.8/5 = 0.558570.
#[test]
fn snippet_ate_matches_hand_computation() {
    let gt = vec![translation(0.0, 0.0, -1.0); 4];
    let pred = vec![translation(-0.1, 0.0, -0.5); 4];
    let r = snippet_ate(&gt, &pred, &SnippetAteConfig::default()).unwrap();
    assert_eq!(r.snippets, 1);
    let s = r.per_snippet[0];
    assert!(close(s.scale, 25.0 / 13.0, 1e-12));
    assert!(close(s.ate_scaled, (15.0f64 / 13.0).sqrt() / 5.0, 1e-12));
    assert!(close(s.ate_unscaled, 7.8f64.sqrt() / 5.0, 1e-12));
    assert_eq!(r.scaled.std, 0.0);
    assert!(close(r.scaled.mean, 0.214834, 1e-6));
}

/// Two snippets (6 frames). GT 1 m forward per frame. The prediction is exact except that it
/// stops on the last step: snippet 0 (steps 0–3) is exact → ATE 0; snippet 1 (steps 1–4) has
/// g = (0,0,0…4), p = (0,0,0,1,2,3,3).
/// Σ g·p = 1 + 4 + 9 + 12 = 26, Σ‖p‖² = 1 + 4 + 9 + 9 = 23, s = 26/23;
/// Σ‖s·p − g‖² = 14·(3/23)² + (78/23 − 4)² = 322/529 → ATE = √322/(23·5) = 0.156036.
/// Unscaled: only the last frame is 1 m off → ATE = 1/5 = 0.2.
/// Mean ± std of {0, a} = a/2 ± a/2.
#[test]
fn snippet_mean_and_population_std() {
    let gt = vec![translation(0.0, 0.0, -1.0); 5];
    let mut pred = gt.clone();
    pred[4] = Isometry3::identity();
    let r = snippet_ate(&gt, &pred, &SnippetAteConfig::default()).unwrap();
    assert_eq!(r.snippets, 2);
    assert!(r.per_snippet[0].ate_scaled < 1e-12);
    let a = 322f64.sqrt() / 115.0;
    assert!(close(r.per_snippet[1].scale, 26.0 / 23.0, 1e-12));
    assert!(close(r.per_snippet[1].ate_scaled, a, 1e-12));
    assert!(close(r.scaled.mean, a / 2.0, 1e-12) && close(r.scaled.std, a / 2.0, 1e-12));
    assert!(close(r.unscaled.mean, 0.1, 1e-12) && close(r.unscaled.std, 0.1, 1e-12));
}

/// SfMLearner aligns the first positions before fitting the scale.
#[test]
fn snippet_positions_offset_is_aligned() {
    let g = [Vector3::new(1.0, 0.0, 0.0), Vector3::new(1.0, 0.0, 2.0)];
    let p = [Vector3::new(5.0, 5.0, 5.0), Vector3::new(5.0, 5.0, 6.0)];
    let s = snippet_ate_positions(&g, &p).unwrap();
    // Aligned p = p + (g₀ − p₀) = (1,0,0), (1,0,1); Σ g·p = 1 + 3 = 4; Σ‖p‖² = 1 + 2 = 3;
    // s = 4/3.
    assert!(close(s.scale, 4.0 / 3.0, 1e-12));
    // residuals: (1/3, 0, 0) and (1/3, 0, −2/3) → Σ = 1/9 + 1/9 + 4/9 = 6/9; ATE = √(2/3)/2.
    assert!(close(s.ate_scaled, (2.0f64 / 3.0).sqrt() / 2.0, 1e-12));
}

/// GT 1 m/frame along z for 11 frames, prediction 1.1 m/frame: a 10% drift, the error at frame
/// k is 0.1·k → RMSE without alignment = 0.1·√(Σk²/11) = 0.1·√35; Sim3 removes it
/// (scale 1/1.1); every frame's relative error is 0.1 m, 0°.
#[test]
fn known_drift() {
    let gt = straight(11, 1.0);
    let pred = straight(11, 1.1);
    let none = trajectory_ate(&gt, &pred, Alignment::None).unwrap();
    assert!(close(none.rmse, 0.1 * 35f64.sqrt(), 1e-12));
    assert!(close(none.max, 1.0, 1e-12) && close(none.median, 0.5, 1e-12));
    assert!(close(none.mean, 0.5, 1e-12));
    let sim3 = trajectory_ate(&gt, &pred, Alignment::Sim3).unwrap();
    assert!(sim3.rmse < 1e-9, "{sim3:?}");
    assert!(close(sim3.scale, 1.0 / 1.1, 1e-9));
    let rpe = relative_pose_errors(&relative_poses(&gt), &relative_poses(&pred)).unwrap();
    assert_eq!(rpe.translation_m.len(), 10);
    assert!(rpe.translation_m.iter().all(|&t| close(t, 0.1, 1e-12)));
    assert!(close(rpe.rmse_translation_m, 0.1, 1e-12));
    assert!(rpe.mean_rotation_deg.abs() < 1e-6);
}

fn random_trajectory(rng: &mut ChaCha8Rng, n: usize) -> Vec<Isometry3<f64>> {
    (0..n)
        .map(|_| {
            let t = Vector3::new(
                rng.gen_range(-20.0..20.0),
                rng.gen_range(-2.0..2.0),
                rng.gen_range(-20.0..20.0),
            );
            let r = Vector3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            );
            Isometry3::new(t, r)
        })
        .collect()
}

/// pred = A⁻¹(gt) for a similarity A (s = 2.5): Sim3 recovers A exactly; SE3 recovers a scale-1
/// copy exactly but not the scaled one.
#[test]
fn umeyama_recovers_similarity_and_rigid_transforms() {
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let gt = random_trajectory(&mut rng, 30);
    let rot = Rotation3::from_scaled_axis(Vector3::new(0.4, -1.1, 0.7));
    let t = Vector3::new(3.0, -7.0, 12.0);
    let copy = |s: f64| -> Vec<Isometry3<f64>> {
        // pred position = (R⁻¹(g − t))/s, i.e. g = s·R·p + t.
        gt.iter()
            .map(|g| {
                let p = rot.inverse() * (g.translation.vector - t) / s;
                Isometry3::from_parts(Translation3::from(p), g.rotation)
            })
            .collect()
    };
    let scaled = copy(2.5);
    let src: Vec<Vector3<f64>> = scaled.iter().map(|p| p.translation.vector).collect();
    let dst: Vec<Vector3<f64>> = gt.iter().map(|p| p.translation.vector).collect();
    let a = umeyama(&src, &dst, true).unwrap();
    assert!(close(a.scale, 2.5, 1e-9), "{}", a.scale);
    assert!((a.rotation.matrix() - rot.matrix()).amax() < 1e-9);
    assert!((a.translation - t).amax() < 1e-8);
    assert!(trajectory_ate(&gt, &scaled, Alignment::Sim3).unwrap().rmse < 1e-9);
    assert!(trajectory_ate(&gt, &scaled, Alignment::Se3).unwrap().rmse > 1.0);

    let rigid = copy(1.0);
    let se3 = trajectory_ate(&gt, &rigid, Alignment::Se3).unwrap();
    assert!(se3.rmse < 1e-9 && se3.scale == 1.0, "{se3:?}");
    assert!(trajectory_ate(&gt, &rigid, Alignment::None).unwrap().rmse > 1.0);
}

/// Mirrored points: the best orthogonal map is a reflection; the fix must return a rotation.
#[test]
fn umeyama_reflection_fix() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let src: Vec<Vector3<f64>> = (0..20)
        .map(|_| {
            Vector3::new(
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
                rng.gen_range(-1.0..1.0),
            )
        })
        .collect();
    let dst: Vec<Vector3<f64>> = src.iter().map(|p| Vector3::new(-p.x, p.y, p.z)).collect();
    let a = umeyama(&src, &dst, false).unwrap();
    assert!(close(a.rotation.matrix().determinant(), 1.0, 1e-9));
}

/// Straight 200 m path, 1 m steps (201 poses), prediction scaled by 1.01.
/// Only L = 100 m fits: first frames 0, 10, …, 90 (10 segments); the devkit ends a segment at
/// the first frame with dist > first + 100, i.e. 101 m later. GT delta 101 m, predicted
/// 102.01 m → ‖t_E‖ = 1.01 m, divided by the nominal L = 100 → 1.01% (not 1%: the devkit's
/// segments overshoot L by one step). No rotation → 0 deg/100 m.
#[test]
fn kitti_segment_metric_on_a_straight_path() {
    let gt = straight(201, 1.0);
    let pred = straight(201, 1.01);
    let m = kitti_odometry_metrics(&gt, &pred, &KittiOdometryConfig::default()).unwrap();
    assert_eq!(m.segments, 10);
    assert!(close(m.path_length_m, 200.0, 1e-9));
    assert!(close(m.translation_percent, 1.01, 1e-9), "{m:?}");
    assert!(m.rotation_deg_per_100m.abs() < 1e-9);
    assert_eq!(m.per_length.len(), 1);
    assert_eq!(m.per_length[0].length_m, 100.0);
    assert_eq!(m.per_length[0].segments, 10);

    // A global rotation of the whole predicted trajectory changes nothing.
    let turn = Isometry3::rotation(Vector3::new(0.2, 1.0, -0.3));
    let turned: Vec<Isometry3<f64>> = pred.iter().map(|p| turn * p).collect();
    let m2 = kitti_odometry_metrics(&gt, &turned, &KittiOdometryConfig::default()).unwrap();
    assert!(close(m2.translation_percent, 1.01, 1e-9));
    // acos((tr R − 1)/2) resolves angles near 0 only to ≈ √ε ≈ 1e-8 rad (the devkit's formula).
    assert!(m2.rotation_deg_per_100m.abs() < 1e-4, "{m2:?}");
}

/// Same straight path; the predicted camera yaws by β per frame (pred_k = [Ry(kβ) | t_k]).
/// For a segment f → l = f + 101 with d = (0, 0, 101):
/// E = Δpred⁻¹·Δgt = [Ry(−101β) | Ry(−101β)(d − Ry(−fβ)d)]
/// → rotation 101β, translation ‖d − Ry(−fβ)d‖ = 2·101·sin(fβ/2).
#[test]
fn kitti_segment_metric_with_rotation_drift() {
    let beta = 1e-3;
    let gt = straight(201, 1.0);
    let pred: Vec<Isometry3<f64>> = gt
        .iter()
        .enumerate()
        .map(|(k, g)| {
            Isometry3::from_parts(
                g.translation,
                UnitQuaternion::from_euler_angles(0.0, k as f64 * beta, 0.0),
            )
        })
        .collect();
    let m = kitti_odometry_metrics(&gt, &pred, &KittiOdometryConfig::default()).unwrap();
    let r_expect = (101.0 * beta / 100.0).to_degrees() * 100.0;
    assert!(close(m.rotation_deg_per_100m, r_expect, 1e-6), "{m:?}");
    let t_expect = (0..10)
        .map(|i| {
            let f = 10.0 * i as f64;
            2.0 * 101.0 * (f * beta / 2.0).sin() / 100.0
        })
        .sum::<f64>()
        / 10.0
        * 100.0;
    assert!(
        close(m.translation_percent, t_expect, 1e-9),
        "{} vs {t_expect}",
        m.translation_percent
    );
}

#[test]
fn relative_pose_error_translation_and_rotation() {
    let gt = vec![Isometry3::new(Vector3::new(0.0, 0.0, -1.0), Vector3::new(0.0, 0.05, 0.0)); 3];
    let err = Isometry3::new(
        Vector3::new(0.3, 0.0, 0.4),
        Vector3::new(0.0, 0.0, 2f64.to_radians()),
    );
    let pred: Vec<Isometry3<f64>> = gt.iter().map(|g| g * err).collect();
    let r = relative_pose_errors(&gt, &pred).unwrap();
    assert!(r.translation_m.iter().all(|&t| close(t, 0.5, 1e-12)));
    assert!(r.rotation_deg.iter().all(|&a| close(a, 2.0, 1e-9)));
    assert!(close(r.mean_rotation_deg, 2.0, 1e-9));
}

#[test]
fn kitti_rows_and_matrices() {
    let row = [1.0, 0.0, 0.0, 1.5, 0.0, 1.0, 0.0, -2.0, 0.0, 0.0, 1.0, 30.0];
    let p = isometry_from_kitti_row(&row).unwrap();
    assert_eq!(p.translation.vector, Vector3::new(1.5, -2.0, 30.0));
    assert!(p.rotation.angle() < 1e-12);
    // A rotation with text-file rounding is projected onto SO(3).
    let r: Rotation3<f64> = Rotation3::from_euler_angles(0.1, 0.2, 0.3);
    let mut m = Matrix4::identity();
    for i in 0..3 {
        for j in 0..3 {
            m[(i, j)] = (r[(i, j)] * 1e6).round() / 1e6;
        }
    }
    let q = isometry_from_matrix(&m).unwrap();
    assert!((q.rotation.to_rotation_matrix().matrix() - r.matrix()).amax() < 1e-5);
    let mut bad = m;
    bad[(3, 0)] = 1.0;
    assert!(matches!(
        isometry_from_matrix(&bad),
        Err(EvalError::Invalid { .. })
    ));
    let mut scaled = m;
    scaled[(0, 0)] *= 2.0;
    assert!(matches!(
        isometry_from_matrix(&scaled),
        Err(EvalError::Invalid { .. })
    ));
    let mut nan = m;
    nan[(1, 3)] = f64::NAN;
    assert!(matches!(
        isometry_from_matrix(&nan),
        Err(EvalError::NonFinite { index: 13, .. })
    ));
}

#[test]
fn bad_odometry_inputs_are_typed_errors() {
    let gt = straight(10, 1.0);
    let rel = relative_poses(&gt);
    // Different lengths.
    let r = trajectory_ate(&gt, &gt[..9], Alignment::Se3);
    assert!(
        matches!(
            r,
            Err(EvalError::SizeMismatch {
                expected: 10,
                got: 9,
                ..
            })
        ),
        "{r:?}"
    );
    let r = snippet_ate(&rel, &rel[..8], &SnippetAteConfig::default());
    assert!(matches!(r, Err(EvalError::SizeMismatch { .. })), "{r:?}");
    // Empty.
    assert!(matches!(
        relative_pose_errors(&[], &[]),
        Err(EvalError::Empty { .. })
    ));
    assert!(matches!(
        trajectory_ate(&[], &[], Alignment::None),
        Err(EvalError::Empty { .. })
    ));
    // Fewer frames than a snippet.
    let r = snippet_ate(&rel[..3], &rel[..3], &SnippetAteConfig::default());
    assert!(matches!(r, Err(EvalError::Empty { .. })), "{r:?}");
    // Non-finite.
    let mut nan = gt.clone();
    nan[4].translation.vector.y = f64::NAN;
    let r = trajectory_ate(&gt, &nan, Alignment::Sim3);
    assert_eq!(
        r.unwrap_err(),
        EvalError::NonFinite {
            what: "predicted trajectory",
            index: 4
        }
    );
    // Too short for KITTI's 100 m segments.
    let r = kitti_odometry_metrics(&gt, &gt, &KittiOdometryConfig::default());
    assert!(
        matches!(r, Err(EvalError::TrajectoryTooShort { .. })),
        "{r:?}"
    );
    // Degenerate Sim3: all predicted positions equal.
    let still = vec![Isometry3::identity(); 10];
    let r = trajectory_ate(&gt, &still, Alignment::Sim3);
    assert!(matches!(r, Err(EvalError::Invalid { .. })), "{r:?}");
    let r = umeyama(&[Vector3::zeros()], &[Vector3::zeros()], false);
    assert!(matches!(r, Err(EvalError::Invalid { .. })), "{r:?}");
}

#[test]
fn motion_scale_recovers_a_uniformly_slow_prediction_and_is_undefined_without_motion() {
    let mut rng = ChaCha8Rng::seed_from_u64(14);
    let gt: Vec<Vector3<f64>> = (0..20)
        .map(|_| Vector3::new(rng.gen_range(-0.2..0.2), 0.0, rng.gen_range(0.3..1.5)))
        .collect();
    let slow: Vec<Vector3<f64>> = gt.iter().map(|g| g / 1.3).collect();
    let s = resflow::eval::motion_scale(&gt, &slow).unwrap();
    assert!(close(s, 1.3, 1e-12), "{s}");
    // the sequence's own average speed, forward: scale 1 (within a sequence the scale sees
    // only the mean; one average speed over *several* sequences shows as a spread across them)
    let avg = gt.iter().map(|g| g.z).sum::<f64>() / gt.len() as f64;
    let constant: Vec<Vector3<f64>> = gt.iter().map(|_| Vector3::new(0.0, 0.0, avg)).collect();
    let s = resflow::eval::motion_scale(&gt, &constant).unwrap();
    assert!(close(s, 1.0, 1e-12), "{s}");
    assert_eq!(
        resflow::eval::motion_scale(&gt, &vec![Vector3::zeros(); 20]),
        None
    );
    assert_eq!(resflow::eval::motion_scale(&gt, &slow[..3]), None);
    assert_eq!(resflow::eval::motion_scale(&[], &[]), None);
}

/// A constant-speed estimate of a drive with stops shows as a zero spread of its per-frame
/// translation lengths beside the truth's.
#[test]
fn the_speed_spread_exposes_an_estimate_that_does_not_follow_the_motion() {
    let speeds = [0.0, 0.2, 0.9, 1.3, 0.6, 0.0];
    let gt: Vec<Isometry3<f64>> = speeds
        .iter()
        .map(|&v| {
            Isometry3::from_parts(Translation3::new(0.0, 0.0, -v), UnitQuaternion::identity())
        })
        .collect();
    let constant: Vec<Isometry3<f64>> = gt
        .iter()
        .map(|_| {
            Isometry3::from_parts(
                Translation3::new(0.0, 0.0, -0.5),
                UnitQuaternion::identity(),
            )
        })
        .collect();
    let r = relative_pose_errors(&gt, &constant).unwrap();
    let m = speeds.iter().sum::<f64>() / 6.0;
    let sd = (speeds.iter().map(|v| (v - m) * (v - m)).sum::<f64>() / 6.0).sqrt();
    assert!(
        r.predicted_speed_std_m.abs() < 1e-12,
        "{}",
        r.predicted_speed_std_m
    );
    assert!(
        (r.true_speed_std_m - sd).abs() < 1e-12,
        "{} vs {sd}",
        r.true_speed_std_m
    );
    let exact = relative_pose_errors(&gt, &gt).unwrap();
    assert!((exact.predicted_speed_std_m - sd).abs() < 1e-12);
}
