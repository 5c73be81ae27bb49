"""`qsgf probe MODEL DATASET`: the linear probe of qsgf.linear_probe on a pretrained encoder's z,
beside an untrained encoder of the same architecture and the robot's proprioception, and, under
"zswap", the z swap of qsgf.zswap on the held-out episodes of the pretraining dataset (whether
the decoder renders worse with another scene's z than with its own); the result as JSON.
"""

from __future__ import annotations

import json
import os
from pathlib import Path

import torch

from qsgf.linear_probe import ProbeData


def recorded_dataset(checkpoint: str | os.PathLike) -> str | None:
    """The content identity (qsgf.provenance) of the pretraining dataset a model.pt, last.pt or
    shared folder records it learnt from; None where it records none."""
    from qsgf.atomic import PRETRAINED_MODEL, PRETRAINING_CHECKPOINT, load_checkpoint
    from qsgf.pretrained import find_model, read_pretrained

    found = find_model(checkpoint, "model")
    state = load_checkpoint(found, "model", (PRETRAINED_MODEL, PRETRAINING_CHECKPOINT)) if found.is_file() else read_pretrained(found)
    return state.get("inputs", {}).get("dataset")


def check_own_dataset(checkpoint: str | os.PathLike, model: torch.nn.Module, cfg) -> None:
    """Refuses, in one line naming the dataset, the z swap on the run's own pretraining dataset
    (its data.dataset) when that file's content is not the one the run recorded (collected again
    since): its held-out episodes would not be the ones the run held out. A dataset the user
    names (`pretrain_data`) is their choice instead, and its section records `trained_on: false`."""
    from qsgf.provenance import content_id
    from qsgf.zswap import z_decoder

    try:
        z_decoder(model, cfg.method)
    except ValueError:
        return  # no z swap runs (its section says why)
    if not cfg.data.holdout_episodes:
        return  # nothing held out: no z swap runs either
    dataset = Path(cfg.data.dataset)
    recorded = recorded_dataset(checkpoint)
    if recorded and dataset.is_file() and content_id(dataset) != recorded:
        raise ValueError(
            f"data.dataset: {dataset}, the pretraining dataset of {checkpoint}, is not the one it learnt from (its content changed "
            f"since), so its episodes are not the run's held-out ones; give --pretrain-data {dataset} to z-swap on it anyway"
        )


def zswap_section(checkpoint: str | os.PathLike, model: torch.nn.Module, cfg, pretrain_data: str | os.PathLike | None = None) -> dict:
    """The z swap (qsgf.zswap) of a pretrained model on the held-out episodes of a pretraining
    dataset: `pretrain_data` with the HSE maps `qsgf semantics` writes beside it, or when None
    the run's own (its data.dataset and maps); `cfg.train.eval_samples` samples, those that
    pretraining evaluates. Adds the dataset, the maps, the episodes and `trained_on` (whether
    the dataset's content is the one the run recorded; None where it recorded none).
    {"skipped": why} where it cannot run on the run's own dataset (not QGFS, files missing,
    nothing held out, its maps stale); a one-line error naming --pretrain-data on `pretrain_data`."""
    import dataclasses

    from qsgf.data.dataset import DatasetError
    from qsgf.pretraining.config import resolve
    from qsgf.pretraining.samples import PretrainSamples
    from qsgf.provenance import content_id
    from qsgf.zswap import z_decoder, z_swap

    own = pretrain_data is None
    dataset = Path(cfg.data.dataset if own else pretrain_data)
    try:
        z_decoder(model, cfg.method)
        if not dataset.is_file():
            raise FileNotFoundError(f"no pretraining dataset at {dataset}" + (" (the run's data.dataset)" if own else ""))
        data = cfg.data if own else dataclasses.replace(cfg.data, dataset=str(dataset), semantics="auto" if cfg.data.semantics else "")
        resolved = resolve(dataclasses.replace(cfg, data=data))
        if not resolved.eval_episodes:
            raise ValueError(f"{dataset}: no held-out episodes (data.holdout_episodes = {cfg.data.holdout_episodes})")
        c = resolved.config
        samples = PretrainSamples(
            dataset, resolved.eval_episodes, c.data.inputs, c.data.input_views, resolved.semantics, c.model.workspace, wrist=c.data.wrist
        )
        result = z_swap(model, samples, cfg.train.eval_samples, cfg.method)
    except (DatasetError, FileNotFoundError, ValueError) as err:
        if not own:  # a z swap the user asked for on a dataset they named: refused, never dropped
            raise ValueError(f"--pretrain-data: {err}") from None
        return {"skipped": str(err)}
    recorded = recorded_dataset(checkpoint)
    return {
        "dataset": str(dataset),
        "semantics": str(resolved.semantics) if resolved.semantics else None,
        "episodes": list(resolved.eval_episodes),
        "trained_on": (recorded == content_id(dataset)) if recorded else None,
        **result,
    }


def probe(
    checkpoint: str | os.PathLike,
    dataset: str | os.PathLike,
    holdout: float = 0.2,
    seed: int = 0,
    device: str | torch.device = "auto",
    pretrain_data: str | os.PathLike | None = None,
) -> dict:
    """The probe of a `qsgf pretrain` run's encoder on `dataset` (which must hold the encoder's
    input cameras and the object state with its layout): errors of z, of a random encoder's z
    and of proprioception, on the last `holdout` fraction of the episodes. Both encoders run
    on `device` (a qsgf.devices spec); the ridge fits run in numpy. Under "zswap", whether the
    decoder uses z (`zswap_section` on `pretrain_data`, the run's own dataset when None)."""
    from qsgf.devices import resolve_device
    from qsgf.pretraining import build_model, load_model
    from qsgf.representation import encoder_of

    if not 0.0 < holdout < 1.0:
        raise ValueError(f"holdout must be a fraction in (0, 1), got {holdout}")
    if pretrain_data is not None:  # named by the user: a dataset or a one-line refusal, never a silent skip
        from qsgf.data.dataset import DatasetError, MultiViewDataset

        try:
            MultiViewDataset(pretrain_data).close()
        except DatasetError as err:
            raise ValueError(f"--pretrain-data: {err}") from None
    device = resolve_device(device)
    model, cfg = load_model(checkpoint, device)
    if pretrain_data is None:
        check_own_dataset(checkpoint, model, cfg)
    encoder = encoder_of(model, cfg, checkpoint)
    data = ProbeData(dataset, encoder.input_views, encoder.ring_views, holdout)
    torch.manual_seed(seed)
    random_omega = build_model(cfg).encoder.to(device).eval()  # initialised on the CPU, as the seed fixes it
    info = data.info()
    return {
        "checkpoint": str(checkpoint),
        "dataset": info.pop("dataset"),
        "method": encoder.method,
        "env_id": info.pop("env_id"),
        **info,
        "encoder": data.score(encoder.omega, device),
        "random_encoder": data.score(random_omega, device),
        "proprio": data.score_features(data.proprio),
        "zswap": zswap_section(checkpoint, model, cfg, pretrain_data),
    }


def summary_line(result: dict) -> str:
    """One line: position (and orientation) error of each feature set."""

    def cell(r: dict) -> str:
        rest = f" (at rest {r['at_rest_mm']:.1f} mm)" if "at_rest_mm" in r else ""
        return f"{r['position_mm']:.1f} mm" + (f" / {r['orientation_deg']:.1f} deg" if "orientation_deg" in r else "") + rest

    swap = result.get("zswap", {})
    swapped = (
        f"; held-out PSNR with own z {swap['own']['psnr']:.2f} dB, another scene's {swap['swapped']['psnr']:.2f}, zero {swap['zero']['psnr']:.2f}"
        + (f" (on {Path(swap['dataset']).name}, not the dataset the run learnt from)" if swap.get("trained_on") is False else "")
        if "own" in swap
        else ""
    )
    return (
        f"probe {result['method']} on {Path(result['dataset']).name} ({result['heldout_episodes']} held-out episodes): "
        f"z {cell(result['encoder'])}, random encoder {cell(result['random_encoder'])}, proprio {cell(result['proprio'])}; "
        f"object spread {result['object_position_std_mm']:.1f} mm{swapped}"
    )


def check_out(path: str | os.PathLike) -> Path:
    """`path`, where a probe result is to be written: refused in one line naming --out when a
    file there is not a probe result qsgf wrote (another run's checkpoint, a dataset, the
    user's file), so that a probe replaces only an earlier probe; a link is never written through."""
    from qsgf.atomic import NO_KIND, WRITER, file_kind

    path = Path(path)
    if path.is_symlink():
        raise FileExistsError(f"--out: {path} is a link; give the result's own name")
    if not path.exists():
        return path
    if path.is_dir():
        raise IsADirectoryError(f"--out: {path} is a folder; give a file name for the probe result")
    kind = file_kind(path)
    if kind != NO_KIND:
        raise FileExistsError(f"--out: {path} exists and is a {kind}, not a probe result; give another --out")
    try:
        earlier = json.loads(path.read_text())
    except (OSError, ValueError):
        earlier = None
    if not (isinstance(earlier, dict) and earlier.get("written_by") == WRITER and {"encoder", "zswap"} <= earlier.keys()):
        raise FileExistsError(f"--out: {path} exists and is not a probe result qsgf wrote; give another --out, or move that file")
    return path


def write_result(result: dict, path: str | os.PathLike) -> Path:
    """Writes `result` as JSON at `path` (atomically), marked as qsgf's (`check_out` knows it again)."""
    from qsgf.atomic import atomic_path

    with atomic_path(path) as tmp:
        Path(tmp).write_text(json.dumps({**result, "written_by": "qsgf"}, indent=2))
    return Path(path)
