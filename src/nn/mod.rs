//! The neural-network layer on top of [`crate::tensor`]: modules with named, hierarchical
//! parameters and buffers ([`Module`]), layers ([`Conv2d`], [`ConvTranspose3d`],
//! [`BatchNorm2d`], [`Sequential`], ...), initialisation ([`init`]), safetensors checkpoints
//! ([`checkpoint`]) and optimisers ([`optim`]).
//!
//! Parameter names are PyTorch's `state_dict()` keys of the reference modules, so reference
//! weights load by name:
//!
//! ```
//! use rand::SeedableRng;
//! use resflow::nn::{Conv2d, ConvOptions, Module, Sequential, Relu, BatchNorm2d};
//! let mut rng = rand_chacha::ChaCha8Rng::seed_from_u64(0);
//! let mut net: Sequential = Sequential::new()
//!     .push(Conv2d::new(3, 8, 3, ConvOptions::default().padding(1).bias(false), &mut rng))
//!     .push(BatchNorm2d::new(8))
//!     .push(Relu);
//! assert_eq!(net.param_names(), ["0.weight", "1.weight", "1.bias"]);
//! assert_eq!(net.param_count(), 8 * 3 * 9 + 16);
//! ```

pub mod checkpoint;
pub mod init;
pub mod layers;
pub mod module;
pub mod optim;

pub use checkpoint::{
    CheckpointError, OptimizerState, StateDict, StateEntry, load_checkpoint, load_matching,
    load_module, load_module_prefixed, load_state_dict, read_safetensors, save_checkpoint,
    save_module, state_dict, write_safetensors,
};
pub use init::WeightInit;
pub use layers::{
    AvgPool2d, BatchNorm, BatchNorm2d, BatchNorm3d, Conv2d, Conv3d, ConvOptions, ConvTranspose2d,
    ConvTranspose3d, GroupNorm, Layer, LeakyRelu, MaxPool2d, Relu, Sequential, UpsampleBilinear2d,
    UpsampleNearest2d, avg_pool2d_rect,
};
pub use module::{Join, Module, Visitor, child};
pub use optim::{Adam, AdamConfig, Optimizer, Sgd, SgdConfig, StepLr};
