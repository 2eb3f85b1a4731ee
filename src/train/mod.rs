//! Training: stereo pre-training, the three phases with validation, checkpoints, logging.
//! (Evaluation of a trained run and the demo are in [`crate::pipeline`].)

pub mod atomic;
pub mod bench;
pub mod config;
pub mod curves;
pub mod depth_cache;
pub mod frozen_cache;
pub mod guard;
pub mod log;
pub mod phases;
pub mod pnp_start;
pub mod pose_cache;
pub mod pose_replay;
pub mod probe;
pub mod runner;

pub use config::{ConfigError, LambdaConfig, PhaseConfig, TrainConfig};
pub use guard::RunError;
