"""Camera conventions shared by the package: OpenCV axes (x right, y down, z forward),
`viewmat` = world->camera 4x4, `K` = 3x3 pinhole intrinsics in pixels (docs/DESIGN.md)."""

from __future__ import annotations

import math
from typing import Sequence

import torch


def look_at(
    eye: Sequence[float],
    target: Sequence[float],
    up: Sequence[float] = (0.0, 0.0, 1.0),
    dtype: torch.dtype = torch.float64,
) -> torch.Tensor:
    """World->camera 4x4 of a camera at `eye` whose optical axis (+z) points at `target`;
    image-up is as close to world `up` as possible (so camera +y, down, is against it)."""
    eye_t, target_t, up_t = (torch.as_tensor(v, dtype=dtype) for v in (eye, target, up))
    forward = target_t - eye_t
    if forward.norm() == 0:
        raise ValueError("look_at: eye and target must differ")
    forward = forward / forward.norm()
    right = torch.linalg.cross(forward, up_t)
    if right.norm() < 1e-9:
        raise ValueError("look_at: up must not be parallel to the viewing direction")
    right = right / right.norm()
    down = torch.linalg.cross(forward, right)
    rotation = torch.stack([right, down, forward])
    viewmat = torch.eye(4, dtype=dtype)
    viewmat[:3, :3] = rotation
    viewmat[:3, 3] = -rotation @ eye_t
    return viewmat


def intrinsics(width: int, height: int, fov_y_degrees: float, dtype: torch.dtype = torch.float64) -> torch.Tensor:
    """Pinhole K with square pixels, principal point at the image centre."""
    f = 0.5 * height / math.tan(math.radians(fov_y_degrees) / 2)
    return torch.tensor([[f, 0.0, width / 2], [0.0, f, height / 2], [0.0, 0.0, 1.0]], dtype=dtype)


def ring_cameras(
    count: int, radius: float, height: float, target: Sequence[float] = (0.0, 0.0, 0.0), dtype: torch.dtype = torch.float64
) -> torch.Tensor:
    """(count, 4, 4) viewmats on a horizontal circle around `target`, all looking at it."""
    views = []
    for i in range(count):
        angle = 2 * math.pi * i / count
        eye = (target[0] + radius * math.cos(angle), target[1] + radius * math.sin(angle), target[2] + height)
        views.append(look_at(eye, target, dtype=dtype))
    return torch.stack(views)


def unproject_depth(depth: torch.Tensor, K: torch.Tensor, cam2world: torch.Tensor) -> tuple[torch.Tensor, torch.Tensor]:
    """World points of every pixel centre (paper eq. "unprojection depth": x = P K^-1 (u, v, D)).

    Args:
        depth: (..., H, W) metric depth along the optical axis; 0, negative, inf or nan = no surface.
        K: (..., 3, 3) intrinsics; cam2world: (..., 4, 4) camera->world, OpenCV axes.

    Returns:
        points (..., H, W, 3) in world coordinates (zeros where invalid) and valid (..., H, W).
    """
    H, W = depth.shape[-2:]
    dtype = depth.dtype if depth.is_floating_point() else torch.float32
    depth = depth.to(dtype)
    pixels = {"dtype": dtype, "device": depth.device}
    ys, xs = torch.meshgrid(torch.arange(H, **pixels) + 0.5, torch.arange(W, **pixels) + 0.5, indexing="ij")
    K = K.to(dtype)[..., None, None, :, :]
    fx, fy, cx, cy = K[..., 0, 0], K[..., 1, 1], K[..., 0, 2], K[..., 1, 2]
    valid = torch.isfinite(depth) & (depth > 0)
    d = torch.where(valid, depth, torch.zeros_like(depth))
    cam = torch.stack([(xs - cx) / fx * d, (ys - cy) / fy * d, d], dim=-1)
    c2w = cam2world.to(dtype)[..., None, None, :, :]
    world = (c2w[..., :3, :3] @ cam[..., None])[..., 0] + c2w[..., :3, 3]
    return torch.where(valid[..., None], world, torch.zeros_like(world)), valid


# The most frequencies of gamma(x) a config may ask for: x is normalised to [-1, 1] in float32
# (24-bit mantissa), so the phase 2^k pi x of k = 20 is already known to a few per cent only,
# and higher terms are rounding noise (NeRF uses 10).
MAX_FREQUENCIES = 20


def positional_encoding(x: torch.Tensor, frequencies: int) -> torch.Tensor:
    """NeRF's gamma(x) = (sin(2^k pi x), cos(2^k pi x)) for k < `frequencies`, per coordinate.

    (..., D) -> (..., 2 * frequencies * D), ordered [sin k=0 (all D), cos k=0, sin k=1, ...].
    The raw x is not included: QGFS concatenates it (and the colour) itself.
    """
    if frequencies < 0:
        raise ValueError(f"frequencies must be >= 0, got {frequencies}")
    scales = (2.0 ** torch.arange(frequencies, dtype=x.dtype, device=x.device)) * math.pi
    angles = x[..., None, :] * scales[:, None]  # (..., F, D)
    return torch.stack([angles.sin(), angles.cos()], dim=-2).flatten(-3)


def inside_box(points: torch.Tensor, box) -> torch.Tensor:
    """(..., 3) -> (...) bool: inside the axis-aligned box (xmin, ymin, zmin, xmax, ymax, zmax)."""
    b = torch.as_tensor(box, dtype=points.dtype, device=points.device)
    return ((points >= b[:3]) & (points <= b[3:])).all(dim=-1)
