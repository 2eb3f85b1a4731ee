//! Shared settings of the training and inference tests: the tiny networks on a small
//! synthetic set.

use resflow::train::TrainConfig;

/// The demo preset at `w × h`, batch 2, with the tiny PoseNet, ResFlowNet and stereo network.
pub fn tiny_networks(w: usize, h: usize) -> TrainConfig {
    let mut c = TrainConfig::demo();
    c.width = w;
    c.height = h;
    c.batch_size = 2;
    c.posenet_preset = "tiny".into();
    c.resflownet_preset = "tiny".into();
    c.stereo_preset = "tiny".into();
    c
}

/// [`tiny_networks`] at 64×32 on two synthetic sequences of 3 frames (a fifth of the pairs
/// for validation), 3 scales, and every phase bounded by neither its epochs (100) nor a step
/// cap (0): a test sets the `max_steps` it runs.
pub fn tiny_training() -> TrainConfig {
    let mut c = tiny_networks(64, 32);
    c.synth_sequences = 2;
    c.synth_frames = 3;
    c.val_fraction = 0.2;
    c.num_scales = 3;
    for p in [&mut c.phase1, &mut c.phase2, &mut c.phase3] {
        p.epochs = 100;
        p.max_steps = 0;
    }
    c
}
