//! # resflow
//!
//! Learning residual flow as dynamic motion from stereo videos (Lee, Im, Lin, Kweon — IROS 2019),
//! on a CPU, with a reverse-mode automatic-differentiation engine written from scratch.
//!
//! Layers, bottom to top (nothing below imports from above):
//! - [`tensor`]: the tensor type, the tape, every differentiable op, `gradcheck`.
//! - [`nn`], [`geometry`], [`losses`]: layers and optimisers; the rigid projective geometry;
//!   the paper's unsupervised losses.
//! - [`models`]: PoseNet, ResFlowNet, StereoNet (PSMNet).
//! - [`data`], [`train`], [`eval`], [`vis`]: KITTI I/O and the synthetic generator, the three
//!   training phases, KITTI metrics, pictures.
//! - [`pipeline`]: the inference path — evaluation, scoring, inference and the demo — above
//!   `models` and beside `train` (whose run loading it uses).
//! - [`cli`]: the `resflow` command line.

pub mod cli;
pub mod data;
pub mod eval;
pub mod geometry;
pub mod losses;
pub mod models;
pub mod nn;
pub mod pipeline;
pub mod tensor;
pub mod train;
pub mod vis;
