//! Layers: convolutions (2-D, 3-D, transposed), batch normalisation, pooling, upsampling,
//! ReLU, and [`Sequential`] composition — each a [`Module`] whose parameter names are the ones
//! PyTorch's module of the same name puts in its `state_dict` (`weight`, `bias`,
//! `running_mean`, `running_var`, `num_batches_tracked`).

use rand::Rng;

use super::init::{WeightInit, conv_params};
use super::module::{Module, Visitor, child};
use crate::tensor::{Element, Tensor};

/// A module with one input and one output (what [`Sequential`] chains).
pub trait Layer<T: Element = f32>: Module<T> {
    /// Applies the layer.
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T>;
}

/// Options of a convolution layer (isotropic: the same value on every spatial axis).
#[derive(Clone, Copy, Debug, PartialEq)]
pub struct ConvOptions {
    /// Stride (default 1).
    pub stride: usize,
    /// Zero padding on each side (default 0).
    pub padding: usize,
    /// Dilation (default 1; ordinary convs only).
    pub dilation: usize,
    /// Extra size on one side of a transposed conv's output (default 0; transposed only).
    pub output_padding: usize,
    /// Whether the layer has a bias (default true, as PyTorch).
    pub bias: bool,
    /// Initialisation (default [`WeightInit::TorchDefault`]).
    pub init: WeightInit,
}

impl Default for ConvOptions {
    fn default() -> Self {
        ConvOptions {
            stride: 1,
            padding: 0,
            dilation: 1,
            output_padding: 0,
            bias: true,
            init: WeightInit::TorchDefault,
        }
    }
}

impl ConvOptions {
    /// With stride `s`.
    pub fn stride(mut self, s: usize) -> Self {
        self.stride = s;
        self
    }
    /// With padding `p`.
    pub fn padding(mut self, p: usize) -> Self {
        self.padding = p;
        self
    }
    /// With dilation `d`.
    pub fn dilation(mut self, d: usize) -> Self {
        self.dilation = d;
        self
    }
    /// With output padding `p` (transposed convs).
    pub fn output_padding(mut self, p: usize) -> Self {
        self.output_padding = p;
        self
    }
    /// With or without bias.
    pub fn bias(mut self, on: bool) -> Self {
        self.bias = on;
        self
    }
    /// With initialisation `init`.
    pub fn init(mut self, init: WeightInit) -> Self {
        self.init = init;
        self
    }
}

macro_rules! conv_layer {
    ($(#[$doc:meta])* $name:ident, $n:literal, $method:ident, transposed: $tr:tt) => {
        $(#[$doc])*
        pub struct $name<T: Element = f32> {
            /// The weight.
            pub weight: Tensor<T>,
            /// The bias (C_out), if any.
            pub bias: Option<Tensor<T>>,
            /// Stride, padding, dilation, output padding, bias and init as built.
            pub opts: ConvOptions,
        }

        impl<T: Element> $name<T> {
            /// A layer from `c_in` to `c_out` channels with a cubic kernel of side `k`.
            pub fn new(c_in: usize, c_out: usize, k: usize, opts: ConvOptions, rng: &mut impl Rng) -> Self {
                let mut shape = if $tr { vec![c_in, c_out] } else { vec![c_out, c_in] };
                shape.extend([k; $n]);
                let (w, b) = conv_params::<T>(&shape, opts.bias.then_some(c_out), opts.init, $tr, rng);
                $name { weight: w.requires_grad(), bias: b.map(|b| b.requires_grad()), opts }
            }

            /// Input channels.
            pub fn in_channels(&self) -> usize {
                self.weight.shape()[if $tr { 0 } else { 1 }]
            }

            /// Output channels.
            pub fn out_channels(&self) -> usize {
                self.weight.shape()[if $tr { 1 } else { 0 }]
            }
        }

        impl<T: Element> Module<T> for $name<T> {
            fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
                v.param(&format!("{prefix}weight"), &mut self.weight);
                if let Some(b) = &mut self.bias {
                    v.param(&format!("{prefix}bias"), b);
                }
            }
        }

        impl<T: Element> Layer<T> for $name<T> {
            fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
                let o = &self.opts;
                conv_layer!(@call $tr, x, self, o, $n, $method)
            }
        }
    };
    (@call false, $x:ident, $s:ident, $o:ident, $n:literal, $method:ident) => {
        $x.$method(&$s.weight, $s.bias.as_ref(), [$o.stride; $n], [$o.padding; $n], [$o.dilation; $n])
    };
    (@call true, $x:ident, $s:ident, $o:ident, $n:literal, $method:ident) => {
        $x.$method(&$s.weight, $s.bias.as_ref(), [$o.stride; $n], [$o.padding; $n], [$o.output_padding; $n])
    };
}

conv_layer!(
    /// 2-D convolution: (N, C_in, H, W) → (N, C_out, H', W'), weight (C_out, C_in, k, k),
    /// H' = ⌊(H + 2p − d(k−1) − 1)/s⌋ + 1.
    Conv2d, 2, conv2d, transposed: false
);
conv_layer!(
    /// 3-D convolution: (N, C_in, D, H, W) → (N, C_out, D', H', W'), weight (C_out, C_in, k, k, k).
    Conv3d, 3, conv3d, transposed: false
);
conv_layer!(
    /// 2-D transposed convolution, weight (C_in, C_out, k, k) as PyTorch stores it;
    /// H' = (H − 1)s − 2p + k + output_padding.
    ConvTranspose2d, 2, conv_transpose2d, transposed: true
);
conv_layer!(
    /// 3-D transposed convolution, weight (C_in, C_out, k, k, k) as PyTorch stores it.
    ConvTranspose3d, 3, conv_transpose3d, transposed: true
);

/// Batch normalisation over every axis but the channel axis 1 of (N, C, ...): PyTorch's
/// `BatchNorm2d` / `BatchNorm3d`. Training mode normalises with the batch mean and biased
/// variance and updates `running_*` (unbiased variance, `momentum`); eval mode uses
/// `running_*`. Parameters `weight` (γ) and `bias` (β); buffers `running_mean`,
/// `running_var`, `num_batches_tracked`.
pub struct BatchNorm<T: Element = f32> {
    /// γ (C), initialised to 1.
    pub weight: Tensor<T>,
    /// β (C), initialised to 0.
    pub bias: Tensor<T>,
    /// Running mean (C), initialised to 0.
    pub running_mean: Tensor<T>,
    /// Running (unbiased) variance (C), initialised to 1.
    pub running_var: Tensor<T>,
    /// Training-mode forwards so far (PyTorch's `num_batches_tracked`).
    pub num_batches_tracked: i64,
    /// Running-average momentum; `None` is PyTorch's cumulative average (1/num_batches_tracked).
    pub momentum: Option<f64>,
    /// Added to the variance.
    pub eps: f64,
    /// Training (batch statistics) or eval (running statistics).
    pub training: bool,
}

/// PyTorch's `nn.BatchNorm2d`.
pub type BatchNorm2d<T = f32> = BatchNorm<T>;
/// PyTorch's `nn.BatchNorm3d`.
pub type BatchNorm3d<T = f32> = BatchNorm<T>;

impl<T: Element> BatchNorm<T> {
    /// `c` channels with PyTorch's defaults: eps 1e-5, momentum 0.1, training mode.
    pub fn new(c: usize) -> Self {
        Self::with(c, 1e-5, 0.1)
    }

    /// `c` channels with the given eps and momentum.
    pub fn with(c: usize, eps: f64, momentum: f64) -> Self {
        BatchNorm {
            weight: Tensor::ones(&[c]).requires_grad(),
            bias: Tensor::zeros(&[c]).requires_grad(),
            running_mean: Tensor::zeros(&[c]),
            running_var: Tensor::ones(&[c]),
            num_batches_tracked: 0,
            momentum: Some(momentum),
            eps,
            training: true,
        }
    }
}

impl<T: Element> Module<T> for BatchNorm<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        v.param(&format!("{prefix}weight"), &mut self.weight);
        v.param(&format!("{prefix}bias"), &mut self.bias);
        v.buffer(&format!("{prefix}running_mean"), &mut self.running_mean);
        v.buffer(&format!("{prefix}running_var"), &mut self.running_var);
        v.counter(
            &format!("{prefix}num_batches_tracked"),
            &mut self.num_batches_tracked,
        );
        v.training_flag(&mut self.training);
    }
}

impl<T: Element> Layer<T> for BatchNorm<T> {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let momentum = if self.training {
            self.num_batches_tracked += 1;
            self.momentum
                .unwrap_or(1.0 / self.num_batches_tracked as f64)
        } else {
            0.0
        };
        x.batch_norm(
            &self.weight,
            &self.bias,
            &mut self.running_mean,
            &mut self.running_var,
            self.training,
            momentum,
            self.eps,
        )
    }
}

/// ReLU, max(x, 0). No parameters.
#[derive(Clone, Copy, Debug, Default)]
pub struct Relu;

impl<T: Element> Module<T> for Relu {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for Relu {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        x.relu()
    }
}

/// Group normalisation (Wu & He 2018; PyTorch's `nn.GroupNorm`) of (N, C, ...): the
/// channels split into `groups` groups of `C/groups`, each normalised per sample over its
/// channels and positions, `y = (x − μ_{n,g}) / √(σ²_{n,g} + eps) · γ_c + β_c` (biased
/// variance). No batch statistics, so the same in training and evaluation and for any batch
/// size. Parameters `weight` (γ, C, initialised to 1) and `bias` (β, C, 0). Composed of
/// differentiable tensor ops, so its gradient is theirs.
pub struct GroupNorm<T: Element = f32> {
    /// γ (C).
    pub weight: Tensor<T>,
    /// β (C).
    pub bias: Tensor<T>,
    /// Number of groups; divides C.
    pub groups: usize,
    /// Added to the variance (PyTorch: 1e-5).
    pub eps: f64,
}

impl<T: Element> GroupNorm<T> {
    /// `c` channels in `groups` groups, eps 1e-5. Panics unless `groups` divides `c`.
    pub fn new(groups: usize, c: usize) -> Self {
        assert!(
            groups > 0 && c % groups == 0,
            "GroupNorm::new: {groups} groups do not divide {c} channels"
        );
        GroupNorm {
            weight: Tensor::ones(&[c]).requires_grad(),
            bias: Tensor::zeros(&[c]).requires_grad(),
            groups,
            eps: 1e-5,
        }
    }
}

impl<T: Element> Module<T> for GroupNorm<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        v.param(&format!("{prefix}weight"), &mut self.weight);
        v.param(&format!("{prefix}bias"), &mut self.bias);
    }
}

impl<T: Element> Layer<T> for GroupNorm<T> {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        let shape = x.shape().to_vec();
        assert!(
            shape.len() >= 2 && shape[1] == self.weight.shape()[0],
            "GroupNorm::forward: expected (N, {}, ...), got {shape:?}",
            self.weight.shape()[0]
        );
        let (n, c) = (shape[0], shape[1]);
        let per_group = x.numel() / (n * self.groups);
        let g = x.reshape(&[n, self.groups, per_group]);
        let centred = g.sub(&g.mean_axes(&[2], true));
        let var = centred.square().mean_axes(&[2], true);
        let normed = centred
            .div(&var.add_scalar(self.eps).sqrt())
            .reshape(&shape);
        let mut affine = vec![1; shape.len()];
        affine[1] = c;
        normed
            .mul(&self.weight.reshape(&affine))
            .add(&self.bias.reshape(&affine))
    }
}

/// Leaky ReLU, `x` for x > 0 and `slope·x` otherwise. No parameters.
#[derive(Clone, Copy, Debug)]
pub struct LeakyRelu {
    /// The negative slope, in (0, 1).
    pub slope: f64,
}

impl<T: Element> Module<T> for LeakyRelu {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for LeakyRelu {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        x.leaky_relu(self.slope)
    }
}

/// Max pooling (N, C, H, W), kernel `k`, stride `s`, padding `p` (−∞ padding).
#[derive(Clone, Copy, Debug)]
pub struct MaxPool2d {
    /// Kernel side.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
    /// Padding on each side.
    pub padding: usize,
}

impl<T: Element> Module<T> for MaxPool2d {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for MaxPool2d {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        x.max_pool2d(self.kernel, self.stride, self.padding)
    }
}

/// Average pooling (N, C, H, W) with kernel `k`, stride `s`, no padding.
#[derive(Clone, Copy, Debug)]
pub struct AvgPool2d {
    /// Kernel side.
    pub kernel: usize,
    /// Stride.
    pub stride: usize,
}

impl<T: Element> Module<T> for AvgPool2d {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for AvgPool2d {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        x.avg_pool2d(self.kernel, self.stride)
    }
}

/// Average pooling with a rectangular window `kh × kw` and stride equal to the window, no
/// padding, floor mode (rows/columns that do not fill a window are dropped): (N, C, H, W) →
/// (N, C, ⌊H/kh⌋, ⌊W/kw⌋). Built from crop + reshape + mean, so it needs no pooling kernel.
pub fn avg_pool2d_rect<T: Element>(x: &Tensor<T>, kh: usize, kw: usize) -> Tensor<T> {
    let [n, c, h, w] = x.dims::<4>("avg_pool2d_rect");
    assert!(
        kh >= 1 && kw >= 1 && kh <= h && kw <= w,
        "avg_pool2d_rect: window {kh}x{kw} does not fit input {h}x{w}"
    );
    let (oh, ow) = (h / kh, w / kw);
    let mut y = x.clone();
    if oh * kh != h {
        y = y.narrow(2, 0, oh * kh);
    }
    if ow * kw != w {
        y = y.narrow(3, 0, ow * kw);
    }
    y.reshape(&[n, c, oh, kh, ow, kw]).mean_axes(&[3, 5], false)
}

/// Nearest upsampling of (N, C, H, W) to a fixed size (PyTorch `nearest`: src = ⌊dst·in/out⌋).
#[derive(Clone, Copy, Debug)]
pub struct UpsampleNearest2d {
    /// Output [H', W'].
    pub size: [usize; 2],
}

impl<T: Element> Module<T> for UpsampleNearest2d {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for UpsampleNearest2d {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        x.resize_nearest(self.size)
    }
}

/// Bilinear upsampling of (N, C, H, W) to a fixed size.
#[derive(Clone, Copy, Debug)]
pub struct UpsampleBilinear2d {
    /// Output [H', W'].
    pub size: [usize; 2],
    /// PyTorch's `align_corners`.
    pub align_corners: bool,
}

impl<T: Element> Module<T> for UpsampleBilinear2d {
    fn visit(&mut self, _prefix: &str, _v: &mut dyn Visitor<T>) {}
}

impl<T: Element> Layer<T> for UpsampleBilinear2d {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        x.resize_bilinear(self.size, self.align_corners)
    }
}

/// A chain of layers named by position, `0.`, `1.`, ... — PyTorch's `nn.Sequential`, so a
/// ReLU at index 1 takes a name even though it has no parameters, exactly as in PyTorch.
pub struct Sequential<T: Element = f32> {
    layers: Vec<Box<dyn Layer<T>>>,
}

impl<T: Element> Default for Sequential<T> {
    fn default() -> Self {
        Self::new()
    }
}

impl<T: Element> Sequential<T> {
    /// An empty chain.
    pub fn new() -> Self {
        Sequential { layers: Vec::new() }
    }

    /// Appends `layer` (builder style).
    pub fn push(mut self, layer: impl Layer<T> + 'static) -> Self {
        self.layers.push(Box::new(layer));
        self
    }

    /// Appends a boxed layer.
    pub fn push_boxed(&mut self, layer: Box<dyn Layer<T>>) {
        self.layers.push(layer);
    }

    /// Number of layers.
    pub fn len(&self) -> usize {
        self.layers.len()
    }

    /// Whether the chain is empty.
    pub fn is_empty(&self) -> bool {
        self.layers.is_empty()
    }

    /// Applies layers `range` only (`forward` is `forward_range(x, 0..len)`): a network
    /// that joins a side input between two layers runs its chain in two parts.
    pub fn forward_range(&mut self, x: &Tensor<T>, range: std::ops::Range<usize>) -> Tensor<T> {
        assert!(
            range.start <= range.end && range.end <= self.layers.len(),
            "Sequential::forward_range: layers {range:?} of a chain of {}",
            self.layers.len()
        );
        let mut y = x.clone();
        for l in &mut self.layers[range] {
            y = l.forward(&y);
        }
        y
    }
}

impl<T: Element> Module<T> for Sequential<T> {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<T>) {
        for (i, l) in self.layers.iter_mut().enumerate() {
            l.visit(&child(prefix, &i.to_string()), v);
        }
    }
}

impl<T: Element> Layer<T> for Sequential<T> {
    fn forward(&mut self, x: &Tensor<T>) -> Tensor<T> {
        self.forward_range(x, 0..self.layers.len())
    }
}
