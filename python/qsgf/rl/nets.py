"""The pieces the RL algorithms share: MLPs, their Adam optimiser, and the Polyak update of
target networks (theta' <- (1 - tau) theta' + tau theta)."""

from __future__ import annotations

from typing import Iterable

import numpy as np
import torch
from torch import nn

from qsgf.config import Range

# The bounds of the config fields every algorithm has. A hidden layer up to 8192 wide: one
# 8192 x 8192 float32 layer is 256 MiB, and Adam keeps two more copies (robomimic's are 300-1024).
HIDDEN = Range(ge=1, le=8192)
# A learning rate in (0, 1]: Adam's steps are about lr in size, and past 1 the weights leave
# any range a network trains in (the seed's checkpoint then holds NaN).
LEARNING_RATE = Range(gt=0, le=1)
# A loss weight up to 1000: the losses are of order 1, and a weight of 1e300 makes them infinite.
LOSS_WEIGHT = Range(ge=0, le=1000)


def mlp(sizes: list[int], activation: type[nn.Module] = nn.ReLU, out_gain: float | None = None) -> nn.Sequential:
    """Linear layers of the given sizes with `activation` between them (none after the last).
    With `out_gain`, PPO's initialisation: orthogonal weights (gain sqrt(2), the last layer
    `out_gain`) and zero biases; otherwise torch's default."""
    layers: list[nn.Module] = []
    for i in range(len(sizes) - 1):
        linear = nn.Linear(sizes[i], sizes[i + 1])
        last = i == len(sizes) - 2
        if out_gain is not None:
            nn.init.orthogonal_(linear.weight, out_gain if last else np.sqrt(2))
            nn.init.zeros_(linear.bias)
        layers += [linear] if last else [linear, activation()]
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
