"""train.py: the data-parallel run agrees with the single-process run on the same global
batch, the unimplemented settings are refused by key, and the run folder is the crate's.
Needs no crate binary (the data is written by tinydata.py)."""
import json
import os

import pytest
import torch

from resflow_torch import ConfigError, TrainConfig, load_checkpoint
from resflow_torch import train as T
from resflow_torch.models import ResidualFlowSystem

from tinydata import write_tiny_kitti

STEPS = 3


def tiny_config(**kw):
    """The demo preset with tiny networks at 64x32, ground-truth depth (no stereo phase
    needed), no pose refinement (`setup_refine` has it), random ResFlowNet heads (so
    every BatchNorm of ResFlowNet sees a gradient from the first step)."""
    c = TrainConfig.preset("demo")
    base = dict(width=64, height=32, posenet_preset="tiny", resflownet_preset="tiny", batch_size=4,
                pose_refine_iterations=0, pose_distill=0.0, pose_replay_steps=0, val_fraction=0.0,
                resflownet_zero_init=False, use_gt_depth=True)
    base.update(kw)
    for k, v in base.items():
        c[k] = v
    return c


@pytest.fixture(scope="module")
def setup(tmp_path_factory):
    root = tmp_path_factory.mktemp("ddp")
    data = write_tiny_kitti(str(root / "data"), pairs=8, width=64, height=32)
    cfg = root / "cfg.toml"
    cfg.write_text(tiny_config().to_toml())
    return root, data, str(cfg)


def run(setup, name, nproc, dtype, *extra, phases="3", phase_dir="phase3"):
    root, data, cfg = setup
    out = str(root / name)
    if not os.path.exists(out):
        rc = T.main(["--config", cfg, "--data", data, "--run", out, "--phase", phases, "--max-steps", str(STEPS),
                     "--nproc", str(nproc), "--threads", "1", "--dtype", dtype, "--no-validation", "--quiet", *extra])
        assert rc == 0
    losses = [json.loads(l)["loss"] for l in open(os.path.join(out, "metrics.jsonl"))]
    state, meta = load_checkpoint(os.path.join(out, phase_dir, "latest.safetensors"))
    return losses, state, meta


def max_rel(a, b):
    return max(abs(x - y) / abs(y) for x, y in zip(a, b))


def max_abs(sa, sb):
    """The largest relative difference of a checkpoint's tensors, max |a - b| / max |b| per
    tensor (every tensor, weights, BatchNorm statistics, Adam's state), and its name."""
    assert sorted(sa) == sorted(sb)
    return max((float((sa[k].double() - sb[k].double()).abs().max() / sb[k].double().abs().max().clamp(min=1e-30)), k)
               for k in sa)


def test_two_processes_equal_one_float64(setup):
    """2 gloo processes on loopback, 2 pairs each, against 1 process with the 4: every
    step's loss and every tensor of each phase's checkpoint (weights, BatchNorm statistics,
    Adam's moments) after 3 steps of each of phases 0 (PSMNet, 2-D and 3-D BatchNorm), 1, 2
    and 3. f64, so that what is compared is the algorithm, not the summation order: tolerance 1e-8
    relative per tensor (measured: losses 6.3e-13; checkpoints 2.9e-13 after phase 0,
    6.8e-12 after phase 2, 1.5e-10 after phase 3, Adam amplifying rounding step by step)."""
    l1, _, _ = run(setup, "one64", 1, "float64", phases="0,1,2,3")
    l2, _, _ = run(setup, "two64", 2, "float64", phases="0,1,2,3")
    assert len(l1) == len(l2) == 4 * STEPS
    r = max_rel(l2, l1)
    print(f"\nDDP 2 vs 1 process, f64: losses {l1}, max relative difference {r:.1e}")
    assert r <= 1e-8
    for phase in ("stereo", "phase1", "phase2", "phase3"):
        _, s1, m1 = run(setup, "one64", 1, "float64", phase_dir=phase)
        _, s2, m2 = run(setup, "two64", 2, "float64", phase_dir=phase)
        w, where = max_abs(s2, s1)
        wp, wk = max_abs({k: v for k, v in s2.items() if not k.startswith("adam.")},
                         {k: v for k, v in s1.items() if not k.startswith("adam.")})
        print(f"{phase}: checkpoint max relative difference {w:.1e} ({where}), of the weights and statistics "
              f"{wp:.1e} ({wk})")
        assert w <= 1e-8
        assert m1["step"] == m2["step"] == str(STEPS)


def test_plain_ddp_would_not_agree(setup):
    """Without pooling the masked means and BatchNorm over the ranks (each rank's own
    objective, what DDP gives by itself) the same run differs by percents: the check above
    can fail."""
    l1, s1, _ = run(setup, "one64_p3", 1, "float64")
    l2, s2, _ = run(setup, "two64_per_rank", 2, "float64", "--per-rank-objective")
    r = max_rel(l2, l1)
    w, _ = max_abs(s2, s1)
    print(f"\nper-rank objective: losses {l2}, max relative difference {r:.1e}, weights {w:.1e}")
    assert l2[0] != l1[0] and r > 1e-3


def test_two_processes_equal_one_float32(setup):
    """The same in f32, what training runs: losses within 1e-5 relative (measured 2.7e-7);
    the weight updates (after - initial) within 5 % of their norm (measured 0.6 %: Adam's
    first steps are about lr sign(g), so elements whose gradient is near zero flip with the
    summation order)."""
    l1, s1, _ = run(setup, "one32", 1, "float32")
    l2, s2, _ = run(setup, "two32", 2, "float32")
    r = max_rel(l2, l1)
    cfg = TrainConfig.load(setup[2])
    torch.manual_seed(cfg.seed)
    s0 = ResidualFlowSystem(cfg.system_config()).state_dict()
    num = den = 0.0
    for k, v in s0.items():
        if v.is_floating_point() and "running" not in k:
            da, db = s1[k].double() - v.double(), s2[k].double() - v.double()
            num += float(((da - db) ** 2).sum())
            den += float((da ** 2).sum())
    u = (num / den) ** 0.5
    print(f"\nDDP f32: losses max relative difference {r:.1e}; weight updates relative difference {u:.1e}")
    assert r <= 1e-5 and 0 < den and u <= 5e-2


def test_checkpoint_is_the_crates_layout(setup):
    _, state, meta = run(setup, "one64_p3", 1, "float64")
    assert set(meta) == {"phase", "step", "epoch", "batch", "seed", "best_val_epe", "config"}
    assert meta["phase"] == "3" and (meta["epoch"], meta["batch"]) == ("1", "1")  # 2 batches an epoch, 3 steps
    assert TrainConfig.from_toml(meta["config"]) == TrainConfig.load(setup[2])
    trained = [k for k in state if k.startswith("adam.step.")]
    assert trained and all(state[k].dtype == torch.int64 and int(state[k]) == STEPS for k in trained)
    # phase 3 of the demo preset trains PoseNet and ResFlowNet, never the stereo network
    assert any(".posenet." in k for k in trained) and any(".resflownet." in k for k in trained)
    assert not any(".stereo." in k for k in trained)
    for k in trained:
        n = k[len("adam.step."):]
        assert state[f"adam.m.{n}"].shape == state[n].shape == state[f"adam.v.{n}"].shape


# pose_refine_from = "posenet-and-stereo-pnp" is implemented (test_stereo_pnp.py); without the
# alignment (pose_refine_iterations = 0) it is refused, as the crate's config validation does
@pytest.mark.parametrize("key,kw", [("pose_refine_from", {"pose_refine_iterations": 0}), ("use_gt_pose", {}),
                                    ("pose_supervision", {}), ("photometric_pre_smooth", {})])
def test_unimplemented_settings_are_refused_by_key(setup, tmp_path, key, kw, capsys):
    value = {"pose_refine_from": "posenet-and-stereo-pnp", "use_gt_pose": True, "pose_supervision": 0.5,
             "photometric_pre_smooth": True}[key]
    cfg = tmp_path / "c.toml"
    cfg.write_text(tiny_config(**{key: value}, **kw).to_toml())
    with pytest.raises(ConfigError, match=key):
        T.check_supported(TrainConfig.load(str(cfg)), [1, 2, 3])
    rc = T.main(["--config", str(cfg), "--data", setup[1], "--run", str(tmp_path / "r"), "--phase", "3"])
    assert rc == 2 and key in capsys.readouterr().err
    assert not os.path.exists(tmp_path / "r")


@pytest.fixture(scope="module")
def setup_refine(tmp_path_factory):
    """The demo preset's pose machinery on the tiny folder: the direct alignment (5
    iterations, 3 levels), pose_distill 1.0 and 2 replay steps a step from a buffer of 16."""
    root = tmp_path_factory.mktemp("ddp_refine")
    data = write_tiny_kitti(str(root / "data"), pairs=8, width=64, height=32)
    cfg = root / "cfg.toml"
    cfg.write_text(tiny_config(pose_refine_iterations=5, pose_distill=1.0, pose_replay_steps=2,
                               pose_replay_capacity=16, pose_replay_reverse=True).to_toml())
    return root, data, str(cfg)


def test_two_processes_equal_one_with_pose_refinement_and_replay(setup_refine):
    """Phases 1 and 3 (demo trains PoseNet in both) with the refinement, pose_distill and the
    replay, 2 processes against 1 in f64: the replay buffer is gathered in the single
    process's order and every rank makes the same draws. f64; the alignment (a per-pair
    optimisation with an accept threshold) amplifies the rounding differences of PoseNet's
    batch-of-2 vs batch-of-4 convolutions step by step, so the tolerances are wider than
    without it: losses 1e-7 relative (measured 2.8e-9, pose_distill of the first step 2.6e-13),
    checkpoints 1e-8 after phase 1 (measured 3.7e-12) and 1e-5 after phase 3 (measured 1.4e-6,
    the deepest ResFlowNet BatchNorm biases, 1x1 maps). PoseNet's Adam step counts show the
    2 replay steps per step; the logged terms have pose_distill and pose_replay."""
    l1, _, _ = run(setup_refine, "one64r", 1, "float64", phases="1,3", phase_dir="phase1")
    l2, _, _ = run(setup_refine, "two64r", 2, "float64", phases="1,3", phase_dir="phase1")
    assert len(l1) == len(l2) == 2 * STEPS
    r = max_rel(l2, l1)
    print(f"\nrefinement + replay, 2 vs 1 process, f64: losses {l1}, max relative difference {r:.1e}")
    assert r <= 1e-7
    for phase, tol in (("phase1", 1e-8), ("phase3", 1e-5)):
        _, s1, _ = run(setup_refine, "one64r", 1, "float64", phase_dir=phase)
        _, s2, _ = run(setup_refine, "two64r", 2, "float64", phase_dir=phase)
        w, where = max_abs(s2, s1)
        print(f"{phase}: checkpoint max relative difference {w:.1e} ({where})")
        assert w <= tol
        # PoseNet took 1 + 2 Adam steps a training step (the replay's), ResFlowNet 1
        steps = {k: int(v) for k, v in s1.items() if k.startswith("adam.step.")}
        assert {v for k, v in steps.items() if ".posenet." in k} == {3 * STEPS}
        assert {v for k, v in steps.items() if ".resflownet." in k} <= {STEPS}
    recs = [json.loads(l) for l in open(os.path.join(setup_refine[0], "one64r", "metrics.jsonl"))]
    terms = [dict(t["terms"]) for t in recs if "terms" in t]
    assert all("pose_replay" in t and "pose_distill" in t for t in terms)
    assert all(t["pose_distill"] > 0 for t in terms)


def test_two_processes_equal_one_with_the_stereo_pnp_start(tmp_path):
    """`pose_refine_from = "posenet-and-stereo-pnp"` under data parallelism: phase 1, 3 steps,
    2 processes against 1 in f64. Each pair's PnP fit depends on the pair and its global batch
    position only (rank r's j-th pair seeded `seed + world·j + r`), so the losses agree as with
    the PoseNet start alone: within 1e-7 relative, the checkpoint within 1e-8 (the tolerances
    of the refinement test above); the PoseNet start alone gives other losses (the PnP start
    wins somewhere)."""
    data = write_tiny_kitti(str(tmp_path / "data"), pairs=8, width=64, height=32)
    cfg = tmp_path / "cfg.toml"
    cfg.write_text(tiny_config(pose_refine_iterations=5, pose_distill=1.0,
                               pose_refine_from="posenet-and-stereo-pnp").to_toml())
    setup_ = (tmp_path, data, str(cfg))
    l1, s1, _ = run(setup_, "one", 1, "float64", phases="1", phase_dir="phase1")
    l2, s2, _ = run(setup_, "two", 2, "float64", phases="1", phase_dir="phase1")
    assert len(l1) == len(l2) == STEPS
    r = max_rel(l2, l1)
    w, where = max_abs(s2, s1)
    print(f"\nstereo-PnP start, 2 vs 1 process, f64: losses {l1}, max relative difference {r:.1e}; "
          f"checkpoint {w:.1e} ({where})")
    assert r <= 1e-7 and w <= 1e-8
    # and the PnP start is not idle here: from PoseNet alone the losses are others
    (tmp_path / "cfg0.toml").write_text(tiny_config(pose_refine_iterations=5, pose_distill=1.0).to_toml())
    l0, _, _ = run((tmp_path, data, str(tmp_path / "cfg0.toml")), "posenet_start", 1, "float64", phases="1",
                   phase_dir="phase1")
    print(f"from PoseNet alone: losses {l0}")
    assert max_rel(l0, l1) > 1e-6


def test_pooled_batch_norm_keeps_the_names():
    cfg = tiny_config()
    a = ResidualFlowSystem(cfg.system_config())
    keys = list(a.state_dict())
    assert T.pool_batch_norm(a, T.Dist()) > 0
    assert list(a.state_dict()) == keys


# --------------------------------------------------------------------------
# --resume
# --------------------------------------------------------------------------
RESUME_STEPS = 6  # 3 epochs of 2 batches; the split run stops after 3, in the middle of epoch 1


@pytest.fixture(scope="module")
def setup_resume(tmp_path_factory):
    """The tiny folder and config with validation on (every pair, so best-so-far is exercised)
    and the learning rate halving every epoch (so the resumed epoch's rate matters)."""
    root = tmp_path_factory.mktemp("resume")
    data = write_tiny_kitti(str(root / "data"), pairs=8, width=64, height=32)
    cfg = root / "cfg.toml"
    cfg.write_text(tiny_config(lr_halve_every=1).to_toml())
    return root, data, str(cfg)


def train_resume(setup, out, phase, steps, *extra):
    root, data, cfg = setup
    rc = T.main(["--config", cfg, "--data", data, "--run", str(out), "--phase", phase, "--max-steps", str(steps),
                 "--threads", "1", "--quiet", *extra])
    assert rc == 0


def files_of(folder):
    """Every file under `folder`: its bytes and its modification time."""
    out = {}
    for d, _, names in os.walk(folder):
        for n in names:
            p = os.path.join(d, n)
            with open(p, "rb") as f:
                out[os.path.relpath(p, folder)] = (f.read(), os.stat(p).st_mtime_ns)
    return out


@pytest.mark.parametrize("phase,sub", [("0", "stereo"), ("3", "phase3")])
def test_resume_continues_exactly(setup_resume, phase, sub, capsys):
    """6 steps straight against 3 steps, stop, `--resume` to 6, in f32 with validation after
    every epoch: the same losses step by step and the same latest checkpoint (every weight,
    BatchNorm statistic and counter, Adam's step / m / v), bit for bit: tolerance 0. Nothing
    is approximate: the checkpoint holds the f32 state exactly, each epoch's batches are a
    function of (seed, epoch) (DistributedSampler's permutation, PairSet's draws), the resumed
    run skips to the saved (epoch, batch), sets that epoch's learning rate and continues the
    step count; one thread, so the same operations in the same order. The straight run is
    itself started with `--resume` on an empty folder: a missing checkpoint starts fresh.
    Then (b): `--resume` of the finished phase prints one line and changes no file (bytes and
    modification times of the whole run folder)."""
    root = setup_resume[0]
    straight, split = root / f"straight{phase}", root / f"split{phase}"
    train_resume(setup_resume, straight, phase, RESUME_STEPS, "--resume")
    train_resume(setup_resume, split, phase, RESUME_STEPS // 2)
    _, mid = load_checkpoint(os.path.join(split, sub, "latest.safetensors"))
    assert (mid["step"], mid["epoch"], mid["batch"]) == ("3", "1", "1")
    train_resume(setup_resume, split, phase, RESUME_STEPS, "--resume")

    recs = {name: [json.loads(l) for l in open(os.path.join(root, name, "metrics.jsonl"))]
            for name in (f"straight{phase}", f"split{phase}")}
    steps = {k: [r for r in v if "terms" in r] for k, v in recs.items()}
    for k in steps:
        assert [r["step"] for r in steps[k]] == list(range(1, RESUME_STEPS + 1))
    a, b = steps[f"straight{phase}"], steps[f"split{phase}"]
    assert [(r["epoch"], r["lr"], r["loss"], r["terms"]) for r in a] == \
        [(r["epoch"], r["lr"], r["loss"], r["terms"]) for r in b]
    assert b[3]["epoch"] == 1 and b[5]["lr"] == b[0]["lr"] / 4

    sa, ma = load_checkpoint(os.path.join(straight, sub, "latest.safetensors"))
    sb, mb = load_checkpoint(os.path.join(split, sub, "latest.safetensors"))
    assert sorted(sa) == sorted(sb)
    diff = [k for k in sa if not torch.equal(sa[k], sb[k])]
    with capsys.disabled():
        print(f"\nresume, phase {phase}: {len(sa)} tensors, {len(diff)} differ; losses {[r['loss'] for r in a]}")
    assert not diff
    assert any(k.startswith("adam.m.") for k in sa)
    assert {k: v for k, v in ma.items() if k != "best_val_epe"} == {k: v for k, v in mb.items() if k != "best_val_epe"}
    assert (mb["step"], mb["epoch"], mb["batch"]) == (str(RESUME_STEPS), "3", "0")
    # best so far survives the stop: the split run validated after step 3 too (its cap then)
    key = "disp_epe" if phase == "0" else "loss"  # demo's checkpoint_metric is the loss
    scores = [r["validation"][key] for r in recs[f"split{phase}"] if "validation" in r]
    assert len(scores) == 4
    _, best_meta = load_checkpoint(os.path.join(split, sub, "best.safetensors"))
    assert float(mb["best_val_epe"]) == float(best_meta["best_val_epe"]) == min(scores)

    # (b) a finished phase: one line, no file touched
    capsys.readouterr()
    before = files_of(straight)
    train_resume(setup_resume, straight, phase, RESUME_STEPS, "--resume")
    out = capsys.readouterr().out.strip().splitlines()
    label = "stereo" if phase == "0" else f"phase {phase}"
    assert len(out) == 1 and out[0].startswith(f"{label}: already finished ({RESUME_STEPS} steps)")
    assert files_of(straight) == before


def test_two_process_resume_continues_exactly(setup_resume):
    """Data parallel and `--resume` together: 2 processes (gloo, loopback) train phase 3 for 6
    steps straight, against 2 processes for 3 steps, stop (in the middle of epoch 1), and 2
    processes `--resume` to 6. The same loss step by step, and the same latest checkpoint:
    every weight, BatchNorm statistic (pooled over the ranks) and counter, Adam's step / m / v,
    the step, epoch and batch position, bit for bit (tolerance 0). Exact because every rank
    restores the same f32 state from the one file rank 0 wrote, the DistributedSampler's
    split of each epoch is a function of (seed, epoch, rank), and gloo's sum of the 2 ranks'
    values is the same operation in the same order in both runs."""
    root = setup_resume[0]
    straight, split = root / "ddp_straight", root / "ddp_split"
    train_resume(setup_resume, straight, "3", RESUME_STEPS, "--nproc", "2")
    train_resume(setup_resume, split, "3", RESUME_STEPS // 2, "--nproc", "2")
    _, mid = load_checkpoint(os.path.join(split, "phase3", "latest.safetensors"))
    assert (mid["step"], mid["epoch"], mid["batch"]) == ("3", "1", "1")
    train_resume(setup_resume, split, "3", RESUME_STEPS, "--nproc", "2", "--resume")
    steps = {}
    for name in ("ddp_straight", "ddp_split"):
        recs = [json.loads(l) for l in open(os.path.join(root, name, "metrics.jsonl"))]
        steps[name] = [r for r in recs if "terms" in r]
        assert [r["step"] for r in steps[name]] == list(range(1, RESUME_STEPS + 1))
        assert all(r["world"] == 2 for r in steps[name])
    a, b = steps["ddp_straight"], steps["ddp_split"]
    assert [(r["epoch"], r["lr"], r["loss"], r["terms"]) for r in a] == \
        [(r["epoch"], r["lr"], r["loss"], r["terms"]) for r in b]
    sa, ma = load_checkpoint(os.path.join(straight, "phase3", "latest.safetensors"))
    sb, mb = load_checkpoint(os.path.join(split, "phase3", "latest.safetensors"))
    assert sorted(sa) == sorted(sb)
    assert any(k.startswith("adam.m.") for k in sa) and any(k.endswith("running_var") for k in sa)
    diff = [k for k in sa if not torch.equal(sa[k], sb[k])]
    worst = max((float((sa[k].double() - sb[k].double()).abs().max()) for k in diff), default=0.0)
    print(f"\n2-process resume: {len(sa)} tensors, {len(diff)} differ (max |diff| {worst:.1e}); "
          f"losses {[r['loss'] for r in a]}")
    assert not diff
    assert {k: v for k, v in ma.items() if k != "best_val_epe"} == {k: v for k, v in mb.items() if k != "best_val_epe"}
    assert (mb["step"], mb["epoch"], mb["batch"]) == (str(RESUME_STEPS), "3", "0")


# --------------------------------------------------------------------------
# pose_replay_frozen
# --------------------------------------------------------------------------
@pytest.fixture(scope="module")
def setup_frozen(tmp_path_factory):
    """Phases 0 and 1 (3 steps each) of the tiny folder with the stereo network's depth (not
    the ground truth, so that phase 2 runs the stereo network), the alignment (5 iterations)
    and 2 replay steps a step; phase 2 of each test starts from a copy of this run."""
    root = tmp_path_factory.mktemp("frozen")
    data = write_tiny_kitti(str(root / "data"), pairs=8, width=64, height=32)
    cfgs = {}
    for frozen in (True, False):
        c = root / f"cfg_{frozen}.toml"
        c.write_text(tiny_config(use_gt_depth=False, pose_refine_iterations=5, pose_replay_steps=2,
                                 pose_replay_capacity=16, pose_replay_frozen=frozen).to_toml())
        cfgs[frozen] = str(c)
    base = root / "base"
    assert T.main(["--config", cfgs[True], "--data", data, "--run", str(base), "--phase", "0,1",
                   "--max-steps", str(STEPS), "--threads", "1", "--no-validation", "--quiet"]) == 0
    return root, data, cfgs, base


@pytest.mark.parametrize("frozen", [True, False])
def test_pose_replay_frozen_trains_posenet_in_phase_2_only_by_replay(setup_frozen, frozen, monkeypatch):
    """Phase 2 (PoseNet frozen by the objective), 3 steps from phase 1's best checkpoint. With
    `pose_replay_frozen = true`: PoseNet's weights change, by the replay alone (its Adam counts 2
    steps per training step, not 3: no gradient from the phase's objective), the stereo network's
    are bit-identical, and the buffer holds the aligned motion (each pushed pose is the
    direct alignment's output of that step, not PoseNet's start). With `false`: no replay, and
    PoseNet's weights are bit-identical before and after the phase."""
    import shutil
    root, data, cfgs, base = setup_frozen
    out = root / f"run_{frozen}"
    shutil.copytree(base, out)
    aligned, pushed = [], []
    orig_align, orig_push = T.DA.direct_align, T.PoseReplay.push

    def align(tgt, src, d_t, K, pose, rc, *a, **k):
        r = orig_align(tgt, src, d_t, K, pose, rc, *a, **k)
        aligned.append((pose.detach().clone(), r.pose.detach().clone()))
        return r

    def push(self, left_t, left_t1, pose):
        pushed.append((pose.detach().clone(), aligned[-1]))
        return orig_push(self, left_t, left_t1, pose)
    monkeypatch.setattr(T.DA, "direct_align", align)
    monkeypatch.setattr(T.PoseReplay, "push", push)
    assert T.main(["--config", cfgs[frozen], "--data", data, "--run", str(out), "--phase", "2",
                   "--max-steps", str(STEPS), "--threads", "1", "--no-validation", "--quiet"]) == 0
    before, _ = load_checkpoint(os.path.join(out, "phase1", "best.safetensors"))
    after, meta = load_checkpoint(os.path.join(out, "phase2", "latest.safetensors"))
    assert meta["step"] == str(STEPS)

    def changed(prefix):
        return [k for k in before if k.startswith(prefix) and not torch.equal(before[k], after[k])]
    steps = {k[len("adam.step."):]: int(v) for k, v in after.items() if k.startswith("adam.step.")}
    terms = [dict(json.loads(l)["terms"]) for l in open(os.path.join(out, "metrics.jsonl"))
             if json.loads(l).get("phase") == 2]
    assert len(terms) == STEPS and not changed("stereo.") and changed("resflownet.")
    assert {v for k, v in steps.items() if k.startswith("resflownet.")} == {STEPS}
    assert not any(k.startswith("stereo.") for k in steps)
    if frozen:
        n_pose = sum(1 for k in before if k.startswith("posenet."))
        assert changed("posenet.") and len(changed("posenet.")) == n_pose
        assert {v for k, v in steps.items() if k.startswith("posenet.")} == {2 * STEPS}
        assert all("pose_replay" in t for t in terms)
        assert len(pushed) == STEPS
        assert all(torch.equal(p, refined) for p, (_, refined) in pushed)
        assert any(not torch.equal(start, refined) for _, (start, refined) in pushed)  # the alignment moved it
    else:
        assert not changed("posenet.")
        assert not any(k.startswith("posenet.") for k in steps)
        assert not any("pose_replay" in t for t in terms) and not pushed
