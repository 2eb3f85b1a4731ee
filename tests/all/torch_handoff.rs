//! The crate and the PyTorch package `python/resflow_torch` (issue 17) read each other's
//! checkpoints and compute the same outputs. No Python runs here:
//!
//! - `pytorch_fixture_reproduces_*`: `tests/fixtures/torch_handoff/` was written once by
//!   `python/tools/write_fixture.py` (seeded PyTorch PoseNets and ResFlowNets of two tiny
//!   configurations, BatchNorm statistics after two training-mode passes, saved
//!   with `resflow_torch.save_checkpoint`, the run's TOML in the metadata, plus inputs and
//!   outputs). The crate builds the networks from that TOML, loads the file with its own
//!   checkpoint loader and must reproduce every recorded output within 1e-4 relative.
//! - `python_presets_equal_the_crates`: the package's preset TOMLs
//!   (`python/resflow_torch/presets/*.toml`) are the crate's `TrainConfig::preset(..).to_toml()`.
//! - `export_for_pytorch` (ignored; run it to refresh the files `python/tests/test_parity.py`
//!   reads): the crate writes its own checkpoints and outputs of the same configurations.
//!
//! Relative error = max |a − b| / max |b| over a tensor (as `models_common::max_rel_diff`).

use super::models_common::max_rel_diff;

use std::collections::BTreeMap;
use std::path::{Path, PathBuf};

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::geometry::local_cost_volume;
use resflow::models::system::ResidualFlowSystem;
use resflow::nn::{
    Module, StateDict, StateEntry, Visitor, load_module_prefixed, read_safetensors,
    save_checkpoint, write_safetensors,
};
use resflow::tensor::{Tensor, no_grad};
use resflow::train::TrainConfig;
use resflow::train::runner::build_system;

const TOL: f64 = 1e-4;

fn manifest() -> PathBuf {
    PathBuf::from(env!("CARGO_MANIFEST_DIR"))
}

fn fixture_dir() -> PathBuf {
    manifest().join("tests/fixtures/torch_handoff")
}

/// The two configurations of both directions: `cpu-small`'s switches (PoseNet group norm
/// and input cost volume, output scale 1; ResFlowNet zero-init coarse-to-fine heads and 49
/// cost-volume input channels) on tiny networks, and the other switches (antisymmetric,
/// CoordConv, leaky, centred PoseNet; input-normalised ResFlowNet without projections on
/// every block; a stereo `maxdisp` override).
pub fn case_config(case: &str) -> TrainConfig {
    let mut c = match case {
        // the preset as the committed PyTorch fixture was written (before cpu-small's stereo
        // refinement — this case has no stereo network in the fixture, and the refinement has
        // its own case below — and before its phases 1 and 2 went from 1 000 to 700 and 1 500
        // steps, which no network output depends on)
        "cpu_small_tiny" => {
            let mut c = TrainConfig::cpu_small();
            c.stereo_refinement = resflow::train::config::StereoRefinement::None;
            c.phase1.max_steps = 1000;
            c.phase2.max_steps = 1000;
            c.pose_replay_steps = 8;
            c.posenet_cost_at_level = false;
            c
        }
        // `cpu-small` as the fixture was written (2026-12-21: phase 1 at 700 steps, 8 replay
        // steps) with PoseNet's cost volume joined to its first convolution's features
        "cost_at_level_tiny" => {
            let mut c = TrainConfig::cpu_small();
            c.stereo_refinement = resflow::train::config::StereoRefinement::None;
            c.phase1.max_steps = 700;
            c.pose_replay_steps = 8;
            c.posenet_cost_at_level = true;
            c
        }
        "switches_tiny" => {
            let mut c = TrainConfig::paper();
            c.posenet_antisymmetric = true;
            c.posenet_coord_channels = true;
            c.posenet_leaky_slope = 0.1;
            c.posenet_input_centering = true;
            c.posenet_init = resflow::train::config::PoseNetInit::Kaiming;
            c.resflownet_input_norm = true;
            c.always_project = false;
            c.stereo_maxdisp = 32;
            c
        }
        // `cpu-small` with the stereo network's edge-aware refinement (`stereo_refinement`)
        "refine_tiny" => {
            let mut c = TrainConfig::cpu_small();
            c.stereo_refinement = resflow::train::config::StereoRefinement::Edge;
            c
        }
        other => panic!("no case {other}"),
    };
    c.posenet_preset = "tiny".into();
    c.resflownet_preset = "tiny".into();
    c.stereo_preset = "tiny".into();
    c
}

fn float(s: &StateDict<f32>, name: &str) -> Tensor<f32> {
    match s.get(name) {
        Some(StateEntry::Float(t)) => t.clone(),
        _ => panic!("no float tensor {name}"),
    }
}

/// Every output both sides record for one system and its inputs (`input.*` in `io`):
/// eval-mode pose, flows and disparity; training-mode (batch statistics) disparities and
/// flows (ResFlowNet on `[x, 1 − x]`); the BatchNorm running statistics after that training-mode pass.
fn outputs(
    sys: &mut ResidualFlowSystem,
    io: &StateDict<f32>,
    stereo: bool,
    cfg: &TrainConfig,
) -> StateDict<f32> {
    let mut out = BTreeMap::new();
    let mut put = |k: String, t: Tensor<f32>| {
        out.insert(k, StateEntry::Float(t));
    };
    let xp = float(io, "input.posenet");
    let xr = resflownet_input(io, cfg);
    no_grad(|| {
        sys.eval();
        put("eval.pose".into(), sys.posenet.forward(&xp));
        for (s, f) in sys.resflownet.forward(&xr).into_iter().enumerate() {
            put(format!("eval.flow{s}"), f);
        }
        if stereo {
            let (l, r) = (float(io, "input.left"), float(io, "input.right"));
            put("eval.disp".into(), sys.stereo.forward(&l, &r).remove(0));
            sys.stereo.train();
            for (k, d) in sys.stereo.forward(&l, &r).into_iter().enumerate() {
                put(format!("train.disp{k}"), d);
            }
        }
        // batch 4, `[x, 1 − x]`: with batch 2 the 1×1 deepest maps give BatchNorm two values
        // per channel, and f32 rounding alone moves the flows by 4e-4 (PyTorch f32 vs f64)
        sys.resflownet.train();
        let xt = Tensor::cat(&[&xr, &xr.mul_scalar(-1.0).add_scalar(1.0)], 0);
        for (s, f) in sys.resflownet.forward(&xt).into_iter().enumerate() {
            put(format!("train.flow{s}"), f);
        }
    });
    let mut after = Vec::new();
    sys.resflownet
        .visit_buffers(&mut |n, t| after.push((format!("after.resflownet.{n}"), t.detach())));
    if stereo {
        sys.stereo
            .visit_buffers(&mut |n, t| after.push((format!("after.stereo.{n}"), t.detach())));
    }
    for (k, t) in after {
        put(k, t);
    }
    out
}

/// ResFlowNet's input: `input.resflownet_lowres` (N, 12, h, w) nearest-upsampled ×4 (a
/// small file, exact on both sides), then, if the configuration has one, the cost volume of
/// `I_t` (channels 0–2) against `Î^rig_t` (6–8) appended, as `losses::resflownet_input`.
fn resflownet_input(io: &StateDict<f32>, cfg: &TrainConfig) -> Tensor<f32> {
    let low = float(io, "input.resflownet_lowres");
    let [_, _, h, w] = low.dims::<4>("resflownet_lowres");
    let x = low.resize_nearest([4 * h, 4 * w]);
    match cfg.cost_volume() {
        None => x,
        Some(cv) => {
            let c = local_cost_volume(&x.narrow(1, 0, 3), &x.narrow(1, 6, 3), &cv);
            Tensor::cat(&[&x, &c], 1)
        }
    }
}

fn check_case(case: &str, stereo: bool) {
    let dir = fixture_dir();
    let ckpt = dir.join(format!("{case}.safetensors"));
    let (state, meta) = read_safetensors::<f32>(&ckpt).unwrap();
    let cfg = TrainConfig::from_toml(&meta["config"], &ckpt.display().to_string()).unwrap();
    assert_eq!(
        cfg,
        case_config(case),
        "the fixture's TOML is this case's configuration"
    );
    let mut sys = build_system(&cfg).unwrap();
    if stereo {
        // the crate's own whole-system loader, strict: every name and shape must match
        resflow::nn::load_checkpoint(&ckpt, &mut sys, None).unwrap();
    } else {
        // strict per network; the file holds nothing else
        load_module_prefixed(&mut sys.posenet, &ckpt, "posenet.").unwrap();
        load_module_prefixed(&mut sys.resflownet, &ckpt, "resflownet.").unwrap();
        let n = sys.posenet.param_count() + sys.resflownet.param_count();
        assert!(
            state
                .keys()
                .all(|k| k.starts_with("posenet.") || k.starts_with("resflownet.")),
            "{n} parameters"
        );
    }
    let (io, _) = read_safetensors::<f32>(dir.join(format!("{case}_io.safetensors"))).unwrap();
    let got = outputs(&mut sys, &io, stereo, &cfg);
    let mut worst = (0.0f64, String::new());
    let mut n = 0;
    for (k, v) in &got {
        let StateEntry::Float(v) = v else { continue };
        let want = float(&io, k);
        let r = max_rel_diff(v, &want, 1e-12);
        println!("{case} {k}: rel {r:.2e}");
        if r > worst.0 {
            worst = (r, k.clone());
        }
        assert!(r <= TOL, "{case} {k}: relative error {r:.3e} > {TOL}");
        n += 1;
    }
    let recorded = io.keys().filter(|k| !k.starts_with("input.")).count();
    assert_eq!(n, recorded, "{case}: every recorded output is reproduced");
    println!("{case}: {n} outputs, worst {:.2e} ({})", worst.0, worst.1);
}

#[test]
fn pytorch_fixture_reproduces_cpu_small_tiny() {
    check_case("cpu_small_tiny", false);
}

#[test]
fn pytorch_fixture_reproduces_switches_tiny() {
    check_case("switches_tiny", false);
}

#[test]
fn pytorch_fixture_reproduces_cost_at_level_tiny() {
    check_case("cost_at_level_tiny", false);
}

#[test]
fn python_presets_equal_the_crates() {
    let dir = manifest().join("python/resflow_torch/presets");
    for name in ["demo", "cpu-small", "paper"] {
        let want = TrainConfig::preset(name).unwrap().to_toml();
        let path = dir.join(format!("{name}.toml"));
        if std::env::var_os("RESFLOW_WRITE_PRESETS").is_some() {
            std::fs::write(&path, &want).unwrap();
        }
        let got = std::fs::read_to_string(&path).unwrap_or_else(|e| panic!("{path:?}: {e}"));
        assert_eq!(
            got, want,
            "{path:?} differs from TrainConfig::preset({name:?}); regenerate with \
             RESFLOW_WRITE_PRESETS=1 cargo test --test all torch_handoff::python_presets"
        );
    }
}

/// `p += U(−0.05, 0.05)` on every parameter: no zero-initialised head or unit BatchNorm
/// scale makes an output trivially equal.
fn perturb(sys: &mut ResidualFlowSystem, seed: u64) {
    struct P(ChaCha8Rng);
    impl Visitor<f32> for P {
        fn param(&mut self, _name: &str, t: &mut Tensor<f32>) {
            let noise = Tensor::<f32>::rand_uniform(t.shape(), -0.05, 0.05, &mut self.0);
            let v: Vec<f32> = t
                .data()
                .iter()
                .zip(noise.data())
                .map(|(a, b)| a + b)
                .collect();
            t.assign_values(&v);
        }
    }
    sys.visit("", &mut P(ChaCha8Rng::seed_from_u64(seed)));
}

fn export_case(case: &str, dir: &Path) {
    let cfg = case_config(case);
    let mut sys = build_system(&cfg).unwrap();
    perturb(&mut sys, 7);
    let mut rng = ChaCha8Rng::seed_from_u64(11);
    let mut io: StateDict<f32> = BTreeMap::new();
    let mut put = |k: &str, t: Tensor<f32>| {
        io.insert(k.into(), StateEntry::Float(t));
    };
    for (name, shape) in [
        ("input.posenet", [2, 6, 24, 32]),
        ("input.resflownet_lowres", [2, 12, 7, 11]),
        ("input.left", [1, 3, 32, 64]),
        ("input.right", [1, 3, 32, 64]),
    ] {
        put(name, Tensor::rand_uniform(&shape, 0.0, 1.0, &mut rng));
    }
    // calibrate the BatchNorm running statistics with two training-mode passes
    no_grad(|| {
        sys.train();
        for _ in 0..2 {
            let x = resflownet_input(&io, &cfg);
            sys.resflownet
                .forward(&Tensor::cat(&[&x, &x.mul_scalar(-1.0).add_scalar(1.0)], 0));
            sys.stereo
                .forward(&float(&io, "input.left"), &float(&io, "input.right"));
        }
    });
    let mut meta = BTreeMap::new();
    meta.insert("config".to_string(), cfg.to_toml());
    meta.insert("case".to_string(), case.to_string());
    save_checkpoint(
        dir.join(format!("{case}.safetensors")),
        &mut sys,
        None,
        &meta,
    )
    .unwrap();
    let out = outputs(&mut sys, &io, true, &cfg);
    io.extend(out);
    write_safetensors(dir.join(format!("{case}_io.safetensors")), &io, &meta).unwrap();
}

/// The crate's phase-1/2/3 objectives (`train::phases::loss_config`, `photometric`,
/// `smoothness` of a preset, `losses::multi_scale_loss`; `cpu-small` and `demo` add the
/// unobserved-residual prior) on one seeded pair:
/// images, depths in [4, 30] m, a small motion, KITTI-like K at 64×96, residual flows of a few
/// pixels. Written as `input.*` and `loss.phase<p>`, `loss.phase<p>.<term>`.
/// `name` is the file's (`losses_<name>.safetensors`): the preset's, or a variant with keys
/// changed by `tweak`.
fn export_losses(dir: &Path, name: &str, preset: &str, tweak: impl Fn(&mut TrainConfig)) {
    use resflow::losses::{FramePair, multi_scale_loss};
    use resflow::train::phases::{loss_config, photometric, smoothness};
    let mut cfg = TrainConfig::preset(preset).unwrap();
    tweak(&mut cfg);
    let mut rng = ChaCha8Rng::seed_from_u64(23);
    let (h, w) = (64usize, 96usize);
    let u = |shape: &[usize], lo: f64, hi: f64, rng: &mut ChaCha8Rng| {
        Tensor::<f32>::rand_uniform(shape, lo, hi, rng)
    };
    // smooth images and depths (4×4 blocks, nearest ×4 is exact on both sides), so the
    // losses see structure rather than per-pixel noise
    let tgt = u(&[1, 3, h / 4, w / 4], 0.0, 1.0, &mut rng).resize_nearest([h, w]);
    let src = u(&[1, 3, h / 4, w / 4], 0.0, 1.0, &mut rng).resize_nearest([h, w]);
    let depth_t = u(&[1, 1, h / 4, w / 4], 4.0, 30.0, &mut rng).resize_nearest([h, w]);
    let depth_s = u(&[1, 1, h / 4, w / 4], 4.0, 30.0, &mut rng).resize_nearest([h, w]);
    let pose = Tensor::<f32>::from_f64s(&[0.05, -0.02, 0.8, 0.003, -0.01, 0.002], &[1, 6]);
    let k = Tensor::<f32>::from_f64s(
        &[88.0, 0.0, 47.5, 0.0, 88.0, 31.5, 0.0, 0.0, 1.0],
        &[1, 3, 3],
    );
    let res: Vec<Tensor<f32>> = (0..cfg.num_scales)
        .map(|s| u(&[2, 2, h >> s, w >> s], -2.0, 2.0, &mut rng))
        .collect();
    let mut io: StateDict<f32> = BTreeMap::new();
    for (n, t) in [
        ("tgt", &tgt),
        ("src", &src),
        ("depth_t", &depth_t),
        ("depth_s", &depth_s),
        ("pose", &pose),
        ("K", &k),
    ] {
        io.insert(format!("input.{n}"), StateEntry::Float(t.clone()));
    }
    for (s, r) in res.iter().enumerate() {
        io.insert(format!("input.res_flow_s{s}"), StateEntry::Float(r.clone()));
    }
    let pair = FramePair {
        tgt: &tgt,
        src: &src,
        depth_t: &depth_t,
        depth_s: &depth_s,
        pose: &pose,
        k: &k,
    };
    for phase in [1u8, 2, 3] {
        let lc = loss_config(&cfg, phase);
        let r = (phase > 1).then_some(&res[..]);
        let l = no_grad(|| {
            multi_scale_loss(&pair, r, None, &lc, &photometric(&cfg), &smoothness(&cfg))
        });
        io.insert(
            format!("loss.phase{phase}"),
            StateEntry::Float(l.loss.clone()),
        );
        for (name, v) in l.values() {
            io.insert(
                format!("loss.phase{phase}.{name}"),
                StateEntry::Float(Tensor::from_f64s(&[v], &[])),
            );
        }
    }
    let mut meta = BTreeMap::new();
    meta.insert("config".to_string(), cfg.to_toml());
    write_safetensors(dir.join(format!("losses_{name}.safetensors")), &io, &meta).unwrap();
}

/// A smooth image `(n, 3, h, w)` in [0.1, 0.9]: a sum of seeded sinusoids per channel (the
/// alignment needs gradients everywhere, not 4×4 blocks).
fn smooth_image(n: usize, h: usize, w: usize, rng: &mut ChaCha8Rng) -> Tensor<f32> {
    use rand::Rng;
    let mut v = Vec::with_capacity(n * 3 * h * w);
    for _ in 0..n * 3 {
        let waves: Vec<[f64; 4]> = (0..4)
            .map(|_| {
                [
                    rng.gen_range(0.05..0.35),
                    rng.gen_range(0.05..0.35),
                    rng.gen_range(0.0..6.3),
                    rng.gen_range(0.05..0.1),
                ]
            })
            .collect();
        for y in 0..h {
            for x in 0..w {
                let s: f64 = waves
                    .iter()
                    .map(|[a, b, p, amp]| amp * (a * x as f64 + b * y as f64 + p).sin())
                    .sum();
                v.push((0.5 + s) as f32);
            }
        }
    }
    Tensor::from_vec(v, &[n, 3, h, w])
}

/// The direct alignment of the pose (`geometry::direct_align`, `pose_refine_*`) and the
/// terms that act with it (`pose_distill`; the frozen, refined pose of phase 2; the replay's
/// reversed motion), for `python/tests/test_pose_refine.py`. Two pairs at 64×96 whose target
/// is the source warped by the rigid flow of a known motion on a blocky depth (so that motion
/// makes the residual zero inside the image):
/// - `align.*`, `align_md.*`: `direct_align` with `cpu-small`'s settings (3 levels, 5
///   iterations) on 5 starts per pair (zero, the true motion — which cannot improve and is
///   kept —, two perturbed ones, a far one), and the same with `max_depth` = 15 m;
/// - `phase1.*` / `phase2.*`: `phase_objective_parts` of `cpu-small` (tiny networks, perturbed
///   weights in `pose_refine_tiny.safetensors`) on the pairs: every term, the total, the pose
///   the losses used, PoseNet's own output, and (phase 1) the gradient of every PoseNet
///   parameter (straight-through pose plus `pose_distill`);
/// - `replay.reverse`: `pose_replay::reverse_motion` of the starts.
fn export_pose_refinement(dir: &Path) {
    use resflow::data::loader::BatchTensors;
    use resflow::geometry::{
        DirectAlignConfig, RigidTransform, Z_MIN, direct_align, rigid_flow_from_transform, warp,
    };
    use resflow::train::phases::{phase_objective_parts, set_trainable};
    let mut cfg = case_config("cpu_small_tiny");
    cfg.pose_replay_steps = 0;
    let mut rng = ChaCha8Rng::seed_from_u64(31);
    let (n, h, w) = (2usize, 64usize, 96usize);
    let src = smooth_image(n, h, w, &mut rng);
    let depth_t = Tensor::<f32>::rand_uniform(&[n, 1, h / 8, w / 8], 5.0, 30.0, &mut rng)
        .resize_nearest([h, w]);
    let depth_s = Tensor::<f32>::rand_uniform(&[n, 1, h / 8, w / 8], 5.0, 30.0, &mut rng)
        .resize_nearest([h, w]);
    let truth = Tensor::<f32>::from_f64s(
        &[
            0.03, -0.01, 0.6, 0.004, -0.008, 0.002, //
            -0.05, 0.02, 0.9, -0.003, 0.01, -0.004,
        ],
        &[n, 6],
    );
    let kv: Vec<f64> = (0..n)
        .flat_map(|_| [88.0, 0.0, 47.5, 0.0, 88.0, 31.5, 0.0, 0.0, 1.0])
        .collect();
    let k = Tensor::<f32>::from_f64s(&kv, &[n, 3, 3]);
    let flow =
        rigid_flow_from_transform(&depth_t, &RigidTransform::from_pose_vec(&truth), &k, Z_MIN);
    let tgt = warp(&src, &flow);
    let mut io: StateDict<f32> = BTreeMap::new();
    let put = |io: &mut StateDict<f32>, key: String, t: Tensor<f32>| {
        io.insert(key, StateEntry::Float(t));
    };
    for (name, t) in [
        ("tgt", &tgt),
        ("src", &src),
        ("depth_t", &depth_t),
        ("depth_s", &depth_s),
        ("pose", &truth),
        ("K", &k),
    ] {
        put(&mut io, format!("input.{name}"), t.clone());
    }
    // 5 starts per pair: zero, the truth, two perturbations, a far one
    let tv = truth.to_vec();
    let mut starts = Vec::new();
    let mut pairs = Vec::new();
    for (j, scale) in [0.0f32, 1.0, 1.0, 1.0, 1.0].iter().enumerate() {
        for i in 0..n {
            let mut p: [f32; 6] = std::array::from_fn(|a| tv[6 * i + a] * scale);
            let noise: [f32; 6] = match j {
                2 => [0.02, -0.01, 0.1, 0.002, 0.003, -0.001],
                3 => [-0.03, 0.02, -0.15, -0.004, 0.002, 0.002],
                4 => [0.2, 0.1, 0.5, 0.02, -0.03, 0.01],
                _ => [0.0; 6],
            };
            for a in 0..6 {
                p[a] += noise[a];
            }
            starts.extend(p);
            pairs.push(i);
        }
    }
    let m = pairs.len();
    let pick = |t: &Tensor<f32>| {
        let parts: Vec<Tensor<f32>> = pairs.iter().map(|&i| t.narrow(0, i, 1)).collect();
        Tensor::cat(&parts.iter().collect::<Vec<_>>(), 0)
    };
    let start = Tensor::from_vec(starts, &[m, 6]);
    put(&mut io, "align.start".into(), start.clone());
    put(
        &mut io,
        "align.pair".into(),
        Tensor::from_vec(pairs.iter().map(|&i| i as f32).collect(), &[m]),
    );
    let (bt, bs, bd, bk) = (pick(&tgt), pick(&src), pick(&depth_t), pick(&k));
    let base = cfg.pose_refinement().expect("cpu-small refines the pose");
    assert_eq!(
        (base.levels, base.iterations),
        (3, 5),
        "cpu-small's alignment settings"
    );
    for (prefix, rc) in [
        ("align", base),
        (
            "align_md",
            DirectAlignConfig {
                max_depth: 15.0,
                ..base
            },
        ),
    ] {
        let a = direct_align(&bt, &bs, &bd, &bk, &start, &rc);
        put(&mut io, format!("{prefix}.pose"), a.pose);
        put(
            &mut io,
            format!("{prefix}.cost_init"),
            Tensor::from_f64s(&a.cost_init, &[m]),
        );
        put(
            &mut io,
            format!("{prefix}.cost_final"),
            Tensor::from_f64s(&a.cost_final, &[m]),
        );
    }
    let rev: Vec<f32> = start
        .to_vec()
        .chunks(6)
        .flat_map(|p| resflow::train::pose_replay::reverse_motion(&std::array::from_fn(|a| p[a])))
        .collect();
    put(
        &mut io,
        "replay.reverse".into(),
        Tensor::from_vec(rev, &[m, 6]),
    );
    // the phase objectives with the refinement, on a perturbed tiny system
    let mut sys = build_system(&cfg).unwrap();
    perturb(&mut sys, 5);
    let t = BatchTensors {
        left_t: tgt.clone(),
        right_t: tgt.clone(),
        left_t1: src.clone(),
        right_t1: src.clone(),
        k: k.clone(),
        baseline: Tensor::from_f64s(&[0.54, 0.54], &[n]),
        disp: None,
        disp_valid: None,
        flow: None,
        flow_valid: None,
        pose: None,
    };
    for phase in [1u8, 2] {
        set_trainable(&mut sys, phase, &cfg);
        let parts = phase_objective_parts(&mut sys, phase, &t, (&depth_t, &depth_s), &cfg);
        // the terms (`loss` among them is the multi-scale objective alone), then the total
        // with the pose terms under its own name
        for (name, v) in &parts.terms {
            put(
                &mut io,
                format!("phase{phase}.{name}"),
                Tensor::from_f64s(&[*v], &[]),
            );
        }
        put(&mut io, format!("phase{phase}.total"), parts.loss.detach());
        put(&mut io, format!("phase{phase}.pose"), parts.pose.detach());
        let net = no_grad(|| {
            sys.posenet
                .forward(&Tensor::cat(&[&t.left_t, &t.left_t1], 1))
        });
        put(&mut io, format!("phase{phase}.net"), net);
        if phase == 1 {
            parts.loss.backward();
            let mut grads = Vec::new();
            sys.posenet.visit_params(&mut |name, p| {
                grads.push((
                    format!("phase1.grad.posenet.{name}"),
                    p.grad().expect("PoseNet trains"),
                ));
            });
            for (key, g) in grads {
                put(&mut io, key, g);
            }
        }
    }
    let mut meta = BTreeMap::new();
    meta.insert("config".to_string(), cfg.to_toml());
    meta.insert("case".to_string(), "pose_refine_tiny".to_string());
    save_checkpoint(
        dir.join("pose_refine_tiny.safetensors"),
        &mut sys,
        None,
        &meta,
    )
    .unwrap();
    write_safetensors(dir.join("pose_refine_tiny_io.safetensors"), &io, &meta).unwrap();
}

#[test]
#[ignore = "writes the crate's checkpoints for python/tests/test_parity.py (RESFLOW_TORCH_EXPORT, default target/torch_parity)"]
fn export_for_pytorch() {
    let dir = std::env::var_os("RESFLOW_TORCH_EXPORT")
        .map(PathBuf::from)
        .unwrap_or_else(|| manifest().join("target/torch_parity"));
    std::fs::create_dir_all(&dir).unwrap();
    for case in [
        "cpu_small_tiny",
        "switches_tiny",
        "refine_tiny",
        "cost_at_level_tiny",
    ] {
        export_case(case, &dir);
    }
    export_pose_refinement(&dir);
    for preset in ["paper", "cpu-small", "demo"] {
        export_losses(&dir, preset, preset, |_| {});
    }
    export_losses(&dir, "cpu-small-full-res", "cpu-small", |c| {
        c.residual_loss_full_resolution = true
    });
    println!("wrote {}", dir.display());
}
