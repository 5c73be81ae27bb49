"""robosuite adapter on a real Lift scene: metric depth and camera poses agree across views,
and small collections write, describe and resume datasets."""

import os
import signal
import subprocess
import sys
import time

import numpy as np
import pytest
import torch

from qsgf.data import MultiViewDataset
from qsgf.envs import make_env
from qsgf.geometry import unproject_depth


@pytest.fixture(scope="module")
def lift():
    env = make_env("robosuite:Lift", width=96, height=96)
    yield env
    env.close()


def test_observation_layout(lift):
    obs = lift.reset(seed=1)
    assert obs.rgb.shape == (2, 96, 96, 3) and obs.rgb.dtype == np.uint8
    assert obs.depth.dtype == np.float32 and obs.segmentation.dtype == np.int32
    assert set(np.unique(obs.segmentation)) <= set(lift.segmentation_table)
    objects = {lift.segmentation_table[i][0] for i in np.unique(obs.segmentation)}
    assert {"cube", "table"} <= objects
    # Gripper fingers and arm links are separate parts.
    parts = {p for _, p in lift.segmentation_table.values()}
    assert any("finger" in p for p in parts) and any("link" in p for p in parts)
    with pytest.raises(ValueError, match="action must have shape"):
        lift.step(np.zeros(3))


def test_table_top_unprojects_to_its_height(lift):
    obs = lift.reset(seed=2)
    pts, valid = unproject_depth(torch.from_numpy(obs.depth).double(), torch.from_numpy(obs.K), torch.from_numpy(obs.cam2world))
    table_ids = [i for i, (o, _) in lift.segmentation_table.items() if o == "table"]
    for v in range(2):
        z = pts[v][torch.from_numpy(np.isin(obs.segmentation[v], table_ids)) & valid[v]][:, 2]
        # Lift's table top is at z = 0.8 m; the legs are below it.
        near_top = ((z - 0.8).abs() < 0.004).float().mean().item()
        assert near_top > 0.5, f"view {v}: only {near_top:.0%} of table pixels at 0.8 m"


def test_views_agree_on_depth(lift):
    obs = lift.reset(seed=3)
    depth, K, c2w = torch.from_numpy(obs.depth).double(), torch.from_numpy(obs.K), torch.from_numpy(obs.cam2world)
    pts, valid = unproject_depth(depth, K, c2w)
    H, W = depth.shape[1:]
    for a, b in ((0, 1), (1, 0)):
        X = pts[a][valid[a] & torch.from_numpy(obs.segmentation[a] > 0)]
        w2c = torch.linalg.inv(c2w[b])
        p = X @ w2c[:3, :3].T + w2c[:3, 3]
        u = K[b, 0, 0] * p[:, 0] / p[:, 2] + K[b, 0, 2]
        v = K[b, 1, 1] * p[:, 1] / p[:, 2] + K[b, 1, 2]
        inside = (p[:, 2] > 0) & (u >= 1) & (u < W - 1) & (v >= 1) & (v < H - 1)
        # Bilinear depth of view b at the projection (pixel centres at +0.5).
        x, y = u[inside] - 0.5, v[inside] - 0.5
        x0, y0 = x.floor().long(), y.floor().long()
        fx, fy = x - x0, y - y0
        D = depth[b]
        seen = (D[y0, x0] * (1 - fx) * (1 - fy) + D[y0, x0 + 1] * fx * (1 - fy)
                + D[y0 + 1, x0] * (1 - fx) * fy + D[y0 + 1, x0 + 1] * fx * fy)
        diff = (seen - p[inside, 2]).abs()
        visible = diff < 0.05  # the rest is occluded in view b
        assert visible.float().mean() > 0.3
        assert diff[visible].median() < 0.002, f"views {a}->{b}: median depth disagreement {diff[visible].median():.4f} m"


def run_cli(*args, **kw):
    return subprocess.Popen([sys.executable, "-m", "qsgf.cli", *args], stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True, **kw)


def test_collect_info_and_resume_after_kill(tmp_path):
    out = tmp_path / "lift.h5"
    args = ["collect", "--env", "robosuite:Lift", "--episodes", "3", "--steps", "4", "--size", "32", "--out", str(out), "--quiet"]
    proc = run_cli(*args)
    partial = tmp_path / "lift.h5.partial"
    deadline = time.time() + 120
    while time.time() < deadline and not list(partial.glob("ep_*.npz")):
        time.sleep(0.2)
    proc.send_signal(signal.SIGKILL)
    proc.wait()
    kept = sorted(p.name for p in partial.glob("ep_*.npz"))
    assert kept and not out.exists()
    proc = run_cli(*args)
    text, _ = proc.communicate(timeout=300)
    assert proc.returncode == 0, text
    assert f"{len(kept)} kept from an interrupted run" in text
    with MultiViewDataset(out) as ds:
        assert len(ds) == 3
        ep = ds.episode(2)
        assert ep["rgb"].shape == (5, 2, 32, 32, 3) and ep["actions"].shape == (4, 7) and ep["states"].shape[0] == 5
    info = run_cli("dataset", "info", str(out))
    text, _ = info.communicate(timeout=120)
    assert info.returncode == 0 and "3 episodes, 12 steps" in text, text
    assert (tmp_path / "lift.png").exists()
    again = run_cli(*args)
    text, _ = again.communicate(timeout=120)
    assert again.returncode == 2 and "--overwrite" in text


def test_unknown_envs_are_named():
    with pytest.raises(ValueError, match="unknown env id"):
        make_env("bullet:Lift")
    with pytest.raises(ValueError, match="unknown robosuite task 'Stack'"):
        make_env("robosuite:Stack")
