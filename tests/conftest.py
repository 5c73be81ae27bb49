import math
import sys
from pathlib import Path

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
