"""`qsgf dataset info`: what a dataset holds, and a PNG contact sheet of its views."""

from __future__ import annotations

from pathlib import Path

import numpy as np
import torch

from qsgf.data.dataset import MultiViewDataset
from qsgf.viz import depth_to_gray, save_grid


def segmentation_colours(seg: np.ndarray) -> np.ndarray:
    """Distinct, stable colours per id (0, background, black)."""
    ids = seg.astype(np.uint64)
    h = (ids * np.uint64(2654435761)) & np.uint64(0xFFFFFF)
    rgb = np.stack([(h >> np.uint64(s)) & np.uint64(255) for s in (16, 8, 0)], -1).astype(np.float32) / 255.0
    rgb = 0.25 + 0.75 * rgb
    rgb[seg == 0] = 0.0
    return rgb


def describe(path: str | Path) -> str:
    with MultiViewDataset(path) as ds:
        a = ds.attrs
        ep0 = ds.episode(0)
        table = ds.segmentation_table
        objects = sorted({o for o, _ in table.values()} - {"background"})
        lines = [
            f"{path}: {a.get('env_id')} ({a.get('policy')} policy, seed {a.get('seed')})",
            f"  {len(ds)} episodes, {ds.steps()} steps; {len(a['cameras'])} cameras {a['cameras']} at {a['width']}x{a['height']}",
            "  per step: " + ", ".join(f"{k} {tuple(v.shape[1:])} {v.dtype}" for k, v in ep0.items()),
            f"  segmentation: {len(table) - 1} ids over {len(objects)} objects: {', '.join(objects)}",
            f"  versions: {a.get('versions')}",
        ]
        return "\n".join(lines)


def contact_sheet(path: str | Path, out: str | Path, episode: int = 0, frames: int = 3) -> Path | None:
    """Rows: chosen frames x views; columns: RGB, depth, segmentation. None (nothing written)
    for a dataset without cameras (low-dimensional state only)."""
    with MultiViewDataset(path) as ds:
        ep = ds.episode(episode)
    if ep["rgb"].shape[1] == 0:
        return None
    T = len(ep["rgb"])
    rows = []
    for t in sorted({0, T // 2, T - 1})[:frames]:
        for v in range(ep["rgb"].shape[1]):
            depth = torch.from_numpy(ep["depth"][t, v])
            rows.append(
                [
                    ep["rgb"][t, v].astype(np.float32) / 255.0,
                    depth_to_gray(depth, (depth > 0).float()),
                    segmentation_colours(ep["segmentation"][t, v]),
                ]
            )
    return save_grid(rows, out)
