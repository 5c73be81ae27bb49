"""The files of a pretraining run: `model.pt` (weights and the resolved config) and the resume
checkpoint `checkpoints/last.pt` (also the optimiser and the step); both are read without
executing anything in them (qsgf.atomic.load_checkpoint)."""

from __future__ import annotations

import os

import torch
from torch import nn

from qsgf import config as config_io
from qsgf.atomic import PRETRAINED_MODEL, PRETRAINING_CHECKPOINT, atomic_save, load_checkpoint
from qsgf.devices import resolve_device
from qsgf.pretraining.config import METHOD_SECTIONS, PretrainConfig, Resolved, own_sections, resolve
from qsgf.pretraining.methods import build_model
from qsgf.provenance import check_made_from, content_id
from qsgf.runs import check_same_run


def inputs_of(resolved: Resolved) -> dict[str, str]:
    """The content identities (qsgf.provenance) of what a run learns from: its dataset and its HSE maps."""
    semantics = resolved.semantics
    return {"dataset": content_id(resolved.config.data.dataset), "semantics": content_id(semantics) if semantics else ""}


def save_model(model: nn.Module, cfg: PretrainConfig, path: str | os.PathLike, inputs: dict[str, str], image_size: tuple[int, int]) -> None:
    """model.pt: the weights, the resolved config, the contents it was trained on (`inputs_of`)
    and the (height, width) of the views it learnt from, which its encoder's inputs must have."""
    state = {"model": model.state_dict(), "config": config_io.to_dict(cfg), "inputs": inputs, "image_size": list(image_size)}
    atomic_save(state, path, PRETRAINED_MODEL)


def image_size_of(state: dict) -> tuple[int, int] | None:
    """The (height, width) a model.pt's (or a shared folder's) views had; None for a file written before it was recorded."""
    size = state.get("image_size")
    return (int(size[0]), int(size[1])) if size else None


def check_model_made_by(path: str | os.PathLike, cfg: PretrainConfig, hint: str) -> None:
    """Refuses, in one line, a model.pt that `cfg` would not make: other settings (the run's
    identity and its length) or other inputs (the dataset's and the maps' contents)."""
    state = load_checkpoint(path, "model", (PRETRAINED_MODEL,))
    resolved = resolve(cfg)
    wanted, stored = config_io.to_dict(resolved.config), state["config"]

    def made(c: dict) -> dict:
        """The identity and how long it trained."""
        return {**run_identity(c), "epochs": c["train"]["epochs"], "max_steps": c["train"]["max_steps"]}

    check_same_run(made(stored), made(wanted), path, "pretraining config", hint)
    check_made_from(path, state.get("inputs", {}), inputs_of(resolved), hint)


def load_model(path: str | os.PathLike, device: str | torch.device = "auto") -> tuple[nn.Module, PretrainConfig]:
    """A trained model (in eval mode) on `device` (a qsgf.devices spec; "auto" = CUDA when
    torch sees a GPU) and its config, from `model.pt`, a run's `checkpoints/last.pt`, or a shared
    model (a folder of `qsgf save-pretrained`, or its Hub id in the local Hugging Face cache:
    qsgf.pretrained). The weights are read onto the CPU whatever device wrote them, then the
    model moves."""
    from qsgf.pretrained import find_model, read_pretrained

    target = resolve_device(device)
    found = find_model(path, "model")
    state = load_checkpoint(found, "model", (PRETRAINED_MODEL, PRETRAINING_CHECKPOINT)) if found.is_file() else read_pretrained(found)
    check_finite_weights(state["model"], found)
    cfg = config_io.from_dict(PretrainConfig, own_sections(state["config"]))
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    model.image_size = image_size_of(state)  # (height, width) of the views it learnt from, or None
    return model.to(target).eval(), cfg


def check_finite_weights(weights: dict, path: str | os.PathLike) -> None:
    """Refuses, in one line naming the file, weights holding NaN or infinite values: pretraining
    stops before it saves such weights, so the file was made or changed elsewhere."""
    bad = [name for name, t in weights.items() if isinstance(t, torch.Tensor) and t.is_floating_point() and not torch.isfinite(t).all()]
    if bad:
        raise ValueError(
            f"model: {path} holds NaN or infinite weights ({', '.join(bad[:3])}{', ...' if len(bad) > 3 else ''}): "
            "qsgf never saves such weights; train the model again or restore a copy"
        )


def run_identity(cfg: dict) -> dict:
    """The settings a resumed run must share with its checkpoint; how long to train and how
    often to log may change. The dataset and the maps are left out: they are compared by
    content (`inputs_of`, check_made_from), so a moved or copied input is the same input. Read
    through PretrainConfig, so that a setting added since the checkpoint was written compares
    as its default."""
    cfg = config_io.to_dict(config_io.from_dict(PretrainConfig, own_sections(cfg)))
    t = cfg["train"]
    own = METHOD_SECTIONS.get(cfg["method"])
    data = {k: v for k, v in cfg["data"].items() if k not in ("dataset", "semantics")}
    return (
        {"data": data}
        | {k: cfg[k] for k in ("method", "model", "loss") + ((own,) if own else ())}
        | {k: t[k] for k in ("lr", "batch_size", "seed")}
    )
