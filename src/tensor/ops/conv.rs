//! (conv ops: being written. LEAD-FIXED SIGNATURES below: keep them exactly, other modules code against them.)

use crate::tensor::{Element, Tensor};

/// Recorded conv ops (none yet).
pub(crate) enum ConvOp<T: Element> {
    #[allow(dead_code)]
    Never(std::convert::Infallible, std::marker::PhantomData<T>),
}

impl<T: Element> ConvOp<T> {
    pub(crate) fn backward(self, _grad: &Tensor<T>, _needs: &[bool]) -> Vec<Option<Tensor<T>>> {
        match self {
            ConvOp::Never(n, _) => match n {},
        }
    }
}

impl<T: Element> Tensor<T> {
    /// 2-D convolution (cross-correlation). x (N,Cin,H,W), w (Cout,Cin,kh,kw), bias (Cout).
    pub fn conv2d(
        &self,
        _w: &Tensor<T>,
        _bias: Option<&Tensor<T>>,
        _stride: [usize; 2],
        _padding: [usize; 2],
        _dilation: [usize; 2],
    ) -> Tensor<T> {
        unimplemented!("conv2d: being written")
    }
    /// 2-D transposed convolution. x (N,Cin,H,W), w (Cin,Cout,kh,kw).
    pub fn conv_transpose2d(
        &self,
        _w: &Tensor<T>,
        _bias: Option<&Tensor<T>>,
        _stride: [usize; 2],
        _padding: [usize; 2],
        _output_padding: [usize; 2],
    ) -> Tensor<T> {
        unimplemented!("conv_transpose2d: being written")
    }
    /// 3-D convolution. x (N,Cin,D,H,W), w (Cout,Cin,kd,kh,kw).
    pub fn conv3d(
        &self,
        _w: &Tensor<T>,
        _bias: Option<&Tensor<T>>,
        _stride: [usize; 3],
        _padding: [usize; 3],
        _dilation: [usize; 3],
    ) -> Tensor<T> {
        unimplemented!("conv3d: being written")
    }
    /// 3-D transposed convolution. x (N,Cin,D,H,W), w (Cin,Cout,kd,kh,kw).
    pub fn conv_transpose3d(
        &self,
        _w: &Tensor<T>,
        _bias: Option<&Tensor<T>>,
        _stride: [usize; 3],
        _padding: [usize; 3],
        _output_padding: [usize; 3],
    ) -> Tensor<T> {
        unimplemented!("conv_transpose3d: being written")
    }
}
