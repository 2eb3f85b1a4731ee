//! Camera motion: the 6-vector pose of PoseNet, rigid transforms `[R|T]`, their inverse and
//! composition, and conversions to and from nalgebra for I/O and evaluation.
//!
//! Conventions (SPEC §0, SfMLearner / GeoNet): a pose vector is `[tx, ty, tz, rx, ry, rz]`,
//! translation first, Euler angles in radians, `R = Rx(rx)·Ry(ry)·Rz(rz)` with
//!
//! ```text
//! Rx = [[1, 0, 0], [0, cx, −sx], [0, sx, cx]]
//! Ry = [[cy, 0, sy], [0, 1, 0], [−sy, 0, cy]]
//! Rz = [[cz, −sz, 0], [sz, cz, 0], [0, 0, 1]]
//! ```
//!
//! `[R|T]_{t,t+1}` maps a 3-D point in camera coordinates at `t` (the target frame) to camera
//! coordinates at `t+1` (the source frame): `X_src = R·X_tgt + T`.
//!
//! Everything on tensors is batched over a leading `N` and differentiable (through the
//! engine's ops and [`Tensor::sin`](crate::tensor::Tensor::sin)/[`Tensor::cos`](crate::tensor::Tensor::cos)).

use nalgebra::{Isometry3, Matrix3, Matrix4, Rotation3, Translation3, UnitQuaternion, Vector3};

use crate::tensor::{Element, Tensor};

/// Rotation matrices from Euler angles: `angles (N,3) = [rx, ry, rz]` (radians) →
/// `R = Rx(rx)·Ry(ry)·Rz(rz)`, shape `(N,3,3)`. Differentiable in the angles.
pub fn euler_to_rotation<T: Element>(angles: &Tensor<T>) -> Tensor<T> {
    let [n, k] = angles.dims::<2>("euler_to_rotation");
    assert_eq!(
        k,
        3,
        "euler_to_rotation: angles must be (N,3), got {:?}",
        angles.shape()
    );
    let (c, s) = (angles.cos(), angles.sin());
    let o = Tensor::<T>::ones(&[n, 1]);
    let z = Tensor::<T>::zeros(&[n, 1]);
    let col = |t: &Tensor<T>, i: usize| t.narrow(1, i, 1);
    let (cx, sx, cy, sy, cz, sz) = (
        col(&c, 0),
        col(&s, 0),
        col(&c, 1),
        col(&s, 1),
        col(&c, 2),
        col(&s, 2),
    );
    let (nsx, nsy, nsz) = (sx.neg(), sy.neg(), sz.neg());
    let mat = |e: [&Tensor<T>; 9]| Tensor::cat(&e, 1).reshape(&[n, 3, 3]);
    let rx = mat([&o, &z, &z, &z, &cx, &nsx, &z, &sx, &cx]);
    let ry = mat([&cy, &z, &sy, &z, &o, &z, &nsy, &z, &cy]);
    let rz = mat([&cz, &nsz, &z, &sz, &cz, &z, &z, &z, &o]);
    rx.matmul(&ry).matmul(&rz)
}

/// A batch of rigid transforms `X ↦ R·X + t`: `rotation (N,3,3)`, `translation (N,3)`.
///
/// Built from PoseNet's output with [`RigidTransform::from_pose_vec`]; differentiable
/// wherever its tensors are.
#[derive(Clone, Debug)]
pub struct RigidTransform<T: Element> {
    /// `R`, `(N,3,3)`.
    pub rotation: Tensor<T>,
    /// `t`, `(N,3)`.
    pub translation: Tensor<T>,
}

impl<T: Element> RigidTransform<T> {
    /// `[R|t]` from pose vectors `(N,6) = [tx, ty, tz, rx, ry, rz]`, `R = Rx·Ry·Rz`
    /// ([`euler_to_rotation`]).
    pub fn from_pose_vec(pose: &Tensor<T>) -> Self {
        let [_, k] = pose.dims::<2>("RigidTransform::from_pose_vec");
        assert_eq!(
            k,
            6,
            "RigidTransform::from_pose_vec: pose must be (N,6), got {:?}",
            pose.shape()
        );
        RigidTransform {
            rotation: euler_to_rotation(&pose.narrow(1, 3, 3)),
            translation: pose.narrow(1, 0, 3),
        }
    }

    /// The batch size `N`.
    pub fn batch(&self) -> usize {
        self.rotation.shape()[0]
    }

    /// The inverse transform in closed form: `[R|t]⁻¹ = [Rᵀ | −Rᵀt]`.
    pub fn inverse(&self) -> Self {
        let rt = self.rotation.transpose(1, 2);
        let t = rt.matmul(&self.translation.unsqueeze(2)).squeeze(2).neg();
        RigidTransform {
            rotation: rt,
            translation: t,
        }
    }

    /// The composition `self ∘ other` (apply `other` first):
    /// `[R₁|t₁]·[R₂|t₂] = [R₁R₂ | R₁t₂ + t₁]`. Both batches must have the same `N`.
    pub fn compose(&self, other: &RigidTransform<T>) -> Self {
        let rotation = self.rotation.matmul(&other.rotation);
        let translation = self
            .rotation
            .matmul(&other.translation.unsqueeze(2))
            .squeeze(2)
            .add(&self.translation);
        RigidTransform {
            rotation,
            translation,
        }
    }

    /// `[R|t]` as one tensor `(N,3,4)`.
    pub fn matrix(&self) -> Tensor<T> {
        Tensor::cat(&[&self.rotation, &self.translation.unsqueeze(2)], 2)
    }

    /// Applies the transform to points `(N,3,M)`: `R·X + t`, `(N,3,M)`.
    pub fn transform_points(&self, points: &Tensor<T>) -> Tensor<T> {
        self.rotation
            .matmul(points)
            .add(&self.translation.unsqueeze(2))
    }

    /// The transforms as nalgebra isometries (values only; the rotation is re-orthonormalised,
    /// so the result is a proper rigid motion even after f32 rounding).
    pub fn to_isometries(&self) -> Vec<Isometry3<f64>> {
        self.to_matrices().iter().map(matrix4_to_isometry).collect()
    }

    /// The transforms as homogeneous 4×4 matrices `[[R, t], [0, 1]]` (values only).
    pub fn to_matrices(&self) -> Vec<Matrix4<f64>> {
        let r = self.rotation.to_f64_vec();
        let t = self.translation.to_f64_vec();
        (0..self.batch())
            .map(|b| {
                let mut m = Matrix4::identity();
                for i in 0..3 {
                    for j in 0..3 {
                        m[(i, j)] = r[b * 9 + i * 3 + j];
                    }
                    m[(i, 3)] = t[b * 3 + i];
                }
                m
            })
            .collect()
    }

    /// A constant batch from homogeneous matrices (the last row is ignored).
    pub fn from_matrices(ms: &[Matrix4<f64>]) -> Self {
        let n = ms.len();
        let mut r = Vec::with_capacity(9 * n);
        let mut t = Vec::with_capacity(3 * n);
        for m in ms {
            for i in 0..3 {
                for j in 0..3 {
                    r.push(m[(i, j)]);
                }
            }
            for i in 0..3 {
                t.push(m[(i, 3)]);
            }
        }
        RigidTransform {
            rotation: Tensor::from_f64s(&r, &[n, 3, 3]),
            translation: Tensor::from_f64s(&t, &[n, 3]),
        }
    }

    /// A constant batch from isometries.
    pub fn from_isometries(isos: &[Isometry3<f64>]) -> Self {
        let ms: Vec<Matrix4<f64>> = isos.iter().map(|i| i.to_homogeneous()).collect();
        Self::from_matrices(&ms)
    }
}

/// `[R|t]` of pose vectors `(N,6)` as one `(N,3,4)` tensor; `reverse` gives the inverse
/// transform `[Rᵀ | −Rᵀt]` (the reference's `pose_vec2mat`).
pub fn pose_vec_to_mat<T: Element>(pose: &Tensor<T>, reverse: bool) -> Tensor<T> {
    let tr = RigidTransform::from_pose_vec(pose);
    if reverse { tr.inverse() } else { tr }.matrix()
}

/// The rigid motion of one pose vector `[tx, ty, tz, rx, ry, rz]` (`R = Rx·Ry·Rz`).
pub fn pose_vec_to_isometry(v: &[f64; 6]) -> Isometry3<f64> {
    let rot = Rotation3::from_axis_angle(&Vector3::x_axis(), v[3])
        * Rotation3::from_axis_angle(&Vector3::y_axis(), v[4])
        * Rotation3::from_axis_angle(&Vector3::z_axis(), v[5]);
    Isometry3::from_parts(
        Translation3::new(v[0], v[1], v[2]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// The pose vector `[tx, ty, tz, rx, ry, rz]` of a rigid motion, inverting `R = Rx·Ry·Rz`:
/// `ry = asin(R₀₂)`, `rx = atan2(−R₁₂, R₂₂)`, `rz = atan2(−R₀₁, R₀₀)` (ry ∈ [−π/2, π/2];
/// at gimbal lock, |R₀₂| = 1, `rz` is set to 0).
pub fn isometry_to_pose_vec(iso: &Isometry3<f64>) -> [f64; 6] {
    let r: Matrix3<f64> = *iso.rotation.to_rotation_matrix().matrix();
    let t = iso.translation.vector;
    let sy = r[(0, 2)].clamp(-1.0, 1.0);
    let ry = sy.asin();
    let (rx, rz) = if sy.abs() < 1.0 - 1e-12 {
        ((-r[(1, 2)]).atan2(r[(2, 2)]), (-r[(0, 1)]).atan2(r[(0, 0)]))
    } else {
        // cy = 0: R = Rx(rx)·Ry(±π/2)·Rz(rz) depends on rx ± rz only; take rz = 0.
        (r[(1, 0)].atan2(r[(1, 1)]), 0.0)
    };
    [t.x, t.y, t.z, rx, ry, rz]
}

/// A rigid motion from a homogeneous matrix (the rotation block is projected onto SO(3), so
/// slightly non-orthonormal input such as KITTI's 12-float poses is accepted).
pub fn matrix4_to_isometry(m: &Matrix4<f64>) -> Isometry3<f64> {
    let r: Matrix3<f64> = m.fixed_view::<3, 3>(0, 0).into_owned();
    let rot = Rotation3::from_matrix(&r);
    Isometry3::from_parts(
        Translation3::new(m[(0, 3)], m[(1, 3)], m[(2, 3)]),
        UnitQuaternion::from_rotation_matrix(&rot),
    )
}

/// The pose vectors of a `(N,6)` tensor as isometries (values only).
pub fn pose_vecs_to_isometries<T: Element>(pose: &Tensor<T>) -> Vec<Isometry3<f64>> {
    let [n, k] = pose.dims::<2>("pose_vecs_to_isometries");
    assert_eq!(k, 6, "pose_vecs_to_isometries: pose must be (N,6)");
    let v = pose.to_f64_vec();
    (0..n)
        .map(|b| {
            let mut p = [0.0; 6];
            p.copy_from_slice(&v[b * 6..b * 6 + 6]);
            pose_vec_to_isometry(&p)
        })
        .collect()
}
