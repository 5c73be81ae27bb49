"""IRIS (Mandlekar et al. 2020, "Implicit Reinforcement without Interaction at Scale") for the
robomimic Transport task: a high-level planner picks a subgoal, a low-level controller reaches it.

  * Subgoals are observations `horizon` steps ahead in the dataset.
  * High level = BCQ in subgoal space: its VAE proposes subgoals g ~ p(g | s) seen in the data,
    its critic Q(s, g) is trained on H-step transitions (s_t, g = s_{t+H}, R = sum of the
    discounted rewards in between, s_{t+H}) with `target_samples` subgoals per target as
    robomimic's, and the planner takes the best of `proposals`
    (qsgf.rl.bcq with goals scaled to [-1, 1] by the dataset's range).
  * Low level = goal-conditioned behaviour cloning pi(a | s, g) on (s_t, s_{t+H}, a_t).
Decisions: the low-level controller is an MLP (the paper's is an RNN over sub-trajectories) and
the planner re-plans at every step (acting stays a function of the observation alone).
Batches are drawn from the arrays in host memory and moved to the networks' device by the
training loop; `act` takes arrays or tensors and returns arrays on the CPU.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import Annotated, Callable

import numpy as np
import torch
from torch import nn

from qsgf.config import MAX_STEPS, NonEmpty, Range
from qsgf.devices import module_device
from qsgf.rl.bcq import BCQ, BCQConfig
from qsgf.rl.nets import HIDDEN, LEARNING_RATE, adam, mlp
from qsgf.rl.offline_data import Transitions


@dataclass
class IRISConfig:
    steps: Annotated[int, Range(ge=1, le=MAX_STEPS)] = 100_000
    batch_size: Annotated[int, Range(ge=1, le=65_536)] = 100
    lr: Annotated[float, LEARNING_RATE] = 1e-3
    gamma: Annotated[float, Range(ge=0, le=1)] = 0.99
    horizon: Annotated[int, Range(ge=1, le=10_000)] = 10  # subgoal horizon H
    proposals: Annotated[int, Range(ge=1, le=10_000)] = 100  # subgoals sampled by the planner when acting (as BCQ's rollout_samples)
    # subgoals sampled per H-step-ahead state for the critic's target (robomimic's IRIS:
    # value_planner.value.critic.num_action_samples = 10; sampling `proposals` here cost 10x)
    target_samples: Annotated[int, Range(ge=1, le=1000)] = 10  # as BCQ's samples
    hidden: Annotated[tuple[int, ...], NonEmpty(), HIDDEN] = (400, 300)
    vae_hidden: Annotated[tuple[int, ...], NonEmpty(), HIDDEN] = (750, 750)
    seed: Annotated[int, Range(ge=0, le=2**32 - 1)] = 0  # numpy's and torch's seeds


class IRIS(nn.Module):
    def __init__(self, obs_dim: int, act_dim: int, cfg: IRISConfig):
        super().__init__()
        self.cfg = cfg
        self.planner = BCQ(
            obs_dim,
            obs_dim,
            BCQConfig(
                lr=cfg.lr,
                gamma=cfg.gamma**cfg.horizon,
                samples=cfg.target_samples,
                rollout_samples=cfg.proposals,
                hidden=cfg.hidden,
                vae_hidden=cfg.vae_hidden,
                actor=True,
                phi=0.05,
                latent_clip=0.5,
                kl_weight=0.5 / (2 * obs_dim),
            ),
        )
        self.controller = mlp([2 * obs_dim, *cfg.hidden, act_dim])
        self.register_buffer("goal_low", torch.zeros(obs_dim))
        self.register_buffer("goal_high", torch.ones(obs_dim))
        self.optimizers = {
            **{f"planner_{k}": o for k, o in self.planner.optimizers.items()},
            "controller": adam(self.controller.parameters(), cfg.lr),
        }
        self._future = None

    def scale(self, g: torch.Tensor) -> torch.Tensor:
        return 2 * (g - self.goal_low) / (self.goal_high - self.goal_low) - 1

    def unscale(self, g: torch.Tensor) -> torch.Tensor:
        return (g + 1) / 2 * (self.goal_high - self.goal_low) + self.goal_low

    def prepare(self, data: Transitions, states: Callable[[np.ndarray], np.ndarray]) -> None:
        """Goal range (over `states` of the data's observations, i.e. what the networks see) and
        the H-step index of every row (called before training)."""
        allobs = np.concatenate([states(data.obs), states(data.next_obs)])
        lo, hi = allobs.min(0), allobs.max(0)
        pad = np.maximum(hi - lo, 1e-3) * 0.05
        self.goal_low.copy_(torch.from_numpy(lo - pad))
        self.goal_high.copy_(torch.from_numpy(hi + pad))
        self._future = data.future(self.cfg.horizon)
        # Discounted reward sums and done flags over each row's H-step window.
        n = len(data)
        self._returns = np.zeros(n, np.float32)
        self._dones = np.zeros(n, np.float32)
        for i in range(n):
            j = self._future[i]
            r = data.rewards[i : j + 1]
            self._returns[i] = float(np.sum(r * self.cfg.gamma ** np.arange(len(r))))
            self._dones[i] = float(data.dones[i : j + 1].max())

    def sample(self, data: Transitions, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, len(data), batch)
        j = self._future[idx]
        t = lambda a: torch.from_numpy(np.ascontiguousarray(a))
        return {
            "obs": t(data.obs[idx]),
            "actions": t(data.actions[idx]),
            "goal": t(data.next_obs[j]),
            "returns": t(self._returns[idx]),
            "goal_next": t(data.next_obs[j]),
            "dones": t(self._dones[idx]),
        }

    def update(self, b: dict[str, torch.Tensor], encoder_loss: torch.Tensor | None = None) -> dict[str, float]:
        """One gradient step on batch `b`; `encoder_loss` (an encoder's own, CURL's) goes to the
        planner's critics, whose loss is the one that reaches the encoder."""
        goal = self.scale(b["goal"]).clamp(-1, 1)
        stats = self.planner.update(
            {"obs": b["obs"], "actions": goal, "rewards": b["returns"], "next_obs": b["goal_next"], "dones": b["dones"]}, encoder_loss
        )
        pred = torch.tanh(self.controller(torch.cat([b["obs"].detach(), b["goal"]], -1)))
        bc_loss = ((pred - b["actions"]) ** 2).mean()
        self.optimizers["controller"].zero_grad()
        bc_loss.backward()
        self.optimizers["controller"].step()
        return {**{f"planner/{k}": v for k, v in stats.items()}, "loss/controller": float(bc_loss.detach())}

    def act(self, obs: np.ndarray | torch.Tensor) -> np.ndarray:
        o = torch.as_tensor(obs, dtype=torch.float32, device=module_device(self))
        with torch.no_grad():
            goal = self.unscale(self.planner.best_actions(o))
            return torch.tanh(self.controller(torch.cat([o, goal], -1))).cpu().numpy()
