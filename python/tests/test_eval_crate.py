"""PyTorch -> crate: a run trained by train.py (a few steps of phases 0 and 3) is scored by
the crate's `resflow eval flow` with the numbers `resflow_torch.evaluate` gives. Needs the
crate's binary: $RESFLOW_BIN, else <repo>/target/release/resflow, else `resflow` on PATH;
skipped otherwise."""
import json
import os
import shutil
import subprocess

import pytest

from resflow_torch import TrainConfig
from resflow_torch import evaluate as E
from resflow_torch import train as T

from conftest import REPO


def binary():
    for b in (os.environ.get("RESFLOW_BIN"), os.path.join(REPO, "target", "release", "resflow"), shutil.which("resflow")):
        if b and os.path.isfile(b) and os.access(b, os.X_OK):
            return b
    pytest.skip("no resflow binary (set RESFLOW_BIN)")


def synth(bin_, out, w, h):
    subprocess.run([bin_, "synth", "--out", out, "--pairs", "4", "--sequences", "0", "--width", str(w),
                    "--height", str(h), "--seed", "5"], check=True, capture_output=True)
    return out


def _train_two_steps(c, root, data, phases: str) -> str:
    """Writes `c` to root/cfg.toml and trains `phases` for 2 steps each into root/run."""
    cfg = root / "cfg.toml"
    cfg.write_text(c.to_toml())
    run = str(root / "run")
    assert T.main(["--config", str(cfg), "--data", data, "--run", run, "--phase", phases, "--max-steps", "2",
                   "--threads", "1", "--quiet"]) == 0
    return run


@pytest.fixture(scope="module")
def trained(tmp_path_factory):
    b = binary()
    root = tmp_path_factory.mktemp("crate_eval")
    data = synth(b, str(root / "data"), 128, 64)
    # the demo preset with tiny networks and without the pose refinement (`trained_refined`
    # has it); the stereo network is pre-trained (2 steps) and used: no ground-truth depth
    c = TrainConfig.preset("demo")
    for k, v in dict(posenet_preset="tiny", resflownet_preset="tiny", batch_size=2, pose_refine_iterations=0,
                     pose_distill=0.0, pose_replay_steps=0, val_fraction=0.25).items():
        c[k] = v
    return b, root, data, _train_two_steps(c, root, data, "0,2,3")


def crate_eval(b, data, run, phase, out):
    subprocess.run([b, "eval", "flow", "--data", data, "--run", run, "--phase", str(phase), "--json", out],
                   check=True, capture_output=True)
    with open(out) as f:
        return json.load(f)


def compare(crate, py, label, epe_tol=1e-5, fl_pixels=1):
    worst = 0.0
    for table in ("flow_noc", "flow_occ", "rigid_occ"):
        for region in ("all", "background", "foreground"):
            c, p = crate[table][region], py[table][region]
            assert c["pixels"] == p["pixels"] and c["images"] == p["images"], (table, region)
            for avg in ("kitti_pooled", "per_image_mean"):
                ce, pe = c[avg]["epe"], p[avg]["epe"]
                r = abs(ce - pe) / ce
                worst = max(worst, r)
                assert r <= epe_tol, f"{label} {table} {region} {avg} EPE: crate {ce}, PyTorch {pe}"
            # one pixel more or less on either side of 3 px / 5 % would move Fl by 100 / pixels
            cf, pf = c["kitti_pooled"]["outlier_percent"], p["kitti_pooled"]["outlier_percent"]
            assert abs(cf - pf) <= fl_pixels * 100.0 / c["pixels"] + 1e-9, \
                f"{label} {table} {region} Fl: crate {cf}, PyTorch {pf}"
            if table == "flow_occ":
                print(f"{label} {table} {region:10s} {c['pixels']:6d} px: EPE crate {ce:.6f} PyTorch {pe:.6f}, "
                      f"Fl crate {cf:.4f} % PyTorch {pf:.4f} %")
    print(f"{label}: worst EPE relative difference {worst:.1e}")


@pytest.mark.parametrize("phase", [2, 3])
def test_crate_scores_a_pytorch_checkpoint_as_pytorch_does(trained, phase):
    b, root, data, run = trained
    crate = crate_eval(b, data, run, phase, str(root / f"crate{phase}.json"))
    py = E.evaluate_flow(run, data, phase)
    assert crate["pairs"] == py["pairs"] == 4
    compare(crate, py, f"\nphase {phase}, 128x64 data")


def test_at_another_size_than_the_networks(trained):
    """Data at 160x80 for networks at 128x64: the area resize of the images, the scaled K
    and the bilinear resize of the flow to the ground truth's size, both sides."""
    b, root, _, run = trained
    data = synth(b, str(root / "data160"), 160, 80)
    crate = crate_eval(b, data, run, 3, str(root / "crate160.json"))
    compare(crate, E.evaluate_flow(run, data, 3), "\nphase 3, 160x80 data")


@pytest.fixture(scope="module")
def trained_refined(trained, tmp_path_factory):
    """The demo preset's own pose machinery (direct alignment, pose_distill, the replay) and
    the stereo refinement `edge`, tiny networks, 2 steps of phases 0, 1 and 3."""
    b, _, data, _ = trained
    root = tmp_path_factory.mktemp("crate_eval_refined")
    c = TrainConfig.preset("demo")
    for k, v in dict(posenet_preset="tiny", resflownet_preset="tiny", batch_size=2, val_fraction=0.25,
                     stereo_refinement="edge").items():
        c[k] = v
    assert c.pose_refine_iterations > 0 and c.pose_distill > 0 and c.pose_replay_steps > 0
    return b, root, data, _train_two_steps(c, root, data, "0,1,3")


def test_crate_scores_a_refined_pose_run_as_pytorch_does(trained_refined):
    """Both evaluations refine PoseNet's motion by the direct alignment (the crate's
    `ResidualFlowSystem::predict`); the alignment is bit-identical on equal inputs
    (test_pose_refine.py) but amplifies the f32 rounding of PoseNet's output and of the
    stereo depths it starts from, so EPE within 1e-4 relative and Fl within 3 pixels (measured
    here 1.9e-6 and Fl equal; by hand, cpu-small + edge at 208x64 after 2 steps of phases 0-3:
    2.9e-5 and one pixel)."""
    b, root, data, run = trained_refined
    crate = crate_eval(b, data, run, 3, str(root / "crate3.json"))
    py = E.evaluate_flow(run, data, 3)
    compare(crate, py, "\nphase 3, refined pose + stereo refinement", epe_tol=1e-4, fl_pixels=3)


def test_refuses_phase_0(trained):
    with pytest.raises(Exception, match="phase 0"):
        E.evaluate_flow(trained[3], trained[2], 0)
