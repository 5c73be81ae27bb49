"""Masked crops: the image an embedder sees for one mask, the input of the paper's masked CLIP
MC(I|M).

As LangSplat does for CLIP: pixels outside the mask are set to black, the mask's bounding box
is cut out, padded with black to a square (the crop centred) and resized to the model's input
size. A SCENE-level mask is embedded as the whole image, unmasked and padded to a square (the
paper's "clip" setting: one CLIP embedding of the image for all its pixels).
"""

from __future__ import annotations

import numpy as np
import torch
import torch.nn.functional as F

from qsgf.semantics.hierarchy import MaskHierarchy
from qsgf.semantics.pooling import Level


def _square(image: torch.Tensor) -> torch.Tensor:
    """(3, h, w) -> (3, s, s), s = max(h, w), the image centred on black."""
    _, h, w = image.shape
    s = max(h, w)
    top, left = (s - h) // 2, (s - w) // 2
    return F.pad(image, (left, s - w - left, top, s - h - top))


def masked_crops(rgb: np.ndarray, hierarchy: MaskHierarchy, size: int) -> torch.Tensor:
    """rgb (H, W, 3) uint8 -> (M, 3, size, size) float32 in [0, 1], one crop per mask."""
    if rgb.ndim != 3 or rgb.shape[2] != 3 or rgb.dtype != np.uint8:
        raise ValueError(f"rgb must be a (H, W, 3) uint8 image, got {rgb.shape} {rgb.dtype}")
    if len(hierarchy) and hierarchy.masks.shape[1:] != rgb.shape[:2]:
        raise ValueError(f"masks are {hierarchy.masks.shape[1:]} but the image is {rgb.shape[:2]}")
    image = torch.from_numpy(rgb).permute(2, 0, 1).float() / 255.0
    crops = []
    for mask, level in zip(hierarchy.masks, hierarchy.levels):
        if level == Level.SCENE:
            crop = image
        else:
            rows, cols = np.nonzero(mask)
            top, bottom, left, right = rows.min(), rows.max() + 1, cols.min(), cols.max() + 1
            keep = torch.from_numpy(mask[top:bottom, left:right])
            crop = image[:, top:bottom, left:right] * keep
        crops.append(F.interpolate(_square(crop)[None], size=(size, size), mode="bicubic", align_corners=False, antialias=True)[0])
    if not crops:
        return torch.zeros(0, 3, size, size)
    return torch.stack(crops).clamp_(0.0, 1.0)
