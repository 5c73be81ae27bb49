"""The hierarchy of masks (scene / object / part) of one image that the paper's MAP equation
pools over, and the `MaskSource` interface that produces it (sources: qsgf.semantics.masks)."""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from qsgf.semantics.pooling import Level


@dataclass
class MaskHierarchy:
    """The masks of one image.

    masks (M, H, W) bool, none empty; levels (M,) int `Level`; parents (M,) int, the index of
    the mask each one lies in (-1 for a scene mask, and for a mask whose parent is not kept);
    names: M region names, or None where the source has no names (SAM).
    """

    masks: np.ndarray
    levels: np.ndarray
    parents: np.ndarray
    names: list[str] | None = None

    def __len__(self) -> int:
        return len(self.masks)

    def select(self, levels: frozenset[Level]) -> MaskHierarchy:
        """The masks of the given levels only, parents re-indexed."""
        keep = np.array([Level(l) in levels for l in self.levels], dtype=bool)
        new_index = np.cumsum(keep) - 1
        parents = np.array([new_index[p] if p >= 0 and keep[p] else -1 for p in self.parents[keep]], dtype=np.int64)
        names = [n for n, k in zip(self.names, keep) if k] if self.names is not None else None
        return MaskHierarchy(self.masks[keep], self.levels[keep], parents, names)


class MaskSource(Protocol):
    name: str

    def hierarchy(self, rgb: np.ndarray | None, segmentation: np.ndarray | None) -> MaskHierarchy:
        """rgb (H, W, 3) uint8 and segmentation (H, W) int of one view -> its masks."""
        ...
