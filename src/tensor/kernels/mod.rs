//! Slice-level compute kernels shared by the ops (convolution lowering, pooling, sampling, …).
pub mod conv;
pub mod direct_conv;
pub mod norm;
pub mod pool;
pub mod resize;
pub mod sample;
