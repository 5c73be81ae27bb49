import math
import os
import sys
from pathlib import Path

# Headless MuJoCo: must be chosen before anything imports mujoco (robosuite does on import).
os.environ.setdefault("MUJOCO_GL", "egl")

import numpy as np
import pytest
import torch

from qsgf.geometry import look_at

sys.path.insert(0, str(Path(__file__).parent))


def random_scene(B, N, C, width, height, dtype=torch.float64, seed=0, edge_cases=True):
    """Random Gaussians around the origin seen by cameras on a ring; with `edge_cases`, the
    first Gaussians of each scene are: behind the camera, outside the image, tiny, huge,
    opacity just above and below 1/255, opacity near 1 (clamped to 0.99)."""
    g = torch.Generator().manual_seed(seed)
    rnd = lambda *s: torch.rand(*s, generator=g, dtype=dtype)
    means = (rnd(B, N, 3) - 0.5) * 1.2
    quats = rnd(B, N, 4) * 2 - 1
    scales = torch.exp(rnd(B, N, 3) * math.log(20.0)) * 0.01  # 0.01 .. 0.2
    opacities = rnd(B, N) * 0.9 + 0.05
    features = rnd(B, N, C)
    viewmats, Ks = [], []
    for b in range(B):
        ang = 0.7 * b + 0.3
        viewmats.append(look_at((2.5 * math.sin(ang), -0.4, -2.5 * math.cos(ang)), (0.0, 0.0, 0.0), up=(0.0, -1.0, 0.0)))
        f = 0.9 * width
        Ks.append(torch.tensor([[f, 0.0, width / 2 + 0.3], [0.0, 0.95 * f, height / 2 - 0.2], [0.0, 0.0, 1.0]], dtype=torch.float64))
    viewmats, Ks = torch.stack(viewmats), torch.stack(Ks)
    if edge_cases and N >= 8:
        for b in range(B):
            cam2world = torch.linalg.inv(viewmats[b])
            behind = cam2world[:3, :3] @ torch.tensor([0.0, 0.0, -0.5], dtype=torch.float64) + cam2world[:3, 3]
            outside = cam2world[:3, :3] @ torch.tensor([3.0, 0.0, 2.0], dtype=torch.float64) + cam2world[:3, 3]
            means[b, 0] = behind.to(dtype)
            means[b, 1] = outside.to(dtype)
            scales[b, 2] = 1e-4
            scales[b, 3] = torch.tensor([0.6, 0.3, 0.4], dtype=dtype)
            opacities[b, 4] = 1.5 / 255
            opacities[b, 5] = 0.5 / 255
            opacities[b, 6] = 0.999
            opacities[b, 7] = 0.995
    return dict(means=means, quats=quats, scales=scales, opacities=opacities, features=features, viewmats=viewmats, Ks=Ks)


@pytest.fixture
def scene_factory():
    return random_scene


def assert_views_agree(obs, tolerance: float, min_visible: float = 0.3):
    """Every pair of views agrees on depth: points unprojected from view a, projected into
    view b, have the depth b measured there (bilinear), up to `tolerance` metres (median over
    points b can see; the rest is occluded in b)."""
    from qsgf.geometry import unproject_depth

    depth, K, c2w = torch.from_numpy(obs.depth).double(), torch.from_numpy(obs.K), torch.from_numpy(obs.cam2world)
    pts, valid = unproject_depth(depth, K, c2w)
    H, W = depth.shape[1:]
    for a in range(len(depth)):
        for b in range(len(depth)):
            if a == b:
                continue
            X = pts[a][valid[a] & torch.from_numpy(obs.segmentation[a] > 0)]
            w2c = torch.linalg.inv(c2w[b])
            p = X @ w2c[:3, :3].T + w2c[:3, 3]
            u = K[b, 0, 0] * p[:, 0] / p[:, 2] + K[b, 0, 2]
            v = K[b, 1, 1] * p[:, 1] / p[:, 2] + K[b, 1, 2]
            inside = (p[:, 2] > 0) & (u >= 1) & (u < W - 1) & (v >= 1) & (v < H - 1)
            x, y = u[inside] - 0.5, v[inside] - 0.5  # pixel centres at +0.5
            x0, y0 = x.floor().long(), y.floor().long()
            fx, fy = x - x0, y - y0
            D = depth[b]
            seen = (
                D[y0, x0] * (1 - fx) * (1 - fy)
                + D[y0, x0 + 1] * fx * (1 - fy)
                + D[y0 + 1, x0] * (1 - fx) * fy
                + D[y0 + 1, x0 + 1] * fx * fy
            )
            diff = (seen - p[inside, 2]).abs()
            visible = diff < 0.05
            assert visible.float().mean() > min_visible, f"views {a}->{b}: only {visible.float().mean():.0%} mutually visible"
            med = diff[visible].median().item()
            assert med < tolerance, f"views {a}->{b}: median depth disagreement {med * 1000:.1f} mm"


def surface_heights(obs, table, object_name):
    """Per view, the world z of every valid pixel whose segment belongs to `object_name`."""

    from qsgf.geometry import unproject_depth

    pts, valid = unproject_depth(torch.from_numpy(obs.depth).double(), torch.from_numpy(obs.K), torch.from_numpy(obs.cam2world))
    ids = [i for i, (o, _) in table.items() if o == object_name]
    return [pts[v][torch.from_numpy(np.isin(obs.segmentation[v], ids)) & valid[v]][:, 2] for v in range(len(obs.depth))]


def assert_input_cameras_see(env_id: str, obj: str, least: int = 8) -> None:
    """The task object `obj` covers at least `least` pixels of each of the encoder's two input
    views (ring positions 0 and 1 of the 12-view ring at 64x64) at the first frame of seed 0."""
    from qsgf.envs import make_env

    env = make_env(env_id, views=12, ring_subset=[0, 1], width=64, height=64)
    try:
        obs = env.reset(seed=0)
        ids = [i for i, (name, _) in env.segmentation_table.items() if name == obj]
        for v in range(2):
            pixels = int(np.isin(obs.segmentation[v], ids).sum())
            assert pixels >= least, f"{env_id}: view {v} sees {pixels} pixels of {obj}"
    finally:
        env.close()
