//! Padding: f64 gradient checks and adjointness (proptest) of zero and reflection padding of
//! the last two axes and of per-axis zero padding; PyTorch's `'reflect'` convention by hand;
//! misuse panics.
#![allow(dead_code)]

use proptest::prelude::*;
use resflow::tensor::PadMode;

// ---- shared test helpers: tests/tensor_common/mod.rs ----------------------------------------

use super::tensor_common;
use tensor_common::*;
/// `(shape (N,C,H,W), [top, bottom, left, right], x)` with reflection-valid pads (< H, W).
fn pad_case() -> impl Strategy<Value = (Vec<usize>, [usize; 4], Vec<f64>)> {
    (1usize..3, 1usize..3, 1usize..6, 1usize..6)
        .prop_flat_map(|(n, c, h, w)| (Just(vec![n, c, h, w]), [0..h, 0..h, 0..w, 0..w]))
        .prop_flat_map(|(shape, pads)| {
            let n: usize = shape.iter().product();
            (
                Just(shape),
                Just(pads),
                prop::collection::vec(-1.0f64..1.0, n),
            )
        })
}

proptest! {
    #![proptest_config(ProptestConfig { cases: 32, failure_persistence: None, ..ProptestConfig::default() })]

    // Padding is linear (no kinks): any values do.
    #[test]
    fn pad2d_gradcheck_and_adjoint((shape, pads, x) in pad_case(), reflect in any::<bool>()) {
        let mode = if reflect { PadMode::Reflect } else { PadMode::Zeros };
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("pad2d", std::slice::from_ref(&x), |t| t[0].pad2d(pads, mode));
        let ys = x.pad2d(pads, mode).shape().to_vec();
        prop_assert_eq!(&ys, &vec![shape[0], shape[1], shape[2] + pads[0] + pads[1], shape[3] + pads[2] + pads[3]]);
        let y = Tensor::from_vec(values(ys.iter().product(), 1), &ys);
        check_adjoint("pad2d", &x, &y, |t| t.pad2d(pads, mode));
    }

    #[test]
    fn pad_zeros_gradcheck_and_adjoint(
        (shape, pads, x) in prop::collection::vec(1usize..4, 1..5).prop_flat_map(|shape| {
            let r = shape.len();
            let n: usize = shape.iter().product();
            (Just(shape), prop::collection::vec((0usize..3, 0usize..3), r), prop::collection::vec(-1.0f64..1.0, n))
        })
    ) {
        let x = Tensor::<f64>::from_vec(x, &shape);
        check_grad("pad_zeros", std::slice::from_ref(&x), |t| t[0].pad_zeros(&pads));
        let y0 = x.pad_zeros(&pads);
        let y = Tensor::from_vec(values(y0.numel(), 2), y0.shape());
        check_adjoint("pad_zeros", &x, &y, |t| t.pad_zeros(&pads));
        // the crop of the padded tensor is the input
        let mut back = y0.clone();
        for (a, &(b, _)) in pads.iter().enumerate() {
            back = back.narrow(a, b, shape[a]);
        }
        prop_assert_eq!(back.to_vec(), x.to_vec());
    }
}

#[test]
fn reflect_does_not_repeat_the_edge() {
    // [a b c] → b a b c b (pad 1) and c b a b c b a (pad 2), as PyTorch 'reflect'
    let x = Tensor::<f64>::from_vec(vec![1.0, 2.0, 3.0], &[1, 1, 1, 3]);
    assert_eq!(
        x.pad2d([0, 0, 1, 1], PadMode::Reflect).to_vec(),
        vec![2.0, 1.0, 2.0, 3.0, 2.0]
    );
    assert_eq!(
        x.pad2d([0, 0, 2, 2], PadMode::Reflect).to_vec(),
        vec![3.0, 2.0, 1.0, 2.0, 3.0, 2.0, 1.0]
    );
    // rows too, and the corners mirror both ways
    let x = Tensor::<f64>::from_vec(vec![1.0, 2.0, 3.0, 4.0], &[1, 1, 2, 2]);
    let y = x.pad2d([1, 1, 1, 1], PadMode::Reflect);
    assert_eq!(y.shape(), &[1, 1, 4, 4]);
    assert_eq!(
        y.to_vec(),
        vec![
            4., 3., 4., 3., 2., 1., 2., 1., 4., 3., 4., 3., 2., 1., 2., 1.
        ]
    );
    // zeros mode
    let z = x.pad2d([1, 0, 0, 2], PadMode::Zeros);
    assert_eq!(
        z.to_vec(),
        vec![0., 0., 0., 0., 1., 2., 0., 0., 3., 4., 0., 0.]
    );
    // gradient of the reflection: interior pixels collect their mirror images
    let xl = x.detach().requires_grad();
    xl.pad2d([1, 1, 1, 1], PadMode::Reflect).sum().backward();
    assert_eq!(xl.grad().unwrap().to_vec(), vec![4.0, 4.0, 4.0, 4.0]);
}

#[test]
fn large_inputs_take_the_parallel_path_correctly() {
    let x = Tensor::<f64>::from_vec(values(2 * 8 * 30 * 40, 3), &[2, 8, 30, 40]);
    let opts = GradcheckOptions::directional(3);
    gradcheck(
        |t| t[0].pad2d([1, 1, 1, 1], PadMode::Reflect),
        std::slice::from_ref(&x),
        &opts,
    )
    .unwrap();
    gradcheck(|t| t[0].pad2d([2, 0, 3, 1], PadMode::Zeros), &[x], &opts).unwrap();
}

// ---- misuse ---------------------------------------------------------------------------------

#[test]
#[should_panic(
    expected = "pad2d: reflection pads [top, bottom, left, right] = [0, 0, 3, 0] must be smaller than the padded axes of shape [1, 1, 4, 3]"
)]
fn reflect_pad_must_be_smaller_than_the_axis() {
    Tensor::<f32>::zeros(&[1, 1, 4, 3]).pad2d([0, 0, 3, 0], PadMode::Reflect);
}

#[test]
#[should_panic(expected = "pad_zeros: 2 (before, after) pairs given for shape [1, 2, 3]")]
fn pad_zeros_needs_one_pair_per_axis() {
    Tensor::<f32>::zeros(&[1, 2, 3]).pad_zeros(&[(1, 1), (0, 0)]);
}
