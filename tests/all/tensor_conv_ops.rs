//! The tensor-level convolution ops (`conv2d`, `conv3d`, `conv_transpose2d`,
//! `conv_transpose3d`): gradients through the tape against central differences in f64 with the
//! core's public `gradcheck` (relative error ≤ 1e-6), proptest over small awkward shapes;
//! the transposed ops against the input gradient of the plain ones (adjointness through the
//! tape); partial `requires_grad`; and the misuse panics, which name the op and the shapes.

use proptest::prelude::*;
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::tensor::{GradcheckOptions, Tensor, gradcheck, no_grad};

fn rand_t(shape: &[usize], rng: &mut ChaCha8Rng) -> Tensor<f64> {
    Tensor::rand_uniform(shape, -1.0, 1.0, rng)
}

/// Tolerance 1e-6. A convolution is linear in each input separately (gradcheck perturbs one
/// input at a time), so central differences have no truncation error at any step; a step of
/// 1e-3 instead of the default 1e-6 keeps the rounding noise of `Σ cot·y` well under the
/// tolerance on the larger fixed shapes.
fn opts(seed: u64) -> GradcheckOptions {
    GradcheckOptions {
        tol: 1e-6,
        eps: 1e-3,
        seed,
        ..GradcheckOptions::default()
    }
}

proptest! {
    #![proptest_config(ProptestConfig::with_cases(40))]

    /// `conv2d_nearest_up` (the folded kernel on the coarse input) is the stride-`f`
    /// convolution of the input upsampled ×`f` by nearest neighbour: the same output and the
    /// same gradients of the input, weight and bias (f64, within rounding), at factors 1–3 and
    /// paddings up to past the kernel (where the coarse input is padded after, or cropped);
    /// and its own gradients against central differences.
    #[test]
    fn conv2d_nearest_up_is_the_convolution_of_the_upsampled_input(
        n in 1usize..3, ci in 1usize..3, co in 1usize..3, h in 1usize..5, w in 1usize..6,
        k in 1usize..8, f in 1usize..4, p in 0usize..5, bias: bool, seed: u64,
    ) {
        prop_assume!(f * h + 2 * p >= k && f * w + 2 * p >= k);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut inputs = vec![rand_t(&[n, ci, h, w], &mut rng), rand_t(&[co, ci, k, k], &mut rng)];
        if bias {
            inputs.push(rand_t(&[co], &mut rng));
        }
        let fast = |xs: &[Tensor<f64>]| xs[0].conv2d_nearest_up(&xs[1], xs.get(2), f, p);
        let slow = |xs: &[Tensor<f64>]| {
            xs[0].resize_nearest([f * h, f * w]).conv2d(&xs[1], xs.get(2), [f, f], [p, p], [1, 1])
        };
        let leaves: Vec<Tensor<f64>> = inputs.iter().map(|t| t.detach().requires_grad()).collect();
        let (yf, ys) = no_grad(|| (fast(&leaves), slow(&leaves)));
        prop_assert_eq!(yf.shape(), ys.shape());
        for (a, b) in yf.data().iter().zip(ys.data()) {
            prop_assert!((a - b).abs() < 1e-12, "{} vs {}", a, b);
        }
        let cot = rand_t(ys.shape(), &mut rng);
        // one graph per backward: each pass builds its own
        let grads = |f: &dyn Fn(&[Tensor<f64>]) -> Tensor<f64>| {
            for l in &leaves {
                l.zero_grad();
            }
            f(&leaves).mul(&cot).sum().backward();
            leaves.iter().map(|l| l.grad().unwrap().data().to_vec()).collect::<Vec<_>>()
        };
        let (gf, gs) = (grads(&fast), grads(&slow));
        for (a, b) in gf.iter().flatten().zip(gs.iter().flatten()) {
            prop_assert!((a - b).abs() < 1e-11, "gradient {} vs {}", a, b);
        }
        let r = gradcheck(fast, &inputs, &opts(seed));
        prop_assert!(r.is_ok(), "{:?}", r.err());
    }

    #[test]
    fn conv2d_gradcheck(n in 1usize..3, ci in 1usize..4, co in 1usize..4, h in 1usize..7, w in 1usize..7,
                        kh in 1usize..4, kw in 1usize..4, s in [1usize..3, 1usize..3], p in [0usize..2, 0usize..2],
                        d in [1usize..3, 1usize..3], bias: bool, seed: u64) {
        prop_assume!(h + 2 * p[0] > d[0] * (kh - 1) && w + 2 * p[1] > d[1] * (kw - 1));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut inputs = vec![rand_t(&[n, ci, h, w], &mut rng), rand_t(&[co, ci, kh, kw], &mut rng)];
        if bias {
            inputs.push(rand_t(&[co], &mut rng));
        }
        let r = gradcheck(|xs| xs[0].conv2d(&xs[1], xs.get(2), s, p, d), &inputs, &opts(seed));
        prop_assert!(r.is_ok(), "{:?}", r.err());
    }

    #[test]
    fn conv3d_gradcheck(ci in 1usize..3, co in 1usize..3, dhw in [1usize..5, 1usize..5, 1usize..5],
                        k in [1usize..4, 1usize..4, 1usize..4], s in [1usize..3, 1usize..3, 1usize..3],
                        p in [0usize..2, 0usize..2, 0usize..2], bias: bool, seed: u64) {
        prop_assume!((0..3).all(|a| dhw[a] + 2 * p[a] >= k[a]));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut inputs = vec![rand_t(&[1, ci, dhw[0], dhw[1], dhw[2]], &mut rng), rand_t(&[co, ci, k[0], k[1], k[2]], &mut rng)];
        if bias {
            inputs.push(rand_t(&[co], &mut rng));
        }
        let r = gradcheck(|xs| xs[0].conv3d(&xs[1], xs.get(2), s, p, [1, 1, 1]), &inputs, &opts(seed));
        prop_assert!(r.is_ok(), "{:?}", r.err());
    }

    #[test]
    fn conv_transpose2d_gradcheck(n in 1usize..3, ci in 1usize..4, co in 1usize..4, h in 1usize..5, w in 1usize..5,
                                  kh in 1usize..5, kw in 1usize..5, s in [1usize..4, 1usize..4], p in [0usize..2, 0usize..2],
                                  opr in [0usize..3, 0usize..3], bias: bool, seed: u64) {
        let op = [opr[0] % s[0], opr[1] % s[1]];
        prop_assume!((h - 1) * s[0] + kh + op[0] > 2 * p[0] && (w - 1) * s[1] + kw + op[1] > 2 * p[1]);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut inputs = vec![rand_t(&[n, ci, h, w], &mut rng), rand_t(&[ci, co, kh, kw], &mut rng)];
        if bias {
            inputs.push(rand_t(&[co], &mut rng));
        }
        let r = gradcheck(|xs| xs[0].conv_transpose2d(&xs[1], xs.get(2), s, p, op), &inputs, &opts(seed));
        prop_assert!(r.is_ok(), "{:?}", r.err());
    }

    #[test]
    fn conv_transpose3d_gradcheck(ci in 1usize..3, co in 1usize..3, dhw in [1usize..4, 1usize..4, 1usize..4],
                                  k in [1usize..4, 1usize..4, 1usize..4], s in [1usize..3, 1usize..3, 1usize..3],
                                  p in [0usize..2, 0usize..2, 0usize..2], opr in [0usize..2, 0usize..2, 0usize..2],
                                  bias: bool, seed: u64) {
        let op = [opr[0] % s[0], opr[1] % s[1], opr[2] % s[2]];
        prop_assume!((0..3).all(|a| (dhw[a] - 1) * s[a] + k[a] + op[a] > 2 * p[a]));
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let mut inputs = vec![rand_t(&[1, ci, dhw[0], dhw[1], dhw[2]], &mut rng), rand_t(&[ci, co, k[0], k[1], k[2]], &mut rng)];
        if bias {
            inputs.push(rand_t(&[co], &mut rng));
        }
        let r = gradcheck(|xs| xs[0].conv_transpose3d(&xs[1], xs.get(2), s, p, op), &inputs, &opts(seed));
        prop_assert!(r.is_ok(), "{:?}", r.err());
    }

    /// `conv_transpose2d(y; w)` equals the input gradient of `conv2d(·; w)` with cotangent y,
    /// computed through the tape, whenever the shapes round-trip.
    #[test]
    fn conv_transpose_is_the_tape_adjoint_of_conv(n in 1usize..3, ci in 1usize..4, co in 1usize..4, h in 2usize..9, w in 2usize..9,
                                                  k in 1usize..4, s in 1usize..3, p in 0usize..2, seed: u64) {
        prop_assume!(h + 2 * p >= k && w + 2 * p >= k);
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let x = rand_t(&[n, ci, h, w], &mut rng).requires_grad();
        let wt = rand_t(&[co, ci, k, k], &mut rng);
        let y = x.conv2d(&wt, None, [s, s], [p, p], [1, 1]);
        let cot = rand_t(y.shape(), &mut rng);
        y.backward_with(cot.clone());
        let gx = x.grad().unwrap();
        let [_, _, ho, wo] = y.dims::<4>("test");
        // the transposed output size (ho − 1)s − 2p + k + op must come back to (h, w)
        let op = [h + 2 * p - k - (ho - 1) * s, w + 2 * p - k - (wo - 1) * s];
        let t = cot.conv_transpose2d(&wt, None, [s, s], [p, p], op);
        prop_assert_eq!(t.shape(), gx.shape());
        let err = t.data().iter().zip(gx.data()).fold(0.0f64, |m, (a, b)| m.max((a - b).abs()));
        prop_assert!(err < 1e-12, "max |convᵀ(y) − ∂⟨conv(x), y⟩/∂x| = {err}");
    }
}

/// The 1×1 fast path, the k3 p1 ResNet block shape and the PSMNet 3-D shapes, with every
/// element checked (bigger than the proptest shapes, so several tiles and tasks).
#[test]
fn gradcheck_fixed_network_shapes() {
    let mut rng = ChaCha8Rng::seed_from_u64(5);
    let x = rand_t(&[2, 6, 9, 11], &mut rng);
    let w1 = rand_t(&[4, 6, 1, 1], &mut rng);
    let b1 = rand_t(&[4], &mut rng);
    gradcheck(
        |xs| xs[0].conv2d(&xs[1], Some(&xs[2]), [1, 1], [0, 0], [1, 1]),
        &[x.clone(), w1, b1],
        &opts(1),
    )
    .unwrap();
    let w3 = rand_t(&[5, 6, 3, 3], &mut rng);
    gradcheck(
        |xs| xs[0].conv2d(&xs[1], None, [2, 2], [1, 1], [1, 1]),
        &[x, w3],
        &opts(2),
    )
    .unwrap();
    let v = rand_t(&[1, 3, 4, 5, 6], &mut rng);
    let w = rand_t(&[2, 3, 3, 3, 3], &mut rng);
    gradcheck(
        |xs| xs[0].conv3d(&xs[1], None, [2, 2, 2], [1, 1, 1], [1, 1, 1]),
        &[v.clone(), w],
        &opts(3),
    )
    .unwrap();
    let wt = rand_t(&[3, 2, 3, 3, 3], &mut rng);
    let bt = rand_t(&[2], &mut rng);
    let y = gradcheck(
        |xs| xs[0].conv_transpose3d(&xs[1], Some(&xs[2]), [2, 2, 2], [1, 1, 1], [1, 1, 1]),
        &[v, wt, bt],
        &opts(4),
    )
    .unwrap();
    assert!(y.checked > 0);
}

#[test]
fn output_shapes() {
    let x = Tensor::<f32>::zeros(&[2, 3, 9, 13]);
    let w = Tensor::<f32>::zeros(&[5, 3, 3, 3]);
    assert_eq!(
        x.conv2d(&w, None, [2, 2], [1, 1], [1, 1]).shape(),
        &[2, 5, 5, 7]
    );
    assert_eq!(
        x.conv2d(&w, None, [1, 1], [2, 2], [2, 2]).shape(),
        &[2, 5, 9, 13]
    );
    let wt = Tensor::<f32>::zeros(&[3, 4, 3, 3]);
    assert_eq!(
        x.conv_transpose2d(&wt, None, [2, 2], [1, 1], [1, 1])
            .shape(),
        &[2, 4, 18, 26]
    );
    let v = Tensor::<f32>::zeros(&[1, 8, 12, 16, 20]);
    let w3 = Tensor::<f32>::zeros(&[16, 8, 3, 3, 3]);
    let down = v.conv3d(&w3, None, [2, 2, 2], [1, 1, 1], [1, 1, 1]);
    assert_eq!(down.shape(), &[1, 16, 6, 8, 10]);
    let up = down.conv_transpose3d(
        &Tensor::zeros(&[16, 8, 3, 3, 3]),
        None,
        [2, 2, 2],
        [1, 1, 1],
        [1, 1, 1],
    );
    assert_eq!(up.shape(), &[1, 8, 12, 16, 20]);
}

#[test]
fn gradients_only_where_required() {
    let mut rng = ChaCha8Rng::seed_from_u64(9);
    let x = rand_t(&[1, 2, 5, 5], &mut rng);
    let w = rand_t(&[3, 2, 3, 3], &mut rng).requires_grad();
    let b = rand_t(&[3], &mut rng);
    let y = x.conv2d(&w, Some(&b), [1, 1], [1, 1], [1, 1]);
    y.sum().backward();
    assert!(x.grad().is_none() && b.grad().is_none());
    let gw = w.grad().unwrap();
    // ∂Σy/∂w[o,c,a,e] = Σ over positions of the shifted input: the same for every o
    assert_eq!(gw.shape(), &[3, 2, 3, 3]);
    assert_eq!(&gw.data()[..18], &gw.data()[18..36]);
}

#[test]
#[should_panic(
    expected = "conv2d: input has 3 channels but the weight expects 4 (x shape [1, 3, 8, 8], w shape [2, 4, 3, 3]"
)]
fn conv2d_channel_mismatch_panics() {
    Tensor::<f32>::zeros(&[1, 3, 8, 8]).conv2d(
        &Tensor::zeros(&[2, 4, 3, 3]),
        None,
        [1, 1],
        [1, 1],
        [1, 1],
    );
}

#[test]
#[should_panic(
    expected = "conv2d: expected a 4-d input, got x shape [3, 8, 8], w shape [2, 3, 3, 3]"
)]
fn conv2d_wrong_rank_panics() {
    Tensor::<f32>::zeros(&[3, 8, 8]).conv2d(
        &Tensor::zeros(&[2, 3, 3, 3]),
        None,
        [1, 1],
        [1, 1],
        [1, 1],
    );
}

#[test]
#[should_panic(expected = "conv3d: expected a 5-d weight")]
fn conv3d_wrong_weight_rank_panics() {
    Tensor::<f32>::zeros(&[1, 3, 4, 8, 8]).conv3d(
        &Tensor::zeros(&[2, 3, 3, 3]),
        None,
        [1, 1, 1],
        [1, 1, 1],
        [1, 1, 1],
    );
}

#[test]
#[should_panic(
    expected = "conv2d: kernel [1, 5, 5] with dilation [1, 1, 1] is larger than the padded input"
)]
fn conv2d_kernel_too_large_panics() {
    Tensor::<f32>::zeros(&[1, 3, 3, 8]).conv2d(
        &Tensor::zeros(&[2, 3, 5, 5]),
        None,
        [1, 1],
        [0, 0],
        [1, 1],
    );
}

#[test]
#[should_panic(
    expected = "conv2d: bias must have shape [2], got x shape [1, 3, 8, 8], w shape [2, 3, 3, 3], bias shape [3]"
)]
fn conv2d_bias_shape_panics() {
    let b = Tensor::<f32>::zeros(&[3]);
    Tensor::<f32>::zeros(&[1, 3, 8, 8]).conv2d(
        &Tensor::zeros(&[2, 3, 3, 3]),
        Some(&b),
        [1, 1],
        [1, 1],
        [1, 1],
    );
}

#[test]
#[should_panic(
    expected = "conv_transpose2d: input has 3 channels but the weight expects 2 (x shape [1, 3, 4, 4], w shape [2, 3, 3, 3]; weight layout (Cin, Cout, k..))"
)]
fn conv_transpose2d_channel_mismatch_panics() {
    Tensor::<f32>::zeros(&[1, 3, 4, 4]).conv_transpose2d(
        &Tensor::zeros(&[2, 3, 3, 3]),
        None,
        [2, 2],
        [1, 1],
        [1, 1],
    );
}

#[test]
#[should_panic(expected = "conv_transpose3d: no valid output size")]
fn conv_transpose3d_output_padding_too_large_panics() {
    Tensor::<f32>::zeros(&[1, 2, 3, 3, 3]).conv_transpose3d(
        &Tensor::zeros(&[2, 2, 3, 3, 3]),
        None,
        [2, 2, 2],
        [1, 1, 1],
        [2, 0, 0],
    );
}
