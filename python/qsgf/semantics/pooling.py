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

`pooled_regions` computes it once per set of masks that covers some pixel (a region) and
returns a region index per pixel; `hierarchical_feature_map` expands that to (H, W, D).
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


def pooled_regions(
    masks: torch.Tensor, embeddings: torch.Tensor, levels: torch.Tensor, mode: str = "clip+mask+part"
) -> tuple[torch.Tensor, torch.Tensor]:
    """The MAP features of an image in compact form: pixels covered by the same set of selected
    masks share one feature, so each such set is a region, pooled once.

    Args:
        masks: (M, H, W) bool, one mask per region.
        embeddings: (M, D) embedding of each masked region (need not be normalised).
        levels: (M,) int, the `Level` of each mask.
        mode: one of MODES.

    Returns:
        index (H, W) long, the region of every pixel; 0 for pixels no selected mask covers;
        features (R + 1, D) float, row 0 zeros, row r the unit-norm mean of the normalised
        embeddings of region r's masks.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
    if masks.dim() != 3 or masks.dtype != torch.bool:
        raise ValueError(f"masks must be a (M, H, W) bool tensor, got {tuple(masks.shape)} {masks.dtype}")
    m, h, w = masks.shape
    if embeddings.dim() != 2 or embeddings.shape[0] != m:
        raise ValueError(f"embeddings must have shape (M, D) with M = {m}, got {tuple(embeddings.shape)}")
    if levels.shape != (m,):
        raise ValueError(f"levels must have shape ({m},), got {tuple(levels.shape)}")
    if not torch.isfinite(embeddings).all():
        raise ValueError("embeddings has non-finite values")
    wanted = {int(x) for x in MODES[mode]}
    selected = torch.tensor([int(l) in wanted for l in levels.tolist()], dtype=torch.bool)
    unit = torch.nn.functional.normalize(embeddings.float(), dim=-1)[selected]  # (S, D)
    membership = masks[selected].reshape(-1, h * w).T  # (H*W, S): the masks covering each pixel
    if membership.shape[1] == 0:
        return torch.zeros(h, w, dtype=torch.long), torch.zeros(1, embeddings.shape[1])
    sets, inverse = torch.unique(membership, dim=0, return_inverse=True)  # (K, S), (H*W,)
    counts = sets.sum(1, keepdim=True)  # masks per set
    mean = (sets.float() @ unit) / counts.clamp_min(1)
    pooled = torch.nn.functional.normalize(mean, dim=-1) * (counts > 0)
    # Row 0 is "no mask"; the empty set (if present) maps there, the others follow in order.
    covered = counts[:, 0] > 0
    row = torch.cumsum(covered.long(), 0) * covered
    features = torch.cat([torch.zeros(1, unit.shape[1]), pooled[covered]])
    return row[inverse].reshape(h, w), features


def hierarchical_feature_map(
    masks: torch.Tensor, embeddings: torch.Tensor, levels: torch.Tensor, mode: str = "clip+mask+part"
) -> tuple[torch.Tensor, torch.Tensor]:
    """Per-pixel semantic features from per-mask embeddings (the dense form of `pooled_regions`).

    Args: as `pooled_regions`.

    Returns:
        features (H, W, D) float, unit vectors where valid, zeros elsewhere;
        valid (H, W) bool, pixels covered by at least one selected mask.
    """
    index, features = pooled_regions(masks, embeddings, levels, mode)
    return features[index], index > 0
