"""`qsgf collect`: roll a policy in a simulator adapter and write a multi-view dataset,
resumably (see qsgf.data.dataset)."""

from __future__ import annotations

import time
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from qsgf.data.dataset import DatasetWriter
from qsgf.envs import make_env

POLICIES = ("random", "scripted")


@dataclass
class CollectConfig:
    env: str = "robosuite:Lift"
    out: Path = Path("data/lift.h5")
    episodes: int = 2
    steps: int = 50
    cameras: tuple[str, ...] | None = None
    views: int = 2  # ManiSkill ring cameras
    width: int = 128
    height: int = 128
    policy: str = "random"
    seed: int = 0
    overwrite: bool = False


def collect(cfg: CollectConfig, progress: bool = True) -> dict:
    if cfg.policy not in POLICIES:
        raise ValueError(f"policy must be one of {POLICIES}, got {cfg.policy!r}")
    for name in ("episodes", "steps"):
        if getattr(cfg, name) < 1:
            raise ValueError(f"{name} must be >= 1, got {getattr(cfg, name)}")
    t_start = time.perf_counter()
    options = {"cameras": list(cfg.cameras) if cfg.cameras else None, "width": cfg.width, "height": cfg.height}
    if cfg.env.startswith("maniskill:"):
        options["views"] = cfg.views
    env = make_env(cfg.env, **options)
    try:
        scripted = None
        if cfg.policy == "scripted":
            from qsgf.data.scripted import make_policy

            scripted = make_policy(env.env_id)
        meta = {
            "env_id": env.env_id,
            "seed": cfg.seed,
            "policy": cfg.policy,
            "steps": cfg.steps,
            "cameras": env.camera_names,
            "width": cfg.width,
            "height": cfg.height,
            "segmentation_table": {str(k): list(v) for k, v in env.segmentation_table.items()},
            "versions": env.versions(),
        }
        writer = DatasetWriter(cfg.out, meta, overwrite=cfg.overwrite)
        done = set(writer.completed())
        todo = [e for e in range(cfg.episodes) if e not in done]
        bar = None
        if progress:
            from tqdm import tqdm

            bar = tqdm(total=len(todo) * cfg.steps, desc=f"collect {env.env_id}", unit="step")
        successes = 0
        for ep in todo:
            rng = np.random.default_rng(cfg.seed * 100_003 + ep)
            obs = env.reset(seed=cfg.seed * 100_003 + ep)
            if scripted is not None:
                scripted.reset()
            observations, extras, states, steps = [obs], [obs.extras.get("object")], [], {k: [] for k in ("actions", "rewards", "terminated", "truncated", "success")}
            if hasattr(env, "sim_state"):
                states.append(env.sim_state())
            for _ in range(cfg.steps):
                action = scripted(env.privileged_state()) if scripted is not None else env.sample_action(rng)
                obs, reward, terminated, truncated, info = env.step(action)
                observations.append(obs)
                extras.append(obs.extras.get("object"))
                if hasattr(env, "sim_state"):
                    states.append(env.sim_state())
                for k, v in (("actions", action), ("rewards", reward), ("terminated", terminated), ("truncated", truncated), ("success", info["success"])):
                    steps[k].append(v)
                if bar is not None:
                    bar.update()
                # A demonstration ends at its first success, like robomimic's datasets.
                if terminated or truncated or (scripted is not None and info["success"]):
                    break
            arrays = {k: np.stack([getattr(o, k) for o in observations]) for k in ("rgb", "depth", "K", "cam2world", "segmentation", "proprio")}
            arrays["actions"] = np.asarray(steps["actions"], dtype=np.float32)
            arrays["rewards"] = np.asarray(steps["rewards"], dtype=np.float32)
            for k in ("terminated", "truncated", "success"):
                arrays[k] = np.asarray(steps[k], dtype=bool)
            if states:
                arrays["states"] = np.stack(states)
            if all(e is not None for e in extras):
                arrays["object"] = np.stack(extras)
            writer.write_episode(ep, arrays)
            successes += int(arrays["success"].any())
        if bar is not None:
            bar.close()
        path = writer.finalize(cfg.episodes)
    finally:
        env.close()
    return {
        "path": str(path),
        "episodes": cfg.episodes,
        "resumed": len(done),
        "new_episodes": len(todo),
        "successes_new": successes,
        "seconds": time.perf_counter() - t_start,
    }
