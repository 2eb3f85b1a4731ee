//! 3D motion of moving objects (Eq. 9–10) on a synthetic scene with exact flow and depth.

use nalgebra::{Isometry3, Matrix3, Point3, Translation3, UnitQuaternion, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use resflow::eval::motion::{
    instance_motion, instance_motions, motion_error, motion_vectors, ransac_motion,
    reprojection_motion,
};
use resflow::eval::{
    EvalError, MotionConfig, MotionDirection, MotionEstimator, MotionScene, RansacConfig,
    Refinement, ReprojectionConfig, ReprojectionObservation,
};

const W: usize = 96;
const H: usize = 64;

fn intrinsics() -> Matrix3<f64> {
    Matrix3::new(80.0, 0.0, 47.5, 0.0, 80.0, 31.5, 0.0, 0.0, 1.0)
}

/// [R|T]_{t→t+1}: a 2° turn about y and 0.8 m forward (static points come 0.8 m closer).
fn camera_motion() -> Isometry3<f64> {
    Isometry3::from_parts(
        Translation3::new(0.05, 0.0, -0.8),
        UnitQuaternion::from_euler_angles(0.0, 2f64.to_radians(), 0.0),
    )
}

struct Object {
    x: std::ops::Range<usize>,
    y: std::ops::Range<usize>,
    motion: Vector3<f64>,
    /// Depth of the object's surface at t+1 (a plane z = const in camera-(t+1) coordinates, so
    /// that bilinear sampling of D_{t+1} at p̂ is exact).
    depth_t1: f64,
}

struct Scene {
    depth_t: Vec<f32>,
    depth_t1: Vec<f32>,
    u: Vec<f32>,
    v: Vec<f32>,
    instances: Vec<u32>,
}

/// Random background depth; each object's pixels get the depth D_t(p) = λ for which the moved
/// point R·(λ·K⁻¹p̃ + m) + T lies on its plane z = Z at t+1:
/// λ = (Z − (R·m)_z − T_z) / (R·K⁻¹p̃)_z. F^tot(p) = π(K·X_{t+1}) − p exactly, and D_{t+1} = Z on
/// the box around the object's projections at t+1.
fn synthesize(objects: &[Object], rng: &mut ChaCha8Rng) -> Scene {
    let (k, rt) = (intrinsics(), camera_motion());
    let k_inv = k.try_inverse().unwrap();
    let rot = rt.rotation;
    let mut s = Scene {
        depth_t: (0..W * H).map(|_| rng.gen_range(5.0..60.0)).collect(),
        depth_t1: (0..W * H).map(|_| rng.gen_range(5.0..60.0)).collect(),
        u: (0..W * H).map(|_| rng.gen_range(-3.0..3.0)).collect(),
        v: (0..W * H).map(|_| rng.gen_range(-3.0..3.0)).collect(),
        instances: vec![0; W * H],
    };
    let mut boxes = Vec::new();
    for (id, o) in objects.iter().enumerate() {
        let (mut x0, mut y0, mut x1, mut y1) = (f64::MAX, f64::MAX, f64::MIN, f64::MIN);
        for y in o.y.clone() {
            for x in o.x.clone() {
                let i = y * W + x;
                let r = k_inv * Vector3::new(x as f64, y as f64, 1.0);
                let lambda = (o.depth_t1 - (rot * o.motion).z - rt.translation.z) / (rot * r).z;
                let x_t1 = rt * Point3::from(lambda * r + o.motion);
                let q = k * x_t1.coords;
                let (xh, yh) = (q.x / q.z, q.y / q.z);
                assert!((x_t1.z - o.depth_t1).abs() < 1e-9);
                s.depth_t[i] = lambda as f32;
                s.u[i] = (xh - x as f64) as f32;
                s.v[i] = (yh - y as f64) as f32;
                s.instances[i] = id as u32 + 1;
                (x0, y0, x1, y1) = (x0.min(xh), y0.min(yh), x1.max(xh), y1.max(yh));
            }
        }
        let bx = (
            x0.floor() as usize - 1,
            y0.floor() as usize - 1,
            x1.ceil() as usize + 1,
            y1.ceil() as usize + 1,
        );
        assert!(
            bx.2 < W && bx.3 < H,
            "object {id} leaves the image at t+1: {bx:?}"
        );
        for y in bx.1..=bx.3 {
            for x in bx.0..=bx.2 {
                s.depth_t1[y * W + x] = o.depth_t1 as f32;
            }
        }
        boxes.push(bx);
    }
    for (a, b) in boxes.iter().zip(boxes.iter().skip(1)) {
        assert!(
            a.2 < b.0 || b.2 < a.0 || a.3 < b.1 || b.3 < a.1,
            "boxes overlap"
        );
    }
    s
}

fn scene_view(s: &Scene) -> MotionScene<'_> {
    MotionScene {
        width: W,
        height: H,
        depth_t: &s.depth_t,
        depth_t1: &s.depth_t1,
        flow_u: &s.u,
        flow_v: &s.v,
        intrinsics: intrinsics(),
        camera_motion: camera_motion(),
    }
}

fn objects() -> [Object; 2] {
    [
        // A car moving right and away: 0.6 m right, 0.05 m up, 0.9 m forward per frame.
        Object {
            x: 10..30,
            y: 20..40,
            motion: Vector3::new(0.6, -0.05, 0.9),
            depth_t1: 12.0,
        },
        // A parked car.
        Object {
            x: 60..85,
            y: 15..45,
            motion: Vector3::zeros(),
            depth_t1: 20.0,
        },
    ]
}

#[test]
fn clean_pixels_give_the_object_motion_exactly() {
    let mut rng = ChaCha8Rng::seed_from_u64(1);
    let obj = objects();
    let s = synthesize(&obj, &mut rng);
    let mask: Vec<bool> = s.instances.iter().map(|&id| id == 1).collect();
    let vectors = motion_vectors(&scene_view(&s), &mask).unwrap();
    assert_eq!(vectors.len(), 400);
    for v in &vectors {
        assert!((v - obj[0].motion).norm() < 1e-4, "{v}");
    }
    // The static object: camera motion fully compensated.
    let mask: Vec<bool> = s.instances.iter().map(|&id| id == 2).collect();
    let vectors = motion_vectors(&scene_view(&s), &mask).unwrap();
    assert!(vectors.iter().all(|v| v.norm() < 1e-4));
}

/// Corrupts object 1: every 10th pixel's flow pushed 5–15 px right (p̂ stays inside the
/// image, on background depth or off the object), 3 pixels of invalid depth, 3 whose p̂
/// leaves the image.
fn corrupt_the_moving_car(s: &mut Scene, rng: &mut ChaCha8Rng) {
    let object_pixels: Vec<usize> = (0..W * H).filter(|&i| s.instances[i] == 1).collect();
    for &i in object_pixels.iter().step_by(10) {
        s.u[i] += rng.gen_range(5.0..15.0);
        s.v[i] += rng.gen_range(-8.0..8.0);
    }
    for &i in &object_pixels[1..4] {
        s.depth_t[i] = 0.0;
    }
    for &i in &object_pixels[5..8] {
        s.u[i] = -200.0;
    }
}

/// With 10% of the moving object's flow corrupted, 3 pixels of invalid depth and 3 whose p̂
/// leaves the image, RANSAC recovers the motion within 2% speed and 1° direction.
#[test]
fn ransac_recovers_object_motion_despite_outliers() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let obj = objects();
    let mut s = synthesize(&obj, &mut rng);
    corrupt_the_moving_car(&mut s, &mut rng);
    let config = MotionConfig::default();
    let motions = instance_motions(&scene_view(&s), &s.instances, &config).unwrap();
    assert_eq!(motions.len(), 2);
    let car = &motions[0];
    assert_eq!((car.id, car.pixels, car.vectors), (1, 400, 394));
    assert!(car.inliers >= 350 && car.inliers <= 360, "{car:?}");
    let est = car.estimate.unwrap();
    let m = Vector3::from(est.motion_m_per_frame);
    let err = motion_error(&m, &obj[0].motion).unwrap();
    assert!(err.speed_error_percent < 2.0, "{err:?}");
    assert!(err.direction_error_deg.unwrap() < 1.0, "{err:?}");
    assert!((est.speed_m_s - obj[0].motion.norm() / 0.1).abs() < 0.02 * est.speed_m_s);
    let dir = est.direction.unwrap();
    let expect = MotionDirection::of(&obj[0].motion).unwrap();
    assert!((dir.heading_deg - expect.heading_deg).abs() < 1.0);
    // heading atan2(0.6, 0.9) = 33.69°, moving slightly upwards (y down).
    assert!((expect.heading_deg - 33.690_067).abs() < 1e-4 && expect.elevation_deg > 0.0);
    let parked = &motions[1];
    assert_eq!(parked.id, 2);
    assert!(parked.estimate.unwrap().speed_m_s < 0.01, "{parked:?}");

    // Serialisable, and the same with a single mask.
    let json = serde_json::to_value(car).unwrap();
    assert_eq!(json["id"], 1);
    assert!(json["estimate"]["speed_m_s"].as_f64().unwrap() > 10.0);
    let mask: Vec<bool> = s.instances.iter().map(|&id| id == 1).collect();
    let single = instance_motion(&scene_view(&s), &mask, 1, &config).unwrap();
    assert_eq!(&single, car);
}

/// 6 copies of m and 3 far vectors, tried exhaustively: the mean of the 6 inliers is m.
/// Median refinement, fewer iterations than vectors (random sampling), and determinism.
#[test]
fn ransac_on_hand_made_vectors() {
    let m = Vector3::new(1.0, 0.0, 0.5);
    let mut vectors = vec![m; 6];
    vectors[0] += Vector3::new(0.02, 0.0, 0.0);
    vectors[1] -= Vector3::new(0.02, 0.0, 0.0);
    vectors.extend([
        Vector3::new(-3.0, 0.0, 0.0),
        Vector3::new(0.0, 5.0, 0.0),
        Vector3::zeros(),
    ]);
    let r = ransac_motion(&vectors, &RansacConfig::default()).unwrap();
    assert_eq!((r.inliers, r.vectors), (6, 9));
    assert!((r.motion - m).norm() < 1e-12);
    let median = RansacConfig {
        refinement: Refinement::Median,
        ..RansacConfig::default()
    };
    assert!((ransac_motion(&vectors, &median).unwrap().motion - m).norm() < 1e-12);
    let sampled = RansacConfig {
        iterations: 4,
        seed: 9,
        ..RansacConfig::default()
    };
    let a = ransac_motion(&vectors, &sampled).unwrap();
    let b = ransac_motion(&vectors, &sampled).unwrap();
    assert_eq!(a, b);
}

#[test]
fn directions_and_motion_errors() {
    let d = MotionDirection::of(&Vector3::new(1.0, 0.0, 1.0)).unwrap();
    assert!((d.heading_deg - 45.0).abs() < 1e-12 && d.elevation_deg.abs() < 1e-12);
    let up = MotionDirection::of(&Vector3::new(0.0, -2.0, 0.0)).unwrap();
    assert!((up.elevation_deg - 90.0).abs() < 1e-12);
    assert_eq!(up.unit, [0.0, -1.0, 0.0]);
    let back = MotionDirection::of(&Vector3::new(0.0, 0.0, -1.0)).unwrap();
    assert!((back.heading_deg.abs() - 180.0).abs() < 1e-12);
    assert!(MotionDirection::of(&Vector3::zeros()).is_none());

    let e = motion_error(&Vector3::new(1.0, 0.0, 0.0), &Vector3::new(2.0, 0.0, 0.0)).unwrap();
    assert!((e.speed_error_percent - 50.0).abs() < 1e-12);
    assert!(e.direction_error_deg.unwrap().abs() < 1e-6);
    let e = motion_error(&Vector3::new(0.0, 1.0, 0.0), &Vector3::new(1.0, 0.0, 0.0)).unwrap();
    assert!((e.direction_error_deg.unwrap() - 90.0).abs() < 1e-9);
    assert!(
        motion_error(&Vector3::zeros(), &Vector3::x())
            .unwrap()
            .direction_error_deg
            .is_none()
    );
    assert!(matches!(
        motion_error(&Vector3::x(), &Vector3::zeros()),
        Err(EvalError::Invalid { .. })
    ));
}

#[test]
fn bad_motion_inputs_are_typed_errors() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let mut s = synthesize(&objects(), &mut rng);
    let config = MotionConfig::default();
    let r = instance_motions(&scene_view(&s), &s.instances[1..], &config);
    assert!(
        matches!(
            r,
            Err(EvalError::SizeMismatch {
                what: "instance map",
                ..
            })
        ),
        "{r:?}"
    );
    let short = MotionScene {
        depth_t1: &s.depth_t1[..10],
        ..scene_view(&s)
    };
    assert!(matches!(
        instance_motions(&short, &s.instances, &config),
        Err(EvalError::SizeMismatch { .. })
    ));
    let bad_k = MotionScene {
        intrinsics: Matrix3::new(0.0, 0.0, 47.5, 0.0, 80.0, 31.5, 0.0, 0.0, 1.0),
        ..scene_view(&s)
    };
    assert!(matches!(
        instance_motions(&bad_k, &s.instances, &config),
        Err(EvalError::Invalid { .. })
    ));
    let bad_dt = MotionConfig {
        frame_interval_s: 0.0,
        ..config
    };
    assert!(matches!(
        instance_motions(&scene_view(&s), &s.instances, &bad_dt),
        Err(EvalError::Invalid { .. })
    ));
    assert!(matches!(
        ransac_motion(&[], &RansacConfig::default()),
        Err(EvalError::Empty { .. })
    ));
    s.v[17] = f32::NAN;
    let r = instance_motions(&scene_view(&s), &s.instances, &config);
    assert_eq!(
        r.unwrap_err(),
        EvalError::NonFinite {
            what: "total flow v",
            index: 17
        }
    );
}

fn reprojection_config() -> MotionConfig {
    MotionConfig {
        estimator: MotionEstimator::Reprojection,
        ..MotionConfig::default()
    }
}

/// The reprojection estimator recovers both objects' motion from D_t and the flow alone: D_{t+1}
/// is replaced by noise and plays no part.
#[test]
fn reprojection_gives_the_motion_from_the_depth_at_t_alone() {
    let mut rng = ChaCha8Rng::seed_from_u64(3);
    let obj = objects();
    let mut s = synthesize(&obj, &mut rng);
    for d in &mut s.depth_t1 {
        *d = rng.gen_range(1.0..80.0);
    }
    let config = reprojection_config();
    let motions = instance_motions(&scene_view(&s), &s.instances, &config).unwrap();
    assert_eq!(motions.len(), 2);
    let car = Vector3::from(motions[0].estimate.unwrap().motion_m_per_frame);
    assert!((car - obj[0].motion).norm() < 1e-6, "{car}");
    assert_eq!((motions[0].vectors, motions[0].inliers), (400, 400));
    let parked = Vector3::from(motions[1].estimate.unwrap().motion_m_per_frame);
    assert!(parked.norm() < 1e-6, "{parked}");
    // Eq. 10 on the same maps is thrown off by the noisy D_t+1.
    let vectors =
        instance_motions(&scene_view(&s), &s.instances, &MotionConfig::default()).unwrap();
    let m = Vector3::from(vectors[0].estimate.unwrap().motion_m_per_frame);
    assert!((m - obj[0].motion).norm() > 0.5, "{m}");
    // The same with a single mask.
    let mask: Vec<bool> = s.instances.iter().map(|&id| id == 1).collect();
    let single = instance_motion(&scene_view(&s), &mask, 1, &config).unwrap();
    assert_eq!(single, motions[0]);
}

/// Corrupted flow (10 % of the car's pixels), invalid depths and flows leaving the image, as in
/// the vectors' test: within 2 % speed and 1° direction; the corrupted pixels are outliers.
#[test]
fn reprojection_ransac_rejects_flow_outliers() {
    let mut rng = ChaCha8Rng::seed_from_u64(2);
    let obj = objects();
    let mut s = synthesize(&obj, &mut rng);
    corrupt_the_moving_car(&mut s, &mut rng);
    let motions = instance_motions(&scene_view(&s), &s.instances, &reprojection_config()).unwrap();
    let car = &motions[0];
    assert_eq!((car.pixels, car.vectors), (400, 394));
    assert!(car.inliers >= 350 && car.inliers <= 360, "{car:?}");
    let m = Vector3::from(car.estimate.unwrap().motion_m_per_frame);
    let err = motion_error(&m, &obj[0].motion).unwrap();
    assert!(err.speed_error_percent < 2.0, "{err:?}");
    assert!(err.direction_error_deg.unwrap() < 1.0, "{err:?}");
}

/// A depth map too far by 10 % at t moves every point along its ray; the projections at t+1
/// are then explained exactly by m' = 1.1·m + 0.1·R⁻¹·T (the motion relative to the camera
/// scaled by 1.1), which is what the estimator returns. Eq. 10's error, by contrast, is the
/// depth error in metres along the rays.
#[test]
fn reprojection_scales_the_relative_motion_by_a_depth_bias() {
    let mut rng = ChaCha8Rng::seed_from_u64(4);
    let obj = objects();
    let mut s = synthesize(&obj, &mut rng);
    for (d, &id) in s.depth_t.iter_mut().zip(&s.instances) {
        if id == 1 {
            *d *= 1.1;
        }
    }
    let motions = instance_motions(&scene_view(&s), &s.instances, &reprojection_config()).unwrap();
    let m = Vector3::from(motions[0].estimate.unwrap().motion_m_per_frame);
    let rt = camera_motion();
    let expect = 1.1 * obj[0].motion + 0.1 * (rt.rotation.inverse() * rt.translation.vector);
    assert!((m - expect).norm() < 1e-5, "{m} vs {expect}");
}

#[test]
fn reprojection_inputs_are_checked() {
    let o = ReprojectionObservation {
        point_t: Vector3::new(0.0, 0.0, 10.0),
        normalised_t1: [0.0, 0.0],
    };
    let rt = camera_motion();
    let c = ReprojectionConfig::default();
    assert!(matches!(
        reprojection_motion(&[o], &rt, [80.0, 80.0], &c),
        Err(EvalError::Empty { .. })
    ));
    let bad = ReprojectionConfig {
        inlier_px: 0.0,
        ..c
    };
    assert!(reprojection_motion(&[o, o], &rt, [80.0, 80.0], &bad).is_err());
    let nan = ReprojectionObservation {
        normalised_t1: [f64::NAN, 0.0],
        ..o
    };
    assert!(reprojection_motion(&[o, nan], &rt, [80.0, 80.0], &c).is_err());
    // Two copies of one pixel: every pair is degenerate (one ray), a typed error.
    assert!(matches!(
        reprojection_motion(&[o, o], &rt, [80.0, 80.0], &c),
        Err(EvalError::Invalid { .. })
    ));
}
