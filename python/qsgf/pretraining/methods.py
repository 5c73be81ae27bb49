"""The pretraining methods: name -> factory of the method's module, each of the
`PretrainMethod` shape, and `build_model`, which builds one from a resolved config."""

from __future__ import annotations

import dataclasses
from typing import Callable, Protocol

import torch
from torch import nn

from qsgf.pretraining.config import PretrainConfig, input_count


class PretrainMethod(Protocol):
    """What `qsgf pretrain` trains: QGFS and every baseline."""

    encoder: nn.Module | None  # Omega, the scene encoder RL uses (None for GSRL)

    def forward(self, batch: dict[str, torch.Tensor], step: int) -> dict[str, torch.Tensor]:
        """The losses of a batch of pretraining samples, their sum under "total"."""

    def metrics(self, batch: dict[str, torch.Tensor]) -> dict[str, float]:
        """Held-out metrics (QGFS: novel-view PSNR / SSIM; CNN-AE: PSNR; CURL: accuracy)."""

    def picture_rows(self, batch: dict[str, torch.Tensor]) -> list[list[torch.Tensor]]:
        """Image rows for the run's PNG grids."""


def _qgfs(cfg: PretrainConfig) -> nn.Module:
    from qsgf.model.objective import QGFSObjective

    return QGFSObjective(cfg.model, cfg.loss)


def _cnn_ae(cfg: PretrainConfig) -> nn.Module:
    from qsgf.baselines.cnn_ae import CNNAE

    return CNNAE(cfg.model.encoder, cfg.cnn_ae)


def _curl(cfg: PretrainConfig) -> nn.Module:
    from qsgf.baselines.curl import CURL

    return CURL(cfg.model.encoder, cfg.curl)


def _nerf(semantic: bool) -> Callable[[PretrainConfig], nn.Module]:
    def build(cfg: PretrainConfig) -> nn.Module:
        from qsgf.baselines.nerf import NeRFRL

        nerf = dataclasses.replace(cfg.snerl, semantic=True) if semantic else cfg.nerf
        encoder = dataclasses.replace(cfg.model.encoder, depth=nerf.depth_input)
        return NeRFRL(encoder, nerf, cfg.model.workspace, cfg.model.scene_center, cfg.model.scene_scale)

    return build


def _gsrl(cfg: PretrainConfig) -> nn.Module:
    """QGFS's Gaussians without z and semantics; GSRL's PointNet is trained in RL."""
    from qsgf.baselines.gsrl import gsrl_model_config
    from qsgf.model.objective import QGFSObjective

    return QGFSObjective(gsrl_model_config(cfg.model), cfg.loss)


METHODS: dict[str, Callable[[PretrainConfig], nn.Module]] = {
    "qgfs": _qgfs,
    "cnn-ae": _cnn_ae,
    "curl": _curl,
    "nerf-rl": _nerf(False),
    "snerl": _nerf(True),
    "gsrl": _gsrl,
}


def build_model(cfg: PretrainConfig) -> nn.Module:
    """The module of `cfg.method` (a PretrainMethod), its encoder taking the config's number
    of input views; `cfg` is not changed."""
    if cfg.method not in METHODS:
        raise ValueError(f"method must be one of {list(METHODS)}, got {cfg.method!r}")
    encoder = dataclasses.replace(cfg.model.encoder, views=input_count(cfg.data))
    return METHODS[cfg.method](dataclasses.replace(cfg, model=dataclasses.replace(cfg.model, encoder=encoder)))
