"""The one public renderer: `rasterize`, a torch autograd Function over the Rust core.

Implements the renderer contract of docs/DESIGN.md: EWA splatting (paper eq. 2-3) and
front-to-back alpha blending of C feature channels (paper eq. 4), with alpha and expected
depth. CPU tensors run on the Rust tile rasterizer (qsgf._splat); CUDA tensors go to gsplat
when it is importable, and otherwise are copied to the CPU, rendered by the Rust rasterizer
and copied back (gradients flow back through the copies).
"""

from __future__ import annotations

from functools import lru_cache
from typing import NamedTuple, Sequence

import numpy as np
import torch

import qsgf._splat as _splat


class RenderOutput(NamedTuple):
    """features (B, H, W, C) incl. background, alpha (B, H, W), depth (B, H, W) = sum a_i T_i z_i."""

    features: torch.Tensor
    alpha: torch.Tensor
    depth: torch.Tensor


_GAUSSIAN_ARGS = ("means", "quats", "scales", "opacities", "features")
# The largest image the renderer allocates: width * height per camera, and the output buffers
# (features, alpha, depth) of the whole batch, before any work is done.
MAX_PIXELS = 1 << 26  # 8192 x 8192
MAX_OUTPUT_BYTES = 8 << 30


def _numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().contiguous().numpy()


def _camera_numpy(t: torch.Tensor) -> np.ndarray:
    return t.detach().to(dtype=torch.float64).contiguous().numpy()


class _Rasterize(torch.autograd.Function):
    @staticmethod
    def forward(ctx, means, quats, scales, opacities, features, viewmats, Ks, width, height, near, eps2d, background):
        gaussians = (means, quats, scales, opacities, features)
        out_features, alpha, depth, state = _splat.forward(
            *(_numpy(t) for t in gaussians),
            _camera_numpy(viewmats),
            _camera_numpy(Ks),
            width,
            height,
            near,
            eps2d,
            background,
        )
        ctx.state = state
        ctx.save_for_backward(*gaussians)
        return torch.from_numpy(out_features), torch.from_numpy(alpha), torch.from_numpy(depth)

    @staticmethod
    def backward(ctx, grad_features, grad_alpha, grad_depth):
        gaussians = ctx.saved_tensors
        dtype = gaussians[0].dtype
        # Autograd materialises zeros for outputs the loss did not use.
        grads = _splat.backward(
            ctx.state,
            *(_numpy(t) for t in gaussians),
            *(_numpy(g.to(dtype)) for g in (grad_features, grad_alpha, grad_depth)),
        )
        return (*(torch.from_numpy(g) for g in grads), None, None, None, None, None, None, None)


def _check_tensor(name: str, value) -> torch.Tensor:
    if not isinstance(value, torch.Tensor):
        raise TypeError(f"{name} must be a torch.Tensor, got {type(value).__name__}")
    return value


def _check_values(tensors: dict[str, torch.Tensor]) -> None:
    """What the core checks of CPU inputs (crates/splat-py: check_values), for the others."""
    for name in _GAUSSIAN_ARGS:  # cameras are checked per camera by the core
        if not torch.isfinite(tensors[name]).all():
            raise ValueError(f"{name} holds NaN or infinite values")
    if (tensors["scales"] < 0).any():
        raise ValueError("scales must be >= 0 (standard deviations, already activated)")
    if ((tensors["opacities"] < 0) | (tensors["opacities"] > 1)).any():
        raise ValueError("opacities must lie in [0, 1] (already activated; 0 marks padding)")


def rasterize(
    means: torch.Tensor,
    quats: torch.Tensor,
    scales: torch.Tensor,
    opacities: torch.Tensor,
    features: torch.Tensor,
    viewmats: torch.Tensor,
    Ks: torch.Tensor,
    width: int,
    height: int,
    *,
    near: float = 0.01,
    background: torch.Tensor | Sequence[float] | None = None,
    eps2d: float = 0.3,
) -> RenderOutput:
    """Renders B scenes of N Gaussians, one camera each, differentiably.

    Args:
        means: (B, N, 3) world positions.
        quats: (B, N, 4) rotations (w, x, y, z); need not be normalised (gradients flow
            through the normalisation).
        scales: (B, N, 3) standard deviations along the rotated axes, already activated.
        opacities: (B, N) in [0, 1], already activated; 0 marks padding.
        features: (B, N, C) channels to blend (RGB, semantic features, or both), C >= 1.
        viewmats: (B, 4, 4) world -> camera, OpenCV axes (x right, y down, z forward).
        Ks: (B, 3, 3) intrinsics in pixels, [[fx, 0, cx], [0, fy, cy], [0, 0, 1]].
        width, height: image size in pixels.
        near: Gaussians with camera-space depth below this are skipped.
        background: (C,) blended as (1 - alpha) * background; zeros by default.
        eps2d: added to the diagonal of every screen-space covariance.

    Returns:
        RenderOutput(features (B, H, W, C), alpha (B, H, W), depth (B, H, W)).

    Gradients flow to means, quats, scales, opacities and features, in the inputs' dtype
    (float32 or float64; the five must agree). Cameras and background are not differentiated.
    """
    tensors = {name: _check_tensor(name, value) for name, value in zip(_GAUSSIAN_ARGS, (means, quats, scales, opacities, features))}
    tensors["viewmats"] = _check_tensor("viewmats", viewmats)
    tensors["Ks"] = _check_tensor("Ks", Ks)
    dtype = means.dtype
    if dtype not in (torch.float32, torch.float64):
        raise TypeError(f"means must be float32 or float64, got {dtype}")
    for name in _GAUSSIAN_ARGS[1:]:
        if tensors[name].dtype != dtype:
            raise TypeError(f"{name} must have the dtype of means ({dtype}), got {tensors[name].dtype}")
    for name in ("viewmats", "Ks"):
        if not tensors[name].is_floating_point():
            raise TypeError(f"{name} must be a floating-point tensor, got {tensors[name].dtype}")
    devices = {name: t.device for name, t in tensors.items()}
    if len(set(devices.values())) > 1:
        raise ValueError(f"all tensors must be on one device, got {devices}")
    for name, value in (("width", width), ("height", height)):
        if isinstance(value, bool) or not isinstance(value, int) or value < 1:
            raise ValueError(f"{name} must be a positive int, got {value!r}")
    if width * height > MAX_PIXELS:
        raise ValueError(f"width x height = {width} x {height} exceeds the renderer's limit of {MAX_PIXELS} pixels per image (8192 x 8192)")
    batch, channels = (features.shape[0], features.shape[-1]) if features.dim() == 3 else (1, 1)  # shapes: checked by the core
    out_bytes = batch * width * height * (channels + 2) * features.element_size()
    if out_bytes > MAX_OUTPUT_BYTES:
        raise ValueError(
            f"width, height: {batch} images of {width} x {height} x {channels + 2} channels need {out_bytes / 2**30:.1f} GiB, "
            f"over the renderer's limit of {MAX_OUTPUT_BYTES >> 30} GiB; render fewer or smaller images per call"
        )
    if means.device.type != "cpu":  # on the CPU the core checks the values as it borrows them
        _check_values(tensors)
    if background is not None:
        background = np.ascontiguousarray(
            background.detach().cpu().to(torch.float64).numpy()
            if isinstance(background, torch.Tensor)
            else np.asarray(background, dtype=np.float64)
        )
    if means.device.type == "cuda":
        if _gsplat() is not None:
            return _rasterize_gsplat(means, quats, scales, opacities, features, viewmats, Ks, width, height, near, background, eps2d)
        return _rasterize_through_cpu(means, quats, scales, opacities, features, viewmats, Ks, width, height, near, background, eps2d)
    if means.device.type != "cpu":
        raise ValueError(f"means is on {means.device}; qsgf renders on CPU (and on CUDA through gsplat, or a copy to the CPU)")
    return RenderOutput(
        *_Rasterize.apply(means, quats, scales, opacities, features, viewmats, Ks, width, height, float(near), float(eps2d), background)
    )


@lru_cache(maxsize=1)
def _gsplat():
    """The gsplat module, or None where it is not importable (looked up once per process)."""
    try:
        import gsplat
    except ImportError:
        return None
    return gsplat


def _rasterize_through_cpu(means, quats, scales, opacities, features, viewmats, Ks, width, height, near, background, eps2d) -> RenderOutput:
    """The CPU renderer for tensors on another device (CUDA without gsplat): the inputs are
    copied to the CPU, rendered by the Rust rasterizer, and the outputs copied back to the
    inputs' device. The copies are autograd ops, so gradients reach the original tensors, on
    their device. Results are the CPU renderer's exactly; each call pays two transfers."""
    device = means.device
    host = [t.to("cpu") for t in (means, quats, scales, opacities, features, viewmats, Ks)]
    out = _Rasterize.apply(*host, width, height, float(near), float(eps2d), background)
    return RenderOutput(*(t.to(device) for t in out))


def _rasterize_gsplat(means, quats, scales, opacities, features, viewmats, Ks, width, height, near, background, eps2d) -> RenderOutput:
    """CUDA path through gsplat.rasterization (one camera per scene).

    Where gsplat differs from this package's contract: it clamps the projection Jacobian to
    1.3x the field of view, culls with its own radius (not the exact 1/255 ellipse), drops
    Gaussians beyond its far plane (1e10) and accumulates gradients with atomics, so results
    agree with the CPU renderer to float32 tolerance away from those edge cases and gradients
    are not bit-reproducible. Its kernels are float32 only. This path is not exercised by the
    test suite, which runs on CPU machines.
    """
    gsplat = _gsplat()
    bg = None
    if background is not None:
        bg = torch.as_tensor(background, dtype=features.dtype, device=means.device).expand(means.shape[0], 1, -1)
    renders, alphas, _ = gsplat.rasterization(
        means,
        quats,
        scales,
        opacities,
        features,
        viewmats[:, None].to(means.dtype),
        Ks[:, None].to(means.dtype),
        width,
        height,
        near_plane=near,
        eps2d=eps2d,
        backgrounds=bg,
        render_mode="RGB+D",
    )
    # renders (B, 1, H, W, C + 1): the features then accumulated depth sum a_i T_i z_i.
    return RenderOutput(renders[:, 0, ..., :-1], alphas[:, 0, ..., 0], renders[:, 0, ..., -1])
