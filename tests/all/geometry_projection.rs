//! Camera, back-projection Ω, projection π and the rigid flow of Eq. 2: central-difference
//! gradients in f64, closed-form identities, an independent per-pixel nalgebra oracle, and the
//! PyTorch vectors of `rigid_flow.json`.

use nalgebra::{Matrix3, Point3};
use proptest::prelude::*;
use resflow::geometry::{
    DEFAULT_MAX_DEPTH, Intrinsics, PrincipalPointRule, RigidTransform, StereoCamera, Z_MIN,
    back_project, depth_to_disparity, disparity_to_depth, intrinsics_from_k, k_tensor, pixel_grid,
    pose_vec_to_isometry, project, rigid_flow, rigid_flow_from_transform, scale_intrinsics,
    scale_k,
};
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};

// ----- fixture helpers -------------------------------------------------------------------

use super::tensor_common;
use tensor_common::{allclose as assert_close, data_of as values, fixture_case, t32};

// ----- helpers ---------------------------------------------------------------------------

fn kitti_like(w: usize, h: usize) -> Intrinsics {
    Intrinsics::new(
        0.58 * w as f64,
        1.92 * h as f64,
        0.5 * (w as f64 - 1.0),
        0.5 * (h as f64 - 1.0),
    )
}

/// f64 central differences, tolerance 1e-6. ε = 1e-5 rather than the default 1e-6: these maps
/// are smooth where they are checked (truncation error ε²·f'''/6 ≲ 1e-9), and the larger step
/// keeps the rounding error of the sums (|s|·1e-16/ε) well below tol·floor = 1e-9.
fn opts() -> GradcheckOptions {
    GradcheckOptions {
        eps: 1e-5,
        ..GradcheckOptions::default()
    }
}

/// Poses with small rotations and translations, so that with depths ≥ 2 m every transformed
/// point stays well in front of the camera (away from the z ≥ 1e-3 clamp, a kink).
fn small_pose(n: usize) -> impl Strategy<Value = Vec<f64>> {
    proptest::collection::vec((-0.5f64..0.5, -0.1f64..0.1), 3 * n).prop_map(move |v| {
        let mut out = Vec::new();
        for b in 0..n {
            out.extend((0..3).map(|i| v[3 * b + i].0));
            out.extend((0..3).map(|i| v[3 * b + i].1));
        }
        out
    })
}

/// Per-pixel oracle of Eq. 2 written directly with nalgebra (independent of the tensor code).
fn oracle_flow(
    depth: &[f64],
    h: usize,
    w: usize,
    pose: &[f64; 6],
    k: &Intrinsics,
    reverse: bool,
) -> Vec<f64> {
    let iso = pose_vec_to_isometry(pose);
    let iso = if reverse { iso.inverse() } else { iso };
    let mut out = vec![0.0; 2 * h * w];
    for v in 0..h {
        for u in 0..w {
            let d = depth[v * w + u];
            let x = Point3::new(
                d * (u as f64 - k.cx) / k.fx,
                d * (v as f64 - k.cy) / k.fy,
                d,
            );
            let xs = iso * x;
            let z = xs.z.max(Z_MIN);
            out[v * w + u] = k.fx * xs.x / z + k.cx - u as f64;
            out[h * w + v * w + u] = k.fy * xs.y / z + k.cy - v as f64;
        }
    }
    out
}

// ----- gradients -------------------------------------------------------------------------

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, ..ProptestConfig::default() })]

    #[test]
    fn back_projection_gradient(d in proptest::collection::vec(0.5f64..10.0, 2 * 12)) {
        let depth = Tensor::from_vec(d, &[2, 1, 3, 4]);
        let k: Tensor<f64> = k_tensor(&[kitti_like(4, 3), Intrinsics::new(5.0, 6.0, 1.2, 0.8)]);
        gradcheck(|i| back_project(&i[0], &k), &[depth], &opts()).unwrap();
    }

    #[test]
    fn projection_gradient(xy in proptest::collection::vec(-1.5f64..1.5, 2 * 2 * 5),
                           z in proptest::collection::vec(0.75f64..6.0, 2 * 5)) {
        // Z ≥ 0.75 keeps every point away from the z ≥ 1e-3 clamp; a small K keeps the pixel
        // coordinates (and so the rounding error of the finite differences) small.
        let mut p = Vec::new();
        for b in 0..2 {
            p.extend_from_slice(&xy[b * 10..b * 10 + 10]);
            p.extend_from_slice(&z[b * 5..b * 5 + 5]);
        }
        let pts = Tensor::from_vec(p, &[2, 3, 5]);
        let k: Tensor<f64> = k_tensor(&[Intrinsics::new(1.3, 0.9, 0.4, -0.2), Intrinsics::new(0.8, 1.1, 0.1, 0.3)]);
        // w.r.t. the points and (for completeness) K
        gradcheck(|i| project(&i[0], &i[1], Z_MIN), &[pts, k], &opts()).unwrap();
    }

    #[test]
    fn rigid_flow_gradient(d in proptest::collection::vec(2.0f64..30.0, 2 * 12), p in small_pose(2),
                           reverse in any::<bool>()) {
        let depth = Tensor::from_vec(d, &[2, 1, 3, 4]);
        let pose = Tensor::from_vec(p, &[2, 6]);
        let k: Tensor<f64> = k_tensor(&[kitti_like(4, 3), Intrinsics::new(3.0, 4.0, 1.7, 1.1)]);
        gradcheck(|i| rigid_flow(&i[0], &i[1], &k, reverse), &[depth, pose], &opts()).unwrap();
    }

    #[test]
    fn rigid_flow_matches_per_pixel_oracle(d in proptest::collection::vec(0.2f64..40.0, 20),
                                           p in proptest::collection::vec(-1.0f64..1.0, 6),
                                           reverse in any::<bool>()) {
        // Large motions: some points end up behind the camera, exercising the z clamp.
        let k = Intrinsics::new(4.0, 3.5, 2.2, 1.4);
        let depth = Tensor::<f64>::from_vec(d.clone(), &[1, 1, 4, 5]);
        let mut pv = [0.0; 6];
        pv.copy_from_slice(&p);
        pv[2] *= 10.0;
        let pose = Tensor::<f64>::from_f64s(&pv, &[1, 6]);
        let f = rigid_flow(&depth, &pose, &k.to_tensor(), reverse).to_vec();
        let want = oracle_flow(&d, 4, 5, &pv, &k, reverse);
        for (a, b) in f.iter().zip(&want) {
            prop_assert!((a - b).abs() <= 1e-9 * (1.0 + b.abs()), "{} vs {}", a, b);
        }
    }
}

#[test]
fn rigid_flow_gradient_directional_on_a_larger_image() {
    // 2·1·16·20 depths: the directional variant (8 random directions per input).
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(7);
    let depth = Tensor::<f64>::rand_uniform(&[2, 1, 16, 20], 3.0, 40.0, &mut rng);
    let pose = Tensor::<f64>::from_f64s(
        &[
            0.1, -0.05, 0.4, 0.02, -0.03, 0.01, -0.2, 0.1, -0.3, -0.01, 0.04, 0.02,
        ],
        &[2, 6],
    );
    let k: Tensor<f64> = k_tensor(&[kitti_like(20, 16), kitti_like(20, 16)]);
    for reverse in [false, true] {
        let r = gradcheck(
            |i| rigid_flow(&i[0], &i[1], &k, reverse),
            &[depth.clone(), pose.clone()],
            &GradcheckOptions::directional(8),
        )
        .unwrap();
        assert_eq!(r.checked, 16);
    }
}

// ----- identities ------------------------------------------------------------------------

proptest! {
    #![proptest_config(ProptestConfig { cases: 16, ..ProptestConfig::default() })]

    #[test]
    fn zero_pose_gives_zero_flow(d in proptest::collection::vec(0.01f64..100.0, 2 * 30)) {
        let depth = Tensor::<f64>::from_vec(d, &[2, 1, 5, 6]);
        let k: Tensor<f64> = k_tensor(&[kitti_like(6, 5)]);
        for reverse in [false, true] {
            let f = rigid_flow(&depth, &Tensor::zeros(&[2, 6]), &k, reverse);
            prop_assert_eq!(f.shape(), &[2, 2, 5, 6]);
            prop_assert!(f.data().iter().all(|v| v.abs() < 1e-11));
        }
    }

    #[test]
    fn forward_translation_over_a_plane_is_radial(z in 2.0f64..50.0, tz in -1.5f64..1.5) {
        // Fronto-parallel plane at depth Z, pure translation [0, 0, tz]: every point moves to
        // depth Z + tz, so u' − cx = (u − cx)·Z/(Z + tz): F = −(p − c)·tz/(Z + tz), and the
        // inverse motion gives F = (p − c)·tz/(Z − tz).
        let (h, w) = (6, 9);
        let k = Intrinsics::new(7.0, 6.5, 3.7, 2.2);
        let depth = Tensor::<f64>::full(&[1, 1, h, w], z);
        let pose = Tensor::<f64>::from_f64s(&[0.0, 0.0, tz, 0.0, 0.0, 0.0], &[1, 6]);
        for reverse in [false, true] {
            let f = rigid_flow(&depth, &pose, &k.to_tensor(), reverse).to_vec();
            let s = if reverse { tz / (z - tz) } else { -tz / (z + tz) };
            for v in 0..h {
                for u in 0..w {
                    let (ex, ey) = ((u as f64 - k.cx) * s, (v as f64 - k.cy) * s);
                    prop_assert!((f[v * w + u] - ex).abs() < 1e-10);
                    prop_assert!((f[h * w + v * w + u] - ey).abs() < 1e-10);
                }
            }
        }
    }
}

#[test]
fn projection_inverts_back_projection() {
    let mut rng = <rand_chacha::ChaCha8Rng as rand::SeedableRng>::seed_from_u64(3);
    let depth = Tensor::<f64>::rand_uniform(&[2, 1, 4, 7], 0.5, 60.0, &mut rng);
    let k: Tensor<f64> = k_tensor(&[kitti_like(7, 4), Intrinsics::new(9.0, 8.0, 2.0, 1.0)]);
    let uv = project(&back_project(&depth, &k), &k, Z_MIN).to_vec();
    let grid = pixel_grid::<f64>(4, 7).narrow(0, 0, 2).to_vec();
    for b in 0..2 {
        for (i, g) in grid.iter().enumerate() {
            assert!((uv[b * 56 + i] - g).abs() < 1e-11);
        }
    }
    // Ω(D, p) = D·K⁻¹p̃: the z row is the depth itself
    let pts = back_project(&depth, &k).to_vec();
    for b in 0..2 {
        for i in 0..28 {
            assert!((pts[b * 84 + 56 + i] - depth.data()[b * 28 + i]).abs() < 1e-12);
        }
    }
    // (1,3,3) K is broadcast over the batch
    let k1: Tensor<f64> = k_tensor(&[kitti_like(7, 4)]);
    let a = rigid_flow(&depth, &Tensor::full(&[2, 6], 0.05), &k1, false);
    let b = rigid_flow(
        &depth,
        &Tensor::full(&[2, 6], 0.05),
        &k1.expand(&[2, 3, 3]),
        false,
    );
    assert_eq!(a.to_vec(), b.to_vec());
    // the transform form equals the pose-vector form
    let pose = Tensor::<f64>::full(&[2, 6], 0.05);
    let t = RigidTransform::from_pose_vec(&pose).inverse();
    let c = rigid_flow_from_transform(&depth, &t, &k1, Z_MIN);
    assert_eq!(c.to_vec(), rigid_flow(&depth, &pose, &k1, true).to_vec());
}

// ----- camera ----------------------------------------------------------------------------

#[test]
fn intrinsics_scaling_rules() {
    let k = Intrinsics::new(100.0, 90.0, 63.5, 31.5);
    let g = k.at_level(2, PrincipalPointRule::Proportional);
    assert_eq!(g, Intrinsics::new(25.0, 22.5, 15.875, 7.875));
    // pixel-centre rule: the centre of a 128×64 image (63.5, 31.5) maps to the centre of 32×16
    let p = k.at_level(2, PrincipalPointRule::PixelCentre);
    assert_eq!(p, Intrinsics::new(25.0, 22.5, 15.5, 7.5));
    let r = k.resized([64, 128], [32, 256], PrincipalPointRule::PixelCentre);
    assert_eq!(r, Intrinsics::new(200.0, 45.0, 127.5, 15.5));
    assert_eq!(k.flipped_horizontally(128).cx, 64.0 - 0.5);
    assert_eq!(Intrinsics::from_matrix(&k.matrix()), k);

    // tensor forms agree with the struct
    let kt: Tensor<f64> = k_tensor(&[k, Intrinsics::new(1.0, 2.0, 3.0, 4.0)]);
    assert_eq!(intrinsics_from_k(&kt)[0], k);
    for rule in [
        PrincipalPointRule::Proportional,
        PrincipalPointRule::PixelCentre,
    ] {
        let s = intrinsics_from_k(&scale_k(&kt, 0.5, 0.25, rule));
        assert_eq!(s[0], k.scaled(0.5, 0.25, rule));
        assert_eq!(
            s[1],
            Intrinsics::new(1.0, 2.0, 3.0, 4.0).scaled(0.5, 0.25, rule)
        );
    }
    let s3 = intrinsics_from_k(&scale_intrinsics(&kt, 3));
    assert_eq!(s3[0], k.at_level(3, PrincipalPointRule::Proportional));
    let m: Matrix3<f64> = k.matrix();
    assert_eq!(m[(2, 2)], 1.0);
}

#[test]
fn disparity_and_depth() {
    let cam = StereoCamera::new(Intrinsics::new(720.0, 720.0, 600.0, 180.0), 0.54);
    let fb = cam.focal_baseline();
    let disp = Tensor::<f64>::from_f64s(&[38.88, 3.888, 1.0, 0.0], &[1, 1, 2, 2]);
    let d = cam.disparity_to_depth(&disp, DEFAULT_MAX_DEPTH).to_vec();
    assert!((d[0] - 10.0).abs() < 1e-12 && (d[1] - 100.0).abs() > 1.0);
    // disparities below that of 80 m count as 80 m
    assert!(
        (d[1] - 80.0).abs() < 1e-12 && (d[2] - 80.0).abs() < 1e-12 && (d[3] - 80.0).abs() < 1e-12
    );
    let back = cam.depth_to_disparity(
        &Tensor::<f64>::from_f64s(&d, &[1, 1, 2, 2]),
        DEFAULT_MAX_DEPTH,
    );
    assert!((back.data()[0] - 38.88).abs() < 1e-12);
    assert!((back.data()[1] - fb / 80.0).abs() < 1e-12);
    // per-batch B·fx
    let disp2 = Tensor::<f64>::full(&[2, 1, 1, 1], 10.0);
    let d2 = disparity_to_depth(&disp2, &[100.0, 200.0], 1e3).to_vec();
    assert_eq!(d2, vec![10.0, 20.0]);
    let d3 = depth_to_disparity(
        &Tensor::<f64>::full(&[2, 1, 1, 1], 10.0),
        &[100.0, 200.0],
        1e3,
    );
    assert_eq!(d3.to_vec(), vec![10.0, 20.0]);
    // gradient away from the clamp: ∂D/∂d = −B·fx/d²
    let x = Tensor::<f64>::from_f64s(&[5.0, 20.0, 50.0, 80.0], &[1, 1, 2, 2]);
    gradcheck(
        |i| cam.disparity_to_depth(&i[0], DEFAULT_MAX_DEPTH),
        &[x],
        &opts(),
    )
    .unwrap();
}

// ----- PyTorch vectors -------------------------------------------------------------------

#[test]
fn torch_rigid_flow() {
    for (name, reverse) in [
        ("rigid_flow_reverse_False", false),
        ("rigid_flow_reverse_True", true),
    ] {
        let c = fixture_case("rigid_flow.json", name);
        assert_eq!(c["params"]["zmin"].as_f64().unwrap(), Z_MIN);
        let depth = t32(&c["inputs"]["depth"]).requires_grad();
        let pose = t32(&c["inputs"]["pose"]).requires_grad();
        let k = t32(&c["inputs"]["K"]);
        let f = rigid_flow(&depth, &pose, &k, reverse);
        // outputs in pixels up to ~W; f32 cancellation in u' − u gives ~1e-6 px absolute
        assert_close(
            name,
            &f.to_f64_vec(),
            &values(&c["outputs"]["flow"]),
            1e-5,
            1e-5,
        );
        f.backward_with(t32(&c["inputs"]["cot_flow"]));
        assert_close(
            &format!("{name} grad_depth"),
            &depth.grad().unwrap().to_f64_vec(),
            &values(&c["grads"]["grad_depth"]),
            1e-4,
            1e-5,
        );
        assert_close(
            &format!("{name} grad_pose"),
            &pose.grad().unwrap().to_f64_vec(),
            &values(&c["grads"]["grad_pose"]),
            1e-4,
            1e-4,
        );
    }
}
