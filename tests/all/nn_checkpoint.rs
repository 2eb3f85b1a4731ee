//! Safetensors checkpoints: bit-exact round trips, typed errors naming the tensor and file,
//! optimiser state beside the model, atomic writes.

use std::collections::BTreeMap;

use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{PsmNet, PsmNetConfig, ResFlowNet, ResFlowNetConfig};
use resflow::nn::{
    Adam, AdamConfig, BatchNorm2d, CheckpointError, Conv2d, ConvOptions, Module, Optimizer, Relu,
    Sequential, StateEntry, load_checkpoint, load_module, read_safetensors, save_checkpoint,
    save_module, state_dict, write_safetensors,
};
use resflow::tensor::Tensor;

/// y = x·W + b.
struct Lin {
    w: Tensor<f32>,
    b: Tensor<f32>,
}

impl Module<f32> for Lin {
    fn visit(&mut self, prefix: &str, v: &mut dyn resflow::nn::Visitor<f32>) {
        v.param(&format!("{prefix}w"), &mut self.w);
        v.param(&format!("{prefix}b"), &mut self.b);
    }
}

fn small_net(seed: u64) -> Sequential {
    let mut rng = ChaCha8Rng::seed_from_u64(seed);
    Sequential::new()
        .push(Conv2d::new(
            3,
            4,
            3,
            ConvOptions::default().padding(1),
            &mut rng,
        ))
        .push(BatchNorm2d::new(4))
        .push(Relu)
        .push(Conv2d::new(
            4,
            2,
            1,
            ConvOptions::default().bias(false),
            &mut rng,
        ))
}

fn bits(m: &mut dyn Module<f32>) -> BTreeMap<String, Vec<u32>> {
    state_dict(m)
        .into_iter()
        .map(|(k, v)| {
            let b = match v {
                StateEntry::Float(t) => t.data().iter().map(|x| x.to_bits()).collect(),
                StateEntry::Int(i) => vec![i as u32, (i >> 32) as u32],
            };
            (k, b)
        })
        .collect()
}

#[test]
fn save_then_load_is_bit_exact_for_a_whole_network() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("psm.safetensors");
    let mut a = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(1));
    // make buffers non-trivial
    a.visit_buffers(&mut |n, t| {
        let v: Vec<f32> = (0..t.numel())
            .map(|i| (i as f32 + n.len() as f32) * 0.37)
            .collect();
        t.assign_values(&v);
    });
    save_module(&mut a, &path).unwrap();
    let mut b = PsmNet::<f32>::new(PsmNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(2));
    assert_ne!(bits(&mut a), bits(&mut b));
    load_module(&mut b, &path).unwrap();
    assert_eq!(bits(&mut a), bits(&mut b));
    // loading keeps each parameter a trainable leaf
    assert_eq!(b.trainable_param_count(), 40_704);
    // no temporary file left behind
    let names: Vec<_> = std::fs::read_dir(dir.path())
        .unwrap()
        .map(|e| e.unwrap().file_name())
        .collect();
    assert_eq!(names.len(), 1, "{names:?}");
}

#[test]
fn f64_modules_round_trip_in_f64() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("rf.safetensors");
    let mut a = ResFlowNet::<f64>::new(ResFlowNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(1));
    save_module(&mut a, &path).unwrap();
    let mut b = ResFlowNet::<f64>::new(ResFlowNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(2));
    load_module(&mut b, &path).unwrap();
    for ((na, ta), (nb, tb)) in a.named_parameters().iter().zip(b.named_parameters().iter()) {
        assert_eq!(na, nb);
        assert_eq!(ta.data(), tb.data(), "{na}");
    }
}

#[test]
fn a_missing_tensor_is_a_typed_error_naming_it_and_the_file() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("m.safetensors");
    let mut a = small_net(0);
    let mut sd = state_dict(&mut a);
    sd.remove("1.running_var");
    write_safetensors(&path, &sd, &BTreeMap::new()).unwrap();
    let mut b = small_net(1);
    let before = bits(&mut b);
    let err = load_module(&mut b, &path).unwrap_err();
    match &err {
        CheckpointError::Missing { name, path: p } => {
            assert_eq!(name, "1.running_var");
            assert_eq!(p, &path);
        }
        e => panic!("wrong error {e:?}"),
    }
    let msg = err.to_string();
    assert!(
        msg.contains("1.running_var") && msg.contains("m.safetensors"),
        "{msg}"
    );
    assert_eq!(
        before,
        bits(&mut b),
        "a failed load must not change the module"
    );
}

#[test]
fn a_wrong_shape_is_a_typed_error_with_both_shapes() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("s.safetensors");
    let mut a = small_net(0);
    let mut sd = state_dict(&mut a);
    sd.insert(
        "0.weight".into(),
        StateEntry::Float(Tensor::zeros(&[4, 3, 5, 5])),
    );
    write_safetensors(&path, &sd, &BTreeMap::new()).unwrap();
    let err = load_module(&mut small_net(1), &path).unwrap_err();
    match err {
        CheckpointError::Shape {
            name,
            expected,
            found,
            ..
        } => {
            assert_eq!(name, "0.weight");
            assert_eq!(expected, vec![4, 3, 3, 3]);
            assert_eq!(found, vec![4, 3, 5, 5]);
        }
        e => panic!("wrong error {e:?}"),
    }
}

#[test]
fn an_extra_tensor_is_an_error_but_optimizer_state_and_missing_counters_are_not() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("x.safetensors");
    let mut a = small_net(0);
    let mut sd = state_dict(&mut a);
    sd.insert("3.bias".into(), StateEntry::Float(Tensor::zeros(&[2])));
    write_safetensors(&path, &sd, &BTreeMap::new()).unwrap();
    match load_module(&mut small_net(1), &path).unwrap_err() {
        CheckpointError::Unexpected { name, .. } => assert_eq!(name, "3.bias"),
        e => panic!("wrong error {e:?}"),
    }
    // old PyTorch files lack num_batches_tracked; optimiser entries are not the model's
    let mut sd = state_dict(&mut a);
    sd.remove("1.num_batches_tracked");
    sd.insert("adam.step.0.weight".into(), StateEntry::Int(3));
    write_safetensors(&path, &sd, &BTreeMap::new()).unwrap();
    load_module(&mut small_net(1), &path).unwrap();
}

#[test]
fn a_corrupt_file_and_a_missing_file_are_typed_errors() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("bad.safetensors");
    std::fs::write(&path, b"not a safetensors file").unwrap();
    assert!(matches!(
        load_module(&mut small_net(0), &path),
        Err(CheckpointError::Format { .. })
    ));
    let gone = dir.path().join("gone.safetensors");
    assert!(matches!(
        load_module(&mut small_net(0), &gone),
        Err(CheckpointError::Io { .. })
    ));
}

#[test]
fn counters_are_i64_scalars_as_in_pytorch_files() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("c.safetensors");
    let mut a = small_net(0);
    if let Some(StateEntry::Int(_)) = state_dict(&mut a).get("1.num_batches_tracked") {
    } else {
        panic!("num_batches_tracked is not a counter");
    }
    save_module(&mut a, &path).unwrap();
    let bytes = std::fs::read(&path).unwrap();
    let st = safetensors::SafeTensors::deserialize(&bytes).unwrap();
    let v = st.tensor("1.num_batches_tracked").unwrap();
    assert_eq!(v.dtype(), safetensors::Dtype::I64);
    assert!(v.shape().is_empty());
    assert_eq!(
        st.tensor("0.weight").unwrap().dtype(),
        safetensors::Dtype::F32
    );
}

#[test]
fn optimizer_state_is_saved_with_the_checkpoint_and_resume_is_exact() {
    let dir = tempfile::tempdir().unwrap();
    let path = dir.path().join("ck.safetensors");
    // a two-parameter linear model y = x·W + b (no conv needed), trained with Adam
    let x = Tensor::<f32>::from_f64s(
        &(0..8 * 3)
            .map(|i| (i as f64 * 0.7).sin())
            .collect::<Vec<_>>(),
        &[8, 3],
    );
    let loss = |m: &mut Lin| x.matmul(&m.w).add(&m.b).add_scalar(-0.3).square().mean();
    let mk = || {
        let mut rng = ChaCha8Rng::seed_from_u64(5);
        Lin {
            w: Tensor::rand_uniform(&[3, 2], -1.0, 1.0, &mut rng).requires_grad(),
            b: Tensor::zeros(&[2]).requires_grad(),
        }
    };
    // reference: 6 uninterrupted steps
    let mut a = mk();
    let mut oa = Adam::new(AdamConfig::new(1e-2));
    for _ in 0..6 {
        oa.zero_grad(&mut a);
        loss(&mut a).backward();
        oa.step(&mut a);
    }
    // 3 steps, save, fresh objects, load, 3 more
    let mut b = mk();
    let mut ob = Adam::new(AdamConfig::new(1e-2));
    for _ in 0..3 {
        ob.zero_grad(&mut b);
        loss(&mut b).backward();
        ob.step(&mut b);
    }
    let meta = BTreeMap::from([("epoch".to_string(), "3".to_string())]);
    save_checkpoint(&path, &mut b, Some(&ob), &meta).unwrap();
    let (file, m) = read_safetensors::<f32>(&path).unwrap();
    assert_eq!(m, meta);
    assert!(file.contains_key("adam.m.w") && file.contains_key("adam.v.b"));
    assert!(matches!(file["adam.step.w"], StateEntry::Int(3)));
    let mut c = mk();
    let mut oc = Adam::new(AdamConfig::new(1e-2));
    let m2 = load_checkpoint(&path, &mut c, Some(&mut oc)).unwrap();
    assert_eq!(m2["epoch"], "3");
    assert_eq!(oc.step_count("w"), 3);
    for _ in 0..3 {
        oc.zero_grad(&mut c);
        loss(&mut c).backward();
        oc.step(&mut c);
    }
    assert_eq!(
        bits(&mut a),
        bits(&mut c),
        "resumed training differs from uninterrupted training"
    );
}

/// Phase 1 starts from the stereo pre-training's file, whose PoseNet is the seed's
/// initialisation: `load_module_prefixed` takes the `stereo.` network alone, so a PoseNet of
/// another architecture can follow it, while the strict whole-system load names the mismatch.
#[test]
fn a_prefixed_load_takes_one_network_of_a_system_file() {
    use resflow::models::system::{ResidualFlowSystem, SystemConfig};
    use resflow::nn::load_module_prefixed;
    let dir = std::env::temp_dir().join(format!("resflow_prefixed_{}", std::process::id()));
    std::fs::create_dir_all(&dir).unwrap();
    let path = dir.join("stereo.safetensors");
    let plain = SystemConfig::from_presets("tiny", "tiny", "tiny").unwrap();
    let mut a = ResidualFlowSystem::new(&plain, 3);
    save_module(&mut a, &path).unwrap();
    let mut wide = plain.clone();
    wide.posenet.coord_channels = true;
    let mut b = ResidualFlowSystem::new(&wide, 4);
    match load_module(&mut b, &path) {
        Err(CheckpointError::Shape { name, .. }) => assert_eq!(name, "posenet.encoder.0.weight"),
        other => panic!("expected a shape error, got {other:?}"),
    }
    load_module_prefixed(&mut b.stereo, &path, "stereo.").unwrap();
    let (sa, sb) = (state_dict(&mut a.stereo), state_dict(&mut b.stereo));
    assert_eq!(sa.len(), sb.len());
    for (k, v) in &sa {
        match (v, &sb[k]) {
            (StateEntry::Float(x), StateEntry::Float(y)) => assert_eq!(x.data(), y.data(), "{k}"),
            (StateEntry::Int(x), StateEntry::Int(y)) => assert_eq!(x, y, "{k}"),
            _ => panic!("{k}: entry kinds differ"),
        }
    }
    // and the file's stereo network is required whole
    assert!(load_module_prefixed(&mut b.stereo, &path, "posenet.").is_err());
    std::fs::remove_dir_all(&dir).ok();
}
