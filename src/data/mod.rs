//! The data layer: KITTI file formats and dataset readers ([`kitti`]), the planar RGB image
//! type ([`image::ImageF32`]), the synthetic stereo-video generator ([`synth`]) and the
//! training-batch loader ([`loader`]).
//!
//! Every reader returns a [`DataError`] naming the file and the problem; nothing here panics
//! on bad input.

pub mod error;
pub mod image;
pub mod kitti;
pub mod loader;
pub mod png_io;
pub mod synth;

pub use error::{DataError, Result};
pub use image::ImageF32;
pub use kitti::{Calib, CxRule, DispMap, FlowMap, ObjMap, Pose};
