//! Smoothness priors of the residual flow: the depth-aware second-order term of Eq. 7 and a
//! first-order edge-aware alternative.

use crate::tensor::{Element, Tensor};

/// Second difference along `axis` over the pixels where the stencil fits:
/// `∇²f(i) = f(i−1) − 2f(i) + f(i+1)`; the axis shrinks by 2. Axis 3 is x (W), axis 2 is y (H).
pub fn second_difference<T: Element>(x: &Tensor<T>, axis: usize) -> Tensor<T> {
    let n = x.shape()[axis];
    assert!(
        n >= 3,
        "second_difference: axis {axis} has only {n} entries"
    );
    x.narrow(axis, 0, n - 2)
        .sub(&(x.narrow(axis, 1, n - 2) * 2.0))
        .add(&x.narrow(axis, 2, n - 2))
}

/// First difference along `axis`: `∇f(i) = f(i+1) − f(i)`; the axis shrinks by 1.
pub fn first_difference<T: Element>(x: &Tensor<T>, axis: usize) -> Tensor<T> {
    let n = x.shape()[axis];
    assert!(n >= 2, "first_difference: axis {axis} has only {n} entries");
    x.narrow(axis, 1, n - 1).sub(&x.narrow(axis, 0, n - 1))
}

/// Depth normalised by its per-image mean, `D / mean_{C,H,W}(D)`, as a constant (SPEC §6
/// choice; raw metres would make `exp(−|∇²D|)` vanish at range). `(N,1,H,W)`.
pub fn mean_normalised_depth<T: Element>(depth: &Tensor<T>) -> Tensor<T> {
    let d = depth.detach();
    d.div(&d.mean_axes(&[1, 2, 3], true))
}

/// Depth-aware smoothness (Eq. 7, SPEC §6):
/// `L_das = Σ_{d∈{x,y}} mean_x |∇²_d F(x)|₁ · exp(−|∇²_d D̄(x)|)` with
/// `D̄ = D / mean(D)` per image (constant), `|·|₁` summed over the two flow channels, and each
/// mean over the batch and the pixels where the stencil fits (`N·H·(W−2)`, `N·(H−2)·W`).
/// `flow (N,2,H,W)` (the residual flow), `depth (N,1,H,W)` at the same scale → scalar.
/// The `1/2^s` weight of scale `s` is applied by the multi-scale combiner.
/// Differentiable in the flow (`d|a|/da = 0` at 0).
pub fn depth_aware_smoothness<T: Element>(flow: &Tensor<T>, depth: &Tensor<T>) -> Tensor<T> {
    let [n, c, h, w] = flow.dims::<4>("depth_aware_smoothness");
    assert_eq!(
        depth.shape(),
        &[n, 1, h, w],
        "depth_aware_smoothness: depth {:?} does not match flow {:?}",
        depth.shape(),
        flow.shape()
    );
    let _ = c;
    let dn = mean_normalised_depth(depth);
    let term = |axis: usize| {
        let f = second_difference(flow, axis).abs().sum_axes(&[1], true);
        let wgt = second_difference(&dn, axis).abs().neg().exp();
        f.mul(&wgt).mean()
    };
    term(3).add(&term(2))
}

/// First-order edge-aware smoothness (monodepth / GeoNet style), an alternative to Eq. 7:
/// `Σ_{d∈{x,y}} mean_x |∇_d F(x)|₁ · exp(−mean_c |∇_d I(x)|)`, `∇` the forward difference,
/// means over the batch and the `N·H·(W−1)`, `N·(H−1)·W` pixels where it is defined.
/// `flow (N,2,H,W)`, `guide (N,C,H,W)` (an image or a depth map, constant) → scalar.
pub fn first_order_smoothness<T: Element>(flow: &Tensor<T>, guide: &Tensor<T>) -> Tensor<T> {
    let g = guide.detach();
    let term = |axis: usize| {
        let f = first_difference(flow, axis).abs().sum_axes(&[1], true);
        let wgt = first_difference(&g, axis)
            .abs()
            .mean_axes(&[1], true)
            .neg()
            .exp();
        f.mul(&wgt).mean()
    };
    term(3).add(&term(2))
}

/// A smoothness prior of the residual flow at one scale: `flow (N,2,H,W)`, the depth
/// `(N,1,H,W)` and image `(N,C,H,W)` of the frame the flow starts from → scalar.
///
/// The losses take any implementation: [`DepthAwareSmoothness`] (Eq. 7),
/// [`FirstOrderSmoothness`], or a closure `|flow, depth, image| -> Tensor`.
pub trait SmoothnessFn<T: Element> {
    /// The scalar smoothness term.
    fn smoothness(&self, flow: &Tensor<T>, depth: &Tensor<T>, image: &Tensor<T>) -> Tensor<T>;
}

impl<T: Element, F> SmoothnessFn<T> for F
where
    F: Fn(&Tensor<T>, &Tensor<T>, &Tensor<T>) -> Tensor<T>,
{
    fn smoothness(&self, flow: &Tensor<T>, depth: &Tensor<T>, image: &Tensor<T>) -> Tensor<T> {
        self(flow, depth, image)
    }
}

/// Eq. 7 as a [`SmoothnessFn`] ([`depth_aware_smoothness`]; the image is unused).
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct DepthAwareSmoothness;

impl<T: Element> SmoothnessFn<T> for DepthAwareSmoothness {
    fn smoothness(&self, flow: &Tensor<T>, depth: &Tensor<T>, _image: &Tensor<T>) -> Tensor<T> {
        depth_aware_smoothness(flow, depth)
    }
}

/// [`first_order_smoothness`] guided by the image, as a [`SmoothnessFn`].
#[derive(Clone, Copy, Debug, Default, PartialEq, Eq)]
pub struct FirstOrderSmoothness;

impl<T: Element> SmoothnessFn<T> for FirstOrderSmoothness {
    fn smoothness(&self, flow: &Tensor<T>, _depth: &Tensor<T>, image: &Tensor<T>) -> Tensor<T> {
        first_order_smoothness(flow, image)
    }
}

/// Order of the smoothness prior's differences.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SmoothnessOrder {
    /// Second differences `∇²` (Eq. 7, the paper): piecewise-*affine* flow is free, a step
    /// of height `h` costs `2h` per crossing.
    Second,
    /// First differences `∇` (GeoNet, monodepth): piecewise-*constant* flow is free, a step
    /// of height `h` costs `h` per crossing.
    First,
}

/// What discounts the smoothness penalty at a pixel: `w = exp(−|∇ᵏ g|)` with the guide `g`.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
#[serde(rename_all = "kebab-case")]
pub enum SmoothnessGuide {
    /// Depth divided by its per-image mean, `g = D / mean(D)` (SPEC §6 choice; the crate's
    /// default so far).
    DepthMean,
    /// Depth in metres, `g = D` (Eq. 7 as printed): the weight vanishes wherever depth
    /// changes by more than a few metres between neighbours (far edges, the horizon).
    DepthRaw,
    /// Inverse depth in 1/m scaled by 10, `g = 10/D`: object boundaries against a farther
    /// background are discounted whatever the range, with the same curvature for near and
    /// far surfaces of one object.
    InverseDepth,
    /// The image: `w = exp(−mean_c |∇ᵏ I|)` (GeoNet's edge-aware weight).
    Image,
    /// No discount: `w = 1`.
    None,
}

/// The configurable smoothness prior of the residual flow at one scale:
/// `S = Σ_{d∈{x,y}} mean_x |∇ᵏ_d F(x)|₁ · exp(−|∇ᵏ_d g(x)|)` with `k` = [`SmoothnessOrder`]
/// and `g` = [`SmoothnessGuide`] (a constant; for the image guide the per-channel
/// differences are averaged). `Smoothness { order: Second, guide: DepthMean }` is
/// [`depth_aware_smoothness`] exactly.
#[derive(Clone, Copy, Debug, PartialEq, Eq, serde::Serialize, serde::Deserialize)]
pub struct Smoothness {
    /// First or second differences.
    pub order: SmoothnessOrder,
    /// The edge guide of the weight.
    pub guide: SmoothnessGuide,
}

impl Default for Smoothness {
    /// Eq. 7 with the SPEC's mean-normalised depth.
    fn default() -> Self {
        Smoothness {
            order: SmoothnessOrder::Second,
            guide: SmoothnessGuide::DepthMean,
        }
    }
}

impl Smoothness {
    fn difference<T: Element>(&self, x: &Tensor<T>, axis: usize) -> Tensor<T> {
        match self.order {
            SmoothnessOrder::Second => second_difference(x, axis),
            SmoothnessOrder::First => first_difference(x, axis),
        }
    }

    /// The per-pixel penalty maps `[x, y]`: `|∇ᵏ_d F|₁ · w_d`, shapes `(N,1,H,W−k)` and
    /// `(N,1,H−k,W)`; [`SmoothnessFn::smoothness`] is the sum of their means. Entry `i` of a
    /// second difference belongs to pixel `i + 1`, of a first difference to pixel `i`.
    pub fn maps<T: Element>(
        &self,
        flow: &Tensor<T>,
        depth: &Tensor<T>,
        image: &Tensor<T>,
    ) -> [Tensor<T>; 2] {
        let [n, _, h, w] = flow.dims::<4>("Smoothness::maps");
        assert_eq!(
            depth.shape(),
            &[n, 1, h, w],
            "Smoothness::maps: depth {:?} does not match flow {:?}",
            depth.shape(),
            flow.shape()
        );
        let guide = match self.guide {
            SmoothnessGuide::DepthMean => Some(mean_normalised_depth(depth)),
            SmoothnessGuide::DepthRaw => Some(depth.detach()),
            SmoothnessGuide::InverseDepth => {
                Some(depth.detach().maximum_scalar(1e-3).rdiv_scalar(10.0))
            }
            SmoothnessGuide::Image => Some(image.detach()),
            SmoothnessGuide::None => None,
        };
        let term = |axis: usize| {
            let f = self.difference(flow, axis).abs().sum_axes(&[1], true);
            match &guide {
                Some(g) => {
                    let wgt = self
                        .difference(g, axis)
                        .abs()
                        .mean_axes(&[1], true)
                        .neg()
                        .exp();
                    f.mul(&wgt)
                }
                None => f,
            }
        };
        [term(3), term(2)]
    }
}

impl<T: Element> SmoothnessFn<T> for Smoothness {
    fn smoothness(&self, flow: &Tensor<T>, depth: &Tensor<T>, image: &Tensor<T>) -> Tensor<T> {
        let [x, y] = self.maps(flow, depth, image);
        x.mean().add(&y.mean())
    }
}
