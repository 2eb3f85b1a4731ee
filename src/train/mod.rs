//! Training: stereo pre-training, the three phases, checkpoints, logging, the demo.

pub mod config;

pub use config::{ConfigError, LambdaConfig, PhaseConfig, TrainConfig};
