//! Output shapes at several input sizes, including sizes that are not multiples of 64
//! (ResFlowNet, PoseNet) or that make PSMNet's SPP pools clamp; plus the input checks.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{
    PoseNet, PoseNetConfig, PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig, bench,
};
use resflow::nn::{Layer, Module};
use resflow::tensor::{Tensor, no_grad};

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(0)
}

fn input(shape: &[usize]) -> Tensor<f32> {
    Tensor::rand_uniform(shape, 0.0, 1.0, &mut ChaCha8Rng::seed_from_u64(1))
}

#[test]
fn posenet_gives_one_pose_per_sample_at_any_size() {
    let mut net = PoseNet::<f32>::new(PoseNetConfig::small(), &mut rng());
    for (n, h, w) in [(1, 64, 64), (2, 13, 21), (3, 128, 416), (1, 1, 1)] {
        let y = no_grad(|| net.forward(&input(&[n, 6, h, w])));
        assert_eq!(y.shape(), &[n, 6], "input {h}x{w}");
        assert!(y.all_finite());
    }
}

#[test]
fn resflownet_flows_have_the_four_scales_at_sizes_not_divisible_by_64() {
    let mut net = ResFlowNet::<f32>::new(ResFlowNetConfig::tiny(), &mut rng());
    net.eval();
    let ceil = |n: usize, k: usize| n.div_ceil(k);
    for (n, h, w) in [
        (1, 64, 64),
        (2, 28, 44),
        (1, 13, 21),
        (1, 100, 37),
        (1, 1, 1),
    ] {
        let outs = no_grad(|| net.forward(&input(&[n, 12, h, w])));
        assert_eq!(outs.len(), 4);
        for (s, o) in outs.iter().enumerate() {
            let k = 1 << s;
            assert_eq!(
                o.shape(),
                &[n, 2, ceil(h, k), ceil(w, k)],
                "input {h}x{w}, scale 1/{k}"
            );
            assert!(o.all_finite());
        }
    }
    // training mode (batch statistics) at an odd size
    net.train();
    let outs = net.forward(&input(&[2, 12, 36, 52]));
    assert_eq!(outs[3].shape(), &[2, 2, 5, 7]);
    resflow::tensor::clear_tape::<f32>();
}

#[test]
fn resflownet_small_preset_runs_at_the_teaching_size() {
    let mut net = ResFlowNet::<f32>::new(ResFlowNetConfig::small(), &mut rng());
    net.eval();
    let outs = no_grad(|| net.forward(&input(&[1, 12, 64, 208])));
    assert_eq!(outs[0].shape(), &[1, 2, 64, 208]);
    assert_eq!(outs[3].shape(), &[1, 2, 8, 26]);
}

#[test]
fn psmnet_gives_one_disparity_per_hourglass_in_training_and_one_in_eval() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut rng());
    for (h, w) in [(32, 64), (16, 32), (48, 80)] {
        net.eval();
        let d = no_grad(|| net.forward(&input(&[1, 3, h, w]), &input(&[1, 3, h, w])));
        assert_eq!(d.len(), 1);
        assert_eq!(d[0].shape(), &[1, 1, h, w]);
        let (lo, hi) = d[0]
            .data()
            .iter()
            .fold((f32::MAX, f32::MIN), |(a, b), &v| (a.min(v), b.max(v)));
        assert!(
            lo >= -1e-3 && hi <= 15.0 + 1e-3,
            "disparity in [0, maxdisp-1]: {lo} {hi}"
        );
    }
    net.train();
    let d = no_grad(|| net.forward(&input(&[2, 3, 32, 64]), &input(&[2, 3, 32, 64])));
    assert_eq!(d.len(), 3);
    assert!(d.iter().all(|x| x.shape() == [2, 1, 32, 64]));
}

/// The refinement (`stereo_refinement = "edge"`): one more output in training mode, the
/// refined one alone in eval mode, `refinement.*` names, and — its last conv at zero — the
/// refined disparity equal to ReLU of the unrefined one before training.
#[test]
fn psmnet_refinement_adds_one_output_and_starts_as_the_identity() {
    use resflow::models::RefinementConfig;
    let plain_cfg = PsmNetConfig::tiny();
    let cfg = PsmNetConfig {
        refinement: Some(RefinementConfig {
            channels: 4,
            dilations: vec![1, 2],
        }),
        ..plain_cfg.clone()
    };
    assert_eq!(cfg.weights(), vec![0.5, 0.7, 1.0, 1.0]);
    let mut net = PsmNet::<f32>::new(cfg, &mut rng());
    // the same seed builds the same PSMNet part: the refinement is made after it
    let mut plain = PsmNet::<f32>::new(plain_cfg, &mut rng());
    let names: Vec<String> = net.named_parameters().into_iter().map(|(n, _)| n).collect();
    assert!(names.contains(&"refinement.conv0.0.weight".to_string()));
    assert!(names.contains(&"refinement.blocks.1.conv2.1.weight".to_string()));
    assert!(names.contains(&"refinement.head.bias".to_string()));
    let (l, r) = (input(&[2, 3, 32, 64]), input(&[2, 3, 32, 64]));
    // eval first: a training-mode forward moves the BatchNorm statistics
    net.eval();
    plain.eval();
    let d = no_grad(|| net.forward(&l, &r));
    let p = no_grad(|| plain.forward(&l, &r));
    assert_eq!(d.len(), 1);
    assert_eq!(d[0].data(), p[0].relu().data());
    net.train();
    let d = no_grad(|| net.forward(&l, &r));
    assert_eq!(d.len(), 4);
    assert!(d.iter().all(|x| x.shape() == [2, 1, 32, 64]));
    assert_eq!(d[3].data(), d[2].relu().data());
}

#[test]
fn psmnet_small_preset_runs_at_208x64() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::small(), &mut rng());
    net.eval();
    let d = no_grad(|| net.forward(&input(&[1, 3, 64, 208]), &input(&[1, 3, 64, 208])));
    assert_eq!(d[0].shape(), &[1, 1, 64, 208]);
}

#[test]
#[should_panic(expected = "multiples of 16")]
fn psmnet_rejects_sizes_not_divisible_by_16() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut rng());
    net.eval();
    no_grad(|| net.forward(&input(&[1, 3, 30, 64]), &input(&[1, 3, 30, 64])));
}

#[test]
fn bench_harness_produces_one_row_per_workload_and_resolution() {
    let opts = bench::BenchOptions {
        resolutions: vec![(64, 32), (32, 16)],
        batch: 2,
        warmup: 0,
        iters: 1,
        only: None,
        nets: bench::BenchNets::tiny(),
        seed: 0,
    };
    let rows = bench::run_benchmarks(&opts);
    assert_eq!(rows.len(), 14);
    assert_eq!(rows[0].name, "posenet_fwd");
    assert_eq!(rows[0].resolution, "64x32");
    assert!(
        rows.iter()
            .all(|r| r.median_ms > 0.0 && r.min_ms <= r.median_ms && r.peak_rss_mb > 0.0)
    );
    assert_eq!(
        resflow::tensor::tape_len::<f32>(),
        0,
        "a workload left a graph behind"
    );
}

/// The reference suite (slow; run by hand):
/// `RESFLOW_BENCH_ONLY=posenet_fwd,stereo_fwd RESFLOW_BENCH_RES=208x64 cargo test --test models_shapes -- --ignored --nocapture`.
#[test]
#[ignore]
fn bench_reference_suite() {
    let mut opts = bench::BenchOptions::default();
    if let Ok(only) = std::env::var("RESFLOW_BENCH_ONLY") {
        opts.only = Some(only.split(',').map(str::to_string).collect());
    }
    if let Ok(res) = std::env::var("RESFLOW_BENCH_RES") {
        opts.resolutions = res
            .split(',')
            .map(|r| {
                let (w, h) = r.split_once('x').expect("WxH");
                (w.parse().unwrap(), h.parse().unwrap())
            })
            .collect();
    }
    for r in bench::run_benchmarks(&opts) {
        println!(
            "{:20} {:>8} median {:9.1} ms  min {:9.1} ms  peak RSS {:7.0} MB",
            r.name, r.resolution, r.median_ms, r.min_ms, r.peak_rss_mb
        );
    }
}

/// The antisymmetric PoseNet gives a reversed pair exactly the negated motion vector, and its
/// cost-volume and coordinate inputs widen only the first convolution.
#[test]
fn posenet_antisymmetric_reverses_exactly_and_extra_inputs_widen_the_first_layer() {
    use resflow::geometry::CostVolumeConfig;
    let cfg = PoseNetConfig {
        antisymmetric: true,
        group_norm: 4,
        coord_channels: true,
        cost_volume: Some(CostVolumeConfig {
            radius: 2,
            level: 1,
            temperature: 0.02,
        }),
        ..PoseNetConfig::small()
    };
    let mut net = PoseNet::<f32>::new(cfg, &mut rng());
    // with group norm the prediction layer starts at zero (every motion 0): give it weights
    assert!(net.pred.weight.data().iter().all(|w| *w == 0.0));
    let mut r = rng();
    let w = Tensor::<f32>::rand_uniform(net.pred.weight.shape(), -0.1, 0.1, &mut r);
    net.pred.weight.assign_values(w.data());
    let a = Tensor::<f32>::rand_uniform(&[2, 3, 16, 32], 0.0, 1.0, &mut r);
    let b = Tensor::<f32>::rand_uniform(&[2, 3, 16, 32], 0.0, 1.0, &mut r);
    let fwd = net.forward(&Tensor::cat(&[&a, &b], 1));
    let bwd = net.forward(&Tensor::cat(&[&b, &a], 1));
    assert_eq!(fwd.shape(), &[2, 6]);
    for (f, g) in fwd.data().iter().zip(bwd.data()) {
        assert_eq!(*f, -*g, "reversed pair: {f} vs {g}");
    }
    assert!(
        fwd.data().iter().any(|v| *v != 0.0),
        "the motion is not identically zero"
    );
    // 6 image + 25 cost-volume + 2 coordinate channels into the first 7×7 convolution
    let state = resflow::nn::state_dict(&mut net);
    assert_eq!(state["encoder.0.weight"].shape(), vec![4, 33, 7, 7]);
    assert!(
        !state.contains_key("encoder.0.bias"),
        "no conv bias before group norm"
    );
    assert_eq!(
        state["encoder.1.weight"].shape(),
        vec![4],
        "group norm right after the first convolution"
    );
}

/// With `cost_volume_at_level` the volume joins the features of the first `ℓ` convolutions
/// (no upsampling): the first convolution sees only the images, convolution `ℓ + 1` the
/// volume's channels more; the output keeps its shape and the antisymmetric form its exact
/// reversal; the parameters before and after the join both get gradients.
#[test]
fn posenet_cost_volume_at_its_level_widens_the_convolution_after_it() {
    use resflow::geometry::CostVolumeConfig;
    use resflow::nn::Module;
    for level in [1, 2] {
        let cfg = PoseNetConfig {
            antisymmetric: true,
            group_norm: 4,
            cost_volume: Some(CostVolumeConfig::new(2, level)),
            cost_volume_at_level: true,
            ..PoseNetConfig::small()
        };
        let mut net = PoseNet::<f32>::new(cfg, &mut rng());
        let state = resflow::nn::state_dict(&mut net);
        // conv, group norm, ReLU per block: block ℓ's convolution is encoder.{3ℓ}
        assert_eq!(state["encoder.0.weight"].shape(), vec![4, 6, 7, 7]);
        let joined = &state[&format!("encoder.{}.weight", 3 * level)];
        let before = [4, 8][level - 1];
        assert_eq!(joined.shape()[1], before + 25, "level {level}");
        let mut r = rng();
        let w = Tensor::<f32>::rand_uniform(net.pred.weight.shape(), -0.1, 0.1, &mut r);
        net.pred.weight.assign_values(w.data());
        let a = Tensor::<f32>::rand_uniform(&[2, 3, 16, 32], 0.0, 1.0, &mut r);
        let b = Tensor::<f32>::rand_uniform(&[2, 3, 16, 32], 0.0, 1.0, &mut r);
        net.train();
        net.zero_grad();
        let fwd = net.forward(&Tensor::cat(&[&a, &b], 1));
        fwd.square().sum().backward();
        let bwd = net.forward(&Tensor::cat(&[&b, &a], 1));
        assert_eq!(fwd.shape(), &[2, 6]);
        for (f, g) in fwd.data().iter().zip(bwd.data()) {
            assert_eq!(*f, -*g, "level {level}, reversed pair: {f} vs {g}");
        }
        for name in [
            "encoder.0.weight".to_string(),
            format!("encoder.{}.weight", 3 * level),
        ] {
            let mut grads = Vec::new();
            net.visit_params(&mut |n, p| {
                if n == name {
                    grads = p.grad().map(|g| g.data().to_vec()).unwrap_or_default();
                }
            });
            assert!(
                grads.iter().any(|g| *g != 0.0),
                "level {level}: {name} has no gradient"
            );
        }
    }
}

#[test]
#[should_panic(expected = "joins the features of convolution 7")]
fn posenet_refuses_a_cost_volume_level_past_its_convolutions() {
    let cfg = PoseNetConfig {
        cost_volume: Some(resflow::geometry::CostVolumeConfig::new(1, 7)),
        cost_volume_at_level: true,
        ..PoseNetConfig::tiny()
    };
    let _ = PoseNet::<f32>::new(cfg, &mut rng());
}

/// A cost volume at level 1 joining the input: PoseNet computes its first convolution on the
/// volume at half resolution (`Tensor::conv2d_nearest_up`) instead of on the volume upsampled
/// to `H×W`. Same output and same gradients (f64, within rounding) as the definition — the
/// first convolution on `cat(images, up₂(volume), coordinates)` — with and without the
/// coordinate channels and the bias (group norm has none).
#[test]
fn posenet_first_convolution_on_the_coarse_volume_is_the_upsampled_definition() {
    use resflow::geometry::{CostVolumeConfig, local_cost_volume};
    for (coord, gn) in [(false, 4), (true, 0), (true, 4)] {
        let cfg = PoseNetConfig {
            coord_channels: coord,
            group_norm: gn,
            input_centering: true,
            cost_volume: Some(CostVolumeConfig::new(2, 1)),
            ..PoseNetConfig::tiny()
        };
        let mut net = PoseNet::<f64>::new(cfg, &mut rng());
        let mut r = rng();
        let w = Tensor::<f64>::rand_uniform(net.pred.weight.shape(), -0.5, 0.5, &mut r);
        net.pred.weight.assign_values(w.data());
        let a = Tensor::<f64>::rand_uniform(&[2, 3, 16, 24], 0.0, 1.0, &mut r);
        let b = Tensor::<f64>::rand_uniform(&[2, 3, 16, 24], 0.0, 1.0, &mut r);
        let x = Tensor::cat(&[&a, &b], 1);
        let cot = Tensor::<f64>::rand_uniform(&[2, 6], -1.0, 1.0, &mut r);
        let grads = |net: &mut PoseNet<f64>| {
            let mut g = Vec::new();
            net.visit_params(&mut |n, p| {
                g.push((
                    n.to_string(),
                    p.grad().map(|t| t.data().to_vec()).unwrap_or_default(),
                ))
            });
            g
        };
        net.zero_grad();
        let fast = net.forward(&x);
        fast.mul(&cot).sum().backward();
        let fast_grads = grads(&mut net);
        // the definition: the volume upsampled, concatenated, the whole encoder
        net.zero_grad();
        let mut parts = vec![
            x.mul_scalar(2.0).add_scalar(-1.0),
            local_cost_volume(&a, &b, &CostVolumeConfig::new(2, 1)),
        ];
        if coord {
            let (h, w) = (16, 24);
            let xs: Vec<f64> = (0..w)
                .map(|j| 2.0 * j as f64 / (w - 1) as f64 - 1.0)
                .collect();
            let ys: Vec<f64> = (0..h)
                .map(|i| 2.0 * i as f64 / (h - 1) as f64 - 1.0)
                .collect();
            let mut planes = Vec::new();
            for _ in 0..2 {
                planes.extend((0..h).flat_map(|_| xs.clone()));
                planes.extend((0..h).flat_map(|i| vec![ys[i]; w]));
            }
            parts.push(Tensor::from_vec(planes, &[2, 2, h, w]));
        }
        let joined = Tensor::cat(&parts.iter().collect::<Vec<_>>(), 1);
        let features = net.encoder.forward(&joined);
        let slow = net
            .pred
            .forward(&features)
            .mean_axes(&[2, 3], false)
            .mul_scalar(net.config.output_scale)
            .reshape(&[2, 6]);
        slow.mul(&cot).sum().backward();
        let slow_grads = grads(&mut net);
        for (f, s) in fast.data().iter().zip(slow.data()) {
            assert!(
                (f - s).abs() <= 1e-12 * (1.0 + s.abs()),
                "coord {coord}, gn {gn}: {f} vs {s}"
            );
        }
        assert_eq!(fast_grads.len(), slow_grads.len());
        for ((name, f), (_, s)) in fast_grads.iter().zip(&slow_grads) {
            assert_eq!(f.len(), s.len(), "{name}");
            assert!(
                f.iter().any(|v| *v != 0.0) || s.iter().all(|v| *v == 0.0),
                "{name}"
            );
            for (a, b) in f.iter().zip(s) {
                assert!(
                    (a - b).abs() <= 1e-10 * (1.0 + b.abs()),
                    "coord {coord}, gn {gn}, {name}: {a} vs {b}"
                );
            }
        }
    }
}
