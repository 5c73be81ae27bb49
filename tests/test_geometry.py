import math

import pytest
import torch

from qsgf.geometry import intrinsics, look_at, ring_cameras


def test_look_at_puts_target_on_optical_axis_and_up_up():
    V = look_at((1.0, 2.0, 3.0), (0.0, 0.5, 0.2))
    assert torch.allclose(V[:3, :3] @ V[:3, :3].T, torch.eye(3, dtype=torch.float64), atol=1e-12)
    eye = V @ torch.tensor([1.0, 2.0, 3.0, 1.0], dtype=torch.float64)
    assert torch.allclose(eye[:3], torch.zeros(3, dtype=torch.float64), atol=1e-12)
    target = V @ torch.tensor([0.0, 0.5, 0.2, 1.0], dtype=torch.float64)
    dist = math.dist((1.0, 2.0, 3.0), (0.0, 0.5, 0.2))
    assert torch.allclose(target[:3], torch.tensor([0.0, 0.0, dist], dtype=torch.float64), atol=1e-12)
    # A point above the target (world +z) appears above it in the image: camera y < 0.
    above = V @ torch.tensor([0.0, 0.5, 0.7, 1.0], dtype=torch.float64)
    assert above[1] < 0


def test_look_at_rejects_degenerate():
    with pytest.raises(ValueError, match="differ"):
        look_at((1, 1, 1), (1, 1, 1))
    with pytest.raises(ValueError, match="parallel"):
        look_at((0, 0, 2), (0, 0, 0))


def test_intrinsics_and_ring():
    K = intrinsics(128, 96, 90.0)
    assert K[0, 0].item() == pytest.approx(48.0) and K[0, 2].item() == 64 and K[1, 2].item() == 48
    views = ring_cameras(6, radius=2.0, height=1.0)
    for V in views:
        centre = -V[:3, :3].T @ V[:3, 3]
        assert centre[2].item() == pytest.approx(1.0) and centre[:2].norm().item() == pytest.approx(2.0)
