//! Pose vectors → [R|T]: gradients (central differences in f64), algebraic identities,
//! nalgebra agreement, and the PyTorch vectors of `euler.json`.

use std::f64::consts::PI;

use nalgebra::{Isometry3, Vector3};
use proptest::prelude::*;
use resflow::geometry::{
    RigidTransform, euler_to_rotation, isometry_to_pose_vec, matrix4_to_isometry,
    pose_vec_to_isometry, pose_vec_to_mat, pose_vecs_to_isometries,
};
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};

// ----- fixture helpers -------------------------------------------------------------------

use super::tensor_common;
use tensor_common::{allclose as assert_close, data_of as values, fixture_case, t32};

// ----- gradients -------------------------------------------------------------------------

/// f64 central differences, tolerance 1e-6. ε = 1e-5 rather than the default 1e-6: these maps
/// are smooth where they are checked (truncation error ε²·f'''/6 ≲ 1e-9), and the larger step
/// keeps the rounding error of the sums (|s|·1e-16/ε) well below tol·floor = 1e-9.
fn opts() -> GradcheckOptions {
    GradcheckOptions {
        eps: 1e-5,
        ..GradcheckOptions::default()
    }
}

fn pose_strategy(n: usize) -> impl Strategy<Value = Vec<f64>> {
    // translations in [-2, 2] m, angles over the whole circle
    proptest::collection::vec((-2.0f64..2.0, -PI..PI), 3 * n).prop_map(move |v| {
        let mut out = Vec::with_capacity(6 * n);
        for b in 0..n {
            out.extend((0..3).map(|i| v[3 * b + i].0));
            out.extend((0..3).map(|i| v[3 * b + i].1));
        }
        out
    })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 24, ..ProptestConfig::default() })]

    #[test]
    fn sin_cos_gradients(x in proptest::collection::vec(-4.0f64..4.0, 7)) {
        let x = Tensor::from_vec(x, &[7]);
        gradcheck(|i| i[0].sin(), std::slice::from_ref(&x), &opts()).unwrap();
        gradcheck(|i| i[0].cos(), &[x], &opts()).unwrap();
    }

    #[test]
    fn pose_to_matrix_gradient(p in pose_strategy(3)) {
        let p = Tensor::from_vec(p, &[3, 6]);
        gradcheck(|i| pose_vec_to_mat(&i[0], false), &[p], &opts()).unwrap();
    }

    #[test]
    fn inverse_gradient(p in pose_strategy(3)) {
        let p = Tensor::from_vec(p, &[3, 6]);
        gradcheck(|i| pose_vec_to_mat(&i[0], true), std::slice::from_ref(&p), &opts()).unwrap();
        gradcheck(|i| RigidTransform::from_pose_vec(&i[0]).inverse().inverse().matrix(), &[p], &opts()).unwrap();
    }

    #[test]
    fn composition_gradient(a in pose_strategy(2), b in pose_strategy(2)) {
        let a = Tensor::from_vec(a, &[2, 6]);
        let b = Tensor::from_vec(b, &[2, 6]);
        gradcheck(
            |i| RigidTransform::from_pose_vec(&i[0]).compose(&RigidTransform::from_pose_vec(&i[1])).matrix(),
            &[a, b],
            &opts(),
        ).unwrap();
    }

    #[test]
    fn rotation_is_orthonormal_and_matches_nalgebra(p in pose_strategy(2)) {
        let pt = Tensor::<f64>::from_vec(p.clone(), &[2, 6]);
        let m = pose_vec_to_mat(&pt, false).to_vec();
        for b in 0..2 {
            let mut v = [0.0; 6];
            v.copy_from_slice(&p[6 * b..6 * b + 6]);
            let h = pose_vec_to_isometry(&v).to_homogeneous();
            for i in 0..3 {
                for j in 0..4 {
                    prop_assert!((m[b * 12 + i * 4 + j] - h[(i, j)]).abs() < 1e-12);
                }
            }
            let r = h.fixed_view::<3, 3>(0, 0).into_owned();
            prop_assert!((r.transpose() * r - nalgebra::Matrix3::identity()).amax() < 1e-12);
            prop_assert!((r.determinant() - 1.0).abs() < 1e-12);
        }
    }

    #[test]
    fn inverse_and_composition_identities(a in pose_strategy(2), b in pose_strategy(2)) {
        let ta = RigidTransform::from_pose_vec(&Tensor::<f64>::from_vec(a.clone(), &[2, 6]));
        let tb = RigidTransform::from_pose_vec(&Tensor::<f64>::from_vec(b.clone(), &[2, 6]));
        // T ∘ T⁻¹ = I
        let id = ta.compose(&ta.inverse()).to_matrices();
        for m in &id {
            prop_assert!((m - nalgebra::Matrix4::identity()).amax() < 1e-12);
        }
        // composition and inverse agree with nalgebra's isometries
        let ia = ta.to_isometries();
        let ib = tb.to_isometries();
        let c = ta.compose(&tb).to_isometries();
        let inv = ta.inverse().to_isometries();
        for k in 0..2 {
            prop_assert!(((ia[k] * ib[k]).to_homogeneous() - c[k].to_homogeneous()).amax() < 1e-9);
            prop_assert!((ia[k].inverse().to_homogeneous() - inv[k].to_homogeneous()).amax() < 1e-9);
        }
        // transform_points = R·X + t
        let x = Tensor::<f64>::from_f64s(&[1.0, -2.0, 0.5, 3.0, 0.25, 4.0], &[1, 3, 2]).expand(&[2, 3, 2]);
        let y = ta.transform_points(&x).to_vec();
        for k in 0..2 {
            for col in 0..2 {
                let p = nalgebra::Point3::new(x.data()[col], x.data()[2 + col], x.data()[4 + col]);
                let q = ia[k] * p;
                for r in 0..3 {
                    prop_assert!((y[k * 6 + r * 2 + col] - q[r]).abs() < 1e-9);
                }
            }
        }
    }

    #[test]
    fn pose_vector_round_trip(t in proptest::collection::vec(-3.0f64..3.0, 3),
                              rx in -3.1f64..3.1, ry in -1.5f64..1.5, rz in -3.1f64..3.1) {
        let v = [t[0], t[1], t[2], rx, ry, rz];
        let back = isometry_to_pose_vec(&pose_vec_to_isometry(&v));
        for i in 0..6 {
            prop_assert!((back[i] - v[i]).abs() < 1e-9, "{:?} vs {:?}", back, v);
        }
    }
}

#[test]
fn matrices_and_isometries_round_trip() {
    let isos = vec![
        Isometry3::new(Vector3::new(1.0, 2.0, 3.0), Vector3::new(0.1, -0.2, 0.3)),
        Isometry3::new(Vector3::new(-0.5, 0.0, 0.25), Vector3::new(-1.0, 0.5, 2.0)),
    ];
    let tr = RigidTransform::<f64>::from_isometries(&isos);
    for (a, b) in tr.to_isometries().iter().zip(&isos) {
        assert!((a.to_homogeneous() - b.to_homogeneous()).amax() < 1e-12);
    }
    let ms = tr.to_matrices();
    let tr2 = RigidTransform::<f32>::from_matrices(&ms);
    for (m, i) in ms.iter().zip(&isos) {
        assert!((matrix4_to_isometry(m).to_homogeneous() - i.to_homogeneous()).amax() < 1e-12);
    }
    // an f32 round trip stays a proper rigid motion
    for (a, b) in tr2.to_isometries().iter().zip(&isos) {
        assert!((a.to_homogeneous() - b.to_homogeneous()).amax() < 1e-6);
    }
    let p = Tensor::<f64>::from_f64s(&[0.1, 0.2, 0.3, 0.4, -0.5, 0.6], &[1, 6]);
    let iso = pose_vecs_to_isometries(&p)[0];
    let want = pose_vec_to_isometry(&[0.1, 0.2, 0.3, 0.4, -0.5, 0.6]);
    assert!((iso.to_homogeneous() - want.to_homogeneous()).amax() < 1e-15);
}

// ----- PyTorch vectors -------------------------------------------------------------------

#[test]
fn torch_euler2mat() {
    let c = fixture_case("euler.json", "euler2mat");
    let angles = t32(&c["inputs"]["angles"]).requires_grad();
    let r = euler_to_rotation(&angles);
    assert_close(
        "R",
        &r.to_f64_vec(),
        &values(&c["outputs"]["R"]),
        1e-5,
        1e-6,
    );
    r.backward_with(t32(&c["inputs"]["cot_R"]));
    assert_close(
        "grad_angles",
        &angles.grad().unwrap().to_f64_vec(),
        &values(&c["grads"]["grad_angles"]),
        1e-4,
        1e-5,
    );
}

#[test]
fn torch_pose_vec2mat() {
    for (name, reverse) in [
        ("pose_vec2mat_reverse_False", false),
        ("pose_vec2mat_reverse_True", true),
    ] {
        let c = fixture_case("euler.json", name);
        let vec = t32(&c["inputs"]["vec"]).requires_grad();
        let p = pose_vec_to_mat(&vec, reverse);
        assert_close(
            name,
            &p.to_f64_vec(),
            &values(&c["outputs"]["P"]),
            1e-5,
            1e-6,
        );
        p.backward_with(t32(&c["inputs"]["cot_P"]));
        assert_close(
            &format!("{name} grad_vec"),
            &vec.grad().unwrap().to_f64_vec(),
            &values(&c["grads"]["grad_vec"]),
            1e-4,
            1e-5,
        );
    }
}
