//! Each network overfits one small batch with Adam: the loss falls by at least 90% — the whole
//! forward and backward path, the optimiser and train-mode BatchNorm working together.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{PoseNet, PoseNetConfig, PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig};
use resflow::nn::{Adam, AdamConfig, Module, Optimizer};
use resflow::tensor::Tensor;

fn rng(seed: u64) -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(seed)
}

/// Runs `steps` Adam steps of `loss(net)`; returns the losses.
fn fit<M: Module<f32>>(
    net: &mut M,
    lr: f64,
    steps: usize,
    mut loss: impl FnMut(&mut M) -> Tensor<f32>,
) -> Vec<f32> {
    let mut opt = Adam::new(AdamConfig::new(lr));
    let mut hist = Vec::with_capacity(steps);
    for _ in 0..steps {
        opt.zero_grad(net);
        let l = loss(net);
        hist.push(l.item());
        l.backward();
        opt.step(net);
    }
    hist
}

fn check(name: &str, hist: &[f32]) {
    let first = hist[0];
    let best_late = hist[hist.len() - 5..]
        .iter()
        .cloned()
        .fold(f32::MAX, f32::min);
    println!("{name}: loss {first} -> {best_late} ({} steps)", hist.len());
    assert!(
        hist.iter().all(|l| l.is_finite()),
        "{name}: non-finite loss"
    );
    assert!(
        best_late <= 0.1 * first,
        "{name}: loss fell only from {first} to {best_late}"
    );
}

#[test]
fn posenet_overfits_one_batch() {
    let mut net = PoseNet::<f32>::new(PoseNetConfig::tiny(), &mut rng(0));
    let x = Tensor::rand_uniform(&[2, 6, 32, 32], 0.0, 1.0, &mut rng(1));
    let target = Tensor::rand_uniform(&[2, 6], -0.05, 0.05, &mut rng(2));
    let hist = fit(&mut net, 3e-3, 150, |n| {
        n.forward(&x).sub(&target).square().mean().mul_scalar(1e4)
    });
    check("PoseNet", &hist);
}

#[test]
fn resflownet_overfits_one_batch() {
    let mut net = ResFlowNet::<f32>::new(ResFlowNetConfig::tiny(), &mut rng(0));
    net.train();
    let (h, w) = (24, 40);
    let x = Tensor::rand_uniform(&[2, 12, h, w], 0.0, 1.0, &mut rng(1));
    // a smooth target flow, in pixels of each scale
    let targets: Vec<Tensor<f32>> = (0..4)
        .map(|s| {
            let (hs, ws) = (h.div_ceil(1 << s), w.div_ceil(1 << s));
            let mut v = Vec::new();
            for b in 0..2 {
                for c in 0..2 {
                    for y in 0..hs {
                        for xx in 0..ws {
                            let u = xx as f32 / ws as f32;
                            let t = y as f32 / hs as f32;
                            let f = if c == 0 {
                                1.0 + u - 0.5 * t
                            } else {
                                -0.5 + t + 0.2 * b as f32
                            };
                            v.push(f * ws as f32 * 0.05);
                        }
                    }
                }
            }
            Tensor::from_vec(v, &[2, 2, hs, ws])
        })
        .collect();
    let hist = fit(&mut net, 1e-2, 150, |n| {
        let outs = n.forward(&x);
        let mut l = outs[0].sub(&targets[0]).square().mean();
        for s in 1..4 {
            l = l.add(&outs[s].sub(&targets[s]).square().mean());
        }
        l
    });
    check("ResFlowNet", &hist);
}

#[test]
fn psmnet_overfits_one_stereo_pair() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut rng(0));
    net.train();
    let (h, w) = (32, 64);
    let left = Tensor::rand_uniform(&[1, 3, h, w], 0.0, 1.0, &mut rng(1));
    // right(x) = left(x + 4): a true disparity of 4 px
    let mut r = vec![0f32; 3 * h * w];
    for c in 0..3 {
        for y in 0..h {
            for x in 0..w {
                r[(c * h + y) * w + x] = if x + 4 < w {
                    left.data()[(c * h + y) * w + x + 4]
                } else {
                    0.5
                };
            }
        }
    }
    let right = Tensor::from_vec(r, &[1, 3, h, w]);
    let gt = Tensor::full(&[1, h, w], 4.0f32);
    let cfg = net.config.loss_config();
    let hist = fit(&mut net, 1e-2, 120, |n| {
        let preds = n.forward(&left, &right);
        resflow::losses::disparity_loss(&preds, &gt, &cfg, None).0
    });
    check("PSMNet", &hist);
}
