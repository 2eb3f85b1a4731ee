"""The direct alignment of the pose (`geometry::direct_align`), the terms that act with it
(the straight-through refined pose, `pose_distill`, the frozen PoseNet's refined motion) and
the PoseNet replay, against the crate where it can be exact and by behaviour where it cannot
(the replay's draws come from a different generator).

The crate's side is written by the ignored export test (`pose_refine_tiny*.safetensors` in
$RESFLOW_TORCH_EXPORT or <repo>/target/torch_parity); those tests are skipped without it."""
import os

import pytest
import torch

from resflow_torch import TrainConfig, load_checkpoint, load_system
from resflow_torch import direct_align as DA
from resflow_torch import geometry as G
from resflow_torch import train as T

from common import rel
from conftest import REPO

EXPORT = os.environ.get("RESFLOW_TORCH_EXPORT", os.path.join(REPO, "target", "torch_parity"))
POSE_TOL = 1e-5     # absolute, metres / radians, on poses of magnitude <= 1
LOSS_TOL = 1e-5     # relative, as the phase objectives of test_parity.py
# relative per tensor: at the refined pose the residuals nearly vanish and the photometric
# gradient is a sum of cancelling terms; f32 rounding alone moves it by 1.1e-4 (torch f32 vs f64)
GRAD_TOL = 5e-4


def export():
    ckpt = os.path.join(EXPORT, "pose_refine_tiny.safetensors")
    io = os.path.join(EXPORT, "pose_refine_tiny_io.safetensors")
    if not (os.path.exists(ckpt) and os.path.exists(io)):
        pytest.skip(f"no crate export in {EXPORT} (run: cargo test --test all "
                    f"torch_handoff::export_for_pytorch -- --ignored)")
    io_state, meta = load_checkpoint(io)
    return ckpt, io_state, TrainConfig.from_toml(meta["config"], io)


@pytest.mark.parametrize("prefix,max_depth", [("align", float("inf")), ("align_md", 15.0)])
def test_direct_align_matches_the_crate(prefix, max_depth):
    """10 alignments (2 pairs x 5 starts) with cpu-small's settings: every refined pose within
    1e-5 absolute of the crate's, the costs within 1e-6 relative (initial) / 1e-9 absolute
    (final, near zero); the start at the true motion is kept, the perturbed ones reach it."""
    _, io, cfg = export()
    rc = DA.config_of(cfg)
    assert (rc.levels, rc.iterations, rc.huber, rc.max_depth) == (3, 5, 0.01, float("inf"))
    rc = DA.DirectAlignConfig(levels=rc.levels, iterations=rc.iterations, max_depth=max_depth)
    pairs = io["align.pair"].long()
    start = io["align.start"]
    a = DA.direct_align(io["input.tgt"][pairs], io["input.src"][pairs], io["input.depth_t"][pairs],
                        io["input.K"][pairs], start, rc)
    want = io[f"{prefix}.pose"]
    err = float((a.pose.double() - want.double()).abs().max())
    ci = rel(a.cost_init, io[f"{prefix}.cost_init"].double())
    cf = float((a.cost_final - io[f"{prefix}.cost_final"].double()).abs().max())
    print(f"\n{prefix}: refined pose max |torch - crate| {err:.2e}, initial cost rel {ci:.2e}, final cost abs {cf:.2e}")
    assert err <= POSE_TOL, f"{prefix}.pose: {err:.3e}"
    assert ci <= 1e-6 and cf <= 1e-9
    truth = io["input.pose"][pairs]
    n = len(pairs) // 5
    # start 1 (the truth) cannot improve and is kept, bit for bit
    assert torch.equal(a.pose[n:2 * n], start[n:2 * n])
    # starts 2 and 3 (perturbed by up to 15 cm, 0.004 rad) converge to the truth
    moved = float((a.pose[2 * n:4 * n] - truth[2 * n:4 * n]).abs().max())
    assert moved < 2e-3, moved


def test_reverse_motion_matches_the_crate():
    _, io, _ = export()
    got = DA.reverse_motion(io["align.start"])
    err = float((got - io["replay.reverse"]).abs().max())
    print(f"\nreverse_motion: max |torch - crate| {err:.2e}")
    assert err <= 1e-6


def _batch(io):
    return {"left_t": io["input.tgt"], "left_t1": io["input.src"], "k": io["input.K"]}


@pytest.mark.parametrize("phase", [1, 2])
def test_phase_objective_with_refinement_matches_the_crate(phase):
    """`phase_objective_parts` of cpu-small (tiny networks, perturbed weights) with the
    refinement: phase 1 trains PoseNet (the losses see the refined pose, PoseNet the gradient,
    plus pose_distill = |PoseNet - refined|), phase 2 uses the frozen PoseNet's refined motion.
    Every term within 1e-5 relative (or twice its own f32 rounding, see below), the pose within
    1e-5, and (phase 1) the gradient of every PoseNet parameter within 5e-4 relative of both the
    f32 and the f64 PyTorch gradient (f32 rounding alone: 1.1e-4)."""
    ckpt, io, cfg = export()
    b = _batch(io)
    d_t, d_s = io["input.depth_t"], io["input.depth_s"]
    # the same objective in f64: where a term is itself ill-conditioned in f32 (rig0 here: the
    # target is the source warped by the true motion, so at the refined pose the residuals
    # nearly vanish and 1 - SSIM cancels; measured f32 vs f64 1.5e-4 relative on both sides),
    # the tolerance is twice that f32 rounding
    s64, _ = load_system(ckpt)
    s64 = s64.double()
    T.set_trainable(s64, phase, cfg)
    l64, p64, _, _, _ = T.phase_parts(s64, cfg, phase, {k: v.double() for k, v in b.items()}, d_t.double(),
                                      d_s.double())
    if phase == 1:
        l64.backward()
    sys_, _ = load_system(ckpt)
    T.set_trainable(sys_, phase, cfg)
    for p in sys_.parameters():
        p.grad = None
    loss, parts, pose, _, _ = T.phase_parts(sys_, cfg, phase, b, d_t, d_s)
    perr = float((pose.detach() - io[f"phase{phase}.pose"]).abs().max())
    names = [k[len(f"phase{phase}."):] for k in io if k.startswith(f"phase{phase}.")
             and k.count(".") == 1 and k.split(".")[1] not in ("loss", "total", "pose", "net")]
    assert ("pose_distill" in names) == (phase == 1)
    # the crate's terms: `loss` is the multi-scale objective, `total` adds the pose terms
    distill = cfg.pose_distill * parts["pose_distill"] if phase == 1 else 0.0
    parts["loss"], parts["total"] = loss - distill, loss
    names.append("total")
    worst = 0.0
    widened = []
    for name in names + ["loss"]:
        r = rel(parts[name].detach().reshape(()), io[f"phase{phase}.{name}"].float().reshape(()))
        tol = LOSS_TOL
        if name not in ("loss", "total"):
            f32 = rel(parts[name].detach().reshape(()), p64[name].detach().reshape(()))
            if 2 * f32 > tol and r > tol:
                tol = 2 * f32
                widened.append(f"{name}: crate vs torch {r:.1e}, torch f32 vs f64 {f32:.1e}")
        assert r <= tol, f"phase {phase} {name}: crate {float(io[f'phase{phase}.{name}']):.8f}, " \
                         f"torch {float(parts[name]):.8f} (relative {r:.2e}, tolerance {tol:.1e})"
        worst = max(worst, r) if tol == LOSS_TOL else worst
    print(f"\nphase {phase}: {len(names)} terms + loss, worst relative (tolerance 1e-5) {worst:.2e}; "
          f"f32-conditioned: {widened}; pose max abs {perr:.2e}; "
          f"total crate {float(io[f'phase{phase}.total']):.8f} torch {float(loss):.8f}")
    assert perr <= POSE_TOL
    if phase == 1:
        assert float(parts["pose_distill"]) > 1e-3  # PoseNet's guess is far from the refined motion
        loss.backward()
        g64 = dict(s64.posenet.named_parameters())
        w32 = w64 = f32 = 0.0
        for n_, p in sys_.posenet.named_parameters():
            crate = io[f"phase1.grad.posenet.{n_}"]
            r32, r64 = rel(p.grad, crate), rel(g64[n_].grad, crate)
            assert r32 <= GRAD_TOL and r64 <= GRAD_TOL, f"grad of posenet.{n_}: torch f32 {r32:.3e}, f64 {r64:.3e}"
            w32, w64, f32 = max(w32, r32), max(w64, r64), max(f32, rel(p.grad, g64[n_].grad))
        print(f"phase 1: gradients of {len(g64)} PoseNet tensors: crate vs torch f32 {w32:.2e}, vs torch f64 "
              f"{w64:.2e}; torch f32 vs f64 {f32:.2e}")


# ---------------------------------------------------------------------------------------------
# the replay, by behaviour (the crate draws with ChaCha8, this package with torch's generator)
# ---------------------------------------------------------------------------------------------
def test_replay_buffer_is_a_ring_and_reverses_exactly():
    r = T.PoseReplay(capacity=3, reverse=True, seed=7)
    frames = [torch.full((2, 3, 4, 8), float(i)) for i in range(4)]
    for i in (0, 2):  # two batches of 2: 4 pairs into 3 slots, the oldest replaced
        r.push(frames[i], frames[i + 1], torch.tensor([[0.1 * i, 0, 0.5, 0, 0.01, 0]] * 2))
    assert len(r) == 3 and r.next == 1
    assert float(r.inputs[0][0, 0, 0]) == 2.0  # slot 0 now holds the 3rd pair
    draws = r.draws(400)
    revs = sum(rev for _, rev in draws)
    assert 150 < revs < 250 and {i for i, _ in draws} == {0, 1, 2}
    x, y = r.batch([(0, False), (0, True)])
    assert torch.equal(x[1, :3], x[0, 3:]) and torch.equal(x[1, 3:], x[0, :3])
    # the reversed target composes with the forward one to the identity
    P = G.pose_vec2mat34(y[:1].double())
    Q = G.pose_vec2mat34(y[1:].double())
    comp = Q[:, :, :3] @ P[:, :, :3], Q[:, :, :3] @ P[:, :, 3:] + Q[:, :, 3:]
    assert torch.allclose(comp[0], torch.eye(3, dtype=torch.float64)[None], atol=1e-6)
    assert float(comp[1].abs().max()) < 1e-6
    same = T.PoseReplay(capacity=3, reverse=True, seed=7)
    for i in (0, 2):
        same.push(frames[i], frames[i + 1], torch.zeros(2, 6))
    assert same.draws(50) == T.PoseReplay.draws(_reseed(r, 7), 50)  # seeded: the same draws again
    with pytest.raises(ValueError, match="after pairs of"):
        r.push(torch.zeros(1, 3, 8, 8), torch.zeros(1, 3, 8, 8), torch.zeros(1, 6))


def _reseed(r, seed):
    r.gen = torch.Generator().manual_seed(seed)
    return r


def test_replay_steps_train_posenet_only_towards_the_targets():
    """A replay step is one Adam step of PoseNet alone on |PoseNet - target| (weights 1, 1, 1,
    10, 10, 10): the other networks' weights and Adam moments do not move, and the replay loss
    on a fixed buffer falls step after step (measured 0.153, then means of 8 steps 0.145,
    0.135, 0.132, 0.130)."""
    c = TrainConfig.preset("demo")
    for k, v in dict(width=64, height=32, posenet_preset="tiny", resflownet_preset="tiny", stereo_preset="tiny").items():
        c[k] = v
    torch.manual_seed(0)
    from resflow_torch.models import ResidualFlowSystem
    sys_ = ResidualFlowSystem(c.system_config())
    T.set_trainable(sys_, 3, c)  # demo's phase 3 trains PoseNet and ResFlowNet
    params = [p for p in sys_.parameters() if p.requires_grad]
    opt = torch.optim.Adam(params, lr=1e-3)
    replay = T.PoseReplay(16, c.pose_replay_reverse, 1)
    g = torch.Generator().manual_seed(3)
    replay.push(torch.rand(4, 3, 32, 64, generator=g), torch.rand(4, 3, 32, 64, generator=g),
                torch.tensor([[0.0, 0.0, 0.8, 0.0, 0.01, 0.0]] * 4))
    res0 = {k: v.clone() for k, v in sys_.resflownet.state_dict().items()}
    pose0 = {k: v.clone() for k, v in sys_.posenet.state_dict().items()}
    first = T.replay_steps(sys_, opt, replay, 1, 4, T.Dist(), T.pose_term_weights(c))
    later = [T.replay_steps(sys_, opt, replay, 8, 4, T.Dist(), T.pose_term_weights(c)) for _ in range(4)]
    assert all(torch.equal(v, res0[k]) for k, v in sys_.resflownet.state_dict().items())
    assert any(not torch.equal(v, pose0[k]) for k, v in sys_.posenet.state_dict().items())
    assert all(p.grad is None for p in sys_.parameters())
    assert not any(id(p) in {id(q) for q in sys_.resflownet.parameters()} for p in opt.state)
    print(f"\nreplay loss: first step {first:.4f}, then means of 8 steps {[round(x, 4) for x in later]}")
    assert first > later[0] > later[1] > later[2] > later[3]
