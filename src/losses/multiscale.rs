//! The multi-scale, bidirectional training objective of Eq. 8 (SPEC §7), and the
//! 12-channel ResFlowNet input assembly (SPEC §5).
//!
//! Both directions count: `fwd` is `t → t+1` (depth `D_t`, pose `[R|T]`), `bwd` is
//! `t+1 → t` (depth `D_{t+1}`, the inverse pose). Residual flows come from ResFlowNet run on
//! `[fwd; bwd]` in one batch: rows `[0, N)` forward, `[N, 2N)` backward.

use super::photometric::{Photometric, PhotometricFn, masked_mean};
use super::smoothness::{DepthAwareSmoothness, SmoothnessFn};
use super::sparsity::{residual_sparsity, unobserved_residual};
use super::warping::{total_flow, warp_error};
use crate::geometry::{
    CostVolumeConfig, ForwardBackward, MaskConfig, Padding, RigidTransform, WARP_PADDING, Z_MIN,
    forward_backward_check, local_cost_volume, pyramid, rigid_flow_from_transform,
    scale_intrinsics, validity_mask,
};
use crate::tensor::{Element, Tensor, no_grad};

/// The weights `Λ = {λ_rig, λ_tot, λ_das}` of Eq. 8.
#[derive(Clone, Copy, Debug, PartialEq, serde::Serialize, serde::Deserialize)]
pub struct Lambda {
    /// `λ_rig`, weight of the rigid warping loss.
    pub rig: f64,
    /// `λ_tot`, weight of the total warping loss.
    pub tot: f64,
    /// `λ_das`, weight of the depth-aware smoothness.
    pub das: f64,
}

impl Lambda {
    /// Phase 1 (PoseNet alone): `Λ1 = {0.2, 0, 0}`.
    pub const PHASE1: Lambda = Lambda {
        rig: 0.2,
        tot: 0.0,
        das: 0.0,
    };
    /// Phase 2 (ResFlowNet, PoseNet frozen): `Λ2 = {0, 1.0, 0.2}`.
    pub const PHASE2: Lambda = Lambda {
        rig: 0.0,
        tot: 1.0,
        das: 0.2,
    };
    /// Phase 3 (both): `Λ3 = {0.1, 1.0, 0.2}`.
    pub const PHASE3: Lambda = Lambda {
        rig: 0.1,
        tot: 1.0,
        das: 0.2,
    };
}

/// Which validity mask the total warping loss uses.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum TotalMask {
    /// `M^rig`, the forward–backward test of the rigid flows (phase 2).
    Rigid,
    /// `M^tot`, the test of the total flows (phase 3: "we replace M^rig with M^tot").
    Total,
    /// Only the out-of-image test of the total flow (no forward–backward test): every pixel
    /// whose total flow stays inside the image counts, including the strip a moving object
    /// uncovers, which `M^rig` rejects. (choice, for phase 2)
    InImage,
}

/// Where the unobserved-residual prior (`residual_unobserved_prior`) pulls the residual to 0.
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum UnobservedMask {
    /// `1 − M`, `M` the mask `L_tot` uses: every pixel the total warping loss does not see,
    /// which with `M^rig` includes a fast-moving object's own pixels (their rigid flow fails the
    /// forward–backward test). The default.
    #[default]
    Loss,
    /// Only the pixels whose *rigid* flow leaves the image (`1 − inside(F^rig)`): the part of the
    /// background that no frame shows, and nothing a moving object covers.
    OutOfView,
}

/// Settings of the multi-scale objective. Defaults are the phase-3 settings of the SPEC.
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct LossConfig {
    /// The weights of Eq. 8.
    pub lambda: Lambda,
    /// Mask of `L_tot`.
    pub total_mask: TotalMask,
    /// Number of scales (4: 1, 1/2, 1/4, 1/8).
    pub num_scales: usize,
    /// Forward–backward test thresholds.
    pub mask: MaskConfig,
    /// Out-of-image rule of the warps in the losses (zeros).
    pub padding: Padding,
    /// Projection depth clamp of the rigid flows ([`Z_MIN`]).
    pub z_min: f64,
    /// Divide `L_das` at scale `s` by `2^s` (SPEC §6 choice, GeoNet).
    pub smoothness_scale_decay: bool,
    /// Append to ResFlowNet's 12 input channels the local cost volume of `I_a` against
    /// `Î^rig_a` ([`local_cost_volume`]; `(2r+1)²` more channels, constant) — the matching
    /// evidence for the residual displacement. `None`: the paper's 12 channels.
    pub input_cost_volume: Option<CostVolumeConfig>,
    /// Weight `λ_sp` of the residual flow's sparsity prior ([`residual_sparsity`], added at
    /// every scale, both directions). 0 = the paper's objective. (choice)
    pub residual_sparsity: f64,
    /// Weight `λ_uo` of the zero prior on the residual flow where `L_tot`'s mask is 0
    /// ([`unobserved_residual`], every scale, both directions). 0 = the paper's objective.
    /// (choice)
    pub residual_unobserved_prior: f64,
    /// Where that prior applies ([`UnobservedMask`]).
    pub residual_unobserved_mask: UnobservedMask,
    /// Weight of a second zero prior `mean (1 − max(M, 1 − inside(F^rig)))·|F^res|_ε`: on the
    /// pixels inside the view that `L_tot`'s mask `M` rejects (occluded, or failing the
    /// forward–backward test), which `OutOfView` leaves free. 0 = off. (choice)
    pub residual_occluded_prior: f64,
    /// Evaluate the residual flow's terms of every scale at full resolution (Monodepth2's
    /// "full-resolution multi-scale"): at scale `s > 0`, `L_tot` and the zero priors warp the
    /// full-resolution images with `F^rig_0 + up(R_s)·2^s` (bilinear, half-pixel centres),
    /// masked as at scale 0; `L_das` and `L_sp` stay on `R_s` at its own scale. At coarse
    /// scales the rigid warp of area-averaged images and depths is wrong near every depth edge
    /// even with the true depth and motion, and the residual learns to patch that static error
    /// instead of the moving objects. `false` = the paper's per-scale losses. (choice)
    pub residual_loss_full_resolution: bool,
}

impl LossConfig {
    /// Phase 1: `Λ1`, no residual flow (so `L_tot`, `L_das` are not computed).
    pub fn phase1() -> Self {
        LossConfig {
            lambda: Lambda::PHASE1,
            total_mask: TotalMask::Rigid,
            ..Self::phase3()
        }
    }
    /// Phase 2: `Λ2`, `L_tot` masked by `M^rig`.
    pub fn phase2() -> Self {
        LossConfig {
            lambda: Lambda::PHASE2,
            total_mask: TotalMask::Rigid,
            ..Self::phase3()
        }
    }
    /// Phase 3: `Λ3`, `L_tot` masked by `M^tot`.
    pub fn phase3() -> Self {
        LossConfig {
            lambda: Lambda::PHASE3,
            total_mask: TotalMask::Total,
            num_scales: 4,
            mask: MaskConfig::default(),
            padding: WARP_PADDING,
            z_min: Z_MIN,
            smoothness_scale_decay: true,
            input_cost_volume: None,
            residual_sparsity: 0.0,
            residual_unobserved_prior: 0.0,
            residual_unobserved_mask: UnobservedMask::Loss,
            residual_occluded_prior: 0.0,
            residual_loss_full_resolution: false,
        }
    }
    /// The settings of training phase `1`, `2` or `3`.
    pub fn phase(p: u8) -> Self {
        match p {
            1 => Self::phase1(),
            2 => Self::phase2(),
            3 => Self::phase3(),
            _ => panic!("LossConfig::phase: there are phases 1, 2 and 3, not {p}"),
        }
    }
}

impl Default for LossConfig {
    fn default() -> Self {
        Self::phase3()
    }
}

/// One training pair at full resolution.
#[derive(Clone, Copy, Debug)]
pub struct FramePair<'a, T: Element> {
    /// `I_t`, `(N,3,H,W)`.
    pub tgt: &'a Tensor<T>,
    /// `I_{t+1}`, `(N,3,H,W)`.
    pub src: &'a Tensor<T>,
    /// `D_t`, `(N,1,H,W)` metres.
    pub depth_t: &'a Tensor<T>,
    /// `D_{t+1}`, `(N,1,H,W)` metres.
    pub depth_s: &'a Tensor<T>,
    /// `[R|T]_{t,t+1}` as pose vectors `(N,6)` (PoseNet's output).
    pub pose: &'a Tensor<T>,
    /// `K`, `(N,3,3)` (or `(1,3,3)` for the whole batch) at full resolution.
    pub k: &'a Tensor<T>,
}

impl<T: Element> FramePair<'_, T> {
    fn batch(&self) -> usize {
        self.tgt.shape()[0]
    }
}

/// The scale-0 rigid stage: rigid flows, warps, errors, and the ResFlowNet input.
#[derive(Clone, Debug)]
pub struct RigidStage<T: Element> {
    /// ResFlowNet's input `(2N,12,H,W)`: rows `[0,N)` are
    /// `[I_t, I_{t+1}, Î^rig_t, F^rig_{t,t+1}, E^rig_t]`, rows `[N,2N)` the same for the
    /// reversed pair (detached if the stage was built with `detach_input`).
    pub input: Tensor<T>,
    /// `F^rig_{t,t+1}`, `(N,2,H,W)`.
    pub fwd_flow: Tensor<T>,
    /// `F^rig_{t+1,t}`, `(N,2,H,W)`.
    pub bwd_flow: Tensor<T>,
    /// `Î^rig_t(p) = I_{t+1}(p + F^rig_{t,t+1}(p))`, `(N,3,H,W)`.
    pub fwd_warped: Tensor<T>,
    /// `Î^rig_{t+1}(p) = I_t(p + F^rig_{t+1,t}(p))`, `(N,3,H,W)`.
    pub bwd_warped: Tensor<T>,
    /// `E^rig_t = photometric(I_t, Î^rig_t)`, `(N,1,H,W)`.
    pub fwd_error: Tensor<T>,
    /// `E^rig_{t+1} = photometric(I_{t+1}, Î^rig_{t+1})`, `(N,1,H,W)`.
    pub bwd_error: Tensor<T>,
}

/// The 12-channel ResFlowNet input (SPEC §5; the reference's `rigid_stage`): per direction
/// `[I_a (3), I_b (3), Î^rig_a (3), F^rig_{a,b} (2), E^rig_a (1)]`, forward rows `(a,b) =
/// (t, t+1)` then backward rows `(t+1, t)`, stacked on the batch axis → `(2N,12,H,W)`.
/// With `detach_input` the input tensor is cut from the graph (PoseNet then gets gradient only
/// through the losses); the other fields of the stage keep their gradient either way, so pass
/// the stage to [`multi_scale_loss`] to reuse its scale-0 flows and errors.
pub fn resflownet_input<T: Element, P: PhotometricFn<T> + ?Sized>(
    pair: &FramePair<'_, T>,
    photometric: &P,
    cfg: &LossConfig,
    detach_input: bool,
) -> RigidStage<T> {
    let fwd_tr = RigidTransform::from_pose_vec(pair.pose);
    let bwd_tr = fwd_tr.inverse();
    let fwd_flow = rigid_flow_from_transform(pair.depth_t, &fwd_tr, pair.k, cfg.z_min);
    let bwd_flow = rigid_flow_from_transform(pair.depth_s, &bwd_tr, pair.k, cfg.z_min);
    let (fwd_warped, fwd_error) =
        warp_error(pair.tgt, pair.src, &fwd_flow, photometric, cfg.padding);
    let (bwd_warped, bwd_error) =
        warp_error(pair.src, pair.tgt, &bwd_flow, photometric, cfg.padding);
    let (xf, xb) = match &cfg.input_cost_volume {
        None => (
            Tensor::cat(&[pair.tgt, pair.src, &fwd_warped, &fwd_flow, &fwd_error], 1),
            Tensor::cat(&[pair.src, pair.tgt, &bwd_warped, &bwd_flow, &bwd_error], 1),
        ),
        Some(cv) => {
            let cf = local_cost_volume(pair.tgt, &fwd_warped, cv);
            let cb = local_cost_volume(pair.src, &bwd_warped, cv);
            (
                Tensor::cat(
                    &[pair.tgt, pair.src, &fwd_warped, &fwd_flow, &fwd_error, &cf],
                    1,
                ),
                Tensor::cat(
                    &[pair.src, pair.tgt, &bwd_warped, &bwd_flow, &bwd_error, &cb],
                    1,
                ),
            )
        }
    };
    let input = Tensor::cat(&[&xf, &xb], 0);
    RigidStage {
        input: if detach_input { input.detach() } else { input },
        fwd_flow,
        bwd_flow,
        fwd_warped,
        bwd_warped,
        fwd_error,
        bwd_error,
    }
}

/// Everything computed at one scale (terms are scalars; the mask and flow maps are for
/// logging and tests).
#[derive(Clone, Debug)]
pub struct ScaleTerms<T: Element> {
    /// The scale index `s` (resolution `1/2^s`).
    pub scale: usize,
    /// `L_rig` at this scale, averaged over both directions.
    pub rig: Tensor<T>,
    /// `L_tot` at this scale (both directions), if residual flows were given.
    pub tot: Option<Tensor<T>>,
    /// `L_das` at this scale (both directions) including the `1/2^s` weight, if residual
    /// flows were given.
    pub das: Option<Tensor<T>>,
    /// The sparsity prior `L_sp` at this scale (both directions, unweighted), if residual
    /// flows were given and its weight is not 0.
    pub sp: Option<Tensor<T>>,
    /// The zero prior where `L_tot`'s mask is 0, `L_uo` at this scale (both directions,
    /// unweighted), if residual flows were given and its weight is not 0.
    pub uo: Option<Tensor<T>>,
    /// The zero prior on the pixels inside the view that `L_tot`'s mask rejects, `L_occ` at
    /// this scale (both directions, unweighted), if its weight is not 0.
    pub occ: Option<Tensor<T>>,
    /// `F^rig_{t,t+1}` at this scale, `(N,2,H_s,W_s)`.
    pub fwd_rigid_flow: Tensor<T>,
    /// `F^rig_{t+1,t}` at this scale.
    pub bwd_rigid_flow: Tensor<T>,
    /// `M^rig` of the forward flow, `(N,1,H_s,W_s)`.
    pub mask_rig_fwd: Tensor<T>,
    /// `M^rig` of the backward flow.
    pub mask_rig_bwd: Tensor<T>,
    /// `M^tot` of the forward flow (computed when `L_tot` uses it).
    pub mask_tot_fwd: Option<Tensor<T>>,
    /// `M^tot` of the backward flow.
    pub mask_tot_bwd: Option<Tensor<T>>,
    /// The photometric error maps of the total warp `(E(I_t, I_{t+1}∘F^tot_f),
    /// E(I_{t+1}, I_t∘F^tot_b))`, each `(N,1,H_s,W_s)`, and the masks `L_tot` used (if
    /// residual flows were given): `L_tot = ½(masked_mean(e_f, m_f) + masked_mean(e_b, m_b))`.
    pub tot_maps: Option<[(Tensor<T>, Tensor<T>); 2]>,
}

/// The objective and its parts.
#[derive(Clone, Debug)]
pub struct MultiScaleLoss<T: Element> {
    /// `L = Σ_s λ_rig·L_rig,s + λ_tot·L_tot,s + λ_das·L_das,s` (scalar).
    pub loss: Tensor<T>,
    /// Per-scale terms, scale 0 first.
    pub scales: Vec<ScaleTerms<T>>,
}

impl<T: Element> MultiScaleLoss<T> {
    /// `("rig0", v), ("tot0", v), ("das0", v), …, ("loss", v)` for logging.
    pub fn values(&self) -> Vec<(String, f64)> {
        let mut out = Vec::new();
        for t in &self.scales {
            out.push((format!("rig{}", t.scale), t.rig.item().as_f64()));
            if let Some(v) = &t.tot {
                out.push((format!("tot{}", t.scale), v.item().as_f64()));
            }
            if let Some(v) = &t.das {
                out.push((format!("das{}", t.scale), v.item().as_f64()));
            }
            if let Some(v) = &t.sp {
                out.push((format!("sp{}", t.scale), v.item().as_f64()));
            }
            if let Some(v) = &t.uo {
                out.push((format!("uo{}", t.scale), v.item().as_f64()));
            }
            if let Some(v) = &t.occ {
                out.push((format!("occ{}", t.scale), v.item().as_f64()));
            }
        }
        out.push(("loss".to_string(), self.loss.item().as_f64()));
        out
    }
}

/// The average of the two directions, `(a + b)/2`.
fn both<T: Element>(a: Tensor<T>, b: Tensor<T>) -> Tensor<T> {
    a.add(&b) * 0.5
}

/// Runs `f` without recording when the term's weight is zero (it is then only logged).
fn weighted<R>(lambda: f64, f: impl FnOnce() -> R) -> R {
    if lambda == 0.0 { no_grad(f) } else { f() }
}

/// The multi-scale objective (Eq. 8, SPEC §4–7; the reference's `phase3_loss` for any phase).
///
/// Per scale `s < cfg.num_scales`: images and depths area-averaged by `2^s`
/// ([`pyramid`](fn@crate::geometry::pyramid)), `K_s = K/2^s`, rigid flows recomputed at that scale (scale 0 reuses
/// `rigid0` if given), and with `R_f`, `R_b` the residual flows of that scale
/// (`residual_flows[s]`, `(2N,2,H/2^s,W/2^s)`, forward rows first):
/// - `M^rig_f = validity_mask(F^rig_f, F^rig_b)`, `M^rig_b = validity_mask(F^rig_b, F^rig_f)`;
/// - `L_rig = ½(masked_mean(E(I_t, I_{t+1}∘F^rig_f), M^rig_f) + the same backward)`;
/// - `F^tot = F^rig + R` ([`total_flow`]); `M^tot` like `M^rig` on the total flows;
/// - `L_tot = ½(masked_mean(E(I_t, I_{t+1}∘F^tot_f), M_f) + backward)` with `M = M^rig` or
///   `M^tot` (`cfg.total_mask`);
/// - `L_das = ½(S(R_f, D_t, I_t) + S(R_b, D_{t+1}, I_{t+1})) / 2^s`;
///
/// - `L_sp = ½(residual_sparsity(R_f) + residual_sparsity(R_b))` (0 in the paper);
///
/// and `L = Σ_s λ_rig·L_rig + λ_tot·L_tot + λ_das·L_das + λ_sp·L_sp`. `E` is `photometric` (Eq. 3 with
/// [`Photometric`]) and `S` is `smoothness` (Eq. 7 with [`DepthAwareSmoothness`]).
/// Without residual flows (phase 1) only `L_rig` is computed (and `λ_tot`, `λ_das` must be 0).
/// Terms whose weight is 0 are computed for logging without recording gradient.
pub fn multi_scale_loss<T, P, S>(
    pair: &FramePair<'_, T>,
    residual_flows: Option<&[Tensor<T>]>,
    rigid0: Option<&RigidStage<T>>,
    cfg: &LossConfig,
    photometric: &P,
    smoothness: &S,
) -> MultiScaleLoss<T>
where
    T: Element,
    P: PhotometricFn<T> + ?Sized,
    S: SmoothnessFn<T> + ?Sized,
{
    let n = pair.batch();
    let lam = cfg.lambda;
    if let Some(res) = residual_flows {
        assert!(
            res.len() >= cfg.num_scales,
            "multi_scale_loss: {} residual flows for {} scales",
            res.len(),
            cfg.num_scales
        );
    } else {
        assert!(
            lam.tot == 0.0 && lam.das == 0.0,
            "multi_scale_loss: λ_tot = {} and λ_das = {} need residual flows",
            lam.tot,
            lam.das
        );
    }
    let tp = pyramid(pair.tgt, cfg.num_scales);
    let sp = pyramid(pair.src, cfg.num_scales);
    let dtp = pyramid(pair.depth_t, cfg.num_scales);
    let dsp = pyramid(pair.depth_s, cfg.num_scales);
    let fwd_tr = RigidTransform::from_pose_vec(pair.pose);
    let bwd_tr = fwd_tr.inverse();

    let mut total: Option<Tensor<T>> = None;
    let mut add = |lambda: f64, term: &Tensor<T>| {
        if lambda != 0.0 {
            let t = term * lambda;
            total = Some(match total.take() {
                None => t,
                Some(acc) => acc.add(&t),
            });
        }
    };
    let mut scales = Vec::with_capacity(cfg.num_scales);
    // (the sparsity term's `sp` below shadows the pyramid's name)
    let src_pyramid = &sp;
    // scale 0's rigid flows and forward–backward tests, for `residual_loss_full_resolution`
    let mut full_res: Option<(Tensor<T>, Tensor<T>, ForwardBackward<T>, ForwardBackward<T>)> = None;
    for s in 0..cfg.num_scales {
        let (tgt, src) = (&tp[s], &sp[s]);
        let (fr, br, fe, be) = match (s, rigid0) {
            (0, Some(r)) => (
                r.fwd_flow.clone(),
                r.bwd_flow.clone(),
                Some(r.fwd_error.clone()),
                Some(r.bwd_error.clone()),
            ),
            _ => {
                let ks = scale_intrinsics(pair.k, s);
                (
                    rigid_flow_from_transform(&dtp[s], &fwd_tr, &ks, cfg.z_min),
                    rigid_flow_from_transform(&dsp[s], &bwd_tr, &ks, cfg.z_min),
                    None,
                    None,
                )
            }
        };
        // one forward–backward test per direction: its mask is M^rig, its in-image map the
        // out-of-view prior's
        let fb_rig_fwd = forward_backward_check(&fr, &br, &cfg.mask);
        let fb_rig_bwd = forward_backward_check(&br, &fr, &cfg.mask);
        let (mask_rig_fwd, mask_rig_bwd) = (fb_rig_fwd.mask.clone(), fb_rig_bwd.mask.clone());
        let rig = weighted(lam.rig, || {
            let fe = fe.unwrap_or_else(|| warp_error(tgt, src, &fr, photometric, cfg.padding).1);
            let be = be.unwrap_or_else(|| warp_error(src, tgt, &br, photometric, cfg.padding).1);
            both(
                masked_mean(&fe, &mask_rig_fwd),
                masked_mean(&be, &mask_rig_bwd),
            )
        });
        add(lam.rig, &rig);

        let (mut tot, mut das, mut sp, mut uo, mut occ, mut mask_tot_fwd, mut mask_tot_bwd) =
            (None, None, None, None, None, None, None);
        let mut tot_maps = None;
        if s == 0 && cfg.residual_loss_full_resolution && residual_flows.is_some() {
            full_res = Some((
                fr.clone(),
                br.clone(),
                fb_rig_fwd.clone(),
                fb_rig_bwd.clone(),
            ));
        }
        if let Some(res) = residual_flows {
            let r = &res[s];
            let [h, w] = [tgt.shape()[2], tgt.shape()[3]];
            assert_eq!(
                r.shape(),
                &[2 * n, 2, h, w],
                "multi_scale_loss: residual flow of scale {s} must be (2N,2,H/2^s,W/2^s)"
            );
            let (rf_s, rb_s) = (r.narrow(0, 0, n), r.narrow(0, n, n));
            // the frame the residual's photometric terms and priors are evaluated in: this
            // scale's, or scale 0's with the residual upsampled
            let (tgt, src, fr, br, fb_rig_fwd, fb_rig_bwd, rf, rb) = match &full_res {
                Some((fr0, br0, fbf0, fbb0)) if s > 0 => {
                    let size = [tp[0].shape()[2], tp[0].shape()[3]];
                    let up = |x: &Tensor<T>| {
                        x.resize_bilinear(size, false)
                            .mul_scalar(2f64.powi(s as i32))
                    };
                    (
                        &tp[0],
                        &src_pyramid[0],
                        fr0,
                        br0,
                        fbf0,
                        fbb0,
                        up(&rf_s),
                        up(&rb_s),
                    )
                }
                _ => (
                    tgt,
                    src,
                    &fr,
                    &br,
                    &fb_rig_fwd,
                    &fb_rig_bwd,
                    rf_s.clone(),
                    rb_s.clone(),
                ),
            };
            let (mask_rig_fwd, mask_rig_bwd) = (&fb_rig_fwd.mask, &fb_rig_bwd.mask);
            let (ff, bf) = (total_flow(fr, &rf), total_flow(br, &rb));
            let (mf, mb) = match cfg.total_mask {
                TotalMask::Rigid => (mask_rig_fwd.clone(), mask_rig_bwd.clone()),
                TotalMask::Total => {
                    let mf = validity_mask(&ff, &bf, &cfg.mask);
                    let mb = validity_mask(&bf, &ff, &cfg.mask);
                    mask_tot_fwd = Some(mf.clone());
                    mask_tot_bwd = Some(mb.clone());
                    (mf, mb)
                }
                TotalMask::InImage => (
                    forward_backward_check(&ff, &bf, &cfg.mask).inside,
                    forward_backward_check(&bf, &ff, &cfg.mask).inside,
                ),
            };
            // the departures' priors are computed (and logged) only when they are on
            let luo = cfg.residual_unobserved_prior;
            if luo != 0.0 {
                let u = match cfg.residual_unobserved_mask {
                    UnobservedMask::Loss => {
                        both(unobserved_residual(&rf, &mf), unobserved_residual(&rb, &mb))
                    }
                    UnobservedMask::OutOfView => both(
                        unobserved_residual(&rf, &fb_rig_fwd.inside),
                        unobserved_residual(&rb, &fb_rig_bwd.inside),
                    ),
                };
                add(luo, &u);
                uo = Some(u);
            }
            let loc = cfg.residual_occluded_prior;
            if loc != 0.0 {
                // seen, or out of view: M + (1 − inside) ∈ {0, 1} when M is 0 out of view;
                // clamped so that it stays a mask when M is not
                let covered = |m: &Tensor<T>, inside: &Tensor<T>| {
                    m.detach()
                        .add(&inside.detach().neg().add_scalar(1.0))
                        .clamp(0.0, 1.0)
                };
                let o = both(
                    unobserved_residual(&rf, &covered(&mf, &fb_rig_fwd.inside)),
                    unobserved_residual(&rb, &covered(&mb, &fb_rig_bwd.inside)),
                );
                add(loc, &o);
                occ = Some(o);
            }
            let (t, maps) = weighted(lam.tot, || {
                let ef = warp_error(tgt, src, &ff, photometric, cfg.padding).1;
                let eb = warp_error(src, tgt, &bf, photometric, cfg.padding).1;
                let t = both(masked_mean(&ef, &mf), masked_mean(&eb, &mb));
                (t, [(ef, mf), (eb, mb)])
            });
            add(lam.tot, &t);
            tot = Some(t);
            tot_maps = Some(maps);
            let decay = if cfg.smoothness_scale_decay {
                0.5f64.powi(s as i32)
            } else {
                1.0
            };
            let d = weighted(lam.das, || {
                both(
                    smoothness.smoothness(&rf_s, &dtp[s], &tp[s]),
                    smoothness.smoothness(&rb_s, &dsp[s], &src_pyramid[s]),
                ) * decay
            });
            add(lam.das, &d);
            das = Some(d);
            let lsp = cfg.residual_sparsity;
            if lsp != 0.0 {
                let p = both(residual_sparsity(&rf_s), residual_sparsity(&rb_s));
                add(lsp, &p);
                sp = Some(p);
            }
        }
        scales.push(ScaleTerms {
            scale: s,
            rig,
            tot,
            das,
            sp,
            uo,
            occ,
            fwd_rigid_flow: fr,
            bwd_rigid_flow: br,
            mask_rig_fwd,
            mask_rig_bwd,
            mask_tot_fwd,
            mask_tot_bwd,
            tot_maps,
        });
    }
    MultiScaleLoss {
        loss: total.unwrap_or_else(|| Tensor::scalar(T::zero())),
        scales,
    }
}

/// The phase-3 objective with the SPEC's defaults (the reference's `phase3_loss`):
/// [`multi_scale_loss`] with [`LossConfig::phase3`], [`Photometric::default`] (α = 0.7) and
/// [`DepthAwareSmoothness`]. `residual_flows`: 4 tensors `(2N,2,H/2^s,W/2^s)`.
pub fn phase3_loss<T: Element>(
    pair: &FramePair<'_, T>,
    residual_flows: &[Tensor<T>],
    rigid0: Option<&RigidStage<T>>,
) -> MultiScaleLoss<T> {
    multi_scale_loss(
        pair,
        Some(residual_flows),
        rigid0,
        &LossConfig::phase3(),
        &Photometric::default(),
        &DepthAwareSmoothness,
    )
}
