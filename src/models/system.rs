//! The whole system of the paper as one object: StereoNet (depth), PoseNet (camera motion),
//! ResFlowNet (residual flow), and its inference pass.
//!
//! Parameter names are prefixed `stereo.`, `posenet.` and `resflownet.` so one safetensors
//! checkpoint holds all three.

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;

use super::{PoseNet, PoseNetConfig, PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig};
use crate::geometry::{
    DEFAULT_MAX_DEPTH, DirectAlignConfig, depth_to_disparity, direct_align, disparity_to_depth,
};
use crate::losses::{FramePair, LossConfig, Photometric, resflownet_input};
use crate::nn::{Module, Visitor, child};
use crate::tensor::{Tensor, no_grad};

/// Which preset of each network.
#[derive(Clone, Debug, PartialEq)]
pub struct SystemConfig {
    /// PoseNet's sizes.
    pub posenet: PoseNetConfig,
    /// ResFlowNet's sizes.
    pub resflownet: ResFlowNetConfig,
    /// StereoNet's sizes.
    pub stereo: PsmNetConfig,
}

impl SystemConfig {
    /// Builds from preset names (`full`, `small`, `tiny` each); `None` for an unknown name.
    pub fn from_presets(posenet: &str, resflownet: &str, stereo: &str) -> Option<Self> {
        let p = PoseNetConfig::preset(posenet)?;
        let r = match resflownet {
            "full" => ResFlowNetConfig::full(),
            "small" => ResFlowNetConfig::small(),
            "tiny" => ResFlowNetConfig::tiny(),
            _ => return None,
        };
        let s = match stereo {
            "full" => PsmNetConfig::full(),
            "small" => PsmNetConfig::small(),
            "tiny" => PsmNetConfig::tiny(),
            _ => return None,
        };
        Some(SystemConfig {
            posenet: p,
            resflownet: r,
            stereo: s,
        })
    }
}

/// StereoNet + PoseNet + ResFlowNet.
pub struct ResidualFlowSystem {
    /// Disparity from a stereo pair (frozen after pre-training).
    pub stereo: PsmNet<f32>,
    /// `[tx, ty, tz, rx, ry, rz]` from `cat(I_t, I_{t+1})`.
    pub posenet: PoseNet<f32>,
    /// Residual flow at 4 scales from the 12-channel input.
    pub resflownet: ResFlowNet<f32>,
    /// Whether [`predict`](Self::predict) adds ResFlowNet's residual flow. `false` for weights
    /// trained only up to phase 1, whose ResFlowNet is still untrained: the system's flow is
    /// then the rigid flow (F^res = 0). Not a parameter; set by whoever loads the weights.
    pub use_residual: bool,
    /// Refine PoseNet's camera motion by direct photometric alignment
    /// ([`direct_align`](fn@crate::geometry::direct_align)) in [`predict`](Self::predict) (`None`: PoseNet's output is the
    /// motion, the paper). Not a parameter; set from the run's configuration.
    pub pose_refine: Option<DirectAlignConfig>,
}

impl Module<f32> for ResidualFlowSystem {
    fn visit(&mut self, prefix: &str, v: &mut dyn Visitor<f32>) {
        self.stereo.visit(&child(prefix, "stereo"), v);
        self.posenet.visit(&child(prefix, "posenet"), v);
        self.resflownet.visit(&child(prefix, "resflownet"), v);
    }
}

/// What the system infers for one batch of stereo pairs `(t, t+1)`, all at the input
/// resolution and detached.
#[derive(Clone, Debug)]
pub struct Prediction {
    /// Disparity of the left image at t, `(N,1,H,W)` pixels.
    pub disp_t: Tensor<f32>,
    /// Disparity of the left image at t+1, `(N,1,H,W)`.
    pub disp_t1: Tensor<f32>,
    /// Depth `D_t = B·fx / d_t`, `(N,1,H,W)` metres.
    pub depth_t: Tensor<f32>,
    /// Depth `D_{t+1}`, `(N,1,H,W)` metres.
    pub depth_t1: Tensor<f32>,
    /// Camera motion t → t+1, `(N,6)` `[tx, ty, tz, rx, ry, rz]`: PoseNet's, refined when
    /// the system has `pose_refine`, or the pose given to `predict_with_pose`.
    pub pose: Tensor<f32>,
    /// PoseNet's own output before any refinement, `(N,6)` (equal to `pose` without
    /// refinement; the given pose when one was given).
    pub pose_network: Tensor<f32>,
    /// `F^rig_{t,t+1}`, `(N,2,H,W)`.
    pub rigid_flow: Tensor<f32>,
    /// `F^res_{t,t+1}`, `(N,2,H,W)`.
    pub residual_flow: Tensor<f32>,
    /// `F^tot = F^rig + F^res`, `(N,2,H,W)` (Eq. 1).
    pub total_flow: Tensor<f32>,
    /// `F^tot_{t+1,t}`, `(N,2,H,W)`, for the forward-backward test.
    pub total_flow_bwd: Tensor<f32>,
}

impl ResidualFlowSystem {
    /// Fresh networks initialised from `seed`.
    pub fn new(cfg: &SystemConfig, seed: u64) -> Self {
        let mut rng = ChaCha8Rng::seed_from_u64(seed);
        let stereo = PsmNet::new(cfg.stereo.clone(), &mut rng);
        let posenet = PoseNet::new(cfg.posenet.clone(), &mut rng);
        let resflownet = ResFlowNet::new(cfg.resflownet.clone(), &mut rng);
        ResidualFlowSystem {
            stereo,
            posenet,
            resflownet,
            use_residual: true,
            pose_refine: None,
        }
    }

    /// Depth of the left image from a stereo pair with the stereo network in eval mode:
    /// `D = B·fx / max(d, B·fx / max_depth)`, `(N,1,H,W)`; also returns the disparity.
    /// `focal_baseline` is `B·fx` per sample.
    pub fn stereo_depth(
        &mut self,
        left: &Tensor<f32>,
        right: &Tensor<f32>,
        focal_baseline: &[f64],
    ) -> (Tensor<f32>, Tensor<f32>) {
        no_grad(|| {
            self.stereo.eval();
            let disp = self
                .stereo
                .forward(left, right)
                .pop()
                .expect("the stereo network returns a disparity");
            let depth = disparity_to_depth(&disp, focal_baseline, DEFAULT_MAX_DEPTH);
            (disp, depth)
        })
    }

    /// The whole inference pass of the paper on `(N,3,H,W)` images with `K` `(N,3,3)` and
    /// `B·fx` per sample: stereo depth at t and t+1, pose, rigid flow (Eq. 2), ResFlowNet on
    /// the 12-channel input, total flow (Eq. 1). `depth` overrides the stereo network (e.g.
    /// ground truth).
    #[allow(clippy::too_many_arguments)]
    pub fn predict(
        &mut self,
        left_t: &Tensor<f32>,
        right_t: &Tensor<f32>,
        left_t1: &Tensor<f32>,
        right_t1: &Tensor<f32>,
        k: &Tensor<f32>,
        focal_baseline: &[f64],
        depth: Option<(&Tensor<f32>, &Tensor<f32>)>,
        loss: &LossConfig,
        photometric: &Photometric,
    ) -> Prediction {
        self.predict_with_pose(
            left_t,
            right_t,
            left_t1,
            right_t1,
            k,
            focal_baseline,
            depth,
            None,
            loss,
            photometric,
        )
    }

    /// [`predict`](Self::predict) with the camera motion `(N,6)` given (e.g. the ground truth,
    /// to isolate ResFlowNet) instead of PoseNet's when `pose` is `Some`.
    #[allow(clippy::too_many_arguments)]
    pub fn predict_with_pose(
        &mut self,
        left_t: &Tensor<f32>,
        right_t: &Tensor<f32>,
        left_t1: &Tensor<f32>,
        right_t1: &Tensor<f32>,
        k: &Tensor<f32>,
        focal_baseline: &[f64],
        depth: Option<(&Tensor<f32>, &Tensor<f32>)>,
        pose: Option<&Tensor<f32>>,
        loss: &LossConfig,
        photometric: &Photometric,
    ) -> Prediction {
        let (disp_t, depth_t, disp_t1, depth_t1) = match depth {
            Some((dt, dt1)) => (
                depth_to_disparity(dt, focal_baseline, DEFAULT_MAX_DEPTH).detach(),
                dt.detach(),
                depth_to_disparity(dt1, focal_baseline, DEFAULT_MAX_DEPTH).detach(),
                dt1.detach(),
            ),
            None => {
                let (d0, z0) = self.stereo_depth(left_t, right_t, focal_baseline);
                let (d1, z1) = self.stereo_depth(left_t1, right_t1, focal_baseline);
                (d0, z0, d1, z1)
            }
        };
        no_grad(|| {
            self.posenet.eval();
            self.resflownet.eval();
            let (pose, pose_network) = match pose {
                Some(p) => (p.detach(), p.detach()),
                None => {
                    let net = self.posenet.forward(&Tensor::cat(&[left_t, left_t1], 1));
                    let refined = match &self.pose_refine {
                        Some(cfg) => direct_align(left_t, left_t1, &depth_t, k, &net, cfg).pose,
                        None => net.clone(),
                    };
                    (refined, net)
                }
            };
            let pair = FramePair {
                tgt: left_t,
                src: left_t1,
                depth_t: &depth_t,
                depth_s: &depth_t1,
                pose: &pose,
                k,
            };
            let stage = resflownet_input(&pair, photometric, loss, true);
            let n = left_t.shape()[0];
            let (res_f, res_b) = if self.use_residual {
                let res = self.resflownet.forward(&stage.input);
                (res[0].narrow(0, 0, n), res[0].narrow(0, n, n))
            } else {
                let zero = Tensor::zeros(stage.fwd_flow.shape());
                (zero.clone(), zero)
            };
            let total_flow = stage.fwd_flow.add(&res_f);
            let total_flow_bwd = stage.bwd_flow.add(&res_b);
            Prediction {
                disp_t,
                disp_t1,
                depth_t,
                depth_t1,
                pose,
                pose_network,
                rigid_flow: stage.fwd_flow,
                residual_flow: res_f,
                total_flow,
                total_flow_bwd,
            }
        })
    }
}
