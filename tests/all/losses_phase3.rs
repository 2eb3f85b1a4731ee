//! The multi-scale objective end to end: the PyTorch vectors of `phase3_loss.json` (ResFlowNet
//! input, masks per scale, every term, the loss and its gradients w.r.t. the pose and the four
//! residual flows), a central-difference check of the whole objective in f64, and the phase
//! settings, `detach_input` and swapped terms.

use resflow::geometry::{MaskConfig, validity_mask};
use resflow::losses::{
    DepthAwareSmoothness, FirstOrderSmoothness, FramePair, Lambda, LossConfig, MultiScaleLoss,
    Photometric, ScaleTerms, TotalMask, depth_aware_smoothness, first_order_smoothness,
    masked_mean, multi_scale_loss, phase3_loss, resflownet_input, total_flow, total_warping_loss,
    warping_loss,
};
use resflow::tensor::{Element, GradcheckOptions, Tensor, gradcheck};
use serde_json::Value;

// ----- fixture helpers -------------------------------------------------------------------

use super::tensor_common;
use tensor_common::{allclose as assert_close, data_of as values};

fn fixture() -> Value {
    let path = format!(
        "{}/tests/fixtures/torch/phase3_loss.json",
        env!("CARGO_MANIFEST_DIR")
    );
    let v: Value = serde_json::from_str(&std::fs::read_to_string(&path).unwrap()).unwrap();
    v["cases"][0].clone()
}

fn tensor<T: Element>(t: &Value) -> Tensor<T> {
    let shape: Vec<usize> = t["shape"]
        .as_array()
        .unwrap()
        .iter()
        .map(|x| x.as_u64().unwrap() as usize)
        .collect();
    // inputs are exact f32 decimals: cast through f32 so f64 runs see the same values
    let v: Vec<f64> = values(t).iter().map(|&x| x as f32 as f64).collect();
    Tensor::from_f64s(&v, &shape)
}

/// The fixture's inputs in element type `T`.
struct Inputs<T: Element> {
    tgt: Tensor<T>,
    src: Tensor<T>,
    depth_t: Tensor<T>,
    depth_s: Tensor<T>,
    pose: Tensor<T>,
    k: Tensor<T>,
    res: Vec<Tensor<T>>,
}

impl<T: Element> Inputs<T> {
    fn load(c: &Value) -> Self {
        let i = &c["inputs"];
        Inputs {
            tgt: tensor(&i["tgt"]),
            src: tensor(&i["src"]),
            depth_t: tensor(&i["depth_t"]),
            depth_s: tensor(&i["depth_s"]),
            pose: tensor(&i["pose"]),
            k: tensor(&i["K"]),
            res: (0..4)
                .map(|s| tensor(&i[format!("res_flow_s{s}")]))
                .collect(),
        }
    }

    fn pair<'a>(&'a self, pose: &'a Tensor<T>) -> FramePair<'a, T> {
        FramePair {
            tgt: &self.tgt,
            src: &self.src,
            depth_t: &self.depth_t,
            depth_s: &self.depth_s,
            pose,
            k: &self.k,
        }
    }
}

/// The reference pipeline: `rigid_stage` then `phase3_loss` reusing its scale-0 flows.
fn run<T: Element>(
    inp: &Inputs<T>,
    pose: &Tensor<T>,
    res: &[Tensor<T>],
    cfg: &LossConfig,
) -> MultiScaleLoss<T> {
    let pair = inp.pair(pose);
    let stage = resflownet_input(&pair, &Photometric::default(), cfg, false);
    multi_scale_loss(
        &pair,
        Some(res),
        Some(&stage),
        cfg,
        &Photometric::default(),
        &DepthAwareSmoothness,
    )
}

// ----- PyTorch vectors -------------------------------------------------------------------

#[test]
fn torch_phase3_loss() {
    let c = fixture();
    let p = &c["params"];
    // the fixture's settings, set explicitly (they are also our phase-3 defaults)
    let cfg = LossConfig {
        lambda: Lambda {
            rig: p["lambda"]["rig"].as_f64().unwrap(),
            tot: p["lambda"]["tot"].as_f64().unwrap(),
            das: p["lambda"]["das"].as_f64().unwrap(),
        },
        total_mask: TotalMask::Total,
        num_scales: p["num_scales"].as_u64().unwrap() as usize,
        mask: MaskConfig {
            gamma1: 0.01,
            gamma2: 0.5,
            out_of_image: true,
        },
        ..LossConfig::phase3()
    };
    assert_eq!(cfg, LossConfig::phase3());
    assert_eq!(p["warp_padding"], "zeros");

    let inp = Inputs::<f32>::load(&c);
    let pose = inp.pose.detach().requires_grad();
    let res: Vec<Tensor<f32>> = inp.res.iter().map(|r| r.detach().requires_grad()).collect();
    let pair = inp.pair(&pose);
    let stage = resflownet_input(&pair, &Photometric::default(), &cfg, false);
    let o = &c["outputs"];
    // inputs in [0,1], flows up to a few px, errors < 1: absolute 2e-5 covers f32 cancellation
    for (name, got, atol) in [
        ("resflownet_input", &stage.input, 2e-5),
        ("fwd_rigid_flow_s0", &stage.fwd_flow, 1e-5),
        ("bwd_rigid_flow_s0", &stage.bwd_flow, 1e-5),
    ] {
        assert_close(name, &got.to_f64_vec(), &values(&o[name]), 1e-5, atol);
    }

    let out = multi_scale_loss(
        &pair,
        Some(&res),
        Some(&stage),
        &cfg,
        &Photometric::default(),
        &DepthAwareSmoothness,
    );
    for t in &out.scales {
        let s = t.scale;
        let m = |name: &str| values(&o[format!("{name}_s{s}")]);
        // every mask decision is ≥ 5e-4 from flipping in the fixture: masks match exactly
        assert_eq!(
            t.mask_rig_fwd.to_f64_vec(),
            m("mask_rig_fwd"),
            "mask_rig_fwd s{s}"
        );
        assert_eq!(
            t.mask_rig_bwd.to_f64_vec(),
            m("mask_rig_bwd"),
            "mask_rig_bwd s{s}"
        );
        assert_eq!(
            t.mask_tot_fwd.as_ref().unwrap().to_f64_vec(),
            m("mask_tot_fwd"),
            "mask_tot_fwd s{s}"
        );
        assert_eq!(
            t.mask_tot_bwd.as_ref().unwrap().to_f64_vec(),
            m("mask_tot_bwd"),
            "mask_tot_bwd s{s}"
        );
        let term = |name: &str| values(&o[format!("{name}{s}")]);
        for (name, got) in [
            ("rig", &t.rig),
            ("tot", t.tot.as_ref().unwrap()),
            ("das", t.das.as_ref().unwrap()),
        ] {
            let got = [got.item() as f64];
            assert_close(&format!("{name}{s}"), &got, &term(name), 1e-5, 0.0);
        }
    }
    assert_close(
        "loss",
        &[out.loss.item() as f64],
        &values(&o["loss"]),
        1e-5,
        0.0,
    );
    let logged = out.values();
    assert_eq!(logged.len(), 13);
    assert_eq!(logged.last().unwrap().0, "loss");

    out.loss.backward();
    let g = &c["grads"];
    assert_close(
        "grad_pose",
        &pose.grad().unwrap().to_f64_vec(),
        &values(&g["grad_pose"]),
        1e-4,
        1e-4,
    );
    for (s, r) in res.iter().enumerate() {
        assert_close(
            &format!("grad_res_flow_s{s}"),
            &r.grad().unwrap().to_f64_vec(),
            &values(&g[format!("grad_res_flow_s{s}")]),
            1e-4,
            1e-6,
        );
    }
}

#[test]
fn recomputing_scale_zero_equals_reusing_the_rigid_stage() {
    let c = fixture();
    let inp = Inputs::<f64>::load(&c);
    let cfg = LossConfig::phase3();
    let reused = run(&inp, &inp.pose, &inp.res, &cfg).loss.item();
    let recomputed = phase3_loss(&inp.pair(&inp.pose), &inp.res, None)
        .loss
        .item();
    assert!(
        (reused - recomputed).abs() < 1e-12,
        "{reused} vs {recomputed}"
    );
    // and the f64 value agrees with the reference (computed in f64 from the same inputs)
    let want = values(&c["outputs"]["loss"])[0];
    assert!(
        (reused - want).abs() < 1e-10 * want.abs(),
        "{reused} vs {want}"
    );
}

// ----- gradient of the whole objective ---------------------------------------------------

#[test]
fn phase3_objective_gradient() {
    // f64 central differences through pose → rigid flows (4 scales) → warps, SSIM, masks,
    // smoothness. The fixture's inputs are used because every mask decision there is ≥ 5e-4
    // from flipping (ε = 1e-6 cannot flip a mask). Full check for the pose, 6 random
    // directions for each residual flow.
    let c = fixture();
    let inp = Inputs::<f64>::load(&c);
    let cfg = LossConfig::phase3();
    let f = |x: &[Tensor<f64>]| run(&inp, &x[0], &x[1..5], &cfg).loss;
    let mut xs = vec![inp.pose.clone()];
    xs.extend(inp.res.iter().cloned());
    let r = gradcheck(|x| f(x), &xs, &GradcheckOptions::directional(6)).unwrap();
    eprintln!("phase-3 objective, directional: {r:?}");
    let pose_only = |x: &[Tensor<f64>]| {
        let mut all = vec![x[0].clone()];
        all.extend(inp.res.iter().cloned());
        f(&all)
    };
    let r = gradcheck(
        pose_only,
        std::slice::from_ref(&inp.pose),
        &GradcheckOptions::default(),
    )
    .unwrap();
    eprintln!("phase-3 objective, w.r.t. the pose: {r:?}");
}

// ----- phases, detach_input, swapped terms -----------------------------------------------

#[test]
fn phase_settings() {
    assert_eq!(
        LossConfig::phase(1).lambda,
        Lambda {
            rig: 0.2,
            tot: 0.0,
            das: 0.0
        }
    );
    assert_eq!(
        LossConfig::phase(2).lambda,
        Lambda {
            rig: 0.0,
            tot: 1.0,
            das: 0.2
        }
    );
    assert_eq!(
        LossConfig::phase(3).lambda,
        Lambda {
            rig: 0.1,
            tot: 1.0,
            das: 0.2
        }
    );
    assert_eq!(LossConfig::phase(2).total_mask, TotalMask::Rigid);
    assert_eq!(LossConfig::phase(3).total_mask, TotalMask::Total);

    let c = fixture();
    let inp = Inputs::<f64>::load(&c);

    // phase 1: no residual flows, only L_rig, weighted 0.2
    let pose = inp.pose.detach().requires_grad();
    let pair = inp.pair(&pose);
    let p1 = multi_scale_loss(
        &pair,
        None,
        None,
        &LossConfig::phase1(),
        &Photometric::default(),
        &DepthAwareSmoothness,
    );
    let sum_rig: f64 = p1.scales.iter().map(|t| t.rig.item()).sum();
    assert!((p1.loss.item() - 0.2 * sum_rig).abs() < 1e-12);
    assert!(p1.scales.iter().all(|t| t.tot.is_none() && t.das.is_none()));
    p1.loss.backward();
    assert!(pose.grad().unwrap().data().iter().any(|g| *g != 0.0));

    // phase 2: L_tot masked by M^rig; L_rig (λ = 0) only logged, off the graph
    let pose = inp.pose.detach().requires_grad();
    let pair = inp.pair(&pose);
    let p2 = multi_scale_loss(
        &pair,
        Some(&inp.res),
        None,
        &LossConfig::phase2(),
        &Photometric::default(),
        &DepthAwareSmoothness,
    );
    let t0 = &p2.scales[0];
    assert!(t0.mask_tot_fwd.is_none() && !t0.rig.needs_grad());
    let rf = inp.res[0].narrow(0, 0, 1);
    let rb = inp.res[0].narrow(0, 1, 1);
    let pe = Photometric::default();
    let want = 0.5
        * (total_warping_loss(
            &inp.tgt,
            &inp.src,
            &t0.fwd_rigid_flow,
            &rf,
            &t0.mask_rig_fwd,
            &pe,
            resflow::geometry::WARP_PADDING,
        )
        .item()
            + total_warping_loss(
                &inp.src,
                &inp.tgt,
                &t0.bwd_rigid_flow,
                &rb,
                &t0.mask_rig_bwd,
                &pe,
                resflow::geometry::WARP_PADDING,
            )
            .item());
    assert!((t0.tot.as_ref().unwrap().item() - want).abs() < 1e-12);
    // phase 3 masks L_tot with M^tot instead — a different number on this pair
    let p3 = phase3_loss(&pair, &inp.res, None);
    let m = validity_mask(
        &total_flow(&t0.fwd_rigid_flow, &rf),
        &total_flow(&t0.bwd_rigid_flow, &rb),
        &MaskConfig::default(),
    );
    assert_eq!(
        p3.scales[0].mask_tot_fwd.as_ref().unwrap().to_vec(),
        m.to_vec()
    );
    assert!(m.to_vec() != t0.mask_rig_fwd.to_vec());
    // L_das at scale s carries 1/2^s
    let ds = resflow::geometry::pyramid(&inp.depth_t, 4);
    let ss = resflow::geometry::pyramid(&inp.depth_s, 4);
    for t in &p3.scales {
        let s = t.scale;
        let r = &inp.res[s];
        let want = 0.5
            * (depth_aware_smoothness(&r.narrow(0, 0, 1), &ds[s]).item()
                + depth_aware_smoothness(&r.narrow(0, 1, 1), &ss[s]).item())
            / f64::powi(2.0, s as i32);
        assert!((t.das.as_ref().unwrap().item() - want).abs() < 1e-12);
    }
}

#[test]
fn detach_input_cuts_only_the_resflownet_input() {
    let c = fixture();
    let inp = Inputs::<f64>::load(&c);
    let cfg = LossConfig::phase3();
    let mut grads = Vec::new();
    for detach in [false, true] {
        let pose = inp.pose.detach().requires_grad();
        let pair = inp.pair(&pose);
        let stage = resflownet_input(&pair, &Photometric::default(), &cfg, detach);
        assert_eq!(stage.input.shape(), &[2, 12, 24, 32]);
        assert_eq!(stage.input.needs_grad(), !detach);
        assert!(stage.fwd_flow.needs_grad() && stage.fwd_error.needs_grad());
        // a stand-in for ResFlowNet: residual flows that depend on its input
        let res: Vec<Tensor<f64>> = (0..4)
            .map(|s| {
                let f = 1 << s;
                let x = stage.input.narrow(1, 9, 2); // the rigid-flow channels
                let x = if s == 0 { x } else { x.avg_pool2d(f, f) };
                &x * 0.1
            })
            .collect();
        let out = multi_scale_loss(
            &pair,
            Some(&res),
            Some(&stage),
            &cfg,
            &Photometric::default(),
            &DepthAwareSmoothness,
        );
        out.loss.backward();
        grads.push(pose.grad().unwrap().to_vec());
    }
    // with the input detached, PoseNet loses the path through the residual flows
    assert!(
        grads[0]
            .iter()
            .zip(&grads[1])
            .any(|(a, b)| (a - b).abs() > 1e-6)
    );
}

#[test]
fn terms_can_be_swapped() {
    let c = fixture();
    let inp = Inputs::<f64>::load(&c);
    let pair = inp.pair(&inp.pose);
    let cfg = LossConfig::phase3();
    // a plain L1 photometric closure and the first-order smoothness
    let l1 = |a: &Tensor<f64>, b: &Tensor<f64>| a.sub(b).abs().mean_axes(&[1], true);
    let out = multi_scale_loss(
        &pair,
        Some(&inp.res),
        None,
        &cfg,
        &l1,
        &FirstOrderSmoothness,
    );
    let t0 = &out.scales[0];
    let rf = inp.res[0].narrow(0, 0, 1);
    let rb = inp.res[0].narrow(0, 1, 1);
    let ff = total_flow(&t0.fwd_rigid_flow, &rf);
    let bf = total_flow(&t0.bwd_rigid_flow, &rb);
    let pad = cfg.padding;
    let tot = 0.5
        * (warping_loss(
            &inp.tgt,
            &inp.src,
            &ff,
            t0.mask_tot_fwd.as_ref().unwrap(),
            &l1,
            pad,
        )
        .item()
            + warping_loss(
                &inp.src,
                &inp.tgt,
                &bf,
                t0.mask_tot_bwd.as_ref().unwrap(),
                &l1,
                pad,
            )
            .item());
    assert!((t0.tot.as_ref().unwrap().item() - tot).abs() < 1e-12);
    let das = 0.5
        * (first_order_smoothness(&rf, &inp.tgt).item()
            + first_order_smoothness(&rb, &inp.src).item());
    assert!((t0.das.as_ref().unwrap().item() - das).abs() < 1e-12);
    // a closure smoothness too
    let zero = |f: &Tensor<f64>, _d: &Tensor<f64>, _i: &Tensor<f64>| f.sum() * 0.0;
    let out2 = multi_scale_loss(&pair, Some(&inp.res), None, &cfg, &l1, &zero);
    assert!(
        out2.scales
            .iter()
            .all(|t| t.das.as_ref().unwrap().item() == 0.0)
    );
    // masked_mean is what normalises each direction
    let (_, e) = resflow::losses::warp_error(&inp.tgt, &inp.src, &ff, &l1, pad);
    let direct = masked_mean(&e, t0.mask_tot_fwd.as_ref().unwrap()).item();
    assert!(direct > 0.0);
}

/// The objective of phase 2 and of phase 3 on the fixture (at its pose, detached), without
/// and with a prior `prior` switches on: `(phase settings, without, with)` per phase.
fn with_and_without_a_prior(
    inp: &Inputs<f64>,
    prior: impl Fn(LossConfig) -> LossConfig,
) -> Vec<(LossConfig, MultiScaleLoss<f64>, MultiScaleLoss<f64>)> {
    let pose = inp.pose.detach();
    let pair = inp.pair(&pose);
    let ms = |cfg: &LossConfig| {
        multi_scale_loss(
            &pair,
            Some(&inp.res),
            None,
            cfg,
            &Photometric::default(),
            &DepthAwareSmoothness,
        )
    };
    [LossConfig::phase2(), LossConfig::phase3()]
        .into_iter()
        .map(|base| {
            let (plain, with) = (ms(&base), ms(&prior(base)));
            (base, plain, with)
        })
        .collect()
}

/// The forward and backward masks `L_tot` uses at a scale: `M^tot` (phase 3), else `M^rig`.
fn mask_of_l_tot(t: &ScaleTerms<f64>) -> (Tensor<f64>, Tensor<f64>) {
    match (&t.mask_tot_fwd, &t.mask_tot_bwd) {
        (Some(f), Some(b)) => (f.clone(), b.clone()),
        _ => (t.mask_rig_fwd.clone(), t.mask_rig_bwd.clone()),
    }
}

/// The two residual priors (departures, 0 in the paper) enter the objective as
/// `λ_sp·Σ_s L_sp,s + λ_uo·Σ_s L_uo,s` on top of the paper's terms, each the average of the
/// two directions, `L_uo` with the mask `L_tot` uses (`M^rig` in phase 2, `M^tot` in 3).
#[test]
fn the_residual_priors_add_their_weighted_terms_with_the_mask_of_l_tot() {
    use resflow::losses::{residual_sparsity, unobserved_residual};
    let inp = Inputs::<f64>::load(&fixture());
    let runs = with_and_without_a_prior(&inp, |base| LossConfig {
        residual_sparsity: 0.3,
        residual_unobserved_prior: 0.7,
        ..base
    });
    for (_, plain, with) in runs {
        let mut extra = 0.0;
        for (t, r) in with.scales.iter().zip(&inp.res) {
            let (rf, rb) = (r.narrow(0, 0, 1), r.narrow(0, 1, 1));
            let (mf, mb) = mask_of_l_tot(t);
            let sp = 0.5 * (residual_sparsity(&rf).item() + residual_sparsity(&rb).item());
            let uo =
                0.5 * (unobserved_residual(&rf, &mf).item() + unobserved_residual(&rb, &mb).item());
            assert!((t.sp.as_ref().unwrap().item() - sp).abs() < 1e-12);
            assert!((t.uo.as_ref().unwrap().item() - uo).abs() < 1e-12);
            assert!(
                uo > 0.0,
                "the fixture has unobserved pixels at scale {}",
                t.scale
            );
            extra += 0.3 * sp + 0.7 * uo;
        }
        let got = with.loss.item() - plain.loss.item();
        assert!((got - extra).abs() < 1e-10, "{got} vs {extra}");
    }
}

/// The occluded-residual prior (a departure, 0 in the paper) adds
/// `λ_occ·Σ_s ½(L_f + L_b)`, `L = mean (1 − min(1, M + 1 − inside(F^rig)))·|F^res|_ε`: the zero
/// prior on the pixels inside the view that `L_tot`'s mask rejects — a subset of where the
/// `loss`-masked unobserved prior acts, so never larger than it.
#[test]
fn the_occluded_residual_prior_acts_inside_the_view_where_the_mask_of_l_tot_rejects() {
    use resflow::geometry::forward_backward_check;
    use resflow::losses::unobserved_residual;
    let inp = Inputs::<f64>::load(&fixture());
    let runs = with_and_without_a_prior(&inp, |base| LossConfig {
        residual_occluded_prior: 0.4,
        ..base
    });
    for (base, plain, with) in runs {
        assert!(plain.scales.iter().all(|t| t.occ.is_none()));
        let mut extra = 0.0;
        for (t, r) in with.scales.iter().zip(&inp.res) {
            let (rf, rb) = (r.narrow(0, 0, 1), r.narrow(0, 1, 1));
            let (mf, mb) = mask_of_l_tot(t);
            let inside_f =
                forward_backward_check(&t.fwd_rigid_flow, &t.bwd_rigid_flow, &base.mask).inside;
            let inside_b =
                forward_backward_check(&t.bwd_rigid_flow, &t.fwd_rigid_flow, &base.mask).inside;
            let cover = |m: &Tensor<f64>, inside: &Tensor<f64>| {
                m.add(&inside.neg().add_scalar(1.0)).clamp(0.0, 1.0)
            };
            let occ = 0.5
                * (unobserved_residual(&rf, &cover(&mf, &inside_f)).item()
                    + unobserved_residual(&rb, &cover(&mb, &inside_b)).item());
            let uo =
                0.5 * (unobserved_residual(&rf, &mf).item() + unobserved_residual(&rb, &mb).item());
            let got = t.occ.as_ref().unwrap().item();
            assert!((got - occ).abs() < 1e-12, "{got} vs {occ}");
            assert!(occ <= uo + 1e-12, "scale {}: {occ} > {uo}", t.scale);
            extra += 0.4 * occ;
        }
        let got = with.loss.item() - plain.loss.item();
        assert!((got - extra).abs() < 1e-10, "{got} vs {extra}");
    }
}

// ----- residual terms at full resolution (a departure) -----------------------------------

/// `residual_loss_full_resolution`: at every scale `s > 0`, `L_tot` is the scale-0 warping
/// loss of `F^rig_0 + up(R_s)·2^s` (bilinear, half-pixel centres) under the scale-0 mask, and
/// `L_das` is unchanged (it stays on `R_s` at its own scale). With zero residuals every
/// scale's `L_tot` is then scale 0's `L_rig`.
#[test]
fn full_resolution_residual_terms_warp_scale_zero_with_the_upsampled_residual() {
    use resflow::losses::warp_error;
    let c = fixture();
    let inp = Inputs::<f64>::load(&c);
    let pose = inp.pose.detach();
    let pair = inp.pair(&pose);
    let (h, w) = (inp.tgt.shape()[2], inp.tgt.shape()[3]);
    let photo = Photometric::default();
    let ms = |cfg: &LossConfig, res: &[Tensor<f64>]| {
        multi_scale_loss(&pair, Some(res), None, cfg, &photo, &DepthAwareSmoothness)
    };
    let base = LossConfig::phase2();
    let full = LossConfig {
        residual_loss_full_resolution: true,
        ..base
    };
    // zero residuals: L_tot,s = L_rig,0 with the key, L_rig,s without
    let zeros: Vec<Tensor<f64>> = inp.res.iter().map(|r| Tensor::zeros(r.shape())).collect();
    let (z_full, z_base) = (ms(&full, &zeros), ms(&base, &zeros));
    let rig0 = z_full.scales[0].rig.item();
    for s in 0..base.num_scales {
        let tot = z_full.scales[s].tot.as_ref().unwrap().item();
        assert!((tot - rig0).abs() < 1e-12, "scale {s}: {tot} vs {rig0}");
        let tot_b = z_base.scales[s].tot.as_ref().unwrap().item();
        let rig_s = z_base.scales[s].rig.item();
        assert!(
            (tot_b - rig_s).abs() < 1e-12,
            "scale {s}: {tot_b} vs {rig_s}"
        );
    }
    assert!(
        (z_base.scales[2].rig.item() - rig0).abs() > 1e-6,
        "the fixture's coarse rigid loss differs from scale 0's"
    );
    // the fixture's residuals: scale s by hand at full resolution; L_das as without the key
    let (with, without) = (ms(&full, &inp.res), ms(&base, &inp.res));
    let s0 = &with.scales[0];
    for s in 1..base.num_scales {
        let r = &inp.res[s];
        let up = |x: Tensor<f64>| {
            x.resize_bilinear([h, w], false)
                .mul_scalar(2f64.powi(s as i32))
        };
        let (rf, rb) = (up(r.narrow(0, 0, 1)), up(r.narrow(0, 1, 1)));
        let ef = warp_error(
            &inp.tgt,
            &inp.src,
            &total_flow(&s0.fwd_rigid_flow, &rf),
            &photo,
            base.padding,
        )
        .1;
        let eb = warp_error(
            &inp.src,
            &inp.tgt,
            &total_flow(&s0.bwd_rigid_flow, &rb),
            &photo,
            base.padding,
        )
        .1;
        let want = 0.5
            * (masked_mean(&ef, &s0.mask_rig_fwd).item()
                + masked_mean(&eb, &s0.mask_rig_bwd).item());
        let t = &with.scales[s];
        assert!(
            (t.tot.as_ref().unwrap().item() - want).abs() < 1e-12,
            "scale {s}"
        );
        let maps = t.tot_maps.as_ref().unwrap();
        assert_eq!(
            maps[0].0.shape(),
            &[1, 1, h, w],
            "scale {s}'s error map is full-size"
        );
        let (d, d0) = (
            t.das.as_ref().unwrap().item(),
            without.scales[s].das.as_ref().unwrap().item(),
        );
        assert!((d - d0).abs() < 1e-14, "scale {s}: L_das {d} vs {d0}");
    }
}

/// The objective with the residual terms at full resolution (phase 2), w.r.t. the residual
/// flow of every scale (f64 central differences, 6 random directions each) and the pose.
/// Kinks: `M^rig`'s decisions are ≥ 5e-4 from flipping on the fixture (as in
/// `phase3_objective_gradient`), but the bilinear warp has a kink wherever a sample position
/// `p + F^rig_0 + up(R_s)·2^s` crosses a pixel line, and the fixture keeps only the per-scale
/// positions away from those. A pose entry moves every position of the four scales by about
/// 1e2·ε pixels, so at ε = 1e-6 some cross one (relative error 6e-4 on the rotation); at
/// ε = 1e-9 none does, and the tolerance 1e-5 then covers the f64 rounding of the
/// difference quotient (≈ 1e-6) while a wrong gradient (≥ 1e-3) still fails.
#[test]
fn full_resolution_residual_objective_gradient() {
    let c = fixture();
    let inp = Inputs::<f64>::load(&c);
    let cfg = LossConfig {
        residual_loss_full_resolution: true,
        ..LossConfig::phase2()
    };
    let f = |pose: &Tensor<f64>, res: &[Tensor<f64>]| run(&inp, pose, res, &cfg).loss;
    for s in 0..cfg.num_scales {
        let one = |x: &[Tensor<f64>]| {
            let mut res = inp.res.clone();
            res[s] = x[0].clone();
            f(&inp.pose, &res)
        };
        gradcheck(
            one,
            std::slice::from_ref(&inp.res[s]),
            &GradcheckOptions::directional(6),
        )
        .unwrap_or_else(|e| panic!("residual of scale {s}: {e:?}"));
    }
    let pose_opts = GradcheckOptions {
        eps: 1e-9,
        tol: 1e-5,
        ..GradcheckOptions::default()
    };
    gradcheck(
        |x| f(&x[0], &inp.res),
        std::slice::from_ref(&inp.pose),
        &pose_opts,
    )
    .unwrap_or_else(|e| panic!("pose: {e:?}"));
}
