//! The three networks of the paper, each with a configuration struct whose `full()` preset is
//! the paper's size and whose `small()` / `tiny()` presets are CPU teaching and fixture sizes:
//!
//! | network | role | full parameters |
//! |---|---|---|
//! | [`PoseNet`] | camera motion [R\|T] from two frames (SPEC §3) | 1,586,774 |
//! | [`ResFlowNet`] | residual (dynamic) flow at 4 scales (SPEC §5) | 58,520,072 (49,526,792 without `always_project`) |
//! | [`StereoNet`] = [`PsmNet`] | disparity from a stereo pair (SPEC §2) | 5,224,768 |
//!
//! Parameter names equal the PyTorch reference modules' `state_dict()` keys
//! (the reference's PoseNet, ResFlowNet and PSMNet definitions; `tests/fixtures/` holds the
//! weights and outputs the tests compare against), so reference weights load by
//! name with [`crate::nn::load_module`]. Every forward is generic over the element type, so
//! whole tiny networks run in `f64` for gradient checks. [`bench`](mod@bench) builds and times the
//! reference benchmark workloads.

pub mod bench;
pub mod posenet;
pub mod resflownet;
pub mod stereo;
pub mod system;
pub mod torchvision;

pub use posenet::{PoseNet, PoseNetConfig};
pub use resflownet::{Bottleneck, ResFlowNet, ResFlowNetConfig, UpConv};
pub use stereo::{
    DisparityRefinement, HourglassPresqu, PsmNet, PsmNetConfig, PsmTrace, RefinementBlock,
    RefinementConfig, StereoNet, concat_cost_volume,
};
pub use torchvision::{
    TorchvisionReport, load_torchvision_resnet50, load_torchvision_state, torchvision_to_resflownet,
};
