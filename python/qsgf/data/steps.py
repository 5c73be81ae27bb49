"""A dataset file as a `torch.utils.data.Dataset` of its steps, for a user's own DataLoader.

Item i is one step (episode e, time t < T_e) of `qsgf.data.dataset.MultiViewDataset`'s layout,
the item `MultiViewDataset[e, t]` reads (`locate(i)` gives (e, t)):
that step's observation arrays (rgb, depth, K, cam2world, segmentation, proprio, and object
where the file has it), its action, reward and success, and the observation after it under
"next_" keys when `next_observation` is on. Items are numpy arrays, so that the default
collate stacks them into tensors; the file is opened on first use in each process, so that a
DataLoader's workers (forked or spawned) each read through their own handle.

    loader = DataLoader(StepDataset("lift.h5", keys=("rgb", "proprio")), batch_size=32, shuffle=True, num_workers=2)
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
from torch.utils.data import Dataset

from qsgf.data.dataset import OBSERVATION_KEYS, MultiViewDataset, step_item


class StepDataset(Dataset):
    """The steps of the dataset at `path` (module docstring); `keys` picks observation arrays
    (default: all the file has)."""

    def __init__(self, path: str | os.PathLike, keys: Sequence[str] | None = None, next_observation: bool = False):
        if isinstance(keys, str):
            raise TypeError(f"keys: a list of array names, e.g. ({keys!r},), not the string {keys!r}")
        self.path = Path(path)
        with MultiViewDataset(self.path) as ds:
            lengths = [ds.observations(i) - 1 for i in range(len(ds))]
            available = [k for k in (*OBSERVATION_KEYS, "object") if k in ds.group(0)]
        unknown = sorted(set(keys or ()) - set(available))
        if unknown:
            raise ValueError(f"keys: {unknown} are not arrays of {self.path} (it has {available})")
        self.keys = list(keys) if keys else available
        self.next_observation = next_observation
        self.starts = np.concatenate([[0], np.cumsum(lengths)]).astype(np.int64)
        self._dataset: MultiViewDataset | None = None
        self._pid = -1

    def __len__(self) -> int:
        return int(self.starts[-1])

    def locate(self, index: int) -> tuple[int, int]:
        """(episode, time) of item `index`."""
        if not -len(self) <= index < len(self):
            raise IndexError(f"index {index} is out of range for {len(self)} steps")
        index %= len(self)
        episode = int(np.searchsorted(self.starts, index, side="right")) - 1
        return episode, index - int(self.starts[episode])

    def __getitem__(self, index: int) -> dict[str, np.ndarray]:
        episode, t = self.locate(index)
        return step_item(self._file_of_this_process().group(episode), t, self.keys, self.next_observation)

    def _file_of_this_process(self) -> MultiViewDataset:
        if self._dataset is None or self._pid != os.getpid():
            self._dataset, self._pid = MultiViewDataset(self.path), os.getpid()  # a forked handle is the parent's: reopen
        return self._dataset

    def __getstate__(self) -> dict:  # spawned DataLoader workers open their own handle
        return {**self.__dict__, "_dataset": None, "_pid": -1}
