"""Masked average pooling over a mask hierarchy: the paper's MAP equation.

`MAP(M, I) = sum_i M(i) * MC(I|M) / ||MC(I|M)|| / sum_i M(i)` is the L2-normalised
embedding of the masked image, assigned to every pixel of the mask. A pixel inside several
masks (the whole cabinet and its handle) gets the average of their normalised embeddings;
the average is then L2-normalised again, so every covered pixel carries a unit vector.

Levels are SCENE (the whole image), OBJECT and PART. The paper's ablation modes choose which
levels enter the average:
  "clip"            - SCENE only: one embedding for every pixel;
  "clip+mask"       - OBJECT masks: pixels of one object share its embedding;
  "clip+mask+part"  - OBJECT and PART masks (HSE proper).
Pixels that no selected mask covers get the zero vector and `valid = False`.
"""

from __future__ import annotations

from enum import IntEnum

import torch


class Level(IntEnum):
    SCENE = 0
    OBJECT = 1
    PART = 2


MODES: dict[str, frozenset[Level]] = {
    "clip": frozenset({Level.SCENE}),
    "clip+mask": frozenset({Level.OBJECT}),
    "clip+mask+part": frozenset({Level.OBJECT, Level.PART}),
}


def hierarchical_feature_map(
    masks: torch.Tensor, embeddings: torch.Tensor, levels: torch.Tensor, mode: str = "clip+mask+part"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel semantic features from per-mask embeddings.

    Args:
        masks: (M, H, W) bool, one mask per region.
        embeddings: (M, D) embedding of each masked region (need not be normalised).
        levels: (M,) int, the `Level` of each mask.
        mode: one of MODES.

    Returns:
        features (H, W, D) float, unit vectors where valid, zeros elsewhere;
        valid (H, W) bool, pixels covered by at least one selected mask.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
    if masks.dim() != 3 or masks.dtype != torch.bool:
        raise ValueError(f"masks must be a (M, H, W) bool tensor, got {tuple(masks.shape)} {masks.dtype}")
    m = masks.shape[0]
    if embeddings.dim() != 2 or embeddings.shape[0] != m:
        raise ValueError(f"embeddings must have shape (M, D) with M = {m}, got {tuple(embeddings.shape)}")
    if levels.shape != (m,):
        raise ValueError(f"levels must have shape ({m},), got {tuple(levels.shape)}")
    if not torch.isfinite(embeddings).all():
        raise ValueError("embeddings has non-finite values")
    selected = torch.tensor([int(l) in {int(x) for x in MODES[mode]} for l in levels.tolist()], dtype=torch.bool)
    unit = torch.nn.functional.normalize(embeddings.float(), dim=-1)
    sel_masks = masks[selected].float()  # (S, H, W)
    summed = torch.einsum("shw,sd->hwd", sel_masks, unit[selected])
    count = sel_masks.sum(0)  # (H, W)
    valid = count > 0
    mean = summed / count.clamp_min(1)[..., None]
    features = torch.nn.functional.normalize(mean, dim=-1) * valid[..., None]
    return features, valid
