//! Parameter counts and PyTorch state-dict names of the three networks (no conv needed:
//! these only build the networks).

use super::models_common;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{PoseNet, PoseNetConfig, PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig};
use resflow::nn::{Module, StateEntry, read_safetensors, state_dict};

fn rng() -> ChaCha8Rng {
    ChaCha8Rng::seed_from_u64(0)
}

#[test]
fn posenet_full_has_the_papers_parameter_count() {
    let mut net = PoseNet::<f32>::new(PoseNetConfig::full(), &mut rng());
    assert_eq!(net.param_count(), 1_586_774);
    let names = net.param_names();
    assert_eq!(names.first().unwrap(), "encoder.0.weight");
    assert!(names.contains(&"encoder.12.bias".to_string()));
    assert_eq!(names.last().unwrap(), "pred.bias");
    // Xavier-uniform weights, zero biases
    for (n, t) in net.named_parameters() {
        if n.ends_with("bias") {
            assert!(t.data().iter().all(|&v| v == 0.0), "{n} not zero");
        } else {
            let fan: usize = t.shape()[1..].iter().product::<usize>()
                + t.shape()[0] * t.shape()[2..].iter().product::<usize>();
            let bound = (6.0 / fan as f64).sqrt() as f32;
            assert!(
                t.data().iter().all(|&v| v.abs() <= bound),
                "{n} outside the Xavier bound"
            );
        }
    }
}

#[test]
fn psmnet_presets_have_the_reference_parameter_counts() {
    assert_eq!(
        PsmNet::<f32>::new(PsmNetConfig::full(), &mut rng()).param_count(),
        5_224_768
    );
    assert_eq!(
        PsmNet::<f32>::new(PsmNetConfig::small(), &mut rng()).param_count(),
        452_800
    );
    assert_eq!(
        PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut rng()).param_count(),
        40_704
    );
}

#[test]
fn psmnet_full_names_and_tensor_counts_match_the_release() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::full(), &mut rng());
    let sd = state_dict(&mut net);
    assert_eq!(
        net.param_names().len(),
        259,
        "PSMNET.md: 259 parameter tensors"
    );
    assert_eq!(sd.len(), 514, "PSMNET.md: 514 state_dict entries");
    for key in [
        "feature_extraction.firstconv.0.0.weight",
        "feature_extraction.layer2.0.downsample.0.weight",
        "feature_extraction.layer3.0.downsample.1.running_var",
        "feature_extraction.branch1.1.0.weight",
        "feature_extraction.lastconv.2.weight",
        "dres0.2.1.bias",
        "dres4.conv6.0.weight",
        "classif3.2.weight",
    ] {
        assert!(sd.contains_key(key), "{key} missing");
    }
    assert!(!sd.contains_key("feature_extraction.layer4.0.downsample.0.weight"));
    assert_eq!(sd["dres2.conv6.0.weight"].shape(), vec![64, 32, 3, 3, 3]);
    assert_eq!(
        sd["feature_extraction.lastconv.0.0.weight"].shape(),
        vec![128, 320, 3, 3]
    );
}

#[test]
fn psmnet_tiny_state_dict_equals_the_fixtures_names_and_shapes() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut rng());
    let ours = state_dict(&mut net);
    let (file, _) =
        read_safetensors::<f32>(models_common::fixture("psmnet_tiny_weights.safetensors")).unwrap();
    let a: Vec<_> = ours.keys().collect();
    let b: Vec<_> = file.keys().collect();
    assert_eq!(a, b);
    for (k, v) in &file {
        assert_eq!(ours[k].shape(), v.shape(), "{k}");
        assert_eq!(
            matches!(v, StateEntry::Int(_)),
            k.ends_with("num_batches_tracked"),
            "{k}"
        );
    }
}

#[test]
fn resflownet_full_has_the_geonet_parameter_counts() {
    let mut net = ResFlowNet::<f32>::new(ResFlowNetConfig::full(), &mut rng());
    assert_eq!(net.param_count(), 58_520_072);
    let names = net.param_names();
    for key in [
        "conv1.0.weight",
        "conv1.1.bias",
        "layer1.0.c1.0.weight",
        "layer1.2.proj.0.weight",
        "layer4.2.c3.1.weight",
        "up6.conv.0.weight",
        "i1.1.bias",
        "pred4.weight",
        "pred1.bias",
    ] {
        assert!(names.iter().any(|n| n == key), "{key} missing");
    }
    drop(net);
    let mut std = ResFlowNet::<f32>::new(
        ResFlowNetConfig::full().with_always_project(false),
        &mut rng(),
    );
    assert_eq!(std.param_count(), 49_526_792);
    let names = std.param_names();
    assert!(
        names.iter().any(|n| n == "layer1.0.proj.0.weight"),
        "layer1.0 changes channels: projection"
    );
    assert!(
        names.iter().any(|n| n == "layer1.2.proj.0.weight"),
        "stride-2 last block: projection"
    );
    assert!(
        !names.iter().any(|n| n == "layer1.1.proj.0.weight"),
        "identity shortcut"
    );
}

#[test]
fn presets_print_their_counts() {
    let mut r = rng();
    for (name, n) in [
        (
            "PoseNet full",
            PoseNet::<f32>::new(PoseNetConfig::full(), &mut r).param_count(),
        ),
        (
            "PoseNet small",
            PoseNet::<f32>::new(PoseNetConfig::small(), &mut r).param_count(),
        ),
        (
            "PoseNet tiny",
            PoseNet::<f32>::new(PoseNetConfig::tiny(), &mut r).param_count(),
        ),
        (
            "ResFlowNet small",
            ResFlowNet::<f32>::new(ResFlowNetConfig::small(), &mut r).param_count(),
        ),
        (
            "ResFlowNet tiny",
            ResFlowNet::<f32>::new(ResFlowNetConfig::tiny(), &mut r).param_count(),
        ),
    ] {
        println!("{name}: {n}");
        assert!(n > 0);
    }
}

#[test]
fn freezing_and_modes_reach_every_submodule() {
    let mut net = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut rng());
    assert!(net.is_training());
    net.eval();
    assert!(!net.is_training() && !net.training);
    let mut bn_flags = Vec::new();
    struct F<'a>(&'a mut Vec<bool>);
    impl resflow::nn::Visitor<f32> for F<'_> {
        fn training_flag(&mut self, f: &mut bool) {
            self.0.push(*f)
        }
    }
    net.visit("", &mut F(&mut bn_flags));
    assert!(bn_flags.len() > 40 && bn_flags.iter().all(|f| !f));
    assert_eq!(net.trainable_param_count(), 40_704);
    net.set_requires_grad(false);
    assert_eq!(net.trainable_param_count(), 0);
    net.set_requires_grad(true);
    assert_eq!(net.trainable_param_count(), 40_704);
}
