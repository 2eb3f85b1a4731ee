//! Training: stereo pre-training, the three phases, checkpoints, logging, evaluation, the demo.

pub mod atomic;
pub mod bench;
pub mod config;
pub mod demo;
pub mod depth_cache;
pub mod evaluate;
pub mod guard;
pub mod log;
pub mod phases;
pub mod pose_replay;
pub mod probe;
pub mod runner;

pub use config::{ConfigError, LambdaConfig, PhaseConfig, TrainConfig};
pub use guard::RunError;
