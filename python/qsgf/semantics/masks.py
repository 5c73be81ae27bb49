"""Mask sources of HSE: for one view (its RGB image and, where the simulator gave one, its
segmentation), a `qsgf.semantics.hierarchy.MaskHierarchy` of scene, object and part masks.

  "sim"  `qsgf.semantics.simulator_masks.SimulatorMasks`: the simulator's segmentation ids
         and their id -> (object, part) table.
  "sam"  `qsgf.semantics.sam.SamMasks`: Segment Anything's automatic masks, organised into
         objects and parts by containment (the paper's masks; needs a SAM checkpoint).
"""

from __future__ import annotations

from typing import Callable

from qsgf.semantics.checkpoints import ModelOptions
from qsgf.semantics.hierarchy import MaskSource


def _sim(table: dict[int, tuple[str, str]], options: ModelOptions) -> MaskSource:
    from qsgf.semantics.simulator_masks import SimulatorMasks

    return SimulatorMasks(table)


def _sam(table: dict[int, tuple[str, str]], options: ModelOptions) -> MaskSource:
    from qsgf.semantics.sam import SamMasks

    return SamMasks.from_options(options)


MASK_SOURCES: dict[str, Callable[[dict[int, tuple[str, str]], ModelOptions], MaskSource]] = {"sim": _sim, "sam": _sam}


def make_mask_source(name: str, table: dict[int, tuple[str, str]], options: ModelOptions | None = None) -> MaskSource:
    """The mask source called `name` (a key of MASK_SOURCES) for a dataset whose segmentation
    table is `table`."""
    if name not in MASK_SOURCES:
        raise ValueError(f"masks must be one of {list(MASK_SOURCES)}, got {name!r}")
    return MASK_SOURCES[name](table, options or ModelOptions())
