"""A simulator as a gymnasium env whose observation is [encoder input, proprio]: the adapter
renders the scene encoder's cameras (its ring positions only) and the encoder's `prepare` turns
them into its input (z itself for a frozen encoder; see qsgf.rl.encoders). The agents map it to
their state with `qsgf.rl.state.ObservationState`. Also: the evaluation of a policy by its
success rate in any gymnasium env."""

from __future__ import annotations

import gymnasium as gym
import numpy as np


class LatentEnv(gym.Env):
    def __init__(self, env_id: str, encoder, width: int, height: int, seed: int = 0, horizon: int | None = None, control_mode: str = ""):
        from qsgf.envs import make_env

        options = {"width": width, "height": height, "views": encoder.ring_views}
        if encoder.input_views:
            options["ring_subset"] = encoder.input_views
        if horizon:
            options["horizon"] = horizon
        if control_mode:
            options["control_mode"] = control_mode
        self.sim = make_env(env_id, **options)
        self.encoder = encoder
        self._seed = seed
        first = self.sim.reset(seed=seed)
        dim = encoder.input_dim + first.proprio.shape[0]
        self.observation_space = gym.spaces.Box(-np.inf, np.inf, (dim,), np.float32)
        low, high = self.sim.action_bounds
        self.action_space = gym.spaces.Box(np.asarray(low, np.float32), np.asarray(high, np.float32), dtype=np.float32)

    @property
    def horizon(self) -> int:
        return int(self.sim.horizon)

    def observe(self, obs) -> np.ndarray:
        steps = {"rgb": obs.rgb[None], "depth": obs.depth[None], "K": obs.K[None], "cam2world": obs.cam2world[None]}
        if "object" in obs.extras:
            steps["object"] = obs.extras["object"][None]
        scene = self.encoder.prepare_steps(steps)[0]
        return np.concatenate([scene, obs.proprio]).astype(np.float32)

    def reset(self, *, seed: int | None = None, options=None):
        super().reset(seed=seed)
        return self.observe(self.sim.reset(seed=seed)), {}

    def step(self, action):
        obs, reward, terminated, truncated, info = self.sim.step(np.asarray(action, dtype=np.float64))
        return self.observe(obs), float(reward), bool(terminated), bool(truncated), info

    def close(self):
        self.sim.close()


def rollout_success(policy, env: gym.Env, episodes: int, seed: int) -> dict[str, float]:
    """Success rate, mean return and mean length of `policy.act` over `episodes` episodes,
    reset with seeds derived from `seed`. An episode is a success when info["success"] holds
    at any step, and ends there, as robomimic's rollouts do (terminate_on_success), or at
    termination or the env's horizon."""
    if episodes < 1:
        raise ValueError(f"eval.episodes must be >= 1, got {episodes}")
    wins, returns, lengths = [], [], []
    for e in range(episodes):
        obs, _ = env.reset(seed=100_000 + 1000 * seed + e)
        done, ok, ret, t = False, False, 0.0, 0
        while not done:
            obs, r, term, trunc, info = env.step(policy.act(obs[None])[0])
            ok, ret, t = ok or bool(info.get("success", False)), ret + r, t + 1
            done = ok or term or trunc
        wins.append(ok)
        returns.append(ret)
        lengths.append(t)
    return {"success_rate": float(np.mean(wins)), "return": float(np.mean(returns)), "length": float(np.mean(lengths)), "episodes": episodes,
            "horizon": getattr(env, "horizon", None)}
