"""QGFS losses (paper eqs. "Gaussian loss" and "feature loss") and SSIM (Wang et al. 2004).

    L_gs   = lambda * L1(I, R) + (1 - lambda) * (1 - SSIM(I, R))
    L_feat = eta * L1(F, R_f) + (1 - eta) * (1 - cos(F, R_f))
    L      = beta1 * L_gs + beta2 * L_feat, without L_feat during the warm-up iterations.

The paper writes "+ (1 - lambda) SSIM"; a loss must fall as similarity rises, so 1 - SSIM is
used, as in 3DGS. L1 is the mean absolute difference over pixels and channels. The cosine term
is averaged over the pixels whose target feature is non-zero (background pixels have no
semantic code, and a cosine with a zero vector is undefined).
"""

from __future__ import annotations

import math
from dataclasses import dataclass
from typing import Annotated

import torch
import torch.nn.functional as F

from qsgf.config import MAX_STEPS, Range

MAX_WEIGHT = 1000.0  # the largest loss weight (LossWeights)


def _gaussian_window(size: int, sigma: float, dtype: torch.dtype) -> torch.Tensor:
    x = torch.arange(size, dtype=dtype) - (size - 1) / 2
    g = torch.exp(-(x**2) / (2 * sigma**2))
    return g / g.sum()


def ssim(a: torch.Tensor, b: torch.Tensor, window: int = 11, sigma: float = 1.5, data_range: float = 1.0) -> torch.Tensor:
    """Mean SSIM of images (B, H, W, C) in [0, data_range]: Gaussian window 11 / sigma 1.5,
    K1 0.01, K2 0.03, statistics over the window's valid positions only (no padding)."""
    if a.shape != b.shape or a.ndim != 4:
        raise ValueError(f"ssim: images must both be (B, H, W, C), got {tuple(a.shape)} and {tuple(b.shape)}")
    C = a.shape[-1]
    x, y = a.permute(0, 3, 1, 2), b.permute(0, 3, 1, 2)
    g = _gaussian_window(window, sigma, a.dtype).to(a.device)
    kernel_h = g.view(1, 1, 1, window).expand(C, 1, 1, window)
    kernel_v = g.view(1, 1, window, 1).expand(C, 1, window, 1)

    def blur(t: torch.Tensor) -> torch.Tensor:
        return F.conv2d(F.conv2d(t, kernel_h, groups=C), kernel_v, groups=C)

    c1, c2 = (0.01 * data_range) ** 2, (0.03 * data_range) ** 2
    mu_x, mu_y = blur(x), blur(y)
    var_x = blur(x * x) - mu_x**2
    var_y = blur(y * y) - mu_y**2
    cov = blur(x * y) - mu_x * mu_y
    s = ((2 * mu_x * mu_y + c1) * (2 * cov + c2)) / ((mu_x**2 + mu_y**2 + c1) * (var_x + var_y + c2))
    return s.mean()


def psnr(a: torch.Tensor, b: torch.Tensor) -> float:
    """Peak signal-to-noise ratio in dB of images in [0, 1]."""
    mse = float(((a - b) ** 2).mean())
    return 10 * math.log10(1.0 / max(mse, 1e-12))


def grayscale(rgb: torch.Tensor) -> torch.Tensor:
    """(..., 3) in [0, 1] -> (...) luma (ITU-R BT.601)."""
    return rgb @ rgb.new_tensor([0.299, 0.587, 0.114])


def downsampled_gray(rgb: torch.Tensor, size: int) -> torch.Tensor:
    """(B, V, H, W, 3) views -> (B, V, size, size): each view in grayscale, area-averaged to a
    square of `size` pixels (the reconstruction target of Finn et al.'s L_rec)."""
    gray = grayscale(rgb)
    B, V, H, W = gray.shape
    return F.adaptive_avg_pool2d(gray.reshape(B * V, 1, H, W), size).reshape(B, V, size, size)


def gs_loss(target: torch.Tensor, rendered: torch.Tensor, lam: float = 0.8) -> torch.Tensor:
    """L_gs of (B, H, W, 3) images."""
    return lam * (target - rendered).abs().mean() + (1 - lam) * (1 - ssim(target, rendered))


def feature_loss(target: torch.Tensor, rendered: torch.Tensor, eta: float = 0.99) -> torch.Tensor:
    """L_feat of (B, H, W, D) feature maps."""
    l1 = (target - rendered).abs().mean()
    has_feature = target.norm(dim=-1) > 0
    if not bool(has_feature.any()):
        return eta * l1
    cos = F.cosine_similarity(target[has_feature], rendered[has_feature], dim=-1, eps=1e-8)
    return eta * l1 + (1 - eta) * (1 - cos.mean())


@dataclass
class LossWeights:
    # Every weight multiplies a loss of order 1 (L1, 1 - SSIM, 1 - cos): up to MAX_WEIGHT, since a
    # weight of 1e300 makes the total infinite at the first step.
    beta1: Annotated[float, Range(ge=0, le=MAX_WEIGHT)] = 0.4
    beta2: Annotated[float, Range(ge=0, le=MAX_WEIGHT)] = 0.6
    eta: Annotated[float, Range(ge=0, le=1)] = 0.99
    lam: Annotated[float, Range(ge=0, le=1)] = 0.8
    warmup_iterations: Annotated[int, Range(ge=0, le=MAX_STEPS)] = 5000
    # A departure from the paper, off by default: splat the Gaussians of another scene of the
    # batch beside each scene's own, decoded with this scene's z (QGFSObjective.forward).
    distractors: bool = False
    # With distractors: the weight of L_away, which asks every foreign Gaussian farther than
    # `distractor_gap` metres from this scene's surfaces to be transparent.
    distractor_weight: Annotated[float, Range(ge=0, le=MAX_WEIGHT)] = (
        0.1  # at 1.0 the quickstart's opacities all collapsed to 0 within 10 steps
    )
    distractor_gap: Annotated[float, Range(gt=0)] = 0.01
    # A departure from the paper, off by default: the weight of L_points, Finn et al.'s
    # reconstruction of every input view (grayscale, `point_target_size` square) by one linear
    # layer from the feature points of z (`model.encoder.keypoints`; QGFSObjective.forward).
    point_reconstruction: Annotated[float, Range(ge=0, le=MAX_WEIGHT)] = 0.0
    point_target_size: Annotated[int, Range(ge=1, le=2048)] = 32  # pixels, at most the largest view (env.size <= 2048)


def away_from(points: torch.Tensor, valid: torch.Tensor, surface: torch.Tensor, surface_valid: torch.Tensor, gap: float) -> torch.Tensor:
    """(B, N) bool: which valid `points` (B, N, 3) lie in no cell of a `gap`-metre grid that
    holds or touches (26-neighbourhood) a valid `surface` point (B, M, 3) of the same sample,
    i.e. farther than `gap` from every surface point (up to the grid: at most 2 * sqrt(3) gap)."""

    def keys(cells: torch.Tensor) -> torch.Tensor:
        c = cells + (1 << 20)  # non-negative for any workspace within 10 km of the origin at 1 cm
        return (c[..., 0] << 42) | (c[..., 1] << 21) | c[..., 2]

    offsets = torch.stack(torch.meshgrid(*[torch.arange(-1, 2, device=points.device)] * 3, indexing="ij"), -1).reshape(27, 3)
    out = torch.zeros(points.shape[:2], dtype=torch.bool, device=points.device)
    for b in range(len(points)):
        near_surface = keys(torch.floor(surface[b][surface_valid[b]] / gap).long()[:, None] + offsets).unique()  # dilated once
        out[b] = valid[b] & ~torch.isin(keys(torch.floor(points[b] / gap).long()), near_surface)
    return out


def total_loss(rgb_target, rgb_rendered, feat_target, feat_rendered, iteration: int, w: LossWeights) -> dict[str, torch.Tensor]:
    """{'total', 'gs', 'feat'}; 'feat' is computed for logging but left out of 'total' while
    iteration < w.warmup_iterations (the paper's warm-up stage)."""
    l_gs = gs_loss(rgb_target, rgb_rendered, w.lam)
    l_feat = feature_loss(feat_target, feat_rendered, w.eta) if feat_target is not None else rgb_rendered.new_zeros(())
    total = w.beta1 * l_gs
    if iteration >= w.warmup_iterations and feat_target is not None:
        total = total + w.beta2 * l_feat
    return {"total": total, "gs": l_gs, "feat": l_feat}
