"""A point-mass reaching task whose answer is known, for testing the RL algorithms.

A point in [-1, 1]^2 must reach a goal; observation (position, goal), action a velocity in
[-1, 1]^2 (moved by 0.1 * a per step), reward -|goal - position| per step, success (and the
episode's end) within 0.1 of the goal, at most 40 steps. The optimal policy moves straight
at the goal at full speed: `expert_action`.
"""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class PointMassReach(gym.Env):
    metadata = {"render_modes": []}

    def __init__(self, horizon: int = 40):
        self.observation_space = gym.spaces.Box(-2.0, 2.0, (4,), np.float32)
        self.action_space = gym.spaces.Box(-1.0, 1.0, (2,), np.float32)
        self.horizon = horizon

    def _obs(self) -> np.ndarray:
        return np.concatenate([self.pos, self.goal]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        self.pos = self.np_random.uniform(-1, 1, 2)
        self.goal = self.np_random.uniform(-1, 1, 2)
        self.t = 0
        return self._obs(), {}

    def step(self, action):
        self.pos = np.clip(self.pos + 0.1 * np.clip(action, -1, 1), -1, 1)
        self.t += 1
        dist = float(np.linalg.norm(self.goal - self.pos))
        success = dist < 0.1
        return self._obs(), -dist, success, self.t >= self.horizon and not success, {"success": success}


def expert_action(obs: np.ndarray) -> np.ndarray:
    delta = obs[..., 2:] - obs[..., :2]
    return np.clip(delta / 0.1, -1, 1).astype(np.float32)


def rollouts(episodes: int, seed: int, noise: float = 0.0, random_fraction: float = 0.0) -> list[dict[str, np.ndarray]]:
    """Episodes of the expert with Gaussian action noise; a `random_fraction` of them with
    uniformly random actions instead. Each: obs (T+1, 4), actions, rewards, dones (T,)."""
    rng = np.random.default_rng(seed)
    env = PointMassReach()
    out = []
    for e in range(episodes):
        obs, _ = env.reset(seed=seed * 10_000 + e)
        random_policy = rng.random() < random_fraction
        o, a, r, d, s = [obs], [], [], [], False
        while True:
            act = rng.uniform(-1, 1, 2) if random_policy else expert_action(obs) + noise * rng.normal(size=2)
            act = np.clip(act, -1, 1).astype(np.float32)
            obs, rew, term, trunc, info = env.step(act)
            o.append(obs), a.append(act), r.append(rew), d.append(term)
            s = s or info["success"]
            if term or trunc:
                break
        out.append({"obs": np.array(o), "actions": np.array(a), "rewards": np.array(r, np.float32), "dones": np.array(d), "success": s})
    return out
