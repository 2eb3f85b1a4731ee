//! Initialising ResFlowNet's encoder from torchvision `resnet50`-named weights.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{
    ResFlowNet, ResFlowNetConfig, load_torchvision_resnet50, torchvision_to_resflownet,
};
use resflow::nn::{Module, StateDict, StateEntry, state_dict, write_safetensors};
use resflow::tensor::Tensor;

/// torchvision's `resnet50` state-dict layout (names → shapes) for the widths of `cfg`
/// (3 input channels, stride in block 0, a downsample only in block 0, `fc` to 1000 classes).
fn torchvision_layout(cfg: &ResFlowNetConfig) -> Vec<(String, Vec<usize>)> {
    let mut out = vec![("conv1.weight".to_string(), vec![cfg.stem_channels, 3, 7, 7])];
    let bn = |out: &mut Vec<(String, Vec<usize>)>, p: &str, c: usize| {
        for f in ["weight", "bias", "running_mean", "running_var"] {
            out.push((format!("{p}.{f}"), vec![c]));
        }
        out.push((format!("{p}.num_batches_tracked"), vec![]));
    };
    bn(&mut out, "bn1", cfg.stem_channels);
    let mut cin = cfg.stem_channels;
    for s in 0..4 {
        let w = cfg.stage_widths[s];
        let e = cfg.expansion * w;
        for i in 0..cfg.stage_blocks[s] {
            let p = format!("layer{}.{i}", s + 1);
            let ci = if i == 0 { cin } else { e };
            out.push((format!("{p}.conv1.weight"), vec![w, ci, 1, 1]));
            bn(&mut out, &format!("{p}.bn1"), w);
            out.push((format!("{p}.conv2.weight"), vec![w, w, 3, 3]));
            bn(&mut out, &format!("{p}.bn2"), w);
            out.push((format!("{p}.conv3.weight"), vec![e, w, 1, 1]));
            bn(&mut out, &format!("{p}.bn3"), e);
            if i == 0 {
                out.push((format!("{p}.downsample.0.weight"), vec![e, cin, 1, 1]));
                bn(&mut out, &format!("{p}.downsample.1"), e);
            }
        }
        cin = e;
    }
    out.push(("fc.weight".into(), vec![1000, cin]));
    out.push(("fc.bias".into(), vec![1000]));
    out
}

#[test]
fn every_torchvision_encoder_tensor_has_a_same_shaped_counterpart_at_full_size() {
    let cfg = ResFlowNetConfig::full();
    let layout = torchvision_layout(&cfg);
    let tv_params: usize = layout
        .iter()
        .filter(|(n, _)| !n.contains("running") && !n.contains("num_batches"))
        .map(|(_, s)| s.iter().product::<usize>())
        .sum();
    assert_eq!(
        tv_params, 25_557_032,
        "torchvision resnet50 has 25,557,032 parameters"
    );
    let mut net = ResFlowNet::<f32>::new(cfg, &mut ChaCha8Rng::seed_from_u64(0));
    let ours = state_dict(&mut net);
    let mut matched_params = 0;
    for (tv, shape) in &layout {
        match torchvision_to_resflownet(tv) {
            None => assert!(tv.starts_with("fc."), "{tv} unmapped"),
            Some(n) => {
                let o = ours
                    .get(&n)
                    .unwrap_or_else(|| panic!("{tv} -> {n}: no such tensor"));
                if tv == "conv1.weight" {
                    assert_eq!(o.shape(), vec![64, 12, 7, 7]);
                } else {
                    assert_eq!(&o.shape(), shape, "{tv} -> {n}");
                    if !tv.contains("running") && !tv.contains("num_batches") {
                        matched_params += shape.iter().product::<usize>();
                    }
                }
            }
        }
    }
    assert_eq!(
        matched_params,
        25_557_032 - 64 * 3 * 49 - 1000 * 2048 - 1000
    );
}

#[test]
fn a_torchvision_file_initialises_the_encoder_and_reports_the_rest() {
    let cfg = ResFlowNetConfig::tiny();
    let layout = torchvision_layout(&cfg);
    let mut file: StateDict<f32> = BTreeMap::new();
    for (k, (name, shape)) in layout.iter().enumerate() {
        let e = if shape.is_empty() {
            StateEntry::Int(7)
        } else {
            let n: usize = shape.iter().product();
            StateEntry::Float(Tensor::from_vec(
                (0..n).map(|i| k as f32 + i as f32 * 1e-3).collect(),
                shape,
            ))
        };
        file.insert(name.clone(), e);
    }
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("resnet50.safetensors");
    write_safetensors(&path, &file, &BTreeMap::new()).unwrap();

    let mut net = ResFlowNet::<f32>::new(cfg, &mut ChaCha8Rng::seed_from_u64(0));
    let conv1_before = state_dict(&mut net)["conv1.0.weight"].clone();
    let rep = load_torchvision_resnet50(&mut net, &path).unwrap();
    let after = state_dict(&mut net);
    for (tv, ours) in &rep.loaded {
        match (&file[tv], &after[ours]) {
            (StateEntry::Float(a), StateEntry::Float(b)) => {
                assert_eq!(a.data(), b.data(), "{tv} -> {ours}")
            }
            (StateEntry::Int(a), StateEntry::Int(b)) => assert_eq!(a, b),
            _ => panic!("{tv}: kind"),
        }
    }
    assert!(
        rep.loaded
            .iter()
            .any(|(t, o)| t == "layer1.0.bn2.running_var" && o == "layer1.0.c2.1.running_var")
    );
    assert!(
        rep.loaded
            .iter()
            .any(|(t, o)| t == "layer2.0.downsample.0.weight" && o == "layer2.0.proj.0.weight")
    );
    assert!(
        rep.loaded
            .iter()
            .any(|(t, o)| t == "bn1.weight" && o == "conv1.1.weight")
    );
    let skipped: Vec<&str> = rep.skipped.iter().map(|(n, _)| n.as_str()).collect();
    assert_eq!(
        skipped,
        ["conv1.weight", "fc.bias", "fc.weight"],
        "{:?}",
        rep.skipped
    );
    assert!(rep.skipped[0].1.contains("shape"));
    // the 12-channel first conv keeps its initialisation
    match (&conv1_before, &after["conv1.0.weight"]) {
        (StateEntry::Float(a), StateEntry::Float(b)) => assert_eq!(a.data(), b.data()),
        _ => unreachable!(),
    }
    for n in [
        "conv1.0.weight",
        "layer1.1.proj.0.weight",
        "layer3.1.proj.1.bias",
        "up6.conv.0.weight",
        "pred1.bias",
    ] {
        assert!(
            rep.not_loaded.iter().any(|m| m == n),
            "{n} should be reported as not loaded"
        );
    }
    assert_eq!(rep.loaded.len() + rep.skipped.len(), file.len());
    assert_eq!(rep.loaded.len() + rep.not_loaded.len(), after.len());
    // parameters stay trainable leaves
    assert_eq!(net.trainable_param_count(), net.param_count());
}
