//! 3D motion of moving objects (SPEC §8, the paper's Eq. 9–10).
//!
//! For a pixel p of instance i at time t, with total flow F^tot_{t,t+1}, depth maps D_t,
//! D_{t+1} and camera motion [R|T] = T_{t→t+1} (X_{t+1} = R·X_t + T for a static point):
//!
//! p̂ = p + F^tot(p),  M(p) = [R|T]⁻¹·Ω(D_{t+1}, p̂) − Ω(D_t, p),  Ω(D, p) = D(p)·K⁻¹·p̃,
//!
//! with [R|T]⁻¹·X = Rᵀ·(X − T) and D_{t+1} sampled bilinearly at p̂. A static point gives
//! M = 0; a point that moved by m (in camera-t coordinates) gives M = m. Pixels whose p̂ falls
//! outside [0, W−1]×[0, H−1], or whose depth (at p, or at a bilinear tap of p̂) is ≤ 0, give no
//! vector. One motion per instance comes from [`ransac_motion`].
//!
//! A second estimator ([`MotionEstimator::Reprojection`], a departure from Eq. 10) uses D_t
//! only: the translation m with π(K·(R·(Ω(D_t, p) + m) + T)) = p̂, fitted by
//! [`reprojection_motion`].

use std::collections::BTreeMap;

use nalgebra::{Isometry3, Matrix3, Point3, Vector3};
use rand::{Rng, SeedableRng};
use rand_chacha::ChaCha8Rng;
use serde::{Deserialize, Serialize};

use super::pinhole::{back_project, depth_ok, inverse_intrinsics, sample_depth};
use super::{EvalError, Result, check};

/// The inputs of Eq. 10 for one frame pair; all maps row-major `width × height`.
#[derive(Clone, Copy, Debug)]
pub struct MotionScene<'a> {
    /// Width in pixels.
    pub width: usize,
    /// Height in pixels.
    pub height: usize,
    /// D_t in metres (≤ 0 = invalid).
    pub depth_t: &'a [f32],
    /// D_{t+1} in metres (≤ 0 = invalid).
    pub depth_t1: &'a [f32],
    /// F^tot_{t,t+1}, horizontal component (pixels).
    pub flow_u: &'a [f32],
    /// F^tot_{t,t+1}, vertical component (pixels).
    pub flow_v: &'a [f32],
    /// K = [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
    pub intrinsics: Matrix3<f64>,
    /// [R|T] = T_{t→t+1}: camera-t coordinates to camera-(t+1) coordinates.
    pub camera_motion: Isometry3<f64>,
}

impl MotionScene<'_> {
    /// Validates sizes and values; returns the pixel count and K⁻¹.
    fn check(&self) -> Result<(usize, Matrix3<f64>)> {
        let n = check::pixel_count("motion scene", self.width, self.height)?;
        for (what, map) in [
            ("depth D_t", self.depth_t),
            ("depth D_t+1", self.depth_t1),
            ("total flow u", self.flow_u),
            ("total flow v", self.flow_v),
        ] {
            check::len(what, map.len(), n)?;
            check::finite(what, map)?;
        }
        let t = self.camera_motion.translation.vector;
        let q = self.camera_motion.rotation.coords;
        check::finite_f64("camera motion", [t.x, t.y, t.z, q.x, q.y, q.z, q.w])?;
        Ok((n, inverse_intrinsics(&self.intrinsics)?))
    }

    /// M(p) for pixel index `i`, or `None` when p̂ leaves the image or a depth is invalid.
    fn vector_at(
        &self,
        k_inv: &Matrix3<f64>,
        inverse_motion: &Isometry3<f64>,
        i: usize,
    ) -> Option<Vector3<f64>> {
        let d_t = self.depth_t[i];
        if !depth_ok(d_t) {
            return None;
        }
        let (x, y) = ((i % self.width) as f64, (i / self.width) as f64);
        let (xh, yh) = (x + f64::from(self.flow_u[i]), y + f64::from(self.flow_v[i]));
        let d_t1 = sample_depth(self.depth_t1, self.width, self.height, xh, yh)?;
        let x_t = back_project(k_inv, x, y, f64::from(d_t));
        let x_t1 = back_project(k_inv, xh, yh, d_t1);
        Some(inverse_motion.transform_point(&Point3::from(x_t1)).coords - x_t)
    }

    /// The [`ReprojectionObservation`] of pixel `i`, or `None` when D_t(p) is invalid or p̂
    /// leaves [0, W−1]×[0, H−1] (the domain of [`Self::vector_at`] without D_{t+1}).
    fn observation_at(&self, k_inv: &Matrix3<f64>, i: usize) -> Option<ReprojectionObservation> {
        let d_t = self.depth_t[i];
        if !depth_ok(d_t) {
            return None;
        }
        let (x, y) = ((i % self.width) as f64, (i / self.width) as f64);
        let (xh, yh) = (x + f64::from(self.flow_u[i]), y + f64::from(self.flow_v[i]));
        let inside = (0.0..=(self.width - 1) as f64).contains(&xh)
            && (0.0..=(self.height - 1) as f64).contains(&yh);
        if !inside {
            return None;
        }
        let q = k_inv * Vector3::new(xh, yh, 1.0);
        Some(ReprojectionObservation {
            point_t: back_project(k_inv, x, y, f64::from(d_t)),
            normalised_t1: [q.x / q.z, q.y / q.z],
        })
    }

    fn focal(&self) -> [f64; 2] {
        [self.intrinsics[(0, 0)], self.intrinsics[(1, 1)]]
    }
}

/// Eq. 10: the motion vectors M(p) (metres per frame, camera-t coordinates) of the pixels
/// where `mask` is true, in raster order; pixels without a valid vector are skipped.
///
/// Errors: mis-sized or non-finite inputs, invalid K.
pub fn motion_vectors(scene: &MotionScene<'_>, mask: &[bool]) -> Result<Vec<Vector3<f64>>> {
    let (n, k_inv) = scene.check()?;
    check::len("instance mask", mask.len(), n)?;
    let inverse_motion = scene.camera_motion.inverse();
    Ok((0..n)
        .filter(|&i| mask[i])
        .filter_map(|i| scene.vector_at(&k_inv, &inverse_motion, i))
        .collect())
}

/// How the inliers of the best hypothesis are combined into the motion (`eval motion
/// --ransac-refine`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
pub enum Refinement {
    /// Mean of the inlier vectors (least squares). The default.
    #[default]
    Mean,
    /// Component-wise median of the inlier vectors.
    Median,
}

/// RANSAC settings for one representative motion per instance.
///
/// Hypothesis: a rigidly translating object has one motion vector, so the minimal sample is a
/// single vector h (a translation hypothesis). Vector v is an inlier of h when
/// ‖v − h‖ ≤ max(`inlier_abs_m`, `inlier_rel`·‖h‖). The hypothesis with most inliers wins
/// (ties: smaller sum of inlier residuals, then the earlier one). With at most `iterations`
/// vectors every vector is tried once (exhaustive, no randomness); otherwise `iterations`
/// vectors are drawn uniformly with replacement from a `ChaCha8Rng` seeded with `seed`.
/// Refinement: the [`Refinement`] of the winner's inliers, then one re-estimation round
/// (inliers of the refined motion under the same threshold, refined again).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct RansacConfig {
    /// Number of hypotheses (default 200).
    pub iterations: usize,
    /// Absolute inlier radius in metres per frame (default 0.3). With stereo depth at 208×64
    /// (a car's disparity 3–5 px, its error ~0.5 px) the vectors scatter along the rays by
    /// metres; on 96 generated pairs no run saw (157 cars, seed 31347) widening the radius
    /// from 0.1 to 0.3 m lowered the cars' median speed error from 42.4 to 37.8 % (0.5 m:
    /// 37.6 %, 1.0 m: 38.0 %), and on the 24 held-out pairs of the README 42.7 → 37.3 %; with
    /// true depth it changes nothing (README, "3D motion").
    pub inlier_abs_m: f64,
    /// Relative inlier radius as a fraction of ‖h‖ (default 0.1).
    pub inlier_rel: f64,
    /// RNG seed (default 0).
    pub seed: u64,
    /// Combination of the inliers (default mean).
    pub refinement: Refinement,
}

impl Default for RansacConfig {
    fn default() -> Self {
        Self {
            iterations: 200,
            inlier_abs_m: 0.3,
            inlier_rel: 0.1,
            seed: 0,
            refinement: Refinement::Mean,
        }
    }
}

impl RansacConfig {
    fn validate(&self) -> Result<()> {
        if self.iterations == 0 {
            return Err(EvalError::Invalid {
                what: "RANSAC iterations",
                reason: "must be at least 1".into(),
            });
        }
        check::non_negative("RANSAC inlier_abs_m", self.inlier_abs_m)?;
        check::non_negative("RANSAC inlier_rel", self.inlier_rel)
    }

    /// The inlier radius around hypothesis h: max(abs, rel·‖h‖).
    pub fn inlier_radius(&self, h: &Vector3<f64>) -> f64 {
        self.inlier_abs_m.max(self.inlier_rel * h.norm())
    }
}

/// The RANSAC estimate of one instance.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct RansacMotion {
    /// Representative motion (metres per frame, camera-t coordinates).
    pub motion: Vector3<f64>,
    /// Vectors combined into `motion`.
    pub inliers: usize,
    /// Vectors given.
    pub vectors: usize,
}

fn inliers_of(
    vectors: &[Vector3<f64>],
    h: &Vector3<f64>,
    config: &RansacConfig,
) -> Vec<Vector3<f64>> {
    let radius = config.inlier_radius(h);
    vectors
        .iter()
        .filter(|v| (*v - h).norm() <= radius)
        .copied()
        .collect()
}

fn refine(inliers: &[Vector3<f64>], refinement: Refinement) -> Vector3<f64> {
    match refinement {
        Refinement::Mean => inliers.iter().sum::<Vector3<f64>>() / inliers.len() as f64,
        Refinement::Median => Vector3::from_fn(|c, _| {
            let mut xs: Vec<f64> = inliers.iter().map(|v| v[c]).collect();
            xs.sort_by(f64::total_cmp);
            let mid = xs.len() / 2;
            if xs.len() % 2 == 1 {
                xs[mid]
            } else {
                0.5 * (xs[mid - 1] + xs[mid])
            }
        }),
    }
}

/// One representative motion among an instance's vectors ([`RansacConfig`] documents the
/// hypothesis, threshold, sampling and refinement).
///
/// Errors: no vectors, non-finite vectors, invalid config.
pub fn ransac_motion(vectors: &[Vector3<f64>], config: &RansacConfig) -> Result<RansacMotion> {
    config.validate()?;
    if vectors.is_empty() {
        return Err(EvalError::Empty {
            what: "motion vectors",
        });
    }
    check::finite_f64("motion vectors", vectors.iter().flatten().copied())?;
    let score = |h: &Vector3<f64>| -> (usize, f64) {
        let radius = config.inlier_radius(h);
        vectors.iter().fold((0, 0.0), |(count, sum), v| {
            let r = (v - h).norm();
            if r <= radius {
                (count + 1, sum + r)
            } else {
                (count, sum)
            }
        })
    };
    let candidates: Vec<usize> = if vectors.len() <= config.iterations {
        (0..vectors.len()).collect()
    } else {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        (0..config.iterations)
            .map(|_| rng.gen_range(0..vectors.len()))
            .collect()
    };
    let mut best = (vectors[candidates[0]], score(&vectors[candidates[0]]));
    for &c in &candidates[1..] {
        let s = score(&vectors[c]);
        if s.0 > best.1.0 || (s.0 == best.1.0 && s.1 < best.1.1) {
            best = (vectors[c], s);
        }
    }
    let first = inliers_of(vectors, &best.0, config);
    let mut motion = refine(&first, config.refinement);
    let mut used = first.len();
    let second = inliers_of(vectors, &motion, config);
    if !second.is_empty() {
        motion = refine(&second, config.refinement);
        used = second.len();
    }
    Ok(RansacMotion {
        motion,
        inliers: used,
        vectors: vectors.len(),
    })
}

/// How one instance's motion is estimated from its pixels (`motion_estimator`, `eval motion
/// --motion-estimator`).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, Serialize, Deserialize, clap::ValueEnum)]
#[serde(rename_all = "kebab-case")]
pub enum MotionEstimator {
    /// The paper's Eq. 10: the 3D vectors M(p) = [R|T]⁻¹·Ω(D_{t+1}, p̂) − Ω(D_t, p), one
    /// motion by [`ransac_motion`]. Needs both depth maps; the depth errors at t and at t+1
    /// enter M along the viewing rays, in metres, whatever the object's motion.
    #[default]
    Vectors,
    /// The translation m that carries the points Ω(D_t, p) to where the flow says they are:
    /// π(K·(R·(Ω(D_t, p) + m) + T)) = p̂, by [`reprojection_motion`] (RANSAC over pixel
    /// pairs, reprojection error in pixels). Needs D_t only; a depth error of ε·D at t
    /// scales the object's motion relative to the camera by about (1 + ε), instead of adding
    /// metres along the ray (**(choice)**, a departure from Eq. 10; README, "3D motion").
    Reprojection,
}

/// One pixel of an instance for [`reprojection_motion`]: its point at t and where the
/// total flow puts it at t+1.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ReprojectionObservation {
    /// Ω(D_t, p), metres, camera-t coordinates.
    pub point_t: Vector3<f64>,
    /// K⁻¹·(p̂, 1) with p̂ = p + F^tot(p): the normalised image coordinates (x, y) at t+1.
    pub normalised_t1: [f64; 2],
}

/// Settings of [`reprojection_motion`].
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct ReprojectionConfig {
    /// Hypotheses (pixel pairs) tried (default 200); with fewer pairs than this every pair is
    /// tried once.
    pub iterations: usize,
    /// Inlier radius: reprojection error in pixels (default 1.0).
    pub inlier_px: f64,
    /// RNG seed (default 0).
    pub seed: u64,
}

impl Default for ReprojectionConfig {
    fn default() -> Self {
        Self {
            iterations: 200,
            inlier_px: 1.0,
            seed: 0,
        }
    }
}

/// Points with the moved point closer than this to the camera at t+1 (metres) give no
/// equation.
const REPROJECTION_MIN_DEPTH: f64 = 1e-3;

/// The reprojection model of [`reprojection_motion`]: observations, camera motion, focal
/// lengths.
struct Reprojection<'a> {
    obs: &'a [ReprojectionObservation],
    /// a_i = R·X_i + T, the point at t+1 if it did not move.
    static_t1: Vec<Vector3<f64>>,
    rotation: Matrix3<f64>,
    focal: [f64; 2],
}

impl Reprojection<'_> {
    /// Y_i(m) = a_i + R·m.
    fn moved(&self, i: usize, m: &Vector3<f64>) -> Vector3<f64> {
        self.static_t1[i] + self.rotation * m
    }

    /// Reprojection error of observation i under m, pixels (∞ behind the camera).
    fn error_px(&self, i: usize, m: &Vector3<f64>) -> f64 {
        let y = self.moved(i, m);
        if y.z <= REPROJECTION_MIN_DEPTH {
            return f64::INFINITY;
        }
        let [qx, qy] = self.obs[i].normalised_t1;
        let ex = self.focal[0] * (y.x / y.z - qx);
        let ey = self.focal[1] * (y.y / y.z - qy);
        ex.hypot(ey)
    }

    /// Weighted linear least squares over `members`: the rows f·((R₁ − q_x·R₃)·m + a_x −
    /// q_x·a_z)/Y_z (and likewise for y), i.e. the reprojection error linearised with the
    /// depths Y_z of the current `m`; three rounds. `None` when the normal equations are
    /// singular or a point goes behind the camera.
    fn fit(&self, members: &[usize], start: &Vector3<f64>) -> Option<Vector3<f64>> {
        let mut m = *start;
        let r = &self.rotation;
        let (r1, r2, r3) = (
            r.row(0).transpose(),
            r.row(1).transpose(),
            r.row(2).transpose(),
        );
        for _ in 0..3 {
            let mut ata = Matrix3::<f64>::zeros();
            let mut atb = Vector3::<f64>::zeros();
            for &i in members {
                let z = self.moved(i, &m).z;
                if z <= REPROJECTION_MIN_DEPTH {
                    return None;
                }
                let a = self.static_t1[i];
                let [qx, qy] = self.obs[i].normalised_t1;
                for (row, rhs, f) in [
                    (r1 - qx * r3, qx * a.z - a.x, self.focal[0]),
                    (r2 - qy * r3, qy * a.z - a.y, self.focal[1]),
                ] {
                    let w = (f / z).powi(2);
                    ata += w * row * row.transpose();
                    atb += w * rhs * row;
                }
            }
            // (near-)singular normal equations: one ray, or pixels on one line through the
            // epipole; det ≤ 1e-12·(trace/3)³ bounds λ_min/λ_max from above
            let scale = (ata.trace() / 3.0).powi(3);
            if !(ata.determinant() > 1e-12 * scale) {
                return None;
            }
            m = ata.try_inverse()? * atb;
            if !m.iter().all(|c| c.is_finite()) {
                return None;
            }
        }
        Some(m)
    }

    /// The observations whose reprojection error under m is ≤ `radius`.
    fn inliers(&self, m: &Vector3<f64>, radius: f64) -> Vec<usize> {
        (0..self.obs.len())
            .filter(|&i| self.error_px(i, m) <= radius)
            .collect()
    }

    /// (inlier count, sum of their errors) of hypothesis m, without collecting them.
    fn score(&self, m: &Vector3<f64>, radius: f64) -> (usize, f64) {
        (0..self.obs.len())
            .map(|i| self.error_px(i, m))
            .filter(|&e| e <= radius)
            .fold((0, 0.0), |(count, sum), e| (count + 1, sum + e))
    }
}

/// One instance's translation m (metres per frame, camera-t coordinates) from its points at t
/// and their positions at t+1 (the [`MotionEstimator::Reprojection`] estimator):
/// the m minimising Σ_i ‖π(R·(X_i + m) + T) − p̂_i‖² over the inliers, π in pixels
/// (focal lengths `focal` = [fx, fy]).
///
/// RANSAC: a hypothesis is the least-squares m of two observations (four equations, three
/// unknowns); the one with most inliers (reprojection error ≤ `inlier_px`; ties: smaller
/// sum of errors, then the earlier one) wins; then the least squares over its inliers, the
/// inliers of that, and the least squares again. Pairs are drawn from a `ChaCha8Rng` seeded
/// with `config.seed`, or all tried when there are at most `iterations` of them.
///
/// Errors: fewer than two observations, non-finite inputs, invalid settings, or no hypothesis
/// with a solvable system.
pub fn reprojection_motion(
    observations: &[ReprojectionObservation],
    camera_motion: &Isometry3<f64>,
    focal: [f64; 2],
    config: &ReprojectionConfig,
) -> Result<RansacMotion> {
    if config.iterations == 0 {
        return Err(EvalError::Invalid {
            what: "reprojection RANSAC iterations",
            reason: "must be at least 1".into(),
        });
    }
    check::positive("reprojection inlier_px", config.inlier_px)?;
    check::positive("focal length fx", focal[0])?;
    check::positive("focal length fy", focal[1])?;
    if observations.len() < 2 {
        return Err(EvalError::Empty {
            what: "reprojection observations (at least 2)",
        });
    }
    check::finite_f64(
        "reprojection observations",
        observations
            .iter()
            .flat_map(|o| o.point_t.iter().copied().chain(o.normalised_t1)),
    )?;
    let rotation = camera_motion.rotation.to_rotation_matrix().into_inner();
    let model = Reprojection {
        obs: observations,
        static_t1: observations
            .iter()
            .map(|o| {
                camera_motion
                    .transform_point(&Point3::from(o.point_t))
                    .coords
            })
            .collect(),
        rotation,
        focal,
    };
    let n = observations.len();
    let pairs: Vec<(usize, usize)> = if n * (n - 1) / 2 <= config.iterations {
        (0..n)
            .flat_map(|i| (i + 1..n).map(move |j| (i, j)))
            .collect()
    } else {
        let mut rng = ChaCha8Rng::seed_from_u64(config.seed);
        (0..config.iterations)
            .map(|_| {
                let i = rng.gen_range(0..n);
                let j = (i + rng.gen_range(1..n)) % n;
                (i, j)
            })
            .collect()
    };
    let zero = Vector3::zeros();
    let mut best: Option<(Vector3<f64>, usize, f64)> = None;
    for (i, j) in pairs {
        let Some(h) = model.fit(&[i, j], &zero) else {
            continue;
        };
        let (count, sum) = model.score(&h, config.inlier_px);
        let better = match &best {
            None => true,
            Some((_, c, s)) => count > *c || (count == *c && sum < *s),
        };
        if better {
            best = Some((h, count, sum));
        }
    }
    let Some((hypothesis, hypothesis_inliers, _)) = best else {
        return Err(EvalError::Invalid {
            what: "reprojection observations",
            reason: "no pixel pair gives a solvable system (degenerate geometry)".into(),
        });
    };
    let (mut motion, mut used) = (hypothesis, hypothesis_inliers);
    for _ in 0..2 {
        let members = model.inliers(&motion, config.inlier_px);
        if members.len() < 2 {
            break;
        }
        match model.fit(&members, &motion) {
            Some(m) => {
                motion = m;
                used = members.len();
            }
            None => break,
        }
    }
    Ok(RansacMotion {
        motion,
        inliers: used,
        vectors: n,
    })
}

/// Direction of a motion in camera coordinates (x right, y down, z forward).
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionDirection {
    /// m/‖m‖.
    pub unit: [f64; 3],
    /// Heading in the x–z (ground) plane, atan2(x, z) in degrees: 0 = forward (+z),
    /// +90 = to the right (+x), ±180 = towards the camera.
    pub heading_deg: f64,
    /// Elevation above the x–z plane, atan2(−y, √(x² + z²)) in degrees: positive = upwards
    /// (y points down).
    pub elevation_deg: f64,
}

impl MotionDirection {
    /// The direction of `m`; `None` for a zero (or non-finite) vector.
    pub fn of(m: &Vector3<f64>) -> Option<Self> {
        let norm = m.norm();
        if !(norm.is_finite() && norm > 0.0) {
            return None;
        }
        let u = m / norm;
        Some(Self {
            unit: [u.x, u.y, u.z],
            heading_deg: u.x.atan2(u.z).to_degrees(),
            elevation_deg: (-u.y).atan2(u.x.hypot(u.z)).to_degrees(),
        })
    }
}

/// A motion estimate in physical units.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionEstimate {
    /// m in metres per frame, camera-t coordinates.
    pub motion_m_per_frame: [f64; 3],
    /// m / Δt in m/s.
    pub velocity_m_s: [f64; 3],
    /// ‖m‖ / Δt in m/s.
    pub speed_m_s: f64,
    /// Direction of m; `None` when m = 0.
    pub direction: Option<MotionDirection>,
}

impl MotionEstimate {
    /// Speed, velocity and direction of a per-frame motion `m` for frame interval `dt` (s).
    pub fn new(m: &Vector3<f64>, dt: f64) -> Self {
        let v = m / dt;
        Self {
            motion_m_per_frame: [m.x, m.y, m.z],
            velocity_m_s: [v.x, v.y, v.z],
            speed_m_s: v.norm(),
            direction: MotionDirection::of(m),
        }
    }
}

/// Settings of the per-instance motion estimation.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionConfig {
    /// RANSAC settings. Instance `id` uses seed `ransac.seed + id` (wrapping), so its result
    /// does not depend on the other instances.
    pub ransac: RansacConfig,
    /// Frame interval Δt in seconds (KITTI: 0.1).
    pub frame_interval_s: f64,
    /// Fewest valid vectors (or observations) for an estimate (default 5); instances with
    /// fewer get none.
    pub min_vectors: usize,
    /// The estimator (default [`MotionEstimator::Vectors`], Eq. 10).
    pub estimator: MotionEstimator,
    /// [`MotionEstimator::Reprojection`]'s inlier radius, pixels (default 1.0); it uses
    /// `ransac.iterations` and the instance's seed.
    pub reprojection_inlier_px: f64,
}

impl Default for MotionConfig {
    fn default() -> Self {
        Self {
            ransac: RansacConfig::default(),
            frame_interval_s: 0.1,
            min_vectors: 5,
            estimator: MotionEstimator::Vectors,
            reprojection_inlier_px: 1.0,
        }
    }
}

/// The 3D motion of one instance.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct InstanceMotion {
    /// Instance id (as in the instance map).
    pub id: u32,
    /// Pixels of the instance mask.
    pub pixels: usize,
    /// Pixels that gave a valid motion vector.
    pub vectors: usize,
    /// RANSAC inliers combined into the estimate (0 without an estimate).
    pub inliers: usize,
    /// The estimate; `None` with fewer than `min_vectors` valid vectors.
    pub estimate: Option<MotionEstimate>,
}

/// The motion of the instance given by `mask` (id `id` in the result).
///
/// Errors: as [`motion_vectors`]; invalid config.
pub fn instance_motion(
    scene: &MotionScene<'_>,
    mask: &[bool],
    id: u32,
    config: &MotionConfig,
) -> Result<InstanceMotion> {
    let (n, k_inv) = scene.check()?;
    check::len("instance mask", mask.len(), n)?;
    let labels = (0..n).filter(|&i| mask[i]).map(|i| (i, id));
    Ok(labelled_motions(scene, &k_inv, labels, config)?
        .pop()
        .unwrap_or_else(|| finish(id, 0, 0, None, config)))
}

/// The motion of every instance of `instance_map` (ids > 0; 0 = background), sorted by id.
///
/// Errors: as [`motion_vectors`]; invalid config.
pub fn instance_motions(
    scene: &MotionScene<'_>,
    instance_map: &[u32],
    config: &MotionConfig,
) -> Result<Vec<InstanceMotion>> {
    let (n, k_inv) = scene.check()?;
    check::len("instance map", instance_map.len(), n)?;
    let labels = instance_map
        .iter()
        .enumerate()
        .filter(|(_, id)| **id > 0)
        .map(|(i, &id)| (i, id));
    labelled_motions(scene, &k_inv, labels, config)
}

/// Groups the `(pixel, id)` pairs by id: per id, its pixel count and the `Some` values of `f`.
fn group_by_id<O>(
    labels: impl Iterator<Item = (usize, u32)>,
    f: impl Fn(usize) -> Option<O>,
) -> BTreeMap<u32, (usize, Vec<O>)> {
    let mut groups: BTreeMap<u32, (usize, Vec<O>)> = BTreeMap::new();
    for (i, id) in labels {
        let entry = groups.entry(id).or_default();
        entry.0 += 1;
        entry.1.extend(f(i));
    }
    groups
}

/// One motion per id of the `(pixel, id)` pairs, sorted by id, by `config.estimator`
/// (`scene` already checked, `k_inv` its K⁻¹).
fn labelled_motions(
    scene: &MotionScene<'_>,
    k_inv: &Matrix3<f64>,
    labels: impl Iterator<Item = (usize, u32)>,
    config: &MotionConfig,
) -> Result<Vec<InstanceMotion>> {
    check::positive("frame interval", config.frame_interval_s)?;
    config.ransac.validate()?;
    match config.estimator {
        MotionEstimator::Vectors => {
            let inverse_motion = scene.camera_motion.inverse();
            group_by_id(labels, |i| scene.vector_at(k_inv, &inverse_motion, i))
                .into_iter()
                .map(|(id, (pixels, vectors))| estimate_instance(id, pixels, &vectors, config))
                .collect()
        }
        MotionEstimator::Reprojection => group_by_id(labels, |i| scene.observation_at(k_inv, i))
            .into_iter()
            .map(|(id, (pixels, obs))| {
                estimate_instance_by_reprojection(id, pixels, &obs, scene, config)
            })
            .collect(),
    }
}

/// An [`InstanceMotion`] from its counts and the RANSAC result, if any.
fn finish(
    id: u32,
    pixels: usize,
    vectors: usize,
    r: Option<RansacMotion>,
    config: &MotionConfig,
) -> InstanceMotion {
    InstanceMotion {
        id,
        pixels,
        vectors,
        inliers: r.map_or(0, |r| r.inliers),
        estimate: r.map(|r| MotionEstimate::new(&r.motion, config.frame_interval_s)),
    }
}

/// The seed of instance `id`: `config.ransac.seed` plus the id, so that its result does not
/// depend on the other instances.
fn instance_seed(id: u32, config: &MotionConfig) -> u64 {
    config.ransac.seed.wrapping_add(u64::from(id))
}

/// One instance's motion from its 3D motion vectors: RANSAC (seeded by `config.ransac.seed`
/// plus the id) when it has at least `config.min_vectors`, else no estimate.
pub fn estimate_instance(
    id: u32,
    pixels: usize,
    vectors: &[Vector3<f64>],
    config: &MotionConfig,
) -> Result<InstanceMotion> {
    let r = if !vectors.is_empty() && vectors.len() >= config.min_vectors {
        let ransac = RansacConfig {
            seed: instance_seed(id, config),
            ..config.ransac
        };
        Some(ransac_motion(vectors, &ransac)?)
    } else {
        None
    };
    Ok(finish(id, pixels, vectors.len(), r, config))
}

/// One instance's motion by [`reprojection_motion`] (seeded by `config.ransac.seed` plus the
/// id) when it has at least `config.min_vectors` observations (and two), else no estimate.
pub fn estimate_instance_by_reprojection(
    id: u32,
    pixels: usize,
    observations: &[ReprojectionObservation],
    scene: &MotionScene<'_>,
    config: &MotionConfig,
) -> Result<InstanceMotion> {
    let mut r = None;
    if observations.len() >= config.min_vectors.max(2) {
        let rc = ReprojectionConfig {
            iterations: config.ransac.iterations,
            inlier_px: config.reprojection_inlier_px,
            seed: instance_seed(id, config),
        };
        match reprojection_motion(observations, &scene.camera_motion, scene.focal(), &rc) {
            Ok(m) => r = Some(m),
            // every pair degenerate (e.g. all pixels on one ray): no estimate, as too few
            Err(EvalError::Invalid {
                what: "reprojection observations",
                ..
            }) => {}
            Err(e) => return Err(e),
        }
    }
    Ok(finish(id, pixels, observations.len(), r, config))
}

/// Error of an estimated motion against the ground-truth motion of the object.
#[derive(Clone, Copy, Debug, PartialEq, Serialize, Deserialize)]
pub struct MotionError {
    /// |‖m‖ − ‖m_gt‖| / ‖m_gt‖ · 100.
    pub speed_error_percent: f64,
    /// Angle between m and m_gt in degrees; `None` when m = 0.
    pub direction_error_deg: Option<f64>,
    /// ‖m − m_gt‖ in the units of the inputs.
    pub endpoint_error: f64,
}

/// Compares an estimated motion with the ground truth (same units, e.g. metres per frame).
///
/// Errors: non-finite values; ‖m_gt‖ = 0 (relative speed error undefined).
pub fn motion_error(estimate: &Vector3<f64>, ground_truth: &Vector3<f64>) -> Result<MotionError> {
    check::finite_f64("estimated motion", estimate.iter().copied())?;
    check::finite_f64("ground-truth motion", ground_truth.iter().copied())?;
    let (ne, ng) = (estimate.norm(), ground_truth.norm());
    if ng == 0.0 {
        return Err(EvalError::Invalid {
            what: "ground-truth motion",
            reason: "zero motion has no direction and no relative speed error".into(),
        });
    }
    let direction_error_deg = (ne > 0.0).then(|| {
        let cos = (estimate.dot(ground_truth) / (ne * ng)).clamp(-1.0, 1.0);
        cos.acos().to_degrees()
    });
    Ok(MotionError {
        speed_error_percent: 100.0 * (ne - ng).abs() / ng,
        direction_error_deg,
        endpoint_error: (estimate - ground_truth).norm(),
    })
}
