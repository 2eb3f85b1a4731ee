//! Slice-level compute kernels shared by the ops (convolution lowering, pooling, sampling, …),
//! and [`reference`](mod@reference), the naive convolution loops the fast ones are tested against.
pub mod conv;
pub mod direct_conv;
pub mod norm;
pub mod par;
pub mod pool;
pub mod reference;
pub mod resize;
pub mod sample;
