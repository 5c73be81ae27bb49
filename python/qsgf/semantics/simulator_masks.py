"""The "sim" mask source: the simulator's segmentation and its id -> (object, part) table.
Exact and free; parts nest in their objects by construction."""

from __future__ import annotations

import numpy as np

from qsgf.semantics.hierarchy import MaskHierarchy
from qsgf.semantics.pooling import Level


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
        return MaskHierarchy(
            np.stack(masks) if masks else np.zeros(shape, dtype=bool),
            np.array(levels, dtype=np.int64),
            np.array(parents, dtype=np.int64),
            names,
        )
