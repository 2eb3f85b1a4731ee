"""geometry.py and losses.py against the crate's reference vectors (tests/fixtures/torch/,
copied by the crate from the project's PyTorch reference; outputs in f64). Forward in f32
(what the crate runs) within 1e-5 relative, gradients in f64 within 1e-9."""
import json
import os

import pytest
import torch

from resflow_torch import geometry as G
from resflow_torch import losses as L
from resflow_torch.parity import rel
from conftest import REPO

VEC = os.path.join(REPO, "tests", "fixtures", "torch")


def cases(name):
    path = os.path.join(VEC, f"{name}.json")
    if not os.path.exists(path):
        pytest.skip(f"no {path}")
    with open(path) as f:
        return json.load(f)["cases"]


def t(v, dtype):
    return torch.tensor(v["data"], dtype=torch.float64).reshape(v["shape"]).to(dtype)


def check(case, fn, dtype, tol_out, tol_grad=None):
    inp = {k: t(v, dtype).requires_grad_(not k.startswith(("cot_", "mask", "K"))) for k, v in case["inputs"].items()}
    out = fn(**{k: v for k, v in inp.items() if not k.startswith("cot_")})
    worst = 0.0
    for k, v in out.items():
        r = rel(v, t(case["outputs"][k], torch.float64))
        assert r <= tol_out, f"{case['name']} {k}: {r:.2e}"
        worst = max(worst, r)
    if tol_grad is not None and case.get("grads"):
        total = sum((out[k] * inp["cot_" + k]).sum() if ("cot_" + k) in inp else out[k].sum() * 0 for k in out)
        if "loss" in out:
            total = out["loss"]
        total.backward()
        for gk, gv in case["grads"].items():
            g = inp[gk[len("grad_"):]].grad
            r = rel(g, t(gv, torch.float64))
            assert r <= tol_grad, f"{case['name']} {gk}: {r:.2e}"
    return worst


@pytest.mark.parametrize("dtype,tol,gtol", [(torch.float32, 1e-5, None), (torch.float64, 1e-10, 1e-9)])
def test_vectors(dtype, tol, gtol):
    worst = {}
    for c in cases("euler"):
        if c["name"] == "euler2mat":
            worst[c["name"]] = check(c, lambda angles: {"R": G.euler2mat(angles)}, dtype, tol, gtol)
        else:
            rev = c["params"]["reverse"]
            worst[c["name"]] = check(c, lambda vec: {"P": G.pose_vec2mat34(vec, rev)}, dtype, tol, gtol)
    for c in cases("rigid_flow"):
        rev, zmin = c["params"]["reverse"], c["params"]["zmin"]
        worst[c["name"]] = check(c, lambda depth, pose, K: {"flow": G.rigid_flow(depth, pose, K, rev, zmin)},
                                 dtype, tol, gtol)
    for c in cases("flow_warp"):
        pad = c["params"]["padding_mode"]
        worst[c["name"]] = check(c, lambda img, flow: {"y": G.flow_warp(img, flow, pad)}, dtype, tol, gtol)
    for c in cases("ssim"):
        worst[c["name"]] = check(c, lambda x, y: {"ssim": L.ssim(x, y), "dssim": L.dssim(x, y)}, dtype, tol, gtol)
    for c in cases("photometric"):
        def pe(tgt, warped, mask):
            m = L.photometric_map(tgt, warped, 0.7)
            return {"pe_map": m, "loss": L.masked_mean(m, mask)}
        worst[c["name"]] = check(c, pe, dtype, tol, gtol)
    for c in cases("smoothness"):
        worst[c["name"]] = check(c, lambda flow, depth: {"loss": L.depth_aware_smoothness(flow, depth)},
                                 dtype, tol, gtol)
    print({k: f"{v:.1e}" for k, v in worst.items()})


def test_fb_mask_vector():
    (c,) = cases("fb_mask")
    fwd = t(c["inputs"]["fwd"], torch.float32)
    bwd = t(c["inputs"]["bwd"], torch.float32)
    mask, lhs, rhs, inside = G.fb_mask(fwd, bwd, c["params"]["gamma1"], c["params"]["gamma2"])
    assert torch.equal(mask.double(), t(c["outputs"]["mask"], torch.float64))
    assert torch.equal(inside.double(), t(c["outputs"]["inside"], torch.float64))
    assert rel(lhs, t(c["outputs"]["lhs"], torch.float64)) < 1e-5
    assert rel(rhs, t(c["outputs"]["rhs"], torch.float64)) < 1e-5


def test_pose_matrix_round_trip():
    v = torch.tensor([[0.3, -0.2, 1.1, 0.05, -0.4, 0.2], [0.0, 0.0, 0.0, 0.0, 0.0, 0.0]], dtype=torch.float64)
    assert torch.allclose(G.mat2pose_vec(G.pose_vec2mat34(v)), v, atol=1e-12)
    P, Pinv = G.pose_vec2mat34(v), G.pose_vec2mat34(v, reverse=True)
    X = torch.randn(2, 3, 4, 5, dtype=torch.float64)
    assert torch.allclose(G.transform(G.transform(X, v), v, reverse=True), X, atol=1e-12)
    assert P.shape == Pinv.shape == (2, 3, 4)


@pytest.mark.parametrize("dtype,tol", [(torch.float32, 1e-5), (torch.float64, 1e-10)])
def test_phase3_objective_vector(dtype, tol):
    """The `paper` preset's phase-3 objective (4 scales, M_tot, lambdas 0.1 / 1 / 0.2) on the
    reference's 24x32 pair: the ResFlowNet input, every mask, every term and the loss; in f64
    also the gradients of the pose and of the residual flows."""
    from resflow_torch import TrainConfig
    (c,) = cases("phase3_loss")
    cfg = TrainConfig.preset("paper")
    assert cfg.phase(3)["lambda"] == c["params"]["lambda"] and cfg.num_scales == c["params"]["num_scales"]
    x = {k: t(v, dtype) for k, v in c["inputs"].items()}
    x["pose"].requires_grad_(True)
    res = [x[f"res_flow_s{s}"].requires_grad_(True) for s in range(4)]
    inp, rig0 = L.resflownet_input(x["tgt"], x["src"], x["depth_t"], x["depth_s"], x["pose"], x["K"], cfg.alpha)
    loss, parts = L.phase_objective(cfg, 3, x["tgt"], x["src"], x["depth_t"], x["depth_s"], x["pose"], x["K"],
                                    res, rig0)
    out = c["outputs"]
    got = {"resflownet_input": inp, "fwd_rigid_flow_s0": rig0["fr"], "bwd_rigid_flow_s0": rig0["br"], "loss": loss}
    for s in range(4):
        for k in ("rig", "tot", "das"):
            got[f"{k}{s}"] = parts[f"{k}{s}"]
        for k in ("rig_fwd", "rig_bwd", "tot_fwd", "tot_bwd"):
            got[f"mask_{k}_s{s}"] = parts[f"mask_{k}{s}"]
    assert sorted(got) == sorted(out)
    worst = max(rel(got[k], t(out[k], torch.float64)) for k in out)
    assert worst <= tol, worst
    print(f"phase3 {dtype}: worst output relative error {worst:.1e}, loss {loss.item():.8f}")
    if dtype == torch.float64:
        loss.backward()
        assert rel(x["pose"].grad, t(c["grads"]["grad_pose"], torch.float64)) <= 1e-9
        for s in range(4):
            assert rel(res[s].grad, t(c["grads"][f"grad_res_flow_s{s}"], torch.float64)) <= 1e-9


def test_phase_objective_refuses_what_it_does_not_implement():
    from resflow_torch import TrainConfig
    cfg = TrainConfig.preset("paper")
    cfg.photometric_pre_smooth = True
    z = torch.zeros(1, 3, 16, 16)
    with pytest.raises(NotImplementedError, match="pre_smooth"):
        L.phase_objective(cfg, 1, z, z, z[:, :1] + 5, z[:, :1] + 5, torch.zeros(1, 6), torch.eye(3)[None])
