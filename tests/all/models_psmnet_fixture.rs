//! PSMNet (tiny preset) against PyTorch: the reference weights load by name, and the eval
//! outputs, intermediates, train-mode outputs, loss, every parameter gradient, the input
//! gradients and the updated BatchNorm statistics match (tolerances from PSMNET.md §4), in
//! f32 and — through the same generic code — in f64.

use super::models_common;

use models_common::{fixture, max_abs_diff, max_rel_diff, read_json, tensor};
use rand::SeedableRng;
use rand_chacha::ChaCha8Rng;
use resflow::losses::disparity_loss;
use resflow::models::{PsmNet, PsmNetConfig, PsmTrace};
use resflow::nn::{Module, StateEntry, load_module, read_safetensors, state_dict};
use resflow::tensor::{Element, Tensor};

fn load<T: Element>() -> PsmNet<T> {
    let mut net = PsmNet::<T>::new(PsmNetConfig::tiny(), &mut ChaCha8Rng::seed_from_u64(9));
    load_module(&mut net, fixture("psmnet_tiny_weights.safetensors"))
        .expect("weights load by name");
    net
}

#[test]
fn f32_eval_and_train_match_pytorch() {
    let fx = read_json("psmnet_tiny_fixture.json");
    assert_eq!(fx["param_count"].as_u64().unwrap(), 40_704);
    let mut net = load::<f32>();
    let left: Tensor<f32> = tensor(&fx["inputs"]["left"]);
    let right: Tensor<f32> = tensor(&fx["inputs"]["right"]);

    // 1. eval on 32x64 (running statistics from the file)
    net.eval();
    let mut tr = PsmTrace::default();
    let d = resflow::tensor::no_grad(|| net.forward_traced(&left, &right, Some(&mut tr)));
    assert_eq!(d.len(), 1);
    let want = tensor::<f32>(&fx["outputs"]["eval_disparity"]);
    let e = max_abs_diff(&d[0], &want);
    assert!(e <= 1e-3, "eval disparity max |Δ| {e}");
    assert!(max_rel_diff(&d[0], &want, 1e-6) <= 1e-4);
    let ie = &fx["intermediates_eval"];
    for (name, got) in [
        ("feat_left", tr.feat_left.as_ref().unwrap()),
        ("feat_right", tr.feat_right.as_ref().unwrap()),
        ("cost_volume", tr.cost_volume.as_ref().unwrap()),
        ("cost0", tr.cost0.as_ref().unwrap()),
    ] {
        let e = max_abs_diff(got, &tensor(&ie[name]));
        assert!(e <= 1e-4, "{name} max |Δ| {e}");
    }
    for (k, c) in tr.head_costs.iter().enumerate() {
        let e = max_abs_diff(c, &tensor(&ie["head_costs"][k]));
        assert!(e <= 1e-4, "eval head cost {k} max |Δ| {e}");
    }

    // 2. eval on 16x32: SPP pools clamp to the feature map
    let ls: Tensor<f32> = tensor(&fx["inputs"]["left_small"]);
    let rs: Tensor<f32> = tensor(&fx["inputs"]["right_small"]);
    let ds = resflow::tensor::no_grad(|| net.forward(&ls, &rs));
    let e = max_abs_diff(&ds[0], &tensor(&fx["outputs"]["eval_disparity_small"]));
    assert!(e <= 1e-3, "small eval disparity max |Δ| {e}");

    // 3. train on 32x64: batch statistics, loss, backward
    net.train();
    let lg = left.detach().requires_grad();
    let rg = right.detach().requires_grad();
    let mut tr = PsmTrace::default();
    let preds = net.forward_traced(&lg, &rg, Some(&mut tr));
    assert_eq!(preds.len(), 3);
    for (k, p) in preds.iter().enumerate() {
        let e = max_abs_diff(p, &tensor(&fx["outputs"]["train_disparities"][k]));
        assert!(e <= 1e-3, "train disparity {k} max |Δ| {e}");
    }
    for (k, c) in tr.head_costs.iter().enumerate() {
        let e = max_abs_diff(c, &tensor(&fx["intermediates_train"]["head_costs"][k]));
        assert!(e <= 1e-4, "train head cost {k} max |Δ| {e}");
    }
    let target: Tensor<f32> = tensor(&fx["inputs"]["target"]);
    let (loss, terms) = disparity_loss(&preds, &target, &net.config.loss_config(), None);
    let want_loss = fx["loss"]["total"].as_f64().unwrap();
    let got = loss.item() as f64;
    assert!(
        (got - want_loss).abs() <= 1e-5 * want_loss,
        "loss {got} vs {want_loss}"
    );
    for (k, t) in terms.iter().enumerate() {
        let w = fx["loss"]["terms"][k].as_f64().unwrap();
        assert!((t.item() as f64 - w).abs() <= 1e-5 * w, "term {k}");
    }
    net.zero_grad();
    loss.backward();

    let (after, _) = read_safetensors::<f32>(fixture("psmnet_tiny_after.safetensors")).unwrap();
    let mut checked = 0;
    for (name, p) in net.named_parameters() {
        let Some(StateEntry::Float(want)) = after.get(&format!("grad.{name}")) else {
            panic!("no reference gradient for {name}")
        };
        let g = p.grad().unwrap_or_else(|| panic!("{name} has no gradient"));
        let scale = want.data().iter().fold(0f32, |m, v| m.max(v.abs())) as f64;
        let e = max_abs_diff(&g, want);
        let tol = if name.starts_with("feature_extraction.branch1.") {
            1e-6f64.max(1e-3 * scale)
        } else {
            1e-3 * scale + 1e-9
        };
        assert!(
            e <= tol,
            "grad {name}: max |Δ| {e} > {tol} (max |g| {scale})"
        );
        checked += 1;
    }
    assert_eq!(checked, 139);
    for side in ["left", "right"] {
        let g = if side == "left" { lg.grad() } else { rg.grad() }.unwrap();
        let r = max_rel_diff(&g, &tensor(&fx["grad_input"][side]), 1e-12);
        assert!(r <= 1e-3, "grad_input.{side} rel {r}");
    }
    // running statistics after one train pass, num_batches_tracked 1
    let sd = state_dict(&mut net);
    for (name, e) in &sd {
        let Some(want) = after.get(&format!("after_train.{name}")) else {
            continue;
        };
        match (e, want) {
            (StateEntry::Float(a), StateEntry::Float(b)) => {
                let r = max_rel_diff(a, b, 1e-6);
                assert!(r <= 1e-4, "{name} after train rel {r}");
            }
            (StateEntry::Int(a), StateEntry::Int(b)) => assert_eq!(a, b, "{name}"),
            _ => panic!("{name}: kind differs"),
        }
    }
}

#[test]
fn f64_matches_pytorchs_f64_run() {
    let fx = read_json("psmnet_tiny_fixture.json");
    let f = &fx["f64"];
    let mut net = load::<f64>();
    // the JSON holds f32 values with 9 digits: round to f32 first, then widen exactly (as
    // the reference's `left.double()`)
    let f32_to_f64 = |v: &serde_json::Value| tensor::<f32>(v).cast::<f64>();
    let left = f32_to_f64(&fx["inputs"]["left"]);
    let right = f32_to_f64(&fx["inputs"]["right"]);
    net.eval();
    let d = resflow::tensor::no_grad(|| net.forward(&left, &right));
    let r = max_rel_diff(&d[0], &tensor(&f["eval_disparity"]), 1e-12);
    assert!(r <= 1e-9, "f64 eval disparity rel {r}");
    net.train();
    let preds = net.forward(&left, &right);
    for (k, p) in preds.iter().enumerate() {
        let r = max_rel_diff(p, &tensor(&f["train_disparities"][k]), 1e-12);
        assert!(r <= 1e-9, "f64 train disparity {k} rel {r}");
    }
    let (loss, _) = disparity_loss(
        &preds,
        &f32_to_f64(&fx["inputs"]["target"]),
        &net.config.loss_config(),
        None,
    );
    let w = f["loss"]["total"].as_f64().unwrap();
    assert!(
        (loss.item() - w).abs() <= 1e-9 * w,
        "f64 loss {} vs {w}",
        loss.item()
    );
    net.zero_grad();
    loss.backward();
    let params: std::collections::BTreeMap<String, Tensor<f64>> =
        net.named_parameters().into_iter().collect();
    let grads = f["grads"].as_object().unwrap();
    assert_eq!(grads.len(), 15);
    for (name, want) in grads {
        let g = params[name].grad().unwrap();
        let r = max_rel_diff(&g, &tensor(want), 1e-12);
        assert!(r <= 1e-8, "f64 grad {name} rel {r}");
    }
}
