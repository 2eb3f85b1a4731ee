//! ResFlowNet (tiny widths, GeoNet layout) against PyTorch on an input whose size is not a
//! multiple of 64 (28×44, and 13×21 in eval): weights load by name; eval flows (running
//! statistics), train flows (batch statistics), loss, every parameter gradient, the input
//! gradient and the updated BatchNorm statistics match, in f32 and f64.

use super::models_common;

use models_common::{fixture, max_abs_diff, max_rel_diff, read_json};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::models::{ResFlowNet, ResFlowNetConfig};
use resflow::nn::{Module, StateDict, StateEntry, load_module, read_safetensors, state_dict};
use resflow::tensor::{Element, Tensor, no_grad};

fn io<T: Element>() -> StateDict<T> {
    read_safetensors::<T>(fixture("resflownet_tiny_io.safetensors"))
        .unwrap()
        .0
}

fn get<T: Element>(io: &StateDict<T>, name: &str) -> Tensor<T> {
    match io.get(name) {
        Some(StateEntry::Float(t)) => t.clone(),
        _ => panic!("fixture lacks {name}"),
    }
}

fn net<T: Element>() -> ResFlowNet<T> {
    let fx = read_json("resflownet_tiny_fixture.json");
    let cfg = ResFlowNetConfig::tiny();
    let c = &fx["config"];
    let arr = |k: &str| -> Vec<usize> {
        c[k].as_array()
            .unwrap()
            .iter()
            .map(|v| v.as_u64().unwrap() as usize)
            .collect()
    };
    assert_eq!(cfg.stage_widths.to_vec(), arr("stage_widths"));
    assert_eq!(cfg.stage_blocks.to_vec(), arr("stage_blocks"));
    assert_eq!(cfg.decoder_channels.to_vec(), arr("decoder_channels"));
    assert_eq!(
        cfg.stem_channels as u64,
        c["stem_channels"].as_u64().unwrap()
    );
    let mut n = ResFlowNet::<T>::new(cfg.clone(), &mut ChaCha8Rng::seed_from_u64(3));
    assert_eq!(n.param_count() as u64, fx["param_count"].as_u64().unwrap());
    let mut np = ResFlowNet::<T>::new(
        cfg.with_always_project(false),
        &mut ChaCha8Rng::seed_from_u64(3),
    );
    assert_eq!(
        np.param_count() as u64,
        fx["param_count_no_project"].as_u64().unwrap()
    );
    load_module(&mut n, fixture("resflownet_tiny_weights.safetensors")).unwrap();
    n
}

fn check_flows<T: Element>(got: &[Tensor<T>], io: &StateDict<T>, key: &str, tol: f64) {
    assert_eq!(got.len(), 4);
    for (s, g) in got.iter().enumerate() {
        let want = get(io, &format!("{key}.flow{s}"));
        assert_eq!(g.shape(), want.shape(), "{key} scale {s}");
        let r = max_rel_diff(g, &want, 1e-6);
        assert!(r <= tol, "{key}.flow{s} rel {r}");
    }
}

#[test]
fn f32_eval_and_train_match_pytorch() {
    let fx = read_json("resflownet_tiny_fixture.json");
    let io = io::<f32>();
    let mut n = net::<f32>();
    let x = get(&io, "input.x");
    n.eval();
    let ev = no_grad(|| n.forward(&x));
    check_flows(&ev, &io, "eval", 1e-4);
    let ev = no_grad(|| n.forward(&get(&io, "input.x_small")));
    check_flows(&ev, &io, "eval_small", 1e-4);

    n.train();
    let xg = x.detach().requires_grad();
    let tr = n.forward(&xg);
    check_flows(&tr, &io, "train", 1e-4);
    let mut loss = tr[0].square().mean();
    for o in &tr[1..] {
        loss = loss.add(&o.square().mean());
    }
    let want = fx["loss"]["f32"].as_f64().unwrap();
    assert!(
        (loss.item() as f64 - want).abs() <= 1e-5 * want,
        "loss {} vs {want}",
        loss.item()
    );
    loss.backward();
    let mut checked = 0;
    for (name, p) in n.named_parameters() {
        let want = get(&io, &format!("grad.{name}"));
        let g = p.grad().unwrap_or_else(|| panic!("{name}: no gradient"));
        let scale = want.data().iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
        let e = max_abs_diff(&g, &want);
        assert!(
            e <= 1e-3 * scale + 1e-7,
            "grad {name}: max |Δ| {e} (max |g| {scale})"
        );
        checked += 1;
    }
    assert!(checked > 100, "{checked}");
    let r = max_rel_diff(&xg.grad().unwrap(), &get(&io, "grad_input.x"), 1e-12);
    assert!(r <= 1e-3, "grad_input rel {r}");
    for (name, e) in state_dict(&mut n) {
        match (e, io.get(&format!("after_train.{name}"))) {
            (StateEntry::Float(a), Some(StateEntry::Float(b))) => {
                let r = max_rel_diff(&a, b, 1e-6);
                assert!(r <= 1e-4, "{name} after train rel {r}");
            }
            (StateEntry::Int(a), Some(StateEntry::Int(b))) => assert_eq!(a, *b, "{name}"),
            (_, None) => assert!(
                !name.contains("running") && !name.contains("batches"),
                "{name} unchecked"
            ),
            _ => panic!("{name}: kind differs"),
        }
    }
}

#[test]
fn f64_matches_pytorchs_f64_run() {
    let fx = read_json("resflownet_tiny_fixture.json");
    let io = io::<f64>();
    let mut n = net::<f64>();
    let x = get(&io, "input.x");
    n.eval();
    check_flows(&no_grad(|| n.forward(&x)), &io, "f64.eval", 1e-9);
    n.train();
    let tr = n.forward(&x);
    check_flows(&tr, &io, "f64.train", 1e-9);
    let mut loss = tr[0].square().mean();
    for o in &tr[1..] {
        loss = loss.add(&o.square().mean());
    }
    let want = fx["loss"]["f64"].as_f64().unwrap();
    assert!((loss.item() - want).abs() <= 1e-9 * want);
    loss.backward();
    let params: std::collections::BTreeMap<String, Tensor<f64>> =
        n.named_parameters().into_iter().collect();
    let names = fx["f64_grads"].as_array().unwrap();
    assert!(!names.is_empty());
    for name in names {
        let name = name.as_str().unwrap();
        let r = max_rel_diff(
            &params[name].grad().unwrap(),
            &get(&io, &format!("f64.grad.{name}")),
            1e-12,
        );
        assert!(r <= 1e-8, "f64 grad {name} rel {r}");
    }
}
