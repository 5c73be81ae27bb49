"""The files of a pretraining run: `model.pt` (weights and the resolved config) and the resume
checkpoint `checkpoints/last.pt` (also the optimiser and the step); both are read without
executing anything in them (qsgf.atomic.load_checkpoint)."""

from __future__ import annotations

import os
from pathlib import Path

import torch
from torch import nn

from qsgf import config as config_io
from qsgf.atomic import atomic_save, load_checkpoint
from qsgf.devices import resolve_device
from qsgf.pretraining.config import METHOD_SECTIONS, PretrainConfig, own_sections
from qsgf.pretraining.methods import build_model


def save_model(model: nn.Module, cfg: PretrainConfig, path: str | os.PathLike) -> None:
    atomic_save({"model": model.state_dict(), "config": config_io.to_dict(cfg)}, path)


def load_model(path: str | os.PathLike, device: str | torch.device = "auto") -> tuple[nn.Module, PretrainConfig]:
    """A trained model (in eval mode) on `device` (a qsgf.devices spec; "auto" = CUDA when
    torch sees a GPU) and its config, from `model.pt` or a run's `checkpoints/last.pt`. The
    file is read onto the CPU whatever device wrote it, then the model moves."""
    path = Path(path)
    target = resolve_device(device)
    if not path.exists():
        raise FileNotFoundError(f"no checkpoint at {path} (give a run's model.pt or checkpoints/last.pt)")
    state = load_checkpoint(path, "model")
    cfg = config_io.from_dict(PretrainConfig, own_sections(state["config"]))
    model = build_model(cfg)
    model.load_state_dict(state["model"])
    return model.to(target).eval(), cfg


def run_identity(cfg: dict) -> dict:
    """The settings a resumed run must share with its checkpoint; how long to train and how
    often to log may change. Read through PretrainConfig, so that a setting added since the
    checkpoint was written compares as its default."""
    cfg = config_io.to_dict(config_io.from_dict(PretrainConfig, own_sections(cfg)))
    t = cfg["train"]
    own = METHOD_SECTIONS.get(cfg["method"])
    return {k: cfg[k] for k in ("method", "data", "model", "loss") + ((own,) if own else ())} | {
        k: t[k] for k in ("lr", "batch_size", "seed")
    }
