"""The stereo-PnP start of the pose alignment (`pose_refine_from = "posenet-and-stereo-pnp"`,
`train::pnp_start`): the package's Lucas-Kanade + RANSAC PnP (`stereo_pnp.py`) on a rendered
pair of known depth and motion, against the crate's own stereo PnP (`resflow eval odom
--method stereo-pnp --gt-depth`, needs the binary: $RESFLOW_BIN, else
<repo>/target/release/resflow, else `resflow` on PATH), and its use in train.py."""
import json
import os
import shutil
import subprocess

import numpy as np
import pytest
import torch

from resflow_torch import TrainConfig
from resflow_torch import direct_align as DA
from resflow_torch import stereo_pnp as SP
from resflow_torch import train as T
from resflow_torch.config import ConfigError
from resflow_torch.data import read_disp, read_image, read_odometry_calib

import pnp_scene as S
from conftest import REPO

# LK on a rendered (point-sampled, value-noise-textured) pair: 0.3-1.3 cm of the 0.5 m motion and
# 0.4-1.3 mrad measured (see the README); the tolerances are about twice the worst of 3 scenes
TRANS_TOL = 0.025   # metres
ROT_TOL = 0.0025    # radians


def binary():
    for b in (os.environ.get("RESFLOW_BIN"), os.path.join(REPO, "target", "release", "resflow"), shutil.which("resflow")):
        if b and os.path.isfile(b) and os.access(b, os.X_OK):
            return b
    pytest.skip("no resflow binary (set RESFLOW_BIN)")


def test_chacha8_is_rand_chachas_generator():
    """The RANSAC's sampler: the ChaCha block function against RFC 7539 (section 2.3.2, and the
    all-zero key's first block, 20 rounds), `ChaCha8Rng::seed_from_u64(0).next_u64()` against
    the value rand_chacha 0.3 gives (13080132717333068652), `gen_range` in range and seeded."""
    key = [int.from_bytes(bytes(range(4 * i, 4 * i + 4)), "little") for i in range(8)]
    blk = SP.chacha_block(key, 1 | (0x09000000 << 32), 0x4A000000, rounds=20)
    assert blk[:4] == [0xE4E7F110, 0x15593BD1, 0x1FDD0F50, 0xC47120A3]
    assert SP.chacha_block([0] * 8, 0, 0, rounds=20)[:4] == [0xADE0B876, 0x903DF1A0, 0xE56A5D40, 0x28BD8653]
    assert SP.ChaCha8Rng(0).next_u64() == 13080132717333068652
    a, b = SP.ChaCha8Rng(7), SP.ChaCha8Rng(7)
    draws = [a.gen_range(209) for _ in range(300)]
    assert draws == [b.gen_range(209) for _ in range(300)]
    assert min(draws) >= 0 and max(draws) < 209 and len(set(draws)) > 100
    assert draws != [SP.ChaCha8Rng(8).gen_range(209) for _ in range(300)]


def test_ransac_recovers_exact_motion_despite_outliers():
    """Exact 3D-3D correspondences of a random motion with 30 % outliers (a second rigid
    motion and junk), as the crate's `ransac_rejects_outliers_and_recovers_the_motion`: the
    motion within 1e-8 and exactly the 70 % inliers."""
    rng = np.random.default_rng(11)
    K = np.array([[120.0, 0, 104.0], [0, 120.0, 32.0], [0, 0, 1]])
    proj = lambda x: (x @ K.T)[:, :2] / (x @ K.T)[:, 2:]  # noqa: E731
    for trial in range(5):
        R = S.euler(*rng.uniform(-0.05, 0.05, 3))
        t = np.array([rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2), rng.uniform(-1.5, 1.5)])
        x0 = np.stack([rng.uniform(-8, 8, 300), rng.uniform(-2, 2, 300), rng.uniform(5, 40, 300)], 1)
        x1 = x0 @ R.T + t
        R2 = S.euler(*rng.uniform(-0.05, 0.05, 3))
        out = np.arange(300) % 10
        x1[out < 2] = x0[out < 2] @ R2.T + t + np.array([0, 0, 0.8])
        p, q = proj(x0), proj(x1)
        q[out == 2, 0] += rng.uniform(5, 30, int((out == 2).sum()))
        x1[out == 2, 1] += rng.uniform(-3, 3, int((out == 2).sum()))
        fit = SP.ransac_rigid_motion(SP.Correspondences(p, q, x0, x1), K, SP.PoseRansacConfig(seed=trial))
        assert np.abs(fit.R - R).max() < 1e-8 and np.abs(fit.T - t).max() < 1e-8, trial
        assert fit.inliers == 210 and np.array_equal(fit.inlier_mask, out >= 3), trial


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_recovers_the_true_motion_from_true_depth(seed):
    """A rendered pair (ground, back and side wall; 0.52 m, 1.3 deg), true depth at t and t+1:
    the stereo-PnP pose within TRANS_TOL / ROT_TOL of the truth; a textureless pair fails
    (None) instead of returning a guess."""
    i0, i1, d0, d1, K, pose = S.pair(seed)
    est = SP.stereo_pnp_poses(i0[None], i1[None], d0[None, None], d1[None, None], K[None], 3)[0]
    assert est is not None
    dt, dr = np.abs(est[:3] - pose[:3]).max(), np.abs(est[3:] - pose[3:]).max()
    print(f"\nscene {seed}: |dt| {dt:.4f} m, |dr| {dr:.5f} rad")
    assert dt < TRANS_TOL and dr < ROT_TOL
    flat = np.full_like(i0, 0.5)
    assert SP.stereo_pnp_poses(flat[None], flat[None], d0[None, None], d1[None, None], K[None], 3) == [None]


def test_agrees_with_the_crates_stereo_pnp(tmp_path):
    """`resflow synth --pairs 2 --sequences 1 --frames 4 --width 128 --height 64 --seed 5` and
    `resflow eval odom --method stereo-pnp --gt-depth --matches lk` (no network, seed k for
    pair k): per pair the same numbers of LK matches, of correspondences with depth and of
    inliers, the RMSE and final threshold within 1e-9 relative, the motion within 1e-12."""
    b = binary()
    data, out = str(tmp_path / "data"), str(tmp_path / "odom")
    subprocess.run([b, "synth", "--out", data, "--pairs", "2", "--sequences", "1", "--frames", "4", "--width", "128",
                    "--height", "64", "--seed", "5"], check=True, capture_output=True)
    subprocess.run([b, "eval", "odom", "--data", data, "--seq", "00", "--method", "stereo-pnp", "--gt-depth",
                    "--matches", "lk", "--out", out, "--json", out + ".json"], check=True, capture_output=True)
    stats = json.load(open(out + ".json"))["pnp"]["per_pair"]
    traj = [np.array(list(map(float, ln.split())) + [0, 0, 0, 1]).reshape(4, 4)
            for ln in open(os.path.join(out, "00.txt"))]
    root = os.path.join(data, "sequences", "00")
    cal = read_odometry_calib(os.path.join(root, "calib.txt"))
    # `Calib::scaled(1, 1, CxRule::Exact).k()` in f64, as `pnp_sequence_motion`
    K = np.array([[cal.fx, 0, (cal.cx + 0.5) - 0.5], [0, cal.fy, (cal.cy + 0.5) - 0.5], [0, 0, 1.0]])

    def frame(k):
        img = read_image(os.path.join(root, "image_2", f"{k:06d}.png"))
        d, ok = read_disp(os.path.join(root, "disp_occ_0", f"{k:06d}.png"))
        with np.errstate(divide="ignore"):   # `gt_depth_plain`: fx B / d, 0 where invalid
            z = np.where(ok & (d > 0), cal.fx * cal.baseline / d.astype(np.float64), 0.0).astype(np.float32)
        return SP.gray_from_planes(*img), z
    worst = 0.0
    for k in range(3):
        (g0, z0), (g1, z1) = frame(k), frame(k + 1)
        e = SP.estimate_stereo_motion(g0, g1, z0, z1, K, SP.StereoPnpConfig(ransac=SP.PoseRansacConfig(seed=k)))
        s = stats[k]
        assert (e.matches, e.fit.correspondences, e.fit.inliers) == (s["matches"], s["correspondences"], s["inliers"])
        assert abs(e.fit.rmse_px - s["rmse_px"]) <= 1e-9 * s["rmse_px"]
        assert abs(e.fit.inlier_threshold_px - s["threshold_px"]) <= 1e-9 * s["threshold_px"]
        m = np.linalg.inv(np.linalg.inv(traj[k]) @ traj[k + 1])   # T_{k -> k+1}
        d = max(np.abs(e.R - m[:3, :3]).max(), np.abs(e.T - m[:3, 3]).max())
        worst = max(worst, d)
        assert d < 1e-12, (k, d)
    print(f"\nstereo PnP vs the crate: equal counts, motion max |diff| {worst:.2e}")


def test_train_refuses_and_accepts_the_key():
    cfg = TrainConfig.preset("cpu-small")
    cfg["pose_refine_from"] = "posenet-and-stereo-pnp"
    cfg["pose_refine_iterations"] = 5
    T.check_supported(cfg, [1, 2, 3])
    cfg["pose_refine_iterations"] = 0
    with pytest.raises(ConfigError, match="pose_refine_from"):
        T.check_supported(cfg, [1])
    cfg["pose_refine_iterations"] = 5
    cfg["pose_refine_from"] = "stereo-pnp"
    with pytest.raises(ConfigError, match="pose_refine_from"):
        T.check_supported(cfg, [1])


def test_the_better_start_wins():
    """`better_of_two_starts` on two rendered pairs of a 1.2 m, 2.6 deg motion: from a PoseNet
    that says "no motion", the alignment alone stays far from it (0.74 and 0.73 m off
    measured); with the stereo-PnP start the refined pose is within 5 cm of the truth (4 % of
    the motion; measured 2.7 and 1.4 cm) and its photometric cost below the PoseNet start's;
    a PoseNet start at the truth is kept over a worse PnP pose (the lower cost decides)."""
    pairs = [S.pair(s, pose=(0.3, -0.05, 1.2, 0.02, -0.04, 0.01)) for s in (0, 1)]
    tgt, src = (torch.from_numpy(np.stack([p[i] for p in pairs])) for i in (0, 1))
    d_t, d_s = (torch.from_numpy(np.stack([p[i] for p in pairs]))[:, None] for i in (2, 3))
    K = torch.from_numpy(np.stack([p[4] for p in pairs])).float()
    truth = torch.from_numpy(np.stack([p[5] for p in pairs])).float()
    rc = DA.DirectAlignConfig(levels=3, iterations=5)
    cfg = TrainConfig.preset("cpu-small")
    cfg["pose_refine_iterations"] = 5
    zero = torch.zeros(2, 6)
    alone = T.refine_motion(tgt, src, d_t, d_s, K, zero, rc, cfg)
    cfg["pose_refine_from"] = "posenet-and-stereo-pnp"
    both = T.refine_motion(tgt, src, d_t, d_s, K, zero, rc, cfg)
    err = lambda p: (p - truth)[:, :3].abs().max(1).values  # noqa: E731
    print(f"\nfrom zero: alone {err(alone).tolist()}, with the PnP start {err(both).tolist()}")
    assert (err(alone) > 0.5).all() and (err(both) < 0.05).all()
    c_alone = DA.direct_align(tgt, src, d_t, K, alone, DA.DirectAlignConfig(levels=1, iterations=0)).cost_final
    c_both = DA.direct_align(tgt, src, d_t, K, both, DA.DirectAlignConfig(levels=1, iterations=0)).cost_final
    assert (c_both < c_alone).all()
    bad = [np.asarray(truth[0] + torch.tensor([0.2, 0, 0, 0, 0, 0])), None]
    kept = T.better_of_two_starts(tgt, src, d_t, K, truth.clone(), bad, rc)
    assert torch.equal(kept, DA.direct_align(tgt, src, d_t, K, truth.clone(), rc).pose)


def test_phase_step_seeds_each_sample_by_its_global_position(monkeypatch):
    """The crate seeds sample i of a batch `seed + i`; a rank's share of the global batch (the
    DistributedSampler's interleave: rank r's j-th pair is pair world*j + r) keeps its global
    position, so 2 processes draw what 1 process draws."""
    seen = []
    monkeypatch.setattr(T, "phase_parts", lambda *a: seen.append(a[-1]) or (torch.zeros(()), {}, torch.zeros(2, 6)))
    b = {"left_t": torch.zeros(2, 3, 8, 8)}
    for rank in (0, 1):
        T.PhaseStep(None, TrainConfig.preset("cpu-small"), 1, T.Dist(rank=rank, world=2))(b)
    T.PhaseStep(None, TrainConfig.preset("cpu-small"), 1, T.Dist())({"left_t": torch.zeros(4, 3, 8, 8)})
    assert seen == [[0, 2], [1, 3], [0, 1, 2, 3]]


def test_train_py_uses_the_pnp_start(tmp_path, monkeypatch):
    """train.py with `pose_refine_from = "posenet-and-stereo-pnp"` (2 steps of phases 1 and 2,
    tiny networks, ground-truth depth): phase 1 (PoseNet trained) asks for the stereo-PnP
    poses of each batch of 4 with the batch positions 0..3, phase 2 (PoseNet frozen) of each
    pair alone (the crate's per-sample frozen path: position 0); most fits succeed on this
    data (a blocky 64x32 texture), the losses are finite."""
    from tinydata import write_tiny_kitti
    data = write_tiny_kitti(str(tmp_path / "data"), pairs=8, width=64, height=32)
    c = TrainConfig.preset("demo")
    for k, v in dict(width=64, height=32, posenet_preset="tiny", resflownet_preset="tiny", batch_size=4,
                     pose_refine_iterations=3, pose_distill=0.1, pose_replay_steps=0, val_fraction=0.0,
                     use_gt_depth=True, pose_refine_from="posenet-and-stereo-pnp").items():
        c[k] = v
    (tmp_path / "cfg.toml").write_text(c.to_toml())
    calls = []
    real = SP.stereo_pnp_poses

    def spy(lt, lt1, dt, dt1, K, seed, sample_index=None):
        out = real(lt, lt1, dt, dt1, K, seed, sample_index)
        calls.append((lt.shape[0], sample_index, seed, sum(q is not None for q in out)))
        return out
    monkeypatch.setattr(SP, "stereo_pnp_poses", spy)
    run = str(tmp_path / "run")
    assert T.main(["--config", str(tmp_path / "cfg.toml"), "--data", data, "--run", run, "--phase", "1,2",
                   "--max-steps", "2", "--threads", "1", "--no-validation", "--quiet"]) == 0
    print(f"\nstereo-PnP calls (batch, positions, seed, fits): {calls}")
    assert [x[:3] for x in calls[:2]] == [(4, [0, 1, 2, 3], c.seed)] * 2
    assert [x[:3] for x in calls[2:]] == [(1, None, c.seed)] * 8
    # most fits succeed (measured 12 of the 16 pairs): the PnP start is not a path never taken
    assert 2 * sum(x[3] for x in calls) >= sum(x[0] for x in calls)
    losses = [json.loads(ln)["loss"] for ln in open(os.path.join(run, "metrics.jsonl"))]
    assert len(losses) == 4 and all(np.isfinite(losses))
