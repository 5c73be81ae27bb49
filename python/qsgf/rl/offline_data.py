"""Transitions for the offline algorithms (BCQ, IQL, IRIS): arrays of obs, actions, rewards,
next_obs, dones, with per-episode boundaries kept so that IRIS can look H steps ahead."""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch


@dataclass
class Transitions:
    obs: np.ndarray  # (N, obs_dim) float32
    actions: np.ndarray  # (N, act_dim)
    rewards: np.ndarray  # (N,)
    next_obs: np.ndarray  # (N, obs_dim)
    dones: np.ndarray  # (N,) 1.0 where the episode ended by success / termination
    episode: np.ndarray  # (N,) episode index
    step: np.ndarray  # (N,) step within the episode

    def __len__(self) -> int:
        return len(self.obs)

    @classmethod
    def from_episodes(cls, episodes: list[dict[str, np.ndarray]]) -> "Transitions":
        """Episodes with obs (T+1, D), actions (T, A), rewards (T,), dones (T,)."""
        if not episodes:
            raise ValueError("episodes: no episode given")
        cols = {k: [] for k in ("obs", "actions", "rewards", "next_obs", "dones", "episode", "step")}
        for e, ep in enumerate(episodes):
            T = len(ep["actions"])
            cols["obs"].append(ep["obs"][:-1])
            cols["next_obs"].append(ep["obs"][1:])
            cols["actions"].append(ep["actions"])
            cols["rewards"].append(ep["rewards"])
            cols["dones"].append(ep["dones"].astype(np.float32))
            cols["episode"].append(np.full(T, e))
            cols["step"].append(np.arange(T))
        arrays = {k: np.concatenate(v) for k, v in cols.items()}
        for k in ("obs", "actions", "rewards", "next_obs", "dones"):
            arrays[k] = arrays[k].astype(np.float32)
        return cls(**arrays)

    def sample(self, batch: int, rng: np.random.Generator) -> dict[str, torch.Tensor]:
        idx = rng.integers(0, len(self), batch)
        return {k: torch.from_numpy(getattr(self, k)[idx]) for k in ("obs", "actions", "rewards", "next_obs", "dones")}

    def future(self, horizon: int) -> np.ndarray:
        """Row j per row i such that next_obs[j] is the observation `horizon` steps after
        obs[i] in the same episode (the episode's last observation if it ends sooner): the
        subgoals of IRIS."""
        out = np.empty(len(self), dtype=np.int64)
        for e in np.unique(self.episode):
            rows = np.nonzero(self.episode == e)[0]
            out[rows] = rows[np.minimum(np.arange(len(rows)) + horizon - 1, len(rows) - 1)]
        return out
