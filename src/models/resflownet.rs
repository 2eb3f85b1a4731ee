//! ResFlowNet (SPEC §5): the residual flow of dynamic objects, from the target and source
//! frames, the rigidly warped source, the rigid flow and the rigid photometric error.
//!
//! GeoNet's flow network, as the PyTorch reference `models.py` builds it:
//! - encoder: a 7×7 stride-2 conv (12 → 64) + BN + ReLU, a 3×3 stride-2 max-pool (padding 1),
//!   then four bottleneck stages (3, 4, 6, 3 blocks of widths 64, 128, 256, 512, ×4 out)
//!   whose stride-2 block is the **last** block of each stage, with a 1×1 projection shortcut
//!   on **every** block (`always_project`, default) — the input reaches 1/64;
//! - decoder: six steps "nearest-resize to the skip's size, 3×3 conv + BN + ReLU (`upN`),
//!   concatenate the skip (and the ×2-upsampled previous flow), 3×3 conv + BN + ReLU (`iN`)"
//!   with 512, 256, 128, 64, 32, 16 channels;
//! - four flow heads (3×3 conv → 2, with bias) at 1/8, 1/4, 1/2 and 1 of the input, each
//!   ×0.1 (a flow normalised by the image size), returned in **pixels** of its scale
//!   (×W_s on x, ×H_s on y).
//!
//! Sizes that are not multiples of 64: every stride-2 layer gives ⌈n/2⌉, and the decoder
//! resizes with PyTorch's nearest rule (src = ⌊dst·in/out⌋) to the size of the skip it is
//! joined with — `upN` resizes directly to the skip size; a flow is upsampled ×2 and then,
//! if that differs from the skip size, resized to it (one nearest resize, the same map). So any H, W ≥ 1 work and the
//! outputs are exactly H×W, ⌈H/2⌉×⌈W/2⌉, ⌈H/4⌉×⌈W/4⌉, ⌈H/8⌉×⌈W/8⌉ (as `models.py`; GeoNet
//! instead convolves first and crops).

use rand::Rng;

use crate::nn::{
    BatchNorm, Conv2d, ConvOptions, Layer, MaxPool2d, Module, Relu, Sequential, Visitor, child,
};
use crate::tensor::{Element, Tensor};

/// ResFlowNet's sizes. Every width is a configuration value, so CPU-sized presets exist.
#[derive(Clone, Debug, PartialEq)]
pub struct ResFlowNetConfig {
    /// Input channels: I_t, I_{t+1}, Î^rig_t (3 each), F^rig (2), E^rig (1) = 12.
    pub in_channels: usize,
    /// Output channels of the 7×7 stem conv (64).
    pub stem_channels: usize,
    /// Bottleneck widths of the four stages (64, 128, 256, 512).
    pub stage_widths: [usize; 4],
    /// Blocks per stage (3, 4, 6, 3: ResNet-50).
    pub stage_blocks: [usize; 4],
    /// Bottleneck expansion: a block outputs `expansion · width` channels (4).
    pub expansion: usize,
    /// Decoder widths of up6/i6 … up1/i1 (512, 256, 128, 64, 32, 16).
    pub decoder_channels: [usize; 6],
    /// A 1×1 projection shortcut on every block (GeoNet, default) rather than only where the
    /// shape changes (standard ResNet).
    pub always_project: bool,
    /// Factor of the flow heads (0.1: GeoNet's normalised flow).
    pub flow_scaling: f64,
    /// BatchNorm eps (1e-5).
    pub bn_eps: f64,
    /// BatchNorm momentum (0.1).
    pub bn_momentum: f64,
    /// Initialise the four flow heads at zero (weights and bias): the untrained network
    /// predicts `F^res = 0`, so training starts from the rigid flow. (false: PyTorch's default
    /// init, as the reference.)
    pub zero_init_heads: bool,
    /// Scale the input's rigid-flow channels 9–10 by `1/(0.1·W)`, `1/(0.1·H)` (the heads'
    /// own units) and its rigid-error channel 11 by 10 before the first conv, so the ±20 px
    /// flow does not drown the ~0.05 error that marks where the rigid flow fails. (false:
    /// the raw input, as the reference.)
    pub input_norm: bool,
    /// Coarse-to-fine heads: each finer head predicts a *correction* to the coarser
    /// prediction upsampled bilinearly, `p_s = head_s + up(p_{s+1})` (in the heads'
    /// normalised units, where upsampling keeps the value), so the finest flow starts where
    /// the coarse scales, whose losses see farther, have found the motion. (false: each head
    /// predicts its scale's flow on its own, the reference's decoder.)
    pub coarse_to_fine: bool,
}

impl ResFlowNetConfig {
    /// The GeoNet-style network of SPEC §5: 58,520,072 parameters (49,526,792 without
    /// `always_project`).
    pub fn full() -> Self {
        ResFlowNetConfig {
            in_channels: 12,
            stem_channels: 64,
            stage_widths: [64, 128, 256, 512],
            stage_blocks: [3, 4, 6, 3],
            expansion: 4,
            decoder_channels: [512, 256, 128, 64, 32, 16],
            always_project: true,
            flow_scaling: 0.1,
            bn_eps: 1e-5,
            bn_momentum: 0.1,
            zero_init_heads: false,
            input_norm: false,
            coarse_to_fine: false,
        }
    }

    /// Every width divided by 4, the same depth (ResNet-50 layout): the CPU teaching size.
    pub fn small() -> Self {
        ResFlowNetConfig {
            stem_channels: 16,
            stage_widths: [16, 32, 64, 128],
            decoder_channels: [128, 64, 32, 16, 8, 4],
            ..Self::full()
        }
    }

    /// The fixture size: every code path (several blocks per stage, all decoder steps) at a
    /// few tens of thousands of parameters.
    pub fn tiny() -> Self {
        ResFlowNetConfig {
            stem_channels: 8,
            stage_widths: [4, 8, 8, 16],
            stage_blocks: [2, 1, 2, 1],
            decoder_channels: [16, 16, 8, 8, 8, 4],
            ..Self::full()
        }
    }

    /// With or without a projection on every block.
    pub fn with_always_project(mut self, on: bool) -> Self {
        self.always_project = on;
        self
    }
}

/// conv(k, stride, padding (k−1)/2, no bias) + BN [+ ReLU]: `models.py`'s `conv_bn`, whose
/// names are `0.weight`, `1.{weight,bias,running_*}`.
fn conv_bn<T: Element>(
    cfg: &ResFlowNetConfig,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    relu: bool,
    rng: &mut impl Rng,
) -> Sequential<T> {
    let opts = ConvOptions::default()
        .stride(stride)
        .padding((k - 1) / 2)
        .bias(false);
    let s = Sequential::new()
        .push(Conv2d::new(cin, cout, k, opts, rng))
        .push(BatchNorm::with(cout, cfg.bn_eps, cfg.bn_momentum));
    if relu { s.push(Relu) } else { s }
}

/// A bottleneck block ("resconv"): 1×1 → 3×3 (stride) → 1×1 (×expansion), each conv + BN,
/// ReLU between, plus a shortcut (a 1×1 conv + BN projection, or the identity); ReLU after
/// the sum. (N, C_in, H, W) → (N, 4w, ⌈H/s⌉, ⌈W/s⌉).
pub struct Bottleneck<T: Element = f32> {
    /// 1×1, C_in → w.
    pub c1: Sequential<T>,
    /// 3×3 with the block's stride, w → w.
    pub c2: Sequential<T>,
    /// 1×1, w → 4w, no ReLU.
    pub c3: Sequential<T>,
    /// The projection shortcut, if any.
    pub proj: Option<Sequential<T>>,
}

impl<T: Element> Bottleneck<T> {
    fn new(
        cfg: &ResFlowNetConfig,
        cin: usize,
        width: usize,
        stride: usize,
        rng: &mut impl Rng,
    ) -> Self {
        let cout = cfg.expansion * width;
        let c1 = conv_bn(cfg, cin, width, 1, 1, true, rng);
        let c2 = conv_bn(cfg, width, width, 3, stride, true, rng);
        let c3 = conv_bn(cfg, width, cout, 1, 1, false, rng);
        let need = cin != cout || stride != 1 || cfg.always_project;
        let proj = need.then(|| conv_bn(cfg, cin, cout, 1, stride, false, rng));
        Bottleneck { c1, c2, c3, proj }
    }
}

impl<T: Element> Module<T> for Bottleneck<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.c1.visit(&child(prefix, "c1"), v);
        self.c2.visit(&child(prefix, "c2"), v);
        self.c3.visit(&child(prefix, "c3"), v);
        if let Some(p) = &mut self.proj {
            p.visit(&child(prefix, "proj"), v);
        }
    }
}

impl<T: Element> Layer<T> for Bottleneck<T> {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let sc = match &mut self.proj {
            Some(p) => p.forward(x),
            None => x.clone(),
        };
        let y = self.c3.forward(&self.c2.forward(&self.c1.forward(x)));
        y.add(&sc).relu()
    }
}

/// A decoder "upconv": nearest resize to a given size, then 3×3 conv + BN + ReLU.
pub struct UpConv<T: Element = f32> {
    /// The conv + BN + ReLU (PyTorch `conv`).
    pub conv: Sequential<T>,
}

impl<T: Element> UpConv<T> {
    /// Resizes `x` to `size` (nearest) and convolves.
    pub fn forward(&mut self, x: &Tensor<T>, size: [usize; 2]) -> Tensor<T> {
        self.conv.forward(&resize_nearest_to(x, size))
    }
}

impl<T: Element> Module<T> for UpConv<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.conv.visit(&child(prefix, "conv"), v);
    }
}

/// Nearest resize of (N, C, H, W) to `size`, skipped when the size already matches.
fn resize_nearest_to<T: Element>(x: &Tensor<T>, size: [usize; 2]) -> Tensor<T> {
    let s = x.shape();
    if s[2] == size[0] && s[3] == size[1] {
        x.clone()
    } else {
        x.resize_nearest(size)
    }
}

/// `models.py`'s `resize_nearest_like(up2(p), skip)`: ×2 nearest upsampling, then a nearest
/// resize to `size` if that differs. Done as one nearest resize to `size`, which is the same
/// map: with src = ⌊dst·in/out⌋, ⌊⌊d·2n/m⌋/2⌋ = ⌊d·n/m⌋.
fn up2_like<T: Element>(x: &Tensor<T>, size: [usize; 2]) -> Tensor<T> {
    resize_nearest_to(x, size)
}

fn hw<T: Element>(x: &Tensor<T>) -> [usize; 2] {
    [x.shape()[2], x.shape()[3]]
}

/// ResFlowNet: (N, 12, H, W) → four residual flows in pixels, `[scale 1, 1/2, 1/4, 1/8]`,
/// each (N, 2, H_s, W_s) with channel 0 = dx, 1 = dy. Parameter names equal the PyTorch
/// reference's (`conv1.0.weight`, `layer1.0.c1.0.weight`, `layer1.0.proj.1.running_mean`,
/// `up6.conv.0.weight`, `i6.0.weight`, `pred1.bias`, ...).
pub struct ResFlowNet<T: Element = f32> {
    /// The configuration it was built with.
    pub config: ResFlowNetConfig,
    /// 7×7 stride-2 conv + BN + ReLU.
    pub conv1: Sequential<T>,
    /// 3×3 stride-2 max-pool, padding 1.
    pub pool1: MaxPool2d,
    /// The four bottleneck stages (`layer1` … `layer4`).
    pub layers: [Sequential<T>; 4],
    /// Decoder upconvs `up6` … `up1`.
    pub ups: Vec<UpConv<T>>,
    /// Decoder iconvs `i6` … `i1`.
    pub iconvs: Vec<Sequential<T>>,
    /// Flow heads `pred4`, `pred3`, `pred2`, `pred1` (in that order).
    pub preds: Vec<Conv2d<T>>,
}

impl<T: Element> ResFlowNet<T> {
    /// A network with PyTorch's default initialisation (kaiming-uniform a=√5 conv weights,
    /// U(±1/√fan_in) head biases; BN γ=1, β=0).
    pub fn new(config: ResFlowNetConfig, rng: &mut impl Rng) -> Self {
        let cfg = &config;
        let conv1 = conv_bn(cfg, cfg.in_channels, cfg.stem_channels, 7, 2, true, rng);
        let mut c = cfg.stem_channels;
        let layers: [Sequential<T>; 4] = std::array::from_fn(|s| {
            let mut stage = Sequential::new();
            let n = cfg.stage_blocks[s];
            for i in 0..n {
                let stride = if i == n - 1 { 2 } else { 1 };
                stage = stage.push(Bottleneck::new(cfg, c, cfg.stage_widths[s], stride, rng));
                c = cfg.expansion * cfg.stage_widths[s];
            }
            stage
        });
        let e = cfg.expansion;
        let w = cfg.stage_widths;
        let d = cfg.decoder_channels;
        let stem = cfg.stem_channels;
        let up_in = [e * w[3], d[0], d[1], d[2], d[3], d[4]];
        // skip channels joined at i6 … i1, plus 2 for the upsampled flow at i3, i2, i1
        let skip = [e * w[2], e * w[1], e * w[0], stem + 2, stem + 2, 2];
        let mut ups = Vec::new();
        let mut iconvs = Vec::new();
        for k in 0..6 {
            ups.push(UpConv {
                conv: conv_bn(cfg, up_in[k], d[k], 3, 1, true, rng),
            });
            iconvs.push(conv_bn(cfg, d[k] + skip[k], d[k], 3, 1, true, rng));
        }
        let head = ConvOptions::default().padding(1);
        let preds = [d[2], d[3], d[4], d[5]]
            .iter()
            .map(|&ci| {
                let mut p = Conv2d::new(ci, 2, 3, head, rng);
                if cfg.zero_init_heads {
                    let zeros = vec![T::zero(); p.weight.numel()];
                    p.weight.assign_values(&zeros);
                    if let Some(b) = p.bias.as_mut() {
                        b.assign_values(&[T::zero(), T::zero()]);
                    }
                }
                p
            })
            .collect();
        ResFlowNet {
            config,
            conv1,
            pool1: MaxPool2d {
                kernel: 3,
                stride: 2,
                padding: 1,
            },
            layers,
            ups,
            iconvs,
            preds,
        }
    }

    /// The four residual flows in pixels, finest first: `[F¹, F^½, F^¼, F^⅛]`.
    pub fn forward(&mut self, x: &Tensor<T>) -> Vec<Tensor<T>> {
        let [_, c, h, w] = x.dims::<4>("ResFlowNet::forward");
        assert_eq!(
            c, self.config.in_channels,
            "ResFlowNet::forward: expected {} input channels, got {c}",
            self.config.in_channels
        );
        let normed;
        let x = if self.config.input_norm && c == 12 {
            let mut f = vec![1.0f64; 12];
            f[9] = 1.0 / (0.1 * w as f64);
            f[10] = 1.0 / (0.1 * h as f64);
            f[11] = 10.0;
            normed = x.mul(&Tensor::from_f64s(&f, &[1, 12, 1, 1]));
            &normed
        } else {
            x
        };
        let s1 = self.conv1.forward(x);
        let s2 = Layer::<T>::forward(&mut self.pool1, &s1);
        let s3 = self.layers[0].forward(&s2);
        let s4 = self.layers[1].forward(&s3);
        let s5 = self.layers[2].forward(&s4);
        let e = self.layers[3].forward(&s5);
        let k = T::of(self.config.flow_scaling).as_f64();

        let u6 = self.ups[0].forward(&e, hw(&s5));
        let i6 = self.iconvs[0].forward(&Tensor::cat(&[&u6, &s5], 1));
        let u5 = self.ups[1].forward(&i6, hw(&s4));
        let i5 = self.iconvs[1].forward(&Tensor::cat(&[&u5, &s4], 1));
        let u4 = self.ups[2].forward(&i5, hw(&s3));
        let i4 = self.iconvs[2].forward(&Tensor::cat(&[&u4, &s3], 1));
        let p4 = self.preds[0].forward(&i4).mul_scalar(k);
        let u3 = self.ups[3].forward(&i4, hw(&s2));
        let f3 = up2_like(&p4, hw(&s2));
        let i3 = self.iconvs[3].forward(&Tensor::cat(&[&u3, &s2, &f3], 1));
        let refine = |p: Tensor<T>, coarse: &Tensor<T>| {
            if self.config.coarse_to_fine {
                p.add(&coarse.resize_bilinear(hw(&p), false))
            } else {
                p
            }
        };
        let p3 = refine(self.preds[1].forward(&i3).mul_scalar(k), &p4);
        let u2 = self.ups[4].forward(&i3, hw(&s1));
        let f2 = up2_like(&p3, hw(&s1));
        let i2 = self.iconvs[4].forward(&Tensor::cat(&[&u2, &s1, &f2], 1));
        let p2 = refine(self.preds[2].forward(&i2).mul_scalar(k), &p3);
        let u1 = self.ups[5].forward(&i2, [h, w]);
        let f1 = up2_like(&p2, [h, w]);
        let i1 = self.iconvs[5].forward(&Tensor::cat(&[&u1, &f1], 1));
        let p1 = refine(self.preds[3].forward(&i1).mul_scalar(k), &p2);

        [p1, p2, p3, p4]
            .into_iter()
            .map(|p| {
                let [hs, ws] = hw(&p);
                let scale = Tensor::from_f64s(&[ws as f64, hs as f64], &[1, 2, 1, 1]);
                p.mul(&scale)
            })
            .collect()
    }
}

impl<T: Element> Module<T> for ResFlowNet<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.conv1.visit(&child(prefix, "conv1"), v);
        for (s, l) in self.layers.iter_mut().enumerate() {
            l.visit(&child(prefix, &format!("layer{}", s + 1)), v);
        }
        for k in 0..6 {
            let n = 6 - k;
            self.ups[k].visit(&child(prefix, &format!("up{n}")), v);
            self.iconvs[k].visit(&child(prefix, &format!("i{n}")), v);
        }
        for (j, p) in self.preds.iter_mut().enumerate() {
            p.visit(&child(prefix, &format!("pred{}", 4 - j)), v);
        }
    }
}
