//! PoseNet (SPEC §3): the camera motion between two frames from their concatenation.
//!
//! SfMLearner's pose network without BatchNorm: seven stride-2 convolutions with bias and
//! ReLU (padding (k−1)/2), a 1×1 convolution to 6 numbers per source frame, the mean over H
//! and W, times 0.01. Parameter names follow the PyTorch reference (`encoder.0.weight`,
//! `encoder.2.weight`, ..., `pred.weight`): the ReLUs take the odd indices of `encoder`.

use rand::Rng;

use crate::nn::{Conv2d, ConvOptions, Layer, Module, Relu, Sequential, Visitor, WeightInit, child};
use crate::tensor::{Element, Tensor};

/// PoseNet's sizes. [`PoseNetConfig::full`] is the paper's network (1,586,774 parameters).
#[derive(Clone, Debug, PartialEq)]
pub struct PoseNetConfig {
    /// Input channels: 3 per frame, target first (6).
    pub in_channels: usize,
    /// Output channels of the stride-2 convolutions (16, 32, 64, 128, 256, 256, 256).
    pub channels: Vec<usize>,
    /// Their kernel sizes (7, 5, 3, 3, 3, 3, 3); padding is (k−1)/2.
    pub kernels: Vec<usize>,
    /// Source frames per sample; the output has 6 numbers each (1).
    pub num_source: usize,
    /// Factor applied to the averaged prediction (0.01, as SfMLearner).
    pub output_scale: f64,
}

impl PoseNetConfig {
    /// The paper's PoseNet: 1,586,774 parameters.
    pub fn full() -> Self {
        PoseNetConfig {
            in_channels: 6,
            channels: vec![16, 32, 64, 128, 256, 256, 256],
            kernels: vec![7, 5, 3, 3, 3, 3, 3],
            num_source: 1,
            output_scale: 0.01,
        }
    }

    /// Channels divided by 4 (CPU teaching size), same kernels and depth.
    pub fn small() -> Self {
        PoseNetConfig {
            channels: vec![4, 8, 16, 32, 64, 64, 64],
            ..Self::full()
        }
    }

    /// The fixture size: every layer of the full network at a few thousand parameters.
    pub fn tiny() -> Self {
        PoseNetConfig {
            channels: vec![4, 4, 8, 8, 8, 8, 8],
            ..Self::full()
        }
    }
}

/// PoseNet: (N, 6, H, W) = cat(I_t, I_{t+1}) → (N, 6·num_source) = [tx, ty, tz, rx, ry, rz]
/// (target → source). Each stride-2 conv gives ⌈n/2⌉, so any H, W ≥ 1 work.
pub struct PoseNet<T: Element = f32> {
    /// The configuration it was built with.
    pub config: PoseNetConfig,
    /// conv, ReLU, conv, ReLU, ... (PyTorch `encoder`).
    pub encoder: Sequential<T>,
    /// The 1×1 prediction conv (PyTorch `pred`).
    pub pred: Conv2d<T>,
}

impl<T: Element> PoseNet<T> {
    /// A network with Xavier-uniform weights and zero biases (SPEC §3).
    pub fn new(config: PoseNetConfig, rng: &mut impl Rng) -> Self {
        assert_eq!(
            config.channels.len(),
            config.kernels.len(),
            "PoseNetConfig: one kernel size per conv"
        );
        let opts = ConvOptions::default().init(WeightInit::XavierUniform);
        let mut encoder = Sequential::new();
        let mut c = config.in_channels;
        for (&co, &k) in config.channels.iter().zip(&config.kernels) {
            encoder = encoder
                .push(Conv2d::new(
                    c,
                    co,
                    k,
                    opts.stride(2).padding((k - 1) / 2),
                    rng,
                ))
                .push(Relu);
            c = co;
        }
        let pred = Conv2d::new(c, 6 * config.num_source, 1, opts, rng);
        PoseNet {
            config,
            encoder,
            pred,
        }
    }

    /// The pose vector(s), (N, 6·num_source).
    pub fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let [n, c, _, _] = x.dims::<4>("PoseNet::forward");
        assert_eq!(
            c, self.config.in_channels,
            "PoseNet::forward: expected {} input channels, got {c}",
            self.config.in_channels
        );
        let p = self.pred.forward(&self.encoder.forward(x));
        p.mean_axes(&[2, 3], false)
            .mul_scalar(self.config.output_scale)
            .reshape(&[n, 6 * self.config.num_source])
    }
}

impl<T: Element> Module<T> for PoseNet<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.encoder.visit(&child(prefix, "encoder"), v);
        self.pred.visit(&child(prefix, "pred"), v);
    }
}
