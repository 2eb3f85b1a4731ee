//! The integration tests, one crate: one binary to build and link (CI time is mostly the
//! build; 48 test binaries took most of it). Each module is one former `tests/NAME.rs`.

mod models_common;
mod tensor_common;

mod cli_infer;
mod cli_score;
mod data_errors;
mod data_kitti;
mod data_loader;
mod data_synth;
mod eval_disparity;
mod eval_flow;
mod eval_motion;
mod eval_odometry;
mod eval_segment;
mod geometry_pose;
mod geometry_projection;
mod geometry_warp;
mod losses_phase3;
mod losses_terms;
mod models_gradcheck;
mod models_overfit;
mod models_params;
mod models_posenet_fixture;
mod models_psmnet_fixture;
mod models_resflownet_fixture;
mod models_shapes;
mod models_torchvision;
mod nn_checkpoint;
mod nn_optim;
mod tensor_conv;
mod tensor_conv_ops;
mod tensor_conv_torch;
mod tensor_core;
mod tensor_gemm;
mod tensor_norm;
mod tensor_pad;
mod tensor_pool;
mod tensor_resize;
mod tensor_sample;
mod tensor_softmax;
mod train_demo;
mod train_phases;
mod train_pose_fit;
mod vis_pictures;
