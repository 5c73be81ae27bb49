"""The `SceneEncoder` interface every RL algorithm sees: posed multi-view RGBD -> a latent z.

`PretrainedSceneEncoder` is the encoder Omega of any `qsgf pretrain` run: QGFS or a baseline
(the method is read from the checkpoint). `encode` takes `qsgf.model.Views` of the cameras the encoder was trained on, in
that order (`input_views` of the pretraining ring). The encoders are frozen during RL here;
the paper's fine-tuning at lr 1e-7 is not implemented yet.
"""

from __future__ import annotations

import os
from pathlib import Path
from typing import Protocol

import torch
from torch import nn

from qsgf.model.qgfs import Views


class SceneEncoder(Protocol):
    latent_dim: int
    ring_views: int  # size of the camera ring the encoder was pretrained on
    input_views: list[int]  # the ring positions encode() expects, in order

    def encode(self, views: Views) -> torch.Tensor:
        """(B, latent_dim)."""


class PretrainedSceneEncoder(nn.Module):
    """Omega of a `qsgf pretrain` run (its model.pt); decoders and heads are dropped."""

    def __init__(self, checkpoint: str | os.PathLike):
        super().__init__()
        from qsgf.data.views import view_groups
        from qsgf.pretrain import load_model

        model, cfg = load_model(checkpoint)
        self.method = cfg.method
        self.checkpoint = str(Path(checkpoint))
        self.encoder = model.encoder.requires_grad_(False).eval()
        self.latent_dim = cfg.model.encoder.latent
        self.ring_views = int(cfg.data.ring_views)
        self.input_views = list(view_groups(self.ring_views, cfg.data.inputs, cfg.data.input_views)[0][:-1])

    @torch.no_grad()
    def encode(self, views: Views) -> torch.Tensor:
        return self.encoder(views.rgb, views.depth, views.K.float(), views.cam2world)


def load_scene_encoder(kind: str, checkpoint: str):
    """The encoder named by an RL config: "pretrained" (a `qsgf pretrain` run's model.pt)."""
    if kind != "pretrained":
        raise ValueError(f"encoder.kind must be 'pretrained', got {kind!r}")
    if not checkpoint:
        raise ValueError("encoder.checkpoint: give the model.pt of a `qsgf pretrain` run")
    return PretrainedSceneEncoder(checkpoint)
