//! `resflow probe-loss`: does the objective prefer the right answer?
//!
//! Before tuning a training run, ask the loss itself. On generated pairs with exact ground
//! truth (depth at t and t+1, camera motion, flow in both directions, instance maps), the
//! probe evaluates every term of the phase-2 and phase-3 objectives (Eq. 8) with the
//! configuration's settings, per scale and per region (moving cars / static scene), at two
//! residual flows:
//!
//! - **zero**: `F^res = 0`, i.e. the rigid flow alone;
//! - **oracle**: `F^res = F_gt − F^rig` (the ground truth minus the rigid flow of the true
//!   depth and camera motion), at scale `s` area-averaged and divided by `2^s`.
//!
//! A loss that scores the oracle worse than zero cannot teach ResFlowNet the moving objects,
//! however long it trains. The probe also evaluates the phase-1 objective `L_rig` at the true
//! camera motion with its translation scaled by 0.8 … 1.2, which says whether the rigid loss
//! itself points PoseNet at the metric speed.
//!
//! Each term's per-region parts add up to the term: a photometric part is
//! `½ Σ_{x∈R} M(x)·E(x) / Σ_x M(x)` per direction (the masked mean of Eq. 5–6 restricted to
//! the region's pixels), a smoothness part `½ Σ_{x∈R} S(x) / |S|` per direction with the
//! scale's `1/2^s` weight.

use serde::Serialize;

use super::config::TrainConfig;
use super::guard::RunError;
use super::phases::{loss_config, photometric, smoothness};
use crate::data::kitti::pose::pose_to_vec;
use crate::data::synth::{SynthConfig, SynthPair, render_pair};
use crate::geometry::{DEFAULT_MAX_DEPTH, disparity_to_depth, pyramid};
use crate::losses::{FramePair, LossConfig, multi_scale_loss, resflownet_input};
use crate::nn::Module;
use crate::tensor::{Tensor, no_grad};

/// What to probe on.
#[derive(Clone, Debug)]
pub struct ProbeOptions {
    /// Number of generated pairs.
    pub pairs: usize,
    /// Seed of the generated pairs (use one no training run used).
    pub seed: u64,
    /// Generator settings other than size and seed (size comes from the configuration).
    pub synth: SynthConfig,
}

impl Default for ProbeOptions {
    fn default() -> Self {
        ProbeOptions {
            pairs: 8,
            seed: 9_000_001,
            synth: SynthConfig::default(),
        }
    }
}

/// One term of one scale of one phase's objective, split by region, at zero and oracle
/// residual flow. Values include the term's λ (they are what the objective adds).
#[derive(Clone, Debug, Default, Serialize)]
pub struct ProbeTerm {
    /// Phase (2 or 3).
    pub phase: u8,
    /// Scale index `s` (resolution `1/2^s`).
    pub scale: usize,
    /// `"tot"` (λ_tot·L_tot) or `"das"` (λ_das·L_das).
    pub term: String,
    /// Contribution of the moving cars' pixels at `F^res = 0`.
    pub moving_zero: f64,
    /// Contribution of the moving cars' pixels at the oracle residual.
    pub moving_oracle: f64,
    /// Contribution of the static pixels at `F^res = 0`.
    pub static_zero: f64,
    /// Contribution of the static pixels at the oracle residual.
    pub static_oracle: f64,
}

impl ProbeTerm {
    /// The whole term at zero residual.
    pub fn zero(&self) -> f64 {
        self.moving_zero + self.static_zero
    }
    /// The whole term at the oracle residual.
    pub fn oracle(&self) -> f64 {
        self.moving_oracle + self.static_oracle
    }
}

/// The verdict of one phase's objective.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ProbeVerdict {
    /// Phase (2 or 3).
    pub phase: u8,
    /// The objective `L` at `F^res = 0` (mean over pairs).
    pub loss_zero: f64,
    /// The objective at the oracle residual.
    pub loss_oracle: f64,
    /// Whether the objective prefers the oracle (`loss_oracle < loss_zero`).
    pub prefers_oracle: bool,
    /// Photometric gain of the oracle on the moving pixels, summed over scales
    /// (`λ_tot·L_tot` moving part at zero − at oracle).
    pub moving_photometric_gain: f64,
    /// Smoothness cost of the oracle, summed over scales and regions (`λ_das·L_das` at the
    /// oracle − at zero).
    pub smoothness_cost: f64,
}

/// `L_rig` (phase 1's objective without λ) at the true camera motion with its translation
/// scaled.
#[derive(Clone, Debug, Default, Serialize)]
pub struct PoseScaleProbe {
    /// The factors on the true translation.
    pub factors: Vec<f64>,
    /// `L_rig` at each factor (mean over pairs).
    pub loss: Vec<f64>,
}

/// The objective at the oracle residual scaled by α (`F^res = α·(F_gt − F^rig)`), per phase:
/// does its minimum along that ray lie at α = 1? A minimum at α < 1 means the objective
/// itself shrinks the moving objects' flow (smoothness and priors outweigh the photometric
/// gain of the last part of the displacement), and a network trained on it will under-estimate
/// their motion by about that factor.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ResidualScaleProbe {
    /// The factors α.
    pub factors: Vec<f64>,
    /// Per phase (2, 3): the objective at each factor (mean over pairs).
    pub loss: Vec<(u8, Vec<f64>)>,
}

/// Everything the probe measured.
#[derive(Clone, Debug, Default, Serialize)]
pub struct ProbeReport {
    /// Pairs probed.
    pub pairs: usize,
    /// Fraction of pixels on moving cars.
    pub moving_fraction: f64,
    /// Per phase, scale and term.
    pub terms: Vec<ProbeTerm>,
    /// Per phase.
    pub verdicts: Vec<ProbeVerdict>,
    /// Phase 1's `L_rig` against the translation's scale.
    pub pose_scale: PoseScaleProbe,
    /// Phases 2 and 3 along the oracle's ray (empty when a network replaces the oracle).
    pub residual_scale: ResidualScaleProbe,
    /// What the "oracle" columns hold: `"oracle"` (F_gt − F^rig) or `"network"` (a trained
    /// ResFlowNet's residual).
    pub compared: String,
}

/// The tensors of one generated pair, `N = 1`.
struct PairTensors {
    tgt: Tensor<f32>,
    src: Tensor<f32>,
    depth_t: Tensor<f32>,
    depth_s: Tensor<f32>,
    pose: Tensor<f32>,
    k: Tensor<f32>,
    /// `F_gt` forward `(1,2,H,W)`, backward, and their validity `(1,1,H,W)`.
    flow_gt: [(Tensor<f32>, Tensor<f32>); 2],
    /// 1 on moving cars at t (forward) and t+1 (backward), `(1,1,H,W)`.
    moving: [Tensor<f32>; 2],
}

fn pair_tensors(p: &SynthPair) -> PairTensors {
    let (w, h) = (p.width, p.height);
    let img = |d: &[f32]| Tensor::from_vec(d.to_vec(), &[1, 3, h, w]);
    let fb = p.calib.baseline * p.calib.fx;
    let depth = |v: &crate::data::kitti::DispMap| {
        let d: Vec<f32> = v
            .disp
            .iter()
            .zip(&v.valid)
            .map(|(d, ok)| if *ok { *d } else { 0.0 })
            .collect();
        disparity_to_depth(
            &Tensor::from_vec(d, &[1, 1, h, w]),
            &[fb],
            DEFAULT_MAX_DEPTH,
        )
    };
    let flow = |f: &crate::data::kitti::FlowMap| {
        let mut uv = f.u.clone();
        uv.extend_from_slice(&f.v);
        let valid: Vec<f32> = f.valid.iter().map(|v| f32::from(u8::from(*v))).collect();
        (
            Tensor::from_vec(uv, &[1, 2, h, w]),
            Tensor::from_vec(valid, &[1, 1, h, w]),
        )
    };
    let moving = |m: &crate::data::kitti::ObjMap| {
        let v: Vec<f32> = m
            .ids
            .iter()
            .map(|id| f32::from(u8::from(*id > 0)))
            .collect();
        Tensor::from_vec(v, &[1, 1, h, w])
    };
    let k = p.calib.k();
    let kv: Vec<f32> = (0..9).map(|i| k[(i / 3, i % 3)] as f32).collect();
    let pv = pose_to_vec(&p.pose_t_to_t1).map(|x| x as f32);
    PairTensors {
        tgt: img(&p.left[0].image.data),
        src: img(&p.left[1].image.data),
        depth_t: depth(&p.left[0].disp_occ),
        depth_s: depth(&p.left[1].disp_occ),
        pose: Tensor::from_vec(pv.to_vec(), &[1, 6]),
        k: Tensor::from_vec(kv, &[1, 3, 3]),
        flow_gt: [flow(&p.left[0].flow_occ), flow(&p.left[1].flow_occ)],
        moving: [moving(&p.left[0].obj_map), moving(&p.left[1].obj_map)],
    }
}

/// `Σ_x a(x)·b(x)` of two same-shape tensors.
fn dot(a: &Tensor<f32>, b: &Tensor<f32>) -> f64 {
    a.data()
        .iter()
        .zip(b.data())
        .map(|(x, y)| *x as f64 * *y as f64)
        .sum()
}

/// A 0/1 region map at scale `s`: 1 where any pixel of the `2^s × 2^s` block is 1.
fn region_at(m: &Tensor<f32>, s: usize) -> Tensor<f32> {
    let p = &pyramid(m, s + 1)[s];
    let v: Vec<f32> = p
        .data()
        .iter()
        .map(|x| f32::from(u8::from(*x > 0.0)))
        .collect();
    Tensor::from_vec(v, p.shape())
}

/// The region map cropped to a smoothness map's grid (`[x, y]` of order `k`).
fn crop_to(region: &Tensor<f32>, map: &Tensor<f32>, axis: usize, order: usize) -> Tensor<f32> {
    let n = map.shape()[axis];
    let offset = if order == 2 { 1 } else { 0 };
    region.narrow(axis, offset, n)
}

/// Runs the probe (see the module docs).
pub fn probe_loss(cfg: &TrainConfig, opts: &ProbeOptions) -> Result<ProbeReport, RunError> {
    probe_loss_against(cfg, opts, None)
}

/// [`probe_loss`] with the oracle column replaced by a trained ResFlowNet's residual (run in
/// eval mode on the stage input of the true depth and camera motion) when `network` is given:
/// where does the network's loss come from, and is it where the oracle's is?
pub fn probe_loss_against(
    cfg: &TrainConfig,
    opts: &ProbeOptions,
    mut network: Option<&mut crate::models::ResFlowNet<f32>>,
) -> Result<ProbeReport, RunError> {
    let scfg = SynthConfig {
        width: cfg.width,
        height: cfg.height,
        seed: opts.seed,
        ..opts.synth.clone()
    };
    let photo = photometric(cfg);
    let smooth = smoothness(cfg);
    let order = match cfg.smoothness_order {
        crate::losses::SmoothnessOrder::Second => 2,
        crate::losses::SmoothnessOrder::First => 1,
    };
    let factors = vec![0.8, 0.9, 1.0, 1.1, 1.2];
    let mut report = ProbeReport {
        compared: if network.is_some() {
            "network"
        } else {
            "oracle"
        }
        .into(),
        pairs: opts.pairs,
        pose_scale: PoseScaleProbe {
            factors: factors.clone(),
            loss: vec![0.0; factors.len()],
        },
        ..ProbeReport::default()
    };
    let phases = [2u8, 3u8];
    let alphas = vec![0.0, 0.25, 0.5, 0.75, 0.9, 1.0, 1.1, 1.25, 1.5];
    if network.is_none() {
        report.residual_scale = ResidualScaleProbe {
            factors: alphas.clone(),
            loss: phases
                .iter()
                .map(|&p| (p, vec![0.0; alphas.len()]))
                .collect(),
        };
    }
    let ns = cfg.num_scales;
    // accumulators [phase][scale][term]
    let mut acc = vec![vec![[ProbeTerm::default(), ProbeTerm::default()]; ns]; phases.len()];
    let mut totals = vec![(0.0f64, 0.0f64); phases.len()];
    let mut moving_px = 0.0;
    let mut all_px = 0.0;
    for i in 0..opts.pairs {
        let pair = render_pair(&scfg, i as u64).map_err(|e| RunError::Io(e.to_string()))?;
        let pt = pair_tensors(&pair);
        moving_px += pt.moving[0].data().iter().map(|v| *v as f64).sum::<f64>();
        all_px += pt.moving[0].numel() as f64;
        no_grad(|| {
            let fp = FramePair {
                tgt: &pt.tgt,
                src: &pt.src,
                depth_t: &pt.depth_t,
                depth_s: &pt.depth_s,
                pose: &pt.pose,
                k: &pt.k,
            };
            // the oracle residual at full resolution, zero where the ground truth is invalid
            let lc2 = loss_config(cfg, 2);
            let stage = resflownet_input(&fp, &photo, &lc2, true);
            let oracle0 = [
                pt.flow_gt[0].0.sub(&stage.fwd_flow).mul(&pt.flow_gt[0].1),
                pt.flow_gt[1].0.sub(&stage.bwd_flow).mul(&pt.flow_gt[1].1),
            ];
            let residuals = |oracle: bool| -> Vec<Tensor<f32>> {
                (0..ns)
                    .map(|s| {
                        let f = 0.5f64.powi(s as i32);
                        let dir = |r: &Tensor<f32>| {
                            let p = pyramid(r, s + 1).swap_remove(s).mul_scalar(f);
                            if oracle { p } else { Tensor::zeros(p.shape()) }
                        };
                        Tensor::cat(&[&dir(&oracle0[0]), &dir(&oracle0[1])], 0)
                    })
                    .collect()
            };
            let zero = residuals(false);
            let orc = match network.as_deref_mut() {
                Some(net) => {
                    net.set_training(false);
                    net.forward(&stage.input).into_iter().take(ns).collect()
                }
                None => residuals(true),
            };
            for (pi, &phase) in phases.iter().enumerate() {
                let lc: LossConfig = loss_config(cfg, phase);
                let lz = multi_scale_loss(&fp, Some(&zero), Some(&stage), &lc, &photo, &smooth);
                let lo = multi_scale_loss(&fp, Some(&orc), Some(&stage), &lc, &photo, &smooth);
                if network.is_none() {
                    // α = 0 and α = 1 are the two losses above
                    for (ai, &a) in alphas.iter().enumerate() {
                        let l = match a {
                            0.0 => lz.loss.item(),
                            1.0 => lo.loss.item(),
                            _ => {
                                let scaled: Vec<Tensor<f32>> =
                                    orc.iter().map(|r| r.mul_scalar(a)).collect();
                                multi_scale_loss(
                                    &fp,
                                    Some(&scaled),
                                    Some(&stage),
                                    &lc,
                                    &photo,
                                    &smooth,
                                )
                                .loss
                                .item()
                            }
                        };
                        report.residual_scale.loss[pi].1[ai] += l as f64;
                    }
                }
                totals[pi].0 += lz.loss.item() as f64;
                totals[pi].1 += lo.loss.item() as f64;
                let dtp = pyramid(&pt.depth_t, ns);
                let dsp = pyramid(&pt.depth_s, ns);
                let tp = pyramid(&pt.tgt, ns);
                let sp = pyramid(&pt.src, ns);
                for s in 0..ns {
                    let regions = [region_at(&pt.moving[0], s), region_at(&pt.moving[1], s)];
                    let decay = if lc.smoothness_scale_decay {
                        0.5f64.powi(s as i32)
                    } else {
                        1.0
                    };
                    for (out, res, oracle) in [(&lz, &zero, false), (&lo, &orc, true)] {
                        let st = &out.scales[s];
                        let maps = st.tot_maps.as_ref().expect("phase 2/3 has L_tot");
                        let (mut mv, mut stc) = (0.0, 0.0);
                        for (d, (e, m)) in maps.iter().enumerate() {
                            let count = m.data().iter().map(|v| *v as f64).sum::<f64>().max(1.0);
                            let em = e.mul(m);
                            // at full resolution with `residual_loss_full_resolution`
                            let region = if e.shape() == regions[d].shape() {
                                regions[d].clone()
                            } else {
                                region_at(&pt.moving[d], 0)
                            };
                            let on_moving = dot(&em, &region) / count;
                            let all = em.data().iter().map(|v| *v as f64).sum::<f64>() / count;
                            mv += 0.5 * lc.lambda.tot * on_moving;
                            stc += 0.5 * lc.lambda.tot * (all - on_moving);
                        }
                        let t = &mut acc[pi][s][0];
                        if oracle {
                            t.moving_oracle += mv;
                            t.static_oracle += stc;
                        } else {
                            t.moving_zero += mv;
                            t.static_zero += stc;
                        }
                        // smoothness per region
                        let n = pt.tgt.shape()[0];
                        let r = &res[s];
                        let dirs = [
                            (r.narrow(0, 0, n), &dtp[s], &tp[s]),
                            (r.narrow(0, n, n), &dsp[s], &sp[s]),
                        ];
                        let (mut mv, mut stc) = (0.0, 0.0);
                        for (d, (flow, depth, image)) in dirs.iter().enumerate() {
                            for (axis, map) in
                                [3usize, 2].into_iter().zip(smooth.maps(flow, depth, image))
                            {
                                let count = map.numel() as f64;
                                let reg = crop_to(&regions[d], &map, axis, order);
                                let on_moving = dot(&map, &reg) / count;
                                let all = map.data().iter().map(|v| *v as f64).sum::<f64>() / count;
                                let k = 0.5 * lc.lambda.das * decay;
                                mv += k * on_moving;
                                stc += k * (all - on_moving);
                            }
                        }
                        let t = &mut acc[pi][s][1];
                        if oracle {
                            t.moving_oracle += mv;
                            t.static_oracle += stc;
                        } else {
                            t.moving_zero += mv;
                            t.static_zero += stc;
                        }
                    }
                }
            }
            // phase 1: L_rig against the translation's scale
            let lc1 = loss_config(cfg, 1);
            for (fi, f) in factors.iter().enumerate() {
                let mut v = pt.pose.to_vec();
                for x in v.iter_mut().take(3) {
                    *x *= *f as f32;
                }
                let pose = Tensor::from_vec(v, &[1, 6]);
                let fp1 = FramePair { pose: &pose, ..fp };
                let l = multi_scale_loss(&fp1, None, None, &lc1, &photo, &smooth);
                let rig: f64 = l.scales.iter().map(|s| s.rig.item() as f64).sum();
                report.pose_scale.loss[fi] += rig;
            }
        });
    }
    let np = opts.pairs.max(1) as f64;
    report.moving_fraction = moving_px / all_px.max(1.0);
    for v in report.pose_scale.loss.iter_mut() {
        *v /= np;
    }
    for (_, l) in report.residual_scale.loss.iter_mut() {
        for v in l.iter_mut() {
            *v /= np;
        }
    }
    for (pi, &phase) in phases.iter().enumerate() {
        let mut gain = 0.0;
        let mut cost = 0.0;
        for s in 0..ns {
            for (ti, name) in ["tot", "das"].into_iter().enumerate() {
                let mut t = acc[pi][s][ti].clone();
                t.phase = phase;
                t.scale = s;
                t.term = name.into();
                t.moving_zero /= np;
                t.moving_oracle /= np;
                t.static_zero /= np;
                t.static_oracle /= np;
                if ti == 0 {
                    gain += t.moving_zero - t.moving_oracle;
                } else {
                    cost += t.oracle() - t.zero();
                }
                report.terms.push(t);
            }
        }
        let (z, o) = (totals[pi].0 / np, totals[pi].1 / np);
        report.verdicts.push(ProbeVerdict {
            phase,
            loss_zero: z,
            loss_oracle: o,
            prefers_oracle: o < z,
            moving_photometric_gain: gain,
            smoothness_cost: cost,
        });
    }
    Ok(report)
}

/// The report as a text table and verdict lines.
pub fn format_report(r: &ProbeReport) -> String {
    let mut s = format!(
        "{} pairs, {:.1} % of pixels on moving cars; values are what each term adds to the objective (λ included), mean over pairs\n\n",
        r.pairs,
        100.0 * r.moving_fraction
    );
    let o = &r.compared;
    s += &format!(
        "| phase | scale | term | moving @0 | moving @{o} | static @0 | static @{o} | Δ ({o} − 0) |\n|---|---|---|---|---|---|---|---|\n"
    );
    for t in &r.terms {
        s += &format!(
            "| {} | {} | {} | {:.5} | {:.5} | {:.5} | {:.5} | {:+.5} |\n",
            t.phase,
            t.scale,
            t.term,
            t.moving_zero,
            t.moving_oracle,
            t.static_zero,
            t.static_oracle,
            t.oracle() - t.zero()
        );
    }
    s += "\n";
    for v in &r.verdicts {
        s += &format!(
            "phase {}: L at F^res = 0 {:.5}, at the oracle {:.5} → prefers {} (by {:.5}, {:.1} %); moving-car photometric gain {:.5} vs smoothness cost {:.5} (ratio cost/gain {:.2})\n",
            v.phase,
            v.loss_zero,
            v.loss_oracle,
            if v.prefers_oracle {
                format!("the {}", r.compared.to_uppercase())
            } else {
                "ZERO".to_string()
            },
            (v.loss_zero - v.loss_oracle).abs(),
            100.0 * (v.loss_zero - v.loss_oracle).abs() / v.loss_zero.max(1e-12),
            v.moving_photometric_gain,
            v.smoothness_cost,
            v.smoothness_cost / v.moving_photometric_gain.max(1e-12)
        );
    }
    let rs = &r.residual_scale;
    for (phase, l) in &rs.loss {
        let best = argmin_factor(&rs.factors, l);
        s += &format!(
            "phase {phase}: L at F^res = α·oracle for α = {}: {} → minimum at α = {best}\n",
            join(&rs.factors, |f| format!("{f}")),
            join(l, |v| format!("{v:.5}"))
        );
    }
    let p = &r.pose_scale;
    s += &format!(
        "phase 1: L_rig (Σ scales) at the true rotation and translation × {}: {} → minimum at ×{}\n",
        join(&p.factors, |f| format!("{f}")),
        join(&p.loss, |l| format!("{l:.5}")),
        argmin_factor(&p.factors, &p.loss)
    );
    s
}

/// The values of `v` formatted by `f`, comma-separated.
fn join(v: &[f64], f: impl Fn(f64) -> String) -> String {
    v.iter().map(|x| f(*x)).collect::<Vec<_>>().join(", ")
}

/// The factor at which `loss` is smallest (NaN when empty).
fn argmin_factor(factors: &[f64], loss: &[f64]) -> f64 {
    loss.iter()
        .enumerate()
        .min_by(|a, b| a.1.total_cmp(b.1))
        .map(|(i, _)| factors[i])
        .unwrap_or(f64::NAN)
}

/// What free-form optimisation of the residual reached on one pair.
#[derive(Clone, Debug, Default, Serialize)]
pub struct FreeFormProbe {
    /// Pair index (of the probe's generated pairs).
    pub pair: usize,
    /// Adam steps on the residual field.
    pub steps: usize,
    /// End-point error of the total flow on moving-car pixels (valid ground truth) at
    /// `F^res = 0`, px.
    pub moving_epe_zero: f64,
    /// The same after optimisation.
    pub moving_epe: f64,
    /// End-point error on static pixels after optimisation (at zero it is the rigid flow's).
    pub static_epe: f64,
    /// The objective before and after.
    pub loss_before: f64,
    /// See `loss_before`.
    pub loss_after: f64,
}

/// The landscape test: optimise the residual flow *itself* — a free field `R` at full
/// resolution, one value per pixel and direction, each scale's residual its area average
/// divided by `2^s` — on the phase-`phase` objective of one generated pair with true depth and
/// camera motion, by Adam (`lr` pixels per step) from `R = 0`. If this does not find the
/// moving cars, no network trained on the same objective will: the objective (or its basin)
/// is the problem, not the network.
pub fn free_form_probe(
    cfg: &TrainConfig,
    opts: &ProbeOptions,
    pair_index: usize,
    phase: u8,
    steps: usize,
    lr: f64,
) -> Result<FreeFormProbe, RunError> {
    let scfg = SynthConfig {
        width: cfg.width,
        height: cfg.height,
        seed: opts.seed,
        ..opts.synth.clone()
    };
    let pair = render_pair(&scfg, pair_index as u64).map_err(|e| RunError::Io(e.to_string()))?;
    let pt = pair_tensors(&pair);
    let photo = photometric(cfg);
    let smooth = smoothness(cfg);
    let lc = loss_config(cfg, phase);
    let ns = cfg.num_scales;
    let fp = FramePair {
        tgt: &pt.tgt,
        src: &pt.src,
        depth_t: &pt.depth_t,
        depth_s: &pt.depth_s,
        pose: &pt.pose,
        k: &pt.k,
    };
    let stage = no_grad(|| resflownet_input(&fp, &photo, &lc, true));
    let [_, _, h, w] = pt.tgt.dims::<4>("free_form_probe");
    let shape = [2, 2, h, w];
    let mut r = Tensor::<f32>::zeros(&shape).requires_grad();
    let (mut m, mut v) = (vec![0.0f64; r.numel()], vec![0.0f64; r.numel()]);
    let loss_of = |r: &Tensor<f32>| {
        let res: Vec<Tensor<f32>> = (0..ns)
            .map(|s| {
                pyramid(r, s + 1)
                    .swap_remove(s)
                    .mul_scalar(0.5f64.powi(s as i32))
            })
            .collect();
        multi_scale_loss(&fp, Some(&res), Some(&stage), &lc, &photo, &smooth).loss
    };
    let epe = |r: &Tensor<f32>, moving: bool| {
        let n = h * w;
        let (f, g, valid, mv) = (
            stage.fwd_flow.data(),
            pt.flow_gt[0].0.data(),
            pt.flow_gt[0].1.data(),
            pt.moving[0].data(),
        );
        let rd = r.data();
        let (mut sum, mut cnt) = (0.0, 0.0);
        for i in 0..n {
            if valid[i] > 0.5 && (mv[i] > 0.5) == moving {
                let du = f[i] + rd[i] - g[i];
                let dv = f[n + i] + rd[n + i] - g[n + i];
                sum += ((du * du + dv * dv) as f64).sqrt();
                cnt += 1.0;
            }
        }
        sum / f64::max(cnt, 1.0)
    };
    let moving_epe_zero = epe(&r, true);
    let loss_before = no_grad(|| loss_of(&r).item() as f64);
    let (b1, b2, eps) = (0.9f64, 0.999f64, 1e-8f64);
    for step in 1..=steps {
        r.zero_grad();
        let l = loss_of(&r);
        l.backward();
        let g = r
            .grad()
            .expect("the residual field is a leaf with gradient");
        let mut vals: Vec<f32> = r.to_vec();
        for (i, gi) in g.data().iter().enumerate() {
            let gi = *gi as f64;
            m[i] = b1 * m[i] + (1.0 - b1) * gi;
            v[i] = b2 * v[i] + (1.0 - b2) * gi * gi;
            let mh = m[i] / (1.0 - b1.powi(step as i32));
            let vh = v[i] / (1.0 - b2.powi(step as i32));
            vals[i] -= (lr * mh / (vh.sqrt() + eps)) as f32;
        }
        r.assign_values(&vals);
    }
    let loss_after = no_grad(|| loss_of(&r).item() as f64);
    Ok(FreeFormProbe {
        pair: pair_index,
        steps,
        moving_epe_zero,
        moving_epe: epe(&r, true),
        static_epe: epe(&r, false),
        loss_before,
        loss_after,
    })
}
