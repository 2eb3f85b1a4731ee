//! StereoNet = PSMNet, the stacked-hourglass stereo network (SPEC §2), exactly as the PyTorch
//! reference `psmnet.py` (which reproduces the released JiaRenChang/PSMNet, quirks included):
//!
//! - feature extraction (shared by both images): three 3×3 conv-BN-ReLU (first stride 2),
//!   four stages of BasicBlocks (no ReLU after the residual sum; stage 4 dilated), spatial
//!   pyramid pooling (average pools clamped to the feature size, 1×1 conv-BN-ReLU, bilinear
//!   upsampling with `align_corners`), concatenated as `[layer2, layer4, branch_n … branch_1]`,
//!   3×3 conv-BN-ReLU and a 1×1 conv → (N, F, H/4, W/4);
//! - the concatenation cost volume (N, 2F, D/4, H/4, W/4) ([`concat_cost_volume`]);
//! - `dres0`, `dres1` and `n` 3-D hourglasses with the released skip wiring (every hourglass
//!   after the first gets the **first** hourglass's `pre`), one classifier head each, costs
//!   accumulated `cost_k += cost_{k−1}`;
//! - regression: trilinear upsampling to (D, H, W) (`align_corners`), softmax of +cost over
//!   D, d̂ = Σ d·p(d) → (N, 1, H, W).
//!
//! Training mode returns one disparity per hourglass (first to last), eval mode the last;
//! with [`PsmNetConfig::refinement`] (not PSMNet; StereoNet's refinement, a named departure)
//! the refined disparity comes after them, and is the one eval mode returns.
//! No conv has a bias; convs are initialised N(0, 2/(Πk·C_out)), transposed convs keep
//! PyTorch's default, BN γ = 1, β = 0. Inputs must have H and W divisible by 16.

use rand::Rng;

use crate::losses::{DisparityLossConfig, PSMNET_LOSS_WEIGHTS};
use crate::nn::{
    BatchNorm, Conv2d, Conv3d, ConvOptions, ConvTranspose3d, Layer, Module, Relu, Sequential,
    Visitor, WeightInit, avg_pool2d_rect, child,
};
use crate::tensor::{CustomOp, Element, Padding, Tensor};

/// Which `pre` the hourglasses after the first receive.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum HourglassPresqu {
    /// The released wiring: every later hourglass gets the first hourglass's `pre`.
    First,
    /// The paper-figure reading: hourglass k gets hourglass k−1's `pre`.
    Previous,
}

/// Every size and convention of PSMNet; the defaults ([`PsmNetConfig::full`]) are the
/// released network (5,224,768 parameters).
#[derive(Clone, Debug, PartialEq)]
pub struct PsmNetConfig {
    /// Largest disparity D (the cost volume has D/4 levels); a multiple of 16.
    pub maxdisp: usize,
    /// Width of the three first convs.
    pub base_channels: usize,
    /// BasicBlocks per stage.
    pub stage_blocks: [usize; 4],
    /// Channels per stage.
    pub stage_channels: [usize; 4],
    /// Stride of each stage's first block (with the first conv's 2, the features are at 1/4).
    pub stage_strides: [usize; 4],
    /// Dilation (and padding) of stage 4.
    pub last_dilation: usize,
    /// SPP pool sizes of branch1 … branchN.
    pub spp_pools: Vec<usize>,
    /// Output width of each SPP branch.
    pub spp_channels: usize,
    /// Width of the 3×3 fusion conv.
    pub fuse_channels: usize,
    /// F, the feature channels per image.
    pub feature_channels: usize,
    /// V, the 3-D width (hourglass inner width 2V).
    pub volume_channels: usize,
    /// Number of hourglasses (and outputs in training mode).
    pub num_hourglasses: usize,
    /// Skip wiring of hourglasses 2….
    pub hourglass_presqu: HourglassPresqu,
    /// `align_corners` of the SPP bilinear upsampling.
    pub spp_align_corners: bool,
    /// `align_corners` of the trilinear cost upsampling.
    pub upsample_align_corners: bool,
    /// BatchNorm eps.
    pub bn_eps: f64,
    /// BatchNorm momentum.
    pub bn_momentum: f64,
    /// Loss weight per output, first to last; `None` = the last n of
    /// [`PSMNET_LOSS_WEIGHTS`] (0.5, 0.7, 1.0), then 1.0 for the refined disparity.
    pub loss_weights: Option<Vec<f64>>,
    /// A full-resolution refinement of the last disparity ([`DisparityRefinement`]); `None`
    /// = PSMNet as released (every preset; switched on by the training key
    /// `stereo_refinement`).
    pub refinement: Option<RefinementConfig>,
}

/// Sizes of [`DisparityRefinement`] (StereoNet's edge-aware refinement, Khamis et al. 2018).
#[derive(Clone, Debug, PartialEq)]
pub struct RefinementConfig {
    /// Width of every layer.
    pub channels: usize,
    /// Dilation of each residual block (StereoNet: 1, 2, 4, 8, 1, 1).
    pub dilations: Vec<usize>,
}

impl RefinementConfig {
    /// StereoNet's six dilated residual blocks at the CPU width 16.
    pub fn edge() -> Self {
        RefinementConfig {
            channels: 16,
            dilations: vec![1, 2, 4, 8, 1, 1],
        }
    }
}

impl PsmNetConfig {
    /// The released network: maxdisp 192, 5,224,768 parameters.
    pub fn full() -> Self {
        PsmNetConfig {
            maxdisp: 192,
            base_channels: 32,
            stage_blocks: [3, 16, 3, 3],
            stage_channels: [32, 64, 128, 128],
            stage_strides: [1, 2, 1, 1],
            last_dilation: 2,
            spp_pools: vec![64, 32, 16, 8],
            spp_channels: 32,
            fuse_channels: 128,
            feature_channels: 32,
            volume_channels: 32,
            num_hourglasses: 3,
            hourglass_presqu: HourglassPresqu::First,
            spp_align_corners: true,
            upsample_align_corners: true,
            bn_eps: 1e-5,
            bn_momentum: 0.1,
            loss_weights: None,
            refinement: None,
        }
    }

    /// The CPU teaching size of `psmnet.small()`: maxdisp 48, channels halved, blocks
    /// 1/2/1/1, SPP pools 32/16/8/4, one hourglass — 452,800 parameters.
    pub fn small() -> Self {
        PsmNetConfig {
            maxdisp: 48,
            base_channels: 16,
            stage_blocks: [1, 2, 1, 1],
            stage_channels: [16, 32, 64, 64],
            spp_pools: vec![32, 16, 8, 4],
            spp_channels: 16,
            fuse_channels: 64,
            feature_channels: 16,
            volume_channels: 16,
            num_hourglasses: 1,
            ..Self::full()
        }
    }

    /// The fixture size of `psmnet.tiny()`: every code path of the full network (three
    /// hourglasses, a layer3 downsample, dilation 2, SPP remainders) — 40,704 parameters.
    pub fn tiny() -> Self {
        PsmNetConfig {
            maxdisp: 16,
            base_channels: 4,
            stage_blocks: [1, 2, 1, 1],
            stage_channels: [4, 8, 12, 12],
            spp_pools: vec![8, 4, 3, 2],
            spp_channels: 4,
            fuse_channels: 8,
            feature_channels: 4,
            volume_channels: 4,
            num_hourglasses: 3,
            ..Self::full()
        }
    }

    /// D/4, the cost volume's disparity levels.
    pub fn disp_levels(&self) -> usize {
        self.maxdisp / 4
    }

    /// Channels entering the fusion conv: layer2 + layer4 + the SPP branches (320 released).
    pub fn concat_channels(&self) -> usize {
        self.stage_channels[1] + self.stage_channels[3] + self.spp_pools.len() * self.spp_channels
    }

    /// Outputs in training mode: one per hourglass, and the refined disparity.
    pub fn num_outputs(&self) -> usize {
        self.num_hourglasses + usize::from(self.refinement.is_some())
    }

    /// The loss weight of each output, first to last.
    pub fn weights(&self) -> Vec<f64> {
        match &self.loss_weights {
            Some(w) => w.clone(),
            None => {
                let mut w = PSMNET_LOSS_WEIGHTS[3 - self.num_hourglasses..].to_vec();
                if self.refinement.is_some() {
                    w.push(1.0);
                }
                w
            }
        }
    }

    /// The stereo training loss's settings for this network
    /// ([`crate::losses::disparity_loss`]): its loss weights ([`Self::weights`]) and
    /// `maxdisp`, β = 1.
    pub fn loss_config(&self) -> DisparityLossConfig {
        DisparityLossConfig {
            weights: self.weights(),
            maxdisp: self.maxdisp as f64,
            beta: 1.0,
        }
    }

    /// Panics with a message if the configuration is inconsistent (as `PSMNetConfig.__post_init__`).
    pub fn validate(&self) {
        assert_eq!(
            2 * self.stage_strides.iter().product::<usize>(),
            4,
            "PsmNetConfig: the features must reach 1/4 resolution"
        );
        assert!(
            self.num_hourglasses >= 1,
            "PsmNetConfig: need at least one hourglass"
        );
        assert!(
            self.maxdisp.is_multiple_of(16),
            "PsmNetConfig: maxdisp must be a multiple of 16, got {}",
            self.maxdisp
        );
        assert!(
            !self.spp_pools.is_empty() && self.spp_pools.iter().all(|&k| k >= 1),
            "PsmNetConfig: need at least one SPP pool, sizes >= 1"
        );
        match &self.loss_weights {
            None => assert!(
                self.num_hourglasses <= 3,
                "PsmNetConfig: give loss_weights explicitly for more than 3 hourglasses"
            ),
            Some(w) => assert_eq!(
                w.len(),
                self.num_outputs(),
                "PsmNetConfig: one loss weight per output (hourglasses, then the refinement)"
            ),
        }
    }
}

/// `nn.Sequential(block, ReLU)`: names `0.<block's names>`.
fn with_relu<T: Element>(block: Sequential<T>) -> Sequential<T> {
    Sequential::new().push(block).push(Relu)
}

fn bn<T: Element>(cfg: &PsmNetConfig, c: usize) -> BatchNorm<T> {
    BatchNorm::with(c, cfg.bn_eps, cfg.bn_momentum)
}

/// Conv2d (no bias, padding = dilation if dilated) + BN: `convbn` (`0.weight`, `1.*`).
#[allow(clippy::too_many_arguments)]
fn conv_bn_2d<T: Element>(
    cfg: &PsmNetConfig,
    cin: usize,
    cout: usize,
    k: usize,
    stride: usize,
    pad: usize,
    dilation: usize,
    rng: &mut impl Rng,
) -> Sequential<T> {
    let padding = if dilation > 1 { dilation } else { pad };
    let opts = ConvOptions::default()
        .stride(stride)
        .padding(padding)
        .dilation(dilation)
        .bias(false)
        .init(WeightInit::NormalFanOut);
    Sequential::new()
        .push(Conv2d::new(cin, cout, k, opts, rng))
        .push(bn(cfg, cout))
}

/// Conv3d (no bias) + BN: `convbn_3d`.
fn conv_bn_3d<T: Element>(
    cfg: &PsmNetConfig,
    cin: usize,
    cout: usize,
    stride: usize,
    rng: &mut impl Rng,
) -> Sequential<T> {
    let opts = ConvOptions::default()
        .stride(stride)
        .padding(1)
        .bias(false)
        .init(WeightInit::NormalFanOut);
    Sequential::new()
        .push(Conv3d::new(cin, cout, 3, opts, rng))
        .push(bn(cfg, cout))
}

/// ConvTranspose3d k3 s2 p1 output_padding 1 (exactly doubles D, H, W; PyTorch's default
/// init, as released) + BN.
fn deconv_bn_3d<T: Element>(
    cfg: &PsmNetConfig,
    cin: usize,
    cout: usize,
    rng: &mut impl Rng,
) -> Sequential<T> {
    let opts = ConvOptions::default()
        .stride(2)
        .padding(1)
        .output_padding(1)
        .bias(false);
    Sequential::new()
        .push(ConvTranspose3d::new(cin, cout, 3, opts, rng))
        .push(bn(cfg, cout))
}

/// PSMNet's BasicBlock: `conv2(conv1(x)) + shortcut(x)`, **no ReLU after the sum** (the
/// release's quirk). Names `conv1.0.{0,1}`, `conv2.{0,1}`, `downsample.{0,1}`.
pub struct BasicBlock<T: Element = f32> {
    /// convbn(stride, dilation) + ReLU.
    pub conv1: Sequential<T>,
    /// convbn(dilation).
    pub conv2: Sequential<T>,
    /// 1×1 conv (stride) + BN, where the shape changes.
    pub downsample: Option<Sequential<T>>,
}

impl<T: Element> Module<T> for BasicBlock<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.conv1.visit(&child(prefix, "conv1"), v);
        self.conv2.visit(&child(prefix, "conv2"), v);
        if let Some(d) = &mut self.downsample {
            d.visit(&child(prefix, "downsample"), v);
        }
    }
}

impl<T: Element> Layer<T> for BasicBlock<T> {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let out = self.conv2.forward(&self.conv1.forward(x));
        match &mut self.downsample {
            Some(d) => out.add(&d.forward(x)),
            None => out.add(x),
        }
    }
}

fn make_stage<T: Element>(
    cfg: &PsmNetConfig,
    cin: usize,
    cout: usize,
    blocks: usize,
    stride: usize,
    dilation: usize,
    rng: &mut impl Rng,
) -> Sequential<T> {
    let mut stage = Sequential::new();
    for b in 0..blocks {
        let (ci, s) = if b == 0 { (cin, stride) } else { (cout, 1) };
        let conv1 = with_relu(conv_bn_2d(cfg, ci, cout, 3, s, 1, dilation, rng));
        let conv2 = conv_bn_2d(cfg, cout, cout, 3, 1, 1, dilation, rng);
        let downsample = (b == 0 && (stride != 1 || cin != cout)).then(|| {
            let opts = ConvOptions::default()
                .stride(stride)
                .bias(false)
                .init(WeightInit::NormalFanOut);
            Sequential::new()
                .push(Conv2d::new(cin, cout, 1, opts, rng))
                .push(bn(cfg, cout))
        });
        stage = stage.push(BasicBlock {
            conv1,
            conv2,
            downsample,
        });
    }
    stage
}

/// Average pool with kernel = stride = k, clamped per axis to the input size
/// (k_h = min(k, H), k_w = min(k, W)), floor mode — identical to the released
/// `AvgPool2d(k, k)` whenever that runs.
#[derive(Clone, Copy, Debug)]
pub struct ClampedAvgPool2d {
    /// The nominal pool size.
    pub k: usize,
}

impl<T: Element> Module<T> for ClampedAvgPool2d {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for ClampedAvgPool2d {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let s = x.shape();
        avg_pool2d_rect(x, self.k.min(s[2]), self.k.min(s[3]))
    }
}

/// The shared 2-D feature extractor with spatial pyramid pooling: (N, 3, H, W) →
/// (N, F, H/4, W/4).
pub struct FeatureExtraction<T: Element = f32> {
    spp_align_corners: bool,
    /// Three 3×3 convbn + ReLU (`firstconv.{0,2,4}`).
    pub firstconv: Sequential<T>,
    /// `layer1` … `layer4`.
    pub layers: [Sequential<T>; 4],
    /// `branch1` … `branchN`: [pool, convbn 1×1, ReLU].
    pub branches: Vec<Sequential<T>>,
    /// 3×3 convbn + ReLU, 1×1 conv (`lastconv.{0,2}`).
    pub lastconv: Sequential<T>,
}

impl<T: Element> FeatureExtraction<T> {
    fn new(cfg: &PsmNetConfig, rng: &mut impl Rng) -> Self {
        let c0 = cfg.base_channels;
        let firstconv = Sequential::new()
            .push(conv_bn_2d(cfg, 3, c0, 3, 2, 1, 1, rng))
            .push(Relu)
            .push(conv_bn_2d(cfg, c0, c0, 3, 1, 1, 1, rng))
            .push(Relu)
            .push(conv_bn_2d(cfg, c0, c0, 3, 1, 1, 1, rng))
            .push(Relu);
        let mut cin = c0;
        let layers = std::array::from_fn(|s| {
            let dilation = if s == 3 { cfg.last_dilation } else { 1 };
            let st = make_stage(
                cfg,
                cin,
                cfg.stage_channels[s],
                cfg.stage_blocks[s],
                cfg.stage_strides[s],
                dilation,
                rng,
            );
            cin = cfg.stage_channels[s];
            st
        });
        let branches = cfg
            .spp_pools
            .iter()
            .map(|&k| {
                Sequential::new()
                    .push(ClampedAvgPool2d { k })
                    .push(conv_bn_2d(cfg, cin, cfg.spp_channels, 1, 1, 0, 1, rng))
                    .push(Relu)
            })
            .collect();
        let last = ConvOptions::default()
            .bias(false)
            .init(WeightInit::NormalFanOut);
        let lastconv = Sequential::new()
            .push(conv_bn_2d(
                cfg,
                cfg.concat_channels(),
                cfg.fuse_channels,
                3,
                1,
                1,
                1,
                rng,
            ))
            .push(Relu)
            .push(Conv2d::new(
                cfg.fuse_channels,
                cfg.feature_channels,
                1,
                last,
                rng,
            ));
        FeatureExtraction {
            spp_align_corners: cfg.spp_align_corners,
            firstconv,
            layers,
            branches,
            lastconv,
        }
    }

    /// (N, 3, H, W) → (N, F, H/4, W/4).
    pub fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let x = self.firstconv.forward(x);
        let x = self.layers[0].forward(&x);
        let raw = self.layers[1].forward(&x);
        let x = self.layers[2].forward(&raw);
        let skip = self.layers[3].forward(&x);
        let size = [skip.shape()[2], skip.shape()[3]];
        let pyramid: Vec<Tensor<T>> = self
            .branches
            .iter_mut()
            .map(|b| {
                b.forward(&skip)
                    .resize_bilinear(size, self.spp_align_corners)
            })
            .collect();
        let mut parts: Vec<&Tensor<T>> = vec![&raw, &skip];
        parts.extend(pyramid.iter().rev());
        self.lastconv.forward(&Tensor::cat(&parts, 1))
    }
}

impl<T: Element> Module<T> for FeatureExtraction<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.firstconv.visit(&child(prefix, "firstconv"), v);
        for (s, l) in self.layers.iter_mut().enumerate() {
            l.visit(&child(prefix, &format!("layer{}", s + 1)), v);
        }
        for (b, br) in self.branches.iter_mut().enumerate() {
            br.visit(&child(prefix, &format!("branch{}", b + 1)), v);
        }
        self.lastconv.visit(&child(prefix, "lastconv"), v);
    }
}

/// The backward of [`concat_cost_volume`]: sums the volume's gradient back into both images.
struct CostVolumeBackward {
    dims: [usize; 4],
    levels: usize,
}

impl<T: Element> CustomOp<T> for CostVolumeBackward {
    fn name(&self) -> &str {
        "concat_cost_volume"
    }

    fn backward(self: Box<Self>, grad: &Tensor<T>, needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        let [b, c, h, w] = self.dims;
        let dl = self.levels;
        let g = grad.data();
        let mut gl = vec![T::zero(); b * c * h * w];
        let mut gr = vec![T::zero(); b * c * h * w];
        for n in 0..b {
            for ch in 0..c {
                for i in 0..dl.min(w) {
                    for y in 0..h {
                        let src = n * c * h * w + ch * h * w + y * w;
                        let gl_off = ((n * 2 * c + ch) * dl + i) * h * w + y * w;
                        let gr_off = ((n * 2 * c + c + ch) * dl + i) * h * w + y * w;
                        for x in i..w {
                            gl[src + x] += g[gl_off + x];
                            gr[src + x - i] += g[gr_off + x];
                        }
                    }
                }
            }
        }
        let shape = [b, c, h, w];
        vec![
            needs[0].then(|| Tensor::from_vec(gl, &shape)),
            needs[1].then(|| Tensor::from_vec(gr, &shape)),
        ]
    }
}

/// PSMNet's concatenation cost volume: left, right (N, C, H, W) → (N, 2C, levels, H, W);
/// at level i, for x ≥ i, channels 0..C hold left(x) and C..2C hold right(x − i); both halves
/// are 0 for x < i.
pub fn concat_cost_volume<T: Element>(
    left: &Tensor<T>,
    right: &Tensor<T>,
    levels: usize,
) -> Tensor<T> {
    let [b, c, h, w] = left.dims::<4>("concat_cost_volume");
    assert_eq!(
        left.shape(),
        right.shape(),
        "concat_cost_volume: left {:?} and right {:?} differ",
        left.shape(),
        right.shape()
    );
    let (l, r) = (left.data(), right.data());
    let mut out = vec![T::zero(); b * 2 * c * levels * h * w];
    for n in 0..b {
        for ch in 0..c {
            for i in 0..levels.min(w) {
                for y in 0..h {
                    let src = n * c * h * w + ch * h * w + y * w;
                    let lo = ((n * 2 * c + ch) * levels + i) * h * w + y * w;
                    let ro = ((n * 2 * c + c + ch) * levels + i) * h * w + y * w;
                    for x in i..w {
                        out[lo + x] = l[src + x];
                        out[ro + x] = r[src + x - i];
                    }
                }
            }
        }
    }
    Tensor::custom_op(
        out,
        &[b, 2 * c, levels, h, w],
        &[left, right],
        CostVolumeBackward {
            dims: [b, c, h, w],
            levels,
        },
    )
}

/// A 3-D encoder-decoder, 1/4 → 1/8 → 1/16 → 1/8 → 1/4 on every axis:
/// `pre = ReLU(conv2(conv1(x)) [+ postsqu])`, `post = ReLU(conv5(conv4(conv3(pre))) +
/// (presqu or pre))`, `out = conv6(post)`.
pub struct Hourglass<T: Element = f32> {
    /// convbn3d c → 2c stride 2 + ReLU.
    pub conv1: Sequential<T>,
    /// convbn3d 2c → 2c.
    pub conv2: Sequential<T>,
    /// convbn3d stride 2 + ReLU.
    pub conv3: Sequential<T>,
    /// convbn3d + ReLU.
    pub conv4: Sequential<T>,
    /// deconv 2c → 2c + BN.
    pub conv5: Sequential<T>,
    /// deconv 2c → c + BN.
    pub conv6: Sequential<T>,
}

impl<T: Element> Hourglass<T> {
    fn new(cfg: &PsmNetConfig, c: usize, rng: &mut impl Rng) -> Self {
        Hourglass {
            conv1: with_relu(conv_bn_3d(cfg, c, 2 * c, 2, rng)),
            conv2: conv_bn_3d(cfg, 2 * c, 2 * c, 1, rng),
            conv3: with_relu(conv_bn_3d(cfg, 2 * c, 2 * c, 2, rng)),
            conv4: with_relu(conv_bn_3d(cfg, 2 * c, 2 * c, 1, rng)),
            conv5: deconv_bn_3d(cfg, 2 * c, 2 * c, rng),
            conv6: deconv_bn_3d(cfg, 2 * c, c, rng),
        }
    }

    /// `(out, pre, post)`.
    pub fn forward(
        &mut self,
        x: &Tensor<T>,
        presqu: Option<&Tensor<T>>,
        postsqu: Option<&Tensor<T>>,
    ) -> (Tensor<T>, Tensor<T>, Tensor<T>) {
        let pre = self.conv2.forward(&self.conv1.forward(x));
        let pre = match postsqu {
            Some(p) => pre.add(p).relu(),
            None => pre.relu(),
        };
        let out = self.conv4.forward(&self.conv3.forward(&pre));
        let post = self.conv5.forward(&out).add(presqu.unwrap_or(&pre)).relu();
        (self.conv6.forward(&post), pre, post)
    }
}

impl<T: Element> Module<T> for Hourglass<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.conv1.visit(&child(prefix, "conv1"), v);
        self.conv2.visit(&child(prefix, "conv2"), v);
        self.conv3.visit(&child(prefix, "conv3"), v);
        self.conv4.visit(&child(prefix, "conv4"), v);
        self.conv5.visit(&child(prefix, "conv5"), v);
        self.conv6.visit(&child(prefix, "conv6"), v);
    }
}

/// One dilated residual block of [`DisparityRefinement`]: `LReLU(x + convbn(LReLU(convbn(x))))`
/// (names `conv1.{0,1}`, `conv2.{0,1}`).
pub struct RefinementBlock<T: Element = f32> {
    /// convbn(dilation).
    pub conv1: Sequential<T>,
    /// convbn(dilation).
    pub conv2: Sequential<T>,
}

/// The negative slope of the refinement's leaky ReLUs (StereoNet's 0.2).
const REFINE_SLOPE: f64 = 0.2;

impl<T: Element> Module<T> for RefinementBlock<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.conv1.visit(&child(prefix, "conv1"), v);
        self.conv2.visit(&child(prefix, "conv2"), v);
    }
}

impl<T: Element> Layer<T> for RefinementBlock<T> {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let y = self.conv1.forward(x).leaky_relu(REFINE_SLOPE);
        self.conv2.forward(&y).add(x).leaky_relu(REFINE_SLOPE)
    }
}

/// StereoNet's edge-aware refinement (Khamis et al., ECCV 2018), a departure from PSMNet
/// switched on by the training key `stereo_refinement = "edge"`: at full resolution, from
/// the disparity d̂ (N, 1, H, W), the left image I_l and the photometric residual
/// I_l − I_r(u − d̂, v) (each (N, 3, H, W)),
///
/// r = conv3×3(blocks(LReLU(convbn([4·d̂/D, I_l, I_l − I_r(u − d̂)])))),  d̂′ = ReLU(d̂ + r),
///
/// with six dilated residual blocks ([`RefinementBlock`], dilations 1, 2, 4, 8, 1, 1). The
/// gradient reaches PSMNet through the sum, the features and the warp (exact, checked in
/// f64); the last conv starts at zero, so d̂′ = ReLU(d̂) before training. At 208×64 the cost volume is
/// 52×16 cells and a car is a few of them: the refinement restores what the 1/4-resolution
/// regression blurs across its outline (README, "Stereo refinement").
pub struct DisparityRefinement<T: Element = f32> {
    /// convbn 7 → C (+ leaky ReLU).
    pub conv0: Sequential<T>,
    /// The dilated residual blocks.
    pub blocks: Vec<RefinementBlock<T>>,
    /// 3×3 conv C → 1 with bias, zero-initialised.
    pub head: Conv2d<T>,
    maxdisp: f64,
}

impl<T: Element> DisparityRefinement<T> {
    fn new(cfg: &PsmNetConfig, r: &RefinementConfig, rng: &mut impl Rng) -> Self {
        let c = r.channels;
        let blocks = r
            .dilations
            .iter()
            .map(|&d| RefinementBlock {
                conv1: conv_bn_2d(cfg, c, c, 3, 1, 1, d, rng),
                conv2: conv_bn_2d(cfg, c, c, 3, 1, 1, d, rng),
            })
            .collect();
        let head = ConvOptions::default()
            .padding(1)
            .bias(true)
            .init(WeightInit::Zeros);
        DisparityRefinement {
            conv0: conv_bn_2d(cfg, 7, c, 3, 1, 1, 1, rng),
            blocks,
            head: Conv2d::new(c, 1, 3, head, rng),
            maxdisp: cfg.maxdisp as f64,
        }
    }

    /// d̂′ (N, 1, H, W) from d̂ (N, 1, H, W) and the images (N, 3, H, W) (see the type's docs).
    pub fn forward(&mut self, disp: &Tensor<T>, left: &Tensor<T>, right: &Tensor<T>) -> Tensor<T> {
        let [n, _, h, w] = disp.dims::<4>("DisparityRefinement::forward");
        // the right image read at (u − d̂, v): a flow of (−d̂, 0)
        let flow = Tensor::cat(&[&disp.neg(), &Tensor::zeros(&[n, 1, h, w])], 1);
        let residual = left.sub(&right.flow_warp(&flow, Padding::Zeros));
        let x = Tensor::cat(&[&disp.mul_scalar(4.0 / self.maxdisp), left, &residual], 1);
        let mut x = self.conv0.forward(&x).leaky_relu(REFINE_SLOPE);
        for b in &mut self.blocks {
            x = b.forward(&x);
        }
        disp.add(&self.head.forward(&x)).relu()
    }
}

impl<T: Element> Module<T> for DisparityRefinement<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.conv0.visit(&child(prefix, "conv0"), v);
        for (k, b) in self.blocks.iter_mut().enumerate() {
            b.visit(&child(prefix, &format!("blocks.{k}")), v);
        }
        self.head.visit(&child(prefix, "head"), v);
    }
}

/// Intermediate tensors of one forward (for conformance tests and inspection).
#[derive(Clone, Debug, Default)]
pub struct PsmTrace<T: Element = f32> {
    /// Left features (N, F, H/4, W/4).
    pub feat_left: Option<Tensor<T>>,
    /// Right features.
    pub feat_right: Option<Tensor<T>>,
    /// The cost volume (N, 2F, D/4, H/4, W/4).
    pub cost_volume: Option<Tensor<T>>,
    /// After dres0 + dres1 (N, V, D/4, H/4, W/4).
    pub cost0: Option<Tensor<T>>,
    /// Each hourglass's output (+ cost0).
    pub hourglass_outs: Vec<Tensor<T>>,
    /// The accumulated head costs cost1 … costn (N, 1, D/4, H/4, W/4), before upsampling.
    pub head_costs: Vec<Tensor<T>>,
}

/// PSMNet (stacked hourglass). See the module docs.
pub struct PsmNet<T: Element = f32> {
    /// The configuration it was built with.
    pub config: PsmNetConfig,
    /// `feature_extraction`.
    pub feature_extraction: FeatureExtraction<T>,
    /// convbn3d 2F → V, ReLU, convbn3d, ReLU.
    pub dres0: Sequential<T>,
    /// convbn3d, ReLU, convbn3d (added to its input).
    pub dres1: Sequential<T>,
    /// `dres2` … `dres{n+1}`.
    pub hourglasses: Vec<Hourglass<T>>,
    /// `classif1` … `classifn`: convbn3d, ReLU, Conv3d V → 1.
    pub classifiers: Vec<Sequential<T>>,
    /// The full-resolution refinement (`refinement.*`), if the config asks for one.
    pub refinement: Option<DisparityRefinement<T>>,
    /// Training mode: return every hourglass's disparity.
    pub training: bool,
}

/// The paper's name for the stereo network.
pub type StereoNet<T = f32> = PsmNet<T>;

impl<T: Element> PsmNet<T> {
    /// A network with the released initialisation, in training mode.
    pub fn new(config: PsmNetConfig, rng: &mut impl Rng) -> Self {
        config.validate();
        let cfg = &config;
        let v = cfg.volume_channels;
        let feature_extraction = FeatureExtraction::new(cfg, rng);
        let dres0 = Sequential::new()
            .push(conv_bn_3d(cfg, 2 * cfg.feature_channels, v, 1, rng))
            .push(Relu)
            .push(conv_bn_3d(cfg, v, v, 1, rng))
            .push(Relu);
        let dres1 = Sequential::new()
            .push(conv_bn_3d(cfg, v, v, 1, rng))
            .push(Relu)
            .push(conv_bn_3d(cfg, v, v, 1, rng));
        let hourglasses = (0..cfg.num_hourglasses)
            .map(|_| Hourglass::new(cfg, v, rng))
            .collect();
        let head = ConvOptions::default()
            .padding(1)
            .bias(false)
            .init(WeightInit::NormalFanOut);
        let classifiers = (0..cfg.num_hourglasses)
            .map(|_| {
                Sequential::new()
                    .push(conv_bn_3d(cfg, v, v, 1, rng))
                    .push(Relu)
                    .push(Conv3d::new(v, 1, 3, head, rng))
            })
            .collect();
        let refinement = cfg
            .refinement
            .as_ref()
            .map(|r| DisparityRefinement::new(cfg, r, rng));
        PsmNet {
            refinement,
            config,
            feature_extraction,
            dres0,
            dres1,
            hourglasses,
            classifiers,
            training: true,
        }
    }

    /// [B, 1, D/4, H/4, W/4] logits → trilinear to [B, 1, D, H, W] → softmax over D →
    /// expected disparity [B, 1, H, W].
    pub fn regress(&self, cost: &Tensor<T>, h: usize, w: usize) -> Tensor<T> {
        let up = cost.resize_trilinear(
            [self.config.maxdisp, h, w],
            self.config.upsample_align_corners,
        );
        // fused softmax + Σ_d d·p_d over the D axis (Tensor::disparity_regression): no
        // probability volume is built in forward or backward
        up.squeeze(1).disparity_regression(1)
    }

    /// Disparities of the left image, each (N, 1, H, W): one per hourglass in training mode
    /// (first to last), the last one in eval mode. Panics unless left and right share a shape
    /// with H and W divisible by 16.
    pub fn forward(&mut self, left: &Tensor<T>, right: &Tensor<T>) -> Vec<Tensor<T>> {
        self.forward_traced(left, right, None)
    }

    /// [`PsmNet::forward`], recording intermediates into `trace` if given.
    pub fn forward_traced(
        &mut self,
        left: &Tensor<T>,
        right: &Tensor<T>,
        trace: Option<&mut PsmTrace<T>>,
    ) -> Vec<Tensor<T>> {
        let [_, _, h, w] = left.dims::<4>("PsmNet::forward");
        assert!(
            left.shape() == right.shape() && h % 16 == 0 && w % 16 == 0,
            "PsmNet::forward: left/right must share a shape with H, W multiples of 16, got {:?} and {:?}",
            left.shape(),
            right.shape()
        );
        let fl = self.feature_extraction.forward(left);
        let fr = self.feature_extraction.forward(right);
        let cost = concat_cost_volume(&fl, &fr, self.config.disp_levels());
        let c0 = self.dres0.forward(&cost);
        let cost0 = self.dres1.forward(&c0).add(&c0);

        let mut outs = Vec::new();
        let mut x = cost0.clone();
        let mut pre_first: Option<Tensor<T>> = None;
        let mut pre_prev: Option<Tensor<T>> = None;
        let mut post_prev: Option<Tensor<T>> = None;
        for (k, hg) in self.hourglasses.iter_mut().enumerate() {
            let presqu = if k == 0 {
                None
            } else {
                match self.config.hourglass_presqu {
                    HourglassPresqu::First => pre_first.clone(),
                    HourglassPresqu::Previous => pre_prev.clone(),
                }
            };
            let postsqu = if k == 0 { None } else { post_prev.clone() };
            let (out, pre, post) = hg.forward(&x, presqu.as_ref(), postsqu.as_ref());
            let out = out.add(&cost0);
            if k == 0 {
                pre_first = Some(pre.clone());
            }
            pre_prev = Some(pre);
            post_prev = Some(post);
            outs.push(out.clone());
            x = out;
        }
        let mut costs: Vec<Tensor<T>> = Vec::new();
        for (head, out) in self.classifiers.iter_mut().zip(&outs) {
            let c = head.forward(out);
            let c = match costs.last() {
                Some(prev) => c.add(prev),
                None => c,
            };
            costs.push(c);
        }
        if let Some(t) = trace {
            t.feat_left = Some(fl.clone());
            t.feat_right = Some(fr.clone());
            t.cost_volume = Some(cost.clone());
            t.cost0 = Some(cost0.clone());
            t.hourglass_outs = outs.clone();
            t.head_costs = costs.clone();
        }
        let mut disps: Vec<Tensor<T>> = if self.training {
            costs.iter().map(|c| self.regress(c, h, w)).collect()
        } else {
            vec![self.regress(costs.last().expect("at least one hourglass"), h, w)]
        };
        if let Some(r) = &mut self.refinement {
            let last = disps.last().expect("at least one hourglass");
            let refined = r.forward(last, left, right);
            if self.training {
                disps.push(refined);
            } else {
                disps = vec![refined];
            }
        }
        disps
    }
}

impl<T: Element> Module<T> for PsmNet<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        self.feature_extraction
            .visit(&child(prefix, "feature_extraction"), v);
        self.dres0.visit(&child(prefix, "dres0"), v);
        self.dres1.visit(&child(prefix, "dres1"), v);
        for (k, hg) in self.hourglasses.iter_mut().enumerate() {
            hg.visit(&child(prefix, &format!("dres{}", k + 2)), v);
        }
        for (k, c) in self.classifiers.iter_mut().enumerate() {
            c.visit(&child(prefix, &format!("classif{}", k + 1)), v);
        }
        if let Some(r) = &mut self.refinement {
            r.visit(&child(prefix, "refinement"), v);
        }
        v.training_flag(&mut self.training);
    }
}
