//! Slice-level compute kernels shared by the ops (convolution lowering, pooling, sampling, …).
