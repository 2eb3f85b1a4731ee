//! PoseNet (tiny channels) against PyTorch: weights load by name; output, loss, every
//! parameter gradient and the input gradient match in f32 and f64. Fixture written by a
//! scratch adaptation of export_psmnet_fixture.py (see tests/fixtures/models/README.md).

use super::models_common;

use std::collections::BTreeMap;

use models_common::{fixture, max_abs_diff, max_rel_diff, read_json};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{PoseNet, PoseNetConfig};
use resflow::nn::{Module, StateDict, StateEntry, load_module, read_safetensors};
use resflow::tensor::{Element, Tensor};

fn io<T: Element>() -> StateDict<T> {
    read_safetensors::<T>(fixture("posenet_tiny_io.safetensors"))
        .unwrap()
        .0
}

fn get<T: Element>(io: &StateDict<T>, name: &str) -> Tensor<T> {
    match io.get(name) {
        Some(StateEntry::Float(t)) => t.clone(),
        _ => panic!("fixture lacks {name}"),
    }
}

fn net<T: Element>() -> PoseNet<T> {
    let fx = read_json("posenet_tiny_fixture.json");
    let cfg = PoseNetConfig::tiny();
    let ch: Vec<usize> = fx["config"]["channels"]
        .as_array()
        .unwrap()
        .iter()
        .map(|v| v.as_u64().unwrap() as usize)
        .collect();
    assert_eq!(
        cfg.channels, ch,
        "PoseNetConfig::tiny() is the fixture's configuration"
    );
    let mut n = PoseNet::<T>::new(cfg, &mut ChaCha8Rng::seed_from_u64(3));
    assert_eq!(n.param_count() as u64, fx["param_count"].as_u64().unwrap());
    load_module(&mut n, fixture("posenet_tiny_weights.safetensors")).unwrap();
    n
}

fn run<T: Element>(prefix: &str, out_tol: f64, grad_tol: f64) {
    let fx = read_json("posenet_tiny_fixture.json");
    let io = io::<T>();
    let mut n = net::<T>();
    let x = get(&io, "input.x").requires_grad();
    let y = n.forward(&x);
    let r = max_rel_diff(&y, &get(&io, &format!("{prefix}output.pose")), 1e-12);
    assert!(r <= out_tol, "{prefix}pose rel {r}");
    let target = get(&io, "input.target");
    let loss = y.sub(&target).square().sum().mul_scalar(1e4);
    let key = if prefix.is_empty() { "f32" } else { "f64" };
    let want = fx["loss"][key].as_f64().unwrap();
    assert!(
        (loss.item().as_f64() - want).abs() <= out_tol * want,
        "loss {} vs {want}",
        loss.item()
    );
    loss.backward();
    let mut n_checked = 0;
    for (name, p) in n.named_parameters() {
        let want = get(&io, &format!("{prefix}grad.{name}"));
        let r = max_rel_diff(&p.grad().unwrap(), &want, 1e-12);
        assert!(r <= grad_tol, "{prefix}grad {name} rel {r}");
        n_checked += 1;
    }
    assert_eq!(n_checked, 16);
    let r = max_rel_diff(
        &x.grad().unwrap(),
        &get(&io, &format!("{prefix}grad_input.x")),
        1e-12,
    );
    assert!(r <= grad_tol, "{prefix}grad_input rel {r}");
}

#[test]
fn f32_matches_pytorch() {
    run::<f32>("", 1e-5, 1e-4);
    // a size far from a power of two: 13x21
    let io = io::<f32>();
    let mut n = net::<f32>();
    let y = resflow::tensor::no_grad(|| n.forward(&get(&io, "input.x_small")));
    let want = get(&io, "output.pose_small");
    assert_eq!(y.shape(), &[1, 6]);
    assert!(
        max_abs_diff(&y, &want)
            <= 1e-5 * want.data().iter().fold(0f32, |m, v| m.max(v.abs())) as f64 + 1e-9
    );
}

#[test]
fn f64_matches_pytorchs_f64_run() {
    run::<f64>("f64.", 1e-10, 1e-9);
}

#[test]
fn parameter_names_equal_the_reference_state_dict() {
    let (w, _) = read_safetensors::<f32>(fixture("posenet_tiny_weights.safetensors")).unwrap();
    let mut n = PoseNet::<f32>::new(PoseNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(0));
    let ours: BTreeMap<String, Vec<usize>> = n
        .named_parameters()
        .into_iter()
        .map(|(k, t)| (k, t.shape().to_vec()))
        .collect();
    let theirs: BTreeMap<String, Vec<usize>> = w.into_iter().map(|(k, e)| (k, e.shape())).collect();
    assert_eq!(ours, theirs);
}
