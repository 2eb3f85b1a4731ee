//! Weight initialisation, as PyTorch's `torch.nn.init`, from a seeded RNG (`ChaCha8Rng`).
//!
//! Fans follow PyTorch's `_calculate_fan_in_and_fan_out` for a weight of shape
//! `[s0, s1, k...]`: `fan_in = s1·Πk`, `fan_out = s0·Πk` — so for a transposed conv, whose
//! weight is `[C_in, C_out, k...]`, `fan_in` is `C_out·Πk`, as in PyTorch.
//! Bit-for-bit equality with PyTorch's initial values is impossible (different RNGs); the
//! distributions are the same.

use rand::Rng;

use crate::tensor::{Element, Tensor};

/// How a convolution's weight (and bias) are initialised.
#[derive(Clone, Copy, Debug, PartialEq)]
pub enum WeightInit {
    /// PyTorch's default for `nn.Conv*`: `kaiming_uniform_(a=√5)`, i.e. weight
    /// U(−1/√fan_in, 1/√fan_in), and bias U(−1/√fan_in, 1/√fan_in).
    TorchDefault,
    /// Xavier (Glorot) uniform weight, U(±√(6/(fan_in+fan_out))), zero bias (PoseNet).
    XavierUniform,
    /// N(0, 2/n) with n = Πk·out_channels (fan-out), zero bias — the released PSMNet loop.
    NormalFanOut,
    /// He (Kaiming) uniform for ReLU, U(±√(6/fan_in)), zero bias: keeps the activations'
    /// second moment through a stack of ReLU layers, where Xavier halves it at each.
    KaimingUniformRelu,
    /// All zeros (for tests).
    Zeros,
}

/// `(fan_in, fan_out)` of a weight shape `[s0, s1, k...]` (PyTorch's convention).
pub fn fans(shape: &[usize]) -> (usize, usize) {
    assert!(
        shape.len() >= 2,
        "fans: weight needs at least 2 dims, got {shape:?}"
    );
    let receptive: usize = shape[2..].iter().product();
    (shape[1] * receptive, shape[0] * receptive)
}

/// U(lo, hi) samples of `shape`.
pub fn uniform<T: Element>(shape: &[usize], lo: f64, hi: f64, rng: &mut impl Rng) -> Tensor<T> {
    Tensor::rand_uniform(shape, lo, hi, rng)
}

/// PyTorch's `kaiming_uniform_(w, a)` with `mode='fan_in'`, `nonlinearity='leaky_relu'`:
/// bound = √(2/(1+a²)) · √(3/fan_in). With a = √5 (the conv default) the bound is 1/√fan_in.
pub fn kaiming_uniform<T: Element>(shape: &[usize], a: f64, rng: &mut impl Rng) -> Tensor<T> {
    let (fan_in, _) = fans(shape);
    let gain = (2.0 / (1.0 + a * a)).sqrt();
    let bound = gain * (3.0 / fan_in as f64).sqrt();
    uniform(shape, -bound, bound, rng)
}

/// PyTorch's `xavier_uniform_(w, gain=1)`: U(±√(6/(fan_in+fan_out))).
pub fn xavier_uniform<T: Element>(shape: &[usize], rng: &mut impl Rng) -> Tensor<T> {
    let (fan_in, fan_out) = fans(shape);
    let bound = (6.0 / (fan_in + fan_out) as f64).sqrt();
    uniform(shape, -bound, bound, rng)
}

/// N(0, std²) samples of `shape`.
pub fn normal<T: Element>(shape: &[usize], std: f64, rng: &mut impl Rng) -> Tensor<T> {
    Tensor::randn(shape, std, rng)
}

/// A conv weight of `shape` and, if `bias`, its bias (length `bias_len`), drawn by `init`.
/// For transposed convs pass `transposed = true`: [`WeightInit::NormalFanOut`] then counts
/// the out channels from dim 1 (the released PSMNet loop never re-initialises transposed
/// convs; the models keep [`WeightInit::TorchDefault`] for them).
pub fn conv_params<T: Element>(
    shape: &[usize],
    bias_len: Option<usize>,
    init: WeightInit,
    transposed: bool,
    rng: &mut impl Rng,
) -> (Tensor<T>, Option<Tensor<T>>) {
    let (fan_in, _) = fans(shape);
    let w = match init {
        WeightInit::TorchDefault => kaiming_uniform(shape, 5f64.sqrt(), rng),
        WeightInit::XavierUniform => xavier_uniform(shape, rng),
        WeightInit::KaimingUniformRelu => kaiming_uniform(shape, 0.0, rng),
        WeightInit::NormalFanOut => {
            let out_ch = if transposed { shape[1] } else { shape[0] };
            let n = shape[2..].iter().product::<usize>() * out_ch;
            normal(shape, (2.0 / n as f64).sqrt(), rng)
        }
        WeightInit::Zeros => Tensor::zeros(shape),
    };
    let b = bias_len.map(|c| match init {
        WeightInit::TorchDefault => {
            let bound = 1.0 / (fan_in as f64).sqrt();
            uniform(&[c], -bound, bound, rng)
        }
        _ => Tensor::zeros(&[c]),
    });
    (w, b)
}
