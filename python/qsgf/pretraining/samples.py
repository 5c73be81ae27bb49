"""Pretraining samples (paper, "Implementation details"): every state is seen by a ring of
views; views are grouped by adjacency, the first `inputs` of a group are the encoder's input and
the last is the target rendered by QGFS.

With 12 ring views and 2 inputs this gives the paper's 4 groups of 3 adjacent views. With fixed
`input_views` (e.g. the 2 global cameras an RL agent will see), every other view is a target.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Sequence

import numpy as np
import torch

from qsgf.baselines.nerf import slot_ids
from qsgf.data.dataset import MultiViewDataset
from qsgf.geometry import inside_box, unproject_depth


def view_groups(num_views: int, inputs: int, input_views: Sequence[int] = (), wrist: bool = False) -> list[tuple[int, ...]]:
    """Groups (input..., target) of the indices of a `num_views` ring: `input_views` and every
    other view as the target, or `inputs` adjacent views and the next (the paper's groups of
    three); `wrist`: view `num_views`, the gripper's camera, is an input of every group, after
    the ring's, and never a target."""
    if wrist:
        return [(*group[:-1], num_views, group[-1]) for group in view_groups(num_views, inputs, input_views)]
    if input_views:
        bad = [v for v in input_views if not 0 <= v < num_views]
        if bad or len(set(input_views)) != len(input_views):
            raise ValueError(f"input_views must be distinct indices below {num_views}, got {list(input_views)}")
        targets = [v for v in range(num_views) if v not in input_views]
        if not targets:
            raise ValueError("input_views leaves no view to use as a target")
        return [(*input_views, t) for t in targets]
    if not 1 <= inputs < num_views:
        raise ValueError(f"inputs must be between 1 and {num_views - 1} for {num_views} views, got {inputs}")
    size = inputs + 1
    return [tuple(range(start, start + size)) for start in range(0, num_views - size + 1, size)]


class PretrainSamples(torch.utils.data.Dataset):
    """(episode, step, group) samples of a dataset file and, optionally, its HSE maps file.

    Item: input views rgb (V,H,W,3) float, depth, K, cam2world, segmentation (the simulator's
    ids, read by NeRF-RL's object encoder); target_rgb, target_depth,
    target_K, target_cam2world, target_object (H,W) object labels, with HSE maps
    target_semantics (H,W,3), and with a teacher's feature file (SNeRL) target_teacher (H,W,D). With a
    `workspace` box, target pixels whose surface lies outside it are set to the background
    (0) in target_rgb, target_semantics and target_teacher (target_inside says which are not):
    the representation models the workspace only. Depth or cameras of its episodes holding NaN
    or infinite values are refused when it is made (MultiViewDataset.check_finite).
    Files are opened lazily per process (safe with DataLoader workers).
    """

    def __init__(
        self,
        dataset: str | os.PathLike,
        episodes: Sequence[int],
        inputs: int = 2,
        input_views: Sequence[int] = (),
        semantics: str | os.PathLike | None = None,
        workspace: Sequence[float] = (),
        teacher_file: str | os.PathLike | None = None,
        wrist: bool = False,
    ):
        self.workspace = tuple(workspace)
        self.dataset_path = Path(dataset)
        self.semantics_path = Path(semantics) if semantics else None
        with MultiViewDataset(self.dataset_path) as ds:
            self.episode_names = ds.episode_names
            table = ds.segmentation_table
            # Object label of every segmentation id (0 = background, then objects by name):
            # SNeRL's semantic classes.
            objects = tuple(sorted({o for i, (o, _) in table.items() if i != 0}))
            self.id_to_object = np.asarray(slot_ids(table, objects) if table else (0,), dtype=np.int64)
            first = ds.episode(0)
            self.num_views, self.height, self.width = first["rgb"].shape[1:4]
            lengths = {e: ds.observations(e) for e in episodes}
            ds.check_finite(("depth", "K", "cam2world"), episodes)  # before a run writes anything
        self.groups = view_groups(self.num_views - 1 if wrist else self.num_views, inputs, input_views, wrist)
        if teacher_file:
            from qsgf.baselines.teachers import FeatureFile

            self.teacher = FeatureFile(teacher_file, [self.episode_names[e] for e in episodes], self.num_views)
        else:
            self.teacher = None
        self.index = [(e, t, g) for e in episodes for t in range(lengths[e]) for g in range(len(self.groups))]
        self._files = None

    def __len__(self) -> int:
        return len(self.index)

    def _open(self):
        import h5py

        if self._files is None:
            data = h5py.File(self.dataset_path, "r")
            sem = h5py.File(self.semantics_path, "r") if self.semantics_path else None
            self._files = (data, sem)
        return self._files

    def __getitem__(self, i: int) -> dict[str, torch.Tensor]:
        data, sem = self._open()
        e, t, g = self.index[i]
        name = self.episode_names[e]
        ep = data["episodes"][name]
        views = list(self.groups[g])
        rgb = torch.from_numpy(ep["rgb"][t][views].astype(np.float32) / 255.0)
        depth = torch.from_numpy(ep["depth"][t][views].astype(np.float32))
        K = torch.from_numpy(ep["K"][t][views].astype(np.float32))
        c2w = torch.from_numpy(ep["cam2world"][t][views].astype(np.float64))
        segmentation = ep["segmentation"][t][views]
        seg = segmentation[-1]
        item = {
            "rgb": rgb[:-1],
            "depth": depth[:-1],
            "K": K[:-1],
            "cam2world": c2w[:-1],
            "segmentation": torch.from_numpy(segmentation[:-1].astype(np.int64)),
            "target_rgb": rgb[-1],
            "target_depth": depth[-1],
            "target_K": K[-1],
            "target_cam2world": c2w[-1],
            "target_object": torch.from_numpy(self.id_to_object[np.clip(seg, 0, len(self.id_to_object) - 1)]),
        }
        if self.teacher is not None:
            item["target_teacher"] = self.teacher.maps(name, t, views[-1], self.height, self.width)
        if sem is not None:
            item["target_semantics"] = torch.from_numpy(sem["episodes"][name][t][views[-1]].astype(np.float32))
        if self.workspace:
            points, valid = unproject_depth(depth[-1], K[-1], c2w[-1])
            keep = (valid & inside_box(points, self.workspace))[..., None]
            item["target_object"] = torch.where(keep[..., 0], item["target_object"], torch.zeros_like(item["target_object"]))
            item["target_inside"] = keep[..., 0]
            for key in ("target_rgb", "target_semantics", "target_teacher"):
                if key in item:
                    item[key] = torch.where(keep, item[key], torch.zeros_like(item[key]))
        return item


def split_episodes(count: int, holdout: int) -> tuple[list[int], list[int]]:
    """Train on the first episodes, hold out the last `holdout`, keeping at least one to train
    on; a warning naming data.holdout_episodes when fewer than asked are held out (then no
    held-out metric is what was asked for)."""
    kept = min(max(holdout, 0), count - 1)
    if kept != holdout:
        import warnings

        warnings.warn(
            f"data.holdout_episodes = {holdout}: the dataset has {count} episode(s), so {kept} are held out "
            f"({'no held-out metrics' if kept == 0 else 'fewer than asked'})",
            stacklevel=2,
        )
    return list(range(count - kept)), list(range(count - kept, count))


def input_count(data) -> int:
    """How many views the encoder takes (of a pretraining config's DataSection): len(input_views)
    when fixed, else `inputs`, and the gripper's camera with `wrist`."""
    return (len(data.input_views) if data.input_views else data.inputs) + bool(data.wrist)
