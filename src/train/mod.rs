//! Training: stereo pre-training, the three phases, checkpoints, logging, the demo.

pub mod atomic;
pub mod config;
pub mod guard;
pub mod log;

pub use config::{ConfigError, LambdaConfig, PhaseConfig, TrainConfig};
pub use guard::RunError;
