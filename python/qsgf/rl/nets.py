"""The pieces the RL algorithms share: MLPs, their Adam optimiser, and the Polyak update of
target networks (theta' <- (1 - tau) theta' + tau theta)."""

from __future__ import annotations

from typing import Iterable

import torch
from torch import nn


def mlp(sizes: list[int]) -> nn.Sequential:
    """Linear layers of the given sizes with ReLU between them (none after the last)."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        layers.append(nn.Linear(sizes[i], sizes[i + 1]))
        if i < len(sizes) - 2:
            layers.append(nn.ReLU())
    return nn.Sequential(*layers)


def adam(params: Iterable[nn.Parameter], lr: float) -> torch.optim.Adam:
    """Adam with its fused kernel: at these networks' sizes on CPU the optimiser's per-tensor
    ops cost as much as the matmuls, and the fused step takes about a third off a gradient step."""
    return torch.optim.Adam(list(params), lr=lr, fused=True)


@torch.no_grad()
def polyak_update(pairs: Iterable[tuple[nn.Module, nn.Module]], tau: float) -> None:
    """target <- (1 - tau) target + tau online, for each (online, target) pair."""
    for net, target in pairs:
        torch._foreach_lerp_(list(target.parameters()), list(net.parameters()), tau)
