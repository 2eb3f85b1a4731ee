//! `eval odom --method stereo-pnp|refined`: frame-to-frame camera motion by classical stereo
//! visual odometry ([`crate::eval::odometry::stereo_pnp`]) instead of — or after — PoseNet.
//!
//! - **stereo-pnp**: for every frame k, depth D_k (the run's stereo network on the frame's
//!   stereo pair at the network size, or with `--gt-depth` the generator's
//!   `sequences/SS/disp_occ_0/NNNNNN.png`) and the left image's LK pyramid; for each pair
//!   (k, k+1) the matches of `--matches` (LK tracks, the system's total flow, or the
//!   ground-truth `flow_occ/NNNNNN.png`) and the robust fit. When a pair's fit fails (too few
//!   matches or inliers), its motion is the previous pair's (constant velocity; identity for
//!   the first pair), and the pair is listed in `fallbacks`.
//! - **refined**: the whole system on each pair (as `eval motion` runs it: stereo or
//!   ground-truth depth, PoseNet, ResFlowNet); the static pixels are those with
//!   ‖F^res(p)‖ ≤ `--static-residual-px` (the pixels the residual flow does not claim as
//!   moving); the pose is re-estimated from matches at static pixels only — LK tracks seeded
//!   with the system's total flow (default), the total flow itself, or the ground-truth flow.
//!   A failed fit falls back to PoseNet's pose. With the LK matches the refit does not reuse
//!   PoseNet's pose, only the region it and ResFlowNet mark static; with `--matches flow`
//!   the static pixels' total flow is (nearly) PoseNet's rigid flow, so the refit mostly
//!   returns PoseNet's pose corrected by the depth at t+1 — the LK default is the informative
//!   variant.
//!
//! Without `--run` (only `stereo-pnp --gt-depth` with `lk` or `gt-flow` matches) everything
//! runs at the data's resolution; with a run, at the run's network size (inputs resized as
//! for the networks, ground-truth disparity and flow by nearest neighbour with their values
//! rescaled).

use std::path::Path;

use nalgebra::Isometry3;
use serde::Serialize;

use super::input::{images_tensor, to_network_size};
use super::odometry::{OdomMatches, OdomMethod, OdomOptions};
use super::pair::{PairOutputs, depth_source_note, inference_settings, run_pair};
use super::{PipelineError, Result, failed};
use crate::data::image::{ImageF32, nearest_index};
use crate::data::kitti::{
    Calib, CxRule, DispMap, FlowMap, OdometrySequence, StereoQuad, read_disp_png, read_flow_png,
};
use crate::eval::odometry::{
    LkPyramid, MatchSource, PnpFrame, StereoPnpConfig, estimate_stereo_motion, gray_from_rgb,
};
use crate::geometry::{DirectAlignConfig, pose_vec_to_isometry};
use crate::models::system::ResidualFlowSystem;
use crate::train::TrainConfig;

/// One frame pair's fit.
#[derive(Clone, Debug, Serialize)]
pub struct PnpPairStats {
    /// Pair index k (frames k → k+1).
    pub pair: usize,
    /// Pixel matches (LK tracks passing the forward–backward check, or flow samples).
    pub matches: usize,
    /// Matches with depth at both ends.
    pub correspondences: usize,
    /// Inliers of the final motion.
    pub inliers: usize,
    /// Reprojection RMSE over the inliers, pixels.
    pub rmse_px: f64,
    /// Final inlier threshold, pixels.
    pub threshold_px: f64,
    /// Pixels allowed as matches (`refined`: the static pixels); `None` = all.
    pub allowed_pixels: Option<usize>,
}

/// A pair whose fit failed, and what was used instead.
#[derive(Clone, Debug, Serialize)]
pub struct PnpFallback {
    /// Pair index k.
    pub pair: usize,
    /// Why the fit failed.
    pub reason: String,
    /// What the pair's motion is instead.
    pub used: String,
}

/// What `eval odom` reports about the stereo-PnP fits of a sequence.
#[derive(Clone, Debug, Serialize)]
pub struct PnpSummary {
    /// `stereo-pnp` or `refined`.
    pub method: OdomMethod,
    /// Where the matches came from.
    pub matches: OdomMatches,
    /// Where the depth came from.
    pub depth_source: String,
    /// Frame pairs.
    pub pairs: usize,
    /// Pairs whose fit succeeded.
    pub fitted: usize,
    /// Mean over fitted pairs of the matches, correspondences, inliers and RMSE (px).
    pub mean_matches: f64,
    /// See `mean_matches`.
    pub mean_correspondences: f64,
    /// See `mean_matches`.
    pub mean_inliers: f64,
    /// See `mean_matches`.
    pub mean_rmse_px: f64,
    /// Pairs that fell back.
    pub fallbacks: Vec<PnpFallback>,
    /// Every fitted pair.
    pub per_pair: Vec<PnpPairStats>,
    /// The settings (LK, features, RANSAC, depth range).
    pub config: StereoPnpConfig,
    /// `refined`: the static-pixel threshold on ‖F^res‖, pixels.
    pub static_residual_px: Option<f64>,
}

/// The network (when a run is given) and the size everything runs at.
pub struct Networks<'a> {
    /// The run's configuration.
    pub cfg: &'a TrainConfig,
    /// Its networks.
    pub sys: &'a mut ResidualFlowSystem,
}

/// Depth in metres at `w × h` from a KITTI disparity map of the data's size (nearest
/// neighbour, disparity rescaled by `w / W`); 0 (no depth) where the disparity is invalid.
fn gt_depth_plain(d: &DispMap, calib: &Calib, w: usize, h: usize) -> Vec<f32> {
    let sx = w as f64 / d.width as f64;
    let (xs, ys) = (nearest_index(d.width, w), nearest_index(d.height, h));
    let mut v = vec![0.0f32; w * h];
    for (y, &sy) in ys.iter().enumerate() {
        for (x, &sxi) in xs.iter().enumerate() {
            let i = sy * d.width + sxi;
            if d.valid[i] && d.disp[i] > 0.0 {
                v[y * w + x] = (calib.fx * calib.baseline / (f64::from(d.disp[i]) * sx)) as f32;
            }
        }
    }
    v
}

/// A KITTI flow map at `w × h` (nearest neighbour, u·w/W, v·h/H), as `(u, v, valid)`.
fn flow_plain(f: &FlowMap, w: usize, h: usize) -> (Vec<f32>, Vec<f32>, Vec<bool>) {
    let r = f.resize_nearest(w, h, false);
    (r.u, r.v, r.valid)
}

fn gt_file(seq: &OdometrySequence, folder: &str, k: usize) -> std::path::PathBuf {
    seq.dir.join(folder).join(format!("{}.png", seq.frames[k]))
}

fn read_gt_disp(seq: &OdometrySequence, k: usize) -> Result<DispMap> {
    let path = gt_file(seq, "disp_occ_0", k);
    if !path.is_file() {
        return Err(failed(format!(
            "{}: missing (--gt-depth needs the per-frame ground-truth disparity that `resflow \
             synth` writes for its sequences)",
            path.display()
        )));
    }
    read_disp_png(&path).map_err(PipelineError::from)
}

fn read_gt_flow(seq: &OdometrySequence, k: usize) -> Result<FlowMap> {
    let path = gt_file(seq, "flow_occ", k);
    if !path.is_file() {
        return Err(failed(format!(
            "{}: missing (--matches gt-flow needs the per-frame ground-truth flow that \
             `resflow synth` writes for its sequences)",
            path.display()
        )));
    }
    read_flow_png(&path).map_err(PipelineError::from)
}

/// Settings from the command line.
fn pnp_config(a: &OdomOptions) -> Result<StereoPnpConfig> {
    if !(a.inlier_px.is_finite() && a.inlier_px > 0.0) {
        return Err(PipelineError::Usage(format!(
            "--inlier-px {}: must be a positive number of pixels",
            a.inlier_px
        )));
    }
    let mut c = StereoPnpConfig::default();
    c.ransac.inlier_px = a.inlier_px;
    Ok(c)
}

struct Fits {
    cfg: StereoPnpConfig,
    stats: Vec<PnpPairStats>,
    fallbacks: Vec<PnpFallback>,
}

impl Fits {
    /// Runs the fit of pair `k`; `Err` carries the reason for the caller's fallback.
    fn fit(
        &mut self,
        k: usize,
        frame: &PnpFrame<'_>,
        source: MatchSource<'_>,
        mask: Option<&[bool]>,
    ) -> Result<Isometry3<f64>, String> {
        let mut cfg = self.cfg;
        cfg.ransac.seed = self.cfg.ransac.seed.wrapping_add(k as u64);
        match estimate_stereo_motion(frame, source, mask, &cfg) {
            Ok(e) => {
                self.stats.push(PnpPairStats {
                    pair: k,
                    matches: e.matches,
                    correspondences: e.fit.correspondences,
                    inliers: e.fit.inliers,
                    rmse_px: e.fit.rmse_px,
                    threshold_px: e.fit.inlier_threshold_px,
                    allowed_pixels: mask.map(|m| m.iter().filter(|b| **b).count()),
                });
                Ok(e.motion)
            }
            Err(e) => Err(e.to_string()),
        }
    }

    fn summary(
        self,
        method: OdomMethod,
        matches: OdomMatches,
        depth_source: String,
        pairs: usize,
        static_residual_px: Option<f64>,
    ) -> PnpSummary {
        let n = self.stats.len().max(1) as f64;
        let mean = |f: &dyn Fn(&PnpPairStats) -> f64| self.stats.iter().map(f).sum::<f64>() / n;
        PnpSummary {
            method,
            matches,
            depth_source,
            pairs,
            fitted: self.stats.len(),
            mean_matches: mean(&|s| s.matches as f64),
            mean_correspondences: mean(&|s| s.correspondences as f64),
            mean_inliers: mean(&|s| s.inliers as f64),
            mean_rmse_px: mean(&|s| s.rmse_px),
            fallbacks: self.fallbacks,
            per_pair: self.stats,
            config: self.cfg,
            static_residual_px,
        }
    }
}

/// A frame at the working size: its left image, pyramid and depth.
struct FrameData {
    pyramid: LkPyramid,
    depth: Vec<f32>,
}

/// `eval odom --method stereo-pnp|refined`: the relative motions `[R|T]_{k,k+1}` of every
/// pair of `seq` and the summary of the fits. `nets` is `None` only for stereo-pnp with
/// ground-truth depth and LK or ground-truth-flow matches; `size` is the working size.
pub fn pnp_sequence_motion(
    a: &OdomOptions,
    seq: &OdometrySequence,
    mut nets: Option<Networks<'_>>,
    (w, h): (usize, usize),
) -> Result<(Vec<Isometry3<f64>>, PnpSummary)> {
    let mut fits = Fits {
        cfg: pnp_config(a)?,
        stats: Vec::new(),
        fallbacks: Vec::new(),
    };
    let load = |path: &Path| -> Result<ImageF32> { Ok(ImageF32::load_png(path)?) };
    let (w0, h0) = {
        let img = load(&seq.left_path(0))?;
        (img.width, img.height)
    };
    let calib = seq
        .calib
        .scaled(w as f64 / w0 as f64, h as f64 / h0 as f64, CxRule::Exact);
    let k_mat = calib.k();
    let pairs = seq.frames.len() - 1;
    let mut rel = Vec::with_capacity(pairs);
    let levels = fits.cfg.lk.levels;
    let depth_source;
    match a.method {
        OdomMethod::StereoPnp if a.matches != OdomMatches::Flow => {
            depth_source = match (&nets, a.gt_depth) {
                (_, true) => "ground truth (disp_occ_0)".to_string(),
                (Some(n), false) => depth_source_note(n.cfg),
                (None, false) => {
                    return Err(PipelineError::Usage("network depth needs --run".into()));
                }
            };
            let mut frame_data = |k: usize| -> Result<FrameData> {
                let left = to_network_size(&load(&seq.left_path(k))?, w, h);
                let depth = if a.gt_depth {
                    gt_depth_plain(&read_gt_disp(seq, k)?, &calib, w, h)
                } else {
                    let n = nets.as_mut().expect("a run for network depth");
                    let right = to_network_size(&load(&seq.right_path(k))?, w, h);
                    let (_, z) = n.sys.stereo_depth(
                        &images_tensor(&[&left]),
                        &images_tensor(&[&right]),
                        &[calib.fx * calib.baseline],
                    );
                    z.data()[..w * h].to_vec()
                };
                Ok(FrameData {
                    pyramid: LkPyramid::new(&gray_from_rgb(&left), w, h, levels),
                    depth,
                })
            };
            let mut prev = frame_data(0)?;
            for k in 0..pairs {
                let next = frame_data(k + 1)?;
                let frame = PnpFrame {
                    width: w,
                    height: h,
                    intrinsics: k_mat,
                    depth_t: &prev.depth,
                    depth_t1: &next.depth,
                };
                let gt_flow = match a.matches {
                    OdomMatches::GtFlow => Some(flow_plain(&read_gt_flow(seq, k)?, w, h)),
                    _ => None,
                };
                let source = match &gt_flow {
                    Some((u, v, valid)) => MatchSource::Flow {
                        u,
                        v,
                        valid: Some(valid),
                    },
                    None => MatchSource::Lk {
                        prev: &prev.pyramid,
                        next: &next.pyramid,
                        initial_flow: None,
                    },
                };
                let m = match fits.fit(k, &frame, source, None) {
                    Ok(m) => m,
                    Err(reason) => {
                        let last = rel.last().copied();
                        fits.fallbacks.push(PnpFallback {
                            pair: k,
                            reason,
                            used: if last.is_some() {
                                "the previous pair's motion".into()
                            } else {
                                "identity".into()
                            },
                        });
                        last.unwrap_or_else(Isometry3::identity)
                    }
                };
                rel.push(m);
                prev = next;
            }
        }
        method => {
            // The whole system on each pair (refined; or stereo-pnp with the system's flow).
            let n = nets
                .as_mut()
                .ok_or_else(|| PipelineError::Usage("this method needs --run".into()))?;
            depth_source = if a.gt_depth {
                "ground truth (disp_occ_0)".to_string()
            } else {
                depth_source_note(n.cfg)
            };
            let settings = inference_settings(n.cfg);
            if method == OdomMethod::Direct {
                let run_default = match n.cfg.pose_refine_iterations {
                    0 => 5,
                    i => i,
                };
                let iterations = a.refine_iterations.unwrap_or(run_default);
                let max_depth = a.refine_max_depth.unwrap_or(n.cfg.pose_refine_max_depth);
                n.sys.pose_refine = (iterations > 0).then_some(DirectAlignConfig {
                    levels: n.cfg.num_scales,
                    iterations,
                    max_depth: if max_depth > 0.0 {
                        max_depth
                    } else {
                        f64::INFINITY
                    },
                    ..Default::default()
                });
            } else {
                // the PnP methods start from PoseNet's own pose
                n.sys.pose_refine = None;
            }
            let mut next_img = load(&seq.left_path(0))?;
            let mut next_right = load(&seq.right_path(0))?;
            let mut next_disp = if a.gt_depth {
                Some(read_gt_disp(seq, 0)?)
            } else {
                None
            };
            for k in 0..pairs {
                let quad = StereoQuad {
                    left_t: next_img,
                    right_t: next_right,
                    left_t1: load(&seq.left_path(k + 1))?,
                    right_t1: load(&seq.right_path(k + 1))?,
                };
                let disp_t1 = if a.gt_depth {
                    Some(read_gt_disp(seq, k + 1)?)
                } else {
                    None
                };
                let gt_pair = next_disp.as_ref().zip(disp_t1.as_ref());
                let out: PairOutputs =
                    run_pair(n.sys, &quad, &seq.calib, (w, h), &settings, gt_pair)?;
                if method == OdomMethod::Direct {
                    rel.push(pose_vec_to_isometry(&out.pose_vec));
                    next_img = quad.left_t1;
                    next_right = quad.right_t1;
                    next_disp = disp_t1;
                    continue;
                }
                let frame = PnpFrame {
                    width: w,
                    height: h,
                    intrinsics: out.calib.k(),
                    depth_t: &out.depth_t,
                    depth_t1: &out.depth_t1,
                };
                let mask: Option<Vec<bool>> = (method == OdomMethod::Refined).then(|| {
                    out.residual[0]
                        .iter()
                        .zip(&out.residual[1])
                        .map(|(u, v)| f64::from(u.hypot(*v)) <= a.static_residual_px)
                        .collect()
                });
                let gt_flow = match a.matches {
                    OdomMatches::GtFlow => Some(flow_plain(&read_gt_flow(seq, k)?, w, h)),
                    _ => None,
                };
                let (pyr_t, pyr_t1);
                let source = match a.matches {
                    OdomMatches::Lk => {
                        pyr_t = LkPyramid::new(
                            &gray_from_rgb(&to_network_size(&quad.left_t, w, h)),
                            w,
                            h,
                            levels,
                        );
                        pyr_t1 = LkPyramid::new(
                            &gray_from_rgb(&to_network_size(&quad.left_t1, w, h)),
                            w,
                            h,
                            levels,
                        );
                        MatchSource::Lk {
                            prev: &pyr_t,
                            next: &pyr_t1,
                            initial_flow: Some((&out.total[0], &out.total[1])),
                        }
                    }
                    OdomMatches::Flow => MatchSource::Flow {
                        u: &out.total[0],
                        v: &out.total[1],
                        valid: None,
                    },
                    OdomMatches::GtFlow => {
                        let (u, v, valid) = gt_flow.as_ref().expect("read above");
                        MatchSource::Flow {
                            u,
                            v,
                            valid: Some(valid),
                        }
                    }
                };
                let posenet = pose_vec_to_isometry(&out.pose_vec);
                let m = match fits.fit(k, &frame, source, mask.as_deref()) {
                    Ok(m) => m,
                    Err(reason) => {
                        let last = rel.last().copied();
                        let (used, m) = if method == OdomMethod::Refined {
                            ("PoseNet's pose".to_string(), posenet)
                        } else if let Some(l) = last {
                            ("the previous pair's motion".to_string(), l)
                        } else {
                            ("identity".to_string(), Isometry3::identity())
                        };
                        fits.fallbacks.push(PnpFallback {
                            pair: k,
                            reason,
                            used,
                        });
                        m
                    }
                };
                rel.push(m);
                next_img = quad.left_t1;
                next_right = quad.right_t1;
                next_disp = disp_t1;
            }
        }
    }
    let static_px = (a.method == OdomMethod::Refined).then_some(a.static_residual_px);
    Ok((
        rel,
        fits.summary(a.method, a.matches, depth_source, pairs, static_px),
    ))
}
