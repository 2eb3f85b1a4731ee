//! (sample ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

use crate::tensor::{Element, Tensor};

/// Recorded sample ops (none yet).
pub(crate) enum SampleOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> SampleOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            SampleOp::Never(n, _) => match n {},
        }
    }
}

/// Out-of-image rule of bilinear sampling.
#[derive(Clone, Copy, Debug, PartialEq, Eq)]
pub enum Padding {
    Zeros,
    Border,
}
impl<T: Element> Tensor<T> {
    /// out(p) = img(p + flow(p)), bilinear, align_corners=True; img (N,C,H,W), flow (N,2,H,W).
    pub fn flow_warp(&self, _flow: &Tensor<T>, _padding: Padding) -> Tensor<T> {
        unimplemented!("flow_warp: being written")
    }
    /// PyTorch grid_sample(bilinear, align_corners=True); grid (N,Ho,Wo,2) in [-1,1].
    pub fn grid_sample(&self, _grid: &Tensor<T>, _padding: Padding) -> Tensor<T> {
        unimplemented!("grid_sample: being written")
    }
}
