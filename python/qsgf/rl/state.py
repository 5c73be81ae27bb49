"""The state the RL networks see: an observation [encoder input, proprio] (what
`qsgf.rl.latent_env.latent_env` returns and the offline data stores) -> [z, proprio], standardised.

Standardisation uses the mean and std of the training data's states, measured once before
training and then fixed: a pretrained latent varies across states far less than its offset
(measured on the quickstart: std 0.02 around |z| ~ 5), and unscaled it is nearly invisible to
the networks. A latent learnt from scratch (GSRL's PointNet) keeps its own scale.

When the encoder learns (`encoder.lr` > 0), `forward` is differentiable in its parameters;
`trainable_parameters` are what the RL code optimises at that rate.

The module (its statistics and the encoder in it) lives on one device, moved with `.to`;
`forward` takes tensors there, `fit` and `states` take arrays and convert them on it.
"""

from __future__ import annotations

import numpy as np
import torch
from torch import nn


class ObservationState(nn.Module):
    def __init__(self, obs_dim: int, encoder: nn.Module | None = None):
        """`obs_dim`: length of an observation; `encoder`: a qsgf.rl.encoders scene encoder
        whose `input_dim` leading numbers of each observation it maps to z, or None when the
        observation is already the state (e.g. the toy tasks)."""
        super().__init__()
        self.encoder = encoder
        self.split = encoder.input_dim if encoder is not None else 0
        if obs_dim < self.split:
            raise ValueError(f"obs_dim: observations of {obs_dim} numbers cannot hold the encoder's input of {self.split}")
        self.dim = obs_dim - self.split + (encoder.latent_dim if encoder is not None else 0)
        self.register_buffer("mean", torch.zeros(self.dim))
        self.register_buffer("std", torch.ones(self.dim))

    @property
    def device(self) -> torch.device:
        return self.mean.device

    @property
    def lr(self) -> float:
        return float(getattr(self.encoder, "lr", 0.0))

    def trainable_parameters(self) -> list[nn.Parameter]:
        if self.encoder is None or self.lr <= 0:
            return []
        return [p for p in self.encoder.parameters() if p.requires_grad]

    def unscaled(self, obs: torch.Tensor, latent: torch.Tensor | None = None) -> torch.Tensor:
        if self.encoder is None:
            return obs
        z = self.encoder.latent(obs[..., : self.split]) if latent is None else latent
        return torch.cat([z, obs[..., self.split :]], dim=-1)

    def forward(self, obs: torch.Tensor, latent: torch.Tensor | None = None) -> torch.Tensor:
        """The states of `obs`; `latent`: the encoder's z of it, when the caller has it."""
        return (self.unscaled(obs, latent) - self.mean) / self.std

    @torch.no_grad()
    def fit(self, obs: np.ndarray, chunk: int = 256) -> None:
        """Mean and std of the states of `obs` (N, obs_dim), fixed from now on."""
        states = torch.cat([self.unscaled(self._tensor(obs[i : i + chunk])) for i in range(0, len(obs), chunk)])
        mean = states.mean(0)
        std = states.std(0) if len(states) > 1 else torch.ones(self.dim, device=self.device)
        # An entry constant in the data is centred, not scaled: dividing by its ~0 std would
        # turn any other value it takes later into ~1e6 (ManiSkill's is_grasped flag in
        # replayed demonstrations, which never recompute contacts, is always 0).
        std = torch.where(std < 1e-6, torch.ones_like(std), std)
        if self.encoder is not None and not getattr(self.encoder, "standardise_latent", True):
            mean[: self.encoder.latent_dim], std[: self.encoder.latent_dim] = 0.0, 1.0
        self.mean.copy_(mean)
        self.std.copy_(std)

    @torch.no_grad()
    def states(self, obs: np.ndarray, chunk: int = 256) -> np.ndarray:
        """The states of `obs` (N, obs_dim) as an array (on the CPU), without gradient."""
        return torch.cat([self(self._tensor(obs[i : i + chunk])).cpu() for i in range(0, len(obs), chunk)]).numpy()

    def _tensor(self, obs) -> torch.Tensor:
        return torch.as_tensor(obs, dtype=torch.float32, device=self.device)
