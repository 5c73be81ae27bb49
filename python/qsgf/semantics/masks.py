"""Mask sources of HSE: for one image, the hierarchy of masks (scene / object / part) that the
paper's MAP equation pools over.

A `MaskSource` turns a view (its RGB image and, where the simulator gave one, its segmentation)
into a `MaskHierarchy`: masks, the `Level` of each, the mask each one lies in, and - for
sources that know them - the region names. Two sources:

  "sim"  `SimulatorMasks` (here): the simulator's segmentation ids and their id -> (object,
         part) table. Exact and free; parts nest in their objects by construction.
  "sam"  `qsgf.semantics.sam.SamMasks`: Segment Anything's automatic masks, organised into
         objects and parts by containment (the paper's masks; needs a SAM checkpoint).
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Protocol

import numpy as np

from qsgf.semantics.checkpoints import ModelOptions
from qsgf.semantics.pooling import Level

MASK_SOURCES = ("sim", "sam")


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


class SimulatorMasks:
    """Masks from the simulator's segmentation and its id -> (object, part) table.

    Id 0 is background and in no mask. SCENE: every other pixel, named "a scene with " and
    the table's objects; OBJECT: the pixels of one object name; PART: the pixels of one
    (object, part) pair, named by the part, parent its object. Ids missing from the table are
    treated as background. Only masks with pixels in the view are returned.
    """

    name = "sim"

    def __init__(self, table: dict[int, tuple[str, str]]):
        self.table = {int(i): (str(o), str(p)) for i, (o, p) in table.items() if int(i) != 0}
        self.scene_name = "a scene with " + ", ".join(sorted({o for o, _ in self.table.values()}))

    def hierarchy(self, rgb: np.ndarray | None, segmentation: np.ndarray | None) -> MaskHierarchy:
        if segmentation is None:
            raise ValueError("simulator masks need the view's segmentation")
        present = [i for i in np.unique(segmentation).tolist() if i in self.table]
        masks, levels, parents, names = [], [], [], []
        if present:
            masks.append(np.isin(segmentation, present))
            levels.append(Level.SCENE)
            parents.append(-1)
            names.append(self.scene_name)
        objects = sorted({self.table[i][0] for i in present})
        object_index = {}
        for obj in objects:
            object_index[obj] = len(masks)
            masks.append(np.isin(segmentation, [i for i in present if self.table[i][0] == obj]))
            levels.append(Level.OBJECT)
            parents.append(0)
            names.append(obj)
        for obj, part in sorted({self.table[i] for i in present}):
            masks.append(np.isin(segmentation, [i for i in present if self.table[i] == (obj, part)]))
            levels.append(Level.PART)
            parents.append(object_index[obj])
            names.append(part)
        shape = (0, *segmentation.shape)
        return MaskHierarchy(np.stack(masks) if masks else np.zeros(shape, dtype=bool), np.array(levels, dtype=np.int64),
                             np.array(parents, dtype=np.int64), names)


def make_mask_source(name: str, table: dict[int, tuple[str, str]], options: ModelOptions | None = None) -> MaskSource:
    """The mask source called `name` (one of MASK_SOURCES)."""
    options = options or ModelOptions()
    if name == "sim":
        return SimulatorMasks(table)
    if name == "sam":
        from qsgf.semantics.sam import SamMasks

        return SamMasks.from_options(options)
    raise ValueError(f"masks must be one of {list(MASK_SOURCES)}, got {name!r}")
