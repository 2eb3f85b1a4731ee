//! Gradient checks in f64 through whole tiny networks (central differences along random
//! directions vs the tape) w.r.t. the input — every layer's backward is on the path — and
//! the cost volume's own backward exactly.
//!
//! The networks run in eval mode here: in training mode, BatchNorm layers that see only two
//! values per channel (ResFlowNet's 1/64 stage at batch 2, PSMNet's largest SPP pool) are
//! so curved that central differences are meaningless. Training-mode gradients are checked
//! against PyTorch's instead (`models_*_fixture.rs`, f64 to 1e-8).

use std::cell::RefCell;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{
    PoseNet, PoseNetConfig, PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig, concat_cost_volume,
};
use resflow::nn::Module;
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck};

fn opts() -> GradcheckOptions {
    GradcheckOptions {
        tol: 1e-5,
        ..GradcheckOptions::directional(3)
    }
}

fn rand(shape: &[usize], seed: u64) -> Tensor<f64> {
    Tensor::rand_uniform(shape, 0.0, 1.0, &mut ChaCha8Rng::seed_from_u64(seed))
}

#[test]
fn cost_volume_backward_is_exact() {
    let l = rand(&[2, 3, 2, 5], 1);
    let r = rand(&[2, 3, 2, 5], 2);
    let rep = gradcheck(
        |x| concat_cost_volume(&x[0], &x[1], 7),
        &[l, r],
        &GradcheckOptions::default(),
    )
    .unwrap();
    assert!(rep.checked > 0);
}

#[test]
fn posenet_input_gradient() {
    let net = RefCell::new(PoseNet::<f64>::new(
        PoseNetConfig::tiny(),
        &mut ChaCha8Rng::seed_from_u64(0),
    ));
    let x = rand(&[2, 6, 12, 20], 3);
    gradcheck(
        |x| net.borrow_mut().forward(&x[0]).mul_scalar(100.0),
        &[x],
        &opts(),
    )
    .unwrap();
}

#[test]
fn resflownet_input_gradient() {
    let mut n = ResFlowNet::<f64>::new(ResFlowNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(0));
    n.eval();
    let net = RefCell::new(n);
    let x = rand(&[2, 12, 20, 28], 4);
    gradcheck(
        |x| {
            let outs = net.borrow_mut().forward(&x[0]);
            let parts: Vec<Tensor<f64>> = outs.iter().map(|o| o.reshape(&[o.numel()])).collect();
            let refs: Vec<&Tensor<f64>> = parts.iter().collect();
            Tensor::cat(&refs, 0)
        },
        &[x],
        &opts(),
    )
    .unwrap();
}

#[test]
fn psmnet_input_gradient() {
    let mut n = PsmNet::<f64>::new(PsmNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(0));
    n.eval();
    let net = RefCell::new(n);
    let l = rand(&[1, 3, 32, 64], 5);
    let r = rand(&[1, 3, 32, 64], 6);
    gradcheck(
        |x| {
            let outs = net.borrow_mut().forward(&x[0], &x[1]);
            Tensor::cat(&outs.iter().collect::<Vec<_>>(), 1)
        },
        &[l, r],
        &opts(),
    )
    .unwrap();
}

/// PSMNet with StereoNet's refinement (`stereo_refinement = "edge"`): the gradient through
/// the refinement's convs, the warp of the right image by d̂ and the residual sum. Its last
/// conv is set away from zero (it starts at zero) so that every refinement layer is on the
/// path.
#[test]
fn psmnet_with_refinement_input_gradient() {
    use resflow::models::RefinementConfig;
    let cfg = PsmNetConfig {
        refinement: Some(RefinementConfig {
            channels: 3,
            dilations: vec![1, 2],
        }),
        ..PsmNetConfig::tiny()
    };
    let mut n = PsmNet::<f64>::new(cfg, &mut ChaCha8Rng::seed_from_u64(0));
    n.eval();
    let head = &mut n.refinement.as_mut().unwrap().head;
    let k = head.weight.shape().to_vec();
    head.weight
        .assign_values(rand(&k, 9).mul_scalar(0.2).data());
    // the refined disparity stays positive (away from the output ReLU's kink): + 2 px bias
    head.bias.as_mut().unwrap().assign_values(&[2.0]);
    let net = RefCell::new(n);
    let l = rand(&[1, 3, 32, 64], 5);
    let r = rand(&[1, 3, 32, 64], 6);
    gradcheck(
        |x| net.borrow_mut().forward(&x[0], &x[1])[0].clone(),
        &[l, r],
        &opts(),
    )
    .unwrap();
}

/// The PoseNet departures that keep its features alive (README, "Why PoseNet predicts a
/// constant"): group norm, leaky ReLU, centred input, coordinate channels and the
/// antisymmetric form, through the whole network. (The cost-volume input is a constant of
/// the images, outside the tape, so it is left out here.)
#[test]
fn posenet_variants_input_gradient() {
    let cfg = PoseNetConfig {
        group_norm: 4,
        leaky_slope: 0.1,
        input_centering: true,
        coord_channels: true,
        antisymmetric: true,
        ..PoseNetConfig::tiny()
    };
    let net = RefCell::new(PoseNet::<f64>::new(cfg, &mut ChaCha8Rng::seed_from_u64(0)));
    let x = rand(&[2, 6, 12, 20], 5);
    gradcheck(
        |x| net.borrow_mut().forward(&x[0]).mul_scalar(100.0),
        &[x],
        &opts(),
    )
    .unwrap();
}
