"""A small multi-view dataset (and its HSE maps file) made by rendering the demo's Gaussian
tabletop with the rasterizer: ground-truth RGB, depth and 3-d semantic codes at ring cameras,
with the objects moved from episode to episode. For pretraining tests without a simulator."""

from __future__ import annotations

import json
from pathlib import Path

import h5py
import numpy as np
import torch

from qsgf import rasterize
from qsgf.data.dataset import DatasetWriter
from qsgf.demo import tabletop
from qsgf.geometry import intrinsics, ring_cameras
from qsgf.provenance import content_id

WORKSPACE = (-0.5, -0.5, -0.05, 0.5, 0.5, 0.4)


def render_state(scene: dict[str, torch.Tensor], views: int, size: int, objects: torch.Tensor | None = None) -> dict[str, np.ndarray]:
    """The views of `scene`; segmentation 1 where it is solid, or with `objects` (a bool per
    Gaussian) 2 where those Gaussians are what is seen, 1 elsewhere."""
    viewmats = ring_cameras(views, radius=0.9, height=0.65, target=(0.0, 0.0, 0.05)).float()
    Ks = intrinsics(size, size, 50.0).float().expand(views, 3, 3)
    flag = torch.zeros(len(scene["means"]), 1) if objects is None else objects.float()[:, None]
    scene = {**scene, "features": torch.cat([scene["features"], flag], dim=1)}  # the flag, rendered as a channel
    batch = {k: v[None].expand(views, *v.shape) for k, v in scene.items()}
    with torch.no_grad():
        out = rasterize(**batch, viewmats=viewmats, Ks=Ks, width=size, height=size)
    solid = out.alpha > 0.5
    depth = torch.where(solid, out.depth / out.alpha.clamp_min(1e-6), torch.zeros_like(out.depth))
    on_object = out.features[..., -1] > 0.5 * out.alpha
    semantics = out.features[..., 3:-1]
    return {
        "rgb": (out.features[..., :3].clamp(0, 1) * 255 + 0.5).to(torch.uint8).numpy(),
        "depth": depth.numpy().astype(np.float32),
        "K": Ks.double().numpy(),
        "cam2world": torch.linalg.inv(viewmats.double()).numpy(),
        "segmentation": (solid.to(torch.int32) * (1 + on_object.to(torch.int32))).numpy(),
        "semantics": torch.where(solid[..., None], semantics, torch.zeros_like(semantics)).numpy(),
    }


def write_tabletop_dataset(
    path: Path, episodes: int = 3, steps: int = 1, views: int = 6, size: int = 32, two_objects: bool = False
) -> tuple[Path, Path]:
    """Writes `path` (format qsgf-multiview-1) and its default HSE maps file beside it. The
    segmentation names one object, "table", or with `two_objects` the table top and the
    "blocks" standing on it (the Gaussians that move between episodes)."""
    table = {"0": ["background", "background"], "1": ["table", "table"]}
    if two_objects:
        table["2"] = ["blocks", "blocks"]
    rng = np.random.default_rng(0)
    base = tabletop(0)
    writer = DatasetWriter(
        path,
        {
            "env_id": "synthetic:Tabletop",
            "seed": 0,
            "cameras": [f"ring{v}" for v in range(views)],
            "width": size,
            "height": size,
            "workspace": list(WORKSPACE),
            "segmentation_table": table,
            "object_layout": [["objects_pos", 3], ["objects_quat", 4]],
        },
    )
    maps = {}
    for e in range(episodes):
        obs, objects = [], []
        for _ in range(steps + 1):
            scene = dict(base)
            moved = base["means"][:, 2] > 1e-3  # everything but the table top
            shift = torch.tensor([*rng.uniform(-0.08, 0.08, 2), 0.0], dtype=torch.float32)
            scene["means"] = torch.where(moved[:, None], base["means"] + shift, base["means"])
            obs.append(render_state(scene, views, size, moved if two_objects else None))
            # The privileged state: the moved objects' centroid and a fixed orientation (x, y, z, w).
            objects.append(np.r_[scene["means"][moved].mean(0).numpy(), 0.0, 0.0, 0.0, 1.0].astype(np.float32))
        arrays = {k: np.stack([o[k] for o in obs]) for k in ("rgb", "depth", "K", "cam2world", "segmentation")}
        arrays["object"] = np.stack(objects)
        arrays["proprio"] = np.zeros((steps + 1, 1), np.float32)
        arrays["actions"] = np.zeros((steps, 1), np.float32)
        arrays["rewards"] = np.zeros(steps, np.float32)
        for k in ("terminated", "truncated", "success"):
            arrays[k] = np.zeros(steps, bool)
        arrays["reset_seed"] = np.int64(e)
        writer.write_episode(e, arrays)
        maps[f"ep_{e:06d}"] = np.stack([o["semantics"] for o in obs]).astype(np.float16)
    writer.finalize(episodes)
    sem_path = path.with_name(f"{path.stem}.semantics-text-clip_mask_part.h5")
    with h5py.File(sem_path, "w") as f:
        f.attrs["settings"] = json.dumps(
            {"dataset": path.name, "dataset_content": content_id(path), "embedder": "text", "mode": "clip+mask+part"}
        )
        for name, m in maps.items():
            f.create_dataset(f"episodes/{name}", data=m)
    return path, sem_path


def tiny_pretraining_runs(root: Path, dataset: Path, methods: tuple[str, ...] = ("qgfs", "gsrl")) -> dict[str, Path]:
    """model.pt of a two-step pretraining run per method on `dataset` (latent 16, small decoder)."""
    from qsgf.pretraining import DataSection, PretrainConfig, TrainSection
    from qsgf.pretraining.train import pretrain

    out = {}
    for method in methods:
        cfg = PretrainConfig(
            method=method,
            data=DataSection(dataset=str(dataset), holdout_episodes=0),
            train=TrainSection(out=str(root / method), batch_size=2, max_steps=2, lr=1e-3, threads=1),
        )
        cfg.model.encoder.latent, cfg.model.encoder.channels = 16, 16
        cfg.model.decoder.frequencies, cfg.model.decoder.hidden, cfg.model.decoder.head_hidden = 3, 16, 8
        pretrain(cfg, progress=False)
        out[method] = root / method / "model.pt"
    return out


def blank_episode(n: int, views: int, height: int, width: int, rgb=None, segmentation=None) -> dict:
    """The arrays of an episode of `n` observations (black images, depth 1, identity cameras,
    no reward) for `DatasetWriter.write_episode`; `rgb` and `segmentation` replace the blanks."""
    return {
        "rgb": np.zeros((n, views, height, width, 3), np.uint8) if rgb is None else rgb,
        "depth": np.ones((n, views, height, width), np.float32),
        "K": np.tile(np.eye(3), (n, views, 1, 1)),
        "cam2world": np.tile(np.eye(4), (n, views, 1, 1)),
        "segmentation": np.zeros((n, views, height, width), np.int32) if segmentation is None else segmentation,
        "proprio": np.zeros((n, 2), np.float32),
        "actions": np.zeros((n - 1, 2), np.float32),
        "rewards": np.zeros(n - 1, np.float32),
        "terminated": np.zeros(n - 1, bool),
        "truncated": np.zeros(n - 1, bool),
        "success": np.zeros(n - 1, bool),
        "reset_seed": np.int64(0),
    }
