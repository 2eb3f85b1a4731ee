//! PoseNet (SPEC §3): the camera motion between two frames from their concatenation.
//!
//! SfMLearner's pose network without BatchNorm: seven stride-2 convolutions with bias and
//! ReLU (padding (k−1)/2), a 1×1 convolution to 6 numbers per source frame, the mean over H
//! and W, times 0.01. Parameter names follow the PyTorch reference (`encoder.0.weight`,
//! `encoder.2.weight`, ..., `pred.weight`): the ReLUs take the odd indices of `encoder`.

use rand::Rng;

use crate::geometry::{CostVolumeConfig, local_cost_volume, local_cost_volume_coarse};
use crate::nn::{
    Conv2d, ConvOptions, GroupNorm, Layer, LeakyRelu, Module, Relu, Sequential, Visitor,
    WeightInit, child,
};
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
    /// Map the input images from [0, 1] to [−1, 1] (`2x − 1`) before the first convolution,
    /// as SfMLearner's and GeoNet's PoseNets see them; `false` feeds [0, 1] as the SPEC
    /// prints. **(choice)**
    pub input_centering: bool,
    /// Predict `p(I_t, I_{t+1}) = (f(I_t, I_{t+1}) − f(I_{t+1}, I_t)) / 2`, the network `f`
    /// run on the pair in both orders: the reversed pair then gets exactly the negated
    /// motion vector (the inverse motion to first order in the rotation), and no output can
    /// depend on the pair without depending on its order (an "average speed" read from how
    /// different the frames are is impossible). Twice PoseNet's cost. **(choice)**
    pub antisymmetric: bool,
    /// Append two channels of normalised pixel coordinates (x and y in [−1, 1], CoordConv)
    /// to the input, so the first layers can tell where a motion pattern is (the sign of the
    /// forward motion is the sign of the expansion *about the image centre*); `in_channels`
    /// counts the images only. **(choice)**
    pub coord_channels: bool,
    /// Initialisation of the convolutions (SPEC §3: Xavier-uniform, zero bias). **(choice)**
    pub init: WeightInit,
    /// Negative slope of the activations: 0 = ReLU (SPEC §3), else a leaky ReLU
    /// (`x` for x > 0, `slope·x` otherwise; FlowNet's 0.1), whose units cannot die — a
    /// ReLU unit whose input stays negative passes no gradient again. **(choice)**
    pub leaky_slope: f64,
    /// Group normalisation after every convolution with this many groups (the convolutions
    /// then have no bias, and the prediction layer starts at zero); 0 = none (SPEC §3). Normalised activations cannot shrink towards a
    /// constant, which is how the plain network collapses (README, "Why PoseNet predicts a
    /// constant"). **(choice)**
    pub group_norm: usize,
    /// A local matching-cost volume of `I_t` against `I_{t+1}`
    /// ([`crate::geometry::local_cost_volume`], `(2r+1)²` channels, no gradient) appended to
    /// the input: the displacement of each patch is then read off the input instead of being
    /// discovered by the first convolutions. `None` = the SPEC's 6 channels. **(choice)**
    pub cost_volume: Option<CostVolumeConfig>,
    /// Where the cost volume joins the network: `false` = the input (upsampled from its
    /// level `ℓ` to `H×W` by nearest neighbour, `(2r+1)²` more channels for the first
    /// convolution), `true` = the features of the first `ℓ` convolutions, which are at the
    /// volume's own resolution `H/2^ℓ × W/2^ℓ` (`(2r+1)²` more channels for convolution
    /// `ℓ + 1`), as FlowNetC's correlation joins its features. At `ℓ = 1` the 7×7 first
    /// convolution then sees 6 channels instead of 55 — the cost of a pose step
    /// (`resflow bench`, `posenet_cv_gn_fwd_bwd`). Needs `ℓ < channels.len()`. **(choice)**
    pub cost_volume_at_level: bool,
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
            input_centering: false,
            antisymmetric: false,
            coord_channels: false,
            init: WeightInit::XavierUniform,
            leaky_slope: 0.0,
            group_norm: 0,
            cost_volume: None,
            cost_volume_at_level: false,
        }
    }

    /// Channels divided by 4 (CPU teaching size), same kernels and depth.
    pub fn small() -> Self {
        PoseNetConfig {
            channels: vec![4, 8, 16, 32, 64, 64, 64],
            ..Self::full()
        }
    }

    /// The index of the convolution whose input the cost volume joins (0 = the input
    /// images; `ℓ` with [`PoseNetConfig::cost_volume_at_level`]).
    pub fn cost_volume_join(&self) -> usize {
        match (&self.cost_volume, self.cost_volume_at_level) {
            (Some(cv), true) => cv.level,
            _ => 0,
        }
    }

    /// A preset by name: `full`, `small` or `tiny`; `None` for another name.
    pub fn preset(name: &str) -> Option<Self> {
        match name {
            "full" => Some(Self::full()),
            "small" => Some(Self::small()),
            "tiny" => Some(Self::tiny()),
            _ => None,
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
    /// A network with `config.init` weights (SPEC §3: Xavier-uniform) and zero biases.
    pub fn new(config: PoseNetConfig, rng: &mut impl Rng) -> Self {
        assert_eq!(
            config.channels.len(),
            config.kernels.len(),
            "PoseNetConfig: one kernel size per conv"
        );
        assert!(
            !config.antisymmetric || (config.num_source == 1 && config.in_channels == 6),
            "PoseNetConfig: antisymmetric needs one source frame (6 input channels), got {} sources, {} channels",
            config.num_source,
            config.in_channels
        );
        let opts = ConvOptions::default().init(config.init);
        assert!(
            (0.0..1.0).contains(&config.leaky_slope),
            "PoseNetConfig: leaky_slope must be in [0, 1), got {}",
            config.leaky_slope
        );
        if let (Some(cv), true) = (&config.cost_volume, config.cost_volume_at_level) {
            assert!(
                cv.level < config.channels.len(),
                "PoseNetConfig: a cost volume at level {} joins the features of convolution {}, but there are {} convolutions",
                cv.level,
                cv.level,
                config.channels.len()
            );
        }
        let mut encoder = Sequential::new();
        let mut c = config.in_channels + if config.coord_channels { 2 } else { 0 };
        for (i, (&co, &k)) in config.channels.iter().zip(&config.kernels).enumerate() {
            if i == config.cost_volume_join() {
                c += config.cost_volume.map_or(0, |cv| cv.channels());
            }
            let conv = opts.stride(2).padding((k - 1) / 2);
            if config.group_norm > 0 {
                encoder = encoder
                    .push(Conv2d::new(c, co, k, conv.bias(false), rng))
                    .push(GroupNorm::new(config.group_norm, co));
            } else {
                encoder = encoder.push(Conv2d::new(c, co, k, conv, rng));
            }
            encoder = if config.leaky_slope > 0.0 {
                encoder.push(LeakyRelu {
                    slope: config.leaky_slope,
                })
            } else {
                encoder.push(Relu)
            };
            c = co;
        }
        // with group norm the features have unit scale whatever the weights, so a Xavier
        // prediction layer would start at motions of ±1 m and ±1 rad: it starts at zero
        let pred_init = if config.group_norm > 0 {
            WeightInit::Zeros
        } else {
            config.init
        };
        let pred = Conv2d::new(c, 6 * config.num_source, 1, opts.init(pred_init), rng);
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
        if !self.config.antisymmetric {
            return self.network(x);
        }
        // the frames in the other order: the target's 3 channels after the sources'
        let swapped = Tensor::cat(&[&x.narrow(1, c - 3, 3), &x.narrow(1, 0, c - 3)], 1);
        let both = self.network(&Tensor::cat(&[x, &swapped], 0));
        both.narrow(0, 0, n)
            .sub(&both.narrow(0, n, n))
            .mul_scalar(0.5)
    }

    /// `f` on `n` image pairs in [0, 1]: the extra input channels, the convolutions, the
    /// mean over H and W and the output scale.
    fn network(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let [n, _, h, w] = x.dims::<4>("PoseNet::forward");
        let images = if self.config.input_centering {
            x.mul_scalar(2.0).add_scalar(-1.0)
        } else {
            x.clone()
        };
        // the two frames the cost volume matches (target first, source last)
        let c = self.config.in_channels;
        let frames = || (x.narrow(1, 0, 3), x.narrow(1, c - 3, 3));
        let join = self.config.cost_volume_join();
        if let Some(cv) = self
            .config
            .cost_volume
            .filter(|cv| join == 0 && cv.level == 1)
        {
            // the volume's nearest ×2 upsampling under the stride-2 first convolution is a
            // stride-1 convolution of the volume itself (`Tensor::conv2d_nearest_up`)
            let (tgt, src) = frames();
            let volume = local_cost_volume_coarse(&tgt, &src, &cv);
            let first = self.first_conv_folded(&images, &volume, n, h, w);
            let features = self.encoder.forward_range(&first, 1..self.encoder.len());
            return self.predict(&features, n);
        }
        let mut parts = vec![images];
        if let (Some(cv), 0) = (&self.config.cost_volume, join) {
            let (tgt, src) = frames();
            parts.push(local_cost_volume(&tgt, &src, cv));
        }
        if self.config.coord_channels {
            parts.push(coordinate_planes(n, h, w));
        }
        let x = if parts.len() == 1 {
            parts.swap_remove(0)
        } else {
            Tensor::cat(&parts.iter().collect::<Vec<_>>(), 1)
        };
        let features = match &self.config.cost_volume {
            Some(cv) if join > 0 => {
                // the first `join` blocks (conv[, group norm], activation each), then the
                // volume at their resolution
                let per_block = self.encoder.len() / self.config.channels.len();
                let early = self.encoder.forward_range(&x, 0..join * per_block);
                let (tgt, src) = frames();
                let volume = local_cost_volume_coarse(&tgt, &src, cv);
                assert_eq!(
                    early.shape()[2..],
                    volume.shape()[2..],
                    "PoseNet::forward: features {:?} after {join} convolutions and cost volume {:?} differ in size (H and W must be divisible by 2^{join})",
                    early.shape(),
                    volume.shape()
                );
                let joined = Tensor::cat(&[&early, &volume], 1);
                self.encoder
                    .forward_range(&joined, join * per_block..self.encoder.len())
            }
            _ => self.encoder.forward(&x),
        };
        self.predict(&features, n)
    }

    /// The prediction layer, the mean over H and W and the output scale: `(n, 6·num_source)`.
    fn predict(&mut self, features: &Tensor<T>, n: usize) -> Tensor<T> {
        let p = self.pred.forward(features);
        p.mean_axes(&[2, 3], false)
            .mul_scalar(self.config.output_scale)
            .reshape(&[n, 6 * self.config.num_source])
    }

    /// The first convolution (stride 2) on `[images | up₂(volume) | coordinates]` without
    /// building the upsampled volume: its weight split by input channels, the images' (and
    /// coordinates') part as a stride-2 convolution at `H×W`, the volume's part as
    /// [`Tensor::conv2d_nearest_up`] of the volume at `H/2×W/2` — the same sum, 16 instead of
    /// 49 taps per volume channel at a 7×7 kernel. `images (n, in_channels, h, w)`, `volume
    /// (n, (2r+1)², h/2, w/2)`; output `(n, channels[0], h/2, w/2)`, before its norm and
    /// activation.
    fn first_conv_folded(
        &mut self,
        images: &Tensor<T>,
        volume: &Tensor<T>,
        n: usize,
        h: usize,
        w: usize,
    ) -> Tensor<T> {
        let (mut weight, mut bias) = (None, None);
        self.encoder.visit_params(&mut |name, t| match name {
            "0.weight" => weight = Some(t.clone()),
            "0.bias" => bias = Some(t.clone()),
            _ => {}
        });
        let weight = weight.expect("PoseNet: the encoder starts with a convolution");
        let [_, _, k, _] = weight.dims::<4>("PoseNet::forward");
        let c_img = self.config.in_channels;
        let c_vol = volume.shape()[1];
        let (x, w_img) = if self.config.coord_channels {
            (
                Tensor::cat(&[images, &coordinate_planes(n, h, w)], 1),
                Tensor::cat(
                    &[
                        &weight.narrow(1, 0, c_img),
                        &weight.narrow(1, c_img + c_vol, 2),
                    ],
                    1,
                ),
            )
        } else {
            (images.clone(), weight.narrow(1, 0, c_img))
        };
        let p = (k - 1) / 2;
        x.conv2d(&w_img, bias.as_ref(), [2, 2], [p, p], [1, 1])
            .add(&volume.conv2d_nearest_up(&weight.narrow(1, c_img, c_vol), None, 2, p))
    }
}

/// (n, 2, h, w): x and y of every pixel centre, normalised to [−1, 1] across the image.
fn coordinate_planes<T: Element>(n: usize, h: usize, w: usize) -> Tensor<T> {
    let norm = |i: usize, len: usize| {
        if len > 1 {
            2.0 * i as f64 / (len - 1) as f64 - 1.0
        } else {
            0.0
        }
    };
    let mut data = Vec::with_capacity(n * 2 * h * w);
    for _ in 0..n {
        for _ in 0..h {
            data.extend((0..w).map(|x| norm(x, w)));
        }
        for y in 0..h {
            data.extend(std::iter::repeat_n(norm(y, h), w));
        }
    }
    Tensor::from_f64s(&data, &[n, 2, h, w])
}

impl<T: Element> Module<T> for PoseNet<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.encoder.visit(&child(prefix, "encoder"), v);
        self.pred.visit(&child(prefix, "pred"), v);
    }
}
