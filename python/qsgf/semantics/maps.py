"""HSE maps for a dataset with simulator masks (`qsgf semantics`): the paper's MAP over the
scene / object / part hierarchy, compressed to 3 dimensions by the autoencoder.

With simulator masks every pixel's masks follow from its segmentation id (its object and its
part), so the pooled feature of each id is computed once - by `hierarchical_feature_map` on
an image with one pixel per id - and every view's map is a lookup. The autoencoder is trained
on the features of the dataset's pixels (ids drawn with their pixel frequencies), and the
3-d code of each id is written per pixel.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from qsgf.atomic import atomic_path
from qsgf.data.dataset import MultiViewDataset
from qsgf.semantics.autoencoder import AutoencoderConfig, TrainConfig, save_autoencoder, train_autoencoder
from qsgf.semantics.pooling import MODES, Level, hierarchical_feature_map


def id_features(table: dict[int, tuple[str, str]], embed_names, mode: str) -> np.ndarray:
    """(max id + 1, D) pooled, unit-norm feature per segmentation id; zeros for background and
    for ids no selected mask covers."""
    ids = sorted(i for i in table if i != 0)
    objects = sorted({table[i][0] for i in ids})
    parts = sorted({table[i][1] for i in ids})
    scene = "a scene with " + ", ".join(objects)
    names = [scene, *objects, *parts]
    emb = torch.from_numpy(embed_names(names))
    n = len(ids)
    masks, levels, rows = [torch.ones(1, n, dtype=torch.bool)], [Level.SCENE], [0]
    for j, obj in enumerate(objects):
        masks.append(torch.tensor([[table[i][0] == obj for i in ids]]))
        levels.append(Level.OBJECT)
        rows.append(1 + j)
    for j, part in enumerate(parts):
        masks.append(torch.tensor([[table[i][1] == part for i in ids]]))
        levels.append(Level.PART)
        rows.append(1 + len(objects) + j)
    feats, _ = hierarchical_feature_map(torch.stack(masks), emb[rows], torch.tensor(levels), mode)
    out = np.zeros((max(table) + 1, emb.shape[1]), dtype=np.float32)
    out[ids] = feats[0].numpy()
    return out


def compute_maps(dataset: str | os.PathLike, embedder: str = "text", mode: str = "clip+mask+part", out: str | os.PathLike | None = None,
                 train: TrainConfig | None = None, samples: int = 20_000, overwrite: bool = False, progress: bool = True) -> dict:
    from qsgf.semantics.embedders import make_embedder

    if mode not in MODES:
        raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
    dataset = Path(dataset)
    out = Path(out) if out else dataset.with_name(f"{dataset.stem}.semantics-{embedder}-{mode.replace('+', '_')}.h5")
    settings = {"dataset": dataset.name, "embedder": embedder, "mode": mode}
    if out.exists() and not overwrite:
        import h5py

        with h5py.File(out, "r") as f:
            if json.loads(f.attrs.get("settings", "{}")) == settings:
                return {"path": str(out), "cached": True}
        raise FileExistsError(f"{out} exists with other settings; pass --overwrite")
    t0 = time.perf_counter()
    with MultiViewDataset(dataset) as ds:
        table = ds.segmentation_table
        if len(table) <= 1:
            raise ValueError(f"{dataset} has no segmentation ids: simulator masks need a segmented dataset")
        features = id_features(table, make_embedder(embedder).embed_names, mode)
        counts = np.zeros(len(features), dtype=np.int64)
        for i in range(len(ds)):
            counts += np.bincount(ds.episode(i)["segmentation"].ravel(), minlength=len(features))[: len(features)]
        covered = counts * (np.linalg.norm(features, axis=1) > 0)
        if covered.sum() == 0:
            raise ValueError(f"no pixel of {dataset} lies in a mask selected by mode {mode!r}")
        rng = np.random.default_rng(0)
        draws = rng.choice(len(features), size=samples, p=covered / covered.sum())
        model, history = train_autoencoder(
            torch.from_numpy(features[draws]), AutoencoderConfig(dim=features.shape[1]), train or TrainConfig(), progress=progress
        )
        with torch.no_grad():
            codes = model.encode(torch.from_numpy(features)).numpy()
        codes[np.linalg.norm(features, axis=1) == 0] = 0.0
        import h5py

        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            f.attrs["settings"] = json.dumps(settings)
            f.attrs["latent"] = codes.shape[1]
            f.create_dataset("id_codes", data=codes)
            f.create_dataset("id_features", data=features)
            for i, name in enumerate(ds.episode_names):
                seg = ds.episode(i)["segmentation"]
                f.create_dataset(f"episodes/{name}", data=codes[seg].astype(np.float16), compression="lzf", chunks=True)
    ae_path = save_autoencoder(model, out.with_suffix(".autoencoder.pt"))
    return {"path": str(out), "cached": False, "autoencoder": str(ae_path), "loss_first": history[0], "loss_last": history[-1],
            "ids": int((counts > 0).sum()), "seconds": time.perf_counter() - t0}
