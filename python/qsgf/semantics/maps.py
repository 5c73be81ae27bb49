"""HSE maps of a dataset (`qsgf semantics`): the paper's MAP over the scene / object / part
hierarchy of every view, compressed to 3 dimensions by the autoencoder (L_ae).

A map is stored compactly as regions: pixels covered by the same set of masks share one pooled
feature (`pooled_regions`). Two ways to find them:

  per id    simulator masks with an embedder that reads names only (text): every pixel's
            masks follow from its segmentation id (its object and its part), so the pooled
            feature of each id is computed once - by `id_features`, on an image with one
            pixel per id - and the segmentation is the region index of every view;
  per view  any embedder that reads pixels (clip, image), and SAM masks, which carry no ids:
            each view's hierarchy is embedded and pooled on its own, and its regions are
            appended to one table for the dataset (memory: regions x D floats).

The autoencoder is trained on region features drawn with their pixel frequencies; the 3-d code
of every pixel is written per episode, as (T, V, H, W, 3) float16 under episodes/NAME. The
models (embedder, SAM, autoencoder) run on `ModelOptions.device`; pooling stays on the CPU.
"""

from __future__ import annotations

import json
import os
import time
from pathlib import Path

import numpy as np
import torch

from qsgf.atomic import HSE_AUTOENCODER, HSE_MAPS, atomic_path, exclusive, file_kind, load_checkpoint
from qsgf.data.dataset import MultiViewDataset
from qsgf.devices import resolve_device
from qsgf.progress import bar as progress_bar
from qsgf.provenance import content_id
from qsgf.semantics.autoencoder import AutoencoderConfig, TrainConfig, save_autoencoder, train_autoencoder
from qsgf.semantics.checkpoints import ModelOptions
from qsgf.semantics.clip import clip_checkpoint_file
from qsgf.semantics.masks import make_mask_source
from qsgf.semantics.pooling import MODES, pooled_regions
from qsgf.semantics.sam import sam_checkpoint_file
from qsgf.semantics.simulator_masks import SimulatorMasks


def id_features(table: dict[int, tuple[str, str]], embed_names, mode: str) -> np.ndarray:
    """(max id + 1, D) pooled, unit-norm feature per segmentation id from the embeddings of the
    simulator's names; zeros for background and for ids no selected mask covers."""
    ids = sorted(i for i in table if i != 0)
    one_pixel_each = np.array([ids], dtype=np.int64)
    hierarchy = SimulatorMasks(table).hierarchy(None, one_pixel_each).select(MODES[mode])
    index, pooled = pooled_regions(
        torch.from_numpy(hierarchy.masks), torch.from_numpy(embed_names(hierarchy.names)), torch.from_numpy(hierarchy.levels), mode
    )
    out = np.zeros((max(table) + 1, pooled.shape[1]), dtype=np.float32)
    out[ids] = pooled[index[0]].numpy()
    return out


def default_output(dataset: Path, masks: str, embedder: str, mode: str) -> Path:
    """Beside the dataset; simulator masks keep the name `qsgf pretrain` looks for."""
    source = "" if masks == "sim" else f"{masks}-"
    return dataset.with_name(f"{dataset.stem}.semantics-{source}{embedder}-{mode.replace('+', '_')}.h5")


def _settings(dataset: Path, masks: str, embedder: str, mode: str, options: ModelOptions, train: TrainConfig, samples: int) -> dict:
    """What the maps depend on; maps written under other settings are not reused."""
    from dataclasses import asdict

    settings = {
        "dataset": dataset.name,
        # The dataset by content (qsgf.provenance): re-collected at the same path it is another
        # dataset, copied elsewhere the same one.
        "dataset_content": content_id(dataset),
        "masks": masks,
        "embedder": embedder,
        "mode": mode,
        "autoencoder_training": asdict(train),  # the codes are the autoencoder's: trained otherwise, they differ
        "autoencoder_samples": samples,
    }
    # The model files by content, as the dataset: other weights put at the same path make other maps.
    if embedder == "clip":
        clip = clip_checkpoint_file(options.clip_checkpoint, options.clip_model)
        settings.update(clip_model=options.clip_model, clip_checkpoint=content_id(clip))
    if masks == "sam":
        sam = sam_checkpoint_file(options.sam_checkpoint, options.sam_model)
        settings.update(sam_model=options.sam_model, sam_checkpoint=content_id(sam), sam_points_per_side=options.sam_points_per_side)
    return settings


def check_maps_of(maps: Path, dataset: Path, what: str = "data.semantics") -> None:
    """Refuses, in one line naming both files, HSE maps that were not made from `dataset` (by
    content), or a file that is not a maps file of `qsgf semantics`."""
    import h5py

    try:
        with h5py.File(maps, "r") as f:
            settings = json.loads(f.attrs.get("settings", "{}"))
            has_episodes = isinstance(f.get("episodes"), h5py.Group)
    except (OSError, json.JSONDecodeError):
        raise ValueError(f"{what}: {maps} is not a file of HSE maps written by `qsgf semantics`") from None
    if not has_episodes:
        raise ValueError(
            f"{what}: {maps} holds no episodes group of maps (damaged or not written by `qsgf semantics`): run `qsgf semantics {dataset} --overwrite`"
        )
    made_from = settings.get("dataset_content")
    if made_from is None:
        raise ValueError(
            f"{what}: {maps} does not record which dataset it was made from (written by an older qsgf): "
            f"run `qsgf semantics {dataset} --overwrite`"
        )
    if made_from != content_id(dataset):
        raise ValueError(
            f"{what}: {maps} was made from another dataset than {dataset} (re-collected since?): run `qsgf semantics {dataset} --overwrite`"
        )


def check_autoencoder_sibling(path: Path) -> None:
    """Refuses, in one line, the autoencoder's file beside the maps when it is a link (never
    written through) or a file that is not an HSE autoencoder qsgf wrote (the user's own file,
    which the run would replace)."""
    if path.is_symlink():
        raise FileExistsError(f"autoencoder: {path} is a link; give the maps another name (--out), or remove the link")
    if path.exists():
        try:
            load_checkpoint(path, "autoencoder", (HSE_AUTOENCODER,))
        except (OSError, ValueError):
            raise FileExistsError(
                f"autoencoder: {path} exists and was not written by qsgf; give the maps another name (--out), or move that file"
            ) from None


def _regions_per_view(ds: MultiViewDataset, source, embedder, mode: str, progress: bool):
    """Pools every view on its own: (R, D) features (row 0 zeros) and per episode its (T, V, H, W)
    region index."""
    tables = [np.zeros((1, embedder.dim), dtype=np.float32)]
    offset = 1
    indices = []
    views = sum(ds.observations(i) for i in range(len(ds))) * len(ds.attrs["cameras"])
    bar = progress_bar(views, f"{source.name} masks + {embedder.name}", progress, unit="view")
    for i in range(len(ds)):
        episode = ds.episode(i)
        rgb, seg = episode["rgb"], episode["segmentation"]
        index = np.zeros(seg.shape, dtype=np.int32)
        for t in range(rgb.shape[0]):
            for v in range(rgb.shape[1]):
                hierarchy = source.hierarchy(rgb[t, v], seg[t, v]).select(MODES[mode])
                emb = embedder.embed(rgb[t, v], hierarchy)
                view_index, pooled = pooled_regions(
                    torch.from_numpy(hierarchy.masks), torch.from_numpy(emb), torch.from_numpy(hierarchy.levels), mode
                )
                view_index = view_index.numpy()
                index[t, v] = np.where(view_index > 0, view_index + offset - 1, 0)
                tables.append(pooled[1:].numpy())
                offset += len(pooled) - 1
                bar.update()
        indices.append(index)
    bar.close()
    return np.concatenate(tables), indices


def compute_maps(
    dataset: str | os.PathLike,
    embedder: str = "text",
    mode: str = "clip+mask+part",
    out: str | os.PathLike | None = None,
    train: TrainConfig | None = None,
    samples: int = 20_000,
    overwrite: bool = False,
    progress: bool = True,
    masks: str = "sim",
    models: ModelOptions | None = None,
) -> dict:
    """Writes the HSE maps of `dataset` (and the autoencoder beside them); returns what was done.

    masks: "sim" or "sam" (`qsgf.semantics.masks`); embedder: "text", "clip" or "image"
    (`qsgf.semantics.embedders`); models: the checkpoint files CLIP and SAM need. Maps already
    written from the same dataset (by content) and settings are
    kept; other maps at `out` are replaced only with `overwrite`.
    """
    if mode not in MODES:
        raise ValueError(f"mode must be one of {sorted(MODES)}, got {mode!r}")
    if masks == "sam" and embedder == "text":
        raise ValueError("the text embedder embeds mask names, and SAM masks have none: use --embedder clip or image")
    models = models or ModelOptions()
    dataset = Path(dataset)
    out = Path(out) if out else default_output(dataset, masks, embedder, mode)
    if out.resolve() == dataset.resolve():
        raise ValueError(f"out: {out} is the dataset itself; give another output file")
    with MultiViewDataset(dataset) as ds:  # a one-line error for a missing or foreign file, before anything else
        if not ds.attrs.get("cameras"):
            raise ValueError(
                f"dataset: {dataset} has no cameras (collected with --views 0); render its states first: qsgf dataset rerender"
            )
    if out.is_dir():  # before the lock beside it is taken
        raise ValueError(f"out: {out} is a directory; give the maps file's name, e.g. {out / 'maps.h5'}")
    if out.is_symlink():
        raise FileExistsError(f"out: {out} is a link; qsgf writes no maps over or through a link: give another out")
    if out.exists() and (kind := file_kind(out)) != HSE_MAPS:  # --overwrite makes maps again, never replaces another kind of file
        raise ValueError(
            f"out: {out} exists and is not a maps file of `qsgf semantics` (it is a {kind}); --overwrite replaces maps only: give another out"
        )
    check_autoencoder_sibling(out.with_suffix(".autoencoder.pt"))
    with exclusive(out, "out"):
        return _compute_maps(dataset, embedder, mode, out, train, samples, overwrite, progress, masks, models)


def _compute_maps(
    dataset: Path,
    embedder: str,
    mode: str,
    out: Path,
    train: TrainConfig | None,
    samples: int,
    overwrite: bool,
    progress: bool,
    masks: str,
    models: ModelOptions,
) -> dict:
    from qsgf.semantics.embedders import make_embedder

    train = train or TrainConfig()
    if train.epochs < 1:
        raise ValueError(f"epochs: the autoencoder trains for at least 1 epoch, got {train.epochs}")
    settings = _settings(dataset, masks, embedder, mode, models, train, samples)
    device = resolve_device(models.device)
    if out.exists() and not overwrite:
        import h5py

        try:
            with h5py.File(out, "r") as f:
                written = json.loads(f.attrs.get("settings", "{}"))
        except (OSError, json.JSONDecodeError):
            raise ValueError(
                f"out: {out} holds maps whose settings cannot be read (damaged): pass --overwrite to make them again"
            ) from None
        if written == settings:
            return {"path": str(out), "cached": True}
        differ = sorted(k for k in written.keys() | settings.keys() if written.get(k) != settings.get(k))
        raise FileExistsError(f"{out} exists with other settings ({', '.join(differ)}); pass --overwrite to make it again")
    t0 = time.perf_counter()
    with MultiViewDataset(dataset) as ds:
        table = ds.segmentation_table
        if masks == "sim" and len(table) <= 1:
            raise ValueError(f"{dataset} has no segmentation ids: simulator masks need a segmented dataset")
        source = make_mask_source(masks, table, models)
        model = make_embedder(embedder, models)
        per_id = masks == "sim" and not model.reads_pixels
        if per_id:
            features = id_features(table, model.embed_names, mode)
            indices = [ds.episode(i)["segmentation"] for i in range(len(ds))]
        else:
            features, indices = _regions_per_view(ds, source, model, mode, progress)
        counts = np.zeros(len(features), dtype=np.int64)
        for index in indices:
            counts += np.bincount(index.ravel(), minlength=len(features))[: len(features)]
        covered = counts * (np.linalg.norm(features, axis=1) > 0)
        if covered.sum() == 0:
            raise ValueError(f"no pixel of {dataset} lies in a mask selected by mode {mode!r}")
        draws = np.random.default_rng(0).choice(len(features), size=samples, p=covered / covered.sum())
        autoencoder, history = train_autoencoder(
            torch.from_numpy(features[draws]), AutoencoderConfig(dim=features.shape[1]), train, progress, device
        )
        with torch.no_grad():
            codes = autoencoder.encode(torch.from_numpy(features).to(device)).cpu().numpy()
        codes[np.linalg.norm(features, axis=1) == 0] = 0.0
        import h5py

        with atomic_path(out) as tmp, h5py.File(tmp, "w") as f:
            f.attrs["settings"] = json.dumps(settings)
            f.attrs["latent"] = codes.shape[1]
            if per_id:
                f.create_dataset("id_codes", data=codes)
                f.create_dataset("id_features", data=features)
            for name, index in zip(ds.episode_names, indices):
                f.create_dataset(f"episodes/{name}", data=codes[index].astype(np.float16), compression="lzf", chunks=True)
    ae_path = save_autoencoder(autoencoder, out.with_suffix(".autoencoder.pt"))
    return {
        "path": str(out),
        "cached": False,
        "autoencoder": str(ae_path),
        "loss_first": history[0],
        "loss_last": history[-1],
        "regions": int((covered > 0).sum()),
        "dim": int(features.shape[1]),
        "seconds": time.perf_counter() - t0,
    }


def preview(dataset: str | os.PathLike, maps: str | os.PathLike) -> Path:
    """A PNG beside the maps file: the first state's views (rows: RGB | 3-d code as colour)."""
    import h5py

    from qsgf.atomic import check_sibling
    from qsgf.viz import codes_to_rgb, save_grid

    with MultiViewDataset(dataset) as ds, h5py.File(maps, "r") as f:
        rgb = ds.episode(0)["rgb"][0]
        codes = f["episodes"][ds.episode_names[0]][0].astype(np.float32)
    rows = [[rgb[v] / 255.0, codes_to_rgb(torch.from_numpy(codes[v]).float())] for v in range(len(rgb))]
    return save_grid(rows, check_sibling(Path(maps).with_suffix(".png"), "preview"))
