"""Pictures a person would rather look at than read: image grids, depth and feature maps
as PNG."""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch
from PIL import Image

from qsgf.atomic import atomic_path


def to_uint8(image: torch.Tensor | np.ndarray) -> np.ndarray:
    """(H, W) or (H, W, 3) floats in [0, 1] -> uint8 (H, W, 3)."""
    a = image.detach().cpu().numpy() if isinstance(image, torch.Tensor) else np.asarray(image)
    if a.ndim == 2:
        a = np.repeat(a[..., None], 3, axis=-1)
    return (np.clip(a, 0.0, 1.0) * 255.0 + 0.5).astype(np.uint8)


def depth_to_gray(depth: torch.Tensor, alpha: torch.Tensor | None = None) -> torch.Tensor:
    """Expected depth -> [0, 1], near bright; normalised by alpha where given, empty pixels 0."""
    d = depth / alpha.clamp_min(1e-6) if alpha is not None else depth
    valid = (alpha > 0.5) if alpha is not None else (d > 0)
    if not bool(valid.any()):
        return torch.zeros_like(d)
    lo, hi = d[valid].min(), d[valid].max()
    g = 1.0 - (d - lo) / (hi - lo).clamp_min(1e-6)
    return torch.where(valid, 0.15 + 0.85 * g, torch.zeros_like(g))


def features_to_rgb(features: torch.Tensor) -> torch.Tensor:
    """(H, W, D) features -> (H, W, 3) colours: the first three channels, each min-max scaled."""
    f = features[..., :3]
    if f.shape[-1] < 3:
        f = torch.cat([f, f.new_zeros(*f.shape[:-1], 3 - f.shape[-1])], dim=-1)
    lo = f.reshape(-1, 3).min(0).values
    hi = f.reshape(-1, 3).max(0).values
    return (f - lo) / (hi - lo).clamp_min(1e-6)


def codes_to_rgb(codes: torch.Tensor) -> torch.Tensor:
    """(H, W, 3) HSE codes in [-1, 1] (the autoencoder's tanh range) -> colours (c + 1) / 2,
    the same mapping for every image, so that one colour means one code everywhere."""
    return ((codes[..., :3] + 1) / 2).clamp(0, 1)


def save_grid(rows: Sequence[Sequence[torch.Tensor | np.ndarray]], path: str | os.PathLike, pad: int = 2) -> Path:
    """Saves a grid of equally sized images (rows of columns) as one PNG, atomically."""
    return save_image(grid_image(rows, pad), path)


def grid_image(rows: Sequence[Sequence[torch.Tensor | np.ndarray]], pad: int = 2) -> np.ndarray:
    """(H, W, 3) uint8: equally sized images (rows of columns) on a white canvas, `pad` apart."""
    tiles = [[to_uint8(img) for img in row] for row in rows]
    h, w = tiles[0][0].shape[:2]
    cols = max(len(r) for r in tiles)
    canvas = np.full((len(tiles) * (h + pad) + pad, cols * (w + pad) + pad, 3), 255, dtype=np.uint8)
    for i, row in enumerate(tiles):
        for j, img in enumerate(row):
            if img.shape[:2] != (h, w):
                raise ValueError(f"save_grid: image ({i}, {j}) is {img.shape[:2]}, expected {(h, w)}")
            y, x = pad + i * (h + pad), pad + j * (w + pad)
            canvas[y : y + h, x : x + w] = img
    return canvas


def save_gif(frames: Sequence[np.ndarray], path: str | os.PathLike, fps: int = 20) -> Path:
    """Saves (H, W, 3) uint8 frames as a looping GIF at `fps`, atomically."""
    images = [Image.fromarray(np.asarray(f, np.uint8)) for f in frames]
    if not images:
        raise ValueError(f"{path}: no frames to save")
    with atomic_path(path, ".gif") as tmp:
        images[0].save(tmp, format="GIF", save_all=True, append_images=images[1:], duration=round(1000 / fps), loop=0)
    return Path(path)


def save_image(canvas: np.ndarray, path: str | os.PathLike) -> Path:
    """Saves an (H, W, 3) uint8 image as a PNG marked as qsgf's, atomically."""
    from PIL.PngImagePlugin import PngInfo

    from qsgf.atomic import WRITER

    info = PngInfo()
    info.add_text("Software", WRITER)  # how a sibling output is known to be ours (qsgf.atomic.check_sibling)
    with atomic_path(path) as tmp:
        Image.fromarray(canvas).save(tmp, format="PNG", pnginfo=info)
    return path
