"""Offline training of BCQ / IQL / IRIS on `Transitions`, found by name (robomimic's habit of
an algorithm registry, so that configs name them): resumable checkpoints, an evaluation
callback for learning curves (success vs gradient steps), CSV and TensorBoard."""

from __future__ import annotations

import csv
import dataclasses
import os
import time
from dataclasses import asdict
from pathlib import Path
from typing import Callable

import numpy as np
import torch

from qsgf.atomic import atomic_save
from qsgf.rl import bcq, iql, iris
from qsgf.rl.offline_data import Transitions

# name -> (config dataclass, agent class built as Agent(obs_dim, act_dim, config))
ALGORITHMS = {
    "bcq": (bcq.BCQConfig, bcq.BCQ),
    "iql": (iql.IQLConfig, iql.IQL),
    "iris": (iris.IRISConfig, iris.IRIS),
}


def config_for(name: str, values: dict | None = None):
    if name not in ALGORITHMS:
        raise ValueError(f"algorithm must be one of {sorted(ALGORITHMS)}, got {name!r}")
    from qsgf import config as config_io

    return config_io.from_dict(ALGORITHMS[name][0], values or {}, name)


class Normalised:
    """An agent trained on standardised observations, acting on raw ones. Observations are
    standardised per dimension with the dataset's mean and std: a latent z can vary across
    states far less than its offset (measured on the quickstart: std 0.02 around |z| ~ 5), and
    unnormalised it is nearly invisible to the networks."""

    def __init__(self, agent, mean: np.ndarray, std: np.ndarray):
        self.agent, self.mean, self.std = agent, mean.astype(np.float32), std.astype(np.float32)

    def act(self, obs: np.ndarray) -> np.ndarray:
        return self.agent.act((np.asarray(obs, np.float32) - self.mean) / self.std)


def standardise(data: Transitions) -> tuple[Transitions, np.ndarray, np.ndarray]:
    mean = data.obs.mean(0)
    std = np.maximum(data.obs.std(0), 1e-6)
    scaled = dataclasses.replace(data, obs=((data.obs - mean) / std).astype(np.float32), next_obs=((data.next_obs - mean) / std).astype(np.float32))
    return scaled, mean, std


def train_offline(name: str, cfg, data: Transitions, out: str | os.PathLike, evaluate: Callable | None = None,
                  eval_every: int = 1000, checkpoint_every: int = 1000, progress: bool = True) -> dict:
    """`evaluate(agent) -> {"success_rate": ..., ...}` is called every `eval_every` steps and at
    the end. The agent is trained on standardised observations (`Normalised`). Returns the
    agent (acting on raw observations), the learning curve and the speed in gradient steps
    per second."""
    from torch.utils.tensorboard import SummaryWriter
    from tqdm import tqdm

    out = Path(out)
    out.mkdir(parents=True, exist_ok=True)
    torch.manual_seed(cfg.seed)
    data, obs_mean, obs_std = standardise(data)
    agent = ALGORITHMS[name][1](data.obs.shape[1], data.actions.shape[1], cfg)
    policy = Normalised(agent, obs_mean, obs_std)
    rng = np.random.default_rng(cfg.seed)
    step, curve = 0, []
    ckpt = out / "checkpoint.pt"
    if ckpt.exists():
        state = torch.load(ckpt, map_location="cpu", weights_only=False)
        if state["algorithm"] != name or {**state["config"], "steps": 0} != {**asdict(cfg), "steps": 0}:
            raise ValueError(f"{ckpt} was written by another algorithm or config; use another output folder")
        agent.load_state_dict(state["agent"])
        for k, o in agent.optimizers.items():
            o.load_state_dict(state["optimizers"][k])
        step, curve = state["step"], state["curve"]
        rng.bit_generator.state = state["rng"]
        torch.set_rng_state(state["torch_rng"])

    def checkpoint() -> None:
        atomic_save({"algorithm": name, "config": asdict(cfg), "agent": agent.state_dict(), "step": step, "curve": curve,
                      "optimizers": {k: o.state_dict() for k, o in agent.optimizers.items()}, "rng": rng.bit_generator.state,
                      "torch_rng": torch.get_rng_state(), "obs_dim": data.obs.shape[1], "act_dim": data.actions.shape[1],
                     "obs_mean": obs_mean, "obs_std": obs_std}, ckpt)

    tb = SummaryWriter(str(out / "tb"))
    bar = tqdm(total=cfg.steps, initial=step, desc=name, disable=not progress, dynamic_ncols=True)
    t0, start = time.perf_counter(), step
    if hasattr(agent, "prepare"):
        agent.prepare(data)
    while step < cfg.steps:
        stats = agent.update(agent.sample(data, cfg.batch_size, rng) if hasattr(agent, "sample") else data.sample(cfg.batch_size, rng))
        step += 1
        bar.update(1)
        if step % 100 == 0:
            for k, v in stats.items():
                tb.add_scalar(k, v, step)
        if evaluate is not None and (step % eval_every == 0 or step == cfg.steps):
            curve.append({"gradient_steps": step, **evaluate(policy)})
            tb.add_scalar("eval/success_rate", curve[-1]["success_rate"], step)
            bar.set_postfix(success=f"{curve[-1]['success_rate']:.2f}")
        if step % checkpoint_every == 0 or step == cfg.steps:
            checkpoint()
    bar.close()
    tb.close()
    if curve:
        with open(out / "curve.csv", "w", newline="") as f:
            w = csv.DictWriter(f, fieldnames=list(curve[0]))
            w.writeheader()
            w.writerows(curve)
    return {"agent": policy, "curve": curve, "steps": step, "resumed_from": start,
            "steps_per_s": (step - start) / max(time.perf_counter() - t0, 1e-9)}
