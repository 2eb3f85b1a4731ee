//! Classical stereo visual odometry: the camera motion `[R|T]_{t,t+1}` from two depth maps and
//! pixel correspondences, without PoseNet — the reference the learned pose is compared with
//! (`resflow eval odom --method stereo-pnp|refined`).
//!
//! For one frame pair with depths D_t, D_{t+1} (metres, row-major `H·W`, aligned with the left
//! images) and intrinsics K:
//!
//! 1. **Pixel matches** p → p̂ (t → t+1) from one of [`MatchSource`]: pyramidal Lucas–Kanade
//!    tracks of Shi–Tomasi points ([`super::lk`], forward–backward checked), a dense flow
//!    (p̂ = p + F(p), every `flow_stride`-th pixel), or explicit matches. An optional pixel
//!    mask restricts p to allowed pixels (e.g. the static scene: the pixels a residual flow
//!    does not claim).
//! 2. **3D–3D correspondences** ([`back_project_matches`]): X_t = D_t(p)·K⁻¹p̃ and
//!    X_{t+1} = D_{t+1}(p̂)·K⁻¹p̂̃, depths sampled bilinearly **in inverse depth** (1/D is affine
//!    in the pixel coordinates on a plane, so planes are sampled exactly); a match is dropped
//!    when p̂ leaves the image, a tap has no depth, or a depth is outside
//!    [`StereoPnpConfig::min_depth_m`, `max_depth_m`].
//! 3. **RANSAC** ([`ransac_rigid_motion`]): minimal samples of 3 correspondences, rigid fit by
//!    the Umeyama/Kabsch closed form without scale ([`rigid_transform_3d`]), scored by the
//!    **reprojection error in pixels** (not a distance in metres: a pixel threshold is
//!    automatically looser in depth for far points, whose stereo depth error grows as z²):
//!    e = max(‖π(K·(R·X_t + T)) − p̂‖, ‖π(K·Rᵀ·(X_{t+1} − T)) − p‖) (the second term only with
//!    [`PoseRansacConfig::symmetric`]), inlier iff e ≤ τ = [`PoseRansacConfig::inlier_px`];
//!    the hypothesis of least MSAC cost Σ min(e², τ²) wins. Sampling uses a `ChaCha8Rng`
//!    seeded with [`PoseRansacConfig::seed`]; the number of hypotheses adapts to the inlier
//!    ratio w as log(1 − confidence)/log(1 − w³), between `min_iterations` and
//!    `max_iterations`. Moving objects are outliers of the static fit.
//! 4. **Refinement**: Kabsch refit on all inliers, then rounds of Gauss–Newton on the same
//!    reprojection residuals ([`refine_motion`], Huber-weighted at the current threshold),
//!    re-selecting the inliers after each round with a threshold that tightens to 3× the
//!    median inlier error ([`PoseRansacConfig::adaptive_threshold`]).
//!
//! The output is `[R|T]_{t,t+1}` mapping points at t to camera coordinates at t+1 (SPEC §0),
//! X_{t+1} = R·X_t + T, as an `Isometry3<f64>`.

use nalgebra::{
    Isometry3, Matrix2x3, Matrix3, Matrix3x6, Matrix6, Point3, Translation3, UnitQuaternion,
    Vector2, Vector3, Vector6,
};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::align::umeyama;
use super::lk::{FeatureConfig, LkConfig, LkPyramid, select_points, track_points};
use crate::eval::pinhole::inverse_intrinsics;
use crate::eval::{EvalError, Result, check};

/// Smallest depth (camera z, metres) at which a point still projects.
const Z_MIN: f64 = 1e-3;

/// RANSAC and refinement settings of [`ransac_rigid_motion`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct PoseRansacConfig {
    /// Most hypotheses (default 500).
    pub max_iterations: usize,
    /// Fewest hypotheses, whatever the inlier ratio (default 50).
    pub min_iterations: usize,
    /// Probability of drawing at least one all-inlier sample, for the adaptive stop
    /// (default 0.999).
    pub confidence: f64,
    /// Inlier threshold τ on the reprojection error, pixels of the images given (default 1.0).
    pub inlier_px: f64,
    /// Fewest inliers of an accepted fit (default 12).
    pub min_inliers: usize,
    /// Rounds of refinement: Gauss–Newton on the inliers, then re-selection of the inliers
    /// (default 6; stops early when the inliers no longer change).
    pub refine_rounds: usize,
    /// Gauss–Newton iterations per round (default 5).
    pub gauss_newton_iterations: usize,
    /// Also require the backward reprojection (X_{t+1} into image t) to fit (default true).
    pub symmetric: bool,
    /// Tighten the threshold in each refinement round to τ_r = min(τ, max(`min_inlier_px`,
    /// k·median e)), k = `adaptive_factor`, the median over the previous round's inliers
    /// (default true): 3× the
    /// median keeps ~99 % of Gaussian residuals (the median of a 2D Gaussian's norm is
    /// 1.18σ) and drops what fits only loosely, such as slowly moving objects that a fixed
    /// τ accepts.
    pub adaptive_threshold: bool,
    /// The factor k of the adaptive threshold k·median e (default 3).
    pub adaptive_factor: f64,
    /// Floor of the adaptive threshold, pixels (default 0.01).
    pub min_inlier_px: f64,
    /// Seed of the sampler (default 0).
    pub seed: u64,
}

impl Default for PoseRansacConfig {
    fn default() -> Self {
        Self {
            max_iterations: 500,
            min_iterations: 50,
            confidence: 0.999,
            inlier_px: 1.0,
            min_inliers: 12,
            refine_rounds: 6,
            gauss_newton_iterations: 5,
            symmetric: true,
            adaptive_threshold: true,
            adaptive_factor: 3.0,
            min_inlier_px: 0.01,
            seed: 0,
        }
    }
}

impl PoseRansacConfig {
    fn validate(&self) -> Result<()> {
        if self.max_iterations == 0 {
            return Err(EvalError::Invalid {
                what: "stereo PnP max_iterations",
                reason: "must be at least 1".into(),
            });
        }
        check::positive("stereo PnP inlier_px", self.inlier_px)?;
        if !(self.confidence > 0.0 && self.confidence < 1.0) {
            return Err(EvalError::Invalid {
                what: "stereo PnP confidence",
                reason: format!("must be in (0, 1), got {}", self.confidence),
            });
        }
        Ok(())
    }
}

/// Settings of [`estimate_stereo_motion`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct StereoPnpConfig {
    /// The tracker (for [`MatchSource::Lk`]).
    pub lk: LkConfig,
    /// The points it tracks (for [`MatchSource::Lk`]).
    pub features: FeatureConfig,
    /// The robust fit.
    pub ransac: PoseRansacConfig,
    /// Nearest usable depth, metres (default 0.5).
    pub min_depth_m: f64,
    /// Farthest usable depth, metres (default 60; the stereo network's depth saturates at
    /// 80 m, and far points carry little translation).
    pub max_depth_m: f64,
    /// With [`MatchSource::Flow`], use every `flow_stride`-th pixel in x and y (default 2).
    pub flow_stride: usize,
}

impl Default for StereoPnpConfig {
    fn default() -> Self {
        Self {
            lk: LkConfig::default(),
            features: FeatureConfig::default(),
            ransac: PoseRansacConfig::default(),
            min_depth_m: 0.5,
            max_depth_m: 60.0,
            flow_stride: 2,
        }
    }
}

/// The depth maps and camera of one frame pair (all maps row-major `width × height`).
#[derive(Clone, Copy, Debug)]
pub struct PnpFrame<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]] of these images.
    pub intrinsics: Matrix3<f64>,
    /// D_t in metres, left image at t; ≤ 0 or non-finite = no depth.
    pub depth_t: &'a [f32],
    /// D_{t+1} in metres, left image at t+1; ≤ 0 or non-finite = no depth.
    pub depth_t1: &'a [f32],
}

/// One 3D–3D correspondence: the pixel match and its two back-projections.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct Correspondence {
    /// p (image t), pixels.
    pub p: [f64; 2],
    /// p̂ (image t+1), pixels.
    pub p_hat: [f64; 2],
    /// X_t = D_t(p)·K⁻¹p̃ (camera t, metres).
    pub x_t: Vector3<f64>,
    /// X_{t+1} = D_{t+1}(p̂)·K⁻¹p̂̃ (camera t+1, metres).
    pub x_t1: Vector3<f64>,
}

/// Where the pixel matches come from.
#[derive(Clone, Copy, Debug)]
pub enum MatchSource<'a> {
    /// Lucas–Kanade tracks of Shi–Tomasi points from the left image at t (`prev`) to the left
    /// image at t+1 (`next`), both of the frame's size. `initial_flow` = `(u, v)` row-major
    /// seeds the tracker at every point (e.g. a network's flow); zero without it.
    Lk {
        /// Pyramid of the left image at t.
        prev: &'a LkPyramid,
        /// Pyramid of the left image at t+1.
        next: &'a LkPyramid,
        /// Optional initial displacement field.
        initial_flow: Option<(&'a [f32], &'a [f32])>,
    },
    /// A dense flow t → t+1: p̂ = p + (u(p), v(p)) at every `flow_stride`-th pixel where
    /// `valid` (if given) holds — the "flow" variant (e.g. a network's total flow, or ground
    /// truth).
    Flow {
        /// Horizontal flow, row-major `H·W`.
        u: &'a [f32],
        /// Vertical flow.
        v: &'a [f32],
        /// Which pixels carry flow.
        valid: Option<&'a [bool]>,
    },
    /// Explicit matches `(p, p̂)`.
    Matches(&'a [([f64; 2], [f64; 2])]),
}

/// Bilinear sample of a depth map in inverse depth at (x, y): z = 1 / Σ_k w_k / D_k over the
/// taps of non-zero weight. `None` outside `[0, W−1]×[0, H−1]` or when a tap has no depth
/// (≤ 0 or non-finite).
pub fn sample_depth_inverse(
    depth: &[f32],
    width: usize,
    height: usize,
    x: f64,
    y: f64,
) -> Option<f64> {
    crate::eval::pinhole::bilinear_depth_sum(depth, width, height, x, y, |d| 1.0 / d)
        .map(|inv| 1.0 / inv)
}

impl PnpFrame<'_> {
    fn check(&self) -> Result<Matrix3<f64>> {
        let n = check::pixel_count("stereo PnP frame", self.width, self.height)?;
        check::len("depth D_t", self.depth_t.len(), n)?;
        check::len("depth D_t+1", self.depth_t1.len(), n)?;
        inverse_intrinsics(&self.intrinsics)
    }
}

/// Step 2 of the module doc: the 3D–3D correspondences of pixel matches `(p, p̂)`, in the
/// order of `matches`; matches without valid depth at either end (or with p̂ outside the
/// image, or a depth outside `[min_depth_m, max_depth_m]`) are dropped.
///
/// Errors: mis-sized depth maps, invalid K, non-finite match coordinates.
pub fn back_project_matches(
    frame: &PnpFrame<'_>,
    matches: &[([f64; 2], [f64; 2])],
    min_depth_m: f64,
    max_depth_m: f64,
) -> Result<Vec<Correspondence>> {
    let k_inv = frame.check()?;
    check::finite_f64(
        "pixel matches",
        matches.iter().flat_map(|(a, b)| [a[0], a[1], b[0], b[1]]),
    )?;
    let in_range = |z: f64| z >= min_depth_m && z <= max_depth_m;
    let (w, h) = (frame.width, frame.height);
    Ok(matches
        .iter()
        .filter_map(|&(p, q)| {
            let z0 = sample_depth_inverse(frame.depth_t, w, h, p[0], p[1])?;
            let z1 = sample_depth_inverse(frame.depth_t1, w, h, q[0], q[1])?;
            if !(in_range(z0) && in_range(z1)) {
                return None;
            }
            Some(Correspondence {
                p,
                p_hat: q,
                x_t: z0 * (k_inv * Vector3::new(p[0], p[1], 1.0)),
                x_t1: z1 * (k_inv * Vector3::new(q[0], q[1], 1.0)),
            })
        })
        .collect())
}

/// The rigid transform (no scale) minimising Σ‖dst_i − (R·src_i + T)‖²: Umeyama's closed form
/// ([`umeyama`] with `with_scale = false`): Σ = (1/n)Σ(y_i − μ_y)(x_i − μ_x)ᵀ = U·D·Vᵀ,
/// R = U·diag(1, 1, det(U)·det(V))·Vᵀ, T = μ_y − R·μ_x.
///
/// Errors: different lengths, fewer than 2 points, non-finite values.
pub fn rigid_transform_3d(src: &[Vector3<f64>], dst: &[Vector3<f64>]) -> Result<Isometry3<f64>> {
    let s = umeyama(src, dst, false)?;
    Ok(Isometry3::from_parts(
        Translation3::from(s.translation),
        UnitQuaternion::from_rotation_matrix(&s.rotation),
    ))
}

/// π(K·Y) − target and its Jacobian factor Dπ(K·Y)·K (2×3), or `None` when Y.z ≤ 1e-3.
fn projection(
    k: &Matrix3<f64>,
    y: &Vector3<f64>,
    target: [f64; 2],
) -> Option<(Vector2<f64>, Matrix2x3<f64>)> {
    if y.z <= Z_MIN {
        return None;
    }
    let q = k * y;
    let r = Vector2::new(q.x / q.z - target[0], q.y / q.z - target[1]);
    let iz = 1.0 / q.z;
    let d = Matrix2x3::new(iz, 0.0, -q.x * iz * iz, 0.0, iz, -q.y * iz * iz) * k;
    Some((r, d))
}

/// The reprojection residuals of a correspondence under `motion` = [R|T]_{t,t+1}:
/// forward r_f = π(K·(R·X_t + T)) − p̂ and backward r_b = π(K·Rᵀ·(X_{t+1} − T)) − p (pixels);
/// `None` when a point falls behind a camera.
pub fn reprojection_residuals(
    motion: &Isometry3<f64>,
    k: &Matrix3<f64>,
    c: &Correspondence,
) -> Option<(Vector2<f64>, Vector2<f64>)> {
    let y = motion.transform_point(&Point3::from(c.x_t)).coords;
    let w = motion.inverse_transform_point(&Point3::from(c.x_t1)).coords;
    Some((projection(k, &y, c.p_hat)?.0, projection(k, &w, c.p)?.0))
}

/// The point error e of the module doc (∞ when a point falls behind a camera).
fn point_error(
    motion: &Isometry3<f64>,
    k: &Matrix3<f64>,
    c: &Correspondence,
    symmetric: bool,
) -> f64 {
    let y = motion.transform_point(&Point3::from(c.x_t)).coords;
    let Some((rf, _)) = projection(k, &y, c.p_hat) else {
        return f64::INFINITY;
    };
    if !symmetric {
        return rf.norm();
    }
    let w = motion.inverse_transform_point(&Point3::from(c.x_t1)).coords;
    match projection(k, &w, c.p) {
        Some((rb, _)) => rf.norm().max(rb.norm()),
        None => f64::INFINITY,
    }
}

/// Gauss–Newton on the reprojection residuals of `corr` (forward, and backward when
/// `symmetric`), from `motion`, for `iterations` steps: with the left perturbation
/// [R|T] ← exp(ξ)·[R|T], ξ = (δt, δω), the Jacobians are
/// ∂r_f/∂ξ = Dπ(K·Y)·K·\[I | −\[Y\]×\] with Y = R·X_t + T, and
/// ∂r_b/∂ξ = Dπ(K·W)·K·[−Rᵀ | Rᵀ·[X_{t+1}]×] with W = Rᵀ·(X_{t+1} − T);
/// each step solves (Σ ρ·JᵀJ)·ξ = −Σ ρ·Jᵀr with Huber weights ρ = min(1, `huber_px`/‖r‖)
/// (no weighting when `huber_px` is infinite) and stops early when ‖ξ‖ < 1e-12.
/// Residuals of points behind a camera are skipped.
pub fn refine_motion(
    motion: &Isometry3<f64>,
    k: &Matrix3<f64>,
    corr: &[Correspondence],
    symmetric: bool,
    iterations: usize,
    huber_px: f64,
) -> Isometry3<f64> {
    let mut m = *motion;
    for _ in 0..iterations {
        let mut h = Matrix6::<f64>::zeros();
        let mut g = Vector6::<f64>::zeros();
        let r_t = m.rotation.to_rotation_matrix().into_inner().transpose();
        let mut add = |r: Vector2<f64>, j: nalgebra::Matrix2x6<f64>| {
            let n = r.norm();
            let rho = if n > huber_px { huber_px / n } else { 1.0 };
            h += rho * j.transpose() * j;
            g += rho * j.transpose() * r;
        };
        for c in corr {
            let y = m.transform_point(&Point3::from(c.x_t)).coords;
            if let Some((r, d)) = projection(k, &y, c.p_hat) {
                let mut a = Matrix3x6::<f64>::zeros();
                a.fixed_view_mut::<3, 3>(0, 0)
                    .copy_from(&Matrix3::identity());
                a.fixed_view_mut::<3, 3>(0, 3)
                    .copy_from(&(-y.cross_matrix()));
                add(r, d * a);
            }
            if symmetric {
                let w = m.inverse_transform_point(&Point3::from(c.x_t1)).coords;
                if let Some((r, d)) = projection(k, &w, c.p) {
                    let mut a = Matrix3x6::<f64>::zeros();
                    a.fixed_view_mut::<3, 3>(0, 0).copy_from(&(-r_t));
                    a.fixed_view_mut::<3, 3>(0, 3)
                        .copy_from(&(r_t * c.x_t1.cross_matrix()));
                    add(r, d * a);
                }
            }
        }
        let Some(xi) = h.cholesky().map(|ch| ch.solve(&(-g))) else {
            break;
        };
        if !xi.iter().all(|v| v.is_finite()) {
            break;
        }
        let step = Isometry3::new(
            Vector3::new(xi[0], xi[1], xi[2]),
            Vector3::new(xi[3], xi[4], xi[5]),
        );
        m = step * m;
        if xi.norm() < 1e-12 {
            break;
        }
    }
    m
}

/// A robust rigid fit.
#[derive(Clone, Debug, PartialEq)]
pub struct RigidMotionFit {
    /// [R|T]_{t,t+1}: X_{t+1} = R·X_t + T.
    pub motion: Isometry3<f64>,
    /// Inliers of `motion` (e ≤ τ).
    pub inliers: usize,
    /// Correspondences given.
    pub correspondences: usize,
    /// Hypotheses drawn.
    pub iterations: usize,
    /// √(mean e²) over the inliers, pixels.
    pub rmse_px: f64,
    /// The final inlier threshold τ_r (τ unless [`PoseRansacConfig::adaptive_threshold`]
    /// tightened it), pixels.
    pub inlier_threshold_px: f64,
    /// Per correspondence: whether it is an inlier of `motion`.
    pub inlier_mask: Vec<bool>,
}

/// Whether three points span a triangle (sine of its smallest angle well above zero).
fn spread(a: &Vector3<f64>, b: &Vector3<f64>, c: &Vector3<f64>) -> bool {
    let (u, v, w) = (b - a, c - a, c - b);
    let area2 = u.cross(&v).norm();
    let longest = u.norm().max(v.norm()).max(w.norm());
    longest > 1e-9 && area2 > 1e-3 * longest * longest
}

/// Steps 3–4 of the module doc: RANSAC over minimal samples of 3 correspondences (Kabsch),
/// reprojection-error inliers, refit on the inliers and Gauss–Newton refinement.
///
/// Errors: invalid config or K, fewer correspondences than `max(3, min_inliers)`, no
/// non-degenerate sample, fewer than `min_inliers` inliers after refinement.
pub fn ransac_rigid_motion(
    corr: &[Correspondence],
    k: &Matrix3<f64>,
    cfg: &PoseRansacConfig,
) -> Result<RigidMotionFit> {
    cfg.validate()?;
    inverse_intrinsics(k)?;
    let n = corr.len();
    if n < cfg.min_inliers.max(3) {
        return Err(EvalError::Invalid {
            what: "stereo PnP correspondences",
            reason: format!(
                "{n} correspondences, need at least {}",
                cfg.min_inliers.max(3)
            ),
        });
    }
    check::finite_f64(
        "stereo PnP correspondences",
        corr.iter().flat_map(|c| {
            c.x_t
                .iter()
                .chain(c.x_t1.iter())
                .copied()
                .collect::<Vec<_>>()
        }),
    )?;
    let tau = cfg.inlier_px;
    let errors = |m: &Isometry3<f64>| -> Vec<f64> {
        corr.iter()
            .map(|c| point_error(m, k, c, cfg.symmetric))
            .collect()
    };
    let mut rng = ChaCha8Rng::seed_from_u64(cfg.seed);
    let mut best: Option<(f64, Isometry3<f64>)> = None;
    let mut needed = cfg.max_iterations;
    let mut drawn = 0;
    let mut attempts = 0;
    while drawn
        < needed.clamp(
            cfg.min_iterations.min(cfg.max_iterations),
            cfg.max_iterations,
        )
        && attempts < 20 * cfg.max_iterations
    {
        attempts += 1;
        let i = rng.gen_range(0..n);
        let j = rng.gen_range(0..n);
        let l = rng.gen_range(0..n);
        if i == j || j == l || i == l {
            continue;
        }
        let (a, b, c) = (&corr[i], &corr[j], &corr[l]);
        if !spread(&a.x_t, &b.x_t, &c.x_t) || !spread(&a.x_t1, &b.x_t1, &c.x_t1) {
            continue;
        }
        drawn += 1;
        let Ok(m) = rigid_transform_3d(&[a.x_t, b.x_t, c.x_t], &[a.x_t1, b.x_t1, c.x_t1]) else {
            continue;
        };
        let e = errors(&m);
        let cost: f64 = e.iter().map(|e| (e * e).min(tau * tau)).sum();
        if best.is_none_or(|(bc, _)| cost < bc) {
            best = Some((cost, m));
            let w = e.iter().filter(|&&e| e <= tau).count() as f64 / n as f64;
            let p_good = w.powi(3);
            needed = if p_good >= 1.0 - 1e-12 {
                0
            } else if p_good <= 0.0 {
                cfg.max_iterations
            } else {
                let it = (1.0 - cfg.confidence).ln() / (1.0 - p_good).ln();
                it.ceil().min(cfg.max_iterations as f64) as usize
            };
        }
    }
    let Some((_, mut motion)) = best else {
        return Err(EvalError::Invalid {
            what: "stereo PnP correspondences",
            reason: format!("no non-degenerate sample of 3 among {n} correspondences"),
        });
    };
    let select =
        |m: &Isometry3<f64>| -> Vec<bool> { errors(m).iter().map(|&e| e <= tau).collect() };
    let subset = |mask: &[bool]| -> Vec<Correspondence> {
        corr.iter()
            .zip(mask)
            .filter(|(_, m)| **m)
            .map(|(c, _)| *c)
            .collect()
    };
    let mut mask = select(&motion);
    let inl = subset(&mask);
    if inl.len() >= 3 {
        let src: Vec<Vector3<f64>> = inl.iter().map(|c| c.x_t).collect();
        let dst: Vec<Vector3<f64>> = inl.iter().map(|c| c.x_t1).collect();
        if let Ok(m) = rigid_transform_3d(&src, &dst) {
            let refit_mask = select(&m);
            if refit_mask.iter().filter(|b| **b).count() >= inl.len() {
                motion = m;
                mask = refit_mask;
            }
        }
    }
    let mut tau_r = tau;
    for _ in 0..cfg.refine_rounds {
        let inl = subset(&mask);
        if inl.len() < 3 {
            break;
        }
        let refined = refine_motion(
            &motion,
            k,
            &inl,
            cfg.symmetric,
            cfg.gauss_newton_iterations,
            tau_r,
        );
        let e = errors(&refined);
        let mut next_tau = tau_r;
        if cfg.adaptive_threshold {
            let mut inlier_errors: Vec<f64> = e
                .iter()
                .zip(&mask)
                .filter(|(_, m)| **m)
                .map(|(e, _)| *e)
                .collect();
            inlier_errors.sort_by(f64::total_cmp);
            let median = inlier_errors[inlier_errors.len() / 2];
            next_tau = tau.min(cfg.min_inlier_px.max(cfg.adaptive_factor * median));
        }
        let new_mask: Vec<bool> = e.iter().map(|&e| e <= next_tau).collect();
        if new_mask.iter().filter(|b| **b).count() < cfg.min_inliers.max(3) {
            motion = refined;
            mask = e.iter().map(|&e| e <= tau_r).collect();
            break;
        }
        motion = refined;
        tau_r = next_tau;
        let same = new_mask == mask;
        mask = new_mask;
        if same {
            break;
        }
    }
    let e = errors(&motion);
    let inliers = mask.iter().filter(|b| **b).count();
    if inliers < cfg.min_inliers.max(3) {
        return Err(EvalError::Invalid {
            what: "stereo PnP fit",
            reason: format!(
                "{inliers} inliers of {n} correspondences (τ = {tau_r} px), need {}",
                cfg.min_inliers.max(3)
            ),
        });
    }
    let rmse_px = (e
        .iter()
        .zip(&mask)
        .filter(|(_, m)| **m)
        .map(|(e, _)| e * e)
        .sum::<f64>()
        / inliers as f64)
        .sqrt();
    Ok(RigidMotionFit {
        motion,
        inliers,
        correspondences: n,
        iterations: drawn,
        rmse_px,
        inlier_threshold_px: tau_r,
        inlier_mask: mask,
    })
}

/// The result of [`estimate_stereo_motion`].
#[derive(Clone, Debug, PartialEq)]
pub struct StereoPnpEstimate {
    /// [R|T]_{t,t+1}.
    pub motion: Isometry3<f64>,
    /// Pixel matches found (LK tracks passing the forward–backward check, flow samples, or
    /// the explicit matches inside the mask).
    pub matches: usize,
    /// The robust fit over the correspondences with depth.
    pub fit: RigidMotionFit,
}

/// The camera motion of one frame pair (steps 1–4 of the module doc) from `source`, using
/// only pixels p where `mask` (row-major `H·W`, if given) is true.
///
/// Errors: mis-sized inputs (depths, flow, mask, pyramids), invalid K or config, too few
/// matches or inliers (see [`ransac_rigid_motion`]).
pub fn estimate_stereo_motion(
    frame: &PnpFrame<'_>,
    source: MatchSource<'_>,
    mask: Option<&[bool]>,
    cfg: &StereoPnpConfig,
) -> Result<StereoPnpEstimate> {
    frame.check()?;
    let (w, h) = (frame.width, frame.height);
    let n = w * h;
    if let Some(m) = mask {
        check::len("stereo PnP mask", m.len(), n)?;
    }
    let allowed = |x: f64, y: f64| -> bool {
        mask.is_none_or(|m| {
            let (xi, yi) = (x.round(), y.round());
            xi >= 0.0
                && yi >= 0.0
                && (xi as usize) < w
                && (yi as usize) < h
                && m[yi as usize * w + xi as usize]
        })
    };
    let matches: Vec<([f64; 2], [f64; 2])> = match source {
        MatchSource::Lk {
            prev,
            next,
            initial_flow,
        } => {
            for (what, p) in [("LK pyramid at t", prev), ("LK pyramid at t+1", next)] {
                check::len(what, p.width() * p.height(), n)?;
                check::len(what, p.width(), w)?;
            }
            let points = select_points(prev, mask, &cfg.features);
            let init: Option<Vec<[f64; 2]>> = match initial_flow {
                Some((u, v)) => {
                    check::len("LK initial flow u", u.len(), n)?;
                    check::len("LK initial flow v", v.len(), n)?;
                    check::finite("LK initial flow u", u)?;
                    check::finite("LK initial flow v", v)?;
                    Some(
                        points
                            .iter()
                            .map(|p| {
                                let i = p[1] as usize * w + p[0] as usize;
                                [f64::from(u[i]), f64::from(v[i])]
                            })
                            .collect(),
                    )
                }
                None => None,
            };
            track_points(prev, next, &points, init.as_deref(), &cfg.lk)
                .into_iter()
                .map(|t| (t.from, t.to))
                .collect()
        }
        MatchSource::Flow { u, v, valid } => {
            check::len("stereo PnP flow u", u.len(), n)?;
            check::len("stereo PnP flow v", v.len(), n)?;
            if let Some(val) = valid {
                check::len("stereo PnP flow valid", val.len(), n)?;
            }
            check::finite_where("stereo PnP flow u", u, valid)?;
            check::finite_where("stereo PnP flow v", v, valid)?;
            let s = cfg.flow_stride.max(1);
            let mut out = Vec::new();
            for y in (0..h).step_by(s) {
                for x in (0..w).step_by(s) {
                    let i = y * w + x;
                    if valid.is_none_or(|val| val[i]) && mask.is_none_or(|m| m[i]) {
                        let (xf, yf) = (x as f64, y as f64);
                        out.push(([xf, yf], [xf + f64::from(u[i]), yf + f64::from(v[i])]));
                    }
                }
            }
            out
        }
        MatchSource::Matches(m) => m
            .iter()
            .copied()
            .filter(|(p, _)| allowed(p[0], p[1]))
            .collect(),
    };
    let corr = back_project_matches(frame, &matches, cfg.min_depth_m, cfg.max_depth_m)?;
    let fit = ransac_rigid_motion(&corr, &frame.intrinsics, &cfg.ransac)?;
    Ok(StereoPnpEstimate {
        motion: fit.motion,
        matches: matches.len(),
        fit,
    })
}

#[cfg(test)]
mod tests {
    use super::*;

    fn k() -> Matrix3<f64> {
        Matrix3::new(120.0, 0.0, 104.0, 0.0, 120.0, 32.0, 0.0, 0.0, 1.0)
    }

    fn random_motion(rng: &mut ChaCha8Rng) -> Isometry3<f64> {
        Isometry3::new(
            Vector3::new(
                rng.gen_range(-0.5..0.5),
                rng.gen_range(-0.2..0.2),
                rng.gen_range(-1.5..1.5),
            ),
            Vector3::new(
                rng.gen_range(-0.05..0.05),
                rng.gen_range(-0.05..0.05),
                rng.gen_range(-0.05..0.05),
            ),
        )
    }

    /// Points in front of the camera at t with their images under `motion`.
    fn scene(rng: &mut ChaCha8Rng, motion: &Isometry3<f64>, n: usize) -> Vec<Correspondence> {
        let k = k();
        let project = |x: &Vector3<f64>| {
            let q = k * x;
            [q.x / q.z, q.y / q.z]
        };
        (0..n)
            .map(|_| {
                let x_t = Vector3::new(
                    rng.gen_range(-8.0..8.0),
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(5.0..40.0),
                );
                let x_t1 = motion.transform_point(&Point3::from(x_t)).coords;
                Correspondence {
                    p: project(&x_t),
                    p_hat: project(&x_t1),
                    x_t,
                    x_t1,
                }
            })
            .collect()
    }

    fn close(a: &Isometry3<f64>, b: &Isometry3<f64>, tol: f64) -> bool {
        (a.to_homogeneous() - b.to_homogeneous()).amax() < tol
    }

    #[test]
    fn umeyama_recovers_random_rigid_transforms_exactly() {
        let mut rng = ChaCha8Rng::seed_from_u64(3);
        for _ in 0..50 {
            // Large rotations too: any angle about a random axis.
            let m = Isometry3::new(
                Vector3::new(
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-5.0..5.0),
                    rng.gen_range(-5.0..5.0),
                ),
                Vector3::new(
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(-2.0..2.0),
                    rng.gen_range(-2.0..2.0),
                ),
            );
            let n = rng.gen_range(3..30);
            let src: Vec<Vector3<f64>> = (0..n)
                .map(|_| {
                    Vector3::new(
                        rng.gen_range(-3.0..3.0),
                        rng.gen_range(-3.0..3.0),
                        rng.gen_range(-3.0..3.0),
                    )
                })
                .collect();
            let dst: Vec<Vector3<f64>> = src
                .iter()
                .map(|x| m.transform_point(&Point3::from(*x)).coords)
                .collect();
            let fit = rigid_transform_3d(&src, &dst).unwrap();
            assert!(close(&fit, &m, 1e-9), "{fit} vs {m}");
        }
    }

    #[test]
    fn ransac_rejects_outliers_and_recovers_the_motion() {
        let mut rng = ChaCha8Rng::seed_from_u64(11);
        for trial in 0..10 {
            let m = random_motion(&mut rng);
            let mut corr = scene(&mut rng, &m, 300);
            // 30 % outliers: a second, different rigid motion (a "car") and random junk.
            let other = random_motion(&mut rng) * Isometry3::translation(0.0, 0.0, 0.8);
            for (i, c) in corr.iter_mut().enumerate() {
                if i % 10 < 2 {
                    c.x_t1 = other.transform_point(&Point3::from(c.x_t)).coords;
                    let q = k() * c.x_t1;
                    c.p_hat = [q.x / q.z, q.y / q.z];
                } else if i % 10 == 2 {
                    c.p_hat[0] += rng.gen_range(5.0..30.0);
                    c.x_t1.y += rng.gen_range(-3.0..3.0);
                }
            }
            let fit = ransac_rigid_motion(&corr, &k(), &PoseRansacConfig::default()).unwrap();
            assert!(
                close(&fit.motion, &m, 1e-8),
                "trial {trial}: {} vs {m}",
                fit.motion
            );
            assert_eq!(fit.inliers, 210, "trial {trial}");
            for (i, &inl) in fit.inlier_mask.iter().enumerate() {
                assert_eq!(inl, i % 10 >= 3, "trial {trial}, point {i}");
            }
        }
    }

    #[test]
    fn gauss_newton_converges_from_a_perturbed_start() {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        let m = random_motion(&mut rng);
        let corr = scene(&mut rng, &m, 100);
        let start = Isometry3::new(
            Vector3::new(0.05, -0.03, 0.1),
            Vector3::new(0.01, -0.01, 0.005),
        ) * m;
        let refined = refine_motion(&start, &k(), &corr, true, 10, f64::INFINITY);
        assert!(close(&refined, &m, 1e-9), "{refined} vs {m}");
        let forward_only = refine_motion(&start, &k(), &corr, false, 10, f64::INFINITY);
        assert!(close(&forward_only, &m, 1e-9));
        for c in &corr {
            let (rf, rb) = reprojection_residuals(&m, &k(), c).unwrap();
            assert!(rf.norm() < 1e-9 && rb.norm() < 1e-9);
        }
    }

    #[test]
    fn inverse_depth_sampling_is_exact_on_planes() {
        // A plane z = 1 / (a·x + b·y + c) in pixel coordinates (inverse depth affine).
        let (w, h) = (8, 6);
        let inv = |x: f64, y: f64| 0.01 * x + 0.02 * y + 0.05;
        let depth: Vec<f32> = (0..w * h)
            .map(|i| (1.0 / inv((i % w) as f64, (i / w) as f64)) as f32)
            .collect();
        let z = sample_depth_inverse(&depth, w, h, 3.3, 2.7).unwrap();
        assert!((z - 1.0 / inv(3.3, 2.7)).abs() < 1e-5 * z);
        assert!(sample_depth_inverse(&depth, w, h, 7.5, 2.0).is_none());
        let mut holes = depth.clone();
        holes[2 * w + 4] = 0.0;
        assert!(sample_depth_inverse(&holes, w, h, 3.5, 2.0).is_none());
        assert!(
            sample_depth_inverse(&holes, w, h, 3.0, 2.0).is_some(),
            "zero-weight taps are ignored"
        );
    }

    #[test]
    fn too_few_correspondences_is_an_error() {
        let mut rng = ChaCha8Rng::seed_from_u64(1);
        let m = random_motion(&mut rng);
        let corr = scene(&mut rng, &m, 5);
        assert!(matches!(
            ransac_rigid_motion(&corr, &k(), &PoseRansacConfig::default()),
            Err(EvalError::Invalid { .. })
        ));
    }
}
